"""Losses on hand-worked cases, a tiny training run, checkpoints and resume, sharding, the CLI."""

import dataclasses
import io
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vrlpap_jax.camera import jackal_calibration, scaled_calibration
from vrlpap_jax.checkpoint import CheckpointError, latest_step
from vrlpap_jax.cli import main
from vrlpap_jax.config import RobotConfig, config_from_dict, load_config
from vrlpap_jax.errors import ConfigError
from vrlpap_jax.inference import load_run
from vrlpap_jax.io.demo import write_demo
from vrlpap_jax.io.images import write_image
from vrlpap_jax.models import init_params, model_functions
from vrlpap_jax.site_map import median_filtered
from vrlpap_jax.testing import class_mean_costs, preference_demos, procedural_class_tiles
from vrlpap_jax.training import (
    UNDRIVEN_VIEWS_FILE,
    Progress,
    anchor_loss,
    batch_losses,
    cost_loss,
    cost_margins,
    l2_distance,
    margins_for_replay,
    separated,
    train,
    triplet_loss,
    undriven_loss,
)

REPO = Path(__file__).resolve().parents[1]
LOSS_TOL = 1e-6
RESUME_TOL = 1e-6  # resumed vs uninterrupted params: same steps, same batches, same maths
SHARD_TOL = 1e-5  # 4 devices vs 1: only the reduction order differs
BF16_LOSS_TOL = 0.1  # relative
OVERRIDES = ["train.vis_steps=100", "train.cost_steps=100", "train.steps_per_call=50",
             "train.checkpoint_every_steps=50", "train.learning_rate=0.003", "triplets.max_triples_per_demo=5000"]
COSTS = [0.0, 1.0, 2.0]  # hidden demonstrator costs of the three procedural classes
CAL = scaled_calibration(jackal_calibration(), 0.125)  # 160x90


# --------------------------------------------------------------------------- losses


def test_triplet_loss_hand_worked():
    a = jnp.array([[0.0, 0.0], [0.0, 0.0]])
    s = jnp.array([[3.0, 4.0], [0.0, 1.0]])  # |a - s| = 5, 1
    d = jnp.array([[0.0, 1.0], [6.0, 8.0]])  # |a - d| = 1, 10
    np.testing.assert_allclose(triplet_loss(a, s, d, 1.0), [5.0 - 1.0 + 1.0, 0.0], atol=LOSS_TOL)
    np.testing.assert_allclose(triplet_loss(a, s, d, 9.5), [13.5, 0.5], atol=LOSS_TOL)


def test_cost_loss_hand_worked_sums_both_pairs():
    c_a, c_s, c_d = jnp.array([1.0, 0.0, 3.0]), jnp.array([2.0, 0.0, 0.0]), jnp.array([2.5, 5.0, 1.0])
    # max(1 - 2.5 + 1, 0) + max(2 - 2.5 + 1, 0) = 0 + 0.5; 0 + 0; max(3 - 1 + 1) + max(0 - 1 + 1) = 3 + 0.
    np.testing.assert_allclose(cost_loss(c_a, c_s, c_d, 1.0), [0.5, 0.0, 3.0], atol=LOSS_TOL)


def test_undriven_loss_matches_a_loop_over_valid_pairs():
    rng = np.random.default_rng(0)
    c_d, c_u = rng.normal(size=7), rng.normal(size=5)
    ok_d, ok_u = (rng.random(7) > 0.3).astype(np.float32), (rng.random(5) > 0.3).astype(np.float32)
    pairs = [max(c_d[i] - c_u[j] + 0.5, 0.0) for i in range(7) for j in range(5) if ok_d[i] and ok_u[j]]
    got = undriven_loss(jnp.asarray(c_d), jnp.asarray(ok_d), jnp.asarray(c_u), jnp.asarray(ok_u), 0.5)
    np.testing.assert_allclose(got, np.mean(pairs), atol=LOSS_TOL)
    assert float(undriven_loss(jnp.zeros(3), jnp.ones(3), jnp.full(2, 2.0), jnp.ones(2), 1.0)) == 0.0


def test_anchor_loss_matches_a_loop_over_counted_patches():
    rng = np.random.default_rng(1)
    new, old = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    ok = rng.random((6, 3)) > 0.4
    want = np.mean([(new[i, j] - old[i, j]) ** 2 for i in range(6) for j in range(3) if ok[i, j]])
    np.testing.assert_allclose(anchor_loss(jnp.asarray(new), jnp.asarray(old), jnp.asarray(ok)), want, atol=LOSS_TOL)
    assert float(anchor_loss(jnp.ones(4), jnp.zeros(4), jnp.zeros(4, bool))) == 0.0


def test_separated_matches_a_numpy_median_over_valid_triplets():
    rng = np.random.default_rng(2)
    phi = rng.normal(size=(9, 3, 4)).astype(np.float32)
    mask = (rng.random(9) > 0.3).astype(np.float32)
    d_as = np.linalg.norm(phi[:, 0] - phi[:, 1], axis=-1)
    d_ad = np.linalg.norm(phi[:, 0] - phi[:, 2], axis=-1)
    for factor in (0.5, 1.0, 2.0):
        want = d_ad > factor * np.median(d_as[mask > 0])
        np.testing.assert_array_equal(np.asarray(separated(jnp.asarray(phi), jnp.asarray(mask), factor)), want)


def random_batch(config):
    """Model functions, initial params and a batch of 8 random 16 px triplets with full validity."""
    fns = model_functions(16, config.model)
    params = init_params(jax.random.key(0), 16, config.model)
    patches = jnp.asarray(np.random.default_rng(0).integers(0, 256, (8, 3, 16, 16, 3), dtype=np.uint8))
    return fns, params, patches, jnp.ones((8, 3))


def test_the_cost_loss_ranks_only_separated_triplets(setup):
    config = setup[3]
    fns, params, patches, validity = random_batch(config)
    phi = fns.embed(params, patches.reshape(24, 16, 16, 3)).reshape(8, 3, -1)
    costs = fns.cost_of_embedding(params, phi.reshape(24, -1)).reshape(8, 3)
    keep = np.asarray(separated(phi, jnp.ones(8), 1.0)) > 0
    assert 0 < keep.sum() < 8
    l_c = np.asarray(cost_loss(costs[:, 0], costs[:, 1], costs[:, 2], config.train.margin_cost))
    _, metrics = batch_losses(fns, params, patches, validity, "cost",
                              dataclasses.replace(config.train, cost_min_separation=1.0), 0.85)
    np.testing.assert_allclose(metrics["loss_cost"], l_c[keep].mean(), rtol=1e-5)
    np.testing.assert_allclose(metrics["cost_ranked_fraction"], keep.mean(), atol=LOSS_TOL)


def test_a_fine_tune_ranks_its_new_demos_with_their_own_margin(setup):
    config = setup[3]
    train_config = dataclasses.replace(config.train, new_margin_cost=3.0)
    replayed = jnp.array([True, False, True, False, False, True, False, True])
    indices = jnp.arange(8)
    np.testing.assert_allclose(cost_margins(train_config, replayed, indices), np.where(replayed, 1.0, 3.0))
    # No replayed demo (a first training or a fine-tune without replay): every triplet keeps margin_cost.
    for nothing_replayed in (None, np.zeros(8, bool)):
        assert margins_for_replay(train_config, nothing_replayed).new_margin_cost == 0.0
    assert margins_for_replay(train_config, np.asarray(replayed)) is train_config
    assert cost_margins(config.train, replayed, indices) == config.train.margin_cost

    fns, params, patches, validity = random_batch(config)
    phi = fns.embed(params, patches.reshape(24, 16, 16, 3)).reshape(8, 3, -1)
    costs = fns.cost_of_embedding(params, phi.reshape(24, -1)).reshape(8, 3)
    margins = cost_margins(train_config, replayed, indices)
    _, metrics = batch_losses(fns, params, patches, validity, "cost", train_config, 0.85, cost_margin=margins)
    by_hand = cost_loss(costs[:, 0], costs[:, 1], costs[:, 2], np.where(replayed, 1.0, 3.0))
    np.testing.assert_allclose(metrics["loss_cost"], np.mean(by_hand), rtol=1e-5)
    assert np.mean(by_hand) > np.mean(cost_loss(costs[:, 0], costs[:, 1], costs[:, 2], 1.0)) + 1.0


def largest_change(a, b) -> float:
    """The largest absolute difference between two pytrees of one structure."""
    return max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


@pytest.mark.parametrize("route_gradients", [True, False])
def test_the_joint_phase_sends_route_gradients_to_f_vis_only_when_asked(setup, route_gradients):
    config = dataclasses.replace(setup[3].train, route_weight=1.0, joint_route_gradients=route_gradients)
    fns, params, patches, validity = random_batch(setup[3])
    rng = np.random.default_rng(3)
    routes = (jnp.asarray(rng.integers(0, 256, (4, 2, 3, 16, 16, 3), dtype=np.uint8)), jnp.ones((4, 2, 3), bool),
              jnp.full((4, 2), 5.0), jnp.ones(4))

    def grads(route_batch):
        def loss(p):
            return batch_losses(fns, p, patches, validity, "joint", config, 0.85, route_batch)[0]
        return jax.grad(loss)(params)

    alone, with_routes = grads(None), grads(routes)
    assert largest_change(alone["cost"], with_routes["cost"]) > 1e-4  # L_r trains J_c either way
    if route_gradients:
        assert largest_change(alone["vis"], with_routes["vis"]) > 1e-4
    else:  # the route views' embeddings are held fixed: f_vis learns from the triplets alone
        assert largest_change(alone["vis"], with_routes["vis"]) == 0.0


def test_l2_gradient_is_finite_at_zero_distance():
    g = jax.grad(lambda x: jnp.sum(triplet_loss(x, x, x + 1.0, 2.0)))(jnp.zeros((3, 6)))
    assert np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_allclose(l2_distance(jnp.zeros(2), jnp.array([3.0, 4.0])), 5.0, atol=LOSS_TOL)


# --------------------------------------------------------------------------- a tiny run


@pytest.fixture(scope="module")
def setup():
    cal = scaled_calibration(jackal_calibration(), 0.125)  # 160x90
    demos, worlds = preference_demos(cal, procedural_class_tiles(3), COSTS, pairs=[(0, 1), (1, 2), (0, 2)],
                                     step_m=0.2)
    return cal, demos, worlds, load_config("tiny", OVERRIDES)


@pytest.fixture(scope="module")
def run(setup, tmp_path_factory):
    _, demos, _, config = setup
    out = tmp_path_factory.mktemp("runs") / "full"
    return train(config, demos, out)


def test_run_directory_holds_config_metrics_and_checkpoints(run, setup):
    config = setup[3]
    doc = json.loads((run.run_dir / "config.json").read_text())
    assert config_from_dict(RobotConfig, doc["config"]) == config
    info = json.loads((run.run_dir / "run.json").read_text())
    assert info["num_triplets"] > 0 and [m["kept"] for m in info["mining"]] == [True] * 3
    lines = [json.loads(x) for x in (run.run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [50, 100, 150, 200]
    assert [x["phase"] for x in lines] == ["vis", "vis", "cost", "cost"]
    assert sorted(int(p.name) for p in (run.run_dir / "checkpoints").iterdir() if p.name.isdigit())[-1] == 200
    assert run.step == 200


def test_training_learns_the_demonstrated_preferences(run, setup):
    cal, _, worlds, config = setup
    first, last = run.metrics[0], run.metrics[-1]
    assert last["loss_vis"] < first["loss_vis"]
    assert last["cost_order"] > 0.8
    means = class_mean_costs(load_run(run.run_dir), worlds, cal, config.tiles.patch)
    assert means[0] < means[2] and means[1] < means[2]


def test_augmented_patches_reach_the_step_and_it_still_learns_the_preferences(run, setup, tmp_path):
    cal, demos, worlds, config = setup
    augmented = dataclasses.replace(config, train=dataclasses.replace(
        config.train, augment_symmetries=True, augment_brightness=0.2))
    out = train(augmented, demos, tmp_path / "augmented")
    assert out.metrics[0]["loss_vis"] != run.metrics[0]["loss_vis"]  # the same draws, other pixels
    means = class_mean_costs(load_run(out.run_dir), worlds, cal, config.tiles.patch)
    assert means[0] < means[2] and means[1] < means[2]


def test_resume_after_interruption_gives_the_uninterrupted_result(run, setup, tmp_path):
    _, demos, _, config = setup
    out = tmp_path / "interrupted"
    part = train(config, demos, out, stop_after_steps=100)
    assert part.step == 100
    with pytest.raises(Exception, match="--resume"):
        train(config, demos, out)
    resumed = train(config, demos, out, resume=True)
    assert resumed.step == 200 and [m["step"] for m in resumed.metrics] == [150, 200]
    for a, b in zip(jax.tree.leaves(resumed.params), jax.tree.leaves(run.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=RESUME_TOL)


def test_a_cost_phase_balanced_in_f_vis_resumes_to_the_same_result(run, setup, tmp_path):
    """`train.balance.embedding_clusters` redraws the cost phase's triplets from clusters of the trained
    f_vis: J_c learns from other batches than without it, and a run resumed inside the cost phase
    draws the same ones again."""
    demos = setup[1]
    config = load_config("tiny", [*OVERRIDES, "train.balance.embedding_clusters=4",
                                  "train.balance.embedding_sample=2000"])
    whole = train(config, demos, tmp_path / "whole")
    assert largest_change(whole.params["cost"], run.params["cost"]) > 1e-3
    assert largest_change(whole.params["vis"], run.params["vis"]) < RESUME_TOL  # f_vis: untouched
    train(config, demos, tmp_path / "resumed", stop_after_steps=150)
    resumed = train(config, demos, tmp_path / "resumed", resume=True)
    for a, b in zip(jax.tree.leaves(resumed.params), jax.tree.leaves(whole.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=RESUME_TOL)


def test_ctrl_c_saves_the_newest_state_and_resume_continues(run, setup, tmp_path, monkeypatch):
    _, demos, _, config = setup
    out = tmp_path / "ctrl_c"

    def interrupt(self, step, phase, metrics, rate):
        if step == 150:  # after the call, before its regular checkpoint
            raise KeyboardInterrupt

    monkeypatch.setattr(Progress, "update", interrupt)
    with pytest.raises(KeyboardInterrupt):
        train(config, demos, out)
    assert latest_step(out) == 150
    monkeypatch.undo()
    resumed = train(config, demos, out, resume=True)
    for a, b in zip(jax.tree.leaves(resumed.params), jax.tree.leaves(run.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=RESUME_TOL)


def test_load_run_and_fine_tune_init(run, setup, tmp_path):
    _, demos, _, config = setup
    loaded = load_run(run.run_dir)
    assert loaded.step == 200 and loaded.patch == config.tiles.patch
    for a, b in zip(jax.tree.leaves(loaded.params), jax.tree.leaves(run.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    fine = train(config, demos[:1], tmp_path / "fine", init_run=run.run_dir, stop_after_steps=0)
    for a, b in zip(jax.tree.leaves(fine.params), jax.tree.leaves(run.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _fine_tune(old_demos, run, tmp_path, name, anchor_weight, phases=("train.vis_steps=50", "train.cost_steps=100"),
               **kw):
    """Fine-tunes `run` on a demo that contradicts it (class 1 driven, class 0 avoided), old demos replayed."""
    new_demos, _ = preference_demos(CAL, procedural_class_tiles(3), [1.0, 0.0, 2.0], pairs=[(1, 0)], step_m=0.2,
                                    seed=7)
    tune = load_config("tiny", [*OVERRIDES, *phases, f"train.anchor_weight={anchor_weight}", "train.progress=false"])
    return train(tune, new_demos, tmp_path / name, init_run=kw.pop("init_run", run.run_dir),
                 replay_demos=old_demos, **kw)


def test_an_anchored_fine_tune_keeps_the_costs_the_replayed_ground_had(run, setup, tmp_path):
    """L_a holds the cost of replayed ground where the init run had it: against the same fine-tune
    without it, every class moves less (less than half on average); its loss is logged when it is on."""
    _, demos, worlds, config = setup
    before = class_mean_costs(load_run(run.run_dir), worlds, CAL, config.tiles.patch)
    moved = {}
    for w in (0.0, 10.0):
        result = _fine_tune(demos, run, tmp_path, f"w{w:g}", w)
        after = class_mean_costs(load_run(result.run_dir), worlds, CAL, config.tiles.patch)
        moved[w] = np.abs(np.subtract(list(after.values()), list(before.values())))
        assert ("loss_anchor" in result.metrics[0]) == (w > 0)
    assert np.all(moved[10.0] < moved[0.0]), moved
    assert np.mean(moved[10.0]) < 0.5 * np.mean(moved[0.0]), moved


def test_an_anchored_joint_phase_moves_f_vis_under_the_anchor(run, setup, tmp_path):
    """The main job's fine-tune ends with a joint phase (eval.adapt_joint_steps). With no f_vis phase
    before it, only the joint phase can move f_vis: it does, and L_a is in that phase's loss."""
    result = _fine_tune(setup[1], run, tmp_path, "joint", 10.0,
                        phases=("train.vis_steps=0", "train.cost_steps=50", "train.joint_steps=50"))
    phases = [m["phase"] for m in result.metrics]
    assert phases == ["cost", "joint"], phases
    assert all("loss_anchor" in m for m in result.metrics)
    moved = largest_change(result.params["vis"], run.params["vis"])
    assert moved > 1e-4, moved


def test_a_resumed_anchored_fine_tune_anchors_to_the_run_it_started_from(run, setup, tmp_path):
    demos = setup[1]
    whole = _fine_tune(demos, run, tmp_path, "whole", 10.0)
    _fine_tune(demos, run, tmp_path, "parts", 10.0, stop_after_steps=100)
    resumed = _fine_tune(demos, run, tmp_path, "parts", 10.0, init_run=None, resume=True)
    for a, b in zip(jax.tree.leaves(resumed.params), jax.tree.leaves(whole.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=RESUME_TOL)
    with pytest.raises(ConfigError, match="--init"):
        _fine_tune(demos, run, tmp_path, "no_init", 10.0, init_run=None)


def test_checkpoint_of_another_architecture_is_a_clear_error(run, setup, tmp_path):
    demos = setup[1]
    other = load_config("tiny", [*OVERRIDES, "model.dense_features=[24, 24]"])
    with pytest.raises(CheckpointError, match="another architecture.*dense_features"):
        train(other, demos[:1], run.run_dir, resume=True)
    with pytest.raises(CheckpointError, match="another architecture"):
        train(other, demos[:1], tmp_path / "x", init_run=run.run_dir)
    with pytest.raises(CheckpointError, match="not a training run"):
        load_run(tmp_path)


def test_bfloat16_loss_is_close_to_float32(setup):
    config = setup[3]
    fns, params, patches, validity = random_batch(config)
    full, _ = batch_losses(fns, params, patches, validity, "joint", config.train, 0.85)
    half, _ = batch_losses(fns, params, patches, validity, "joint",
                           dataclasses.replace(config.train, compute_dtype="bfloat16"), 0.85)
    assert abs(float(half) - float(full)) <= BF16_LOSS_TOL * abs(float(full))


def test_progress_line_shows_steps_rate_and_eta():
    stream = io.StringIO()
    progress = Progress(200, 64, True, stream)
    progress.update(50, "vis", {"loss": 0.5}, 1234.0)
    progress.update(100, "vis", {"loss": 0.25}, 1234.0)
    text = stream.getvalue()
    assert "step     100/200" in text and "1,234 triplets/s" in text and "ETA" in text and "0.2500" in text


# --------------------------------------------------------------------------- CLI


def test_cli_train_and_cost(setup, run, tmp_path):
    cal, demos, _, _ = setup
    root = tmp_path / "demos"
    for d in demos:
        write_demo(root / d.name, d.frames_rgb, d.timestamps_s, d.odom_poses, cal)
    out = tmp_path / "cli_run"
    sets = [a for o in OVERRIDES for a in ("--set", o)]
    assert main(["train", "--demos", str(root), "--out", str(out), "--config", "tiny", *sets]) == 0
    assert main(["train", "--demos", str(root), "--out", str(out), "--config", "tiny", *sets]) == 2  # exists
    assert main(["train", "--demos", str(tmp_path / "nope"), "--out", str(tmp_path / "r2")]) == 2
    images = tmp_path / "photos"
    rng = np.random.default_rng(0)
    for i in range(3):
        write_image(images / f"p{i}.png", rng.integers(0, 256, (40 + i, 50, 3), dtype=np.uint8))
    (images / "notes.txt").write_text("not an image")
    costs_path = tmp_path / "costs.json"
    assert main(["cost", "--run", str(out), "--images", str(images), "--out", str(costs_path)]) == 0
    costs = json.loads(costs_path.read_text())
    assert sorted(costs) == ["p0.png", "p1.png", "p2.png"] and all(v >= 0 for v in costs.values())
    assert main(["cost", "--run", str(tmp_path), "--images", str(images), "--out", str(costs_path)]) == 2
    check_site_cost(load_run(out), out, tmp_path, rng)


def check_site_cost(run, run_dir: Path, tmp_path: Path, rng: np.random.Generator) -> None:
    """`vrlpap site-cost` on a north-up photo at the patch's resolution, cells one patch wide: each
    cell's cost is the model's cost of that cell's pixels cut by hand (rows to +x, columns to +y, as
    `project_patch` lays out a patch), NaN where the patch leaves the photo; export-costmap reads it."""
    n = run.patch.size_px
    north_up = rng.integers(0, 256, (3 * n + 5, 4 * n + 3, 3), dtype=np.uint8)
    photo = tmp_path / "site.png"
    write_image(photo, north_up)
    out = tmp_path / "site.npy"
    argv = ["site-cost", "--run", str(run_dir), "--image", str(photo), "--resolution", str(run.patch.resolution_m),
            "--origin", "2", "-1", "--cell", str(run.patch.size_m), "--out", str(out)]
    assert main(argv) == 0
    cost = np.load(out)
    assert cost.shape == (3, 4)
    y_up = north_up[::-1]
    cells = [(r, c) for r in range(3) for c in range(4)]
    by_hand = np.stack([np.rot90(y_up[r * n:(r + 1) * n, c * n:(c + 1) * n], 2).transpose(1, 0, 2)
                        for r, c in cells])
    expected = np.asarray(jax.jit(run.cost)(run.params, jnp.asarray(by_hand)))
    np.testing.assert_allclose([cost[r, c] for r, c in cells], expected, rtol=1e-4, atol=1e-5)
    assert main(argv) == 2  # exists
    filtered = tmp_path / "site_median.npy"
    assert main([*argv[:-1], str(filtered), "--median", "3"]) == 0
    known = np.isfinite(cost)
    np.testing.assert_allclose(np.load(filtered)[known], median_filtered(np.nan_to_num(cost), known, 3)[known],
                               rtol=1e-6)
    assert main([*argv[:-1], str(tmp_path / "even.npy"), "--median", "2"]) == 2
    assert main(["export-costmap", str(out), "--resolution", str(run.patch.size_m), "--out",
                 str(tmp_path / "nav2")]) == 0
    tiny = tmp_path / "tiny.png"
    write_image(tiny, north_up[: n // 2])
    assert main([*argv[:4], str(tiny), *argv[5:-1], str(tmp_path / "none.npy")]) == 2  # no patch fits
    assert not (tmp_path / "none.npy").exists()


# --------------------------------------------------------------------------- sharding

SHARDED_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    from vrlpap_jax.camera import jackal_calibration, scaled_calibration
    from vrlpap_jax.config import load_config
    from vrlpap_jax.testing import preference_demos, procedural_class_tiles
    from vrlpap_jax.models import init_params, model_functions
    from vrlpap_jax.training import device_data, make_mesh, make_optimizer, make_state, make_train_call
    from vrlpap_jax.training import replicate, trainable_part
    from vrlpap_jax.triplets import build_dataset
    assert jax.device_count() == 4
    config = load_config("tiny", ["train.batch_size=16"])
    cal = scaled_calibration(jackal_calibration(), 0.125)
    demos, _ = preference_demos(cal, procedural_class_tiles(2), [0.0, 1.0], step_m=0.4)
    dataset = build_dataset(demos, config.tiles.patch, config.triplets)
    spec, fns = config.tiles.patch, model_functions(16, config.model)
    out = {}
    for n in (1, 4):
        mesh = make_mesh(jax.devices()[:n])
        params = init_params(jax.random.key(0), 16, config.model)
        opt = make_optimizer(config.train, 100)
        state = make_state(0, replicate(params, mesh), replicate(opt.init(trainable_part(params, "joint")), mesh),
                           jax.random.key(1), mesh)
        call = make_train_call(fns, spec, config.train, "joint", opt, mesh, 2)
        state, metrics = call(state, device_data(dataset, mesh))
        out[n] = {"loss": float(metrics["loss"]), "params": [np.asarray(x).ravel()[:8].tolist()
                                                             for x in jax.tree.leaves(state.params)]}
    json.dump(out, sys.stdout)
""")


def test_sharded_training_on_4_devices_matches_1_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SHARDED_SCRIPT], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["1"]["loss"] > 0
    np.testing.assert_allclose(out["4"]["loss"], out["1"]["loss"], rtol=SHARD_TOL)
    for a, b in zip(out["4"]["params"], out["1"]["params"], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("rule", ["clusters", "embedding"])
def test_the_undriven_loss_alone_puts_never_driven_ground_above_driven_ground(tmp_path, rule):
    """Class 2 is only ever the avoided square: found by either rule (appearance clusters before
    training, neighbours in f_vis after its phase) and ranked by L_u alone (no L_c, no route pairs),
    it costs more than both classes that demos drive on."""
    demos, worlds = preference_demos(CAL, procedural_class_tiles(3), [0.0, 1.0, 2.0], step_m=0.2)
    config = load_config("tiny", ["train.balance.clusters=4", "train.balance.min_cell=20",
                                  f"train.balance.undriven_rule={rule}", "train.balance.undriven_sample=4000",
                                  "train.balance.undriven_max_share=0.02", "train.undriven_weight=1.0",
                                  "train.local_cost_weight=0", "train.vis_steps=100", "train.cost_steps=200",
                                  "train.learning_rate=0.003", "train.progress=false"])
    result = train(config, demos, tmp_path / "run")
    cost_phase = [m for m in result.metrics if m["phase"] == "cost"]
    assert cost_phase[-1]["loss_undriven"] < 0.5 * cost_phase[0]["loss_undriven"]
    mean = class_mean_costs(load_run(tmp_path / "run"), worlds, CAL, config.tiles.patch)
    assert mean[2] > max(mean[0], mean[1]), mean
    assert (tmp_path / "run" / UNDRIVEN_VIEWS_FILE).exists() == (rule == "embedding")
