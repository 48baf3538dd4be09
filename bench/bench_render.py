"""Camera renderer benchmark: frames per second for batches of robots in a campus world.

    python -m bench.bench_render [--sizes 640x360 1280x720] [--batch 1 4] [--worlds] [--out FILE]

Each row renders `batch` frames in one jitted, vmapped call (`sim.world.render.render_rays`, camera
rays precomputed, per-frame exposure/noise keys), from poses spread over the world's sidewalks.
With --worlds every frame comes from a different world (a stacked batch sharing textures), as
in demo generation; otherwise all poses share one world. The default run takes under a minute
on a 2-core CPU.

    python -m bench.bench_render --sizes 320x180 640x360 --batch 1 --compare-reference

With --compare-reference each row is timed against the frozen renderer of before the fast path
(sim/world/render_reference.py), the two calls alternating round by round in one process, so both
see the same load; it prints wall and CPU milliseconds per frame of both and their ratio.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from bench.common import report, time_call
from sim.world import render_reference
from sim.world.render import RenderSpec, camera_rays, render_rays
from sim.world.worlds import make_world, sample_start_goal, stack_worlds, world_in_axes
from vrlpap_jax.camera import jackal_calibration, scaled_calibration


def parse_size(text: str) -> tuple[int, int]:
    w, _, h = text.partition("x")
    return int(w), int(h)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["640x360", "1280x720"], help="WIDTHxHEIGHT (1280x720 scaled)")
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 4], help="frames per jitted call")
    parser.add_argument("--world", default="campus")
    parser.add_argument("--worlds", action="store_true", help="a different world per frame (stacked batch)")
    parser.add_argument("--aniso-taps", type=int, default=RenderSpec().aniso_taps)
    parser.add_argument("--min-seconds", type=float, default=0.3, help="time each row for at least this long")
    parser.add_argument("--compare-reference", action="store_true",
                        help="time the renderer of before the fast path (sim/world/render_reference.py) alongside")
    parser.add_argument("--rounds", type=int, default=20, help="alternating rounds with --compare-reference")
    parser.add_argument("--out", default=None, help="write the rows as JSON here")
    args = parser.parse_args()

    spec = RenderSpec(aniso_taps=args.aniso_taps)
    ref_spec = render_reference.RenderSpec(aniso_taps=args.aniso_taps)
    max_batch = max(args.batch)
    seeds = range(max_batch if args.worlds else 1)
    worlds = [make_world(args.world, seed=s) for s in seeds]
    pairs = sample_start_goal(worlds[0], seed=0, num=max_batch)
    heading = np.arctan2(pairs[:, 1, 1] - pairs[:, 0, 1], pairs[:, 1, 0] - pairs[:, 0, 0])
    poses = jnp.asarray(np.column_stack([pairs[:, 0], heading]), jnp.float32)
    keys = jax.random.split(jax.random.key(0), max_batch)

    rows = []
    base = jackal_calibration()
    for size in args.sizes:
        width, height = parse_size(size)
        calibration = scaled_calibration(base, width / base.width)
        if calibration.height != height:
            raise SystemExit(f"--sizes {size}: the camera is {base.width}x{base.height}; give a scaled size")
        rays = camera_rays(calibration.camera(), calibration.base_from_camera)
        for batch in args.batch:
            if args.worlds:
                world = stack_worlds(worlds[:batch], share_textures=True)
                axes = (None, world_in_axes(world), 0, 0)
            else:
                world = worlds[0]
                axes = (None, None, 0, 0)
            fn = jax.jit(jax.vmap(lambda r, w, p, k: render_rays(r, w, p, k, spec), in_axes=axes))
            if args.compare_reference:
                ref = jax.jit(jax.vmap(lambda r, w, p, k: render_reference.render_rays(r, w, p, k, ref_spec),
                                       in_axes=axes))
                rows.append(compare(fn, ref, (world, poses[:batch], keys[:batch]), args.rounds, rays,
                                    render_reference.camera_rays(calibration.camera(), calibration.base_from_camera)))
                rows[-1].update(size=f"{calibration.width}x{calibration.height}", batch=batch)
                print(f"  {rows[-1]['size']} batch {batch}: {rows[-1]['cpu_ratio']:.2f}x less CPU time per frame",
                      flush=True)
                continue
            t = time_call(fn, rays, world, poses[:batch], keys[:batch], repeats=2, min_seconds=args.min_seconds)
            fps = batch / t["median_s"]
            rows.append({"size": f"{calibration.width}x{calibration.height}", "batch": batch,
                         "worlds": batch if args.worlds else 1, "ms_per_call": 1e3 * t["median_s"],
                         "frames_per_s": fps, "mpix_per_s": fps * calibration.width * calibration.height / 1e6,
                         "compile_s": t["first_call_s"], "aniso_taps": spec.aniso_taps})
            print(f"  {rows[-1]['size']} batch {batch}: {fps:.1f} frames/s", flush=True)
    if args.compare_reference:
        load = Path("/proc/loadavg").read_text().split()[:3] if Path("/proc/loadavg").exists() else None
        for row in rows:
            row["load_average"] = load
        report("render, fast vs reference (median of alternating rounds, per frame)", rows,
               ["size", "batch", "ref_wall_ms", "fast_wall_ms", "wall_ratio", "ref_cpu_ms", "fast_cpu_ms", "cpu_ratio"],
               args.out)
        print(f"load average at the end: {load}")
        return
    report("render", rows, ["size", "batch", "worlds", "ms_per_call", "frames_per_s", "mpix_per_s", "compile_s"],
           args.out)


def compare(fast, reference, args: tuple, rounds: int, rays, ref_rays) -> dict:
    """Median wall and CPU ms per frame of fast(rays, *args) and reference(ref_rays, *args) called in
    alternating rounds (each renderer with its own camera rays)."""
    batch = args[1].shape[0]
    times = {"fast": [], "ref": []}
    calls = {"ref": (reference, (ref_rays, *args)), "fast": (fast, (rays, *args))}
    for fn, a in calls.values():
        jax.block_until_ready(fn(*a))  # compile
    for _ in range(rounds):
        for name, (fn, a) in calls.items():
            wall, cpu = time.perf_counter(), time.process_time()
            jax.block_until_ready(fn(*a))
            times[name].append((time.perf_counter() - wall, time.process_time() - cpu))
    row = {}
    for name, t in times.items():
        t = np.asarray(t) * 1e3 / batch
        row[f"{name}_wall_ms"], row[f"{name}_cpu_ms"] = float(np.median(t[:, 0])), float(np.median(t[:, 1]))
    row["wall_ratio"] = row["ref_wall_ms"] / row["fast_wall_ms"]
    row["cpu_ratio"] = row["ref_cpu_ms"] / row["fast_cpu_ms"]
    return row


if __name__ == "__main__":
    main()
