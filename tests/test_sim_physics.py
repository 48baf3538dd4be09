"""The MJX Jackal: model vs constants, skid-steer kinematics, MJX vs MuJoCo C, commanded arcs,
the speed cap, obstacle slots, terrain friction, and the closed-loop reset/step API.

One jitted, vmapped rollout (module fixture) serves every dynamic test: 7 robots in 3 worlds
through `env.reset_state` + `env.step` (physics, odometry, camera, lidar), with the batched MJX
model and its in_axes from `env.batched_model`.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.world import env
from sim.world.jackal import constants, load_model
from sim.world.render import RenderSpec, camera_rays
from sim.world.worlds import BOX, EMPTY, make_world, stack_worlds, world_in_axes
from vrlpap_jax.camera import jackal_calibration, scaled_calibration
from vrlpap_jax.lidar import LidarSpec

PHYSICS_HZ, CONTROL_HZ = 100, 10
PERIODS = 40  # 4 s of simulated time
COMPARE_PERIODS = 20  # MJX vs C compared after 200 physics steps
# MJX (float32) vs MuJoCo C (float64) after 200 steps of 10 ms with the same controls.
POSITION_TOL_M = 5e-3
YAW_TOL_RAD = 5e-3
ARC_RADIUS_RTOL = 0.15  # commanded v / omega vs the fitted radius (slip factor calibrated to ~10 %)
SPEED_RTOL = 0.03
START = np.array([10.0, 10.0, 0.0], np.float32)
BOX_X, BOX_HALF = 12.5, np.array([0.3, 0.6], np.float32)
LIDAR = LidarSpec(num_beams=36, angle_max_rad=float(np.pi * (1 - 2 / 36)))
REFERENCE_MU, MUD_MU = constants.REFERENCE_FRICTION, 0.35

# (world, v m/s, omega rad/s); worlds: 0 open ground, 1 a box ahead, 2 mud everywhere.
CASES = [(0, 1.0, 0.0), (0, 1.0, 0.5), (0, 0.5, -1.0), (0, 3.0, 0.0), (0, 0.0, 1.0), (1, 1.0, 0.0), (2, 1.0, 0.5)]


def _uniform_world(base, mu, obstacle=False):
    """`base` with one friction everywhere, no rolling resistance, and no obstacles or one box ahead."""
    kind = np.full(base.max_obstacles, EMPTY, np.int32)
    xy = np.zeros((base.max_obstacles, 2), np.float32)
    size = np.zeros((base.max_obstacles, 2), np.float32)
    if obstacle:
        kind[0], xy[0], size[0] = BOX, (BOX_X, START[1]), BOX_HALF
    return base.replace(friction=jnp.full_like(base.friction, mu), drag=jnp.zeros_like(base.drag),
                        obstacle_kind=jnp.asarray(kind), obstacle_xy=jnp.asarray(xy),
                        obstacle_size=jnp.asarray(size), obstacle_yaw=jnp.zeros_like(base.obstacle_yaw),
                        obstacle_height=jnp.full_like(base.obstacle_height, 0.8))


@pytest.fixture(scope="module")
def setup():
    base = make_world("park", 5, size_m=20.0, max_obstacles=4, texture_px=16)
    worlds = [_uniform_world(base, REFERENCE_MU), _uniform_world(base, REFERENCE_MU, True),
              _uniform_world(base, MUD_MU)]
    calibration = scaled_calibration(jackal_calibration(), 0.05)  # 64 x 36
    robot = env.Robot.create(box_slots=2, cylinder_slots=2, physics_hz=PHYSICS_HZ, control_hz=CONTROL_HZ)
    rays = camera_rays(calibration.camera(), jnp.asarray(calibration.base_from_camera, jnp.float32))
    sim = env.Sim(robot=robot, rays=rays, render=RenderSpec(aniso_taps=1), lidar=LIDAR,
                  odometry=env.OdometryNoise())
    return sim, worlds, calibration


@pytest.fixture(scope="module")
def rollout(setup):
    """Per case: qpos (PERIODS, nq) after each period, observations, the batched model, its in_axes."""
    sim, worlds, _ = setup
    robot_worlds = stack_worlds([worlds[w] for w, _, _ in CASES], share_textures=True)
    axes = world_in_axes(robot_worlds)
    commands = jnp.asarray([[v, w] for _, v, w in CASES], jnp.float32)
    starts = jnp.asarray(np.repeat(START[None], len(CASES), 0))
    model, model_axes = env.batched_model(sim.robot, robot_worlds, starts[:, :2])

    def one(m, world, start, command, key):
        state = env.reset_state(sim, world, start, key)
        _, obs0 = env.sense(sim, world, state)

        def body(s, _):
            s, obs = env.step(sim, world, s, command, m)
            return s, (s.data.qpos, obs)

        return obs0, jax.lax.scan(body, state, None, length=PERIODS)[1]

    keys = jax.random.split(jax.random.key(0), len(CASES))
    run = jax.jit(jax.vmap(one, in_axes=(model_axes, axes, 0, 0, 0)))
    obs0, (qpos, obs) = run(model, robot_worlds, starts, commands, keys)
    return {"qpos": np.asarray(qpos), "obs": jax.tree.map(np.asarray, obs), "obs0": jax.tree.map(np.asarray, obs0),
            "model": model, "model_axes": model_axes}


# --------------------------------------------------------------------------- model and kinematics


def test_model_matches_constants():
    model, ids = load_model(box_slots=1, cylinder_slots=1)
    assert np.isclose(model.body_subtreemass[ids.base_body], constants.TOTAL_MASS_KG)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    wheels = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in constants.WHEEL_JOINTS]
    xy = data.geom_xpos[wheels, :2]
    assert np.allclose(model.geom_size[wheels, 0], constants.WHEEL_RADIUS_M)
    assert np.isclose(xy[0, 0] - xy[1, 0], constants.WHEELBASE_M)  # front left - rear left
    assert np.isclose(xy[0, 1] - xy[2, 1], constants.TRACK_M)  # front left - front right
    assert np.allclose(model.actuator_ctrlrange, [-constants.MAX_WHEEL_RAD_S, constants.MAX_WHEEL_RAD_S], atol=1e-3)
    bumper = model.geom_size[ids.chassis_geom, 0]
    assert bumper >= 0.5 * np.hypot(constants.CHASSIS_LENGTH_M, constants.CHASSIS_WIDTH_M) - 1e-3
    assert model.geom_sameframe[list(ids.box_geoms + ids.cylinder_geoms)].tolist() == [0, 0]


def _wheel_speeds_reference(v, omega, slip):
    """NumPy skid-steer reference: clip, split by the effective track, scale both sides to the cap."""
    v = np.clip(v, -constants.MAX_SPEED_MPS, constants.MAX_SPEED_MPS)
    omega = np.clip(omega, -constants.MAX_YAW_RATE_RAD_S, constants.MAX_YAW_RATE_RAD_S)
    left, right = v - omega * constants.TRACK_M * slip / 2, v + omega * constants.TRACK_M * slip / 2
    s = max(1.0, abs(left) / constants.MAX_SPEED_MPS, abs(right) / constants.MAX_SPEED_MPS)
    return np.array([left, left, right, right]) / s / constants.WHEEL_RADIUS_M


@settings(max_examples=40, deadline=None)
@given(st.floats(-4, 4), st.floats(-6, 6), st.floats(1.0, 3.0))
def test_wheel_speeds_against_reference(v, omega, slip):
    got = np.asarray(env.wheel_speeds(jnp.array([v, omega], jnp.float32), slip))
    assert np.allclose(got, _wheel_speeds_reference(v, omega, slip), rtol=1e-5, atol=1e-4)
    assert np.all(np.abs(got) * constants.WHEEL_RADIUS_M <= constants.MAX_SPEED_MPS * (1 + 1e-6))
    back = np.asarray(env.body_command(jnp.asarray(got), slip))
    side = max(abs(v - omega * constants.TRACK_M * slip / 2), abs(v + omega * constants.TRACK_M * slip / 2))
    if side < constants.MAX_SPEED_MPS and abs(omega) < constants.MAX_YAW_RATE_RAD_S:
        assert np.allclose(back, [v, omega], atol=1e-4)  # below the limits the mapping inverts
    elif abs(v) < constants.MAX_SPEED_MPS and abs(omega) < constants.MAX_YAW_RATE_RAD_S:
        assert np.isclose(back[1] * v, back[0] * omega, atol=1e-4)  # scaled down: curvature kept


def test_wheel_speeds_jit_and_vmap():
    commands = jnp.array([[1.0, 0.3], [2.5, 0.0], [-0.5, 2.0]])
    stacked = np.stack([np.asarray(env.wheel_speeds(c)) for c in commands])
    assert np.allclose(np.asarray(jax.jit(jax.vmap(env.wheel_speeds))(commands)), stacked, atol=1e-6)


def test_pose_qpos_round_trip():
    poses = jnp.array([[1.0, -2.0, 0.3], [0.0, 0.0, -3.0], [5.0, 5.0, 3.1]])
    back = np.asarray(jax.vmap(lambda p: env.planar_pose(env.pose_qpos(p)))(poses))
    assert np.allclose(back, np.asarray(poses), atol=1e-6)


def test_batched_model_in_axes(setup, rollout):
    """Playground pattern: only the per-world fields carry the world axis; each row is that world's model."""
    sim, worlds, _ = setup
    model, axes = rollout["model"], rollout["model_axes"]
    batched = {name for name in env.BATCHED_FIELDS if getattr(axes, name) == 0}
    assert batched == set(env.BATCHED_FIELDS)
    assert axes.body_mass is None and model.body_mass.ndim == 1
    assert model.geom_pos.shape[0] == len(CASES)
    box_slot = sim.robot.ids.box_geoms[0]
    single = env.world_model(sim.robot, sim.robot.model, worlds[1], jnp.asarray(START[:2]))
    case = next(i for i, c in enumerate(CASES) if c[0] == 1)
    assert np.allclose(np.asarray(model.geom_pos[case, box_slot]), np.asarray(single.geom_pos[box_slot]))
    assert np.allclose(np.asarray(single.geom_pos[box_slot, :2]), [BOX_X, START[1]])
    assert np.allclose(np.asarray(single.geom_size[box_slot]), [*BOX_HALF, 0.4])
    assert np.asarray(model.geom_pos[0, box_slot, 2]) < -10  # world without obstacles: slot parked
    mud = next(i for i, c in enumerate(CASES) if c[0] == 2)
    assert np.isclose(float(model.geom_friction[mud, sim.robot.ids.floor_geom, 0]), MUD_MU)


# --------------------------------------------------------------------------- dynamics


def _mujoco_c_trajectory(sim, command, steps):
    """MuJoCo C on the same model and controls (the motor ramp of env.control_step), qpos per step."""
    m = sim.robot.mj_model()
    m.geom_friction[sim.robot.ids.floor_geom, 0] = REFERENCE_MU
    d = mujoco.MjData(m)
    d.qpos[:7] = np.asarray(env.pose_qpos(jnp.asarray(START)), float)
    mujoco.mj_forward(m, d)
    target = np.asarray(env.wheel_speeds(jnp.asarray(command, jnp.float32)), float)
    actuators = list(sim.robot.ids.left_actuators + sim.robot.ids.right_actuators)
    max_change = constants.MAX_WHEEL_ACCEL_RAD_S2 * m.opt.timestep
    out = []
    for _ in range(steps):
        d.ctrl[actuators] += np.clip(target - d.ctrl[actuators], -max_change, max_change)
        mujoco.mj_step(m, d)
        out.append(d.qpos.copy())
    return np.asarray(out)


@pytest.mark.parametrize("case", [0, 1, 2, 4])
def test_mjx_matches_mujoco_c(setup, rollout, case):
    sim, _, _ = setup
    _, v, w = CASES[case]
    steps = COMPARE_PERIODS * sim.robot.substeps
    c_qpos = _mujoco_c_trajectory(sim, (v, w), steps)
    for period in (COMPARE_PERIODS // 2, COMPARE_PERIODS):
        mjx_pose = np.asarray(env.planar_pose(jnp.asarray(rollout["qpos"][case, period - 1])))
        c_pose = np.asarray(env.planar_pose(jnp.asarray(c_qpos[period * sim.robot.substeps - 1])))
        assert np.linalg.norm(mjx_pose[:2] - c_pose[:2]) < POSITION_TOL_M, (period, mjx_pose, c_pose)
        assert abs(np.angle(np.exp(1j * (mjx_pose[2] - c_pose[2])))) < YAW_TOL_RAD, (period, mjx_pose, c_pose)


def _fit_circle(xy):
    """Algebraic (Kasa) least-squares circle: centre (2,), radius."""
    A = np.column_stack([2 * xy[:, 0], 2 * xy[:, 1], np.ones(len(xy))])
    b = np.sum(xy**2, axis=1)
    cx, cy, c = np.linalg.lstsq(A, b, rcond=None)[0]
    return np.array([cx, cy]), np.sqrt(c + cx**2 + cy**2)


@pytest.mark.parametrize("case", [1, 2])
def test_commanded_arc(rollout, case):
    """(v, omega) drives an arc of radius v / omega (after a 1.5 s transient) at speed v."""
    _, v, w = CASES[case]
    poses = rollout["obs"].true_pose[case, 15:]
    centre, radius = _fit_circle(poses[:, :2])
    assert abs(radius - v / abs(w)) < ARC_RADIUS_RTOL * v / abs(w), (radius, v / abs(w))
    # Turning the commanded way: the centre lies on the robot's left for omega > 0.
    heading = np.stack([np.cos(poses[0, 2]), np.sin(poses[0, 2])])
    to_centre = centre - poses[0, :2]
    assert np.sign(heading[0] * to_centre[1] - heading[1] * to_centre[0]) == np.sign(w)
    speed = rollout["obs"].velocity[case, 15:, 0]
    assert abs(np.mean(speed) - v) < SPEED_RTOL * v + 0.02


def test_straight_line_and_speed_cap(rollout):
    straight, capped = rollout["obs"].velocity[0, 20:], rollout["obs"].velocity[3, 20:]
    assert abs(np.mean(straight[:, 0]) - 1.0) < SPEED_RTOL
    assert np.max(np.abs(rollout["obs"].true_pose[0, :, 1] - START[1])) < 0.01  # no drift sideways
    assert np.max(capped[:, 0]) <= constants.MAX_SPEED_MPS * (1 + SPEED_RTOL)
    assert np.mean(capped[:, 0]) > constants.MAX_SPEED_MPS * (1 - SPEED_RTOL)


def test_spin_in_place(rollout):
    poses = rollout["obs"].true_pose[4]
    assert np.max(np.linalg.norm(poses[:, :2] - START[:2], axis=1)) < 0.1
    assert np.mean(rollout["obs"].velocity[4, 15:, 1]) > 0.7  # commanded 1 rad/s


def test_obstacle_stops_robot(rollout):
    """The bumper (sphere around the footprint) stops at the box; the same drive without it does not."""
    free_x = rollout["obs"].true_pose[0, -1, 0]
    blocked_x = rollout["obs"].true_pose[5, :, 0]
    contact_x = BOX_X - BOX_HALF[0] - constants.FOOTPRINT_RADIUS_M
    assert free_x > BOX_X + 1.0
    assert np.max(blocked_x) < contact_x + 0.05
    assert blocked_x[-1] > contact_x - 0.3  # it drove up to the box
    # The lidar saw the box straight ahead at the start (and nothing in the open world).
    ahead = int(np.argmin(np.abs(LIDAR.angles())))
    assert abs(rollout["obs0"].scan[5, ahead] - (BOX_X - BOX_HALF[0] - START[0])) < 0.02
    assert rollout["obs0"].scan[0, ahead] == pytest.approx(LIDAR.range_max_m)


def test_mud_is_slippery(rollout):
    """Same command, low friction: the wheels slide sideways more easily, so the robot turns faster."""
    grip = np.mean(rollout["obs"].velocity[1, 15:, 1])
    mud = np.mean(rollout["obs"].velocity[6, 15:, 1])
    assert mud > 1.2 * grip


def test_closed_loop_observations(setup, rollout):
    _, _, calibration = setup
    obs = rollout["obs"]
    assert obs.frame.shape == (len(CASES), PERIODS, calibration.height, calibration.width, 3)
    assert obs.frame.dtype == np.uint8 and obs.frame.std() > 1.0
    assert np.allclose(np.diff(obs.time_s[0]), 1.0 / CONTROL_HZ, atol=1e-5)
    # Odometry drifts but stays near the truth over 4 s (a few centimetres, not metres).
    err = np.linalg.norm(obs.odom_pose[:, :, :2] - obs.true_pose[:, :, :2], axis=-1)
    assert 0 < np.max(err) < 0.3
    assert np.all(rollout["obs0"].true_pose[:, :2] == START[:2])


def test_wheel_speed_errors_make_trials_differ_and_cost_nothing_when_off(setup):
    """Wheel-speed tracking errors: drawn from the state's key (same key, same drive; another key,
    another drive), unbiased (the mean drive stays the commanded one), and off at 0."""
    sim, worlds, _ = setup
    world = worlds[0]

    def final_pose(s, key):
        state = env.reset_state(s, world, jnp.asarray(START), key)
        state = jax.lax.scan(lambda st, _: (env.advance(s, world, st, jnp.array([1.0, 0.5])), None), state, None,
                             length=PERIODS)[0]
        return env.true_pose(state.data)

    keys = jax.random.split(jax.random.key(3), 8)
    exact = jax.jit(jax.vmap(lambda k: final_pose(sim, k)))(keys)
    run_noisy = jax.jit(jax.vmap(lambda k: final_pose(sim.replace(wheel_speed_std=0.03), k)))
    noisy, again = run_noisy(keys), run_noisy(keys)
    np.testing.assert_array_equal(np.asarray(exact), np.asarray(exact[:1]).repeat(8, 0))  # no noise: no spread
    np.testing.assert_array_equal(np.asarray(noisy), np.asarray(again))
    spread = np.linalg.norm(np.asarray(noisy)[:, :2] - np.asarray(noisy)[:, :2].mean(0), axis=1)
    assert spread.min() > 1e-4 and spread.max() < 0.5  # every trial its own drive, all near the commanded one
    assert np.linalg.norm(np.asarray(noisy)[:, :2].mean(0) - np.asarray(exact)[0, :2]) < 0.1
