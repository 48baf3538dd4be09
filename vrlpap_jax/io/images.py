"""Reading and writing RGB images (OpenCV stores BGR; everything in this project is RGB)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.io.atomic import atomic_write_bytes


def read_image(path: str | os.PathLike) -> np.ndarray:
    """(H, W, 3) uint8 RGB; raises VrlpapError naming the file when it cannot be decoded."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise VrlpapError(f"{path}: not found or not an image OpenCV can decode")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def encode_image(rgb: np.ndarray, ext: str = ".png") -> bytes:
    rgb = np.asarray(rgb)
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb
    ok, buf = cv2.imencode(ext, bgr)
    if not ok:
        raise VrlpapError(f"could not encode an image as {ext}")
    return buf.tobytes()


def write_image(path: str | os.PathLike, rgb: np.ndarray) -> Path:
    """Writes an RGB (or grey) uint8 image atomically; the format follows the file extension."""
    path = Path(path)
    return atomic_write_bytes(path, encode_image(rgb, path.suffix or ".png"))
