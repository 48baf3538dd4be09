"""Time to build a site-map route grid (`sim.eval.route.route_grid` priced by a planner's own cost of an
orthophoto): cold (every jit compiled afresh, as each grid was before the site map's jits were made
module-level) and warm (a later grid of a run: another planner or world of the same photo size).

    python -m bench.bench_site_map [--size-m 140] [--cells 0.5,0.25] [--repeats 2] [--out FILE.json]

The planner is the default config's f_vis and J_c at random weights: the timing does not depend on
what they learned. Prints one row per cell size and writes the rows with the device and commit.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import numpy as np


def parse_arguments(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size-m", type=float, default=140.0, help="side of the park (the main job's lap: 140 m)")
    p.add_argument("--cells", default="0.5,0.25", help="eval.route.site_cell_m values, comma-separated")
    p.add_argument("--repeats", type=int, default=2, help="warm grids timed per cell size (the median is shown)")
    p.add_argument("--out", default=None, help="JSON file for the rows")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_arguments(argv)

    from bench.common import report
    from sim.config import load_experiment_config
    from sim.eval.evaluation import eval_world
    from sim.eval.route import route_grid
    from sim.eval.site_map import site_cost_fn
    from vrlpap_jax.models import init_params, model_functions

    config = load_experiment_config("default")
    patch = config.tiles.patch
    world = eval_world(config, "park", 4245, size_m=args.size_m)
    cost_fn = model_functions(patch.size_px, config.model).cost
    params = init_params(jax.random.key(0), patch.size_px, config.model)

    cost = site_cost_fn(world, patch, cost_fn, params, config.sim.render)

    def seconds(route):
        start = time.perf_counter()
        grid = route_grid(world, route, cost)
        return time.perf_counter() - start, int((~grid.forbidden).sum())

    rows = []
    for cell in (float(c) for c in args.cells.split(",")):
        route = dataclasses.replace(config.eval.route, site_cell_m=cell)
        jax.clear_caches()
        cold, cells = seconds(route)
        warm = float(np.median([seconds(route)[0] for _ in range(args.repeats)]))
        rows.append({"site_cell_m": cell, "free_cells": cells, "cold_s": round(cold, 2), "warm_s": round(warm, 2),
                     "cold_over_warm": round(cold / warm, 2)})
    report("site map route grid", rows, ["site_cell_m", "free_cells", "cold_s", "warm_s", "cold_over_warm"], args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
