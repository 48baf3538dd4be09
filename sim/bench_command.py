"""`vrlpap bench`: every benchmark in bench/ on the device it finds, one table, one JSON.

Each benchmark is a script in the repository's bench/ folder (they print their own tables and
write JSON); this command runs them in turn with sizes for the platform (CPU: short; GPU: the
sizes the goals are stated at), then writes FILE.json with every script's rows, the device, the
commit and the date. Needs a source checkout (bench/ is not installed with the package).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from vrlpap_jax.arguments import add_overwrite_argument, check_output, duration_s
from vrlpap_jax.errors import VrlpapError

BENCH_DIR = Path(__file__).resolve().parents[1] / "bench"

# name: (script, CPU arguments, GPU arguments)
BENCHMARKS = {
    "ceilings": ("ceilings.py", [], []),
    "scoring": ("bench_scoring.py", [], []),
    "projection": ("bench_projection.py", [], ["--pairs", "10000", "100000", "--frames", "64"]),
    "planner": ("bench_planner.py", ["--batches", "1", "4"], ["--batches", "1", "64", "1024"]),
    "train": ("bench_train.py", [],
              ["--model", "reference", "--image-scale", "0.5", "--patch-px", "40", "--batch-size", "16384",
               "--steps-per-call", "50", "--finetune-steps", "500", "--dtype", "bfloat16"]),
    "render": ("bench_render.py", [], ["--batch", "1", "16", "64"]),
    "demos": ("bench_demos.py", ["--worlds", "1", "--scales", "0.5", "--seconds", "3"],
              ["--worlds", "1", "256", "2048", "--scales", "0.5", "1.0", "--seconds", "10", "--episode", "20",
               "--no-disk"]),
}


def register_bench(sub) -> None:
    p = sub.add_parser("bench", help="run every benchmark on this device; print a table and write JSON")
    p.add_argument("--out", type=Path, default=Path("bench/out/bench.json"), help="combined JSON (default %(default)s)")
    p.add_argument("--only", nargs="+", choices=sorted(BENCHMARKS), help="run only these benchmarks")
    p.add_argument("--gpu-sizes", action="store_true", help="use the GPU sizes even on a CPU")
    add_overwrite_argument(p)
    p.add_argument("--timeout-s", type=duration_s, default=1800.0, help="give up on one benchmark after this long")
    p.set_defaults(run=run_bench)


def run_bench(args: argparse.Namespace) -> int:
    import jax

    check_output(args.out, args.overwrite, file=True)
    if not BENCH_DIR.is_dir():
        raise VrlpapError(f"{BENCH_DIR}: no bench/ folder; `vrlpap bench` runs from a source checkout of vrlpap_jax")
    on_gpu = args.gpu_sizes or jax.devices()[0].platform != "cpu"
    names = args.only or list(BENCHMARKS)
    results, failures = {}, {}
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(BENCH_DIR.parent), os.environ.get("PYTHONPATH", "")]))
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            script, cpu_args, gpu_args = BENCHMARKS[name]
            path = BENCH_DIR / script
            if not path.is_file():
                failures[name] = f"{path} not found"
                continue
            out = Path(tmp) / f"{name}.json"
            command = [sys.executable, str(path), *(gpu_args if on_gpu else cpu_args), "--out", str(out)]
            print(f"== {name}: {' '.join(command[1:])}", flush=True)
            t = time.time()
            try:
                done = subprocess.run(command, env=env, timeout=args.timeout_s)
            except subprocess.TimeoutExpired:
                failures[name] = f"timed out after {args.timeout_s:g} s"
                continue
            if done.returncode != 0 or not out.is_file():
                failures[name] = f"exit code {done.returncode}"
                continue
            results[name] = json.loads(out.read_text()) | {"wall_s": round(time.time() - t, 1)}
    doc = {"device": str(jax.devices()[0].device_kind), "platform": jax.devices()[0].platform,
           "date": datetime.date.today().isoformat(), "commit": _commit(), "results": results, "failures": failures}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    from vrlpap_jax.io.atomic import atomic_write_text

    atomic_write_text(args.out, json.dumps(doc, indent=2))
    print(f"\nwrote {args.out}: {len(results)} benchmarks" + (f", failed: {failures}" if failures else ""))
    return 0 if not failures else 1


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=BENCH_DIR).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
