"""Closed-loop episodes: the MJX Jackal driven by the planner, with the safety operator."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sim.config import load_experiment_config
from sim.eval.episode import (
    EpisodeSpec,
    closed_loop_config,
    concat_inputs,
    episode_inputs,
    episode_spec,
    episode_summary,
    run_episode,
    run_episodes,
)
from sim.eval.evaluation import (
    Contender,
    episode_runner,
    evaluation_tasks,
    make_bench,
    run_contenders,
)
from sim.eval.operator import UNSAFE_TERRAIN, OperatorConfig
from sim.world import env
from sim.world.worlds import make_world, obstacle_distance, terrain_at, world_bounds
from vrlpap_jax.calibration import calibration_from_config
from vrlpap_jax.planner import make_planner


@pytest.fixture(scope="module")
def setup():
    cfg = load_experiment_config("tiny")
    sim = env.make_sim(dataclasses.replace(cfg.sim, lidar=cfg.planner.lidar), calibration_from_config(cfg.camera))
    world = make_world("campus", seed=3, size_m=20.0, max_obstacles=16, texture_px=64)
    # geometric: drives straight for the goal across any terrain
    planner = make_planner(cfg.planner, None, None, cfg.tiles)
    spec = EpisodeSpec(max_steps=120, operator=OperatorConfig(stuck_s=6.0))
    run = jax.jit(jax.vmap(lambda i: run_episode(sim, world, planner, None, spec, i)))
    batch = jax.jit(lambda i: run_episodes(sim, world, planner, None, spec, i))
    return world, run, batch


def open_stretch(world, length_m=4.0):
    """A start pose facing +x with length_m of one safe class ahead and no obstacle within 1 m."""
    x0, y0, x1, y1 = world_bounds(world)
    safe = [world.class_names.index(c) for c in ("grass", "pavers", "concrete")]
    for y in np.arange(y0 + 2, y1 - 2, 0.5):
        for x in np.arange(x0 + 2, x1 - 2 - length_m, 0.5):
            line = jnp.asarray(np.stack([np.linspace(x - 0.5, x + length_m, 20), np.full(20, y)], -1), jnp.float32)
            cls = np.asarray(terrain_at(world, line))
            if cls[0] in safe and np.all(cls == cls[0]) and float(obstacle_distance(world, line).min()) > 1.0:
                return np.array([x, y, 0.0])
    raise AssertionError("no open stretch in the test world")


def flower_crossing(world):
    """A start 2 m before the middle of a flower bed, facing it, and a goal 2 m past it."""
    flowers = world.class_names.index("flowers")
    rows, cols = np.nonzero(np.asarray(world.class_map) == flowers)
    centre = np.asarray(world.origin_m) + (np.array([cols.mean(), rows.mean()]) + 0.5) * world.cell_m
    return np.array([centre[0] - 2.5, centre[1], 0.0]), np.array([centre[0] + 2.5, centre[1]])


def test_reaches_a_goal_on_open_ground_and_intervenes_on_unsafe_terrain(setup):
    world, run, _ = setup
    start_ok = open_stretch(world)
    goal_ok = start_ok[:2] + [3.0, 0.0]
    start_bad, goal_bad = flower_crossing(world)
    refs = [np.stack([start_ok[:2], goal_ok]), np.stack([start_bad[:2], goal_bad])]
    inputs = episode_inputs([start_ok, start_bad], [goal_ok[None], goal_bad[None]], refs,
                            jax.random.split(jax.random.key(0), 2))
    log = jax.device_get(run(inputs))
    ok = episode_summary(jax.tree.map(lambda x: x[0], log))
    assert ok["reached"] and ok["interventions"] == 0
    assert np.linalg.norm(ok["trajectory"][-1] - goal_ok) < 0.8
    bad = jax.tree.map(lambda x: x[1], log)
    assert UNSAFE_TERRAIN in np.asarray(bad.intervention)
    # After the intervention the robot continues from the reference, 1 m past its progress.
    first = int(np.argmax(np.asarray(bad.intervention) == UNSAFE_TERRAIN))
    after = np.asarray(bad.pose)[first + 1, :2]
    assert np.linalg.norm(after - start_bad[:2]) > 1.0
    assert np.all(np.isfinite(np.asarray(log.pose)))


def facing_an_obstacle(world):
    """A start 2.5 m west of a tree or box (on free ground, facing it) and a goal 3 m east of it."""
    kinds = np.asarray(world.obstacle_kind)
    for xy in np.asarray(world.obstacle_xy)[kinds != 0]:
        start = np.array([xy[0] - 2.5, xy[1], 0.0])
        goal = np.array([xy[0] + 3.0, xy[1] + 0.5])
        ends = jnp.asarray(np.stack([start[:2], goal]), jnp.float32)
        x0, _, x1, _ = world_bounds(world)
        inside = x0 + 1 < start[0] and goal[0] < x1 - 1
        if inside and float(obstacle_distance(world, ends).min()) > 0.8:
            return start, goal
    raise AssertionError("no obstacle with free ground on both sides in the test world")


def test_trials_differ_by_their_sensor_noise(setup):
    """The same start and goal with two trial keys: the lidar's noise and dropouts differ, so even the
    geometric planner (which reads only the scan) drives two different trajectories."""
    world, run, _ = setup
    start, goal = facing_an_obstacle(world)
    ref = np.stack([start[:2], goal])
    inputs = episode_inputs([start, start], [goal[None], goal[None]], [ref, ref],
                            jax.random.split(jax.random.key(1), 2))
    log = jax.device_get(run(inputs))
    a, b = np.asarray(log.pose[0]), np.asarray(log.pose[1])
    assert np.max(np.linalg.norm(a[:, :2] - b[:, :2], axis=1)) > 1e-3


def test_concat_inputs_pads_polylines_with_their_last_point():
    """Two batches with routes of different lengths join into one batch that drives the same routes."""
    keys = jax.random.split(jax.random.key(0), 3)
    short = episode_inputs([np.zeros(3)], [np.ones((1, 2))], [np.zeros((2, 2))], keys[:1], carrot_m=2.0)
    long_route = np.stack([np.arange(5.0), np.zeros(5)], -1)
    long = episode_inputs([np.ones(3)] * 2, [np.ones((2, 2))] * 2, [long_route] * 2, keys[1:], carrot_m=4.0)
    joined = concat_inputs([short, long])
    assert joined.guide.shape == (3, 5, 2) and joined.goals.shape == (3, 2, 2)
    np.testing.assert_array_equal(joined.guide[0], np.zeros((5, 2)))  # padded by its last point
    np.testing.assert_array_equal(joined.guide[1:], long.guide)
    np.testing.assert_array_equal(joined.num_goals, [1, 2, 2])
    np.testing.assert_array_equal(joined.carrot_m, [2.0, 4.0, 4.0])
    np.testing.assert_array_equal(jax.random.key_data(joined.key), jax.random.key_data(keys))


def test_a_batch_stops_once_all_are_done_and_logs_what_single_episodes_log(setup):
    world, run, batch = setup
    start = open_stretch(world)
    goal = start[:2] + [3.0, 0.0]
    inputs = episode_inputs([start, start], [goal[None]] * 2, [np.stack([start[:2], goal])] * 2,
                            jax.random.split(jax.random.key(1), 2))
    batched, single = jax.device_get(batch(inputs)), jax.device_get(run(inputs))
    done = np.asarray(single.done)
    assert done.any(axis=1).all()
    stopped = int(np.argmax(done, axis=1).max()) + 1  # ticks run: until the later of the two is done
    assert stopped < 120
    for name in ("pose", "odom", "terrain", "command", "intervention", "done", "time_s"):
        x, y = np.asarray(getattr(batched, name)), np.asarray(getattr(single, name))
        np.testing.assert_allclose(x[:, :stopped], y[:, :stopped], atol=1e-5, err_msg=name)
        np.testing.assert_array_equal(x[:, stopped:], np.repeat(x[:, stopped - 1:stopped], 120 - stopped, 1))
    for b in range(2):
        one, ref = (episode_summary(jax.tree.map(lambda v, b=b: v[b], log)) for log in (batched, single))
        np.testing.assert_allclose(one["trajectory"], ref["trajectory"], atol=1e-5)
        assert one["interventions"] == ref["interventions"] and one["reached"]


@pytest.fixture(scope="module")
def geometric_baselines(tmp_path_factory):
    """The two geometric baselines (one planner) on one campus task, run by `run_contenders`."""
    config = closed_loop_config(load_experiment_config("tiny"))
    bench = make_bench(config, tmp_path_factory.mktemp("bench"))
    world = make_world("campus", seed=3, size_m=20.0, max_obstacles=16, texture_px=64)
    tasks = evaluation_tasks(world, config, 1, 3, 4.0)
    geometric = make_planner(config.planner, None, None, config.tiles)
    carrot_m = config.eval.carrot_m
    contenders = {"annotated": Contender("annotated", geometric, None, carrot_m=carrot_m, route="annotated"),
                  "pure": Contender("pure", geometric, None, carrot_m=carrot_m)}
    key = jax.random.key(2)
    runs = run_contenders(bench, "test", world, contenders, tasks, 1, 4.0, key)
    return bench, world, tasks, contenders, key, runs


def test_contenders_that_share_a_planner_share_one_compile(geometric_baselines):
    """The two geometric baselines follow routes of different lengths (the annotated graph's, the
    occupancy grid's); `run_contenders` pads both to one, so one compiled program drives both."""
    bench, _, _, contenders, _, runs = geometric_baselines
    routes = {name: run[0][0]["guide"] for name, run in runs.items()}
    assert len(routes["annotated"]) != len(routes["pure"])
    runner = episode_runner(bench.sim, contenders["pure"].planner, episode_spec(bench.config, 4.0))
    assert runner._cache_size() == 1


@pytest.mark.slow  # a second compile (another route length); the main job's results repeat to the digit too
def test_a_padded_route_drives_what_the_unpadded_one_does(geometric_baselines):
    """Pure geometric run alone (its routes unpadded) drives what it drove padded beside annotated."""
    bench, world, tasks, contenders, key, runs = geometric_baselines
    alone = run_contenders(bench, "test", world, {"pure": contenders["pure"]}, tasks, 1, 4.0, key)["pure"][0][0]
    np.testing.assert_array_equal(alone["guide"], runs["pure"][0][0]["guide"])
    np.testing.assert_array_equal(alone["trajectory"], runs["pure"][0][0]["trajectory"])
    assert alone["interventions"] == runs["pure"][0][0]["interventions"]
