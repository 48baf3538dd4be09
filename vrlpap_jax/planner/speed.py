"""The 1-D time-optimal speed profile along the chosen arc."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def speed_cap(curvature: jax.Array, option_speed: jax.Array, max_angular_speed: float) -> jax.Array:
    """Top speed () on an arc: the option's speed, and |omega| = v |c| <= max_angular_speed."""
    return jnp.minimum(option_speed, max_angular_speed / jnp.maximum(jnp.abs(curvature), 1e-9))


def next_speed(v_now: jax.Array, stop_distance: jax.Array, v_max: jax.Array, accel: float, decel: float,
               dt: float) -> jax.Array:
    """Speed () to command for the next control period of dt seconds.

    Bang-bang (time-optimal) profile: speed up at `accel` towards v_max unless the robot must
    brake at `decel` to stop within `stop_distance` metres. The command v keeps the robot able to
    stop after this period: v^2 / (2 decel) <= stop_distance - (v_now + v) dt / 2, i.e.
        v <= (-decel dt + sqrt((decel dt)^2 + 8 decel stop_distance - 4 decel v_now dt)) / 2.
    When that bound lies below v_now - decel dt the command still obeys it (safety first: it asks
    for more braking than the limit rather than driving into the obstacle).
    """
    v_now = jnp.maximum(v_now, 0.0)
    ad = decel * dt
    disc = ad * ad + 8.0 * decel * jnp.maximum(stop_distance, 0.0) - 4.0 * decel * v_now * dt
    v_brake = 0.5 * (-ad + jnp.sqrt(jnp.maximum(disc, 0.0)))
    v = jnp.minimum(jnp.minimum(v_now + accel * dt, v_max), v_brake)
    return jnp.maximum(v, 0.0)
