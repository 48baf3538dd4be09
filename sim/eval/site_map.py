"""The site map a planner with a terrain cost routes over in the evaluation.

A robot's navigation stack plans its global route over a map of the site. A planner that scores
ground patches (VRL-PAP's J_c(f_vis), the segmentation baseline's class costs) can put its own
cost on that map: the simulator renders an orthophoto of the world (the ground from straight
above at the patch's resolution, as a survey drone gives; `sim.world.render.render_ground`: the
camera's textures, shadows and albedo, no obstacles, exposure or noise), and
`vrlpap_jax.site_map.cost_map` scores the patch around each free cell of the route grid. No
terrain label enters: the cost is the planner's own, from pixels.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from sim.world.render import RenderSpec, render_ground
from sim.world.worlds import World, world_bounds
from vrlpap_jax.projection import PatchSpec
from vrlpap_jax.site_map import Orthophoto, cost_map

# Image rows rendered per jitted call (bounded memory for a 140 m park at 2.5 cm a pixel).
ROWS_PER_CALL = 256


def render_orthophoto(world: World, resolution_m: float, spec: RenderSpec = RenderSpec()) -> Orthophoto:
    """The world's ground from straight above, `resolution_m` metres a pixel, over its whole terrain map."""
    x0, y0, x1, y1 = world_bounds(world)
    cols, rows = int(np.ceil((x1 - x0) / resolution_m)), int(np.ceil((y1 - y0) / resolution_m))
    xs = jnp.asarray(x0 + (np.arange(cols, dtype=np.float32) + 0.5) * resolution_m)
    image = np.empty((rows, cols, 3), np.uint8)
    for r in range(0, rows, ROWS_PER_CALL):
        ys = y0 + (np.arange(r, r + ROWS_PER_CALL, dtype=np.float32) + 0.5) * resolution_m
        image[r:r + ROWS_PER_CALL] = np.asarray(_band(world, xs, jnp.asarray(ys), float(resolution_m), spec))[:rows - r]
    return Orthophoto(image, (x0, y0), resolution_m)


@functools.partial(jax.jit, static_argnames=("resolution_m", "spec"))
def _band(world: World, xs: jax.Array, ys: jax.Array, resolution_m: float, spec: RenderSpec) -> jax.Array:
    """Rows ys x columns xs of the ground from above (jitted once per world kind and photo width)."""
    return render_ground(world, jnp.stack(jnp.meshgrid(xs, ys), -1), resolution_m, spec)


def site_cost_fn(world: World, patch: PatchSpec, cost_fn, params, spec: RenderSpec = RenderSpec()):
    """A route grid's pricing (`sim.eval.route.route_grid`): cost(mask, centres) -> the cost model's
    `cost_fn(params, patches)` of the patch around each centre of an orthophoto of `world` at the
    patch's resolution (rendered when the grid asks)."""

    def cost(mask: np.ndarray, centres: np.ndarray) -> np.ndarray:
        photo = render_orthophoto(world, patch.resolution_m / patch.supersample, spec)
        return cost_map(photo, centres, mask, patch, cost_fn, params)

    return cost
