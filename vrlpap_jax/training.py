"""Losses and training of f_vis and J_c from mined triplets (DESIGN.md section 1).

    L_vis = max(|f(I_a) - f(I_s)| - |f(I_a) - f(I_d)| + delta, 0)            (plain L2 distances)
    L_c   = max(J_c(phi_a) - J_c(phi_d) + delta_c, 0) + max(J_c(phi_s) - J_c(phi_d) + delta_c, 0)

Phases, in order (TrainConfig): `vis_steps` of L_vis on f_vis, then `cost_steps` of L_c on J_c
with f_vis frozen (the paper's order), then optionally `joint_steps` of L_vis + cost_weight * L_c
on both. Each phase has its own optax optimiser (AdamW, warmup + cosine schedule, clipping).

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
from vrlpap_jax.balance import BalanceConfig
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
from vrlpap_jax.triplets import TripletDataset

PHASES = ("vis", "cost", "joint")
TRAINABLE = {"vis": ("vis",), "cost": ("cost",), "joint": ("vis", "cost")}
DISTANCE_EPS = 1e-12  # squared distances are floored here so the gradient of sqrt stays finite at 0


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
    compute_dtype: str = "float32"  # "float32" or "bfloat16" (mixed precision: float32 master params)
    checkpoint_every_steps: int = 500  # save at least this often (and at every phase end)
    keep_checkpoints: int = 3  # orbax max_to_keep
    frame_scale: float = 1.0  # resize demo frames (and calibration) by this before cutting patches
    distributed: bool = False  # call jax.distributed.initialize() first (multi-host runs)
    progress: bool = True  # print a progress line (steps, rate, ETA) to stderr
    balance: BalanceConfig = BalanceConfig()  # label-free rebalancing of the mined triplets (vrlpap_jax/balance.py)
    replay_share: float = 0.5  # fine-tuning with replayed old demos: share of triplets drawn from them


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


def cost_loss(c_a: jax.Array, c_s: jax.Array, c_d: jax.Array, margin: float) -> jax.Array:
    """(N,) L_c = max(c_a - c_d + margin, 0) + max(c_s - c_d + margin, 0) for costs (N,)."""
    return jax.nn.relu(c_a - c_d + margin) + jax.nn.relu(c_s - c_d + margin)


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


def device_data(dataset: TripletDataset, mesh: Mesh) -> TrainData:
    t = dataset.triplets
    host = TrainData(dataset.frames, dataset.frame_poses.astype(np.float32), dataset.frame_camera.astype(np.int32),
                     jax.tree.map(np.asarray, stack_cameras([c.camera() for c in dataset.calibrations])),
                     t.frame_a, t.frame_s, t.ground_pose, t.dissimilar_pose)
    return replicate(host, mesh)


def cut_triplet(data: TrainData, index: jax.Array, spec: PatchSpec) -> tuple[jax.Array, jax.Array]:
    """The three patches of triplet `index`: (3, S, S, 3) uint8 (anchor, similar, dissimilar) and
    their validity (3,). Anchor and dissimilar come from frame_a, similar from frame_s.

    Pixels are read straight from the frame stack (`project_patches_from_frames`, one flat gather):
    no per-triplet copy of a whole frame, whatever the batch size.
    """
    fa, fs = data.frame_a[index], data.frame_s[index]
    frame_ids = jnp.stack([fa, fs, fa])
    ground = jnp.stack([data.ground_pose[index], data.ground_pose[index], data.dissimilar_pose[index]])

    def view(frame, ground_pose):
        camera = jax.tree.map(lambda x: x[data.frame_camera[frame]], data.cameras)
        patch, validity = project_patches_from_frames(camera, data.frames, frame[None], data.frame_poses[frame][None],
                                                      ground_pose[None], spec)
        return patch[0], validity[0]

    return jax.vmap(view)(frame_ids, ground)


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


def batch_losses(fns: ModelFunctions, params: Params, patches: jax.Array, validity: jax.Array, phase: str,
                 config: TrainConfig, min_validity: float) -> tuple[jax.Array, dict]:
    """Scalar loss of a batch of triplet patches (B, 3, S, S, 3) and its metrics.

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
    l_c = cost_loss(costs[:, 0], costs[:, 1], costs[:, 2], config.margin_cost)
    mean_vis = jnp.sum(mask * l_vis) / count
    mean_c = jnp.sum(mask * l_c) / count
    loss = {"vis": mean_vis, "cost": mean_c, "joint": mean_vis + config.cost_weight * mean_c}[phase]
    metrics = {
        "loss": loss, "loss_vis": mean_vis, "loss_cost": mean_c, "valid_fraction": jnp.mean(mask),
        # Share of triplets already ordered: d(a, s) < d(a, d), and c_a, c_s < c_d.
        "vis_order": jnp.sum(mask * (l2_distance(phi[:, 0], phi[:, 1]) < l2_distance(phi[:, 0], phi[:, 2]))) / count,
        "cost_order": jnp.sum(mask * (jnp.maximum(costs[:, 0], costs[:, 1]) < costs[:, 2])) / count,
        "cost_path": jnp.sum(mask * 0.5 * (costs[:, 0] + costs[:, 1])) / count,
        "cost_avoided": jnp.sum(mask * costs[:, 2]) / count,
    }
    return loss, metrics


def make_train_call(fns: ModelFunctions, spec: PatchSpec, config: TrainConfig, phase: str,
                    optimizer: optax.GradientTransformation, mesh: Mesh, num_steps: int) -> Callable:
    """jit((state, data) -> (state, metrics averaged over the steps)) running `num_steps` steps."""
    batch_sharding = NamedSharding(mesh, P("data"))
    if config.batch_size % mesh.size:
        raise ConfigError(f"train.batch_size {config.batch_size} must be a multiple of the {mesh.size} devices")

    def one_step(state: TrainState, data: TrainData):
        key = jax.random.fold_in(state.key, state.step)
        indices = jax.random.randint(key, (config.batch_size,), 0, data.frame_a.shape[0])
        indices = jax.lax.with_sharding_constraint(indices, batch_sharding)
        patches, validity = cut_batch(data, indices, spec)

        def loss_fn(trainable):
            return batch_losses(fns, {**state.params, **trainable}, patches, validity, phase, config,
                                spec.min_validity)

        grads, metrics = jax.grad(loss_fn, has_aux=True)(trainable_part(state.params, phase))
        updates, opt_state = optimizer.update(grads, state.opt_state, trainable_part(state.params, phase))
        trainable = optax.apply_updates(trainable_part(state.params, phase), updates)
        metrics["grad_norm"] = optax.tree.norm(grads)
        return TrainState(state.step + 1, {**state.params, **trainable}, opt_state, state.key), metrics

    def call(state: TrainState, data: TrainData):
        state, metrics = jax.lax.scan(lambda s, _: one_step(s, data), state, None, length=num_steps)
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


def _prepare_run_dir(run_dir: Path, resume: bool) -> int | None:
    step = ckpt.latest_step(run_dir) if run_dir.exists() else None
    if run_dir.exists() and any(run_dir.iterdir()) and not resume:
        raise VrlpapError(f"{run_dir}: run directory exists and is not empty; pass --resume to continue it "
                          "or choose another --out")
    run_dir.mkdir(parents=True, exist_ok=True)
    return step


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
    kept_new = sum(r.kept for r in dataset.reports[:num_new_demos])
    t = dataset.triplets
    is_replay = dataset.frame_demo[t.frame_a] >= kept_new
    if kept_new == 0 or not is_replay.any():
        return dataset
    weights = np.where(is_replay, replay_share / is_replay.sum(), (1.0 - replay_share) / (~is_replay).sum())
    chosen = np.sort(np.random.default_rng(seed).choice(t.size, t.size, replace=True, p=weights / weights.sum()))
    return dataclasses.replace(dataset, triplets=TripletSet(*(np.asarray(a)[chosen] for a in t)))


def train(config, demos: Sequence, run_dir: str | os.PathLike, *, resume: bool = False,
          init_run: str | os.PathLike | None = None, stop_after_steps: int | None = None,
          devices=None, demo_names: Sequence[str] | None = None, is_free=None,
          replay_demos: Sequence = (), dataset: TripletDataset | None = None) -> TrainResult:
    """Trains f_vis and J_c on `demos` (Demo / InMemoryDemo objects) into `run_dir`.

    config: the top-level Config (sections tiles, model, triplets, train, seed). resume: continue
    from the latest checkpoint in run_dir. init_run: start from another run's params (fine-tuning;
    same architecture). stop_after_steps: stop (with a checkpoint) once the global step reaches
    it, as an interruption would. is_free: obstacle checks for mining (`build_dataset`).
    replay_demos: old demos replayed while fine-tuning (`training_dataset`). dataset: the
    `training_dataset` of these arguments when the caller has it already (not mined again).
    Returns the final params and the metrics of this invocation.
    """
    from vrlpap_jax.config import save_config
    from vrlpap_jax.io.atomic import atomic_write_text

    tcfg: TrainConfig = config.train
    if tcfg.distributed:
        jax.distributed.initialize()
    is_main = jax.process_index() == 0
    spec: PatchSpec = config.tiles.patch
    run_dir = Path(run_dir)
    start_step = _prepare_run_dir(run_dir, resume)

    mesh = make_mesh(devices)
    dataset = training_dataset(config, demos, is_free, replay_demos) if dataset is None else dataset
    data = device_data(dataset, mesh)
    root_key = jax.random.key(config.seed)
    key_init, key_batches = jax.random.split(root_key)
    params = init_params(key_init, spec.size_px, config.model)
    arch = architecture(spec, config.model, params)

    if init_run is not None and start_step is None:
        from vrlpap_jax.inference import load_run

        loaded = load_run(init_run)
        ckpt.check_architecture(init_run, loaded.architecture, arch)
        params = jax.tree.map(jnp.asarray, loaded.params)

    if is_main:
        save_config(config, run_dir / "config.json")
        run_info = {"architecture": arch, "patch": dataclasses.asdict(spec), "init_run": str(init_run or ""),
                    "demos": list(demo_names or [str(getattr(d, "path", d.name)) for d in demos]),
                    "replay_demos": [str(getattr(d, "path", d.name)) for d in replay_demos],
                    "num_triplets": int(dataset.triplets.size), "num_frames": int(len(dataset.frames)),
                    "devices": [str(d) for d in mesh.devices.ravel()],
                    "mining": [dataclasses.asdict(r) for r in dataset.reports]}
        atomic_write_text(run_dir / "run.json", json.dumps(run_info, indent=2, default=_json_default))

    plan = phase_plan(tcfg)
    total = plan[-1][2] if plan else 0
    mngr = ckpt.manager(run_dir, tcfg.keep_checkpoints)
    params = replicate(params, mesh)
    step = 0
    opt_phase = None
    opt_state = None
    if start_step is not None:
        step, meta = ckpt.read_meta(run_dir, start_step)
        ckpt.check_architecture(run_dir, meta["architecture"], arch)
        opt_phase = meta["phase"]
        abstract_params = ckpt.abstract_like(params, NamedSharding(mesh, P()))
        abstract_opt = None
        if opt_phase in TRAINABLE:
            phase_len = next(e - s for p, s, e in plan if p == opt_phase)
            opt = make_optimizer(tcfg, phase_len)
            abstract_opt = jax.tree.map(
                lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=NamedSharding(mesh, P())),
                jax.eval_shape(opt.init, trainable_part(params, opt_phase)))
        params, opt_state = ckpt.restore(run_dir, step, abstract_params, abstract_opt)
        _truncate_metrics(run_dir / "metrics.jsonl", step)

    progress = Progress(total, tcfg.batch_size, tcfg.progress and is_main)
    history: list[dict] = []
    metrics_path = run_dir / "metrics.jsonl"

    def save(phase_name):
        ckpt.save(mngr, step, params, opt_state if opt_state is not None else {},
                  {"phase": phase_name, "step": step, "architecture": arch})

    last_saved = step
    current_phase = opt_phase
    state = None
    try:
        for phase, first, end in plan:
            if step >= end:
                continue
            current_phase = phase
            optimizer = make_optimizer(tcfg, end - first)
            if opt_phase != phase or opt_state is None:
                opt_state = replicate(jax.device_get(optimizer.init(trainable_part(params, phase))), mesh)
                opt_phase = phase
            state = make_state(step, params, opt_state, key_batches, mesh)
            while step < end:
                if stop_after_steps is not None and step >= stop_after_steps:
                    raise _StopRequestedError
                n = min(tcfg.steps_per_call, end - step)
                if stop_after_steps is not None:
                    n = min(n, stop_after_steps - step)
                call = cached_train_call(spec, config.model, _step_settings(tcfg), phase, end - first, mesh, n)
                t0 = time.perf_counter()
                state, metrics = call(state, data)
                metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
                elapsed = time.perf_counter() - t0
                step = int(state.step)
                params, opt_state, key_batches = state.params, state.opt_state, state.key
                rate = n * tcfg.batch_size / elapsed
                record = {"step": step, "phase": phase, **metrics, "triplets_per_s": rate, "call_s": elapsed,
                          "time": time.time()}
                history.append(record)
                if is_main:
                    with open(metrics_path, "a") as f:
                        f.write(json.dumps(record) + "\n")
                progress.update(step, phase, metrics, rate)
                if not all(math.isfinite(metrics[k]) for k in ("loss", "grad_norm")):
                    raise VrlpapError(f"training diverged at step {step} (loss {metrics['loss']}); lower "
                                      "train.learning_rate or use compute_dtype float32")
                if step - last_saved >= tcfg.checkpoint_every_steps or step == end:
                    save(phase)
                    last_saved = step
    except _StopRequestedError:
        if step != last_saved:
            save(current_phase)
    except KeyboardInterrupt:
        # Save the newest state so --resume continues from here. If the interrupt came while a
        # call was being dispatched, that call owns (was donated) the buffers: keep the last checkpoint.
        try:
            if state is not None and int(state.step) != last_saved:
                step, params, opt_state = int(state.step), state.params, state.opt_state
                save(current_phase)
        except RuntimeError:
            print("interrupted mid-call: resuming will restart from the last checkpoint", file=sys.stderr)
        raise
    finally:
        progress.close()
        mngr.close()
    return TrainResult(run_dir, jax.device_get(params), step, history)


class _StopRequestedError(Exception):
    """Internal: stop_after_steps reached."""
