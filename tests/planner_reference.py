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


def unicycle(pose: np.ndarray, command, dt: float) -> np.ndarray:
    """The pose (3,) after holding (v, omega) for dt seconds (midpoint heading)."""
    v, w = command
    theta = pose[2] + 0.5 * w * dt
    return np.array([pose[0] + v * dt * np.cos(theta), pose[1] + v * dt * np.sin(theta), pose[2] + w * dt])


def circle_scan(lidar, pose: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Ranges (num_beams,) on a LidarSpec's beams from `pose` to a round post (exact ray-circle
    intersection), float32 as a scan is given to the planner."""
    angles = lidar.angles().astype(float) + pose[2]
    d = np.stack([np.cos(angles), np.sin(angles)], -1)
    m = pose[:2] - centre
    b = d @ m
    disc = b * b - (m @ m - radius * radius)
    t = -b - np.sqrt(np.maximum(disc, 0))
    return np.where((disc >= 0) & (t > 0), t, np.inf).astype(np.float32)
