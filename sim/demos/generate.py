"""Vectorised demo generation: many worlds x episodes in one jitted scan, sharded over devices.

    plan = plan_demos(config, num_demos, seed)       # host: worlds, start/goal pairs, routes
    demos = generate_in_memory(config, plan)          # list of vrlpap_jax.io.demo.InMemoryDemo
    paths = generate_to_disk(config, plan, out_dir)   # demos in the on-disk format

A batch is `sim.num_worlds` worlds x `sim.episodes_per_world` episodes (B robots). Per batch the
host makes the worlds (`sim.world.worlds.make_world`, seeds from the run seed) and plans each episode
(`sim.demos.demonstrator.choose_episodes`); then `rollout_chunk` advances all B robots by
`frames_per_chunk` frames in one `jax.jit` of a `lax.scan` over frames, `vmap`ped over robots:
per frame it senses (camera at camera_hz with `sim.world.render`, lidar, odometry), lets the
demonstrator choose (v, omega) and steps the MJX physics physics_hz / camera_hz times. The
batch axis is sharded over all local devices (`jax.sharding.Mesh` over `jax.devices()`, padded to
a multiple of the device count); the host pulls each chunk's frames and hands them on (in memory,
or encoded and written by a thread pool), so device memory holds one chunk at a time.

Determinism: worlds, episodes and every key derive from the run seed alone, so the same seed and
config give identical demos (on the same platform and device count).

Each demo's frames run from the start until the frame where the robot is within
goal_tolerance_m of the goal (or to the episode's end). Ground truth (evaluation only):
true_poses, terrain class per frame, lidar scans, commands, the route and the straight line, the
world's name, seed, class names and hidden costs.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import math
import os
import shutil
import sys
import time
import types
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from sim.config import SimConfig
from sim.demos.demonstrator import (
    ClassCoverage,
    DriverState,
    Episode,
    Route,
    choose_episodes,
    cost_grid,
    driver_command,
    driver_init,
    pad_route,
)
from sim.world import env
from sim.world.textures import parse_assignments
from sim.world.worlds import World, make_world, stack_worlds, world_class_names, world_in_axes
from vrlpap_jax.calibration import calibration_from_config
from vrlpap_jax.camera import Calibration
from vrlpap_jax.config import config_to_dict
from vrlpap_jax.errors import ConfigError, VrlpapError
from vrlpap_jax.io.demo import InMemoryDemo, write_demo
from vrlpap_jax.io.images import encode_image
from vrlpap_jax.validate import validate_config

# World seeds are run_seed * WORLD_SEED_STRIDE + world index, so runs with different seeds never share worlds.
WORLD_SEED_STRIDE = 100_003


# --------------------------------------------------------------------------- the plan (host)


@dataclasses.dataclass(frozen=True)
class DemoTask:
    """One demo to simulate: which world (by index into the plan's worlds) and which episode."""

    index: int  # demo number in the run
    world_index: int
    world_seed: int
    episode_index: int
    episode: Episode


@dataclasses.dataclass(frozen=True)
class Plan:
    """Everything decided on the host before simulating: worlds and tasks, grouped in batches."""

    config: object  # the top-level Config
    seed: int
    calibration: Calibration
    batches: tuple[tuple[tuple[World, ...], tuple[DemoTask, ...]], ...]  # (worlds, tasks) per batch

    @property
    def tasks(self) -> list[DemoTask]:
        return [t for _, tasks in self.batches for t in tasks]

    @property
    def frames_per_demo(self) -> int:
        return frames_per_episode(self.config.sim)


def frames_per_episode(sim: SimConfig) -> int:
    return max(1, round(sim.episode_s * sim.camera_hz))


def validate_sim_config(sim: SimConfig) -> None:
    """Raises ConfigError for settings that cannot work (the rules on SimConfig: field, value, range)."""
    validate_config(sim, "sim")


def world_options(sim: SimConfig) -> dict:
    """make_world keyword arguments from the config (terrain folders and costs parsed and checked)."""
    names = world_class_names(sim.world)  # raises VrlpapError for an unknown world
    return dict(terrain_folders=parse_assignments(sim.terrain, "--terrain", str, names),
                costs=parse_assignments(sim.costs, "--cost", float, names),
                size_m=sim.world_size_m, max_obstacles=sim.max_obstacles, texture_px=sim.texture_px,
                forks=sim.forks, planting_strips=sim.planting_strips)


def plan_demos(config, num_demos: int, seed: int | None = None,
               progress: Callable[[str], None] | None = None) -> Plan:
    """Host: makes the worlds and chooses each demo's start, goal and route (deterministic).

    config: the top-level Config (uses config.sim and config.camera). num_demos: total demos;
    worlds = ceil(num_demos / episodes_per_world), in batches of sim.num_worlds. With
    sim.demonstrator.across_class, every demo puts that terrain in the way (`choose_episodes`' across).
    """
    sim = config.sim
    validate_sim_config(sim)
    if num_demos < 1:
        raise ConfigError(f"number of demos must be >= 1, got {num_demos}")
    seed = config.seed if seed is None else int(seed)
    options = world_options(sim)
    across_class = sim.demonstrator.across_class
    if across_class and across_class not in world_class_names(sim.world):
        raise ConfigError(f"sim.demonstrator.across_class: {across_class!r} is not a terrain of world {sim.world!r}; "
                          f"expected one of {', '.join(world_class_names(sim.world))} or '' (none)")
    calibration = calibration_from_config(config.camera)
    per_world = sim.episodes_per_world
    num_worlds = math.ceil(num_demos / per_world)
    batches = []
    index = 0
    coverage = ClassCoverage() if sim.demonstrator.balance_classes else None
    for first in range(0, num_worlds, sim.num_worlds):
        worlds, tasks = [], []
        for w in range(first, min(first + sim.num_worlds, num_worlds)):
            world_seed = seed * WORLD_SEED_STRIDE + w
            if progress:
                progress(f"world {w + 1}/{num_worlds}: {sim.world} seed {world_seed}")
            world = make_world(sim.world, world_seed, **options,
                               texture_seed=sim.texture_seed + 2 * (w % max(sim.texture_variants, 1)))
            count = min(per_world, num_demos - index)
            across = np.asarray(world.class_map) == world.class_names.index(across_class) if across_class else None
            episodes = choose_episodes(world, world_seed, count, sim.demonstrator, sim.episode_s,
                                       cost_grid(world, sim.demonstrator), coverage, across)
            for e, episode in enumerate(episodes):
                tasks.append(DemoTask(index=index, world_index=len(worlds), world_seed=world_seed, episode_index=e,
                                      episode=episode))
                index += 1
            worlds.append(world)
        batches.append((tuple(worlds), tuple(tasks)))
    return Plan(config=config, seed=seed, calibration=calibration, batches=tuple(batches))


# --------------------------------------------------------------------------- the simulation (JAX)


@struct.dataclass
class Carry:
    """Per-robot state carried from frame to frame (and from chunk to chunk)."""

    state: env.State
    driver: DriverState
    done_frame: jax.Array  # () int32, first frame at which the goal was reached (-1: not yet)
    frame: jax.Array  # () int32, frames produced so far


@struct.dataclass
class FrameOutputs:
    """Per-frame outputs of one robot (a leading frame axis; batched: robot, frame)."""

    obs: env.Observation
    command: jax.Array  # (2,) the demonstrator's (v, omega) after seeing this frame


def max_route_points(sim: SimConfig) -> int:
    d = sim.demonstrator
    return int(d.max_route_fraction * sim.episode_s * d.cruise_speed_mps / d.route_spacing_m) + 3


def init_carry(sim_static: env.Sim, world: World, route: Route, pose: jax.Array, key: jax.Array,
               driver_config) -> Carry:
    state_key, driver_key = jax.random.split(key)
    state = env.reset_state(sim_static, world, pose, state_key)
    return Carry(state=state, driver=driver_init(driver_key, driver_config), done_frame=jnp.asarray(-1, jnp.int32),
                 frame=jnp.zeros((), jnp.int32))


def frame_step(sim_static: env.Sim, driver_config, model, world: World, route: Route, carry: Carry,
               driver_key: jax.Array) -> tuple[Carry, FrameOutputs]:
    """One frame of one robot: sense, let the demonstrator choose, advance the physics."""
    state, obs = env.sense(sim_static, world, carry.state)
    command, driver = driver_command(driver_config, route, carry.driver, obs.true_pose, driver_key,
                                     sim_static.control_dt_s)
    done_frame = jnp.where((carry.done_frame < 0) & driver.done, carry.frame, carry.done_frame)
    state = env.advance(sim_static, world, state, command, model)
    return Carry(state=state, driver=driver, done_frame=done_frame, frame=carry.frame + 1), FrameOutputs(obs, command)


def rollout_chunk(sim_static: env.Sim, driver_config, num_frames: int, model, model_axes, worlds: World,
                  world_axes, routes: Route, carry: Carry, keys: jax.Array) -> tuple[Carry, FrameOutputs]:
    """Advances B robots by num_frames frames: vmap over robots of a lax.scan over frames.

    model/model_axes: `env.batched_model` output; worlds/world_axes: a stacked World and its
    `world_in_axes`; routes, carry, keys: leading robot axis B (keys: (B, num_frames) typed keys).
    Returns the new carry and FrameOutputs with leading axes (B, num_frames).
    """

    def one_robot(m, w, route, c, k):
        return jax.lax.scan(lambda cc, kk: frame_step(sim_static, driver_config, m, w, route, cc, kk), c, k)

    return jax.vmap(one_robot, in_axes=(model_axes, world_axes, 0, 0, 0))(model, worlds, routes, carry, keys)


def padded_batch(count: int) -> int:
    """Robots per batch: count rounded up to a multiple of the local device count."""
    n = len(jax.devices())
    return max(n, math.ceil(count / n) * n)


def device_mesh() -> Mesh:
    return Mesh(np.asarray(jax.devices()), ("batch",))


def _shard(tree, axes, mesh: Mesh):
    """Puts a pytree on the mesh: leaves with a batch axis (axes leaf 0) split over devices."""
    def put(x, a):
        spec = PartitionSpec("batch") if a == 0 else PartitionSpec()
        return jax.device_put(x, NamedSharding(mesh, spec))
    return jax.tree.map(put, tree, axes)


@dataclasses.dataclass
class BatchRunner:
    """Compiled simulation of one batch shape; reused across batches (one compile per run)."""

    config: object
    calibration: Calibration
    batch_size: int  # robots per batch, padded to a multiple of the device count

    def __post_init__(self):
        sim = self.config.sim
        self.sim_static = env.make_sim(sim, self.calibration)
        self.mesh = device_mesh()
        self.max_points = max_route_points(sim)
        # Every output has the robot axis first: keep it split over the devices, so that the carry
        # fed back in has the same sharding every chunk (otherwise each new sharding recompiles).
        self._batch_sharding = NamedSharding(self.mesh, PartitionSpec("batch"))
        self._compiled: dict[bool, tuple] = {}  # shared textures? -> (init, chunk) jitted functions

    def _functions(self, model_axes, world_axes, shared_textures: bool):
        """The jitted init and chunk functions for this world-axes layout (built once per layout)."""
        if shared_textures not in self._compiled:
            sim_static, driver_config = self.sim_static, self.config.sim.demonstrator
            chunk = self.config.sim.frames_per_chunk

            def chunk_fn(model, worlds, routes, carry, keys):
                return rollout_chunk(sim_static, driver_config, chunk, model, model_axes, worlds, world_axes,
                                     routes, carry, keys)

            def init_fn(worlds, routes, poses, keys):
                return jax.vmap(lambda w, r, p, k: init_carry(sim_static, w, r, p, k, driver_config),
                                in_axes=(world_axes, 0, 0, 0))(worlds, routes, poses, keys)

            batch = self._batch_sharding
            self._compiled[shared_textures] = (jax.jit(init_fn, out_shardings=batch),
                                               jax.jit(chunk_fn, donate_argnums=(3,), out_shardings=batch))
        return self._compiled[shared_textures]

    def run(self, worlds: Sequence[World], tasks: Sequence[DemoTask], seed: int,
            on_chunk: Callable[[int, FrameOutputs, Carry], None], fetch: bool = True,
            stop_when_done: bool = True, num_frames: int | None = None) -> tuple[Carry, int]:
        """Simulates one batch; calls on_chunk(first_frame, outputs, carry) per chunk, the outputs
        as host NumPy (fetch) or left in device memory (not fetch: e.g. to time the simulation
        alone). Returns the final carry and the frames simulated per robot (fewer than the
        episode's when stop_when_done and every demo reached its goal early). num_frames: frames
        per robot (default: the episode's)."""
        sim = self.config.sim
        B = self.batch_size
        idx = [t.world_index for t in tasks] + [tasks[-1].world_index] * (B - len(tasks))
        robot_tasks = list(tasks) + [tasks[-1]] * (B - len(tasks))
        shared = _same_textures(worlds)
        robot_worlds = stack_worlds([worlds[i] for i in idx], share_textures=shared)
        world_axes = world_in_axes(robot_worlds)
        routes = jax.tree.map(lambda *xs: jnp.stack(xs), *[pad_route(t.episode.route.points, self.max_points)
                                                            for t in robot_tasks])
        poses = jnp.asarray([[*t.episode.start_xy, t.episode.start_heading] for t in robot_tasks], jnp.float32)
        root = jax.random.key(seed)
        keys = jnp.stack([jax.random.fold_in(jax.random.fold_in(root, t.world_seed), t.episode_index)
                          for t in robot_tasks])
        model, model_axes = env.batched_model(self.sim_static.robot, robot_worlds, poses[:, :2])
        init_fn, chunk_fn = self._functions(model_axes, world_axes, shared)
        model = _shard(model, model_axes, self.mesh)
        robot_worlds = _shard(robot_worlds, world_axes, self.mesh)
        batch_axes = lambda t: jax.tree.map(lambda _: 0, t)  # noqa: E731
        routes, poses = _shard(routes, batch_axes(routes), self.mesh), _shard(poses, 0, self.mesh)
        keys = _shard(keys, 0, self.mesh)
        init_keys, run_keys = jax.vmap(jax.random.split, out_axes=1)(keys)
        carry = init_fn(robot_worlds, routes, poses, init_keys)
        total = frames_per_episode(sim) if num_frames is None else int(num_frames)
        chunk = sim.frames_per_chunk
        for first in range(0, total, chunk):
            frame_keys = jax.vmap(lambda k, f=first: jax.random.split(jax.random.fold_in(k, f), chunk))(run_keys)
            frame_keys = jax.device_put(frame_keys, self._batch_sharding)
            carry, out = chunk_fn(model, robot_worlds, routes, carry, frame_keys)
            count = min(chunk, total - first)
            on_chunk(first, jax.tree.map(lambda x, c=count: np.asarray(x[:, :c]), out) if fetch else out, carry)
            if stop_when_done and np.all(np.asarray(carry.done_frame)[:len(tasks)] >= 0):
                return carry, first + count  # every demo of the batch has reached its goal
        return carry, total


@functools.lru_cache(maxsize=4)
def _cached_runner(sim: SimConfig, camera, batch_size: int, devices: tuple) -> BatchRunner:
    config = types.SimpleNamespace(sim=sim, camera=camera)
    return BatchRunner(config, calibration_from_config(camera), batch_size)


def batch_runner(config, batch_size: int) -> BatchRunner:
    """The compiled simulation for this sim/camera config and batch size, reused within a process
    (a second run with the same settings does not compile again)."""
    return _cached_runner(config.sim, config.camera, batch_size, tuple(jax.devices()))


def _same_textures(worlds: Sequence[World]) -> bool:
    first = np.asarray(worlds[0].texture_mips)
    return all(np.array_equal(first, np.asarray(w.texture_mips)) for w in worlds[1:])


# --------------------------------------------------------------------------- host side: demos


class Progress:
    """A one-line progress bar on stderr: frames done, simulated seconds per wall second, ETA."""

    def __init__(self, total_frames: int, camera_hz: int, stream=None, enabled: bool = True):
        self.total, self.hz, self.done = total_frames, camera_hz, 0
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.start = time.perf_counter()

    def update(self, frames: int, note: str = "") -> None:
        self.done += frames
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.start
        rate = self.done / max(elapsed, 1e-9)
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        width = 28
        filled = round(width * self.done / max(self.total, 1))
        line = (f"\r[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} frames  "
                f"{rate / self.hz:.2f} sim-s/s  ETA {_duration(eta)}  {note}")
        self.stream.write(line[:150].ljust(100))
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def _duration(seconds: float) -> str:
    if not np.isfinite(seconds):
        return "--:--"
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


def demo_name(task: DemoTask, world_name: str) -> str:
    return f"{world_name}_s{task.world_seed}_e{task.episode_index}"


def _ground_truth(task: DemoTask, world: World, arrays: dict, keep: int, reached: bool) -> dict:
    e = task.episode
    return {
        "true_poses": arrays["true_pose"][:keep].astype(np.float64),
        "terrain": arrays["terrain"][:keep].astype(np.int32),
        "velocities": arrays["velocity"][:keep].astype(np.float32),
        "commands": arrays["command"][:keep].astype(np.float32),
        "lidar_ranges": arrays["scan"][:keep].astype(np.float32),
        "route": e.route.points.astype(np.float64),
        "start_goal": np.stack([e.start_xy, e.goal_xy]).astype(np.float64),
        "world_name": np.asarray(world.name),
        "world_seed": np.asarray(task.world_seed, np.int64),
        "class_names": np.asarray(world.class_names),
        "class_costs": np.asarray(world.class_costs, np.float64),
        "class_unsafe": np.asarray(world.unsafe),
        "route_cost": np.asarray(e.route.cost),
        "straight_cost": np.asarray(e.straight_cost),
        "reached_goal": np.asarray(reached),
    }


def _provenance(plan: Plan, task: DemoTask, world: World, reached: bool) -> dict:
    e = task.episode
    return {
        "source": "vrlpap sim (MJX)", "world": world.name, "world_seed": task.world_seed,
        "episode": task.episode_index, "run_seed": plan.seed, "demo_index": task.index,
        "reached_goal": bool(reached), "route_length_m": round(e.route.length_m, 3), "episode_kind": e.kind,
        "route_hidden_cost": round(e.route.cost, 4), "straight_hidden_cost": round(e.straight_cost, 4),
        "config": config_to_dict(plan.config), "created_unix_s": round(time.time(), 3),
        "jax_devices": len(jax.devices()), "jax_platform": jax.devices()[0].platform,
    }


class _Collector:
    """Gathers chunks per robot; when a batch ends, trims each demo at its goal frame and emits it."""

    def __init__(self, plan: Plan, worlds, tasks, emit: Callable[[DemoTask, World, dict, int, bool], None],
                 progress: Progress | None, frame_sink: Callable[[DemoTask, int, np.ndarray], None] | None = None):
        self.plan, self.worlds, self.tasks, self.emit = plan, worlds, tasks, emit
        self.progress = progress
        self.frame_sink = frame_sink  # when set, frames go there chunk by chunk and are not kept
        self.parts: list[dict[str, list[np.ndarray]]] = [{} for _ in tasks]

    def on_chunk(self, first: int, out: FrameOutputs, carry: Carry) -> None:
        fields = {"true_pose": out.obs.true_pose, "odom_pose": out.obs.odom_pose, "velocity": out.obs.velocity,
                  "scan": out.obs.scan, "terrain": out.obs.terrain, "time_s": out.obs.time_s, "command": out.command}
        for i, task in enumerate(self.tasks):
            for k, v in fields.items():
                self.parts[i].setdefault(k, []).append(v[i])
            if self.frame_sink is None:
                self.parts[i].setdefault("frame", []).append(out.obs.frame[i])
            else:
                self.frame_sink(task, first, out.obs.frame[i])
        if self.progress:
            self.progress.update(out.obs.frame.shape[1] * len(self.tasks))

    def finish(self, carry: Carry) -> None:
        done_frame = np.asarray(carry.done_frame)
        total = self.plan.frames_per_demo
        for i, task in enumerate(self.tasks):
            arrays = {k: np.concatenate(v) for k, v in self.parts[i].items()}
            reached = bool(done_frame[i] >= 0)
            keep = int(done_frame[i]) + 1 if reached else total
            self.emit(task, self.worlds[task.world_index], arrays, max(keep, 2), reached)
        self.parts = [{} for _ in self.tasks]


def _simulate(plan: Plan, make_emit, progress_enabled: bool, frame_sink=None, done: frozenset = frozenset()) -> None:
    """done: indices of demos already written (resume); batches made only of them are skipped.
    The others are simulated whole, so every demo sees the same batch (and the same result)."""
    sim = plan.config.sim
    largest = max(len(tasks) for _, tasks in plan.batches)
    runner = batch_runner(plan.config, padded_batch(largest))
    todo = [(w, t) for w, t in plan.batches if not all(task.index in done for task in t)]
    progress = Progress(sum(len(t) for _, t in todo) * plan.frames_per_demo, sim.camera_hz, enabled=progress_enabled)
    try:
        for worlds, tasks in todo:
            collector = _Collector(plan, worlds, tasks, make_emit, progress, frame_sink)
            carry, frames = runner.run(worlds, tasks, plan.seed, collector.on_chunk)
            progress.total -= (plan.frames_per_demo - frames) * len(tasks)
            collector.finish(carry)
    finally:
        progress.close()


def generate_in_memory(plan: Plan, progress: bool = False) -> list[InMemoryDemo]:
    """Simulates the plan and returns its demos in memory (no disk round trip), in task order."""
    demos: dict[int, InMemoryDemo] = {}

    def emit(task, world, arrays, keep, reached):
        demos[task.index] = InMemoryDemo(
            name=demo_name(task, world.name), frames_rgb=arrays["frame"][:keep],
            timestamps_s=arrays["time_s"][:keep].astype(np.float64), odom_poses=arrays["odom_pose"][:keep].astype(
                np.float64), calibration=plan.calibration, provenance=_provenance(plan, task, world, reached),
            ground_truth_arrays=_ground_truth(task, world, arrays, keep, reached))

    _simulate(plan, emit, progress)
    return [demos[i] for i in sorted(demos)]


class _StagedFrames(Sequence):
    """Encoded frames staged on disk, read back one at a time by write_demo (bounded memory)."""

    def __init__(self, folder: Path, count: int, ext: str):
        self.folder, self.count, self.ext = folder, count, ext

    def __len__(self):
        return self.count

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(self.count))]
        if not 0 <= i < self.count:
            raise IndexError(i)
        return (self.folder / f"{i:06d}{self.ext}").read_bytes(), self.ext


def written_demos(plan: Plan, out_dir: Path) -> frozenset:
    """Indices of the plan's demos complete in out_dir (written atomically, picture included)."""
    done = set()
    for task in plan.tasks:
        target = Path(out_dir) / demo_name(task, plan.config.sim.world)
        if (target / "demo.json").is_file() and (not plan.config.sim.pictures or (target / "picture.png").is_file()):
            done.add(task.index)
    return frozenset(done)


def generate_to_disk(plan: Plan, out_dir: str | os.PathLike, progress: bool = True, overwrite: bool = False,
                     workers: int | None = None, resume: bool = False) -> list[Path]:
    """Simulates the plan and writes each demo under out_dir (`vrlpap_jax.io.demo.write_demo`), with
    ground truth and provenance, plus a picture per demo when sim.pictures. Frames are encoded by a
    thread pool as chunks arrive and staged in out_dir/.staging-PID, so memory holds one chunk; the
    staging folder is removed on exit (Ctrl-C and SIGTERM included), and stale ones of killed runs
    on start. resume: keep the demos already complete in out_dir and simulate the rest (the same
    demos an uninterrupted run writes: every key derives from the run seed and the demo's world)."""
    from sim.demos.pictures import demo_picture
    from vrlpap_jax.interrupt import fresh_staging_dir

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sim = plan.config.sim
    ext = "." + sim.frame_format
    done = written_demos(plan, out) if resume else frozenset()
    for task in plan.tasks:
        world_name = sim.world
        target = out / demo_name(task, world_name)
        if target.exists() and not overwrite and not resume:  # resume: this run's, redone unless complete
            raise VrlpapError(f"{target}: already exists (choose another --out, pass --resume to continue an "
                              "interrupted run, or --overwrite to replace it)")
    paths: dict[int, Path] = {t.index: out / demo_name(t, sim.world) for t in plan.tasks if t.index in done}
    overwrite = overwrite or resume  # resume: an incomplete demo of the interrupted run is written again
    staging = fresh_staging_dir(out)
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=workers or min(8, os.cpu_count() or 2))
    pending: list[concurrent.futures.Future] = []

    def stage(task: DemoTask, first: int, frames: np.ndarray) -> None:
        if task.index in done:
            return
        folder = staging / str(task.index)
        folder.mkdir(exist_ok=True)
        for j, image in enumerate(frames):
            pending.append(pool.submit(_write_encoded, folder / f"{first + j:06d}{ext}", image, ext))

    def emit(task, world, arrays, keep, reached):
        for f in pending:
            f.result()
        pending.clear()
        if task.index in done:
            return
        folder = staging / str(task.index)
        path = write_demo(out / demo_name(task, world.name), None, arrays["time_s"][:keep],
                          arrays["odom_pose"][:keep], plan.calibration,
                          provenance=_provenance(plan, task, world, reached),
                          ground_truth=_ground_truth(task, world, arrays, keep, reached),
                          encoded_frames=_StagedFrames(folder, keep, ext), overwrite=overwrite)
        if sim.pictures:
            shown = _picture_frames(keep)
            demo_picture(path, world, arrays["true_pose"][:keep], task.episode,
                         [np.asarray(_read_staged(folder, i, ext)) for i in shown],
                         [float(arrays["time_s"][i]) for i in shown])
        shutil.rmtree(folder, ignore_errors=True)
        paths[task.index] = path

    try:
        _simulate(plan, emit, progress, frame_sink=stage, done=done)
    finally:
        pool.shutdown(wait=True)
        shutil.rmtree(staging, ignore_errors=True)
    return [paths[i] for i in sorted(paths)]


def _write_encoded(path: Path, image: np.ndarray, ext: str) -> None:
    path.write_bytes(encode_image(image, ext))


def _picture_frames(count: int, num: int = 4) -> list[int]:
    return sorted({int(round(x)) for x in np.linspace(0, count - 1, num)})


def _read_staged(folder: Path, index: int, ext: str) -> np.ndarray:
    import cv2

    data = np.frombuffer((folder / f"{index:06d}{ext}").read_bytes(), np.uint8)
    return cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
