"""Pictures of the planner for people (host side, NumPy + OpenCV): the cost map and the arcs."""

from __future__ import annotations

import cv2
import jax.numpy as jnp
import numpy as np

from vrlpap_jax.planner.config import PlannerConfig
from vrlpap_jax.planner.costmap import local_costmap
from vrlpap_jax.planner.step import PlannerState, chosen_arc_points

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


def costmap_image(state: PlannerState, config: PlannerConfig, size_m: float | None = None, vmax: float | None = None,
                  scale: int = 4, arcs: bool = True) -> np.ndarray:
    """The local cost map in the robot frame as uint8 RGB (BEV convention: robot at the centre
    driving up the page), each cell `scale` pixels; with the candidate arcs (chosen one white)
    and the footprint drawn when `arcs`."""
    costs, seen = local_costmap(state.costmap, state.pose, config, size_m)
    image = colourise(np.asarray(costs), np.asarray(seen), vmax)
    image = np.ascontiguousarray(np.repeat(np.repeat(image, scale, 0), scale, 1))
    m = costs.shape[0]
    px_per_m = scale / config.costmap_resolution_m

    def to_px(xy):
        col = (m * scale) / 2 - xy[..., 1] * px_per_m
        row = (m * scale) / 2 - xy[..., 0] * px_per_m
        return np.stack([col, row], -1).round().astype(np.int32)

    front, rear, hw = config.footprint_box
    box = np.array([[front, hw], [front, -hw], [-rear, -hw], [-rear, hw]])
    cv2.polylines(image, [to_px(box)], True, (255, 255, 255), 1, cv2.LINE_AA)
    if arcs and float(np.max(np.asarray(state.scores.length))) > 0:
        pts = chosen_arc_points(config, state.scores)
        free = np.asarray(state.scores.free_length)
        length = np.asarray(state.scores.length)
        for k in range(pts.shape[0]):
            colour = (60, 160, 255) if free[k] >= length[k] - 1e-6 else (255, 60, 200)
            cv2.polylines(image, [to_px(pts[k])], False, colour, 1, cv2.LINE_AA)
        k = int(state.scores.chosen)
        if k >= 0:
            cv2.polylines(image, [to_px(pts[k])], False, (255, 255, 255), 2, cv2.LINE_AA)
    return image


def costmap_array(state: PlannerState, config: PlannerConfig, size_m: float | None = None) -> np.ndarray:
    """The local cost map in the robot frame as float32 (M, M), NaN where never seen."""
    costs, seen = local_costmap(state.costmap, jnp.asarray(state.pose), config, size_m)
    return np.where(np.asarray(seen), np.asarray(costs), np.nan).astype(np.float32)
