"""Route pairs (a demo's stretch against its straight shortcut or its mirror image): mining against
NumPy and the patch projection, the route loss against a loop, and the dataset's frame bookkeeping."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vrlpap_jax.camera import jackal_calibration, scaled_calibration
from vrlpap_jax.config import load_config
from vrlpap_jax.projection import project_patch
from vrlpap_jax.testing import preference_demos, procedural_class_tiles
from vrlpap_jax.training import route_costs, route_loss
from vrlpap_jax.triplets import build_dataset, distance_to_path, mine_routes, mirrored

LOSS_TOL = 1e-5
GEOMETRY_TOL = 1e-4  # metres / radians, float32 poses
CAL = scaled_calibration(jackal_calibration(), 0.125)  # 160x90


@pytest.fixture(scope="module")
def demos():
    return preference_demos(CAL, procedural_class_tiles(3), [0.0, 1.0, 2.0], pairs=[(0, 2), (1, 2)], step_m=0.2)


@pytest.fixture(scope="module")
def config():
    return load_config("tiny", ["triplets.route_pairs_per_demo=40"])


def test_route_pairs_are_stretches_of_the_demo_and_their_shortcuts(demos, config):
    demo = demos[0][0]
    poses = np.asarray(demo.odom_poses)
    tc = config.triplets
    routes = mine_routes(poses, CAL.camera(), config.tiles.patch, tc, np.random.default_rng(0))
    assert 0 < routes.size <= tc.route_pairs_per_demo
    K = tc.route_points
    assert routes.pose.shape == (routes.size, 2, K, 3) and routes.frame.shape == (routes.size, 2, K, tc.route_views)
    for pose, length, far_share in zip(routes.pose, routes.length, routes.far_share, strict=True):
        stretch, shortcut = pose[0], pose[1]
        # The stretch's points are demo poses, in order; its ends are the shortcut's.
        index = [int(np.argmin(np.linalg.norm(poses - p, axis=1))) for p in stretch]
        np.testing.assert_allclose(poses[index], stretch, atol=GEOMETRY_TOL)
        assert index == sorted(index)
        np.testing.assert_allclose(shortcut[[0, -1], :2], stretch[[0, -1], :2], atol=GEOMETRY_TOL)
        arc = np.sum(np.linalg.norm(np.diff(poses[index[0]:index[-1] + 1, :2], axis=0), axis=1))
        np.testing.assert_allclose(length, [arc, np.linalg.norm(stretch[-1, :2] - stretch[0, :2])], rtol=1e-4)
        assert tc.route_min_span_m <= length[0] <= tc.route_max_span_m
        # Straight, evenly spaced, heading along the chord.
        np.testing.assert_allclose(np.diff(shortcut[:, :2], axis=0), np.diff(shortcut[:2, :2], axis=0).repeat(K - 1, 0),
                                   atol=GEOMETRY_TOL)
        chord = shortcut[-1, :2] - shortcut[0, :2]
        np.testing.assert_allclose(shortcut[:, 2], np.arctan2(chord[1], chord[0]), atol=GEOMETRY_TOL)
        far = distance_to_path(shortcut[:, :2].astype(float), poses[index[0]:index[-1] + 1, :2]) > tc.separation_m
        assert far.any() and far_share == pytest.approx(far.mean())


def test_every_view_of_a_route_point_sees_it_and_stretch_points_are_seen_from_before(demos, config):
    demo = demos[0][0]
    poses = np.asarray(demo.odom_poses)
    spec = config.tiles.patch
    routes = mine_routes(poses, CAL.camera(), spec, config.triplets, np.random.default_rng(1))
    frames = np.asarray(demo.frames_rgb)
    seen = np.mean(routes.frame[..., 0] >= 0, axis=2)
    assert np.all(seen >= 0.5)
    rng = np.random.default_rng(0)
    checked = 0
    for r, side, k, v in zip(*np.nonzero(routes.frame >= 0), strict=True):
        if rng.random() > 0.05:
            continue
        f = routes.frame[r, side, k, v]
        _, validity = project_patch(CAL.camera(), jnp.asarray(frames[f]), jnp.asarray(poses[f], jnp.float32),
                                    jnp.asarray(routes.pose[r, side, k]), spec)
        assert float(validity) >= spec.min_validity - 1e-6
        if side == 0:
            point = int(np.argmin(np.linalg.norm(poses - routes.pose[r, side, k], axis=1)))
            assert f < point
        checked += 1
    assert checked > 20


def test_no_route_pair_passes_a_check_that_refuses_every_shortcut(demos, config):
    poses = np.asarray(demos[0][0].odom_poses)
    routes = mine_routes(poses, CAL.camera(), config.tiles.patch, config.triplets, np.random.default_rng(0),
                         is_free=lambda states: False)
    assert routes.size == 0
    straight = np.stack([np.linspace(0, 8, 81), np.zeros(81), np.zeros(81)], -1)
    assert mine_routes(straight, CAL.camera(), config.tiles.patch, config.triplets, np.random.default_rng(0)).size == 0


coordinate = st.floats(-20.0, 20.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(coordinate, coordinate, st.floats(-np.pi, np.pi)), min_size=1, max_size=8),
       st.tuples(coordinate, coordinate), st.floats(0.0, 2 * np.pi))
def test_mirrored_is_the_reflection_across_the_chord(states, a, angle):
    states, a = np.asarray(states), np.asarray(a)
    b = a + 5.0 * np.array([np.cos(angle), np.sin(angle)])
    out = mirrored(states, a, b)
    # The Householder reflection I - 2 n n^T about the line's normal n, as an independent form.
    n = np.array([-np.sin(angle), np.cos(angle)])
    householder = np.eye(2) - 2.0 * np.outer(n, n)
    np.testing.assert_allclose(out[:, :2], a + (states[:, :2] - a) @ householder.T, atol=1e-9)
    heading = np.stack([np.cos(states[:, 2]), np.sin(states[:, 2])], 1) @ householder.T
    np.testing.assert_allclose(np.stack([np.cos(out[:, 2]), np.sin(out[:, 2])], 1), heading, atol=1e-9)
    for end in (a, b):  # the reflection keeps every distance to the line's points
        np.testing.assert_allclose(np.linalg.norm(out[:, :2] - end, axis=1),
                                   np.linalg.norm(states[:, :2] - end, axis=1), atol=1e-9)
    np.testing.assert_allclose(mirrored(out, a, b)[:, :2], states[:, :2], atol=1e-9)


def bulge_demo(radius=3.0):
    """Poses along y = 0 from x = -8 to 8 that go round the half circle of `radius` above the origin."""
    arc = np.linspace(np.pi, 0.0, 95)
    xy = np.concatenate([np.stack([np.linspace(-8, -radius, 50, endpoint=False), np.zeros(50)], 1),
                         np.stack([radius * np.cos(arc), radius * np.sin(arc)], 1),
                         np.stack([np.linspace(radius, 8, 50)[1:], np.zeros(49)], 1)])
    step = np.gradient(xy, axis=0)
    return np.concatenate([xy, np.arctan2(step[:, 1], step[:, 0])[:, None]], 1)


def test_mirror_pairs_go_the_other_way_round_as_far(config):
    poses = bulge_demo()
    tc = dataclasses.replace(config.triplets, route_mirrors=True)
    routes = mine_routes(poses, CAL.camera(), config.tiles.patch, tc, np.random.default_rng(0))
    mirror = np.isclose(routes.length[:, 0], routes.length[:, 1])
    shortcuts = mine_routes(poses, CAL.camera(), config.tiles.patch, config.triplets, np.random.default_rng(0))
    assert 0 < mirror.sum() <= tc.route_pairs_per_demo and not np.isclose(*shortcuts.length.T).any()
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1))])
    for pose, length in zip(routes.pose[mirror], routes.length[mirror], strict=True):
        stretch, other = pose[0].astype(float), pose[1].astype(float)
        np.testing.assert_allclose(other[[0, -1], :2], stretch[[0, -1], :2], atol=GEOMETRY_TOL)
        first, last = (int(np.argmin(np.linalg.norm(poses[:, :2] - p, axis=1))) for p in stretch[[0, -1], :2])
        np.testing.assert_allclose(length[0], s[last] - s[first], rtol=1e-4)
        # Each point of the other side is as far from the chord as the stretch at that arc length,
        # on the other side of it.
        chord = stretch[-1, :2] - stretch[0, :2]
        normal = np.array([-chord[1], chord[0]]) / np.linalg.norm(chord)
        at = np.linspace(s[first], s[last], len(other))
        driven = np.stack([np.interp(at, s, poses[:, k]) for k in (0, 1)], 1)
        np.testing.assert_allclose((other[:, :2] - stretch[0, :2]) @ normal,
                                   -(driven - stretch[0, :2]) @ normal, atol=1e-3)
    refused = mine_routes(poses, CAL.camera(), config.tiles.patch, tc, np.random.default_rng(0),
                          is_free=lambda states: bool(np.all(states[:, 1] > -0.5)))
    assert np.all(refused.pose[:, 1, :, 1] > -0.5 - GEOMETRY_TOL)


def test_the_dataset_keeps_the_frames_route_pairs_read(demos, config):
    dataset = build_dataset(demos[0], config.tiles.patch, config.triplets)
    r = dataset.routes
    assert r.size == sum(rep.num_route_pairs for rep in dataset.reports) > 0
    assert r.frame.min() >= -1 and r.frame.max() < len(dataset.frames)
    # Each view's frame pose is the demo's pose at that time (shifted to the demo's start).
    first = demos[0][0]
    start = np.asarray(first.odom_poses)[0, :2]
    own = r.frame[: dataset.reports[0].num_route_pairs]
    poses = np.asarray(first.odom_poses) - np.array([*start, 0.0])
    used = dataset.frame_poses[own[own >= 0]]
    assert np.min(np.linalg.norm(used[:, None] - poses[None], axis=-1), axis=1).max() < GEOMETRY_TOL
    none = build_dataset(demos[0], config.tiles.patch, dataclasses.replace(config.triplets, route_pairs_per_demo=0))
    assert none.routes.size == 0 and none.triplets.size == dataset.triplets.size


def test_route_loss_matches_a_loop():
    rng = np.random.default_rng(0)
    R, K = 7, 5
    costs = rng.uniform(0, 3, (R, 2, K)).astype(np.float32)
    seen = rng.random((R, 2, K)) > 0.3
    seen[0, 1] = False  # a side nobody sees
    length = rng.uniform(1, 6, (R, 2)).astype(np.float32)
    far_share = rng.uniform(0, 1, R).astype(np.float32)
    integrated, ok = route_costs(jnp.asarray(costs), jnp.asarray(seen), jnp.asarray(length))
    loss = route_loss(integrated, jnp.asarray(length), jnp.asarray(far_share), 0.7)
    for r in range(R):
        c = [costs[r, s][seen[r, s]].mean() * length[r, s] if seen[r, s].any() else 0.0 for s in range(2)]
        np.testing.assert_allclose(integrated[r], c, rtol=LOSS_TOL, atol=LOSS_TOL)
        assert bool(ok[r]) == all(seen[r, s].sum() >= K / 2 for s in range(2))
        expected = max((c[0] - c[1]) / length[r, 1] + 0.7 * far_share[r], 0.0)
        np.testing.assert_allclose(loss[r], expected, rtol=LOSS_TOL, atol=LOSS_TOL)


def test_the_route_loss_alone_learns_the_demonstrated_order(tmp_path):
    from vrlpap_jax.inference import load_run
    from vrlpap_jax.testing import class_mean_costs
    from vrlpap_jax.training import train

    costs = [0.0, 1.0, 2.0]
    demos, worlds = preference_demos(CAL, procedural_class_tiles(3), costs, step_m=0.2)
    config = load_config("tiny", ["triplets.route_pairs_per_demo=64", "train.route_weight=1.0",
                                  "train.local_cost_weight=0", "train.vis_steps=100", "train.cost_steps=400",
                                  "train.learning_rate=0.003", "train.progress=false"])
    result = train(config, demos, tmp_path / "run")
    last = result.metrics[-1]
    assert last["phase"] == "cost" and last["route_order"] > 0.9 and last["route_valid_fraction"] == 1.0
    means = class_mean_costs(load_run(tmp_path / "run"), worlds, CAL, config.tiles.patch)
    assert means[0] < means[1] < means[2]

