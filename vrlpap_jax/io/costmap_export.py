"""Cost maps out: Nav2 / map_server image + YAML pairs, float .npy, and a global map built from
a sequence of robot-centred local cost maps.

Grid convention (nav_msgs/OccupancyGrid's): `cost[i, j]` is the cell whose lower-left corner is
at origin + (j, i) * resolution in the grid frame, i.e. rows run along the grid's +y axis and
columns along +x; `origin` = (x, y, yaw) is the pose of that corner of cell [0, 0] in the map
frame. Images are written with the top row = the largest y (map_server flips them back).
`bev_to_grid` converts the project's BEV layout (top row far, columns left to right), e.g. the
planner's `local_costmap` read-out; `odometry_window_to_grid` the planner's rolling window.

Nav2 cost bytes (nav2_costmap_2d/cost_values.hpp): 0 free, 1..252 graded, 253 inscribed, 254
lethal, 255 unknown. Learned costs map to bytes by `learned_cost_to_nav2`:

    byte = 0                                  cost <= 0 (the cheapest ground)
    byte = round(252 * cost / max_cost)       0 < cost < max_cost (below max_cost / 504: 0, free)
    byte = 252                                cost >= max_cost (costly but still traversable)
    byte = 254                                cost >= lethal_cost (only when a lethal_cost is set)
    byte = 253                                cells of an inscribed_mask (geometry, never learned)
    byte = 255                                unknown (NaN, or the unknown mask)

Learned costs are relative preferences with no natural unit, so max_cost is a choice: by default
the largest finite cost in the map (every export then uses the full range); fix it to compare
maps. The choice is stored next to the map (STEM.json) with the convention above.

Image files: the pixel values ARE the cost bytes (as nav2_costmap_2d's Costmap2D::saveMap writes
them). The YAML says `mode: scale, negate: 1`, so map_server reads occupancy = byte / 255:
free_thresh = 0.5 / 255 makes byte 0 free, occupied_thresh = 253.5 / 255 makes 254 and 255
occupied, and bytes between scale linearly to occupancy 0..100 (about byte * 100 / 253); Nav2's
static layer turns occupancy v into cost v * 254 / 100, so a round trip through map_server keeps
the graded costs within a few bytes. Nav2's defaults throw the grading away: set the static
layer's `trinary_costmap: false` (default true: every cell below lethal becomes free) and the
costmap's `track_unknown_space: true` (default false: unknown becomes free); STEM.json repeats
this under "nav2_params". Unknown cells: the PNG form has an alpha channel (0 for
unknown), which Nav2's map_server reads as unknown in scale mode; a PGM has none, so map_server
reads unknown (255) cells as occupied: the conservative choice. Use the PNG to keep them unknown
(ROS 1's map_server tests the thresholds before alpha, so it reads them as occupied either way).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import yaml

from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.io.atomic import atomic_write_bytes, atomic_write_npy, atomic_write_text

FREE = 0
MAX_GRADED = 252
INSCRIBED = 253
LETHAL = 254
UNKNOWN = 255

# map_server thresholds on occupancy = byte / 255 (negate: 1): see the module docstring.
FREE_THRESH = 0.5 / 255.0
OCCUPIED_THRESH = 253.5 / 255.0


@dataclasses.dataclass(frozen=True)
class Nav2CostMapping:
    """How learned costs (>= 0, relative) become Nav2 cost bytes (module docstring)."""

    max_cost: float | None = None  # learned cost mapped to 252; None: the map's largest finite cost
    lethal_cost: float | None = None  # learned costs at or above this become 254 (lethal); None: never


def resolve_max_cost(cost: np.ndarray, known: np.ndarray, mapping: Nav2CostMapping) -> float:
    """The max_cost actually used: the mapping's, or the largest finite known cost (1.0 if none > 0)."""
    if mapping.max_cost is not None:
        if not mapping.max_cost > 0:
            raise VrlpapError(f"cost map export: max_cost must be > 0, got {mapping.max_cost}")
        return float(mapping.max_cost)
    finite = cost[known & np.isfinite(cost)]
    top = float(finite.max()) if finite.size else 0.0
    return top if top > 0 else 1.0


def learned_cost_to_nav2(cost: np.ndarray, unknown_mask: np.ndarray | None = None,
                         mapping: Nav2CostMapping = Nav2CostMapping(),
                         inscribed_mask: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """(H, W) float learned costs -> ((H, W) uint8 Nav2 cost bytes, max_cost used).

    NaN cells and cells of `unknown_mask` (H, W) bool are unknown (255); +inf is lethal (254).
    """
    cost = np.asarray(cost, dtype=np.float64)
    unknown = np.isnan(cost) if unknown_mask is None else (np.asarray(unknown_mask, bool) | np.isnan(cost))
    max_cost = resolve_max_cost(cost, ~unknown, mapping)
    with np.errstate(invalid="ignore"):
        scaled = np.clip(np.nan_to_num(cost, nan=0.0, posinf=max_cost) / max_cost, 0.0, 1.0)
    out = np.round(scaled * MAX_GRADED).astype(np.uint8)
    lethal = np.isposinf(cost)
    if mapping.lethal_cost is not None:
        lethal |= np.nan_to_num(cost, nan=-np.inf) >= mapping.lethal_cost
    out[lethal] = LETHAL
    if inscribed_mask is not None:
        out[np.asarray(inscribed_mask, bool) & ~lethal] = INSCRIBED
    out[unknown] = UNKNOWN
    return out, max_cost


def nav2_to_learned_cost(nav2: np.ndarray, max_cost: float) -> np.ndarray:
    """Inverse of `learned_cost_to_nav2` up to rounding: float costs, NaN unknown, +inf lethal and
    inscribed."""
    nav2 = np.asarray(nav2, dtype=np.uint8)
    out = nav2.astype(np.float64) * (max_cost / MAX_GRADED)
    out[nav2 >= INSCRIBED] = np.inf
    out[nav2 == UNKNOWN] = np.nan
    return out


def _check_grid(cost: np.ndarray, resolution_m: float, origin) -> tuple[float, float, float]:
    if cost.ndim != 2 or cost.size == 0:
        raise VrlpapError(f"cost map export: the cost map must be a non-empty 2-D array, got shape {cost.shape}")
    if not (resolution_m > 0 and np.isfinite(resolution_m)):
        raise VrlpapError(f"cost map export: resolution must be a positive number of metres, got {resolution_m}")
    origin = tuple(float(v) for v in origin)
    if len(origin) == 2:
        origin = (*origin, 0.0)
    if len(origin) != 3 or not np.all(np.isfinite(origin)):
        raise VrlpapError(f"cost map export: origin must be [x, y] or [x, y, yaw], got {list(origin)}")
    return origin


def _pgm_bytes(grey: np.ndarray) -> bytes:
    h, w = grey.shape
    return f"P5\n# vrlpap_jax cost map: pixel values are Nav2 cost bytes\n{w} {h}\n255\n".encode() + grey.tobytes()


def write_nav2_costmap(path_stem: str | os.PathLike, cost: np.ndarray, resolution_m: float, origin,
                       unknown_mask: np.ndarray | None = None, mapping: Nav2CostMapping = Nav2CostMapping(),
                       image_format: str = "png", inscribed_mask: np.ndarray | None = None,
                       frame_id: str = "map") -> dict[str, Path]:
    """Writes STEM.{png|pgm} + STEM.yaml (map_server), STEM.npy (float32 learned cost, NaN unknown)
    and STEM.json (the byte mapping), atomically. Returns their paths by kind.

    cost: (H, W) float in the grid convention (rows along +y); resolution_m: metres per cell;
    origin: (x, y[, yaw]) of cell [0, 0]'s lower-left corner in the map frame (metres, radians).
    """
    import cv2

    stem = Path(path_stem)
    if stem.suffix in (".yaml", ".png", ".pgm", ".npy"):
        stem = stem.with_suffix("")
    cost = np.asarray(cost, dtype=np.float64)
    origin = _check_grid(cost, resolution_m, origin)
    if unknown_mask is not None and np.shape(unknown_mask) != cost.shape:
        raise VrlpapError(f"cost map export: unknown_mask has shape {np.shape(unknown_mask)}, the map {cost.shape}")
    if image_format not in ("png", "pgm"):
        raise VrlpapError(f"cost map export: image format must be png or pgm, got {image_format!r}")
    nav2, max_cost = learned_cost_to_nav2(cost, unknown_mask, mapping, inscribed_mask)
    unknown = nav2 == UNKNOWN
    image = np.flipud(nav2)  # top image row = largest y
    paths = {"image": stem.with_suffix("." + image_format), "yaml": stem.with_suffix(".yaml"),
             "npy": stem.with_suffix(".npy"), "json": stem.with_suffix(".json")}
    if image_format == "pgm":
        atomic_write_bytes(paths["image"], _pgm_bytes(np.ascontiguousarray(image)))
    else:
        alpha = np.where(np.flipud(unknown), 0, 255).astype(np.uint8)
        ok, buf = cv2.imencode(".png", np.dstack([image, image, image, alpha]))
        if not ok:
            raise VrlpapError(f"{paths['image']}: could not encode the cost map as PNG")
        atomic_write_bytes(paths["image"], buf.tobytes())
    doc = {"image": paths["image"].name, "mode": "scale", "resolution": float(resolution_m),
           "origin": [origin[0], origin[1], origin[2]], "negate": 1,
           "occupied_thresh": OCCUPIED_THRESH, "free_thresh": FREE_THRESH}
    atomic_write_text(paths["yaml"], yaml.safe_dump(doc, sort_keys=False))
    float_cost = np.where(unknown | np.isnan(cost), np.nan, cost).astype(np.float32)
    atomic_write_npy(paths["npy"], float_cost)
    meta = {"convention": "nav2_costmap_2d bytes: 0 free, 1-252 = round(252 * cost / max_cost), 253 inscribed, "
                          "254 lethal, 255 unknown; rows of the .npy run along +y (OccupancyGrid order)",
            "max_cost": max_cost, "lethal_cost": mapping.lethal_cost, "resolution_m": float(resolution_m),
            "origin": list(origin), "shape": list(cost.shape), "frame_id": frame_id,
            "unknown_cells": int(unknown.sum()), "image": paths["image"].name,
            "nav2_params": {"static_layer": {"trinary_costmap": False, "lethal_cost_threshold": 100},
                            "costmap": {"track_unknown_space": True}}}
    atomic_write_text(paths["json"], json.dumps(meta, indent=2))
    return paths


# --------------------------------------------------------------------------- layouts


def bev_to_grid(bev: np.ndarray, x_range_m: tuple[float, float], y_range_m: tuple[float, float]
                ) -> tuple[np.ndarray, tuple[float, float]]:
    """A BEV-layout map (top row far, columns left to right; (rows, cols, ...)) in the grid
    convention, and the robot-frame (x, y) of its cell [0, 0]'s lower-left corner.

    BEV pixel (r, c) covers x = far - (r + 1/2) res, y = left - (c + 1/2) res; grid cell (i, j)
    covers x = near + (j + 1/2) res, y = right + (i + 1/2) res, so grid = bev[::-1, ::-1]^T.
    """
    bev = np.asarray(bev)
    return np.swapaxes(bev[::-1, ::-1], 0, 1), (float(x_range_m[0]), float(y_range_m[0]))


def odometry_window_to_grid(costs: np.ndarray, seen: np.ndarray, origin_cells, resolution_m: float
                            ) -> tuple[np.ndarray, tuple[float, float, float]]:
    """The planner's rolling window (vrlpap_jax/planner/costmap.py: cell [i, j] covers odometry x
    cell origin_i + i and y cell origin_j + j) as a grid-convention map in the odometry frame.

    costs, seen: (N, N); origin_cells: (2,) integer cell index of cell [0, 0]. Returns the (N, N)
    float grid (NaN where never seen, rows along +y) and its origin (x, y, 0), ready for
    `write_nav2_costmap(..., frame_id="odom")` or, with pose (x, y, 0) and local_origin_xy
    (0, 0), for `accumulate_global_costmap`.
    """
    costs, seen = np.asarray(costs, dtype=np.float64), np.asarray(seen, dtype=bool)
    grid = np.where(seen, costs, np.nan).T
    ox, oy = (float(v) * resolution_m for v in np.asarray(origin_cells).ravel()[:2])
    return grid, (ox, oy, 0.0)


# --------------------------------------------------------------------------- accumulation


class GlobalCostmap(NamedTuple):
    """A global cost map in the grid convention, axis-aligned with the world frame."""

    cost: np.ndarray  # (H, W) float32, NaN where never observed
    observations: np.ndarray  # (H, W) int32, how many local maps saw each cell
    resolution_m: float
    origin: tuple[float, float, float]  # lower-left corner of cell [0, 0]: (x, y, 0)


COMBINE_RULES = ("mean", "latest", "max")


def local_map_footprint(poses: np.ndarray, shape: tuple[int, int], resolution_m: float,
                        local_origin_xy: tuple[float, float]) -> np.ndarray:
    """(N, 4, 2) world corners of each local map at robot poses (N, 3)."""
    h, w = shape
    ox, oy = local_origin_xy
    corners = np.array([[ox, oy], [ox + w * resolution_m, oy], [ox, oy + h * resolution_m],
                        [ox + w * resolution_m, oy + h * resolution_m]])
    c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
    x = poses[:, :1] + c * corners[None, :, 0] - s * corners[None, :, 1]
    y = poses[:, 1:2] + s * corners[None, :, 0] + c * corners[None, :, 1]
    return np.stack([x, y], -1)


@functools.partial(jax.jit, static_argnames=("global_shape", "combine"))
def _accumulate(local_maps, poses, local_origin_xy, local_resolution_m, global_origin_xy, global_resolution_m,
                global_shape: tuple[int, int], combine: str):
    H, W = global_shape
    h, w = local_maps.shape[1:]
    gi, gj = jnp.meshgrid(jnp.arange(H), jnp.arange(W), indexing="ij")
    centres = global_origin_xy + (jnp.stack([gj, gi], -1) + 0.5) * global_resolution_m  # (H, W, 2) world

    def step(carry, inputs):
        total, count, latest, top = carry
        local, pose = inputs
        c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
        d = centres - pose[:2]
        xr, yr = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]  # robot frame
        j = jnp.floor((xr - local_origin_xy[0]) / local_resolution_m).astype(jnp.int32)
        i = jnp.floor((yr - local_origin_xy[1]) / local_resolution_m).astype(jnp.int32)
        inside = (i >= 0) & (i < h) & (j >= 0) & (j < w)
        value = local[jnp.clip(i, 0, h - 1), jnp.clip(j, 0, w - 1)]
        seen = inside & jnp.isfinite(value)
        value = jnp.where(seen, value, 0.0)
        return (total + value, count + seen, jnp.where(seen, value, latest),
                jnp.where(seen, jnp.maximum(top, value), top)), None

    init = (jnp.zeros(global_shape, local_maps.dtype), jnp.zeros(global_shape, jnp.int32),
            jnp.full(global_shape, jnp.nan, local_maps.dtype), jnp.full(global_shape, -jnp.inf, local_maps.dtype))
    (total, count, latest, top), _ = jax.lax.scan(step, init, (local_maps, poses))
    result = {"mean": total / jnp.maximum(count, 1), "latest": latest, "max": top}[combine]
    return jnp.where(count > 0, result, jnp.nan), count


def accumulate_global_costmap(local_maps: np.ndarray, poses: np.ndarray, resolution_m: float,
                              local_origin_xy: tuple[float, float], combine: str = "mean",
                              unknown_value: float | None = None, global_resolution_m: float | None = None,
                              bounds: tuple[float, float, float, float] | None = None) -> GlobalCostmap:
    """A world-aligned global cost map from local maps seen at robot poses.

    local_maps: (N, h, w) float robot-centred maps in the grid convention (rows along the robot's
      +y, columns along +x), NaN (or `unknown_value`, e.g. the planner's uncertainty cost) where
      unseen; cell [i, j] covers robot-frame local_origin_xy + (j, i) * resolution_m.
    poses: (N, 3) robot (x, y, theta) in the world (odometry) frame when each map was current.
    combine: "mean" of all observations of a cell, "latest" observation, or "max" (conservative).
    bounds: (x_min, y_min, x_max, y_max) of the global map in metres; default: all footprints.
    Each global cell takes the local cell containing its centre (nearest-neighbour resampling).
    """
    local_maps = np.asarray(local_maps, dtype=np.float32)
    poses = np.asarray(poses, dtype=np.float64)
    if local_maps.ndim != 3 or poses.shape != (len(local_maps), 3) or len(local_maps) == 0:
        raise VrlpapError(f"accumulate_global_costmap: expected local maps (N, h, w) and poses (N, 3), got "
                          f"{local_maps.shape} and {poses.shape}")
    if combine not in COMBINE_RULES:
        raise VrlpapError(f"accumulate_global_costmap: combine must be one of {COMBINE_RULES}, got {combine!r}")
    if not np.all(np.isfinite(poses)):
        raise VrlpapError("accumulate_global_costmap: poses must be finite")
    if unknown_value is not None:
        local_maps = np.where(local_maps == np.float32(unknown_value), np.nan, local_maps)
    g_res = float(global_resolution_m or resolution_m)
    if bounds is None:
        corners = local_map_footprint(poses, local_maps.shape[1:], resolution_m, local_origin_xy).reshape(-1, 2)
        lo, hi = corners.min(0), corners.max(0)
    else:
        lo, hi = np.array(bounds[:2], float), np.array(bounds[2:], float)
    # Snap the origin to whole cells so maps built from overlapping runs line up.
    lo = np.floor(lo / g_res) * g_res
    shape = tuple(int(v) for v in np.maximum(np.ceil((hi - lo) / g_res - 1e-9), 1).astype(int)[::-1])
    if shape[0] * shape[1] > 64e6:
        raise VrlpapError(f"accumulate_global_costmap: the global map would be {shape[1]}x{shape[0]} cells; "
                          "pass a coarser global_resolution_m or smaller bounds")
    cost, count = _accumulate(jnp.asarray(local_maps), jnp.asarray(poses, jnp.float32),
                              jnp.asarray(local_origin_xy, jnp.float32), jnp.float32(resolution_m),
                              jnp.asarray(lo, jnp.float32), jnp.float32(g_res), shape, combine)
    return GlobalCostmap(cost=np.asarray(cost), observations=np.asarray(count), resolution_m=g_res,
                         origin=(float(lo[0]), float(lo[1]), 0.0))
