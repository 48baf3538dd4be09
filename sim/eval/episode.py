"""The one closed loop: the planner driving the MJX Jackal in a world, tick by tick.

One tick is planner -> physics -> sensors -> safety operator (optional) -> log. An episode is a
`lax.scan` of ticks (`run_episode`, pure: jit and vmap it); `run_episodes` runs a batch of them and
stops simulating once all are done (the evaluation: every trajectory x trial of a planner in one
call); `drive` runs the same ticks in jitted chunks from the host, with progress and an early
stop at the goal (what `vrlpap plan` and the benchmarks use):

    config = closed_loop_config(config)                  # planner and simulator agree on rates and beams
    spec = episode_spec(config, seconds=60.0)
    run = jax.jit(lambda inputs: run_episodes(sim, world, planner, params, spec, inputs))
    log = run(episode_inputs(starts, goal_lists, routes, keys, carrot_m))  # batched, like vmap(run_episode)

Per tick the planner sees exactly what a robot would: the camera frame, the lidar scan, the
drifting odometry pose and the current goal expressed in its odometry frame (a localised goal).
The robot moves for one control period; then the operator (if any) checks for a collision
(footprint against the obstacles), unsafe terrain or a lack of progress along the robot's route
and, if it steps in, puts the robot back on that route and resets the planner's memory, as a
carried robot's odometry would jump. Goals are visited in order; the episode is done when the
last is reached. With `EpisodeInputs.carrot_m` > 0 the planner steers to a carrot on its route
(`EpisodeInputs.guide`: its global route, sim.eval.route) instead of the goal itself: the route
point carrot_m past the robot's progress along it, found near the progress so far
(`guide_progress`). With `EpisodeSpec.pictures` the log also
holds what people look at: a BEV of the frame the planner saw, its cost map and its arcs.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sim.eval.metrics import split_at_carries
from sim.eval.operator import (
    NO_INTERVENTION,
    REASONS,
    OperatorConfig,
    goal_arc_m,
    operator_init,
    operator_step,
    pose_on_reference,
    project_near,
)
from sim.world import env
from sim.world.jackal import constants
from sim.world.worlds import World, is_unsafe_at, obstacle_distance, terrain_at
from vrlpap_jax.camera import Camera
from vrlpap_jax.geometry import base_to_world, world_to_base
from vrlpap_jax.planner import local_costmap
from vrlpap_jax.projection import BevSpec, warp_to_bev


@dataclasses.dataclass(frozen=True)
class PictureSpec:
    """What the log keeps for people (`vrlpap plan`): BEV pictures and the robot-frame cost map."""

    bev: BevSpec = BevSpec(x_range_m=(0.5, 4.5), y_range_m=(-2.0, 2.0), resolution_m=0.05)  # logged BEV pictures
    map_size_m: float = 8.0  # side of the logged robot-frame cost map


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    max_steps: int = 600  # control ticks (at the camera rate: 600 = 60 s at 10 Hz)
    goal_tolerance_m: float = 0.6  # a goal counts as reached this close (true position)
    operator: OperatorConfig | None = OperatorConfig()  # None: no operator (collisions are counted, not undone)
    pictures: PictureSpec | None = None  # None: no pictures in the log (the evaluation)


def closed_loop_config(config):
    """The one place where the planner and the simulator are made to agree: the simulated lidar has the
    planner's beams, and the planner's speed profile holds each command for one camera period (the
    control rate is the camera rate)."""
    sim = dataclasses.replace(config.sim, lidar=config.planner.lidar)
    planner = dataclasses.replace(config.planner, control_period_s=1.0 / config.sim.camera_hz)
    return dataclasses.replace(config, sim=sim, planner=planner)


def episode_spec(config, seconds: float, operator: bool = True, pictures: PictureSpec | None = None) -> EpisodeSpec:
    """An EpisodeSpec of `seconds` at the camera rate, with the config's goal tolerance and operator."""
    return EpisodeSpec(max_steps=max(1, round(seconds * config.sim.camera_hz)),
                       goal_tolerance_m=config.eval.goal_tolerance_m,
                       operator=config.eval.operator if operator else None, pictures=pictures)


class EpisodeInputs(NamedTuple):
    """One episode (add a leading axis for a batch). Polylines are padded by repeating their last
    point, so that episodes with different lengths batch."""

    start: jax.Array  # (3,) world pose
    goals: jax.Array  # (G, 2) goals in visiting order
    num_goals: jax.Array  # () int32, how many rows of goals are real
    guide: jax.Array  # (P, 2) the robot's route through the goals: the carrot's path, the operator's measure
    carrot_m: jax.Array  # () > 0: steer to the guide point this far ahead; else to the goal
    key: jax.Array  # typed PRNG key


class Pictures(NamedTuple):
    """Per tick (T,): what the planner saw and thought, for people."""

    bev: jax.Array  # (T, rows, cols, 3) uint8 BEV of the frame the planner saw
    costmap: jax.Array  # (T, M, M) float32 robot-frame cost map after the update
    seen: jax.Array  # (T, M, M) bool
    curvature: jax.Array  # (T, C)
    length: jax.Array  # (T, C) arc lengths
    free_length: jax.Array  # (T, C)
    chosen: jax.Array  # (T,) int32 (-1: stopped)


class EpisodeLog(NamedTuple):
    """Per tick (T = max_steps), after the tick's motion and before any operator reset."""

    pose: jax.Array  # (T, 3) true world pose
    odom: jax.Array  # (T, 3) odometry pose the planner was given
    terrain: jax.Array  # (T,) int32 class id under the robot
    command: jax.Array  # (T, 2) (v, omega) the planner sent
    collision: jax.Array  # (T,) bool: the footprint touches an obstacle
    intervention: jax.Array  # (T,) int32 operator reason (sim.eval.operator), 0 = none
    done: jax.Array  # (T,) bool: the last goal was reached at or before this tick
    time_s: jax.Array  # (T,) simulated seconds since the start
    pictures: Pictures | None = None  # with EpisodeSpec.pictures


def pad_polyline(points: np.ndarray, length: int) -> np.ndarray:
    """(..., N, 2) polylines padded to (..., length, 2) by repeating their last point."""
    points = np.asarray(points, np.float32)
    n = points.shape[-2]
    if n > length:
        raise ValueError(f"polyline of {n} points does not fit {length}")
    return np.concatenate([points, np.repeat(points[..., -1:, :], length - n, axis=-2)], axis=-2)


def episode_inputs(starts, goal_lists, guides, keys, carrot_m: float = 0.0,
                   guide_points: int | None = None) -> EpisodeInputs:
    """Stacks B episodes (host lists) into batched EpisodeInputs (carrot_m: the same for all).
    guides: each episode's route through its goals (for a planner steered to the goal, carrot_m 0,
    only the operator reads it). guide_points: pad every guide to this many points (None: the
    longest's), so that batches of other routes keep one shape and share a compile."""
    g = max(len(x) for x in goal_lists)
    p = max(len(x) for x in guides) if guide_points is None else guide_points
    return EpisodeInputs(
        start=jnp.asarray(np.asarray(starts, np.float32)),
        goals=jnp.asarray(np.stack([pad_polyline(x, g) for x in goal_lists])),
        num_goals=jnp.asarray([len(x) for x in goal_lists], jnp.int32),
        guide=jnp.asarray(np.stack([pad_polyline(x, p) for x in guides])),
        carrot_m=jnp.full(len(starts), carrot_m, jnp.float32),
        key=jnp.stack(list(keys)),
    )


def concat_inputs(parts: list[EpisodeInputs]) -> EpisodeInputs:
    """Batched EpisodeInputs joined along the batch axis; polylines padded by repeating their last point."""
    def join(*xs):
        if xs[0].ndim < 3:  # not a polyline batch (B, N, 2)
            return jnp.concatenate(xs)
        n = max(x.shape[1] for x in xs)
        return jnp.asarray(np.concatenate([pad_polyline(x, n) for x in xs]))
    return jax.tree.map(join, *parts)


def footprint_points(pose: jax.Array, margin_m: float = 0.0) -> jax.Array:
    """(8, 2) world points on the robot's rectangular footprint: corners and edge midpoints."""
    hx = 0.5 * constants.CHASSIS_LENGTH_M + margin_m
    hy = 0.5 * constants.CHASSIS_WIDTH_M + margin_m
    local = jnp.array([[hx, hy], [hx, 0], [hx, -hy], [0, -hy], [-hx, -hy], [-hx, 0], [-hx, hy], [0, hy]])
    return base_to_world(pose, local)


def collides(world: World, pose: jax.Array) -> jax.Array:
    """() bool: the footprint touches an obstacle (its outline or its centre inside one)."""
    points = jnp.concatenate([footprint_points(pose), pose[None, :2]])
    return jnp.min(obstacle_distance(world, points)) < 0.0


def _select(flag, a, b):
    return jax.tree.map(lambda x, y: jnp.where(flag, x, y), a, b)


class Carry(NamedTuple):
    """The loop's state between ticks."""

    state: env.State
    obs: env.Observation
    planner: object  # PlannerState
    operator: object  # sim.eval.operator state
    goal_index: jax.Array  # () int32
    done: jax.Array  # () bool
    guide_m: jax.Array  # () float32 the carrot follower's progress along the guide


def episode_start(sim: env.Sim, world: World, planner, inputs: EpisodeInputs) -> Carry:
    state, obs = env.reset(sim, world, inputs.start, inputs.key)
    return Carry(state, obs, planner.init(), operator_init(), jnp.zeros((), jnp.int32), jnp.asarray(False),
                 jnp.zeros((), jnp.float32))


# The carrot follower looks for the robot on its route only this far behind and ahead of its
# progress so far, so a route that loops (around a park, back to the start) is not short-cut to its end.
GUIDE_BEHIND_M = 2.0
GUIDE_AHEAD_M = 10.0


def guide_progress(guide: jax.Array, xy: jax.Array, progress_m: jax.Array, behind_m: float = GUIDE_BEHIND_M,
                   ahead_m: float = GUIDE_AHEAD_M) -> jax.Array:
    """() arc length of the point of the guide polyline (P, 2) nearest xy (2,), among the segments
    that reach into [progress_m - behind_m, progress_m + ahead_m]."""
    return project_near(guide, xy, progress_m, behind_m, ahead_m)[0]


def _steering_goal(inputs: EpisodeInputs, goal_world: jax.Array, position: jax.Array,
                   progress_m: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(The goal itself or the carrot on the guide path, the progress along the guide). A dynamic
    choice, so that every geometric planner shares one compile; carrot_m = 0 steers to the goal."""
    s = guide_progress(inputs.guide, position, progress_m)
    carrot = pose_on_reference(inputs.guide, s + inputs.carrot_m)[:2]
    near_goal = jnp.linalg.norm(goal_world - position) < inputs.carrot_m
    return jnp.where((inputs.carrot_m > 0) & ~near_goal, carrot, goal_world), s


def _pictures(spec: PictureSpec, camera: Camera, planner, frame, pstate) -> Pictures:
    bev, _ = warp_to_bev(camera, frame, spec.bev)
    costs, seen = local_costmap(pstate.costmap, pstate.pose, planner.config, spec.map_size_m)
    sc = pstate.scores
    return Pictures(bev, costs, seen, sc.curvature, sc.length, sc.free_length, sc.chosen)


def tick(sim: env.Sim, world: World, planner, params, spec: EpisodeSpec, inputs: EpisodeInputs, carry: Carry,
         camera: Camera | None = None) -> tuple[Carry, EpisodeLog]:
    """One control period: plan on what the robot senses, move, let the operator step in, log."""
    state, obs, pstate, op, goal_i, done, guide_m = carry
    odom = obs.odom_pose
    goal_world, guide_m = _steering_goal(inputs, inputs.goals[goal_i], obs.true_pose[:2], guide_m)
    goal_odom = base_to_world(obs.odom_pose, world_to_base(obs.true_pose, goal_world))
    pstate, command = planner.step(params, pstate, obs.frame, obs.odom_pose, obs.scan, goal_odom)
    command = jnp.where(done, 0.0, command)
    pictures = None if spec.pictures is None else _pictures(spec.pictures, camera, planner, obs.frame, pstate)

    moved = env.advance(sim, world, state, command)
    pose = env.true_pose(moved.data)
    collision = collides(world, pose)
    if spec.operator is None:
        reason = jnp.asarray(NO_INTERVENTION, jnp.int32)
        state, obs = env.sense(sim, world, moved)
    else:
        goal_m = goal_arc_m(spec.operator, op, inputs.guide, inputs.goals[goal_i])
        op, reason, resume_pose = operator_step(spec.operator, op, inputs.guide, pose, moved.time_s, collision,
                                                is_unsafe_at(world, pose[:2]), goal_m)
        intervene = (reason != NO_INTERVENTION) & ~done
        reason = jnp.where(intervene, reason, NO_INTERVENTION)
        reset = env.reset_state(sim, world, resume_pose, moved.key).replace(time_s=moved.time_s)
        state, obs = env.sense(sim, world, _select(intervene, reset, moved))
        pstate = _select(intervene, planner.init(), pstate)

    if planner.geometric and spec.pictures is None:
        # Nothing will look at the frame: a constant lets XLA drop the render (the frame is carried
        # to the next tick, and a loop-carried value stays live even when no one reads it).
        obs = obs.replace(frame=jnp.zeros_like(obs.frame))

    last = inputs.num_goals - 1
    reached = jnp.linalg.norm(obs.true_pose[:2] - inputs.goals[goal_i]) < spec.goal_tolerance_m
    done = done | (reached & (goal_i == last))
    goal_i = jnp.where(reached & (goal_i < last), goal_i + 1, goal_i)
    log = EpisodeLog(pose=pose, odom=odom, terrain=terrain_at(world, pose[:2]), command=command, collision=collision,
                     intervention=reason, done=done, time_s=moved.time_s, pictures=pictures)
    return Carry(state, obs, pstate, op, goal_i, done, guide_m), log


def run_ticks(sim: env.Sim, world: World, planner, params, spec: EpisodeSpec, inputs: EpisodeInputs, carry: Carry,
              steps: int, camera: Camera | None = None) -> tuple[Carry, EpisodeLog]:
    """`steps` ticks from `carry` in one `lax.scan` (pure)."""
    return jax.lax.scan(lambda c, _: tick(sim, world, planner, params, spec, inputs, c, camera), carry, None,
                        length=steps)


def run_episode(sim: env.Sim, world: World, planner, params, spec: EpisodeSpec, inputs: EpisodeInputs,
                camera: Camera | None = None) -> EpisodeLog:
    """Drives one episode for spec.max_steps ticks (pure; jit and vmap it)."""
    carry = episode_start(sim, world, planner, inputs)
    return run_ticks(sim, world, planner, params, spec, inputs, carry, spec.max_steps, camera)[1]


def run_episodes(sim: env.Sim, world: World, planner, params, spec: EpisodeSpec, inputs: EpisodeInputs
                 ) -> EpisodeLog:
    """A batch of episodes (batched inputs) for at most spec.max_steps ticks (pure; jit it): what
    `vmap(run_episode)` logs, but once every episode of the batch is done the remaining ticks only
    repeat the last log entry (a `lax.cond` on the whole batch, so nothing is simulated any more).

    A `lax.while_loop` under vmap would stop as well, but doubles XLA's compile time on the CPU."""
    start = jax.vmap(lambda i: episode_start(sim, world, planner, i))(inputs)
    ticks = jax.vmap(lambda i, c: tick(sim, world, planner, params, spec, i, c))
    blank = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(ticks, inputs, start)[1])

    def body(loop, _):
        carry, last = loop
        carry, log = jax.lax.cond(jnp.all(carry.done), lambda c: (c, last), lambda c: ticks(inputs, c), carry)
        return (carry, log), log

    logs = jax.lax.scan(body, (start, blank), None, length=spec.max_steps)[1]
    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), logs)


def drive(sim: env.Sim, world: World, planner, params, spec: EpisodeSpec, inputs: EpisodeInputs,
          camera: Camera | None = None, chunk_steps: int = 50,
          progress: Callable[[str], None] | None = None) -> EpisodeLog:
    """Host: one episode (unbatched inputs) as jitted chunks of `chunk_steps` ticks, stopping after the
    chunk in which the last goal is reached. Returns the log of the ticks run (host arrays)."""
    chunk_steps = max(1, min(chunk_steps, spec.max_steps))
    start = jax.jit(lambda i: episode_start(sim, world, planner, i))
    chunk = jax.jit(lambda p, i, c: run_ticks(sim, world, planner, p, spec, i, c, chunk_steps, camera))
    carry, logs, wall0 = start(inputs), [], time.perf_counter()
    for done_ticks in range(chunk_steps, spec.max_steps + chunk_steps, chunk_steps):
        carry, log = chunk(params, inputs, carry)
        logs.append(jax.device_get(log))
        if progress:
            progress(_progress_line(logs[-1], inputs, done_ticks, spec.max_steps, time.perf_counter() - wall0))
        if bool(carry.done):
            break
    return jax.tree.map(lambda *parts: np.concatenate(parts)[:spec.max_steps], *logs)


def _progress_line(log: EpisodeLog, inputs: EpisodeInputs, done_ticks: int, max_steps: int, wall_s: float) -> str:
    distance = float(np.linalg.norm(np.asarray(log.pose[-1, :2]) - np.asarray(inputs.goals[-1])))
    rate = done_ticks / max(wall_s, 1e-9)  # includes the first chunk's compile
    return (f"tick {min(done_ticks, max_steps)}/{max_steps}: t = {float(log.time_s[-1]):.1f} s, {distance:.1f} m to "
            f"the goal, {rate:.1f} ticks/s, at most {max(max_steps - done_ticks, 0) / rate:.0f} s left")


def episode_summary(log: EpisodeLog) -> dict:
    """Host: the trajectory up to completion (or the whole run) and counts, from one episode's log.

    `carried[i]` marks the step from sample i to i + 1 as the operator's (sample i is where the
    robot was when it stepped in, i + 1 the first driven sample after the put-back); `pieces` is
    the trajectory cut there (sim.eval.metrics.split_at_carries): what the wheels drove."""
    done = np.asarray(log.done)
    end = int(np.argmax(done)) + 1 if done.any() else len(done)
    xy = np.asarray(log.pose)[:end, :2]
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    carried = np.asarray(log.intervention)[:end - 1] != NO_INTERVENTION  # the operator moved it, not the wheels
    return {
        "driven_m": float(np.sum(steps[~carried])),
        "trajectory": xy,
        "carried": carried,
        "pieces": split_at_carries(xy, carried),
        "terrain": np.asarray(log.terrain)[:end],
        "times_s": np.asarray(log.time_s)[:end],
        "interventions": int(np.sum(np.asarray(log.intervention)[:end] != NO_INTERVENTION)),
        "intervention_reasons": {REASONS[r]: int(np.sum(np.asarray(log.intervention)[:end] == r))
                                 for r in range(1, len(REASONS))},
        "reached": bool(done.any()),
        "duration_s": float(np.asarray(log.time_s)[end - 1]),
    }
