"""Pictures for people: BEV images with a metric grid and the patch tiles drawn on them."""

from __future__ import annotations

import cv2
import numpy as np

from vrlpap_jax.projection import BevSpec, TileSpec


def ground_to_bev_pixel(bev: BevSpec, xy: np.ndarray) -> np.ndarray:
    """Base-frame metres (..., 2) -> BEV pixel coordinates (..., 2) = (col, row)."""
    xy = np.asarray(xy, dtype=float)
    col = (bev.y_range_m[1] - xy[..., 1]) / bev.resolution_m - 0.5
    row = (bev.x_range_m[1] - xy[..., 0]) / bev.resolution_m - 0.5
    return np.stack([col, row], axis=-1)


def draw_metric_grid(image: np.ndarray, bev: BevSpec, step_m: float = 0.5) -> np.ndarray:
    """Lines every `step_m` metres, labelled in metres (x forward, y left)."""
    out = image.copy()
    rows, cols = bev.shape
    scale = max(0.35, min(rows, cols) / 900)
    for x in np.arange(np.ceil(bev.x_range_m[0] / step_m) * step_m, bev.x_range_m[1] + 1e-9, step_m):
        r = round(float(ground_to_bev_pixel(bev, [x, 0.0])[1]))
        cv2.line(out, (0, r), (cols - 1, r), (255, 255, 255), 1, cv2.LINE_AA)
        cv2.putText(out, f"x={x:.1f}", (3, max(r - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 0), 1,
                    cv2.LINE_AA)
    for y in np.arange(np.ceil(bev.y_range_m[0] / step_m) * step_m, bev.y_range_m[1] + 1e-9, step_m):
        c = round(float(ground_to_bev_pixel(bev, [0.0, y])[0]))
        cv2.line(out, (c, 0), (c, rows - 1), (255, 255, 255), 1, cv2.LINE_AA)
        cv2.putText(out, f"y={y:.1f}", (c + 2, rows - 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 0), 1,
                    cv2.LINE_AA)
    return out


def draw_tiles(image: np.ndarray, bev: BevSpec, tiles: TileSpec, validity: np.ndarray) -> np.ndarray:
    """Each tile's square: green when valid (validity >= tiles.patch.min_validity), red otherwise."""
    out = image.copy()
    half = tiles.patch.size_m / 2
    for (x, y), v in zip(tiles.centres(), np.asarray(validity), strict=True):
        c0, r0 = ground_to_bev_pixel(bev, [x + half, y + half])
        c1, r1 = ground_to_bev_pixel(bev, [x - half, y - half])
        colour = (0, 220, 0) if v >= tiles.patch.min_validity else (230, 40, 40)
        cv2.rectangle(out, (int(c0 + 1), int(r0 + 1)), (int(c1 - 1), int(r1 - 1)), colour, 1)
    return out
