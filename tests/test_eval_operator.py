"""The safety operator on constructed runs."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sim.eval.metrics import point_to_polyline_distance
from sim.eval.operator import (
    COLLISION,
    NO_INTERVENTION,
    NO_PROGRESS,
    UNSAFE_TERRAIN,
    OperatorConfig,
    goal_arc_m,
    operator_init,
    operator_step,
    pose_on_reference,
    project_to_reference,
)

REFERENCE = jnp.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])  # 20 m, an L
CONFIG = OperatorConfig(stuck_s=5.0, progress_m=0.5, recovery_ahead_m=1.0)
step = jax.jit(lambda *a: operator_step(CONFIG, *a))


def run(poses, times, collided=None, unsafe=None):
    n = len(poses)
    collided = np.zeros(n, bool) if collided is None else collided
    unsafe = np.zeros(n, bool) if unsafe is None else unsafe
    state, reasons, continued = operator_init(), [], []
    for p, t, c, u in zip(poses, times, collided, unsafe, strict=True):
        state, reason, pose = step(state, REFERENCE, jnp.asarray(p, jnp.float32), jnp.float32(t), c, u)
        reasons.append(int(reason))
        continued.append(np.asarray(pose))
    return state, reasons, continued


def test_projection_matches_polyline_distance():
    pts = np.random.default_rng(0).uniform(-2, 12, (50, 2))
    d = [float(project_to_reference(REFERENCE, jnp.asarray(p, jnp.float32))[1]) for p in pts]
    np.testing.assert_allclose(d, point_to_polyline_distance(pts, np.asarray(REFERENCE)), atol=1e-5)
    s, _ = project_to_reference(REFERENCE, jnp.array([10.5, 4.0]))
    assert abs(float(s) - 14.0) < 1e-5  # 10 m along the first leg, 4 m up the second
    np.testing.assert_allclose(np.asarray(pose_on_reference(REFERENCE, jnp.float32(14.0))), [10, 4, np.pi / 2],
                               atol=1e-6)


def test_a_run_that_follows_the_reference_needs_no_intervention():
    s = np.linspace(0, 20, 81)
    poses = [np.asarray(pose_on_reference(REFERENCE, jnp.float32(v))) + [0, 0.3, 0] for v in s]
    state, reasons, _ = run(poses, s / 1.0)
    assert set(reasons) == {NO_INTERVENTION} and int(state.interventions) == 0


def test_collision_and_unsafe_terrain_put_the_robot_back_ahead_on_the_reference():
    poses = [[1.0, 0.0, 0.0], [3.0, 0.2, 0.0], [4.0, 1.0, 0.0], [6.0, 0.0, 0.0], [7.0, -2.0, 0.0]]
    collided = np.array([False, False, True, False, False])
    unsafe = np.array([False, False, False, False, True])
    state, reasons, continued = run(poses, np.arange(5.0), collided, unsafe)
    assert reasons == [NO_INTERVENTION, NO_INTERVENTION, COLLISION, NO_INTERVENTION, UNSAFE_TERRAIN]
    np.testing.assert_allclose(continued[2], [5.0, 0.0, 0.0], atol=1e-5)  # best 4.0 + 1.0 ahead
    np.testing.assert_allclose(continued[4], [8.0, 0.0, 0.0], atol=1e-5)  # best 7.0 + 1.0 ahead
    np.testing.assert_allclose(continued[3], poses[3])
    assert int(state.interventions) == 2


def test_no_progress_for_too_long_is_an_intervention():
    poses = [[2.0, 0.0, 0.0]] * 8
    state, reasons, continued = run(poses, np.arange(8.0))
    assert reasons[:5] == [NO_INTERVENTION] * 5 and reasons[5] == NO_PROGRESS
    np.testing.assert_allclose(continued[5], [3.0, 0.0, 0.0], atol=1e-5)
    assert int(state.interventions) == 1  # the timer restarts after the intervention


def test_a_lap_back_to_the_start_is_not_done_at_the_start():
    """An 80 m square lap ends where it starts: a global projection would put the robot at the end
    (s = 80) as soon as it is nearer the closing leg; the operator's window (30 m ahead) keeps it at
    the start, and it still sees the lap completed when the robot drives it."""
    lap = jnp.array([[0.0, 0.0], [20.0, 0.0], [20.0, 20.0], [0.0, 20.0], [0.0, 0.0]])
    lap_step = jax.jit(lambda *a: operator_step(CONFIG, *a))
    near_closing_leg = jnp.array([0.0, 0.5, -np.pi / 2])  # at the start, on the closing leg's line
    state, reason, _ = lap_step(operator_init(), lap, near_closing_leg, jnp.float32(0.1), False, False)
    assert float(state.best_progress_m) < 1.0 and int(reason) == NO_INTERVENTION
    s = np.linspace(0, 80, 321)
    state = operator_init()
    for v, t in zip(s, s / 1.0, strict=True):
        state, reason, _ = lap_step(state, lap, pose_on_reference(lap, jnp.float32(v)), jnp.float32(t), False, False)
        assert int(reason) == NO_INTERVENTION
    # The last sample is the start itself (s = 0 or 80): the window behind leaves only the end.
    assert float(state.best_progress_m) == pytest.approx(80.0, abs=1e-4)


def spur_route(length_m=10.0, gap_m=0.6, spacing_m=0.25):
    """A route in along y = 0 and back out along y = gap_m (a lap's goal at the end of a spur), its
    points spacing_m apart, as planned routes are."""
    x = np.arange(0.0, length_m + 1e-9, spacing_m)
    return jnp.asarray(np.concatenate([np.stack([x, 0 * x], -1), np.stack([x[::-1], gap_m + 0 * x], -1)]), jnp.float32)


def drive_along(route, config, xy, speed=1.0, goal=None, tolerance_m=0.6):
    """The operator's reasons for a robot at the points xy (N, 2), one every (step / speed) s; with
    a goal, progress counts up to it until the robot comes within tolerance_m, as in an episode."""
    op_step = jax.jit(lambda *a: operator_step(config, *a))
    state, reasons, t, reached = operator_init(), [], 0.0, goal is None
    for a, b in itertools.pairwise(xy):
        t += float(np.linalg.norm(b - a)) / speed
        goal_m = jnp.inf if reached else goal_arc_m(config, state, route, jnp.asarray(goal, jnp.float32))
        state, reason, _ = op_step(state, route, jnp.asarray([*b, 0.0], jnp.float32), jnp.float32(t), False, False,
                                   goal_m)
        reasons.append(int(reason))
        reached = reached or np.linalg.norm(b - goal) < tolerance_m
    return reasons


def test_driving_back_out_of_a_spur_is_progress():
    """Out of a spur the robot drives nearer the way in (y = 0.2) than the way out (y = 0.6). Looked
    for anywhere behind, its progress would be on the way in, shrinking: "no progress" after
    stuck_s, though it follows its route out. The window behind keeps it on the way out."""
    route = spur_route()
    x = np.arange(0.0, 10.0, 0.1)
    xy = np.concatenate([np.stack([x, 0 * x], -1), np.stack([x[::-1], 0.2 + 0 * x], -1)])
    assert set(drive_along(route, CONFIG, xy)) == {NO_INTERVENTION}
    unbounded = OperatorConfig(stuck_s=5.0, progress_m=0.5, recovery_ahead_m=1.0, window_behind_m=np.inf)
    assert NO_PROGRESS in drive_along(route, unbounded, xy)


def test_on_the_way_into_a_spur_progress_stops_at_its_goal():
    """On the way in the robot drives nearer the way out (y = 0.45). Progress looked for up to
    30 m ahead jumps onto the way out and then waits there while the robot drives on to the goal,
    turns and comes back: "no progress". Counted up to the goal, it is driven in and out."""
    route = spur_route()
    x = np.arange(0.0, 10.0, 0.1)
    xy = np.concatenate([np.stack([x, 0.45 + 0 * x], -1), [[10.0, 0.0]] * 30,  # 3 s turning at the goal
                         np.stack([x[::-1], 0.45 + 0 * x], -1)])
    assert NO_PROGRESS in drive_along(route, CONFIG, xy)
    assert set(drive_along(route, CONFIG, xy, goal=np.array([10.0, 0.0]))) == {NO_INTERVENTION}


def test_an_intervention_before_a_goal_puts_the_robot_back_at_most_on_the_goal():
    route = spur_route()
    state = operator_init()
    for x in np.arange(0.0, 9.71, 0.1):
        state, _, _ = step(state, route, jnp.array([x, 0.0, 0.0], jnp.float32), jnp.float32(x), False, False,
                           goal_arc_m(CONFIG, state, route, jnp.array([10.0, 0.0])))
    state, reason, pose = step(state, route, jnp.array([9.7, 0.0, 0.0], jnp.float32), jnp.float32(9.8), True, False,
                               goal_arc_m(CONFIG, state, route, jnp.array([10.0, 0.0])))
    assert int(reason) == COLLISION
    np.testing.assert_allclose(np.asarray(pose[:2]), [10.0, 0.0], atol=1e-5)  # 1 m ahead would be on the way out


def test_driving_back_along_the_way_in_is_no_progress():
    """The window behind does not turn a robot driving the wrong way along its route into progress."""
    route = jnp.asarray(np.stack([np.arange(0.0, 20.0, 0.25), np.zeros(80)], -1), jnp.float32)
    x = np.concatenate([np.arange(0.0, 10.0, 0.1), np.arange(10.0, 0.0, -0.1)])
    reasons = drive_along(route, CONFIG, np.stack([x, 0 * x], -1))
    assert reasons[:99] == [NO_INTERVENTION] * 99 and NO_PROGRESS in reasons[99:]
