"""Camera geometry against OpenCV: projection, distortion, homographies, validation."""

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vrlpap_jax.camera import (
    Calibration,
    base_from_camera_mounting,
    homography_from_correspondences,
    homography_from_extrinsics,
    jackal_calibration,
    mounting_from_base_from_camera,
    project_ground,
    project_points_base,
    scaled_calibration,
    undistort_pixels,
)
from vrlpap_jax.errors import CalibrationError

PIXEL_TOL = 2e-2  # px: float32 projection vs OpenCV's float64
REPROJECTION_TOL_PX = 1e-2  # px: our DLT vs cv2.findHomography, mapping the same ground points


def cv2_project(cal: Calibration, points_base: np.ndarray) -> np.ndarray:
    camera_from_base = np.linalg.inv(cal.base_from_camera)
    rvec, _ = cv2.Rodrigues(camera_from_base[:3, :3])
    uv, _ = cv2.projectPoints(points_base.astype(np.float64), rvec, camera_from_base[:3, 3], cal.K, cal.dist)
    return uv[:, 0]


def test_default_calibration_sees_the_ground_from_about_0_6_to_4_m():
    cal = jackal_calibration()
    camera = cal.camera()
    assert (cal.width, cal.height) == (1280, 720)
    ahead = jnp.array([[0.6, 0.0], [1.0, 0.0], [2.0, 0.0], [4.0, 0.0]])
    uv, in_front = project_ground(camera, ahead)
    uv = np.asarray(uv)
    assert np.all(np.asarray(in_front))
    assert np.all((uv[:, 1] > 0) & (uv[:, 1] < cal.height - 1)), uv
    # Farther ground is higher in the image.
    assert np.all(np.diff(uv[:, 1]) < 0)
    near, _ = project_ground(camera, jnp.array([[0.3, 0.0]]))
    assert float(near[0, 1]) > cal.height  # 0.3 m ahead is below the image


def random_points_in_view(cal, rng, n=200):
    pts = rng.uniform([0.3, -4.0], [8.0, 4.0], (n, 2))
    uv, ok = project_ground(cal.camera(), jnp.asarray(pts, jnp.float32))
    uv, ok = np.asarray(uv), np.asarray(ok)
    inside = ok & (uv[:, 0] >= 0) & (uv[:, 0] < cal.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cal.height)
    return pts[inside], uv[inside]


def test_ground_projection_matches_cv2_project_points():
    cal = jackal_calibration()
    pts, uv = random_points_in_view(cal, np.random.default_rng(0))
    assert len(pts) > 50
    ref = cv2_project(cal, np.column_stack([pts, np.zeros(len(pts))]))
    np.testing.assert_allclose(uv, ref, atol=PIXEL_TOL)


@settings(max_examples=25, deadline=None)
@given(height=st.floats(0.3, 1.5), pitch_deg=st.floats(10, 60), roll_deg=st.floats(-5, 5), yaw_deg=st.floats(-20, 20),
       ox=st.floats(-0.3, 0.3), oy=st.floats(-0.2, 0.2))
def test_projection_matches_opencv_for_any_mounting(height, pitch_deg, roll_deg, yaw_deg, ox, oy):
    T = base_from_camera_mounting(height, np.deg2rad(roll_deg), np.deg2rad(pitch_deg), np.deg2rad(yaw_deg), (ox, oy))
    cal = Calibration(K=jackal_calibration().K, dist=jackal_calibration().dist, width=1280, height=720,
                      base_from_camera=T)
    pts, uv = random_points_in_view(cal, np.random.default_rng(1), 100)
    if len(pts):
        ref = cv2_project(cal, np.column_stack([pts, np.zeros(len(pts))]))
        np.testing.assert_allclose(uv, ref, atol=PIXEL_TOL)
    # And the mounting parameters round-trip.
    m = mounting_from_base_from_camera(T)
    np.testing.assert_allclose([m["height_m"], m["pitch"], m["roll"], m["yaw"], *m["offset_m"]],
                               [height, np.deg2rad(pitch_deg), np.deg2rad(roll_deg), np.deg2rad(yaw_deg), ox, oy],
                               atol=1e-9)


def test_3d_point_projection_matches_opencv():
    cal = jackal_calibration()
    rng = np.random.default_rng(2)
    pts = np.column_stack([rng.uniform(1, 5, 50), rng.uniform(-1, 1, 50), rng.uniform(0, 1.2, 50)])
    uv, depth = project_points_base(cal.K, cal.dist, cal.base_from_camera, jnp.asarray(pts, jnp.float32))
    assert np.all(np.asarray(depth) > 0)
    np.testing.assert_allclose(np.asarray(uv), cv2_project(cal, pts), atol=5 * PIXEL_TOL)


def test_homography_from_extrinsics_is_the_undistorted_projection():
    cal = jackal_calibration()
    H = homography_from_extrinsics(cal.K, cal.base_from_camera)
    pts, _ = random_points_in_view(cal, np.random.default_rng(3), 40)
    n = len(pts)
    h = (H @ np.column_stack([pts, np.ones(n)]).T).T
    undistorted = cv2.undistortPoints(cv2_project(cal, np.column_stack([pts, np.zeros(n)]))[:, None], cal.K,
                                      cal.dist, P=cal.K)[:, 0]
    np.testing.assert_allclose(h[:, :2] / h[:, 2:], undistorted, atol=1e-2)
    # The third row is the depth along the optical axis.
    p_cam = (np.linalg.inv(cal.base_from_camera) @ np.column_stack([pts, np.zeros(n), np.ones(n)]).T).T
    np.testing.assert_allclose(h[:, 2], p_cam[:, 2], rtol=1e-9)


@pytest.mark.parametrize("noise_px", [0.0, 0.5])
def test_homography_from_correspondences_agrees_with_cv2_find_homography(noise_px):
    cal = jackal_calibration()
    H_true = homography_from_extrinsics(cal.K, cal.base_from_camera)
    rng = np.random.default_rng(4)
    ground = rng.uniform([0.8, -1.0], [3.5, 1.0], (12, 2))
    h = (H_true @ np.column_stack([ground, np.ones(12)]).T).T
    pixels = h[:, :2] / h[:, 2:] + rng.normal(0, noise_px, (12, 2))
    H = homography_from_correspondences(ground, pixels, cal.K)
    H_cv, _ = cv2.findHomography(ground, pixels, 0)
    # Compare where the two send ground points (cv2 refines with Levenberg-Marquardt to ~1e-6).
    test = np.column_stack([rng.uniform([0.8, -1.0], [3.5, 1.0], (50, 2)), np.ones(50)])
    a, b = (H @ test.T).T, (H_cv @ test.T).T
    tol = REPROJECTION_TOL_PX + 2 * noise_px  # with noise: an algebraic vs a geometric least-squares fit
    np.testing.assert_allclose(a[:, :2] / a[:, 2:], b[:, :2] / b[:, 2:], atol=tol)
    if noise_px == 0:
        np.testing.assert_allclose(H, H_true, rtol=1e-6, atol=1e-6)  # metric scale recovered from K


def test_four_point_calibration_from_distorted_pixels_reproduces_the_extrinsic_one():
    cal = jackal_calibration()
    ground = np.array([[1.0, 0.8], [1.0, -0.8], [3.0, 1.2], [3.0, -1.2]])
    pixels = cv2_project(cal, np.column_stack([ground, np.zeros(4)]))  # raw, distorted pixels
    four_point = Calibration(K=cal.K, dist=cal.dist, width=cal.width, height=cal.height,
                             ground_points=ground, image_points=pixels)
    pts = jnp.asarray(np.random.default_rng(5).uniform([0.8, -1], [3.5, 1], (40, 2)), jnp.float32)
    a, _ = project_ground(four_point.camera(), pts)
    b, _ = project_ground(cal.camera(), pts)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=0.05)


def test_undistort_pixels_matches_cv2_undistort_points():
    cal = jackal_calibration()
    uv = np.random.default_rng(6).uniform([0, 0], [1279, 719], (100, 2))
    ref = cv2.undistortPoints(uv[:, None], cal.K, cal.dist, P=cal.K)[:, 0]
    np.testing.assert_allclose(undistort_pixels(cal.K, cal.dist, uv), ref, atol=0.02)


def test_scaled_calibration_projects_to_scaled_pixels():
    cal = jackal_calibration()
    half = scaled_calibration(cal, 0.5)
    assert (half.width, half.height) == (640, 360)
    pts = jnp.array([[1.0, 0.3], [2.5, -0.7]])
    full, _ = project_ground(cal.camera(), pts)
    small, _ = project_ground(half.camera(), pts)
    np.testing.assert_allclose(np.asarray(small), (np.asarray(full) + 0.5) * 0.5 - 0.5, atol=1e-3)


def test_far_off_axis_points_never_fold_back_into_the_image():
    # 70 degrees off-axis: OpenCV's polynomial folds this point into the image; ours marks it out of view.
    cal = jackal_calibration()
    pt = np.array([[0.74, -1.93]])
    assert 0 < cv2_project(cal, np.column_stack([pt, [0.0]]))[0, 0] < cal.width
    _, in_front = project_ground(cal.camera(), jnp.asarray(pt, jnp.float32))
    assert not bool(in_front[0])


def test_behind_the_camera_is_not_in_front_and_finite():
    uv, in_front = project_ground(jackal_calibration().camera(), jnp.array([[-2.0, 0.0], [0.0, 0.0], [np.nan, 1.0]]))
    assert not np.any(np.asarray(in_front))
    assert np.all(np.isfinite(np.asarray(uv)[:2]))


def test_camera_looking_at_the_sky_is_rejected():
    cal = jackal_calibration()
    up = base_from_camera_mounting(0.6, pitch=np.deg2rad(-45))
    with pytest.raises(CalibrationError, match="sees no ground"):
        Calibration(K=cal.K, dist=cal.dist, width=1280, height=720, base_from_camera=up).camera()


def test_singular_homography_is_rejected():
    cal = jackal_calibration()
    level = base_from_camera_mounting(0.0, pitch=0.0)  # optical centre on the ground plane: rank 2
    with pytest.raises(CalibrationError, match="singular"):
        Calibration(K=cal.K, dist=cal.dist, width=1280, height=720, base_from_camera=level).camera()


def test_collinear_correspondences_are_rejected():
    with pytest.raises(CalibrationError, match="degenerate"):
        homography_from_correspondences([[1, 0], [2, 0], [3, 0], [4, 0]], [[10, 5], [20, 5], [30, 5], [40, 5]])


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"K": np.eye(2)}, "K"), ({"K": np.diag([-1.0, 1.0, 1.0])}, "K"), ({"dist": np.zeros(3)}, "D"),
     ({"width": 0}, "image size"), ({"base_from_camera": np.eye(4) * 2}, "base_from_camera")],
)
def test_bad_intrinsics_and_extrinsics_name_the_field(kwargs, field):
    cal = jackal_calibration()
    base = {"K": cal.K, "dist": cal.dist, "width": 1280, "height": 720, "base_from_camera": cal.base_from_camera}
    with pytest.raises(CalibrationError, match=field):
        Calibration(**(base | kwargs))


def test_calibration_needs_extrinsics_or_correspondences():
    cal = jackal_calibration()
    with pytest.raises(CalibrationError, match="extrinsics"):
        Calibration(K=cal.K, dist=cal.dist, width=1280, height=720)
