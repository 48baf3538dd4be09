"""`vrlpap bench`: `python -m bench` from the source checkout this package runs from (bench/ is not
installed with the package): every benchmark on the device it finds, one JSON."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from vrlpap_jax.errors import VrlpapError

ROOT = Path(__file__).resolve().parents[2]


def register_bench(sub) -> None:
    p = sub.add_parser("bench", help="run every benchmark on this device; print a table and write JSON",
                       description="Runs `python -m bench` (bench/__main__.py) in the source checkout; the "
                                   "arguments are passed on (see `python -m bench --help`).")
    p.add_argument("bench_args", nargs=argparse.REMAINDER, help="arguments of `python -m bench`")
    p.set_defaults(run=run_bench)


def run_bench(args: argparse.Namespace) -> int:
    if not (ROOT / "bench" / "__main__.py").is_file():
        raise VrlpapError(f"{ROOT / 'bench'}: no bench/ package; `vrlpap bench` runs from a source checkout")
    return subprocess.run([sys.executable, "-m", "bench", *args.bench_args], cwd=ROOT).returncode
