"""Cost terms of one arc: free path length, clearance, progress, preference; neighbour blur over arcs.

Free path length (exact swept-rectangle geometry). The footprint box x in [-rear, front],
y in [-w, w] moves along the arc. Seen from the robot, an obstacle point turns clockwise about the
arc's centre (0, 1/c) (for left turns; right turns are mirrored) on a circle of fixed radius, or
slides straight back when c = 0. The robot first touches the point where that circle first meets
the box boundary: intersect the circle with the four edge lines (at most 8 points), measure the
clockwise angle from the point to each intersection inside its edge, and take the smallest as
arc length (angle / c). A point already inside the box blocks at 0. Every formula is written in
terms of c (never 1/c) so that c -> 0 tends to the straight case without a branch; the
original runtime skipped obstacles on curved arcs entirely, and the NumPy reference in
tests/test_planner_geometry.py (brute-force stepping of the box) checks this for both.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vrlpap_jax.planner.arcs import TINY_CURVATURE, _mirror, along_arc, offset_from_arc

TWO_PI = 2.0 * jnp.pi


def _travel_to(c, q, e):
    """Arc length after which a point starting at q (robot frame) reaches e, turning clockwise
    about (0, 1/c) (c >= 0); c = 0: sliding straight back. inf when never."""
    # Vectors from the centre, scaled by c: u = c (q - centre) = (c qx, c qy - 1), v likewise for e.
    cross_over_c = (e[..., 0] - q[..., 0]) + c * (q[..., 0] * e[..., 1] - q[..., 1] * e[..., 0])
    dot = c * c * q[..., 0] * e[..., 0] + (c * q[..., 1] - 1.0) * (c * e[..., 1] - 1.0)
    ccw = jnp.arctan2(c * cross_over_c, dot)
    straight = c < TINY_CURVATURE
    c_safe = jnp.where(straight, 1.0, c)
    turning = jnp.where(ccw <= 0, -ccw, TWO_PI - ccw) / c_safe
    sliding = jnp.where(cross_over_c <= 0, -cross_over_c, jnp.inf)  # e behind q: reached after q_x - e_x
    return jnp.where(straight, sliding, turning)


def contact_distance(curvature: jax.Array, points: jax.Array, box: tuple[float, float, float]) -> jax.Array:
    """Arc length (P,) the base travels along the arc before the footprint box touches each point.

    curvature: () 1/m. points: (P, 2) base frame. box: (front, rear, half_width) metres.
    0 for points inside the box, inf for points the box never reaches.
    """
    front, rear, hw = box
    c, q = _mirror(curvature, points)
    qx, qy = q[:, 0], q[:, 1]
    n2 = qx * qx + qy * qy
    c_safe = jnp.where(c < TINY_CURVATURE, TINY_CURVATURE, c)
    hits = []
    # Vertical edges x = a: (y - 1/c)^2 = r_p^2 - a^2, roots y = E / (1 + sqrt(1 - cE)) and (1 + sqrt(1 - cE)) / c.
    for a in (front, -rear):
        E = 2.0 * qy - c * (n2 - a * a)
        disc = 1.0 - c * E
        root = jnp.sqrt(jnp.maximum(disc, 0.0))
        for y in (E / (1.0 + root), (1.0 + root) / c_safe):
            ok = (disc >= 0) & (jnp.abs(y) <= hw)
            hits.append((jnp.stack([jnp.full_like(y, a), y], -1), ok))
    # Horizontal edges y = b: x^2 = |q|^2 - b^2 - 2 (q_y - b) / c.
    for b in (hw, -hw):
        x2 = n2 - b * b - 2.0 * (qy - b) / c_safe
        x = jnp.sqrt(jnp.maximum(x2, 0.0))
        for xx in (x, -x):
            ok = (x2 >= 0) & (xx >= -rear) & (xx <= front)
            hits.append((jnp.stack([xx, jnp.full_like(xx, b)], -1), ok))
    travel = jnp.stack([jnp.where(ok, _travel_to(c, q, e), jnp.inf) for e, ok in hits], axis=0)
    inside = (qx >= -rear) & (qx <= front) & (jnp.abs(qy) <= hw)
    return jnp.where(inside, 0.0, jnp.min(travel, axis=0))


def free_path_length(curvature: jax.Array, points: jax.Array, hit: jax.Array, box: tuple[float, float, float],
                     length: jax.Array) -> jax.Array:
    """Free path length () of an arc of `length` metres: how far the footprint moves before the
    first contact with an obstacle point. points: (P, 2); hit: (P,) which points are real returns."""
    d = jnp.where(hit, contact_distance(curvature, points, box), jnp.inf)
    return jnp.minimum(jnp.min(d, initial=jnp.inf), length)


def clearance(curvature: jax.Array, points: jax.Array, hit: jax.Array, half_width: float, free_length: jax.Array,
              clearance_max: float) -> jax.Array:
    """Lateral clearance () along the free part of the arc, in [0, clearance_max] metres.

    Over the obstacle points whose projection onto the arc lies within [0, free_length]: the
    smallest distance from the point to the arc's centre line minus the footprint's half width
    (the gap between the footprint's side and the point as the robot passes it).
    """
    s = along_arc(curvature, points)
    gap = offset_from_arc(curvature, points) - half_width
    beside = hit & (s >= 0) & (s <= free_length)
    return jnp.clip(jnp.min(jnp.where(beside, gap, clearance_max), initial=clearance_max), 0.0, clearance_max)


def discount_weights(s: jax.Array, gamma: float) -> jax.Array:
    """gamma ** s for arc lengths s (K,): positive for every s (the runtime's 1 - s/4 went negative)."""
    return jnp.exp(s * jnp.log(gamma))


def preference_cost(sample_costs: jax.Array, s: jax.Array, gamma: float) -> jax.Array:
    """J_p (): discounted mean of the cost-map values read at each sample's own cell.

    sample_costs: (K,) J_c at the arc's samples; s: (K,) their arc lengths. Normalised by the
    weights, so arcs of different lengths compare on cost per metre, not on length.
    """
    w = discount_weights(s, gamma)
    return jnp.sum(w * sample_costs) / jnp.sum(w)


def progress_cost(end_xy: jax.Array, goal_base: jax.Array) -> jax.Array:
    """J_f (): distance from the arc's free end (2,) to the goal (2,), both base frame."""
    return jnp.linalg.norm(goal_base - end_xy)


def blur_neighbours(arc_costs: jax.Array, blur: float) -> jax.Array:
    """Neighbour-arc smoothing of (options, arcs) costs: J_i + blur * sum_n (J_n - J_i) over the
    arcs beside i (one at either end). Subtracts J_i, so uniform costs stay as they are (the
    original runtime added, which scaled every cost and biased ties)."""
    left = jnp.concatenate([arc_costs[:, :1], arc_costs[:, :-1]], axis=1)  # edge arcs: zero difference
    right = jnp.concatenate([arc_costs[:, 1:], arc_costs[:, -1:]], axis=1)
    return arc_costs + blur * ((left - arc_costs) + (right - arc_costs))
