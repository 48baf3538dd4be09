"""`vrlpap diagnose`: what the demos teach and what the learner learns, per terrain class (sim/eval/diagnosis.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sim.commands import add_experiment_arguments, experiment_config_from_args
from vrlpap_jax.arguments import add_overwrite_argument, check_output


def register_diagnose(sub) -> None:
    p = sub.add_parser("diagnose", help="what the demos teach and what the learner learns, per terrain class",
                       description="Simulates the main job's training demos, mines their triplets, trains, and "
                                   "measures per terrain class (from ground truth, evaluation only): driven and "
                                   "avoided patches, the driven-vs-avoided pair matrix, class separation in "
                                   "f_vis and learned vs hidden cost. Writes DIR/diagnosis.md, .json, figures.")
    p.add_argument("--out", type=Path, required=True, help="output directory (created)")
    p.add_argument("--variant", action="append", default=[], metavar="'NAME: FIELD=VALUE ...'",
                   help="also train and measure with these overrides on top of the config (repeatable)")
    add_overwrite_argument(p)
    add_experiment_arguments(p)
    p.set_defaults(run=run_diagnose)


def run_diagnose(args: argparse.Namespace) -> int:
    from sim.eval.diagnosis import parse_variant, run_diagnosis

    variants = [parse_variant(v) for v in args.variant]
    config = experiment_config_from_args(args)
    check_output(args.out, args.overwrite)
    results = run_diagnosis(config, args.out, variants)
    for name, r in results.items():
        lr = r["learning"]
        print(f"{name}: tau {lr['kendall_tau']:.2f} (frequent classes {lr['kendall_tau_frequent']:.2f}), kNN "
              f"{lr['knn_accuracy_balanced']:.2f}, never-driven dearer {lr['never_driven_dearer']}")
    print(f"wrote {Path(args.out) / 'diagnosis.md'}")
    return 0
