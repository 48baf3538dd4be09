"""Helpers of the ROS 2 tests and bench/bench_ros2.py: a quickly trained run, private ROS traffic."""

from __future__ import annotations

import os
import random
import shutil
import subprocess
from pathlib import Path

# A few optimiser steps: the ROS tests and the latency bench need a run of the right architecture,
# not a good one (on open ground the geometric terms drive).
QUICK_TRAIN = ["train.vis_steps=10", "train.cost_steps=10", "train.steps_per_call=10", "train.warmup_steps=2",
               "train.checkpoint_every_steps=20", "train.batch_size=16", "triplets.max_triples_per_demo=500"]


def quick_run(config_name: str, out: Path, overrides=()) -> Path:
    """A training run of config `config_name`'s architecture after a few steps on detour demos."""
    from vrlpap_jax.calibration import calibration_from_config
    from vrlpap_jax.config import load_config
    from vrlpap_jax.detour_demos import preference_demos, procedural_class_tiles
    from vrlpap_jax.training import train

    config = load_config(config_name, [*QUICK_TRAIN, *overrides])
    calibration = calibration_from_config(config.camera)
    demos, _ = preference_demos(calibration, procedural_class_tiles(2), [0.0, 1.0], step_m=0.2)
    return train(config, demos, out).run_dir


def private_ros_env() -> dict:
    """Environment for ROS processes that talk only on this machine, on a domain of their own."""
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(random.Random().randint(1, 100))
    env.pop("ROS_LOCALHOST_ONLY", None)  # ignored by Kilted, and it would conflict with the range
    return env


def network_namespace_prefix() -> list[str]:
    """`unshare -n` + loopback with multicast as a command prefix, when running as root and it
    works here; else [] (the localhost discovery range still keeps the traffic on this machine)."""
    if os.geteuid() != 0 or shutil.which("unshare") is None or shutil.which("ip") is None:
        return []
    probe = subprocess.run(["unshare", "-n", "ip", "link", "set", "lo", "up", "multicast", "on"],
                           capture_output=True, timeout=10)
    return ["unshare", "-n", "sh", "-c", 'ip link set lo up multicast on && exec "$@"', "sh"] if probe.returncode == 0 \
        else []
