"""The world-side subcommands of `vrlpap`: demos, plan, eval, bench (one module each, registered in
pyproject.toml like the robot-side ones in vrlpap_jax/commands/). They take experiment configs."""

from __future__ import annotations

import argparse
import functools

from vrlpap_jax.commands import add_config_arguments

WORLD_CHOICES = ("campus", "park", "campus-novel", "park-novel")  # sim.world.worlds.WORLD_NAMES (checked there)

add_experiment_arguments = functools.partial(add_config_arguments, package="configs.experiment")


def experiment_config_from_args(args: argparse.Namespace):
    from sim.config import load_experiment_config

    return load_experiment_config(args.config, args.overrides)
