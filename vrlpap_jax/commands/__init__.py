"""The robot-side subcommands of `vrlpap` (one module per command group) and the argument helpers
every subcommand shares, world-side ones too (sim/commands/).

Each module has `register_<command>(sub)`, which only declares arguments (cheap: no JAX import),
and `run_<command>(args)`, which does the work; pyproject.toml's "vrlpap.commands" entry points
name the register functions.
"""

from __future__ import annotations

import argparse

import configs


def add_config_arguments(parser: argparse.ArgumentParser, default: str = "default",
                         package: str = "configs.robot") -> None:
    parser.add_argument("--config", default=default,
                        help=f"a built-in config ({', '.join(configs.builtin(package))}), a config .py file or a saved "
                             f"config.json (default: {default})")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                        help="override one config field, e.g. --set tiles.patch.size_px=32 (repeatable)")


def config_from_args(args: argparse.Namespace):
    from vrlpap_jax.config import load_config

    return load_config(args.config, args.overrides)
