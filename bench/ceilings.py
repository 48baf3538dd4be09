"""Hardware ceilings measured in the same run as a benchmark: matrix-product rate and copy
bandwidth, so that every figure can be reported as measured / floor on the card it ran on.

    python bench/ceilings.py [--out FILE.json]
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp

from bench.common import report, time_call


def measure_ceilings(on_gpu: bool | None = None) -> dict:
    """{"matmul_bf16_flops": FLOP/s, "matmul_f32_flops": FLOP/s, "copy_bytes_per_s": B/s}."""
    on_gpu = jax.devices()[0].platform != "cpu" if on_gpu is None else on_gpu
    n = 8192 if on_gpu else 1024
    key_a, key_b = jax.random.split(jax.random.key(0))
    out = {}
    for name, dtype in (("matmul_bf16_flops", jnp.bfloat16), ("matmul_f32_flops", jnp.float32)):
        a = jax.random.normal(key_a, (n, n), dtype)
        b = jax.random.normal(key_b, (n, n), dtype)
        t = time_call(jax.jit(lambda x, y: x @ y), a, b)["median_s"]
        out[name] = 2 * n**3 / t
    size = (1 << 30) if on_gpu else (1 << 26)  # bytes per buffer
    x = jax.random.uniform(key_a, (size // 4,), jnp.float32)
    t = time_call(jax.jit(lambda v: v * 1.0001), x)["median_s"]  # reads and writes every byte once
    out["copy_bytes_per_s"] = 2 * size / t
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    c = measure_ceilings()
    rows = [{"ceiling": "matmul bf16", "value": c["matmul_bf16_flops"] / 1e12, "unit": "TFLOP/s"},
            {"ceiling": "matmul f32", "value": c["matmul_f32_flops"] / 1e12, "unit": "TFLOP/s"},
            {"ceiling": "copy (read + write)", "value": c["copy_bytes_per_s"] / 1e9, "unit": "GB/s"}]
    report("ceilings", rows, ["ceiling", "value", "unit"], args.out)


if __name__ == "__main__":
    main()
