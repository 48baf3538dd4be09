"""The simulated lidar against a NumPy ray-marching reference, and the odometry drift model."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from sim.world import lidar as ld
from sim.world import odometry as od
from sim.world import worlds as wl
from vrlpap_jax import geometry
from vrlpap_jax.lidar import LidarSpec, scan_to_points

RANGE_TOL_M = 2e-3  # lidar vs the NumPy reference (its bisection stops at 1e-5 m; float32 ranges)
SPEC = LidarSpec(num_beams=90, range_max_m=8.0, offset_m=(0.1, 0.0))


@pytest.fixture(scope="module")
def base():
    return wl.make_world("park", seed=0, size_m=12.0, texture_px=16, max_obstacles=6)


@pytest.fixture(scope="module")
def scan():
    return jax.jit(ld.lidar_scan, static_argnums=2)


def world_with(base, obstacles):
    """base with the given obstacles [(kind, x, y, sx, sy, yaw)] in its first slots, the rest empty."""
    K = base.max_obstacles
    kind = np.zeros(K, np.int32)
    xy, size, yaw = np.zeros((K, 2), np.float32), np.zeros((K, 2), np.float32), np.zeros(K, np.float32)
    for i, (k, x, y, sx, sy, a) in enumerate(obstacles):
        kind[i], xy[i], size[i], yaw[i] = k, (x, y), (sx, sx if k == wl.CYLINDER else sy), a
    return base.replace(obstacle_kind=jnp.asarray(kind), obstacle_xy=jnp.asarray(xy),
                        obstacle_size=jnp.asarray(size), obstacle_yaw=jnp.asarray(yaw))


def numpy_inside(p, obstacles):
    """(N,) bool: points (N, 2) inside any footprint (independent of the JAX code)."""
    inside = np.zeros(len(p), bool)
    for k, x, y, sx, sy, a in obstacles:
        d = p - [x, y]
        if k == wl.CYLINDER:
            inside |= np.hypot(d[:, 0], d[:, 1]) <= sx
        else:
            u = np.cos(a) * d[:, 0] + np.sin(a) * d[:, 1]
            v = -np.sin(a) * d[:, 0] + np.cos(a) * d[:, 1]
            inside |= (np.abs(u) <= sx) & (np.abs(v) <= sy)
    return inside


def reference_scan(obstacles, pose, spec, step=0.002):
    """March each beam in 2 mm steps to the first sample inside a footprint, then bisect."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    origin = np.array([pose[0] + c * spec.offset_m[0] - s * spec.offset_m[1],
                       pose[1] + s * spec.offset_m[0] + c * spec.offset_m[1]])
    out = []
    t = np.arange(0.0, spec.range_max_m + step, step)
    for angle in pose[2] + spec.angles().astype(np.float64):
        d = np.array([np.cos(angle), np.sin(angle)])
        hit = numpy_inside(origin + t[:, None] * d, obstacles)
        if not hit.any():
            out.append(spec.range_max_m)
            continue
        i = int(np.argmax(hit))
        if i == 0:
            out.append(0.0)
            continue
        lo, hi = t[i - 1], t[i]
        while hi - lo > 1e-5:
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if numpy_inside((origin + mid * d)[None], obstacles)[0] else (mid, hi)
        out.append(min(hi, spec.range_max_m))
    return np.asarray(out)


obstacle = st.tuples(st.sampled_from([wl.CYLINDER, wl.BOX]), st.floats(-5, 5), st.floats(-5, 5),
                     st.floats(0.1, 1.0), st.floats(0.1, 1.0), st.floats(-3.2, 3.2))


@settings(max_examples=15, deadline=None)
@given(st.lists(obstacle, min_size=1, max_size=6), st.floats(-1, 1), st.floats(-1, 1), st.floats(-3.2, 3.2))
def test_lidar_matches_ray_marching(base, scan, obstacles, x, y, theta):
    world = world_with(base, obstacles)
    pose = np.array([x, y, theta])
    # A sensor on a footprint's boundary may count as inside or not: keep 1 cm away from them.
    sensor = np.array([x + np.cos(theta) * SPEC.offset_m[0], y + np.sin(theta) * SPEC.offset_m[0]])
    ring = sensor + 0.01 * np.stack([np.cos(np.arange(8) * np.pi / 4), np.sin(np.arange(8) * np.pi / 4)], -1)
    assume(len(set(numpy_inside(np.vstack([sensor, ring]), obstacles).tolist())) == 1)
    got = np.asarray(scan(world, jnp.asarray(pose, jnp.float32), SPEC), float)
    ref = reference_scan(obstacles, pose, SPEC)
    # A beam grazing a corner within the marching step may go either way: compare the rest.
    graze = np.abs(got - ref) > RANGE_TOL_M
    assert graze.sum() <= 1, (got[graze], ref[graze])


def test_beam_angles_follow_the_spec(base, scan):
    # One post 3 m to the robot's left (+y) with the robot facing +x: beam at +90 degrees sees it.
    world = world_with(base, [(wl.CYLINDER, 0.0, 3.0, 0.2, 0.2, 0.0)])
    spec = LidarSpec(num_beams=360, range_max_m=10.0)
    ranges = np.asarray(scan(world, jnp.zeros(3), spec))
    angles = spec.angles()
    i = int(np.argmin(ranges))
    assert angles[i] == pytest.approx(np.pi / 2, abs=np.deg2rad(1.01))
    assert ranges[i] == pytest.approx(2.8, abs=1e-4)
    points, hit = scan_to_points(spec, jnp.asarray(ranges))
    np.testing.assert_allclose(np.asarray(points)[i], [0.0, 2.8], atol=0.05)
    assert int(np.sum(np.asarray(hit))) < 15


def test_no_obstacles_and_inside(base, scan):
    empty = world_with(base, [])
    assert np.all(np.asarray(scan(empty, jnp.zeros(3), SPEC)) == SPEC.range_max_m)
    inside = world_with(base, [(wl.BOX, 0.1, 0.0, 0.5, 0.5, 0.3)])
    assert np.all(np.asarray(scan(inside, jnp.zeros(3), SPEC)) == 0.0)


def test_lidar_vmaps_over_poses_and_worlds(base, scan):
    a = world_with(base, [(wl.CYLINDER, 2.0, 0.0, 0.3, 0.3, 0.0)])
    b = world_with(base, [(wl.BOX, -2.0, 1.0, 0.5, 0.2, 0.4)])
    poses = jnp.asarray([[0.0, 0.0, 0.0], [0.5, -0.5, 1.0]], jnp.float32)
    batched = jax.vmap(ld.lidar_scan, in_axes=(None, 0, None))(a, poses, SPEC)
    for i in range(2):
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(scan(a, poses[i], SPEC)), atol=1e-5)
    stack = wl.stack_worlds([a, b], share_textures=True)
    per_world = jax.vmap(ld.lidar_scan, in_axes=(wl.world_in_axes(stack), 0, None))(stack, poses, SPEC)
    np.testing.assert_allclose(np.asarray(per_world[1]), np.asarray(scan(b, poses[1], SPEC)), atol=1e-5)
    with jax.disable_jit():
        eager = ld.lidar_scan(a, poses[1], SPEC)
    np.testing.assert_allclose(np.asarray(eager), np.asarray(scan(a, poses[1], SPEC)), atol=1e-5)


def test_generated_world_scan_sees_its_trees():
    world = wl.make_world("campus", seed=1, texture_px=16)
    k = int(np.argmax(np.asarray(world.obstacle_kind) == wl.CYLINDER))
    centre, r = np.asarray(world.obstacle_xy[k]), float(world.obstacle_size[k, 0])
    pose = jnp.asarray([centre[0] - r - 1.5, centre[1], 0.0], jnp.float32)
    spec = LidarSpec(num_beams=361, angle_min_rad=-np.pi, angle_max_rad=np.pi)
    ranges = np.asarray(ld.lidar_scan(world, pose, spec))
    forward = int(np.argmin(np.abs(spec.angles())))
    assert ranges[forward] <= 1.5 + 1e-3
    assert float(ld.clearance(world, pose, spec)) <= 1.5 + 1e-3
    d = float(wl.obstacle_distance(world, pose[:2]))
    assert float(ld.clearance(world, pose, spec)) >= d - 1e-3  # no return nearer than the nearest footprint


# --------------------------------------------------------------------------- odometry


def straight(n, length):
    x = np.linspace(0.0, length, n)
    return jnp.asarray(np.stack([x, np.zeros(n), np.zeros(n)], -1), jnp.float32)


def curvy(n=400):
    t = np.linspace(0, 2 * np.pi, n)
    pts = np.stack([5 * np.sin(t), 3 * np.sin(2 * t)], -1)
    heading = np.unwrap(np.arctan2(np.gradient(pts[:, 1]), np.gradient(pts[:, 0])))
    return jnp.asarray(np.column_stack([pts, heading]), jnp.float32)


def test_relative_pose_and_compose_invert_each_other():
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.uniform(-5, 5, (20, 3)), jnp.float32)
    b = jnp.asarray(rng.uniform(-5, 5, (20, 3)), jnp.float32)
    back = np.asarray(geometry.se2_compose(a, geometry.se2_between(a, b)))
    np.testing.assert_allclose(back[:, :2], np.asarray(b)[:, :2], atol=1e-5)
    np.testing.assert_allclose(np.cos(back[:, 2] - np.asarray(b)[:, 2]), 1.0, atol=1e-6)
    # Against homogeneous 3x3 matrices in NumPy.
    def mat(p):
        c, s = np.cos(p[2]), np.sin(p[2])
        return np.array([[c, -s, p[0]], [s, c, p[1]], [0, 0, 1]])
    for i in range(5):
        rel = np.linalg.inv(mat(np.asarray(a[i], float))) @ mat(np.asarray(b[i], float))
        got = np.asarray(geometry.se2_between(a[i], b[i]))
        np.testing.assert_allclose(got[:2], rel[:2, 2], atol=1e-5)
        assert got[2] == pytest.approx(np.arctan2(rel[1, 0], rel[0, 0]), abs=1e-5)


def test_zero_noise_odometry_is_the_true_pose():
    truth = curvy()
    odom = od.odometry_track(jax.random.key(0), truth, od.OdometryNoise().scaled(0.0))
    np.testing.assert_allclose(np.asarray(odom)[:, :2], np.asarray(truth)[:, :2], atol=1e-4)
    np.testing.assert_allclose(np.cos(np.asarray(odom)[:, 2] - np.asarray(truth)[:, 2]), 1.0, atol=1e-6)


def test_odometry_is_deterministic_under_a_key():
    truth, noise = curvy(), od.OdometryNoise()
    track = jax.jit(od.odometry_track, static_argnums=2)
    a, b = track(jax.random.key(3), truth, noise), track(jax.random.key(3), truth, noise)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.allclose(np.asarray(a), np.asarray(track(jax.random.key(4), truth, noise)))


def test_drift_grows_with_distance_as_the_model_says():
    """Monte Carlo over 400 runs on a straight 40 m drive: the along-track error's mean is the
    scale bias times the distance, its std grows with sqrt(distance); the heading bias bends the
    track sideways, so the lateral error grows faster than linearly."""
    noise = dataclasses.replace(od.OdometryNoise(), heading_std_per_sqrt_m=0.0, heading_bias_per_m=0.0)
    truth = straight(401, 40.0)  # 10 cm steps
    keys = jax.random.split(jax.random.key(0), 400)
    runs = np.asarray(jax.jit(jax.vmap(od.odometry_track, in_axes=(0, None, None)), static_argnums=2)(
        keys, truth, noise))
    err = runs[:, :, 0] - np.asarray(truth)[None, :, 0]
    for i, dist in ((100, 10.0), (400, 40.0)):
        assert err[:, i].mean() == pytest.approx(noise.scale_bias * dist, abs=4 * noise.translation_std_per_sqrt_m
                                                 * np.sqrt(dist) / np.sqrt(400))
        assert err[:, i].std() == pytest.approx(noise.translation_std_per_sqrt_m * np.sqrt(dist), rel=0.15)
    assert err[:, 400].std() / err[:, 100].std() == pytest.approx(2.0, rel=0.2)

    biased = od.OdometryNoise().scaled(0.0)
    biased = dataclasses.replace(biased, heading_bias_per_m=0.01)
    one = np.asarray(od.odometry_track(jax.random.key(0), truth, biased))
    lateral = one[:, 1]
    # Heading error b * d turns into lateral error ~ b d^2 / 2.
    assert lateral[400] == pytest.approx(0.01 * 40.0**2 / 2, rel=0.05)
    assert lateral[400] > 10 * lateral[100]


def test_odometry_step_matches_numpy_composition():
    noise = od.OdometryNoise()
    key = jax.random.key(7)
    pose = jnp.array([1.0, 2.0, 0.5])
    delta = jnp.array([0.2, 0.01, 0.05])
    got = np.asarray(od.odometry_step(key, pose, delta, noise))
    reported = np.asarray(od.noisy_delta(key, delta, noise), float)
    c, s = np.cos(0.5), np.sin(0.5)
    expected = [1.0 + c * reported[0] - s * reported[1], 2.0 + s * reported[0] + c * reported[1], 0.5 + reported[2]]
    np.testing.assert_allclose(got, expected, atol=1e-6)


NOISE = ld.LidarNoise(range_std_m=0.05, dropout_rate=0.1)


def numpy_noisy_ranges(ranges, normal, uniform, noise, range_max):
    """The noise model written in NumPy from the same standard draws."""
    noisy = np.clip(ranges + noise.range_std_m * normal, 0.0, range_max)
    keep = (ranges < range_max) & (uniform >= noise.dropout_rate)
    return np.where(keep, noisy, range_max)


def test_lidar_noise_matches_numpy_from_the_same_draws(base, scan):
    world = world_with(base, [(wl.CYLINDER, 3.0, 0.0, 0.5, 0.5, 0.0)])
    truth = np.asarray(scan(world, jnp.array([0.0, 0.0, 0.0]), SPEC))
    key = jax.random.key(5)
    got = np.asarray(jax.jit(ld.noisy_ranges, static_argnums=(2, 3))(key, jnp.asarray(truth), NOISE, SPEC.range_max_m))
    range_key, drop_key = jax.random.split(key)
    normal = np.asarray(jax.random.normal(range_key, truth.shape))
    uniform = np.asarray(jax.random.uniform(drop_key, truth.shape))
    np.testing.assert_allclose(got, numpy_noisy_ranges(truth, normal, uniform, NOISE, SPEC.range_max_m), atol=1e-6)


def test_lidar_noise_statistics():
    """20,000 scans of 90 beams, 2/3 of them returns at 3 m: dropouts are lost at the configured rate
    (within 5 binomial sigmas), kept returns have mean 3 m and std range_std_m, misses stay misses."""
    truth = jnp.where(jnp.arange(90) < 60, 3.0, SPEC.range_max_m)
    keys = jax.random.split(jax.random.key(0), 20_000)
    scans = np.asarray(jax.jit(jax.vmap(ld.noisy_ranges, in_axes=(0, None, None, None)), static_argnums=(2, 3))(
        keys, truth, NOISE, SPEC.range_max_m))
    hits, misses = scans[:, :60], scans[:, 60:]
    assert np.all(misses == SPEC.range_max_m)
    lost = hits == SPEC.range_max_m
    n, p = lost.size, NOISE.dropout_rate
    assert abs(lost.mean() - p) < 5 * np.sqrt(p * (1 - p) / n)
    kept = hits[~lost] - 3.0
    sigma = NOISE.range_std_m
    assert abs(kept.mean()) < 5 * sigma / np.sqrt(kept.size)
    assert kept.std() == pytest.approx(sigma, rel=5 * np.sqrt(2 / kept.size))  # std of the sample std ~ sigma/sqrt(2n)
    perfect = ld.noisy_ranges(keys[0], truth, ld.LidarNoise(0.0, 0.0), SPEC.range_max_m)
    np.testing.assert_array_equal(np.asarray(perfect), np.asarray(truth))


def test_odometry_slips_more_on_grass_and_mud_than_on_pavers():
    """The slip factor against its formula in NumPy over the worlds' friction table, and the noise it
    scales: the along-track error std of 4,000 one-metre steps is slip x translation_std on each ground."""
    noise = od.OdometryNoise()
    friction = {c: wl.DEFAULT_FRICTION[c] for c in ("pavers", "grass", "mud")}
    slip = {c: float(od.slip_factor(jnp.float32(f), noise)) for c, f in friction.items()}
    for c, f in friction.items():
        assert slip[c] == pytest.approx(1 + noise.slip_gain * (1 / f - 1), rel=1e-6)
    assert slip["pavers"] == pytest.approx(1.0) and slip["mud"] > 2 * slip["grass"] > 2.5 * slip["pavers"]
    keys = jax.random.split(jax.random.key(1), 4000)
    step = jnp.array([1.0, 0.0, 0.0])
    delta = jax.jit(jax.vmap(od.noisy_delta, in_axes=(0, None, None, None)), static_argnums=2)
    for s in slip.values():
        forward = np.asarray(delta(keys, step, noise, jnp.float32(s)))[:, 0] - 1.0
        assert forward.mean() == pytest.approx(s * noise.scale_bias, abs=5 * s * noise.translation_std_per_sqrt_m / 63)
        assert forward.std() == pytest.approx(s * noise.translation_std_per_sqrt_m, rel=0.06)
