"""The Jackal in a world, Playground style: pure functions over explicit state.

Closed loop (for planners and evaluation; everything jit- and vmap-ready):

    from sim.world import env
    sim = env.make_sim(config.sim, calibration)        # host, once: robot, camera rays, sensor specs
    state, obs = env.reset(sim, world, pose, key)      # robot at rest at pose (x, y, theta) in world
    state, obs = env.step(sim, world, state, command)  # hold (v m/s, omega rad/s) for 1 / camera_hz s
    obs.true_pose (3,), obs.odom_pose (3,), obs.velocity (2,), obs.frame (H, W, 3) uint8,
    obs.scan (num_beams,) metres, obs.terrain () class id, obs.time_s ()

    step = jax.jit(env.step)            # Sim is a pytree (static settings are static fields)
    batched = jax.vmap(env.step, in_axes=(None, world_in_axes(worlds), 0, 0))   # many robots

`step` = `advance` (physics and odometry) then `sense` (camera, lidar); call them separately to
skip rendering. The odometry pose starts at the true pose and drifts (sim.world.odometry), more on
slippery ground; the lidar has range noise and dropouts (sim.world.lidar.noisy_ranges); the true
pose, velocity and terrain are ground truth for evaluation. `obs.frame` is what the robot's
camera sees (sim.world.render, the calibration's lens distortion applied).

Physics (MJX, `impl="jax"`, 100 Hz by default): the robot is `sim/world/jackal/jackal.xml`, a 17 kg
skid-steer on four sphere wheels driven by velocity motors (left pair, right pair). A command
(v, omega) becomes wheel speeds through `wheel_speeds` (skid-steer kinematics with a slip factor,
speed capped at 2 m/s, the curvature kept when a wheel saturates); each wheel's set point misses
by `Sim.wheel_speed_std` (relative, drawn per wheel and control period), as a real motor
controller's tracking does, so two trials of one planner differ; the motor controller ramps
the wheels at <= 4 m/s^2. Each control period the obstacles nearest the robot fill the model's
geom slots and the terrain under it sets the wheel friction and the rolling resistance
(`world_model`, `terrain_physics`): mud slips, grass drags. `batched_model` gives N worlds'
models as one MJX model plus its in_axes for jax.vmap (the MuJoCo Playground pattern).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
from flax import struct

from sim.world.jackal import PARK_HALF_SIZE, ModelIds, constants, load_model, park_position
from sim.world.lidar import LidarNoise, lidar_scan, noisy_ranges
from sim.world.odometry import OdometryNoise, odometry_step, slip_factor
from sim.world.quiet_mjx import mjx
from sim.world.render import CameraRays, RenderSpec, base_from_camera_of, camera_rays, render_rays
from sim.world.worlds import BOX, CYLINDER, World, blend_at, obstacle_sdf, terrain_at, world_in_axes
from vrlpap_jax.camera import Calibration
from vrlpap_jax.geometry import se2_between
from vrlpap_jax.lidar import LidarSpec

GRAVITY_MPS2 = 9.81
# Speeds below this (m/s) get a rolling-resistance force that fades linearly to zero, so a robot at
# rest is not pushed around by a force whose direction is undefined.
RESISTANCE_FADE_MPS = 0.05
# The frame's key folded with this draws the lidar noise (the renderer keeps the key as it was).
LIDAR_NOISE_STREAM = 11
# The state's key folded with this draws the wheels' speed-tracking errors of one control period.
WHEEL_NOISE_STREAM = 12


# --------------------------------------------------------------------------- commands


def wheel_speeds(command: jax.Array, slip_factor: float = constants.SLIP_FACTOR) -> jax.Array:
    """Skid-steer kinematics: (v m/s, omega rad/s) -> wheel speeds (4,) rad/s, order WHEEL_JOINTS.

    The body turns about an instantaneous centre whose wheel tracks are `slip_factor` times wider
    than the real track (the wheels slide sideways), so a side difference of omega * track *
    slip_factor gives yaw rate omega. Forward speed is capped at MAX_SPEED_MPS and the yaw rate at
    MAX_YAW_RATE_RAD_S; when a wheel would exceed MAX_SPEED_MPS both sides are scaled down together,
    which keeps the commanded curvature omega / v.
    """
    v = jnp.clip(command[0], -constants.MAX_SPEED_MPS, constants.MAX_SPEED_MPS)
    omega = jnp.clip(command[1], -constants.MAX_YAW_RATE_RAD_S, constants.MAX_YAW_RATE_RAD_S)
    half_track = 0.5 * constants.TRACK_M * slip_factor
    left, right = v - omega * half_track, v + omega * half_track
    scale = jnp.maximum(1.0, jnp.maximum(jnp.abs(left), jnp.abs(right)) / constants.MAX_SPEED_MPS)
    left, right = left / scale, right / scale
    return jnp.stack([left, left, right, right]) / constants.WHEEL_RADIUS_M


def body_command(wheels: jax.Array, slip_factor: float = constants.SLIP_FACTOR) -> jax.Array:
    """Inverse of `wheel_speeds` (below the limits): wheel speeds (4,) rad/s -> (v, omega)."""
    left = 0.5 * (wheels[0] + wheels[1]) * constants.WHEEL_RADIUS_M
    right = 0.5 * (wheels[2] + wheels[3]) * constants.WHEEL_RADIUS_M
    return jnp.stack([0.5 * (left + right), (right - left) / (constants.TRACK_M * slip_factor)])


# --------------------------------------------------------------------------- the robot model


@struct.dataclass
class Robot:
    """The compiled robot (MJX model with parked obstacle slots) and its static indices."""

    model: mjx.Model  # unbatched: the asset's values, obstacle slots parked
    ids: ModelIds = struct.field(pytree_node=False)
    substeps: int = struct.field(pytree_node=False)  # physics steps per control period

    @classmethod
    def create(cls, box_slots: int = 4, cylinder_slots: int = 4, physics_hz: int = 100,
               control_hz: int = 10) -> Robot:
        """The Jackal with obstacle slots (`sim.world.jackal.load_model`), physics step 1 / physics_hz."""
        if physics_hz < 100 or physics_hz % control_hz:
            raise ValueError(f"physics_hz must be >= 100 and a multiple of control_hz, got {physics_hz}/{control_hz}")
        model, ids = load_model(box_slots, cylinder_slots)
        model.opt.timestep = 1.0 / physics_hz
        return cls(model=mjx.put_model(model, impl="jax"), ids=ids, substeps=physics_hz // control_hz)

    def mj_model(self) -> mujoco.MjModel:
        """The same model for MuJoCo C (host), e.g. to check MJX against it."""
        model, _ = load_model(len(self.ids.box_geoms), len(self.ids.cylinder_geoms))
        model.opt.timestep = float(self.model.opt.timestep)
        return model


def _nearest(distance: jax.Array, count: int) -> tuple[jax.Array, jax.Array]:
    """Indices (count,) of the smallest distances (K,) and whether each is a real obstacle."""
    if count == 0:
        return jnp.zeros((0,), jnp.int32), jnp.zeros((0,), bool)
    if distance.shape[0] < count:
        distance = jnp.concatenate([distance, jnp.full((count - distance.shape[0],), jnp.inf)])
    neg, idx = jax.lax.top_k(-distance, count)
    return idx, jnp.isfinite(neg)


def obstacle_slots(robot: Robot, world: World, xy: jax.Array):
    """Slot geometry for the obstacles nearest `xy` (2,) world metres: geom_pos (S, 3),
    geom_size (S, 3), geom_quat (S, 4), geom_rbound (S,), geom_aabb (S, 6) for the slots in
    order box_geoms + cylinder_geoms; slots without an obstacle are parked."""
    nb, nc = len(robot.ids.box_geoms), len(robot.ids.cylinder_geoms)
    sdf = obstacle_sdf(world, xy[None, :])  # (K,), inf for empty slots
    kind = world.obstacle_kind
    box_idx, box_ok = _nearest(jnp.where(kind == BOX, sdf, jnp.inf), nb)
    cyl_idx, cyl_ok = _nearest(jnp.where(kind == CYLINDER, sdf, jnp.inf), nc)
    K = kind.shape[0]
    idx = jnp.clip(jnp.concatenate([box_idx, cyl_idx]), 0, max(K - 1, 0))
    ok = jnp.concatenate([box_ok, cyl_ok])
    is_box = jnp.arange(nb + nc) < nb
    if K == 0:
        centre, size2, yaw, height = (jnp.zeros((nb + nc, 2)), jnp.ones((nb + nc, 2)), jnp.zeros(nb + nc),
                                      jnp.ones(nb + nc))
    else:
        centre, size2 = world.obstacle_xy[idx], world.obstacle_size[idx]
        yaw, height = world.obstacle_yaw[idx], world.obstacle_height[idx]
    half_z = 0.5 * jnp.maximum(height, 1e-2)
    pos = jnp.concatenate([centre, half_z[:, None]], -1)
    # MuJoCo sizes: box (hx, hy, hz); cylinder (radius, half height, unused).
    size = jnp.where(is_box[:, None], jnp.concatenate([size2, half_z[:, None]], -1),
                     jnp.stack([size2[:, 0], half_z, jnp.zeros_like(half_z)], -1))
    size = jnp.maximum(size, 1e-3)
    yaw = jnp.where(is_box, yaw, 0.0)
    quat = jnp.stack([jnp.cos(yaw / 2), 0 * yaw, 0 * yaw, jnp.sin(yaw / 2)], -1)
    park = jnp.asarray([park_position(n) for n in range(nb + nc)], jnp.float32).reshape(nb + nc, 3)
    pos = jnp.where(ok[:, None], pos, park)
    size = jnp.where(ok[:, None], size, PARK_HALF_SIZE)
    rbound = jnp.where(is_box, jnp.linalg.norm(size, axis=-1), jnp.hypot(size[:, 0], size[:, 1]))
    aabb_half = jnp.where(is_box[:, None], size, jnp.stack([size[:, 0], size[:, 0], size[:, 1]], -1))
    aabb = jnp.concatenate([jnp.zeros_like(aabb_half), aabb_half], -1)
    return pos, size, quat, rbound, aabb


BATCHED_FIELDS = ("geom_pos", "geom_size", "geom_quat", "geom_rbound", "geom_aabb", "geom_friction")


def terrain_physics(world: World, xy: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(friction, rolling resistance) of the ground under world point xy (2,), blended over hybrid cells."""
    a, b, w = blend_at(world, xy)
    return ((1 - w) * world.friction[a] + w * world.friction[b], (1 - w) * world.drag[a] + w * world.drag[b])


def world_model(robot: Robot, model: mjx.Model, world: World, xy: jax.Array) -> mjx.Model:
    """`model` with the obstacles nearest xy (2,) in its slots and the floor friction of the ground there."""
    slots = jnp.asarray(robot.ids.box_geoms + robot.ids.cylinder_geoms, jnp.int32)
    pos, size, quat, rbound, aabb = obstacle_slots(robot, world, xy)
    friction, _ = terrain_physics(world, xy)
    return model.tree_replace({
        "geom_pos": model.geom_pos.at[slots].set(pos),
        "geom_size": model.geom_size.at[slots].set(size),
        "geom_quat": model.geom_quat.at[slots].set(quat),
        "geom_rbound": model.geom_rbound.at[slots].set(rbound),
        "geom_aabb": model.geom_aabb.at[slots].set(aabb),
        "geom_friction": model.geom_friction.at[robot.ids.floor_geom, 0].set(friction),
    })


def batched_model(robot: Robot, worlds: World, xy: jax.Array) -> tuple[mjx.Model, mjx.Model]:
    """N worlds' models as one MJX model with a leading world axis on the per-world fields.

    worlds: a batch from `sim.world.worlds.stack_worlds`; xy: (N, 2) where each robot starts. Returns
    (model, in_axes): `jax.vmap(f, in_axes=(in_axes, ...))(model, ...)` runs f on each world's
    model (the MuJoCo Playground domain-randomisation pattern; only BATCHED_FIELDS carry the
    world axis).
    """
    per_world = jax.vmap(lambda w, p: world_model(robot, robot.model, w, p),
                         in_axes=(world_in_axes(worlds), 0))(worlds, xy)
    model = robot.model.tree_replace({f: getattr(per_world, f) for f in BATCHED_FIELDS})
    in_axes = jax.tree.map(lambda _: None, robot.model).tree_replace(dict.fromkeys(BATCHED_FIELDS, 0))
    return model, in_axes


# --------------------------------------------------------------------------- physics state


# Base height at rest: the wheels sink this little into the soft contact under the robot's weight.
# Starting there (not at exactly zero penetration, where MJX and MuJoCo C disagree on whether
# the contact is active) starts both at rest, with the same contacts.
REST_HEIGHT_M = constants.WHEEL_RADIUS_M - 2e-4


def pose_qpos(pose: jax.Array) -> jax.Array:
    """(x, y, theta) -> free-joint qpos (7,) of the robot standing on the ground."""
    half = 0.5 * pose[2]
    return jnp.stack([pose[0], pose[1], jnp.asarray(REST_HEIGHT_M, pose.dtype),
                      jnp.cos(half), jnp.zeros_like(half), jnp.zeros_like(half), jnp.sin(half)])


def planar_pose(qpos: jax.Array) -> jax.Array:
    """Free-joint qpos (>= 7,) -> planar pose (x, y, yaw) (3,), yaw of the body's x axis."""
    w, x, y, z = qpos[3], qpos[4], qpos[5], qpos[6]
    yaw = jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return jnp.stack([qpos[0], qpos[1], yaw])


def reset_data(robot: Robot, model: mjx.Model, pose: jax.Array) -> mjx.Data:
    """MJX data of the robot at rest at `pose` (x, y, theta), wheels at zero angle."""
    data = mjx.make_data(model)
    qpos = data.qpos.at[:7].set(pose_qpos(jnp.asarray(pose, data.qpos.dtype)))
    return mjx.forward(model, data.replace(qpos=qpos))


def rolling_resistance_force(data: mjx.Data, coefficient: jax.Array) -> jax.Array:
    """Horizontal force (2,) N opposing the body's velocity: coefficient * m g (grass and mud drag)."""
    v = data.qvel[:2]
    speed = jnp.sqrt(jnp.sum(v * v) + 1e-12)
    fade = jnp.minimum(speed / RESISTANCE_FADE_MPS, 1.0)
    return -coefficient * constants.TOTAL_MASS_KG * GRAVITY_MPS2 * fade * v / speed


def control_step(robot: Robot, model: mjx.Model, data: mjx.Data, wheels_rad_s: jax.Array,
                 world: World | None = None) -> mjx.Data:
    """Holds wheel speeds (4,) rad/s for one control period (`robot.substeps` MJX steps).

    With a world, the obstacles nearest the robot fill the model's slots and the ground under it
    sets the wheel friction and the rolling resistance (mud slips, grass drags) for the period;
    without one, `model` is used as is with no rolling resistance.
    """
    resistance = jnp.zeros(())
    if world is not None:
        xy = data.qpos[:2]
        model = world_model(robot, model, world, xy)
        resistance = terrain_physics(world, xy)[1]
    actuators = jnp.asarray(robot.ids.left_actuators + robot.ids.right_actuators)
    target = jnp.zeros(model.nu, data.ctrl.dtype).at[actuators].set(wheels_rad_s.astype(data.ctrl.dtype))
    max_change = constants.MAX_WHEEL_ACCEL_RAD_S2 * model.opt.timestep
    base = robot.ids.base_body

    def substep(d, _):
        ctrl = ramp_ctrl(d.ctrl, target, max_change)
        force = rolling_resistance_force(d, resistance)
        d = d.replace(ctrl=ctrl, xfrc_applied=d.xfrc_applied.at[base, :2].set(force))
        return mjx.step(model, d), None

    return jax.lax.scan(substep, data, None, length=robot.substeps)[0]


def ramp_ctrl(ctrl: jax.Array, target: jax.Array, max_change: jax.Array) -> jax.Array:
    """One physics step of the motor controller's ramp: ctrl moves towards target by <= max_change."""
    return ctrl + jnp.clip(target - ctrl, -max_change, max_change)


# --------------------------------------------------------------------------- closed loop


@struct.dataclass
class Sim:
    """Everything static about a simulation except the world: the robot, the camera's rays and the
    sensor settings. Build once on the host with `make_sim`; pass to the pure `reset` / `step`."""

    robot: Robot
    rays: CameraRays  # per-pixel rays of the robot's camera (sim.world.render.camera_rays)
    render: RenderSpec = struct.field(pytree_node=False)
    lidar: LidarSpec = struct.field(pytree_node=False)
    odometry: OdometryNoise = struct.field(pytree_node=False)
    lidar_noise: LidarNoise = struct.field(pytree_node=False, default=LidarNoise(0.0, 0.0))
    wheel_speed_std: float = struct.field(pytree_node=False, default=0.0)  # relative, per wheel and period

    @property
    def control_dt_s(self) -> float:
        return float(self.robot.model.opt.timestep) * self.robot.substeps


def make_sim(sim_config, calibration: Calibration) -> Sim:
    """Host: a Sim from a `sim.config.SimConfig` and the camera calibration (the one training uses,
    e.g. `vrlpap_jax.calibration.calibration_from_config(config.camera)`)."""
    robot = Robot.create(sim_config.box_slots, sim_config.cylinder_slots, sim_config.physics_hz,
                         sim_config.camera_hz)
    rays = jax.jit(camera_rays)(calibration.camera(), jnp.asarray(base_from_camera_of(calibration)))
    return Sim(robot=robot, rays=rays, render=sim_config.render, lidar=sim_config.lidar,
               odometry=sim_config.odometry, lidar_noise=sim_config.lidar_noise,
               wheel_speed_std=sim_config.wheel_speed_std)


@struct.dataclass
class State:
    """Dynamic state of one robot in one world (batch it with vmap)."""

    data: mjx.Data  # MJX physics state
    odom_pose: jax.Array  # (3,) odometry pose (x, y, theta) in the odometry frame (starts at the true pose)
    time_s: jax.Array  # () simulated time since reset
    key: jax.Array  # typed PRNG key for sensor noise


@struct.dataclass
class Observation:
    """What the robot senses after a reset or a step (plus evaluation-only ground truth)."""

    true_pose: jax.Array  # (3,) x, y, theta world metres / radians (ground truth)
    odom_pose: jax.Array  # (3,) wheel odometry with drift
    velocity: jax.Array  # (2,) true forward speed m/s and yaw rate rad/s
    frame: jax.Array  # (H, W, 3) uint8 RGB camera image
    scan: jax.Array  # (num_beams,) float32 lidar ranges, metres (range_max_m: no return)
    terrain: jax.Array  # () int32 class id under the robot (ground truth)
    time_s: jax.Array  # ()


def true_pose(data: mjx.Data) -> jax.Array:
    return planar_pose(data.qpos)


def body_velocity(data: mjx.Data) -> jax.Array:
    """(forward speed m/s, yaw rate rad/s) of the base (free-joint qvel is world-frame linear)."""
    yaw = planar_pose(data.qpos)[2]
    return jnp.stack([jnp.cos(yaw) * data.qvel[0] + jnp.sin(yaw) * data.qvel[1], data.qvel[5]])


def observe(sim: Sim, world: World, state: State, key: jax.Array) -> Observation:
    """Renders the camera frame and the lidar scan (with `sim.lidar_noise`) at the robot's true pose."""
    pose = true_pose(state.data)
    scan = noisy_ranges(jax.random.fold_in(key, LIDAR_NOISE_STREAM), lidar_scan(world, pose, sim.lidar),
                        sim.lidar_noise, sim.lidar.range_max_m)
    return Observation(
        true_pose=pose, odom_pose=state.odom_pose, velocity=body_velocity(state.data),
        frame=render_rays(sim.rays, world, pose, key, sim.render), scan=scan,
        terrain=terrain_at(world, pose[:2]), time_s=state.time_s)


def reset_state(sim: Sim, world: World, pose: jax.Array, key: jax.Array) -> State:
    """The robot at rest at world pose (x, y, theta); odometry starts at the true pose. No sensing."""
    pose = jnp.asarray(pose, jnp.float32)
    model = world_model(sim.robot, sim.robot.model, world, pose[:2])
    return State(data=reset_data(sim.robot, model, pose), odom_pose=pose, time_s=jnp.zeros((), jnp.float32), key=key)


def advance(sim: Sim, world: World, state: State, command: jax.Array, model: mjx.Model | None = None) -> State:
    """One control period (1 / camera_hz s) holding command (v m/s, omega rad/s): physics and
    odometry, no sensing. model: this world's MJX model (e.g. one row of `batched_model` under
    vmap); default the robot's. Obstacle slots and ground friction are refreshed from `world`."""
    odom_key, next_key = jax.random.split(state.key)
    before = true_pose(state.data)
    model = sim.robot.model if model is None else model
    speeds = wheel_speeds(command)
    if sim.wheel_speed_std > 0:  # motor controllers hold their set points only so well
        error = jax.random.normal(jax.random.fold_in(state.key, WHEEL_NOISE_STREAM), speeds.shape)
        speeds = speeds * (1.0 + sim.wheel_speed_std * error)
    data = control_step(sim.robot, model, state.data, speeds, world)
    delta = se2_between(before, true_pose(data))
    slip = slip_factor(terrain_physics(world, before[:2])[0], sim.odometry)  # grass and mud slip more
    odom = odometry_step(odom_key, state.odom_pose, delta, sim.odometry, slip)
    return State(data=data, odom_pose=odom, time_s=state.time_s + sim.control_dt_s, key=next_key)


def sense(sim: Sim, world: World, state: State) -> tuple[State, Observation]:
    """Observation of the current state (camera frame, lidar, odometry); draws the frame's noise key."""
    frame_key, next_key = jax.random.split(state.key)
    return state.replace(key=next_key), observe(sim, world, state, frame_key)


def reset(sim: Sim, world: World, pose: jax.Array, key: jax.Array) -> tuple[State, Observation]:
    """`reset_state` then `sense`: the robot at rest at `pose` and what it sees there."""
    return sense(sim, world, reset_state(sim, world, pose, key))


def step(sim: Sim, world: World, state: State, command: jax.Array,
         model: mjx.Model | None = None) -> tuple[State, Observation]:
    """`advance` one control period with command (v, omega), then `sense`."""
    return sense(sim, world, advance(sim, world, state, command, model))
