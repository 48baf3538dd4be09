"""The global route (occupancy grid, no terrain annotation) and the carrot follower's progress."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from skimage.graph import MCP_Geometric

from sim.config import load_experiment_config
from sim.eval.episode import guide_progress
from sim.eval.evaluation import eval_world, extended_task
from sim.eval.route import (
    RouteConfig,
    free_cells,
    graph_of,
    grid_graph_edges,
    occupancy_route,
    route_grid,
    shortest_chain,
    shortest_route,
)
from sim.world.worlds import edge_distance_m, make_world, obstacle_distance, world_bounds
from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.geometry import polyline_length

CONFIG = RouteConfig(cell_m=0.5, clearance_m=0.5, spacing_m=0.25)


@pytest.fixture(scope="module")
def park():
    return make_world("park", seed=2, size_m=30.0, max_obstacles=32, texture_px=16)


def test_route_keeps_clear_of_obstacles_and_visits_the_goals_in_order(park):
    mask, centres = free_cells(park, CONFIG)
    free = centres[mask]
    rng = np.random.default_rng(0)
    start, a, b = free[rng.choice(len(free), 3, replace=False)]
    route = occupancy_route(park, start, [a, b], CONFIG)
    np.testing.assert_allclose(route[0], start)
    np.testing.assert_allclose(route[-1], b)
    assert np.min(np.linalg.norm(route - a, axis=1)) < 1e-6  # through the first goal
    assert np.argmin(np.linalg.norm(route - a, axis=1)) < len(route) - 1
    steps = np.linalg.norm(np.diff(route, axis=0), axis=1)
    assert np.all(steps <= CONFIG.spacing_m + 1e-9)
    # Between two free cell centres a step stays within half a diagonal of both.
    clearance = np.asarray(obstacle_distance(park, jnp.asarray(route, jnp.float32)))
    assert clearance.min() >= CONFIG.clearance_m - CONFIG.cell_m * np.sqrt(2) / 2


def test_without_an_edge_clearance_a_route_runs_along_the_edge(park):
    """The premise of the next test: two points by the map's lower edge, routed along it."""
    x0, _, x1, _ = world_bounds(park)
    mask, centres = free_cells(park, CONFIG)
    row = np.flatnonzero(mask[0])  # free cells of the lowest row (centres a quarter metre from the edge)
    a, b = centres[0, row[0]], centres[0, row[-1]]
    assert b[0] - a[0] > 0.6 * (x1 - x0)  # a long way along the edge
    route = occupancy_route(park, a, [b], CONFIG)
    assert np.median(edge_distance_m(park, route)) < 0.5


@settings(max_examples=12, deadline=None)
@given(margin=st.floats(0.5, 3.0), seed=st.integers(0, 2**16))
def test_routes_keep_the_edge_clearance(park, margin, seed):
    """Between free cells, a route keeps edge_clearance_m inside the map's edge, within half a cell
    (a pulled segment may pass along a free cell's outer side)."""
    config = RouteConfig(**{**CONFIG.__dict__, "edge_clearance_m": margin})
    mask, centres = free_cells(park, config)
    assert np.all(edge_distance_m(park, centres[mask]) >= margin)
    free = centres[mask]
    start, goal = free[np.random.default_rng(seed).choice(len(free), 2, replace=False)]
    route = occupancy_route(park, start, [goal], config)
    assert edge_distance_m(park, route).min() >= margin - 0.5 * CONFIG.cell_m - 1e-6


def test_shortest_path_length_matches_skimage(park):
    """Our Dijkstra over the free cells against scikit-image's minimum-cost path (MCP_Geometric, unit cost
    on free cells, impassable elsewhere): the same length between the same cells."""
    mask, centres = free_cells(park, CONFIG)
    cells, adjacency = grid_graph_edges(mask, CONFIG.cell_m)
    nodes = centres[cells[:, 0], cells[:, 1]]
    rng = np.random.default_rng(1)
    mcp = MCP_Geometric(np.where(mask, 1.0, np.inf))
    for _ in range(4):
        i, j = rng.choice(len(nodes), 2, replace=False)
        cumulative, _ = mcp.find_costs([tuple(cells[i])], [tuple(cells[j])])
        expected = cumulative[tuple(cells[j])] * CONFIG.cell_m
        chain = shortest_chain(nodes, adjacency, nodes[i], nodes[j])
        if np.isfinite(expected):  # j reachable from i
            assert chain[0] == i and chain[-1] == j
            assert polyline_length(nodes[chain]) == pytest.approx(expected, rel=1e-9)
            route = shortest_route(nodes, adjacency, nodes[i], nodes[j], spacing_m=0.25)
            assert polyline_length(route) <= polyline_length(nodes[chain]) + 1e-9  # resampling cuts no corner outward


def test_unreachable_goal_routes_to_the_nearest_reachable_cell():
    mask = np.zeros((5, 9), bool)
    mask[:, :3] = True  # the left block
    mask[:, 6:] = True  # the right block, not connected
    cells, adjacency = grid_graph_edges(mask, 1.0)
    nodes = cells[:, ::-1].astype(float)  # (col, row) as xy
    chain = shortest_chain(nodes, adjacency, np.array([0.0, 0.0]), np.array([8.0, 4.0]))
    np.testing.assert_allclose(nodes[chain[-1]], [2.0, 4.0])  # the left block's cell nearest the goal


def test_occupancy_graph_has_no_terrain_in_it(park):
    """The same obstacles with the terrain classes shuffled give the same graph."""
    shuffled = park.replace(class_map=jnp.asarray(np.random.default_rng(0).permutation(
        np.asarray(park.class_map).ravel()).reshape(park.class_map.shape)))
    a, b = graph_of(route_grid(park, CONFIG)), graph_of(route_grid(shuffled, CONFIG))
    np.testing.assert_array_equal(a[0], b[0])
    assert (a[1] != b[1]).nnz == 0


def numpy_guide_progress(guide, xy, progress, behind, ahead):
    """Brute force: every segment that reaches into the window, sampled every 1 mm; the nearest sample."""
    seg = np.linalg.norm(np.diff(guide, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    best, best_s = np.inf, None
    for i in range(len(seg)):
        if s[i + 1] < progress - behind or s[i] > progress + ahead:
            continue
        t = np.linspace(0, 1, int(seg[i] / 1e-3) + 1)
        points = guide[i] + t[:, None] * (guide[i + 1] - guide[i])
        d = np.linalg.norm(points - xy, axis=1)
        if d.min() < best:
            best, best_s = d.min(), s[i] + t[np.argmin(d)] * seg[i]
    return best_s


def test_guide_progress_on_a_loop_stays_near_the_progress_so_far():
    """A 10 m square that closes on its start: at the start the global nearest point is ambiguous
    (s = 0 or 40); the follower, with progress 0, is at the start. Elsewhere it matches brute force."""
    loop = jnp.asarray([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0], [0.0, 0.0]])
    progress = jax.jit(guide_progress, static_argnums=(3, 4))
    assert float(progress(loop, jnp.array([0.0, 0.05]), jnp.float32(0.0), 2.0, 10.0)) == pytest.approx(0.0, abs=1e-5)
    assert float(progress(loop, jnp.array([0.0, 0.05]), jnp.float32(38.0), 2.0, 10.0)) == pytest.approx(
        39.95, abs=1e-4)
    rng = np.random.default_rng(0)
    for _ in range(10):
        xy, p = rng.uniform(-1, 11, 2), rng.uniform(0, 40)
        ours = float(progress(loop, jnp.asarray(xy, jnp.float32), jnp.float32(p), 2.0, 10.0))
        assert ours == pytest.approx(numpy_guide_progress(np.asarray(loop), xy, p, 2.0, 10.0), abs=2e-3)


def test_extended_task_is_a_lap_around_the_park():
    """Goals near the corners in order around the park, the last back at the start; a minimum
    reference length the park cannot give is refused with the field to change."""
    cfg = load_experiment_config("tiny")
    world = eval_world(cfg, "park", 11, size_m=30.0)
    task = extended_task(world, cfg, 4)
    np.testing.assert_allclose(task.goals[-1], task.start[:2], atol=1e-5)  # one lap
    centre = np.array([15.0, 15.0])
    angles = np.unwrap(np.arctan2(*(np.vstack([task.start[:2], task.goals]) - centre).T[::-1]))
    assert np.all(np.diff(angles) > 0) or np.all(np.diff(angles) < 0)  # around the park, one way
    assert abs(angles[-1] - angles[0]) == pytest.approx(2 * np.pi, abs=0.3)
    assert polyline_length(task.reference) > 4 * 0.8 * 30.0 * 0.9
    with pytest.raises(VrlpapError, match="extended_world_size_m"):
        extended_task(world, cfg, 4, min_reference_m=440.0)
