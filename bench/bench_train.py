"""Training throughput (triplets/s, patches cut on device) and fine-tune wall time on 3 short demos.

    python bench/bench_train.py                      # short CPU run (tiny model, 160x90 images)
    python bench/bench_train.py --model reference --image-scale 0.5 --patch-px 40 \
        --batch-size 16384 --steps-per-call 50 --finetune-steps 500 --out bench/train_gpu.json   # GPU

Demos are synthetic detours (vrlpap_jax.testing), rendered in memory. Throughput counts
triplets per second of the jitted train call (batch sampling + 3 patch cuts per triplet +
forward/backward + AdamW), after compilation, for the f_vis phase (L_vis), the J_c phase
(L_c + L_r on the frozen embedding) and the joint phase (both networks), the latter with the route
pairs' views back-propagated through f_vis and with them held fixed
(`train.joint_route_gradients`). The fine-tune time is the wall time of `training.train` with
--init on 3 new demos: mining, upload, compilation and the steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import jax

from vrlpap_jax.camera import jackal_calibration, scaled_calibration
from vrlpap_jax.config import load_config
from vrlpap_jax.models import ModelConfig, init_params
from vrlpap_jax.projection import PatchSpec
from vrlpap_jax.testing import detour_poses, procedural_class_tiles, render_demo, square_world
from vrlpap_jax.training import (
    device_data,
    make_mesh,
    make_optimizer,
    make_state,
    make_train_call,
    replicate,
    train,
    trainable_part,
)
from vrlpap_jax.triplets import build_dataset


def short_demos(calibration, count: int, seed: int, step_m: float) -> list:
    """`count` detour demos (8 m, around a square of another class), distinct class pairs."""
    tiles = procedural_class_tiles(4, seed=seed)
    demos = []
    for k in range(count):
        world = square_world(k % 4, (k + 1) % 4, tiles, seed=seed + k)
        demos.append(render_demo(f"bench_{seed}_{k}", world, calibration, detour_poses(step_m=step_m)))
    return demos


def throughput(config, dataset, phase: str, calls: int, steps_per_call: int, name: str | None = None) -> dict:
    """Triplets/s of the jitted call for one phase, timed after a warm-up (compile) call."""
    from vrlpap_jax.models import model_functions

    spec = config.tiles.patch
    mesh = make_mesh()
    data = device_data(dataset, mesh)
    params = init_params(jax.random.key(0), spec.size_px, config.model)
    optimizer = make_optimizer(config.train, 10_000)
    call = make_train_call(model_functions(spec.size_px, config.model), spec, config.train, phase, optimizer, mesh,
                           steps_per_call)
    state = make_state(0, replicate(params, mesh), replicate(optimizer.init(trainable_part(params, phase)), mesh),
                       jax.random.key(1), mesh)
    t0 = time.perf_counter()
    state, metrics = call(state, data)
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(calls):
        state, metrics = call(state, data)
    jax.block_until_ready(metrics)
    elapsed = time.perf_counter() - t0
    steps = calls * steps_per_call
    return {"phase": name or phase, "triplets_per_s": steps * config.train.batch_size / elapsed,
            "step_ms": 1e3 * elapsed / steps, "first_call_s": compile_s, "loss": float(metrics["loss"])}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", choices=("tiny", "reference"), default="tiny", help="tiny config dims or the paper's")
    p.add_argument("--image-scale", type=float, default=0.125, help="of the 1280x720 Jackal camera (default 0.125)")
    p.add_argument("--patch-px", type=int, default=16, help="patch side in pixels (default 16; paper 40)")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--route-batch", type=int, default=32, help="route pairs per step (32: the default config's)")
    p.add_argument("--steps-per-call", type=int, default=10)
    p.add_argument("--calls", type=int, default=3, help="timed calls per phase")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32")
    p.add_argument("--finetune-steps", type=int, default=100, help="f_vis steps and J_c steps of the fine-tune")
    p.add_argument("--step-m", type=float, default=0.1, help="metres between demo frames (default 0.1)")
    p.add_argument("--out", type=Path, help="write the results as JSON here")
    args = p.parse_args(argv)

    config = load_config("tiny")
    patch = PatchSpec(size_px=args.patch_px, resolution_m=0.4 / args.patch_px)
    model = ModelConfig() if args.model == "reference" else config.model
    train_cfg = dataclasses.replace(config.train, batch_size=args.batch_size, steps_per_call=args.steps_per_call,
                                    route_batch=args.route_batch, compute_dtype=args.dtype,
                                    vis_steps=args.finetune_steps, cost_steps=args.finetune_steps,
                                    checkpoint_every_steps=10**9, progress=False)
    config = dataclasses.replace(config, tiles=dataclasses.replace(config.tiles, patch=patch), model=model,
                                 train=train_cfg)
    calibration = scaled_calibration(jackal_calibration(), args.image_scale)

    base_demos = short_demos(calibration, 3, seed=0, step_m=args.step_m)
    t0 = time.perf_counter()
    dataset = build_dataset(base_demos, patch, config.triplets)
    mine_s = time.perf_counter() - t0
    rows = [throughput(config, dataset, phase, args.calls, args.steps_per_call) for phase in ("vis", "cost", "joint")]
    fixed_views = dataclasses.replace(config, train=dataclasses.replace(train_cfg, joint_route_gradients=False))
    rows.append(throughput(fixed_views, dataset, "joint", args.calls, args.steps_per_call, "joint, route views fixed"))

    new_demos = short_demos(calibration, 3, seed=10, step_m=args.step_m)
    driving_s = sum(d.duration_s for d in new_demos)
    with tempfile.TemporaryDirectory() as tmp:
        base_cfg = dataclasses.replace(config, train=dataclasses.replace(train_cfg, vis_steps=args.steps_per_call,
                                                                          cost_steps=args.steps_per_call))
        train(base_cfg, base_demos, Path(tmp) / "base")
        t0 = time.perf_counter()
        result = train(config, new_demos, Path(tmp) / "fine", init_run=Path(tmp) / "base")
        finetune_s = time.perf_counter() - t0

    device = jax.devices()[0]
    report = {"device": f"{device.platform}:{getattr(device, 'device_kind', '')}", "devices": jax.device_count(),
              "model": args.model, "image": [calibration.width, calibration.height], "patch_px": args.patch_px,
              "batch_size": args.batch_size, "steps_per_call": args.steps_per_call, "dtype": args.dtype,
              "triplets": int(dataset.triplets.size), "mining_s": mine_s, "throughput": rows,
              "finetune": {"demos": 3, "driving_s": driving_s, "steps": result.step, "wall_s": finetune_s,
                           "final_cost_order": result.metrics[-1]["cost_order"]}}
    print(f"device {report['device']} x{report['devices']}, model {args.model}, {calibration.width}x"
          f"{calibration.height} images, {args.patch_px} px patches, batch {args.batch_size}, {args.dtype}")
    print(f"{'phase':25s} {'triplets/s':>12s} {'step ms':>9s} {'1st call s':>11s}")
    for r in rows:
        print(f"{r['phase']:25s} {r['triplets_per_s']:12,.0f} {r['step_ms']:9.2f} {r['first_call_s']:11.1f}")
    print(f"mining 3 demos ({dataset.triplets.size:,} triplets): {mine_s:.2f} s")
    print(f"fine-tune on 3 demos ({driving_s:.0f} s of driving, {result.step} steps): {finetune_s:.1f} s wall")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
