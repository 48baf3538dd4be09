"""Nav2 / map_server cost map export, checked with an independent reader written here (YAML +
PGM/PNG, map_server's scale-mode rule), and global accumulation against cv2.warpAffine."""

from __future__ import annotations

import json

import cv2
import jax
import numpy as np
import pytest
import yaml

from vrlpap_jax.cli import main as cli_main
from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.io.costmap_export import (
    Nav2CostMapping,
    accumulate_global_costmap,
    bev_to_grid,
    learned_cost_to_nav2,
    nav2_to_learned_cost,
    odometry_window_to_grid,
    write_nav2_costmap,
)
from vrlpap_jax.projection import BevSpec

ROUND_TRIP_BYTES = 3  # map_server scale mode + static layer (occupancy 0..100 -> cost * 254/100) rounding
AGREE_FRACTION = 0.99  # cv2.warpAffine's fixed-point nearest-neighbour may pick the other cell at exact ties
VALUE_TOL = 1e-5


# --------------------------------------------------------------------------- an independent map_server reader


def read_pgm(path) -> np.ndarray:
    """Binary (P5) 8-bit PGM, parsed by hand: header tokens with # comments, then raw bytes."""
    data = path.read_bytes()
    tokens, pos = [], 0
    while len(tokens) < 4:
        while data[pos:pos + 1].isspace():
            pos += 1
        if data[pos:pos + 1] == b"#":
            pos = data.index(b"\n", pos) + 1
            continue
        end = pos
        while not data[end:end + 1].isspace():
            end += 1
        tokens.append(data[pos:end].decode())
        pos = end
    assert tokens[0] == "P5" and tokens[3] == "255"
    w, h = int(tokens[1]), int(tokens[2])
    return np.frombuffer(data[pos + 1: pos + 1 + w * h], np.uint8).reshape(h, w)


def map_server_load(yaml_path):
    """What map_server (Nav2, scale/trinary modes) makes of the pair: an OccupancyGrid's data
    (rows along +y, -1 unknown, 0..100), its resolution and its origin."""
    doc = yaml.safe_load(yaml_path.read_text())
    image_path = yaml_path.parent / doc["image"]
    if image_path.suffix == ".pgm":
        grey, alpha = read_pgm(image_path).astype(float), None
    else:
        img = cv2.imread(str(image_path), cv2.IMREAD_UNCHANGED)
        grey = img[..., :3].astype(float).mean(-1)
        alpha = img[..., 3] if img.shape[-1] == 4 else None
    shade = grey / 255.0
    occ = shade if doc["negate"] else 1.0 - shade
    free, occupied = doc["free_thresh"], doc["occupied_thresh"]
    grid = np.rint((occ - free) / (occupied - free) * 100.0)
    if doc["mode"] == "trinary":
        grid[:] = -1
    grid[occ > occupied] = 100
    grid[occ < free] = 0
    if alpha is not None and doc["mode"] == "scale":
        grid[alpha != 255] = -1
    # map_server stores image row 0 as the top (largest y) row of the grid.
    return np.flipud(grid).astype(int), float(doc["resolution"]), [float(v) for v in doc["origin"]]


def static_layer_cost(occupancy: np.ndarray) -> np.ndarray:
    """nav2_costmap_2d StaticLayer::interpretValue (track_unknown_space, lethal_threshold 100)."""
    out = (occupancy.astype(float) / 100.0 * 254).astype(int)
    out[occupancy >= 100] = 254
    out[occupancy == -1] = 255
    return out


def cell_of(world_xy, resolution, origin):
    """The (row, col) that a map_server user looks up for a world point (origin yaw 0)."""
    j = int(np.floor((world_xy[0] - origin[0]) / resolution))
    i = int(np.floor((world_xy[1] - origin[1]) / resolution))
    return i, j


# --------------------------------------------------------------------------- the byte mapping


def test_learned_cost_to_nav2_bytes():
    cost = np.array([[0.0, 1.0, 2.0, 4.0], [-1.0, np.nan, 9.0, np.inf]])
    nav2, used = learned_cost_to_nav2(cost, mapping=Nav2CostMapping(max_cost=4.0))
    assert used == 4.0
    np.testing.assert_array_equal(nav2, [[0, 63, 126, 252], [0, 255, 252, 254]])
    nav2, used = learned_cost_to_nav2(cost, mapping=Nav2CostMapping(lethal_cost=3.0))
    assert used == 9.0  # default: the largest finite cost
    np.testing.assert_array_equal(nav2, [[0, 28, 56, 254], [0, 255, 254, 254]])
    unknown = np.zeros_like(cost, bool)
    unknown[0, 0] = True
    inscribed = np.zeros_like(cost, bool)
    inscribed[0, 1] = True
    nav2, _ = learned_cost_to_nav2(cost, unknown, Nav2CostMapping(max_cost=4.0), inscribed)
    assert nav2[0, 0] == 255 and nav2[0, 1] == 253
    back = nav2_to_learned_cost(nav2, 4.0)
    assert np.isnan(back[0, 0]) and np.isinf(back[0, 1]) and back[0, 2] == pytest.approx(2.0)


def test_byte_round_trip_within_half_a_step():
    cost = np.random.default_rng(1).uniform(0, 5, (20, 30))
    nav2, used = learned_cost_to_nav2(cost, mapping=Nav2CostMapping(max_cost=5.0))
    assert nav2.max() <= 252
    np.testing.assert_allclose(nav2_to_learned_cost(nav2, used), cost, atol=0.5 * 5.0 / 252 + 1e-12)


# --------------------------------------------------------------------------- files


@pytest.fixture
def cost_map():
    """A 30 x 40 map at 0.1 m: a ramp along x, a lethal spot and an unknown patch at known points."""
    res, origin = 0.1, (-1.5, 2.0, 0.0)
    rows, cols = 30, 40
    cost = np.tile(np.linspace(0.0, 2.0, cols), (rows, 1))
    spot = (1.23, 4.05)  # world x, y of the lethal cell
    i, j = cell_of(spot, res, origin)
    cost[i, j] = np.inf
    cost[25:, :5] = np.nan  # unknown: top-left corner of the picture (large y, small x)
    return cost, res, origin, spot


@pytest.mark.parametrize("fmt", ["png", "pgm"])
def test_exported_map_loads_where_map_server_puts_it(cost_map, tmp_path, fmt):
    cost, res, origin, spot = cost_map
    paths = write_nav2_costmap(tmp_path / "local", cost, res, origin, mapping=Nav2CostMapping(max_cost=2.0),
                               image_format=fmt)
    occupancy, res_read, origin_read = map_server_load(paths["yaml"])
    assert res_read == res and origin_read == list(origin) and occupancy.shape == cost.shape
    i, j = cell_of(spot, res_read, origin_read)
    assert occupancy[i, j] == 100  # the lethal spot lands at the same world point
    # The graded costs survive map_server + the static layer within a few bytes.
    expected, _ = learned_cost_to_nav2(cost, mapping=Nav2CostMapping(max_cost=2.0))
    graded = expected <= 252
    assert np.abs(static_layer_cost(occupancy)[graded] - expected[graded]).max() <= ROUND_TRIP_BYTES
    unknown = np.isnan(cost)
    if fmt == "png":
        assert np.all(occupancy[unknown] == -1) and np.all(occupancy[~unknown] >= 0)
    else:  # a PGM has no alpha: map_server reads unknown as occupied (documented)
        assert np.all(occupancy[unknown] == 100)
    # The pixels themselves are the Nav2 bytes, top row = largest y.
    raw = read_pgm(paths["image"]) if fmt == "pgm" else cv2.imread(str(paths["image"]), cv2.IMREAD_UNCHANGED)[..., 0]
    np.testing.assert_array_equal(np.flipud(raw), expected)
    float_map = np.load(paths["npy"])
    np.testing.assert_array_equal(np.isnan(float_map), unknown)
    np.testing.assert_allclose(float_map[~unknown], cost[~unknown].astype(np.float32))
    meta = json.loads(paths["json"].read_text())
    assert meta["max_cost"] == 2.0 and meta["unknown_cells"] == int(unknown.sum())
    assert meta["nav2_params"]["static_layer"]["trinary_costmap"] is False


def test_export_rejects_bad_input(tmp_path):
    with pytest.raises(VrlpapError, match="non-empty 2-D"):
        write_nav2_costmap(tmp_path / "m", np.zeros(5), 0.1, (0, 0))
    with pytest.raises(VrlpapError, match="resolution"):
        write_nav2_costmap(tmp_path / "m", np.zeros((2, 2)), -1.0, (0, 0))
    with pytest.raises(VrlpapError, match="origin"):
        write_nav2_costmap(tmp_path / "m", np.zeros((2, 2)), 0.1, (0, 0, 0, 1))
    with pytest.raises(VrlpapError, match="max_cost"):
        write_nav2_costmap(tmp_path / "m", np.zeros((2, 2)), 0.1, (0, 0), mapping=Nav2CostMapping(max_cost=0.0))


def test_export_costmap_command(cost_map, tmp_path, capsys):
    cost, res, origin, spot = cost_map
    np.save(tmp_path / "cost.npy", cost)
    code = cli_main(["export-costmap", str(tmp_path / "cost.npy"), "--out", str(tmp_path / "nav2" / "map"),
                     "--resolution", str(res), "--origin", *map(str, origin), "--max-cost", "2", "--format", "pgm"])
    assert code == 0 and "map.pgm" in capsys.readouterr().out
    occupancy, res_read, origin_read = map_server_load(tmp_path / "nav2" / "map.yaml")
    assert occupancy[cell_of(spot, res_read, origin_read)] == 100
    assert cli_main(["export-costmap", str(tmp_path / "missing.npy"), "--out", str(tmp_path / "x"),
                     "--resolution", "0.1"]) == 2
    # The planner's "never seen" value becomes unknown.
    sentinel = np.where(np.isnan(cost), 0.5, cost)
    np.save(tmp_path / "sentinel.npy", sentinel)
    assert cli_main(["export-costmap", str(tmp_path / "sentinel.npy"), "--out", str(tmp_path / "s"),
                     "--resolution", str(res), "--unknown-value", "0.5"]) == 0
    occupancy, _, _ = map_server_load(tmp_path / "s.yaml")
    np.testing.assert_array_equal(occupancy == -1, sentinel == 0.5)


def test_bev_to_grid_puts_cells_at_their_ground_points():
    spec = BevSpec(x_range_m=(0.5, 3.5), y_range_m=(-1.0, 2.0), resolution_m=0.1)
    bev = np.zeros(spec.shape)
    r, c = 7, 22
    bev[r, c] = 1.0
    x, y, _ = spec.pixel_to_ground() @ np.array([c, r, 1.0])  # the BEV pixel's ground point
    grid, (ox, oy) = bev_to_grid(bev, spec.x_range_m, spec.y_range_m)
    assert grid.shape == spec.shape[::-1]
    i, j = cell_of((x, y), spec.resolution_m, (ox, oy))
    assert grid[i, j] == 1.0 and grid.sum() == 1.0


def test_planner_window_exports_with_its_cells_in_place(tmp_path):
    import jax.numpy as jnp

    from vrlpap_jax.planner.config import PlannerConfig
    from vrlpap_jax.planner.costmap import CostMap, cell_centres

    config = PlannerConfig(costmap_size_m=2.0, costmap_resolution_m=0.2)
    n = config.costmap_cells
    rng = np.random.default_rng(2)
    cm = CostMap(costs=jnp.asarray(rng.uniform(0, 1, (n, n)), jnp.float32),
                 seen=jnp.asarray(rng.uniform(size=(n, n)) > 0.3), origin=jnp.array([-7, 12], jnp.int32))
    grid, origin = odometry_window_to_grid(cm.costs, cm.seen, cm.origin, config.costmap_resolution_m)
    centres = np.asarray(cell_centres(cm, config))
    for i, j in [(0, 0), (3, 7), (n - 1, 2)]:
        r, c = cell_of(centres[i, j], config.costmap_resolution_m, origin)
        if cm.seen[i, j]:
            assert grid[r, c] == pytest.approx(float(cm.costs[i, j]))
        else:
            assert np.isnan(grid[r, c])
    paths = write_nav2_costmap(tmp_path / "window", grid, config.costmap_resolution_m, origin, frame_id="odom")
    occupancy, res, origin_read = map_server_load(paths["yaml"])
    assert origin_read[:2] == pytest.approx([-1.4, 2.4]) and res == config.costmap_resolution_m
    np.testing.assert_array_equal(occupancy == -1, np.isnan(grid))


# --------------------------------------------------------------------------- accumulation


def reference_accumulate(local_maps, poses, res, local_origin, g_res, g_origin, shape):
    """Independent: each local map resampled with cv2.warpAffine (nearest), then NaN-mean."""
    warped = []
    for local, (px, py, th) in zip(local_maps, poses, strict=True):
        c, s = np.cos(th), np.sin(th)
        dx, dy = g_origin[0] + 0.5 * g_res - px, g_origin[1] + 0.5 * g_res - py
        M = np.array([[c * g_res / res, s * g_res / res, (c * dx + s * dy - local_origin[0]) / res - 0.5],
                      [-s * g_res / res, c * g_res / res, (-s * dx + c * dy - local_origin[1]) / res - 0.5]])
        warped.append(cv2.warpAffine(local.astype(np.float32), M, (shape[1], shape[0]),
                                     flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan")))
    stack = np.stack(warped)
    count = np.isfinite(stack).sum(0)
    with np.errstate(invalid="ignore"):
        return np.where(count > 0, np.nansum(stack, 0) / np.maximum(count, 1), np.nan), count


def test_global_map_matches_warp_affine_reference():
    rng = np.random.default_rng(4)
    n, h, w, res = 6, 20, 30, 0.1
    local_origin = (0.5, -1.0)  # the local map covers 0.5..3.5 m ahead, 1 m either side
    local = rng.uniform(0, 3, (n, h, w)).astype(np.float32)
    local[:, :4, :6] = np.nan  # an unseen corner in every map
    poses = np.column_stack([np.linspace(0, 2, n), np.linspace(0, 1, n), np.linspace(-0.4, 0.9, n)])
    result = accumulate_global_costmap(local, poses, res, local_origin, combine="mean")
    ref, ref_count = reference_accumulate(local, poses, res, local_origin, result.resolution_m, result.origin,
                                          result.cost.shape)
    agree_count = np.mean(result.observations == ref_count)
    both = np.isfinite(result.cost) & np.isfinite(ref)
    agree_value = np.mean(np.isclose(result.cost[both], ref[both], atol=VALUE_TOL))
    assert agree_count >= AGREE_FRACTION and agree_value >= AGREE_FRACTION
    assert np.isfinite(result.cost).mean() > 0.3 and result.observations.max() >= 3
    # The footprint covers every local map.
    assert result.origin[0] <= poses[:, 0].min() and result.origin[1] <= poses[:, 1].min() - 1.0 + 1e-9


def test_combine_rules_unknown_sentinel_and_jit():
    local = np.stack([np.full((4, 5), 1.0), np.full((4, 5), 3.0), np.full((4, 5), 99.0)]).astype(np.float32)
    poses = np.zeros((3, 3))
    bounds = (0.0, 0.0, 0.5, 0.4)
    got = {rule: accumulate_global_costmap(local, poses, 0.1, (0.0, 0.0), combine=rule, unknown_value=99.0,
                                           bounds=bounds) for rule in ("mean", "latest", "max")}
    np.testing.assert_allclose(got["mean"].cost, 2.0)
    np.testing.assert_allclose(got["latest"].cost, 3.0)
    np.testing.assert_allclose(got["max"].cost, 3.0)
    np.testing.assert_array_equal(got["mean"].observations, 2)
    with jax.disable_jit():
        eager = accumulate_global_costmap(local, poses, 0.1, (0.0, 0.0), combine="mean", unknown_value=99.0,
                                          bounds=bounds)
    np.testing.assert_allclose(eager.cost, got["mean"].cost)
    with pytest.raises(VrlpapError, match="combine"):
        accumulate_global_costmap(local, poses, 0.1, (0.0, 0.0), combine="median")
