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

OpenCV FileStorage form (`cv2.FileStorage`, the original runtime's files): `K` (3x3), `D` (1x5 or
5x1), `image_width`, `image_height`, and either `base_from_camera` (4x4) or `ground_points` and
`image_points` (N x 2, N >= 4).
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
    jackal_calibration,
    mounting_from_base_from_camera,
    scaled_calibration,
)
from vrlpap_jax.errors import CalibrationError
from vrlpap_jax.io.atomic import atomic_write_text


def _matrix(node, field: str, shape: tuple[int, int], where: str) -> np.ndarray:
    if not isinstance(node, dict) or "data" not in node:
        raise CalibrationError(f"{where}: field {field} must be a mapping with rows, cols and data")
    try:
        data = np.asarray(node["data"], dtype=float)
    except (TypeError, ValueError) as e:
        raise CalibrationError(f"{where}: field {field}.data must be a list of numbers") from e
    rows, cols = int(node.get("rows", shape[0] if shape[0] > 0 else -1)), int(node.get("cols", shape[1]))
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


def _read_opencv(path: Path) -> Calibration:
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

        def integer(name):
            node = fs.getNode(name)
            if node.empty() or (not node.isReal() and not node.isInt()):
                raise CalibrationError(f"{where}: missing field {name} (an integer)")
            return int(node.real())

        K, D = mat("K"), mat("D").ravel()
        if D.size not in (4, 5):
            raise CalibrationError(f"{where}: field D must hold 4 or 5 coefficients, got {D.size}")
        D = np.pad(D, (0, 5 - D.size))
        width, height = integer("image_width"), integer("image_height")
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


def load_calibration(path: str | os.PathLike) -> Calibration:
    """Loads a ROS camera_info YAML (with extrinsics) or an OpenCV FileStorage YAML/XML file."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: calibration file not found")
    text = path.read_text(errors="replace")
    if text.lstrip().startswith("%YAML") or path.suffix.lower() == ".xml":
        try:
            return _read_opencv(path)
        except cv2.error as e:
            raise CalibrationError(f"{path}: OpenCV could not parse the file ({e.msg.strip()})") from e
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise CalibrationError(f"{path}: not valid YAML ({e})") from e
    return calibration_from_ros_dict(doc, str(path))


def save_calibration(cal: Calibration, path: str | os.PathLike, form: str = "ros") -> Path:
    """Writes `cal` atomically as ROS camera_info YAML (form="ros") or OpenCV FileStorage ("opencv")."""
    path = Path(path)
    if form == "ros":
        return atomic_write_text(path, yaml.safe_dump(calibration_to_ros_dict(cal), sort_keys=False))
    if form != "opencv":
        raise ValueError(f"form must be 'ros' or 'opencv', got {form!r}")
    fs = cv2.FileStorage(".yaml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    fs.write("image_width", int(cal.width))
    fs.write("image_height", int(cal.height))
    fs.write("K", np.asarray(cal.K, dtype=float))
    fs.write("D", np.asarray(cal.dist, dtype=float).reshape(1, 5))
    if cal.base_from_camera is not None:
        fs.write("base_from_camera", np.asarray(cal.base_from_camera, dtype=float))
    if cal.ground_points is not None:
        fs.write("ground_points", np.asarray(cal.ground_points, dtype=float))
        fs.write("image_points", np.asarray(cal.image_points, dtype=float))
    return atomic_write_text(path, fs.releaseAndGetString())


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Which camera: a calibration file, or the built-in Jackal one, optionally resized."""

    calibration: str | None = None  # path to a calibration file; None = built-in Jackal camera
    image_scale: float = 1.0  # resize factor of the images (0.5: 1280x720 -> 640x360)


def calibration_from_config(config: CameraConfig) -> Calibration:
    cal = jackal_calibration() if config.calibration is None else load_calibration(config.calibration)
    return cal if config.image_scale == 1.0 else scaled_calibration(cal, config.image_scale)
