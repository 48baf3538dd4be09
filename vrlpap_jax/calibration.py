"""Calibration files: ROS camera_info YAML with an extrinsics block, and OpenCV FileStorage YAML.

ROS form (what `camera_calibration` writes, plus a block of ours):

    image_width: 1280
    image_height: 720
    camera_name: jackal_azure_kinect
    camera_matrix: {rows: 3, cols: 3, data: [fx, 0, cx, 0, fy, cy, 0, 0, 1]}
    distortion_model: plumb_bob
    distortion_coefficients: {rows: 1, cols: 5, data: [k1, k2, p1, p2, k3]}
    extrinsics:                     # the camera in the robot base frame (x forward, y left, z up)
      height_m: 0.6                 # either mounting height + angles (degrees) + offset ...
      roll_deg: 0.0
      pitch_deg: 25.0               # positive looks down
      yaw_deg: 0.0
      offset_m: [0.15, 0.0]
      # base_from_camera: {rows: 4, cols: 4, data: [...]}   ... or the 4x4 optical-frame pose
    ground_points: {rows: N, cols: 2, data: [...]}  # optional: base-frame metres ...
    image_points: {rows: N, cols: 2, data: [...]}   # ... and the raw pixels where they appear

OpenCV FileStorage form (`cv2.FileStorage`): `K` (3x3), `D` (1x5 or 5x1), `image_width`,
`image_height`, and either `base_from_camera` (4x4) or `ground_points` and `image_points` (N x 2,
N >= 4).

The original VRL-PAP runtime's form (graph_navigation's `camera_calibration*.yaml`): an OpenCV
FileStorage YAML with `K` (3x3), `D` (1x5) and `H` (N x 4, N >= 4, usually 4x4), whose rows are
`[gx, gy, u, v]`: a ground point in the runtime's BEV axes (gx = -y_base, gy = -x_base, metres: gx
grows to the robot's right, gy is negative ahead of it) and the pixel where it appears in the
*undistorted* image (the runtime undistorts, then warps with the homography fitted to these
pairs). It carries no image size: pass `image_size` to `load_calibration`, or add `image_width`
and `image_height` to the file. `calibration_from_original_runtime` converts it (the pixels are
re-distorted into the raw-pixel `image_points` this project stores).

ROS `sensor_msgs/CameraInfo` messages (from a bag) carry intrinsics but no extrinsics:
`calibration_from_camera_info` takes the camera's pose separately (`base_from_camera`, e.g. from
`extrinsics_from_mounting` or `load_extrinsics`), or ground/image point pairs.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import cv2
import numpy as np
import yaml

from vrlpap_jax.camera import (
    Calibration,
    base_from_camera_mounting,
    distort_normalized,
    jackal_calibration,
    mounting_from_base_from_camera,
    normalized_from_pixels,
    pixels_from_normalized,
    scaled_calibration,
    undistort_pixels,
)
from vrlpap_jax.errors import CalibrationError
from vrlpap_jax.io.atomic import atomic_write_text
from vrlpap_jax.validate import checked, within


def _matrix(node, field: str, shape: tuple[int, int], where: str) -> np.ndarray:
    if not isinstance(node, dict) or "data" not in node:
        raise CalibrationError(f"{where}: field {field} must be a mapping with rows, cols and data")
    try:
        data = np.asarray(node["data"], dtype=float)
    except (TypeError, ValueError) as e:
        raise CalibrationError(f"{where}: field {field}.data must be a list of numbers") from e
    try:
        rows, cols = int(node.get("rows", shape[0] if shape[0] > 0 else -1)), int(node.get("cols", shape[1]))
    except (TypeError, ValueError) as e:
        raise CalibrationError(f"{where}: field {field}.rows and .cols must be integers ({e})") from e
    if data.size != rows * cols or (shape[0] > 0 and (rows, cols) != shape and data.size != shape[0] * shape[1]):
        raise CalibrationError(f"{where}: field {field} must hold {shape[0]}x{shape[1]} numbers, got {data.size}")
    return data.reshape(shape if shape[0] > 0 else (rows, cols))


def _require(doc: dict, field: str, where: str):
    if field not in doc:
        raise CalibrationError(f"{where}: missing field {field}")
    return doc[field]


def _extrinsics(block, where: str) -> np.ndarray:
    if not isinstance(block, dict):
        raise CalibrationError(f"{where}: field extrinsics must be a mapping")
    if "base_from_camera" in block:
        return _matrix(block["base_from_camera"], "extrinsics.base_from_camera", (4, 4), where)
    try:
        height = float(_require(block, "height_m", where + " (extrinsics)"))
        offset = [float(v) for v in block.get("offset_m", [0.0, 0.0])]
        angles = [np.deg2rad(float(block.get(k, 0.0))) for k in ("roll_deg", "pitch_deg", "yaw_deg")]
    except (TypeError, ValueError) as e:
        raise CalibrationError(f"{where}: extrinsics values must be numbers ({e})") from e
    if len(offset) != 2:
        raise CalibrationError(f"{where}: field extrinsics.offset_m must be [x, y] in metres")
    return base_from_camera_mounting(height, *angles, offset_m=offset)


def calibration_from_ros_dict(doc, where: str = "calibration") -> Calibration:
    """A Calibration from a parsed ROS camera_info YAML document (see module docstring)."""
    if not isinstance(doc, dict):
        raise CalibrationError(f"{where}: expected a YAML mapping at the top level")
    K = _matrix(_require(doc, "camera_matrix", where), "camera_matrix", (3, 3), where)
    D = _matrix(_require(doc, "distortion_coefficients", where), "distortion_coefficients", (-1, 0), where).ravel()
    model = doc.get("distortion_model", "plumb_bob")
    if model not in ("plumb_bob", "rational_polynomial") or (model == "rational_polynomial" and np.any(D[5:])):
        raise CalibrationError(f"{where}: field distortion_model must be plumb_bob (k1 k2 p1 p2 k3), got {model}")
    if np.any(D[5:]):  # k4 k5 k6 (OpenCV's rational model): cutting them would silently change the lens
        raise CalibrationError(f"{where}: field distortion_coefficients holds {D.size} coefficients with non-zero "
                               f"k4 k5 k6 ({D[5:8].tolist()}), the rational model; this camera model has plumb_bob's "
                               "5 (k1 k2 p1 p2 k3): recalibrate with plumb_bob")
    if D.size < 5:
        D = np.pad(D, (0, 5 - D.size))
    try:
        width, height = int(_require(doc, "image_width", where)), int(_require(doc, "image_height", where))
    except (TypeError, ValueError) as e:
        raise CalibrationError(f"{where}: image_width and image_height must be integers") from e
    base_from_camera = _extrinsics(doc["extrinsics"], where) if "extrinsics" in doc else None
    ground = image = None
    if "ground_points" in doc or "image_points" in doc:
        ground = _matrix(_require(doc, "ground_points", where), "ground_points", (-1, 2), where)
        image = _matrix(_require(doc, "image_points", where), "image_points", (-1, 2), where)
    if base_from_camera is None and ground is None:
        raise CalibrationError(
            f"{where}: missing field extrinsics (height_m, roll_deg, pitch_deg, yaw_deg, offset_m, or "
            "base_from_camera 4x4), and no ground_points/image_points to compute the homography from"
        )
    return Calibration(K=K, dist=D[:5], width=width, height=height, base_from_camera=base_from_camera,
                       ground_points=ground, image_points=image, name=str(doc.get("camera_name", "camera")))


def _yaml_matrix(a: np.ndarray) -> dict:
    a = np.atleast_2d(np.asarray(a, dtype=float))
    return {"rows": a.shape[0], "cols": a.shape[1], "data": [float(v) for v in a.ravel()]}


def calibration_to_ros_dict(cal: Calibration) -> dict:
    doc = {
        "image_width": int(cal.width),
        "image_height": int(cal.height),
        "camera_name": cal.name,
        "camera_matrix": _yaml_matrix(cal.K),
        "distortion_model": "plumb_bob",
        "distortion_coefficients": _yaml_matrix(np.asarray(cal.dist).reshape(1, 5)),
        "rectification_matrix": _yaml_matrix(np.eye(3)),
        "projection_matrix": _yaml_matrix(np.column_stack([cal.K, np.zeros(3)])),
    }
    if cal.base_from_camera is not None:
        m = mounting_from_base_from_camera(cal.base_from_camera)
        doc["extrinsics"] = {"height_m": m["height_m"], "roll_deg": float(np.rad2deg(m["roll"])),
                             "pitch_deg": float(np.rad2deg(m["pitch"])), "yaw_deg": float(np.rad2deg(m["yaw"])),
                             "offset_m": m["offset_m"], "base_from_camera": _yaml_matrix(cal.base_from_camera)}
    if cal.ground_points is not None:
        doc["ground_points"] = _yaml_matrix(cal.ground_points)
        doc["image_points"] = _yaml_matrix(cal.image_points)
    return doc


def _read_opencv(path: Path, image_size: tuple[int, int] | None = None) -> Calibration:  # noqa: C901  # one branch per documented form of the file's fields
    where = str(path)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise CalibrationError(f"{where}: not a readable OpenCV FileStorage file")

        def mat(name, required=True):
            node = fs.getNode(name)
            if node.empty():
                if required:
                    raise CalibrationError(f"{where}: missing field {name}")
                return None
            m = node.mat()
            if m is None:
                raise CalibrationError(f"{where}: field {name} must be an !!opencv-matrix")
            return np.asarray(m, dtype=float)

        def integer(name, fallback=None):
            node = fs.getNode(name)
            if node.empty() or (not node.isReal() and not node.isInt()):
                if fallback is not None:
                    return int(fallback)
                hint = " (the original runtime's files have none: pass image_size)" if original else ""
                raise CalibrationError(f"{where}: missing field {name} (an integer){hint}")
            return int(node.real())

        K, D = mat("K"), mat("D").ravel()
        if D.size not in (4, 5):
            raise CalibrationError(f"{where}: field D must hold 4 or 5 coefficients, got {D.size}")
        D = np.pad(D, (0, 5 - D.size))
        # The original runtime's form: point pairs in one N x 4 matrix H (module docstring). A file
        # with its own extrinsics or point pairs keeps reading as before, whatever H holds.
        original = not fs.getNode("H").empty() and all(
            fs.getNode(k).empty() for k in ("ground_points", "image_points", "base_from_camera"))
        width = integer("image_width", None if image_size is None else image_size[0])
        height = integer("image_height", None if image_size is None else image_size[1])
        if original:
            return calibration_from_original_runtime(K, D, mat("H"), (width, height), name=path.stem, where=where)
        T = mat("base_from_camera", required=False)
        ground, image = mat("ground_points", required=False), mat("image_points", required=False)
    finally:
        fs.release()
    if (ground is None) != (image is None):
        raise CalibrationError(f"{where}: ground_points and image_points must be given together")
    for name, pts in (("ground_points", ground), ("image_points", image)):
        if pts is not None and (pts.ndim != 2 or pts.shape[1] != 2):
            raise CalibrationError(f"{where}: field {name} must be an N x 2 matrix, got shape {pts.shape}")
    if T is not None and T.shape != (4, 4):
        raise CalibrationError(f"{where}: field base_from_camera must be 4x4, got shape {T.shape}")
    return Calibration(K=K, dist=D, width=width, height=height, base_from_camera=T,
                       ground_points=ground, image_points=image, name=path.stem)


def load_calibration(path: str | os.PathLike, image_size: tuple[int, int] | None = None) -> Calibration:
    """Loads a ROS camera_info YAML (with extrinsics), an OpenCV FileStorage YAML/XML file, or the
    original runtime's K/D/H file (see the module docstring).

    image_size: (width, height), used only where the file has no image_width/image_height (the
    original runtime's files).
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: calibration file not found")
    text = path.read_text(errors="replace")
    if text.lstrip().startswith("%YAML") or path.suffix.lower() == ".xml":
        try:
            return _read_opencv(path, image_size)
        except cv2.error as e:
            raise CalibrationError(f"{path}: OpenCV could not parse the file ({e.msg.strip()})") from e
        except SystemError as e:  # cv2.FileStorage's binding raises this for some malformed files
            raise CalibrationError(f"{path}: OpenCV could not parse the file (malformed FileStorage YAML)") from e
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise CalibrationError(f"{path}: not valid YAML ({' '.join(str(e).split())})") from e
    return calibration_from_ros_dict(doc, str(path))


def save_calibration(cal: Calibration, path: str | os.PathLike, form: str = "ros") -> Path:
    """Writes `cal` atomically as ROS camera_info YAML (form="ros"), OpenCV FileStorage ("opencv"),
    or the original runtime's K/D/H file ("original", with image_width/image_height added)."""
    path = Path(path)
    if form == "ros":
        return atomic_write_text(path, yaml.safe_dump(calibration_to_ros_dict(cal), sort_keys=False))
    if form not in ("opencv", "original"):
        raise ValueError(f"form must be 'ros', 'opencv' or 'original', got {form!r}")
    fs = cv2.FileStorage(".yaml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    fs.write("image_width", int(cal.width))
    fs.write("image_height", int(cal.height))
    fs.write("K", np.asarray(cal.K, dtype=float))
    fs.write("D", np.asarray(cal.dist, dtype=float).reshape(1, 5))
    if form == "original":
        fs.write("H", original_runtime_rows(cal))
        return atomic_write_text(path, fs.releaseAndGetString())
    if cal.base_from_camera is not None:
        fs.write("base_from_camera", np.asarray(cal.base_from_camera, dtype=float))
    if cal.ground_points is not None:
        fs.write("ground_points", np.asarray(cal.ground_points, dtype=float))
        fs.write("image_points", np.asarray(cal.image_points, dtype=float))
    return atomic_write_text(path, fs.releaseAndGetString())


# --------------------------------------------------------------------------- other forms

# The ground square whose corners `original_runtime_rows` writes when a calibration has no point
# pairs of its own: base-frame metres, 1.5 to 2.5 m ahead, 0.5 m to either side (the square the
# original runtime's Kinect file used).
ORIGINAL_RUNTIME_SQUARE_M = np.array([[1.5, 0.5], [1.5, -0.5], [2.5, -0.5], [2.5, 0.5]])


def _distort_pixels(K: np.ndarray, dist: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Undistorted pixels (N, 2) -> raw pixels (host-side NumPy)."""
    K, uv, dist = np.asarray(K, float), np.asarray(uv, float), np.asarray(dist, float)
    xy = np.asarray(normalized_from_pixels(K, uv))
    return np.asarray(pixels_from_normalized(K, distort_normalized(xy, dist)), dtype=float)


def calibration_from_original_runtime(K, D, H_rows, image_size: tuple[int, int], name: str = "camera",
                                      where: str = "calibration") -> Calibration:
    """A Calibration from the original runtime's K (3x3), D (5,) and H (N x 4, rows [gx, gy, u, v]).

    (gx, gy) = (-y_base, -x_base) metres; (u, v) undistorted pixels (module docstring).
    image_size: (width, height) of the camera images.
    """
    H_rows = np.asarray(H_rows, dtype=float)
    if H_rows.ndim != 2 or H_rows.shape[1] != 4 or H_rows.shape[0] < 4:
        raise CalibrationError(f"{where}: field H must be an N x 4 matrix (rows gx, gy, u, v) with N >= 4, "
                               f"got shape {H_rows.shape}")
    if not np.all(np.isfinite(H_rows)):
        raise CalibrationError(f"{where}: field H must hold finite numbers")
    D = np.asarray(D, dtype=float).ravel()
    D = np.pad(D, (0, max(0, 5 - D.size)))[:5]
    ground = np.column_stack([-H_rows[:, 1], -H_rows[:, 0]])
    image = _distort_pixels(K, D, H_rows[:, 2:])
    return Calibration(K=np.asarray(K, dtype=float), dist=D, width=int(image_size[0]), height=int(image_size[1]),
                       ground_points=ground, image_points=image, name=name)


def original_runtime_rows(cal: Calibration) -> np.ndarray:
    """(N, 4) rows [gx, gy, u, v] of the original runtime's H field for `cal`.

    Uses the calibration's own point pairs where it has them, else the corners of
    `ORIGINAL_RUNTIME_SQUARE_M` projected with its ground homography.
    """
    if cal.ground_points is not None:
        ground = np.asarray(cal.ground_points, float)
        uv = undistort_pixels(cal.K, cal.dist, cal.image_points)
    else:
        ground = ORIGINAL_RUNTIME_SQUARE_M
        p = cal.ground_homography() @ np.column_stack([ground, np.ones(len(ground))]).T
        uv = (p[:2] / p[2]).T
    return np.column_stack([-ground[:, 1], -ground[:, 0], uv])


def extrinsics_from_mounting(mounting: dict, where: str = "mounting") -> np.ndarray:
    """(4, 4) base_from_camera from a mapping like the `extrinsics` block of the ROS form.

    Keys: height_m (required), roll_deg, pitch_deg (positive looks down), yaw_deg (default 0),
    offset_m: [x, y] or x_m / y_m (default 0); or base_from_camera: {rows: 4, cols: 4, data}.
    """
    if not isinstance(mounting, dict):
        raise CalibrationError(f"{where}: extrinsics must be a mapping (height_m, pitch_deg, ...)")
    block = dict(mounting)
    if "x_m" in block or "y_m" in block:
        try:
            block["offset_m"] = [float(block.pop("x_m", 0.0)), float(block.pop("y_m", 0.0))]
        except (TypeError, ValueError) as e:
            raise CalibrationError(f"{where}: x_m and y_m must be numbers") from e
    known = {"height_m", "roll_deg", "pitch_deg", "yaw_deg", "offset_m", "base_from_camera"}
    unknown = sorted(set(block) - known)
    if unknown:
        raise CalibrationError(f"{where}: unknown field(s) {', '.join(unknown)} (expected height_m, roll_deg, "
                               "pitch_deg, yaw_deg, offset_m or x_m/y_m, or base_from_camera)")
    return _extrinsics(block, where)


def load_extrinsics(path: str | os.PathLike) -> np.ndarray:
    """(4, 4) base_from_camera from a YAML file: a calibration file of any supported form that has
    extrinsics, or a YAML holding just the `extrinsics` block (or its fields at the top level)."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: extrinsics file not found")
    text = path.read_text(errors="replace")
    if not text.lstrip().startswith("%YAML"):
        try:
            doc = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise CalibrationError(f"{path}: not valid YAML ({' '.join(str(e).split())})") from e
        if isinstance(doc, dict) and "camera_matrix" not in doc:
            return extrinsics_from_mounting(doc.get("extrinsics", doc), str(path))
    cal = load_calibration(path, image_size=(1, 1))
    if cal.base_from_camera is None:
        raise CalibrationError(f"{path}: has no extrinsics (base_from_camera, or height_m/pitch_deg/...)")
    return np.asarray(cal.base_from_camera)


def _field(msg, *names, default=None):
    """The first present attribute (message objects) or key (dicts) of `names`."""
    for n in names:
        if isinstance(msg, dict) and n in msg:
            return msg[n]
        if not isinstance(msg, dict) and hasattr(msg, n):
            return getattr(msg, n)
    if default is not None:
        return default
    raise CalibrationError(f"camera_info: missing field {names[0]}")


def _check_full_frame(msg, width: int, height: int, where: str) -> None:
    for field in ("binning_x", "binning_y"):
        value = int(_field(msg, field, default=0))
        if value > 1:
            raise CalibrationError(f"{where}: field {field} is {value}; binned camera_info is not supported "
                                   "(expected 0 or 1)")
    roi = _field(msg, "roi", default={})
    rx, ry, rw, rh = (int(_field(roi, k, default=0)) for k in ("x_offset", "y_offset", "width", "height"))
    if (rx, ry) != (0, 0) or rw not in (0, width) or rh not in (0, height):
        raise CalibrationError(f"{where}: field roi crops the image ({rw}x{rh} at {rx},{ry}); "
                               "expected the full image (all zeros)")


def calibration_from_camera_info(msg, *, base_from_camera: np.ndarray | None = None, ground_points=None,
                                 image_points=None, rectified: bool = False, name: str = "camera",
                                 where: str = "camera_info") -> Calibration:
    """A Calibration from a sensor_msgs/CameraInfo message (ROS 1 `K, D, P` or ROS 2 `k, d, p`
    fields; a rosbags message object or a dict), plus the extrinsics the message does not carry:
    `base_from_camera` (4, 4), or `ground_points`/`image_points` (N, 2) raw-pixel pairs.

    rectified: the images are the rectified stream (image_rect): intrinsics from P, no distortion.
    Distortion models: plumb_bob, and rational_polynomial when k4..k6 are zero.
    """
    width, height = int(_field(msg, "width")), int(_field(msg, "height"))
    K = np.asarray(_field(msg, "K", "k"), dtype=float).ravel()
    P = np.asarray(_field(msg, "P", "p"), dtype=float).ravel()
    D = np.asarray(_field(msg, "D", "d"), dtype=float).ravel()
    model = str(_field(msg, "distortion_model", default="plumb_bob"))
    if width <= 0 or height <= 0:
        raise CalibrationError(f"{where}: width and height must be positive, got {width}x{height}")
    if K.size != 9 or P.size != 12:
        raise CalibrationError(f"{where}: fields K and P must hold 9 and 12 numbers, got {K.size} and {P.size}")
    K, P = K.reshape(3, 3), P.reshape(3, 4)
    if not np.any(K) or K[0, 0] <= 0:
        raise CalibrationError(f"{where}: field K is all zeros: the camera is uncalibrated "
                               "(calibrate it, or pass a calibration file)")
    _check_full_frame(msg, width, height, where)
    if rectified:
        K, D = P[:, :3].copy(), np.zeros(5)
    elif model not in ("plumb_bob", "rational_polynomial", ""):
        raise CalibrationError(f"{where}: field distortion_model is {model!r}; supported: plumb_bob "
                               "(k1 k2 p1 p2 k3), rational_polynomial with k4..k6 = 0")
    elif np.any(D[5:]):
        raise CalibrationError(f"{where}: distortion coefficients k4..k6 are not zero ({D[5:].tolist()}); "
                               "only the 5-coefficient model is supported")
    D = np.pad(D[:5], (0, 5 - min(D.size, 5)))
    return Calibration(K=K, dist=D, width=width, height=height,
                       base_from_camera=None if base_from_camera is None else np.asarray(base_from_camera, float),
                       ground_points=None if ground_points is None else np.asarray(ground_points, float),
                       image_points=None if image_points is None else np.asarray(image_points, float), name=name)


@checked(within(0, 4, "image_scale", low_open=True))
@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Which camera: a calibration file, or the built-in Jackal one, optionally resized."""

    calibration: str | None = None  # path to a calibration file; None = built-in Jackal camera
    image_scale: float = 1.0  # resize factor of the images (0.5: 1280x720 -> 640x360)


def calibration_from_config(config: CameraConfig) -> Calibration:
    cal = jackal_calibration() if config.calibration is None else load_calibration(config.calibration)
    return cal if config.image_scale == 1.0 else scaled_calibration(cal, config.image_scale)
