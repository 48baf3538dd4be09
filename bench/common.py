"""Shared benchmark plumbing: timing jitted calls, the device and commit, tables and JSON."""

from __future__ import annotations

import datetime
import json
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from vrlpap_jax.provenance import git_commit


def device_description() -> str:
    d = jax.devices()[0]
    return f"{jax.device_count()}x {d.device_kind}" if d.platform != "cpu" else f"cpu ({jax.device_count()} device)"


def time_call(fn: Callable, *args, repeats: int = 10, min_seconds: float = 0.5) -> dict:
    """Median seconds per call of a jitted `fn` (compiled and warmed up first)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(fn(*args))
    times = []
    start = time.perf_counter()
    while len(times) < repeats or (time.perf_counter() - start < min_seconds and len(times) < 1000):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return {"median_s": float(np.median(times)), "min_s": float(np.min(times)), "calls": len(times),
            "first_call_s": compile_s}


def report(name: str, rows: list[dict], columns: list[str], out: str | None) -> dict:
    """Prints rows as a table and writes them with the device, commit and date as JSON."""
    widths = [max(len(c), *(len(_fmt(r.get(c))) for r in rows)) for c in columns]
    print(f"\n{name} on {device_description()} (commit {git_commit()})")
    print("  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True)))
    for r in rows:
        print("  ".join(_fmt(r.get(c)).ljust(w) for c, w in zip(columns, widths, strict=True)))
    doc = {"benchmark": name, "device": device_description(), "jax": jax.__version__, "commit": git_commit(),
           "date": datetime.date.today().isoformat(), "rows": rows}
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(doc, indent=2))
    return doc


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "" if v is None else str(v)
