"""The paper's experiments in simulation: VRL-PAP against three baselines, closed loop.

`run_evaluation(config, out_dir)` is the project's main job, end to end:

1. demos: the hidden-preference demonstrator drives `eval.train_demos` episodes in each kind of
   world of `eval.train_worlds` (simulated in memory, `sim.generate`);
2. training: VRL-PAP (f_vis + J_c, `vrlpap_jax.training`) on those demos, unlabelled; the
   segmentation baseline (same backbone) on their ground-truth terrain labels;
3. Table 1: four evaluation trajectories in a campus world the training never saw (start, goal
   and the demonstrator's reference route), `eval.trials` trials each, for every planner:
   VRL-PAP, segmentation, annotated geometric (navigation graph) and pure geometric, all driving
   the same MJX Jackal with the same arc planner and the same safety operator;
4. park: distance-to-reference CDF of VRL-PAP and pure geometric in a park world;
5. adaptability: a campus world with a novel terrain across the shortcut; VRL-PAP before and
   after fine-tuning on 3 demos (<= 60 s of driving) there, and the segmentation baseline;
6. extended deployment: a long park run through 4 sequential goals;
7. report: results.json, report.md and figures under out_dir.

Metrics (sim/metrics.py): Hausdorff distance to the reference in the paper's sum form and the
max form, off-path seconds (time on terrain classes the reference avoids), operator
interventions, the distance CDF, the share within 1 m.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sim import env
from sim.baselines import (
    SegmentationConfig,
    graph_route,
    labelled_tiles,
    navigation_graph,
    segmentation_cost_fn,
    train_classifier,
)
from sim.demonstrator import Episode, choose_episodes, cost_grid, grid_graph, plan_route
from sim.episode import EpisodeSpec, episode_inputs, episode_summary, run_episode
from sim.generate import generate_in_memory, plan_demos, world_options
from sim.metrics import avoided_classes, distance_cdf, hausdorff, off_path_seconds, path_length_m, within_fraction
from sim.obstacle_checks import demo_obstacle_checks
from sim.operator import OperatorConfig
from sim.worlds import DEFAULT_COSTS, World, make_world, terrain_at
from vrlpap_jax.calibration import calibration_from_config
from vrlpap_jax.config import save_config
from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.io.atomic import atomic_write_text
from vrlpap_jax.planner import make_planner
from vrlpap_jax.projection import TileSpec, tile_frame

PLANNERS = ("vrlpap", "segmentation", "annotated_geometric", "pure_geometric")
TABLE_METRICS = ("hausdorff_m", "hausdorff_max_m", "off_path_s", "interventions")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """The closed-loop evaluation (`vrlpap eval`)."""

    train_worlds: tuple[str, ...] = ("campus", "park")  # world kinds of the training demos
    train_demos: int = 8  # demos per training world kind (each at most sim.episode_s long)
    world_seed: int = 777  # seed of the evaluation worlds (training worlds use other seeds)
    trajectories: int = 4  # evaluation trajectories in campus (Table 1)
    trials: int = 2  # trials per trajectory and planner (sensor noise, exposure and odometry differ)
    trajectory_s: float = 60.0  # time limit of one evaluation trajectory
    carrot_m: float = 2.0  # annotated geometric: look-ahead along its navigation-graph route
    operator: OperatorConfig = OperatorConfig()  # interventions: collision, unsafe terrain, no progress
    segmentation: SegmentationConfig = SegmentationConfig()  # the supervised baseline's training
    park_trajectories: int = 2  # park trajectories for the distance CDF
    adapt_world: str = "campus-novel"  # world with a terrain the training never saw
    adapt_demos: int = 3  # fine-tuning demos in it (the paper: 3)
    adapt_demo_s: float = 20.0  # length limit of each, so the total stays <= 60 s
    adapt_steps: int = 300  # fine-tuning steps per phase (f_vis, then J_c)
    adapt_replay: bool = False  # replay the training demos while fine-tuning (train.replay_share of the triplets)
    adapt_trajectories: int = 2  # evaluation trajectories across the novel terrain
    extended_world_size_m: float = 80.0  # side of the park of the extended run
    extended_goals: int = 4  # sequential goals of the extended run
    extended_s: float = 600.0  # time limit of the extended run
    within_m: float = 1.0  # "within 1 m of the reference"
    texture_seed: int | None = None  # texture seed of the evaluation worlds (None: sim.texture_seed, as training)


@dataclasses.dataclass
class Task:
    """One evaluation trajectory: start pose, goals in order, the demonstrator's reference."""

    start: np.ndarray  # (3,)
    goals: np.ndarray  # (G, 2)
    reference: np.ndarray  # (R, 2)


def log(message: str) -> None:
    print(f"[eval {time.strftime('%H:%M:%S')}] {message}", flush=True)


# --------------------------------------------------------------------------- tasks


def _task(episode: Episode) -> Task:
    start = np.array([*episode.start_xy, episode.start_heading], np.float32)
    return Task(start, episode.goal_xy[None].astype(np.float32), episode.route.points.astype(np.float32))


def evaluation_tasks(world: World, config, num: int, seed: int, seconds: float) -> list[Task]:
    """`num` informative trajectories (the demonstrator's own choice of start/goal and route)."""
    demo = dataclasses.replace(config.sim.demonstrator, pair_attempts=max(config.sim.demonstrator.pair_attempts, 200))
    episodes = choose_episodes(world, seed, num, demo, seconds, cost_grid(world, demo))
    return [_task(e) for e in episodes]


def extended_task(world: World, config, num_goals: int) -> Task:
    """A long run: start near one corner, then goals near the corners in a zig-zag order
    (diagonal, side, diagonal, ...), each reached along the demonstrator's route."""
    grid = cost_grid(world, config.sim.demonstrator)
    graph = grid_graph(grid)
    x0, y0 = np.asarray(world.origin_m)
    rows, cols = world.shape
    size = np.array([cols, rows]) * world.cell_m
    corners = np.array([[0.12, 0.12], [0.88, 0.88], [0.88, 0.12], [0.12, 0.88]]) * size + [x0, y0]
    cheap = ~grid.forbidden & (grid.cost <= np.quantile(grid.cost[~grid.forbidden], 0.25) + 1e-9)
    r, c = np.nonzero(cheap)
    cells = grid.origin_m + (np.stack([c, r], -1) + 0.5) * grid.cell_m
    stops = [cells[np.argmin(np.linalg.norm(cells - corners[i % 4], axis=1))] for i in range(num_goals + 1)]
    routes = []
    for a, b in itertools.pairwise(stops):
        route = plan_route(grid, a, b, config.sim.demonstrator.route_spacing_m, graph)
        if route is None:
            raise VrlpapError(f"extended run: no route from {a.round(1).tolist()} to {b.round(1).tolist()}")
        routes.append(route.points)
    reference = np.concatenate([routes[0]] + [r[1:] for r in routes[1:]])
    d = reference[min(5, len(reference) - 1)] - reference[0]
    start = np.array([*reference[0], math.atan2(d[1], d[0])], np.float32)
    return Task(start, np.asarray(stops[1:], np.float32), reference.astype(np.float32))


# --------------------------------------------------------------------------- planners


@dataclasses.dataclass
class Contender:
    """A planner under evaluation: the planner object, its cost params, and how it is steered."""

    name: str
    planner: object
    params: object
    carrot_m: float | None = None
    calibration: dict | None = None  # cost statistics behind the planner's cost scale (`cost_statistics`)


def training_tiles(config, camera, demos, frames_per_demo: int = 10) -> np.ndarray:
    """(N, S, S, 3) valid tile patches from a few frames of each demo (what the robot will see)."""
    tile = jax.jit(lambda f: tile_frame(camera, f, config.tiles))
    out = []
    for demo in demos:
        for i in np.linspace(0, demo.num_frames - 1, frames_per_demo).astype(int):
            t = tile(jnp.asarray(demo.frame(i)))
            out.append(np.asarray(t.patches)[np.asarray(t.validity) >= config.tiles.patch.min_validity])
    return np.concatenate(out)


def cost_statistics(cost_fn, params, patches: np.ndarray) -> dict:
    """Spread of a cost model over typical ground (training tiles): {"offset": median, "scale": p90 - p10}."""
    costs = np.asarray(jax.jit(cost_fn)(params, jnp.asarray(patches)))
    p10, p50, p90 = np.percentile(costs, [10, 50, 90])
    return {"offset": float(p50), "scale": float(max(p90 - p10, 1e-3))}


def calibrated_cost_fn(cost_fn, uncertainty_cost: float):
    """Puts a cost model on the planner's scale: relu((c - median) / spread + uncertainty_cost).

    Learned costs have no natural unit (the ranking loss fixes only their order), so without this
    the planner's weight_preference would mean something else for every training run. After it,
    typical ground costs what unseen ground does, and one spread of the model's costs is one unit.
    Params become {"model": ..., "offset": ..., "scale": ...}, so fine-tuned models share compiles.
    """

    def cost(p, patches):
        return jax.nn.relu((cost_fn(p["model"], patches) - p["offset"]) / p["scale"] + uncertainty_cost)

    return cost


def contenders(config, camera, vrlpap_run, segmentation, tiles: np.ndarray) -> dict[str, Contender]:
    """The four planners; the two with a terrain cost are calibrated on the same training tiles."""
    geometric = make_planner(config, None)

    def with_cost(name, cost_fn, params):
        stats = cost_statistics(cost_fn, params, tiles)
        planner = make_planner(config, camera, calibrated_cost_fn(cost_fn, config.planner.uncertainty_cost))
        return Contender(name, planner, {"model": params, **stats}, calibration=stats)

    out = {
        "vrlpap": with_cost("vrlpap", vrlpap_run.cost, vrlpap_run.params),
        "segmentation": with_cost("segmentation", segmentation["cost"], segmentation["params"]),
        "annotated_geometric": Contender("annotated_geometric", geometric, None, carrot_m=config.eval.carrot_m),
        "pure_geometric": Contender("pure_geometric", geometric, None),
    }
    return out


def run_tasks(sim: env.Sim, world: World, contender: Contender, tasks: list[Task], trials: int, max_steps: int,
              operator: OperatorConfig, key: jax.Array) -> list[list[dict]]:
    """Every task x trial in one jitted vmap; returns summaries [task][trial]."""
    spec = EpisodeSpec(max_steps=max_steps, operator=operator)
    guides = None
    if contender.carrot_m is not None:
        nodes, adjacency = navigation_graph(world)
        guides = [graph_route(nodes, adjacency, t.start[:2], t.goals[-1], spacing_m=0.5) for t in tasks]
    starts, goals, refs, guide_list = [], [], [], []
    for i, t in enumerate(tasks):
        for _ in range(trials):
            starts.append(t.start)
            goals.append(t.goals)
            refs.append(t.reference)
            guide_list.append(t.reference if guides is None else guides[i])
    inputs = episode_inputs(starts, goals, refs, jax.random.split(key, len(starts)), guide_list,
                            contender.carrot_m or 0.0)
    logs = jax.device_get(episode_runner(sim, contender.planner, spec)(world, contender.params, inputs))
    out = []
    for i in range(len(tasks)):
        row = []
        for k in range(trials):
            b = i * trials + k
            s = episode_summary(jax.tree.map(lambda x, b=b: x[b], logs))
            s["guide"] = None if guides is None else guides[i]
            row.append(s)
        out.append(row)
    return out


_RUNNERS: dict = {}


def episode_runner(sim: env.Sim, planner, spec: EpisodeSpec):
    """One jitted batch runner per (sim, planner, spec): contenders that share a planner (all the
    geometric ones; VRL-PAP before and after fine-tuning) share its compiles."""
    key = (id(sim), id(planner), spec)
    if key not in _RUNNERS:
        _RUNNERS[key] = jax.jit(jax.vmap(lambda w, p, i: run_episode(sim, w, planner, p, spec, i),
                                         in_axes=(None, None, 0)))
    return _RUNNERS[key]


def trial_metrics(summary: dict, task: Task, world: World, within_m: float) -> dict:
    ref = task.reference
    ref_classes = np.asarray(terrain_at(world, jnp.asarray(ref)))
    avoided = avoided_classes(ref_classes, np.asarray(world.class_costs))
    traj = summary["trajectory"]
    m = hausdorff(traj, ref)
    m["off_path_s"] = off_path_seconds(summary["times_s"], summary["terrain"], avoided)
    m["interventions"] = summary["interventions"]
    m["reached"] = summary["reached"]
    m["duration_s"] = summary["duration_s"]
    m["length_m"] = summary["driven_m"]
    m["within_1m_fraction"] = within_fraction(traj, ref, within_m)
    if "novel" in world.class_names:
        novel = world.class_names.index("novel")
        m["novel_s"] = off_path_seconds(summary["times_s"], summary["terrain"],
                                        np.arange(len(world.class_names)) == novel)
    return m


def mean_std(rows: list[dict], keys) -> dict:
    out = {}
    for k in keys:
        v = np.array([float(r[k]) for r in rows])
        out[k] = float(v.mean())
        out[k + "_std"] = float(v.std())
    return out


# --------------------------------------------------------------------------- training


def simulate_demos(config, kind: str, num: int, seed: int, episode_s: float | None = None):
    sim_cfg = dataclasses.replace(config.sim, world=kind, **({} if episode_s is None else {"episode_s": episode_s}))
    cfg = dataclasses.replace(config, sim=sim_cfg)
    plan = plan_demos(cfg, num, seed)
    worlds = {int(w.seed): w for ws, _ in plan.batches for w in ws}
    return generate_in_memory(plan), worlds


def train_segmentation(config, demos, worlds: dict, class_names: tuple[str, ...], camera, key) -> dict:
    """The supervised baseline: labelled tiles from the demos' ground truth, then a classifier."""
    tiles = config.tiles
    centres = tiles.centres()
    patches, labels = [], []
    for demo in demos:
        gt = demo.ground_truth()
        world = worlds[int(gt["world_seed"])]
        stride = max(1, demo.num_frames // 40)
        idx = np.arange(0, demo.num_frames, stride)
        p, c = labelled_tiles(camera, demo.frames(idx), gt["true_poses"][idx], world, centres, tiles.patch,
                              config.eval.segmentation.purity_points)
        names = np.asarray(world.class_names)[c]
        patches.append(p)
        labels.append(np.array([class_names.index(n) for n in names], np.int32))
    patches, labels = np.concatenate(patches), np.concatenate(labels)
    params, losses = train_classifier(patches, labels, len(class_names), config.model, config.eval.segmentation, key)
    costs = [DEFAULT_COSTS[n] for n in class_names]  # hand-assigned: a person's costs for the known classes
    cost = segmentation_cost_fn(tiles.patch.size_px, config.model, costs)
    counts = np.bincount(labels, minlength=len(class_names))
    return {"params": params, "cost": cost, "class_names": class_names, "class_costs": costs,
            "label_counts": dict(zip(class_names, counts.tolist(), strict=True)),
            "final_loss": float(losses[-20:].mean())}


# --------------------------------------------------------------------------- the pipeline


def eval_world_options(config, kind: str) -> dict:
    """make_world options of an evaluation world: the demo worlds' with eval.texture_seed's textures."""
    seed = config.sim.texture_seed if config.eval.texture_seed is None else config.eval.texture_seed
    return {**world_options(dataclasses.replace(config.sim, world=kind)), "texture_seed": seed}


def run_evaluation(config, out_dir: str | os.PathLike) -> dict:
    """Runs everything (see the module docstring) and writes the report into out_dir."""
    from sim import report as report_mod
    from vrlpap_jax.inference import load_run
    from vrlpap_jax.training import train

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_config(config, out / "config.json")
    ev: EvalConfig = config.eval
    t_start = time.time()
    key = jax.random.key(config.seed)
    seg_key, campus_key, park_key, adapt_key, ext_key = jax.random.split(key, 5)
    calibration = calibration_from_config(config.camera)
    camera = calibration.camera()
    if config.sim.lidar != config.planner.lidar:
        config = dataclasses.replace(config, sim=dataclasses.replace(config.sim, lidar=config.planner.lidar))
    sim = env.make_sim(config.sim, calibration)
    timings = {}

    # 1-2. Demos and training.
    demos, worlds = [], {}
    for i, kind in enumerate(ev.train_worlds):
        log(f"simulating {ev.train_demos} {kind} demos")
        d, w = simulate_demos(config, kind, ev.train_demos, config.seed * 10 + i)
        demos += d
        worlds.update(w)
    timings["demos_s"] = time.time() - t_start
    log(f"{len(demos)} demos, {sum(d.duration_s for d in demos):.0f} s of driving; training VRL-PAP")
    run_dir = out / "run_vrlpap"
    t = time.time()
    train(config, demos, run_dir, is_free=demo_obstacle_checks(demos, worlds))
    vrlpap_run = load_run(run_dir)
    timings["train_s"] = time.time() - t
    class_names = tuple(dict.fromkeys(n for w in worlds.values() for n in w.class_names))
    log(f"training the segmentation baseline on ground-truth labels of {len(class_names)} classes")
    t = time.time()
    segmentation = train_segmentation(config, demos, worlds, class_names, camera, seg_key)
    timings["segmentation_s"] = time.time() - t
    planners = contenders(config, camera, vrlpap_run, segmentation, training_tiles(config, camera, demos))
    log(f"cost calibration: {planners['vrlpap'].calibration} (VRL-PAP), {planners['segmentation'].calibration}")
    opts = eval_world_options(config, "campus")
    steps = round(ev.trajectory_s * config.sim.camera_hz)

    # 3. Table 1 in campus.
    campus = make_world("campus", ev.world_seed, **opts)
    tasks = evaluation_tasks(campus, config, ev.trajectories, ev.world_seed, ev.trajectory_s)
    table, runs = [], {}
    for name in PLANNERS:
        log(f"campus: {name}, {len(tasks)} trajectories x {ev.trials} trials")
        t = time.time()
        results = run_tasks(sim, campus, planners[name], tasks, ev.trials, steps, ev.operator, campus_key)
        timings[f"campus_{name}_s"] = time.time() - t
        runs[name] = results
        for i, (task, trials) in enumerate(zip(tasks, results, strict=True)):
            rows = [trial_metrics(s, task, campus, ev.within_m) for s in trials]
            table.append({"planner": name, "trajectory": i + 1, **mean_std(rows, (*TABLE_METRICS, "reached")),
                          "trials": len(rows)})

    # 4. Park CDF.
    park_opts = eval_world_options(config, "park")
    park = make_world("park", ev.world_seed, **park_opts)
    park_tasks = evaluation_tasks(park, config, ev.park_trajectories, ev.world_seed + 1, ev.trajectory_s)
    park_results = {}
    for name in ("vrlpap", "pure_geometric"):
        log(f"park: {name}")
        res = run_tasks(sim, park, planners[name], park_tasks, 1, steps, ev.operator, park_key)
        d = [distance_cdf(r[0]["trajectory"], t.reference) for r, t in zip(res, park_tasks, strict=True)]
        park_results[name] = {"cdf": _merge_cdfs(d, [len(r[0]["trajectory"]) for r in res]),
                              "within_1m_fraction": float(np.mean([within_fraction(r[0]["trajectory"], t.reference,
                                                                                   ev.within_m)
                                                                   for r, t in zip(res, park_tasks, strict=True)])),
                              "interventions": int(sum(r[0]["interventions"] for r in res)),
                              "trajectories": [r[0]["trajectory"] for r in res]}

    # 5. Adaptability.
    log(f"adaptability: {ev.adapt_demos} demos of <= {ev.adapt_demo_s:g} s in {ev.adapt_world}, fine-tuning")
    adapt_opts = eval_world_options(config, ev.adapt_world)
    novel_world = make_world(ev.adapt_world, ev.world_seed, **adapt_opts)
    adapt_demos, adapt_worlds = simulate_demos(config, ev.adapt_world, ev.adapt_demos, config.seed * 10 + 7,
                                               ev.adapt_demo_s)
    t = time.time()
    tune = dataclasses.replace(config, train=dataclasses.replace(config.train, vis_steps=ev.adapt_steps,
                                                                 cost_steps=ev.adapt_steps))
    replay = demos if ev.adapt_replay else ()
    train(tune, adapt_demos, out / "run_vrlpap_augmented", init_run=run_dir, replay_demos=replay,
          is_free=demo_obstacle_checks([*adapt_demos, *replay], {**adapt_worlds, **worlds}))
    augmented_run = load_run(out / "run_vrlpap_augmented")
    timings["fine_tune_s"] = time.time() - t
    novel_tasks = evaluation_tasks(novel_world, config, ev.adapt_trajectories, ev.world_seed + 2, ev.trajectory_s)
    stats = cost_statistics(augmented_run.cost, augmented_run.params, training_tiles(config, camera, demos))
    adapt_planners = {"initial": planners["vrlpap"],
                      "augmented": Contender("augmented", planners["vrlpap"].planner,
                                             {"model": augmented_run.params, **stats}, calibration=stats),
                      "segmentation": planners["segmentation"]}
    adaptability, adapt_runs = {}, {}
    for name, contender in adapt_planners.items():
        log(f"adaptability: {name}")
        res = run_tasks(sim, novel_world, contender, novel_tasks, 1, steps, ev.operator, adapt_key)
        adapt_runs[name] = res
        rows = [trial_metrics(r[0], t, novel_world, ev.within_m) for r, t in zip(res, novel_tasks, strict=True)]
        adaptability[name] = mean_std(rows, (*TABLE_METRICS, "novel_s", "reached"))
    adaptability["fine_tune"] = {"demos": len(adapt_demos), "driving_s": float(sum(d.duration_s for d in adapt_demos)),
                                 "wall_s": timings["fine_tune_s"]}

    # 6. Extended deployment.
    ext_opts = dict(park_opts, size_m=ev.extended_world_size_m)
    ext_world = make_world("park", ev.world_seed + 3, **ext_opts)
    ext_task = extended_task(ext_world, config, ev.extended_goals)
    log(f"extended: {ev.extended_goals} goals, reference {path_length_m(ext_task.reference):.0f} m")
    ext = run_tasks(sim, ext_world, planners["vrlpap"], [ext_task], 1, round(ev.extended_s * config.sim.camera_hz),
                    ev.operator, ext_key)[0][0]
    extended = {"length_m": ext["driven_m"], "reference_length_m": path_length_m(ext_task.reference),
                "goals": ev.extended_goals, "reached_all": ext["reached"], "interventions": ext["interventions"],
                "within_1m_fraction": within_fraction(ext["trajectory"], ext_task.reference, ev.within_m),
                "duration_s": ext["duration_s"]}
    timings["total_s"] = time.time() - t_start

    results = {"table": table, "adaptability": adaptability, "extended": extended,
               "park": {k: {kk: vv for kk, vv in v.items() if kk != "trajectories"} for k, v in park_results.items()},
               "training": {"demos": len(demos), "driving_s": float(sum(d.duration_s for d in demos)),
                            "worlds": list(ev.train_worlds), "segmentation_labels": segmentation["label_counts"]},
               "cost_calibration": {k: planners[k].calibration for k in ("vrlpap", "segmentation")}
               | {"augmented": stats},
               "timings_s": timings, "devices": [str(d) for d in jax.devices()]}
    atomic_write_text(out / "results.json", json.dumps(results, indent=2, default=_json))
    log("writing the report and figures")
    report_mod.write_report(out, config, results, {
        "campus": (campus, tasks, runs), "park": (park, park_tasks, park_results),
        "adapt": (novel_world, novel_tasks, adapt_runs), "extended": (ext_world, ext_task, ext),
        "vrlpap_run": vrlpap_run, "augmented_run": augmented_run, "camera": camera, "tiles": config.tiles,
        "segmentation": segmentation})
    log(f"done in {timings['total_s'] / 60:.1f} min: {out / 'report.md'}")
    return results


def _merge_cdfs(cdfs: list[dict], weights: list[int]) -> dict:
    w = np.asarray(weights, float) / max(sum(weights), 1)
    frac = sum(wi * np.asarray(c["fraction"]) for wi, c in zip(w, cdfs, strict=True))
    return {"distance_m": cdfs[0]["distance_m"], "fraction": np.asarray(frac).tolist()}


def _json(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, TileSpec):
        return dataclasses.asdict(x)
    return str(x)
