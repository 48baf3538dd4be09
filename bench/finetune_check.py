"""How the main job's fine-tuning settings lift the novel terrain and keep the known class order.

    vrlpap eval --out out/main                      # the trained run: out/main/run_vrlpap
    python -m bench.finetune_check --run out/main/run_vrlpap --out /tmp/finetune \\
        --variant "default:" --variant "cost1000: eval.adapt_cost_steps=1000" \\
        --variant "replay25: train.replay_share=0.25"

It simulates the main job's training demos and its fine-tuning demos in `eval.adapt_world` (the
same worlds and seeds as `vrlpap eval`; the latter per variant, as `eval.adapt_across` changes
them), fine-tunes --run on them once per variant (overrides of the experiment config; f_vis for
`eval.adapt_steps`, J_c for `eval.adapt_cost_steps`, both for `eval.adapt_joint_steps`, the
training demos replayed when `eval.adapt_replay`), and scores pure-class patches of campus-novel
worlds the training never saw: the **validation** worlds (`--validation-seeds`, 4242 unless told,
held-out texture seed, their patches pooled; choose settings here) and the evaluation world
(`eval.world_seed`; report only). Per variant and world:
the mean learned cost per class, Kendall tau of the known classes against --run and against the
demonstrator's hidden order, the pairs the fine-tune reordered (towards the hidden order: corrected;
away: forgotten), and how much more the novel terrain costs than the dearest sidewalk class and than
grass (the ways round it). Terrain labels and hidden costs are read only to score, never to train.
Writes OUT/finetune.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

def class_costs(run_dir: Path, probes: dict) -> dict[str, dict[str, float]]:
    """{world: {class: mean learned cost}} of each probe world's pure-class patches."""
    import jax

    from sim.eval.quality import class_costs as mean_per_class
    from vrlpap_jax.inference import load_run

    run = load_run(run_dir)
    cost = jax.jit(run.cost)
    out = {}
    for name, (world, patches, labels) in probes.items():
        c = np.concatenate([np.asarray(cost(run.params, patches[s:s + 512])) for s in range(0, len(patches), 512)])
        out[name] = {world.class_names[i]: m for i, m in mean_per_class(c, labels).items()}
    return out


def pooled_probe(config, worlds: list, settings) -> tuple:
    """(first world, patches, labels): the pure-class patches of worlds of one kind, pooled."""
    from sim.eval.diagnosis import probe_patches

    patches, labels = zip(*(probe_patches(config, w, settings)[:2] for w in worlds), strict=True)
    return worlds[0], np.concatenate(patches), np.concatenate(labels)


def compare(costs: dict, before: dict, probes: dict) -> dict:
    """Per world: `sim.eval.quality.fine_tune_order` of `costs` against `before` (tau of the known
    classes against before and against the hidden order, the pairs reordered, the novel terrain's
    margins)."""
    from sim.eval.quality import fine_tune_order
    from sim.eval.report import hidden_costs
    from sim.world.worlds import NOVEL_CLASS

    out = {}
    for name, c in costs.items():
        world = probes[name][0]
        out[name] = {"costs": c, **fine_tune_order(before[name], c, hidden_costs(world, c), NOVEL_CLASS)}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="the main job's trained run (OUT/run_vrlpap)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--config", default="default")
    p.add_argument("--validation-seeds", default="4242",
                   help="comma-separated campus-novel world seeds whose patches are pooled as the validation probe")
    p.add_argument("--survey-stride", type=int, default=3, help="every n-th pose of the 3 m probe lattice is rendered")
    p.add_argument("--variant", action="append", default=[], metavar="'NAME: FIELD=VALUE ...'",
                   help="fine-tuning settings (repeatable; 'default:' for the config as it is)")
    args = p.parse_args(argv)

    from sim.config import load_experiment_config
    from sim.demos.obstacle_checks import demo_obstacle_checks
    from sim.eval.diagnosis import DiagnosisSettings, parse_variant, training_demos, validation_world
    from sim.eval.evaluation import adaptation_demos, eval_world, fine_tune_config
    from vrlpap_jax.config import apply_overrides
    from vrlpap_jax.training import train

    config = load_experiment_config(args.config)
    ev = config.eval
    variants = [parse_variant(v) for v in args.variant] or [("default", [])]
    args.out.mkdir(parents=True, exist_ok=True)
    demos, worlds = training_demos(config)
    settings = DiagnosisSettings(survey_stride=args.survey_stride)
    validation = [validation_world(config, ev.adapt_world, int(s)) for s in args.validation_seeds.split(",")]
    probes = {"validation": pooled_probe(config, validation, settings),
              "evaluation": pooled_probe(config, [eval_world(config, ev.adapt_world, ev.world_seed)], settings)}
    before = class_costs(args.run, probes)
    result = {"before": compare(before, before, probes)}
    for name, overrides in variants:
        cfg = apply_overrides(config, overrides)
        adapt, adapt_worlds, across = adaptation_demos(cfg)  # per variant: eval.adapt_across changes them
        checks = demo_obstacle_checks([*adapt, *demos], {**adapt_worlds, **worlds})
        t = time.time()
        train(fine_tune_config(cfg), adapt, args.out / name, init_run=args.run,
              replay_demos=demos if cfg.eval.adapt_replay else (), is_free=checks)
        result[name] = compare(class_costs(args.out / name, probes), before, probes) | {"overrides": overrides,
                                                                                "demos_across_novel": across,
                                                                                "wall_s": time.time() - t}
    print(f"{'variant':14s} {'world':10s} {'novel':>6s} {'brick':>6s} {'grass':>6s} {'tau':>5s} "
          f"{'over sidewalks':>14s} {'over grass':>10s}  reordered (toward the hidden order | away)")
    for name, r in result.items():
        for world in probes:
            w, c = r[world], r[world]["costs"]
            print(f"{name:14s} {world:10s} {c['novel']:6.2f} {c['brick']:6.2f} {c['grass']:6.2f} "
                  f"{w['tau_known_vs_before']:5.2f} {w['novel_over_dearest_sidewalk']:14.2f} "
                  f"{w['novel_over_grass']:10.2f}  {', '.join(w['reordered']['toward']) or '-'} | "
                  f"{', '.join(w['reordered']['away']) or '-'}")
    (args.out / "finetune.json").write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
