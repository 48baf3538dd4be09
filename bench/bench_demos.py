"""Demo generation throughput: simulated seconds per wall second.

Physics at 100 Hz (MJX), camera frames at 10 Hz rendered at 640x360 and 1280x720 (image scales
0.5 and 1.0 of the built-in Jackal camera), lidar and odometry every frame, for 1..N robots (one
episode per robot, sharded over the local devices). Two rates per setting:
  - memory: frames produced in device memory (the chunked scan alone, outputs not fetched);
  - disk: the full path of `vrlpap demos` after planning: fetch, PNG encoding by a thread pool,
    `write_demo` with ground truth (pictures off; demos end when their goal is reached).
Compile time is reported separately (the first call); the rates are of a second, warm run.

World generation and route planning are host work done once per world and are not timed:
robots cycle over `--distinct-worlds` worlds (each with its own planned episodes, each robot its
own noise), so 4096 robots do not need 4096 generated worlds.

    python -m bench.bench_demos                                  # CPU default: short, 1 and 4 robots
    python -m bench.bench_demos --worlds 1 64 512 4096 --seconds 20 --out bench/demos_gpu.json
    python -m bench.bench_demos --scales 0.25 0.5 --worlds 1 --no-disk --compare-reference

--compare-cpu-devices 1 2 runs the whole benchmark once per CPU device count, each in its own
process (JAX fixes its devices at start), and prints each setting's rate against the first count's:
on a CPU-only host demo generation shards its robots over one device per core (`vrlpap demos
--cpu-devices`, `vrlpap_jax.host_devices`).

--compare-reference runs every setting twice, with the frozen renderer of before the fast path
(sim/world/render_reference.py) and with sim/world/render.py, one after the other in the same process, and
prints the ratio of the two rates (on shared cores, wall-clock rates alone say little).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import itertools
import json
import math
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

import sim.demos.generate
import sim.world.env
from sim.config import load_experiment_config
from sim.demos.demonstrator import choose_episodes, cost_grid
from sim.demos.generate import DemoTask, Plan, batch_runner, generate_to_disk, padded_batch, world_options
from sim.world.worlds import make_world
from vrlpap_jax.calibration import calibration_from_config
from vrlpap_jax.host_devices import split_cpu


def make_plan(config, robots: int, distinct_worlds: int, episodes_per_world: int, seed: int = 0) -> Plan:
    """One batch of `robots` tasks cycling over distinct worlds and their planned episodes."""
    sim = config.sim
    options = world_options(sim)
    worlds, episodes = [], []
    for w in range(min(distinct_worlds, robots)):
        world = make_world(sim.world, seed * 1000 + w, **options)
        worlds.append(world)
        episodes.append(choose_episodes(world, seed * 1000 + w, min(episodes_per_world, robots), sim.demonstrator,
                                        sim.episode_s, cost_grid(world, sim.demonstrator)))
    tasks = []
    for i in range(robots):
        w = i % len(worlds)
        k = i // len(worlds)
        tasks.append(DemoTask(index=i, world_index=w, world_seed=seed * 1000 + w, episode_index=k,
                              episode=episodes[w][k % len(episodes[w])]))
    return Plan(config=config, seed=seed, calibration=calibration_from_config(config.camera),
                batches=((tuple(worlds), tuple(tasks)),))


@contextlib.contextmanager
def renderer(name: str):
    """Demo generation renders with `name`: "fast" (sim/world/render.py) or "reference" (the frozen
    sim/world/render_reference.py, with its own camera rays)."""
    sim.demos.generate._cached_runner.cache_clear()  # a runner compiled with the other renderer
    if name == "fast":
        yield
        return
    from sim.world import render_reference

    fast = sim.world.env.camera_rays, sim.world.env.render_rays
    sim.world.env.camera_rays, sim.world.env.render_rays = render_reference.camera_rays, render_reference.render_rays
    try:
        yield
    finally:
        sim.world.env.camera_rays, sim.world.env.render_rays = fast
        sim.demos.generate._cached_runner.cache_clear()


def time_memory(plan: Plan, num_frames: int) -> tuple[float, float, float]:
    """(first-call seconds incl. compile, warm wall seconds, warm CPU seconds of this process) of
    simulating the batch in device memory. CPU time matters on shared cores: wall time there
    depends on what else runs."""
    worlds, tasks = plan.batches[0]
    runner = batch_runner(plan.config, padded_batch(len(tasks)))
    last = []

    def keep(first, out, carry):
        last[:] = [out]

    times = []
    for _ in range(2):
        start, cpu = time.perf_counter(), time.process_time()
        carry, _ = runner.run(worlds, tasks, plan.seed, keep, fetch=False, stop_when_done=False,
                              num_frames=num_frames)
        jax.block_until_ready((carry, last))
        times.append((time.perf_counter() - start, time.process_time() - cpu))
    return times[0][0], times[1][0], times[1][1]


def time_disk(plan: Plan) -> tuple[float, float]:
    """(wall seconds, simulated seconds written) of generate_to_disk (warm: compiled already)."""
    from vrlpap_jax.io.demo import load_demo

    out = Path(tempfile.mkdtemp(prefix="bench_demos_"))
    try:
        start = time.perf_counter()
        paths = generate_to_disk(plan, out, progress=False)
        wall = time.perf_counter() - start
        simulated = sum(load_demo(p).duration_s + 1.0 / plan.config.sim.camera_hz for p in paths)
        return wall, simulated
    finally:
        shutil.rmtree(out, ignore_errors=True)


def compare_cpu_devices(args, argv: list[str]) -> int:
    """The benchmark once per CPU device count (a subprocess each, with this call's other arguments),
    then each row's rate against the first count's row of the same setting."""
    passed, skipping = [], False
    for token in argv:  # drop --compare-cpu-devices and its counts; later --cpu-devices / --out win
        skipping = token == "--compare-cpu-devices" or (skipping and token.isdigit())
        if not skipping:
            passed.append(token)
    docs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.compare_cpu_devices:
            out = Path(tmp) / f"{n}.json"
            subprocess.run([sys.executable, "-m", "bench.bench_demos", *passed, "--cpu-devices", str(n),
                            "--out", str(out)], check=True)
            docs[n] = json.loads(out.read_text())
    first, *others = args.compare_cpu_devices
    for n in others:
        for old, new in zip(docs[first]["rows"], docs[n]["rows"], strict=True):
            print(f"{n} / {first} CPU devices at {new['width']}x{new['height']}, {new['robots']} robots, "
                  f"{new['renderer']} renderer: {new['memory_sim_s_per_s'] / old['memory_sim_s_per_s']:.2f}x wall "
                  f"({old['memory_sim_s_per_s']:.2f} -> {new['memory_sim_s_per_s']:.2f} sim-s/s)")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"benchmark": "demo generation by CPU device count",
                                        "runs": {str(n): d for n, d in docs.items()}}, indent=2))
        print(f"wrote {args.out}")
    return 0


def parse_arguments(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worlds", type=int, nargs="+", default=[1, 4], help="robots (world x episode) per batch")
    p.add_argument("--scales", type=float, nargs="+", default=[0.5, 1.0],
                   help="image scales of the 1280x720 camera (0.5: 640x360)")
    p.add_argument("--seconds", type=float, default=4.0, help="simulated seconds per robot (in-memory rate)")
    p.add_argument("--episode", type=float, default=15.0,
                   help="episode length the routes are planned for (the disk run writes whole demos)")
    p.add_argument("--world", default="campus", help="world kind")
    p.add_argument("--world-size", type=float, default=20.0, help="world side in metres (planning cost only)")
    p.add_argument("--distinct-worlds", type=int, default=4, help="worlds generated; robots cycle over them")
    p.add_argument("--episodes-per-world", type=int, default=2, help="planned episodes per distinct world")
    p.add_argument("--no-disk", action="store_true", help="skip the disk-write measurement")
    p.add_argument("--chunk-gb", type=float, default=8.0,
                   help="cap on one chunk's frames in device memory (sets frames per chunk; default 8 GB)")
    p.add_argument("--compare-reference", action="store_true",
                   help="also run every setting with the renderer of before the fast path "
                        "(sim/world/render_reference.py)")
    p.add_argument("--cpu-devices", type=int, default=None,
                   help="CPU devices to shard the robots over (default: one per core)")
    p.add_argument("--compare-cpu-devices", type=int, nargs="+", metavar="N",
                   help="run the benchmark once per CPU device count, each in its own process, and compare")
    p.add_argument("--out", type=Path, help="write the results as JSON here")
    return p.parse_args(argv)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_arguments(argv)
    if args.compare_cpu_devices:
        return compare_cpu_devices(args, argv)
    split_cpu(args.cpu_devices)

    base = load_experiment_config("default")
    rows = []
    print(f"devices: {len(jax.devices())} x {jax.devices()[0].device_kind} ({jax.devices()[0].platform}); "
          f"physics 100 Hz, camera 10 Hz, {args.seconds:g} s per robot in memory, {args.episode:g} s demos to disk",
          flush=True)
    renderers = ("reference", "fast") if args.compare_reference else ("fast",)
    header = f"{'renderer':>9} {'image':>10} {'robots':>6} {'compile s':>9} {'memory sim-s/s':>15} " \
             f"{'sim-s/CPU-s':>12} {'disk sim-s/s':>13} {'x real time/robot':>17}"
    print(header)
    for scale, robots, name in itertools.product(args.scales, args.worlds, renderers):
        with renderer(name):
            frames = round(args.seconds * 10)
            width, height = round(1280 * scale), round(720 * scale)
            chunk = max(1, min(20, frames, int(args.chunk_gb * 1e9 // (robots * width * height * 3))))
            sim = dataclasses.replace(base.sim, world=args.world, world_size_m=args.world_size, episode_s=args.episode,
                                      num_worlds=robots, episodes_per_world=1, pictures=False,
                                      frames_per_chunk=chunk, max_obstacles=32,
                                      demonstrator=dataclasses.replace(base.sim.demonstrator, min_straight_m=3.0))
            config = dataclasses.replace(base, camera=dataclasses.replace(base.camera, image_scale=scale), sim=sim)
            plan = make_plan(config, robots, args.distinct_worlds, args.episodes_per_world)
            first, warm, cpu = time_memory(plan, frames)
            simulated = robots * math.ceil(frames / sim.frames_per_chunk) * sim.frames_per_chunk / 10.0
            memory_rate = simulated / warm
            disk_rate = None
            if not args.no_disk:
                wall, written = time_disk(plan)
                disk_rate = written / wall
            cal = plan.calibration
            row = {"renderer": name, "width": cal.width, "height": cal.height, "robots": robots,
                   "devices": len(jax.devices()),
                   "compile_and_first_run_s": round(first, 2), "memory_sim_s_per_s": round(memory_rate, 3),
                   "memory_sim_s_per_cpu_s": round(simulated / cpu, 3),
                   "disk_sim_s_per_s": None if disk_rate is None else round(disk_rate, 3),
                   "memory_seconds_per_robot": args.seconds,
                   "episode_s": args.episode, "physics_hz": sim.physics_hz, "camera_hz": sim.camera_hz}
            rows.append(row)
            disk = "-" if disk_rate is None else f"{disk_rate:.2f}"
            print(f"{name:>9} {cal.width:>5}x{cal.height:<4} {robots:>6} {first:>9.1f} {memory_rate:>15.2f} "
                  f"{simulated / cpu:>12.2f} {disk:>13} "
                  f"{memory_rate / robots:>17.2f}", flush=True)
    if args.compare_reference:
        for old, new in zip(rows[::2], rows[1::2], strict=True):
            print(f"fast / reference at {new['width']}x{new['height']}, {new['robots']} robots: "
                  f"{new['memory_sim_s_per_s'] / old['memory_sim_s_per_s']:.2f}x wall, "
                  f"{new['memory_sim_s_per_cpu_s'] / old['memory_sim_s_per_cpu_s']:.2f}x CPU time")
    load = Path("/proc/loadavg").read_text().split()[:3] if Path("/proc/loadavg").exists() else None
    print(f"load average at the end: {load}")
    doc = {"benchmark": "demo generation", "machine": platform.node(), "platform": jax.devices()[0].platform,
           "device_kind": jax.devices()[0].device_kind, "jax": jax.__version__, "load_average": load, "rows": rows}
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(doc, indent=2))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
