"""Orbax checkpoints of a training run: params, optimiser state and a JSON description.

Layout: RUN/checkpoints/<step>/{params, opt_state, meta}. Orbax writes each step to a temporary
directory and renames it when complete, so an interrupted run never leaves a half-written
checkpoint that looks finished. `meta` holds the phase, the step and the architecture (the
model config, the patch size and every parameter's shape), which restores compare against the
current config before touching arrays, so a checkpoint of another architecture fails clearly.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

from vrlpap_jax.errors import VrlpapError


class CheckpointError(VrlpapError):
    """A checkpoint that is missing, unreadable or of another architecture than the config."""


def checkpoint_dir(run_dir: str | os.PathLike) -> Path:
    return Path(run_dir).resolve() / "checkpoints"


def manager(run_dir: str | os.PathLike, max_to_keep: int | None = 3, read_only: bool = False) -> ocp.CheckpointManager:
    """An orbax CheckpointManager over RUN/checkpoints with items params, opt_state and meta."""
    # Readers open the manager without create (orbax's read_only mode only logs warnings here).
    options = ocp.CheckpointManagerOptions(max_to_keep=None if read_only else max_to_keep, create=not read_only,
                                           enable_async_checkpointing=False)
    return ocp.CheckpointManager(checkpoint_dir(run_dir), options=options,
                                 item_names=("params", "opt_state", "meta"))


def save(mngr: ocp.CheckpointManager, step: int, params, opt_state, meta: dict) -> None:
    """Saves one step (synchronously: the files are complete when this returns)."""
    mngr.save(step, args=ocp.args.Composite(params=ocp.args.StandardSave(params),
                                            opt_state=ocp.args.StandardSave(opt_state),
                                            meta=ocp.args.JsonSave(meta)), force=True)
    mngr.wait_until_finished()


def latest_step(run_dir: str | os.PathLike) -> int | None:
    path = checkpoint_dir(run_dir)
    if not path.is_dir():
        return None
    return manager(run_dir, read_only=True).latest_step()


def read_meta(run_dir: str | os.PathLike, step: int | None = None) -> tuple[int, dict]:
    """(step, meta) of `step` or the latest checkpoint; CheckpointError when there is none."""
    step = latest_step(run_dir) if step is None else step
    if step is None:
        raise CheckpointError(f"{checkpoint_dir(run_dir)}: no checkpoint (is {run_dir} a training run?)")
    mngr = manager(run_dir, read_only=True)
    meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    return step, dict(meta)


def check_architecture(run_dir, saved: dict, expected: dict) -> None:
    """Raises CheckpointError naming every architecture field that differs."""
    saved, expected = json.loads(json.dumps(saved)), json.loads(json.dumps(expected))  # tuples vs lists
    diffs = []
    for key in sorted(set(saved) | set(expected)):
        if saved.get(key) != expected.get(key):
            diffs.append(f"{key}: checkpoint {saved.get(key)!r}, config {expected.get(key)!r}")
    if diffs:
        shown = "; ".join(diffs[:6]) + (f"; ... ({len(diffs)} differences)" if len(diffs) > 6 else "")
        raise CheckpointError(f"{checkpoint_dir(run_dir)}: checkpoint of another architecture than the config "
                              f"({shown})")


def restore(run_dir, step: int, abstract_params: Any, abstract_opt_state: Any | None = None) -> tuple[Any, Any]:
    """(params, opt_state or None) of `step`, laid out like the abstract trees (shape/dtype/sharding)."""
    mngr = manager(run_dir, read_only=True)
    items = {"params": ocp.args.StandardRestore(abstract_params)}
    if abstract_opt_state is not None:
        items["opt_state"] = ocp.args.StandardRestore(abstract_opt_state)
    try:
        out = mngr.restore(step, args=ocp.args.Composite(**items))
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{checkpoint_dir(run_dir) / str(step)}: cannot restore ({e})") from e
    return out["params"], out.get("opt_state") if abstract_opt_state is not None else None


def abstract_like(tree, sharding=None):
    """ShapeDtypeStructs of a tree (with `sharding` if given) for restore targets."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), tree)
