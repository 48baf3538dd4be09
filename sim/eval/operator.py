"""The safety operator of the closed-loop evaluation: intervenes like the person in the paper's
experiments, and counts it.

An intervention happens on a collision, on entering unsafe terrain (shrubs, flower beds), or
after `stuck_s` seconds without `progress_m` of progress along the route the robot follows (its
global route; the reference for a planner steered straight to its goal). The operator then puts
the robot back on that route, `recovery_ahead_m` past the farthest point it had reached, facing
along it, at most up to its current goal. Progress is the robot's projection onto the route
between `window_behind_m` behind and `window_ahead_m` past the farthest so far, and not past the
current goal: a lap that ends at its start is driven, not done, and at a spur (a route that
doubles back at a goal) the robot on the way in is not yet past the goal, and on the way out
makes progress, not none along the nearby way in. Watching the robot's own
route, not the demonstrator's, the operator steps in when the robot is stuck, not when it keeps
to a route of its own.
Pure JAX, so it runs inside a jitted closed loop.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from vrlpap_jax.validate import above, at_least, checked

NO_INTERVENTION, COLLISION, UNSAFE_TERRAIN, NO_PROGRESS = 0, 1, 2, 3
REASONS = ("none", "collision", "unsafe terrain", "no progress")


@checked(above(0, "stuck_s", "progress_m"),
         at_least(0.0, "recovery_ahead_m", "window_behind_m"))
@dataclasses.dataclass(frozen=True)
class OperatorConfig:
    stuck_s: float = 10.0  # seconds without progress before the operator steps in
    progress_m: float = 0.5  # progress along the route that resets the stuck timer
    recovery_ahead_m: float = 1.0  # the robot is put back this far past its farthest progress
    window_ahead_m: float = 30.0  # progress is looked for at most this far past the farthest (laps)
    window_behind_m: float = 2.0  # ... and this far behind it (spurs), as the carrot follower looks


class OperatorState(NamedTuple):
    best_progress_m: jax.Array  # () farthest arc length reached along the route
    anchor_m: jax.Array  # () progress when the stuck timer last restarted
    last_progress_t: jax.Array  # () time the stuck timer last restarted
    interventions: jax.Array  # () int32 count so far


def operator_init(t0: jax.Array | float = 0.0) -> OperatorState:
    return OperatorState(jnp.zeros(()), jnp.zeros(()), jnp.asarray(t0, jnp.float32), jnp.zeros((), jnp.int32))


def reference_arclength(reference: jax.Array) -> jax.Array:
    """(M,) arc length at each vertex of the reference polyline (M, 2)."""
    seg = jnp.linalg.norm(jnp.diff(reference, axis=0), axis=1)
    return jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg)])


def project_to_reference(reference: jax.Array, xy: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Arc length of the nearest point of the polyline to xy (2,), and the distance to it."""
    a, b = reference[:-1], reference[1:]
    ab = b - a
    t = jnp.clip(jnp.sum((xy - a) * ab, axis=1) / jnp.maximum(jnp.sum(ab * ab, axis=1), 1e-12), 0.0, 1.0)
    d = jnp.linalg.norm(a + t[:, None] * ab - xy, axis=1)
    i = jnp.argmin(d)
    s = reference_arclength(reference)
    return s[i] + t[i] * (s[i + 1] - s[i]), d[i]


def project_near(reference: jax.Array, xy: jax.Array, progress_m: jax.Array, behind_m: float,
                 ahead_m: float) -> tuple[jax.Array, jax.Array]:
    """`project_to_reference` among the segments that reach into [progress_m - behind_m,
    progress_m + ahead_m] only, so a reference that comes back to its start (a lap) is not
    mistaken for finished at the start. Returns (arc length, distance)."""
    a, b = reference[:-1], reference[1:]
    ab = b - a
    t = jnp.clip(jnp.sum((xy - a) * ab, axis=1) / jnp.maximum(jnp.sum(ab * ab, axis=1), 1e-12), 0.0, 1.0)
    d = jnp.linalg.norm(a + t[:, None] * ab - xy, axis=1)
    arc = reference_arclength(reference)
    window = (arc[1:] >= progress_m - behind_m) & (arc[:-1] <= progress_m + ahead_m)
    i = jnp.argmin(jnp.where(window, d, jnp.inf))
    return arc[i] + t[i] * (arc[i + 1] - arc[i]), d[i]


def pose_on_reference(reference: jax.Array, s: jax.Array) -> jax.Array:
    """(x, y, theta) at arc length s (clipped to the path), facing along the path."""
    arc = reference_arclength(reference)
    s = jnp.clip(s, 0.0, arc[-1])
    i = jnp.clip(jnp.searchsorted(arc, s, side="right") - 1, 0, len(reference) - 2)
    seg = reference[i + 1] - reference[i]
    t = (s - arc[i]) / jnp.maximum(arc[i + 1] - arc[i], 1e-12)
    xy = reference[i] + t * seg
    return jnp.concatenate([xy, jnp.arctan2(seg[1], seg[0])[None]])


def goal_arc_m(config: OperatorConfig, state: OperatorState, route: jax.Array, goal: jax.Array) -> jax.Array:
    """() arc length of the robot's current goal (2,) on its route, looked for from window_behind_m
    behind its progress on (a lap's last goal, back at its start, lies at the route's end)."""
    return project_near(route, goal, state.best_progress_m, config.window_behind_m, jnp.inf)[0]


def operator_step(config: OperatorConfig, state: OperatorState, route: jax.Array, pose: jax.Array, t: jax.Array,
                  collided: jax.Array, on_unsafe: jax.Array, goal_m: jax.Array | float = jnp.inf,
                  ) -> tuple[OperatorState, jax.Array, jax.Array]:
    """One check of the operator; route (P, 2): the path the robot follows through its goals;
    goal_m: the current goal's arc length on it (`goal_arc_m`). Progress counts up to the goal
    only: where the route doubles back at a goal, the way out passes near the way in, and the robot
    on its way in is not yet past the goal.

    Returns the new state, the reason (int32: NO_INTERVENTION, COLLISION, UNSAFE_TERRAIN or
    NO_PROGRESS) and the pose (3,) the robot continues from: `pose` itself when there is no
    intervention, else the recovery pose on the route (not past the goal).
    """
    goal_m = jnp.maximum(goal_m, state.best_progress_m)
    ahead_m = jnp.minimum(config.window_ahead_m, goal_m - state.best_progress_m)
    s, _ = project_near(route, pose[:2], state.best_progress_m, config.window_behind_m, ahead_m)
    s = jnp.minimum(s, goal_m)  # the window holds whole segments
    gained = s >= state.anchor_m + config.progress_m
    best = jnp.maximum(state.best_progress_m, s)
    anchor = jnp.where(gained, best, state.anchor_m)
    last_t = jnp.where(gained, t, state.last_progress_t)
    stuck = t - last_t >= config.stuck_s
    reason = jnp.where(collided, COLLISION, jnp.where(on_unsafe, UNSAFE_TERRAIN,
                                                     jnp.where(stuck, NO_PROGRESS, NO_INTERVENTION)))
    reason = reason.astype(jnp.int32)
    intervene = reason != NO_INTERVENTION
    resume_m = jnp.minimum(best + config.recovery_ahead_m, goal_m)
    recovery = pose_on_reference(route, resume_m)
    new_best = jnp.where(intervene, resume_m, best)
    new_state = OperatorState(new_best, jnp.where(intervene, new_best, anchor), jnp.where(intervene, t, last_t),
                              state.interventions + intervene)
    return new_state, reason, jnp.where(intervene, recovery, pose)
