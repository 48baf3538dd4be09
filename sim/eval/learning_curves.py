"""Learning curves: tau and the Table-1 metrics against demonstration time, camera scale and model width.

    vrlpap curves --out DIR --axis minutes [--points 5,10,20,40] [--config full] [--tau-only]

Each point is the main job (`sim.eval.evaluation.run_evaluation`) with the axis' overrides on top of
the config, in DIR/<axis>_<point>/; `--tau-only` runs the diagnosis instead (`sim.eval.diagnosis`:
demos, training, per-class costs and class separation, no closed loop), which is much cheaper.
Writes DIR/curves.json and DIR/curves_<axis>.png (tau over the frequent classes, and VRL-PAP's
mean off-path seconds and Hausdorff distance over the four campus trajectories, per point).

Axes (the point's overrides):
- minutes: eval.train_demos per training world kind = round(minutes * 60 / (kinds * demo_s)),
  with demo_s = `DEMO_S_PER_EPISODE_S` x sim.episode_s, the mean demo length measured on the
  default config (338 s of driving from 16 demos of <= 40 s); the measured driving time is
  what the curve's x axis shows;
- camera: camera.image_scale, with the patch keeping 0.4 m of ground at about the camera's
  ground resolution (size_px = 16 at 0.25 up to 40 at 1.0);
- width: model.conv_features (8, 16) x k and dense_features (64, 64) x k for k = point.
The full-size curves are meant for a GPU (`--config full`); on the 2-core CPU only the smallest
points fit (README's platform notes).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.io.atomic import atomic_write_text

AXES = ("minutes", "camera", "width")
DEFAULT_POINTS = {"minutes": (5.0, 10.0, 20.0, 40.0), "camera": (0.25, 0.5, 1.0), "width": (1.0, 2.0, 4.0)}
DEMO_S_PER_EPISODE_S = 338.0 / (16 * 40.0)  # measured: mean demo length / episode limit (default config)


def point_overrides(config, axis: str, point: float) -> list[str]:
    """The --set overrides of one point on an axis (module docstring)."""
    if axis == "minutes":
        kinds = len(config.eval.train_worlds)
        demos = max(1, round(point * 60.0 / (kinds * DEMO_S_PER_EPISODE_S * config.sim.episode_s)))
        return [f"eval.train_demos={demos}"]
    if axis == "camera":
        if not 0.05 <= point <= 1.0:
            raise VrlpapError(f"--points {point}: a camera scale must be in [0.05, 1]")
        size = int(np.clip(round(64 * point), 16, 40))
        return [f"camera.image_scale={point}", f"tiles.patch.size_px={size}",
                f"tiles.patch.resolution_m={0.4 / size:.5f}"]
    if axis == "width":
        if point <= 0:
            raise VrlpapError(f"--points {point}: a width factor must be > 0")
        conv = [max(1, round(c * point)) for c in (8, 16)]
        dense = [max(1, round(d * point)) for d in (64, 64)]
        return [f"model.conv_features={conv}", f"model.dense_features={dense}"]
    raise VrlpapError(f"--axis {axis!r}: expected one of {', '.join(AXES)}")


def point_metrics(results: dict) -> dict:
    """tau and VRL-PAP's Table-1 means of one main-job results.json (or a diagnosis summary)."""
    if "table" in results:
        rows = [r for r in results["table"] if r["planner"] == "vrlpap"]
        geometric = {r["trajectory"]: r for r in results["table"] if r["planner"] == "annotated_geometric"}
        cc = results.get("class_costs", {})
        return {"driving_s": results["training"]["driving_s"], "kendall_tau": cc.get("kendall_tau", float("nan")),
                "off_path_s": float(np.mean([r["off_path_s"] for r in rows])),
                "hausdorff_m": float(np.mean([r["hausdorff_m"] for r in rows])),
                "hausdorff_ratio": float(np.mean([r["hausdorff_m"] / geometric[r["trajectory"]]["hausdorff_m"]
                                                  for r in rows])),
                "interventions": float(np.sum([r["interventions"] for r in rows]))}
    lr = results["learning"]
    return {"driving_s": results["driving_s"], "kendall_tau": lr["kendall_tau"],
            "kendall_tau_frequent": lr["kendall_tau_frequent"], "knn_accuracy": lr["knn_accuracy_balanced"],
            "validation_tau_frequent": results["validation"]["kendall_tau_frequent"]}


def run_curves(config, out_dir: str | os.PathLike, axis: str, points: Sequence[float], tau_only: bool = False,
               progress=print) -> dict:
    """Every point of one axis (see the module docstring); returns {point: metrics}."""
    from sim.eval.diagnosis import run_diagnosis
    from sim.eval.evaluation import run_evaluation
    from vrlpap_jax.config import apply_overrides

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    curves_path = out / "curves.json"
    curves = json.loads(curves_path.read_text()) if curves_path.exists() else {}
    curve = curves.setdefault(axis, {})
    for point in points:
        overrides = point_overrides(config, axis, point)
        progress(f"{axis} = {point:g}: {' '.join(overrides)}")
        cfg = apply_overrides(config, overrides)
        where = out / f"{axis}_{point:g}"
        if tau_only:
            metrics = point_metrics(run_diagnosis(cfg, where)["baseline"])
        else:
            metrics = point_metrics(run_evaluation(cfg, where))
        curve[f"{point:g}"] = {"overrides": overrides, **metrics}
        atomic_write_text(curves_path, json.dumps(curves, indent=2))
    plot_curve(out / f"curves_{axis}.png", axis, curve)
    return curve


def plot_curve(path: Path, axis: str, curve: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = sorted(curve, key=float)
    x = [curve[k]["driving_s"] / 60.0 for k in keys] if axis == "minutes" else [float(k) for k in keys]
    panels = [k for k in ("kendall_tau", "kendall_tau_frequent", "validation_tau_frequent", "knn_accuracy",
                          "off_path_s", "hausdorff_ratio", "interventions") if k in curve[keys[0]]]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.0), squeeze=False)
    for ax, name in zip(axes[0], panels, strict=True):
        ax.plot(x, [curve[k][name] for k in keys], "o-")
        ax.set_title(name.replace("_", " "))
        ax.set_xlabel({"minutes": "minutes of demonstration", "camera": "camera scale",
                       "width": "model width factor"}[axis])
        ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)
    plt.close(fig)
    return path


def parse_points(text: str | None, axis: str) -> tuple[float, ...]:
    if text is None:
        return DEFAULT_POINTS[axis]
    try:
        points = tuple(float(p) for p in text.split(",") if p.strip())
    except ValueError as e:
        raise VrlpapError(f"--points {text!r}: expected comma-separated numbers, e.g. 5,10,20,40") from e
    if not points:
        raise VrlpapError("--points: expected at least one number")
    return points
