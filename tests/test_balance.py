"""Label-free triplet balancing (vrlpap_jax/balance.py) against OpenCV, SciPy and brute-force references."""

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.cluster.vq
import scipy.spatial

from vrlpap_jax.balance import (
    BalanceConfig,
    assign,
    balance_dataset,
    embedding_rows,
    kmeans,
    neighbour_driven_share,
    pair_weights,
    patch_features,
)
from vrlpap_jax.camera import jackal_calibration, scaled_calibration
from vrlpap_jax.errors import ConfigError
from vrlpap_jax.projection import PatchSpec
from vrlpap_jax.testing import detour_poses, procedural_class_tiles, render_demo, square_world
from vrlpap_jax.triplets import TripletConfig, build_dataset

SPEC = PatchSpec(size_px=16, resolution_m=0.025)
FEATURE_TOL = 1e-5  # float32 statistics of 16x16 patches vs OpenCV's float64


def test_patch_features_match_opencv():
    rng = np.random.default_rng(0)
    patches = rng.integers(0, 256, (5, 16, 16, 3), dtype=np.uint8)
    ours = np.asarray(patch_features(jnp.asarray(patches)))
    for p, f in zip(patches, ours, strict=True):
        x = p.astype(np.float64) / 255.0
        mean, _ = cv2.meanStdDev(x)
        grey = x.mean(-1)
        _, grey_std = cv2.meanStdDev(grey)
        dx = cv2.filter2D(grey, -1, np.array([[-1.0, 1.0]]), anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
        dy = cv2.filter2D(grey, -1, np.array([[-1.0], [1.0]]), anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
        expected = [*mean.ravel(), *(mean.ravel()[:2] / mean.sum()), grey_std.item(),
                    np.abs(dx[:, :-1]).mean(), np.abs(dy[:-1]).mean()]
        np.testing.assert_allclose(f, expected, atol=FEATURE_TOL)


def test_kmeans_finds_the_same_partition_as_scipy():
    rng = np.random.default_rng(1)
    centres = np.array([[0.0, 0.0], [6.0, 0.0], [0.0, 6.0], [6.0, 6.0]])
    x = np.concatenate([c + rng.normal(0, 0.5, (100, 2)) for c in centres])
    ours = assign(x, kmeans(x, 4, 20, np.random.default_rng(0)))
    _, theirs = scipy.cluster.vq.kmeans2(x, 4, minit="++", seed=0)
    # Same partition up to relabelling: every one of our clusters maps onto exactly one of SciPy's.
    joint = np.zeros((4, 4), int)
    np.add.at(joint, (ours, theirs), 1)
    assert np.all(np.sort(joint, axis=1)[:, :-1] == 0) and len(set(np.argmax(joint, 1))) == 4


def test_pair_weights_against_a_loop():
    rng = np.random.default_rng(2)
    driven, avoided = rng.integers(0, 3, 500), rng.integers(0, 3, 500)
    driven[:400] = 0  # one big cell
    avoided[:400] = 1
    k, power, min_cell = 3, 0.25, 20
    w = pair_weights(driven, avoided, k, power, min_cell)
    for i in range(0, 500, 37):
        n = int(np.sum((driven == driven[i]) & (avoided == avoided[i])))
        expected = (n / min_cell) ** (power - 1) if n >= min_cell else 1.0
        assert w[i] == pytest.approx(expected)
    # Total weight of a cell of n >= min_cell triplets grows as n ** power.
    big = (driven == 0) & (avoided == 1)
    assert w[big].sum() == pytest.approx(min_cell * (big.sum() / min_cell) ** power)


@pytest.fixture(scope="module")
def lopsided_dataset():
    """Three copies of one detour (class 0 around class 1) and one of another (class 2 around 3)."""
    cal = scaled_calibration(jackal_calibration(), 0.125)  # 160x90
    tiles = procedural_class_tiles(4)
    poses = detour_poses(step_m=0.2)
    common = square_world(0, 1, tiles)
    rare = square_world(2, 3, tiles)
    demos = [render_demo(f"common{i}", common, cal, poses) for i in range(3)] + [render_demo("rare", rare, cal, poses)]
    return build_dataset(demos, SPEC, TripletConfig(max_frames_back=40, max_triples_per_demo=3000))


def rare_share(dataset) -> float:
    return float(np.mean(dataset.frame_demo[dataset.triplets.frame_a] == 3))


def test_balancing_lifts_the_rare_ground_to_an_equal_share(lopsided_dataset):
    before = rare_share(lopsided_dataset)
    balanced, report = balance_dataset(lopsided_dataset, SPEC, BalanceConfig(clusters=4, power=0.0, min_cell=20))
    after = rare_share(balanced)
    assert before == pytest.approx(0.25, abs=0.03)
    # The rare demo's ground forms its own clusters: balanced over cluster pairs, it gets about half.
    assert 0.4 <= after <= 0.65, (before, after)
    assert balanced.triplets.size == lopsided_dataset.triplets.size
    assert np.sum(report["pairs_after"]) == balanced.triplets.size


def test_no_balancing_is_the_identity_and_bad_settings_raise(lopsided_dataset):
    same, report = balance_dataset(lopsided_dataset, SPEC, BalanceConfig(clusters=0))
    assert same is lopsided_dataset and report == {}
    with pytest.raises(ConfigError, match="power"):
        balance_dataset(lopsided_dataset, SPEC, BalanceConfig(clusters=4, power=2.0))


def test_replay_mix_gives_the_replayed_demos_their_share(lopsided_dataset):
    from vrlpap_jax.training import replay_mix

    # The first demo is "new", the other three are replayed old demos: 30 % replay asked for.
    mixed = replay_mix(lopsided_dataset, 1, 0.3, seed=0)
    new_share = float(np.mean(mixed.frame_demo[mixed.triplets.frame_a] == 0))
    assert new_share == pytest.approx(0.7, abs=0.02)
    assert mixed.triplets.size == lopsided_dataset.triplets.size
    with pytest.raises(ConfigError, match="replay_share"):
        replay_mix(lopsided_dataset, 1, 1.0, seed=0)


def test_embedding_rows_weigh_each_cluster_pair_and_keep_each_groups_share():
    """Against exact shares: three separated clusters, pair (0, 1) of 900 triplets and (0, 2) of 100.
    Power 0 draws both pairs equally, power 1 as they come; replayed triplets keep their 30 %."""
    rng = np.random.default_rng(6)
    centres = np.eye(3) * 10.0
    avoided_cluster = np.r_[np.ones(900, int), np.full(100, 2)]
    phi_driven = centres[0] + rng.normal(0, 0.3, (1000, 3))
    phi_avoided = centres[avoided_cluster] + rng.normal(0, 0.3, (1000, 3))
    replayed = (rng.random(1000) < 0.3).astype(int)
    for power, rare in [(0.0, 0.5), (1.0, 0.1)]:
        config = BalanceConfig(embedding_clusters=3, power=power, min_cell=10)
        rows = embedding_rows(phi_driven, phi_avoided, replayed, 40_000, config, np.random.default_rng(0))
        assert np.mean(avoided_cluster[rows] == 2) == pytest.approx(rare, abs=0.01)
        assert np.mean(replayed[rows]) == pytest.approx(replayed.mean(), abs=0.01)


def test_the_cost_phase_balanced_in_an_embedding_lifts_the_rare_ground(lopsided_dataset):
    """Training's hook (`embedding_balanced_rows`), with colour statistics standing in for f_vis: the
    rare demo's ground forms clusters of its own and gets more than its natural quarter of the
    triplets (a third to a half over k-means seeds: the common ground splits into more cells); the
    replayed demo (the first) keeps its share."""
    from vrlpap_jax.training import device_data, embedding_balanced_rows, make_mesh

    t, demo = lopsided_dataset.triplets, lopsided_dataset.frame_demo[lopsided_dataset.triplets.frame_a]
    data = device_data(lopsided_dataset, make_mesh())
    config = BalanceConfig(embedding_clusters=4, power=0.0, min_cell=20, embedding_sample=3000)

    def rows(replayed):
        return embedding_balanced_rows(lambda _, patches: patch_features(patches), {}, data, t, replayed, SPEC, config)

    new_only = rows(np.zeros(t.size, bool))
    assert new_only.shape == (t.size,) and len(np.unique(new_only)) <= 3000
    assert np.mean(demo == 3) == pytest.approx(0.25, abs=0.03)
    assert np.mean(demo[new_only] == 3) > 0.3
    replayed = demo == 0
    assert np.mean(replayed[rows(replayed)]) == pytest.approx(replayed.mean(), abs=0.02)
    with pytest.raises(ConfigError, match="embedding_clusters"):
        balance_dataset(lopsided_dataset, SPEC, BalanceConfig(embedding_clusters=1))


def test_balancing_a_subset_keeps_the_dataset_size(lopsided_dataset):
    balanced, report = balance_dataset(lopsided_dataset, SPEC, BalanceConfig(clusters=4, max_triplets=1000))
    assert balanced.triplets.size == lopsided_dataset.triplets.size
    assert report["distinct_after"] <= 1000 and np.sum(report["pairs_before"]) == 1000


def assert_views_are_the_squares(views, dataset):
    """Never-driven views on the squares (classes 1 and 3, only ever avoided) and nowhere else."""
    x0, x1, y0, y1 = 1.6, 6.4, -1.2, 1.2  # square_world's square (demos start at the world origin)
    m = 0.25  # half a patch: a patch centred this far inside is all square
    xy = views.pose[:, :2]
    inside = (xy[:, 0] > x0 + m) & (xy[:, 0] < x1 - m) & (xy[:, 1] > y0 + m) & (xy[:, 1] < y1 - m)
    outside = (xy[:, 0] < x0 - m) | (xy[:, 0] > x1 + m) | (xy[:, 1] < y0 - m) | (xy[:, 1] > y1 + m)
    assert inside.mean() > 0.9 and not outside.any()
    return inside


def test_never_driven_clusters_give_the_avoided_squares_patches(lopsided_dataset):
    """Classes 1 and 3 (the squares) are only ever avoided: their avoided patches, and only theirs,
    become the never-driven views (label-free: from appearance clusters)."""
    config = BalanceConfig(clusters=4, power=0.5, min_cell=20, undriven_max_share=0.02)
    balanced, report = balance_dataset(lopsided_dataset, SPEC, config)
    views = balanced.undriven
    assert views.size > 0 and len(report["undriven_clusters"]) >= 1
    inside = assert_views_are_the_squares(views, lopsided_dataset)
    t = lopsided_dataset.triplets
    d = t.dissimilar_pose[:, :2]
    m = 0.25
    in_square = (d[:, 0] > 1.6 + m) & (d[:, 0] < 6.4 - m) & (d[:, 1] > -1.2 + m) & (d[:, 1] < 1.2 - m)
    assert inside.sum() > 0.8 * in_square.sum()  # most of the square's avoided patches are found
    off = balance_dataset(lopsided_dataset, SPEC, BalanceConfig(clusters=4, power=0.5, min_cell=20))[0]
    assert off.undriven.size == 0
    rule = BalanceConfig(clusters=4, power=0.5, min_cell=20, undriven_max_share=0.02, undriven_rule="embedding")
    assert balance_dataset(lopsided_dataset, SPEC, rule)[0].undriven.size == 0  # chosen while training instead
    with pytest.raises(ConfigError, match="undriven_rule"):
        balance_dataset(lopsided_dataset, SPEC, BalanceConfig(undriven_rule="labels"))


def test_neighbour_driven_share_matches_scipy_kdtree():
    rng = np.random.default_rng(5)
    pool, pool_group = rng.normal(size=(400, 3)), rng.integers(0, 4, 400)
    pool_driven = rng.random(400) < 0.4
    query, query_group = rng.normal(size=(60, 3)), rng.integers(0, 5, 60)
    k = 7
    ours = neighbour_driven_share(query, query_group, pool, pool_driven, pool_group, k, chunk=16)
    for q, g, share in zip(query, query_group, ours, strict=True):
        others = pool_group != g
        _, idx = scipy.spatial.cKDTree(pool[others]).query(q, k)
        assert share == pytest.approx(pool_driven[others][idx].mean())
    # A query whose group holds (almost) the whole pool has too few neighbours to judge: share 1.
    lonely = neighbour_driven_share(query[:3], np.zeros(3, int), pool, pool_driven, np.zeros(400, int), k)
    np.testing.assert_array_equal(lonely, 1.0)


def test_never_driven_in_an_embedding_gives_the_avoided_squares_patches(lopsided_dataset):
    """The "embedding" rule, with colour statistics standing in for f_vis: the squares' avoided
    patches have no driven neighbours in other demos, the driven ground has."""
    from vrlpap_jax.training import device_data, embedding_undriven_views, make_mesh

    config = BalanceConfig(undriven_rule="embedding", undriven_max_share=0.05, undriven_neighbours=10,
                           undriven_sample=3000)
    views = embedding_undriven_views(lambda _, patches: patch_features(patches), {},
                                     device_data(lopsided_dataset, make_mesh()), lopsided_dataset.triplets,
                                     lopsided_dataset.frame_demo, SPEC, config)
    assert views.size > 100
    assert_views_are_the_squares(views, lopsided_dataset)
