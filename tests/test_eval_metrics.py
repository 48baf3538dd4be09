"""Evaluation metrics against SciPy and hand-worked cases."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree
from scipy.spatial.distance import directed_hausdorff

from sim.eval.metrics import (
    avoided_classes,
    directed_hausdorff_m,
    distance_cdf,
    hausdorff,
    off_path_seconds,
    point_to_polyline_distance,
    within_fraction,
)
from vrlpap_jax.geometry import polyline_length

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
