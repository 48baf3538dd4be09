"""Independent NumPy references for the planner tests (float64, brute force, no shared code)."""

import numpy as np

STEP_M = 1e-3  # stepping of the footprint along the arc


def ref_pose(c: float, s: np.ndarray) -> np.ndarray:
    """Arc poses (..., 3) from the circle formulas with r = 1/c (a line for c = 0)."""
    s = np.asarray(s, float)
    if c == 0.0:
        return np.stack([s, np.zeros_like(s), np.zeros_like(s)], -1)
    r = 1.0 / c
    return np.stack([r * np.sin(s / r), r - r * np.cos(s / r), s / r], -1)


def ref_contact(c: float, pts: np.ndarray, box, max_s: float, step: float = STEP_M) -> np.ndarray:
    """First s in [0, max_s] (in `step` steps) at which each point (P, 2) lies in the footprint box
    (front, rear, half width) moved along the arc; inf if never."""
    front, rear, hw = box
    s = np.arange(0.0, max_s + step, step)
    pose = ref_pose(c, s)
    d = np.asarray(pts, float)[None, :, :] - pose[:, None, :2]
    ct, st = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]
    bx, by = ct * d[..., 0] + st * d[..., 1], -st * d[..., 0] + ct * d[..., 1]
    inside = (bx >= -rear) & (bx <= front) & (np.abs(by) <= hw)
    return np.where(inside.any(0), s[np.argmax(inside, 0)], np.inf)
