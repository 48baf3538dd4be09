"""`vrlpap eval`: the closed-loop evaluation and its report (sim/evaluation.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from vrlpap_jax.arguments import add_overwrite_argument, check_output
from vrlpap_jax.commands import add_config_arguments, config_from_args


def register_eval(sub) -> None:
    p = sub.add_parser("eval", help="the paper's experiments in simulation: demos, training, baselines, report",
                       description="Simulates demos, trains VRL-PAP and the segmentation baseline, drives every "
                                   "planner closed loop in unseen worlds and writes REPORT/report.md, "
                                   "REPORT/results.json and figures.")
    p.add_argument("--out", type=Path, required=True, help="report directory (created)")
    add_overwrite_argument(p)
    add_config_arguments(p)
    p.set_defaults(run=run_eval)


def run_eval(args: argparse.Namespace) -> int:
    from sim.evaluation import run_evaluation

    config = config_from_args(args)
    check_output(args.out, args.overwrite)
    run_evaluation(config, args.out)
    return 0
