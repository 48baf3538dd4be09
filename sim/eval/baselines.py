"""Baselines of the closed-loop evaluation (world side: they read ground truth, VRL-PAP does not).

- Segmentation: a supervised per-patch terrain classifier with f_vis's backbone, as the paper's
  (a network pre-trained on another site's labelled images, with costs a person assigned): it is
  trained on a labelled set rendered in worlds that are not the evaluation site (their own seeds
  and other texture samples, `labelled_worlds`), for the classes of a hand-written cost table
  (`SegmentationConfig.class_costs`), which lacks some terrain of the evaluation worlds (shrubs,
  brick, the novel terrain). It can only answer with a class of that table, so unknown terrain
  gets some known class's cost. The table is a person's, not the demonstrator's hidden costs, and
  `--cost` (which changes the demonstrator) does not touch it.
- Annotated geometric: the pure geometric planner steered along a navigation graph drawn on the
  world's paths (the centre lines of the sidewalk or trail classes a person would annotate).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from scipy.sparse.csgraph import dijkstra
from skimage.morphology import skeletonize

from sim.eval.route import grid_graph_edges
from sim.world.render import RenderSpec, render_rays
from sim.world.textures import parse_assignments
from sim.world.worlds import World, obstacle_distance, terrain_at, world_bounds
from vrlpap_jax.camera import Camera
from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.geometry import base_to_world, points_every
from vrlpap_jax.models import ModelConfig, VisualEmbedding
from vrlpap_jax.projection import PatchSpec, extract_patches
from vrlpap_jax.validate import above, at_least, checked

# What a person annotating the map would draw as "the paths" of each kind of world.
ANNOTATED_PATH_CLASSES = {"campus": ("pavers", "concrete", "brick"), "park": ("dirt",)}


# --------------------------------------------------------------------------- segmentation


# A person's table (cost per metre) for the classes of the labelled set: sidewalk cheap, dirt
# fine, vegetation and mud costly, flowers very costly. It has no entry for shrubs, brick or the
# novel terrain (the labelled set has no such class, as RUGD had no short shrubs in the paper).
SEGMENTATION_CLASS_COSTS = ("pavers=0.2", "concrete=0.2", "dirt=0.6", "grass=1.0", "mulch=1.0", "mud=3.0",
                            "flowers=10.0")


@checked(at_least(1, "steps", "batch_size", "purity_points", "worlds_per_kind", "frames_per_world"),
         above(0, "learning_rate"))
@dataclasses.dataclass(frozen=True)
class SegmentationConfig:
    steps: int = 600  # optimiser steps
    batch_size: int = 256  # labelled patches per step
    learning_rate: float = 1e-3  # Adam
    purity_points: int = 3  # samples per side checked for a single class under a training patch
    class_costs: tuple[str, ...] = SEGMENTATION_CLASS_COSTS  # NAME=COST: the classes it knows and a person's costs
    labelled_worlds: tuple[str, ...] = ("campus", "park")  # world kinds of the labelled set
    worlds_per_kind: int = 2  # labelled worlds of each kind
    labelled_seed: int = 50_000  # their seeds: labelled_seed + i (never an evaluation or demo world's)
    labelled_texture_seed: int = 10  # their texture samples: none of the demo (2-8) or evaluation (1) worlds'
    frames_per_world: int = 40  # labelled camera frames rendered in each, at random poses on free ground


def segmentation_classes(config: SegmentationConfig, known_names: Sequence[str]) -> tuple[tuple[str, ...],
                                                                                         tuple[float, ...]]:
    """(class names, costs) of the hand-written table `config.class_costs`. Raises VrlpapError naming
    the field for a malformed entry, an unknown class, a negative cost or an empty table."""
    field = "eval.segmentation.class_costs"
    table = parse_assignments(config.class_costs, field, float, known_names)
    if not table:
        raise VrlpapError(f"{field}: expected at least two NAME=COST entries, got none")
    for name, cost in table.items():
        if cost < 0:
            raise VrlpapError(f"{field} {name}={cost}: costs must be >= 0")
    if len(table) < 2:
        raise VrlpapError(f"{field}: expected at least two NAME=COST entries (a classifier needs two classes)")
    return tuple(table), tuple(table.values())


def labelled_poses(world: World, num: int, rng: np.random.Generator, clearance_m: float = 0.6) -> np.ndarray:
    """(num, 3) random poses at least clearance_m from every obstacle and 1 m inside the world."""
    x0, y0, x1, y1 = world_bounds(world)
    poses = []
    while len(poses) < num:
        xy = rng.uniform([x0 + 1.0, y0 + 1.0], [x1 - 1.0, y1 - 1.0], (4 * num, 2))
        free = np.asarray(obstacle_distance(world, jnp.asarray(xy, jnp.float32))) >= clearance_m
        poses += [np.array([x, y, rng.uniform(-np.pi, np.pi)]) for x, y in xy[free]]
    return np.asarray(poses[:num], np.float32)


def labelled_set(rays, render: RenderSpec, camera: Camera, worlds: Sequence[World], class_names: Sequence[str],
                 tiles, frames_per_world: int, purity_points: int, key: jax.Array) -> tuple[np.ndarray, np.ndarray]:
    """Labelled patches (N, S, S, 3) uint8 and labels (N,) int32 indexing class_names: frames rendered
    at random free poses in `worlds`, cut into tiles, kept where a single class lies under the tile;
    tiles of a class not in class_names are dropped (the labelled set has no such class)."""
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())
    frame = jax.jit(lambda r, w, pose, k: render_rays(r, w, pose, k, render))  # rays as an argument, not a constant
    patches, labels = [], []
    for world, world_key in zip(worlds, jax.random.split(key, len(worlds)), strict=True):
        poses = labelled_poses(world, frames_per_world, rng)
        frames = np.stack([np.asarray(frame(rays, world, jnp.asarray(p), k))
                           for p, k in zip(poses, jax.random.split(world_key, len(poses)), strict=True)])
        p, c = labelled_tiles(camera, frames, poses, world, tiles.centres(), tiles.patch, purity_points)
        names = np.asarray(world.class_names)[c]
        known = np.isin(names, class_names)
        patches.append(p[known])
        labels.append(np.array([list(class_names).index(n) for n in names[known]], np.int32))
    return np.concatenate(patches), np.concatenate(labels)


def classifier_functions(patch_px: int, model: ModelConfig, num_classes: int):
    """(init(key) -> params, logits(params, patches) -> (N, num_classes)) with f_vis's backbone."""
    config = dataclasses.replace(model, embedding_dim=num_classes)
    graphdef = nnx.split(nnx.eval_shape(lambda: VisualEmbedding(patch_px, config, rngs=nnx.Rngs(0))))[0]

    def init(key):
        return nnx.to_pure_dict(nnx.split(VisualEmbedding(patch_px, config, rngs=nnx.Rngs(params=key)))[1])

    def logits(params, patches):
        return nnx.merge(graphdef, params)(patches)

    return init, logits


def train_classifier(patches: np.ndarray, labels: np.ndarray, num_classes: int, model: ModelConfig,
                     config: SegmentationConfig, key: jax.Array):
    """Cross-entropy training on labelled patches (N, S, S, 3) uint8 / (N,) int. Returns params."""
    init, logits = classifier_functions(patches.shape[1], model, num_classes)
    init_key, data_key = jax.random.split(key)
    params = init(init_key)
    optimiser = optax.adam(config.learning_rate)
    x, y = jnp.asarray(patches), jnp.asarray(labels, jnp.int32)

    def loss_fn(p, idx):
        return optax.softmax_cross_entropy_with_integer_labels(logits(p, x[idx]), y[idx]).mean()

    @jax.jit
    def train(params, key):
        def step(carry, k):
            p, s = carry
            idx = jax.random.randint(k, (config.batch_size,), 0, len(y))
            loss, g = jax.value_and_grad(loss_fn)(p, idx)
            updates, s = optimiser.update(g, s, p)
            return (optax.apply_updates(p, updates), s), loss

        (params, _), losses = jax.lax.scan(step, (params, optimiser.init(params)),
                                           jax.random.split(key, config.steps))
        return params, losses

    params, losses = train(params, data_key)
    return params, np.asarray(losses)


def segmentation_cost_fn(patch_px: int, model: ModelConfig, class_costs: Sequence[float]):
    """cost(params, patches) -> (N,): the hand-assigned cost of the predicted class."""
    _, logits = classifier_functions(patch_px, model, len(class_costs))
    costs = jnp.asarray(class_costs, jnp.float32)

    def cost(params, patches):
        return costs[jnp.argmax(logits(params, patches), axis=-1)]

    return cost


def labelled_tiles(camera: Camera, frames: np.ndarray, true_poses: np.ndarray, world: World, centres: np.ndarray,
                   spec: PatchSpec, purity_points: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Patches on a robot-frame grid of `centres` (T, 2) with their ground-truth class.

    Keeps patches fully in view (validity == 1) lying on a single class (checked on a
    purity_points x purity_points grid over the patch). Returns (N, S, S, 3) uint8, (N,) int32.
    """
    ticks = np.linspace(-0.45, 0.45, purity_points) * spec.size_m
    offsets = np.stack(np.meshgrid(ticks, ticks), -1).reshape(-1, 2)

    @jax.jit
    def one(frame, pose):
        poses = jnp.concatenate([jnp.asarray(centres), jnp.zeros((len(centres), 1))], -1)
        patches, validity = extract_patches(camera, frame, jnp.zeros(3), poses, spec)
        points = base_to_world(pose, jnp.asarray(centres)[:, None, :] + jnp.asarray(offsets)[None])
        classes = terrain_at(world, points)
        pure = jnp.all(classes == classes[:, :1], axis=1)
        return patches, classes[:, 0], (validity >= 1.0) & pure

    out_p, out_c = [], []
    for frame, pose in zip(frames, true_poses, strict=True):
        p, c, keep = (np.asarray(a) for a in one(jnp.asarray(frame), jnp.asarray(pose, jnp.float32)))
        out_p.append(p[keep])
        out_c.append(c[keep])
    return np.concatenate(out_p), np.concatenate(out_c).astype(np.int32)


# --------------------------------------------------------------------------- navigation graph


def path_mask(world: World, classes: Sequence[str], clearance_m: float) -> np.ndarray:
    """(rows, cols) bool: cells of the path classes, clear of obstacles by clearance_m."""
    ids = [world.class_names.index(c) for c in classes if c in world.class_names]
    rows, cols = world.shape
    x0, y0, _, _ = world_bounds(world)
    xs = x0 + (np.arange(cols) + 0.5) * world.cell_m
    ys = y0 + (np.arange(rows) + 0.5) * world.cell_m
    X, Y = np.meshgrid(xs, ys)
    clear = np.asarray(obstacle_distance(world, jnp.asarray(np.stack([X, Y], -1), jnp.float32))) >= clearance_m
    return np.isin(np.asarray(world.class_map), ids) & clear


def navigation_graph(world: World, classes: Sequence[str] | None = None, clearance_m: float = 0.5):
    """The annotated graph: skeleton (centre lines) of the path classes as (nodes_xy (V, 2), adjacency).

    Nodes are skeleton cells, edges join 8-neighbours with their length in metres.
    """
    base = world.name.replace("-novel", "")
    classes = ANNOTATED_PATH_CLASSES[base] if classes is None else classes
    skeleton = skeletonize(path_mask(world, classes, clearance_m))
    cells, adjacency = grid_graph_edges(skeleton, world.cell_m)
    x0, y0, _, _ = world_bounds(world)
    nodes = np.stack([x0 + (cells[:, 1] + 0.5) * world.cell_m, y0 + (cells[:, 0] + 0.5) * world.cell_m], -1)
    return nodes, adjacency


def graph_route(nodes: np.ndarray, adjacency, start_xy: np.ndarray, goal_xy: np.ndarray,
                spacing_m: float = 1.0) -> np.ndarray:
    """(W, 2) waypoints: start, along the graph's shortest path between the nodes nearest start
    and goal, then goal; resampled every spacing_m."""
    a = int(np.argmin(np.linalg.norm(nodes - start_xy, axis=1)))
    b = int(np.argmin(np.linalg.norm(nodes - goal_xy, axis=1)))
    _, predecessors = dijkstra(adjacency, indices=a, return_predecessors=True)
    if b != a and predecessors[b] < 0:
        raise ValueError("start and goal are on disconnected parts of the navigation graph")
    chain = [b]
    while chain[-1] != a:
        chain.append(int(predecessors[chain[-1]]))
    route = np.vstack([start_xy, nodes[chain[::-1]], goal_xy])
    return points_every(route, spacing_m)


def lookahead_goal(route: np.ndarray, xy: np.ndarray, lookahead_m: float) -> np.ndarray:
    """The route point `lookahead_m` past the route's point nearest to xy (the carrot)."""
    i = int(np.argmin(np.linalg.norm(route - xy, axis=1)))
    seg = np.linalg.norm(np.diff(route[i:], axis=0), axis=1)
    ahead = np.searchsorted(np.cumsum(seg), lookahead_m)
    return route[min(i + ahead + 1, len(route) - 1)]
