"""How close any route can come to the extended lap's reference: the ceiling of the within-1 m goal.

    python -m bench.route_ceiling --out DIR [--world-seeds 4242,5242,6242] [--texture-seed 3]
        [--cells 0.5,0.25] [--run RUN] [--set FIELD=VALUE ...]

For the lap of each world seed (`sim.eval.evaluation.driving_experiment` "extended": the park of
seed + 3, the validation texture samples unless told) it plans the occupancy route of
`sim.eval.route` with the demonstrator's *hidden* costs in their own proportions (a metre costs
1 + HIDDEN_WEIGHT x the hidden cost, so the length term is 1 % of a dirt metre's) at each
`--cells` size, and reports:

- the share of that route within 1 m of the reference (`within_fraction`, as the main job scores
  the route it hands VRL-PAP): what a planner that knew the person's costs would reach;
- per leg (start to goal 1, ..., goal 3 to start), the hidden cost of the route and of the
  reference's leg under the demonstrator's own grid (`path_cost`), how much dearer the route is,
  and the largest distance of the route from the reference: two ways that cost within a few per
  cent of each other and lie metres apart are a tie the person broke, not a preference.

With `--run`, VRL-PAP's own route (its calibrated cost of the site map, `eval.route`; calibrated as
`bench.validation_check` does, on the campus of the same seed) is scored the same way. Hidden costs
are read only to measure; no planner is given them. Writes DIR/route_ceiling.json and prints one
row per lap and route, then one per leg.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import itertools
import json
from pathlib import Path

import numpy as np

HIDDEN_WEIGHT = 100.0


def parse_arguments(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--config", default="default")
    p.add_argument("--world-seeds", default="4242,5242,6242", help="seeds of the worlds (the lap's park is seed + 3)")
    p.add_argument("--texture-seed", type=int, default=3, help="eval.texture_seed of the worlds")
    p.add_argument("--cells", default="0.5,0.25", help="route grid cell sides (m), comma-separated")
    p.add_argument("--run", type=Path, default=None, help="a trained run: also score VRL-PAP's own route")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="experiment config override (e.g. eval.route.cost_median_cells=3), repeatable")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_arguments(argv)

    import jax.numpy as jnp

    from sim.config import load_experiment_config
    from sim.demos.demonstrator import cost_grid, path_cost
    from sim.eval.episode import closed_loop_config
    from sim.eval.evaluation import driving_experiment
    from sim.eval.metrics import lap_legs, leg_comparison, within_fraction
    from sim.eval.route import joined, occupancy_router
    from sim.world.worlds import cost_at
    from vrlpap_jax.geometry import points_every
    from vrlpap_jax.inference import load_run

    overrides = [f"eval.texture_seed={args.texture_seed}", *args.set]
    config = closed_loop_config(load_experiment_config(args.config, overrides))
    run = None if args.run is None else load_run(args.run)
    laps, legs = [], []
    for seed in (int(s) for s in args.world_seeds.split(",")):
        world, (task,), _, _ = driving_experiment(config, "extended", seed)
        stops = [task.start[:2], *task.goals]
        grid = cost_grid(world, config.sim.demonstrator)
        ref_legs = lap_legs(task.reference, stops)

        def hidden(mask, centres, world=world):
            return np.where(mask, np.asarray(cost_at(world, jnp.asarray(centres, jnp.float32))), 0.0)

        planners = [(f"hidden, cell {c:g} m", dataclasses.replace(config.eval.route, cell_m=c,
                                                                  terrain_weight=HIDDEN_WEIGHT), hidden)
                    for c in (float(x) for x in args.cells.split(","))]
        if run is not None:
            planners.append(("VRL-PAP's own", config.eval.route, own_site_cost(config, run, world, seed)))
        for name, route_config, cost in planners:
            router = occupancy_router(world, route_config, cost)
            route_legs = [router(a, b) for a, b in itertools.pairwise(stops)]
            route = joined(route_legs)
            share = within_fraction(points_every(route, 0.1), task.reference, config.eval.within_m)
            laps.append({"lap": seed + 3, "route": name, "within_1m_fraction": share})
            legs += [{"lap": seed + 3, "route": name, **r}
                     for r in leg_comparison(route_legs, ref_legs, functools.partial(path_cost, grid))]
            print(f"lap {seed + 3}  {name:22s} within 1 m {share:.2f}", flush=True)
    print(f"{'lap':>5s} {'route':22s} {'leg':>3s} {'route cost':>10s} {'reference':>9s} {'dearer':>7s} "
          f"{'farthest m':>10s}")
    for r in legs:
        print(f"{r['lap']:5d} {r['route']:22s} {r['leg']:3d} {r['route_cost']:10.1f} {r['reference_cost']:9.1f} "
              f"{r['route_dearer']:+7.1%} {r['farthest_m']:10.1f}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "route_ceiling.json").write_text(json.dumps({"hidden_weight": HIDDEN_WEIGHT, "laps": laps,
                                                             "legs": legs}, indent=2))
    return 0


def own_site_cost(config, run, world, world_seed: int):
    """The site cost VRL-PAP routes over in `world` (`sim.eval.evaluation.site_cost`), calibrated as
    `bench.validation_check` calibrates for `world_seed` (over tiles of that seed's campus)."""
    from bench.validation_check import validation_calibration
    from sim.eval.evaluation import Contender, calibrated_cost_fn, site_cost
    from vrlpap_jax.calibration import calibration_from_config
    from vrlpap_jax.planner import make_planner

    stats = validation_calibration(config, run, world_seed)
    planner = make_planner(config.planner, calibration_from_config(config.camera).camera(),
                           calibrated_cost_fn(run.cost, config.planner.uncertainty_cost), config.tiles)
    return site_cost(world, Contender("vrlpap", planner, {"model": run.params, **stats}), config)


if __name__ == "__main__":
    raise SystemExit(main())
