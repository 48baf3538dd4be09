"""What the learner is taught and what it learns: `vrlpap diagnose --out DIR`.

Evaluation only: this reads ground truth (terrain labels, hidden costs) that training never sees.
For the main job's training demos (the same worlds and seeds as `sim.eval.evaluation.run_evaluation`)
it measures

- teaching: per terrain class, the driven and avoided patches of the mined triplets (distinct
  ground locations and triplet shares) and the driven-vs-avoided pair matrix (which class the
  triplets say is cheaper than which);
- learning: in the campus evaluation world (`eval.world_seed`, never trained on), the
  separation of the classes in f_vis (leave-one-out kNN accuracy on a class-balanced sample,
  two-class kNN for the look-alike pairs, class-mean distances over the classes' spread), the
  learned per-class cost against the hidden one (Kendall tau over all classes and over the
  classes with >= `min_patches` patches) and whether every never-driven class is learned
  dearer than every driven one;
- what J_c learned on the training ground itself: its mean cost of the training triplets' own
  driven patches (anchors) and avoided patches (dissimilar), per class. A class whose driven
  and avoided views cost very differently was learned by place (this ground was driven, that
  ground avoided), not by kind of ground.

Variants (`--variant "NAME: field=value field=value"`) train on the same demos with other
settings, or simulate new demos when they change `sim.*` or `eval.*`, and are compared in one
table. Writes DIR/diagnosis.json, DIR/diagnosis.md and figures per variant.

Triplet classes: a triplet's ground and dissimilar poses are in its demo's shifted odometry
frame; they are mapped to the world with the rigid transform that best fits the demo's odometry
to its true poses (least squares), and looked up in the world's class map at their centre.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sim.eval.quality import FREQUENT_PATCHES, class_order, knn_accuracy, plot_class_costs, plot_embedding
from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.io.atomic import atomic_write_text

LOOK_ALIKE_PAIRS = (("brick", "mulch"), ("flowers", "grass"), ("concrete", "pavers"), ("dirt", "mulch"))


@dataclasses.dataclass(frozen=True)
class DiagnosisSettings:
    """How the embedding and costs are probed (not part of the project config: diagnosis only)."""

    min_patches: int = FREQUENT_PATCHES  # classes with at least this many probe patches count for "tau (>= N)"
    role_sample: int = 20_000  # training triplets whose own patches J_c scores (per-class driven / avoided cost)
    knn_k: int = 5  # neighbours of the kNN accuracy
    knn_per_class: int = 300  # class-balanced kNN sample: at most this many patches per class
    survey_spacing_m: float = 3.0  # probe poses on a lattice this coarse over the evaluation world
    survey_stride: int = 7  # every n-th lattice pose is rendered (the report's per-class costs use 7)
    seed: int = 0
    validation_world_seed: int = 4242  # a campus world neither trained nor evaluated on: settings are chosen here


# --------------------------------------------------------------------------- demos


def training_demos(config, progress=print):
    """The main job's training demos and their worlds {world seed: World} (as run_evaluation makes them)."""
    from sim.eval.evaluation import simulate_demos

    demos, worlds = [], {}
    for i, kind in enumerate(config.eval.train_worlds):
        progress(f"simulating {config.eval.train_demos} {kind} demos")
        d, w = simulate_demos(config, kind, config.eval.train_demos, config.seed * 10 + i)
        demos += d
        worlds.update(w)
    return demos, worlds


def rigid_fit(source_xy: np.ndarray, target_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Rotation R (2, 2) and translation t (2,) minimising sum |R s + t - q|^2 (Kabsch), and the RMS residual."""
    s, q = np.asarray(source_xy, np.float64), np.asarray(target_xy, np.float64)
    sc, qc = s.mean(0), q.mean(0)
    u, _, vt = np.linalg.svd((s - sc).T @ (q - qc))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rotation = vt.T @ np.diag([1.0, d]) @ u.T
    translation = qc - rotation @ sc
    residual = float(np.sqrt(np.mean(np.sum((s @ rotation.T + translation - q) ** 2, axis=1))))
    return rotation, translation, residual


@dataclasses.dataclass(frozen=True)
class TripletClasses:
    """Ground-truth classes of mined triplets: driven (ground) and avoided (dissimilar) class ids (N,)
    into `class_names`, their world positions (N, 2), and the odometry fit's worst RMS residual."""

    class_names: tuple[str, ...]
    driven: np.ndarray
    avoided: np.ndarray
    driven_xy: np.ndarray
    avoided_xy: np.ndarray
    demo: np.ndarray  # (N,) index into the demos given
    fit_residual_m: float


def demo_in_world(demo, worlds: dict):
    """(world, to_world, residual): the demo's world and the map from its start-shifted odometry
    frame (where mined poses live) to world metres, fitted to the true poses."""
    gt = demo.ground_truth()
    odom = np.asarray(demo.odom_poses, np.float64)
    rotation, translation, residual = rigid_fit(odom[:, :2] - odom[0, :2], gt["true_poses"][:, :2])
    return worlds[int(gt["world_seed"])], lambda xy: np.asarray(xy) @ rotation.T + translation, residual


def class_lookup(world, class_names: Sequence[str]):
    """xy (..., 2) world metres -> class ids into `class_names`."""
    from sim.world.worlds import terrain_at

    ids = np.asarray([class_names.index(n) for n in world.class_names])
    lookup = jax.jit(lambda xy: terrain_at(world, xy))
    return lambda xy: ids[np.asarray(lookup(jnp.asarray(xy, jnp.float32)))]


def triplet_classes(dataset, demos: Sequence, worlds: dict, class_names: Sequence[str]) -> TripletClasses:
    """Looks up the terrain class under every triplet's ground and dissimilar pose (see module doc)."""
    kept = [i for i, r in enumerate(dataset.reports) if r.kept]
    t = dataset.triplets
    demo_of = np.asarray(kept)[dataset.frame_demo[t.frame_a]]
    driven = np.zeros(t.size, np.int32)
    avoided = np.zeros(t.size, np.int32)
    driven_xy = np.zeros((t.size, 2))
    avoided_xy = np.zeros((t.size, 2))
    worst = 0.0
    for d in np.unique(demo_of):
        world, to_world, residual = demo_in_world(demos[d], worlds)
        worst = max(worst, residual)
        rows = np.flatnonzero(demo_of == d)
        gxy, axy = to_world(t.ground_pose[rows, :2]), to_world(t.dissimilar_pose[rows, :2])
        classes = class_lookup(world, class_names)
        driven[rows], avoided[rows] = classes(gxy), classes(axy)
        driven_xy[rows], avoided_xy[rows] = gxy, axy
    return TripletClasses(tuple(class_names), driven, avoided, driven_xy, avoided_xy, demo_of, worst)


def route_lessons(dataset, demos: Sequence, worlds: dict, class_names: Sequence[str]) -> dict:
    """What the mined route pairs teach, looked up in ground truth. A mirror is the alternative exactly
    as long as its stretch (a shortcut is shorter: it leaves the stretch). Per kind: how many pairs,
    and the share whose stretch is no dearer than its alternative under the hidden costs (the points'
    mean cost x length); per pair the class most of each side's points lie on, counted where the two
    differ: {"stretch<alternative": [shortcuts, mirrors]}."""
    from sim.world.worlds import cost_at

    r = dataset.routes
    kinds = {"shortcut": 0, "mirror": 1}
    count, right, lessons = np.zeros(2, int), np.zeros(2, int), {}
    if r.size:
        kept = np.asarray([i for i, rep in enumerate(dataset.reports) if rep.kept])
        first_view = r.frame[:, 0, :, 0].max(axis=1)  # every kept pair has views of its stretch
        demo_of = kept[dataset.frame_demo[first_view]]
        mirror = np.isclose(r.length[:, 0], r.length[:, 1], rtol=1e-5).astype(int)
        for d in np.unique(demo_of):
            world, to_world, _ = demo_in_world(demos[d], worlds)
            rows = np.flatnonzero(demo_of == d)
            xy = to_world(r.pose[rows, :, :, :2])  # (n, 2, K, 2)
            cost = np.asarray(jax.jit(lambda p, w=world: cost_at(w, p))(jnp.asarray(xy, jnp.float32)))
            integrated = cost.mean(-1) * r.length[rows]
            classes = class_lookup(world, class_names)(xy)
            for k, (row, sides) in enumerate(zip(rows, classes, strict=True)):
                kind = mirror[row]
                count[kind] += 1
                right[kind] += integrated[k, 0] <= integrated[k, 1] + 1e-6
                a, b = (class_names[int(np.bincount(side).argmax())] for side in sides)
                if a != b:
                    lessons.setdefault(f"{a}<{b}", [0, 0])[kind] += 1
    return {"pairs": {k: int(count[i]) for k, i in kinds.items()},
            "right_share": {k: float(right[i] / max(count[i], 1)) for k, i in kinds.items()},
            "lessons": dict(sorted(lessons.items(), key=lambda kv: -sum(kv[1])))}


def undriven_view_classes(dataset, demos: Sequence, worlds: dict, class_names: Sequence[str]) -> dict[str, int]:
    """How many of the never-driven views (`TripletDataset.undriven`, label-free) lie on each class."""
    from vrlpap_jax.triplets import TripletSet

    u = dataset.undriven
    if not u.size:
        return {}
    views = dataclasses.replace(dataset, triplets=TripletSet(u.frame, u.frame, u.pose, u.pose))
    classes, counts = np.unique(triplet_classes(views, demos, worlds, class_names).avoided, return_counts=True)
    return {class_names[c]: int(n) for c, n in zip(classes, counts, strict=True)}


def distinct_locations(xy: np.ndarray, classes: np.ndarray, num_classes: int, cell_m: float = 0.4) -> np.ndarray:
    """(C,) number of distinct patch-sized ground cells (cell_m) per class among the points (N, 2)."""
    cells = np.floor(np.asarray(xy) / cell_m).astype(np.int64)
    keys = np.unique(np.stack([cells[:, 0], cells[:, 1], classes], -1), axis=0)
    return np.bincount(keys[:, 2], minlength=num_classes)


def teaching_summary(tc: TripletClasses, demos: Sequence, class_names: Sequence[str]) -> dict:
    """Per-class driven / avoided counts, the pair matrix, and the demos' driving per class."""
    C = len(class_names)
    pairs = np.zeros((C, C), np.int64)
    np.add.at(pairs, (tc.driven, tc.avoided), 1)
    driven_s = np.zeros(C)
    for demo in demos:
        gt = demo.ground_truth()
        ids = np.asarray([class_names.index(str(n)) for n in gt["class_names"]])
        dt = np.diff(np.asarray(demo.timestamps_s), append=demo.timestamps_s[-1])
        np.add.at(driven_s, ids[gt["terrain"]], dt)
    n = max(tc.driven.size, 1)
    return {
        "class_names": list(class_names),
        "triplets": int(tc.driven.size),
        "driven_triplet_share": (np.bincount(tc.driven, minlength=C) / n).tolist(),
        "avoided_triplet_share": (np.bincount(tc.avoided, minlength=C) / n).tolist(),
        "driven_patches": distinct_locations(tc.driven_xy, tc.driven, C).tolist(),
        "avoided_patches": distinct_locations(tc.avoided_xy, tc.avoided, C).tolist(),
        "pair_matrix": pairs.tolist(),  # [driven class][avoided class] triplet counts
        "demo_driving_s": driven_s.tolist(),
        "odometry_fit_residual_m": tc.fit_residual_m,
    }


def class_role_means(costs: np.ndarray, driven: np.ndarray, avoided: np.ndarray, num_classes: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(C,) mean cost of the driven patches (anchor column of costs (N, 3)) and (C,) of the avoided ones
    (dissimilar column), by the class of each; NaN where a class has none."""
    def mean_by(values, classes):
        total = np.bincount(classes, values, minlength=num_classes)
        count = np.bincount(classes, minlength=num_classes)
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)

    return mean_by(costs[:, 0], driven), mean_by(costs[:, 2], avoided)


def training_role_costs(run, dataset, tc: TripletClasses, settings: DiagnosisSettings) -> dict:
    """J_c of a sample of the training triplets' own patches: {"driven": [C], "avoided": [C]} class means."""
    from vrlpap_jax.training import cut_batch, device_data, make_mesh

    data = device_data(dataset, make_mesh(jax.devices()[:1]))
    rng = np.random.default_rng(settings.seed)
    rows = np.sort(rng.choice(tc.driven.size, min(settings.role_sample, tc.driven.size), replace=False))

    @jax.jit
    def costs(params, data, index):  # data as an argument, not a closure: the frames stay out of the program
        patches, _ = cut_batch(data, index, run.patch)
        return run.cost(params, patches.reshape(-1, *patches.shape[2:])).reshape(-1, 3)

    c = np.concatenate([np.asarray(costs(run.params, data, jnp.asarray(rows[i:i + 1024], jnp.int32)))
                        for i in range(0, rows.size, 1024)])
    driven, avoided = class_role_means(c, tc.driven[rows], tc.avoided[rows], len(tc.class_names))
    return {"driven": driven.tolist(), "avoided": avoided.tolist(), "triplets": int(rows.size)}


# --------------------------------------------------------------------------- the learned model


def probe_patches(config, world, settings: DiagnosisSettings):
    """Pure-class patches (N, S, S, 3) and class ids (N,) of world seen from survey poses."""
    from sim.eval.baselines import labelled_tiles
    from sim.eval.report import survey_poses
    from sim.world.render import base_from_camera_of, camera_rays, render_rays
    from vrlpap_jax.calibration import calibration_from_config

    calibration = calibration_from_config(config.camera)
    camera = calibration.camera()
    rays = camera_rays(camera, jnp.asarray(base_from_camera_of(calibration)))
    render = jax.jit(lambda p: render_rays(rays, world, p))
    poses = survey_poses(world, settings.survey_spacing_m)[::settings.survey_stride]
    frames = np.stack([np.asarray(render(jnp.asarray(p))) for p in poses])
    return labelled_tiles(camera, frames, poses, world, config.tiles.centres(), config.tiles.patch)


def balanced_sample(labels: np.ndarray, per_class: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of at most per_class items of each label, drawn without replacement."""
    out = [rng.choice(np.flatnonzero(labels == c), min(per_class, int(np.sum(labels == c))), replace=False)
           for c in np.unique(labels)]
    return np.sort(np.concatenate(out))


def class_mean_distances(phi: np.ndarray, labels: np.ndarray, classes: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """(C, C) distances between class means and (C,) spreads (mean distance of a class's points to its mean)."""
    means = np.stack([phi[labels == c].mean(0) for c in classes])
    spreads = np.array([np.linalg.norm(phi[labels == c] - m, axis=1).mean() for c, m in zip(classes, means,
                                                                                            strict=True)])
    return np.linalg.norm(means[:, None] - means[None], axis=-1), spreads


def learning_summary(run, patches: np.ndarray, labels: np.ndarray, world, driven_classes: set[str],
                     settings: DiagnosisSettings) -> dict:
    """Embedding separation and learned-vs-hidden cost of a trained run on probe patches."""
    phi = np.concatenate([np.asarray(jax.jit(run.embed)(run.params, jnp.asarray(patches[i:i + 2048])))
                          for i in range(0, len(patches), 2048)])
    cost = np.concatenate([np.asarray(jax.jit(run.cost)(run.params, jnp.asarray(patches[i:i + 2048])))
                           for i in range(0, len(patches), 2048)])
    names = world.class_names
    present = [int(c) for c in np.unique(labels)]
    rng = np.random.default_rng(settings.seed)
    sample = balanced_sample(labels, settings.knn_per_class, rng)
    out = {"classes": [names[c] for c in present],
           "patches": {names[c]: int(np.sum(labels == c)) for c in present},
           "learned_cost": {names[c]: float(cost[labels == c].mean()) for c in present},
           "hidden_cost": {names[c]: float(np.asarray(world.class_costs)[c]) for c in present},
           "knn_accuracy_balanced": knn_accuracy(phi[sample], labels[sample], settings.knn_k)}
    pair_acc = {}
    for a, b in LOOK_ALIKE_PAIRS:
        if a in names and b in names and names.index(a) in present and names.index(b) in present:
            m = np.isin(labels[sample], [names.index(a), names.index(b)])
            pair_acc[f"{a}/{b}"] = knn_accuracy(phi[sample][m], labels[sample][m], settings.knn_k)
    out["knn_accuracy_pairs"] = pair_acc
    dist, spread = class_mean_distances(phi, labels, present)
    out["class_mean_distance"] = dist.tolist()
    out["class_spread"] = spread.tolist()
    learned = out["learned_cost"]
    out.update(class_order(learned, out["hidden_cost"], out["patches"], settings.min_patches))
    every = list(learned)
    never = [n for n in every if n not in driven_classes]
    driven = [n for n in every if n in driven_classes]
    out["never_driven"] = never
    out["never_driven_dearer"] = bool(never and driven and min(learned[n] for n in never) >
                                      max(learned[n] for n in driven))
    out["_phi"], out["_labels"] = phi, labels  # for the plots; dropped before JSON
    return out


# --------------------------------------------------------------------------- plots


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> str:
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)
    _pyplot().close(fig)
    return path.name


def plot_counts(path: Path, teaching: dict) -> str:
    plt = _pyplot()
    names = teaching["class_names"]
    x = np.arange(len(names))
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    axes[0].bar(x - 0.2, teaching["driven_patches"], 0.4, label="driven", color="tab:green")
    axes[0].bar(x + 0.2, teaching["avoided_patches"], 0.4, label="avoided", color="tab:red")
    axes[0].set_ylabel("distinct 0.4 m ground cells")
    axes[0].set_title("patches in mined triplets")
    axes[1].bar(x - 0.2, teaching["driven_triplet_share"], 0.4, label="driven", color="tab:green")
    axes[1].bar(x + 0.2, teaching["avoided_triplet_share"], 0.4, label="avoided", color="tab:red")
    axes[1].set_ylabel("share of triplets")
    axes[1].set_title(f"{teaching['triplets']:,} triplets")
    for ax in axes:
        ax.set_xticks(x, names, rotation=30)
        ax.legend(fontsize=8)
    return _save(fig, path)


def plot_matrix(path: Path, matrix: np.ndarray, row_names, col_names, title: str, xlabel: str, ylabel: str,
                fmt: str = "{:.1%}") -> str:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(0.75 * len(col_names) + 2.5, 0.6 * len(row_names) + 1.8))
    ax.imshow(matrix, cmap="viridis")
    for i in range(len(row_names)):
        for j in range(len(col_names)):
            v = matrix[i, j]
            if np.isfinite(v) and v != 0:
                ax.text(j, i, fmt.format(v), ha="center", va="center", fontsize=7,
                        color="white" if v < 0.6 * np.nanmax(matrix) else "black")
    ax.set_xticks(range(len(col_names)), col_names, rotation=30)
    ax.set_yticks(range(len(row_names)), row_names)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    return _save(fig, path)


def write_figures(out: Path, teaching: dict, learning: dict, world) -> dict:
    names = teaching["class_names"]
    pairs = np.asarray(teaching["pair_matrix"], float)
    figs = {"counts": plot_counts(out / "counts.png", teaching),
            "pairs": plot_matrix(out / "pairs.png", pairs / max(pairs.sum(), 1), names, names,
                                 "mined triplets: driven class vs avoided class", "avoided (dissimilar)",
                                 "driven (anchor / similar)")}
    present = learning["classes"]
    dist = np.asarray(learning["class_mean_distance"])
    spread = np.asarray(learning["class_spread"])
    ratio = dist / (0.5 * (spread[:, None] + spread[None]))
    figs["separation"] = plot_matrix(out / "separation.png", ratio, present, present,
                                     "class-mean distance / mean spread (evaluation world)", "", "", "{:.1f}")
    phi, labels = learning["_phi"], learning["_labels"]
    sample = balanced_sample(labels, 200, np.random.default_rng(0))
    plot_embedding(phi[sample], labels[sample], out / "embedding.png", world.class_names,
                   f"f_vis, evaluation world (kNN {learning['knn_accuracy_balanced']:.2f})")
    figs["embedding"] = "embedding.png"
    ids = {n: i for i, n in enumerate(present)}
    plot_class_costs({ids[n]: learning["learned_cost"][n] for n in present},
                     {ids[n]: learning["hidden_cost"][n] for n in present}, out / "class_costs.png", present,
                     f"learned vs hidden: tau {learning['kendall_tau']:.2f}, "
                     f"{len(learning['frequent_classes'])} frequent classes {learning['kendall_tau_frequent']:.2f}")
    figs["class_costs"] = "class_costs.png"
    return figs


# --------------------------------------------------------------------------- the command


def parse_variant(text: str) -> tuple[str, list[str]]:
    """"NAME: a.b=1 c.d=2" -> ("NAME", ["a.b=1", "c.d=2"]); raises VrlpapError on a bad form."""
    name, sep, rest = text.partition(":")
    if not sep or not name.strip() or any(c in name for c in " /\\"):
        raise VrlpapError(f"--variant {text!r}: expected 'NAME: field=value ...' (NAME without spaces or slashes)")
    overrides = rest.split()
    if any("=" not in o for o in overrides):
        raise VrlpapError(f"--variant {text!r}: every override must be field.path=value")
    return name.strip(), overrides


def _demo_key(config) -> str:
    return json.dumps([dataclasses.asdict(config.sim), dataclasses.asdict(config.eval), config.seed,
                       dataclasses.asdict(config.camera)], default=str, sort_keys=True)


def diagnose_variant(config, demos, worlds, out: Path, settings: DiagnosisSettings, probe, progress=print) -> dict:
    """Mines, trains and measures one variant into `out`; returns its summary."""
    from sim.demos.obstacle_checks import demo_obstacle_checks
    from vrlpap_jax.inference import load_run
    from vrlpap_jax.training import UNDRIVEN_VIEWS_FILE, train, training_dataset
    from vrlpap_jax.triplets import UndrivenViews

    out.mkdir(parents=True, exist_ok=True)
    class_names = tuple(dict.fromkeys(n for w in worlds.values() for n in w.class_names))
    t0 = time.time()
    is_free = demo_obstacle_checks(demos, worlds)
    dataset = training_dataset(config, demos, is_free)
    tc = triplet_classes(dataset, demos, worlds, class_names)
    teaching = teaching_summary(tc, demos, class_names)
    teaching["demos_kept"] = int(sum(r.kept for r in dataset.reports))
    teaching["demos"] = len(dataset.reports)
    teaching["discarded"] = {r.name: r.reason for r in dataset.reports if not r.kept}
    teaching["undriven_views"] = undriven_view_classes(dataset, demos, worlds, class_names)
    teaching["route_lessons"] = route_lessons(dataset, demos, worlds, class_names)
    progress(f"{out.name}: {tc.driven.size:,} triplets from {teaching['demos_kept']}/{len(demos)} demos; training")
    t1 = time.time()
    run_dir = out / "run"
    train(config, demos, run_dir, is_free=is_free, dataset=dataset)
    t2 = time.time()
    if (run_dir / UNDRIVEN_VIEWS_FILE).exists():  # the "embedding" rule chose them while training
        with np.load(run_dir / UNDRIVEN_VIEWS_FILE) as v:
            views = UndrivenViews(v["frame"], v["pose"])
        teaching["undriven_views"] = undriven_view_classes(dataclasses.replace(dataset, undriven=views), demos,
                                                           worlds, class_names)
    run = load_run(run_dir)
    driven_names = {class_names[c] for c in np.flatnonzero(np.asarray(teaching["demo_driving_s"]) > 0)}
    world, patches, labels = probe["evaluation"]
    learning = learning_summary(run, patches, labels, world, driven_names, settings)
    figs = write_figures(out, teaching, learning, world)
    learning = {k: v for k, v in learning.items() if not k.startswith("_")}
    validation = learning_summary(run, *probe["validation"][1:], probe["validation"][0], driven_names, settings)
    validation = {k: v for k, v in validation.items() if not k.startswith("_")}
    learning["training_costs"] = training_role_costs(run, dataset, tc, settings)
    summary = {"teaching": teaching, "learning": learning, "validation": validation, "figures": figs,
               "timings_s": {"mining": t1 - t0, "training": t2 - t1, "probe": time.time() - t2},
               "driving_s": float(sum(d.duration_s for d in demos))}
    atomic_write_text(out / "diagnosis.json", json.dumps(summary, indent=2, default=_json))
    return summary


def validation_world(config, kind: str, seed: int):
    """A world of `kind` like the evaluation's but with seed `seed` and a texture sample neither the
    training nor the evaluation worlds use: settings are chosen here."""
    from sim.eval.evaluation import eval_world_options
    from sim.world.worlds import make_world

    opts = eval_world_options(config, kind)
    return make_world(kind, seed, **{**opts, "texture_seed": opts["texture_seed"] + 2 if opts["texture_seed"] else 0})


def run_diagnosis(config, out_dir: str | os.PathLike, variants: Sequence[tuple[str, list[str]]] = (),
                  settings: DiagnosisSettings = DiagnosisSettings(), progress=print) -> dict:
    """The baseline (config as given) and every variant; writes DIR/diagnosis.json and DIR/diagnosis.md."""
    from sim.eval.evaluation import eval_world_options
    from sim.world.worlds import make_world
    from vrlpap_jax.config import apply_overrides, save_config

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_config(config, out / "config.json")
    def probe_worlds(cfg):
        return {"evaluation": make_world("campus", cfg.eval.world_seed, **eval_world_options(cfg, "campus")),
                "validation": validation_world(cfg, "campus", settings.validation_world_seed)}

    cache: dict[str, tuple] = {}
    results = {}
    for name, overrides in [("baseline", []), *variants]:
        cfg = apply_overrides(config, overrides)
        key = _demo_key(cfg)
        if key not in cache:
            cache[key] = training_demos(cfg, progress)
        probe_key = json.dumps(["probe", dataclasses.asdict(cfg.camera), dataclasses.asdict(cfg.tiles),
                                eval_world_options(cfg, "campus")], default=str)
        if probe_key not in cache:
            progress("rendering probe patches in the evaluation and validation worlds")
            cache[probe_key] = {k: (w, *probe_patches(cfg, w, settings)) for k, w in probe_worlds(cfg).items()}
        demos, worlds = cache[key]
        results[name] = diagnose_variant(cfg, demos, worlds, out / name, settings, cache[probe_key], progress)
        results[name]["overrides"] = overrides
        atomic_write_text(out / "diagnosis.json", json.dumps(results, indent=2, default=_json))
        atomic_write_text(out / "diagnosis.md", summary_markdown(results))
    return results


def summary_markdown(results: dict) -> str:
    lines = ["# Diagnosis\n",
             "Validation world (campus seed held out from training and evaluation: settings are chosen on it) "
             "and evaluation world (campus, eval.world_seed: reported only).\n",
             "| variant | demos kept | triplets | driving s | world | kNN (balanced) | "
             + " | ".join(f"kNN {a}/{b}" for a, b in LOOK_ALIKE_PAIRS[:2])
             + " | tau (all) | tau (frequent) | never-driven dearer | train s |",
             "|---" * (10 + 2) + "|"]
    for name, r in results.items():
        t = r["teaching"]
        for world_name in ("validation", "learning"):
            lr = r[world_name]
            pairs = [lr["knn_accuracy_pairs"].get(f"{a}/{b}", float("nan")) for a, b in LOOK_ALIKE_PAIRS[:2]]
            lines.append(f"| {name} | {t['demos_kept']}/{t['demos']} | {t['triplets']:,} | {r['driving_s']:.0f} | "
                         f"{'validation' if world_name == 'validation' else 'evaluation'} | "
                         f"{lr['knn_accuracy_balanced']:.2f} | " + " | ".join(f"{p:.2f}" for p in pairs)
                         + f" | {lr['kendall_tau']:.2f} | {lr['kendall_tau_frequent']:.2f} | "
                         f"{lr['never_driven_dearer']} | {r['timings_s']['training']:.0f} |")
    for name, r in results.items():
        t, lr = r["teaching"], r["learning"]
        lines += ["", f"## {name}", "", f"Overrides: `{' '.join(r['overrides']) or '(none)'}`", ""]
        if t.get("undriven_views"):
            lines += ["Never-driven views (label-free clusters) by class: "
                      + ", ".join(f"{k} {v}" for k, v in t["undriven_views"].items()), ""]
        routes = t.get("route_lessons")
        if routes and sum(routes["pairs"].values()):
            lines += [f"Route pairs: {routes['pairs']['shortcut']:,} against a shortcut "
                      f"({routes['right_share']['shortcut']:.1%} with the stretch no dearer under the hidden costs), "
                      f"{routes['pairs']['mirror']:,} against a mirror ({routes['right_share']['mirror']:.1%}). "
                      "Lessons (the class most of each side lies on, where they differ: shortcuts / mirrors): "
                      + ", ".join(f"{k} {a} / {b}" for k, (a, b) in list(routes["lessons"].items())[:12]), ""]
        role = lr["training_costs"]
        lines += ["| class | driven patches | avoided patches | driven triplets | avoided triplets | demo driving s "
                  "| J_c of its driven training patches | J_c of its avoided training patches |",
                  "|---|---|---|---|---|---|---|---|"]
        for i, n in enumerate(t["class_names"]):
            lines.append(f"| {n} | {t['driven_patches'][i]} | {t['avoided_patches'][i]} | "
                         f"{t['driven_triplet_share'][i]:.1%} | {t['avoided_triplet_share'][i]:.1%} | "
                         f"{t['demo_driving_s'][i]:.0f} | {role['driven'][i]:.3f} | {role['avoided'][i]:.3f} |")
        va = r["validation"]
        lines += ["", "| class | hidden cost | evaluation patches | learned J_c | validation patches | learned J_c |",
                  "|---|---|---|---|---|---|"]
        hidden = {**lr["hidden_cost"], **va["hidden_cost"]}
        nan = float("nan")
        for n in sorted(hidden, key=hidden.get):
            lines.append(f"| {n} | {hidden[n]:.2f} | {lr['patches'].get(n, 0)} | {lr['learned_cost'].get(n, nan):.3f}"
                         f" | {va['patches'].get(n, 0)} | {va['learned_cost'].get(n, nan):.3f} |")
        lines += ["", " ".join(f"![{k}]({name}/{v})" for k, v in r["figures"].items())]
    return "\n".join(lines) + "\n"


def _json(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)
