"""The `vrlpap bev` command: output, grid, and clear errors without a traceback."""

import json
import subprocess
import sys

import numpy as np

from vrlpap_jax.cli import main
from vrlpap_jax.io.images import read_image, write_image


def test_bev_of_the_synthetic_scene_with_grid(tmp_path):
    out = tmp_path / "bev.png"
    assert main(["bev", "--out", str(out), "--grid", "--resolution", "0.02"]) == 0
    bev = read_image(out)
    assert bev.shape == (175, 200, 3)  # (4.0 - 0.5) / 0.02 rows, (2 - -2) / 0.02 columns
    summary = json.loads(out.with_suffix(".json").read_text())
    assert 0.7 < summary["visible_fraction"] < 0.95
    assert 0 < summary["valid_tiles"] < summary["tiles"]
    camera = read_image(tmp_path / "bev_camera.png")
    assert camera.shape == (720, 1280, 3)
    # Feeding the rendered image back in gives the same BEV (without the grid).
    again = tmp_path / "again.png"
    assert main(["bev", "--image", str(tmp_path / "bev_camera.png"), "--out", str(again), "--resolution", "0.02"]) == 0
    plain = tmp_path / "plain.png"
    assert main(["bev", "--out", str(plain), "--resolution", "0.02"]) == 0
    np.testing.assert_array_equal(read_image(again), read_image(plain))


def test_wrong_image_size_is_a_clear_error_without_traceback(tmp_path):
    write_image(tmp_path / "small.png", np.zeros((100, 200, 3), np.uint8))
    result = subprocess.run([sys.executable, "-m", "vrlpap_jax.cli", "bev", "--image", str(tmp_path / "small.png"),
                             "--out", str(tmp_path / "o.png")], capture_output=True, text=True)
    assert result.returncode == 2
    assert "small.png" in result.stderr and "200x100" in result.stderr and "1280x720" in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "o.png").exists()


def test_missing_calibration_file_is_a_clear_error(tmp_path, capsys):
    assert main(["bev", "--calibration", str(tmp_path / "none.yaml"), "--out", str(tmp_path / "o.png")]) == 2
    assert "none.yaml: calibration file not found" in capsys.readouterr().err
