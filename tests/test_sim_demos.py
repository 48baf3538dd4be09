"""The demonstrator and demo generation: routes under the hidden costs, the pure-pursuit driver,
the sharded generation (4 host devices, in a subprocess), determinism, the disk format, and the
`vrlpap demos` command's errors."""

import dataclasses
import heapq
import itertools
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse.csgraph
import scipy.spatial
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from sim.config import DemonstratorConfig
from sim.demos.demonstrator import (
    ACROSS_DISTINCT_END_M,
    ACROSS_END_CLEARANCE_M,
    AROUND_SHARE,
    LENGTH_COST_PER_M,
    MIN_ACROSS_M,
    ClassCoverage,
    CostGrid,
    choose_episodes,
    cost_grid,
    driver_command,
    driver_init,
    grid_graph,
    pad_route,
    path_cost,
    plan_route,
    resample_polyline,
)
from sim.world.jackal import constants
from sim.world.worlds import (
    cost_at,
    edge_distance_m,
    is_unsafe_at,
    make_world,
    obstacle_distance,
    terrain_at,
    world_bounds,
)
from vrlpap_jax.cli import main
from vrlpap_jax.errors import ConfigError, VrlpapError

REPO = Path(__file__).resolve().parents[1]
PATCHES = REPO.parent / "shared" / "data" / "terrain_patches"
DEMO_CONFIG = DemonstratorConfig(min_straight_m=4.0, pair_attempts=80)
EPISODE_S = 15.0
COST_RTOL = 0.03  # route cost from the planner's grid vs sim.world.worlds.cost_at sampled densely
TRACKING_TOL_M = 0.45  # driven path vs planned route: wobble (0.12 m) + noise + corner cutting


@pytest.fixture(scope="module")
def world():
    return make_world("campus", 3, size_m=20.0, max_obstacles=16, texture_px=16)


@pytest.fixture(scope="module")
def episodes(world):
    return choose_episodes(world, 3, 3, DEMO_CONFIG, EPISODE_S)


def _dense_cost(world, points, step_m=0.01):
    """Independent reference: the world's own cost lookup (JAX) integrated along a polyline."""
    dense = resample_polyline(np.asarray(points, float), step_m)
    mid = 0.5 * (dense[1:] + dense[:-1])
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    return float(np.sum(np.asarray(cost_at(world, jnp.asarray(mid, jnp.float32))) * seg))


def test_route_cheaper_than_straight_line(world, episodes):
    assert len(episodes) == 3
    for e in episodes:
        straight = np.stack([e.start_xy, e.goal_xy])
        route_cost, straight_cost = _dense_cost(world, e.route.points), _dense_cost(world, straight)
        assert route_cost == pytest.approx(e.route.cost - LENGTH_COST_PER_M * e.route.length_m, rel=COST_RTOL)
        assert straight_cost == pytest.approx(e.straight_cost - LENGTH_COST_PER_M * e.straight_length_m,
                                              rel=COST_RTOL)
        assert route_cost * DEMO_CONFIG.min_cost_ratio < straight_cost * (1 + COST_RTOL)
        # Non-trivial: the route is longer than the straight line and leaves it by T or more.
        assert e.route.length_m > e.straight_length_m
        assert e.deviation_m >= DEMO_CONFIG.min_detour_m


def _dense_metres_on(world, class_id, points, step_m=0.01):
    """Independent reference: metres of a polyline on a class by the world's own smooth terrain lookup."""
    dense = resample_polyline(np.asarray(points, float), step_m)
    mid = 0.5 * (dense[1:] + dense[:-1])
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    return float(np.sum((np.asarray(terrain_at(world, jnp.asarray(mid, jnp.float32))) == class_id) * seg))


@pytest.mark.parametrize("balanced", [False, True], ids=["trajectories", "balanced_demos"])
def test_episodes_across_a_terrain_cross_it_and_go_round(balanced):
    """The adaptability experiment's trajectories, and the fine-tune's class-balanced demos that put
    the novel terrain in the way: the straight line runs across it, the ends keep clear of it, the
    demonstrator's route goes round it, and no two share an end."""
    world = make_world("campus-novel", 0, size_m=20.0, max_obstacles=16, texture_px=16)
    novel = world.class_names.index("novel")
    cells = np.asarray(world.class_map) == novel
    coverage = ClassCoverage() if balanced else None
    chosen = choose_episodes(world, 3, 2, DEMO_CONFIG, EPISODE_S, coverage=coverage, across=cells)
    assert len(chosen) == 2
    if balanced:  # what the chooser counted: the novel terrain avoided, hardly driven
        assert coverage.chosen == 2 and coverage.avoided_m["novel"] > coverage.driven_m.get("novel", 0.0)
    _assert_across(world, "novel", chosen)
    with pytest.raises(VrlpapError, match="across the given cells"):
        choose_episodes(world, 3, 2, DEMO_CONFIG, EPISODE_S, coverage=coverage, across=np.zeros_like(cells))


def _assert_across(world, class_name, chosen):
    """Each episode's straight line crosses the class, its ends keep clear of it, its route goes round
    it (by the world's own smooth terrain lookup), and no two episodes share an end."""
    class_id = world.class_names.index(class_name)
    r, c = np.nonzero(np.asarray(world.class_map) == class_id)
    centres = np.asarray(world.origin_m) + (np.stack([c, r], -1) + 0.5) * float(world.cell_m)
    tree, cell = scipy.spatial.cKDTree(centres), float(world.cell_m)
    for e in chosen:
        straight = _dense_metres_on(world, class_id, np.stack([e.start_xy, e.goal_xy]))
        assert straight >= MIN_ACROSS_M - 2 * cell  # the smooth boundary moves by less than a cell
        assert tree.query(np.stack([e.start_xy, e.goal_xy]))[0].min() >= ACROSS_END_CLEARANCE_M - cell
        assert _dense_metres_on(world, class_id, e.route.points) <= AROUND_SHARE * straight + 2 * cell
    for a, b in itertools.combinations(chosen, 2):  # crossings, not one crossing twice
        ends_a, ends_b = np.stack([a.start_xy, a.goal_xy]), np.stack([b.start_xy, b.goal_xy])
        assert scipy.spatial.distance.cdist(ends_a, ends_b).min() >= ACROSS_DISTINCT_END_M


def test_planned_demos_put_the_across_class_in_the_way():
    """`sim.demonstrator.across_class` (the fine-tune's demos with eval.adapt_across): every planned
    demo of the main job's campus-novel world, class-balanced, crosses the novel terrain and goes round."""
    from sim.config import load_experiment_config
    from sim.demos.generate import plan_demos

    config = load_experiment_config("default", ["sim.world=campus-novel", "sim.episode_s=20",
                                                "sim.demonstrator.across_class=novel"])
    (worlds, tasks), = plan_demos(config, 3, seed=7).batches
    assert len(tasks) == 3 and config.sim.demonstrator.balance_classes
    for w, world in enumerate(worlds):
        _assert_across(world, "novel", [t.episode for t in tasks if t.world_index == w])


def test_demos_across_a_terrain_the_world_lacks_are_refused():
    from sim.config import load_experiment_config
    from sim.demos.generate import plan_demos

    config = load_experiment_config("tiny", ["sim.demonstrator.across_class=novel"])
    with pytest.raises(ConfigError, match=r"sim.demonstrator.across_class: 'novel' is not a terrain of world 'campus'"):
        plan_demos(config, 1, seed=7)


def test_route_avoids_unsafe_terrain_and_obstacles(world, episodes):
    for e in episodes:
        pts = jnp.asarray(resample_polyline(e.route.points, 0.02), jnp.float32)
        assert not np.any(np.asarray(is_unsafe_at(world, pts)))
        assert np.min(np.asarray(obstacle_distance(world, pts))) >= constants.FOOTPRINT_RADIUS_M
        # The straight line is a valid hypothesised path: obstacle-free for the robot.
        line = jnp.asarray(resample_polyline(np.stack([e.start_xy, e.goal_xy]), 0.02), jnp.float32)
        assert np.min(np.asarray(obstacle_distance(world, line))) >= constants.FOOTPRINT_RADIUS_M
        assert np.allclose(e.route.points[0], e.start_xy) and np.allclose(e.route.points[-1], e.goal_xy)


@settings(max_examples=8, deadline=None)
@given(st.floats(0.0, 2.5), st.integers(0, 3), st.floats(0.1, 0.9), st.integers(0, 3), st.floats(0.1, 0.9))
def test_demonstrator_keeps_its_edge_clearance(world, margin, side_a, along_a, side_b, along_b):
    """Between ends on the map's edge, a demonstrator's route keeps edge_clearance_m inside it (at
    least the footprint's radius), measured by sim.world.worlds.edge_distance_m, and every cell
    reaching into that band is forbidden on all four sides alike."""
    grid = cost_grid(world, dataclasses.replace(DEMO_CONFIG, edge_clearance_m=margin))
    band = max(constants.FOOTPRINT_RADIUS_M, margin)
    centres, cell = grid.centres(), grid.cell_m
    depth = edge_distance_m(world, centres)
    assert np.all(grid.forbidden[depth < band])
    assert np.all(depth[~grid.forbidden] >= band + 0.5 * cell - 1e-6)
    x0, y0, x1, y1 = world_bounds(world)

    def nearest_allowed(side, along):
        t = x0 + along * (x1 - x0), y0 + along * (y1 - y0)
        on_edge = np.array([(t[0], y0), (x1, t[1]), (t[0], y1), (x0, t[1])][side])
        allowed = centres[~grid.forbidden]
        return allowed[np.argmin(np.linalg.norm(allowed - on_edge, axis=-1))]

    a, b = nearest_allowed(side_a, along_a), nearest_allowed(side_b, along_b)
    assume(np.linalg.norm(b - a) > 1.0)
    route = plan_route(grid, a, b)
    assume(route is not None)
    along_route = edge_distance_m(world, resample_polyline(route.points, 0.02))
    assert along_route.min() >= band - 1e-6


def _toy_grid(seed=0, n=24, cell=0.5):
    rng = np.random.default_rng(seed)
    cost = rng.uniform(0.1, 3.0, (n, n))
    forbidden = np.zeros((n, n), bool)
    forbidden[5:19, 11] = True  # a wall with a gap
    forbidden[rng.random((n, n)) < 0.08] = True
    forbidden[0, 0] = forbidden[-1, -1] = False
    return CostGrid(cost=cost, forbidden=forbidden, origin_m=np.zeros(2), cell_m=cell,
                    unsafe=np.zeros((n, n), bool), obstacle_distance_m=np.full((n, n), np.inf))


def _reference_dijkstra(grid: CostGrid, start, goal):
    """Plain heapq Dijkstra on the 8-connected grid (edge = length x mean of the two cells' cost)."""
    rows, cols = grid.shape
    best = {start: 0.0}
    heap = [(0.0, start)]
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if (r, c) == goal:
            return d
        if d > best[(r, c)]:
            continue
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if (dr or dc) and 0 <= rr < rows and 0 <= cc < cols and not grid.forbidden[rr, cc]:
                    nd = d + grid.cell_m * np.hypot(dr, dc) * 0.5 * (grid.cost[r, c] + grid.cost[rr, cc])
                    if nd < best.get((rr, cc), np.inf):
                        best[(rr, cc)] = nd
                        heapq.heappush(heap, (nd, (rr, cc)))
    return np.inf


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_grid_shortest_paths_against_reference(seed):
    grid = _toy_grid(seed)
    rows, cols = grid.shape
    dist = scipy.sparse.csgraph.dijkstra(grid_graph(grid), indices=0)
    for goal in [(rows - 1, cols - 1), (3, 20), (20, 4)]:
        if grid.forbidden[goal]:
            continue
        assert dist[goal[0] * cols + goal[1]] == pytest.approx(_reference_dijkstra(grid, (0, 0), goal), rel=1e-9)


def test_plan_route_unreachable_and_uniform_cost():
    grid = _toy_grid(0)
    walled = grid.forbidden.copy()
    walled[:, 11] = True
    blocked = CostGrid(grid.cost, walled, grid.origin_m, grid.cell_m, grid.unsafe, grid.obstacle_distance_m)
    assert plan_route(blocked, (0.25, 0.25), (11.75, 11.75)) is None
    uniform = CostGrid(np.full((20, 20), 2.0), np.zeros((20, 20), bool), np.zeros(2), 0.5, grid.unsafe[:20, :20],
                       grid.obstacle_distance_m[:20, :20])
    route = plan_route(uniform, (1.0, 1.0), (8.0, 4.0))
    assert route.length_m == pytest.approx(np.hypot(7.0, 3.0), rel=0.03)  # near-straight after smoothing
    assert path_cost(uniform, route.points) == pytest.approx(2.0 * route.length_m, rel=1e-3)


@settings(max_examples=10, deadline=None)
@given(st.floats(0.5, 59.5), st.floats(0.5, 59.5), st.floats(0.5, 59.5), st.floats(0.5, 59.5))
def test_routes_cross_uniform_ground_in_a_straight_line(x0, y0, x1, y1):
    """Across open ground of one cost a person walks straight: the route stays within a cell of the
    segment between its ends, however far apart they are (the grid's staircase spans far more points
    than one string-pulling pass reaches: 60 m at 0.1 m cells)."""
    n = 600
    uniform = CostGrid(np.full((n, n), 1.0), np.zeros((n, n), bool), np.zeros(2), 0.1, np.zeros((n, n), bool),
                       np.full((n, n), 10.0))
    a, b = np.array([x0, y0]), np.array([x1, y1])
    assume(np.linalg.norm(b - a) > 1.0)
    route = plan_route(uniform, a, b)
    d, r = (b - a) / np.linalg.norm(b - a), route.points - a
    off_line = np.abs(d[0] * r[:, 1] - d[1] * r[:, 0])
    assert off_line.max() <= uniform.cell_m
    assert route.length_m == pytest.approx(np.linalg.norm(b - a), rel=1e-3, abs=uniform.cell_m)


def test_driver_steers_towards_route_and_stops_at_goal():
    route = pad_route(np.stack([np.linspace(0, 10, 101), np.zeros(101)], -1), 128)
    driver = driver_init(jax.random.key(0), DEMO_CONFIG)
    command_fn = jax.jit(driver_command, static_argnums=(0, 5))
    key = jax.random.key(1)
    left_of_route = jnp.array([2.0, 0.5, 0.0])
    cmd, nxt = command_fn(DEMO_CONFIG, route, driver, left_of_route, key, 0.1)
    ref, _ = driver_command(DEMO_CONFIG, route, driver, left_of_route, key, 0.1)
    assert np.allclose(np.asarray(cmd), np.asarray(ref), atol=1e-5)  # jit == eager
    assert cmd[0] > 0.3 and cmd[1] < 0  # drives on, turning right towards the route
    assert int(nxt.index) == 20  # nearest route point: x = 2.0
    at_goal, done = command_fn(DEMO_CONFIG, route, nxt, jnp.array([9.9, 0.05, 0.0]), key, 0.1)
    assert bool(done.done) and np.all(np.asarray(at_goal) == 0)
    behind = jnp.array([2.0, 0.0, np.pi])  # facing away: turns on the spot first
    cmd, _ = command_fn(DEMO_CONFIG, route, nxt, behind, key, 0.1)
    assert cmd[0] == 0 and abs(cmd[1]) > 0


# --------------------------------------------------------------------------- command errors


def _run_cli(tmp_path, *args):
    return main(["demos", "--config", "tiny", "--num", "1", "--out", str(tmp_path / "out"), "--no-progress", *args])


@pytest.mark.parametrize("args, message", [
    (["--world", "moon"], "unknown world 'moon'"),
    (["--cost", "grass=cheap"], "--cost"),
    (["--cost", "grass=-1"], "--cost"),
    (["--cost", "lava=1"], "unknown terrain class 'lava'"),
    (["--terrain", "grass"], "expected NAME=VALUE"),
    (["--seconds", "0"], "--seconds"),
    (["--set", "sim.physics_hz=50"], "physics_hz"),
])
def test_demos_command_rejects_bad_input(tmp_path, capsys, args, message):
    assert _run_cli(tmp_path, *args) == 2
    assert message in capsys.readouterr().err


def test_demos_command_rejects_missing_and_empty_texture_folders(tmp_path, capsys):
    missing = tmp_path / "no_such_folder"
    assert _run_cli(tmp_path, "--terrain", f"grass={missing}") == 2
    assert str(missing) in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert _run_cli(tmp_path, "--terrain", f"grass={empty}") == 2
    assert str(empty) in capsys.readouterr().err
    assert not (tmp_path / "out" / "config.json").exists()


# --------------------------------------------------------------------------- generation (4 devices)


GENERATION_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    from sim.demos.generate import generate_in_memory, plan_demos
    from sim.world.worlds import is_unsafe_at
    from vrlpap_jax.cli import main
    from sim.config import load_experiment_config
    from vrlpap_jax.io.demo import find_demos, load_demo

    out, overrides = sys.argv[1], sys.argv[2:]
    config = load_experiment_config("tiny", overrides)
    plan = plan_demos(config, 2, seed=7)
    memory = generate_in_memory(plan)
    argv = ["demos", "--config", "tiny", "--num", "2", "--seed", "7", "--out", out, "--no-progress"]
    for o in overrides:
        argv += ["--set", o]
    rc = main(argv)
    disk = [load_demo(p) for p in find_demos([out])]
    worlds = {t.index: plan.batches[0][0][t.world_index] for t in plan.tasks}
    result = {"rc": rc, "devices": len(jax.devices()), "demos": []}
    for task, m, d in zip(plan.tasks, memory, disk):
        gt, gt_disk = m.ground_truth(), d.ground_truth()
        route = gt["route"]
        seg_a, seg_b = route[:-1], route[1:]
        p = gt["true_poses"][:, None, :2]
        seg = seg_b - seg_a
        t = np.clip(np.sum((p - seg_a) * seg, -1) / np.maximum(np.sum(seg ** 2, -1), 1e-12), 0, 1)
        dist = np.min(np.linalg.norm(p - (seg_a + t[..., None] * seg), axis=-1), axis=1)
        xy = jax.numpy.asarray(gt["true_poses"][:, :2], jax.numpy.float32)
        unsafe = np.asarray(is_unsafe_at(worlds[task.index], xy))
        goal_distance = float(np.linalg.norm(gt["true_poses"][-1, :2] - gt["start_goal"][1]))
        result["demos"].append({
            "name_memory": m.name, "name_disk": d.name, "frames": m.num_frames,
            "same_frames": bool(np.array_equal(m.frames(), d.frames())),
            "same_odom": bool(np.array_equal(m.odom_poses, d.odom_poses)),
            "same_truth": bool(np.array_equal(gt["true_poses"], gt_disk["true_poses"])),
            "odom_differs_from_truth": float(np.max(np.abs(m.odom_poses[:, :2] - gt["true_poses"][:, :2]))),
            "max_route_distance_m": float(dist.max()), "entered_unsafe": bool(unsafe.any()),
            "reached_goal": bool(gt["reached_goal"]), "goal_distance_m": goal_distance,
            "terrain_labels": int(len(np.unique(gt["terrain"]))), "world_name": str(gt_disk["world_name"]),
            "costs": gt_disk["class_costs"].tolist(), "picture": (d.path / "picture.png").is_file(),
            "provenance_world": d.provenance.get("world"), "provenance_seed": d.provenance.get("run_seed"),
            "frame_shape": list(m.frame(0).shape), "dt": float(np.median(np.diff(m.timestamps_s))),
        })
    print("RESULT " + json.dumps(result))
""")


POSE_TOL = 1e-4  # m / rad after 15 s (measured 3e-6): float32 rounding of sharded and unsharded physics
GENERATION_OVERRIDES = ["camera.image_scale=0.125", "sim.episode_s=15.0", "sim.texture_px=32"]


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "out"
    envvars = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", GENERATION_SCRIPT, str(out), *GENERATION_OVERRIDES], cwd=REPO,
                          env=envvars, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):]), out


def test_generation_runs_sharded_and_deterministic(generated):
    result, out = generated
    assert result["rc"] == 0 and result["devices"] == 4
    assert len(result["demos"]) == 2
    for d in result["demos"]:
        # Same seed: the in-memory path and the CLI's disk path give identical demos.
        assert d["name_memory"] == d["name_disk"]
        assert d["same_frames"] and d["same_odom"] and d["same_truth"]
        assert d["frame_shape"] == [90, 160, 3] and d["dt"] == pytest.approx(0.1, abs=1e-4)
    assert (out / "config.json").is_file() and (out / "summary.json").is_file()


def test_one_device_generates_the_demos_four_devices_did(generated):
    """The device count splits the robots, not what they see: this process's single CPU device
    simulates the fixture's two demos again and gets the same poses (to float32 rounding: the
    compiled shards sum in another order) and the same frames but for a few edge pixels."""
    from sim.config import load_experiment_config
    from sim.demos.generate import generate_in_memory, plan_demos
    from vrlpap_jax.io.demo import find_demos, load_demo

    _, out = generated
    assert len(jax.devices()) == 1
    config = load_experiment_config("tiny", GENERATION_OVERRIDES)
    here = generate_in_memory(plan_demos(config, 2, seed=7))
    there = [load_demo(p) for p in find_demos([out])]
    for mine, theirs in zip(here, there, strict=True):
        assert mine.name == theirs.name
        pose_error = np.abs(mine.odom_poses - theirs.odom_poses).max()
        frames, other = mine.frames().astype(int), theirs.frames().astype(int)
        assert pose_error < POSE_TOL
        assert np.mean(frames != other) < 1e-3 and np.abs(frames - other).mean() < 0.05


@pytest.mark.parametrize("flags, asked, expected", [("", 3, 3), ("--xla_force_host_platform_device_count=2", 3, 2)])
def test_split_cpu_makes_the_devices_asked_for_unless_xla_flags_say_otherwise(flags, asked, expected):
    script = (f"import jax; from vrlpap_jax.host_devices import split_cpu; n = split_cpu({asked}); "
              f"late = split_cpu({asked + 1}); print(n, late, len(jax.devices('cpu')))")
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == [str(expected)] * 3  # once started, the devices stay as they are


def test_generated_demos_follow_the_route(generated):
    result, _ = generated
    for d in result["demos"]:
        assert d["reached_goal"] and d["goal_distance_m"] < DEMO_CONFIG.goal_tolerance_m + 0.05
        assert d["max_route_distance_m"] < TRACKING_TOL_M
        assert not d["entered_unsafe"]
        assert 0 < d["odom_differs_from_truth"] < 1.0  # drift, not a copy of the truth
        assert d["terrain_labels"] >= 2  # the ground truth labels the terrain it crossed


def test_generated_demos_carry_ground_truth_and_provenance(generated):
    result, _ = generated
    for d in result["demos"]:
        assert d["world_name"] == "campus" and d["provenance_world"] == "campus" and d["provenance_seed"] == 7
        assert len(d["costs"]) == 8 and d["picture"]


@pytest.mark.slow
@pytest.mark.skipif(not PATCHES.is_dir(), reason="real terrain patches not available")
def test_demos_command_with_real_texture_folders(tmp_path):
    out = tmp_path / "out"
    rc = main(["demos", "--config", "tiny", "--num", "1", "--out", str(out), "--no-progress",
               "--set", "camera.image_scale=0.125", "--terrain", f"grass={PATCHES / 'grass'}",
               "--terrain", f"concrete={PATCHES / 'concrete'}", "--cost", "grass=2.5"])
    assert rc == 0
    doc = json.loads((out / "config.json").read_text())["config"]["sim"]
    assert doc["terrain"] == [f"grass={PATCHES / 'grass'}", f"concrete={PATCHES / 'concrete'}"]
    assert doc["costs"] == ["grass=2.5"]
