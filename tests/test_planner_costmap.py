"""The local cost map: moved with odometry (pure translation / rotation give the expected cells),
written from valid tiles, remembered when out of view, exported as an image and an array."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vrlpap_jax.planner import (
    PlannerConfig,
    init_costmap,
    local_costmap,
    make_planner,
    read_cells,
    recentre,
    update_from_tiles,
)
from vrlpap_jax.planner.costmap import tile_of_points
from vrlpap_jax.planner.viz import UNSEEN_RGB, costmap_array, costmap_image
from vrlpap_jax.projection import PatchSpec, TileSpec

CFG = PlannerConfig(horizon_m=2.0, costmap_size_m=6.0, costmap_resolution_m=0.1, uncertainty_cost=0.5)
N = CFG.costmap_cells
TILES = TileSpec(x_range_m=(0.6, 2.2), y_range_m=(-0.8, 0.8), patch=PatchSpec(size_px=8, resolution_m=0.05))


@pytest.fixture(scope="module")
def fns():
    return {
        "recentre": jax.jit(lambda cm, xy: recentre(cm, xy, CFG)),
        "local": jax.jit(lambda cm, pose: local_costmap(cm, pose, CFG)),
        "update": jax.jit(lambda cm, c, v, pose: update_from_tiles(cm, c, v, pose, TILES, CFG)),
        "read": jax.jit(lambda cm, xy: read_cells(cm, xy, CFG)),
    }


def patterned(fns, pose):
    """A map centred on `pose` whose every cell is seen, with a distinct cost per cell."""
    cm = fns["recentre"](init_costmap(CFG), jnp.asarray(pose[:2]))
    costs = jnp.arange(N * N, dtype=jnp.float32).reshape(N, N) / 100.0
    return cm.replace(costs=costs, seen=jnp.ones((N, N), bool))


def test_pure_translation_shifts_by_whole_cells(fns):
    cm = patterned(fns, np.zeros(3, np.float32))
    moved = fns["recentre"](cm, jnp.array([0.3, -0.2]))  # 3 cells along x, -2 along y
    np.testing.assert_array_equal(np.asarray(moved.origin) - np.asarray(cm.origin), [3, -2])
    old, new = np.asarray(cm.costs), np.asarray(moved.costs)
    np.testing.assert_array_equal(new[: N - 3, 2:], old[3:, : N - 2])
    assert np.all(~np.asarray(moved.seen)[N - 3:, :]) and np.all(~np.asarray(moved.seen)[:, :2])
    assert np.all(new[N - 3:, :] == CFG.uncertainty_cost)
    # the same odometry point reads the same cost before and after
    pts = jnp.array([[0.55, 0.25], [-1.0, 1.2], [2.0, -0.45]])
    np.testing.assert_array_equal(fns["read"](moved, pts)[0], fns["read"](cm, pts)[0])


def test_small_steps_add_up_without_drift_or_blur(fns):
    cm = patterned(fns, np.zeros(3, np.float32))
    stepped = cm
    for k in range(1, 11):  # ten 3 cm steps = one 0.3 m move: sub-cell steps are not lost
        stepped = fns["recentre"](stepped, jnp.array([0.03 * k, 0.0]))
    once = fns["recentre"](cm, jnp.array([0.3, 0.0]))
    np.testing.assert_array_equal(stepped.origin, once.origin)
    np.testing.assert_array_equal(stepped.costs, once.costs)


def test_robot_frame_view_of_a_pure_rotation_is_the_rotated_grid(fns):
    """Turning 90 degrees left in place: what was ahead is now on the robot's right."""
    pose0 = np.zeros(3, np.float32)  # the robot on a cell corner: the robot-frame raster lines up with the cells
    cm = patterned(fns, pose0)
    before, _ = fns["local"](cm, jnp.asarray(pose0))
    turned = np.array([0.0, 0.0, np.pi / 2], np.float32)
    cm2 = fns["recentre"](cm, jnp.asarray(turned[:2]))
    np.testing.assert_array_equal(cm2.costs, cm.costs)  # a rotation does not touch the stored cells
    after, _ = fns["local"](cm2, jnp.asarray(turned))
    # BEV rows run far -> near, columns left -> right: a left turn rotates the picture clockwise
    np.testing.assert_array_equal(np.asarray(after), np.rot90(np.asarray(before), k=-1))


def test_robot_frame_view_of_a_forward_move(fns):
    pose0 = np.zeros(3, np.float32)
    cm = patterned(fns, pose0)
    before, _ = fns["local"](cm, jnp.asarray(pose0))
    pose1 = np.array([0.5, 0.0, 0.0], np.float32)  # 5 cells forward
    after, seen = fns["local"](fns["recentre"](cm, jnp.asarray(pose1[:2])), jnp.asarray(pose1))
    np.testing.assert_array_equal(np.asarray(after)[5:], np.asarray(before)[:-5])  # content moves down the page
    assert not np.asarray(seen)[:5].any()  # the far rows are new


def ref_tile_index(tiles: TileSpec, xy_base: np.ndarray):
    """Loop reference: the tile whose square holds each point, from the tile centres."""
    centres = tiles.centres()
    half = tiles.patch.size_m / 2
    out = np.full(len(xy_base), -1)
    for k, (x, y) in enumerate(xy_base):
        inside = (np.abs(centres[:, 0] - x) < half) & (np.abs(centres[:, 1] - y) < half)
        if inside.any():
            out[k] = int(np.argmax(inside))
    return out


def test_tile_lookup_matches_tile_centres():
    rng = np.random.default_rng(3)
    pts = rng.uniform([0.0, -1.2], [2.6, 1.2], (500, 2)).astype(np.float32)
    index, on_grid = tile_of_points(TILES, jnp.asarray(pts))
    want = ref_tile_index(TILES, pts)
    np.testing.assert_array_equal(np.where(on_grid, index, -1), want)


def test_update_writes_valid_tiles_and_remembers_out_of_view(fns):
    rows, cols = TILES.grid_shape
    costs = jnp.arange(rows * cols, dtype=jnp.float32) + 1.0
    valid = jnp.arange(rows * cols) % 3 != 0
    pose = jnp.array([1.0, -2.0, 0.7])
    cm = fns["recentre"](init_costmap(CFG), pose[:2])
    cm = fns["update"](cm, costs, valid, pose)
    # every cell: seen iff its centre is on a valid tile, with that tile's cost
    from vrlpap_jax.geometry import world_to_base
    from vrlpap_jax.planner.costmap import cell_centres

    centres = np.asarray(world_to_base(pose, cell_centres(cm, CFG))).reshape(-1, 2)
    want_tile = ref_tile_index(TILES, centres)
    want_seen = (want_tile >= 0) & np.asarray(valid)[np.maximum(want_tile, 0)]
    np.testing.assert_array_equal(np.asarray(cm.seen).ravel(), want_seen)
    np.testing.assert_array_equal(np.asarray(cm.costs).ravel()[want_seen], np.asarray(costs)[want_tile[want_seen]])
    assert np.all(np.asarray(cm.costs).ravel()[~want_seen] == CFG.uncertainty_cost)
    # drive 1 m on and turn away: no new tiles are valid, the remembered cells stay where they were
    pose2 = pose + jnp.array([0.6, 0.8, 2.0])
    cm2 = fns["update"](fns["recentre"](cm, pose2[:2]), costs, jnp.zeros_like(valid), pose2)
    probe = jnp.asarray(np.asarray(cell_centres(cm, CFG)).reshape(-1, 2)[want_seen])
    c_before, _ = fns["read"](cm, probe)
    c_after, s_after = fns["read"](cm2, probe)
    np.testing.assert_array_equal(c_after, c_before)
    assert np.all(np.asarray(s_after))


def test_map_blend_mixes_old_and_new(fns):
    rows, cols = TILES.grid_shape
    cfg = dataclasses.replace(CFG, map_blend=0.25)
    update = jax.jit(lambda cm, c, v: update_from_tiles(cm, c, v, jnp.zeros(3), TILES, cfg))
    cm = recentre(init_costmap(cfg), jnp.zeros(2), cfg)
    ones, valid = jnp.ones(rows * cols), jnp.ones(rows * cols, bool)
    cm = update(update(cm, ones, valid), 5 * ones, valid)
    seen_costs = np.asarray(cm.costs)[np.asarray(cm.seen)]
    np.testing.assert_allclose(seen_costs, 0.75 * 1 + 0.25 * 5, rtol=1e-6)


def test_costmap_exports():
    planner = make_planner(CFG, None)  # geometric planner: a state to draw
    state = planner.init()
    cm = recentre(state.costmap, jnp.zeros(2), CFG)
    n = CFG.costmap_cells
    costs = np.zeros((n, n), np.float32)
    costs[n // 2 + 10:, :] = 2.0  # 1 m and more ahead (+x) costly
    seen = np.zeros((n, n), bool)
    seen[n // 2:, :] = True  # only ahead of the robot seen
    state = state.replace(costmap=cm.replace(costs=jnp.asarray(costs), seen=jnp.asarray(seen)))
    array = costmap_array(state, CFG)
    assert array.shape == (n, n) and array.dtype == np.float32
    assert np.all(np.isnan(array[n // 2:]))  # behind the robot (lower half of the picture): unseen
    assert np.all(array[: n // 2 - 10] == 2.0) and np.all(array[n // 2 - 9: n // 2] == 0.0)
    image = costmap_image(state, CFG, scale=2, arcs=False)
    assert image.shape == (2 * n, 2 * n, 3) and image.dtype == np.uint8
    far, near, behind = image[10, 5], image[n - 4, 5], image[2 * n - 3, 5]
    assert far[0] > far[1] and near[1] > near[0]  # costly red, cheap green
    np.testing.assert_array_equal(behind, UNSEEN_RGB)


def test_drawn_arcs_follow_the_arc_geometry():
    from vrlpap_jax.planner import arc_pose
    from vrlpap_jax.planner.viz import arc_points

    curv, length = np.array([-2.5, 0.0, 0.7]), np.array([0.6, 3.0, 2.0])
    pts = arc_points(curv, length, num=9)
    s = np.linspace(0, 1, 9)[None] * length[:, None]
    np.testing.assert_allclose(pts, np.asarray(arc_pose(jnp.asarray(curv[:, None]), jnp.asarray(s)))[..., :2],
                               atol=1e-5)
