"""The main job's adaptability step alone, from a finished main job's trained run, with overrides.

    vrlpap eval --out out/main
    python -m bench.adaptability_check --main out/main --out /tmp/adapt_off --set train.anchor_weight=0
    python -m bench.adaptability_check --main out/main --out /tmp/adapt_val --set eval.texture_seed=3 \
        --world-seeds 4242,5242 --variant "off:" --variant "across: eval.adapt_across=true"

Simulates the main job's training demos again (the same worlds and seeds; the fine-tune replays
them), copies OUT/run_vrlpap instead of training it, trains the segmentation baseline, then runs
`sim.eval.evaluation.adaptability` as `vrlpap eval` does: the fine-tune on the campus-novel
demos and the initial, fine-tuned and segmentation planners across the novel terrain, with the
main job's trajectories and keys. Without overrides it repeats the main job's adaptability table;
with them (the fine-tune's settings, say) it is an ablation against it. `--world-seeds` runs it in
other campus-novel worlds (eval.world_seed; with `--set eval.texture_seed=3`, the validation
worlds' texture sample) and `--variant` once per set of overrides, all on one simulation of the
training demos and one segmentation baseline. Writes OUT/adaptability.json ({variant: {world seed:
metrics}}, rewritten after each run) and prints the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

METRICS = ("novel_s", "hausdorff_m", "off_path_s", "interventions")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--main", type=Path, required=True, help="a finished main job's folder (holds run_vrlpap)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--config", default="default", help="the main job's config")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--world-seeds", default="", help="comma-separated eval.world_seed values (default: the config's)")
    p.add_argument("--variant", action="append", default=[], metavar="'NAME: FIELD=VALUE ...'",
                   help="overrides of one run (repeatable; default: one run, 'main:')")
    p.add_argument("--augmented-only", action="store_true",
                   help="drive only the fine-tuned planner (variants that change the fine-tune alone leave the "
                        "initial planner and segmentation as they are: drive those once, in another run)")
    args = p.parse_args(argv)

    from sim.config import load_experiment_config
    from sim.eval import evaluation as ev
    from sim.eval.diagnosis import parse_variant
    from vrlpap_jax.config import apply_overrides
    from vrlpap_jax.errors import VrlpapError
    from vrlpap_jax.inference import read_run_info

    try:  # before minutes of simulation: is it a run at all?
        read_run_info(args.main / "run_vrlpap")
    except VrlpapError as e:
        print(f"adaptability_check: error: {e} (expected OUT/run_vrlpap of `vrlpap eval --out OUT`)", file=sys.stderr)
        return 2
    config = load_experiment_config(args.config, args.overrides)
    seeds = [int(s) for s in args.world_seeds.split(",") if s.strip()] or [config.eval.world_seed]
    variants = [parse_variant(v) for v in args.variant] or [("main", [])]
    drive = ("augmented",) if args.augmented_only else ev.ADAPT_PLANNERS
    bench = ev.make_bench(ev.closed_loop_config(config), args.out)
    trained = ev.train_contenders(bench, trained_run=args.main / "run_vrlpap")
    results = {}
    print(f"{'variant':12s} {'world':>6s} {'planner':14s} " + " ".join(f"{m:>20s}" for m in METRICS))
    for name, overrides in variants:
        variant = dataclasses.replace(bench, config=ev.closed_loop_config(apply_overrides(config, overrides)),
                                      out=args.out / name)
        variant.out.mkdir(parents=True, exist_ok=True)
        tuned = ev.fine_tune(variant, trained)  # the fine-tune does not depend on the world it is driven in
        for seed in seeds:
            cfg = ev.closed_loop_config(apply_overrides(config, [*overrides, f"eval.world_seed={seed}"]))
            metrics = ev.adaptability(dataclasses.replace(variant, config=cfg), trained, tuned, drive)["metrics"]
            results.setdefault(name, {})[seed] = metrics | {"overrides": [*args.overrides, *overrides]}
            for planner in drive:
                r = metrics[planner]
                print(f"{name:12s} {seed:6d} {planner:14s} "
                      + " ".join(f"{r[m]:11.2f} ± {r[m + '_std']:6.2f}" for m in METRICS), flush=True)
            (args.out / "adaptability.json").write_text(json.dumps(results, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
