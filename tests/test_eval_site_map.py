"""The site map (an orthophoto of the ground, scored by a planner's own cost) and the routes over it:
the rendered orthophoto is what the camera sees of the same ground (`project_patch` of a rendered
frame), its patches are OpenCV's bilinear remap of the image, the cost map is the cost of each
cell's patch, weighted routes match scikit-image's minimum-cost path, and string pulling never
makes a route dearer or takes it off the free cells."""

from __future__ import annotations

import dataclasses
import itertools
import warnings
from unittest import mock

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage
from skimage.graph import MCP_Geometric

from sim.demos.demonstrator import path_cost
from sim.eval.route import (
    PULL_STEP,
    RouteConfig,
    free_cells,
    graph_of,
    occupancy_router,
    route_grid,
    shortest_chain,
)
from sim.eval.site_map import render_orthophoto
from sim.world import render as rd
from sim.world import worlds as wl
from vrlpap_jax import site_map
from vrlpap_jax.camera import jackal_calibration, scaled_calibration
from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.geometry import points_every, polyline_length
from vrlpap_jax.projection import PatchSpec, patch_offsets, project_patch
from vrlpap_jax.site_map import Orthophoto, cost_map, median_filtered, orthophoto_patches

PATCH = PatchSpec(size_px=16, resolution_m=0.025)  # the default robot's patch
CONFIG = RouteConfig(cell_m=0.5, clearance_m=0.5, spacing_m=0.25, terrain_weight=4.0)


@pytest.fixture(scope="module")
def campus():
    world = wl.make_world("campus", seed=4, size_m=16.0, max_obstacles=4)
    # No canopies: a camera frame and an orthophoto then see the same unoccluded ground.
    return world.replace(obstacle_kind=jnp.zeros_like(world.obstacle_kind),
                         canopy_radius=jnp.zeros_like(world.canopy_radius))


@pytest.fixture(scope="module")
def photo(campus):
    return render_orthophoto(campus, PATCH.resolution_m)


def patches_of(photo: Orthophoto, centres) -> np.ndarray:
    return np.asarray(orthophoto_patches(jnp.asarray(photo.image), jnp.asarray(photo.origin_m, jnp.float32),
                                         photo.resolution_m, jnp.asarray(centres, jnp.float32), PATCH))


def test_orthophoto_covers_the_world_at_its_resolution(campus, photo):
    x0, y0, x1, y1 = wl.world_bounds(campus)
    assert photo.image.shape == (round((y1 - y0) / PATCH.resolution_m), round((x1 - x0) / PATCH.resolution_m), 3)
    assert photo.origin_m == (x0, y0)


def test_orthophoto_patch_is_what_the_camera_sees_of_that_ground(campus, photo):
    cal = scaled_calibration(jackal_calibration(), 0.25)  # 320 x 180, the default camera
    camera = cal.camera()
    pose = jnp.array([4.0, 5.0, 0.0])
    frame = rd.render_camera(camera, cal.base_from_camera, campus, pose, None, rd.RenderSpec())
    ahead = jnp.array([[5.0 + dx, 5.0 + dy] for dx in (0.0, 0.4, 0.8) for dy in (-0.4, 0.0, 0.4)])
    top_down = patches_of(photo, ahead).astype(np.float64)
    seen = []
    for xy in np.asarray(ahead):
        patch, validity = project_patch(camera, frame, pose, jnp.array([xy[0], xy[1], 0.0]), PATCH)
        assert float(validity) == 1.0
        seen.append(np.asarray(patch, np.float64))
    seen = np.stack(seen)
    same = np.abs(top_down - seen).mean(axis=(1, 2, 3))
    other = np.abs(top_down - np.roll(seen, 1, axis=0)).mean(axis=(1, 2, 3))  # each against another place
    corr = np.corrcoef(top_down.ravel(), seen.ravel())[0, 1]
    assert corr > 0.9 and np.median(same) < 8.0, (corr, same)
    assert np.all(same < other), (same, other)


@settings(max_examples=20, deadline=None)
@given(st.lists(st.tuples(st.floats(0.3, 15.7), st.floats(0.3, 15.7)), min_size=1, max_size=6))
def test_orthophoto_patches_are_opencvs_bilinear_remap(photo, centres):
    """Each patch against cv2.remap of the image (INTER_LINEAR, edges replicated) at the patch's
    sample points: the same pixels to rounding."""
    ours = patches_of(photo, np.asarray(centres)).astype(int)
    for patch, centre in zip(ours, centres, strict=True):
        xy = np.asarray(centre, np.float32) + patch_offsets(PATCH)
        map_x = ((xy[..., 0] - photo.origin_m[0]) / photo.resolution_m - 0.5).astype(np.float32)
        map_y = ((xy[..., 1] - photo.origin_m[1]) / photo.resolution_m - 0.5).astype(np.float32)
        reference = cv2.remap(photo.image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        assert np.abs(patch - reference.astype(int)).max() <= 1


def test_cost_map_is_the_cost_of_each_cells_patch(campus, photo):
    mask, centres = free_cells(campus, CONFIG)

    def mean_red(params, patches):  # any function of the patch pixels will do
        return params * patches[..., 0].astype(jnp.float32).mean(axis=(1, 2))

    grid = cost_map(photo, centres, mask, PATCH, mean_red, jnp.float32(0.5))
    pick = np.argwhere(mask)[:: max(1, mask.sum() // 7)]
    expected = 0.5 * patches_of(photo, centres[pick[:, 0], pick[:, 1]]).astype(np.float64)[..., 0].mean(axis=(1, 2))
    np.testing.assert_allclose(grid[pick[:, 0], pick[:, 1]], expected, rtol=1e-5)
    assert np.all(grid[~mask] == 0.0)


def test_bad_orthophoto_and_centres_are_refused(photo):
    with pytest.raises(VrlpapError, match="expected \\(H, W, 3\\)"):
        Orthophoto(np.zeros((8, 8), np.uint8), (0.0, 0.0), 0.025)
    with pytest.raises(VrlpapError, match="resolution_m"):
        Orthophoto(np.zeros((8, 8, 3), np.uint8), (0.0, 0.0), 0.0)
    with pytest.raises(VrlpapError, match="centres"):
        cost_map(photo, np.zeros((4, 4)), np.ones((4, 4), bool), PATCH, lambda p, x: x[:, 0, 0, 0], None)


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 24), st.integers(1, 24), st.sampled_from([1, 3, 5]), st.floats(0.0, 1.0),
       st.integers(0, 2**31 - 1))
def test_median_filter_is_scipys_median_over_the_known_cells(rows, cols, size, known_share, seed):
    rng = np.random.default_rng(seed)
    costs = rng.gamma(2.0, 1.0, (rows, cols)).astype(np.float32)
    known = rng.random((rows, cols)) < known_share
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN windows of unknown cells
        reference = ndimage.generic_filter(np.where(known, costs, np.nan), np.nanmedian, size=size,
                                           mode="constant", cval=np.nan)
    out = median_filtered(costs, known, size)
    np.testing.assert_allclose(out[known], reference[known], rtol=1e-6)
    np.testing.assert_array_equal(out[~known], costs[~known])
    with mock.patch.object(site_map, "MEDIAN_ROWS", 4):  # a large site's bands, at test size
        np.testing.assert_array_equal(median_filtered(costs, known, size), out)


def test_median_filter_removes_scatter_and_keeps_a_class_edge():
    """A lone cheap cell inside dear ground is gone, and the straight edge between the two classes stays
    where it was, to the cell (a 3x3 blur would move both sides' costs towards each other)."""
    costs = np.where(np.arange(12)[None, :] < 5, 0.5, 2.0) * np.ones((10, 1))
    costs[4, 8] = 0.1  # scatter: a patch of dear ground scored cheap
    known = np.ones(costs.shape, bool)
    known[7, 2] = False  # an obstacle's cell: neither filtered nor counted
    out = median_filtered(costs, known, 3)
    expected = np.where(np.arange(12)[None, :] < 5, 0.5, 2.0) * np.ones((10, 1))
    expected[7, 2] = costs[7, 2]
    np.testing.assert_array_equal(out, expected)
    np.testing.assert_array_equal(median_filtered(costs, known, 1), costs)
    with pytest.raises(VrlpapError, match="odd"):
        median_filtered(costs, known, 2)
    with pytest.raises(VrlpapError, match="shape"):
        median_filtered(costs, known[:3], 3)


def test_route_grid_prices_the_median_filtered_cost(campus):
    config = RouteConfig(**{**CONFIG.__dict__, "cost_median_cells": 3})
    mask, centres = free_cells(campus, config)
    noisy = striped_cost(mask, centres) + np.random.default_rng(5).random(mask.shape)
    grid = route_grid(campus, config, lambda m, c: noisy)
    expected = 1.0 + CONFIG.terrain_weight * median_filtered(noisy, mask, 3)
    np.testing.assert_allclose(grid.cost[mask], expected[mask])


@pytest.mark.parametrize("site_cell_m", [0.25, 1.0])
def test_site_cells_size_the_priced_grid_only(campus, site_cell_m):
    """site_cell_m sizes the grid a planner's cost prices (its cost asked at those cells' centres); the
    terrain-free grid, with no cost or weight 0, keeps cell_m."""
    config = RouteConfig(**{**CONFIG.__dict__, "site_cell_m": site_cell_m})
    asked = []

    def cost(mask, centres):
        asked.append(centres)
        return striped_cost(mask, centres)

    priced = route_grid(campus, config, cost)
    mask, centres = free_cells(campus, config, site_cell_m)
    assert priced.cell_m == site_cell_m and priced.shape == mask.shape
    np.testing.assert_array_equal(asked[0], centres)
    np.testing.assert_array_equal(priced.forbidden, ~mask)
    np.testing.assert_allclose(priced.centres(), centres)
    coarse = free_cells(campus, CONFIG)[0]
    for terrain_free in (route_grid(campus, config), route_grid(campus, dataclasses.replace(config, terrain_weight=0.0),
                                                                 cost)):
        assert terrain_free.cell_m == CONFIG.cell_m and terrain_free.shape == coarse.shape
        assert np.all(terrain_free.cost[~terrain_free.forbidden] == 1.0)
    assert len(asked) == 1  # weight 0 never asks for the cost


def striped_cost(mask: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """A cheap band through the middle of the map, dear ground elsewhere (stands for a planner's cost)."""
    y = centres[..., 1]
    return np.where(np.abs(y - np.median(y)) < 1.0, 0.0, 2.0)


@pytest.mark.parametrize("site_cell_m", [0.5, 0.25])
def test_weighted_route_cost_matches_skimage(campus, site_cell_m):
    """Our Dijkstra over the cost-weighted free cells against scikit-image's MCP_Geometric (cost per
    cell = cost per metre, edge = length x the mean of its cells): the same cost between the same cells."""
    grid = route_grid(campus, dataclasses.replace(CONFIG, site_cell_m=site_cell_m), striped_cost)
    nodes, adjacency = graph_of(grid)
    cells = np.stack(np.unravel_index(np.flatnonzero(~grid.forbidden), grid.shape), -1)
    mcp = MCP_Geometric(np.where(grid.forbidden, np.inf, grid.cost))
    rng = np.random.default_rng(3)
    for _ in range(4):
        i, j = rng.choice(len(nodes), 2, replace=False)
        chain = shortest_chain(nodes, adjacency, nodes[i], nodes[j])
        ours = sum(adjacency[a, b] for a, b in itertools.pairwise(chain))
        cumulative, _ = mcp.find_costs([tuple(cells[i])], [tuple(cells[j])])
        assert ours == pytest.approx(cumulative[tuple(cells[j])] * site_cell_m, rel=1e-9)


@settings(max_examples=12, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_string_pulled_route_stays_free_and_is_never_dearer(campus, seed):
    grid = route_grid(campus, CONFIG, striped_cost)
    nodes, adjacency = graph_of(grid)
    rng = np.random.default_rng(seed)
    a, b = nodes[rng.choice(len(nodes), 2, replace=False)]
    route = occupancy_router(campus, CONFIG, striped_cost)(a, b)
    raw = np.vstack([a, nodes[shortest_chain(nodes, adjacency, a, b)], b])
    np.testing.assert_allclose(route[[0, -1]], [a, b])
    assert not grid.forbidden_at(route).any()
    # String pulling prices a shortcut by samples every PULL_STEP cells, so where it crosses from one
    # cost to another it may misplace the edge by up to one sample: no dearer than the grid chain up
    # to that, at each cost edge the route crosses (both measured every 1 cm).
    fine = 0.01
    jumps = np.abs(np.diff(grid.cost_at(points_every(route, fine / 2))))
    slack = float(np.sum(jumps)) * (PULL_STEP * CONFIG.cell_m + 2 * fine)
    assert path_cost(grid, route, fine) <= path_cost(grid, raw, fine) + slack + 1e-9
    assert polyline_length(route) <= polyline_length(raw) + 1e-6


def test_route_keeps_to_the_cheap_band(campus):
    """Across the map, the weighted route runs along the cheap band; the terrain-free one goes straight."""
    mask, centres = free_cells(campus, CONFIG)
    free = centres[mask]
    y_mid = np.median(centres[..., 1])
    a = free[np.argmin(np.linalg.norm(free - [1.5, y_mid + 5.0], axis=1))]
    b = free[np.argmin(np.linalg.norm(free - [14.5, y_mid + 5.0], axis=1))]
    weighted = occupancy_router(campus, CONFIG, striped_cost)(a, b)
    free_route = occupancy_router(campus, RouteConfig(**{**CONFIG.__dict__, "terrain_weight": 0.0}), striped_cost)(a, b)
    on_band = np.abs(weighted[:, 1] - y_mid) < 1.0
    assert on_band.mean() > 0.5
    assert np.abs(free_route[:, 1] - y_mid).min() > 1.0


@pytest.mark.parametrize("weight", [0.0, 4.0])
def test_zero_terrain_weight_ignores_the_cost(campus, weight):
    """terrain_weight 0 ignores the planner's cost: the same route with or without it."""
    config = RouteConfig(**{**CONFIG.__dict__, "terrain_weight": weight})
    a, b = np.array([2.0, 2.0]), np.array([14.0, 13.0])
    with_cost = occupancy_router(campus, config, striped_cost)(a, b)
    without = occupancy_router(campus, config)(a, b)
    assert (weight == 0.0) == (with_cost.shape == without.shape and np.allclose(with_cost, without))
