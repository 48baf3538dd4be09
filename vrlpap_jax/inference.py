"""Using a trained run: `load_run(RUN)` gives params and the pure embed / cost functions.

    run = load_run("runs/campus")
    costs = jax.jit(run.cost)(run.params, patches)   # patches: (N, S, S, 3) uint8 -> (N,) >= 0

S is `run.patch.size_px`; cut patches with `vrlpap_jax.projection` and `run.patch` so they match
what the model was trained on. Normalisation is inside the model (uint8 or [0, 255] floats in).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from vrlpap_jax import checkpoint as ckpt
from vrlpap_jax.config import config_from_dict
from vrlpap_jax.models import ModelConfig, Params, init_params, model_functions, param_shapes
from vrlpap_jax.projection import PatchSpec
from vrlpap_jax.validate import validate_config


@dataclasses.dataclass(frozen=True)
class LoadedRun:
    """A trained model. embed(params, (N, S, S, 3)) -> (N, k); cost(params, (N, S, S, 3)) -> (N,);
    cost_of_embedding(params, (N, k)) -> (N,)."""

    run_dir: Path
    step: int
    params: Params
    patch: PatchSpec
    model: ModelConfig
    architecture: dict
    embed: Callable
    cost: Callable
    cost_of_embedding: Callable


def read_run_info(run_dir: str | os.PathLike) -> dict:
    path = Path(run_dir) / "run.json"
    if not path.is_file():
        raise ckpt.CheckpointError(f"{path}: missing; {run_dir} is not a training run (made by `vrlpap train`)")
    try:
        info = json.loads(path.read_text())
        info["patch"], info["architecture"]["model"]
    except (ValueError, KeyError, TypeError) as e:
        raise ckpt.CheckpointError(f"{path}: damaged (expected the JSON that `vrlpap train` writes, with patch and "
                                   f"architecture.model; {type(e).__name__}: {str(e)[:120]})") from e
    return info


def load_run(run_dir: str | os.PathLike, step: int | None = None) -> LoadedRun:
    """Loads the params of `step` (default: the latest checkpoint) of a training run."""
    info = read_run_info(run_dir)
    patch = config_from_dict(PatchSpec, info["patch"], f"{run_dir}/run.json patch")
    model = config_from_dict(ModelConfig, info["architecture"]["model"], f"{run_dir}/run.json model")
    validate_config(patch, f"{run_dir}/run.json patch")
    validate_config(model, f"{run_dir}/run.json architecture.model")
    abstract = jax.eval_shape(lambda: init_params(jax.random.key(0), patch.size_px, model))
    expected = {"model": dataclasses.asdict(model), "patch_px": patch.size_px,
                "param_shapes": param_shapes(abstract)}
    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])

    def load(s: int):
        _, meta = ckpt.read_meta(run_dir, s)
        ckpt.check_architecture(run_dir, meta["architecture"], expected)
        return meta, ckpt.restore(run_dir, s, ckpt.abstract_like(abstract, sharding))[0]

    if step is None:  # the newest; an older one only for runs without a record of their newest
        step, (meta, params) = ckpt.newest_usable(run_dir, load, allow_older=ckpt.saved_record(run_dir) is None)
    else:
        meta, params = load(step)
    fns = model_functions(patch.size_px, model)
    return LoadedRun(Path(run_dir), step, params, patch, model, meta["architecture"], fns.embed, fns.cost,
                     fns.cost_of_embedding)


def resize_patches(images: list[np.ndarray], size_px: int) -> np.ndarray:
    """(N, size, size, 3) uint8: each RGB image resized (area filter) to the model's patch size."""
    import cv2

    return np.stack([cv2.resize(im, (size_px, size_px), interpolation=cv2.INTER_AREA) for im in images])
