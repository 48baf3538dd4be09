"""`vrlpap plan`: the planner driving the simulated Jackal to a goal (the closed loop of sim/eval/episode.py,
without the safety operator, with pictures)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sim.commands import WORLD_CHOICES, add_experiment_arguments, experiment_config_from_args
from vrlpap_jax.arguments import add_overwrite_argument, check_output, duration_s, finite_float, non_negative_int
from vrlpap_jax.errors import VrlpapError


def register_plan(sub) -> None:
    p = sub.add_parser(
        "plan", help="drive the arc planner closed loop in a simulated world",
        description="Drives the simulated Jackal from a start to a goal with the arc planner (VRL-PAP's learned "
                    "cost from --run, or --geometric without it) and writes the trajectory (npz, CSV), a summary "
                    "(length, time, collisions, seconds on each terrain class), a strip of BEV / cost map / arc "
                    "pictures, the trajectory over the terrain map and the resolved config.")
    p.add_argument("--world", help=f"world kind: {', '.join(WORLD_CHOICES)} (default: the config's sim.world)")
    p.add_argument("--run", dest="run_dir", type=Path, metavar="RUN",
                   help="training run directory (made by `vrlpap train`); needed unless --geometric")
    p.add_argument("--out", type=Path, required=True, help="output directory (created)")
    add_overwrite_argument(p)
    p.add_argument("--start", type=finite_float, nargs=2, metavar=("X", "Y"), help="start in world metres "
                   "(default: a start/goal pair whose straight line crosses costly terrain)")
    p.add_argument("--goal", type=finite_float, nargs=2, metavar=("X", "Y"), help="goal in world metres")
    p.add_argument("--geometric", action="store_true", help="pure geometric planner (no learned cost, no --run)")
    p.add_argument("--seconds", type=duration_s, default=60.0,
                   help="longest drive in simulated seconds (default 60)")
    p.add_argument("--seed", type=non_negative_int, help="world seed and sensor noise (default: the config's seed)")
    p.add_argument("--no-progress", action="store_true", help="no progress lines")
    add_experiment_arguments(p)
    p.set_defaults(run=run_plan)


def run_plan(args: argparse.Namespace) -> int:
    import dataclasses

    import jax
    import numpy as np

    from sim.demos.generate import world_options
    from sim.eval.episode import PictureSpec, closed_loop_config, drive, episode_inputs, episode_spec
    from sim.eval.trajectory_files import write_outputs
    from sim.world import env
    from sim.world.worlds import make_world
    from vrlpap_jax.calibration import calibration_from_config
    from vrlpap_jax.config import save_config

    config = experiment_config_from_args(args)
    check_output(args.out, args.overwrite)
    _check_arguments(args)
    seed = config.seed if args.seed is None else args.seed
    world_kind = args.world or config.sim.world
    config = closed_loop_config(dataclasses.replace(config, sim=dataclasses.replace(config.sim, world=world_kind)))
    world = make_world(config.sim.world, seed, **world_options(config.sim))
    start, goal = _start_and_goal(args, world, seed)
    calibration = calibration_from_config(config.camera)
    camera = calibration.camera()
    sim = env.make_sim(config.sim, calibration)
    planner, params, mode = _planner(args, config, camera)
    spec = episode_spec(config, args.seconds, operator=False, pictures=PictureSpec())
    progress = None if args.no_progress else (lambda line: print(f"vrlpap plan: {line}", flush=True))
    if progress:
        progress(f"{mode} planner in {world.name} (seed {seed}): start {start[0]:.1f} {start[1]:.1f}, "
                 f"goal {goal[0]:.1f} {goal[1]:.1f}, up to {args.seconds:.0f} s")
    args.out.mkdir(parents=True, exist_ok=True)
    save_config(config, args.out / "config.json")
    inputs = jax.tree.map(lambda x: x[0], episode_inputs([start], [goal[None]], [np.stack([start[:2], goal])],
                                                          [jax.random.key(seed)]))
    log = drive(sim, world, planner, params, spec, inputs, camera, progress=progress)
    summary = write_outputs(args.out, log, world, config.planner, start, goal, sim.control_dt_s,
                            {"planner": mode, "world": world.name, "seed": seed,
                             "run": None if args.run_dir is None else str(args.run_dir)})
    terrain = ", ".join(f"{k} {v:.1f} s" for k, v in summary["terrain_s"].items())
    print(f"{'reached' if summary['reached'] else 'did not reach'} the goal: {summary['length_m']:.1f} m in "
          f"{summary['time_s']:.1f} s, {summary['collisions']} collisions; {terrain}")
    print(f"wrote {args.out}/summary.json, trajectory.npz, trajectory.csv, strip.png, map.png, config.json")
    return 0


def _check_arguments(args: argparse.Namespace) -> None:
    if not args.geometric and args.run_dir is None:
        raise VrlpapError("--run RUN is needed (a training run directory), or --geometric for the planner without "
                          "the learned cost")
    if (args.start is None) != (args.goal is None):
        raise VrlpapError("--start X Y and --goal X Y go together (or give neither for a sampled pair)")
    if not args.seconds > 0:
        raise VrlpapError(f"--seconds {args.seconds}: expected a positive duration")


def _start_and_goal(args: argparse.Namespace, world, seed: int):
    """(3,) start pose facing the goal and (2,) goal: the flags, checked against the world, or a sampled pair."""
    import jax.numpy as jnp
    import numpy as np

    from sim.world.worlds import obstacle_distance, sample_start_goal, world_bounds

    if args.start is None:
        start_xy, goal = (np.asarray(p, np.float32) for p in sample_start_goal(world, seed, 1)[0])
    else:
        start_xy, goal = np.asarray(args.start, np.float32), np.asarray(args.goal, np.float32)
        x0, y0, x1, y1 = world_bounds(world)
        for name, xy in (("--start", start_xy), ("--goal", goal)):
            if not (x0 < xy[0] < x1 and y0 < xy[1] < y1):
                raise VrlpapError(f"{name} {xy[0]} {xy[1]}: outside world {world.name!r}, which spans "
                                  f"x {x0}..{x1} m and y {y0}..{y1} m")
        if float(obstacle_distance(world, jnp.asarray(start_xy[None]))[0]) < 0.5:
            raise VrlpapError(f"--start {start_xy[0]} {start_xy[1]}: within 0.5 m of an obstacle in world "
                              f"{world.name!r}; choose a clear start")
    heading = float(np.arctan2(goal[1] - start_xy[1], goal[0] - start_xy[0]))
    return np.array([start_xy[0], start_xy[1], heading], np.float32), goal


def _planner(args: argparse.Namespace, config, camera):
    """(planner, params, mode): the geometric planner, or VRL-PAP with the run's learned cost."""
    import dataclasses

    from vrlpap_jax.planner import make_planner

    if args.geometric:
        return make_planner(config.planner, camera, None, config.tiles), None, "geometric"
    from vrlpap_jax.inference import load_run

    run = load_run(args.run_dir)
    tiles = dataclasses.replace(config.tiles, patch=run.patch)
    return make_planner(config.planner, camera, run.cost, tiles), run.params, "vrlpap"
