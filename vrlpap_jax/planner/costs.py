"""Cost terms of one arc: free path length, clearance, progress, preference; neighbour blur over arcs.

Free path length (exact swept-rectangle geometry). The footprint box x in [-rear, front],
y in [-w, w] moves along the arc. Seen from the robot, an obstacle point turns clockwise about the
arc's centre (0, 1/c) (for left turns; right turns are mirrored) on a circle of fixed radius, or
slides straight back when c = 0. The robot first touches the point where that circle first meets
the box boundary: intersect the circle with the four edge lines (at most 8 points), order the
intersections that lie on their edge by the clockwise angle from the point (a pseudo-angle, no
trigonometry), and turn the first into arc length (angle / c, one atan2 per point). A point
already inside the box blocks at 0. The near roots and the angles are written in terms of c,
not 1/c, so c -> 0 tends to the straight case (the roots that need 1/c move out of reach). The
original runtime skipped obstacles on curved arcs entirely; the NumPy reference in
tests/test_planner_geometry.py (brute-force stepping of the box) checks straight and curved arcs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vrlpap_jax.planner.arcs import TINY_CURVATURE, _mirror, along_arc, offset_from_arc

TWO_PI = 2.0 * jnp.pi


def _rotation(c, qx, qy, ex, ey):
    """Scaled sine and cosine of the counter-clockwise angle from q to e about (0, 1/c) (c >= 0):
    (cross, dot) of u = c (q - centre) = (c qx, c qy - 1) and v likewise for e, with the cross
    product's factor c kept apart (cross = c * cross_over_c) so that c -> 0 stays exact."""
    cross_over_c = (ex - qx) + c * (qx * ey - qy * ex)
    dot = c * c * qx * ex + (c * qy - 1.0) * (c * ey - 1.0)
    return cross_over_c, dot


def _travel_to(c, qx, qy, ex, ey):
    """Arc length after which a point starting at q (robot frame) reaches e, turning clockwise
    about (0, 1/c) (c >= 0); c = 0: sliding straight back. inf when never."""
    cross_over_c, dot = _rotation(c, qx, qy, ex, ey)
    ccw = jnp.arctan2(c * cross_over_c, dot)
    straight = c < TINY_CURVATURE
    c_safe = jnp.where(straight, 1.0, c)
    turning = jnp.where(ccw <= 0, -ccw, TWO_PI - ccw) / c_safe
    sliding = jnp.where(cross_over_c <= 0, -cross_over_c, jnp.inf)  # e behind q: reached after q_x - e_x
    return jnp.where(straight, sliding, turning)


def _travel_order(c, qx, qy, ex, ey, scale):
    """A key that orders the intersection points e of one obstacle point q by travel, without
    atan2: a pseudo-angle of the clockwise rotation (sine in the first quadrant, where small
    angles need the precision), or the sliding distance on straight arcs. scale = |u|^2."""
    cross_over_c, dot = _rotation(c, qx, qy, ex, ey)
    sin_cw = -c * cross_over_c  # |u||v| sin(clockwise angle), |v| = |u|
    pseudo = jnp.where(dot >= 0, jnp.where(sin_cw >= 0, sin_cw, 4.0 * scale + sin_cw), 2.0 * scale - sin_cw)
    sliding = jnp.where(cross_over_c <= 0, -cross_over_c, jnp.inf)
    return jnp.where(c < TINY_CURVATURE, sliding, pseudo)


def _edge_intersections(c, qx, qy, box):
    """The (up to) 8 points (ex, ey, on_edge) where the circle of q about (0, 1/c) meets the box's
    edge lines, on_edge: the point lies within its edge."""
    front, rear, hw = box
    n2 = qx * qx + qy * qy
    c_safe = jnp.where(c < TINY_CURVATURE, TINY_CURVATURE, c)
    # Vertical edges x = a: (y - 1/c)^2 = r_p^2 - a^2, roots y = E / (1 + sqrt(1 - cE)) and (1 + sqrt(1 - cE)) / c.
    for a in (front, -rear):
        E = 2.0 * qy - c * (n2 - a * a)
        disc = 1.0 - c * E
        root = jnp.sqrt(jnp.maximum(disc, 0.0))
        for y in (E / (1.0 + root), (1.0 + root) / c_safe):
            yield jnp.full_like(y, a), y, (disc >= 0) & (jnp.abs(y) <= hw)
    # Horizontal edges y = b: x^2 = |q|^2 - b^2 - 2 (q_y - b) / c.
    for b in (hw, -hw):
        x2 = n2 - b * b - 2.0 * (qy - b) / c_safe
        x = jnp.sqrt(jnp.maximum(x2, 0.0))
        for xx in (x, -x):
            yield xx, jnp.full_like(xx, b), (x2 >= 0) & (xx >= -rear) & (xx <= front)


def contact_distance(curvature: jax.Array, points: jax.Array, box: tuple[float, float, float]) -> jax.Array:
    """Arc length (P,) the base travels along the arc before the footprint box touches each point.

    curvature: () 1/m. points: (P, 2) base frame. box: (front, rear, half_width) metres.
    0 for points inside the box, inf for points the box never reaches.
    """
    front, rear, hw = box
    c, q = _mirror(curvature, points)
    qx, qy = q[:, 0], q[:, 1]
    # Keep the first intersection by a cheap key (a running min, no gathers), then one atan2.
    scale = (c * qx) ** 2 + (c * qy - 1.0) ** 2
    best_key, best_x, best_y = jnp.full_like(qx, jnp.inf), qx, qy
    for ex, ey, on_edge in _edge_intersections(c, qx, qy, box):
        key = jnp.where(on_edge, _travel_order(c, qx, qy, ex, ey, scale), jnp.inf)
        better = key < best_key
        best_key = jnp.where(better, key, best_key)
        best_x, best_y = jnp.where(better, ex, best_x), jnp.where(better, ey, best_y)
    travel = jnp.where(jnp.isfinite(best_key), _travel_to(c, qx, qy, best_x, best_y), jnp.inf)
    inside = (qx >= -rear) & (qx <= front) & (jnp.abs(qy) <= hw)
    return jnp.where(inside, 0.0, travel)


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
