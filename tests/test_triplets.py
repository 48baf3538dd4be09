"""Triplet mining on constructed demos: a detour around a grass square, and a straight drive."""

import dataclasses
import itertools
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vrlpap_jax.camera import jackal_calibration, scaled_calibration
from vrlpap_jax.errors import DemoFormatError
from vrlpap_jax.geometry import polyline_length, resample_poses
from vrlpap_jax.io.demo import load_demo, write_demo
from vrlpap_jax.projection import PatchSpec, project_patch
from vrlpap_jax.testing import detour_poses, procedural_class_tiles, render_demo, square_world
from vrlpap_jax.triplets import (
    NoTripletsError,
    TripletConfig,
    arc_path,
    build_dataset,
    distance_to_path,
    mine_demo,
    pair_validity,
)

SPEC = PatchSpec(size_px=16, resolution_m=0.025)
CONFIG = TripletConfig(max_frames_back=40)
PATH, GRASS = 0, 1
VALIDITY_TOL = 1e-6  # geometry-only validity vs project_patch's (same samples, same float32 maths)


@pytest.fixture(scope="module")
def world_and_demos():
    cal = scaled_calibration(jackal_calibration(), 0.125)  # 160x90
    world = square_world(PATH, GRASS, procedural_class_tiles(2))
    detour = render_demo("detour", world, cal, detour_poses(step_m=0.2))
    straight = render_demo("straight", world, cal, detour_poses(step_m=0.2, detour_m=0.0))
    return cal, world, detour, straight


@pytest.fixture(scope="module")
def mined(world_and_demos):
    cal, _, detour, _ = world_and_demos
    triplets, report = mine_demo("detour", detour.odom_poses, cal.camera(), SPEC, CONFIG, np.random.default_rng(0))
    return triplets, report


def test_validity_without_images_equals_project_patch(world_and_demos):
    cal, _, detour, _ = world_and_demos
    rng = np.random.default_rng(1)
    camera = cal.camera()
    cams = detour.odom_poses[rng.integers(0, detour.num_frames, 64)]
    ground = cams + np.concatenate([rng.uniform(-1, 4, (64, 2)), rng.uniform(-3, 3, (64, 1))], 1)
    ours = pair_validity(camera, cams, ground, SPEC, chunk=32)
    image = jnp.zeros((cal.height, cal.width, 3), jnp.uint8)
    ref = jax.vmap(lambda c, g: project_patch(camera, image, c, g, SPEC)[1])(jnp.asarray(cams, jnp.float32),
                                                                          jnp.asarray(ground, jnp.float32))
    np.testing.assert_allclose(ours, np.asarray(ref), atol=VALIDITY_TOL)
    assert 0.0 < np.mean(ours >= SPEC.min_validity) < 1.0  # the sample has both kinds


def test_detour_gives_similar_pairs_on_the_path_and_dissimilars_on_the_grass(world_and_demos, mined):
    _, world, detour, _ = world_and_demos
    triplets, report = mined
    assert report.kept and report.num_triplets == len(triplets.t1) > 1000
    assert np.all(world.label_at(triplets.ground_pose[:, :2]) == PATH)
    assert np.all(world.label_at(triplets.dissimilar_pose[:, :2]) == GRASS)
    assert np.all((triplets.t1 < triplets.t2) & (triplets.t2 < triplets.t3))
    np.testing.assert_allclose(triplets.ground_pose, detour.odom_poses[triplets.t3], atol=1e-5)
    far = distance_to_path(triplets.dissimilar_pose[:, :2].astype(float), detour.odom_poses[:, :2])
    assert far.min() > CONFIG.separation_m
    # Every time step of the demo that can be a t3 is used, not just one part of it.
    assert len(np.unique(triplets.t3)) > 0.5 * detour.num_frames


def test_mined_patches_are_in_view_when_cut(world_and_demos, mined):
    cal, _, detour, _ = world_and_demos
    triplets, _ = mined
    pick = np.random.default_rng(2).choice(len(triplets.t1), 48, replace=False)
    frames, poses = jnp.asarray(detour.frames_rgb), jnp.asarray(detour.odom_poses, jnp.float32)
    cut = jax.vmap(lambda f, g: project_patch(cal.camera(), frames[f], poses[f], g, SPEC)[1])
    for frame_ids, ground in ((triplets.t1, triplets.ground_pose), (triplets.t2, triplets.ground_pose),
                              (triplets.t1, triplets.dissimilar_pose)):
        validity = np.asarray(cut(jnp.asarray(frame_ids[pick]), jnp.asarray(ground[pick])))
        assert validity.min() >= SPEC.min_validity


def test_enumeration_is_exhaustive_against_a_brute_force_count(world_and_demos, mined):
    cal, _, detour, _ = world_and_demos
    triplets, report = mined
    poses = detour.odom_poses
    T = len(poses)
    camera = cal.camera()
    # Brute force: every (t1, t3) view, every far state, then count triples by loops.
    i3, i1 = np.meshgrid(np.arange(T), np.arange(T), indexing="ij")
    reach = CONFIG.max_view_distance_m
    m = (i1 < i3) & (i3 - i1 <= CONFIG.max_frames_back)
    m &= np.linalg.norm(poses[i3, :2] - poses[i1, :2], axis=-1) <= reach
    see = np.zeros((T, T), bool)
    see[i3[m], i1[m]] = pair_validity(camera, poses[i1[m]], poses[i3[m]], SPEC) >= SPEC.min_validity
    far = np.unique(np.round(triplets.dissimilar_pose, 4), axis=0)  # states mining found usable
    states = resample_poses(np.stack([poses[0, :2], poses[-1, :2]]), CONFIG.path_step_m)
    states = states[distance_to_path(states[:, :2], poses[:, :2]) > CONFIG.separation_m]
    assert len(far) <= len(states)
    fi, si = np.meshgrid(np.arange(T), np.arange(len(states)), indexing="ij")
    vis = pair_validity(camera, poses[fi.ravel()], states[si.ravel()], SPEC).reshape(T, -1) >= SPEC.min_validity
    vis &= np.linalg.norm(poses[fi, :2] - states[si, :2], axis=-1) <= reach
    has_d = vis.any(axis=1)
    count = 0
    for t3 in range(T):
        for t2 in range(t3):
            if see[t3, t2]:
                count += sum(1 for t1 in range(t2) if see[t3, t1] and has_d[t1])
    assert report.num_triples == count
    assert len(np.unique(np.stack([triplets.t1, triplets.t2, triplets.t3], 1), axis=0)) == count


def test_subsampling_is_a_uniform_subset_without_repeats(world_and_demos, mined):
    cal, _, detour, _ = world_and_demos
    full, _ = mined
    cap = dataclasses.replace(CONFIG, max_triples_per_demo=500)
    sub, _ = mine_demo("detour", detour.odom_poses, cal.camera(), SPEC, cap, np.random.default_rng(5))
    rows = np.stack([sub.t1, sub.t2, sub.t3], 1)
    assert len(rows) == 500 and len(np.unique(rows, axis=0)) == 500
    all_rows = {tuple(r) for r in np.stack([full.t1, full.t2, full.t3], 1)}
    assert all(tuple(r) in all_rows for r in rows)
    # Spread over the demo like the full set (no bias to its start): similar median t3.
    assert abs(np.median(sub.t3) - np.median(full.t3)) < 0.1 * detour.num_frames


def test_straight_demo_yields_none_and_is_discarded(world_and_demos, caplog):
    cal, _, detour, straight = world_and_demos
    triplets, report = mine_demo("straight", straight.odom_poses, cal.camera(), SPEC, CONFIG,
                                 np.random.default_rng(0))
    assert triplets is None and not report.kept and "shorter" in report.reason
    # A slight wiggle makes the straight line shorter, but no state is farther than T.
    wiggle = straight.odom_poses.copy()
    wiggle[:, 1] += 0.05 * np.sin(np.linspace(0, np.pi, len(wiggle)))
    triplets, report = mine_demo("wiggle", wiggle, cal.camera(), SPEC, CONFIG, np.random.default_rng(0))
    assert triplets is None and "farther than T" in report.reason
    with caplog.at_level("WARNING"), pytest.raises(NoTripletsError, match="straight"):
        build_dataset([straight], SPEC, CONFIG)
    assert "straight discarded" in caplog.text
    dataset = build_dataset([straight, detour], SPEC, CONFIG)
    assert [r.kept for r in dataset.reports] == [False, True]
    assert dataset.frames.shape[0] == len(np.unique(np.concatenate([dataset.triplets.frame_a,
                                                                   dataset.triplets.frame_s])))


def test_dataset_frames_and_poses_line_up_with_the_demo(world_and_demos):
    _, _, detour, _ = world_and_demos
    dataset = build_dataset([detour], SPEC, CONFIG)
    t = dataset.triplets
    # Each stored frame is the demo frame whose (shifted) pose it carries.
    index = [int(np.argmin(np.linalg.norm(detour.odom_poses - p, axis=1))) for p in dataset.frame_poses[:10]]
    np.testing.assert_array_equal(dataset.frames[:10], detour.frames_rgb[index])
    assert t.frame_a.max() < len(dataset.frames) and t.frame_s.max() < len(dataset.frames)


def test_arc_hypotheses_have_the_demo_ends_and_the_requested_bulge():
    start, end = np.array([0.0, 0.0]), np.array([4.0, 0.0])
    for bulge in (0.2, -0.3):
        arc = arc_path(start, end, bulge, num=401)
        np.testing.assert_allclose(arc[[0, -1]], [start, end], atol=1e-9)
        assert np.isclose(arc[:, 1][np.argmax(np.abs(arc[:, 1]))], bulge * 4.0, atol=1e-3)
        assert polyline_length(arc) > 4.0
    states = resample_poses(arc_path(start, end, 0.2), 0.1)
    steps = np.linalg.norm(np.diff(states[:, :2], axis=0), axis=1)
    assert np.all(steps < 0.1 + 1e-6) and np.all(steps > 0.09)


def test_distance_to_path_matches_dense_sampling():
    rng = np.random.default_rng(0)
    path = np.cumsum(rng.normal(0, 1, (6, 2)), axis=0)
    pts = rng.normal(0, 3, (50, 2))
    dense = np.concatenate([np.linspace(a, b, 2001) for a, b in itertools.pairwise(path)])
    ref = np.min(np.linalg.norm(pts[:, None] - dense[None], axis=-1), axis=1)
    np.testing.assert_allclose(distance_to_path(pts, path), ref, atol=5e-3)


# --------------------------------------------------------------------------- bad inputs


def test_no_demos_is_a_clear_error():
    with pytest.raises(NoTripletsError, match="no demonstrations"):
        build_dataset([], SPEC, CONFIG)


def test_nan_poses_and_frame_count_mismatch_are_clear_errors(world_and_demos, tmp_path):
    cal, _, detour, _ = world_and_demos
    n = 12
    path = write_demo(tmp_path / "d", detour.frames_rgb[:n], detour.timestamps_s[:n], detour.odom_poses[:n], cal)
    # NaN poses written behind the format's back.
    bad = tmp_path / "nan"
    shutil.copytree(path, bad)
    poses = detour.odom_poses[:n].copy()
    poses[4, 1] = np.nan
    np.savez(bad / "poses.npz", timestamps_s=detour.timestamps_s[:n], odom_poses=poses)
    with pytest.raises(DemoFormatError, match="odom_poses has non-finite values at frames \\[4\\]"):
        load_demo(bad)

    @dataclasses.dataclass
    class Duck:  # a demo-like object that skipped validation
        name: str
        timestamps_s: np.ndarray
        odom_poses: np.ndarray
        frames_rgb: np.ndarray
        calibration: object

    with pytest.raises(DemoFormatError, match="non-finite"):
        build_dataset([Duck("duck", detour.timestamps_s[:n], poses, detour.frames_rgb[:n], cal)], SPEC, CONFIG)
    with pytest.raises(DemoFormatError, match="3 frames but 12 poses"):
        build_dataset([Duck("duck", detour.timestamps_s[:n], detour.odom_poses[:n], detour.frames_rgb[:3], cal)],
                      SPEC, CONFIG)
    # A frame file missing from the middle of an on-disk demo.
    missing = tmp_path / "missing"
    shutil.copytree(path, missing)
    (missing / "frames" / "000005.png").unlink()
    with pytest.raises(DemoFormatError, match="11 frame files .* 12 poses"):
        build_dataset([load_demo(missing)], SPEC, CONFIG)


def _se2(pose: np.ndarray, motion: np.ndarray) -> np.ndarray:
    c, s = np.cos(motion[2]), np.sin(motion[2])
    xy = pose[:, :2] @ np.array([[c, s], [-s, c]]) + motion[:2]
    return np.concatenate([xy, pose[:, 2:] + motion[2]], axis=1)


@settings(max_examples=8, deadline=None)
@given(st.floats(-50, 50), st.floats(-50, 50), st.floats(-np.pi, np.pi))
def test_validity_is_invariant_to_a_rigid_motion_of_the_world(world_and_demos, x, y, theta):
    cal = world_and_demos[0]
    rng = np.random.default_rng(3)
    cams = np.concatenate([rng.uniform(-2, 2, (32, 2)), rng.uniform(-np.pi, np.pi, (32, 1))], 1)
    ground = cams + np.concatenate([rng.uniform(0, 3, (32, 2)), rng.uniform(-3, 3, (32, 1))], 1)
    motion = np.array([x, y, theta])
    before = pair_validity(cal.camera(), cams, ground, SPEC, chunk=32)
    after = pair_validity(cal.camera(), _se2(cams, motion), _se2(ground, motion), SPEC, chunk=32)
    # A sample exactly on the image border may flip under float32 rounding: allow one sample.
    np.testing.assert_allclose(after, before, atol=1.0 / SPEC.size_px**2 + 1e-6)


def test_frame_scale_resizes_frames_and_calibration_together(world_and_demos):
    cal, _, detour, _ = world_and_demos
    dataset = build_dataset([detour], SPEC, CONFIG, frame_scale=0.5)
    assert dataset.frames.shape[1:] == (45, 80, 3)
    assert (dataset.calibrations[0].width, dataset.calibrations[0].height) == (80, 45)
    np.testing.assert_allclose(dataset.calibrations[0].K[0, 0], 0.5 * cal.K[0, 0])
    assert dataset.triplets.size > 0
