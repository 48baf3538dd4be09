"""The global route of the evaluation: what a robot's navigation stack hands its local planner.

Three planners (VRL-PAP, pure geometric, segmentation) get a route over a coarse occupancy grid
of the world's obstacles, with no terrain annotation: cells of `RouteConfig.cell_m` whose centre
is at least `clearance_m` from every obstacle footprint, joined to their 8 neighbours by edges as
long as the step, and the shortest path between the free cells nearest the start and each goal
(`scipy.sparse.csgraph.dijkstra`), string-pulled (`occupancy_router`). With `terrain_weight` > 0
a planner that scores ground patches weighs each edge by its own cost of the site map as well
(`sim.eval.site_map`): a metre costs 1 + terrain_weight x the cell's cost, so its route keeps to
the ground it learned is cheap; its grid has cells of `site_cell_m` (finer cells follow a trail a
coarse one averages with the ground beside it).
The annotated geometric baseline keeps its annotated graph
(`sim.eval.baselines.navigation_graph`). All four follow their route with the same carrot
(`sim.eval.episode`, `EpisodeInputs.guide` and `carrot_m`): the local planner's goal is the route
point `carrot_m` ahead of the robot's progress along it, or the goal itself once it is closer.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable, Sequence

import jax.numpy as jnp
import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import dijkstra

from sim.world.worlds import World, edge_distance_m, obstacle_distance, world_bounds
from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.geometry import points_every
from vrlpap_jax.site_map import median_filtered
from vrlpap_jax.validate import above, at_least, checked, odd_at_least

# String pulling samples a shortcut's cost this often (x cell side): coarse cells need fine samples
# where a shortcut crosses from cheap to dear ground.
PULL_STEP = 0.125

# 8-neighbour offsets (row, col) that, with their mirror images, give every edge of a grid once.
HALF_NEIGHBOURHOOD = ((0, 1), (1, 0), (1, 1), (1, -1))


@checked(above(0, "cell_m", "site_cell_m", "spacing_m"),
         at_least(0.0, "clearance_m", "edge_clearance_m", "terrain_weight"), odd_at_least(1, "cost_median_cells"))
@dataclasses.dataclass(frozen=True)
class RouteConfig:
    """The occupancy route of VRL-PAP, pure geometric and segmentation (no terrain annotation)."""

    cell_m: float = 0.5  # coarse grid cell side (the obstacles are trees and benches, >= 0.25 m across)
    clearance_m: float = 0.5  # free cells: centre this far from every footprint (robot half-length + margin)
    # ... and this far inside the map's edge: the site map ends there, and the local planner, which
    # sees obstacles but no edge, must not be led along it (off the map is unsafe to the operator).
    edge_clearance_m: float = 0.0
    spacing_m: float = 0.5  # spacing of the route's points (what the carrot slides along)
    # A planner with a terrain cost routes over its own cost of the site map (sim.eval.site_map): a
    # metre costs 1 + terrain_weight x the cell's cost. 0: every planner gets the terrain-free route.
    # 2: chosen on the validation worlds (docs/evaluation.md, "The reference crosses open ground straight").
    terrain_weight: float = 2.0
    # The planner's site cost is median-filtered over each free cell's k x k free neighbourhood first
    # (`vrlpap_jax.site_map.median_filtered`): one patch's cost scatters within a class. 1: off.
    cost_median_cells: int = 1
    # The cell side of a grid priced by a planner's site cost (the terrain-free grid's is cell_m): the
    # site map scores one patch per cell, and a trail one coarse cell wide averages with the ground beside it.
    site_cell_m: float = 0.5

    def grid_cell_m(self, priced: bool) -> float:
        """The cell side of the route grid: site_cell_m where a terrain cost prices it, else cell_m."""
        return self.site_cell_m if priced else self.cell_m


def grid_graph_edges(mask: np.ndarray, cell_m: float,
                     per_metre: np.ndarray | None = None) -> tuple[np.ndarray, csr_matrix]:
    """Graph of the True cells of mask (rows, cols): (cell (V, 2) row, col per node, symmetric
    adjacency (V, V) with each 8-neighbour edge weighted by its length in metres, times the mean of
    its two cells' `per_metre` (rows, cols) where given)."""
    r, c = np.nonzero(mask)
    index = -np.ones(mask.shape, int)
    index[r, c] = np.arange(len(r))
    src, dst, w = [], [], []
    for dr, dc in HALF_NEIGHBOURHOOD:
        rr, cc = r + dr, c + dc
        ok = (rr >= 0) & (rr < mask.shape[0]) & (cc >= 0) & (cc < mask.shape[1])
        j = np.full(len(r), -1)
        j[ok] = index[rr[ok], cc[ok]]
        keep = j >= 0
        src.append(np.arange(len(r))[keep])
        dst.append(j[keep])
        length = np.full(keep.sum(), np.hypot(dr, dc) * cell_m)
        if per_metre is not None:
            length = length * 0.5 * (per_metre[r[keep], c[keep]] + per_metre[rr[keep], cc[keep]])
        w.append(length)
    src, dst, w = np.concatenate(src), np.concatenate(dst), np.concatenate(w)
    adjacency = coo_matrix((np.concatenate([w, w]), (np.concatenate([src, dst]), np.concatenate([dst, src]))),
                           shape=(len(r), len(r))).tocsr()
    return np.stack([r, c], -1), adjacency


def free_cells(world: World, config: RouteConfig, cell_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(mask (rows, cols) bool of cells (of cell_m, default config.cell_m) clear of every obstacle by
    clearance_m and edge_clearance_m inside the map's edge, centres (rows, cols, 2))."""
    cell_m = config.cell_m if cell_m is None else cell_m
    x0, y0, x1, y1 = world_bounds(world)
    xs = np.arange(x0 + 0.5 * cell_m, x1, cell_m)
    ys = np.arange(y0 + 0.5 * cell_m, y1, cell_m)
    centres = np.stack(np.meshgrid(xs, ys), -1)
    clear = np.asarray(obstacle_distance(world, jnp.asarray(centres, jnp.float32))) >= config.clearance_m
    return clear & (edge_distance_m(world, centres) >= config.edge_clearance_m), centres


def route_grid(world: World, config: RouteConfig = RouteConfig(),
               terrain_cost: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None):
    """The occupancy grid as a `sim.demos.demonstrator.CostGrid`: cost per metre 1 (+ terrain_weight x
    the planner's own cost of the cell, `terrain_cost(mask, centres)` -> (rows, cols), median-filtered
    over `cost_median_cells`, where given and `config.terrain_weight` > 0, on cells of site_cell_m) on
    the free cells, forbidden elsewhere."""
    from sim.demos.demonstrator import CostGrid  # here, not above: sim.config imports this module

    priced = terrain_cost is not None and config.terrain_weight > 0
    cell_m = config.grid_cell_m(priced)
    mask, centres = free_cells(world, config, cell_m)
    per_metre = np.ones(mask.shape)
    if priced:
        cost = median_filtered(terrain_cost(mask, centres), mask, config.cost_median_cells)
        per_metre = per_metre + config.terrain_weight * cost.astype(np.float64)
    zeros = np.zeros(mask.shape)
    return CostGrid(per_metre, ~mask, centres[0, 0] - 0.5 * cell_m, cell_m, zeros.astype(bool), zeros)


def graph_of(grid) -> tuple[np.ndarray, csr_matrix]:
    """(nodes (V, 2) world xy of a `route_grid`'s free cells, adjacency (V, V)): the navigation graph,
    each edge its length x the mean cost per metre of its two cells."""
    cells, adjacency = grid_graph_edges(~grid.forbidden, grid.cell_m, grid.cost)
    return grid.centres()[cells[:, 0], cells[:, 1]], adjacency


def occupancy_router(world: World, config: RouteConfig = RouteConfig(),
                     terrain_cost: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                     ) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """route(a, b) -> (W, 2): the cheapest path over the occupancy graph from a to b, string-pulled over
    its grid (`sim.demos.demonstrator.string_pull`: straight wherever a segment crosses only free cells
    and costs no more, as a global planner smooths its grid path), points `spacing_m` apart."""
    from sim.demos.demonstrator import string_pull

    grid = route_grid(world, config, terrain_cost)
    nodes, adjacency = graph_of(grid)

    def route(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        a, b = np.asarray(a, float), np.asarray(b, float)
        chain = shortest_chain(nodes, adjacency, a, b)
        return points_every(string_pull(np.vstack([a, nodes[chain], b]), grid, step_m=PULL_STEP * grid.cell_m,
                                        fine_path=True),
                            config.spacing_m)

    return route


def shortest_chain(nodes: np.ndarray, adjacency: csr_matrix, start_xy: np.ndarray, goal_xy: np.ndarray) -> np.ndarray:
    """(K,) node indices of the shortest path from the node nearest start to the node nearest the goal
    among those reachable from it (a goal cut off from the start is approached as near as the graph goes)."""
    if len(nodes) == 0:
        raise VrlpapError("route: the occupancy grid has no free cell (eval.route.clearance_m too large?)")
    a = int(np.argmin(np.linalg.norm(nodes - start_xy, axis=1)))
    distance, predecessors = dijkstra(adjacency, indices=a, return_predecessors=True)
    reachable = np.flatnonzero(np.isfinite(distance))
    b = int(reachable[np.argmin(np.linalg.norm(nodes[reachable] - goal_xy, axis=1))])
    chain = [b]
    while chain[-1] != a:
        chain.append(int(predecessors[chain[-1]]))
    return np.asarray(chain[::-1])


def shortest_route(nodes: np.ndarray, adjacency: csr_matrix, start_xy: np.ndarray, goal_xy: np.ndarray,
                   spacing_m: float) -> np.ndarray:
    """(W, 2) route: start, the nodes of `shortest_chain`, then the goal; points `spacing_m` apart."""
    start_xy, goal_xy = np.asarray(start_xy, float), np.asarray(goal_xy, float)
    chain = shortest_chain(nodes, adjacency, start_xy, goal_xy)
    return points_every(np.vstack([start_xy, nodes[chain], goal_xy]), spacing_m)


def route_through(route: Callable[[np.ndarray, np.ndarray], np.ndarray], start_xy: np.ndarray,
                  goals: Sequence[np.ndarray]) -> np.ndarray:
    """(W, 2) one route from start through every goal in order: route(a, b) for each leg, joined."""
    stops = [np.asarray(start_xy, float)] + [np.asarray(g, float) for g in goals]
    return joined([route(a, b) for a, b in itertools.pairwise(stops)])


def joined(legs: Sequence[np.ndarray]) -> np.ndarray:
    """(W, 2) consecutive legs (each starting where the last ended) as one polyline."""
    return np.concatenate([legs[0]] + [leg[1:] for leg in legs[1:]])


def occupancy_route(world: World, start_xy: np.ndarray, goals: Sequence[np.ndarray],
                    config: RouteConfig = RouteConfig()) -> np.ndarray:
    """(W, 2) the unannotated route from start through the goals (one graph built for all legs)."""
    return route_through(occupancy_router(world, config), start_xy, goals)
