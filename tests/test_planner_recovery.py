"""The planner's recovery (PlannerConfig.backup_m, turn_within_rad, turn_beyond_rad): with no forward
arc free it backs straight up while its rear is free, turns on the spot towards the goal, then plans
forward again; with the goal behind it brakes and turns on the spot. Geometric planner, kinematic
closed loop."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from planner_reference import circle_scan, ref_contact, unicycle

from vrlpap_jax.config import load_config
from vrlpap_jax.planner import make_planner

PCFG = dataclasses.replace(load_config("default").planner, backup_m=0.5, backup_speed_mps=0.3,
                           turn_within_rad=0.5, turn_beyond_rad=math.pi)
IMAGE = jnp.zeros((1, 1, 3), jnp.uint8)  # geometric: the image is ignored
PLANNER = make_planner(PCFG, None)
STEP = jax.jit(PLANNER.step)
STILL = jax.jit(make_planner(dataclasses.replace(PCFG, backup_m=0.0), None).step)
SHORT_NO_TURN = jax.jit(make_planner(dataclasses.replace(PCFG, backup_m=0.3, turn_within_rad=math.pi),
                                     None).step)


# Turns to a goal behind (more than 90 degrees off the heading), no backup.
TURN_CFG = dataclasses.replace(PCFG, backup_m=0.0, turn_beyond_rad=math.pi / 2)
TURN = jax.jit(make_planner(TURN_CFG, None).step)
FAR = np.array([50.0, 50.0])  # a post out of the lidar's range: open ground


def drive(step, pose, centre, radius, goal, ticks, speed=0.0, until_goal=False):
    """Kinematic closed loop from `speed` m/s straight ahead; returns the poses (T + 1, 3) and
    commands (T, 2), T = ticks, or fewer with until_goal once within the goal tolerance."""
    state, poses, commands = PLANNER.init().replace(command=jnp.array([speed, 0.0], jnp.float32)), [pose], []
    for _ in range(ticks):
        if until_goal and np.linalg.norm(pose[:2] - goal) < PCFG.goal_tolerance_m:
            break
        scan = jnp.asarray(circle_scan(PCFG.lidar, pose, centre, radius))
        state, command = step(None, state, IMAGE, jnp.asarray(pose, jnp.float32), scan, jnp.asarray(goal, jnp.float32))
        pose = unicycle(pose, np.asarray(command, float), PCFG.control_period_s)
        poses.append(pose)
        commands.append(np.asarray(command, float))
    return np.array(poses), np.array(commands)


def gap_to_post(poses, centre, radius):
    """Distance (T,) from the robot's footprint (no margin) to the post's surface."""
    half = np.array([0.5 * PCFG.footprint_length_m, 0.5 * PCFG.footprint_width_m])
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    d = centre - poses[:, :2]
    rel = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
    return np.linalg.norm(np.maximum(np.abs(rel) - half, 0), axis=-1) - radius


# The robot faces a post whose surface is 0.34 m ahead of its centre, 0.035 m beyond the front of
# its margin-grown footprint: no forward arc can move min_free_length_m (every one sweeps the front
# into it), where a robot creeping up to an obstacle stops (a validation lap's stall: the tree's
# surface 0.36 m from the robot's centre). The goal lies to its left, as on a route that turns there.
POST, RADIUS, GOAL = np.array([0.54, 0.0]), 0.2, np.array([0.0, 5.0])


def test_without_a_backup_the_robot_stays_stuck_against_the_post():
    _, commands = drive(STILL, np.zeros(3), POST, RADIUS, GOAL, 40)
    np.testing.assert_array_equal(commands, 0.0)


def test_the_recovery_frees_the_robot_and_it_reaches_the_goal_without_touching_the_post():
    poses, commands = drive(STEP, np.zeros(3), POST, RADIUS, GOAL, 200)
    reversed_m = -np.sum(np.minimum(commands[:, 0], 0.0)) * PCFG.control_period_s
    assert PCFG.backup_m - PCFG.min_free_length_m <= reversed_m <= PCFG.backup_m + 0.05
    assert np.all(commands[:, 0] >= -PCFG.backup_speed_mps - 1e-6)
    assert np.all(commands[commands[:, 0] < 0, 1] == 0.0)  # straight back
    spin = (commands[:, 0] == 0) & (commands[:, 1] != 0)
    assert np.all(commands[spin, 1] == PCFG.turn_speed_radps)  # towards the goal, on its left
    first_forward = np.argmax(commands[:, 0] > 0)
    bearing = np.arctan2(GOAL[1] - poses[first_forward, 1], GOAL[0] - poses[first_forward, 0]) - poses[first_forward, 2]
    assert spin.any() and abs(bearing) <= PCFG.turn_within_rad + PCFG.turn_speed_radps * PCFG.control_period_s
    assert np.linalg.norm(poses[-1, :2] - GOAL) < PCFG.goal_tolerance_m + 0.05
    assert gap_to_post(poses, POST, RADIUS).min() > 0.0


def test_a_short_backup_without_a_turn_drives_back_into_the_post():
    """What the turn is for (a validation lap's stall): backed up 0.3 m and still facing the post,
    the planner takes the arc back into it and backs up again and again."""
    poses, commands = drive(SHORT_NO_TURN, np.zeros(3), POST, RADIUS, GOAL, 150)
    backups = np.sum(np.diff((commands[:, 0] < 0).astype(int)) == 1) + (commands[0, 0] < 0)
    assert backups >= 3
    assert np.linalg.norm(poses[-1, :2] - GOAL) > 4.0


def test_no_backup_at_the_goal_or_with_the_rear_blocked():
    behind = np.array([-0.35, 0.0])  # a second post, its surface 0.025 m behind the margin-grown footprint
    pose = np.zeros(3)
    scan = np.minimum(circle_scan(PCFG.lidar, pose, POST, RADIUS), circle_scan(PCFG.lidar, pose, behind, 0.02))
    state = PLANNER.init()
    for _ in range(5):
        state, command = STEP(None, state, IMAGE, jnp.zeros(3), jnp.asarray(scan), jnp.asarray(GOAL, jnp.float32))
        np.testing.assert_array_equal(np.asarray(command), 0.0)
    state = PLANNER.init()
    for _ in range(5):  # boxed in by the post, but at the goal: stop
        scan = jnp.asarray(circle_scan(PCFG.lidar, pose, POST, RADIUS))
        state, command = STEP(None, state, IMAGE, jnp.zeros(3), scan, jnp.asarray([0.05, 0.0], jnp.float32))
        np.testing.assert_array_equal(np.asarray(command), 0.0)


def test_a_goal_behind_is_turned_to_on_the_spot_not_looped_round():
    """Where the route doubles back (a validation lap's goal in a corner), the robot driving at
    1 m/s has its goal behind it: without the turn it loops wide round; with it, it brakes along the
    arcs it chooses, turns on the spot, and drives straight there."""
    goal = np.array([-3.0, 0.3])
    loop, _ = drive(STILL, np.zeros(3), FAR, 0.1, goal, 200, speed=1.0, until_goal=True)
    poses, commands = drive(TURN, np.zeros(3), FAR, 0.1, goal, 200, speed=1.0, until_goal=True)
    for p in (loop, poses):
        assert np.linalg.norm(p[-1, :2] - goal) < PCFG.goal_tolerance_m
    path_m = np.sum(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1))
    loop_m = np.sum(np.linalg.norm(np.diff(loop[:, :2], axis=0), axis=1))
    assert path_m < 4.0 < 2 * 4.0 < loop_m
    spin = (commands[:, 0] == 0) & (commands[:, 1] != 0)
    first_spin = np.argmax(spin)
    first_forward = first_spin + np.argmin(spin[first_spin:])
    braking = commands[:first_spin]
    speeds = np.concatenate([[1.0], braking[:, 0]])
    assert np.all(np.diff(speeds) >= -PCFG.max_decel_mps2 * PCFG.control_period_s - 1e-5)
    assert np.all(np.diff(speeds) <= 1e-6) and speeds[-1] <= 1e-3
    moving = braking[:, 0] > 1e-3
    curvature = braking[moving, 1] / braking[moving, 0]
    arcs = np.linspace(-PCFG.max_curvature, PCFG.max_curvature, PCFG.num_arcs)
    assert np.all(np.min(np.abs(curvature[:, None] - arcs), axis=1) < 1e-4)  # braking along candidate arcs
    assert np.all(commands[spin, 1] == PCFG.turn_speed_radps)  # the goal lies to the left of behind
    p = poses[first_forward]
    bearing = np.arctan2(goal[1] - p[1], goal[0] - p[0]) - p[2]
    assert abs(np.angle(np.exp(1j * bearing))) <= PCFG.turn_within_rad + PCFG.turn_speed_radps * PCFG.control_period_s
    assert np.all(commands[first_forward:, 0] > 0)


def beam_scan(pts):
    """Lidar ranges on the planner's beams for points (N, 2) (each on its nearest beam), and the
    points as the beams place them (M, 2)."""
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) > 0.01]
    angles = PCFG.lidar.angles()
    scan = np.full(len(angles), np.inf)
    for x, y in pts:
        k = int(np.argmin(np.abs(np.angle(np.exp(1j * (angles - np.arctan2(y, x)))))))
        scan[k] = min(scan[k], np.hypot(x, y))
    hit = np.isfinite(scan)
    return scan, np.stack([scan[hit] * np.cos(angles[hit]), scan[hit] * np.sin(angles[hit])], -1)


POINTS = hnp.arrays(np.float64, st.tuples(st.integers(1, 25), st.just(2)), elements=st.floats(-3, 3))


@settings(max_examples=25, deadline=None)
@given(pts=POINTS, left=st.floats(0.0, 0.5), v_now=st.floats(-0.3, 0.0), turning=st.booleans())
def test_never_backs_or_turns_into_an_obstacle(pts, left, v_now, turning):
    """Whatever the scan and the recovery's state, a reverse command can stop before any point
    behind (NumPy brute force on the mirrored footprint), and a turn on the spot has no point within
    the footprint's reach."""
    scan, on_beams = beam_scan(pts)
    state = PLANNER.init().replace(command=jnp.array([v_now, 0.0], jnp.float32),
                                   backup_left_m=jnp.asarray(left, jnp.float32), turning=jnp.asarray(turning))
    state, command = STEP(None, state, IMAGE, jnp.zeros(3), jnp.asarray(scan, jnp.float32),
                          jnp.asarray(GOAL, jnp.float32))
    v, omega = float(command[0]), float(command[1])
    assert v >= -PCFG.backup_speed_mps - 1e-6
    front, rear, hw = PCFG.footprint_box
    if v == 0 and omega != 0:
        assert np.all(np.hypot(on_beams[:, 0], on_beams[:, 1]) > np.hypot(max(front, rear), hw))
    if v < 0:
        stopping = v * v / (2 * PCFG.max_decel_mps2)
        behind = on_beams[on_beams[:, 0] <= 0]  # a point ahead of the centre the rear moves away from
        free = ref_contact(0.0, behind * [-1.0, 1.0], (rear, front, hw), stopping + 0.01, step=2e-3)
        assert np.all(free >= stopping - 2e-3)
        assert float(state.backup_left_m) < max(left, PCFG.backup_m)


@settings(max_examples=25, deadline=None)
@given(pts=POINTS, v_now=st.floats(0.0, 2.0), turning=st.booleans(), bearing=st.floats(-math.pi, math.pi),
       distance=st.floats(1.0, 6.0))
def test_with_the_goal_behind_it_brakes_then_turns_and_never_into_an_obstacle(pts, v_now, turning, bearing,
                                                                              distance):
    """With the goal more than turn_beyond_rad off the heading and nothing within the footprint's
    reach, the robot never speeds up: it brakes along an arc at up to max_decel, and from standstill
    turns on the spot towards the goal. With a point within reach it never turns on the spot."""
    scan, on_beams = beam_scan(pts)
    goal = distance * np.array([np.cos(bearing), np.sin(bearing)])
    state = PLANNER.init().replace(command=jnp.array([v_now, 0.0], jnp.float32), turning=jnp.asarray(turning))
    _, command = TURN(None, state, IMAGE, jnp.zeros(3), jnp.asarray(scan, jnp.float32), jnp.asarray(goal, jnp.float32))
    v, omega = float(command[0]), float(command[1])
    front, rear, hw = PCFG.footprint_box
    clear = np.all(np.hypot(on_beams[:, 0], on_beams[:, 1]) > np.hypot(max(front, rear), hw))
    if v == 0 and omega != 0:
        assert clear
    if clear and abs(bearing) > TURN_CFG.turn_beyond_rad + 1e-4:
        if v_now > 1e-3:
            assert 0 <= v <= max(v_now - PCFG.max_decel_mps2 * PCFG.control_period_s, 0.0) + 1e-5
            assert abs(omega) <= v * PCFG.max_curvature + 1e-5
        else:
            assert (v, omega) == (0.0, math.copysign(PCFG.turn_speed_radps, bearing))
