"""`vrlpap plan` (sim/eval/trajectory_files.py, sim/commands/plan.py): summaries and pictures of a logged
drive, the command's input errors, and one end-to-end drive in a tiny world (slow)."""

import json

import numpy as np
import pytest

from sim.eval.episode import EpisodeLog, Pictures
from sim.eval.trajectory_files import strip_image, summarise, trim
from vrlpap_jax.cli import main
from vrlpap_jax.planner import PlannerConfig


class FakeWorld:
    class_names = ("pavers", "grass")
    class_costs = np.array([0.1, 2.0], np.float32)


def fake_log(T=10, C=5, M=20):
    t = (np.arange(T) + 1) * 0.1
    pose = np.stack([t * 2.0, np.zeros(T), np.zeros(T)], -1)  # 0.2 m per tick along x
    collision = np.zeros(T, bool)
    collision[[3, 4, 7]] = True  # two collision events, three ticks in contact
    terrain = np.array([0, 0, 1, 1, 1, 0, 0, 0, 1, 1], np.int32)[:T]
    done = np.zeros(T, bool)
    done[8:] = True
    rng = np.random.default_rng(0)
    pictures = Pictures(bev=rng.integers(0, 255, (T, 40, 40, 3), dtype=np.uint8),
                        costmap=rng.random((T, M, M), dtype=np.float32), seen=rng.random((T, M, M)) > 0.5,
                        curvature=np.tile(np.linspace(-2.5, 2.5, C), (T, 1)), length=np.full((T, C), 2.0),
                        free_length=np.full((T, C), 1.5), chosen=np.full(T, C // 2, np.int32))
    return EpisodeLog(pose=pose, odom=pose, terrain=terrain, command=np.tile([[2.0, 0.0]], (T, 1)), collision=collision,
                      intervention=np.zeros(T, np.int32), done=done, time_s=t, pictures=pictures)


def test_summary_counts_length_time_collisions_and_terrain():
    log = trim(fake_log())
    assert len(log.time_s) == 9  # up to and including the first tick that reached the goal
    s = summarise(log, FakeWorld(), np.zeros(3), np.array([2.0, 0.0]), 0.1)
    assert s["reached"] and s["ticks"] == 9
    assert s["length_m"] == pytest.approx(9 * 0.2)
    assert s["time_s"] == pytest.approx(0.9)
    assert s["collisions"] == 2 and s["collision_s"] == pytest.approx(0.3)
    assert s["terrain_s"] == pytest.approx({"pavers": 0.5, "grass": 0.4})
    assert s["final_distance_m"] == pytest.approx(0.2)


def test_strip_has_one_labelled_column_per_panel():
    log = fake_log()
    strip = strip_image(log, PlannerConfig(costmap_resolution_m=0.1), panels=4, panel_px=120)
    assert strip.dtype == np.uint8 and strip.shape == (22 + 2 * 120, 4 * 120 + 3 * 4, 3)


@pytest.mark.parametrize(("argv", "message"), [
    (["--world", "campus"], "--run RUN is needed"),
    (["--geometric", "--start", "1", "2"], "go together"),
    (["--geometric", "--seconds", "-1"], "positive duration"),
])
def test_input_errors_are_reported_without_a_traceback(tmp_path, capsys, argv, message):
    rc = main(["plan", "--config", "tiny", "--out", str(tmp_path / "o"), *argv])
    assert rc == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_start_outside_the_world_is_an_error(tmp_path, capsys):
    rc = main(["plan", "--config", "tiny", "--geometric", "--out", str(tmp_path / "o"), "--start", "500", "1",
               "--goal", "5", "5"])
    assert rc == 2 and "outside world" in capsys.readouterr().err


@pytest.mark.slow
def test_geometric_drive_end_to_end(tmp_path):
    out = tmp_path / "drive"
    rc = main(["plan", "--config", "tiny", "--geometric", "--seconds", "6", "--no-progress", "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["planner"] == "geometric" and summary["length_m"] > 1.0 and summary["collisions"] == 0
    assert sum(summary["terrain_s"].values()) == pytest.approx(summary["ticks"] * 0.1, abs=1e-6)
    for name in ("trajectory.npz", "trajectory.csv", "strip.png", "map.png", "config.json"):
        assert (out / name).is_file()
    traj = np.load(out / "trajectory.npz")
    assert traj["pose"].shape == (summary["ticks"], 3) and np.all(np.isfinite(traj["pose"]))
