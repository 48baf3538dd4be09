"""`python -m bench`: every benchmark on the device it finds, one table per benchmark, one JSON.

Runs the modules of bench/ in turn with sizes for the platform (CPU: short; GPU: the sizes the
goals are stated at), each in its own process, then writes FILE.json with every module's rows, the
device, the commit and the date. `vrlpap bench` runs this from a source checkout.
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

import jax

from sim.commands.bench import add_bench_arguments
from vrlpap_jax.arguments import check_output
from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.io.atomic import atomic_write_text
from vrlpap_jax.provenance import git_commit

ROOT = Path(__file__).resolve().parents[1]

# name: (module in bench/, CPU arguments, GPU arguments)
BENCHMARKS = {
    "ceilings": ("ceilings", [], []),
    "scoring": ("bench_scoring", [], []),
    "projection": ("bench_projection", [], ["--pairs", "10000", "100000", "--frames", "64"]),
    "planner": ("bench_planner", ["--batches", "1", "4"], ["--batches", "1", "64", "1024"]),
    "train": ("bench_train", [],
              ["--model", "reference", "--image-scale", "0.5", "--patch-px", "40", "--batch-size", "16384",
               "--steps-per-call", "50", "--finetune-steps", "500", "--dtype", "bfloat16"]),
    "render": ("bench_render", [], ["--batch", "1", "16", "64"]),
    "site_map": ("bench_site_map", ["--size-m", "60", "--repeats", "1"], []),
    "rollouts": ("bench_rollouts", [], []),
    "demos": ("bench_demos", ["--worlds", "1", "--scales", "0.5", "--seconds", "3"],
              ["--worlds", "1", "256", "2048", "--scales", "0.5", "1.0", "--seconds", "10", "--episode", "20",
               "--no-disk"]),
}



def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m bench", description=__doc__.splitlines()[0])
    add_bench_arguments(p)
    return p.parse_args(argv)


def run_all(args: argparse.Namespace) -> int:
    unknown = sorted(set(args.only or ()) - set(BENCHMARKS))
    if unknown:
        raise VrlpapError(f"--only {' '.join(unknown)}: no such benchmark (known: {', '.join(sorted(BENCHMARKS))})")
    check_output(args.out, args.overwrite, file=True)
    on_gpu = args.gpu_sizes or jax.devices()[0].platform != "cpu"
    names = args.only or list(BENCHMARKS)
    results, failures = {}, {}
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            module, cpu_args, gpu_args = BENCHMARKS[name]
            out = Path(tmp) / f"{name}.json"
            command = [sys.executable, "-m", f"bench.{module}", *(gpu_args if on_gpu else cpu_args), "--out", str(out)]
            print(f"== {name}: {' '.join(command[1:])}", flush=True)
            t = time.time()
            try:
                done = subprocess.run(command, env=env, timeout=args.timeout_s, cwd=ROOT)
            except subprocess.TimeoutExpired:
                failures[name] = f"timed out after {args.timeout_s:g} s"
                continue
            if done.returncode != 0 or not out.is_file():
                failures[name] = f"exit code {done.returncode}"
                continue
            results[name] = json.loads(out.read_text()) | {"wall_s": round(time.time() - t, 1)}
    device = jax.devices()[0]
    doc = {"device": str(device.device_kind), "platform": device.platform, "date": datetime.date.today().isoformat(),
           "commit": git_commit(ROOT), "results": results, "failures": failures}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(doc, indent=2))
    print(f"\nwrote {args.out}: {len(results)} benchmarks" + (f", failed: {failures}" if failures else ""))
    return 0 if not failures else 1


if __name__ == "__main__":
    try:
        sys.exit(run_all(parse_args()))
    except VrlpapError as e:
        sys.exit(f"python -m bench: error: {e}")
