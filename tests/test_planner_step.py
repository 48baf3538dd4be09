"""plan_step end to end: synthetic camera frames scored by a stand-in cost function (a real
function of the pixels: greenness), synthetic lidar scans, one jitted step per planner."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from planner_reference import circle_scan, ref_contact, unicycle

from vrlpap_jax.camera import jackal_calibration, scaled_calibration
from vrlpap_jax.config import load_config
from vrlpap_jax.geometry import base_to_world
from vrlpap_jax.planner import CostMap, evaluate_arcs, lookup, make_planner
from vrlpap_jax.synthetic import render_ground

CONFIG = load_config("tiny")
PCFG = CONFIG.planner
CAMERA = scaled_calibration(jackal_calibration(), 0.125).camera()  # 160 x 90
GREY, GREEN = (128, 128, 128), (60, 200, 40)
TEXEL_M = 0.05
TEX_ORIGIN = jnp.array([-10.0, -10.0])  # texture covers odometry [-10, 10] m in x and y
FAR_GOAL = jnp.array([30.0, 0.0])
NO_SCAN = jnp.full(PCFG.lidar.num_beams, jnp.inf, jnp.float32)  # float32, not weak-typed: one compile
STRAIGHT = PCFG.num_arcs // 2


def greenness(params, patches):
    """Stand-in J_c: params * mean excess green of the patch, >= 0 (grass costly, pavement free)."""
    p = patches.astype(jnp.float32)
    return params * jnp.maximum(jnp.mean(p[..., 1] - 0.5 * (p[..., 0] + p[..., 2]), axis=(1, 2)) / 255.0, 0.0)


PARAMS = jnp.float32(4.0)


def texture(left_grey_from_y: float | None) -> jax.Array:
    """A 20 m x 20 m texture: green, with grey where odometry y >= left_grey_from_y (None: all grey)."""
    n = round(20.0 / TEXEL_M)
    tex = np.empty((n, n, 3), np.uint8)
    tex[:] = GREY if left_grey_from_y is None else GREEN
    if left_grey_from_y is not None:
        rows = (np.arange(n) + 0.5) * TEXEL_M + float(TEX_ORIGIN[1]) >= left_grey_from_y  # rows run along y
        tex[rows] = GREY
    return jnp.asarray(tex)


@pytest.fixture(scope="module")
def planner():
    return make_planner(CONFIG.planner, CAMERA, greenness, CONFIG.tiles)


@pytest.fixture(scope="module")
def step(planner):
    return jax.jit(planner.step)


@pytest.fixture(scope="module")
def geometric():
    planner = make_planner(CONFIG.planner, CAMERA, None, CONFIG.tiles)
    return planner, jax.jit(planner.step)


@pytest.fixture(scope="module")
def render():
    return jax.jit(lambda tex, pose: render_ground(CAMERA, tex, TEX_ORIGIN, TEXEL_M, pose))


def run_ticks(step, state, image, pose, scan, goal, ticks=3):
    for _ in range(ticks):
        state, command = step(PARAMS, state, image, pose, scan, goal)
    return state, np.asarray(command)


def test_goes_straight_on_uniform_terrain(planner, step, render):
    pose = jnp.zeros(3)
    for tex in (texture(None), texture(100.0)):  # all pavement, all grass
        state, command = run_ticks(step, planner.init(), render(tex, pose), pose, NO_SCAN, FAR_GOAL)
        assert int(state.scores.chosen) == STRAIGHT
        assert command[0] > 0 and command[1] == 0.0


def test_picks_the_arc_over_cheap_terrain(planner, step, geometric, render):
    """Grass straight ahead and to the right, pavement from 0.4 m to the left: the preference
    planner turns left onto the pavement, the geometric one drives straight at the goal."""
    pose = jnp.zeros(3)
    image = render(texture(0.4), pose)
    state, command = run_ticks(step, planner.init(), image, pose, NO_SCAN, FAR_GOAL)
    chosen = int(state.scores.chosen)
    assert float(state.scores.curvature[chosen]) > 0 and command[1] > 0
    assert float(state.scores.preference[chosen]) < float(state.scores.preference[STRAIGHT])
    gplanner, gstep = geometric
    gstate, gcommand = run_ticks(gstep, gplanner.init(), image, pose, NO_SCAN, FAR_GOAL)
    assert int(gstate.scores.chosen) == STRAIGHT and gcommand[1] == 0.0


def test_picks_the_cheap_corridor_in_a_constructed_cost_map():
    """A cost map that is costly everywhere except along the arc of curvature +1.0: that arc wins."""
    cfg = dataclasses.replace(PCFG, costmap_resolution_m=0.05)
    n = cfg.costmap_cells
    origin = np.full(2, -(n // 2))
    centres = (origin[:, None] + np.arange(n)[None, :] + 0.5) * cfg.costmap_resolution_m
    X, Y = np.meshgrid(centres[0], centres[1], indexing="ij")
    corridor = np.abs(np.hypot(X, Y - 1.0) - 1.0) < 0.25  # within 0.25 m of the c = +1 circle
    cm = CostMap(jnp.asarray(np.where(corridor, 0.0, 2.0), jnp.float32), jnp.ones((n, n), bool),
                 jnp.asarray(origin, jnp.int32))
    pose = jnp.zeros(3)
    points, hit = jnp.zeros((4, 2)), jnp.zeros(4, bool)
    goal = jnp.array([1.0, 1.0])  # the corridor's quarter turn ends at the goal

    def score(cm):
        return evaluate_arcs(cfg, points, hit, goal, lambda xy: lookup(cm, base_to_world(pose, xy), cfg))

    scores = jax.jit(score)(cm)
    curv = np.asarray(scores.curvature)
    assert curv[int(scores.chosen)] == pytest.approx(curv[np.argmin(np.abs(curv - 1.0))])
    assert float(scores.preference[int(scores.chosen)]) == pytest.approx(0.0, abs=1e-6)


def ranges_from_points(points: np.ndarray) -> np.ndarray:
    """A scan (num_beams,) with each point put on its nearest beam (other beams: no return), and
    the points as the scan reports them (on the beam's angle)."""
    spec = PCFG.lidar
    angles = spec.angles().astype(float)
    scan = np.full(spec.num_beams, np.inf, np.float32)
    for x, y in points:
        k = int(np.argmin(np.abs(np.angle(np.exp(1j * (angles - np.arctan2(y, x)))))))
        scan[k] = min(scan[k], np.hypot(x, y))
    hit = np.isfinite(scan) & (scan > 0) & (scan < spec.range_max_m)  # what the scan counts as a return
    r = np.where(hit, scan, 0.0)
    on_beams = np.stack([r * np.cos(angles), r * np.sin(angles)], -1)[hit]
    return scan, on_beams


@settings(max_examples=25, deadline=None)
@given(pts=hnp.arrays(np.float64, st.tuples(st.integers(1, 25), st.just(2)), elements=st.floats(-3, 3)),
       v_now=st.floats(0, 2), goal=st.tuples(st.floats(-10, 10), st.floats(-10, 10)))
def test_never_commands_motion_toward_an_obstacle_inside_the_stopping_distance(geometric, pts, v_now, goal):
    planner, gstep = geometric
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) > 0.01]  # lidars have a minimum range (and float32 flushes 1e-45 to 0)
    scan, on_beams = ranges_from_points(pts)
    state = planner.init()
    state = state.replace(command=jnp.array([v_now, 0.0], jnp.float32))
    state, command = gstep(None, state, jnp.zeros((CAMERA.height, CAMERA.width, 3), jnp.uint8), jnp.zeros(3),
                           jnp.asarray(scan), jnp.asarray(goal, jnp.float32))
    v, omega = (float(x) for x in command)
    assert v >= 0
    if v > 0:
        c = omega / v
        stopping = v * v / (2 * PCFG.max_decel_mps2)
        free = ref_contact(c, on_beams, PCFG.footprint_box, stopping + 0.01, step=2e-3)
        assert np.all(free >= stopping - 2e-3), (c, v, free.min(), stopping)


def test_stops_when_boxed_in(geometric):
    planner, gstep = geometric
    front, _, hw = PCFG.footprint_box
    # a ring of posts 3 cm outside the footprint (plus margin) on every side
    t = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    ring = np.stack([(front + 0.03) * np.cos(t) / np.maximum(np.abs(np.cos(t)), 1e-9) * np.minimum(
        1, np.abs(np.cos(t)) * (hw + 0.03) / np.maximum(np.abs(np.sin(t)) * (front + 0.03), 1e-9)),
        (hw + 0.03) * np.sin(t) / np.maximum(np.abs(np.sin(t)), 1e-9) * np.minimum(
        1, np.abs(np.sin(t)) * (front + 0.03) / np.maximum(np.abs(np.cos(t)) * (hw + 0.03), 1e-9))], -1)
    scan, _ = ranges_from_points(ring)
    state = planner.init().replace(command=jnp.array([1.0, 0.0]))
    image = jnp.zeros((CAMERA.height, CAMERA.width, 3), jnp.uint8)
    state, command = gstep(None, state, image, jnp.zeros(3), jnp.asarray(scan), FAR_GOAL)
    np.testing.assert_array_equal(np.asarray(command), [0.0, 0.0])
    assert not bool(state.scores.free) and int(state.scores.chosen) == -1


def test_stops_at_the_goal(geometric):
    planner, gstep = geometric
    image = jnp.zeros((CAMERA.height, CAMERA.width, 3), jnp.uint8)
    pose = jnp.array([2.0, 1.0, 0.3])
    _, command = gstep(None, planner.init(), image, pose, NO_SCAN, pose[:2] + 0.1)
    np.testing.assert_array_equal(np.asarray(command), [0.0, 0.0])


FMAX = float(np.finfo(np.float32).max)
finite32 = st.floats(-FMAX, FMAX, width=32, allow_nan=False, allow_infinity=False)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1),
       odometry=st.tuples(st.floats(-1e5, 1e5), st.floats(-1e5, 1e5), st.floats(-1e6, 1e6)),
       goal=st.tuples(st.floats(-1e5, 1e5), st.floats(-1e5, 1e5)),
       scan_values=st.lists(finite32, min_size=1, max_size=8), v_now=st.floats(0, 2))
def test_plan_step_is_nan_free_for_any_finite_input(planner, step, seed, odometry, goal, scan_values, v_now):
    rng = np.random.default_rng(seed)
    image = jnp.asarray(rng.integers(0, 256, (CAMERA.height, CAMERA.width, 3), dtype=np.uint8))
    scan = np.resize(np.asarray(scan_values, np.float32), PCFG.lidar.num_beams)
    state = planner.init().replace(command=jnp.array([v_now, 0.0], jnp.float32))
    for _ in range(2):  # the second tick moves a map that holds the first tick's costs
        state, command = step(PARAMS, state, image, jnp.asarray(odometry, jnp.float32), jnp.asarray(scan),
                              jnp.asarray(goal, jnp.float32))
        for leaf in jax.tree_util.tree_leaves((state, command)):
            assert np.all(np.isfinite(np.asarray(leaf, np.float64))), leaf
        odometry = (odometry[0] + 0.3, odometry[1], odometry[2] + 0.5)


def test_no_recompilation_between_calls(planner, render):
    traces = []  # the Python body runs once per trace, and every compile starts with a trace

    def counted(*args):
        traces.append(1)
        return planner.step(*args)

    step = jax.jit(counted)  # a fresh cache: counts only this control loop's compiles
    state = planner.init()
    step(PARAMS, state, jnp.zeros((CAMERA.height, CAMERA.width, 3), jnp.uint8), jnp.zeros(3), NO_SCAN, FAR_GOAL)
    for k in range(4):  # new values every tick, numpy and jax inputs alike
        pose = jnp.array([0.2 * k, 0.1 * k, 0.05 * k])
        scan = np.asarray(NO_SCAN).copy()
        scan[k] = 1.0 + k
        state, _ = step(PARAMS * (k + 1), state, render(texture(0.4), pose), np.asarray(pose), scan,
                        FAR_GOAL + k)
    assert len(traces) == 1


def test_vmap_over_robots_matches_one_at_a_time(planner, step, render):
    poses = jnp.array([[0.0, 0.0, 0.0], [1.0, -0.5, 0.4], [-2.0, 1.0, -0.8]])
    images = jnp.stack([render(texture(0.4), p) for p in poses])
    scans = jnp.stack([NO_SCAN, NO_SCAN.at[180].set(1.2), NO_SCAN.at[170:190].set(0.9)])
    goals = jnp.array([[30.0, 0.0], [5.0, 5.0], [-10.0, 0.0]])
    states = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 3), planner.init())
    batched = jax.jit(jax.vmap(planner.step, in_axes=(None, 0, 0, 0, 0, 0)))
    b_states, b_commands = batched(PARAMS, states, images, poses, scans, goals)
    for r in range(3):
        s, c = step(PARAMS, planner.init(), images[r], poses[r], scans[r], goals[r])
        np.testing.assert_allclose(b_commands[r], c, atol=1e-5)
        np.testing.assert_allclose(b_states.costmap.costs[r], s.costmap.costs, atol=1e-5)
        assert int(b_states.scores.chosen[r]) == int(s.scores.chosen)


def test_geometric_mode_ignores_the_image(geometric, render):
    planner, gstep = geometric
    pose = jnp.zeros(3)
    commands = [np.asarray(gstep(None, planner.init(), render(texture(y), pose), pose, NO_SCAN, FAR_GOAL)[1])
                for y in (None, 0.4, 100.0)]
    np.testing.assert_array_equal(commands[0], commands[1])
    np.testing.assert_array_equal(commands[0], commands[2])


def test_closed_loop_drives_around_a_post_to_the_goal(planner, step, render):
    """Kinematic closed loop: pavement everywhere, a post of radius 0.3 m on the straight line to
    the goal; the robot gets around it without touching it and stops at the goal."""
    post, radius, goal = np.array([2.5, 0.0]), 0.3, np.array([5.0, 0.0])
    tex = texture(None)
    pose, state = np.zeros(3), planner.init()
    min_gap = np.inf
    for _ in range(200):
        p = jnp.asarray(pose, jnp.float32)
        scan = jnp.asarray(circle_scan(PCFG.lidar, pose, post, radius))
        state, command = step(PARAMS, state, render(tex, p), p, scan, jnp.asarray(goal, jnp.float32))
        pose = unicycle(pose, np.asarray(command, float), PCFG.control_period_s)
        # the footprint's distance to the post centre minus the radius (robot frame box distance)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        rel = np.array([[c, s], [-s, c]]) @ (post - pose[:2])
        half = np.array([0.5 * PCFG.footprint_length_m, 0.5 * PCFG.footprint_width_m])
        min_gap = min(min_gap, np.linalg.norm(np.maximum(np.abs(rel) - half, 0)) - radius)
        if np.linalg.norm(goal - pose[:2]) < PCFG.goal_tolerance_m and float(command[0]) == 0.0:
            break
    assert np.linalg.norm(goal - pose[:2]) < PCFG.goal_tolerance_m + 0.05
    assert min_gap > 0.0


def test_scoring_only_visible_tiles_changes_nothing(planner, render):
    """Tile validity depends on the camera alone, so the planner cuts only the visible tiles;
    the cost map equals the one written from every tile of the frame."""
    from vrlpap_jax.projection import tile_frame

    pose = jnp.array([0.3, -0.2, 0.4])
    image = render(texture(0.4), pose)
    validity = np.asarray(tile_frame(CAMERA, image, planner.tiles).validity)
    assert planner.visible_tiles == tuple(np.flatnonzero(validity >= planner.tiles.patch.min_validity))
    assert 0 < len(planner.visible_tiles) < validity.size
    every = dataclasses.replace(planner, visible_tiles=None)
    cm0 = planner.init().costmap
    a = jax.jit(planner.update_costmap)(PARAMS, cm0, image, pose)
    b = jax.jit(every.update_costmap)(PARAMS, cm0, image, pose)
    np.testing.assert_allclose(a.costs, b.costs, atol=1e-6)
    np.testing.assert_array_equal(a.seen, b.seen)
    assert np.asarray(a.seen).any()


def test_speed_options_and_blur_in_the_candidate_set():
    """Two speed options double the candidates (option-major); slow options have shorter arcs
    (speed * horizon_s); the blur runs over neighbour arcs of one option; jit equals eager."""
    cfg = dataclasses.replace(PCFG, speed_options=(0.25, 1.0), arc_blur=0.25, horizon_s=2.0)
    rng = np.random.default_rng(1)
    points = jnp.asarray(rng.uniform(-3, 3, (40, 2)), jnp.float32)
    hit = jnp.asarray(rng.random(40) < 0.5)
    goal = jnp.array([6.0, 1.0])

    def score(points, hit):
        return evaluate_arcs(cfg, points, hit, goal, lambda xy: jnp.sin(3 * xy[:, 0]) ** 2 + 0.1 * xy[:, 1] ** 2)

    jitted = jax.jit(score)(points, hit)
    eager = score(points, hit)
    for a, b in zip(jax.tree_util.tree_leaves(jitted), jax.tree_util.tree_leaves(eager), strict=True):
        np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=1e-5, atol=1e-5)
    n = cfg.num_arcs
    assert jitted.total.shape == (2 * n,)
    lengths = np.asarray(jitted.length).reshape(2, n)
    assert np.all(lengths[0] <= 0.25 * cfg.max_speed_mps * cfg.horizon_s + 1e-6)
    assert np.all(lengths[0] <= lengths[1] + 1e-6)
    # the blur mixes neighbours within an option, never across the option boundary
    raw = jax.jit(lambda p, h: evaluate_arcs(dataclasses.replace(cfg, arc_blur=0.0), p, h, goal,
                                             lambda xy: jnp.sin(3 * xy[:, 0]) ** 2 + 0.1 * xy[:, 1] ** 2))(points, hit)
    from vrlpap_jax.planner import blur_neighbours

    want = np.asarray(blur_neighbours(raw.preference.reshape(2, n), 0.25)).ravel()
    np.testing.assert_allclose(jitted.preference, want, atol=1e-6)


def test_wrong_sensor_shapes_raise_a_clear_error(planner):
    from vrlpap_jax.errors import VrlpapError

    state = planner.init()
    image = jnp.zeros((CAMERA.height, CAMERA.width, 3), jnp.uint8)
    with pytest.raises(VrlpapError, match="scan"):
        jax.eval_shape(planner.step, PARAMS, state, image, jnp.zeros(3), jnp.zeros(17), FAR_GOAL)
    with pytest.raises(VrlpapError, match="image"):
        jax.eval_shape(planner.step, PARAMS, state, image[:, :-1], jnp.zeros(3), NO_SCAN, FAR_GOAL)
