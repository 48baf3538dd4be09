"""Losses and training of f_vis and J_c from mined triplets (docs/architecture.md).

    L_vis = max(|f(I_a) - f(I_s)| - |f(I_a) - f(I_d)| + delta, 0)            (plain L2 distances)
    L_c   = max(J_c(phi_a) - J_c(phi_d) + delta_c, 0) + max(J_c(phi_s) - J_c(phi_d) + delta_c, 0)

Phases, in order (TrainConfig): `vis_steps` of L_vis on f_vis, then `cost_steps` of L_c on J_c
with f_vis frozen (the paper's order), then optionally `joint_steps` of L_vis + cost_weight * L_c
on both. Each phase has its own optax optimiser (AdamW, warmup + cosine schedule, clipping).
Fine-tuning with replayed old demos adds `anchor_weight` * L_a to every phase:

    L_a   = mean over the replayed triplets' patches of (J_c(f_vis(I)) - J_c0(f_vis0(I)))^2

with f_vis0, J_c0 the run fine-tuning starts from, so ground the model knew keeps its cost.

Scale: the dataset (frames, poses, triplet indices) lives on device, replicated; every step draws
its batch of triplet indices on device from fold_in(key, step), cuts the three patches of each
triplet with `project_patches_from_frames` inside the jitted step, and runs `steps_per_call` steps per call with
lax.scan. The batch axis is sharded over a Mesh of all devices (data parallel; XLA inserts the
gradient all-reduce), so 1 or N devices compute the same loss. With `distributed` set,
`jax.distributed.initialize()` joins the hosts first; every host mines the same dataset.

Run directory: config.json (resolved config), run.json (architecture, demos, mining reports),
metrics.jsonl (one JSON line per call), checkpoints/ (orbax, see vrlpap_jax.checkpoint).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from vrlpap_jax import checkpoint as ckpt
from vrlpap_jax.augment import augmented
from vrlpap_jax.balance import BalanceConfig, embedding_rows, in_chunks, neighbour_driven_share
from vrlpap_jax.camera import Camera
from vrlpap_jax.errors import ConfigError, VrlpapError
from vrlpap_jax.models import (
    ModelConfig,
    ModelFunctions,
    Params,
    cast_params,
    init_params,
    model_functions,
    param_shapes,
)
from vrlpap_jax.projection import PatchSpec, project_patches_from_frames
from vrlpap_jax.triplets import RoutePairs, TripletDataset, TripletSet, UndrivenViews
from vrlpap_jax.validate import Relation, above, at_least, checked, one_of, within

PHASES = ("vis", "cost", "joint")
TRAINABLE = {"vis": ("vis",), "cost": ("cost",), "joint": ("vis", "cost")}
log = logging.getLogger(__name__)
UNDRIVEN_VIEWS_FILE = "undriven_views.npz"  # the "embedding" rule's never-driven views (frame, pose) of a run
DISTANCE_EPS = 1e-12  # squared distances are floored here so the gradient of sqrt stays finite at 0


@checked(at_least(1, "batch_size", "steps_per_call", "checkpoint_every_steps", "keep_checkpoints"),
         at_least(0, "vis_steps", "cost_steps", "joint_steps", "warmup_steps"),
         Relation("vis_steps", lambda t: t.vis_steps + t.cost_steps + t.joint_steps >= 1,
                  "at least one training step over vis_steps, cost_steps and joint_steps"),
         above(0, "learning_rate", "grad_clip_norm", "margin_vis", "margin_cost", "frame_scale"),
         at_least(0.0, "weight_decay", "cost_weight", "local_cost_weight", "route_weight", "route_margin",
                  "undriven_weight", "anchor_weight", "cost_min_separation", "new_margin_cost"),
         within(0.0, 1.0, "augment_brightness", high_open=True),
         at_least(1, "route_batch", "undriven_batch", "anchor_batch"),
         one_of(("cosine", "constant"), "schedule"),
         one_of(("float32", "bfloat16"), "compute_dtype"))
@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """How f_vis and J_c are trained."""

    batch_size: int = 1024  # triplets per gradient step, over all devices (a multiple of the device count)
    vis_steps: int = 4000  # phase 1: L_vis on f_vis
    cost_steps: int = 2000  # phase 2: L_c on J_c, f_vis frozen
    joint_steps: int = 0  # phase 3 (optional): L_vis + cost_weight * L_c on both networks
    steps_per_call: int = 50  # gradient steps per jitted call (lax.scan); also the logging interval
    learning_rate: float = 1e-3  # peak learning rate of each phase
    warmup_steps: int = 100  # linear warmup at the start of each phase
    schedule: str = "cosine"  # "cosine" (decay to 10 % of peak over the phase) or "constant"
    weight_decay: float = 1e-4  # AdamW decoupled weight decay
    grad_clip_norm: float = 1.0  # global gradient norm clip
    margin_vis: float = 1.0  # delta of L_vis (embedding units)
    margin_cost: float = 1.0  # delta_c of L_c (cost units)
    cost_weight: float = 1.0  # weight of L_c in the joint phase
    # Joint phase: f_vis also learns through the views of L_r's route pairs and L_u's never-driven
    # ground. False: their embeddings are held fixed, as in the J_c phase, and a step back-propagates
    # f_vis through the 3 x batch_size triplet patches only (not route_batch x 2 x K + undriven_batch more).
    joint_route_gradients: bool = True
    local_cost_weight: float = 1.0  # weight of the paper's per-triplet L_c within the cost loss
    # L_c ranks only triplets whose avoided patch lies more than this many times the batch's median
    # d(anchor, similar) from the anchor in f_vis (0: every triplet). Closer ones look like the
    # ground the demo drove: the demo preferred that place (or route), not a kind of ground.
    cost_min_separation: float = 0.0
    route_weight: float = 0.0  # weight of the route ranking loss L_r within the cost loss (needs route pairs)
    route_margin: float = 1.0  # delta_r of L_r (cost per metre), scaled by each pair's far share
    route_batch: int = 32  # route pairs per gradient step
    undriven_weight: float = 0.0  # weight of L_u: never-driven ground above driven (train.balance.undriven_max_share)
    undriven_batch: int = 64  # never-driven patches per gradient step
    compute_dtype: str = "float32"  # "float32" or "bfloat16" (mixed precision: float32 master params)
    checkpoint_every_steps: int = 500  # save at least this often (and at every phase end)
    keep_checkpoints: int = 3  # orbax max_to_keep
    frame_scale: float = 1.0  # resize demo frames (and calibration) by this before cutting patches
    distributed: bool = False  # call jax.distributed.initialize() first (multi-host runs)
    progress: bool = True  # print a progress line (steps, rate, ETA) to stderr
    balance: BalanceConfig = BalanceConfig()  # label-free rebalancing of the mined triplets (vrlpap_jax/balance.py)
    replay_share: float = 0.5  # fine-tuning with replayed old demos: share of triplets drawn from them
    anchor_weight: float = 0.0  # fine-tuning with replayed old demos: weight of L_a (their ground keeps its cost)
    # Fine-tuning with replayed old demos: delta_c of L_c on the new demos' triplets (0: margin_cost), so
    # what they avoid is set that much above what they drive while the old triplets keep margin_cost.
    new_margin_cost: float = 0.0
    anchor_batch: int = 256  # triplets of each batch (every batch_size / anchor_batch-th) that L_a looks at
    # Every patch a step cuts is seen under a random symmetry of the square and brightness gain in
    # [1 - augment_brightness, 1 + augment_brightness] (vrlpap_jax/augment.py): ground from above has no
    # up, and a class's look changes with the light and the texture sample. False / 0: off.
    augment_symmetries: bool = False
    augment_brightness: float = 0.0


class TrainData(NamedTuple):
    """The dataset on device. F frames, N triplets, C cameras (TripletDataset, vrlpap_jax.triplets)."""

    frames: jax.Array  # (F, H, W, 3) uint8
    frame_poses: jax.Array  # (F, 3) float32
    frame_camera: jax.Array  # (F,) int32
    cameras: Camera  # every leaf with a leading (C,) axis
    frame_a: jax.Array  # (N,) int32
    frame_s: jax.Array  # (N,) int32
    ground_pose: jax.Array  # (N, 3) float32
    dissimilar_pose: jax.Array  # (N, 3) float32
    routes: RoutePairs  # route pairs (R >= 1: a dataset without any carries one pair with no views)
    undriven: UndrivenViews  # never-driven ground (U >= 0; U = 0: L_u is off)
    replayed: jax.Array  # (N,) bool: the triplet comes from a replayed old demo (fine-tuning)


class TrainState(NamedTuple):
    step: jax.Array  # () int32, global step over all phases
    params: Params
    opt_state: Any
    key: jax.Array  # typed key; batch of step s comes from fold_in(key, s)


class TrainResult(NamedTuple):
    run_dir: Path
    params: Params
    step: int
    metrics: list[dict]


# --------------------------------------------------------------------------- losses


def l2_distance(a: jax.Array, b: jax.Array) -> jax.Array:
    """(...,) Euclidean distance over the last axis."""
    return jnp.sqrt(jnp.maximum(jnp.sum(jnp.square(a - b), axis=-1), DISTANCE_EPS))


def triplet_loss(phi_a: jax.Array, phi_s: jax.Array, phi_d: jax.Array, margin: float) -> jax.Array:
    """(N,) L_vis = max(|a - s| - |a - d| + margin, 0) for embeddings (N, k)."""
    return jax.nn.relu(l2_distance(phi_a, phi_s) - l2_distance(phi_a, phi_d) + margin)


def separated(phi: jax.Array, mask: jax.Array, factor: float) -> jax.Array:
    """(B,) float mask: the avoided embedding phi[:, 2] lies more than factor x the median (over the
    `mask`ed triplets) of |phi_a - phi_s| from the anchor phi[:, 0]. No gradient flows through it."""
    phi = jax.lax.stop_gradient(phi)
    d_as, d_ad = l2_distance(phi[:, 0], phi[:, 1]), l2_distance(phi[:, 0], phi[:, 2])
    scale = jnp.nanmedian(jnp.where(mask > 0, d_as, jnp.nan))
    return (d_ad > factor * scale).astype(jnp.float32)


def cost_loss(c_a: jax.Array, c_s: jax.Array, c_d: jax.Array, margin: float) -> jax.Array:
    """(N,) L_c = max(c_a - c_d + margin, 0) + max(c_s - c_d + margin, 0) for costs (N,)."""
    return jax.nn.relu(c_a - c_d + margin) + jax.nn.relu(c_s - c_d + margin)


def route_costs(costs: jax.Array, seen: jax.Array, length: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Integrated cost (R, 2) of each side of route pairs from point costs (R, 2, K): the mean over
    the points in view (`seen`) times the side's length; and (R,) whether both sides are half seen."""
    w = seen.astype(jnp.float32)
    count = jnp.sum(w, axis=-1)
    mean = jnp.sum(w * costs, axis=-1) / jnp.maximum(count, 1.0)
    return mean * length, jnp.all(count >= 0.5 * costs.shape[-1], axis=-1)


def undriven_loss(c_driven: jax.Array, driven_ok: jax.Array, c_undriven: jax.Array, undriven_ok: jax.Array,
                  margin: float) -> jax.Array:
    """() L_u = mean over (driven i, never-driven j) of max(c_i - c_j + margin, 0): ground no demo
    drives on costs more than every ground a demo drives on. *_ok: (N,) / (U,) masks."""
    pair = driven_ok[:, None] * undriven_ok[None, :]
    hinge = jax.nn.relu(c_driven[:, None] - c_undriven[None, :] + margin)
    return jnp.sum(pair * hinge) / jnp.maximum(jnp.sum(pair), 1.0)


def anchor_loss(costs: jax.Array, init_costs: jax.Array, ok: jax.Array) -> jax.Array:
    """() L_a = mean over the `ok` entries of (costs - init_costs)^2: how far the cost of ground the
    init run knew has moved. All three arrays have one shape."""
    ok = ok.astype(jnp.float32)
    return jnp.sum(ok * jnp.square(costs - init_costs)) / jnp.maximum(jnp.sum(ok), 1.0)


def route_loss(route_cost: jax.Array, length: jax.Array, far_share: jax.Array, margin: float) -> jax.Array:
    """(R,) L_r = max((C_stretch - C_shortcut) / len_shortcut + margin * far_share, 0): the driven
    stretch must cost less than its shortcut, by a margin that grows with how far the shortcut leaves it."""
    return jax.nn.relu((route_cost[:, 0] - route_cost[:, 1]) / jnp.maximum(length[:, 1], 1e-3) + margin * far_share)


# --------------------------------------------------------------------------- data on device


def stack_cameras(cameras: Sequence[Camera]) -> Camera:
    return jax.tree.map(lambda *xs: jnp.stack(xs), *cameras)


def make_mesh(devices=None) -> Mesh:
    """A 1-D data-parallel mesh ("data") over all (global) devices."""
    return Mesh(np.array(jax.devices() if devices is None else devices), ("data",))


def replicate(tree, mesh: Mesh):
    """Every leaf as a global array replicated over `mesh` (works on one host and many)."""
    sharding = NamedSharding(mesh, P())

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(put, tree)


def device_data(dataset: TripletDataset, mesh: Mesh, replayed: np.ndarray | None = None) -> TrainData:
    """The dataset on `mesh`, replicated; replayed: (N,) bool, the triplets of replayed old demos."""
    t, routes = dataset.triplets, dataset.routes
    if not routes.size:  # one pair nobody sees: the route loss masks it out
        routes = RoutePairs(np.zeros((1, *routes.pose.shape[1:]), np.float32),
                            np.full((1, *routes.frame.shape[1:]), -1, np.int32), np.ones((1, 2), np.float32),
                            np.zeros((1,), np.float32))
    host = TrainData(dataset.frames, dataset.frame_poses.astype(np.float32), dataset.frame_camera.astype(np.int32),
                     jax.tree.map(np.asarray, stack_cameras([c.camera() for c in dataset.calibrations])),
                     t.frame_a, t.frame_s, t.ground_pose, t.dissimilar_pose, routes, dataset.undriven,
                     np.zeros(t.size, bool) if replayed is None else np.asarray(replayed, bool))
    return replicate(host, mesh)


def cut_views(data: TrainData, frames: jax.Array, ground_poses: jax.Array, spec: PatchSpec
              ) -> tuple[jax.Array, jax.Array]:
    """Patches P(ground_pose, pose of frame) (M, S, S, 3) uint8 and their validity (M,), each cut
    from its own frame with that frame's camera.

    Pixels are read straight from the frame stack (`project_patches_from_frames`, one gather):
    no per-patch copy of a whole frame, whatever the batch size.
    """
    def view(frame, ground_pose):
        camera = jax.tree.map(lambda x: x[data.frame_camera[frame]], data.cameras)
        patch, validity = project_patches_from_frames(camera, data.frames, frame[None], data.frame_poses[frame][None],
                                                      ground_pose[None], spec)
        return patch[0], validity[0]

    return jax.vmap(view)(frames, ground_poses)


def cut_triplet(data: TrainData, index: jax.Array, spec: PatchSpec) -> tuple[jax.Array, jax.Array]:
    """The three patches of triplet `index`: (3, S, S, 3) uint8 (anchor, similar, dissimilar) and
    their validity (3,). Anchor and dissimilar come from frame_a, similar from frame_s."""
    fa, fs = data.frame_a[index], data.frame_s[index]
    ground = jnp.stack([data.ground_pose[index], data.ground_pose[index], data.dissimilar_pose[index]])
    return cut_views(data, jnp.stack([fa, fs, fa]), ground, spec)


def cut_route_batch(data: TrainData, key: jax.Array, batch: int, spec: PatchSpec) -> tuple[jax.Array, ...]:
    """A random batch of route pairs: patches (B, 2, K, S, S, 3), whether each point is seen (B, 2, K)
    (it has a view and its patch is valid), lengths (B, 2) and far shares (B,). Each point is cut
    from one of its frames, drawn at random."""
    key_pairs, key_views = jax.random.split(key)
    r = data.routes
    index = jax.random.randint(key_pairs, (batch,), 0, r.length.shape[0])
    frames = r.frame[index]  # (B, 2, K, V)
    pick = jnp.argmax(jnp.where(frames >= 0, jax.random.uniform(key_views, frames.shape), -1.0), axis=-1)
    frame = jnp.take_along_axis(frames, pick[..., None], -1)[..., 0]  # (B, 2, K)
    patches, validity = cut_views(data, jnp.maximum(frame, 0).reshape(-1), r.pose[index].reshape(-1, 3), spec)
    seen = (frame >= 0) & (validity.reshape(frame.shape) >= spec.min_validity)
    return patches.reshape(*frame.shape, *patches.shape[1:]), seen, r.length[index], r.far_share[index]


def cut_undriven_batch(data: TrainData, key: jax.Array, batch: int, spec: PatchSpec) -> tuple[jax.Array, jax.Array]:
    """A random batch of never-driven patches (B, S, S, 3) and their validity (B,)."""
    index = jax.random.randint(key, (batch,), 0, data.undriven.frame.shape[0])
    return cut_views(data, data.undriven.frame[index], data.undriven.pose[index], spec)


def cut_batch(data: TrainData, indices: jax.Array, spec: PatchSpec) -> tuple[jax.Array, jax.Array]:
    """(B, 3, S, S, 3) patches and (B, 3) validity of triplets `indices` (B,)."""
    return jax.vmap(cut_triplet, in_axes=(None, 0, None))(data, indices, spec)


# --------------------------------------------------------------------------- step


def phase_plan(config: TrainConfig) -> list[tuple[str, int, int]]:
    """[(phase, first global step, last + 1)] of the phases with steps."""
    plan, start = [], 0
    for phase, steps in zip(PHASES, (config.vis_steps, config.cost_steps, config.joint_steps), strict=True):
        if steps > 0:
            plan.append((phase, start, start + steps))
            start += steps
    return plan


def make_optimizer(config: TrainConfig, phase_steps: int) -> optax.GradientTransformation:
    if config.schedule == "cosine":
        warmup = min(config.warmup_steps, max(phase_steps - 1, 0))
        lr = optax.warmup_cosine_decay_schedule(0.0, config.learning_rate, warmup, max(phase_steps, warmup + 1),
                                                end_value=0.1 * config.learning_rate)
    elif config.schedule == "constant":
        lr = optax.linear_schedule(0.0, config.learning_rate, max(config.warmup_steps, 1))
    else:
        raise ConfigError(f"train.schedule must be 'cosine' or 'constant', got {config.schedule!r}")
    return optax.chain(optax.clip_by_global_norm(config.grad_clip_norm),
                       optax.adamw(lr, weight_decay=config.weight_decay))


def trainable_part(params: Params, phase: str) -> Params:
    return {k: params[k] for k in TRAINABLE[phase]}


def _dtype(config: TrainConfig):
    if config.compute_dtype not in ("float32", "bfloat16"):
        raise ConfigError(f"train.compute_dtype must be 'float32' or 'bfloat16', got {config.compute_dtype!r}")
    return jnp.dtype(config.compute_dtype)


def embedding_frozen_for_views(phase: str, config: TrainConfig) -> bool:
    """Whether the route pairs' and never-driven views reach J_c only (their embeddings held fixed)."""
    return phase == "cost" or (phase == "joint" and not config.joint_route_gradients)


def route_losses(fns: ModelFunctions, compute: Params, route_batch: tuple, phase: str, config: TrainConfig
                 ) -> tuple[jax.Array, dict]:
    """Mean L_r over a route batch (`cut_route_batch`) and its metrics."""
    patches, seen, length, far_share = route_batch
    phi = fns.embed(compute, patches.reshape(-1, *patches.shape[3:]))
    phi = jax.lax.stop_gradient(phi) if embedding_frozen_for_views(phase, config) else phi
    costs = fns.cost_of_embedding(compute, phi).reshape(seen.shape)
    integrated, ok = route_costs(costs, seen, length)
    ok = ok.astype(jnp.float32)
    count = jnp.maximum(jnp.sum(ok), 1.0)
    loss = jnp.sum(ok * route_loss(integrated, length, far_share, config.route_margin)) / count
    return loss, {"loss_route": loss, "route_order": jnp.sum(ok * (integrated[:, 0] < integrated[:, 1])) / count,
                  "route_valid_fraction": jnp.mean(ok)}


def batch_losses(fns: ModelFunctions, params: Params, patches: jax.Array, validity: jax.Array, phase: str,
                 config: TrainConfig, min_validity: float, route_batch: tuple | None = None,
                 undriven_batch: tuple | None = None, anchor_batch: tuple | None = None,
                 cost_margin: jax.Array | float | None = None) -> tuple[jax.Array, dict]:
    """Scalar loss of a batch of triplet patches (B, 3, S, S, 3) and its metrics; with a route batch
    the cost loss is local_cost_weight * L_c + route_weight * L_r, with a batch of never-driven
    patches (U, S, S, 3) and their validity (U,) it adds undriven_weight * L_u. anchor_batch
    (`anchor_costs`): the init run's costs of every `stride`-th triplet and where they count; every
    phase then adds anchor_weight * L_a. cost_margin: L_c's delta_c, one or per triplet (B,)
    (`cost_margins`; None: config.margin_cost).

    Triplets with any patch below min_validity (rare: mining checked them) are masked out.
    """
    B = patches.shape[0]
    compute = cast_params(params, _dtype(config))
    phi = fns.embed(compute, patches.reshape(B * 3, *patches.shape[2:])).reshape(B, 3, -1)
    mask = jnp.all(validity >= min_validity, axis=-1).astype(jnp.float32)
    count = jnp.maximum(jnp.sum(mask), 1.0)
    l_vis = triplet_loss(phi[:, 0], phi[:, 1], phi[:, 2], config.margin_vis)
    phi_for_cost = jax.lax.stop_gradient(phi) if phase == "cost" else phi
    costs = fns.cost_of_embedding(compute, phi_for_cost.reshape(B * 3, -1)).reshape(B, 3)
    l_c = cost_loss(costs[:, 0], costs[:, 1], costs[:, 2], config.margin_cost if cost_margin is None else cost_margin)
    mean_vis = jnp.sum(mask * l_vis) / count
    cost_mask = mask * separated(phi, mask, config.cost_min_separation) if config.cost_min_separation else mask
    mean_c = jnp.sum(cost_mask * l_c) / jnp.maximum(jnp.sum(cost_mask), 1.0)
    cost_term, extra_metrics = config.local_cost_weight * mean_c, {}
    if route_batch is not None:
        mean_r, extra_metrics = route_losses(fns, compute, route_batch, phase, config)
        cost_term = cost_term + config.route_weight * mean_r
    if undriven_batch is not None:
        u_patches, u_validity = undriven_batch
        phi_u = fns.embed(compute, u_patches)
        phi_u = jax.lax.stop_gradient(phi_u) if embedding_frozen_for_views(phase, config) else phi_u
        c_u = fns.cost_of_embedding(compute, phi_u)
        mean_u = undriven_loss(costs[:, 0], mask, c_u, (u_validity >= min_validity).astype(jnp.float32),
                               config.margin_cost)
        cost_term = cost_term + config.undriven_weight * mean_u
        extra_metrics = {**extra_metrics, "loss_undriven": mean_u}
    loss = {"vis": mean_vis, "cost": cost_term, "joint": mean_vis + config.cost_weight * cost_term}[phase]
    if anchor_batch is not None:
        init_costs, ok, stride = anchor_batch
        mean_a = anchor_loss(costs[::stride], init_costs, ok)
        loss = loss + config.anchor_weight * mean_a
        extra_metrics = {**extra_metrics, "loss_anchor": mean_a}
    metrics = {**extra_metrics,
        "loss": loss, "loss_vis": mean_vis, "loss_cost": mean_c, "valid_fraction": jnp.mean(mask),
        "cost_ranked_fraction": jnp.sum(cost_mask) / count,
        # Share of triplets already ordered: d(a, s) < d(a, d), and c_a, c_s < c_d.
        "vis_order": jnp.sum(mask * (l2_distance(phi[:, 0], phi[:, 1]) < l2_distance(phi[:, 0], phi[:, 2]))) / count,
        "cost_order": jnp.sum(mask * (jnp.maximum(costs[:, 0], costs[:, 1]) < costs[:, 2])) / count,
        "cost_path": jnp.sum(mask * 0.5 * (costs[:, 0] + costs[:, 1])) / count,
        "cost_avoided": jnp.sum(mask * costs[:, 2]) / count,
    }
    return loss, metrics


def cost_margins(config: TrainConfig, replayed: jax.Array, indices: jax.Array) -> jax.Array | float:
    """delta_c of L_c for triplets `indices` (B,): `new_margin_cost` for those not `replayed` (N,),
    the new demos' triplets of a fine-tune, and `margin_cost` for the rest (`margins_for_replay`
    switches new_margin_cost off where nothing is replayed)."""
    if not config.new_margin_cost:
        return config.margin_cost
    return jnp.where(replayed[indices], config.margin_cost, config.new_margin_cost)


def margins_for_replay(config: TrainConfig, replayed: np.ndarray | None) -> TrainConfig:
    """`config` as the training steps use it: without replayed old demos (a first training, or a
    fine-tune without replay) every triplet is a new demo's and keeps `margin_cost`. Decided once
    here, so the jitted step needs no look at the whole `replayed` mask."""
    if replayed is not None and np.any(replayed):
        return config
    return dataclasses.replace(config, new_margin_cost=0.0)


def anchor_costs(fns: ModelFunctions, init_params: Params, data: TrainData, indices: jax.Array, patches: jax.Array,
                 validity: jax.Array, config: TrainConfig, min_validity: float) -> tuple[jax.Array, jax.Array, int]:
    """L_a's batch: the init run's costs (B / stride, 3) of every `stride`-th triplet of the batch
    (strided, so each device of a sharded batch keeps its share), whether each counts (a replayed
    triplet's valid patch), and the stride."""
    stride = max(config.batch_size // config.anchor_batch, 1)
    sub = patches[::stride]
    compute = cast_params(init_params, _dtype(config))
    init_costs = fns.cost(compute, sub.reshape(-1, *sub.shape[2:])).reshape(sub.shape[:2])
    ok = data.replayed[indices[::stride]][:, None] & (validity[::stride] >= min_validity)
    return jax.lax.stop_gradient(init_costs), ok, stride


def make_train_call(fns: ModelFunctions, spec: PatchSpec, config: TrainConfig, phase: str,
                    optimizer: optax.GradientTransformation, mesh: Mesh, num_steps: int) -> Callable:
    """jit((state, data, init_params) -> (state, metrics averaged over the steps)) running `num_steps`
    steps. init_params: the run a fine-tune starts from (L_a), or None."""
    batch_sharding = NamedSharding(mesh, P("data"))
    if config.batch_size % mesh.size:
        raise ConfigError(f"train.batch_size {config.batch_size} must be a multiple of the {mesh.size} devices")

    def one_step(state: TrainState, data: TrainData, init_params: Params | None):
        key = jax.random.fold_in(state.key, state.step)
        indices = jax.random.randint(key, (config.batch_size,), 0, data.frame_a.shape[0])
        indices = jax.lax.with_sharding_constraint(indices, batch_sharding)

        def augment(patches, salt):  # every cut patch under its own draw (identity when both are off)
            return augmented(jax.random.fold_in(key, salt), patches, config.augment_symmetries,
                             config.augment_brightness)

        patches, validity = cut_batch(data, indices, spec)
        patches = augment(patches, 3)
        routes = cut_route_batch(data, jax.random.fold_in(key, 1), config.route_batch, spec) \
            if phase != "vis" and config.route_weight > 0 else None
        routes = routes if routes is None else (augment(routes[0], 4), *routes[1:])
        undriven = cut_undriven_batch(data, jax.random.fold_in(key, 2), config.undriven_batch, spec) \
            if phase != "vis" and config.undriven_weight > 0 and data.undriven.frame.shape[0] else None
        undriven = undriven if undriven is None else (augment(undriven[0], 5), undriven[1])
        anchored = anchor_costs(fns, init_params, data, indices, patches, validity, config, spec.min_validity) \
            if init_params is not None and config.anchor_weight > 0 else None

        def loss_fn(trainable):
            return batch_losses(fns, {**state.params, **trainable}, patches, validity, phase, config,
                                spec.min_validity, routes, undriven, anchored,
                                cost_margins(config, data.replayed, indices))

        grads, metrics = jax.grad(loss_fn, has_aux=True)(trainable_part(state.params, phase))
        updates, opt_state = optimizer.update(grads, state.opt_state, trainable_part(state.params, phase))
        trainable = optax.apply_updates(trainable_part(state.params, phase), updates)
        metrics["grad_norm"] = optax.tree.norm(grads)
        return TrainState(state.step + 1, {**state.params, **trainable}, opt_state, state.key), metrics

    def call(state: TrainState, data: TrainData, init_params: Params | None = None):
        state, metrics = jax.lax.scan(lambda s, _: one_step(s, data, init_params), state, None, length=num_steps)
        return state, jax.tree.map(jnp.mean, metrics)

    # Everything but the batch axis inside the step is replicated; pinning the state's sharding on
    # both sides keeps one compiled executable per call length (no recompile on the 2nd call).
    replicated = NamedSharding(mesh, P())
    return jax.jit(call, in_shardings=replicated, out_shardings=replicated, donate_argnums=0)


def make_state(step: int, params: Params, opt_state, key: jax.Array, mesh: Mesh) -> TrainState:
    """A TrainState with every leaf replicated over `mesh` (so jit sees the same input shardings
    on the first call as on later ones and compiles once)."""
    replicated = NamedSharding(mesh, P())
    return TrainState(jax.device_put(jnp.asarray(step, jnp.int32), replicated), params, opt_state,
                      jax.device_put(key, replicated))


@functools.lru_cache(maxsize=32)
def cached_train_call(spec: PatchSpec, model: ModelConfig, config: TrainConfig, phase: str, phase_steps: int,
                      mesh: Mesh, num_steps: int) -> Callable:
    """`make_train_call` memoised on its (hashable) settings: runs in one process that share a
    config (resume, tests, fine-tuning after training) reuse the compiled step."""
    return make_train_call(model_functions(spec.size_px, model), spec, config, phase,
                           make_optimizer(config, phase_steps), mesh, num_steps)


def _step_settings(config: TrainConfig) -> TrainConfig:
    """`config` with the fields that do not change the compiled step set to their defaults
    (so e.g. another checkpoint interval or step count reuses the compiled call)."""
    return dataclasses.replace(config, vis_steps=0, cost_steps=0, joint_steps=0, steps_per_call=0,
                               checkpoint_every_steps=0, keep_checkpoints=0, frame_scale=1.0, distributed=False,
                               progress=False, balance=BalanceConfig(), replay_share=0.5)


# --------------------------------------------------------------------------- run


def architecture(spec: PatchSpec, model: ModelConfig, params: Params) -> dict:
    """What a checkpoint must match: model dims, patch size and every parameter shape."""
    return {"model": dataclasses.asdict(model), "patch_px": spec.size_px,
            "param_shapes": param_shapes(params)}


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    return str(x)


class Progress:
    """One progress line: phase, steps, rate, loss, ETA (rewritten in place on a terminal)."""

    def __init__(self, total_steps: int, batch_size: int, enabled: bool, stream=sys.stderr):
        self.total, self.batch, self.enabled, self.stream = total_steps, batch_size, enabled, stream
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self.start = time.perf_counter()
        self.start_step = None

    def update(self, step: int, phase: str, metrics: dict, rate: float) -> None:
        if not self.enabled:
            return
        if self.start_step is None:
            self.start_step = step
        done = step - self.start_step
        elapsed = time.perf_counter() - self.start
        eta = (self.total - step) * elapsed / done if done > 0 else float("nan")
        eta_text = time.strftime("%H:%M:%S", time.gmtime(eta)) if math.isfinite(eta) else "--:--:--"
        line = (f"[{phase:5s}] step {step:7d}/{self.total} {100 * step / max(self.total, 1):5.1f}%  "
                f"loss {metrics['loss']:.4f}  {rate:,.0f} triplets/s  ETA {eta_text}")
        self.stream.write(("\r" + line) if self.tty else line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")


def load_demos(roots: Sequence[str | os.PathLike]) -> list:
    """Every demo under the given directories (vrlpap_jax.io.demo.find_demos + load_demo)."""
    from vrlpap_jax.io.demo import find_demos, load_demo

    return [load_demo(p) for p in find_demos(roots)]


RUN_OUTPUTS = ("checkpoints", "metrics.jsonl", "run.json", "config.json", ckpt.SAVED_RECORD)  # what train writes


def clear_run_dir(run_dir: str | os.PathLike) -> None:
    """`--overwrite`: removes what `train` writes into run_dir, and nothing else."""
    import shutil

    for name in RUN_OUTPUTS:
        path = Path(run_dir) / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def _check_same_demos(run_dir: Path, demo_names: list[str]) -> None:
    """--resume with other demos would carry on training on data the run does not record."""
    from vrlpap_jax.inference import read_run_info

    if not (run_dir / "run.json").is_file():
        return
    recorded = read_run_info(run_dir).get("demos", [])
    if sorted(recorded) != sorted(demo_names):
        added, dropped = sorted(set(demo_names) - set(recorded)), sorted(set(recorded) - set(demo_names))
        raise VrlpapError(f"{run_dir / 'run.json'}: --resume with other demos than the run was trained on "
                          f"(new: {added[:3]}{'...' if len(added) > 3 else ''}, missing: {dropped[:3]}"
                          f"{'...' if len(dropped) > 3 else ''}); resume with the same --demos or start a new --out")


def _check_resumable(run_dir: Path, step: int, arch: dict, demo_names: list[str]) -> None:
    """The newest checkpoint's architecture (when readable: a damaged one is handled on restore)
    must be the config's, and the demos those the run recorded."""
    try:
        _, meta = ckpt.read_meta(run_dir, step)
    except ckpt.CheckpointError:
        meta = None
    if meta is not None:
        ckpt.check_architecture(run_dir, meta["architecture"], arch)
    _check_same_demos(run_dir, demo_names)


def _check_model_fits_patch(spec: PatchSpec, model) -> None:
    """Each conv block (kernel_size VALID, then a 2x2 max-pool) must leave at least one pixel."""
    side = spec.size_px
    for _ in model.conv_features:
        side = (side - model.kernel_size + 1) // 2
    if side < 1:
        raise ConfigError(f"config field tiles.patch.size_px = {spec.size_px}: too small for model.conv_features "
                          f"{list(model.conv_features)} with kernel_size {model.kernel_size} (each block: "
                          "kernel_size - 1 pixels less, then halved); use a larger patch or fewer conv blocks")


def _prepare_run_dir(run_dir: Path, resume: bool) -> int | None:
    step = ckpt.latest_step(run_dir) if run_dir.exists() else None
    if run_dir.exists() and any(run_dir.iterdir()) and not resume:
        raise VrlpapError(f"{run_dir}: run directory exists and is not empty; pass --resume to continue it "
                          "or choose another --out")
    run_dir.mkdir(parents=True, exist_ok=True)
    return step


def _set_aside_newer_checkpoints(run_dir: Path, step: int) -> list[int]:
    """Moves damaged checkpoints newer than the one resumed from to RUN/damaged-checkpoints/ (the
    resumed run saves those steps again; the damaged files are kept for a look, not deleted)."""
    newer_steps = [s for s in ckpt.all_steps(run_dir) if s > step]
    for newer in newer_steps:
        target = run_dir / "damaged-checkpoints" / str(newer)
        target.parent.mkdir(exist_ok=True)
        os.replace(ckpt.checkpoint_dir(run_dir) / str(newer), target)
        print(f"moved the damaged checkpoint {newer} to {target}", file=sys.stderr, flush=True)
    return newer_steps


def _truncate_metrics(path: Path, step: int) -> None:
    """Drops metric lines written after the checkpoint a resumed run restarts from."""
    if not path.exists():
        return
    lines = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= step]
    from vrlpap_jax.io.atomic import atomic_write_text

    atomic_write_text(path, "".join(ln + "\n" for ln in lines))


def training_dataset(config, demos: Sequence, is_free=None, replay_demos: Sequence = ()) -> TripletDataset:
    """The triplets `train` learns from: mined from `demos` (`vrlpap_jax.triplets.build_dataset`), then
    rebalanced over appearance clusters when `train.balance.clusters` > 0 (`vrlpap_jax.balance`).

    replay_demos (fine-tuning): old demos mined alongside, resampled so that their triplets are
    `train.replay_share` of the whole, so the old preferences keep constraining the model.
    """
    from vrlpap_jax.balance import balance_dataset
    from vrlpap_jax.triplets import build_dataset

    dataset = build_dataset([*demos, *replay_demos], config.tiles.patch, config.triplets, config.train.frame_scale,
                            is_free=is_free)
    dataset = balance_dataset(dataset, config.tiles.patch, config.train.balance)[0]
    return replay_mix(dataset, len(demos), config.train.replay_share, config.seed) if replay_demos else dataset


def replay_mix(dataset: TripletDataset, num_new_demos: int, replay_share: float, seed: int) -> TripletDataset:
    """The dataset resampled (same size, with replacement) so that triplets of the demos after the
    first `num_new_demos` make up `replay_share` of it (within each part, uniformly)."""
    from vrlpap_jax.triplets import TripletSet

    if not 0.0 <= replay_share < 1.0:
        raise ConfigError(f"train.replay_share must be in [0, 1), got {replay_share}")
    t = dataset.triplets
    is_replay = replayed_triplets(dataset, num_new_demos)
    if is_replay.all() or not is_replay.any():
        return dataset
    weights = np.where(is_replay, replay_share / is_replay.sum(), (1.0 - replay_share) / (~is_replay).sum())
    chosen = np.sort(np.random.default_rng(seed).choice(t.size, t.size, replace=True, p=weights / weights.sum()))
    return dataclasses.replace(dataset, triplets=TripletSet(*(np.asarray(a)[chosen] for a in t)))


def replayed_triplets(dataset: TripletDataset, num_new_demos: int) -> np.ndarray:
    """(N,) bool: the triplets that come from the demos after the first `num_new_demos` (replayed)."""
    kept_new = sum(r.kept for r in dataset.reports[:num_new_demos])
    return dataset.frame_demo[np.asarray(dataset.triplets.frame_a)] >= kept_new


@dataclasses.dataclass
class _Run:
    """Host-side bookkeeping of one `train` invocation: where the run is, the device data, and the
    newest params / optimiser state / step (what a checkpoint saves)."""

    run_dir: Path
    config: object
    mesh: Mesh
    data: TrainData
    arch: dict
    plan: list
    manager: object
    params: Params
    opt_state: object = None
    opt_phase: str | None = None
    key: jax.Array | None = None
    step: int = 0
    last_saved: int = 0
    state: TrainState | None = None
    history: list = dataclasses.field(default_factory=list)
    # Host copies for the "embedding" never-driven rule: the triplets and each frame's kept demo.
    triplets: TripletSet | None = None
    frame_demo: np.ndarray | None = None
    undriven_from_embedding: bool = False  # chosen in this invocation (once: by f_vis at its first phase after "vis")
    balanced_in_embedding: bool = False  # likewise, the triplets resampled over clusters of f_vis
    init_params: Params | None = None  # the run a fine-tune started from, when L_a anchors to it

    def save(self, phase: str | None) -> None:
        ckpt.save(self.manager, self.step, self.params, self.opt_state if self.opt_state is not None else {},
                  {"phase": phase, "step": self.step, "architecture": self.arch})
        if jax.process_index() == 0:
            ckpt.record_saved(self.run_dir, self.step, phase)
        self.last_saved = self.step


def train(config, demos: Sequence, run_dir: str | os.PathLike, *, resume: bool = False,
          init_run: str | os.PathLike | None = None, stop_after_steps: int | None = None,
          devices=None, demo_names: Sequence[str] | None = None, is_free=None,
          replay_demos: Sequence = (), dataset: TripletDataset | None = None) -> TrainResult:
    """Trains f_vis and J_c on `demos` (Demo / InMemoryDemo objects) into `run_dir`.

    config: a robot config (sections tiles, model, triplets, train, seed). resume: continue from the
    latest checkpoint in run_dir. init_run: start from another run's params (fine-tuning; same
    architecture). stop_after_steps: stop (with a checkpoint) once the global step reaches it, as an
    interruption would. is_free: obstacle checks for mining (`build_dataset`). replay_demos: old demos
    replayed while fine-tuning (`training_dataset`). dataset: the `training_dataset` of these arguments
    when the caller has it already (not mined again). Returns the final params and the metrics of this
    invocation.
    """
    if config.train.distributed:
        jax.distributed.initialize()
    _check_model_fits_patch(config.tiles.patch, config.model)
    run = _init_or_restore(config, demos, Path(run_dir), resume, init_run, devices, demo_names,
                           _Data(is_free, tuple(replay_demos), dataset))
    is_main = jax.process_index() == 0
    progress = Progress(run.plan[-1][2] if run.plan else 0, config.train.batch_size, config.train.progress and is_main)
    phase = run.opt_phase
    try:
        for phase, first, end in run.plan:
            if run.step < end:
                _run_phase(run, phase, first, end, stop_after_steps, progress, is_main)
    except _StopRequestedError:
        if run.step != run.last_saved:
            run.save(phase)
    except KeyboardInterrupt:
        # Save the newest state so --resume continues from here. If the interrupt came while a
        # call was being dispatched, that call owns (was donated) the buffers: keep the last checkpoint.
        try:
            if run.state is not None and int(run.state.step) != run.last_saved:
                run.step, run.params, run.opt_state = int(run.state.step), run.state.params, run.state.opt_state
                run.save(phase)
        except RuntimeError:
            print("interrupted mid-call: resuming will restart from the last checkpoint", file=sys.stderr)
        raise
    finally:
        progress.close()
        run.manager.close()
    return TrainResult(run.run_dir, jax.device_get(run.params), run.step, run.history)


class _Data(NamedTuple):
    """What `train` learns from besides the demos: obstacle checks, replayed old demos, a ready dataset."""

    is_free: object = None
    replay_demos: tuple = ()
    dataset: TripletDataset | None = None


def _init_or_restore(config, demos: Sequence, run_dir: Path, resume: bool, init_run, devices, demo_names,
                     data: _Data) -> _Run:
    """Mines the triplets, puts them on the devices and sets up the params: fresh, from `init_run`
    (fine-tuning) or from run_dir's latest checkpoint (resume). Writes config.json and run.json."""
    spec: PatchSpec = config.tiles.patch
    start_step = _prepare_run_dir(run_dir, resume)
    mesh = make_mesh(devices)
    dataset = training_dataset(config, demos, data.is_free, data.replay_demos) if data.dataset is None \
        else data.dataset
    key_init, key_batches = jax.random.split(jax.random.key(config.seed))
    params = init_params(key_init, spec.size_px, config.model)
    arch = architecture(spec, config.model, params)
    replayed = replayed_triplets(dataset, len(demos)) if data.replay_demos else None
    anchored = replayed is not None and replayed.any() and config.train.anchor_weight > 0
    if start_step is not None and init_run is None:
        init_run = _recorded_init_run(run_dir)  # a resumed fine-tune keeps (and anchors to) the run it started from
    loaded = None
    if init_run is not None and (start_step is None or anchored):
        from vrlpap_jax.inference import load_run

        loaded = load_run(init_run)
        ckpt.check_architecture(init_run, loaded.architecture, arch)
        if start_step is None:
            params = jax.tree.map(jnp.asarray, loaded.params)
    if anchored and loaded is None:
        raise ConfigError("train.anchor_weight > 0 anchors a fine-tune to the run it starts from: give --init RUN")
    names = list(demo_names or [str(getattr(d, "path", d.name)) for d in demos])
    if start_step is not None:  # refuse a resume that cannot continue this run before rewriting its records
        _check_resumable(run_dir, start_step, arch, names)
    if jax.process_index() == 0:
        _write_run_records(run_dir, config, arch, init_run, names, data.replay_demos, dataset, mesh)
    step_config = dataclasses.replace(config, train=margins_for_replay(config.train, replayed))
    run = _Run(run_dir, step_config, mesh, device_data(dataset, mesh, replayed), arch, phase_plan(config.train),
               ckpt.manager(run_dir, config.train.keep_checkpoints), replicate(params, mesh), key=key_batches,
               triplets=dataset.triplets, frame_demo=dataset.frame_demo,
               init_params=replicate(loaded.params, mesh) if anchored else None)
    if start_step is not None:
        _restore(run)
    return run


def _recorded_init_run(run_dir: Path) -> str | None:
    """The init run that run_dir's run.json records (a fine-tune being resumed), or None."""
    try:
        return json.loads((run_dir / "run.json").read_text()).get("init_run") or None
    except (OSError, ValueError):
        return None


def _write_run_records(run_dir: Path, config, arch: dict, init_run, names: list[str], replay_demos, dataset,
                       mesh) -> None:
    from vrlpap_jax.config import save_config
    from vrlpap_jax.io.atomic import atomic_write_text

    save_config(config, run_dir / "config.json")
    run_info = {"architecture": arch, "patch": dataclasses.asdict(config.tiles.patch), "init_run": str(init_run or ""),
                "demos": names, "replay_demos": [str(getattr(d, "path", d.name)) for d in replay_demos],
                "num_triplets": int(dataset.triplets.size), "num_route_pairs": int(dataset.routes.size),
                "num_frames": int(len(dataset.frames)),
                "devices": [str(d) for d in mesh.devices.ravel()],
                "mining": [dataclasses.asdict(r) for r in dataset.reports]}
    atomic_write_text(run_dir / "run.json", json.dumps(run_info, indent=2, default=_json_default))


def _restore(run: _Run) -> None:
    """Params and optimiser state of the newest usable checkpoint, from the newest down (resume): a
    damaged newest checkpoint is set aside and the one before used (it only repeats steps)."""
    replicated = NamedSharding(run.mesh, P())

    def load(step: int):
        _, meta = ckpt.read_meta(run.run_dir, step)
        ckpt.check_architecture(run.run_dir, meta["architecture"], run.arch)
        abstract_opt = None
        if meta["phase"] in TRAINABLE:
            phase_len = next(e - s for p, s, e in run.plan if p == meta["phase"])
            opt = make_optimizer(run.config.train, phase_len)
            abstract_opt = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=replicated),
                                        jax.eval_shape(opt.init, trainable_part(run.params, meta["phase"])))
        return meta["phase"], ckpt.restore(run.run_dir, step, ckpt.abstract_like(run.params, replicated),
                                           abstract_opt)

    run.step, (run.opt_phase, (run.params, run.opt_state)) = ckpt.newest_usable(run.run_dir, load, allow_older=True)
    if _set_aside_newer_checkpoints(run.run_dir, run.step):
        run.manager.close()  # it listed the damaged steps: open it again on what is left
        run.manager = ckpt.manager(run.run_dir, run.config.train.keep_checkpoints)
    run.last_saved = run.step
    _truncate_metrics(run.run_dir / "metrics.jsonl", run.step)


def _run_phase(run: _Run, phase: str, first: int, end: int, stop_after_steps: int | None, progress: Progress,
               is_main: bool) -> None:
    """Steps run.step .. end of one phase (f_vis or J_c) in jitted calls of steps_per_call steps,
    logging each call and checkpointing every checkpoint_every_steps and at the phase's end."""
    tcfg, spec = run.config.train, run.config.tiles.patch
    if phase != "vis" and not run.undriven_from_embedding and tcfg.undriven_weight > 0 \
            and tcfg.balance.undriven_rule == "embedding" and tcfg.balance.undriven_max_share >= 0:
        _set_embedding_undriven(run, is_main)
    if phase != "vis" and not run.balanced_in_embedding and tcfg.balance.embedding_clusters > 0:
        _balance_in_embedding(run)
    if run.opt_phase != phase or run.opt_state is None:
        optimizer = make_optimizer(tcfg, end - first)
        run.opt_state = replicate(jax.device_get(optimizer.init(trainable_part(run.params, phase))), run.mesh)
        run.opt_phase = phase
    run.state = make_state(run.step, run.params, run.opt_state, run.key, run.mesh)
    while run.step < end:
        if stop_after_steps is not None and run.step >= stop_after_steps:
            raise _StopRequestedError
        n = min(tcfg.steps_per_call, end - run.step)
        if stop_after_steps is not None:
            n = min(n, stop_after_steps - run.step)
        call = cached_train_call(spec, run.config.model, _step_settings(tcfg), phase, end - first, run.mesh, n)
        t0 = time.perf_counter()
        run.state, metrics = call(run.state, run.data, run.init_params)
        metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
        elapsed = time.perf_counter() - t0
        run.step = int(run.state.step)
        run.params, run.opt_state, run.key = run.state.params, run.state.opt_state, run.state.key
        _log_call(run, phase, metrics, n * tcfg.batch_size / elapsed, elapsed, progress, is_main)
        if run.step - run.last_saved >= tcfg.checkpoint_every_steps or run.step == end:
            run.save(phase)


def _set_embedding_undriven(run: _Run, is_main: bool) -> None:
    """Never-driven views by the "embedding" rule from the current f_vis (fixed in the cost phase, so a
    run resumed there finds the same ones), on the devices and in run_dir/UNDRIVEN_VIEWS_FILE."""
    spec, model, balance = run.config.tiles.patch, run.config.model, run.config.train.balance
    views = embedding_undriven_views(model_functions(spec.size_px, model).embed, run.params, run.data, run.triplets,
                                     run.frame_demo, spec, balance)
    run.data = run.data._replace(undriven=replicate(views, run.mesh))
    run.undriven_from_embedding = True
    if is_main:
        from vrlpap_jax.io.atomic import atomic_write_npz

        atomic_write_npz(run.run_dir / UNDRIVEN_VIEWS_FILE, frame=views.frame, pose=views.pose)
    log.info("never-driven ground in f_vis: %d of the sampled avoided patches", views.size)


def _balance_in_embedding(run: _Run) -> None:
    """The cost phase's triplets on the devices resampled over clusters of the current f_vis
    (`embedding_balanced_rows`; f_vis is fixed in the cost phase, so a run resumed there draws the
    same ones, and one resumed in a joint phase draws from the f_vis it has then, as the never-driven
    rule does). The host copies stay as mined and colour-balanced (the never-driven rule's)."""
    spec, model, balance = run.config.tiles.patch, run.config.model, run.config.train.balance
    replayed = np.asarray(jax.device_get(run.data.replayed))
    chosen = embedding_balanced_rows(model_functions(spec.size_px, model).embed, run.params, run.data, run.triplets,
                                     replayed, spec, balance)
    resampled = {name: np.asarray(getattr(run.triplets, name))[chosen] for name in TripletSet._fields}
    run.data = run.data._replace(**replicate({**resampled, "replayed": replayed[chosen]}, run.mesh))
    run.balanced_in_embedding = True
    log.info("cost phase: triplets balanced over %d clusters of f_vis (%d distinct)", balance.embedding_clusters,
             len(np.unique(chosen)))


def embedding_balanced_rows(embed: Callable, params: Params, data: TrainData, triplets: TripletSet,
                            replayed: np.ndarray, spec: PatchSpec, config: BalanceConfig) -> np.ndarray:
    """(N,) rows of the N `triplets` (host copies of data's) for the cost phase: a uniform sample of
    `config.embedding_sample` of them embedded in f_vis and drawn again by `vrlpap_jax.balance.embedding_rows`;
    replayed: (N,) bool, the replayed old demos' triplets, which keep their share."""
    rng = np.random.default_rng(config.seed)
    rows = np.sort(rng.choice(triplets.size, min(triplets.size, config.embedding_sample), replace=False))
    (phi_driven, _), (phi_avoided, _) = embedded_triplet_views(embed, params, data, triplets, rows, spec, config.chunk)
    return rows[embedding_rows(phi_driven, phi_avoided, np.asarray(replayed, int)[rows], triplets.size, config, rng)]


def embedded_triplet_views(embed: Callable, params: Params, data: TrainData, triplets: TripletSet, rows: np.ndarray,
                           spec: PatchSpec, chunk: int) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """((phi, valid) of the driven views, (phi, valid) of the avoided views) of triplets[rows], both
    cut from frame_a as training cuts them; data holds the frames."""
    frame = np.asarray(triplets.frame_a)[rows]

    @jax.jit
    def embed_views(params, data, frames, poses):
        patches, validity = cut_views(data, frames, poses, spec)
        return embed(params, patches), validity

    def embedded(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        phi, validity = in_chunks(lambda f, p: embed_views(params, data, f, p), frame, poses[rows], chunk)
        return phi.astype(np.float32), validity >= spec.min_validity

    return (embedded(np.asarray(triplets.ground_pose, np.float32)),
            embedded(np.asarray(triplets.dissimilar_pose, np.float32)))


def embedding_undriven_views(embed: Callable, params: Params, data: TrainData, triplets: TripletSet,
                             frame_demo: np.ndarray, spec: PatchSpec, config: BalanceConfig) -> UndrivenViews:
    """The avoided patches of a uniform sample of `config.undriven_sample` of the `triplets` (host
    copies of data's) whose nearest patches in f_vis, among the driven and avoided patches of other
    demos, are at most `config.undriven_max_share` driven (`vrlpap_jax.balance`, the "embedding"
    rule), as views. frame_demo: (F,) the kept demo of each frame; data holds the frames."""
    rng = np.random.default_rng(config.seed)
    rows = np.sort(rng.choice(triplets.size, min(triplets.size, config.undriven_sample), replace=False))
    frame = np.asarray(triplets.frame_a)[rows]
    avoided_pose = np.asarray(triplets.dissimilar_pose, np.float32)[rows]
    (phi_driven, ok_driven), (phi_avoided, ok_avoided) = embedded_triplet_views(embed, params, data, triplets, rows,
                                                                              spec, config.chunk)
    group = np.asarray(frame_demo)[frame]
    pool = np.concatenate([phi_driven[ok_driven], phi_avoided[ok_avoided]])
    pool_driven = np.concatenate([np.ones(ok_driven.sum(), bool), np.zeros(ok_avoided.sum(), bool)])
    pool_group = np.concatenate([group[ok_driven], group[ok_avoided]])
    share = neighbour_driven_share(phi_avoided, group, pool, pool_driven, pool_group, config.undriven_neighbours)
    never = ok_avoided & (share <= config.undriven_max_share)
    return UndrivenViews(frame[never].astype(np.int32), avoided_pose[never])


def _log_call(run: _Run, phase: str, metrics: dict, rate: float, elapsed: float, progress: Progress,
              is_main: bool) -> None:
    """One metrics.jsonl line and the progress line per jitted call; stops on a non-finite loss."""
    record = {"step": run.step, "phase": phase, **metrics, "triplets_per_s": rate, "call_s": elapsed,
              "time": time.time()}
    run.history.append(record)
    if is_main:
        with open(run.run_dir / "metrics.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
    progress.update(run.step, phase, metrics, rate)
    if not all(math.isfinite(metrics[k]) for k in ("loss", "grad_norm")):
        raise VrlpapError(f"training diverged at step {run.step} (loss {metrics['loss']}); lower "
                          "train.learning_rate or use compute_dtype float32")


class _StopRequestedError(Exception):
    """Internal: stop_after_steps reached."""
