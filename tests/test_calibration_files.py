"""Calibration files (ROS camera_info YAML, OpenCV FileStorage), configs and the demo format."""

import json

import cv2
import numpy as np
import pytest
import yaml

from vrlpap_jax.calibration import load_calibration, save_calibration
from vrlpap_jax.camera import Calibration, jackal_calibration, scaled_calibration
from vrlpap_jax.config import apply_overrides, config_from_dict, load_config, save_config
from vrlpap_jax.errors import CalibrationError, ConfigError, DemoFormatError
from vrlpap_jax.io.demo import InMemoryDemo, find_demos, load_demo, write_demo


def same_calibration(a: Calibration, b: Calibration):
    np.testing.assert_allclose(a.K, b.K)
    np.testing.assert_allclose(a.dist, b.dist)
    assert (a.width, a.height) == (b.width, b.height)
    np.testing.assert_allclose(a.ground_homography(), b.ground_homography(), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("form", ["ros", "opencv"])
def test_round_trip(tmp_path, form):
    cal = jackal_calibration()
    path = save_calibration(cal, tmp_path / "cal.yaml", form=form)
    same_calibration(load_calibration(path), cal)


def test_opencv_file_is_real_filestorage_with_correspondences(tmp_path):
    cal = jackal_calibration()
    ground = np.array([[1.0, 0.8], [1.0, -0.8], [3.0, 1.2], [3.0, -1.2]])
    image = np.array([[300.0, 500.0], [980.0, 500.0], [450.0, 300.0], [830.0, 300.0]])
    path = tmp_path / "runtime.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in {"K": cal.K, "D": cal.dist.reshape(1, 5), "ground_points": ground, "image_points": image}.items():
        fs.write(k, v)
    fs.write("image_width", 1280)
    fs.write("image_height", 720)
    fs.release()
    loaded = load_calibration(path)
    np.testing.assert_allclose(loaded.ground_points, ground)
    np.testing.assert_allclose(loaded.image_points, image)
    assert loaded.base_from_camera is None
    loaded.camera()  # sees the ground


def test_ros_yaml_with_mounting_angles_in_degrees(tmp_path):
    doc = {"image_width": 640, "image_height": 360, "camera_name": "cam",
           "camera_matrix": {"rows": 3, "cols": 3, "data": [311.5, 0, 319.25, 0, 310.5, 183.75, 0, 0, 1]},
           "distortion_model": "plumb_bob",
           "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0.093, -0.046, 0.0006, -0.0011, 0]},
           "extrinsics": {"height_m": 0.6, "pitch_deg": 25.0, "offset_m": [0.15, 0.0]}}
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(doc))
    same_calibration(load_calibration(tmp_path / "c.yaml"), scaled_calibration(jackal_calibration(), 0.5))


@pytest.mark.parametrize(
    ("mutate", "message"),
    [(lambda d: d.pop("camera_matrix"), "missing field camera_matrix"),
     (lambda d: d.pop("image_width"), "missing field image_width"),
     (lambda d: d["camera_matrix"].update(data=[1, 2, 3]), "camera_matrix must hold 3x3"),
     (lambda d: d.pop("extrinsics"), "missing field extrinsics"),
     (lambda d: d["extrinsics"].pop("height_m"), "missing field height_m"),
     (lambda d: d.update(distortion_model="equidistant"), "distortion_model"),
     (lambda d: d["extrinsics"].update(pitch_deg=-60.0), "sees no ground")],
)
def test_malformed_ros_yaml_names_the_field(tmp_path, mutate, message):
    cal = jackal_calibration()
    save_calibration(cal, tmp_path / "c.yaml")
    doc = yaml.safe_load((tmp_path / "c.yaml").read_text())
    doc["extrinsics"].pop("base_from_camera")
    mutate(doc)
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(CalibrationError, match=message) as err:
        load_calibration(tmp_path / "c.yaml").camera()
    if "sees no ground" not in message:
        assert "c.yaml" in str(err.value)


def test_unreadable_files_are_clear_errors(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        load_calibration(tmp_path / "nope.yaml")
    (tmp_path / "bad.yaml").write_text("camera_matrix: [1, 2\n")
    with pytest.raises(CalibrationError, match="not valid YAML"):
        load_calibration(tmp_path / "bad.yaml")
    (tmp_path / "cv.yaml").write_text("%YAML:1.0\n---\nimage_width: 10\n")
    with pytest.raises(CalibrationError, match="missing field K"):
        load_calibration(tmp_path / "cv.yaml")


def test_configs_load_override_and_round_trip(tmp_path):
    cfg = load_config("tiny", ["tiles.patch.size_px=20", "camera.image_scale=0.5", "seed=3"])
    assert cfg.tiles.patch.size_px == 20 and cfg.camera.image_scale == 0.5 and cfg.seed == 3
    path = save_config(cfg, tmp_path / "config.json")
    doc = json.loads(path.read_text())
    assert config_from_dict(type(cfg), doc["config"]) == cfg
    for bad, message in [("tiles.patch.size=3", "unknown field"), ("seed=abc", "integer"), ("seed", "field.path"),
                         ("camera.image_scale=[1]", "number")]:
        with pytest.raises(ConfigError, match=message):
            apply_overrides(cfg, [bad])
    with pytest.raises(ConfigError, match="no such config"):
        load_config("does-not-exist")


def test_an_override_of_a_field_that_is_none_now_takes_its_annotated_type():
    """eval.texture_seed (int | None) is None in the tiny config and sim.world_size_m (float | None) is
    20: "null" / "none" sets either to None, and an override of a field that is None reads the value
    as its annotation's type."""
    from sim.config import load_experiment_config

    cfg = load_experiment_config("tiny")
    assert cfg.eval.texture_seed is None and cfg.sim.world_size_m == 20.0
    changed = apply_overrides(cfg, ["eval.texture_seed=3", "sim.world_size_m=none"])
    assert changed.eval.texture_seed == 3 and changed.sim.world_size_m is None
    back = apply_overrides(changed, ["eval.texture_seed=null", "sim.world_size_m=20"])
    assert back == cfg and type(back.sim.world_size_m) is float
    with pytest.raises(ConfigError, match="expected an integer"):
        apply_overrides(cfg, ["eval.texture_seed=abc"])


# --------------------------------------------------------------------------- demo format

CAL = scaled_calibration(jackal_calibration(), 0.125)  # 160x90


def demo_arrays(n=4):
    frames = np.random.default_rng(0).integers(0, 255, (n, CAL.height, CAL.width, 3), dtype=np.uint8)
    t = np.arange(n) * 0.1
    poses = np.column_stack([t, np.zeros(n), np.zeros(n)])
    return frames, t, poses


def test_demo_round_trip_is_lossless_and_lazy(tmp_path):
    frames, t, poses = demo_arrays()
    path = write_demo(tmp_path / "d0", frames, t, poses, CAL, provenance={"source": "test"},
                      ground_truth={"true_poses": poses})
    demo = load_demo(path)
    assert demo.num_frames == 4 and demo.provenance == {"source": "test"}
    np.testing.assert_array_equal(demo.frames([1, 3]), frames[[1, 3]])
    np.testing.assert_array_equal(demo.odom_poses, poses)
    np.testing.assert_array_equal(demo.ground_truth()["true_poses"], poses)
    same_calibration(demo.calibration, CAL)
    assert find_demos([tmp_path]) == [path]
    memory = InMemoryDemo("m", frames, t, poses, CAL)
    np.testing.assert_array_equal(memory.frames([1, 3]), demo.frames([1, 3]))


def test_interrupted_write_leaves_nothing(tmp_path):
    frames, t, poses = demo_arrays()
    bad_frames = list(frames[:3]) + [np.zeros((5, 5, 3), np.uint8)]
    with pytest.raises(DemoFormatError, match="frame 3"):
        write_demo(tmp_path / "d1", bad_frames, t, poses, CAL)
    assert list(tmp_path.iterdir()) == []


def test_bad_demos_are_clear_errors(tmp_path):
    frames, t, poses = demo_arrays()
    nan = poses.copy()
    nan[2, 1] = np.nan
    with pytest.raises(DemoFormatError, match="non-finite values at frames \\[2\\]"):
        write_demo(tmp_path / "a", frames, t, nan, CAL)
    with pytest.raises(DemoFormatError, match="3 frames but 4"):
        write_demo(tmp_path / "b", frames[:3], t, poses, CAL)
    with pytest.raises(DemoFormatError, match="strictly increasing"):
        write_demo(tmp_path / "c", frames, t[::-1], poses, CAL)
    path = write_demo(tmp_path / "d", frames, t, poses, CAL)
    np.savez(path / "poses.npz", timestamps_s=t[:3], odom_poses=poses[:3])
    with pytest.raises(DemoFormatError, match="num_frames is 4 but poses.npz holds 3"):
        load_demo(path)
    with pytest.raises(DemoFormatError, match="no demo.json"):
        load_demo(tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DemoFormatError, match="no demos"):
        find_demos([tmp_path / "empty"])
    with pytest.raises(DemoFormatError, match="no such directory"):
        find_demos([tmp_path / "missing"])
