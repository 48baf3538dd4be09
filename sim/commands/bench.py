"""`vrlpap bench`: every benchmark on the device it finds, one JSON (bench/__main__.py, the same as
`python -m bench`). Needs a source checkout: bench/ is not installed with the package."""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

from vrlpap_jax.arguments import add_overwrite_argument, duration_s
from vrlpap_jax.errors import VrlpapError

ROOT = Path(__file__).resolve().parents[2]


def add_bench_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of `vrlpap bench` and `python -m bench` (one definition for both)."""
    p.add_argument("--out", type=Path, default=Path("bench/out/bench.json"), help="combined JSON (default %(default)s)")
    p.add_argument("--only", nargs="+", metavar="NAME", help="run only these benchmarks (ceilings, scoring, ...)")
    p.add_argument("--gpu-sizes", action="store_true", help="use the GPU sizes even on a CPU")
    p.add_argument("--timeout-s", type=duration_s, default=1800.0, help="give up on one benchmark after this long")
    add_overwrite_argument(p)


def register_bench(sub) -> None:
    p = sub.add_parser("bench", help="run every benchmark on this device; print a table and write JSON",
                       description="Runs every benchmark of bench/ (python -m bench) in turn with sizes for the "
                                   "platform and writes one JSON with the device, the commit and the date.")
    add_bench_arguments(p)
    p.set_defaults(run=run_bench)


def run_bench(args: argparse.Namespace) -> int:
    main = ROOT / "bench" / "__main__.py"
    if not main.is_file():
        raise VrlpapError(f"{ROOT / 'bench'}: no bench/ package; `vrlpap bench` runs from a source checkout")
    spec = importlib.util.spec_from_file_location("vrlpap_bench_main", main)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.run_all(args)
