"""Trajectory metrics of the closed-loop evaluation (NumPy; evaluation only, never in training).

Trajectories are (N, 2) world xy in metres, sampled at times (N,) seconds where time matters.

Hausdorff distance, two forms (both reported):
- the standard form, `hausdorff_max_m = max(h(A, B), h(B, A))`;
- the paper's form, `hausdorff_m = h(A, B) + h(B, A)`, the sum of the two directed distances,
  where `h(A, B) = max over a in A of min over b in B of |a - b|`.
Directed distances are taken to the reference *polyline* (segments, not only its vertices),
so they do not depend on how densely the reference was sampled; for densely sampled curves
both agree with scipy.spatial.distance.directed_hausdorff (tested).

Driven motion only: when the safety operator intervenes it carries the robot back onto the
reference, and that jump is not driving. `split_at_carries` cuts a trajectory into the pieces
the wheels drove; `driven_metrics` measures Hausdorff (both forms), the distance CDF, the share
within x m and off-path seconds over those pieces, so a carry can never lend a planner the
stretch of reference it skipped. Point samples for the CDF are taken every `spacing_m` along each
piece (the share is "of the distance driven", as in the paper's extended run), so neither a
robot standing still nor the carried jump adds samples.

The person's cost (`run_cost_ratio`): what the run cost under the demonstrator's hidden cost per
metre, over what the reference costs, so 1.02 is a run 2 % dearer to the person than their own
route. It does not care *where* a run drove, only what the ground cost: two routes a metre apart
and two 8 m apart that cost the same score the same, which the distances above cannot tell apart.
A carry is charged as the straight move it stands in for, so skipping a stretch never makes a
run cheaper.

`lap_legs` and `leg_comparison` cut a run's reference at its goals and compare a route with it leg by
leg under a given cost (`bench.route_ceiling`: how near the person's own cost a far-off route is).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence

import numpy as np

from vrlpap_jax.geometry import line_integral, points_every


def point_to_polyline_distance(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Distance (N,) from each point (N, 2) to the nearest point of a polyline (M, 2)."""
    points = np.asarray(points, dtype=float)
    polyline = np.asarray(polyline, dtype=float)
    if len(polyline) == 1:
        return np.linalg.norm(points - polyline[0], axis=1)
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    length2 = np.maximum(np.sum(ab * ab, axis=1), 1e-18)
    best = np.full(len(points), np.inf)
    # Chunked over points so memory stays O(chunk x segments).
    for start in range(0, len(points), 2048):
        p = points[start:start + 2048, None, :]
        t = np.clip(np.sum((p - a) * ab, axis=-1) / length2, 0.0, 1.0)
        d = np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)
        best[start:start + 2048] = d.min(axis=1)
    return best


def directed_hausdorff_m(a: np.ndarray, b: np.ndarray) -> float:
    """h(A, B): the farthest any point of A is from the polyline B."""
    return float(point_to_polyline_distance(a, b).max())


def hausdorff(trajectory: np.ndarray, reference: np.ndarray) -> dict[str, float]:
    """{"hausdorff_m": paper's sum form, "hausdorff_max_m": standard max form}."""
    forward = directed_hausdorff_m(trajectory, reference)
    backward = directed_hausdorff_m(reference, trajectory)
    return {"hausdorff_m": forward + backward, "hausdorff_max_m": max(forward, backward)}


def distance_cdf(trajectory: np.ndarray, reference: np.ndarray, grid_m: np.ndarray | None = None) -> dict:
    """Empirical CDF of the distance from the trajectory's points to the reference.

    Returns {"distance_m": grid, "fraction": share of points within each grid distance}.
    Points should be evenly spaced in time or arc length for the fraction to mean "of the run".
    """
    d = point_to_polyline_distance(trajectory, reference)
    grid = np.linspace(0.0, 5.0, 101) if grid_m is None else np.asarray(grid_m, dtype=float)
    fraction = np.searchsorted(np.sort(d), grid, side="right") / max(len(d), 1)
    return {"distance_m": grid.tolist(), "fraction": fraction.tolist()}


def within_fraction(trajectory: np.ndarray, reference: np.ndarray, radius_m: float = 1.0) -> float:
    """Share of the trajectory's points within `radius_m` of the reference."""
    return float(np.mean(point_to_polyline_distance(trajectory, reference) <= radius_m))


def avoided_classes(reference_classes: np.ndarray, class_costs: np.ndarray, min_share: float = 0.05) -> np.ndarray:
    """Classes the demonstrator avoids: (C,) bool.

    The classes the reference drives on for at least `min_share` of its samples are "on path";
    every class whose hidden cost exceeds the costliest on-path class is avoided. (Brief
    crossings of a costly class, e.g. a strip of grass between two sidewalks, don't make it
    "on path".)
    """
    reference_classes = np.asarray(reference_classes, dtype=int)
    class_costs = np.asarray(class_costs, dtype=float)
    share = np.bincount(reference_classes, minlength=len(class_costs)) / max(len(reference_classes), 1)
    on_path = share >= min_share
    if not np.any(on_path):
        return np.zeros(len(class_costs), bool)
    return class_costs > class_costs[on_path].max()


def off_path_seconds(times_s: np.ndarray, classes: np.ndarray, avoided: np.ndarray) -> float:
    """Seconds spent on avoided classes: each sample counts for the time until the next one."""
    times_s = np.asarray(times_s, dtype=float)
    if len(times_s) < 2:
        return 0.0
    dt = np.diff(times_s)
    return float(np.sum(dt[np.asarray(avoided)[np.asarray(classes[:-1], dtype=int)]]))


REFERENCE_SPACING_M = 0.02  # reference samples for h(reference, driven): exact to 1 cm


def split_at_carries(points: np.ndarray, carried: np.ndarray) -> list[np.ndarray]:
    """Pieces of a trajectory (N, 2) the wheels drove: cut after each step i -> i + 1 with
    carried[i] (N - 1,) bool (the operator moved the robot). Every point is in exactly one piece."""
    points = np.asarray(points, dtype=float)
    carried = np.asarray(carried, dtype=bool)
    if carried.shape != (max(len(points) - 1, 0),):
        raise ValueError(f"carried must have one flag per step ({len(points) - 1}), got {carried.shape}")
    return np.split(points, np.flatnonzero(carried) + 1)


def lift_points(run: dict) -> np.ndarray:
    """(K, 2) where the operator lifted the robot in an episode summary: the last point of every
    driven piece but the last (none without pieces)."""
    return np.array([p[-1] for p in run.get("pieces", [])[:-1] if len(p)]).reshape(-1, 2)


def driven_samples(pieces: list[np.ndarray], spacing_m: float = 0.1) -> np.ndarray:
    """(S, 2) points every `spacing_m` along each piece (ends kept), never across a carry. A piece
    the robot did not move along counts once, so a run that never moved still has samples."""
    return np.concatenate([points_every(p, spacing_m) for p in pieces if len(p)])


def piece_distances(points: np.ndarray, pieces: list[np.ndarray]) -> np.ndarray:
    """(N,) distance from each point (N, 2) to the nearest driven piece (each its own polyline)."""
    return np.min([point_to_polyline_distance(points, p) for p in pieces if len(p)], axis=0)


def driven_hausdorff(pieces: list[np.ndarray], reference: np.ndarray,
                     reference_spacing_m: float = REFERENCE_SPACING_M) -> dict[str, float]:
    """`hausdorff` over the driven pieces: the reference stretch a carry skipped is as far from the
    trajectory as the nearest driven piece, not on a segment the operator's jump drew. h(ref, pieces)
    is taken from reference points every `reference_spacing_m` (not only its vertices), so it is
    exact to within half that spacing however sparse the reference's vertices are."""
    forward = max(directed_hausdorff_m(p, reference) for p in pieces if len(p))
    reference_points = points_every(np.asarray(reference, float), reference_spacing_m)
    backward = float(piece_distances(reference_points, pieces).max())
    return {"hausdorff_m": forward + backward, "hausdorff_max_m": max(forward, backward)}


def driven_metrics(pieces: list[np.ndarray], reference: np.ndarray, within_m: float = 1.0,
                   spacing_m: float = 0.1) -> dict:
    """Hausdorff (both forms), the distance CDF and the share within `within_m` over the driven
    pieces (samples every `spacing_m` of driving)."""
    samples = driven_samples(pieces, spacing_m)
    return {**driven_hausdorff(pieces, reference), "cdf": distance_cdf(samples, reference),
            "within_fraction": within_fraction(samples, reference, within_m)}


def driven_off_path_seconds(times_s: np.ndarray, classes: np.ndarray, avoided: np.ndarray,
                            carried: np.ndarray) -> float:
    """`off_path_seconds` without the carried steps (the robot was in the operator's hands)."""
    times_s = np.asarray(times_s, dtype=float)
    if len(times_s) < 2:
        return 0.0
    on_avoided = np.asarray(avoided)[np.asarray(classes[:-1], dtype=int)]
    return float(np.sum(np.diff(times_s)[on_avoided & ~np.asarray(carried, dtype=bool)]))


def run_cost_ratio(pieces: list[np.ndarray], reference: np.ndarray,
                   cost_per_m: Callable[[np.ndarray], np.ndarray], step_m: float = 0.02) -> float:
    """The run's cost under `cost_per_m` ((K, 2) points -> (K,) cost per metre) over the reference's
    (nan if the reference costs nothing): the driven pieces in order, each carry between two pieces
    charged as the straight move from where the robot was lifted to where it was put down."""
    run = np.concatenate([p for p in pieces if len(p)])
    reference_cost = line_integral(reference, cost_per_m, step_m)
    return line_integral(run, cost_per_m, step_m) / reference_cost if reference_cost > 0 else float("nan")


def summarize_metrics(rows: list[dict], keys: tuple[str, ...]) -> dict[str, dict[str, float]]:
    """Mean and standard deviation over trials of each metric in `keys`."""
    out = {}
    for k in keys:
        v = np.array([r[k] for r in rows], dtype=float)
        out[k] = {"mean": float(v.mean()) if v.size else float("nan"),
                  "std": float(v.std()) if v.size else float("nan")}
    return out


def lap_legs(reference: np.ndarray, stops: Sequence[np.ndarray]) -> list[np.ndarray]:
    """The reference (M, 2) of a run through `stops` (start, goals...) cut at its vertex nearest each
    intermediate stop, in order: each cut is searched after the previous one, so a lap whose last goal
    is its start is cut there and not at its first vertex."""
    cuts = [0]
    for stop in stops[1:-1]:
        cuts.append(cuts[-1] + int(np.argmin(np.linalg.norm(reference[cuts[-1]:] - stop, axis=1))))
    cuts.append(len(reference) - 1)
    return [reference[a:b + 1] for a, b in itertools.pairwise(cuts)]


def leg_comparison(route_legs: Sequence[np.ndarray], reference_legs: Sequence[np.ndarray],
                   cost_of: Callable[[np.ndarray], float]) -> list[dict]:
    """Per leg (1, 2, ...): `cost_of` the route's leg and of the reference's, how much dearer the route
    is (a fraction), and the route's farthest point from the reference leg (m): two ways within a few
    per cent of each other's cost that lie metres apart are a near-tie, not a preference."""
    rows = []
    for i, (leg, ref) in enumerate(zip(route_legs, reference_legs, strict=True)):
        route_cost, ref_cost = float(cost_of(leg)), float(cost_of(ref))
        rows.append({"leg": i + 1, "route_cost": route_cost, "reference_cost": ref_cost,
                     "route_dearer": route_cost / ref_cost - 1.0,
                     "farthest_m": float(point_to_polyline_distance(leg, ref).max())})
    return rows
