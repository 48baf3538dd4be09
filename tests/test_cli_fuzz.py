"""Bad input never crashes and never passes silently; interrupted work cleans up after itself.

The fuzz tests drive every `vrlpap` subcommand in-process (vrlpap_jax.cli.main) with generated bad
values of every config field (walking the config dataclasses and their declared rules) and of every
numeric flag, and assert: exit status 2, one line on stderr, no traceback, nothing written. The
kill tests SIGKILL `demos` and `import-bag` mid-run in a subprocess, then continue: no staging
folder or temp file is left, and the result equals an uninterrupted run's.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
import types
import typing
from pathlib import Path

import numpy as np
from fake_bag import IMAGE_TOPIC, ODOM_TOPIC, write_drive_bag

from sim.config import ExperimentConfig
from vrlpap_jax.cli import build_parser, main

REPO = Path(__file__).resolve().parents[1]
CONFIG_COMMANDS = ("bev", "train", "demos", "plan", "eval", "import-bag")  # the commands that take --config
WORLD_COMMANDS = ("demos", "plan", "eval")  # ... an experiment config: the sim and eval sections are theirs


def subcommands() -> set[str]:
    return set(_subparsers())


def _subparsers() -> dict:
    parser = build_parser()
    return next(a for a in parser._actions if a.dest == "command").choices


def commands_with_required_arguments() -> set[str]:
    """The subcommands that cannot start without an argument (the others, e.g. bench, start working)."""
    return {name for name, sub in _subparsers().items() if any(a.required for a in sub._actions)}


def config_command_argv(command: str, out: Path) -> list[str]:
    """A command line whose only problem will be the config (dummy inputs, checked later)."""
    base = {
        "bev": ["bev", "--out", str(out / "bev.png")],
        "train": ["train", "--demos", str(out / "no-demos"), "--out", str(out / "run")],
        "demos": ["demos", "--num", "1", "--out", str(out / "demos"), "--no-progress"],
        "plan": ["plan", "--geometric", "--out", str(out / "plan"), "--no-progress"],
        "eval": ["eval", "--out", str(out / "eval")],
        "import-bag": ["import-bag", str(out / "no.bag"), "--out", str(out / "imported"), "--image-topic", "/image",
                       "--odom-topic", "/odom"],
    }[command]
    return [*base, "--config", "tiny"]


def _yaml(value) -> str:
    return json.dumps(list(value) if isinstance(value, tuple) else value)


def bad_values(hint, section, name: str) -> list[str]:
    """Values `--set` must refuse for this field: of the wrong type, and each declared rule's example."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    kinds = set(args) if origin in (typing.Union, types.UnionType) else {hint}
    values = []
    if int in kinds and float not in kinds:
        values += ["1.5", "abc"]
    if float in kinds:
        values += ["abc", ".nan"]
    if bool in kinds:
        values += ["maybe"]
    if str in kinds:
        values += ["[1, 2]"]
    if origin is tuple:
        values += ["notalist"]
    for rule in getattr(type(section), "__config_rules__", ()):
        if name in getattr(rule, "fields", ()) and rule.refused is not None:
            values.append(_yaml(rule.refused))
    if name == "seed" or name.endswith("_seed"):
        values.append("-1")
    return values


def config_cases() -> list[tuple[str, str]]:
    """(field.path, bad value) for every leaf field of the experiment config (robot sections, sim, eval)."""
    cases = []

    def walk(section, prefix):
        hints = typing.get_type_hints(type(section))
        for f in dataclasses.fields(section):
            value = getattr(section, f.name)
            path = f"{prefix}{f.name}"
            if dataclasses.is_dataclass(value):
                walk(value, path + ".")
            else:
                cases.extend((path, v) for v in bad_values(hints[f.name], section, f.name))

    walk(ExperimentConfig(), "")
    return cases


def assert_refused(argv: list[str], capsys, out: Path) -> str:
    code = main(argv)
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert code == 2, f"{argv}: exit {code}, stderr {err!r}"
    assert len(err.splitlines()) == 1 and "Traceback" not in err, f"{argv}: stderr {err!r}"
    assert not any(out.iterdir()), f"{argv}: wrote {sorted(p.name for p in out.iterdir())}"
    return err


def test_the_fuzz_covers_every_subcommand():
    assert subcommands() == {"bag-info", "bag-reindex", "bench", "bev", "cost", "demos", "eval", "export-costmap",
                             "import-bag", "plan", "train", "ros2", "sim-ros2", "diagnose",
                             "curves", "site-cost"} | set(CONFIG_COMMANDS)


def test_every_config_field_refuses_bad_values_on_every_command(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    cases = config_cases()
    assert len(cases) > 300  # every section's fields, with their rules
    for i, (field, value) in enumerate(cases):
        world_side = field.startswith(("sim.", "eval."))
        commands = WORLD_COMMANDS if world_side else CONFIG_COMMANDS
        command = commands[i % len(commands)]  # each command sees a share of every kind
        err = assert_refused([*config_command_argv(command, out), "--set", f"{field}={value}"], capsys, out)
        assert field in err, f"{command} --set {field}={value}: {err!r} does not name the field"


def test_config_files_that_return_the_wrong_thing_are_refused(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    wrong = tmp_path / "wrong.py"
    wrong.write_text("def get_config():\n    return 42\n")
    bad_section = tmp_path / "bad_section.py"
    bad_section.write_text("import dataclasses\nfrom vrlpap_jax.config import RobotConfig\n\n"
                           "def get_config():\n    return dataclasses.replace(RobotConfig(), train=5)\n")
    for path, message in ((wrong, "get_config() returned a int"), (bad_section, "train = 5")):
        for command in CONFIG_COMMANDS:
            argv = [*config_command_argv(command, out)[:-2], "--config", str(path)]
            assert message in assert_refused(argv, capsys, out)


FLAG_CASES = {
    "demos": [["--num", "0"], ["--num", "-3"], ["--num", "abc"], ["--num", "1.5"], ["--seconds", "0"],
              ["--seconds", "-1"], ["--seconds", "nan"], ["--seconds", "inf"], ["--seed", "-1"], ["--seed", "x"],
              ["--resume", "--overwrite"]],
    "plan": [["--seconds", "0"], ["--seconds", "nan"], ["--seed", "-2"], ["--start", "1", "nan", "--goal", "1", "2"],
             ["--goal", "x", "1"]],
    "bev": [["--resolution", "0"], ["--resolution", "-1"], ["--resolution", "nan"], ["--x-range", "1", "nan"],
            ["--y-range", "a", "b"], ["--x-range", "4", "1"]],
    "import-bag": [["--start", "-1"], ["--end", "0"], ["--max-rate", "-1"], ["--max-rate", "nan"]],
    "train": [["--resume", "--overwrite"]],
    "eval": [["--no-such-flag"]],
}


def test_every_numeric_flag_refuses_bad_values(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    for command, cases in FLAG_CASES.items():
        for extra in cases:
            assert_refused([*config_command_argv(command, out), *extra], capsys, out)
    np.save(tmp_path / "cost.npy", np.zeros((4, 4), np.float32))
    cost_argv = ["cost", "--run", str(tmp_path / "no-run"), "--images", str(tmp_path), "--out", str(out / "c.json")]
    export_argv = ["export-costmap", str(tmp_path / "cost.npy"), "--out", str(out / "map"), "--resolution", "0.1"]
    site_argv = ["site-cost", "--run", str(tmp_path / "no-run"), "--image", str(tmp_path / "no.png"), "--out",
                 str(out / "s.npy"), "--resolution", "0.025"]
    others = [
        *([*cost_argv, "--batch-size", v] for v in ("0", "-5", "x")),
        *([*site_argv, *extra] for extra in (["--resolution", "0"], ["--resolution", "nan"], ["--cell", "0"],
                                              ["--cell", "-1"], ["--origin", "0", "nan"], [])),
        *([*export_argv, *extra] for extra in (["--resolution", "0"], ["--resolution", "nan"],
                                                ["--origin", "0", "0", "nan"], ["--max-cost", "0"],
                                                ["--lethal-cost", "nan"], ["--unknown-value", "inf"])),
        *(["bench", "--out", str(out / "b.json"), "--timeout-s", v] for v in ("0", "-1", "nan")),
        ["bag-info", str(tmp_path / "no.bag")],
        ["bag-reindex", str(tmp_path / "no.bag"), "--out", str(out / "fixed.bag")],
        *([c] for c in sorted(commands_with_required_arguments())),  # required arguments missing
        ["no-such-command"],
    ]
    for argv in others:
        assert_refused(argv, capsys, out)


FILE_OUTPUTS = ("bev", "cost", "export-costmap", "bench", "site-cost")  # a directory there is refused, even empty


def test_a_directory_where_a_file_is_written_is_refused(tmp_path, capsys):
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    np.save(inputs / "cost.npy", np.zeros((4, 4), np.float32))
    empty = tmp_path / "empty.png"
    empty.mkdir()
    for argv in (["bev", "--out", str(empty), "--config", "tiny", "--overwrite"],
                 ["cost", "--run", str(inputs), "--images", str(inputs), "--out", str(empty)],
                 ["export-costmap", str(inputs / "cost.npy"), "--out", str(empty), "--resolution", "0.1"],
                 ["site-cost", "--run", str(inputs), "--image", str(inputs / "cost.npy"), "--resolution", "0.1",
                  "--out", str(empty)],
                 ["bench", "--out", str(empty), "--overwrite"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert "is a directory; expected the path of the file" in err and len(err.splitlines()) == 1, err


def test_an_existing_output_is_refused_by_every_command_unless_overwrite(tmp_path, capsys):
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    np.save(inputs / "cost.npy", np.zeros((4, 4), np.float32))
    outputs = {
        "bev": ["bev", "--out", "{out}", "--config", "tiny"],
        "cost": ["cost", "--run", str(inputs / "no-run"), "--images", str(inputs), "--out", "{out}"],
        "plan": ["plan", "--geometric", "--out", "{out}", "--config", "tiny"],
        "eval": ["eval", "--out", "{out}", "--config", "tiny"],
        "demos": ["demos", "--out", "{out}", "--config", "tiny"],
        "train": ["train", "--demos", str(inputs), "--out", "{out}", "--config", "tiny"],
        "import-bag": ["import-bag", str(inputs / "no.bag"), "--out", "{out}", "--image-topic", "/i",
                       "--odom-topic", "/o", "--config", "tiny"],
        "export-costmap": ["export-costmap", str(inputs / "cost.npy"), "--out", "{out}", "--resolution", "0.1"],
        "site-cost": ["site-cost", "--run", str(inputs / "no-run"), "--image", str(inputs / "no.png"),
                      "--resolution", "0.1", "--out", "{out}"],
        "bag-reindex": ["bag-reindex", str(inputs / "no.bag"), "--out", "{out}"],
        "bench": ["bench", "--out", "{out}"],
        "diagnose": ["diagnose", "--out", "{out}", "--config", "tiny"],
        "curves": ["curves", "--out", "{out}", "--axis", "minutes", "--config", "tiny"],
    }
    assert set(outputs) == subcommands() - {"bag-info", "ros2", "sim-ros2"}  # these write no files
    for command, argv in outputs.items():
        for kind in ("file", "dir"):
            out = tmp_path / command / kind / ("map.png" if command == "export-costmap" else "output")
            out.parent.mkdir(parents=True)
            if kind == "file":
                out.write_text("keep me")
            else:
                out.mkdir()
                (out / "keep.txt").write_text("keep me")
            code = main([a.format(out=out) for a in argv])
            err = capsys.readouterr().err.strip()
            refused = ("already exists" in err and "--overwrite" in err) or (
                kind == "dir" and command in FILE_OUTPUTS and "is a directory" in err)
            assert code == 2 and refused and len(err.splitlines()) == 1, (command, kind, err)
            kept = out if kind == "file" else out / "keep.txt"
            assert kept.read_text() == "keep me" and sorted(p.name for p in out.parent.iterdir()) == [out.name]


# --------------------------------------------------------------------------- kill tests


def _wait_for(predicate, proc: subprocess.Popen, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return
        if proc.poll() is not None:
            raise AssertionError(f"the run ended (exit {proc.returncode}) before it could be killed: "
                                 f"{proc.stderr.read().decode()[-2000:]}")
        time.sleep(0.05)
    proc.kill()
    raise AssertionError("the run never reached the point where it is killed")


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*") if p.name.startswith(".staging-") or p.name.endswith(".tmp"))


# Two demos in two batches of one world each, small and short (a 2.5 m start-goal line, 160x90 frames).
DEMOS_ARGV = ["-m", "vrlpap_jax.cli", "demos", "--config", "tiny", "--num", "2", "--seconds", "8", "--seed", "3",
              "--no-progress", "--set", "sim.num_worlds=1", "--set", "camera.image_scale=0.125",
              "--set", "sim.frames_per_chunk=5", "--set", "sim.texture_px=32",
              "--set", "sim.demonstrator.min_straight_m=2.5"]


def _subprocess_env(cache: Path) -> dict:
    """The three runs compile the same functions: a shared persistent cache compiles them once."""
    return dict(os.environ, PYTHONPATH=str(REPO), JAX_COMPILATION_CACHE_DIR=str(cache),
                JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")


def test_demos_killed_mid_run_resumes_to_the_uninterrupted_result(tmp_path):
    from vrlpap_jax.io.demo import find_demos, load_demo

    out = tmp_path / "demos"
    env = _subprocess_env(tmp_path / "jax-cache")
    proc = subprocess.Popen([sys.executable, *DEMOS_ARGV, "--out", str(out)], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    # Kill once the first batch (one demo) is written and the second is being staged.
    _wait_for(lambda: any(out.glob(".staging-*/1/*")), proc, 600)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert any(p.name.startswith(".staging-") for p in out.iterdir())  # what SIGKILL leaves behind
    again = subprocess.run([sys.executable, *DEMOS_ARGV, "--out", str(out)], cwd=REPO, env=env,
                           capture_output=True, text=True)
    assert again.returncode == 2 and "--resume" in again.stderr  # a rerun without --resume refuses
    resumed = subprocess.run([sys.executable, *DEMOS_ARGV, "--out", str(out), "--resume"], cwd=REPO, env=env,
                             capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "Failed to import" not in resumed.stdout + resumed.stderr
    assert _leftovers(out) == []
    reference = tmp_path / "reference"
    whole = subprocess.run([sys.executable, *DEMOS_ARGV, "--out", str(reference)], cwd=REPO, env=env,
                           capture_output=True, text=True)
    assert whole.returncode == 0, whole.stderr[-2000:]
    got = [load_demo(p) for p in find_demos([out])]
    want = [load_demo(p) for p in find_demos([reference])]
    assert [d.name for d in got] == [d.name for d in want] and len(got) == 2
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a.odom_poses, b.odom_poses)
        np.testing.assert_array_equal(a.timestamps_s, b.timestamps_s)
        np.testing.assert_array_equal(a.frames(), b.frames())


def test_import_bag_killed_mid_run_leaves_nothing_and_a_rerun_gives_the_same_demos(tmp_path):
    from vrlpap_jax.calibration import save_calibration
    from vrlpap_jax.camera import jackal_calibration, scaled_calibration
    from vrlpap_jax.io.demo import find_demos, load_demo

    bag = write_drive_bag(tmp_path / "drive.bag", 1200)
    calibration = tmp_path / "camera.yaml"
    save_calibration(scaled_calibration(jackal_calibration(), 0.125), calibration)
    argv = ["-m", "vrlpap_jax.cli", "import-bag", str(bag), "--image-topic", IMAGE_TOPIC, "--odom-topic", ODOM_TOPIC,
            "--calibration", str(calibration), "--config", "tiny", "--max-rate", "0"]
    out = tmp_path / "imported"
    env = _subprocess_env(tmp_path / "jax-cache")
    proc = subprocess.Popen([sys.executable, *argv, "--out", str(out)], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _wait_for(lambda: out.is_dir() and any(p.name.endswith(".tmp") and any(p.rglob("*.png")) for p in out.iterdir()),
              proc, 120)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert _leftovers(out) != []  # SIGKILL left a half-written demo behind
    rerun = subprocess.run([sys.executable, *argv, "--out", str(out)], cwd=REPO, env=env, capture_output=True,
                           text=True)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert _leftovers(out) == []
    reference = tmp_path / "reference"
    whole = subprocess.run([sys.executable, *argv, "--out", str(reference)], cwd=REPO, env=env, capture_output=True,
                           text=True)
    assert whole.returncode == 0, whole.stderr[-2000:]
    got = [load_demo(p) for p in find_demos([out])]
    want = [load_demo(p) for p in find_demos([reference])]
    assert [d.name for d in got] == [d.name for d in want] and got
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a.odom_poses, b.odom_poses)
        np.testing.assert_array_equal(a.frames(), b.frames())


def test_overwrite_replaces_an_output(tmp_path, capsys):
    np.save(tmp_path / "cost.npy", np.arange(16, dtype=np.float32).reshape(4, 4))
    argv = ["export-costmap", str(tmp_path / "cost.npy"), "--out", str(tmp_path / "nav2" / "map"), "--resolution",
            "0.1"]
    assert main(argv) == 0
    assert main(argv) == 2 and "already exists" in capsys.readouterr().err
    (tmp_path / "nav2" / "map.yaml").write_text("stale")
    assert main([*argv, "--overwrite"]) == 0
    assert "stale" not in (tmp_path / "nav2" / "map.yaml").read_text()
