"""Evaluation metrics against SciPy and hand-worked cases."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree
from scipy.spatial.distance import directed_hausdorff

from sim.eval.metrics import (
    REFERENCE_SPACING_M,
    avoided_classes,
    directed_hausdorff_m,
    distance_cdf,
    driven_hausdorff,
    driven_metrics,
    driven_off_path_seconds,
    hausdorff,
    lap_legs,
    leg_comparison,
    lift_points,
    off_path_seconds,
    point_to_polyline_distance,
    run_cost_ratio,
    split_at_carries,
    within_fraction,
)
from vrlpap_jax.geometry import line_integral, points_every, polyline_length

DENSE_TOL_M = 1e-3  # polyline vs vertex distances on curves resampled every 1 mm


def resample(polyline, step=1e-3):
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    t = np.arange(0, s[-1] + step, step)
    return np.column_stack([np.interp(t, s, polyline[:, 0]), np.interp(t, s, polyline[:, 1])])


def test_hand_worked_parallel_lines():
    a = np.array([[0.0, 0.0], [10.0, 0.0]])
    b = np.array([[0.0, 1.0], [10.0, 1.0]])
    assert hausdorff(a, b) == {"hausdorff_m": 2.0, "hausdorff_max_m": 1.0}
    # A detour of 3 m in the middle: the reference is 3 m from the detour's far point, but the
    # detour passes within 0 m of every reference point's neighbourhood... except where it leaves.
    detour = np.array([[0.0, 0.0], [4.0, 0.0], [5.0, 3.0], [6.0, 0.0], [10.0, 0.0]])
    h = hausdorff(detour, a)
    assert h["hausdorff_max_m"] == 3.0 and h["hausdorff_m"] == 3.0  # h(a, detour) = 0: a lies on it


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=2, max_size=6),
       st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=2, max_size=6))
def test_directed_hausdorff_matches_scipy_on_dense_curves(a, b):
    """Ours measures to b's segments; SciPy to the vertices of b resampled every 1 mm."""
    a, b = resample(np.array(a), 0.05), np.array(b)
    ours = directed_hausdorff_m(a, b)
    ref = directed_hausdorff(a, resample(b))[0]
    assert ref - DENSE_TOL_M <= ours <= ref + 1e-12  # segments are never farther than their vertices


def test_point_to_polyline_matches_kdtree_on_dense_polyline():
    rng = np.random.default_rng(0)
    line = np.cumsum(rng.normal(size=(20, 2)), axis=0)
    pts = rng.uniform(-5, 5, (300, 2))
    ref = cKDTree(resample(line)).query(pts)[0]
    np.testing.assert_allclose(point_to_polyline_distance(pts, line), ref, atol=DENSE_TOL_M)


def test_cdf_and_within_fraction():
    ref = np.array([[0.0, 0.0], [10.0, 0.0]])
    traj = np.column_stack([np.linspace(0, 10, 11), [0, 0, 0.5, 0.5, 2, 2, 2, 0, 0, 0, 0]])
    assert within_fraction(traj, ref, 1.0) == 8 / 11
    cdf = distance_cdf(traj, ref, np.array([0.0, 0.5, 1.9, 2.0]))
    np.testing.assert_allclose(cdf["fraction"], [6 / 11, 8 / 11, 8 / 11, 1.0])
    assert polyline_length(traj) > 10


def test_avoided_classes_and_off_path_seconds():
    costs = np.array([0.1, 0.2, 1.0, 5.0])  # sidewalk, concrete, grass, flowers
    reference = np.array([0] * 60 + [1] * 38 + [2] * 2)  # brief grass crossing: not "on path"
    avoided = avoided_classes(reference, costs)
    np.testing.assert_array_equal(avoided, [False, False, True, True])
    t = np.arange(6) * 0.5
    classes = np.array([0, 2, 2, 1, 3, 0])
    assert off_path_seconds(t, classes, avoided) == 1.5  # samples 1, 2 and 4, 0.5 s each


def carried_run():
    """Along y = 0 from x = 0 to 3, an obstacle at x = 3; the operator carries the robot to x = 9
    (a carry that lies on the reference), then it drives to x = 12. Samples every 0.1 m."""
    before = np.column_stack([np.linspace(0, 3, 31), np.zeros(31)])
    after = np.column_stack([np.linspace(9, 12, 31), np.zeros(31)])
    trajectory = np.concatenate([before, after])
    carried = np.zeros(len(trajectory) - 1, bool)
    carried[30] = True  # the step from x = 3 to x = 9
    return trajectory, carried, np.array([[0.0, 0.0], [12.0, 0.0]])


def test_split_at_carries_keeps_every_point_once():
    trajectory, carried, _ = carried_run()
    pieces = split_at_carries(trajectory, carried)
    assert [len(p) for p in pieces] == [31, 31]
    np.testing.assert_array_equal(np.concatenate(pieces), trajectory)
    assert len(split_at_carries(trajectory, np.zeros(61, bool))) == 1
    with pytest.raises(ValueError, match="one flag per step"):
        split_at_carries(trajectory, np.zeros(3, bool))


def test_a_carry_along_the_reference_does_not_improve_the_score():
    """Measured as one polyline, the carried jump would lie on the reference: Hausdorff 0 and every
    metre within 1 m. Over the driven pieces the skipped 6 m count: the reference's midpoint is
    3 m from the nearest driven point, and the CDF samples only the 6 m driven."""
    trajectory, carried, reference = carried_run()
    whole = hausdorff(trajectory, reference)
    assert whole["hausdorff_m"] < 1e-9  # what a carry would have bought
    pieces = split_at_carries(trajectory, carried)
    driven = driven_hausdorff(pieces, reference)
    assert abs(driven["hausdorff_m"] - 3.0) < 1e-9 and abs(driven["hausdorff_max_m"] - 3.0) < 1e-9
    # SciPy on the reference's vertices (1 mm apart) against the driven points: the same 3 m.
    ref_dense = resample(reference)
    assert abs(directed_hausdorff(ref_dense, np.concatenate(pieces))[0] - 3.0) < DENSE_TOL_M
    m = driven_metrics(pieces, reference, within_m=1.0, spacing_m=0.1)
    assert m["within_fraction"] == 1.0  # the driven metres were all on the reference ...
    # ... but the jump is not sampled: arc-length samples of the pieces only (2 x 3 m, 0.1 m apart).
    assert len(np.concatenate([points_every(p, 0.1) for p in pieces])) == 62


def test_a_carry_away_from_trouble_is_not_driving():
    """Off a reference at y = 0 the robot drives 2 m at y = 3 (avoided terrain), is carried back,
    drives 2 m on the reference: the CDF has half its mass at 3 m, none on the carried jump, and
    the off-path time counts the driving on avoided ground, not the carry."""
    off = np.column_stack([np.linspace(0, 2, 21), np.full(21, 3.0)])
    on = np.column_stack([np.linspace(2, 4, 21), np.zeros(21)])
    trajectory = np.concatenate([off, on])
    carried = np.zeros(41, bool)
    carried[20] = True
    pieces = split_at_carries(trajectory, carried)
    reference = np.array([[0.0, 0.0], [4.0, 0.0]])
    m = driven_metrics(pieces, reference, within_m=1.0, spacing_m=0.1)
    assert abs(m["within_fraction"] - 0.5) < 1e-12
    fraction = dict(zip(np.round(m["cdf"]["distance_m"], 6), m["cdf"]["fraction"], strict=True))
    assert abs(fraction[2.95] - 0.5) < 1e-12 and fraction[3.0] == 1.0
    t = np.arange(42) * 0.1
    classes = np.concatenate([np.ones(21, int), np.zeros(21, int)])
    avoided = np.array([False, True])
    assert abs(driven_off_path_seconds(t, classes, avoided, carried) - 2.0) < 1e-9  # 20 steps of 0.1 s
    assert abs(off_path_seconds(t, classes, avoided) - 2.1) < 1e-9  # the carry's 0.1 s would count


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=4, max_size=10),
       st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=2, max_size=5),
       st.integers(1, 2**31))
def test_driven_hausdorff_matches_scipy_on_dense_pieces(points, reference, seed):
    """Against SciPy's directed Hausdorff over the pieces and the reference resampled every 1 mm
    (each piece on its own, so no 1 mm sample lies on a carried jump)."""
    points, reference = resample(np.array(points), 0.05), np.array(reference)  # a trajectory sampled densely
    carried = np.random.default_rng(seed).uniform(size=len(points) - 1) < 0.05
    pieces = split_at_carries(points, carried)
    dense = np.concatenate([resample(p) if len(p) > 1 else p for p in pieces])
    ref_dense = resample(reference)
    forward = directed_hausdorff(np.concatenate(pieces), ref_dense)[0]  # from the samples, as ours
    backward = directed_hausdorff(ref_dense, dense)[0]
    ours = driven_hausdorff(pieces, reference)
    tol = DENSE_TOL_M + REFERENCE_SPACING_M / 2  # h(reference, pieces) samples the reference this often
    assert abs(ours["hausdorff_max_m"] - max(forward, backward)) <= tol
    assert abs(ours["hausdorff_m"] - (forward + backward)) <= 2 * tol


def test_a_lap_is_cut_at_its_stops_and_each_leg_scored():
    from sim.demos.demonstrator import CostGrid, path_cost

    corners = np.array([[2.0, 2.0], [18.0, 2.0], [18.0, 18.0], [2.0, 18.0], [2.0, 2.0]])
    lap = np.concatenate([np.linspace(a, b, 81)[:-1] for a, b in itertools.pairwise(corners)] + [corners[-1:]])
    legs = lap_legs(lap, list(corners))
    assert len(legs) == 4
    for leg, (a, b) in zip(legs, itertools.pairwise(corners), strict=True):
        np.testing.assert_allclose(leg[[0, -1]], [a, b])
    cost = np.ones((40, 40))
    cost[:, 20:] = 2.0  # x >= 10 m costs twice as much per metre
    zeros = np.zeros(cost.shape)
    grid = CostGrid(cost, zeros.astype(bool), np.zeros(2), 0.5, zeros.astype(bool), zeros)
    inside = [legs[0] + [0.0, 2.0], *legs[1:]]  # leg 1 driven 2 m inside, on the same two costs
    rows = leg_comparison(inside, legs, lambda points: path_cost(grid, points))
    assert [r["leg"] for r in rows] == [1, 2, 3, 4]
    assert [round(r["reference_cost"], 6) for r in rows] == [24.0, 32.0, 24.0, 16.0]  # 8 m + 8 m x 2, ...
    assert rows[0]["farthest_m"] == pytest.approx(2.0) and rows[0]["route_dearer"] == pytest.approx(0.0)
    assert all(r["farthest_m"] == 0.0 and r["route_dearer"] == 0.0 for r in rows[1:])


def test_line_integral_matches_scipy_quad_on_a_smooth_field():
    """Along a three-segment polyline, against scipy.integrate.quad of the field on each segment."""
    from scipy.integrate import quad

    def field(xy):
        return 1.0 + 0.5 * np.sin(xy[..., 0]) * np.cos(0.7 * xy[..., 1])

    polyline = np.array([[0.0, 0.0], [4.0, 1.0], [5.0, 6.0], [-2.0, 7.5]])
    expected = 0.0
    for a, b in itertools.pairwise(polyline):
        length = float(np.linalg.norm(b - a))
        expected += quad(lambda t, a=a, b=b: float(field(a + t * (b - a))), 0.0, 1.0)[0] * length
    assert line_integral(polyline, field, step_m=0.01) == pytest.approx(expected, rel=1e-5)
    assert line_integral(polyline[:1], field) == 0.0  # a point has no length


def two_cost_ground(xy):
    """1 per metre, 3 per metre on a strip 4 <= x < 6 (the dear ground a person avoids)."""
    return np.where((xy[..., 0] >= 4.0) & (xy[..., 0] < 6.0), 3.0, 1.0)


def test_the_persons_cost_of_a_run_against_hand_worked_ones():
    reference = np.array([[0.0, 0.0], [10.0, 0.0]])  # 8 m at 1 + 2 m at 3 = 14
    line = np.column_stack([np.linspace(0, 10, 101), np.zeros(101)])
    assert run_cost_ratio([line], reference, two_cost_ground) == pytest.approx(1.0)
    # 8 m to the side, as cheap: the person's cost cannot tell it from the reference, Hausdorff can.
    aside = line + [0.0, 8.0]
    assert run_cost_ratio([aside], reference, two_cost_ground) == pytest.approx(1.0)
    assert driven_hausdorff([aside], reference)["hausdorff_max_m"] == pytest.approx(8.0)
    # A detour 1 m aside still crosses the strip (it spans every y) and is 2 m longer:
    # 3 + 1 + (1 + 2 x 3 + 1) + 1 + 3 = 16 against 14.
    detour = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 1.0], [7.0, 1.0], [7.0, 0.0], [10.0, 0.0]])
    assert run_cost_ratio([detour], reference, two_cost_ground) == pytest.approx(16 / 14)
    zero = run_cost_ratio([line], reference, lambda xy: np.zeros(len(xy)))
    assert np.isnan(zero)


def test_a_carry_over_dear_ground_is_charged_as_the_move_it_stands_in_for():
    """Lifted at x = 3 and put down at x = 7, past the dear strip: charged as driving 3 -> 7 straight,
    so the run costs what the reference does, not the 10 of the driven metres alone."""
    run = np.column_stack([np.linspace(0, 10, 101), np.zeros(101)])
    keep = (run[:, 0] <= 3.0 + 1e-9) | (run[:, 0] >= 7.0 - 1e-9)
    trajectory = run[keep]
    carried = np.zeros(len(trajectory) - 1, bool)
    carried[np.flatnonzero(trajectory[:, 0] <= 3.0 + 1e-9)[-1]] = True
    pieces = split_at_carries(trajectory, carried)
    assert len(pieces) == 2
    reference = np.array([[0.0, 0.0], [10.0, 0.0]])
    assert run_cost_ratio(pieces, reference, two_cost_ground) == pytest.approx(1.0)
    driven_only = sum(line_integral(p, two_cost_ground) for p in pieces) / 14
    assert driven_only == pytest.approx(6 / 14)  # what skipping the strip would have bought


def test_the_figures_mark_where_the_operator_stepped_in(tmp_path):
    from sim.eval.evaluation import Task
    from sim.eval.report import plot_trajectories
    from sim.world.worlds import make_world

    off = np.column_stack([np.linspace(5, 15, 21), np.full(21, 8.0)])
    on = np.column_stack([np.linspace(16, 30, 21), np.full(21, 10.0)])
    carried = np.zeros(41, bool)
    carried[20] = True
    run = {"pieces": split_at_carries(np.concatenate([off, on]), carried)}
    np.testing.assert_allclose(lift_points(run), [[15.0, 8.0]])  # lifted at the end of the first piece
    assert lift_points({"pieces": [on]}).shape == (0, 2) and lift_points({"trajectory": on}).shape == (0, 2)
    task = Task(np.array([5.0, 10.0, 0.0], np.float32), np.array([[30.0, 10.0]], np.float32),
                np.array([[5.0, 10.0], [30.0, 10.0]], np.float32))
    world = make_world("campus", seed=1, texture_px=16)
    name = plot_trajectories(tmp_path / "lap.png", world, [task], {"vrlpap": [[run]], "pure_geometric": [[{
        "pieces": [on]}]]}, "lap")
    assert (tmp_path / name).stat().st_size > 10_000
