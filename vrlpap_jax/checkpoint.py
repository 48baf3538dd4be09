"""Orbax checkpoints of a training run: params, optimiser state and a JSON description.

Layout: RUN/checkpoints/<step>/{params, opt_state, meta}. Orbax writes each step to a temporary
directory and renames it when complete, so an interrupted run never leaves a half-written
checkpoint that looks finished. `meta` holds the phase, the step and the architecture (the
model config, the patch size and every parameter's shape), which restores compare against the
current config before touching arrays, so a checkpoint of another architecture fails clearly.

RUN/saved_checkpoints.json records the newest checkpoint a run saved (step and phase). A
checkpoint that cannot be read (a truncated data file, damaged metadata) is named with the
reason; `newest_usable` then either falls back to the next older one and says so (resuming
training: it only repeats steps) or refuses, when the run's record says a newer checkpoint
should exist (using a model: an older checkpoint may predate the cost head's training).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import jax
import orbax.checkpoint as ocp

from vrlpap_jax.errors import VrlpapError

SAVED_RECORD = "saved_checkpoints.json"
# Orbax re-raises a damaged tensorstore array (a truncated data file) as a plain Exception, and
# damaged metadata as ValueError, KeyError or OSError: at this boundary any of them names the file.
READ_ERRORS = (Exception,)
T = TypeVar("T")


class CheckpointError(VrlpapError):
    """A checkpoint that is missing, unreadable or of another architecture than the config."""


class ArchitectureError(CheckpointError):
    """A readable checkpoint of another architecture than the config (no older one is better)."""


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
    with contextlib.closing(manager(run_dir, read_only=True)) as mngr:
        return mngr.latest_step()


def all_steps(run_dir: str | os.PathLike) -> list[int]:
    """Every finished checkpoint's step, newest first."""
    if not checkpoint_dir(run_dir).is_dir():
        return []
    with contextlib.closing(manager(run_dir, read_only=True)) as mngr:
        return sorted(mngr.all_steps(), reverse=True)


def record_saved(run_dir: str | os.PathLike, step: int, phase: str | None) -> None:
    """Writes RUN/saved_checkpoints.json: the newest checkpoint this run saved."""
    from vrlpap_jax.io.atomic import atomic_write_text

    atomic_write_text(Path(run_dir) / SAVED_RECORD, json.dumps({"newest_step": int(step), "phase": phase}))


def saved_record(run_dir: str | os.PathLike) -> dict | None:
    """The run's own record of its newest checkpoint, or None (runs made before it existed)."""
    path = Path(run_dir) / SAVED_RECORD
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
        int(record["newest_step"])
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{path}: damaged (expected {{\"newest_step\": N, \"phase\": NAME}}: {e})") from e
    return record


def newest_usable(run_dir: str | os.PathLike, load: Callable[[int], T], allow_older: bool) -> tuple[int, T]:
    """(step, load(step)) of the newest checkpoint that loads.

    A missing or damaged newer checkpoint is skipped, with a line on stderr naming it and the step
    used instead, when allow_older; otherwise it is refused with a CheckpointError naming the file
    and why. Resuming training allows older; using a model allows it only for runs without a
    record (the record says which checkpoint is the run's newest, so an older one is not it).
    """
    steps = all_steps(run_dir)
    if not steps:
        raise CheckpointError(f"{checkpoint_dir(run_dir)}: no checkpoint (is {run_dir} a training run?)")
    record = saved_record(run_dir)
    recorded = None if record is None else int(record["newest_step"])
    if recorded is not None and recorded > steps[0]:
        problem = f"{checkpoint_dir(run_dir) / str(recorded)}: missing, but {Path(run_dir) / SAVED_RECORD} " \
                  f"records it as the newest checkpoint (phase {record.get('phase')})"
        if not allow_older:
            raise CheckpointError(f"{problem}; refusing the older checkpoint {steps[0]} (continue the run with "
                                  "`vrlpap train ... --resume`)")
        print(f"warning: {problem}; using checkpoint {steps[0]} instead", file=sys.stderr, flush=True)
    for i, step in enumerate(steps):
        try:
            return step, load(step)
        except CheckpointError as e:
            older = steps[i + 1] if i + 1 < len(steps) else None
            if older is None or isinstance(e, ArchitectureError):
                raise
            if not allow_older:
                raise CheckpointError(f"{e}; refusing the older checkpoint {older}: the run's record says "
                                      f"{step} is newer (continue the run with `vrlpap train ... --resume`)") from e
            print(f"warning: {e}; using the older checkpoint {older} instead", file=sys.stderr, flush=True)
    raise AssertionError("unreachable")


def read_meta(run_dir: str | os.PathLike, step: int | None = None) -> tuple[int, dict]:
    """(step, meta) of `step` or the latest checkpoint; CheckpointError when there is none."""
    step = latest_step(run_dir) if step is None else step
    if step is None:
        raise CheckpointError(f"{checkpoint_dir(run_dir)}: no checkpoint (is {run_dir} a training run?)")
    mngr = manager(run_dir, read_only=True)
    try:
        meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        meta = dict(meta)
        missing = {"architecture", "phase"} - set(meta)
        if missing:
            raise KeyError(f"no {', '.join(sorted(missing))} in the metadata")
    except READ_ERRORS as e:
        raise CheckpointError(f"{checkpoint_dir(run_dir) / str(step)}/meta: damaged or unreadable "
                              f"({_first_line(e)})") from e
    finally:
        mngr.close()
    return step, meta


def _first_line(e: BaseException) -> str:
    """The gist of an orbax/tensorstore error: its first line, without the dump of the store spec."""
    text = str(e).split("See full TensorStore details")[0].strip().splitlines()
    return f"{type(e).__name__}: {text[0][:200]}" if text else type(e).__name__


def check_architecture(run_dir, saved: dict, expected: dict) -> None:
    """Raises CheckpointError naming every architecture field that differs."""
    saved, expected = json.loads(json.dumps(saved)), json.loads(json.dumps(expected))  # tuples vs lists
    if isinstance(saved.get("model"), dict):
        # A model field added since the checkpoint was written had its default value then.
        from vrlpap_jax.models import ModelConfig

        saved["model"] = {**json.loads(json.dumps(dataclasses.asdict(ModelConfig()))), **saved["model"]}
    diffs = []
    for key in sorted(set(saved) | set(expected)):
        if saved.get(key) != expected.get(key):
            diffs.append(f"{key}: checkpoint {saved.get(key)!r}, config {expected.get(key)!r}")
    if diffs:
        shown = "; ".join(diffs[:6]) + (f"; ... ({len(diffs)} differences)" if len(diffs) > 6 else "")
        raise ArchitectureError(f"{checkpoint_dir(run_dir)}: checkpoint of another architecture than the config "
                              f"({shown})")


def restore(run_dir, step: int, abstract_params: Any, abstract_opt_state: Any | None = None) -> tuple[Any, Any]:
    """(params, opt_state or None) of `step`, laid out like the abstract trees (shape/dtype/sharding)."""
    mngr = manager(run_dir, read_only=True)
    items = {"params": ocp.args.StandardRestore(abstract_params)}
    if abstract_opt_state is not None:
        items["opt_state"] = ocp.args.StandardRestore(abstract_opt_state)
    try:
        out = mngr.restore(step, args=ocp.args.Composite(**items))
    except READ_ERRORS as e:
        raise CheckpointError(f"{checkpoint_dir(run_dir) / str(step)}: damaged or unreadable "
                              f"({_first_line(e)})") from e
    finally:
        mngr.close()
    return out["params"], out.get("opt_state") if abstract_opt_state is not None else None


def abstract_like(tree, sharding=None):
    """ShapeDtypeStructs of a tree (with `sharding` if given) for restore targets."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), tree)
