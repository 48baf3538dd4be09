"""Cost terms and the speed profile; each of the original runtime's quirks (docs/architecture.md)
has a test here that the quirk would fail."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vrlpap_jax.planner import (
    CostMap,
    PlannerConfig,
    arc_samples,
    blur_neighbours,
    discount_weights,
    lookup,
    next_speed,
    preference_cost,
)

COST_TOL = 1e-5  # float32 sums of <= 80 terms in [0, 10]
SPEED_TOL = 1e-4  # m/s


def ref_blur(J: np.ndarray, beta: float) -> np.ndarray:
    """Loop reference: J_i + beta * sum over existing neighbours n of (J_n - J_i)."""
    out = J.copy()
    for o in range(J.shape[0]):
        for i in range(J.shape[1]):
            for n in (i - 1, i + 1):
                if 0 <= n < J.shape[1]:
                    out[o, i] += beta * (J[o, n] - J[o, i])
    return out


@settings(max_examples=30, deadline=None)
@given(costs=st.lists(st.floats(0, 10), min_size=1, max_size=40), beta=st.floats(0, 0.5))
def test_blur_matches_loop_reference_and_keeps_the_total(costs, beta):
    J = np.asarray(costs, np.float32)[None]
    got = np.asarray(blur_neighbours(jnp.asarray(J), beta))
    np.testing.assert_allclose(got, ref_blur(J.astype(float), beta), atol=COST_TOL)
    assert got.sum() == pytest.approx(J.sum(), abs=1e-3)


def test_blur_subtracts_the_arcs_own_cost():
    """Uniform costs stay uniform (the runtime's adding blur scaled them by 1 + 2 beta), and a lone
    costly arc spreads to both neighbours while it gets cheaper."""
    uniform = jnp.full((2, 31), 0.7)
    np.testing.assert_allclose(blur_neighbours(uniform, 0.25), uniform, atol=1e-7)
    spike = jnp.zeros((1, 31)).at[0, 15].set(1.0)
    out = np.asarray(blur_neighbours(spike, 0.25))[0]
    np.testing.assert_allclose(out[14:17], [0.25, 0.5, 0.25], atol=1e-7)
    assert np.all(out[:14] == 0) and np.all(out[17:] == 0)


def test_discount_is_positive_and_decreasing_past_the_horizon():
    """The runtime's 1 - d/4 went negative past 4 m while its arcs reached 6 m."""
    s = jnp.linspace(0.0, 50.0, 501)
    w = np.asarray(discount_weights(s, 0.8))
    assert np.all(w > 0) and np.all(np.diff(w) < 0)
    np.testing.assert_allclose(w, 0.8 ** np.asarray(s, float), rtol=1e-5)


@settings(max_examples=40, deadline=None)
@given(costs=st.lists(st.floats(0, 10), min_size=80, max_size=80), k=st.integers(0, 79),
       bump=st.floats(0.01, 5), gamma=st.floats(0.05, 1.0), length=st.floats(0.1, 6.0))
def test_preference_cost_matches_reference_and_rises_with_any_samples_cost(costs, k, bump, gamma, length):
    c = np.asarray(costs, np.float32)
    s = (np.arange(80) + 0.5) * length / 80
    w = gamma ** s
    want = np.sum(w * c) / np.sum(w)
    got = float(preference_cost(jnp.asarray(c), jnp.asarray(s, jnp.float32), gamma))
    assert got == pytest.approx(want, rel=1e-5, abs=COST_TOL)
    higher = float(preference_cost(jnp.asarray(c).at[k].add(bump), jnp.asarray(s, jnp.float32), gamma))
    assert higher > got  # a costlier cell anywhere on the arc, even 6 m out, makes the arc costlier


def test_straight_arc_reads_each_samples_own_cell():
    """The runtime read the straight arc's end-point cost for all its samples: here only the middle
    of the straight arc is costly and its end is free, so that would give J_p = 0."""
    cfg = PlannerConfig(costmap_size_m=10.0, costmap_resolution_m=0.1)
    n = cfg.costmap_cells
    costs = np.zeros((n, n), np.float32)
    origin = np.array([-(n // 2), -(n // 2)])
    x_centres = (origin[0] + np.arange(n) + 0.5) * 0.1
    costs[(x_centres > 1.0) & (x_centres < 1.5), :] = 3.0  # a costly band 1.0 .. 1.5 m ahead
    cm = CostMap(jnp.asarray(costs), jnp.ones((n, n), bool), jnp.asarray(origin, jnp.int32))
    xy, s = arc_samples(jnp.float32(0.0), jnp.float32(4.0), 80)
    sampled = np.asarray(lookup(cm, xy, cfg))  # robot at the odometry origin: base frame = odometry frame
    # reference: the cell under each sample
    i = np.floor(np.asarray(xy[:, 0]) / 0.1).astype(int) - origin[0]
    j = np.floor(np.asarray(xy[:, 1]) / 0.1).astype(int) - origin[1]
    np.testing.assert_array_equal(sampled, costs[i, j])
    assert sampled[-1] == 0.0 and sampled.max() == 3.0
    jp = float(preference_cost(jnp.asarray(sampled), s, cfg.discount))
    w = cfg.discount ** np.asarray(s, float)
    assert jp == pytest.approx(np.sum(w * costs[i, j]) / np.sum(w), rel=1e-5) and jp > 0.3


def ref_next_speed(v_now, dist, v_max, accel, decel, dt):
    """Largest v on a fine grid meeting every limit: v <= v_now + accel dt, v <= v_max, and able to
    stop after this period, v^2 / (2 decel) <= dist - (v_now + v) dt / 2."""
    v = np.linspace(0.0, v_max, 200_001)
    ok = (v <= v_now + accel * dt + 1e-12) & (v * v / (2 * decel) <= dist - 0.5 * (v_now + v) * dt + 1e-12)
    return float(v[ok].max()) if ok.any() else 0.0


@settings(max_examples=60, deadline=None)
@given(v_now=st.floats(0, 2), dist=st.floats(0, 5), v_max=st.floats(0.05, 2), dt=st.floats(0.01, 0.2))
def test_next_speed_is_the_fastest_safe_speed(v_now, dist, v_max, dt):
    accel, decel = 1.5, 2.0
    got = float(next_speed(jnp.float32(v_now), jnp.float32(dist), jnp.float32(v_max), accel, decel, dt))
    want = ref_next_speed(v_now, dist, v_max, accel, decel, dt)
    assert got == pytest.approx(want, abs=SPEED_TOL + v_max / 200_000)
    if got > 0:
        assert got * got / (2 * decel) <= dist + 1e-5  # never faster than it can stop within the free length


def test_speed_profile_reaches_top_speed_and_stops_before_the_obstacle():
    accel, decel, dt, v_max = 1.5, 2.0, 0.05, 2.0
    step = jax.jit(lambda v, d: next_speed(v, d, v_max, accel, decel, dt))
    v, travelled, t, top = 0.0, 0.0, 0.0, 0.0
    while t < 20.0:
        v_new = float(step(jnp.float32(v), jnp.float32(6.0 - travelled)))
        travelled += 0.5 * (v + v_new) * dt
        v, t = v_new, t + dt
        top = max(top, v)
        if v == 0.0 and travelled > 1.0:
            break
    assert top == pytest.approx(v_max, abs=1e-6)
    # The test integrates speed as a linear ramp over each period; the last period's ramp from
    # v < decel dt to 0 brakes more gently than the limit, which can add up to decel dt^2 / 8.
    assert 6.0 - 0.15 < travelled <= 6.0 + decel * dt**2 / 8 + 1e-9
    # time-optimal: bang-bang over 6 m takes v/a + v/d + (6 - v^2/2a - v^2/2d)/v
    optimal = v_max / accel + v_max / decel + (6.0 - v_max**2 / (2 * accel) - v_max**2 / (2 * decel)) / v_max
    assert t <= optimal + 0.5
