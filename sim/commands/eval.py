"""`vrlpap eval`: the closed-loop evaluation and its report (sim/eval/evaluation.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sim.commands import add_experiment_arguments, experiment_config_from_args
from vrlpap_jax.arguments import add_overwrite_argument, check_output


def register_eval(sub) -> None:
    p = sub.add_parser("eval", help="the paper's experiments in simulation: demos, training, baselines, report",
                       description="Simulates demos, trains VRL-PAP and the segmentation baseline, drives every "
                                   "planner closed loop in unseen worlds and writes REPORT/report.md, "
                                   "REPORT/results.json and figures.")
    p.add_argument("--out", type=Path, required=True, help="report directory (created)")
    add_overwrite_argument(p)
    add_experiment_arguments(p)
    p.set_defaults(run=run_eval)


def run_eval(args: argparse.Namespace) -> int:
    from sim.eval.evaluation import run_evaluation

    config = experiment_config_from_args(args)
    check_output(args.out, args.overwrite)
    run_evaluation(config, args.out)
    return 0
