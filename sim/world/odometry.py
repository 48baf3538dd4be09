"""Wheel odometry with realistic drift, integrated alongside the true pose.

Each control period the robot's true motion is the body-frame increment (dx, dy, dtheta) between
consecutive true poses. Odometry sees that increment corrupted the way wheel odometry of a
skid-steer robot is: a systematic scale error (wheel radius) and heading bias (uneven slip),
plus random errors whose variance grows linearly with the distance driven and the angle turned
(a random walk, so the drift's std grows with the square root of distance on top of the bias,
which grows linearly). The corrupted increment is composed onto the odometry pose, so errors in
heading turn into growing position errors, as on a real robot.

Slip depends on the ground: on low-friction terrain the wheels slide more, so every term (biases
and random errors) is multiplied by `slip_factor(friction)` = 1 + slip_gain (1 / friction - 1),
1 on pavement (friction 1) and larger on grass (0.75) and mud (0.35). `env.advance` passes the
friction of the ground under the robot.

Pure JAX: `odometry_step` for one step, `odometry_track` for a whole trajectory (lax.scan).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from vrlpap_jax.geometry import se2_between, se2_compose
from vrlpap_jax.validate import above, at_least, checked


@checked(at_least(0.0, "translation_std_per_sqrt_m", "lateral_std_per_sqrt_m", "heading_std_per_sqrt_m",
                  "heading_std_per_sqrt_rad"),
         above(-1, "scale_bias"))
@dataclasses.dataclass(frozen=True)
class OdometryNoise:
    """Drift model of wheel odometry (all zero: odometry equals the true pose)."""

    translation_std_per_sqrt_m: float = 0.02  # std (m) of the distance error after 1 m driven; grows with sqrt(d)
    lateral_std_per_sqrt_m: float = 0.01  # std (m) of the sideways error after 1 m driven
    heading_std_per_sqrt_m: float = 0.01  # std (rad) of the heading error after 1 m driven
    heading_std_per_sqrt_rad: float = 0.03  # std (rad) of the heading error after turning 1 rad
    scale_bias: float = 0.01  # odometry reports (1 + scale_bias) times the distance driven
    heading_bias_per_m: float = 0.002  # systematic heading drift, rad per metre driven (uneven slip)
    slip_gain: float = 1.0  # terrain slip: every term x (1 + slip_gain (1/friction - 1)); grass x1.33, mud x2.9

    def scaled(self, factor: float) -> OdometryNoise:
        """The same model with every noise level multiplied by `factor` (0: perfect odometry); the
        terrain dependence (slip_gain) is kept."""
        return OdometryNoise(**{f.name: getattr(self, f.name) * (1.0 if f.name == "slip_gain" else factor)
                                for f in dataclasses.fields(self)})


def slip_factor(friction: jax.Array, noise: OdometryNoise) -> jax.Array:
    """() multiplier of every odometry error term on ground of sliding friction `friction` (1: pavement)."""
    return 1.0 + noise.slip_gain * (1.0 / jnp.maximum(friction, 1e-3) - 1.0)


def noisy_delta(key: jax.Array, true_delta: jax.Array, noise: OdometryNoise,
                slip: jax.Array | float = 1.0) -> jax.Array:
    """The increment (3,) odometry reports for the true body-frame increment (3,), every error term
    (biases and random errors) multiplied by `slip` (`slip_factor` of the ground)."""
    dist = jnp.linalg.norm(true_delta[:2])
    turn = jnp.abs(true_delta[2])
    eps = slip * jax.random.normal(key, (3,))
    scale = 1 + slip * noise.scale_bias
    forward = true_delta[0] * scale + noise.translation_std_per_sqrt_m * jnp.sqrt(dist) * eps[0]
    lateral = true_delta[1] * scale + noise.lateral_std_per_sqrt_m * jnp.sqrt(dist) * eps[1]
    heading_std = jnp.sqrt(noise.heading_std_per_sqrt_m**2 * dist + noise.heading_std_per_sqrt_rad**2 * turn)
    dtheta = true_delta[2] + slip * noise.heading_bias_per_m * dist + heading_std * eps[2]
    return jnp.stack([forward, lateral, dtheta])


def odometry_step(key: jax.Array, odom_pose: jax.Array, true_delta: jax.Array, noise: OdometryNoise,
                  slip: jax.Array | float = 1.0) -> jax.Array:
    """Next odometry pose (3,): odom_pose (+) the noisy version of true_delta (body frame), errors x slip."""
    return se2_compose(odom_pose, noisy_delta(key, true_delta, noise, slip))


def odometry_track(key: jax.Array, true_poses: jax.Array, noise: OdometryNoise) -> jax.Array:
    """Odometry poses (T, 3) for a true trajectory (T, 3), starting at the true first pose."""
    deltas = se2_between(true_poses[:-1], true_poses[1:])
    keys = jax.random.split(key, deltas.shape[0])

    def step(pose, inputs):
        k, delta = inputs
        nxt = odometry_step(k, pose, delta, noise)
        return nxt, nxt

    _, poses = jax.lax.scan(step, true_poses[0], (keys, deltas))
    return jnp.concatenate([true_poses[:1], poses], 0)
