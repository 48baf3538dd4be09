"""Planner settings checked on validation worlds: the main job's driving experiments for one trained run.

    python -m bench.validation_check --run RUN --out DIR [--config default] [--world-seed 4242]
        [--texture-seed 3] [--experiments campus,park,extended] [--planners vrlpap,pure_geometric,...]
        [--weights 8,16] [--carrots 2,4,8] [--route-weights 0,1,4] [--max-seconds S] [--set FIELD=VALUE ...]

Drives the main job's campus trajectories (Table 1), park trajectories and extended lap
(`sim.eval.evaluation.driving_experiment`: same tasks, trials, operator, keys and metrics) with a
trained run and the geometric baselines, in worlds of `--world-seed` with the texture samples of
`--texture-seed`. The defaults are the validation worlds (seed 4242, texture seed 3): neither a
training nor an evaluation world, nor their textures, so settings chosen here are chosen without the
evaluation trajectories. `--weights` runs VRL-PAP once per planner.weight_preference, `--carrots`
every planner once per eval.carrot_m, `--route-weights` VRL-PAP once per eval.route.terrain_weight
(its route over its own cost of the site map; carrots and routes are episode inputs, so they share
a compile).

One difference from the main job: the cost calibration (median and spread over typical ground,
`calibrated_cost_fn`) is taken over tiles of the validation campus world instead of the training
demos' tiles, which a run folder does not keep. Writes DIR/validation.json and prints one summary
row per planner, weight and carrot.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np


def parse_arguments(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--config", default="default")
    p.add_argument("--world-seed", type=int, default=4242, help="seed of the worlds (the main job's: eval.world_seed)")
    p.add_argument("--texture-seed", type=int, default=3, help="eval.texture_seed of the worlds")
    p.add_argument("--experiments", default="campus,park,extended")
    p.add_argument("--planners", default="vrlpap,annotated_geometric,pure_geometric")
    p.add_argument("--weights", default=None, help="VRL-PAP's planner.weight_preference values, comma-separated")
    p.add_argument("--carrots", default=None, help="eval.carrot_m values, comma-separated")
    p.add_argument("--route-weights", default=None, help="VRL-PAP's eval.route.terrain_weight values, comma-separated")
    p.add_argument("--max-seconds", type=float, default=None,
                   help="cap on every episode's time (a smoke test; the tasks stay the main job's)")
    p.add_argument("--save-trajectories", action="store_true",
                   help="also write DIR/trajectories.npz: every trial's driven trajectory, carries and route")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="config override (repeatable)")
    return p.parse_args(argv)


def floats(text: str | None, default: float) -> list[float]:
    return [default] if text is None else [float(x) for x in text.split(",")]


def summary_row(experiment: str, runs: list[dict], rows: list[dict]) -> dict:
    """One planner setting's figures over an experiment's trials (runs: episode summaries, rows: their
    trial_metrics)."""
    keys = ("hausdorff_m", "off_path_s", "within_1m_fraction", "cost_ratio")
    mean = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    reasons = {k: sum(run["intervention_reasons"][k] for run in runs) for k in runs[0]["intervention_reasons"]}
    return {"experiment": experiment, "trials": len(rows), **mean,
            "interventions_per_trial": float(np.mean([r["interventions"] for r in rows])),
            "intervention_reasons": reasons, "reached": float(np.mean([r["reached"] for r in rows]))}


def main(argv=None) -> int:
    args = parse_arguments(argv)

    from sim.config import load_experiment_config
    from sim.eval.episode import closed_loop_config, concat_inputs
    from sim.eval.evaluation import (
        Contender,
        driving_experiment,
        make_bench,
        run_batch,
        task_guides,
        task_inputs,
        trial_metrics,
    )
    from vrlpap_jax.inference import load_run

    overrides = [f"eval.texture_seed={args.texture_seed}", *args.set]
    config = closed_loop_config(load_experiment_config(args.config, overrides))
    bench = make_bench(config, args.out)
    run = load_run(args.run)
    stats = validation_calibration(config, run, args.world_seed)

    groups = planner_groups(args, config, bench.camera, run, stats)
    summary, tracks, t0 = [], {}, time.time()
    for experiment in args.experiments.split(","):
        world, tasks, trials, seconds = driving_experiment(config, experiment, args.world_seed)
        seconds = seconds if args.max_seconds is None else min(seconds, args.max_seconds)
        guides = {}  # one plan per route kind and route weight (the site cost is the same for every VRL-PAP weight)
        for planner, params, settings in groups:
            inputs = []
            inputs_guides = []
            for s in settings:
                contender = Contender(s.name, planner, params, carrot_m=s.carrot, route=s.route)
                key = (s.route, planner.geometric, s.route_weight)
                if key not in guides:
                    routed = config if s.route_weight is None else with_route_weight(config, s.route_weight)
                    guides[key] = task_guides(world, contender, tasks, routed)
                inputs.append(task_inputs(bench, world, contender, tasks, trials, bench.keys[experiment],
                                          guides[key])[0])
                inputs_guides.append(guides[key])
            runs = run_batch(bench, world, planner, params, concat_inputs(inputs), seconds)
            per_setting = len(tasks) * trials
            for j, s in enumerate(settings):
                mine = runs[j * per_setting:(j + 1) * per_setting]
                rows = [trial_metrics(mine[i * trials + k], task, world, config.eval.within_m)
                        for i, task in enumerate(tasks) for k in range(trials)]
                summary.append({"planner": s.name, "weight_preference": s.weight, "carrot_m": s.carrot,
                                "route_weight": s.route_weight, **summary_row(experiment, mine, rows)})
                print_row(summary[-1], time.time() - t0)
                tracks.update(trial_tracks(f"{experiment}/{len(summary) - 1}", tasks, trials, mine, inputs_guides[j]))
            (args.out / "validation.json").write_text(json.dumps(record(args, stats, summary), indent=2))
            if args.save_trajectories:
                np.savez_compressed(args.out / "trajectories.npz", **tracks)
    return 0


def validation_calibration(config, run, world_seed: int) -> dict:
    """`cost_statistics` of a trained run over valid tile patches of the campus of `world_seed` (a run
    folder does not keep the training demos' tiles, which the main job calibrates on)."""
    import jax
    import jax.numpy as jnp

    from sim.eval.evaluation import cost_statistics, eval_world
    from sim.eval.report import survey_poses
    from sim.world.render import base_from_camera_of, camera_rays, render_rays
    from vrlpap_jax.calibration import calibration_from_config
    from vrlpap_jax.projection import tile_frame

    calibration = calibration_from_config(config.camera)
    camera = calibration.camera()
    campus = eval_world(config, "campus", world_seed)
    rays = camera_rays(camera, jnp.asarray(base_from_camera_of(calibration)))
    tile = jax.jit(lambda pose: tile_frame(camera, render_rays(rays, campus, pose), config.tiles))
    tiles = []
    for pose in survey_poses(campus, 3.0)[::7]:
        t = tile(jnp.asarray(pose))
        tiles.append(np.asarray(t.patches)[np.asarray(t.validity) >= config.tiles.patch.min_validity])
    return cost_statistics(run.cost, run.params, np.concatenate(tiles))


def trial_tracks(prefix: str, tasks, trials: int, runs: list[dict], guides: list[np.ndarray]) -> dict:
    """{PREFIX/taskI/trialK/(trajectory, carried, route, reference): array} of one setting's trials."""
    out = {}
    for i, task in enumerate(tasks):
        for k in range(trials):
            run = runs[i * trials + k]
            name = f"{prefix}/task{i}/trial{k}"
            out |= {f"{name}/trajectory": run["trajectory"], f"{name}/carried": run["carried"],
                    f"{name}/route": guides[i], f"{name}/reference": task.reference}
    return out


@dataclasses.dataclass(frozen=True)
class Setting:
    """One planner setting of a batch: name, weight_preference (None: geometric), carrot, route kind,
    eval.route.terrain_weight (None: geometric, no site cost)."""

    name: str
    weight: float | None
    carrot: float
    route: str
    route_weight: float | None


def planner_groups(args, config, camera, run, stats) -> list[tuple]:
    """[(planner, params, [Setting])]: settings that share a planner (and its params) share one batch,
    every carrot and route weight of it, and both geometric baselines."""
    from sim.eval.evaluation import calibrated_cost_fn
    from vrlpap_jax.planner import make_planner

    geometric = make_planner(config.planner, None, None, config.tiles)
    carrots = floats(args.carrots, config.eval.carrot_m)
    route_weights = floats(args.route_weights, config.eval.route.terrain_weight)
    groups = []
    for name in args.planners.split(","):
        if name == "vrlpap":
            for w in floats(args.weights, config.planner.weight_preference):
                settings = dataclasses.replace(config.planner, weight_preference=w)
                planner = make_planner(settings, camera, calibrated_cost_fn(run.cost, settings.uncertainty_cost),
                                       config.tiles)
                groups.append((planner, {"model": run.params, **stats},
                               [Setting(name, w, c, "occupancy", r) for c in carrots for r in route_weights]))
        else:
            route = "annotated" if name == "annotated_geometric" else "occupancy"
            if not groups or groups[-1][0] is not geometric:
                groups.append((geometric, None, []))
            groups[-1][2].extend(Setting(name, None, c, route, None) for c in carrots)
    return groups


def print_row(r: dict, elapsed_s: float) -> None:
    print(f"{r['experiment']:9s} {r['planner']:20s} w {r['weight_preference']!s:5s} carrot {r['carrot_m']:g} "
          f"route w {r['route_weight']!s:5s} Hausdorff {r['hausdorff_m']:6.2f}  off-path {r['off_path_s']:5.1f} s  "
          f"within 1 m {r['within_1m_fraction']:.2f}  person's cost {r['cost_ratio']:.3f}  "
          f"interventions/trial {r['interventions_per_trial']:.2f}  "
          f"{r['intervention_reasons']}  reached {r['reached']:.2f}  ({elapsed_s:.0f} s)", flush=True)


def with_route_weight(config, weight: float):
    """config with eval.route.terrain_weight = weight."""
    route = dataclasses.replace(config.eval.route, terrain_weight=weight)
    return dataclasses.replace(config, eval=dataclasses.replace(config.eval, route=route))


def record(args, stats: dict, summary: list[dict]) -> dict:
    return {"run": str(args.run), "world_seed": args.world_seed, "texture_seed": args.texture_seed,
            "overrides": args.set, "calibration": stats, "summary": summary}


if __name__ == "__main__":
    raise SystemExit(main())
