"""Issue 13's world-side fixes and diagnosis helpers: class-balanced demo choice, straight and
blocked demos (mining skips them), texture samples per seed, the odometry-to-world fit."""

import numpy as np
import pytest
import scipy.linalg
import skimage.data

from sim.config import DemonstratorConfig
from sim.demos.demonstrator import (
    ClassCoverage,
    choose_episodes,
    cost_grid,
    episode_class_metres,
    max_deviation,
    resample_polyline,
)
from sim.demos.obstacle_checks import obstacle_check
from sim.eval.diagnosis import class_role_means, distinct_locations, parse_variant, rigid_fit, route_lessons
from sim.world.textures import photo_sample, photo_texture
from sim.world.worlds import make_world, obstacle_distance, terrain_at
from vrlpap_jax.errors import VrlpapError

EPISODE_S = 20.0
BALANCED = DemonstratorConfig(min_straight_m=4.0, pair_attempts=80, balance_classes=True, balance_candidates=8,
                              end_cost_quantile=0.5, straight_every=3, blocked_every=3)


@pytest.fixture(scope="module")
def world():
    return make_world("campus", 3, size_m=24.0, max_obstacles=16, texture_px=16)


@pytest.fixture(scope="module")
def balanced(world):
    coverage = ClassCoverage()
    episodes = choose_episodes(world, 3, 3, BALANCED, EPISODE_S, coverage=coverage)
    return episodes, coverage


def test_coverage_gain_prefers_classes_taught_least():
    coverage = ClassCoverage()
    coverage.add({"pavers": 40.0}, {"grass": 30.0})
    scale = 5.0
    more_of_the_same = coverage.gain({"pavers": 10.0}, {"grass": 10.0}, scale)
    something_new = coverage.gain({"brick": 10.0}, {"mulch": 10.0}, scale)
    assert something_new > more_of_the_same > 0
    # The gain is the log1p increment, class by class.
    assert more_of_the_same == pytest.approx(np.log1p(50 / scale) - np.log1p(40 / scale)
                                             + np.log1p(40 / scale) - np.log1p(30 / scale))


def test_episode_kinds_follow_the_schedule():
    config = DemonstratorConfig(straight_every=4, blocked_every=4)
    coverage = ClassCoverage()
    kinds = []
    for _ in range(8):
        kinds.append(coverage.next_kind(config))
        coverage.add({}, {})
    assert kinds == ["detour", "blocked", "detour", "straight"] * 2


def test_class_metres_match_the_world_lookup(world, balanced):
    episodes, _ = balanced
    grid = cost_grid(world, BALANCED)
    e = episodes[0]
    driven, _ = episode_class_metres(world, grid, e, BALANCED.min_detour_m, step_m=0.1)
    # Reference: sim.world.worlds.terrain_at (JAX) on the same points.
    points = resample_polyline(e.route.points, 0.1)
    ids = np.asarray(terrain_at(world, points.astype(np.float32)))
    for name, metres in driven.items():
        assert metres == pytest.approx(0.1 * np.sum(ids == world.class_names.index(name)))


def test_balanced_choice_mixes_detour_blocked_and_straight_demos(world, balanced):
    episodes, coverage = balanced
    assert len(episodes) == 3 and coverage.chosen == 3
    assert [e.kind for e in episodes] == ["blocked", "detour", "straight"]  # blocked_every = straight_every = 3
    blocked, detour, straight = episodes
    assert detour.deviation_m >= BALANCED.min_detour_m
    assert detour.straight_cost >= BALANCED.min_cost_ratio * detour.route.cost
    assert max_deviation(straight.route.points, straight.start_xy, straight.goal_xy) < BALANCED.min_detour_m
    line = resample_polyline(np.stack([blocked.start_xy, blocked.goal_xy]), 0.05).astype(np.float32)
    # Its straight line runs into an obstacle.
    assert np.min(np.asarray(obstacle_distance(world, line))) < 0.0
    assert blocked.deviation_m >= BALANCED.min_detour_m
    assert sum(coverage.driven_m.values()) > 0 and sum(coverage.avoided_m.values()) > 0


def test_mining_skips_the_blocked_and_straight_demos(world, balanced):
    from vrlpap_jax.camera import jackal_calibration, scaled_calibration
    from vrlpap_jax.projection import PatchSpec
    from vrlpap_jax.triplets import TripletConfig, mine_demo

    episodes, _ = balanced
    camera = scaled_calibration(jackal_calibration(), 0.125).camera()
    reports = []
    for e in episodes:
        poses = np.concatenate([e.route.points, np.zeros((len(e.route.points), 1))], 1)
        poses[:, 2] = np.arctan2(*np.gradient(e.route.points, axis=0).T[::-1])
        free = obstacle_check(world, poses[0, :2], 0.0)
        shifted = poses.copy()
        shifted[:, :2] -= poses[0, :2]
        _, report = mine_demo("e", shifted[::3], camera, PatchSpec(size_px=16, resolution_m=0.025),
                              TripletConfig(max_frames_back=40, max_triples_per_demo=2000),
                              np.random.default_rng(0), is_free=free)
        reports.append(report)
    assert reports[1].kept
    assert not reports[0].kept and "obstacle-free" in reports[0].reason
    assert not reports[2].kept and "farther than T" in reports[2].reason


def test_even_and_odd_photo_samples_share_no_pixel():
    grey = skimage.data.grass().astype(float)
    h = grey.shape[0]
    rows = np.arange(h, dtype=float)[:, None] * np.ones_like(grey)  # each pixel's own row
    for seed in (2, 4, 6):
        crop, span = photo_sample(rows, seed)
        assert crop.max() < h // 2 and span == pytest.approx(0.5)
    for seed in (1, 3, 5):
        crop, _ = photo_sample(rows, seed)
        assert crop.min() >= h // 2
    a, b = photo_texture("grass", 64, seed=2), photo_texture("grass", 64, seed=3)
    assert a.shape == b.shape == (64, 64, 3) and not np.array_equal(a, b)
    assert np.array_equal(photo_texture("grass", 64, seed=0), photo_texture("grass", 64))


def test_worlds_with_other_texture_seeds_look_different_with_the_same_layout():
    a = make_world("campus", 5, size_m=16.0, texture_px=32, texture_seed=0)
    b = make_world("campus", 5, size_m=16.0, texture_px=32, texture_seed=1)
    assert np.array_equal(np.asarray(a.class_map), np.asarray(b.class_map))
    assert not np.array_equal(np.asarray(a.texture_mips), np.asarray(b.texture_mips))


def test_rigid_fit_matches_scipy_procrustes():
    rng = np.random.default_rng(0)
    source = rng.normal(size=(50, 2)) * 5
    angle = 0.7
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    target = source @ rotation.T + [3.0, -2.0] + rng.normal(0, 0.01, (50, 2))
    r, t, residual = rigid_fit(source, target)
    # Reference: SciPy's orthogonal Procrustes on the centred points.
    reference, _ = scipy.linalg.orthogonal_procrustes(source - source.mean(0), target - target.mean(0))
    np.testing.assert_allclose(r, reference.T, atol=1e-9)
    np.testing.assert_allclose(t, target.mean(0) - r @ source.mean(0), atol=1e-9)
    assert residual < 0.02


def test_distinct_locations_and_variant_parsing():
    xy = np.array([[0.05, 0.05], [0.1, 0.1], [0.5, 0.1], [0.05, 0.05]])
    assert distinct_locations(xy, np.array([0, 0, 0, 1]), 2, cell_m=0.4).tolist() == [2, 1]
    assert parse_variant("joint: train.joint_steps=300 a.b=1") == ("joint", ["train.joint_steps=300", "a.b=1"])
    with pytest.raises(VrlpapError, match="NAME"):
        parse_variant("no colon here")
    with pytest.raises(VrlpapError, match="field.path=value"):
        parse_variant("x: novalue")


def test_class_role_means_match_a_loop():
    rng = np.random.default_rng(0)
    costs = rng.uniform(0, 3, (200, 3))
    driven, avoided = rng.integers(0, 3, 200), rng.integers(1, 4, 200)  # class 3 never driven, 0 never avoided
    def loop_mean(column, classes, c):
        values = [costs[i, column] for i in range(200) if classes[i] == c]
        return np.mean(values) if values else np.nan

    got_driven, got_avoided = class_role_means(costs, driven, avoided, 5)
    np.testing.assert_allclose(got_driven, [loop_mean(0, driven, c) for c in range(5)], equal_nan=True)
    np.testing.assert_allclose(got_avoided, [loop_mean(2, avoided, c) for c in range(5)], equal_nan=True)


def test_route_lessons_count_each_kind_and_check_it_against_the_hidden_costs(world):
    from types import SimpleNamespace

    from vrlpap_jax.triplets import RoutePairs

    names = world.class_names
    classes = np.asarray(world.class_map)
    inner = np.ones_like(classes, bool)
    for dr in (-3, 0, 3):  # cells whose neighbours 0.3 m away are of their class too
        for dc in (-3, 0, 3):
            inner &= np.roll(classes, (dr, dc), (0, 1)) == classes
    def spot(name):
        r, c = np.argwhere(inner & (classes == names.index(name)))[0]
        return (np.array([c, r]) + 0.5) * world.cell_m
    pavers, grass = spot("pavers"), spot("grass")
    # A demo whose odometry is its true path turned by 0.5 rad and moved: mined poses live in that
    # frame, shifted to its start.
    true = np.stack([np.linspace(2, 10, 20), np.full(20, 5.0), np.zeros(20)], 1)
    turn = np.array([[np.cos(0.5), -np.sin(0.5)], [np.sin(0.5), np.cos(0.5)]])
    odom = true.copy()
    odom[:, :2] = true[:, :2] @ turn.T + 7.0
    demo = SimpleNamespace(odom_poses=odom, ground_truth=lambda: {"world_seed": 3, "true_poses": true})
    def mined(xy):
        return np.array([*((xy - true[0, :2]) @ turn.T), 0.0])
    K = 4
    sides = [[pavers, grass], [grass, pavers], [pavers, pavers]]
    pose = np.stack([np.stack([np.tile(mined(xy), (K, 1)) for xy in pair]) for pair in sides]).astype(np.float32)
    routes = RoutePairs(pose, np.zeros((3, 2, K, 1), np.int32), np.array([[5, 4], [5, 5], [3, 2]], np.float32),
                        np.ones(3, np.float32))
    dataset = SimpleNamespace(routes=routes, reports=[SimpleNamespace(kept=True)], frame_demo=np.zeros(1, np.int32))
    out = route_lessons(dataset, [demo], {3: world}, names)
    # pavers (0.1 x 5) < grass (1 x 4): a right shortcut; grass x 5 > pavers x 5: a wrong mirror; the
    # third crosses one class, so no lesson, and its stretch is the dearer (3 m against 2 m of pavers).
    assert out["pairs"] == {"shortcut": 2, "mirror": 1}
    assert out["right_share"] == {"shortcut": 0.5, "mirror": 0.0}
    assert out["lessons"] == {"pavers<grass": [1, 0], "grass<pavers": [0, 1]}


def test_build_dataset_applies_each_demo_its_own_obstacle_check():
    from vrlpap_jax.camera import jackal_calibration, scaled_calibration
    from vrlpap_jax.projection import PatchSpec
    from vrlpap_jax.testing import detour_poses, procedural_class_tiles, render_demo, square_world
    from vrlpap_jax.triplets import TripletConfig, build_dataset

    cal = scaled_calibration(jackal_calibration(), 0.125)
    world = square_world(0, 1, procedural_class_tiles(2))
    demos = [render_demo(n, world, cal, detour_poses(step_m=0.25)) for n in ("blocked", "free")]
    dataset = build_dataset(demos, PatchSpec(size_px=16, resolution_m=0.025),
                            TripletConfig(max_frames_back=30, max_triples_per_demo=500),
                            is_free={"blocked": lambda states: False})
    kept = {r.name: r.kept for r in dataset.reports}
    assert kept == {"blocked": False, "free": True}


@pytest.mark.slow
def test_diagnose_command_end_to_end(tmp_path):
    import json

    from vrlpap_jax.cli import main

    assert main(["diagnose", "--config", "tiny", "--out", str(tmp_path), "--variant",
                 "balanced: train.balance.clusters=4 train.joint_steps=20"]) == 0
    results = json.loads((tmp_path / "diagnosis.json").read_text())
    for name in ("baseline", "balanced"):
        teaching, learning = results[name]["teaching"], results[name]["learning"]
        assert teaching["triplets"] == sum(map(sum, teaching["pair_matrix"]))
        assert -1.0 <= learning["kendall_tau"] <= 1.0 and 0.0 <= learning["knn_accuracy_balanced"] <= 1.0
        assert (tmp_path / name / "pairs.png").is_file()
        role = learning["training_costs"]
        driven_classes = np.asarray(teaching["driven_triplet_share"]) > 0
        assert np.isfinite(np.asarray(role["driven"])[driven_classes]).all() and role["triplets"] > 0
    assert "| balanced |" in (tmp_path / "diagnosis.md").read_text()


def test_default_config_trains_and_evaluates_on_other_photo_halves():
    from sim.config import load_experiment_config

    config = load_experiment_config("default")
    sim = config.sim
    training = {sim.texture_seed + 2 * (w % sim.texture_variants) for w in range(16)}
    # Seed 0 is the whole photo; even seeds the top half, odd seeds the bottom half.
    assert 0 not in training and all(s % 2 == 0 for s in training) and len(training) == sim.texture_variants
    assert config.eval.texture_seed % 2 == 1
