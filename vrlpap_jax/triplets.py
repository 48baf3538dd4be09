"""Triplet mining from unlabelled demonstrations (docs/architecture.md).

For a demo Γ (odometry poses + images over time):
- anchor / similar: the ground at Γ(t3) seen from two earlier poses, I_a = P(Γ(t3), Γ(t1)) and
  I_s = P(Γ(t3), Γ(t2)), t1 < t2 < t3, both in view (validity >= PatchSpec.min_validity);
- dissimilar: a state ŝ on a hypothesised path Γ̂ with the demo's start and end, shorter than the
  demo, farther than T from every demo state and in view from Γ(t1): I_d = P(ŝ, Γ(t1)).

Triplets are indices (frame ids and ground poses), never patch copies: the training step cuts the
patches on device with `vrlpap_jax.projection`. Validity is computed here with the same camera
model and the same patch samples as `project_patch`, so mined patches are in view when cut.

Sampling: every (t1, t2, t3) with both views valid and at least one dissimilar state in view from
Γ(t1) is enumerated (no preference for any part of the demo); when there are more than
`max_triples_per_demo`, a uniform random subset without replacement is kept. Each kept triple gets
`dissimilars_per_triple` dissimilar states drawn uniformly from those in view from Γ(t1).

Route pairs (optional, `route_pairs_per_demo`): the paper's triplets compare local ground, a
driven patch against an avoided one in view; but a person minimises the cost of a whole route,
and a route that detours a bed may drive on ground locally dearer than the straight line beside
it. So the mined triplets contradict the person's costs wherever that happens. Route pairs state what a
demonstration does imply: every stretch Γ(ti..tj) of a demo is at most as dear as the straight
shortcut Γ(ti) -> Γ(tj) (a stretch of a cheapest route is a cheapest route between its ends), as
long as the shortcut is free of obstacles and leaves the stretch by more than T somewhere. With
`route_mirrors`, each stretch is also at most as dear as its mirror image across its chord: a path
between the same ends, exactly as long, that goes round the other side of whatever the stretch
went round (the other branch of a fork, the other way round a bed). It needs no labels and holds
for any cost per metre, as long as the mirror is free of obstacles. Each pair holds K points along
the stretch and along its alternative, each with up to V frames that see it; `vrlpap_jax.training`
ranks their integrated costs.

Hypothesised paths and obstacles: the robot-side demo format has no obstacle map (a camera and
odometry only), so by default the one hypothesis is the straight segment from start to end,
assumed free of geometric obstacles: demonstrators detour for terrain, and a segment through an
obstacle would show up as an obstacle patch labelled "avoided", which is also true. Optional
circular-arc alternatives (`arc_bulges`) and caller-supplied paths (`extra_paths`) are offered,
and a caller with an obstacle map (e.g. the simulator, or a lidar map) passes `is_free` to reject
paths through obstacles. A hypothesis must be shorter than the demo (`max_length_ratio`).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vrlpap_jax.camera import Calibration, Camera, project_ground
from vrlpap_jax.errors import DemoFormatError, VrlpapError
from vrlpap_jax.geometry import (
    arc_length,
    base_to_world,
    interpolate_along,
    polyline_length,
    resample_poses,
    world_to_base,
)
from vrlpap_jax.io.demo import validate_poses
from vrlpap_jax.projection import PatchSpec, patch_offsets
from vrlpap_jax.validate import Relation, above, at_least, checked

log = logging.getLogger(__name__)


class NoTripletsError(VrlpapError):
    """No demonstration yielded a single valid triplet (every demo was discarded)."""


@checked(above(0, "separation_m", "path_step_m", "max_length_ratio", "max_view_distance_m"),
         at_least(2, "max_frames_back", "route_points"),
         at_least(1, "max_triples_per_demo", "dissimilars_per_triple", "route_views"),
         at_least(0, "route_pairs_per_demo"),
         above(0, "route_min_span_m"),
         Relation("route_max_span_m", lambda t: t.route_max_span_m > t.route_min_span_m,
                  "route_max_span_m above route_min_span_m"))
@dataclasses.dataclass(frozen=True)
class TripletConfig:
    """How triplets are mined from each demo."""

    separation_m: float = 1.0  # T: dissimilar states lie farther than this from every demo state (metres)
    path_step_m: float = 0.1  # spacing of candidate states along a hypothesised path (metres)
    max_length_ratio: float = 1.0  # a hypothesised path must be shorter than this times the demo's length
    arc_bulges: tuple[float, ...] = ()  # extra circular-arc hypotheses: sagitta / chord, each tried on both sides
    max_view_distance_m: float = 5.0  # ground farther than this from the camera pose is not used (too few pixels)
    max_frames_back: int = 200  # t3 - t1 is at most this many frames (bounds the pair enumeration)
    max_triples_per_demo: int = 200_000  # uniform subset of (t1, t2, t3) triples when a demo has more
    dissimilars_per_triple: int = 1  # dissimilar states drawn per (t1, t2, t3) triple
    seed: int = 0  # seed of the host-side subsampling (NumPy)
    route_pairs_per_demo: int = 0  # (stretch, shortcut) pairs per demo for the route ranking loss; 0: none
    route_mirrors: bool = False  # also as many (stretch, its mirror across the chord) pairs per demo
    route_points: int = 12  # K: points sampled along each side of a route pair
    route_views: int = 4  # V: frames kept per point that see it (one is drawn per training step)
    route_min_span_m: float = 2.0  # a stretch is at least this long along the demo (metres)
    route_max_span_m: float = 12.0  # ... and at most this long (its ground must be in view of the demo)


class TripletSet(NamedTuple):
    """Triplets as indices. N triplets, F frames of the dataset.

    frame_a: (N,) int32 frame of Γ(t1) (anchor and dissimilar are cut from it);
    frame_s: (N,) int32 frame of Γ(t2) (similar);
    ground_pose: (N, 3) float32 Γ(t3) (x, y, theta), in the demo's odometry frame shifted to its start;
    dissimilar_pose: (N, 3) float32 ŝ in the same frame.
    """

    frame_a: np.ndarray
    frame_s: np.ndarray
    ground_pose: np.ndarray
    dissimilar_pose: np.ndarray

    @property
    def size(self) -> int:
        return len(self.frame_a)


@dataclasses.dataclass(frozen=True)
class MiningReport:
    """What mining made of one demo."""

    name: str
    kept: bool
    reason: str  # why it was discarded ("" when kept)
    num_frames: int
    demo_length_m: float
    num_hypotheses: int = 0  # hypothesised paths that passed the length and obstacle checks
    num_far_states: int = 0  # their states farther than T from the demo
    num_similar_pairs: int = 0  # valid (t1, t3) views
    num_triples: int = 0  # (t1, t2, t3) triples enumerated (before subsampling)
    num_triplets: int = 0  # triplets kept
    num_route_pairs: int = 0  # (stretch, shortcut) pairs kept for the route ranking loss


class RoutePairs(NamedTuple):
    """(stretch, alternative) pairs as indices. R pairs, side 0 the driven stretch, side 1 its straight
    shortcut or (`TripletConfig.route_mirrors`) its mirror image across the chord.

    pose: (R, 2, K, 3) float32 ground poses along each side, in the demo's shifted odometry frame;
    frame: (R, 2, K, V) int32 frames that see each point (-1: no more views);
    length: (R, 2) float32 metres of each side;
    far_share: (R,) float32 share of the alternative farther than T from the stretch (the pair's margin scale).
    """

    pose: np.ndarray
    frame: np.ndarray
    length: np.ndarray
    far_share: np.ndarray

    @property
    def size(self) -> int:
        return len(self.length)


def no_route_pairs(points: int = 2, views: int = 1) -> RoutePairs:
    return RoutePairs(np.zeros((0, 2, points, 3), np.float32), np.zeros((0, 2, points, views), np.int32),
                      np.zeros((0, 2), np.float32), np.zeros((0,), np.float32))


class UndrivenViews(NamedTuple):
    """Avoided patches whose appearance cluster no demo drives on (`vrlpap_jax.balance`), as views:
    frame (U,) int32 into the dataset's frames, pose (U, 3) float32 of the ground in that frame's demo."""

    frame: np.ndarray
    pose: np.ndarray

    @property
    def size(self) -> int:
        return len(self.frame)


def no_undriven_views() -> UndrivenViews:
    return UndrivenViews(np.zeros((0,), np.int32), np.zeros((0, 3), np.float32))


@dataclasses.dataclass(frozen=True)
class TripletDataset:
    """Everything a training step needs, host side (NumPy); `vrlpap_jax.training` puts it on device.

    frames: (F, H, W, 3) uint8 (only frames some triplet uses); frame_poses: (F, 3) float32 camera
    poses in their demo's shifted odometry frame; frame_camera: (F,) int32 index into `calibrations`.
    """

    frames: np.ndarray
    frame_poses: np.ndarray
    frame_camera: np.ndarray
    calibrations: tuple[Calibration, ...]
    triplets: TripletSet
    reports: tuple[MiningReport, ...]
    frame_demo: np.ndarray  # (F,) int32: which kept demo each frame came from (for held-out splits)
    routes: RoutePairs = no_route_pairs()  # route pairs (TripletConfig.route_pairs_per_demo), frames global
    undriven: UndrivenViews = no_undriven_views()  # never-driven ground (train.balance.undriven_max_share)


# --------------------------------------------------------------------------- geometry


def straight_path(start: np.ndarray, end: np.ndarray, num: int = 2) -> np.ndarray:
    """(num, 2) points of the segment start -> end."""
    t = np.linspace(0.0, 1.0, num)[:, None]
    return start[None] * (1 - t) + end[None] * t


def arc_path(start: np.ndarray, end: np.ndarray, bulge: float, num: int = 64) -> np.ndarray:
    """(num, 2) circular arc start -> end whose sagitta is bulge * chord (positive: to the left)."""
    chord = end - start
    length = np.linalg.norm(chord)
    if abs(bulge) < 1e-9 or length < 1e-9:
        return straight_path(start, end, num)
    normal = np.array([-chord[1], chord[0]]) / length
    sagitta = bulge * length
    radius = (0.25 * length**2 + sagitta**2) / (2 * abs(sagitta))
    centre = 0.5 * (start + end) + normal * np.sign(sagitta) * (abs(sagitta) - radius)
    a0 = np.arctan2(*(start - centre)[::-1])
    a1 = np.arctan2(*(end - centre)[::-1])
    # Go the way that passes through the sagitta point.
    mid = 0.5 * (start + end) + normal * sagitta
    am = np.arctan2(*(mid - centre)[::-1])
    span = (a1 - a0) % (2 * np.pi)
    if not (0 < (am - a0) % (2 * np.pi) < span):
        span -= 2 * np.pi
    angles = a0 + np.linspace(0.0, span, num)
    return centre[None] + radius * np.stack([np.cos(angles), np.sin(angles)], -1)


def hypothesised_paths(poses: np.ndarray, config: TripletConfig, extra_paths: Sequence[np.ndarray] = (),
                       is_free: Callable[[np.ndarray], bool] | None = None) -> list[np.ndarray]:
    """Candidate paths Γ̂ (each (M, 3) states every path_step_m) with the demo's start and end,
    shorter than max_length_ratio * the demo's length and accepted by `is_free` (if given)."""
    start, end = poses[0, :2], poses[-1, :2]
    demo_length = polyline_length(poses[:, :2])
    shapes = [straight_path(start, end)]
    shapes += [arc_path(start, end, sign * b) for b in config.arc_bulges for sign in (1.0, -1.0)]
    shapes += [np.asarray(p, dtype=float)[:, :2] for p in extra_paths]
    kept = []
    for xy in shapes:
        if np.linalg.norm(xy[0] - start) > 1e-6 or np.linalg.norm(xy[-1] - end) > 1e-6:
            raise VrlpapError("a hypothesised path must start and end where the demo does")
        if polyline_length(xy) >= config.max_length_ratio * demo_length:
            continue
        states = resample_poses(xy, config.path_step_m)
        if is_free is not None and not is_free(states):
            continue
        kept.append(states)
    return kept


def distance_to_path(points: np.ndarray, path_xy: np.ndarray) -> np.ndarray:
    """(M,) distance of points (M, 2) to the polyline (K, 2) through its segments."""
    a, b = path_xy[:-1], path_xy[1:]
    if len(path_xy) == 1:
        return np.linalg.norm(points - path_xy[0], axis=1)
    ab = b - a
    t = np.clip(np.einsum("mkd,kd->mk", points[:, None] - a[None], ab) / np.maximum(np.sum(ab**2, 1), 1e-12), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None] - closest, axis=-1), axis=1)


# --------------------------------------------------------------------------- validity


def patch_validity(camera: Camera, camera_pose: jax.Array, ground_pose: jax.Array,
                   spec: PatchSpec = PatchSpec()) -> jax.Array:
    """() share of the patch P(ground_pose, camera_pose) in view: exactly `project_patch`'s
    validity, computed from the geometry alone (no image)."""
    heading = ground_pose[2] if spec.heading_aligned else jnp.zeros_like(ground_pose[2])
    frame = jnp.stack([ground_pose[0], ground_pose[1], heading])
    xy_world = base_to_world(frame, jnp.asarray(patch_offsets(spec)))
    uv, in_front = project_ground(camera, world_to_base(camera_pose, xy_world))
    u, v = uv[..., 0], uv[..., 1]
    inside = (u >= 0) & (u <= camera.width - 1) & (v >= 0) & (v <= camera.height - 1)
    return jnp.mean((in_front & inside).astype(jnp.float32))


_pair_validity = jax.jit(jax.vmap(patch_validity, in_axes=(None, 0, 0, None)), static_argnums=3)


def pair_validity(camera: Camera, camera_poses: np.ndarray, ground_poses: np.ndarray, spec: PatchSpec,
                  chunk: int = 4096) -> np.ndarray:
    """(M,) validity of many (camera pose, ground pose) pairs, in fixed-size chunks (one compile)."""
    m = len(camera_poses)
    out = np.zeros(m, np.float32)
    for start in range(0, m, chunk):
        cam = np.zeros((chunk, 3), np.float32)
        gnd = np.zeros((chunk, 3), np.float32)
        n = min(chunk, m - start)
        cam[:n], gnd[:n] = camera_poses[start:start + n], ground_poses[start:start + n]
        out[start:start + n] = np.asarray(_pair_validity(camera, jnp.asarray(cam), jnp.asarray(gnd), spec))[:n]
    return out


# --------------------------------------------------------------------------- mining


class DemoTriplets(NamedTuple):
    """Triplets of one demo with frame ids local to the demo (t1 < t2 < t3), poses in its own frame."""

    t1: np.ndarray
    t2: np.ndarray
    t3: np.ndarray
    ground_pose: np.ndarray
    dissimilar_pose: np.ndarray


# The paper's mining recipe in order: paths, states, anchors, triplets.
def mine_demo(name: str, poses: np.ndarray, camera: Camera, spec: PatchSpec, config: TripletConfig,  # noqa: PLR0915
              rng: np.random.Generator, extra_paths: Sequence[np.ndarray] = (),
              is_free: Callable[[np.ndarray], bool] | None = None) -> tuple[DemoTriplets | None, MiningReport]:
    """Mines one demo's triplets from its poses (T, 3) alone; returns (None, report) when discarded."""
    poses = np.asarray(poses, dtype=np.float64)
    T = len(poses)
    length = polyline_length(poses[:, :2])
    report = dict(name=name, num_frames=T, demo_length_m=length)

    def discard(reason: str, **counts):
        log.warning("demo %s discarded: %s", name, reason)
        return None, MiningReport(kept=False, reason=reason, **report, **counts)

    if T < 3:
        return discard(f"{T} frames; mining needs at least 3 (t1 < t2 < t3)")
    if np.linalg.norm(poses[-1, :2] - poses[0, :2]) < config.path_step_m:
        return discard("start and end coincide, so no shorter path with the same ends exists")
    paths = hypothesised_paths(poses, config, extra_paths, is_free)
    if not paths:
        return discard("no hypothesised path is shorter than the demo and obstacle-free")
    states = np.concatenate(paths)
    far = states[distance_to_path(states[:, :2], poses[:, :2]) > config.separation_m]
    counts = dict(num_hypotheses=len(paths), num_far_states=len(far))
    if not len(far):
        return discard(f"no state of a hypothesised path is farther than T = {config.separation_m} m from the "
                       "demo (the demo hardly deviates from the straight line)", **counts)

    # Valid (t1, t3) views of the demo's own ground: distance pre-filter, then the exact test.
    back = np.arange(1, min(config.max_frames_back, T - 1) + 1)
    t3 = np.concatenate([np.arange(d, T) for d in back])
    t1 = t3 - np.repeat(back, T - back)
    near = np.linalg.norm(poses[t3, :2] - poses[t1, :2], axis=1) <= config.max_view_distance_m
    t3, t1 = t3[near], t1[near]
    ok = pair_validity(camera, poses[t1], poses[t3], spec) >= spec.min_validity
    t3, t1 = t3[ok], t1[ok]
    counts["num_similar_pairs"] = len(t1)

    # Dissimilar states in view from each frame.
    ft, fs = np.nonzero(np.linalg.norm(poses[:, None, :2] - far[None, :, :2], axis=-1) <= config.max_view_distance_m)
    okd = pair_validity(camera, poses[ft], far[fs], spec) >= spec.min_validity
    ft, fs = ft[okd], fs[okd]
    by_frame = np.split(fs, np.searchsorted(ft, np.arange(1, T)))  # ft is sorted (np.nonzero, row-major)
    has_dissimilar = np.array([len(d) > 0 for d in by_frame])

    # All (t1 < t2 < t3) with both views valid and a dissimilar state in view from Γ(t1), counted
    # per t3 without materialising them; a uniform subset is decoded when there are too many.
    order = np.lexsort((t1, t3))
    t3, t1 = t3[order], t1[order]
    bounds = np.searchsorted(t3, np.arange(T + 1))
    views = [t1[bounds[k]:bounds[k + 1]] for k in range(T)]
    weights = [(len(v) - 1 - np.arange(len(v))) * has_dissimilar[v] for v in views]  # pairs (i, j > i) per i
    per_t3 = np.array([int(w.sum()) for w in weights])
    total = int(per_t3.sum())
    counts["num_triples"] = total
    if total == 0:
        return discard("no ground location of the demo is in view of two earlier frames that also see a "
                       "dissimilar state", **counts)
    if total > config.max_triples_per_demo:
        chosen = np.sort(rng.choice(total, config.max_triples_per_demo, replace=False))
    else:
        chosen = np.arange(total)
    starts = np.concatenate([[0], np.cumsum(per_t3)])
    triples = []
    for k in np.flatnonzero(per_t3):
        local = chosen[np.searchsorted(chosen, starts[k]):np.searchsorted(chosen, starts[k + 1])] - starts[k]
        if not len(local):
            continue
        cum = np.cumsum(weights[k])
        i = np.searchsorted(cum, local, side="right")
        j = i + 1 + (local - (cum[i] - weights[k][i]))
        triples.append(np.stack([views[k][i], views[k][j], np.full(len(local), k)], -1))
    triples = np.concatenate(triples)
    triples = np.repeat(triples, config.dissimilars_per_triple, axis=0)
    choice = np.array([d[rng.integers(len(d))] for d in (by_frame[t] for t in triples[:, 0])])
    counts["num_triplets"] = len(triples)
    result = DemoTriplets(triples[:, 0].astype(np.int32), triples[:, 1].astype(np.int32),
                          triples[:, 2].astype(np.int32),
                          poses[triples[:, 2]].astype(np.float32), far[choice].astype(np.float32))
    log.info("demo %s: %d triplets from %d triples", name, len(triples), counts["num_triples"])
    return result, MiningReport(kept=True, reason="", **report, **counts)


def _seeing_frames(camera: Camera, poses: np.ndarray, points: np.ndarray, candidates: np.ndarray, spec: PatchSpec,
                   config: TripletConfig, rng: np.random.Generator) -> np.ndarray:
    """(M, V) frames that see each point (M, 3), drawn from its `candidates` (M, T) bool mask of
    frames; -1 pads. At most 3 V random candidates within view distance are tested exactly."""
    V = config.route_views
    distance = np.linalg.norm(poses[None, :, :2] - points[:, None, :2], axis=-1)
    near = candidates & (distance <= config.max_view_distance_m)
    score = np.where(near, rng.random(near.shape), -1.0)
    tries = np.argsort(-score, axis=1)[:, :3 * V]
    tried = np.take_along_axis(score, tries, 1) >= 0
    m, t = np.nonzero(tried)
    ok = np.zeros(tried.shape, bool)
    ok[m, t] = pair_validity(camera, poses[tries[m, t]], points[m], spec) >= spec.min_validity
    order = np.argsort(~ok, axis=1, kind="stable")[:, :V]  # valid tries first, in their random order
    return np.where(np.take_along_axis(ok, order, 1), np.take_along_axis(tries, order, 1), -1).astype(np.int32)


def _segment_states(start_xy: np.ndarray, end_xy: np.ndarray, num: int) -> np.ndarray:
    """(num, 3) evenly spaced states from start to end, heading along the segment."""
    chord = end_xy - start_xy
    return np.concatenate([straight_path(start_xy, end_xy, num), np.full((num, 1), np.arctan2(chord[1], chord[0]))], 1)


def mirrored(states: np.ndarray, a_xy: np.ndarray, b_xy: np.ndarray) -> np.ndarray:
    """States (N, 3) reflected across the line through a_xy and b_xy (headings reflected too)."""
    u = (b_xy - a_xy) / max(float(np.linalg.norm(b_xy - a_xy)), 1e-9)
    d = states[:, :2] - a_xy
    xy = a_xy + 2.0 * (d @ u)[:, None] * u - d
    return np.concatenate([xy, (2.0 * np.arctan2(u[1], u[0]) - states[:, 2:3])], 1)


def _along_stretch(poses: np.ndarray, s: np.ndarray, a: int, b: int, num: int) -> np.ndarray:
    """(num, 3) states evenly spaced by arc length along poses[a..b] (s: their cumulative arc length)."""
    t = np.linspace(s[a], s[b], num)
    xy = interpolate_along(poses[a:b + 1, :2], s[a:b + 1], t)
    return np.concatenate([xy, poses[np.searchsorted(s[a:b + 1], t).clip(0, b - a) + a, 2:3]], 1)


def mine_routes(poses: np.ndarray, camera: Camera, spec: PatchSpec, config: TripletConfig, rng: np.random.Generator,
                is_free: Callable[[np.ndarray], bool] | None = None) -> RoutePairs:
    """(stretch, alternative) pairs of one demo (poses (T, 3), frames local to the demo): stretches of
    route_min_span_m..route_max_span_m between poses 0.5 m apart along the demo, against their straight
    shortcut and (route_mirrors) their mirror image across the chord, up to route_pairs_per_demo of
    each. An alternative must leave the stretch by more than T and pass `is_free`; both sides need at
    least half their K points in view of some frame (stretch points: an earlier frame, as anchors are
    seen)."""
    K, want = config.route_points, config.route_pairs_per_demo
    poses = np.asarray(poses, np.float64)
    s = arc_length(poses[:, :2])
    anchors = np.unique(np.searchsorted(s, np.arange(0.0, s[-1], 0.5)))
    i, j = np.triu_indices(len(anchors), 1)
    span = s[anchors[j]] - s[anchors[i]]
    keep = (span >= config.route_min_span_m) & (span <= config.route_max_span_m)
    candidates = rng.permutation(np.stack([anchors[i[keep]], anchors[j[keep]]], -1))[:20 * want]
    # The obstacle check sees every alternative with as many states (one compile), at most path_step_m apart.
    dense = int(np.ceil(config.route_max_span_m / config.path_step_m)) + 1
    kinds = ("shortcut", "mirror") if config.route_mirrors else ("shortcut",)
    found = {k: 0 for k in kinds}
    along, alternatives, lengths, far_shares = [], [], [], []
    for a, b in candidates:
        ends = poses[a, :2], poses[b, :2]
        for kind in kinds:
            if found[kind] == want:
                continue
            if kind == "shortcut":
                points, checked_states = _segment_states(*ends, K), _segment_states(*ends, dense)
            else:
                points = mirrored(_along_stretch(poses, s, a, b, K), *ends)
                checked_states = mirrored(_along_stretch(poses, s, a, b, dense), *ends)
            far = distance_to_path(points[:, :2], poses[a:b + 1, :2]) > config.separation_m
            if not far.any() or (is_free is not None and not is_free(checked_states)):
                continue
            along.append(a + np.searchsorted(s[a:b + 1] - s[a], np.linspace(0.0, s[b] - s[a], K)).clip(0, b - a))
            alternatives.append(points)
            lengths.append((s[b] - s[a], s[b] - s[a] if kind == "mirror" else np.linalg.norm(ends[1] - ends[0])))
            far_shares.append(far.mean())
            found[kind] += 1
        if all(n == want for n in found.values()):
            break
    if not along:
        return no_route_pairs(K, config.route_views)
    along, alternatives = np.stack(along), np.stack(alternatives)
    T, R = len(poses), len(along)
    earlier = np.arange(T)[None, :] < along.reshape(-1, 1)
    frame_d = _seeing_frames(camera, poses, poses[along].reshape(-1, 3), earlier, spec, config, rng)
    frame_c = _seeing_frames(camera, poses, alternatives.reshape(-1, 3), np.ones_like(earlier), spec, config, rng)
    frame = np.stack([frame_d.reshape(R, K, -1), frame_c.reshape(R, K, -1)], 1)
    ok = np.all(np.mean(frame[..., 0] >= 0, axis=2) >= 0.5, axis=1)  # half of each side's points in view
    return RoutePairs(np.stack([poses[along], alternatives], 1)[ok].astype(np.float32), frame[ok],
                      np.asarray(lengths, np.float32)[ok], np.asarray(far_shares, np.float32)[ok])


def _check_demo(demo, index: int) -> str:
    name = str(getattr(demo, "name", f"demo {index}"))
    where = str(getattr(demo, "path", name))
    timestamps, poses = np.asarray(demo.timestamps_s, np.float64), np.asarray(demo.odom_poses, np.float64)
    validate_poses(timestamps, poses, where)
    path = getattr(demo, "path", None)
    if path is not None:
        # Frames on disk are read lazily; count them now so a mismatch fails before training.
        pattern = demo.frame_pattern
        count = sum(1 for _ in (path / pattern).parent.glob("*" + pattern.rsplit("}", 1)[-1]))
        if count != len(timestamps):
            raise DemoFormatError(f"{path}: {count} frame files under {(path / pattern).parent.name}/ but "
                                  f"poses.npz holds {len(timestamps)} poses (they must match)")
    elif len(demo.frames_rgb) != len(timestamps):
        raise DemoFormatError(f"{where}: {len(demo.frames_rgb)} frames but {len(timestamps)} poses (they must match)")
    return name


def _resized(frames: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    if frames.shape[2:0:-1] == size:
        return frames
    return np.stack([cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames])


def build_dataset(demos: Sequence, spec: PatchSpec, config: TripletConfig, frame_scale: float = 1.0,
                  extra_paths: dict[str, Sequence[np.ndarray]] | None = None,
                  is_free: Callable[[np.ndarray], bool] | dict[str, Callable[[np.ndarray], bool]] | None = None
                  ) -> TripletDataset:
    """Mines every demo (`Demo` or `InMemoryDemo`) and gathers the frames the triplets use.

    is_free: one obstacle check for every demo, or {demo name: check} (each demo its own map;
    a demo without an entry has no check). A check gets states (M, 3) in the demo's odometry
    frame shifted to its start and says whether a path through them is free of obstacles.

    Poses are shifted so each demo starts at the origin (float32 stays precise in large maps).
    frame_scale resizes the frames (and the calibration) before patches are cut, to save memory.
    Raises VrlpapError for no demos, bad poses or frame counts, mixed image sizes, or when every
    demo is discarded (NoTripletsError, with each demo's reason).
    """
    from vrlpap_jax.camera import scaled_calibration

    if not demos:
        raise NoTripletsError("no demonstrations given (expected at least one demo directory)")
    rng = np.random.default_rng(config.seed)
    frames, frame_poses, frame_camera, frame_demo, calibrations, reports = [], [], [], [], [], []
    parts, route_parts = [], []
    offset = 0
    size = None
    for index, demo in enumerate(demos):
        name = _check_demo(demo, index)
        calibration = demo.calibration if frame_scale == 1.0 else scaled_calibration(demo.calibration, frame_scale)
        if size is None:
            size = (calibration.width, calibration.height)
        elif size != (calibration.width, calibration.height):
            raise DemoFormatError(f"{getattr(demo, 'path', name)}: images are {calibration.width}x{calibration.height} "
                                  f"after scaling, the first demo's are {size[0]}x{size[1]}; train on one image size")
        poses = np.asarray(demo.odom_poses, np.float64).copy()
        poses[:, :2] -= poses[0, :2]
        free = is_free.get(name) if isinstance(is_free, dict) else is_free
        camera = calibration.camera()
        mined, report = mine_demo(name, poses, camera, spec, config, rng, (extra_paths or {}).get(name, ()), free)
        if mined is None:
            reports.append(report)
            continue
        routes = mine_routes(poses, camera, spec, config, rng, free) if config.route_pairs_per_demo \
            else no_route_pairs()
        reports.append(dataclasses.replace(report, num_route_pairs=routes.size))
        route_frames = routes.frame[routes.frame >= 0]
        used = np.unique(np.concatenate([mined.t1, mined.t2, route_frames]))
        remap = np.full(len(poses) + 1, -1, np.int64)  # index -1 (no view) stays -1
        remap[used] = offset + np.arange(len(used))
        route_parts.append(routes._replace(frame=remap[routes.frame].astype(np.int32)))
        frames.append(_resized(np.asarray(demo.frames(used.tolist())), size))
        frame_poses.append(poses[used].astype(np.float32))
        cam_index = next((i for i, c in enumerate(calibrations) if _same_calibration(c, calibration)), None)
        if cam_index is None:
            calibrations.append(calibration)
            cam_index = len(calibrations) - 1
        frame_camera.append(np.full(len(used), cam_index, np.int32))
        frame_demo.append(np.full(len(used), len(parts), np.int32))
        parts.append(TripletSet(remap[mined.t1].astype(np.int32), remap[mined.t2].astype(np.int32),
                                mined.ground_pose, mined.dissimilar_pose))
        offset += len(used)
    if not parts:
        reasons = "; ".join(f"{r.name}: {r.reason}" for r in reports)
        raise NoTripletsError(f"no demo yielded triplets, all {len(reports)} were discarded ({reasons})")
    triplets = TripletSet(*(np.concatenate(f) for f in zip(*parts, strict=True)))
    routes = [r for r in route_parts if r.size]
    routes = RoutePairs(*(np.concatenate(f) for f in zip(*routes, strict=True))) if routes else no_route_pairs()
    return TripletDataset(np.concatenate(frames), np.concatenate(frame_poses), np.concatenate(frame_camera),
                          tuple(calibrations), triplets, tuple(reports), np.concatenate(frame_demo), routes)


def _same_calibration(a: Calibration, b: Calibration) -> bool:
    return (a.width, a.height) == (b.width, b.height) and np.allclose(a.K, b.K) and np.allclose(a.dist, b.dist) and (
        np.allclose(a.ground_homography(), b.ground_homography()))
