"""`vrlpap curves`: learning curves (Kendall tau and Table-1 metrics against minutes of demonstration,
camera scale or model width), sim/eval/learning_curves.py."""

from __future__ import annotations

from pathlib import Path

from sim.commands import add_experiment_arguments, experiment_config_from_args
from sim.eval.learning_curves import AXES, parse_points, run_curves
from vrlpap_jax.arguments import check_output


def register_curves(sub) -> None:
    p = sub.add_parser("curves", help="learning curves: tau and Table-1 metrics against demo minutes, camera, width",
                       description="Runs the main job (or, with --tau-only, the diagnosis) once per point of one "
                                   "axis and writes DIR/curves.json and DIR/curves_AXIS.png. Full size is for a GPU.")
    p.add_argument("--out", type=Path, required=True, help="output directory (created)")
    p.add_argument("--overwrite", action="store_true",
                   help="write into an existing DIR: its curves.json keeps the other axes' points and gains these")
    p.add_argument("--axis", choices=AXES, required=True, help="what varies")
    p.add_argument("--points", help="comma-separated points (default: minutes 5,10,20,40; camera 0.25,0.5,1; "
                                    "width 1,2,4)")
    p.add_argument("--tau-only", action="store_true", help="diagnosis only (no closed loop): much cheaper")
    add_experiment_arguments(p)
    p.set_defaults(run=run_curves_command)


def run_curves_command(args) -> int:
    config = experiment_config_from_args(args)
    check_output(args.out, args.overwrite)
    curve = run_curves(config, args.out, args.axis, parse_points(args.points, args.axis),
                       args.tau_only)
    for k, m in curve.items():
        print(f"{args.axis} {k}: " + ", ".join(f"{n} {v:.3g}" for n, v in m.items() if isinstance(v, float)))
    return 0
