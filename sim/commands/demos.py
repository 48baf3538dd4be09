"""`vrlpap demos`: simulated demonstrations (MJX Jackal driven by hidden terrain preferences)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from sim.commands import WORLD_CHOICES, add_experiment_arguments, experiment_config_from_args
from vrlpap_jax.arguments import check_output, duration_s, non_negative_int, positive_int
from vrlpap_jax.errors import VrlpapError


def register_demos(sub) -> None:
    p = sub.add_parser(
        "demos", help="generate simulated demonstrations (MJX Jackal driven by hidden terrain preferences)",
        description="Simulates a Jackal driven by a hidden-preference demonstrator through procedural terrain "
                    "worlds and writes the demos in the on-disk demo format (frames, timestamps, odometry, "
                    "calibration, provenance; ground truth as evaluation-only metadata), a picture per demo, "
                    "and the resolved config next to them.")
    p.add_argument("--world", help=f"world kind: {', '.join(WORLD_CHOICES)} (default: the config's sim.world)")
    p.add_argument("--num", type=positive_int, default=16, help="number of demos (default 16)")
    p.add_argument("--seconds", type=duration_s,
                   help="episode length in seconds (default: the config's sim.episode_s)")
    p.add_argument("--out", type=Path, required=True, help="output directory (one sub-directory per demo)")
    p.add_argument("--seed", type=non_negative_int,
                   help="run seed: worlds, routes and noise derive from it (default: config seed)")
    p.add_argument("--terrain", action="append", default=[], metavar="NAME=FOLDER",
                   help="texture of terrain class NAME from a folder of top-down photos (repeatable)")
    p.add_argument("--cost", action="append", default=[], metavar="NAME=VALUE",
                   help="hidden cost per metre of terrain class NAME for the demonstrator (repeatable)")
    p.add_argument("--overwrite", action="store_true", help="write into an --out that holds files already, "
                                                            "replacing demos that exist there")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run into the same --out (same config): keep the demos it wrote, "
                        "simulate the rest")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--cpu-devices", type=positive_int,
                   help="on a CPU, JAX devices to shard the robots over (default: one per core; 1: a single "
                        "device)")
    add_experiment_arguments(p)
    p.set_defaults(run=run_demos)


def demos_config(args: argparse.Namespace):
    """The resolved Config: the config file, --set overrides, then the dedicated flags."""
    config = experiment_config_from_args(args)
    sim = config.sim
    changes = {}
    if args.world is not None:
        changes["world"] = args.world
    if args.seconds is not None:
        if not args.seconds > 0:
            raise VrlpapError(f"--seconds {args.seconds}: expected a positive episode length in seconds")
        changes["episode_s"] = float(args.seconds)
    if args.terrain:
        changes["terrain"] = (*sim.terrain, *args.terrain)
    if args.cost:
        changes["costs"] = (*sim.costs, *args.cost)
    config = dataclasses.replace(config, sim=dataclasses.replace(sim, **changes))
    if args.seed is not None:
        config = dataclasses.replace(config, seed=int(args.seed))
    from vrlpap_jax.validate import validate_config

    return validate_config(config)  # the flags are config fields too


def check_same_config(path: Path, config) -> None:
    """--resume: the interrupted run's resolved config must be this one (else the demos would mix)."""
    from vrlpap_jax.config import config_to_dict

    if not path.is_file():
        raise VrlpapError(f"{path}: missing; --resume continues a `vrlpap demos` run into the same --out")
    try:
        saved = json.loads(path.read_text())["config"]
    except (ValueError, KeyError, TypeError) as e:
        raise VrlpapError(f"{path}: damaged (expected the config JSON `vrlpap demos` writes: {e})") from e
    current = json.loads(json.dumps(config_to_dict(config), default=str))
    diffs = _differences(saved, current)
    if diffs:
        raise VrlpapError(f"{path}: --resume with another config than the interrupted run "
                          f"({'; '.join(diffs[:4])}); pass the same --config/--set/flags, or choose another --out")


def _differences(saved, current, where: str = "") -> list[str]:
    if isinstance(saved, dict) and isinstance(current, dict):
        return [d for k in sorted(set(saved) | set(current))
                for d in _differences(saved.get(k), current.get(k), f"{where}.{k}" if where else k)]
    return [] if saved == current else [f"{where}: run {saved!r}, now {current!r}"]


def device_summary() -> str:
    import jax

    return f"{len(jax.devices())} {jax.devices()[0].platform.upper()} devices"


def run_demos(args: argparse.Namespace) -> int:
    from vrlpap_jax.host_devices import split_cpu

    split_cpu(args.cpu_devices)  # before JAX's first computation
    config = demos_config(args)
    if args.num < 1:
        raise VrlpapError(f"--num {args.num}: expected at least one demo")
    if args.resume and args.overwrite:
        raise VrlpapError("pass only one of --resume (keep the demos written) and --overwrite (replace them)")
    from vrlpap_jax.interrupt import remove_stale

    remove_stale(args.out)  # what a killed run left (staging folders, temps) is not an output
    if args.resume:
        check_same_config(args.out / "config.json", config)
    elif not args.overwrite:
        check_output(args.out, False, other_choice=", --resume to continue an interrupted run,")

    from sim.demos.generate import generate_to_disk, plan_demos, world_options
    from vrlpap_jax.config import save_config
    from vrlpap_jax.io.atomic import atomic_write_text

    world_options(config.sim)  # bad world names, class names, folders and costs fail before any work
    start = time.perf_counter()
    show = not args.no_progress
    plan = plan_demos(config, args.num, progress=(lambda m: print(m, flush=True)) if show else None)
    print(f"planned {len(plan.tasks)} demos in {time.perf_counter() - start:.1f} s; simulating "
          f"{config.sim.episode_s:g} s episodes at {config.sim.physics_hz} Hz physics, "
          f"{config.sim.camera_hz} Hz camera ({plan.calibration.width}x{plan.calibration.height}) on "
          f"{device_summary()}", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    save_config(config, args.out / "config.json")
    sim_start = time.perf_counter()
    paths = generate_to_disk(plan, args.out, progress=show, overwrite=args.overwrite, resume=args.resume)
    wall = time.perf_counter() - sim_start
    from vrlpap_jax.io.demo import load_demo

    demos = [load_demo(p) for p in paths]
    simulated = sum(d.duration_s for d in demos)
    summary = {"demos": [str(p) for p in paths], "num_demos": len(paths), "world": config.sim.world,
               "seed": config.seed, "simulated_s": round(simulated, 2), "wall_s": round(wall, 2),
               "reached_goal": sum(bool(d.provenance.get("reached_goal")) for d in demos)}
    atomic_write_text(args.out / "summary.json", json.dumps(summary, indent=2))
    print(f"wrote {len(paths)} demos ({simulated:.0f} s of driving, {summary['reached_goal']} reached their goal) "
          f"to {args.out} in {wall:.0f} s; resolved config: {args.out / 'config.json'}")
    return 0
