"""Arc geometry, free path length and clearance against independent NumPy references.

References: arc points from the circle formulas with r = 1/c (float64); free path length by
stepping the footprint box along the arc in 1 mm steps and testing every obstacle point for
containment; clearance by brute-force nearest points on a densely sampled centre line.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from planner_reference import STEP_M, ref_contact, ref_pose

from vrlpap_jax.planner import PlannerConfig, along_arc, arc_length, arc_pose, arc_samples, candidates
from vrlpap_jax.planner.costs import clearance, contact_distance, free_path_length

POSE_TOL_M = 2e-5  # float32 arc points vs float64 circle formulas, arcs up to 6 m
FPL_TOL_M = STEP_M + 2e-4  # one reference step plus float32 error
SHELL_M = 2e-3  # the reference box is grown / shrunk by this to bracket grazing contacts
CLEAR_TOL_M = 2e-4  # clearance vs a finely sampled centre line
BOX = PlannerConfig().footprint_box  # (front, rear, half width) of the Jackal plus margin

curvatures = st.floats(-2.5, 2.5, width=32, allow_subnormal=False) | st.sampled_from(
    [0.0, 1e-7, -1e-7, 2.5, -2.5, 1e-3])


MAX_POINTS = 30


def padded(pts: np.ndarray) -> tuple[jax.Array, jax.Array]:
    """Points padded to MAX_POINTS (one compiled shape for every example) and their mask."""
    out = np.full((MAX_POINTS, 2), 100.0, np.float32)  # far beyond any arc: never touched
    out[: len(pts)] = pts
    return jnp.asarray(out), jnp.arange(MAX_POINTS) < len(pts)


def grown(box, d):
    return tuple(b + d for b in box)


@pytest.fixture(scope="module")
def jitted():
    return {
        "pose": jax.jit(arc_pose),
        "contact": jax.jit(contact_distance, static_argnums=2),
        "clear": jax.jit(clearance, static_argnums=(3, 5)),
        "along": jax.jit(along_arc),
    }


@settings(max_examples=60, deadline=None)
@given(c=curvatures, s=st.floats(0.0, 6.0))
def test_arc_pose_matches_circle_formulas(jitted, c, s):
    got = np.asarray(jitted["pose"](jnp.float32(c), jnp.float32(s)), float)
    want = ref_pose(float(np.float32(c)), np.array([float(np.float32(s))]))[0]
    np.testing.assert_allclose(got[:2], want[:2], atol=POSE_TOL_M)
    np.testing.assert_allclose(got[2], want[2], atol=1e-6)


def test_arc_pose_jit_and_vmap_equal_eager():
    c = jnp.asarray(candidates(PlannerConfig()).curvature)
    s = jnp.linspace(0.0, 4.0, 7)
    eager = arc_pose(c[:, None], s[None, :])
    np.testing.assert_allclose(jax.jit(arc_pose)(c[:, None], s[None, :]), eager, atol=1e-6)
    np.testing.assert_allclose(jax.vmap(arc_pose, in_axes=(0, None))(c, s), eager, atol=1e-6)


def test_arc_set_is_symmetric_and_contains_straight():
    cfg = PlannerConfig()
    c = candidates(cfg).curvature
    assert c.shape == (31,) and c[15] == 0.0
    np.testing.assert_allclose(c, -c[::-1], atol=1e-7)
    np.testing.assert_allclose([c[0], c[-1]], [-2.5, 2.5])


def test_arc_length_caps():
    cfg = PlannerConfig()
    far = jnp.array([100.0, 0.0])
    assert float(arc_length(cfg, jnp.float32(0.0), jnp.float32(2.0), far)) == pytest.approx(cfg.horizon_m)
    # a quarter turn: 0.4 m radius -> pi/2 * 0.4 (goal far to the left: its projection is past the turn)
    quarter = float(arc_length(cfg, jnp.float32(2.5), jnp.float32(2.0), jnp.array([0.0, 100.0])))
    assert quarter == pytest.approx(np.pi / 2 / 2.5, rel=1e-6)
    # the goal's projection on the straight arc is its x
    assert float(arc_length(cfg, jnp.float32(0.0), jnp.float32(2.0), jnp.array([1.3, 0.4]))) == pytest.approx(1.3)
    # a goal behind does not cap (the arc keeps its horizon)
    assert float(arc_length(cfg, jnp.float32(0.0), jnp.float32(2.0), jnp.array([-2.0, 0.0]))) == pytest.approx(4.0)
    # speed * horizon_s caps slow options
    assert float(arc_length(cfg, jnp.float32(0.0), jnp.float32(0.5), far)) == pytest.approx(0.5 * cfg.horizon_s)


@settings(max_examples=40, deadline=None)
@given(c=curvatures, x=st.floats(-4, 4), y=st.floats(-4, 4))
def test_along_arc_is_the_nearest_point_on_the_arc(jitted, c, x, y):
    c = float(np.float32(c))
    q = np.array([x, y])
    if c != 0:
        assume(np.hypot(x, y - 1 / c) > 1e-2)  # the centre itself has no nearest point
    got = float(jitted["along"](jnp.float32(c), jnp.asarray(q, jnp.float32)))
    half = min(np.pi / abs(c), 20.0) if c != 0 else 20.0
    s = np.linspace(-half, half, 400_001)
    d = np.linalg.norm(ref_pose(c, s)[:, :2] - q, axis=1)
    want = s[np.argmin(d)]
    # compare on the circle: the same point up to one sample (ties at +-half a period aside)
    assume(abs(abs(want) - half) > 1e-3)
    assert got == pytest.approx(want, abs=half / 100_000 + 1e-4)


obstacles = st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3)), min_size=1, max_size=MAX_POINTS)


@settings(max_examples=60, deadline=None)
@given(c=curvatures, pts=obstacles)
def test_contact_distance_brackets_the_stepped_footprint(jitted, c, pts):
    """The exact contact lies between the stepped contacts of a slightly larger and a slightly
    smaller box (so grazing contacts cannot make the test flaky), for straight and curved arcs."""
    c = float(np.float32(c))
    pts = np.asarray(pts, np.float32)
    max_s = 6.0
    got = np.asarray(jitted["contact"](jnp.float32(c), padded(pts)[0], BOX), float)[: len(pts)]
    got = np.where(got <= max_s, got, np.inf)
    early = ref_contact(c, pts.astype(float), grown(BOX, SHELL_M), max_s)
    late = ref_contact(c, pts.astype(float), grown(BOX, -SHELL_M), max_s)
    assert np.all(got >= early - FPL_TOL_M), (got, early)
    assert np.all(got <= late + FPL_TOL_M), (got, late)


def test_curved_arcs_see_obstacles():
    """The original runtime ignored obstacles on curved arcs: here a post on the 1/m arc blocks it."""
    c = 1.0
    post = ref_pose(c, np.array([1.5]))[:, :2].astype(np.float32)  # on the arc's centre line, 1.5 m along
    fpl = float(free_path_length(jnp.float32(c), jnp.asarray(post), jnp.array([True]), BOX, jnp.float32(4.0)))
    want = ref_contact(c, post.astype(float), BOX, 4.0)[0]
    assert fpl < 1.5 and fpl == pytest.approx(want, abs=FPL_TOL_M)
    # the same post does not block the straight arc (it is 1 - cos(1.5) = 0.93 m to the left)
    assert float(free_path_length(jnp.float32(0.0), jnp.asarray(post), jnp.array([True]), BOX, jnp.float32(4.0))) == 4.0


def test_missed_beams_do_not_block():
    pts = jnp.array([[1.0, 0.0]])
    assert float(free_path_length(jnp.float32(0.0), pts, jnp.array([False]), BOX, jnp.float32(4.0))) == 4.0
    assert float(free_path_length(jnp.float32(0.0), pts, jnp.array([True]), BOX, jnp.float32(4.0))) == pytest.approx(
        1.0 - BOX[0], abs=1e-6)


def ref_clearance(c, pts, hw, free, cl_max, window=(0.0, 0.0)):
    """Brute force: nearest point on the sampled full circle (or a long line); keep points whose
    nearest point lies in [window0, free + window1]; gap = distance - hw, clipped."""
    half = min(np.pi / abs(c), 20.0) if c != 0 else 20.0  # obstacles lie within 5 m: +-20 m holds their nearest
    s = np.linspace(-half, half, 50_001)
    line = ref_pose(c, s)[:, :2]
    best = cl_max
    for q in pts:
        d = np.linalg.norm(line - q, axis=1)
        k = np.argmin(d)
        if window[0] <= s[k] <= free + window[1]:
            best = min(best, d[k] - hw)
    return float(np.clip(best, 0.0, cl_max))


@settings(max_examples=40, deadline=None)
@given(c=curvatures, pts=obstacles, free=st.floats(0.0, 4.0))
def test_clearance_matches_nearest_point_reference(jitted, c, pts, free):
    c = float(np.float32(c))
    pts = np.asarray(pts, np.float32)
    if c != 0:
        assume(np.all(np.hypot(pts[:, 0], pts[:, 1] - 1 / c) > 1e-2))
    free = min(free, np.pi / 2 / max(abs(c), 1e-9))
    hw, cl_max = BOX[2], 0.5
    got = float(jitted["clear"](jnp.float32(c), *padded(pts), hw, jnp.float32(free), cl_max))
    half = min(np.pi / abs(c), 20.0) if c != 0 else 20.0
    slack = 6 * half / 50_000 + 1e-4  # projections within a few samples of the window's ends
    narrow = ref_clearance(c, pts.astype(float), hw, free, cl_max, (slack, -slack))  # fewer points: larger
    wide = ref_clearance(c, pts.astype(float), hw, free, cl_max, (-slack, slack))
    assert wide - CLEAR_TOL_M <= got <= narrow + CLEAR_TOL_M


def test_arc_samples_are_midpoints_along_the_arc():
    xy, s = arc_samples(jnp.float32(1.0), jnp.float32(2.0), 4)
    np.testing.assert_allclose(s, [0.25, 0.75, 1.25, 1.75], atol=1e-6)
    np.testing.assert_allclose(xy, ref_pose(1.0, np.asarray(s, float))[:, :2], atol=POSE_TOL_M)
