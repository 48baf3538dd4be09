"""Measured quality of a trained model. Evaluation only: these read ground truth (terrain labels,
hidden demonstrator costs) that training never sees.

- `knn_accuracy`: leave-one-out k-nearest-neighbour terrain-class accuracy of embeddings;
- `viewpoint_invariance`: mean distance of same-location pairs over mean distance of
  different-location pairs (lower is better; 1 means viewpoint changes look like new ground);
- `kendall_tau`: rank agreement (tau-b, ties handled) of learned and hidden per-class costs;
- `class_costs`: mean learned cost per class;
- `fine_tune_order`: what a fine-tune did to the known classes' order (kept, corrected, forgot) and
  how far it lifted the novel terrain;
- `hybrid_between`: share of patches straddling two classes whose cost lies between the costs of
  their parts (a cost that interpolates, rather than jumps, at terrain borders);
- plots: `plot_embedding` (2-D PCA scatter coloured by class), `plot_class_costs`.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sim.eval.figures import pyplot, save_figure


def pairwise_sq_distances(x: np.ndarray) -> np.ndarray:
    """(N, N) squared Euclidean distances of rows of x (N, k)."""
    sq = np.sum(x * x, axis=1)
    return np.maximum(sq[:, None] + sq[None, :] - 2.0 * x @ x.T, 0.0)


def knn_accuracy(embeddings: np.ndarray, labels: np.ndarray, k: int = 5) -> float:
    """Leave-one-out kNN accuracy: each point's class predicted by majority vote of its k nearest
    other points (ties go to the nearest neighbour's class)."""
    x = np.asarray(embeddings, np.float64)
    y = np.asarray(labels)
    d = pairwise_sq_distances(x)
    np.fill_diagonal(d, np.inf)
    nearest = np.argsort(d, axis=1, kind="stable")[:, :k]
    classes, inverse = np.unique(y, return_inverse=True)
    votes = np.zeros((len(y), len(classes)))
    np.add.at(votes, (np.repeat(np.arange(len(y)), k), inverse[nearest].ravel()), 1.0)
    best = votes.max(axis=1, keepdims=True)
    tied = votes == best
    first = inverse[nearest[:, 0]]
    # Majority; among tied classes prefer the nearest neighbour's, else the lowest class index.
    pred = np.where(tied[np.arange(len(y)), first], first, np.argmax(tied, axis=1))
    return float(np.mean(pred == inverse))


def viewpoint_invariance(phi_view1: np.ndarray, phi_view2: np.ndarray, seed: int = 0) -> float:
    """Ratio of mean |phi1_i - phi2_i| (same ground, two viewpoints) to mean |phi1_i - phi2_j|,
    j a random other location (j != i). Inputs (N, k), N >= 2."""
    a, b = np.asarray(phi_view1, np.float64), np.asarray(phi_view2, np.float64)
    rng = np.random.default_rng(seed)
    shift = rng.integers(1, len(a), len(a))
    other = (np.arange(len(a)) + shift) % len(a)
    same = np.linalg.norm(a - b, axis=1).mean()
    different = np.linalg.norm(a - b[other], axis=1).mean()
    return float(same / max(different, 1e-12))


def class_costs(costs: np.ndarray, labels: np.ndarray) -> dict[int, float]:
    """{class: mean cost} over the classes present."""
    costs, labels = np.asarray(costs, np.float64), np.asarray(labels)
    return {int(c): float(costs[labels == c].mean()) for c in np.unique(labels)}


FREQUENT_PATCHES = 100  # the "classes with >= 100 patches in the evaluation world"


def class_order(learned: dict, hidden: dict, patches: dict, min_patches: int = FREQUENT_PATCHES) -> dict:
    """Kendall tau between learned and hidden per-class costs ({class: value}) over every class and
    over the frequent ones (>= min_patches patches; nan below two)."""
    every = list(learned)
    big = [n for n in every if patches[n] >= min_patches]
    def tau(names):
        return kendall_tau([learned[n] for n in names], [hidden[n] for n in names]) if len(names) > 1 else float("nan")
    return {"kendall_tau": tau(every), "kendall_tau_frequent": tau(big), "frequent_classes": big}


def kendall_tau(x: Sequence[float], y: Sequence[float]) -> float:
    """Kendall's tau-b of two score lists (same length >= 2); nan when either is constant.

    tau_b = (C - D) / sqrt((n0 - n1) (n0 - n2)), n0 = n(n-1)/2 pairs, n1 / n2 tied pairs in x / y.
    """
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    i, j = np.triu_indices(len(x), 1)
    sx, sy = np.sign(x[i] - x[j]), np.sign(y[i] - y[j])
    n0 = len(i)
    n1, n2 = np.sum(sx == 0), np.sum(sy == 0)
    denom = np.sqrt(float(n0 - n1) * float(n0 - n2))
    return float(np.sum(sx * sy) / denom) if denom > 0 else float("nan")


SIDEWALKS = ("pavers", "concrete", "brick")


def order_changes(before: dict, after: dict, hidden: dict) -> dict[str, list[str]]:
    """The pairs of classes (keys of `before`, all in `after` and `hidden`; {class: cost}) that `after`
    orders otherwise than `before`, each written "cheaper < dearer" as `after` has it: {"toward":
    pairs `after` now orders as `hidden` does (corrected), "away": the others (forgotten)}."""
    changes = {"toward": [], "away": []}
    for a, b in itertools.combinations(before, 2):
        now = np.sign(after[a] - after[b])
        if now == np.sign(before[a] - before[b]):
            continue
        cheap, dear = (a, b) if after[a] < after[b] else (b, a)
        changes["toward" if now == np.sign(hidden[a] - hidden[b]) else "away"].append(f"{cheap} < {dear}")
    return changes


def fine_tune_order(before: dict, after: dict, hidden: dict, novel: str) -> dict:
    """A fine-tune's class costs on one world ({class: mean learned cost} before and after, the hidden
    costs): Kendall tau of the known classes (all but `novel`) after against before and against the
    hidden order before and after, the pairs it reordered (`order_changes`), and how much more the
    novel terrain costs after than the dearest sidewalk and than grass (the ways round it; nan where the
    probe saw no patch of them)."""
    known = [k for k in before if k != novel and k in after]
    def tau(x, y):
        return kendall_tau([x[k] for k in known], [y[k] for k in known]) if len(known) > 1 else float("nan")
    nan = float("nan")
    novel_cost = after.get(novel, nan)
    dearest_sidewalk = max((after[k] for k in SIDEWALKS if k in after), default=nan)
    return {"tau_known_vs_before": tau(after, before), "tau_known_vs_hidden_before": tau(before, hidden),
            "tau_known_vs_hidden_after": tau(after, hidden),
            "reordered": order_changes({k: before[k] for k in known}, after, hidden),
            "novel_above_sidewalks": bool(novel_cost > dearest_sidewalk),
            "novel_over_dearest_sidewalk": novel_cost - dearest_sidewalk,
            "novel_over_grass": novel_cost - after.get("grass", nan)}


def hybrid_between(hybrid_costs: np.ndarray, parts: np.ndarray, per_class: dict[int, float],
                   tolerance: float = 0.0) -> float:
    """Share of straddling patches (costs (N,), parts (N, 2) class ids) whose cost lies within
    [min, max] of their two classes' mean costs, widened by `tolerance` on both sides."""
    lo = np.array([min(per_class[int(a)], per_class[int(b)]) for a, b in parts])
    hi = np.array([max(per_class[int(a)], per_class[int(b)]) for a, b in parts])
    c = np.asarray(hybrid_costs, np.float64)
    return float(np.mean((c >= lo - tolerance) & (c <= hi + tolerance))) if len(c) else float("nan")


def pca_2d(x: np.ndarray) -> np.ndarray:
    """(N, 2) projection of rows of x (N, k) on their two principal axes."""
    centred = np.asarray(x, np.float64) - np.mean(x, axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    return centred @ vt[:2].T


def plot_embedding(embeddings: np.ndarray, labels: np.ndarray, path: str | os.PathLike,
                   class_names: Sequence[str] | None = None, title: str = "f_vis embedding (PCA)") -> Path:
    """Scatter of the 2-D PCA projection of the embeddings, coloured by terrain class (PNG)."""
    plt = pyplot()
    xy = pca_2d(embeddings)
    fig, ax = plt.subplots(figsize=(5, 4.5), dpi=120)
    for c in np.unique(labels):
        name = class_names[c] if class_names is not None and 0 <= c < len(class_names) else str(c)
        m = labels == c
        ax.scatter(xy[m, 0], xy[m, 1], s=8, alpha=0.7, label=name)
    ax.set_xlabel("PC 1")
    ax.set_ylabel("PC 2")
    ax.set_title(title)
    ax.legend(fontsize=8, markerscale=2)
    return save_figure(fig, path)


def plot_class_costs(learned: dict[int, float], hidden: dict[int, float] | None, path: str | os.PathLike,
                     class_names: Sequence[str] | None = None, title: str = "cost per terrain class") -> Path:
    """Bar chart of learned mean cost per class, with the hidden costs (rescaled to the learned
    range) as markers when given (PNG)."""
    plt = pyplot()
    classes = sorted(learned)
    names = [class_names[c] if class_names is not None else str(c) for c in classes]
    values = np.array([learned[c] for c in classes])
    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=120)
    ax.bar(names, values, color="tab:blue", label="learned J_c")
    if hidden is not None:
        h = np.array([hidden[c] for c in classes], float)
        span = np.ptp(h)
        scaled = values.min() + (h - h.min()) / span * np.ptp(values) if span > 0 else np.full_like(h, values.mean())
        ax.plot(names, scaled, "o", color="tab:red", label="hidden cost (rescaled)")
    ax.set_ylabel("cost")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return save_figure(fig, path)
