"""Closed-loop episodes: the planner driving the MJX Jackal in a world, with the safety operator.

One episode is a `lax.scan` over control ticks (the camera rate), so a batch of episodes is one
`jax.vmap` of it and the whole evaluation of a planner is one jitted call:

    spec = EpisodeSpec(max_steps=600)
    run = jax.jit(jax.vmap(lambda inputs: run_episode(sim, world, planner, params, spec, inputs)))
    log = run(episode_inputs(starts, goal_lists, references, keys, guides))

Per tick: the planner sees the camera frame, the lidar scan and the drifting odometry, and the
current goal expressed in its odometry frame (the goal is known relative to the robot, as with
a localised goal on a real robot); the robot moves for one control period; then the operator
checks for a collision (footprint against the obstacles), unsafe terrain or a lack of progress
and, if it steps in, puts the robot back on the reference path (the planner's memory is reset,
as a carried robot's odometry would jump). Goals are visited in order; the episode is done when
the last is reached. The annotated-geometric baseline steers with a carrot on a guide path
(`EpisodeInputs.carrot_m`) instead of the goal itself.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sim.eval.operator import (
    NO_INTERVENTION,
    OperatorConfig,
    operator_init,
    operator_step,
    pose_on_reference,
    project_to_reference,
)
from sim.world import env
from sim.world.jackal import constants
from sim.world.worlds import World, is_unsafe_at, obstacle_distance, terrain_at
from vrlpap_jax.projection import base_to_world, world_to_base


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    max_steps: int = 600  # control ticks (at the camera rate: 600 = 60 s at 10 Hz)
    goal_tolerance_m: float = 0.6  # a goal counts as reached this close
    operator: OperatorConfig = OperatorConfig()  # when and how the safety operator steps in


class EpisodeInputs(NamedTuple):
    """One episode (add a leading axis for a batch). Polylines are padded by repeating their last
    point, so that episodes with different lengths batch."""

    start: jax.Array  # (3,) world pose
    goals: jax.Array  # (G, 2) goals in visiting order
    num_goals: jax.Array  # () int32, how many rows of goals are real
    reference: jax.Array  # (R, 2) the demonstrator's reference path through the goals (operator)
    guide: jax.Array  # (P, 2) path the carrot follows (annotated baseline; else the reference)
    carrot_m: jax.Array  # () > 0: steer to the guide point this far ahead (annotated baseline); else to the goal
    key: jax.Array  # typed PRNG key


class EpisodeLog(NamedTuple):
    """Per tick (T = max_steps), after the tick's motion and before any operator reset."""

    pose: jax.Array  # (T, 3) true world pose
    terrain: jax.Array  # (T,) int32 class id under the robot
    command: jax.Array  # (T, 2) (v, omega) the planner sent
    intervention: jax.Array  # (T,) int32 operator reason (sim.eval.operator), 0 = none
    done: jax.Array  # (T,) bool: the last goal was reached at or before this tick
    time_s: jax.Array  # (T,) simulated seconds since the start


def pad_polyline(points: np.ndarray, length: int) -> np.ndarray:
    points = np.asarray(points, np.float32)
    if len(points) > length:
        raise ValueError(f"polyline of {len(points)} points does not fit {length}")
    return np.concatenate([points, np.repeat(points[-1:], length - len(points), axis=0)])


def episode_inputs(starts, goal_lists, references, keys, guides=None, carrot_m: float = 0.0) -> EpisodeInputs:
    """Stacks B episodes (host lists) into batched EpisodeInputs (carrot_m: the same for all)."""
    guides = references if guides is None else guides
    g = max(len(x) for x in goal_lists)
    r = max(len(x) for x in references)
    p = max(len(x) for x in guides)
    return EpisodeInputs(
        start=jnp.asarray(np.asarray(starts, np.float32)),
        goals=jnp.asarray(np.stack([pad_polyline(x, g) for x in goal_lists])),
        num_goals=jnp.asarray([len(x) for x in goal_lists], jnp.int32),
        reference=jnp.asarray(np.stack([pad_polyline(x, r) for x in references])),
        guide=jnp.asarray(np.stack([pad_polyline(x, p) for x in guides])),
        carrot_m=jnp.full(len(starts), carrot_m, jnp.float32),
        key=jnp.stack(list(keys)),
    )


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


def run_episode(sim: env.Sim, world: World, planner, params, spec: EpisodeSpec, inputs: EpisodeInputs) -> EpisodeLog:
    """Drives one episode for spec.max_steps ticks (pure; jit and vmap it)."""
    state, obs = env.reset(sim, world, inputs.start, inputs.key)
    last = inputs.num_goals - 1

    def tick(carry, _):
        state, obs, pstate, op, goal_i, done = carry
        goal_world = inputs.goals[goal_i]
        # The carrot (annotated baseline) is a dynamic choice, so all geometric planners share one compile.
        s, _ = project_to_reference(inputs.guide, obs.true_pose[:2])
        carrot = pose_on_reference(inputs.guide, s + inputs.carrot_m)[:2]
        near_goal = jnp.linalg.norm(goal_world - obs.true_pose[:2]) < inputs.carrot_m
        goal_world = jnp.where((inputs.carrot_m > 0) & ~near_goal, carrot, goal_world)
        goal_odom = base_to_world(obs.odom_pose, world_to_base(obs.true_pose, goal_world))
        pstate, command = planner.step(params, pstate, obs.frame, obs.odom_pose, obs.scan, goal_odom)
        command = jnp.where(done, 0.0, command)

        moved = env.advance(sim, world, state, command)
        pose = env.true_pose(moved.data)
        op, reason, resume_pose = operator_step(spec.operator, op, inputs.reference, pose, moved.time_s,
                                                collides(world, pose), is_unsafe_at(world, pose[:2]))
        intervene = (reason != NO_INTERVENTION) & ~done
        reset = env.reset_state(sim, world, resume_pose, moved.key).replace(time_s=moved.time_s)
        state, obs = env.sense(sim, world, _select(intervene, reset, moved))
        pstate = _select(intervene, planner.init(), pstate)

        reached = jnp.linalg.norm(obs.true_pose[:2] - inputs.goals[goal_i]) < spec.goal_tolerance_m
        done = done | (reached & (goal_i == last))
        goal_i = jnp.where(reached & (goal_i < last), goal_i + 1, goal_i)
        log = EpisodeLog(pose=pose, terrain=terrain_at(world, pose[:2]), command=command,
                         intervention=jnp.where(intervene, reason, NO_INTERVENTION), done=done, time_s=moved.time_s)
        return (state, obs, pstate, op, goal_i, done), log

    carry = (state, obs, planner.init(), operator_init(), jnp.zeros((), jnp.int32), jnp.asarray(False))
    return jax.lax.scan(tick, carry, None, length=spec.max_steps)[1]


def episode_summary(log: EpisodeLog) -> dict:
    """Host: the trajectory up to completion (or the whole run) and counts, from one episode's log."""
    done = np.asarray(log.done)
    end = int(np.argmax(done)) + 1 if done.any() else len(done)
    xy = np.asarray(log.pose)[:end, :2]
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    carried = np.asarray(log.intervention)[:end - 1] != NO_INTERVENTION  # the operator moved it, not the wheels
    return {
        "driven_m": float(np.sum(steps[~carried])),
        "trajectory": np.asarray(log.pose)[:end, :2],
        "terrain": np.asarray(log.terrain)[:end],
        "times_s": np.asarray(log.time_s)[:end],
        "interventions": int(np.sum(np.asarray(log.intervention)[:end] != NO_INTERVENTION)),
        "reached": bool(done.any()),
        "duration_s": float(np.asarray(log.time_s)[end - 1]),
    }
