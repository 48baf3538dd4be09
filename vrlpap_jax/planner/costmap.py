"""The local cost map: learned patch costs remembered in a robot-centred rolling window.

Layout. The window is a square grid of N x N cells whose axes are the odometry frame's:
cell [i, j] covers odometry x in [(origin_i + i) r, (origin_i + i + 1) r) and y likewise with
origin_j + j, r = resolution. `origin` is the integer odometry-cell index of cell [0, 0]. Each
tick the window is re-centred on the robot (its cell becomes [N // 2, N // 2]) by an integer
shift of the grid: moving the map by the odometry delta is then exact, it neither blurs nor
drifts however small the steps are, and a pure rotation leaves the stored cells as they are
(only the robot-frame read-out turns). `local_costmap` resamples it into the robot frame for
people and for export. Cells that scroll out of the window are forgotten; cells never seen
read `uncertainty_cost`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vrlpap_jax.geometry import base_to_world, world_to_base
from vrlpap_jax.planner.config import PlannerConfig
from vrlpap_jax.projection import TileSpec


@struct.dataclass
class CostMap:
    """costs: (N, N) float32 cost per cell; seen: (N, N) bool; origin: (2,) int32 odometry-cell
    index of cell [0, 0]."""

    costs: jax.Array
    seen: jax.Array
    origin: jax.Array


def init_costmap(config: PlannerConfig) -> CostMap:
    n = config.costmap_cells
    return CostMap(costs=jnp.full((n, n), config.uncertainty_cost, jnp.float32), seen=jnp.zeros((n, n), bool),
                   origin=jnp.full((2,), -(n // 2), jnp.int32))


def _cell_index(xy_world: jax.Array, resolution: float) -> jax.Array:
    """Odometry-cell index (..., 2) int32 of odometry points (..., 2); far-off points are clamped
    so the int conversion stays defined (they fall outside any window anyway)."""
    return jnp.floor(jnp.clip(xy_world / resolution, -1e9, 1e9)).astype(jnp.int32)


def recentre(cm: CostMap, robot_xy: jax.Array, config: PlannerConfig) -> CostMap:
    """Scrolls the window so that the robot at odometry position robot_xy (2,) sits in cell
    [N // 2, N // 2]; cells entering the window are unseen."""
    n = config.costmap_cells
    origin = _cell_index(robot_xy, config.costmap_resolution_m) - n // 2
    shift = origin - cm.origin
    i = jnp.arange(n, dtype=jnp.int32)[:, None] + shift[0]
    j = jnp.arange(n, dtype=jnp.int32)[None, :] + shift[1]
    kept = (i >= 0) & (i < n) & (j >= 0) & (j < n)
    ii, jj = jnp.clip(i, 0, n - 1), jnp.clip(j, 0, n - 1)
    return CostMap(costs=jnp.where(kept, cm.costs[ii, jj], config.uncertainty_cost),
                   seen=kept & cm.seen[ii, jj], origin=origin)


def read_cells(cm: CostMap, xy_world: jax.Array, config: PlannerConfig) -> tuple[jax.Array, jax.Array]:
    """Cost (...,) and seen (...,) of the cell that holds each odometry point (..., 2); unseen
    or outside the window: uncertainty_cost, seen False."""
    n = config.costmap_cells
    ij = _cell_index(xy_world, config.costmap_resolution_m) - cm.origin
    inside = jnp.all((ij >= 0) & (ij < n), axis=-1)
    ij = jnp.clip(ij, 0, n - 1)
    seen = inside & cm.seen[ij[..., 0], ij[..., 1]]
    return jnp.where(seen, cm.costs[ij[..., 0], ij[..., 1]], config.uncertainty_cost), seen


def lookup(cm: CostMap, xy_world: jax.Array, config: PlannerConfig) -> jax.Array:
    """Cost (...,) of the cell that holds each odometry point (..., 2) (see read_cells)."""
    return read_cells(cm, xy_world, config)[0]


def cell_centres(cm: CostMap, config: PlannerConfig) -> jax.Array:
    """(N, N, 2) odometry-frame centres of the window's cells."""
    n, r = config.costmap_cells, config.costmap_resolution_m
    k = jnp.arange(n, dtype=jnp.float32)
    x = (cm.origin[0].astype(jnp.float32) + k + 0.5) * r
    y = (cm.origin[1].astype(jnp.float32) + k + 0.5) * r
    return jnp.stack(jnp.meshgrid(x, y, indexing="ij"), axis=-1)


def tile_of_points(tiles: TileSpec, xy_base: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Index (...,) into tile_frame's row-major tile list of the tile holding each base-frame
    point (..., 2), and whether it lies on the tile grid at all."""
    rows, cols = tiles.grid_shape
    s = tiles.patch.size_m
    row = jnp.floor((tiles.x_range_m[1] - xy_base[..., 0]) / s)
    col = jnp.floor((tiles.y_range_m[1] - xy_base[..., 1]) / s)
    on_grid = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
    index = jnp.clip(row, 0, rows - 1).astype(jnp.int32) * cols + jnp.clip(col, 0, cols - 1).astype(jnp.int32)
    return index, on_grid


def update_from_tiles(cm: CostMap, tile_costs: jax.Array, tile_valid: jax.Array, pose: jax.Array,
                      tiles: TileSpec, config: PlannerConfig) -> CostMap:
    """Writes this frame's patch costs into every cell whose centre lies on a valid tile.

    tile_costs: (num_tiles,) J_c per tile of `tile_frame`; tile_valid: (num_tiles,) bool; pose:
    (3,) the robot's odometry pose when the image was taken. A cell seen before blends the new
    value in with weight map_blend.
    """
    centres_base = world_to_base(pose, cell_centres(cm, config))
    index, on_grid = tile_of_points(tiles, centres_base)
    observed = on_grid & tile_valid[index]
    new = tile_costs[index]
    blended = jnp.where(cm.seen, (1.0 - config.map_blend) * cm.costs + config.map_blend * new, new)
    return CostMap(costs=jnp.where(observed, blended, cm.costs), seen=cm.seen | observed, origin=cm.origin)


def local_grid_points(config: PlannerConfig, size_m: float | None = None) -> np.ndarray:
    """(M, M, 2) base-frame centres of a robot-frame raster, BEV convention: row 0 is the far
    edge (+x), column 0 the left edge (+y), the robot in the middle; cell = costmap resolution."""
    r = config.costmap_resolution_m
    m = round((size_m or config.costmap_size_m) / r)
    c = (m / 2 - (np.arange(m) + 0.5)) * r
    X, Y = np.meshgrid(c, c, indexing="ij")
    return np.stack([X, Y], -1).astype(np.float32)


def local_costmap(cm: CostMap, pose: jax.Array, config: PlannerConfig,
                  size_m: float | None = None) -> tuple[jax.Array, jax.Array]:
    """The map in the robot frame (BEV convention, see local_grid_points): costs (M, M) float32
    and seen (M, M) bool, each cell read from the window cell under its centre."""
    return read_cells(cm, base_to_world(pose, jnp.asarray(local_grid_points(config, size_m))), config)
