"""Terrain worlds and textures: class names, determinism, lookups against NumPy, batching,
start/goal pairs, pictures, texture folders (with the real photos in ../shared) and errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.world import textures as tex
from sim.world import worlds as wl
from vrlpap_jax.errors import VrlpapError

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
PATCHES = SHARED / "data" / "terrain_patches"

COST_TOL = 1e-6  # float32 blend of two costs
SDF_TOL = 1e-4  # metres: float32 signed distances vs the float64 reference


@pytest.fixture(scope="module")
def worlds():
    return {name: wl.make_world(name, seed=3) for name in wl.WORLD_NAMES}


@pytest.fixture(scope="module")
def campus(worlds):
    return worlds["campus"]


@pytest.fixture(scope="module")
def park(worlds):
    return worlds["park"]


# --------------------------------------------------------------------------- names and layout


def present(world, name):
    return np.any(np.asarray(world.class_map) == world.class_id(name))


def test_class_names_are_the_interface(worlds):
    campus_required = {"pavers", "concrete", "brick", "grass", "mulch", "flowers", "shrubs", "dirt"}
    assert campus_required <= set(worlds["campus"].class_names)
    assert {"dirt", "grass", "mulch"} <= set(worlds["park"].class_names)
    for name in ("campus", "park"):
        assert "novel" not in worlds[name].class_names
        novel = worlds[f"{name}-novel"]
        assert novel.class_names == (*worlds[name].class_names, "novel")
        assert present(novel, "novel"), f"{name}-novel has no novel cells"
    for c in campus_required:
        assert present(worlds["campus"], c), f"campus has no {c} cells"
    for c in ("dirt", "grass", "mulch"):
        assert present(worlds["park"], c)


@pytest.mark.parametrize("base", ["campus", "park"])
def test_novel_variant_is_the_base_world_plus_novel_terrain(base):
    a, b = wl.make_world(base, seed=4, texture_px=16), wl.make_world(f"{base}-novel", seed=4, texture_px=16)
    cm_a, cm_b = np.asarray(a.class_map), np.asarray(b.class_map)
    novel = cm_b == b.class_id("novel")
    assert novel.sum() > 1000
    np.testing.assert_array_equal(cm_a[~novel], cm_b[~novel])
    np.testing.assert_array_equal(np.asarray(a.sun_dir), np.asarray(b.sun_dir))
    kept = {tuple(np.round(xy, 4)) for xy in np.asarray(b.obstacle_xy)[np.asarray(b.obstacle_kind) != wl.EMPTY]}
    base_xy = {tuple(np.round(xy, 4)) for xy in np.asarray(a.obstacle_xy)[np.asarray(a.obstacle_kind) != wl.EMPTY]}
    assert kept <= base_xy and len(kept) >= len(base_xy) - 5


@pytest.mark.parametrize("seed", [0, 1, 5])
def test_every_campus_seed_has_all_sidewalk_materials_and_novel(seed):
    w = wl.make_world("campus-novel", seed=seed, texture_px=16)
    for c in ("pavers", "concrete", "brick", "dirt", "shrubs", "flowers", "novel"):
        assert present(w, c), f"seed {seed}: no {c}"


@pytest.mark.parametrize("material", ["pavers", "concrete", "brick"])
def test_a_fork_has_two_equal_branches_and_the_demonstrator_takes_the_cheaper(material):
    from sim.demos.demonstrator import CostGrid, plan_route

    names = wl.world_class_names("campus")
    cid = {c: i for i, c in enumerate(names)}
    grid = wl._Grid(200, 0.1)  # 20 m
    cls = np.full((200, 200), cid["grass"], np.int32)
    path = ((0.0, 10.0), (20.0, 10.0), 2.0, material)
    cls[np.abs(grid.Y - 10.0) < 1.0] = cid[material]
    wl._fork(np.random.default_rng(0), grid, cls, cid, [path], path, (-50.0, -50.0, 1.0),
             ("pavers", "concrete", "brick"))
    flowers = cls == cid["flowers"]
    centre = np.array([grid.X[flowers].mean(), grid.Y[flowers].mean()])
    assert abs(centre[1] - 10.0) < 0.05
    d = np.hypot(grid.X - centre[0], grid.Y - centre[1])
    # The bed: flowers edged with mulch; round it a ring as wide as the path, a half of each material.
    inner = d[~np.isin(cls, [cid["flowers"], cid["mulch"]])].min()
    ring = (d >= inner + 0.1) & (d < inner + 1.9)
    halves = [ring & (grid.Y > 10.05), ring & (grid.Y < 9.95)]
    kinds = [np.unique(cls[h]) for h in halves]
    assert all(len(k) == 1 for k in kinds) and kinds[0] != kinds[1] and cid[material] in np.concatenate(kinds)
    assert abs(halves[0].sum() - halves[1].sum()) <= 0.02 * halves[0].sum()
    # Along the path the hidden costs pick the cheaper branch (its ground, not its length).
    costs = np.array([wl.DEFAULT_COSTS[c] for c in names])[cls] + 1e-3
    cost_grid = CostGrid(costs, np.zeros_like(flowers), np.zeros(2), 0.1, np.zeros_like(flowers), np.zeros(cls.shape))
    route = plan_route(cost_grid, (2.0, 10.0), (18.0, 10.0))
    r, c = cost_grid.cell_of(route.points)
    taken = [halves[i][r, c].sum() for i in range(2)]
    cheaper = int(wl.DEFAULT_COSTS[names[kinds[1][0]]] < wl.DEFAULT_COSTS[names[kinds[0][0]]])
    assert taken[cheaper] > 20 and taken[1 - cheaper] == 0


def test_a_planting_strip_has_drivable_gaps_that_the_demonstrator_takes_past_the_flowers():
    from scipy import ndimage

    from sim.demos.demonstrator import CostGrid, metres_on, plan_route

    names = wl.world_class_names("campus")
    cid = {c: i for i, c in enumerate(names)}
    grid = wl._Grid(300, 0.1)  # 30 m
    cls = np.full((300, 300), cid["grass"], np.int32)
    path = ((0.0, 15.0), (30.0, 15.0), 2.0, "pavers")
    cls[np.abs(grid.Y - 15.0) < 1.0] = cid["pavers"]
    before = cls.copy()
    wl._planting_strip(np.random.default_rng(0), grid, cls, cid, [path], [cid["grass"], cid["pavers"]])
    changed = cls != before
    assert set(np.unique(cls[changed])) == {cid["mulch"], cid["flowers"]} and np.all(before[changed] == cid["grass"])
    offset = np.abs(grid.Y[changed] - 15.0)
    assert offset.min() >= 1.3 - 0.05 and offset.max() <= 1.3 + 2.0 + 0.05  # past a 0.3 m verge, on one side
    assert len(np.unique(np.sign(grid.Y[changed] - 15.0))) == 1
    flowers = cls == cid["flowers"]
    assert not np.any(ndimage.binary_dilation(flowers) & (cls == cid["grass"]))  # edged with mulch
    # From the lawn straight towards the path through the first cluster, 0.75 m from its end at the
    # gap: the person crosses the strip's mulch at the gap, never the flowers, and does not go
    # round the strip's end.
    side = np.sign(grid.Y[changed][0] - 15.0)
    labels, count = ndimage.label(flowers)
    assert count >= 2
    first = min(range(1, count + 1), key=lambda k: grid.X[labels == k].mean())
    x = grid.X[labels == first].max() - 0.75
    start, goal = np.array([x, 15.0 + side * (offset.max() + 2.0)]), np.array([x, 15.0])
    costs = np.array([wl.DEFAULT_COSTS[c] for c in names])[cls] + 1e-3
    grown = ndimage.distance_transform_edt(~flowers) * 0.1 < 0.385 + 0.05  # as cost_grid grows unsafe ground
    cost_grid = CostGrid(costs, grown, np.zeros(2), 0.1, flowers, np.full(cls.shape, 9.0))
    assert metres_on(cost_grid, flowers, np.stack([start, goal])) > 0.5
    route = plan_route(cost_grid, start, goal)
    assert metres_on(cost_grid, flowers, route.points) == 0.0
    assert metres_on(cost_grid, cls == cid["mulch"], route.points) > 1.0


def test_forks_change_only_worlds_that_ask_for_them():
    plain = np.asarray(wl.make_world("campus", seed=5).class_map)
    assert np.array_equal(np.asarray(wl.make_world("campus", seed=5, forks=0).class_map), plain)
    forked = wl.make_world("campus", seed=5, forks=2)
    flowers = forked.class_id("flowers")
    assert (np.asarray(forked.class_map) == flowers).sum() > (plain == flowers).sum()
    assert np.array_equal(np.asarray(wl.make_world("park", seed=5, forks=2).class_map),
                          np.asarray(wl.make_world("park", seed=5).class_map))
    striped = wl.make_world("campus", seed=5, planting_strips=2)
    assert (np.asarray(striped.class_map) == flowers).sum() > (plain == flowers).sum()
    with pytest.raises(VrlpapError, match="forks"):
        wl.make_world("campus", forks=-1)
    with pytest.raises(VrlpapError, match="planting_strips"):
        wl.make_world("campus", planting_strips=-1)


def test_forks_and_strips_are_layouts_of_the_demo_worlds_never_of_the_evaluated_site():
    from sim.config import load_experiment_config
    from sim.eval.evaluation import eval_world, labelled_worlds

    def class_maps(forks):
        config = load_experiment_config("tiny", [f"sim.forks={forks}", f"sim.planting_strips={forks}",
                                                 "sim.texture_px=16"])
        worlds = [eval_world(config, kind, seed=5) for kind in ("campus", "park")] + labelled_worlds(config)
        return [np.asarray(w.class_map) for w in worlds]

    for plain, forked in zip(class_maps(0), class_maps(4), strict=True):
        assert np.array_equal(plain, forked)
    # ... while the same config's demo worlds do fork.
    for layout in ({"forks": 4}, {"planting_strips": 4}):
        assert not np.array_equal(np.asarray(wl.make_world("campus", seed=5, texture_px=16, **layout).class_map),
                                  np.asarray(wl.make_world("campus", seed=5, texture_px=16).class_map))


def test_sizes_and_static_fields(worlds):
    assert wl.world_bounds(worlds["campus"])[2] >= 30.0
    x0, y0, x1, y1 = wl.world_bounds(worlds["park"])
    assert (x1 - x0) >= 60.0 and (y1 - y0) >= 60.0
    for w in worlds.values():
        assert w.class_map.dtype == jnp.int32 and w.blend_weight.dtype == jnp.float32
        assert w.class_costs.shape == w.unsafe.shape == w.friction.shape == (w.num_classes,)
        assert w.obstacle_xy.shape == (w.max_obstacles, 2)
        assert float(jnp.min(w.blend_weight)) >= 0 and float(jnp.max(w.blend_weight)) <= 0.5
        assert w.texture_mips.shape[0] == w.num_classes


def test_same_seed_same_world_other_seed_other_layout():
    a, b = wl.make_world("park", seed=11, texture_px=16), wl.make_world("park", seed=11, texture_px=16)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    c = wl.make_world("park", seed=12, texture_px=16)
    assert np.mean(np.asarray(a.class_map) != np.asarray(c.class_map)) > 0.05
    assert not np.allclose(np.asarray(a.obstacle_xy), np.asarray(c.obstacle_xy))


def test_park_has_hybrid_grass_dirt_edges(park):
    a, b, w = (np.asarray(x) for x in (park.class_map, park.blend_class, park.blend_weight))
    g, d = park.class_id("grass"), park.class_id("dirt")
    hybrid = (w > 0.05) & (((a == g) & (b == d)) | ((a == d) & (b == g)))
    assert hybrid.sum() > 500, "too few grass/dirt hybrid cells"
    assert np.all(b[w == 0] == a[w == 0]), "pure cells must have blend_class == class_map"


def test_unsafe_and_costs_defaults(campus):
    cost = dict(zip(campus.class_names, np.asarray(campus.class_costs), strict=True))
    assert cost["pavers"] < cost["concrete"] < cost["brick"] < cost["dirt"] < cost["grass"] < cost["mulch"]
    assert cost["flowers"] > 5 * cost["grass"] and cost["shrubs"] > 5 * cost["grass"]
    unsafe = {c for c, u in zip(campus.class_names, np.asarray(campus.unsafe), strict=True) if u}
    assert unsafe == {"flowers", "shrubs"}
    friction = dict(zip(campus.class_names, np.asarray(campus.friction), strict=True))
    assert friction["grass"] < friction["concrete"]


def test_host_point_lookups_match_the_eager_ones_and_compile_once_per_size_class():
    """at_host_points pads the points to a power of two: the jitted lookup gives what the eager one
    does, for any number of points and leading shape, and 100 or 120 points share one compile."""
    w = wl.make_world("campus", seed=0, size_m=20.0, texture_px=16)
    rng = np.random.default_rng(0)
    for shape in [(0, 2), (1, 2), (100, 2), (120, 2), (3, 50, 2)]:
        xy = rng.uniform(-10, 10, shape).astype(np.float32)
        for fn in (wl.cost_at, wl.terrain_at):
            np.testing.assert_array_equal(wl.at_host_points(fn, w, xy), np.asarray(fn(w, jnp.asarray(xy))))
    before = wl._at_points._cache_size()
    wl.at_host_points(wl.cost_at, w, rng.uniform(-10, 10, (110, 2)))  # the bucket of 100 and 120: no compile
    assert wl._at_points._cache_size() == before


def test_cost_overrides_apply():
    w = wl.make_world("park-novel", seed=0, costs={"novel": 0.05, "grass": 4.0}, texture_px=16)
    cost = dict(zip(w.class_names, np.asarray(w.class_costs), strict=True))
    assert cost["novel"] == pytest.approx(0.05) and cost["grass"] == pytest.approx(4.0)
    assert cost["dirt"] == pytest.approx(wl.DEFAULT_COSTS["dirt"])


def test_obstacles_stay_off_sidewalks_and_trails(worlds):
    for name, w in worlds.items():
        kind = np.asarray(w.obstacle_kind)
        assert np.all(np.isin(kind, [wl.EMPTY, wl.CYLINDER, wl.BOX]))
        live = kind != wl.EMPTY
        assert live.sum() >= 10, f"{name}: only {live.sum()} obstacles"
        assert np.all(np.asarray(w.obstacle_xy)[~live] == 0)
        cls = np.asarray(wl.terrain_at(w, w.obstacle_xy))[live]
        banned = [w.class_id(c) for c in ("pavers", "concrete", "brick", "dirt", "novel") if c in w.class_names]
        if name.startswith("park"):
            banned = [w.class_id("dirt")]
        assert not np.any(np.isin(cls, banned)), f"{name}: obstacle centred on a path"


def test_trees_shade_the_ground(campus):
    shade = np.asarray(campus.light_map[..., 0])
    assert 0.01 < np.mean(shade > 0.5) < 0.5
    sidewalk = np.isin(np.asarray(campus.class_map), [campus.class_id(c) for c in ("pavers", "concrete", "brick")])
    assert np.mean(shade[sidewalk] > 0.5) > 0.01, "no shadow falls across the sidewalks"


# --------------------------------------------------------------------------- lookups vs NumPy


def numpy_lookup(world, p):
    """Reference for `blend_at` at one point: the four surrounding cells (by centre) vote with
    their bilinear weights; the winning class's nearest cell answers."""
    rows, cols = world.shape
    u, v = (np.asarray(p, float) - np.asarray(world.origin_m)) / world.cell_m - 0.5
    u0, v0 = int(np.floor(u)), int(np.floor(v))
    fu, fv = min(max(u - u0, 0.0), 1.0), min(max(v - v0, 0.0), 1.0)
    cm = np.asarray(world.class_map)
    votes, nearest = {}, {}
    for dc, dr, w in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)), (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
        r, c = min(max(v0 + dr, 0), rows - 1), min(max(u0 + dc, 0), cols - 1)
        k = int(cm[r, c])
        votes[k] = votes.get(k, 0.0) + w
        if k not in nearest or w > nearest[k][0]:
            nearest[k] = (w, r, c)
    winner = max(votes, key=lambda k: votes[k])
    _, r, c = nearest[winner]
    return r, c, sorted(votes.values())[-2:] if len(votes) > 1 else [0.0, 1.0]


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(-5, 45), st.floats(-5, 45)), min_size=1, max_size=20))
def test_terrain_and_cost_lookup_match_numpy(campus, points):
    xy = np.asarray(points, np.float32)
    cm, bc, bw = (np.asarray(x) for x in (campus.class_map, campus.blend_class, campus.blend_weight))
    costs = np.asarray(campus.class_costs, np.float64)
    got_class = np.asarray(wl.terrain_at(campus, jnp.asarray(xy)))
    got_cost = np.asarray(wl.cost_at(campus, jnp.asarray(xy)))
    for i, p in enumerate(xy):
        r, c, (second, first) = numpy_lookup(campus, p)
        if first - second < 1e-3:
            continue  # a near-tie between two classes may go either way
        assert got_class[i] == cm[r, c]
        expected = (1 - bw[r, c]) * costs[cm[r, c]] + bw[r, c] * costs[bc[r, c]]
        assert got_cost[i] == pytest.approx(expected, abs=COST_TOL)


def test_class_boundaries_are_smooth_not_stepped(campus):
    """Along a diagonal class edge the nearest-cell rule makes 10 cm steps; the vote does not:
    a straight boundary between two cells stays put, and a lone cell shrinks to a diamond."""
    lone = campus.replace(class_map=jnp.zeros_like(campus.class_map).at[50, 50].set(1))
    c = (np.array([50, 50]) + 0.5) * campus.cell_m
    d = np.linspace(-0.49, 0.49, 15) * campus.cell_m
    grid = np.stack(np.meshgrid(d, d), -1).reshape(-1, 2)
    got = np.asarray(wl.terrain_at(lone, jnp.asarray(c + grid, jnp.float32)))
    q = np.abs(grid) / campus.cell_m
    inside = (1 - q[:, 0]) * (1 - q[:, 1]) > 0.5 + 1e-3
    outside = (1 - q[:, 0]) * (1 - q[:, 1]) < 0.5 - 1e-3
    assert np.all(got[inside] == 1) and np.all(got[outside] == 0)
    half = campus.replace(class_map=jnp.zeros_like(campus.class_map).at[:, 50:].set(1))
    x_edge = 50 * campus.cell_m
    xs = jnp.asarray([[x_edge - 0.003, 3.33], [x_edge + 0.003, 3.33]], jnp.float32)
    np.testing.assert_array_equal(np.asarray(wl.terrain_at(half, xs)), [0, 1])


def test_cell_centres_read_their_cell(park):
    rows, cols = park.shape
    r, c = np.mgrid[0:rows:37, 0:cols:41]
    xy = np.asarray(park.origin_m) + (np.stack([c, r], -1) + 0.5) * park.cell_m
    np.testing.assert_array_equal(np.asarray(wl.terrain_at(park, jnp.asarray(xy, jnp.float32))),
                                  np.asarray(park.class_map)[r, c])


def test_unsafe_lookup(campus):
    cm = np.asarray(campus.class_map)
    for name, expected in (("shrubs", True), ("flowers", True), ("concrete", False), ("grass", False)):
        r, c = np.argwhere(cm == campus.class_id(name))[0]
        xy = (np.array([c, r]) + 0.5) * campus.cell_m
        assert bool(wl.is_unsafe_at(campus, jnp.asarray(xy, jnp.float32))) is expected, name
    assert bool(wl.is_unsafe_at(campus, jnp.array([-1.0, 5.0])))  # off the map


def numpy_obstacle_distance(world, p):
    """Independent reference: circles exactly, boxes as the distance to their 4 edges (sign by
    a point-in-polygon test)."""
    best = np.inf
    for k in np.nonzero(np.asarray(world.obstacle_kind) != wl.EMPTY)[0]:
        c = np.asarray(world.obstacle_xy[k], float)
        size = np.asarray(world.obstacle_size[k], float)
        if int(world.obstacle_kind[k]) == wl.CYLINDER:
            d = np.hypot(*(p - c)) - size[0]
        else:
            yaw = float(world.obstacle_yaw[k])
            R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
            corners = (np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * size) @ R.T + c
            edge = min(_segment_dist(p, corners[i], corners[(i + 1) % 4]) for i in range(4))
            cross = [_cross(corners[(i + 1) % 4] - corners[i], p - corners[i]) for i in range(4)]
            d = -edge if all(x >= 0 for x in cross) else edge
        best = min(best, d)
    return best


def _cross(a, b):
    return a[0] * b[1] - a[1] * b[0]


def _segment_dist(p, a, b):
    t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0, 1)
    return np.hypot(*(p - a - t * (b - a)))


@settings(max_examples=25, deadline=None)
@given(st.data())
def test_obstacle_distance_matches_numpy(campus, data):
    kind = np.asarray(campus.obstacle_kind)
    k = data.draw(st.sampled_from(list(np.nonzero(kind != wl.EMPTY)[0])))
    offset = np.array([data.draw(st.floats(-1.5, 1.5)), data.draw(st.floats(-1.5, 1.5))])
    p = np.asarray(campus.obstacle_xy[k], float) + offset
    got = float(wl.obstacle_distance(campus, jnp.asarray(p, jnp.float32)))
    assert got == pytest.approx(numpy_obstacle_distance(campus, p), abs=SDF_TOL)


# --------------------------------------------------------------------------- batching


def test_stack_vmap_and_unstack():
    a = wl.make_world("campus", seed=1, texture_px=16)
    b = wl.make_world("campus", seed=2, texture_px=16)
    xy = jnp.asarray(np.random.default_rng(0).uniform(0, 40, (50, 2)), jnp.float32)
    for share in (False, True):
        batch = wl.stack_worlds([a, b], share_textures=share)
        assert batch.class_map.shape == (2, *a.shape)
        assert batch.texture_mips.ndim == (3 if share else 4)
        axes = wl.world_in_axes(batch)
        got = jax.vmap(wl.cost_at, in_axes=(axes, None))(batch, xy)
        np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(wl.cost_at(a, xy)))
        np.testing.assert_array_equal(np.asarray(got[1]), np.asarray(wl.cost_at(b, xy)))
        back = wl.unstack_world(batch, 1)
        for x, y in zip(jax.tree.leaves(back), jax.tree.leaves(b), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_stack_rejects_mixed_worlds():
    a = wl.make_world("campus", seed=1, texture_px=16)
    with pytest.raises(VrlpapError, match="only worlds of one kind"):
        wl.stack_worlds([a, wl.make_world("campus-novel", seed=1, texture_px=16)])
    with pytest.raises(VrlpapError, match="obstacle slots"):
        wl.stack_worlds([a, wl.make_world("campus", seed=1, texture_px=16, max_obstacles=32)])
    with pytest.raises(VrlpapError, match="other textures"):
        wl.stack_worlds([a, wl.make_world("campus", seed=2, texture_px=16, texture_seed=5)], share_textures=True)


# --------------------------------------------------------------------------- start / goal pairs


def test_start_goal_pairs_cross_costly_terrain(campus):
    pairs = wl.sample_start_goal(campus, seed=0, num=6, min_length_m=8.0)
    assert pairs.shape == (6, 2, 2)
    t = np.linspace(0, 1, 200)[:, None]
    cheap = float(np.min(np.asarray(campus.class_costs)))
    for a, b in pairs:
        assert np.hypot(*(b - a)) >= 8.0 - 1e-4
        line = jnp.asarray(a + t * (b - a), jnp.float32)
        cost = np.asarray(wl.cost_at(campus, line))
        assert cost[0] <= 1.6 * cheap + 1e-6 and cost[-1] <= 1.6 * cheap + 1e-6
        assert cost.mean() > cost[0] + 0.3, "the straight line should cross costlier terrain"
        assert float(jnp.min(wl.obstacle_distance(campus, line))) > 0.5
    again = wl.sample_start_goal(campus, seed=0, num=6, min_length_m=8.0)
    np.testing.assert_array_equal(pairs, again)


def test_start_goal_impossible_request_is_a_clear_error(campus):
    with pytest.raises(VrlpapError, match="start/goal"):
        wl.sample_start_goal(campus, seed=0, num=3, min_length_m=8.0, min_detour_cost=100.0, tries=1024)


# --------------------------------------------------------------------------- pictures


def test_world_image_shows_terrain_and_obstacles(campus):
    img = wl.world_image(campus, px_per_m=10, shadows=False)
    assert img.shape == (400, 400, 3) and img.dtype == np.uint8
    colours = wl.class_colours(campus).astype(int)
    # A pure, obstacle-free cell shows its class colour; north is up.
    cm, bw = np.asarray(campus.class_map), np.asarray(campus.blend_weight)
    r, c = np.argwhere((cm == campus.class_id("concrete")) & (bw == 0))[len(np.argwhere(cm == 1)) // 2]
    assert np.abs(img[campus.shape[0] - 1 - r, c].astype(int) - colours[campus.class_id("concrete")]).max() <= 1
    k = int(np.argmax(np.asarray(campus.obstacle_kind) == wl.CYLINDER))
    px = np.round(wl.world_to_image_px(campus, np.asarray(campus.obstacle_xy[k]), 10)).astype(int)
    np.testing.assert_allclose(img[px[1], px[0]], np.asarray(campus.obstacle_rgb[k]), atol=2)
    legend = wl.legend_image(campus)
    assert legend.shape[0] >= 22 * campus.num_classes


# --------------------------------------------------------------------------- textures


def test_default_textures_tile_and_differ(campus):
    textures = [tex.default_texture(c, 128) for c in wl.CAMPUS_CLASSES + ("mud", "novel")]
    descriptors = []
    for t in textures:
        f = t.astype(float)
        # Seams: the wrap-around step between the last and first column (row) is no larger than
        # the steps between neighbouring columns (rows) inside the texture.
        for axis in (0, 1):
            steps = np.abs(np.diff(f, axis=axis)).mean(axis=(1 - axis, 2))
            seam = np.abs(np.take(f, 0, axis) - np.take(f, -1, axis)).mean()
            assert seam <= steps.max() + 1e-9
        edges = cv2.Laplacian(cv2.cvtColor(t, cv2.COLOR_RGB2GRAY), cv2.CV_64F)
        descriptors.append(np.r_[f.reshape(-1, 3).mean(0), 2 * f.std(), np.abs(edges).mean()])
    d = np.asarray(descriptors)
    dist = np.linalg.norm(d[:, None] - d[None], axis=-1) + np.eye(len(d)) * 1e9
    assert dist.min() > 8.0, "two classes look alike"


def test_mip_pyramid_matches_opencv_area_resize():
    rng = np.random.default_rng(0)
    textures = rng.integers(0, 256, (2, 16, 16, 3)).astype(np.uint8)
    packed = tex.build_mips(textures)
    offsets = tex.mip_offsets(16)
    level1 = packed[:, offsets[1]:offsets[2]].reshape(2, 8, 8, 3)
    ref = np.stack([cv2.resize(t.astype(np.float32), (8, 8), interpolation=cv2.INTER_AREA) for t in textures])
    np.testing.assert_allclose(level1, ref, atol=0.5 + 1e-6)
    np.testing.assert_allclose(packed[:, -1], textures.reshape(2, -1, 3).mean(1), atol=1.0)
    assert packed.shape[1] == sum(s * s for s in (16, 8, 4, 2, 1))


@pytest.mark.skipif(not PATCHES.is_dir(), reason="real terrain photos not in ../shared")
def test_texture_from_real_photo_folder():
    folder = PATCHES / "grass"
    photos = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in sorted(folder.glob("*.png"))]
    t = tex.texture_from_folder(folder, size=256, seed=4, patch_px=64)
    assert t.shape == (256, 256, 3) and t.dtype == np.uint8
    variants = [np.rot90(p, k) for p in photos for k in range(4)]
    variants += [v[:, ::-1] for v in variants]
    for i in range(4):
        for j in range(4):
            block = t[64 * i:64 * i + 64, 64 * j:64 * j + 64]
            assert any(np.array_equal(block, v) for v in variants), f"block {i},{j} is not a turned/flipped photo"
    assert not np.array_equal(t, tex.texture_from_folder(folder, size=256, seed=5, patch_px=64))
    w = wl.make_world("campus", seed=0, terrain_folders={"grass": str(folder), "pavers": str(PATCHES / "pavers")})
    level0 = np.asarray(w.texture_mips)[w.class_id("grass"), :256 * 256].reshape(256, 256, 3)
    np.testing.assert_array_equal(level0, tex.texture_from_folder(folder, 256, seed=0, patch_px=64))


def test_texture_folder_errors(tmp_path):
    with pytest.raises(VrlpapError, match="not found"):
        tex.texture_from_folder(tmp_path / "nope")
    with pytest.raises(VrlpapError, match="no images"):
        tex.texture_from_folder(tmp_path)
    (tmp_path / "bad.png").write_bytes(b"this is not a png")
    with pytest.raises(VrlpapError, match="bad.png"):
        tex.texture_from_folder(tmp_path)
    with pytest.raises(VrlpapError, match="texture folder not found"):
        wl.make_world("campus", terrain_folders={"grass": str(tmp_path / "missing")}, texture_px=16)


def test_world_spec_errors():
    with pytest.raises(VrlpapError, match="unknown world 'moon'"):
        wl.make_world("moon")
    with pytest.raises(VrlpapError, match="no terrain class 'lava'"):
        wl.make_world("campus", costs={"lava": 1.0})
    with pytest.raises(VrlpapError, match="no terrain class 'novel'"):
        wl.make_world("campus", terrain_folders={"novel": "/tmp"})
    with pytest.raises(VrlpapError, match="finite and >= 0"):
        wl.make_world("park", costs={"grass": -1.0})
    with pytest.raises(VrlpapError, match="power of two"):
        wl.make_world("park", texture_px=100)


def test_parse_assignments():
    assert tex.parse_assignments(["grass=a/b", "dirt = c"]) == {"grass": "a/b", "dirt": "c"}
    assert tex.parse_assignments(["grass=2.5"], "--cost", float) == {"grass": 2.5}
    for bad, match in ((["grass"], "NAME=VALUE"), (["=x"], "NAME=VALUE"), (["grass=1", "grass=2"], "twice"),
                       (["grass=abc"], "not a valid float"), (["lava=1"], "unknown terrain class")):
        with pytest.raises(VrlpapError, match=match):
            tex.parse_assignments(bad, "--cost", float, known_names=wl.CAMPUS_CLASSES)
    with pytest.raises(VrlpapError, match="finite"):
        tex.parse_assignments(["grass=nan"], "--cost", float)
