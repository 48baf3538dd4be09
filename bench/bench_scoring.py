"""Patch scoring benchmark: f_vis + J_c over 40x40 patches, fp32 and bf16, against the floor.

    python bench/bench_scoring.py [--batch 4096 65536] [--out bench/out/scoring.json]

Per patch it counts the FLOPs XLA reports for the compiled call (cost analysis) and the fewest
bytes the call must move (each patch read once, its cost written once, the weights once per
call; XLA's own "bytes accessed" counts every intermediate and is shown for comparison), and,
with the matmul and copy ceilings measured in the same run (bench/ceilings.py), states the
floor: max(FLOPs / peak FLOP rate, bytes / peak bandwidth). It also shows that bf16 keeps the
ranking of patch costs (Kendall tau against fp32 on the same patches).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import kendalltau

from bench.ceilings import measure_ceilings
from bench.common import report, time_call
from vrlpap_jax.models import ModelConfig, cast_params, init_params, model_functions


def xla_cost(fn, *args) -> dict:
    analysis = jax.jit(fn).lower(*args).compile().cost_analysis()
    analysis = analysis[0] if isinstance(analysis, list | tuple) else analysis
    return {"flops": float(analysis.get("flops", np.nan)), "bytes": float(analysis.get("bytes accessed", np.nan))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=None, help="patches per call")
    parser.add_argument("--patch-px", type=int, default=40)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    on_gpu = jax.devices()[0].platform != "cpu"
    # GPU: at 262,144 patches XLA's convolution autotuning asked for 41-61 GB of scratch and the
    # benchmark outran 80 s on an H200 (bench/RESULTS.md), so the largest batch is 65,536.
    batches = args.batch or ([4096, 16384, 65536] if on_gpu else [256, 2048])
    ceilings = measure_ceilings(on_gpu)
    config = ModelConfig()
    fns = model_functions(args.patch_px, config)
    params = init_params(jax.random.key(0), args.patch_px, config)
    rng = np.random.default_rng(0)
    rows = []
    reference_costs = None
    check = jnp.asarray(rng.integers(0, 256, (2048, args.patch_px, args.patch_px, 3), dtype=np.uint8))
    for dtype in ("float32", "bfloat16"):
        p = cast_params(params, jnp.dtype(dtype))
        peak = ceilings["matmul_bf16_flops" if dtype == "bfloat16" else "matmul_f32_flops"]
        for n in batches:
            patches = jnp.asarray(rng.integers(0, 256, (n, args.patch_px, args.patch_px, 3), dtype=np.uint8))
            t = time_call(jax.jit(fns.cost), p, patches)["median_s"]
            c = xla_cost(fns.cost, p, patches)
            weight_bytes = sum(x.nbytes for x in jax.tree.leaves(p))
            min_bytes = patches.nbytes + 4 * n + weight_bytes
            floor_s = max(c["flops"] / peak, min_bytes / ceilings["copy_bytes_per_s"])
            rows.append({"dtype": dtype, "patches": n, "ms": t * 1e3, "patches_per_s": n / t,
                         "gflop_per_patch": c["flops"] / n / 1e9, "bytes_per_patch": min_bytes / n,
                         "xla_bytes_per_patch": c["bytes"] / n,
                         "floor_patches_per_s": n / floor_s, "measured_over_floor": floor_s / t})
        # Ranking check on one fixed set of patches.
        costs = np.asarray(jax.jit(fns.cost)(p, check), np.float64)
        if reference_costs is None:
            reference_costs = costs
        else:
            rows[-1]["kendall_tau_vs_fp32"] = float(kendalltau(reference_costs, costs).statistic)
    doc = report("patch scoring (f_vis + J_c)", rows,
                 ["dtype", "patches", "ms", "patches_per_s", "gflop_per_patch", "bytes_per_patch",
                  "xla_bytes_per_patch", "floor_patches_per_s", "measured_over_floor", "kendall_tau_vs_fp32"], None)
    doc["ceilings"] = ceilings
    doc["model"] = dataclasses.asdict(config)
    if args.out:
        import json

        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
