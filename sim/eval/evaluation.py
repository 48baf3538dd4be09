"""The paper's experiments in simulation: VRL-PAP against three baselines, closed loop.

`run_evaluation(config, out_dir)` is the project's main job, end to end:

1. demos: the hidden-preference demonstrator drives `eval.train_demos` episodes in each kind of
   world of `eval.train_worlds` (simulated in memory, `sim.demos.generate`);
2. training: VRL-PAP (f_vis + J_c, `vrlpap_jax.training`) on those demos, unlabelled; the
   segmentation baseline (same backbone) on a labelled set of its own site (other worlds and
   texture samples, a class list without some evaluation terrain, a person's cost table);
3. Table 1: four evaluation trajectories in a campus world the training never saw (start, goal
   and the demonstrator's reference route), `eval.trials` trials each, for every planner:
   VRL-PAP, segmentation, annotated geometric (navigation graph) and pure geometric, all driving
   the same MJX Jackal with the same arc planner and the same safety operator;
4. park: distance-to-reference CDF of VRL-PAP and pure geometric in a park world;
5. adaptability: a campus world with a novel terrain across the shortcut; VRL-PAP before and
   after fine-tuning on 3 demos (<= 60 s of driving) there, and the segmentation baseline, on
   trajectories whose straight line crosses the novel terrain and whose reference goes round it;
6. extended deployment: a long park run through 4 sequential goals;
7. report: results.json, report.md and figures under out_dir.

Metrics (sim/eval/metrics.py): Hausdorff distance to the reference in the paper's sum form and the
max form, off-path seconds (time on terrain classes the reference avoids), operator
interventions, the distance CDF, the share within 1 m.
"""

from __future__ import annotations

import contextlib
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

from sim.demos.demonstrator import Episode, choose_episodes, cost_grid, grid_graph, plan_route
from sim.demos.generate import generate_in_memory, plan_demos, world_options
from sim.demos.obstacle_checks import demo_obstacle_checks
from sim.eval.baselines import (
    labelled_set,
    navigation_graph,
    segmentation_classes,
    segmentation_cost_fn,
    train_classifier,
)
from sim.eval.episode import (
    EpisodeInputs,
    EpisodeSpec,
    closed_loop_config,
    episode_inputs,
    episode_spec,
    episode_summary,
    run_episodes,
)
from sim.eval.metrics import (
    avoided_classes,
    driven_metrics,
    driven_off_path_seconds,
    lift_points,
    run_cost_ratio,
    within_fraction,
)
from sim.eval.route import occupancy_router, route_through, shortest_route
from sim.eval.site_map import site_cost_fn
from sim.world import env
from sim.world.worlds import (
    NOVEL_CLASS,
    WORLD_NAMES,
    World,
    at_host_points,
    cost_at,
    make_world,
    terrain_at,
    world_class_names,
)
from vrlpap_jax.calibration import calibration_from_config
from vrlpap_jax.config import save_config
from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.geometry import points_every, polyline_length
from vrlpap_jax.io.atomic import atomic_write_text
from vrlpap_jax.planner import make_planner
from vrlpap_jax.projection import TileSpec, tile_frame
from vrlpap_jax.provenance import git_commit

PLANNERS = ("vrlpap", "segmentation", "annotated_geometric", "pure_geometric")
TABLE_METRICS = ("hausdorff_m", "hausdorff_max_m", "off_path_s", "interventions", "cost_ratio")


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


def evaluation_tasks(world: World, config, num: int, seed: int, seconds: float,
                     across_class: str | None = None) -> list[Task]:
    """`num` informative trajectories (the demonstrator's own choice of start/goal and route); with
    `across_class`, only ones whose straight line crosses that terrain and whose reference goes
    round it (choose_episodes' `across`)."""
    demo = dataclasses.replace(config.sim.demonstrator, pair_attempts=max(config.sim.demonstrator.pair_attempts, 200))
    across = None if across_class is None else np.asarray(world.class_map) == world.class_names.index(across_class)
    episodes = choose_episodes(world, seed, num, demo, seconds, cost_grid(world, demo), across=across)
    return [_task(e) for e in episodes]


# Where the extended run turns: near the park's corners, in order around it (fractions of its side).
EXTENDED_CORNERS = ((0.1, 0.1), (0.9, 0.1), (0.9, 0.9), (0.1, 0.9))


def extended_task(world: World, config, num_goals: int, min_reference_m: float = 0.0) -> Task:
    """The paper's extended run: around the park. The start is on cheap ground near one corner; the
    goals are near the next corners in order around the park, the last back at the start (with 4
    goals, one lap), each leg along the demonstrator's route. Raises VrlpapError if a leg has no route
    or the reference is shorter than min_reference_m (a larger park is needed)."""
    grid = cost_grid(world, config.sim.demonstrator)
    graph = grid_graph(grid)
    x0, y0 = np.asarray(world.origin_m)
    rows, cols = world.shape
    size = np.array([cols, rows]) * world.cell_m
    corners = np.asarray(EXTENDED_CORNERS) * size + [x0, y0]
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
    if polyline_length(reference) < min_reference_m:
        raise VrlpapError(f"extended run: the reference around a {size[0]:.0f} m park is "
                          f"{polyline_length(reference):.0f} m, shorter than eval.extended_min_reference_m = "
                          f"{min_reference_m:g} m; expected a larger eval.extended_world_size_m")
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
    carrot_m: float | None = None  # look-ahead of the carrot on its route (None: steers to the goal)
    calibration: dict | None = None  # cost statistics behind the planner's cost scale (`cost_statistics`)
    route: str = "occupancy"  # its global route: "occupancy" (no terrain annotation) or "annotated"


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
    geometric = make_planner(config.planner, None, None, config.tiles)

    carrot_m = config.eval.carrot_m  # one carrot follower for all four

    def with_cost(name, cost_fn, params):
        stats = cost_statistics(cost_fn, params, tiles)
        planner = make_planner(config.planner, camera, calibrated_cost_fn(cost_fn, config.planner.uncertainty_cost),
                               config.tiles)
        return Contender(name, planner, {"model": params, **stats}, carrot_m=carrot_m, calibration=stats)

    out = {
        "vrlpap": with_cost("vrlpap", vrlpap_run.cost, vrlpap_run.params),
        "segmentation": with_cost("segmentation", segmentation["cost"], segmentation["params"]),
        "annotated_geometric": Contender("annotated_geometric", geometric, None, carrot_m=carrot_m, route="annotated"),
        "pure_geometric": Contender("pure_geometric", geometric, None, carrot_m=carrot_m),
    }
    return out


def task_guides(world: World, contender: Contender, tasks: list[Task], config) -> list[np.ndarray]:
    """Each task's global route from its start through its goals: over the occupancy grid (no terrain
    annotation, sim.eval.route; weighed by the contender's own cost of the site map where it has a
    cost and eval.route.terrain_weight > 0) or the annotated navigation graph (the annotated baseline)."""
    spacing = config.eval.route.spacing_m
    if contender.route == "annotated":
        nodes, adjacency = navigation_graph(world)

        def route(a, b):
            return shortest_route(nodes, adjacency, a, b, spacing)
    else:
        route = occupancy_router(world, config.eval.route, site_cost(world, contender, config))
    return [route_through(route, t.start[:2], t.goals) for t in tasks]


def site_cost(world: World, contender: Contender, config):
    """The contender's own cost of each free cell of the route grid, from an orthophoto of the world
    (`sim.eval.site_map`); None for a planner without a terrain cost."""
    planner = contender.planner
    return None if planner.geometric else site_cost_fn(world, config.tiles.patch, planner.cost_fn, contender.params,
                                                        config.sim.render)


@dataclasses.dataclass
class Bench:
    """What every experiment shares: the resolved config, the simulator and camera, the report folder,
    one PRNG key per experiment and the wall times."""

    config: object  # ExperimentConfig after closed_loop_config
    out: Path
    sim: env.Sim
    camera: object
    keys: dict
    timings: dict


def task_inputs(bench: Bench, world: World, contender: Contender, tasks: list[Task], trials: int,
                key: jax.Array, guides: list[np.ndarray] | None = None,
                guide_points: int | None = None) -> tuple[EpisodeInputs, list]:
    """(Batched inputs of every task x trial, task-major; each task's guide) for `contender`; trial k of
    every task and contender draws the same key (paired trials). `guides`: the contender's routes
    (`task_guides`) when the caller has them already; planned here otherwise. `guide_points`: the
    length every guide is padded to (`episode_inputs`)."""
    if contender.carrot_m is None:
        guides = None
    elif guides is None:
        guides = task_guides(world, contender, tasks, bench.config)
    pick = [(i, t) for i, t in enumerate(tasks) for _ in range(trials)]
    inputs = episode_inputs([t.start for _, t in pick], [t.goals for _, t in pick],
                            [t.reference if guides is None else guides[i] for i, t in pick],
                            jax.random.split(key, len(pick)), contender.carrot_m or 0.0, guide_points)
    return inputs, [None] * len(tasks) if guides is None else guides


def run_batch(bench: Bench, world: World, planner, params, inputs: EpisodeInputs, seconds: float) -> list[dict]:
    """Every episode of batched inputs in one jitted call (`run_episodes`); their summaries in order."""
    runner = episode_runner(bench.sim, planner, episode_spec(bench.config, seconds))
    logs = jax.device_get(runner(world, params, inputs))
    return [episode_summary(jax.tree.map(lambda x, b=b: x[b], logs)) for b in range(len(inputs.start))]


def run_contenders(bench: Bench, experiment: str, world: World, contenders: dict[str, Contender], tasks: list[Task],
                   trials: int, seconds: float, key: jax.Array) -> dict[str, list[list[dict]]]:
    """Every contender on the same tasks x trials, each in one jitted vmap: {name: summaries
    [task][trial]}. Every route is planned first and all are padded to one length, so that contenders
    sharing a planner (the geometric baselines; VRL-PAP before and after fine-tuning) share one
    compiled program: routes of another length would compile it again, and compiling is most of
    what a rollout costs on the CPU."""
    guides = {name: None if c.carrot_m is None else task_guides(world, c, tasks, bench.config)
              for name, c in contenders.items()}
    points = max(len(p) for g in guides.values() for p in (g or [t.reference for t in tasks]))
    results = {}
    for name, c in contenders.items():
        log(f"{experiment}: {name}, {len(tasks)} trajectories x {trials} trials")
        inputs, shown = task_inputs(bench, world, c, tasks, trials, key, guides[name], points)
        summaries = run_batch(bench, world, c.planner, c.params, inputs, seconds)
        results[name] = [[summaries[i * trials + k] | {"guide": shown[i]} for k in range(trials)]
                         for i in range(len(tasks))]
    return results


_RUNNERS: dict = {}


def episode_runner(sim: env.Sim, planner, spec: EpisodeSpec):
    """One jitted batch runner per (sim, planner, spec): contenders that share a planner (all the
    geometric ones; VRL-PAP before and after fine-tuning) share its compiles."""
    key = (id(sim), id(planner), spec)
    if key not in _RUNNERS:
        _RUNNERS[key] = jax.jit(lambda w, p, i: run_episodes(sim, w, planner, p, spec, i))
    return _RUNNERS[key]


def release_compiled() -> None:
    """Drops the episode runners and jax's compiled executables. Each executable holds thousands of
    memory mappings on the CPU, and a main job that kept all of them could reach the kernel's limit
    (vm.max_map_count, 65,530 by default), where LLVM aborts the process mid-compile."""
    _RUNNERS.clear()
    jax.clear_caches()


def trial_metrics(summary: dict, task: Task, world: World, within_m: float) -> dict:
    """One trial's metrics over driven motion only (sim.eval.metrics.driven_metrics): the operator's
    carries are cut out of Hausdorff, the CDF, the share within `within_m` and the off-path time.
    cost_ratio: the person's cost of the run over the reference's (`run_cost_ratio`, hidden costs)."""
    ref = task.reference
    ref_classes = at_host_points(terrain_at, world, ref)
    avoided = avoided_classes(ref_classes, np.asarray(world.class_costs))
    driven = driven_metrics(summary["pieces"], ref, within_m)
    m = {k: driven[k] for k in ("hausdorff_m", "hausdorff_max_m")}
    m["off_path_s"] = driven_off_path_seconds(summary["times_s"], summary["terrain"], avoided, summary["carried"])
    m["interventions"] = summary["interventions"]
    m["reached"] = summary["reached"]
    m["duration_s"] = summary["duration_s"]
    m["length_m"] = summary["driven_m"]
    m["within_1m_fraction"] = driven["within_fraction"]
    m["cdf"] = driven["cdf"]
    m["cost_ratio"] = run_cost_ratio(summary["pieces"], ref,
                                     lambda xy: at_host_points(cost_at, world, xy))
    if NOVEL_CLASS in world.class_names:
        novel = world.class_names.index(NOVEL_CLASS)
        m["novel_s"] = driven_off_path_seconds(summary["times_s"], summary["terrain"],
                                               np.arange(len(world.class_names)) == novel, summary["carried"])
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


def adaptation_demos(config) -> tuple[list, dict, bool]:
    """(demos, {world seed: world}, across): the fine-tune's `eval.adapt_demos` demos of
    `eval.adapt_world`, each <= adapt_demo_s. With `eval.adapt_across` each puts the novel terrain in
    the way (`sim.demonstrator.across_class`: its straight line crosses it, its route goes round);
    where a demo world has no such pair, demos chosen as the training demos are, said so in the log."""
    ev = config.eval
    seed = config.seed * 10 + 7
    if ev.adapt_across:
        across = dataclasses.replace(config, sim=dataclasses.replace(
            config.sim, demonstrator=dataclasses.replace(config.sim.demonstrator, across_class=NOVEL_CLASS)))
        try:
            return (*simulate_demos(across, ev.adapt_world, ev.adapt_demos, seed, ev.adapt_demo_s), True)
        except VrlpapError as e:
            log(f"adaptability: no fine-tuning demo across the novel terrain ({e}); "
                "demos chosen as the training demos are")
    return (*simulate_demos(config, ev.adapt_world, ev.adapt_demos, seed, ev.adapt_demo_s), False)


def fine_tune_config(config):
    """The experiment config a fine-tune trains with: `eval.adapt_steps` of f_vis, `eval.adapt_cost_steps`
    of J_c, then `eval.adapt_joint_steps` of both."""
    ev = config.eval
    return dataclasses.replace(config, train=dataclasses.replace(
        config.train, vis_steps=ev.adapt_steps, cost_steps=ev.adapt_cost_steps, joint_steps=ev.adapt_joint_steps))


def labelled_worlds(config) -> list[World]:
    """The segmentation baseline's labelled site: `worlds_per_kind` worlds of each kind in
    `eval.segmentation.labelled_worlds`, with their own seeds and texture samples. Raises VrlpapError
    if a seed is one of the evaluation worlds' (eval.world_seed + 0..3)."""
    seg, ev = config.eval.segmentation, config.eval
    seeds = [seg.labelled_seed + i for i in range(seg.worlds_per_kind)]
    evaluation_seeds = set(range(ev.world_seed, ev.world_seed + 4))
    if evaluation_seeds & set(seeds):
        raise VrlpapError(f"eval.segmentation.labelled_seed {seg.labelled_seed}: its worlds would share seeds "
                          f"with the evaluation worlds ({sorted(evaluation_seeds)}); expected another seed")
    sim = dataclasses.replace(config.sim, costs=())
    return [make_world(kind, seed, **(site_options(sim, kind) | {"texture_seed": seg.labelled_texture_seed}))
            for kind in seg.labelled_worlds for seed in seeds]


def train_segmentation(config, sim: env.Sim, camera, key) -> dict:
    """The supervised baseline as in the paper: a classifier trained on a labelled set that is not the
    evaluation site (`labelled_worlds`), for the classes of a person's cost table, with that table's
    costs (never the demonstrator's hidden ones; `--cost` changes only the demonstrator)."""
    seg = config.eval.segmentation
    known = tuple(dict.fromkeys(n for kind in WORLD_NAMES for n in world_class_names(kind)))
    class_names, costs = segmentation_classes(seg, known)
    worlds = labelled_worlds(config)
    data_key, train_key = jax.random.split(key)
    patches, labels = labelled_set(sim.rays, sim.render, camera, worlds, class_names, config.tiles,
                                   seg.frames_per_world, seg.purity_points, data_key)
    if len(np.unique(labels)) < 2:
        raise VrlpapError(f"eval.segmentation: the labelled set has patches of {len(np.unique(labels))} class(es) "
                          f"of {class_names}; expected at least two (more frames_per_world or worlds_per_kind)")
    params, losses = train_classifier(patches, labels, len(class_names), config.model, seg, train_key)
    cost = segmentation_cost_fn(config.tiles.patch.size_px, config.model, costs)
    counts = np.bincount(labels, minlength=len(class_names))
    evaluation_classes = set(world_class_names("campus")) | set(world_class_names("park"))
    return {"params": params, "cost": cost, "class_names": class_names, "class_costs": costs,
            "label_counts": dict(zip(class_names, counts.tolist(), strict=True)),
            "unknown_classes": sorted(evaluation_classes - set(class_names)),
            "labelled_worlds": [f"{w.name} seed {int(w.seed)}" for w in worlds],
            "final_loss": float(losses[-20:].mean())}


# --------------------------------------------------------------------------- the pipeline


def run_evaluation(config, out_dir: str | os.PathLike) -> dict:
    """Runs everything (see the module docstring) and writes the report into out_dir."""
    from sim.eval import report as report_mod

    commit = git_commit()  # now: the code that runs, whatever is committed while it does
    bench = make_bench(closed_loop_config(config), Path(out_dir))
    trained = train_contenders(bench)
    release_compiled()  # training's executables are not needed again
    with timed(bench, "campus_s"):
        campus = campus_table(bench, trained)
    with timed(bench, "park_s"):
        park = park_cdf(bench, trained)
    with timed(bench, "adaptability_s"):  # fine_tune_s is part of it
        adapt = adaptability(bench, trained)
    release_compiled()  # the extended run's episodes are longer: its runners are new
    with timed(bench, "extended_s"):
        extended = extended_run(bench, trained)
    bench.timings["total_s"] = time.time() - bench.timings.pop("start")

    park_summary = {name: {k: v for k, v in r.items() if k != "trajectories"} for name, r in park["results"].items()}
    calibration = {k: trained.planners[k].calibration for k in ("vrlpap", "segmentation")}
    results = {"table": campus["table"], "adaptability": adapt["metrics"], "extended": extended["metrics"],
               "park": park_summary, "training": trained.summary,
               "cost_calibration": calibration | {"augmented": adapt["calibration"]},
               "timings_s": bench.timings, "devices": [str(d) for d in jax.devices()], "commit": commit}
    atomic_write_text(bench.out / "results.json", json.dumps(results, indent=2, default=_json))
    log("writing the report and figures")
    report_mod.write_report(bench.out, bench.config, results, {
        "campus": (campus["world"], campus["tasks"], campus["runs"]),
        "park": (park["world"], park["tasks"], park["results"]),
        "adapt": (adapt["world"], adapt["tasks"], adapt["runs"]),
        "extended": (extended["world"], extended["task"], extended["runs"]), "extended_metrics": extended["metrics"],
        "vrlpap_run": trained.vrlpap_run, "augmented_run": adapt["run"], "camera": bench.camera,
        "tiles": bench.config.tiles, "segmentation": trained.segmentation})
    log(f"done in {bench.timings['total_s'] / 60:.1f} min: {bench.out / 'report.md'}")
    return results


@contextlib.contextmanager
def timed(bench: Bench, name: str):
    t = time.time()
    yield
    bench.timings[name] = time.time() - t


def make_bench(config, out: Path) -> Bench:
    out.mkdir(parents=True, exist_ok=True)
    save_config(config, out / "config.json")
    names = ("segmentation", "campus", "park", "adapt", "extended")
    keys = dict(zip(names, jax.random.split(jax.random.key(config.seed), len(names)), strict=True))
    calibration = calibration_from_config(config.camera)
    return Bench(config, out, env.make_sim(config.sim, calibration), calibration.camera(), keys,
                 {"start": time.time()})


@dataclasses.dataclass
class Trained:
    """The planners under evaluation and what they were trained on."""

    demos: list
    worlds: dict
    run_dir: Path
    vrlpap_run: object
    segmentation: dict
    planners: dict[str, Contender]
    training_tiles: np.ndarray
    summary: dict


def train_contenders(bench: Bench, trained_run: Path | None = None) -> Trained:
    """Steps 1-2: demos in every training world kind, VRL-PAP on them (unlabelled), the segmentation
    baseline on their ground-truth labels, and the four planners. trained_run: a main job's
    VRL-PAP run (OUT/run_vrlpap) trained on these demos, copied instead of trained again."""
    import shutil

    from vrlpap_jax.inference import load_run
    from vrlpap_jax.training import train

    config, ev, timings = bench.config, bench.config.eval, bench.timings
    demos, worlds = [], {}
    for i, kind in enumerate(ev.train_worlds):
        log(f"simulating {ev.train_demos} {kind} demos")
        d, w = simulate_demos(config, kind, ev.train_demos, config.seed * 10 + i)
        demos += d
        worlds.update(w)
    timings["demos_s"] = time.time() - timings["start"]
    log(f"{len(demos)} demos, {sum(d.duration_s for d in demos):.0f} s of driving; training VRL-PAP")
    run_dir = bench.out / "run_vrlpap"
    t = time.time()
    if trained_run is None:
        train(config, demos, run_dir, is_free=demo_obstacle_checks(demos, worlds))
    else:
        shutil.copytree(trained_run, run_dir, dirs_exist_ok=True)
    vrlpap_run = load_run(run_dir)
    timings["train_s"] = time.time() - t
    log("training the segmentation baseline on its own labelled site")
    t = time.time()
    segmentation = train_segmentation(config, bench.sim, bench.camera, bench.keys["segmentation"])
    timings["segmentation_s"] = time.time() - t
    tiles = training_tiles(config, bench.camera, demos)
    planners = contenders(config, bench.camera, vrlpap_run, segmentation, tiles)
    log(f"cost calibration: {planners['vrlpap'].calibration} (VRL-PAP), {planners['segmentation'].calibration}")
    summary = {"demos": len(demos), "driving_s": float(sum(d.duration_s for d in demos)),
               "worlds": list(ev.train_worlds), "segmentation_labels": segmentation["label_counts"],
               "segmentation_costs": dict(zip(segmentation["class_names"], segmentation["class_costs"], strict=True)),
               "segmentation_unknown": segmentation["unknown_classes"],
               "segmentation_worlds": segmentation["labelled_worlds"]}
    return Trained(demos, worlds, run_dir, vrlpap_run, segmentation, planners, tiles, summary)


def site_options(sim, kind: str) -> dict:
    """make_world options of a world of `kind` that is not a demo world (evaluated or labelled): the
    demo worlds' options without forks or planting strips, layouts of the demo worlds only."""
    return world_options(dataclasses.replace(sim, world=kind)) | {"forks": 0, "planting_strips": 0}


def eval_world_options(config, kind: str) -> dict:
    """make_world options of an evaluation world of `kind`: `site_options` with the texture samples
    of eval.texture_seed (None: the training worlds' sim.texture_seed)."""
    texture_seed = config.sim.texture_seed if config.eval.texture_seed is None else config.eval.texture_seed
    return site_options(config.sim, kind) | {"texture_seed": texture_seed}


def eval_world(config, kind: str, seed: int, **changes) -> World:
    """An evaluation world of `kind` (seeds other than the training worlds')."""
    return make_world(kind, seed, **(eval_world_options(config, kind) | changes))


DRIVING_EXPERIMENTS = ("campus", "park", "extended")


def driving_experiment(config, name: str, world_seed: int) -> tuple[World, list[Task], int, float]:
    """(world, tasks, trials, seconds) of one of the main job's driving experiments, in worlds of
    `world_seed` (the main job's: eval.world_seed; bench.validation_check: a validation seed):
    "campus" (Table 1), "park" (the CDF) or "extended" (one lap of a large park)."""
    ev = config.eval
    if name == "campus":
        world = eval_world(config, "campus", world_seed)
        return world, evaluation_tasks(world, config, ev.trajectories, world_seed, ev.trajectory_s), ev.trials, \
            ev.trajectory_s
    if name == "park":
        world = eval_world(config, "park", world_seed)
        return world, evaluation_tasks(world, config, ev.park_trajectories, world_seed + 1, ev.trajectory_s), \
            ev.trials, ev.trajectory_s
    if name == "extended":
        world = eval_world(config, "park", world_seed + 3, size_m=ev.extended_world_size_m)
        return world, [extended_task(world, config, ev.extended_goals, ev.extended_min_reference_m)], 1, ev.extended_s
    raise VrlpapError(f"unknown driving experiment {name!r}; expected one of {', '.join(DRIVING_EXPERIMENTS)}")


def campus_table(bench: Bench, trained: Trained) -> dict:
    """Step 3, Table 1: every planner on the campus trajectories, `eval.trials` trials each."""
    config, ev = bench.config, bench.config.eval
    campus, tasks, trials, seconds = driving_experiment(config, "campus", ev.world_seed)
    runs = run_contenders(bench, "campus", campus, trained.planners, tasks, trials, seconds, bench.keys["campus"])
    table = []
    for name, results in runs.items():
        for i, (task, summaries) in enumerate(zip(tasks, results, strict=True)):
            rows = [trial_metrics(s, task, campus, ev.within_m) for s in summaries]
            table.append({"planner": name, "trajectory": i + 1, **mean_std(rows, (*TABLE_METRICS, "reached")),
                          "trials": len(rows)})
    return {"world": campus, "tasks": tasks, "runs": runs, "table": table}


def park_cdf(bench: Bench, trained: Trained) -> dict:
    """Step 4: distance-to-reference CDF of every planner in a park, over driven motion only."""
    config, ev = bench.config, bench.config.eval
    park, tasks, trials, seconds = driving_experiment(config, "park", ev.world_seed)
    runs = run_contenders(bench, "park", park, trained.planners, tasks, trials, seconds, bench.keys["park"])
    results = {}
    for name, res in runs.items():
        rows = [trial_metrics(s, t, park, ev.within_m) for r, t in zip(res, tasks, strict=True) for s in r]
        results[name] = cdf_summary(rows) | {"trajectories": [r[0]["trajectory"] for r in res]}
    return {"world": park, "tasks": tasks, "results": results}


def cdf_summary(rows: list[dict]) -> dict:
    """Trials' CDFs merged by distance driven (each trial counts as much as it drove), the share
    within 1 m, the interventions and the person's cost as mean and std over trials."""
    cdf = _merge_cdfs([r["cdf"] for r in rows], [max(r["length_m"], 1e-9) for r in rows])
    keys = ("within_1m_fraction", "interventions", "length_m", "cost_ratio")
    return {"cdf": cdf, "trials": len(rows), **mean_std(rows, keys)}


def adaptability_tasks(world: World, config) -> tuple[list[Task], bool]:
    """The adaptability trajectories and whether they run across the novel terrain: trajectories
    whose straight line crosses it and whose reference goes round it, as the paper puts the novel
    terrain in the robot's way; where the world has none (a small world whose patch lies against its
    edge), informative trajectories of the world instead, said so in the log and the report."""
    ev = config.eval
    try:
        return evaluation_tasks(world, config, ev.adapt_trajectories, ev.world_seed + 2, ev.trajectory_s,
                                across_class=NOVEL_CLASS), True
    except VrlpapError as e:
        log(f"adaptability: no trajectory across the novel terrain ({e}); informative trajectories instead")
        return evaluation_tasks(world, config, ev.adapt_trajectories, ev.world_seed + 2, ev.trajectory_s), False


def fine_tune(bench: Bench, trained: Trained) -> dict:
    """Step 5, first half: VRL-PAP fine-tuned on a few demos of a world with a novel terrain
    (`adaptation_demos`, `fine_tune_config`, the training demos replayed where eval.adapt_replay), into
    OUT/run_vrlpap_augmented. {"run", "calibration": its cost statistics, "metrics": how it was tuned}."""
    from vrlpap_jax.inference import load_run
    from vrlpap_jax.training import train

    config, ev = bench.config, bench.config.eval
    log(f"adaptability: {ev.adapt_demos} demos of <= {ev.adapt_demo_s:g} s in {ev.adapt_world}, fine-tuning")
    adapt_demos, adapt_worlds, demos_across = adaptation_demos(config)
    t = time.time()
    replay = trained.demos if ev.adapt_replay else ()
    is_free = demo_obstacle_checks([*adapt_demos, *replay], {**adapt_worlds, **trained.worlds})
    train(fine_tune_config(config), adapt_demos, bench.out / "run_vrlpap_augmented", init_run=trained.run_dir,
          replay_demos=replay, is_free=is_free)
    run = load_run(bench.out / "run_vrlpap_augmented")
    bench.timings["fine_tune_s"] = time.time() - t
    metrics = {"demos": len(adapt_demos), "demos_across_novel": demos_across,
               "driving_s": float(sum(d.duration_s for d in adapt_demos)),
               "wall_s": bench.timings["fine_tune_s"], "vis_steps": ev.adapt_steps,
               "cost_steps": ev.adapt_cost_steps, "joint_steps": ev.adapt_joint_steps,
               "replayed_demos": len(replay),
               "replay_share": config.train.replay_share if replay else 0.0,
               "anchor_weight": config.train.anchor_weight if replay else 0.0,
               "margin_cost": config.train.margin_cost,
               "new_margin_cost": config.train.new_margin_cost if replay else 0.0}
    return {"run": run, "calibration": cost_statistics(run.cost, run.params, trained.training_tiles),
            "metrics": metrics}


ADAPT_PLANNERS = ("initial", "augmented", "segmentation")


def adaptability(bench: Bench, trained: Trained, tuned: dict | None = None,
                 drive: tuple[str, ...] = ADAPT_PLANNERS) -> dict:
    """Step 5: the initial and the augmented planner (VRL-PAP after `fine_tune`; `tuned`: its result,
    when several worlds share one fine-tune) and segmentation across the novel terrain of the
    campus-novel world of eval.world_seed (`drive`: those of the three to run)."""
    config, ev = bench.config, bench.config.eval
    tuned = fine_tune(bench, trained) if tuned is None else tuned
    novel_world = eval_world(config, ev.adapt_world, ev.world_seed)
    tasks, across = adaptability_tasks(novel_world, config)
    stats = tuned["calibration"]
    vrlpap = trained.planners["vrlpap"]
    planners = {"initial": vrlpap,
                "augmented": Contender("augmented", vrlpap.planner, {"model": tuned["run"].params, **stats},
                                       carrot_m=vrlpap.carrot_m, calibration=stats),
                "segmentation": trained.planners["segmentation"]}
    runs = run_contenders(bench, "adaptability", novel_world, {name: planners[name] for name in drive}, tasks, 1,
                          ev.trajectory_s, bench.keys["adapt"])
    metrics = {}
    for name, res in runs.items():
        rows = [trial_metrics(r[0], t, novel_world, ev.within_m) for r, t in zip(res, tasks, strict=True)]
        metrics[name] = mean_std(rows, (*TABLE_METRICS, "novel_s", "reached"))
    metrics["fine_tune"] = tuned["metrics"]
    metrics["trajectories"] = {"count": len(tasks), "across_novel": across}
    return {"world": novel_world, "tasks": tasks, "runs": runs, "metrics": metrics, "run": tuned["run"],
            "calibration": stats}


def extended_run(bench: Bench, trained: Trained) -> dict:
    """Step 6: every planner once around a large park through sequential goals (the paper's 440 m run)."""
    config, ev = bench.config, bench.config.eval
    world, (task,), trials, seconds = driving_experiment(config, "extended", ev.world_seed)
    reference_m = polyline_length(task.reference)
    log(f"extended: {ev.extended_goals} goals, reference {reference_m:.0f} m")
    laps = run_contenders(bench, "extended", world, trained.planners, [task], trials, seconds, bench.keys["extended"])
    runs, metrics = {name: lap[0][0] for name, lap in laps.items()}, {}
    for name, run in runs.items():
        m = trial_metrics(run, task, world, ev.within_m)
        metrics[name] = {"length_m": run["driven_m"], "reference_length_m": reference_m, "goals": ev.extended_goals,
                         "reached_all": run["reached"], "interventions": run["interventions"],
                         "intervention_reasons": run["intervention_reasons"],
                         "lifted_at": lift_points(run).round(2).tolist(),  # where the operator stepped in
                         "within_1m_fraction": m["within_1m_fraction"], "duration_s": run["duration_s"],
                         "hausdorff_m": m["hausdorff_m"], "hausdorff_max_m": m["hausdorff_max_m"],
                         "off_path_s": m["off_path_s"], "cost_ratio": m["cost_ratio"], "cdf": m["cdf"],
                         # what a robot that drove its global route exactly would score
                         "route_within_1m_fraction": within_fraction(points_every(run["guide"], 0.1), task.reference,
                                                                     ev.within_m)}
    return {"world": world, "task": task, "runs": runs, "metrics": metrics}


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
