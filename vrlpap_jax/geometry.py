"""Planar geometry, once for both sides: angles, SE(2) poses and points, polylines.

Poses are (..., 3) arrays (x, y, theta) in metres and radians; points (..., 2). The robot base
frame is x forward, y left (REP 103).

- `wrap_angle`, `se2_compose`, `se2_between` take NumPy or JAX arrays and answer in kind (NumPy
  in float64 on the host, JAX inside jit);
- `world_to_base`, `base_to_world` are JAX (they run inside the planner, the simulator and the
  projection operator);
- `se2_exp`, `se2_log` and the polyline helpers are NumPy (host-side import, mining, routes).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# Below this |rotation| (radians) the SE(2) exp/log use Taylor series: sin(w)/w is 0/0 at w = 0.
SMALL_ANGLE_RAD = 1e-6


def _xp(*arrays):
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


# --------------------------------------------------------------------------- angles and SE(2)


def wrap_angle(theta):
    """Angles wrapped to [-pi, pi)."""
    xp = _xp(theta)
    return xp.mod(xp.asarray(theta) + xp.pi, 2 * xp.pi) - xp.pi


def se2_compose(a, b):
    """a * b for poses (..., 3): b expressed in a's frame, returned in a's parent frame (apply the
    body-frame increment b to the pose a)."""
    xp = _xp(a, b)
    c, s = xp.cos(a[..., 2]), xp.sin(a[..., 2])
    return xp.stack([a[..., 0] + c * b[..., 0] - s * b[..., 1],
                     a[..., 1] + s * b[..., 0] + c * b[..., 1],
                     wrap_angle(a[..., 2] + b[..., 2])], axis=-1)


def se2_between(a, b):
    """a^-1 * b: pose b (..., 3) expressed in the frame of pose a (..., 3)."""
    xp = _xp(a, b)
    c, s = xp.cos(a[..., 2]), xp.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return xp.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[..., 2] - a[..., 2])], axis=-1)


def world_to_base(pose: jax.Array, xy_world: jax.Array) -> jax.Array:
    """World points (..., 2) into the base frame of `pose` (x, y, theta)."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    d = xy_world - pose[:2]
    return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def base_to_world(pose: jax.Array, xy_base: jax.Array) -> jax.Array:
    """Base-frame points (..., 2) of `pose` into the world frame."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    return jnp.stack([c * xy_base[..., 0] - s * xy_base[..., 1] + pose[0],
                      s * xy_base[..., 0] + c * xy_base[..., 1] + pose[1]], axis=-1)


def _v_factors(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sin w / w, (1 - cos w) / w), with series near w = 0."""
    small = np.abs(w) < SMALL_ANGLE_RAD
    ws = np.where(small, 1.0, w)
    a = np.where(small, 1.0 - w * w / 6.0, np.sin(ws) / ws)
    b = np.where(small, w / 2.0 - w ** 3 / 24.0, (1.0 - np.cos(ws)) / ws)
    return a, b


def se2_exp(xi: np.ndarray) -> np.ndarray:
    """Pose reached from the origin by the body twist xi = (vx, vy, w) (..., 3) applied for unit time."""
    a, b = _v_factors(xi[..., 2])
    return np.stack([a * xi[..., 0] - b * xi[..., 1], b * xi[..., 0] + a * xi[..., 1], wrap_angle(xi[..., 2])], -1)


def se2_log(pose: np.ndarray) -> np.ndarray:
    """Inverse of `se2_exp` for |theta| < pi: the twist (..., 3) that reaches `pose`."""
    w = wrap_angle(pose[..., 2])
    a, b = _v_factors(w)
    det = a * a + b * b  # V = [[a, -b], [b, a]] is a scaled rotation; V^-1 = V^T / det
    return np.stack([(a * pose[..., 0] + b * pose[..., 1]) / det, (-b * pose[..., 0] + a * pose[..., 1]) / det, w], -1)


# --------------------------------------------------------------------------- polylines (NumPy)


def polyline_length(points: np.ndarray) -> float:
    """Length in metres of a polyline (P, 2) (0 for fewer than two points)."""
    points = np.asarray(points, dtype=float)
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1))) if len(points) > 1 else 0.0


def arc_length(points: np.ndarray) -> np.ndarray:
    """(P,) cumulative arc length along a polyline (P, 2), from 0."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def interpolate_along(points: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 2) points of a polyline (P, 2) at arc lengths t, s its arc_length."""
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], -1)


def resample_polyline(points: np.ndarray, spacing_m: float) -> np.ndarray:
    """Points (P, 2) -> points evenly spaced along the polyline, at most `spacing_m` apart, ends kept
    (at least two points; a polyline of zero length gives its first point)."""
    s = arc_length(points)
    if s[-1] <= 0:
        return points[:1].copy()
    n = max(2, int(np.ceil(s[-1] / spacing_m)) + 1)
    return interpolate_along(points, s, np.linspace(0.0, s[-1], n))


def points_every(points: np.ndarray, spacing_m: float) -> np.ndarray:
    """Points (P, 2) -> the points exactly `spacing_m` apart along the polyline from its start, and
    its end (so the last step may be shorter)."""
    s = arc_length(points)
    return interpolate_along(points, s, np.append(np.arange(0.0, s[-1], spacing_m), s[-1]))


def line_integral(points: np.ndarray, field, step_m: float = 0.02) -> float:
    """Integral of a field along a polyline (P, 2) by the midpoint rule: each segment cut into equal
    pieces at most `step_m` long (its vertices kept, so no corner is cut), each piece's length times
    `field` ((K, 2) points -> (K,) values) at its midpoint."""
    points = np.asarray(points, float)
    seg = np.diff(points, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    pieces = np.maximum(1, np.ceil(lengths / step_m)).astype(int)
    which = np.repeat(np.arange(len(seg)), pieces)
    first = np.repeat(np.cumsum(pieces) - pieces, pieces)
    t = (np.arange(pieces.sum()) - first + 0.5) / pieces[which]
    mid = points[which] + t[:, None] * seg[which]
    return float(np.sum(np.asarray(field(mid), float) * (lengths / pieces)[which]))


def resample_poses(points: np.ndarray, spacing_m: float) -> np.ndarray:
    """Poses (M, 3) evenly spaced at most `spacing_m` apart along a polyline (K, 2), ends included,
    heading along the path."""
    s = arc_length(points)
    n = max(int(np.ceil(s[-1] / spacing_m)), 1) + 1
    xy = interpolate_along(points, s, np.linspace(0.0, s[-1], n))
    heading_xy = np.gradient(xy, axis=0) if n > 1 else np.array([[1.0, 0.0]])
    return np.concatenate([xy, np.arctan2(heading_xy[:, 1], heading_xy[:, 0])[:, None]], axis=-1)
