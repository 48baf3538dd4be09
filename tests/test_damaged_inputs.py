"""Damaged files are named, unusable settings are refused: checkpoints, run records, demos,
calibration files, bags, cameras that see no ground, and the config rules themselves."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from fake_bag import write_drive_bag

from sim.config import load_experiment_config
from vrlpap_jax.calibration import load_calibration, save_calibration
from vrlpap_jax.camera import base_from_camera_mounting, jackal_calibration, scaled_calibration
from vrlpap_jax.checkpoint import CheckpointError
from vrlpap_jax.cli import main
from vrlpap_jax.config import load_config
from vrlpap_jax.errors import CalibrationError, ConfigError, DemoFormatError, VrlpapError
from vrlpap_jax.inference import load_run
from vrlpap_jax.interrupt import remove_stale
from vrlpap_jax.io.atomic import atomic_directory
from vrlpap_jax.io.demo import load_demo, write_demo
from vrlpap_jax.io.images import write_image
from vrlpap_jax.validate import validate_config

REPO = Path(__file__).resolve().parents[1]
RESUME_TOL = 1e-6  # as tests/test_training.py: a resumed run repeats the same steps with the same batches
CAL = scaled_calibration(jackal_calibration(), 0.125)  # 160x90


def one_line_error(argv, capsys) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


# --------------------------------------------------------------------------- config rules


def test_config_errors_name_the_field_the_value_and_the_range():
    cases = {"train.batch_size=-5": "config field train.batch_size = -5: expected an integer >= 1",
             "train.keep_checkpoints=0": "config field train.keep_checkpoints = 0: expected an integer >= 1",
             "train.learning_rate=-0.1": "config field train.learning_rate = -0.1: expected a number > 0",
             "train.steps_per_call=0": "config field train.steps_per_call = 0: expected an integer >= 1",
             "train.vis_steps=-3": "config field train.vis_steps = -3: expected an integer >= 0",
             "tiles.patch.size_px=0": "config field tiles.patch.size_px = 0: expected an integer >= 1",
             "planner.discount=1.5": "config field planner.discount = 1.5: expected a number in (0, 1]",
             "planner.turn_beyond_rad=0.4": "config field planner.turn_beyond_rad = 0.4: expected a number >= "
                                            "turn_within_rad (3.14159)",
             "sim.physics_hz=105": "config field sim.physics_hz = 105: expected a whole multiple of camera_hz (10)",
             "tiles.x_range_m=[3.0, 1.0]": "config field tiles.x_range_m = [3.0, 1.0]: expected a pair [low, high]",
             "seed=-1": "config field seed = -1: expected an integer >= 0 (a random seed)",
             "planner.weight_progress=.inf": "config field planner.weight_progress = inf: expected a finite number"}
    for override, message in cases.items():
        with pytest.raises(ConfigError) as info:
            load_experiment_config("tiny", [override])  # robot sections and the world side's
        assert str(info.value).startswith(message) and "\n" not in str(info.value), (override, str(info.value))


def test_every_shipped_config_passes_its_own_rules():
    for name in ("tiny", "default", "full"):
        validate_config(load_config(name))
        validate_config(load_experiment_config(name))


def test_a_model_that_does_not_fit_the_patch_is_refused_before_training(tmp_path):
    from vrlpap_jax.training import train

    config = load_config("tiny", ["tiles.patch.size_px=8"])  # two 5x5 VALID conv blocks need >= 16 px
    with pytest.raises(ConfigError, match=r"tiles.patch.size_px = 8: too small for model.conv_features"):
        train(config, [], tmp_path / "run")
    assert not (tmp_path / "run").exists()


# --------------------------------------------------------------------------- checkpoints


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from vrlpap_jax.testing import preference_demos, procedural_class_tiles
    from vrlpap_jax.training import train

    demos, _ = preference_demos(CAL, procedural_class_tiles(3), [0.0, 1.0, 2.0], pairs=[(0, 1), (1, 2)], step_m=0.2)
    config = load_config("tiny", ["train.vis_steps=4", "train.cost_steps=4", "train.steps_per_call=2",
                                  "train.checkpoint_every_steps=2", "train.keep_checkpoints=5", "train.batch_size=16",
                                  "triplets.max_triples_per_demo=500"])
    root = tmp_path_factory.mktemp("ckpt")
    result = train(config, demos, root / "run")
    return config, demos, result


def _copy(run, tmp_path) -> Path:
    return Path(shutil.copytree(run.run_dir, tmp_path / "run"))


def _damage_newest(run_dir: Path) -> Path:
    newest = run_dir / "checkpoints" / "8"
    for f in (newest / "params").rglob("d/*"):
        if f.is_file():
            f.write_bytes(f.read_bytes()[:10])
    return newest


def test_a_damaged_newest_checkpoint_is_named_and_refused_for_use(tiny_run, tmp_path):
    run = _copy(tiny_run[2], tmp_path)
    newest = _damage_newest(run)
    with pytest.raises(CheckpointError) as info:
        load_run(run)
    message = str(info.value)
    assert str(newest) in message and "damaged" in message and "refusing the older checkpoint 6" in message
    assert "\n" not in message and "TensorStore" not in message


def test_a_deleted_newest_checkpoint_is_refused_because_the_run_records_it(tiny_run, tmp_path):
    run = _copy(tiny_run[2], tmp_path)
    shutil.rmtree(run / "checkpoints" / "8")
    with pytest.raises(CheckpointError, match=r"checkpoints/8: missing, but .*saved_checkpoints.json records it"):
        load_run(run)


def test_a_run_without_a_record_falls_back_and_says_which_checkpoint(tiny_run, tmp_path, capsys):
    run = _copy(tiny_run[2], tmp_path)
    (run / "saved_checkpoints.json").unlink()  # as runs made before the record existed
    _damage_newest(run)
    assert load_run(run).step == 6
    assert "using the older checkpoint 6 instead" in capsys.readouterr().err


def test_a_truncated_run_json_is_named(tiny_run, tmp_path, capsys):
    run = _copy(tiny_run[2], tmp_path)
    (run / "run.json").write_text((run / "run.json").read_text()[:40])
    images = tmp_path / "photos"
    write_image(images / "a.png", np.zeros((20, 20, 3), np.uint8))
    err = one_line_error(["cost", "--run", str(run), "--images", str(images), "--out", str(tmp_path / "c.json")],
                         capsys)
    assert "run.json: damaged" in err and not (tmp_path / "c.json").exists()


def test_resume_over_a_damaged_newest_checkpoint_repeats_its_steps(tiny_run, tmp_path, capsys):
    from vrlpap_jax.training import train

    config, demos, full = tiny_run
    run = _copy(full, tmp_path)
    _damage_newest(run)
    resumed = train(config, demos, run, resume=True)
    err = capsys.readouterr().err
    assert "using the older checkpoint 6 instead" in err and "moved the damaged checkpoint 8" in err
    assert resumed.step == 8 and (run / "damaged-checkpoints" / "8").is_dir()
    for a, b in zip(jax.tree.leaves(resumed.params), jax.tree.leaves(full.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=RESUME_TOL)
    assert load_run(run).step == 8


def test_an_interrupted_train_says_what_it_saved_and_how_to_resume(tiny_run, tmp_path):
    import argparse

    from vrlpap_jax.commands.train import interrupted_message

    run = _copy(tiny_run[2], tmp_path)
    args = argparse.Namespace(out=run, demos=[tmp_path / "demos"], config="tiny", overrides=["train.vis_steps=4"],
                              init=None)
    message = interrupted_message(args)
    assert message == (f"interrupted: {run} holds checkpoint 8; continue with: vrlpap train --demos "
                       f"{tmp_path / 'demos'} --out {run} --config tiny --set=train.vis_steps=4 --resume")
    args.out = tmp_path / "empty"
    assert "nothing to resume" in interrupted_message(args)


def test_resume_with_other_demos_is_refused(tiny_run, tmp_path):
    from vrlpap_jax.training import train

    config, demos, full = tiny_run
    run = _copy(full, tmp_path)
    with pytest.raises(VrlpapError, match="--resume with other demos than the run was trained on"):
        train(config, demos[:1], run, resume=True)


# --------------------------------------------------------------------------- demos


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    n = 4
    frames = np.random.default_rng(0).integers(0, 255, (n, CAL.height, CAL.width, 3), dtype=np.uint8)
    ts = np.arange(n) * 0.1
    return write_demo(tmp_path_factory.mktemp("demo") / "d", frames, ts, np.stack([ts, 0 * ts, 0 * ts], 1), CAL)


def _truncate(name, size):
    def damage(path):
        f = path / name
        f.write_bytes(f.read_bytes()[:size])
    return damage


def _edit_meta(**fields):
    def damage(path):
        doc = json.loads((path / "demo.json").read_text())
        doc.update(fields)
        (path / "demo.json").write_text(json.dumps(doc))
    return damage


DEMO_DAMAGE = {
    "truncated poses": (_truncate("poses.npz", 100), "poses.npz: damaged or not an .npz archive"),
    "empty poses": (_truncate("poses.npz", 0), "poses.npz: damaged or not an .npz archive"),
    "truncated demo.json": (_truncate("demo.json", 20), "demo.json: not valid JSON"),
    "demo.json a list": (lambda p: (p / "demo.json").write_text("[1]"), "demo.json: expected a JSON object"),
    "num_frames a word": (_edit_meta(num_frames="x"), "demo.json: field num_frames must be an integer"),
    "image_size wrong": (_edit_meta(image_size=[160]), "demo.json: field image_size must be [width, height]"),
    "frame_pattern fixed": (_edit_meta(frame_pattern="frames/a.png"), "demo.json: field frame_pattern"),
    "truncated calibration": (_truncate("calibration.yaml", 40), "calibration.yaml: not valid YAML"),
    "truncated frame": (_truncate("frames/000002.png", 50), "frames/000002.png: frame 2 is missing or not"),
    "object arrays": (lambda p: np.savez(p / "poses.npz", timestamps_s=np.array(["a"] * 4, object),
                                         odom_poses=np.zeros((4, 3))), "poses.npz: damaged or not an .npz"),
}


@pytest.mark.parametrize("case", sorted(DEMO_DAMAGE))
def test_damaged_demo_files_are_named_in_one_line(demo_dir, tmp_path, case):
    damage, message = DEMO_DAMAGE[case]
    path = Path(shutil.copytree(demo_dir, tmp_path / "d"))
    damage(path)
    with pytest.raises(DemoFormatError) as info:
        load_demo(path).frames()
    assert message in str(info.value) and "\n" not in str(info.value), str(info.value)


# --------------------------------------------------------------------------- calibration files


def _numbers(text):
    return list(re.finditer(r"-?\d+\.?\d*(e-?\d+)?", text))


@pytest.mark.parametrize("form", ["ros", "opencv", "original"])
def test_every_truncation_and_garbled_number_of_a_calibration_file_is_a_calibration_error(tmp_path, form):
    text = save_calibration(CAL, tmp_path / "good.yaml", form=form).read_text()
    variants = [text[:n] for n in range(0, len(text), 11)]
    variants += [text[:m.start()] + garbage + text[m.end():] for m in _numbers(text)[::4]
                 for garbage in ("abc", "nan", "1e999", "[1, 2]", "")]
    for i, variant in enumerate(variants):
        path = tmp_path / f"v{i}.yaml"
        path.write_text(variant)
        try:
            load_calibration(path, image_size=(CAL.width, CAL.height) if form == "original" else None).camera()
        except CalibrationError as e:
            assert "\n" not in str(e), str(e)


def _ros_doc(tmp_path, **changes) -> Path:
    path = save_calibration(CAL, tmp_path / "cal.yaml")
    import yaml

    doc = yaml.safe_load(path.read_text())
    for key, value in changes.items():
        doc[key] = value
    path.write_text(yaml.safe_dump(doc))
    return path


def test_eight_plumb_bob_coefficients_with_a_rational_part_are_refused_not_cut(tmp_path):
    path = _ros_doc(tmp_path, distortion_coefficients={"rows": 1, "cols": 8,
                                                       "data": [-0.1, 0.01, 0, 0, 0, 0.2, 0.01, 0.001]})
    with pytest.raises(CalibrationError, match=r"8 coefficients with non-zero k4 k5 k6 \(\[0.2, 0.01, 0.001\]\)"):
        load_calibration(path)
    zeros = _ros_doc(tmp_path, distortion_coefficients={"rows": 1, "cols": 8, "data": [-0.1, 0.01, 0, 0, 0, 0, 0, 0]})
    np.testing.assert_array_equal(load_calibration(zeros).dist, [-0.1, 0.01, 0, 0, 0])


def test_a_rotation_written_to_four_decimals_loads_and_a_wrong_one_says_the_tolerance(tmp_path):
    T = base_from_camera_mounting(0.6, pitch=np.deg2rad(25.0))
    rounded = _ros_doc(tmp_path, extrinsics={"base_from_camera": {"rows": 4, "cols": 4,
                                                                  "data": np.round(T, 4).ravel().tolist()}})
    np.testing.assert_allclose(load_calibration(rounded).base_from_camera, np.round(T, 4))
    skewed = T.copy()
    skewed[0, 1] += 0.05
    bad = _ros_doc(tmp_path, extrinsics={"base_from_camera": {"rows": 4, "cols": 4, "data": skewed.ravel().tolist()}})
    with pytest.raises(CalibrationError, match=r"max \|R R\^T - I\| = 4\.5e-02, tolerance 0\.001"):
        load_calibration(bad)


def test_a_camera_below_the_ground_is_refused():
    with pytest.raises(CalibrationError, match="at height -0.6 m; it must be above the ground"):
        dataclasses.replace(CAL, base_from_camera=base_from_camera_mounting(-0.6, pitch=np.deg2rad(25.0)))


def far_sighted_camera():
    """Pitched up until the image's bottom edge looks 2 degrees below the horizon: the ground
    shows only ~17 m ahead and beyond."""
    half_fov = np.arctan((CAL.height - CAL.K[1, 2]) / CAL.K[1, 1])
    mounting = base_from_camera_mounting(0.6, pitch=float(np.deg2rad(2.0) - half_fov))
    return dataclasses.replace(CAL, base_from_camera=mounting)


def test_a_camera_that_sees_no_ground_in_the_bev_range_is_refused(tmp_path, capsys):
    far = far_sighted_camera()
    far.camera()  # it does see ground, far away
    save_calibration(far, tmp_path / "far.yaml")
    image = tmp_path / "frame.png"
    write_image(image, np.full((CAL.height, CAL.width, 3), 128, np.uint8))
    err = one_line_error(["bev", "--image", str(image), "--calibration", str(tmp_path / "far.yaml"),
                          "--out", str(tmp_path / "bev.png"), "--resolution", "0.05"], capsys)
    assert "sees none of the ground in the BEV range" in err and not (tmp_path / "bev.png").exists()


def test_a_planner_whose_camera_sees_no_cost_tile_is_refused():
    from vrlpap_jax.planner import make_planner

    config = load_config("tiny")
    with pytest.raises(CalibrationError, match="sees none of the .* cost tiles"):
        make_planner(config.planner, far_sighted_camera().camera(), lambda params, patches: patches.mean((1, 2, 3)),
                     config.tiles)


# --------------------------------------------------------------------------- bags


def test_bag_info_on_files_far_apart_in_time_is_not_ready(tmp_path, capsys):
    first = write_drive_bag(tmp_path / "a.bag", 20, start_unix_s=1_600_000_000.0)
    second = write_drive_bag(tmp_path / "b.bag", 20, start_unix_s=1_600_000_000.0 + 1.5 * 365 * 86400)
    assert main(["bag-info", str(first), str(second)]) == 0
    out = capsys.readouterr().out
    assert "holds what a demo needs: no" in out and "547.5 days before" in out and "not one recording" in out
    assert main(["bag-info", str(first)]) == 0
    assert "holds what a demo needs: yes" in capsys.readouterr().out


# --------------------------------------------------------------------------- leftovers and noise


def test_stale_staging_folders_and_temps_of_dead_processes_are_removed(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    (tmp_path / f".staging-{dead}").mkdir()
    (tmp_path / f".demo.pid{dead}.abc.tmp").mkdir()
    (tmp_path / f".config.json.pid{dead}.xyz.tmp").write_text("half")
    mine = tmp_path / ".staging-1"  # pid 1 is alive: never removed
    mine.mkdir()
    kept = tmp_path / "demo_000"
    kept.mkdir()
    with pytest.raises(RuntimeError), atomic_directory(tmp_path / "new") as tmp:
        assert f".new.pid{os.getpid()}." in tmp.name  # the writer's PID is in the name
        raise RuntimeError
    assert sorted(p.name for p in remove_stale(tmp_path)) == sorted(
        [f".staging-{dead}", f".demo.pid{dead}.abc.tmp", f".config.json.pid{dead}.xyz.tmp"])
    assert sorted(p.name for p in tmp_path.iterdir()) == [".staging-1", "demo_000"]


def test_importing_the_simulator_prints_nothing():
    done = subprocess.run([sys.executable, "-c", "import sim.world.env"], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout == "" and "Failed to import" not in done.stderr
