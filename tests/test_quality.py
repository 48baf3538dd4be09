"""Evaluation metrics against SciPy / brute force, plots, and a training run on the real photos."""

from pathlib import Path

import numpy as np
import pytest
from scipy.stats import kendalltau

from sim.eval import quality

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
PHOTOS = SHARED / "data" / "terrain_patches"
TAU_TOL = 1e-12


@pytest.mark.parametrize("seed", range(4))
def test_kendall_tau_matches_scipy_with_ties(seed):
    rng = np.random.default_rng(seed)
    x, y = rng.integers(0, 4, 12).astype(float), rng.integers(0, 5, 12).astype(float)
    assert abs(quality.kendall_tau(x, y) - kendalltau(x, y).statistic) < TAU_TOL
    assert quality.kendall_tau([1, 2, 3], [3, 2, 1]) == -1.0
    assert np.isnan(quality.kendall_tau([1, 1, 1], [1, 2, 3]))


def test_class_order_ranks_every_class_and_the_frequent_ones_apart():
    rng = np.random.default_rng(3)
    names = [f"c{i}" for i in range(8)]
    def table(values):
        return dict(zip(names, values, strict=True))
    learned, hidden = table(rng.normal(size=8)), table(rng.normal(size=8))
    patches = table([500, 20, 100, 99, 4000, 150, 0, 101])
    order = quality.class_order(learned, hidden, patches)
    big = ["c0", "c2", "c4", "c5", "c7"]
    assert order["frequent_classes"] == big
    for key, subset in (("kendall_tau", names), ("kendall_tau_frequent", big)):
        reference = kendalltau([learned[n] for n in subset], [hidden[n] for n in subset]).statistic
        assert abs(order[key] - reference) < TAU_TOL
    assert np.isnan(quality.class_order(learned, hidden, patches, min_patches=1000)["kendall_tau_frequent"])


@pytest.mark.parametrize("seed", range(4))
def test_order_changes_count_the_discordant_pairs_and_split_them_by_the_hidden_order(seed):
    rng = np.random.default_rng(seed)
    names = [f"c{i}" for i in range(7)]
    before, after, hidden = (dict(zip(names, rng.normal(size=7), strict=True)) for _ in range(3))
    changes = quality.order_changes(before, after, hidden)
    tau = kendalltau([before[n] for n in names], [after[n] for n in names]).statistic
    pairs = len(names) * (len(names) - 1) // 2
    assert len(changes["toward"]) + len(changes["away"]) == round(pairs * (1 - tau) / 2)
    for kind, agrees in (("toward", True), ("away", False)):
        for pair in changes[kind]:
            cheap, dear = pair.split(" < ")
            assert after[cheap] < after[dear] and before[cheap] > before[dear]
            assert (hidden[cheap] < hidden[dear]) == agrees
    assert quality.order_changes(before, hidden, hidden)["away"] == []  # learning the hidden order forgets nothing


def test_fine_tune_order_tells_a_correction_from_forgetting():
    hidden = {"pavers": 0.1, "concrete": 0.15, "brick": 0.25, "grass": 1.0, "novel": 3.0}
    before = {"pavers": 0.7, "concrete": 0.6, "brick": 2.0, "grass": 3.0, "novel": 0.5}
    corrected = {"pavers": 0.8, "concrete": 1.0, "brick": 1.9, "grass": 3.1, "novel": 2.5}
    order = quality.fine_tune_order(before, corrected, hidden, "novel")
    assert order["reordered"] == {"toward": ["pavers < concrete"], "away": []}
    assert order["tau_known_vs_before"] == pytest.approx(2 / 3)  # one of six known pairs reordered
    assert order["tau_known_vs_hidden_before"] == pytest.approx(2 / 3)
    assert order["tau_known_vs_hidden_after"] == 1.0
    assert order["novel_above_sidewalks"] and order["novel_over_dearest_sidewalk"] == pytest.approx(0.6)
    assert order["novel_over_grass"] == pytest.approx(-0.6)
    forgot = quality.fine_tune_order(before, corrected | {"brick": 3.5}, hidden, "novel")
    assert forgot["reordered"] == {"toward": ["pavers < concrete"], "away": ["grass < brick"]}
    assert not forgot["novel_above_sidewalks"]
    unseen = quality.fine_tune_order(before, {k: v for k, v in corrected.items() if k != "novel"}, hidden, "novel")
    assert np.isnan(unseen["novel_over_grass"]) and not unseen["novel_above_sidewalks"]  # the probe saw no gravel


def test_knn_accuracy_matches_a_brute_force_vote():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(c * 2.0, 1.0, (20, 3)) for c in range(3)])
    y = np.repeat(np.arange(3), 20)
    k = 5
    correct = 0
    for i in range(len(x)):
        d = np.linalg.norm(x - x[i], axis=1)
        d[i] = np.inf
        near = np.argsort(d, kind="stable")[:k]
        votes = np.bincount(y[near], minlength=3)
        winners = np.flatnonzero(votes == votes.max())
        pred = y[near[0]] if y[near[0]] in winners else winners[0]
        correct += pred == y[i]
    assert quality.knn_accuracy(x, y, k) == pytest.approx(correct / len(x))
    assert quality.knn_accuracy(np.repeat(np.eye(3), 5, axis=0), np.repeat(np.arange(3), 5), 3) == 1.0


def test_viewpoint_invariance_ratio():
    a = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    assert quality.viewpoint_invariance(a, a) == 0.0
    b = a + np.array([1.0, 0.0])
    ratio = quality.viewpoint_invariance(a, b, seed=0)
    assert 0.0 < ratio < 0.2


def test_class_costs_and_hybrid_between():
    costs = np.array([1.0, 3.0, 5.0, 7.0])
    per_class = quality.class_costs(costs, np.array([0, 0, 1, 1]))
    assert per_class == {0: 2.0, 1: 6.0}
    parts = np.array([[0, 1], [0, 1], [1, 0]])
    assert quality.hybrid_between(np.array([4.0, 7.0, 2.0]), parts, per_class) == pytest.approx(2 / 3)
    assert quality.hybrid_between(np.array([4.0, 6.5, 2.0]), parts, per_class, tolerance=0.5) == 1.0


def test_plots_are_written(tmp_path):
    rng = np.random.default_rng(0)
    emb = rng.normal(size=(30, 6))
    labels = np.repeat(np.arange(3), 10)
    p1 = quality.plot_embedding(emb, labels, tmp_path / "emb.png", ["a", "b", "c"])
    p2 = quality.plot_class_costs({0: 0.1, 1: 0.5, 2: 0.9}, {0: 0.0, 1: 1.0, 2: 2.0}, tmp_path / "cost.png",
                                  ["a", "b", "c"])
    for p in (p1, p2):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    np.testing.assert_allclose(np.abs(np.corrcoef(quality.pca_2d(emb).T)[0, 1]), 0.0, atol=1e-9)


@pytest.mark.slow
@pytest.mark.skipif(not PHOTOS.is_dir(), reason="real terrain photos (../shared/data/terrain_patches) absent")
def test_costs_learned_on_photo_textured_worlds_order_the_classes(tmp_path):
    """Worlds tiled with the real photos, one detour demo per class pair ordered by hidden costs."""
    import jax

    from vrlpap_jax.camera import jackal_calibration, scaled_calibration
    from vrlpap_jax.config import load_config
    from vrlpap_jax.inference import load_run, resize_patches
    from vrlpap_jax.io.images import read_image
    from vrlpap_jax.testing import PHOTO_CLASSES, photo_class_tiles, preference_demos
    from vrlpap_jax.training import train

    hidden = [0.0, 1.0, 2.0, 4.0, 3.0]  # pavers < concrete < brick < mulch < grass
    cal = scaled_calibration(jackal_calibration(), 0.125)
    demos, _ = preference_demos(cal, photo_class_tiles(PHOTOS), hidden, step_m=0.15, texel_m=0.01)
    config = load_config("tiny", ["train.vis_steps=300", "train.cost_steps=300", "train.batch_size=128",
                                  "train.learning_rate=0.003"])
    run = load_run(train(config, demos, tmp_path / "run").run_dir)
    cost = jax.jit(run.cost)
    learned = []
    for name in PHOTO_CLASSES:
        patches = resize_patches([read_image(p) for p in sorted((PHOTOS / name).glob("*.png"))], run.patch.size_px)
        learned.append(float(np.mean(np.asarray(cost(run.params, patches)))))
    tau = quality.kendall_tau(learned, hidden)
    print("per-class learned costs", dict(zip(PHOTO_CLASSES, learned, strict=True)), "tau", tau)
    assert tau >= 0.6
