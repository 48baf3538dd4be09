"""What an evaluation rollout costs beside driving: the episode program's compile, shared or not,
and the metrics' point lookups, eager or jitted.

    python -m bench.bench_rollouts [--experiment campus] [--out FILE.json]

Drives the main job's trajectories of one driving experiment (default config, its evaluation world)
with the two geometric baselines, which share one planner: annotated geometric first, then pure
geometric with its routes padded to the annotated ones' length (`run_contenders`: the compile is
shared) and with its routes as they are (another length: compiled again). Then prices pure
geometric's trials under the hidden costs (`run_cost_ratio`, part of `trial_metrics`) with the
lookups jitted over padded sizes (`at_host_points`, as the evaluation does) and eagerly, as the
evaluation did before (every new number of points compiled their ops again). Geometric planners need no trained run;
the costs of a learned planner's compile are of the same kind.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def parse_arguments(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--experiment", default="campus", help="campus, park or extended (sim.eval.evaluation)")
    p.add_argument("--out", default=None, help="JSON file for the rows")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_arguments(argv)

    import tempfile

    import jax
    import jax.numpy as jnp
    import numpy as np

    from bench.common import report
    from sim.config import load_experiment_config
    from sim.eval import evaluation as ev
    from sim.eval.episode import closed_loop_config
    from sim.eval.metrics import run_cost_ratio
    from sim.world.worlds import at_host_points, cost_at
    from vrlpap_jax.planner import make_planner

    config = closed_loop_config(load_experiment_config("default"))
    bench = ev.make_bench(config, Path(tempfile.mkdtemp(prefix="bench_rollouts_")))
    world, tasks, trials, seconds = ev.driving_experiment(config, args.experiment, config.eval.world_seed)
    geometric = make_planner(config.planner, None, None, config.tiles)
    carrot_m = config.eval.carrot_m
    annotated = ev.Contender("annotated_geometric", geometric, None, carrot_m=carrot_m, route="annotated")
    pure = ev.Contender("pure_geometric", geometric, None, carrot_m=carrot_m)
    guides = {c.name: ev.task_guides(world, c, tasks, config) for c in (annotated, pure)}
    padded = max(len(g) for routes in guides.values() for g in routes)
    key = bench.keys[args.experiment]

    def drive(contender, guide_points):
        inputs, _ = ev.task_inputs(bench, world, contender, tasks, trials, key, guides[contender.name], guide_points)
        start = time.perf_counter()
        summaries = ev.run_batch(bench, world, geometric, None, inputs, seconds)
        return time.perf_counter() - start, summaries

    rows = []
    for name, contender, points in [("annotated geometric (compiles)", annotated, padded),
                                    ("pure geometric, routes padded to one length", pure, padded),
                                    ("pure geometric, routes as planned", pure, None)]:
        wall, summaries = drive(contender, points)
        rows.append({"step": name, "episodes": len(summaries), "wall_s": round(wall, 2)})
    runs = [(s, tasks[i // trials]) for i, s in enumerate(summaries)]

    def eager_cost(xy):
        return np.asarray(cost_at(world, jnp.asarray(xy, jnp.float32)))

    for name, lookup in [("person's cost of each trial, jitted lookups", lambda xy: at_host_points(cost_at, world, xy)),
                         ("person's cost of each trial, eager lookups", eager_cost)]:
        jax.clear_caches()  # both start cold, as the evaluation meets each new trajectory
        start = time.perf_counter()
        for summary, task in runs:
            run_cost_ratio(summary["pieces"], task.reference, lookup)
        rows.append({"step": name, "episodes": len(runs), "wall_s": round(time.perf_counter() - start, 2)})
    # each slow way over its fast one, measured in this run
    rows[2]["over_fast"] = round(rows[2]["wall_s"] / max(rows[1]["wall_s"], 1e-3), 1)
    rows[4]["over_fast"] = round(rows[4]["wall_s"] / max(rows[3]["wall_s"], 1e-3), 1)
    report(f"rollout overheads ({args.experiment}, {len(tasks)} trajectories x {trials} trials)", rows,
           ["step", "episodes", "wall_s", "over_fast"], args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
