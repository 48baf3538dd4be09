"""What the report says about the protocol: how each planner was set up, how many trials ran, what
differs from the paper's protocol and why, and how every weight and threshold was chosen.

Plain text built from the resolved config and the results, so the report never describes a
setup other than the one that ran.
"""

from __future__ import annotations

import functools

from sim.world.worlds import DEFAULT_FRICTION


def sensor_line(config) -> str:
    lidar, odom = config.sim.lidar_noise, config.sim.odometry
    slips = ", ".join(f"×{1 + odom.slip_gain * (1 / DEFAULT_FRICTION[c] - 1):.2f} on {c}"
                      for c in ("pavers", "grass", "mud"))
    return (f"Sensors: lidar range noise σ = {lidar.range_std_m:g} m and {lidar.dropout_rate:.0%} dropouts per "
            f"return; odometry drift (scale bias {odom.scale_bias:g}, heading bias {odom.heading_bias_per_m:g} "
            f"rad/m, random walk) times the terrain slip 1 + {odom.slip_gain:g} (1/friction − 1) ({slips}). "
            f"Wheels: each wheel's speed misses its command by σ = {config.sim.wheel_speed_std:.0%} per control "
            f"period. Each trial draws its own noise, camera exposure, odometry and wheel errors; trial k of "
            f"every planner uses the "
            f"same seed (paired trials).")


def planner_setup(config, training: dict) -> list[str]:
    """One bullet per planner: what it knows and how it is steered."""
    ev = config.eval
    route = (f"the shortest path over a {ev.route.cell_m:g} m occupancy grid of the obstacles (cells "
             f"{ev.route.clearance_m:g} m clear, no terrain annotation), string-pulled")
    own = route
    if ev.route.terrain_weight > 0:
        median = ev.route.cost_median_cells
        filtered = f", median-filtered over {median} x {median} cells" if median > 1 else ""
        grid = ("the same grid" if ev.route.site_cell_m == ev.route.cell_m
                else f"the same grid at {ev.route.site_cell_m:g} m cells")
        own = (f"the cheapest path over {grid}, a metre costing 1 + {ev.route.terrain_weight:g} x its own "
               f"cost of an orthophoto of the site{filtered} (no terrain annotation), string-pulled")
    seg_costs = ", ".join(f"{k} {v:g}" for k, v in training.get("segmentation_costs", {}).items())
    return [
        f"- **vrlpap**: f_vis and J_c trained on {training['demos']} unlabelled demos "
        f"({training['driving_s']:.0f} s of driving) in {', '.join(training['worlds'])} worlds; costs "
        f"calibrated on training tiles; route: {own}.",
        f"- **segmentation**: a per-patch classifier (f_vis's backbone) trained on its own labelled site "
        f"({', '.join(training.get('segmentation_worlds', []))}, texture seed "
        f"{ev.segmentation.labelled_texture_seed}); classes and a person's costs: {seg_costs}; it has no class "
        f"for {', '.join(training.get('segmentation_unknown', []))}; route: as vrlpap.",
        "- **annotated_geometric**: the geometric planner (no terrain cost) on a navigation graph drawn "
        "along the path classes (sidewalks; park trails).",
        f"- **pure_geometric**: the geometric planner on {route}.",
        f"- All four: the same arc planner and safety operator, and one carrot follower: the local "
        f"planner's goal is the route point {ev.carrot_m:g} m ahead of the robot's progress along its route.",
    ]


def protocol_changes(config) -> list[str]:
    """What differs from the paper's protocol, and why."""
    ev = config.eval
    op = ev.operator
    return [
        "- Simulated worlds and an MJX Jackal instead of a real campus; a hidden-preference demonstrator "
        "drives the demos and gives the reference route (no person in the loop).",
        "- Segmentation: the paper's FCHarDNet pre-trained on RUGD becomes a per-patch classifier trained "
        "on simulated labelled worlds with other seeds and texture samples (the same idea: labels from "
        "elsewhere, a class list that lacks some terrain of the site, costs a person assigned).",
        f"- The safety operator is a rule: it steps in on a collision, on unsafe terrain or after "
        f"{op.stuck_s:g} s without {op.progress_m:g} m of progress along the robot's own route, and puts the "
        f"robot back on that route {op.recovery_ahead_m:g} m past its farthest progress. Metrics are over "
        "driven motion only: the carried jump is cut out of the trajectory, so a planner gains nothing from a "
        "carry.",
        "- The distance CDF and the share within 1 m are shares of the distance driven (samples every "
        "0.1 m along the driven pieces), not of the time.",
        "- Routes for VRL-PAP, segmentation and pure geometric come from an occupancy grid, not a "
        "hand-drawn navigation graph (a robot would have the map, not the desirable paths)."
        + (f" VRL-PAP and segmentation weigh it by their own cost of an orthophoto of the site "
           f"(eval.route.terrain_weight = {ev.route.terrain_weight:g}): the paper's VRL-PAP is a local planner "
           "only, so here the learned cost also picks the global route, as a robot with an aerial picture of "
           "its site would use it." if ev.route.terrain_weight > 0 else ""),
        f"- Extended run: one lap around a {ev.extended_world_size_m:g} m park through {ev.extended_goals} "
        f"goals (reference >= {ev.extended_min_reference_m:g} m), run for all four planners.",
    ]


def choices(config) -> list[str]:
    """How weights and thresholds were chosen (never on evaluation trajectories)."""
    chosen = validated_config()
    return [
        "- Sensor noise (lidar σ, dropout rate), the wheels' speed error, the segmentation cost table and the "
        "occupancy route's cell and clearance were set before any evaluation run, from the robot's size (footprint "
        "about 0.5 m × 0.43 m) and the worlds' friction table; none was tuned. The slip gain was lowered from "
        "3 to 1 on a physics test (a 4 s drive on mud must stay within 0.3 m of the truth), not on an "
        "evaluation.",
        "- The learned and segmentation costs are put on the planner's scale with statistics of training "
        "tiles (frames of the training demos), never of evaluation worlds.",
        f"- planner.weight_preference = {config.planner.weight_preference:g} and eval.carrot_m = "
        f"{config.eval.carrot_m:g} m{run_note(config, 'planner.weight_preference', 'eval.carrot_m')}. The default "
        f"config's pair ({chosen.planner.weight_preference:g}, {chosen.eval.carrot_m:g} m) was chosen on the "
        "validation worlds (campus and park seed 4242 with texture seed 3, and the lap of park seed 4245: neither "
        "training nor evaluation worlds) among weights 8, 16 × carrots 2, 4, 6 m with a trained run of that config, "
        "by the fewest interventions over the campus trajectories, the park trajectories and the lap "
        "(`python -m bench.validation_check --weights 8,16 --carrots 2,4,6 --planners vrlpap`; the sweep's "
        "table is in docs/evaluation.md, 'How settings were chosen'). The full config's weight 8 comes from an "
        "earlier sweep of tiny runs (commit 7ae368a).",
        f"- eval.route.terrain_weight = {config.eval.route.terrain_weight:g}"
        f"{run_note(config, 'eval.route.terrain_weight')}: the default {chosen.eval.route.terrain_weight:g} was "
        "chosen between 2 and 4 (4 had been chosen among 0, 2, 4, 8 at commit e206672) with the main job's run at "
        "commit 558af30, after the demonstrator's references were made to cross open ground straight: on the "
        "validation campus and park (seed 4242) and three validation laps (park seeds 4245, 5245, 6245), by the "
        "fewest interventions in all (2 against 3), then campus off-path time (a tie) "
        "(`python -m bench.validation_check --route-weights 2,4 --planners vrlpap`, with `--world-seed 5242` and "
        "`6242 --experiments extended`; docs/evaluation.md, 'The reference crosses open ground straight').",
        f"- Edge margins: sim.demonstrator.edge_clearance_m = "
        f"{config.sim.demonstrator.edge_clearance_m:g} m, eval.route.edge_clearance_m = "
        f"{config.eval.route.edge_clearance_m:g} m; the planner's recovery: "
        f"backup_m = {config.planner.backup_m:g} m, turn_within_rad = {config.planner.turn_within_rad:.2f}, "
        f"turn_beyond_rad = {config.planner.turn_beyond_rad:.2f}{run_note(config, *EDGE_AND_RECOVERY)}. The "
        f"default config's values ({chosen.sim.demonstrator.edge_clearance_m:g} m; {chosen.planner.backup_m:g} m, "
        f"{chosen.planner.turn_within_rad:.2f}, {chosen.planner.turn_beyond_rad:.2f}) were chosen on nine "
        "validation laps (park seeds 4245-12245, texture seed 3) with two trained runs, by rules written before the "
        "laps: fewer interventions, and the share within 1 m at most 0.02 lower (docs/evaluation.md, 'The map's "
        "edge on nine validation laps', 'The recovery and a turn towards a goal behind').",
        f"- eval.route.site_cell_m = {config.eval.route.site_cell_m:g} m and eval.route.cost_median_cells = "
        f"{config.eval.route.cost_median_cells}{run_note(config, *SITE_ROUTE)} "
        "(VRL-PAP's and segmentation's route grid, its site cost median-filtered over that many cells a side "
        f"before the route is planned; 1: off). The default config's {chosen.eval.route.site_cell_m:g} m and "
        f"{chosen.eval.route.cost_median_cells} were chosen on the nine validation laps and the validation campus "
        "and park with the main job's trained run, by rules written before the laps: no more interventions, the "
        "laps' share within 1 m 0.02 higher than the setting before (docs/evaluation.md, 'The site cost's "
        "scatter', 'Finer route cells with a wider median').",
    ]


# The fields of a choices() line chosen together on the validation laps.
SITE_ROUTE = ("eval.route.site_cell_m", "eval.route.cost_median_cells")
EDGE_AND_RECOVERY = ("sim.demonstrator.edge_clearance_m", "eval.route.edge_clearance_m", "planner.backup_m",
                     "planner.turn_within_rad", "planner.turn_beyond_rad")


@functools.cache
def validated_config():
    """The default experiment config: every value the report calls validated is its value."""
    from sim.config import load_experiment_config  # here, not above: sim.config imports the evaluation

    return load_experiment_config("default")


def run_note(config, *fields: str) -> str:
    """' (set for this run, ...)' where a dotted field differs from the default config's (validated) value."""
    chosen = validated_config()

    def value(c, path):
        return functools.reduce(getattr, path.split("."), c)

    same = all(value(config, f) == value(chosen, f) for f in fields)
    return "" if same else " (set for this run, not the validated value)"

