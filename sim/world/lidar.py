"""A simulated 2-D lidar: analytic ray casts against a world's obstacle footprints.

Beams lie in the ground plane at the angles of a `vrlpap_jax.lidar.LidarSpec`, from the sensor
at `spec.offset_m` in the base frame. Every obstacle slot is a circle (cylinder) or an oriented
rectangle (box) whatever its height: a planning lidar that reports the footprints the robot
could hit (tree canopies are above it and are not obstacles). A beam returns the distance to the
first footprint it enters, `spec.range_max_m` when it hits nothing within range (a miss in
`scan_to_points`), and 0 when the sensor is inside a footprint.

Jit- and vmap-ready: `jax.vmap(lidar_scan, in_axes=(None, 0, None))` over poses, or over a
batched World with `sim.world.worlds.world_in_axes`.

`noisy_ranges` adds what a real scanner does to a scan: Gaussian range noise on every return and
dropouts (a return lost, reported as no return), drawn from a key, so every trial sees its own.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from sim.world.worlds import BOX, CYLINDER, World
from vrlpap_jax.geometry import base_to_world
from vrlpap_jax.lidar import LidarSpec


@dataclasses.dataclass(frozen=True)
class LidarNoise:
    """Range noise and dropouts of the simulated scanner (all zero: a perfect scan)."""

    range_std_m: float = 0.02  # std of the Gaussian error of each return (m)
    dropout_rate: float = 0.02  # share of returns lost, independently per beam and scan (read as no return)


def noisy_ranges(key: jax.Array, ranges: jax.Array, noise: LidarNoise, range_max_m: float) -> jax.Array:
    """Ranges (B,) with noise: each return (< range_max_m) gets N(0, range_std_m) added (clipped to
    [0, range_max_m]) and is lost with probability dropout_rate (then range_max_m, no return);
    beams without a return stay without one."""
    range_key, drop_key = jax.random.split(key)
    hit = ranges < range_max_m
    noisy = jnp.clip(ranges + noise.range_std_m * jax.random.normal(range_key, ranges.shape), 0.0, range_max_m)
    lost = jax.random.uniform(drop_key, ranges.shape) < noise.dropout_rate
    return jnp.where(hit & ~lost, noisy, range_max_m).astype(ranges.dtype)


def lidar_scan(world: World, pose: jax.Array, spec: LidarSpec = LidarSpec()) -> jax.Array:
    """Ranges (num_beams,) float32 in metres from the robot at world pose (x, y, theta)."""
    origin = base_to_world(pose, jnp.asarray(spec.offset_m, jnp.float32))
    angles = pose[2] + jnp.asarray(spec.angles())
    dirs = jnp.stack([jnp.cos(angles), jnp.sin(angles)], -1)  # (B, 2)
    t = ray_distances(world, origin, dirs)  # (B, K)
    return jnp.minimum(jnp.min(t, axis=-1), spec.range_max_m)


def ray_distances(world: World, origin: jax.Array, dirs: jax.Array) -> jax.Array:
    """(B, K) distance along each unit ray (B, 2) from origin (2,) to each slot (inf: miss)."""
    circle = _ray_circles(origin, dirs, world.obstacle_xy, world.obstacle_size[:, 0])
    box = _ray_boxes(origin, dirs, world.obstacle_xy, world.obstacle_size, world.obstacle_yaw)
    kind = world.obstacle_kind
    return jnp.where(kind == CYLINDER, circle, jnp.where(kind == BOX, box, jnp.inf))


def _ray_circles(o, d, centres, radii):
    p = o - centres  # (K, 2)
    b = d @ p.T  # (B, K): d . (o - c)
    c = jnp.sum(p * p, -1) - radii**2  # (K,)
    disc = b * b - c
    t = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
    hit = (disc >= 0) & (t >= 0)
    inside = c <= 0
    return jnp.where(inside, 0.0, jnp.where(hit, t, jnp.inf))


def _ray_boxes(o, d, centres, half, yaw):
    c, s = jnp.cos(yaw), jnp.sin(yaw)  # (K,)
    p = o - centres
    lo = jnp.stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1]], -1)  # (K, 2) box frame
    ld = jnp.stack([d[:, None, 0] * c + d[:, None, 1] * s, -d[:, None, 0] * s + d[:, None, 1] * c], -1)  # (B, K, 2)
    inv = 1.0 / jnp.where(jnp.abs(ld) > 1e-12, ld, jnp.where(ld >= 0, 1e-12, -1e-12))
    t0 = (-half - lo) * inv
    t1 = (half - lo) * inv
    t_near = jnp.max(jnp.minimum(t0, t1), -1)
    t_far = jnp.min(jnp.maximum(t0, t1), -1)
    inside = jnp.all(jnp.abs(lo) <= half, -1)  # (K,)
    hit = (t_near <= t_far) & (t_near >= 0)
    return jnp.where(inside, 0.0, jnp.where(hit, t_near, jnp.inf))


def clearance(world: World, pose: jax.Array, spec: LidarSpec = LidarSpec()) -> jax.Array:
    """() nearest return of the scan (range_max_m when nothing is in range)."""
    return jnp.min(lidar_scan(world, pose, spec))
