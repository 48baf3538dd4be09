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
    return json.loads(path.read_text())


def load_run(run_dir: str | os.PathLike, step: int | None = None) -> LoadedRun:
    """Loads the params of `step` (default: the latest checkpoint) of a training run."""
    info = read_run_info(run_dir)
    patch = config_from_dict(PatchSpec, info["patch"], f"{run_dir}/run.json patch")
    model = config_from_dict(ModelConfig, info["architecture"]["model"], f"{run_dir}/run.json model")
    step, meta = ckpt.read_meta(run_dir, step)
    abstract = jax.eval_shape(lambda: init_params(jax.random.key(0), patch.size_px, model))
    expected = {"model": dataclasses.asdict(model), "patch_px": patch.size_px,
                "param_shapes": param_shapes(abstract)}
    ckpt.check_architecture(run_dir, meta["architecture"], expected)
    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    params, _ = ckpt.restore(run_dir, step, ckpt.abstract_like(abstract, sharding))
    fns = model_functions(patch.size_px, model)
    return LoadedRun(Path(run_dir), step, params, patch, model, meta["architecture"], fns.embed, fns.cost,
                     fns.cost_of_embedding)


def resize_patches(images: list[np.ndarray], size_px: int) -> np.ndarray:
    """(N, size, size, 3) uint8: each RGB image resized (area filter) to the model's patch size."""
    import cv2

    return np.stack([cv2.resize(im, (size_px, size_px), interpolation=cv2.INTER_AREA) for im in images])
