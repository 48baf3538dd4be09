"""Planner benchmark: plan_step latency for one robot and throughput for batches of robots.

    python bench/bench_planner.py [--arcs 31 1000] [--samples 80] [--batches 1 4 16] [--out bench/out/planner.json]

Each step is the full tick: a 1280x720 frame tiled into every patch of the default tile grid,
all patches rescored with the reference-size cost network (vrlpap_jax/models.py f_vis + J_c),
the cost map moved and
updated, every arc scored against a 360-beam scan, the command computed. Rows also give the
parts alone (tiling, the cost network, the geometric arc scoring) to show where the time goes.
`ms`/`hz` are wall-clock medians; `cpu_ms` is process CPU time per call, which stays meaningful
when other jobs share the cores (on an idle machine wall ~ cpu_ms / cores busy).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from bench.common import report, time_call
from vrlpap_jax.camera import jackal_calibration
from vrlpap_jax.models import ModelConfig, init_params, model_functions
from vrlpap_jax.planner import PlannerConfig, make_planner
from vrlpap_jax.projection import TileSpec, tile_frame
from vrlpap_jax.synthetic import render_ground, sample_texture_image


def reference_cost_network(patch_px: int):
    """(cost_fn, params, source): the reference-size f_vis + J_c of vrlpap_jax.models."""
    config = ModelConfig()
    return model_functions(patch_px, config).cost, init_params(jax.random.key(0), patch_px, config), "vrlpap_jax.models"


def cpu_seconds_per_call(fn, *args, calls: int = 3) -> float:
    """Process CPU seconds (all threads) per call: the work itself, little affected by other
    processes sharing the cores (wall time on an idle machine ~ this / cores used)."""
    jax.block_until_ready(fn(*args))
    t = time.process_time()
    for _ in range(calls):
        jax.block_until_ready(fn(*args))
    return (time.process_time() - t) / calls


def scan_with_obstacles(num_beams: int, rng: np.random.Generator) -> np.ndarray:
    r = rng.uniform(0.8, 8.0, num_beams).astype(np.float32)
    r[rng.random(num_beams) < 0.3] = np.inf
    return r


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arcs", type=int, nargs="+", default=[31, 1000])
    parser.add_argument("--samples", type=int, default=80)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()

    cal = jackal_calibration()
    camera = cal.camera()
    tiles = TileSpec()
    cost_fn, params, source = reference_cost_network(tiles.patch.size_px)
    texture = jnp.asarray(sample_texture_image())
    image = jax.jit(lambda p: render_ground(camera, texture, jnp.array([-1.0, -5.0]), 0.01, p))(jnp.zeros(3))
    rng = np.random.default_rng(0)
    base = PlannerConfig(samples_per_arc=args.samples)
    scan = jnp.asarray(scan_with_obstacles(base.lidar.num_beams, rng))
    odom, goal = jnp.array([0.1, 0.0, 0.02]), jnp.array([20.0, 3.0])

    tiled = jax.jit(lambda im: tile_frame(camera, im, tiles))(image)
    num_valid = int(jnp.sum(tiled.validity >= tiles.patch.min_validity))
    rows = []

    def row(part, arcs, batch, fn, *fn_args, repeats=args.repeats):
        t = time_call(fn, *fn_args, repeats=repeats)
        rows.append({"part": part, "arcs": arcs, "samples": args.samples if arcs else None, "batch": batch,
                     "patches": tiled.validity.size, "valid": num_valid, "ms": 1e3 * t["median_s"],
                     "hz": batch / t["median_s"], "cpu_ms": 1e3 * cpu_seconds_per_call(fn, *fn_args),
                     "compile_s": t["first_call_s"]})

    row("tile_frame (1280x720)", None, 1, jax.jit(lambda im: tile_frame(camera, im, tiles)), image)
    visible = tiled.patches[np.flatnonzero(np.asarray(tiled.validity) >= tiles.patch.min_validity)]
    row(f"cost network ({source}), valid patches", None, 1, jax.jit(cost_fn), params, visible)
    for arcs in args.arcs:
        config = dataclasses.replace(base, num_arcs=arcs)
        geo = make_planner(config, camera, None, tiles)
        row("plan_step geometric (no J_p)", arcs, 1, jax.jit(geo.step), None, geo.init(), image, odom, scan, goal)
        planner = make_planner(config, camera, cost_fn, tiles)
        state = planner.init()
        row("plan_step full-frame rescoring", arcs, 1, jax.jit(planner.step), params, state, image, odom, scan, goal)
        batched = jax.jit(jax.vmap(planner.step, in_axes=(None, 0, 0, 0, 0, 0)))
        for b in args.batches:
            if b == 1:
                continue
            stack = jax.tree_util.tree_map(lambda x, b=b: jnp.stack([x] * b), (state, image, odom, scan, goal))
            row("plan_step full-frame, vmap robots", arcs, b, batched, params, *stack,
                repeats=max(3, args.repeats // 2))
    report("planner", rows, ["part", "arcs", "samples", "batch", "patches", "valid", "ms", "hz", "cpu_ms",
                             "compile_s"], args.out)


if __name__ == "__main__":
    main()
