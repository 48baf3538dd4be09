"""A planar lidar scan: ranges on fixed beam angles, shared by the simulator and the planner."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from vrlpap_jax.validate import Relation, above, at_least, checked


@checked(at_least(1, "num_beams"),
         above(0, "range_max_m"),
         Relation("angle_max_rad", lambda s: s.num_beams == 1 or s.angle_min_rad < s.angle_max_rad,
                  "a number > angle_min_rad (beams run counter-clockwise)"))
@dataclasses.dataclass(frozen=True)
class LidarSpec:
    """Beam geometry of a 2-D scan in the robot base frame (like sensor_msgs/LaserScan)."""

    num_beams: int = 360  # beams, evenly spaced from angle_min_rad to angle_max_rad inclusive
    angle_min_rad: float = -np.pi  # first beam, counter-clockwise from +x (forward)
    angle_max_rad: float = np.pi * (1 - 2 / 360)  # last beam
    range_max_m: float = 10.0  # returns at or beyond this (or inf/NaN) are "no obstacle"
    offset_m: tuple[float, float] = (0.0, 0.0)  # sensor position in the base frame (x, y)

    def angles(self) -> np.ndarray:
        return np.linspace(self.angle_min_rad, self.angle_max_rad, self.num_beams, dtype=np.float32)


def scan_to_points(spec: LidarSpec, ranges: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Ranges (num_beams,) -> base-frame obstacle points (num_beams, 2) and hit mask (num_beams,).

    Non-finite ranges and ranges at or beyond range_max_m are misses (their point is 0, 0).
    """
    angles = jnp.asarray(spec.angles())
    hit = jnp.isfinite(ranges) & (ranges > 0) & (ranges < spec.range_max_m)
    r = jnp.where(hit, ranges, 0.0)
    points = jnp.stack([r * jnp.cos(angles) + spec.offset_m[0], r * jnp.sin(angles) + spec.offset_m[1]], -1)
    return jnp.where(hit[:, None], points, 0.0), hit
