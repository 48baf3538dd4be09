"""Constant-curvature arcs in the robot base frame (x forward, y left), starting at the origin facing +x.

An arc of curvature c (1/m, left turns positive) traced for a length s ends at
    x = sin(c s) / c,  y = (1 - cos(c s)) / c,  theta = c s,
written here with sinc so that c = 0 (the straight arc) needs no special case. Turning arcs
circle the centre (0, 1/c). Functions take one arc's scalars; the planner vmaps them over arcs.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vrlpap_jax.planner.config import PlannerConfig

# Below this |curvature| (1/m) an arc is treated as straight; above it, angle / c is computed
# directly: atan2 keeps full relative precision for tiny angles, so nothing is lost down to here.
TINY_CURVATURE = 1e-20


class Candidates(NamedTuple):
    """The candidate set, speed option major: index = option * num_arcs + arc.

    curvature: (num_candidates,) 1/m. speed_cap: (num_candidates,) m/s.
    """

    curvature: np.ndarray
    speed_cap: np.ndarray


def arc_curvatures(num_arcs: int, max_curvature: float) -> np.ndarray:
    """(num_arcs,) curvatures evenly spaced over [-max_curvature, max_curvature]; one arc is straight."""
    if num_arcs == 1:
        return np.zeros(1, np.float32)
    return np.linspace(-max_curvature, max_curvature, num_arcs).astype(np.float32)


def candidates(config: PlannerConfig) -> Candidates:
    curv = arc_curvatures(config.num_arcs, config.max_curvature)
    speeds = np.asarray(config.speed_options, np.float32) * config.max_speed_mps
    return Candidates(np.tile(curv, len(speeds)), np.repeat(speeds, len(curv)).astype(np.float32))


def arc_pose(curvature: jax.Array, s: jax.Array) -> jax.Array:
    """Pose (..., 3) = (x, y, theta) after travelling s (...,) metres along the arc."""
    theta = curvature * s
    half = 0.5 * theta
    # sin(t)/c = s sinc(t); (1 - cos t)/c = 2 sin^2(t/2)/c = (c s^2 / 2) sinc^2(t/2); jnp.sinc(u) = sin(pi u)/(pi u).
    x = s * jnp.sinc(theta / jnp.pi)
    y = 0.5 * curvature * s * s * jnp.sinc(half / jnp.pi) ** 2
    return jnp.stack([x, y, theta], axis=-1)


def _mirror(curvature, xy):
    """Right turns as mirrored left turns: (|c|, xy with y negated where c < 0)."""
    sign = jnp.where(curvature < 0, -1.0, 1.0)
    return jnp.abs(curvature), jnp.stack([xy[..., 0], sign * xy[..., 1]], axis=-1)


def along_arc(curvature: jax.Array, xy: jax.Array) -> jax.Array:
    """Arc length (...,) at which the arc passes closest to points xy (..., 2) (their projection).

    Turning arcs: angle of the point around the centre, in (-pi, pi], over c; negative means
    behind the start. Straight arc: x.
    """
    c, q = _mirror(curvature, xy)
    angle = jnp.arctan2(c * q[..., 0], 1.0 - c * q[..., 1])
    straight = c < TINY_CURVATURE
    return jnp.where(straight, q[..., 0], angle / jnp.where(straight, 1.0, c))


def offset_from_arc(curvature: jax.Array, xy: jax.Array) -> jax.Array:
    """Distance (...,) from points xy (..., 2) to the arc's full circle (or line), metres.

    |r_p - r| = |c |q|^2 - 2 q_y| / (1 + |c (q - centre)|): no 1/c, so it holds at c = 0 (|y|).
    """
    c, q = _mirror(curvature, xy)
    n2 = jnp.sum(q * q, axis=-1)
    scaled_radius = jnp.hypot(c * q[..., 0], c * q[..., 1] - 1.0)
    return jnp.abs(c * n2 - 2.0 * q[..., 1]) / (1.0 + scaled_radius)


def arc_length(config: PlannerConfig, curvature: jax.Array, speed_cap: jax.Array, goal_base: jax.Array) -> jax.Array:
    """Length () of one candidate: min(horizon_m, speed * horizon_s, quarter turn, goal's projection).

    The goal caps the arc only when its projection lies ahead on the arc, so a goal behind the
    robot does not shrink every arc to nothing.
    """
    quarter = 0.5 * jnp.pi / jnp.maximum(jnp.abs(curvature), 1e-9)
    s_goal = along_arc(curvature, goal_base)
    goal_cap = jnp.where(s_goal > 0, s_goal, jnp.inf)
    return jnp.minimum(jnp.minimum(config.horizon_m, speed_cap * config.horizon_s), jnp.minimum(quarter, goal_cap))


def arc_samples(curvature: jax.Array, length: jax.Array, num_samples: int) -> tuple[jax.Array, jax.Array]:
    """Midpoint samples of one arc: base-frame points (K, 2) and their arc lengths s (K,)."""
    s = (jnp.arange(num_samples, dtype=jnp.float32) + 0.5) * (length / num_samples)
    return arc_pose(curvature, s)[:, :2], s
