"""One JAX CPU device per core, for work sharded over `jax.devices()`.

On a CPU-only host JAX makes one CPU device, and a vmapped simulation (demo generation's robots)
runs mostly on one core of it. Split into one device per core, the robots sharded over the devices
(`sim.demos.generate`) run on every core. Only the CPU backend is split; where a GPU is the default
backend, nothing changes. The split must happen before JAX's first computation.
"""

from __future__ import annotations

import contextlib
import os
import re

import jax

# The user's own split (XLA_FLAGS) wins over ours.
_FORCED = re.compile(r"--xla_force_host_platform_device_count=(\d+)")


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity, where the OS tells it)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def split_cpu(count: int | None = None) -> int:
    """Makes the CPU backend `count` devices (default: `usable_cores()`) and returns the CPU device count
    JAX will have. Once JAX has computed something its devices are fixed, and so is the count returned;
    XLA_FLAGS' --xla_force_host_platform_device_count, where set, is kept."""
    if not _FORCED.search(os.environ.get("XLA_FLAGS", "")):
        with contextlib.suppress(RuntimeError):  # JAX has started (a library caller, a test): keep its devices
            jax.config.update("jax_num_cpu_devices", usable_cores() if count is None else int(count))
    return len(jax.devices("cpu"))
