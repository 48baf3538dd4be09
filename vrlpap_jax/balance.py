"""Label-free balancing of mined triplets: rare ground weighs as much as common ground.

Demos drive mostly over a few kinds of ground and avoid mostly one (a campus demo is mostly
sidewalk against grass), so uniform sampling of triplets teaches the common contrasts and
hardly the rare ones. Without labels, the learner groups ground by appearance: every driven
patch (anchor, seen from Γ(t1)) and avoided patch (dissimilar) gets simple colour and texture
statistics (`patch_features`), k-means groups them into `clusters` appearance clusters, and
each triplet is weighted by the pair (driven cluster, avoided cluster) it falls in (of a uniform
subset of at most `max_triplets`, so the patch statistics stay cheap on a CPU):

    w_i = n(c_d(i), c_a(i)) ** (power - 1)

so a pair cell holding n triplets weighs n ** power in total: power 1 is uniform sampling (no
balancing), power 0 gives every non-empty pair cell the same weight, whatever its size. The
subset is then resampled with replacement by these weights to the dataset's size, so the
training step is unchanged. Cells with fewer than `min_cell` triplets keep their natural weight (w = 1
per triplet), so a handful of stray triplets is not blown up.

The same clusters say which ground no demo drives on (`undriven_max_share` >= 0): a cluster whose
patches are (almost) only ever avoided is ground the people steered around wherever they met it,
flower beds for instance. Its avoided patches become `TripletDataset.undriven`, and training ranks
them above every driven patch (`train.undriven_weight`), not only above the patch they were an
alternative to. Still label-free: it counts appearance clusters, not classes.

Colour statistics do not tell flower beds from grass, nor mulch from dirt, so the rule can also
work in the learned embedding (`undriven_rule` "embedding"): after f_vis is trained, an avoided
patch is never-driven ground when at most `undriven_max_share` of its `undriven_neighbours`
nearest patches in f_vis (driven and avoided patches of a uniform sample of the triplets) are
driven ones (`neighbour_driven_share`). Neighbours come from other demos only: one demo sees the
same ground from many frames, and those views would vouch for each other.

For the same reason the cost phase can draw its triplets again over clusters of the trained f_vis
(`embedding_clusters` > 0, `embedding_rows`, called by `vrlpap_jax.training` after the f_vis
phase): f_vis tells flower beds from grass where colour statistics do not, so the few triplets
that set flowers against driven grass weigh as a cell of their own.
"""

from __future__ import annotations

import dataclasses
import logging

import jax
import jax.numpy as jnp
import numpy as np

from vrlpap_jax.errors import ConfigError
from vrlpap_jax.projection import PatchSpec, project_patches_from_frames
from vrlpap_jax.triplets import TripletDataset, TripletSet, UndrivenViews
from vrlpap_jax.validate import at_least, checked, one_of

log = logging.getLogger(__name__)


UNDRIVEN_RULES = ("clusters", "embedding")


@checked(one_of(UNDRIVEN_RULES, "undriven_rule"),
         at_least(1, "undriven_neighbours", "undriven_sample", "embedding_sample"))
@dataclasses.dataclass(frozen=True)
class BalanceConfig:
    """How triplets are rebalanced before training (vrlpap_jax/balance.py)."""

    clusters: int = 0  # appearance clusters (k-means); 0: no balancing
    power: float = 0.0  # a (driven, avoided) cluster pair of n triplets weighs n ** power (1: no balancing)
    min_cell: int = 50  # pair cells with fewer triplets keep their natural weight
    iterations: int = 30  # k-means iterations
    feature_sample: int = 20_000  # patches k-means is fitted on (all are then assigned)
    max_triplets: int = 65_536  # uniform subset of the mined triplets that is clustered and resampled
    chunk: int = 4096  # patches cut per jitted call
    seed: int = 0
    # Never-driven ground: the avoided patches of clusters whose patches are at most this share
    # driven ones (and that hold >= min_cell avoided patches) become `TripletDataset.undriven`,
    # which train.undriven_weight ranks above driven ground. < 0: off.
    undriven_max_share: float = -1.0
    undriven_rule: str = "clusters"  # "clusters" (the k-means above) or "embedding" (neighbours in f_vis)
    undriven_neighbours: int = 20  # "embedding": neighbours each avoided patch is judged by
    undriven_sample: int = 20_000  # "embedding": triplets whose driven and avoided patches are embedded
    # The cost phase's triplets balanced again, over k-means clusters of the trained f_vis instead of
    # colour statistics (`embedding_rows`): ground that looks alike to colour statistics (flower beds
    # and grass) falls in clusters of its own there. 0: off.
    embedding_clusters: int = 0
    embedding_sample: int = 50_000  # triplets embedded, clustered and resampled for it


def patch_features(patches: jax.Array) -> jax.Array:
    """(N, 8) appearance statistics of patches (N, S, S, 3) uint8: mean R, G, B and chromaticity
    r, g (share of the sum), standard deviation of the grey level, and mean absolute horizontal
    and vertical grey gradients (texture). All in [0, 1]-ish units of 255."""
    x = patches.astype(jnp.float32) / 255.0
    mean = jnp.mean(x, axis=(1, 2))
    total = jnp.maximum(jnp.sum(mean, axis=-1, keepdims=True), 1e-3)
    grey = jnp.mean(x, axis=-1)
    grad_h = jnp.mean(jnp.abs(jnp.diff(grey, axis=2)), axis=(1, 2))
    grad_v = jnp.mean(jnp.abs(jnp.diff(grey, axis=1)), axis=(1, 2))
    return jnp.concatenate([mean, mean[:, :2] / total, jnp.std(grey, axis=(1, 2))[:, None], grad_h[:, None],
                            grad_v[:, None]], axis=-1)


def triplet_features(dataset: TripletDataset, spec: PatchSpec, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """(N, 8) features of every triplet's driven patch (ground seen from frame_a) and avoided patch
    (dissimilar seen from frame_a), cut with the training step's projection."""
    from vrlpap_jax.training import stack_cameras

    cameras = stack_cameras([c.camera() for c in dataset.calibrations])
    frames = jnp.asarray(dataset.frames)
    poses = jnp.asarray(dataset.frame_poses)
    cam_of = jnp.asarray(dataset.frame_camera)

    # The frame stack is an argument, not a closure constant: XLA would fold a constant of
    # gigabytes into the program (minutes of compiling on a CPU).
    @jax.jit
    def features(cameras, frames, poses, cam_of, frame_ids, ground):
        def one(frame, pose):
            camera = jax.tree.map(lambda x: x[cam_of[frame]], cameras)
            patch, _ = project_patches_from_frames(camera, frames, frame[None], poses[frame][None], pose[None], spec)
            return patch[0]

        return patch_features(jax.vmap(one)(frame_ids, ground))

    def call(frame_ids, ground):
        return (features(cameras, frames, poses, cam_of, frame_ids, ground),)

    t = dataset.triplets
    (driven,) = in_chunks(call, t.frame_a, t.ground_pose, chunk)
    (avoided,) = in_chunks(call, t.frame_a, t.dissimilar_pose, chunk)
    return driven, avoided


def in_chunks(call, frame_ids: np.ndarray, poses: np.ndarray, chunk: int) -> tuple[np.ndarray, ...]:
    """`call(frame_ids (chunk,), poses (chunk, 3))` -> a tuple of arrays with a leading (chunk,) axis,
    over views in fixed-size chunks (the last one padded: one compile), trimmed and concatenated."""
    parts = []
    for start in range(0, len(frame_ids), chunk):
        n = min(chunk, len(frame_ids) - start)
        ids, ground = np.zeros(chunk, np.int32), np.zeros((chunk, 3), np.float32)
        ids[:n], ground[:n] = frame_ids[start:start + n], poses[start:start + n]
        parts.append([np.asarray(x)[:n] for x in call(jnp.asarray(ids), jnp.asarray(ground))])
    return tuple(np.concatenate(p) for p in zip(*parts, strict=True))


def kmeans(x: np.ndarray, k: int, iterations: int, rng: np.random.Generator) -> np.ndarray:
    """(k, D) centres of Lloyd's k-means on standardised rows of x (N, D), k-means++ seeding."""
    centres = [x[rng.integers(len(x))]]
    for _ in range(1, k):
        d2 = np.min(np.sum((x[:, None] - np.asarray(centres)[None]) ** 2, axis=-1), axis=1)
        centres.append(x[rng.choice(len(x), p=d2 / d2.sum())] if d2.sum() > 0 else x[rng.integers(len(x))])
    centres = np.asarray(centres)
    for _ in range(iterations):
        labels = assign(x, centres)
        for j in range(k):
            if np.any(labels == j):
                centres[j] = x[labels == j].mean(0)
    return centres


def assign(x: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(N,) index of the nearest centre of each row."""
    d2 = np.sum(x * x, 1)[:, None] - 2 * x @ centres.T + np.sum(centres * centres, 1)[None]
    return np.argmin(d2, axis=1)


def pair_weights(driven: np.ndarray, avoided: np.ndarray, k: int, power: float, min_cell: int) -> np.ndarray:
    """(N,) sampling weight of each triplet from its (driven, avoided) cluster pair (module docstring)."""
    cell = driven * k + avoided
    counts = np.bincount(cell, minlength=k * k).astype(np.float64)
    n = counts[cell]
    return np.where(n >= min_cell, n ** (power - 1.0) * min_cell ** (1.0 - power), 1.0)


def balance_dataset(dataset: TripletDataset, spec: PatchSpec, config: BalanceConfig) -> tuple[TripletDataset, dict]:
    """The dataset with its triplets resampled by `pair_weights` (module docstring) and a report
    (cluster sizes, pair-cell counts before and after, effective sample size)."""
    if config.undriven_rule not in UNDRIVEN_RULES or config.undriven_neighbours < 1 or config.undriven_sample < 1:
        raise ConfigError(f"triplet balance: undriven_rule must be one of {UNDRIVEN_RULES}, undriven_neighbours and "
                          f"undriven_sample >= 1; got {config.undriven_rule!r}, {config.undriven_neighbours}, "
                          f"{config.undriven_sample}")
    if config.embedding_clusters == 1 or config.embedding_clusters < 0:
        raise ConfigError(f"triplet balance: embedding_clusters must be 0 or >= 2; got {config.embedding_clusters}")
    if config.clusters <= 0:
        return dataset, {}
    if config.clusters < 2 or not 0.0 <= config.power <= 1.0 or config.min_cell < 1:
        raise ConfigError(f"triplet balance: clusters must be 0 or >= 2, power in [0, 1], min_cell >= 1; got "
                          f"clusters={config.clusters}, power={config.power}, min_cell={config.min_cell}")
    rng = np.random.default_rng(config.seed)
    full = dataset.triplets
    if full.size > config.max_triplets:
        subset = np.sort(rng.choice(full.size, config.max_triplets, replace=False))
        dataset = dataclasses.replace(dataset, triplets=TripletSet(*(np.asarray(a)[subset] for a in full)))
    c_driven, c_avoided = cluster_pairs(*triplet_features(dataset, spec, config.chunk), config.clusters, config, rng)
    weights = pair_weights(c_driven, c_avoided, config.clusters, config.power, config.min_cell)
    p = weights / weights.sum()
    t = dataset.triplets
    chosen = np.sort(rng.choice(t.size, full.size, replace=True, p=p))
    k = config.clusters
    before = np.bincount(c_driven * k + c_avoided, minlength=k * k).reshape(k, k)
    after = np.bincount(c_driven[chosen] * k + c_avoided[chosen], minlength=k * k).reshape(k, k)
    report = {"clusters": k, "power": config.power, "pairs_before": before.tolist(), "pairs_after": after.tolist(),
              "effective_samples": float(1.0 / np.sum(p * p)), "distinct_after": int(len(np.unique(chosen))),
              "driven_cluster": c_driven, "avoided_cluster": c_avoided, "chosen": chosen}
    log.info("balanced %d triplets over %d appearance clusters (effective sample size %.0f)", t.size, k,
             report["effective_samples"])
    balanced = TripletSet(*(np.asarray(a)[chosen] for a in t))
    rows = undriven_rows(c_driven, c_avoided, k, config)
    undriven = UndrivenViews(np.asarray(t.frame_a)[rows], np.asarray(t.dissimilar_pose, np.float32)[rows])
    report["undriven_clusters"] = sorted({int(c) for c in c_avoided[rows]})
    if config.undriven_max_share >= 0 and config.undriven_rule == "clusters":
        log.info("never-driven clusters %s: %d avoided patches", report["undriven_clusters"], undriven.size)
    return dataclasses.replace(dataset, triplets=balanced, undriven=undriven), report


def cluster_pairs(f_driven: np.ndarray, f_avoided: np.ndarray, k: int, config: BalanceConfig,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(N,) driven and (N,) avoided cluster of each triplet: k-means (fitted on `config.feature_sample`
    rows) over the features (N, D) of both patches, each feature standardised over both."""
    both = np.concatenate([f_driven, f_avoided])
    mu, sigma = both.mean(0), np.maximum(both.std(0), 1e-6)
    z = (both - mu) / sigma
    centres = kmeans(z[rng.choice(len(z), min(config.feature_sample, len(z)), replace=False)], k, config.iterations,
                     rng)
    return assign(z[:len(f_driven)], centres), assign(z[len(f_driven):], centres)


def embedding_rows(phi_driven: np.ndarray, phi_avoided: np.ndarray, group: np.ndarray, size: int,
                   config: BalanceConfig, rng: np.random.Generator) -> np.ndarray:
    """(size,) rows of N embedded triplets, drawn with replacement so that each (driven, avoided) pair
    of `config.embedding_clusters` k-means clusters of f_vis holding n triplets weighs n ** power (as
    `pair_weights` does for colour clusters). phi_driven, phi_avoided: (N, D) f_vis of each triplet's
    driven and avoided patch; group: (N,) int, each group (replayed and new triplets) keeps its share."""
    k = config.embedding_clusters
    weights = pair_weights(*cluster_pairs(phi_driven, phi_avoided, k, config, rng), k, config.power, config.min_cell)
    p = np.zeros(len(weights))
    for g in np.unique(group):
        members = group == g
        p[members] = weights[members] / weights[members].sum() * members.mean()
    return rng.choice(len(weights), size, replace=True, p=p / p.sum())


def undriven_rows(c_driven: np.ndarray, c_avoided: np.ndarray, k: int, config: BalanceConfig) -> np.ndarray:
    """(N,) whether each triplet's avoided patch lies in a cluster that demos (almost) never drive on."""
    if config.undriven_max_share < 0 or config.undriven_rule != "clusters":
        return np.zeros(len(c_avoided), bool)
    driven = np.bincount(c_driven, minlength=k)
    avoided = np.bincount(c_avoided, minlength=k)
    never = (driven <= config.undriven_max_share * (driven + avoided)) & (avoided >= config.min_cell)
    return never[c_avoided]


def neighbour_driven_share(query: np.ndarray, query_group: np.ndarray, pool: np.ndarray, pool_driven: np.ndarray,
                           pool_group: np.ndarray, k: int, chunk: int = 2048) -> np.ndarray:
    """(Q,) share of driven rows among each query row's k nearest pool rows (Euclidean) whose group
    differs from the query's; 1.0 (no evidence of never-driven ground) where fewer than k such rows exist.
    query (Q, D), pool (P, D); query_group (Q,), pool_group (P,) ints; pool_driven (P,) bool."""
    share = np.ones(len(query))
    if not len(pool):
        return share
    per_group = np.bincount(pool_group, minlength=int(np.max(query_group, initial=0)) + 1)
    others = len(pool_group) - per_group[query_group]
    norms = np.sum(pool * pool, axis=1)
    for start in range(0, len(query), chunk):
        rows = slice(start, start + chunk)
        q = query[rows]
        d2 = np.sum(q * q, axis=1)[:, None] - 2.0 * q @ pool.T + norms[None]
        d2[query_group[rows, None] == pool_group[None]] = np.inf
        nearest = np.argpartition(d2, min(k, pool.shape[0]) - 1, axis=1)[:, :k]
        share[rows] = np.where(others[rows] >= k, pool_driven[nearest].mean(axis=1), 1.0)
    return share
