"""Table 1 of the main job for one trained run, without the rest of the main job (a cheap check).

    python -m bench.table1_check --run RUN --out DIR [--config default] [--planners vrlpap,pure_geometric,...]
        [--world-seed SEED] [--weights 2,4,8,16] [--set FIELD=VALUE ...]

Drives the main job's four campus evaluation trajectories (same world, tasks, trials, operator
and keys as `sim.eval.evaluation.run_evaluation`) with the trained run and the geometric baselines,
and writes DIR/table1.json with the main job's per-trajectory metrics. One difference: the
cost calibration (median and spread over typical ground, `calibrated_cost_fn`) is taken over
tiles of a held-out campus world (seed 4242, the diagnosis' validation world) instead of the
training demos' tiles, which this script does not have.

Choosing planner settings without the evaluation trajectories: `--world-seed 4242 --set
eval.texture_seed=3` drives trajectories of the held-out validation world (its own seed and texture
samples), and `--weights` runs VRL-PAP once per planner.weight_preference (one row set each).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np


def parse_arguments(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--config", default="default")
    p.add_argument("--planners", default="vrlpap,annotated_geometric,pure_geometric")
    p.add_argument("--world-seed", type=int, default=None,
                   help="campus world of the trajectories (default eval.world_seed)")
    p.add_argument("--weights", default=None, help="VRL-PAP's planner.weight_preference values, comma-separated")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="config override (repeatable)")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_arguments(argv)

    import jax
    import jax.numpy as jnp

    from sim.config import load_experiment_config
    from sim.eval.episode import closed_loop_config
    from sim.eval.evaluation import (
        TABLE_METRICS,
        Bench,
        Contender,
        calibrated_cost_fn,
        cost_statistics,
        eval_world_options,
        evaluation_tasks,
        mean_std,
        run_tasks,
        trial_metrics,
    )
    from sim.eval.report import survey_poses
    from sim.world import env
    from sim.world.render import base_from_camera_of, camera_rays, render_rays
    from sim.world.worlds import make_world
    from vrlpap_jax.calibration import calibration_from_config
    from vrlpap_jax.inference import load_run
    from vrlpap_jax.planner import make_planner
    from vrlpap_jax.projection import tile_frame

    config = closed_loop_config(load_experiment_config(args.config, args.set))
    ev = config.eval
    world_seed = ev.world_seed if args.world_seed is None else args.world_seed
    calibration = calibration_from_config(config.camera)
    camera = calibration.camera()
    bench = Bench(config, args.out, env.make_sim(config.sim, calibration), camera, {}, {})
    campus = make_world("campus", world_seed, **eval_world_options(config, "campus"))
    tasks = evaluation_tasks(campus, config, ev.trajectories, world_seed, ev.trajectory_s)
    campus_key = jax.random.split(jax.random.key(config.seed), 5)[1]  # as run_evaluation splits its key

    held_out = make_world("campus", 4242, **eval_world_options(config, "campus"))
    rays = camera_rays(camera, jnp.asarray(base_from_camera_of(calibration)))
    tile = jax.jit(lambda pose: tile_frame(camera, render_rays(rays, held_out, pose), config.tiles))
    tiles = []
    for pose in survey_poses(held_out, 3.0)[::7]:
        t = tile(jnp.asarray(pose))
        tiles.append(np.asarray(t.patches)[np.asarray(t.validity) >= config.tiles.patch.min_validity])
    tiles = np.concatenate(tiles)

    run = load_run(args.run)
    stats = cost_statistics(run.cost, run.params, tiles)
    geometric = make_planner(config.planner, None, None, config.tiles)

    def vrlpap(weight: float) -> Contender:
        planner = dataclasses.replace(config.planner, weight_preference=weight)
        return Contender("vrlpap", make_planner(planner, camera, calibrated_cost_fn(run.cost, planner.uncertainty_cost),
                                                config.tiles),
                         {"model": run.params, **stats}, carrot_m=ev.carrot_m, calibration=stats)

    weights = {"vrlpap": config.planner.weight_preference} if args.weights is None else \
        {f"vrlpap_w{float(w):g}": float(w) for w in args.weights.split(",")}
    contenders = {
        **{name: vrlpap(w) for name, w in weights.items()},
        "annotated_geometric": Contender("annotated_geometric", geometric, None, carrot_m=ev.carrot_m,
                                         route="annotated"),
        "pure_geometric": Contender("pure_geometric", geometric, None, carrot_m=ev.carrot_m),
    }
    names = [n for p in args.planners.split(",") for n in (weights if p == "vrlpap" else [p])]
    table = []
    for name in names:
        results = run_tasks(bench, campus, contenders[name], tasks, ev.trials, ev.trajectory_s, campus_key)
        for i, (task, trials) in enumerate(zip(tasks, results, strict=True)):
            rows = [trial_metrics(s, task, campus, ev.within_m) for s in trials]
            table.append({"planner": name, "trajectory": i + 1, **mean_std(rows, (*TABLE_METRICS, "reached")),
                          "trials": len(rows)})
            r = table[-1]
            print(f"{name:20s} {i + 1}  Hausdorff {r['hausdorff_m']:.2f}  off-path {r['off_path_s']:.1f} s  "
                  f"interventions {r['interventions']:.1f}", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    record = {"run": str(args.run), "world_seed": world_seed, "overrides": args.set, "calibration": stats,
              "table": table}
    (args.out / "table1.json").write_text(json.dumps(record, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
