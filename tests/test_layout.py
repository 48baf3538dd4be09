"""The house rules of docs/architecture.md: the robot side never loads the simulator (not even at run
time), configs come by side and load back from the JSON saved next to every output."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

import configs
from vrlpap_jax.config import RobotConfig, load_config, robot_part, save_config
from vrlpap_jax.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
WORLD_MODULES = ("sim", "mujoco")


def _imports_after(code: str) -> set[str]:
    """Module names in sys.modules after running `code` in a fresh interpreter."""
    probe = code + "\nimport sys, json\nprint(json.dumps(sorted(sys.modules)))\n"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr
    return set(json.loads(done.stdout.strip().splitlines()[-1]))


def test_robot_code_never_imports_the_world_side():
    offenders = []
    for path in (ROOT / "vrlpap_jax").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            offenders += [f"{path.relative_to(ROOT)}: {n}" for n in names if n.split(".")[0] in WORLD_MODULES]
    assert offenders == []


def test_loading_every_robot_config_loads_no_simulator():
    names = configs.builtin("configs.robot")
    assert {"default", "tiny", "full"} <= set(names)
    loaded = _imports_after("from vrlpap_jax.config import load_config\n"
                            + "".join(f"load_config({n!r})\n" for n in names))
    assert {m.split(".")[0] for m in loaded}.isdisjoint(WORLD_MODULES)
    assert "vrlpap_jax.training" in loaded  # the configs' sections come from the robot modules


@pytest.mark.parametrize(("argv", "reached"), [
    (["train", "--help"], "vrlpap_jax.commands.train"), (["bev", "--help"], "vrlpap_jax.commands.bev"),
    (["cost", "--help"], "vrlpap_jax.commands.train"), (["import-bag", "--help"], "vrlpap_jax.commands.bags"),
    (["train", "--config", "tiny", "--demos", "no-such-dir", "--out", "no-such-run"], "vrlpap_jax.training"),
    (["bev", "--config", "tiny", "--set", "train.batch_size=0", "--out", "no-such-dir/x.png"], "vrlpap_jax.config"),
    (["site-cost", "--run", "no-such-run", "--image", "x.png", "--resolution", "0.025", "--out", "no-such-dir/x.npy"],
     "vrlpap_jax.site_map"),
])
def test_robot_commands_import_no_mujoco(argv, reached):
    loaded = _imports_after("from vrlpap_jax.cli import main\ntry:\n"
                            f"    main({argv!r})\nexcept SystemExit:\n    pass\n")
    assert reached in loaded
    assert not any(m.split(".")[0] == "mujoco" for m in loaded)


def test_experiment_configs_extend_the_robot_config_of_the_same_name():
    from sim.config import ExperimentConfig, load_experiment_config

    for name in configs.builtin("configs.experiment"):
        experiment = load_experiment_config(name)
        assert isinstance(experiment, ExperimentConfig)
        assert robot_part(experiment) == load_config(name)


def test_saved_configs_load_back_with_config(tmp_path):
    from sim.config import load_experiment_config

    robot = load_config("tiny", ["seed=5", "tiles.patch.size_px=20"])
    save_config(robot, tmp_path / "robot.json")
    assert load_config(str(tmp_path / "robot.json")) == robot
    experiment = load_experiment_config("tiny", ["sim.episode_s=7.5", "eval.trials=3"])
    save_config(experiment, tmp_path / "experiment.json")
    assert load_experiment_config(str(tmp_path / "experiment.json")) == experiment
    # A saved experiment config serves a robot command (its robot part); overrides still apply.
    assert load_config(str(tmp_path / "experiment.json"), ["seed=9"]) == robot_part(experiment).__class__(
        **{**robot_part(experiment).__dict__, "seed": 9})
    # A robot config runs an experiment with the default world-side sections.
    assert robot_part(load_experiment_config("configs/robot/tiny.py")) == load_config("tiny")


def test_unknown_and_wrong_configs_are_named(tmp_path):
    with pytest.raises(ConfigError, match="built-in: default, full, tiny"):
        load_config("does-not-exist")
    bad = tmp_path / "bad.py"
    bad.write_text("def get_config():\n    return 42\n")
    with pytest.raises(ConfigError, match="returned a int, expected a RobotConfig"):
        load_config(str(bad))
    broken = tmp_path / "config.json"
    broken.write_text("{not json")
    with pytest.raises(ConfigError, match="not a config JSON"):
        load_config(str(broken))
    assert isinstance(load_config("tiny"), RobotConfig)
