"""The networks of VRL-PAP: the visual embedding f_vis and the preference cost J_c.

Both are flax NNX modules, used functionally: `init_params` builds them and returns their
parameters as plain nested dicts (`nnx.split` + pure dict), and `embed(params, patches)` /
`cost(params, patches)` (from `model_functions`) merge them back inside whatever jit, grad or
vmap the caller uses. Input normalisation lives inside f_vis, so training and planning can
never disagree about it: patches go in as (N, S, S, 3) uint8, or float in [0, 255].

Reference architecture (the original runtime, docs/architecture.md):
f_vis: Conv 3->32 5x5, PReLU, MaxPool 2 -> Conv 32->64 5x5, PReLU, MaxPool 2 -> Dense 3136 ->
256 -> 256 -> 6 (VALID convolutions; 3136 = 7 * 7 * 64 for 40x40 patches; PReLU between the
dense layers, none after the last). J_c: 6 -> 32 -> 32 -> 16 -> 1, ReLU after every layer
including the output, so costs are never negative.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from vrlpap_jax.validate import at_least, checked, each, one_of

Params = dict[str, Any]  # {"vis": nested dict of arrays, "cost": nested dict of arrays}


@checked(each(at_least(1, "conv_features", "dense_features", "cost_features"), non_empty=True),
         at_least(1, "kernel_size", "embedding_dim"),
         one_of(("relu", "softplus"), "cost_output"), one_of(("random", "zero"), "cost_head_init"))
@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Network dimensions (the reference values are the defaults)."""

    conv_features: tuple[int, ...] = (32, 64)  # output channels of each conv block (conv, PReLU, max-pool 2)
    kernel_size: int = 5  # square conv kernel side, VALID padding
    dense_features: tuple[int, ...] = (256, 256)  # hidden dense widths of f_vis (PReLU after each)
    embedding_dim: int = 6  # k: dimension of the embedding phi
    cost_features: tuple[int, ...] = (32, 32, 16)  # hidden widths of J_c (ReLU after each)
    prelu_slope_init: float = 0.25  # initial negative slope of every PReLU (PyTorch's default)
    cost_bias_init: float = 0.5  # initial bias of J_c's output: costs start > 0, so the output ReLU is not dead
    # J_c's output non-linearity. "relu" (the reference): a cost pushed below 0 stays at 0 with no
    # gradient, so cheap classes collapse together; "softplus" keeps them ordered (docs/preferences.md).
    cost_output: str = "relu"
    # J_c's last layer at the start: "random" (Flax's default) or "zero" weights, so that every
    # embedding starts at the cost output(cost_bias_init). With unnormalised embeddings (|phi| ~ 15-30)
    # a random head can start whole classes deep in the output's flat tail, where no loss moves
    # them again (docs/preferences.md, "Why J_c collapses").
    cost_head_init: str = "random"


# Inputs in [0, 255] map to [-1, 1]: one constant pair shared by every caller.
PIXEL_SCALE = 1.0 / 127.5
PIXEL_OFFSET = -1.0


def normalise_patches(patches: jax.Array, dtype=jnp.float32) -> jax.Array:
    """(..., S, S, 3) uint8 or float in [0, 255] -> float in [-1, 1] of `dtype`."""
    return (patches.astype(jnp.float32) * PIXEL_SCALE + PIXEL_OFFSET).astype(dtype)


def conv_output_side(patch_px: int, config: ModelConfig) -> int:
    """Spatial side of f_vis's last feature map for patch_px x patch_px inputs."""
    side = patch_px
    for _ in config.conv_features:
        side = (side - config.kernel_size + 1) // 2
    return side


def flatten_size(patch_px: int, config: ModelConfig) -> int:
    """Width of the flattened conv features (3136 for the reference net on 40x40 patches)."""
    return conv_output_side(patch_px, config) ** 2 * config.conv_features[-1]


class VisualEmbedding(nnx.Module):
    """f_vis: (N, S, S, 3) patches in [0, 255] -> (N, embedding_dim) float32."""

    def __init__(self, patch_px: int, config: ModelConfig, *, rngs: nnx.Rngs):
        if conv_output_side(patch_px, config) < 1:
            raise ValueError(f"patches of {patch_px} px are too small for {len(config.conv_features)} conv blocks "
                             f"of kernel {config.kernel_size} (the feature map would vanish)")
        self.patch_px = patch_px
        channels = (3, *config.conv_features)
        self.convs = nnx.List([nnx.Conv(a, b, (config.kernel_size, config.kernel_size), padding="VALID", rngs=rngs)
                               for a, b in itertools.pairwise(channels)])
        self.conv_acts = nnx.List([nnx.PReLU(config.prelu_slope_init) for _ in config.conv_features])
        widths = (flatten_size(patch_px, config), *config.dense_features, config.embedding_dim)
        self.denses = nnx.List([nnx.Linear(a, b, rngs=rngs) for a, b in itertools.pairwise(widths)])
        self.dense_acts = nnx.List([nnx.PReLU(config.prelu_slope_init) for _ in config.dense_features])

    def __call__(self, patches: jax.Array) -> jax.Array:
        x = normalise_patches(patches, self.convs[0].kernel.dtype)
        for conv, act in zip(self.convs, self.conv_acts, strict=True):
            x = nnx.max_pool(act(conv(x)), (2, 2), strides=(2, 2), padding="VALID")
        x = x.reshape(*x.shape[:-3], -1)
        for dense, act in zip(self.denses[:-1], self.dense_acts, strict=True):
            x = act(dense(x))
        return self.denses[-1](x).astype(jnp.float32)


class CostHead(nnx.Module):
    """J_c: (N, embedding_dim) -> (N,) costs >= 0 (ReLU output)."""

    def __init__(self, config: ModelConfig, *, rngs: nnx.Rngs):
        widths = (config.embedding_dim, *config.cost_features, 1)
        self.layers = nnx.List([nnx.Linear(a, b, rngs=rngs) for a, b in itertools.pairwise(widths)])
        self.layers[-1].bias[...] = jnp.full((1,), config.cost_bias_init, jnp.float32)
        if config.cost_head_init == "zero":
            self.layers[-1].kernel[...] = jnp.zeros_like(self.layers[-1].kernel[...])
        self.output = {"relu": jax.nn.relu, "softplus": jax.nn.softplus}[config.cost_output]

    def __call__(self, phi: jax.Array) -> jax.Array:
        x = phi.astype(self.layers[0].kernel.dtype)
        for layer in self.layers[:-1]:
            x = jax.nn.relu(layer(x))
        x = self.output(self.layers[-1](x))
        return x[..., 0].astype(jnp.float32)


class ModelFunctions(NamedTuple):
    """Pure functions over plain-dict params (see `model_functions`)."""

    embed: Callable[[Params, jax.Array], jax.Array]  # (params, (N, S, S, 3)) -> (N, k)
    cost_of_embedding: Callable[[Params, jax.Array], jax.Array]  # (params, (N, k)) -> (N,)
    cost: Callable[[Params, jax.Array], jax.Array]  # (params, (N, S, S, 3)) -> (N,)


def _modules(patch_px: int, config: ModelConfig, key: jax.Array | int = 0) -> tuple[VisualEmbedding, CostHead]:
    rngs = nnx.Rngs(params=key)
    return VisualEmbedding(patch_px, config, rngs=rngs), CostHead(config, rngs=rngs)


def init_params(key: jax.Array, patch_px: int, config: ModelConfig) -> Params:
    """Fresh parameters {"vis": ..., "cost": ...} as nested dicts of float32 arrays."""
    vis, head = _modules(patch_px, config, key)
    return {"vis": nnx.to_pure_dict(nnx.split(vis)[1]), "cost": nnx.to_pure_dict(nnx.split(head)[1])}


def model_functions(patch_px: int, config: ModelConfig) -> ModelFunctions:
    """Pure embed / cost functions for params made by `init_params` with the same arguments.

    The graph definitions are built abstractly (no parameter allocation); `nnx.merge` inside the
    functions rebuilds the modules from the params on every (traced) call, which jit folds away.
    """
    vis_def, head_def = (nnx.split(m)[0] for m in nnx.eval_shape(lambda: _modules(patch_px, config)))

    def embed(params: Params, patches: jax.Array) -> jax.Array:
        return nnx.merge(vis_def, params["vis"])(patches)

    def cost_of_embedding(params: Params, phi: jax.Array) -> jax.Array:
        return nnx.merge(head_def, params["cost"])(phi)

    def cost(params: Params, patches: jax.Array) -> jax.Array:
        return cost_of_embedding(params, embed(params, patches))

    return ModelFunctions(embed, cost_of_embedding, cost)


def cast_params(params: Params, dtype) -> Params:
    """Params with every floating array cast to `dtype` (bf16 compute, float32 master copy)."""
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, params)


def param_shapes(params: Params) -> dict:
    """{"vis/convs/0/kernel": [5, 5, 3, 32], ...}: what a checkpoint's architecture is compared by."""
    flat = jax.tree_util.tree_flatten_with_path(params)[0]
    return {"/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path): list(leaf.shape)
            for path, leaf in flat}
