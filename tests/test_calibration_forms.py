"""Calibration from camera_info messages, mounting/extrinsics files and the original runtime's
K/D/H files, checked against OpenCV's projection (cv2.projectPoints, cv2.findHomography)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vrlpap_jax.calibration import (
    calibration_from_camera_info,
    extrinsics_from_mounting,
    load_calibration,
    load_extrinsics,
    original_runtime_rows,
    save_calibration,
)
from vrlpap_jax.camera import jackal_calibration, project_ground
from vrlpap_jax.errors import CalibrationError

PIXEL_TOL = 0.05  # float32 camera model vs OpenCV's float64 projection, pixels
GROUND = np.array([[1.0, 0.0], [1.5, 0.8], [2.5, -1.0], [3.5, 0.4], [1.2, -0.5], [4.0, 1.5]])


def opencv_raw_pixels(cal, ground_xy):
    """Independent reference: the ground points through cv2.projectPoints with the calibration's pose."""
    camera_from_base = np.linalg.inv(cal.base_from_camera)
    rvec, _ = cv2.Rodrigues(camera_from_base[:3, :3])
    pts = np.column_stack([ground_xy, np.zeros(len(ground_xy))])
    uv, _ = cv2.projectPoints(pts, rvec, camera_from_base[:3, 3], cal.K, cal.dist)
    return uv.reshape(-1, 2)


def our_raw_pixels(cal, ground_xy):
    uv, in_front = project_ground(cal.camera(), np.asarray(ground_xy, np.float32))
    assert np.all(np.asarray(in_front))
    return np.asarray(uv, float)


def camera_info_dict(cal, ros2: bool, **changes):
    fields = {"width": cal.width, "height": cal.height, "distortion_model": "plumb_bob",
              "D": list(cal.dist), "K": list(cal.K.ravel()), "R": list(np.eye(3).ravel()),
              "P": list(np.column_stack([cal.K, np.zeros(3)]).ravel()), "binning_x": 0, "binning_y": 0,
              "roi": {"x_offset": 0, "y_offset": 0, "width": 0, "height": 0, "do_rectify": False}}
    if ros2:
        fields = {k.lower() if k in ("D", "K", "R", "P") else k: v for k, v in fields.items()}
    fields.update(changes)
    return fields


# --------------------------------------------------------------------------- camera_info


@pytest.mark.parametrize("store", ["ros1", "ros2"])
def test_camera_info_message_projects_like_opencv(store):
    from rosbags.typesys import Stores, get_typestore

    ref = jackal_calibration()
    ts = get_typestore(Stores.ROS1_NOETIC if store == "ros1" else Stores.ROS2_HUMBLE)
    Info, Roi = ts.types["sensor_msgs/msg/CameraInfo"], ts.types["sensor_msgs/msg/RegionOfInterest"]
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    header = Header(seq=0, stamp=Time(sec=1, nanosec=0), frame_id="cam") if store == "ros1" else Header(
        stamp=Time(sec=1, nanosec=0), frame_id="cam")
    fields = camera_info_dict(ref, ros2=store == "ros2")
    fields["roi"] = Roi(**fields["roi"])
    arrays = {k: np.asarray(v, float) for k, v in fields.items() if k.lower() in ("d", "k", "r", "p")}
    msg = Info(header=header, **{**fields, **arrays})
    cal = calibration_from_camera_info(msg, base_from_camera=ref.base_from_camera)
    np.testing.assert_allclose(cal.K, ref.K)
    np.testing.assert_allclose(cal.dist, ref.dist)
    assert (cal.width, cal.height) == (1280, 720)
    np.testing.assert_allclose(our_raw_pixels(cal, GROUND), opencv_raw_pixels(ref, GROUND), atol=PIXEL_TOL)


def test_camera_info_rectified_and_model_checks():
    ref = jackal_calibration()
    P = np.column_stack([ref.K * [[1.01], [1.0], [1.0]], np.zeros(3)])
    rect = calibration_from_camera_info(camera_info_dict(ref, True, p=list(P.ravel())),
                                        base_from_camera=ref.base_from_camera, rectified=True)
    np.testing.assert_allclose(rect.K, P[:, :3])
    np.testing.assert_array_equal(rect.dist, 0.0)
    eight = list(ref.dist) + [0.0, 0.0, 0.0]
    ok = calibration_from_camera_info(camera_info_dict(ref, True, d=eight, distortion_model="rational_polynomial"),
                                      base_from_camera=ref.base_from_camera)
    np.testing.assert_allclose(ok.dist, ref.dist)
    cases = [
        ({"k": [0.0] * 9}, "uncalibrated"),
        ({"distortion_model": "equidistant"}, "equidistant"),
        ({"distortion_model": "rational_polynomial", "d": list(ref.dist) + [0.1, 0, 0]}, "k4..k6"),
        ({"binning_x": 2}, "binning_x"),
        ({"roi": {"x_offset": 10, "y_offset": 0, "width": 100, "height": 100}}, "roi"),
        ({"k": [1.0] * 4}, "9 and 12"),
    ]
    for change, message in cases:
        with pytest.raises(CalibrationError, match=message):
            calibration_from_camera_info(camera_info_dict(ref, True, **change), base_from_camera=ref.base_from_camera)
    with pytest.raises(CalibrationError, match="needs extrinsics"):
        calibration_from_camera_info(camera_info_dict(ref, True))
    missing = camera_info_dict(ref, True)
    del missing["k"]
    with pytest.raises(CalibrationError, match="missing field K"):
        calibration_from_camera_info(missing, base_from_camera=ref.base_from_camera)


# --------------------------------------------------------------------------- mounting and extrinsics files


def test_mounting_and_extrinsics_files(tmp_path):
    ref = jackal_calibration()
    T = extrinsics_from_mounting({"height_m": 0.6, "pitch_deg": 25.0, "x_m": 0.15})
    np.testing.assert_allclose(T, ref.base_from_camera, atol=1e-12)
    (tmp_path / "block.yaml").write_text("extrinsics:\n  height_m: 0.6\n  pitch_deg: 25\n  offset_m: [0.15, 0.0]\n")
    (tmp_path / "flat.yaml").write_text("height_m: 0.6\npitch_deg: 25\nx_m: 0.15\n")
    save_calibration(ref, tmp_path / "full.yaml")
    save_calibration(ref, tmp_path / "full_cv.yaml", form="opencv")
    for name in ("block.yaml", "flat.yaml", "full.yaml", "full_cv.yaml"):
        np.testing.assert_allclose(load_extrinsics(tmp_path / name), ref.base_from_camera, atol=1e-9, err_msg=name)
    with pytest.raises(CalibrationError, match="unknown field"):
        extrinsics_from_mounting({"height_m": 0.6, "tilt": 3})
    with pytest.raises(CalibrationError, match="height_m"):
        extrinsics_from_mounting({"pitch_deg": 25})
    with pytest.raises(CalibrationError, match="not found"):
        load_extrinsics(tmp_path / "none.yaml")


# --------------------------------------------------------------------------- the original runtime's form

RUNTIME_SCALING = 100.0  # the runtime's BEV: 100 px per metre ...
RUNTIME_CENTER = np.array([640.0, 780.0])  # ... with the robot at this BEV pixel (its Kinect setting)


def runtime_rows_by_opencv(cal, ground_xy):
    """[gx, gy, u, v] rows as the runtime's files hold them, built with OpenCV alone: raw pixels by
    cv2.projectPoints, undistorted by cv2.undistortPoints; gx = -y, gy = -x."""
    raw = opencv_raw_pixels(cal, ground_xy)
    undist = cv2.undistortPoints(raw.reshape(-1, 1, 2), cal.K, cal.dist, P=cal.K).reshape(-1, 2)
    return np.column_stack([-ground_xy[:, 1], -ground_xy[:, 0], undist])


def write_runtime_file(path, K, D, rows):
    """The runtime's file layout (%YAML:1.0, K, D, H as !!opencv-matrix), written as text."""
    def mat(name, a):
        a = np.atleast_2d(a)
        data = ", ".join(f"{v:.9g}" for v in a.ravel())
        return f"{name}: !!opencv-matrix\n   rows: {a.shape[0]}\n   cols: {a.shape[1]}\n   dt: d\n   data: [ {data} ]\n"
    path.write_text("%YAML:1.0\n" + mat("D", D) + mat("K", K) + mat("H", rows))


def test_original_runtime_file_projects_like_opencv(tmp_path):
    ref = jackal_calibration()
    square = np.array([[1.5, 0.5], [1.5, -0.5], [2.5, -0.5], [2.5, 0.5]])
    path = tmp_path / "camera_calibration_kinect.yaml"
    write_runtime_file(path, ref.K, ref.dist, runtime_rows_by_opencv(ref, square))
    with pytest.raises(CalibrationError, match="image_size"):
        load_calibration(path)
    cal = load_calibration(path, image_size=(1280, 720))
    assert cal.base_from_camera is None and cal.ground_points.shape == (4, 2)
    np.testing.assert_allclose(cal.ground_points, square, atol=1e-9)
    # Ground points inside and outside the square land where OpenCV projects them.
    np.testing.assert_allclose(our_raw_pixels(cal, GROUND), opencv_raw_pixels(ref, GROUND), atol=PIXEL_TOL)


def test_original_runtime_bev_agrees_with_the_runtime_homography(tmp_path):
    """The runtime fits cv::findHomography(undistorted pixels -> (gx, gy) * 100 + CENTER); composed
    with our ground homography it must send base-frame (x, y) to the runtime's BEV pixel (-y, -x)."""
    ref = jackal_calibration()
    rows = original_runtime_rows(ref)
    runtime_H, _ = cv2.findHomography(rows[:, 2:], rows[:, :2] * RUNTIME_SCALING + RUNTIME_CENTER)
    path = tmp_path / "orig.yaml"
    save_calibration(ref, path, form="original")
    cal = load_calibration(path)  # our writer adds image_width/image_height
    H = cal.ground_homography()
    pts = np.column_stack([GROUND, np.ones(len(GROUND))])
    undist = (H @ pts.T).T
    bev = cv2.perspectiveTransform((undist[:, :2] / undist[:, 2:]).reshape(-1, 1, 2), runtime_H).reshape(-1, 2)
    expected = np.column_stack([-GROUND[:, 1], -GROUND[:, 0]]) * RUNTIME_SCALING + RUNTIME_CENTER
    np.testing.assert_allclose(bev, expected, atol=0.05)  # BEV pixels (1 cm each)


def test_original_runtime_form_errors(tmp_path):
    ref = jackal_calibration()
    path = tmp_path / "bad.yaml"
    write_runtime_file(path, ref.K, ref.dist, np.ones((3, 4)))
    with pytest.raises(CalibrationError, match=r"field H must be an N x 4 matrix.*N >= 4"):
        load_calibration(path, image_size=(1280, 720))
    write_runtime_file(path, ref.K, ref.dist, np.ones((4, 3)))
    with pytest.raises(CalibrationError, match="field H must be an N x 4"):
        load_calibration(path, image_size=(1280, 720))


def test_opencv_files_with_extrinsics_ignore_an_unrelated_H(tmp_path):
    """A FileStorage file with its own base_from_camera reads as before, even with a 3x3 'H' in it."""
    ref = jackal_calibration()
    path = tmp_path / "cv.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for name, value in (("image_width", 1280), ("image_height", 720), ("K", ref.K), ("D", ref.dist.reshape(1, 5)),
                        ("base_from_camera", ref.base_from_camera), ("H", np.eye(3))):
        fs.write(name, value)
    fs.release()
    cal = load_calibration(path)
    np.testing.assert_allclose(cal.base_from_camera, ref.base_from_camera)
    assert cal.ground_points is None
