"""The evaluation report: report.md with the Table-1-style table and the other experiments, and
figures (trajectories over the terrain map, learned cost maps, CDF plots, per-class costs)."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sim.demos.demonstrator import MIN_ACROSS_M
from sim.eval.baselines import labelled_tiles
from sim.eval.figures import pyplot, save_figure
from sim.eval.metrics import lift_points
from sim.eval.protocol import choices, planner_setup, protocol_changes, sensor_line
from sim.eval.quality import FREQUENT_PATCHES, class_order, fine_tune_order, plot_class_costs
from sim.world.render import base_from_camera_of, camera_rays, render_rays
from sim.world.worlds import NOVEL_CLASS, World, cost_at, world_bounds, world_image
from vrlpap_jax.geometry import base_to_world
from vrlpap_jax.io.atomic import atomic_write_text
from vrlpap_jax.projection import tile_frame

COLOURS = {"vrlpap": "#e41a1c", "segmentation": "#377eb8", "annotated_geometric": "#4daf4a",
           "pure_geometric": "#984ea3", "initial": "#ff7f00", "augmented": "#e41a1c", "reference": "white"}


def _save(fig, path: Path) -> str:
    return save_figure(fig, path).name


def drawable(trajectory: np.ndarray, max_step_m: float = 1.0) -> np.ndarray:
    """The trajectory with NaN rows where the operator carried the robot (a jump, not driving),
    so plots break the line there instead of drawing the carry as a path."""
    trajectory = np.asarray(trajectory, float)
    jumps = np.flatnonzero(np.linalg.norm(np.diff(trajectory, axis=0), axis=1) > max_step_m) + 1
    return np.insert(trajectory, jumps, np.nan, axis=0)


def drawable_run(run: dict) -> np.ndarray:
    """A run's trajectory for plotting: its driven pieces joined by NaN rows where it has them
    (`episode_summary`), else `drawable` on the trajectory."""
    if "pieces" not in run:
        return drawable(run["trajectory"])
    gap = np.full((1, 2), np.nan)
    return np.concatenate([x for piece in run["pieces"] for x in (piece, gap)][:-1])


def _map_axes(ax, world: World):
    x0, y0, x1, y1 = world_bounds(world)
    ax.imshow(world_image(world, px_per_m=6.0), extent=(x0, x1, y0, y1))
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_xticks([])
    ax.set_yticks([])


def plot_trajectories(path: Path, world: World, tasks, runs: dict, title: str) -> str:
    """One panel per task: the reference (white, dashed) and every planner's first trial, a cross
    where the operator stepped in."""
    plt = pyplot()
    n = len(tasks)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4.4), squeeze=False)
    for i, (ax, task) in enumerate(zip(axes[0], tasks, strict=True)):
        _map_axes(ax, world)
        ax.plot(*task.reference.T, "--", color="white", lw=2, label="reference (demonstrator)")
        for name, results in runs.items():
            traj = drawable_run(results[i][0])
            ax.plot(*traj.T, color=COLOURS.get(name, "k"), lw=1.6, label=name)
        ax.plot(*task.start[:2], "o", color="white", ms=6)
        ax.plot(*task.goals.T, "*", color="yellow", ms=12, mec="k")
        for name, results in runs.items():  # after the stars, so no cross hides under one
            ax.plot(*lift_points(results[i][0]).T, "x", color=COLOURS.get(name, "k"), ms=10, mew=2.5)
        ax.set_title(f"{title} {i + 1}")
    axes[0][0].legend(loc="best", fontsize=7, framealpha=0.8)  # where it hides the fewest lines
    return _save(fig, path)


def learned_cost_map(world: World, camera, base_from_camera, tiles, cost_fn, params, poses: np.ndarray,
                     cell_m: float = 0.4) -> np.ndarray:
    """(rows, cols) mean learned cost of the patches seen from `poses`, NaN where never seen."""
    rays = camera_rays(camera, jnp.asarray(base_from_camera))
    x0, y0, x1, y1 = world_bounds(world)
    rows, cols = int(np.ceil((y1 - y0) / cell_m)), int(np.ceil((x1 - x0) / cell_m))

    @jax.jit
    def one(pose):
        frame = render_rays(rays, world, pose)
        t = tile_frame(camera, frame, tiles)
        return cost_fn(params, t.patches), base_to_world(pose, t.centres_m), t.validity >= tiles.patch.min_validity

    total, count = np.zeros((rows, cols)), np.zeros((rows, cols))
    for pose in poses:
        c, xy, ok = (np.asarray(a) for a in one(jnp.asarray(pose, jnp.float32)))
        col = ((xy[ok, 0] - x0) / cell_m).astype(int)
        row = ((xy[ok, 1] - y0) / cell_m).astype(int)
        inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
        np.add.at(total, (row[inside], col[inside]), c[ok][inside])
        np.add.at(count, (row[inside], col[inside]), 1)
    with np.errstate(invalid="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def survey_poses(world: World, spacing_m: float = 2.0) -> np.ndarray:
    """Poses on a lattice over the world, four headings each: the robot looking everywhere."""
    x0, y0, x1, y1 = world_bounds(world)
    xs = np.arange(x0 + 1.0, x1 - 1.0, spacing_m)
    ys = np.arange(y0 + 1.0, y1 - 1.0, spacing_m)
    X, Y, H = np.meshgrid(xs, ys, np.arange(4) * np.pi / 2, indexing="ij")
    return np.stack([X.ravel(), Y.ravel(), H.ravel()], -1).astype(np.float32)


def plot_cost_maps(path: Path, world: World, learned: np.ndarray, title: str) -> str:
    plt = pyplot()
    x0, y0, x1, y1 = world_bounds(world)
    rows, cols = world.shape
    xs = x0 + (np.arange(cols) + 0.5) * world.cell_m
    ys = y0 + (np.arange(rows) + 0.5) * world.cell_m
    X, Y = np.meshgrid(xs[::4], ys[::4])
    hidden = np.asarray(cost_at(world, jnp.asarray(np.stack([X, Y], -1), jnp.float32)))
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.6))
    _map_axes(axes[0], world)
    axes[0].set_title("terrain")
    im = axes[1].imshow(np.log10(hidden + 0.05), origin="lower", extent=(x0, x1, y0, y1), cmap="magma")
    axes[1].set_title("hidden cost (log10), the demonstrator's")
    fig.colorbar(im, ax=axes[1], fraction=0.046)
    im = axes[2].imshow(learned, origin="lower", extent=(x0, x1, y0, y1), cmap="magma")
    axes[2].set_title(f"learned J_c ({title})")
    fig.colorbar(im, ax=axes[2], fraction=0.046)
    for ax in axes[1:]:
        ax.set_xticks([])
        ax.set_yticks([])
    return _save(fig, path)


def labelled_survey(world: World, camera, base_from_camera, tiles, poses: np.ndarray):
    """Pure-class patches (N, S, S, 3) and class ids (N,) of the frames rendered at `poses`."""
    rays = camera_rays(camera, jnp.asarray(base_from_camera))
    render = jax.jit(lambda p: render_rays(rays, world, p))
    frames = np.stack([np.asarray(render(jnp.asarray(p))) for p in poses])
    return labelled_tiles(camera, frames, poses, world, tiles.centres(), tiles.patch)


def mean_cost_per_class(world: World, patches: np.ndarray, labels: np.ndarray, cost_fn, params):
    """({class name: mean learned cost}, {class name: patches}) of labelled patches."""
    costs = np.asarray(jax.jit(cost_fn)(params, jnp.asarray(patches)))
    return {world.class_names[c]: float(costs[labels == c].mean()) for c in np.unique(labels)}, \
        {world.class_names[c]: int(np.sum(labels == c)) for c in np.unique(labels)}


def plot_cdf(path: Path, results: dict, title: str = "park: distance to the reference") -> str:
    """One CDF line per planner ({name: {"cdf": {"distance_m", "fraction"}}})."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for name, r in results.items():
        ax.plot(r["cdf"]["distance_m"], r["cdf"]["fraction"], color=COLOURS.get(name, "k"), label=name)
    ax.set_xlabel("distance to the reference (m)")
    ax.set_ylabel("share of the distance driven")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)


def _pm(row: dict, key: str, fmt: str = "{:.2f}") -> str:
    return f"{fmt.format(row[key])} ± {fmt.format(row[key + '_std'])}"


def _figures(out: Path, ctx: dict) -> dict:
    campus, tasks, runs = ctx["campus"]
    park, park_tasks, park_results = ctx["park"]
    adapt_world, adapt_tasks, adapt_runs = ctx["adapt"]
    ext_world, ext_task, ext_runs = ctx["extended"]
    return {"campus": plot_trajectories(out / "campus_trajectories.png", campus, tasks, runs, "campus trajectory"),
            "park_cdf": plot_cdf(out / "park_cdf.png", park_results),
            "park": plot_trajectories(out / "park_trajectories.png", park, park_tasks,
                                      {k: [[{"trajectory": t}] for t in v["trajectories"]]
                                       for k, v in park_results.items()}, "park trajectory"),
            "adapt": plot_trajectories(out / "adaptability.png", adapt_world, adapt_tasks, adapt_runs, "novel terrain"),
            "extended": plot_trajectories(out / "extended.png", ext_world, [ext_task],
                                          {k: [[r]] for k, r in ext_runs.items()}, "extended deployment"),
            "extended_cdf": plot_cdf(out / "extended_cdf.png", ctx["extended_metrics"],
                                     "extended run: distance to the reference")}


def _class_costs(out: Path, config, ctx: dict, figs: dict) -> dict:
    """The learned cost map and per-class costs of VRL-PAP in the campus (figures and numbers)."""
    from vrlpap_jax.calibration import calibration_from_config

    camera, tiles, run = ctx["camera"], ctx["tiles"], ctx["vrlpap_run"]
    T = base_from_camera_of(calibration_from_config(config.camera))
    campus = ctx["campus"][0]
    poses = survey_poses(campus, 3.0)
    learned = learned_cost_map(campus, camera, T, tiles, run.cost, run.params, poses)
    figs["costmap"] = plot_cost_maps(out / "campus_costmap.png", campus, learned, "VRL-PAP")
    class_cost, class_count = mean_cost_per_class(campus, *labelled_survey(campus, camera, T, tiles, poses[::7]),
                                                  run.cost, run.params)
    hidden = hidden_costs(campus, class_cost)
    names = list(class_cost)
    order = class_order(class_cost, hidden, class_count)
    tau = order["kendall_tau"]
    ids = {n: i for i, n in enumerate(names)}  # sim.eval.quality's plot takes class ids
    plot_class_costs({ids[n]: class_cost[n] for n in names}, {ids[n]: hidden[n] for n in names},
                     out / "class_costs.png", names, f"per-class costs, Kendall tau = {tau:.2f}")
    figs["class_costs"] = "class_costs.png"
    return {"learned": class_cost, "hidden": hidden, "patches": class_count, **order}


def hidden_costs(world: World, names) -> dict[str, float]:
    """{class name: the demonstrator's hidden cost per metre} of the named classes of `world`."""
    return {n: float(np.asarray(world.class_costs)[world.class_names.index(n)]) for n in names}


def _fine_tune_costs(config, ctx: dict) -> dict:
    """Per-class costs of the novel-terrain world before (the trained run) and after the fine-tune (the
    augmented run), from one set of survey patches, and what the fine-tune did to the order
    (`sim.eval.quality.fine_tune_order`)."""
    from vrlpap_jax.calibration import calibration_from_config

    world = ctx["adapt"][0]
    T = base_from_camera_of(calibration_from_config(config.camera))
    patches, labels = labelled_survey(world, ctx["camera"], T, ctx["tiles"], survey_poses(world, 3.0)[::7])
    before, count = mean_cost_per_class(world, patches, labels, ctx["vrlpap_run"].cost, ctx["vrlpap_run"].params)
    after, _ = mean_cost_per_class(world, patches, labels, ctx["augmented_run"].cost, ctx["augmented_run"].params)
    hidden = hidden_costs(world, before)
    return {"before": before, "after": after, "hidden": hidden, "patches": count,
            **fine_tune_order(before, after, hidden, NOVEL_CLASS)}


def _trials_line(config) -> str:
    ev = config.eval
    return (f"Trials: {ev.trials} per trajectory and planner (mean ± std over trials); park: "
            f"{ev.park_trajectories} trajectories × {ev.trials} trials; adaptability: {ev.adapt_trajectories} "
            f"trajectories × 1 trial; extended: 1 lap per planner.\n")


def _table1_lines(results: dict, figs: dict, costs: dict) -> list[str]:
    lines = ["## Table 1: campus trajectories (mean ± std over trials)\n",
             "Over driven motion only (the operator's carries cut out). Hausdorff: the paper's sum form "
             "h(A,B) + h(B,A), and the max form max(h(A,B), h(B,A)), metres, to the demonstrator's reference "
             "route. Off-path: seconds driven on terrain classes the reference avoids. Interventions: the "
             "safety operator (collision, unsafe terrain, no progress). Person's cost: what the run cost under the "
             "demonstrator's hidden costs over what the reference costs (1.00: as cheap as the person's own route; "
             "blind to where a run drove, so two routes metres apart that cost the same score the same; a carry "
             "is charged as the straight move it stands in for).\n",
             "| trajectory | planner | trials | Hausdorff (sum) m | Hausdorff (max) m | off-path s | person's cost "
             "| interventions | reached |", "|---|---|---|---|---|---|---|---|---|"]
    for row in sorted(results["table"], key=lambda r: (r["trajectory"], r["planner"])):
        lines.append(f"| {row['trajectory']} | {row['planner']} | {row['trials']} | {_pm(row, 'hausdorff_m')} | "
                     f"{_pm(row, 'hausdorff_max_m')} | {_pm(row, 'off_path_s', '{:.1f}')} | {_pm(row, 'cost_ratio')} | "
                     f"{_pm(row, 'interventions', '{:.1f}')} | {row['reached']:.2f} |")
    lines += ["", f"![campus trajectories]({figs['campus']})", "",
              f"![learned cost map]({figs['costmap']})", "",
              f"Per-class learned cost vs hidden cost (Kendall τ = {costs['kendall_tau']:.2f}; over the classes "
              f"with >= {FREQUENT_PATCHES} patches ({', '.join(costs['frequent_classes']) or 'none'}): "
              f"τ = {costs['kendall_tau_frequent']:.2f}):", "",
              "| class | learned J_c | hidden cost | patches |", "|---|---|---|---|"]
    for n in sorted(costs["learned"], key=lambda n: costs["hidden"][n]):
        lines.append(f"| {n} | {costs['learned'][n]:.3f} | {costs['hidden'][n]:.2f} | {costs['patches'][n]} |")
    return [*lines, "", f"![class costs]({figs['class_costs']})", ""]


def _cdf_at(cdf: dict, distances=(0.5, 1.0, 2.0)) -> list[float]:
    d, f = np.asarray(cdf["distance_m"]), np.asarray(cdf["fraction"])
    return [float(np.interp(x, d, f)) for x in distances]


def _park_lines(results: dict, figs: dict) -> list[str]:
    lines = ["## Park: distance to the reference\n",
             "Shares of the distance driven within 0.5 / 1 / 2 m of the reference (the merged CDF of all "
             "trials), the share within 1 m, the person's cost (as in Table 1) and the interventions as mean ± "
             "std over trials.\n",
             "| planner | trials | within 0.5 m | within 1 m | within 2 m | within 1 m per trial | person's cost | "
             "interventions |", "|---|---|---|---|---|---|---|---|"]
    for name, r in results["park"].items():
        at = _cdf_at(r["cdf"])
        lines.append(f"| {name} | {r['trials']} | {at[0]:.2f} | {at[1]:.2f} | {at[2]:.2f} | "
                     f"{_pm(r, 'within_1m_fraction')} | {_pm(r, 'cost_ratio')} | {_pm(r, 'interventions', '{:.1f}')} |")
    return [*lines, "", f"![park CDF]({figs['park_cdf']}) ![park]({figs['park']})", ""]


def _adapt_trajectories_line(t: dict) -> str:
    if t["across_novel"]:
        return (f"{t['count']} trajectories, each with its straight line across the novel terrain (at least "
                f"{MIN_ACROSS_M:g} m of it) and the demonstrator's reference round it.\n")
    return (f"{t['count']} trajectories: the world has none across the novel terrain, so these are informative "
            "trajectories that may not meet it (the table then says little about adaptation).\n")


def _fine_tune_line(f: dict) -> str:
    how = f"{f['vis_steps']} steps of f_vis, then {f['cost_steps']} of J_c"
    if f["joint_steps"]:
        how += f", then {f['joint_steps']} of both (L_vis + L_c)"
    if f["replayed_demos"]:
        how += (f"; the {f['replayed_demos']} training demos replayed ({f['replay_share']:.0%} of the triplets)"
                + (f", their ground anchored to the initial costs (weight {f['anchor_weight']:g})"
                   if f["anchor_weight"] else "")
                + (f", the new demos' triplets ranked with margin {f['new_margin_cost']:g} (the replayed ones "
                   f"{f['margin_cost']:g})" if f.get("new_margin_cost") else ""))
    demos = f"{f['demos']} demos in worlds other than the evaluation's, " + (
        "each across the novel terrain with the demonstrator going round it" if f["demos_across_novel"]
        else "chosen as the training demos are")
    return (f"Fine-tuned on {demos}, {f['driving_s']:.0f} s of driving, {f['wall_s']:.0f} s wall time: "
            f"{how}. Mean ± std over trajectories.\n")


def _adapt_lines(results: dict, figs: dict) -> list[str]:
    a = results["adaptability"]
    lines = ["## Adaptability: novel terrain\n", _fine_tune_line(a["fine_tune"]),
             _adapt_trajectories_line(a["trajectories"]),
             "| planner | Hausdorff (sum) m | Hausdorff (max) m | off-path s | on novel s | person's cost "
             "| interventions |",
             "|---|---|---|---|---|---|---|"]
    for name in ("initial", "augmented", "segmentation"):
        r = a[name]
        lines.append(f"| {name} | {_pm(r, 'hausdorff_m')} | {_pm(r, 'hausdorff_max_m')} | "
                     f"{_pm(r, 'off_path_s', '{:.1f}')} | {_pm(r, 'novel_s', '{:.1f}')} | {_pm(r, 'cost_ratio')} | "
                     f"{_pm(r, 'interventions', '{:.1f}')} |")
    return [*lines, "", f"![adaptability]({figs['adapt']})", "", *_fine_tune_cost_lines(a["class_costs"])]


def _fine_tune_cost_lines(c: dict) -> list[str]:
    reordered = c["reordered"]
    lines = ["What the fine-tune did to the learned costs, on pure-class patches of the novel-terrain world: "
             f"Kendall τ of the known classes after against before {c['tau_known_vs_before']:.2f}; against the "
             f"hidden order {c['tau_known_vs_hidden_before']:.2f} before, {c['tau_known_vs_hidden_after']:.2f} after. "
             f"Pairs it reordered towards the hidden order: {', '.join(reordered['toward']) or 'none'}; away from "
             f"it: {', '.join(reordered['away']) or 'none'}. The novel terrain costs "
             f"{c['novel_over_dearest_sidewalk']:+.2f} over the dearest sidewalk and {c['novel_over_grass']:+.2f} "
             "over grass.\n", "| class | before | after | hidden cost | patches |", "|---|---|---|---|---|"]
    for n in sorted(c["after"], key=lambda n: c["hidden"][n]):
        lines.append(f"| {n} | {c['before'][n]:.3f} | {c['after'][n]:.3f} | {c['hidden'][n]:.2f} | {c['patches'][n]} |")
    return [*lines, ""]


def _extended_lines(results: dict, figs: dict) -> list[str]:
    e = results["extended"]
    first = next(iter(e.values()))
    lines = ["## Extended deployment (park)\n",
             f"One lap around the park through {first['goals']} sequential goals, reference "
             f"{first['reference_length_m']:.0f} m, one run per planner, over driven motion only. Route within "
             "1 m: the share of the planner's global route within 1 m of the reference, what a robot that drove "
             "its route exactly would score. Person's cost as in Table 1. In the figures a cross marks where the "
             "operator stepped in.\n",
             "| planner | driven m | s | all goals | interventions | within 1 m | route within 1 m | "
             "Hausdorff (sum) m | off-path s | person's cost |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in e.items():
        lines.append(f"| {name} | {r['length_m']:.0f} | {r['duration_s']:.0f} | {r['reached_all']} | "
                     f"{r['interventions']} | {r['within_1m_fraction']:.0%} | {r['route_within_1m_fraction']:.0%} | "
                     f"{r['hausdorff_m']:.2f} | {r['off_path_s']:.1f} | {r['cost_ratio']:.3f} |")
    return [*lines, "", f"![extended CDF]({figs['extended_cdf']}) ![extended]({figs['extended']})", ""]


def _protocol_lines(config, results: dict) -> list[str]:
    return ["## Setup and protocol\n", "How each planner was set up (every table):\n",
            *planner_setup(config, results["training"]), "", sensor_line(config), "", _trials_line(config),
            "What changed from the paper's protocol, and why:\n", *protocol_changes(config), "",
            "How weights and thresholds were chosen:\n", *choices(config), ""]


def write_report(out: Path, config, results: dict, ctx: dict) -> Path:
    """Figures and report.md into `out` (results.json is written by the caller)."""
    figs = _figures(out, ctx)
    results["class_costs"] = _class_costs(out, config, ctx, figs)
    results["adaptability"]["class_costs"] = _fine_tune_costs(config, ctx)
    lines = ["# VRL-PAP in simulation: evaluation report\n",
             f"Commit `{results['commit']}`, config `{config.eval}` (resolved config: `config.json`), devices "
             f"{results['devices']}. Total wall time {results['timings_s']['total_s'] / 60:.1f} min.\n",
             *_protocol_lines(config, results), *_table1_lines(results, figs, results["class_costs"]),
             *_park_lines(results, figs), *_adapt_lines(results, figs), *_extended_lines(results, figs),
             "## Timings (s)\n", "| step | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.0f} |" for k, v in results["timings_s"].items()]
    path = out / "report.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    atomic_write_text(out / "results.json", json.dumps(results, indent=2, default=str))
    return path
