"""Pictures of the planner for people (host side, NumPy + OpenCV): the cost map and the arcs."""

from __future__ import annotations

import cv2
import jax.numpy as jnp
import numpy as np

from vrlpap_jax.planner.config import PlannerConfig
from vrlpap_jax.planner.costmap import local_costmap
from vrlpap_jax.planner.step import PlannerState

UNSEEN_RGB = (90, 90, 110)


def colourise(costs: np.ndarray, seen: np.ndarray, vmax: float | None = None) -> np.ndarray:
    """Costs (H, W) -> uint8 RGB (H, W, 3): green (cheap) through yellow to red (costly), unseen grey."""
    costs = np.asarray(costs, np.float32)
    seen = np.asarray(seen, bool)
    if vmax is None:
        vmax = float(costs[seen].max()) if seen.any() else 1.0
    t = np.clip(costs / max(vmax, 1e-9), 0.0, 1.0)
    rgb = np.stack([np.clip(2 * t, 0, 1), np.clip(2 - 2 * t, 0, 1), np.zeros_like(t)], -1) * 230
    rgb[~seen] = UNSEEN_RGB
    return rgb.astype(np.uint8)


def draw_costmap(costs: np.ndarray, seen: np.ndarray, config: PlannerConfig, curvature=None, length=None,
                 free_length=None, chosen: int = -1, vmax: float | None = None, scale: int = 4) -> np.ndarray:
    """A robot-frame cost map (M, M) (BEV convention, robot at the centre) as uint8 RGB, each cell
    `scale` pixels, with the footprint and, when given, the candidate arcs: (C,) curvature,
    length and free_length; blue arcs are free to their end, magenta ones blocked, the chosen
    one white."""
    image = colourise(np.asarray(costs), np.asarray(seen), vmax)
    image = np.ascontiguousarray(np.repeat(np.repeat(image, scale, 0), scale, 1))
    m = np.asarray(costs).shape[0]
    px_per_m = scale / config.costmap_resolution_m

    def to_px(xy):
        col = (m * scale) / 2 - xy[..., 1] * px_per_m
        row = (m * scale) / 2 - xy[..., 0] * px_per_m
        return np.stack([col, row], -1).round().astype(np.int32)

    front, rear, hw = config.footprint_box
    box = np.array([[front, hw], [front, -hw], [-rear, -hw], [-rear, hw]])
    cv2.polylines(image, [to_px(box)], True, (255, 255, 255), 1, cv2.LINE_AA)
    if curvature is not None and float(np.max(length)) > 0:
        pts = arc_points(np.asarray(curvature), np.asarray(length))
        free = np.asarray(free_length)
        for k in range(pts.shape[0]):
            colour = (60, 160, 255) if free[k] >= length[k] - 1e-6 else (255, 60, 200)
            cv2.polylines(image, [to_px(pts[k])], False, colour, 1, cv2.LINE_AA)
        if chosen >= 0:
            cv2.polylines(image, [to_px(pts[chosen])], False, (255, 255, 255), 2, cv2.LINE_AA)
    return image


def arc_points(curvature: np.ndarray, length: np.ndarray, num: int = 40) -> np.ndarray:
    """(C, num, 2) base-frame points of arcs (C,) from 0 to their length (for drawing)."""
    s = np.linspace(0.0, 1.0, num)[None, :] * np.asarray(length, float)[:, None]
    c = np.asarray(curvature, float)[:, None]
    theta = c * s
    x = s * np.sinc(theta / np.pi)
    y = 0.5 * c * s * s * np.sinc(0.5 * theta / np.pi) ** 2
    return np.stack([x, y], -1)


def costmap_image(state: PlannerState, config: PlannerConfig, size_m: float | None = None, vmax: float | None = None,
                  scale: int = 4, arcs: bool = True) -> np.ndarray:
    """The local cost map of a planner state in the robot frame as uint8 RGB (BEV convention:
    robot at the centre driving up the page), each cell `scale` pixels; with the last tick's
    candidate arcs (chosen one white) and the footprint drawn when `arcs`."""
    costs, seen = local_costmap(state.costmap, state.pose, config, size_m)
    sc = state.scores
    if not arcs:
        return draw_costmap(np.asarray(costs), np.asarray(seen), config, vmax=vmax, scale=scale)
    return draw_costmap(np.asarray(costs), np.asarray(seen), config, np.asarray(sc.curvature), np.asarray(sc.length),
                        np.asarray(sc.free_length), int(sc.chosen), vmax, scale)


def costmap_array(state: PlannerState, config: PlannerConfig, size_m: float | None = None) -> np.ndarray:
    """The local cost map in the robot frame as float32 (M, M), NaN where never seen."""
    costs, seen = local_costmap(state.costmap, jnp.asarray(state.pose), config, size_m)
    return np.where(np.asarray(seen), np.asarray(costs), np.nan).astype(np.float32)
