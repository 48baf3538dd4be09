"""Small textured worlds with a known answer, and demos that detour around a dispreferred square.

For tests, benchmarks and the evaluation of what training learns, without the simulator: a flat
world whose ground is one class everywhere (the "path") except a square of another class on the
straight line from start to goal; the demonstrator drives around the square. Rendered with
`vrlpap_jax.synthetic.render_ground`. The class map is evaluation-only ground truth.

Texture convention as in `vrlpap_jax.synthetic`: texel [row, col] covers the world square with
lower corner origin_m + (col, row) * texel_m.
"""

from __future__ import annotations

import dataclasses
import os
import random
import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vrlpap_jax.camera import Calibration
from vrlpap_jax.io.demo import InMemoryDemo
from vrlpap_jax.projection import PatchSpec, extract_patches
from vrlpap_jax.synthetic import render_ground

PHOTO_CLASSES = ("pavers", "concrete", "brick", "grass", "mulch")


@dataclasses.dataclass(frozen=True)
class World:
    """texture: (rows, cols, 3) uint8; labels: (rows, cols) int class ids (evaluation only)."""

    texture: np.ndarray
    labels: np.ndarray
    origin_m: tuple[float, float]
    texel_m: float

    def label_at(self, xy: np.ndarray) -> np.ndarray:
        """(...,) class id at world points (..., 2); -1 outside the world."""
        col = np.floor((xy[..., 0] - self.origin_m[0]) / self.texel_m).astype(int)
        row = np.floor((xy[..., 1] - self.origin_m[1]) / self.texel_m).astype(int)
        inside = (row >= 0) & (row < self.labels.shape[0]) & (col >= 0) & (col < self.labels.shape[1])
        return np.where(inside, self.labels[np.clip(row, 0, self.labels.shape[0] - 1),
                                            np.clip(col, 0, self.labels.shape[1] - 1)], -1)


def procedural_class_tiles(num_classes: int, size_px: int = 32, seed: int = 0) -> list[list[np.ndarray]]:
    """One list of (size, size, 3) uint8 tiles per class: distinct hues, stripe and noise scales."""
    rng = np.random.default_rng(seed)
    i, j = np.mgrid[0:size_px, 0:size_px]
    tiles = []
    for c in range(num_classes):
        hue = 2 * np.pi * c / num_classes
        base = 128 + 90 * np.array([np.cos(hue), np.cos(hue - 2.1), np.cos(hue + 2.1)])
        period = 4 + 3 * c
        stripes = np.sin(2 * np.pi * (i + (j if c % 2 else 0)) / period)[..., None]
        variants = []
        for _ in range(4):
            noise = rng.normal(0, 12, (size_px, size_px, 1))
            variants.append(np.clip(base + 30 * stripes + noise, 0, 255).astype(np.uint8))
        tiles.append(variants)
    return tiles


def photo_class_tiles(root: str | Path, classes: Sequence[str] = PHOTO_CLASSES) -> list[list[np.ndarray]]:
    """The real top-down photos under root/<class>/*.png, one list per class (RGB uint8)."""
    from vrlpap_jax.io.images import read_image

    return [[read_image(p) for p in sorted(Path(root, c).glob("*.png"))] for c in classes]


def compose_texture(labels: np.ndarray, class_tiles: Sequence[Sequence[np.ndarray]], seed: int = 0) -> np.ndarray:
    """(rows, cols, 3) uint8 texture: each block of the tile size takes a random tile of its class
    (the class at the texel's own label, so class borders stay sharp)."""
    rng = np.random.default_rng(seed)
    th, tw = class_tiles[0][0].shape[:2]
    rows, cols = labels.shape
    out = np.zeros((rows, cols, 3), np.uint8)
    for c, tiles in enumerate(class_tiles):
        for br in range(0, rows, th):
            for bc in range(0, cols, tw):
                block = labels[br:br + th, bc:bc + tw] == c
                if block.any():
                    tile = tiles[rng.integers(len(tiles))][:block.shape[0], :block.shape[1]]
                    out[br:br + th, bc:bc + tw][block] = tile[block]
    return out


def square_world(path_class: int, square_class: int, class_tiles, square_m: tuple[float, float, float, float]
                 = (1.6, 6.4, -1.2, 1.2), extent_m: tuple[float, float, float, float] = (-3.0, 11.0, -5.0, 6.0),
                 texel_m: float = 0.02, seed: int = 0) -> World:
    """Ground of `path_class` with a square (x0, x1, y0, y1) of `square_class`, over extent (x0, x1, y0, y1)."""
    cols = round((extent_m[1] - extent_m[0]) / texel_m)
    rows = round((extent_m[3] - extent_m[2]) / texel_m)
    x = extent_m[0] + (np.arange(cols) + 0.5) * texel_m
    y = extent_m[2] + (np.arange(rows) + 0.5) * texel_m
    X, Y = np.meshgrid(x, y)
    labels = np.full((rows, cols), path_class, np.int32)
    labels[(X >= square_m[0]) & (X < square_m[1]) & (Y >= square_m[2]) & (Y < square_m[3])] = square_class
    return World(compose_texture(labels, class_tiles, seed), labels, (extent_m[0], extent_m[2]), texel_m)


def detour_poses(length_m: float = 8.0, detour_m: float = 2.4, step_m: float = 0.1, ramp_m: float = 1.5,
                 start_flat_m: float = 0.5) -> np.ndarray:
    """(T, 3) poses from (0, 0) to (length, 0) along +x, bulging `detour_m` to the left (+y) in the
    middle with smooth cosine ramps; detour_m = 0 gives a straight demo."""
    x = np.linspace(0.0, length_m, 2000)
    up = np.clip((x - start_flat_m) / ramp_m, 0, 1)
    down = np.clip((length_m - start_flat_m - x) / ramp_m, 0, 1)
    y = detour_m * 0.5 * (1 - np.cos(np.pi * np.minimum(up, down)))
    from vrlpap_jax.geometry import resample_poses

    return resample_poses(np.stack([x, y], -1), step_m)


_render_many = jax.jit(jax.vmap(render_ground, in_axes=(None, None, None, None, 0)), static_argnums=3)


def render_demo(name: str, world: World, calibration: Calibration, poses: np.ndarray, dt_s: float = 0.2,
                provenance: dict | None = None) -> InMemoryDemo:
    """An InMemoryDemo driving `poses` through `world` (frames rendered, labels in ground truth)."""
    camera = calibration.camera()
    frames = np.concatenate([np.asarray(_render_many(camera, jnp.asarray(world.texture), jnp.asarray(world.origin_m),
                                                     world.texel_m, jnp.asarray(poses[i:i + 64], jnp.float32)))
                             for i in range(0, len(poses), 64)])
    return InMemoryDemo(name=name, frames_rgb=frames, timestamps_s=np.arange(len(poses)) * dt_s,
                        odom_poses=np.asarray(poses, np.float64), calibration=calibration,
                        provenance=provenance or {"source": "vrlpap_jax.testing"},
                        ground_truth_arrays={"true_poses": np.asarray(poses, np.float64),
                                             "terrain_labels": world.label_at(poses[:, :2])})


def preference_demos(calibration: Calibration, class_tiles, costs: Sequence[float], pairs=None, seed: int = 0,
                     step_m: float = 0.1, detour_m: float = 2.4, texel_m: float = 0.02) -> tuple[list, list[World]]:
    """One detour demo per (preferred, avoided) class pair (default: every pair, ordered by the
    hidden `costs`): the path is the cheaper class, the square the dearer one."""
    order = np.argsort(costs)
    if pairs is None:
        pairs = [(int(order[a]), int(order[b])) for a in range(len(order)) for b in range(a + 1, len(order))]
    demos, worlds = [], []
    poses = detour_poses(step_m=step_m, detour_m=detour_m)
    for k, (cheap, dear) in enumerate(pairs):
        world = square_world(cheap, dear, class_tiles, texel_m=texel_m, seed=seed + k)
        demos.append(render_demo(f"detour_{cheap}_around_{dear}", world, calibration, poses))
        worlds.append(world)
    return demos, worlds


def class_mean_costs(run, worlds: Sequence[World], calibration: Calibration, spec: PatchSpec, num_views: int = 12,
                     seed: int = 1) -> dict[int, float]:
    """{class id: mean learned cost} of a loaded run over the pure patches of rendered views of `worlds`."""
    cost = jax.jit(run.cost)
    per_class: dict[int, list] = {}
    for world in worlds:
        lp = labelled_patches(world, calibration, spec, num_views=num_views, seed=seed)
        c = np.asarray(cost(run.params, lp["patches"]))
        for k in np.unique(lp["labels"][lp["pure"]]):
            per_class.setdefault(int(k), []).append(c[lp["pure"] & (lp["labels"] == k)])
    return {k: float(np.mean(np.concatenate(v))) for k, v in sorted(per_class.items())}


def labelled_patches(world: World, calibration: Calibration, spec: PatchSpec, num_views: int, seed: int = 0,
                     per_view: int = 32) -> dict[str, np.ndarray]:
    """Patches cut from rendered views of `world` at random robot poses, with ground-truth labels.

    Returns {"patches": (N, S, S, 3) uint8, "labels": (N,) class id of the patch centre (-2 when the
    patch straddles classes), "pure": (N,) bool one class throughout, "parts": (N, 2) the two classes
    of a straddling patch (else the class twice), "ground_poses": (N, 3), "view": (N,) view index}.
    Only patches with validity >= spec.min_validity are kept.
    """
    rng = np.random.default_rng(seed)
    camera = calibration.camera()
    lo = np.array(world.origin_m) + 1.0
    hi = np.array(world.origin_m) + np.array(world.labels.shape[::-1]) * world.texel_m - 1.0
    out = {k: [] for k in ("patches", "labels", "pure", "parts", "ground_poses", "view")}
    cut = jax.jit(extract_patches, static_argnums=4)
    for v in range(num_views):
        pose = np.array([*rng.uniform(lo, hi), rng.uniform(-np.pi, np.pi)], np.float32)
        image = _render_many(camera, jnp.asarray(world.texture), jnp.asarray(world.origin_m), world.texel_m,
                             jnp.asarray(pose)[None])[0]
        forward, left = rng.uniform(0.8, 2.5, per_view), rng.uniform(-1.0, 1.0, per_view)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        centres = pose[:2] + np.stack([c * forward - s * left, s * forward + c * left], -1)
        ground = np.concatenate([centres, rng.uniform(-np.pi, np.pi, (per_view, 1))], -1).astype(np.float32)
        patches, validity = cut(camera, image, jnp.asarray(pose), jnp.asarray(ground), spec)
        offsets = np.array([[a, b] for a in (-0.5, 0, 0.5) for b in (-0.5, 0, 0.5)]) * spec.size_m * 0.98
        corner_labels = world.label_at(centres[:, None] + offsets[None])
        keep = (np.asarray(validity) >= spec.min_validity) & np.all(corner_labels >= 0, axis=1)  # inside the world
        pure = np.all(corner_labels == corner_labels[:, :1], axis=1) & (corner_labels[:, 0] >= 0)
        centre = world.label_at(centres)
        parts = np.stack([corner_labels.min(1), corner_labels.max(1)], -1)
        out["patches"].append(np.asarray(patches)[keep])
        out["labels"].append(np.where(pure, centre, -2)[keep])
        out["pure"].append(pure[keep])
        out["parts"].append(parts[keep])
        out["ground_poses"].append(ground[keep])
        out["view"].append(np.full(int(keep.sum()), v))
    return {k: np.concatenate(v) for k, v in out.items()}


# --------------------------------------------------------------------------- ROS 2 tests and bench

# A few optimiser steps: the ROS tests and the latency bench need a run of the right architecture,
# not a good one (on open ground the geometric terms drive).
QUICK_TRAIN = ["train.vis_steps=10", "train.cost_steps=10", "train.steps_per_call=10", "train.warmup_steps=2",
               "train.checkpoint_every_steps=20", "train.batch_size=16", "triplets.max_triples_per_demo=500"]


def quick_run(config_name: str, out: Path, overrides=()) -> Path:
    """A training run of config `config_name`'s architecture after a few steps on detour demos."""
    from vrlpap_jax.calibration import calibration_from_config
    from vrlpap_jax.config import load_config
    from vrlpap_jax.training import train

    config = load_config(config_name, [*QUICK_TRAIN, *overrides])
    calibration = calibration_from_config(config.camera)
    demos, _ = preference_demos(calibration, procedural_class_tiles(2), [0.0, 1.0], step_m=0.2)
    return train(config, demos, out).run_dir


def private_ros_env() -> dict:
    """Environment for ROS processes that talk only on this machine, on a domain of their own."""
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(random.Random().randint(1, 100))
    env.pop("ROS_LOCALHOST_ONLY", None)  # ignored by Kilted, and it would conflict with the range
    return env


def network_namespace_prefix() -> list[str]:
    """`unshare -n` + loopback with multicast as a command prefix, when running as root and it
    works here; else [] (the localhost discovery range still keeps the traffic on this machine)."""
    if os.geteuid() != 0 or shutil.which("unshare") is None or shutil.which("ip") is None:
        return []
    probe = subprocess.run(["unshare", "-n", "ip", "link", "set", "lo", "up", "multicast", "on"],
                           capture_output=True, timeout=10)
    return ["unshare", "-n", "sh", "-c", 'ip link set lo up multicast on && exec "$@"', "sh"] if probe.returncode == 0 \
        else []
