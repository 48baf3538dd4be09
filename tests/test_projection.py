"""Projection against OpenCV (undistortion, BEV warp) and against a known ground texture (P)."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from vrlpap_jax.camera import jackal_calibration, scaled_calibration
from vrlpap_jax.errors import CalibrationError
from vrlpap_jax.projection import (
    BevSpec,
    PatchSpec,
    TileSpec,
    base_to_world,
    bev_ground_points,
    bev_image_homography,
    extract_patches,
    project_patch,
    project_patches_from_frames,
    tile_frame,
    undistort_image,
    warp_to_bev,
    world_to_base,
)
from vrlpap_jax.synthetic import render_ground, sample_texture

# Interpolation error bounds (uint8 grey levels) for smooth images.
UNDISTORT_MAX_ERR = 3  # vs cv2.undistort: OpenCV's map uses fixed-point (5-bit) interpolation weights
WARP_MAX_ERR = 2  # vs cv2.warpPerspective on the same (undistorted) image
VIEWPOINT_MEAN_ERR = 6.0  # P(s, a) vs P(s, b): two renderings, each resampled twice
TEXTURE_MEAN_ERR = 6.0  # P(s, a) vs the texture itself at the same world points

CAL = scaled_calibration(jackal_calibration(), 0.5)  # 640x360: fast enough, same geometry
CAMERA = CAL.camera()
SPEC = PatchSpec(size_px=24, resolution_m=0.02)
TEXEL_M = 0.01
ORIGIN = jnp.array([-4.0, -6.0])


def smooth_image(h, w, seed=0):
    img = np.random.default_rng(seed).uniform(0, 255, (h, w, 3)).astype(np.uint8)
    return cv2.GaussianBlur(img, (0, 0), 4)


@pytest.fixture(scope="module")
def texture():
    # Smooth at the scale of camera pixels (a few cm) so bilinear interpolation error stays small.
    rng = np.random.default_rng(7)
    coarse = rng.uniform(0, 255, (120, 120, 3)).astype(np.float32)
    return jnp.asarray(np.clip(cv2.resize(coarse, (1200, 1200), interpolation=cv2.INTER_CUBIC), 0, 255).astype(
        np.uint8))


@pytest.fixture(scope="module")
def render():
    return jax.jit(lambda tex, pose: render_ground(CAMERA, tex, ORIGIN, TEXEL_M, pose))


@pytest.fixture(scope="module")
def patch_fn():
    return jax.jit(lambda image, s2, s1: project_patch(CAMERA, image, s2, s1, SPEC))


def test_se2_round_trip_and_direction():
    pose = jnp.array([1.0, 2.0, np.pi / 2])
    ahead = base_to_world(pose, jnp.array([1.0, 0.0]))
    np.testing.assert_allclose(np.asarray(ahead), [1.0, 3.0], atol=1e-6)  # facing +y
    pts = jnp.asarray(np.random.default_rng(0).normal(size=(10, 2)), jnp.float32)
    np.testing.assert_allclose(np.asarray(world_to_base(pose, base_to_world(pose, pts))), np.asarray(pts), atol=1e-5)


def test_undistort_image_matches_cv2_undistort():
    img = smooth_image(CAL.height, CAL.width)
    ours = np.asarray(jax.jit(undistort_image)(CAMERA, jnp.asarray(img))).astype(int)
    ref = cv2.undistort(img, CAL.K, CAL.dist).astype(int)
    diff = np.abs(ours - ref)[2:-2, 2:-2]  # the outermost pixels differ in border handling only
    assert diff.max() <= UNDISTORT_MAX_ERR, diff.max()


def test_bev_warp_matches_cv2_warp_perspective():
    bev = BevSpec((0.6, 3.5), (-1.5, 1.5), 0.01)
    undistorted = cv2.undistort(smooth_image(CAL.height, CAL.width, 1), CAL.K, CAL.dist)
    M = bev_image_homography(CAL.ground_homography(), bev)
    rows, cols = bev.shape
    ref = cv2.warpPerspective(undistorted, M, (cols, rows), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    pinhole = CAMERA.replace(dist=jnp.zeros(5))  # the undistorted image is a pinhole camera's
    ours, visible = warp_to_bev(pinhole, jnp.asarray(undistorted), bev)
    ours, visible = np.asarray(ours).astype(int), np.asarray(visible)
    assert ours.shape == (rows, cols, 3)
    assert visible.mean() > 0.5
    assert np.abs(ours - ref.astype(int))[visible].max() <= WARP_MAX_ERR


def test_bev_from_the_raw_image_matches_opencv_undistort_then_warp():
    bev = BevSpec((0.6, 3.5), (-1.5, 1.5), 0.01)
    raw = smooth_image(CAL.height, CAL.width, 2)
    M = bev_image_homography(CAL.ground_homography(), bev)
    rows, cols = bev.shape
    ref = cv2.warpPerspective(cv2.undistort(raw, CAL.K, CAL.dist), M, (cols, rows),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP).astype(int)
    white = np.full_like(raw, 255)
    ref_inside = cv2.warpPerspective(cv2.undistort(white, CAL.K, CAL.dist), M, (cols, rows),
                                     flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)[..., 0] == 255
    ours, visible = warp_to_bev(CAMERA, jnp.asarray(raw), bev)
    # Compare where OpenCV's two resamplings never blended in its black border.
    diff = np.abs(np.asarray(ours).astype(int) - ref)[np.asarray(visible) & ref_inside]
    assert diff.mean() < 1.0 and diff.max() <= 2 * UNDISTORT_MAX_ERR  # one resampling vs two


def test_bev_convention_far_edge_on_top_left_on_the_left(render):
    # A bright square 3 m ahead and 1 m to the left of the robot at the origin.
    tex = np.zeros((1200, 1200, 3), np.uint8)
    col, row = (np.array([3.0, 1.0]) - np.asarray(ORIGIN)) / TEXEL_M
    tex[int(row) - 10:int(row) + 10, int(col) - 10:int(col) + 10] = 255
    image = render(jnp.asarray(tex), jnp.zeros(3))
    bev = BevSpec((0.5, 4.0), (-2.0, 2.0), 0.01)
    out = np.asarray(warp_to_bev(CAMERA, image, bev)[0])
    r, c = np.argwhere(out[..., 0] > 128).mean(axis=0)
    # Row: (x_max - x) / res - 0.5 = (4 - 3) / 0.01 - 0.5; column: (y_max - y) / res - 0.5.
    assert abs(r - 99.5) < 2 and abs(c - 99.5) < 2, (r, c)
    np.testing.assert_allclose(bev_ground_points(bev)[int(r), int(c)], [3.0, 1.0], atol=0.02)


def texture_patch(texture, ground_pose):
    """The reference: the texture sampled at the patch's sample points, in NumPy + OpenCV."""
    from vrlpap_jax.projection import patch_offsets

    offsets = patch_offsets(SPEC).reshape(-1, 2).astype(float)
    c, s = np.cos(ground_pose[2]), np.sin(ground_pose[2])
    world = offsets @ np.array([[c, s], [-s, c]]) + np.asarray(ground_pose[:2])
    uv = ((world - np.asarray(ORIGIN)) / TEXEL_M - 0.5).astype(np.float32)
    ref = cv2.remap(np.asarray(texture), uv[:, 0].reshape(SPEC.size_px, -1), uv[:, 1].reshape(SPEC.size_px, -1),
                    cv2.INTER_LINEAR)
    return ref.astype(float)


@settings(max_examples=12, deadline=None)
@given(x=st.floats(1.2, 2.2), y=st.floats(-0.4, 0.4), heading=st.floats(-np.pi, np.pi),
       dx=st.floats(-0.4, 0.4), dy=st.floats(-0.3, 0.3), dtheta=st.floats(-0.3, 0.3))
def test_viewpoint_consistency(texture, render, patch_fn, x, y, heading, dx, dy, dtheta):
    """The same ground seen from two poses gives the same patch, equal to the texture."""
    pose_a = jnp.array([0.0, 0.0, 0.0])
    pose_b = jnp.array([dx, dy, dtheta])
    s = jnp.array([x, y, heading])
    patch_a, valid_a = patch_fn(render(texture, pose_a), pose_a, s)
    patch_b, valid_b = patch_fn(render(texture, pose_b), pose_b, s)
    # The ranges reach the edge of the view from pose b: the property is about fully visible patches.
    assume(float(valid_a) == 1.0 and float(valid_b) == 1.0)
    a, b = np.asarray(patch_a).astype(float), np.asarray(patch_b).astype(float)
    assert np.abs(a - b).mean() < VIEWPOINT_MEAN_ERR
    assert np.abs(a - texture_patch(texture, np.asarray(s))).mean() < TEXTURE_MEAN_ERR


def test_heading_aligned_patch_rotates_with_the_heading(texture, render, patch_fn):
    image = render(texture, jnp.zeros(3))
    s = jnp.array([1.8, 0.0, 0.0])
    p0, _ = patch_fn(image, jnp.zeros(3), s)
    p90, _ = patch_fn(image, jnp.zeros(3), s.at[2].set(np.pi / 2))
    # Turning the patch's heading left by 90 degrees turns its picture right (clockwise) by 90.
    rotated = np.rot90(np.asarray(p0), k=-1)
    assert np.abs(np.asarray(p90).astype(float) - rotated).mean() < 2.0


def test_patches_out_of_view_have_validity_zero_and_no_nan(patch_fn):
    image = jnp.asarray(smooth_image(CAL.height, CAL.width))
    poses = jnp.array([[-3.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.5, 40.0, 0.3], [200.0, 0.0, 0.0], [np.nan, 0.0, 0.0]])
    patches, validity = jax.vmap(patch_fn, in_axes=(None, None, 0))(image, jnp.zeros(3), poses)
    patches, validity = np.asarray(patches), np.asarray(validity)
    np.testing.assert_array_equal(validity[[0, 2, 4]], 0.0)
    assert float(validity[1]) < 0.1  # straddles the robot, mostly below the camera's view
    assert not np.any(np.isnan(validity))
    assert np.all(patches[[0, 2, 4]] == 0)
    float_patch, v = project_patch(CAMERA, image.astype(jnp.float32), jnp.zeros(3), poses[4], SPEC)
    assert np.all(np.isfinite(np.asarray(float_patch))) and float(v) == 0.0


def test_partial_view_validity_is_the_share_in_view(patch_fn):
    image = jnp.asarray(smooth_image(CAL.height, CAL.width))
    # A patch straddling the left edge of the view: about half of it is visible.
    ys = np.linspace(0.0, 4.0, 200)
    v = np.asarray(jax.vmap(lambda y: patch_fn(image, jnp.zeros(3), jnp.array([1.5, y, 0.0]))[1])(jnp.asarray(ys)))
    assert v[0] == 1.0 and v[-1] == 0.0
    assert np.all(np.diff(v) <= 1e-6)  # moving out of view only loses area
    assert np.any((v > 0.3) & (v < 0.7))


def test_jit_equals_eager_and_vmap_equals_stacked():
    rng = np.random.default_rng(3)
    images = jnp.asarray(np.stack([smooth_image(CAL.height, CAL.width, i) for i in range(3)]))
    cams = jnp.asarray(rng.uniform([-0.2, -0.2, -0.2], [0.2, 0.2, 0.2], (3, 3)), jnp.float32)
    grounds = jnp.asarray(np.column_stack([rng.uniform(1.2, 2.5, (3, 5)).ravel(), rng.uniform(-0.5, 0.5, 15),
                                           rng.uniform(-3, 3, 15)]).reshape(3, 5, 3), jnp.float32)
    f = jax.jit(extract_patches, static_argnums=4)
    batched = jax.vmap(f, in_axes=(None, 0, 0, 0, None))(CAMERA, images, cams, grounds, SPEC)
    for i in range(3):
        eager = extract_patches(CAMERA, images[i], cams[i], grounds[i], SPEC)
        jitted = f(CAMERA, images[i], cams[i], grounds[i], SPEC)
        for a, b, c in zip(eager, jitted, batched, strict=True):
            np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), atol=1)
            np.testing.assert_allclose(np.asarray(b, float), np.asarray(c[i], float), atol=1)


def test_no_recompilation_for_new_values():
    image = jnp.asarray(smooth_image(CAL.height, CAL.width))
    f = jax.jit(lambda *args: extract_patches(*args, SPEC))  # a fresh function: its own jit cache
    for i in range(3):
        f(CAMERA, image + i, jnp.array([0.1 * i, 0.0, 0.0]), jnp.ones((7, 3)) * i)
        f(CAMERA.replace(dist=CAMERA.dist * (1 + i)), image, jnp.zeros(3), jnp.zeros((7, 3)))
    assert f._cache_size() == 1


def test_tile_frame_grid_and_validity():
    tiles = TileSpec(x_range_m=(0.6, 4.2), y_range_m=(-2.0, 2.0), patch=PatchSpec())
    assert tiles.grid_shape == (9, 10)
    centres = tiles.centres()
    np.testing.assert_allclose(centres[0], [4.0, 1.8], atol=1e-6)  # far-left first
    np.testing.assert_allclose(centres[-1], [0.8, -1.8], atol=1e-6)  # near-right last
    image = jnp.asarray(smooth_image(CAL.height, CAL.width))
    out = jax.jit(tile_frame, static_argnums=2)(CAMERA, image, tiles)
    assert out.patches.shape == (90, 40, 40, 3) and out.patches.dtype == jnp.uint8
    validity = np.asarray(out.validity).reshape(tiles.grid_shape)
    assert np.all(validity[:4] == 1.0)  # the far rows are fully in view
    assert validity[-1, 0] < 0.2 and validity[-1, -1] < 0.2  # near corners are outside the field of view
    np.testing.assert_allclose(validity, validity[:, ::-1], atol=0.1)  # the camera looks straight ahead


def test_supersampling_filters_fine_texture_near_the_camera():
    """Near the camera one patch pixel covers many image pixels: averaging k x k samples
    approximates the area average that point sampling aliases."""
    stripes = np.zeros((CAL.height, CAL.width, 3), np.uint8)
    stripes[:, ::2] = 255  # one-pixel stripes: any area average is ~127
    coarse = PatchSpec(size_px=8, resolution_m=0.05)
    fine = PatchSpec(size_px=8, resolution_m=0.05, supersample=4)
    pose = jnp.array([0.9, 0.0, 0.3])
    p1, _ = project_patch(CAMERA, jnp.asarray(stripes), jnp.zeros(3), pose, coarse)
    p4, _ = project_patch(CAMERA, jnp.asarray(stripes), jnp.zeros(3), pose, fine)
    err1 = np.abs(np.asarray(p1, float) - 127.5).mean()
    err4 = np.abs(np.asarray(p4, float) - 127.5).mean()
    assert err4 < 0.5 * err1


def test_image_of_the_wrong_size_is_a_clear_error():
    with pytest.raises(CalibrationError, match=r"\(360, 640, C\)"):
        project_patch(CAMERA, jnp.zeros((720, 1280, 3), jnp.uint8), jnp.zeros(3), jnp.array([2.0, 0, 0]), SPEC)


def test_synthetic_texture_sampler_matches_opencv_remap(texture):
    pts = np.random.default_rng(9).uniform([-3.0, -5.0], [7.0, 5.0], (64, 2)).astype(np.float32)
    ours = np.asarray(sample_texture(texture, ORIGIN, TEXEL_M, jnp.asarray(pts)))
    uv = ((pts - np.asarray(ORIGIN)) / TEXEL_M - 0.5).astype(np.float32)
    ref = cv2.remap(np.asarray(texture), uv[:, :1], uv[:, 1:], cv2.INTER_LINEAR)[:, 0].astype(float)
    np.testing.assert_allclose(ours, ref, atol=1.0)


def test_patches_from_a_frame_stack_equal_per_image_patches():
    rng = np.random.default_rng(11)
    frames = jnp.asarray(np.stack([smooth_image(CAL.height, CAL.width, 20 + i) for i in range(4)]))
    index = jnp.asarray(rng.integers(0, 4, 9))
    cams = jnp.asarray(rng.uniform(-0.2, 0.2, (9, 3)), jnp.float32)
    grounds = jnp.asarray(np.column_stack([rng.uniform(1.2, 2.5, 9), rng.uniform(-0.5, 0.5, 9),
                                           rng.uniform(-3, 3, 9)]), jnp.float32)
    stacked, v_stacked = jax.jit(project_patches_from_frames, static_argnums=5)(CAMERA, frames, index, cams, grounds,
                                                                                SPEC)
    for n in range(9):
        single, v = project_patch(CAMERA, frames[int(index[n])], cams[n], grounds[n], SPEC)
        np.testing.assert_array_equal(np.asarray(stacked[n]), np.asarray(single))
        assert float(v_stacked[n]) == float(v)


def test_a_frame_stack_of_more_than_2_31_pixels_compiles():
    """5,000 full-resolution (1280x720) frames hold 4.6e9 pixels (a main job's demos at the paper's
    camera): cutting patches from such a stack must not need an index past int32 (it did, with one
    flat pixel index into the stack). Lowered only: nothing of that size is allocated."""
    camera = jackal_calibration().camera()
    frames = jax.ShapeDtypeStruct((5000, camera.height, camera.width, 3), jnp.uint8)
    poses = jax.ShapeDtypeStruct((9, 3), jnp.float32)
    lowered = jax.jit(project_patches_from_frames, static_argnums=5).lower(
        camera, frames, jax.ShapeDtypeStruct((9,), jnp.int32), poses, poses, SPEC)
    assert lowered.out_info[0].shape == (9, SPEC.size_px, SPEC.size_px, 3)
