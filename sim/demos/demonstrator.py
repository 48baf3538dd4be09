"""The hidden-preference demonstrator: a "person" who plans by the world's hidden terrain costs and
drives the route imperfectly.

Planning (host, once per episode, NumPy + SciPy):
    grid = cost_grid(world, config)               # cost per metre per cell, inf where forbidden
    route = plan_route(grid, start_xy, goal_xy)   # cheapest 8-connected path (Dijkstra), smoothed
    episode = choose_episode(world, seed, config, episode_s)   # a non-trivial start/goal + route

Forbidden cells: unsafe terrain (flowers, shrubs) grown by the robot's half width plus the
driver's wobble, obstacles grown by the robot's footprint radius plus a margin, and the map edge.
A start/goal pair is kept only when the demo is informative for learning preferences: the
straight line between them is obstacle-free (a valid hypothesised path, docs/architecture.md),
costs at least `min_cost_ratio` times the route under the hidden costs, and the route leaves it
by at least `min_detour_m` (the triplet threshold T).

Driving (JAX, inside the simulation scan): `driver_command` is pure pursuit on the resampled
route (fixed number of points, padded with the goal) with human-like imperfection from a key:
an Ornstein-Uhlenbeck speed factor, a sinusoidal weave of random period and phase plus an OU
lateral offset of the look-ahead point, and slowing down in bends and near the goal.
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from flax import struct
from scipy import ndimage

from sim.config import DemonstratorConfig
from sim.world.jackal import constants
from sim.world.worlds import World, obstacle_distance, world_bounds
from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.geometry import polyline_length, resample_polyline

# Cells of zero hidden cost still cost this much per metre, so that among equally cheap routes the
# shortest wins (and Dijkstra never wanders).
LENGTH_COST_PER_M = 1e-3


# --------------------------------------------------------------------------- cost grid (host)


@dataclasses.dataclass(frozen=True)
class CostGrid:
    """Hidden cost per metre on the world's terrain grid, for planning (host NumPy).

    cost: (rows, cols) float64 cost per metre of each cell (blended over hybrid cells).
    forbidden: (rows, cols) bool, cells the robot's centre must not enter (unsafe terrain and
    obstacles, grown as the module docstring says, and a band along the map edge).
    Cell [r, c] covers origin_m + (c, r) * cell_m (sim.world.worlds convention).
    """

    cost: np.ndarray
    forbidden: np.ndarray
    origin_m: np.ndarray
    cell_m: float
    unsafe: np.ndarray  # (rows, cols) bool, unsafe terrain itself (not grown)
    obstacle_distance_m: np.ndarray  # (rows, cols) distance from cell centres to the nearest obstacle

    @property
    def shape(self) -> tuple[int, int]:
        return self.cost.shape

    def cell_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) int arrays of world points (..., 2), clamped to the grid."""
        rc = np.floor((np.asarray(xy, float) - self.origin_m) / self.cell_m).astype(int)
        rows, cols = self.shape
        return np.clip(rc[..., 1], 0, rows - 1), np.clip(rc[..., 0], 0, cols - 1)

    def centres(self) -> np.ndarray:
        """(rows, cols, 2) world coordinates of the cell centres."""
        rows, cols = self.shape
        c, r = np.meshgrid(np.arange(cols), np.arange(rows))
        return self.origin_m + (np.stack([c, r], -1) + 0.5) * self.cell_m

    def cost_at(self, xy: np.ndarray) -> np.ndarray:
        r, c = self.cell_of(xy)
        return self.cost[r, c]

    def forbidden_at(self, xy: np.ndarray) -> np.ndarray:
        r, c = self.cell_of(xy)
        return self.forbidden[r, c]


def cost_grid(world: World, config: DemonstratorConfig = DemonstratorConfig()) -> CostGrid:
    """The planning grid of an unbatched world (see CostGrid)."""
    a, b = np.asarray(world.class_map), np.asarray(world.blend_class)
    w = np.asarray(world.blend_weight, np.float64)
    costs = np.asarray(world.class_costs, np.float64)
    unsafe_class = np.asarray(world.unsafe)
    cost = (1 - w) * costs[a] + w * costs[b] + LENGTH_COST_PER_M
    # A hybrid cell with any unsafe share counts as unsafe for planning (stricter than the
    # world's is_unsafe_at, so routes keep clear of it).
    unsafe = unsafe_class[a] | (unsafe_class[b] & (w > 0))
    cell = float(world.cell_m)
    grow_unsafe_m = 0.5 * constants.CHASSIS_WIDTH_M + config.wobble_amplitude_m + config.lateral_noise_m
    near_unsafe = ndimage.distance_transform_edt(~unsafe) * cell < grow_unsafe_m + 0.5 * cell
    grid = CostGrid(cost, np.zeros_like(unsafe), np.asarray(world.origin_m, np.float64), cell, unsafe,
                    np.zeros(a.shape))
    centres = grid.centres()
    dist = np.asarray(jax.jit(obstacle_distance)(world, jnp.asarray(centres, jnp.float32)))
    near_obstacle = dist < constants.FOOTPRINT_RADIUS_M + config.obstacle_margin_m
    # Every cell reaching into the band along the edge (at least the footprint's radius wide),
    # counted in cells so that all four sides keep the same band.
    edge_band_m = max(constants.FOOTPRINT_RADIUS_M, config.edge_clearance_m)
    n = max(1, int(np.ceil(edge_band_m / cell - 1e-9)))
    near_edge = np.zeros_like(unsafe)
    near_edge[:n], near_edge[-n:], near_edge[:, :n], near_edge[:, -n:] = True, True, True, True
    return dataclasses.replace(grid, forbidden=near_unsafe | near_obstacle | near_edge, obstacle_distance_m=dist)


# --------------------------------------------------------------------------- routes (host)


@dataclasses.dataclass(frozen=True)
class PlannedRoute:
    """A route from start to goal: points (P, 2) world metres, spaced `spacing_m` apart, and its
    hidden cost (integral of cost per metre along it) and length."""

    points: np.ndarray
    cost: float
    length_m: float


def grid_graph(grid: CostGrid) -> scipy.sparse.csr_matrix:
    """8-connected graph over allowed cells; edge weight = length * mean cost of its two cells."""
    rows, cols = grid.shape
    allowed = ~grid.forbidden
    index = np.arange(rows * cols).reshape(rows, cols)
    src, dst, weight = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        r0, r1 = max(0, -dr), rows - max(0, dr)
        c0, c1 = max(0, -dc), cols - max(0, dc)
        a = (slice(r0, r1), slice(c0, c1))
        b = (slice(r0 + dr, r1 + dr), slice(c0 + dc, c1 + dc))
        ok = allowed[a] & allowed[b]
        length = grid.cell_m * np.hypot(dr, dc)
        w = length * 0.5 * (grid.cost[a] + grid.cost[b])
        src.append(index[a][ok])
        dst.append(index[b][ok])
        weight.append(w[ok])
    src, dst, weight = np.concatenate(src), np.concatenate(dst), np.concatenate(weight)
    n = rows * cols
    return scipy.sparse.csr_matrix((np.concatenate([weight, weight]), (np.concatenate([src, dst]),
                                                                      np.concatenate([dst, src]))), shape=(n, n))


def path_cost(grid: CostGrid, points: np.ndarray, step_m: float = 0.02) -> float:
    """Hidden cost of driving along a polyline: sum of cost-per-metre x length, sampled every step_m."""
    dense = resample_polyline(np.asarray(points, float), step_m)
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    mid = 0.5 * (dense[1:] + dense[:-1])
    return float(np.sum(grid.cost_at(mid) * seg))


def metres_on(grid: CostGrid, cells: np.ndarray, points: np.ndarray, step_m: float = 0.05) -> float:
    """Metres of a polyline over the cells where `cells` (rows, cols) is true, sampled every step_m."""
    dense = resample_polyline(np.asarray(points, float), step_m)
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    return float(np.sum(cells[grid.cell_of(0.5 * (dense[1:] + dense[:-1]))] * seg))


def segment_cost(grid: CostGrid, a: np.ndarray, b: np.ndarray, step_m: float) -> float:
    """Cost of the straight segment a-b: its length times the mean cost at its midpoints of
    ceil(length / step_m) equal pieces."""
    length = float(np.linalg.norm(b - a))
    k = max(1, int(np.ceil(length / step_m)))
    return float(np.mean(grid.cost_at(a + ((np.arange(k) + 0.5) / k)[:, None] * (b - a)))) * length


def string_pull(points: np.ndarray, grid: CostGrid, max_skip: int = 80, step_m: float | None = None,
                fine_path: bool = False, max_passes: int | None = None) -> np.ndarray:
    """String pulling: replaces stretches of the grid path by straight segments wherever the segment
    crosses no forbidden cell and costs no more than the stretch it replaces (so the route keeps
    to the same terrain but loses the 8-connected grid's 45-degree staircase). Shortcuts are sampled
    every step_m; the path's own segments at their midpoints, or every step_m too with fine_path
    (for coarse cells, where a segment's midpoint lies on the border of two cells).

    One pass reaches at most max_skip points ahead, so across open ground it leaves the staircase's
    long-range bends (a straight run, then a diagonal one): passes over the pulled vertices repeat
    until none is dropped (or max_passes ran), so a route crosses uniform ground in one straight
    line, as a person walks it."""
    step_m = 0.5 * grid.cell_m if step_m is None else step_m
    pulled, passes = _pull_once(points, grid, max_skip, step_m, fine_path), 1
    while max_passes is None or passes < max_passes:
        again = _pull_once(pulled, grid, max_skip, step_m, fine_path=True)  # long segments: sample them
        if len(again) == len(pulled):
            break
        pulled, passes = again, passes + 1
    return pulled


def _pull_once(points: np.ndarray, grid: CostGrid, max_skip: int, step_m: float, fine_path: bool) -> np.ndarray:
    """One greedy pass of `string_pull`: from each kept point, the furthest of the next max_skip points
    that a straight, free, no dearer segment reaches."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    if fine_path:
        cell_cost = np.array([segment_cost(grid, p, q, step_m) for p, q in itertools.pairwise(points)])
    else:
        cell_cost = grid.cost_at(0.5 * (points[1:] + points[:-1])) * seg
    along = np.concatenate([[0.0], np.cumsum(cell_cost)])  # path cost from the start to each point
    out = [points[0]]
    i, n = 0, len(points) - 1
    while i < n:
        j_best = i + 1
        for j in range(min(n, i + max_skip), i + 1, -1):
            length = float(np.linalg.norm(points[j] - points[i]))
            k = max(2, int(np.ceil(length / step_m)) + 1)
            line = points[i] + np.linspace(0.0, 1.0, k)[:, None] * (points[j] - points[i])
            if grid.forbidden_at(line).any():
                continue
            mid = 0.5 * (line[1:] + line[:-1])
            if np.sum(grid.cost_at(mid)) * length / (k - 1) <= (along[j] - along[i]) * (1 + 1e-9):
                j_best = j
                break
        out.append(points[j_best])
        i = j_best
    return np.asarray(out)


def plan_route(grid: CostGrid, start_xy, goal_xy, spacing_m: float = 0.1,
               graph: scipy.sparse.csr_matrix | None = None) -> PlannedRoute | None:
    """Cheapest route from start to goal under the hidden costs, or None if the goal is unreachable
    (or either end is forbidden). Dijkstra on the 8-connected grid, then string-pulled
    (`string_pull`: never costlier, never through forbidden cells) and resampled every spacing_m."""
    start_xy, goal_xy = np.asarray(start_xy, float), np.asarray(goal_xy, float)
    if grid.forbidden_at(start_xy) or grid.forbidden_at(goal_xy):
        return None
    graph = grid_graph(grid) if graph is None else graph
    rows, cols = grid.shape
    s = int(np.ravel_multi_index(grid.cell_of(start_xy), (rows, cols)))
    g = int(np.ravel_multi_index(grid.cell_of(goal_xy), (rows, cols)))
    dist, pred = scipy.sparse.csgraph.dijkstra(graph, indices=s, return_predecessors=True)
    if not np.isfinite(dist[g]):
        return None
    chain = [g]
    while chain[-1] != s:
        chain.append(int(pred[chain[-1]]))
    r, c = np.unravel_index(np.asarray(chain[::-1]), (rows, cols))
    cells = grid.origin_m + (np.stack([c, r], -1) + 0.5) * grid.cell_m
    raw = np.concatenate([start_xy[None], cells[1:-1], goal_xy[None]]) if len(cells) > 2 else np.stack(
        [start_xy, goal_xy])
    points = resample_polyline(string_pull(raw, grid), spacing_m)
    return PlannedRoute(points=points, cost=path_cost(grid, points), length_m=polyline_length(points))


def max_deviation(route: np.ndarray, start_xy, goal_xy) -> float:
    """Largest distance (m) of route points from the straight segment start-goal."""
    a, b = np.asarray(start_xy, float), np.asarray(goal_xy, float)
    d = b - a
    t = np.clip(((route - a) @ d) / max(float(d @ d), 1e-12), 0.0, 1.0)
    return float(np.max(np.linalg.norm(route - (a + t[:, None] * d), axis=1)))


# --------------------------------------------------------------------------- episodes (host)


@dataclasses.dataclass(frozen=True)
class Episode:
    """A chosen demo task: start and goal (2,), the planned route, and what makes it informative."""

    start_xy: np.ndarray
    goal_xy: np.ndarray
    route: PlannedRoute
    straight_cost: float  # hidden cost of the straight line start-goal
    straight_length_m: float
    deviation_m: float  # how far the route leaves the straight line
    kind: str = "detour"  # "detour" (informative), "straight" (the line is the route), "blocked" (an obstacle on it)

    @property
    def start_heading(self) -> float:
        """Heading (rad) of the route's first ~0.5 m, so the robot starts facing along it."""
        p = self.route.points
        d = p[min(len(p) - 1, 5)] - p[0]
        return float(np.arctan2(d[1], d[0]))


# A trajectory "across" a terrain: its straight line crosses at least this much of it, its ends
# are this far from it (reaching the goal must not need it), and the route drives on at most this
# share of that (it goes round).
MIN_ACROSS_M = 2.0
ACROSS_END_CLEARANCE_M = 1.5
AROUND_SHARE = 0.25
# Two kept pairs are the same task when both ends are this close; trajectories across a terrain
# must not share an end at all (else they cross it by nearly one line and count as one).
SAME_TASK_END_M = 1.0
ACROSS_DISTINCT_END_M = 3.0


def choose_episodes(world: World, seed: int, num: int, config: DemonstratorConfig, episode_s: float,
                    grid: CostGrid | None = None, coverage: ClassCoverage | None = None,
                    across: np.ndarray | None = None) -> list[Episode]:
    """`num` informative start/goal pairs with their routes in one world (deterministic under seed).

    Candidates (`candidate_pairs`): both ends on the world's cheap terrain, the straight line
    between them clear of obstacles and costlier per metre than the ends. Each is planned and kept
    if the straight line costs >= min_cost_ratio x the route, the route leaves it by
    >= min_detour_m and fits in max_route_fraction of the episode at cruise speed. Raises
    VrlpapError when too few pass. With `coverage` (plan_demos, when config.balance_classes) the
    choice is class-balanced instead (`choose_balanced`, `across` too) and `coverage` is updated. With `across`
    (rows, cols) bool, only pairs whose straight line crosses those cells for >= MIN_ACROSS_M, whose
    ends are ACROSS_END_CLEARANCE_M from them and whose route goes round them (on them for at most
    AROUND_SHARE of that) are kept, no two within ACROSS_DISTINCT_END_M at any end: trajectories that
    put a given terrain in the way (the adaptability experiment's, across the novel terrain).
    """
    grid = cost_grid(world, config) if grid is None else grid
    graph = grid_graph(grid)
    max_route_m = config.max_route_fraction * episode_s * config.cruise_speed_mps
    x0, y0, x1, y1 = world_bounds(world)
    max_straight = min(max_route_m / 1.15, 0.9 * np.hypot(x1 - x0, y1 - y0))
    min_straight = min(config.min_straight_m, 0.6 * max_straight)
    rng = np.random.default_rng([seed, 5393])
    if coverage is not None:
        return choose_balanced(world, grid, graph, rng, num, config, coverage, max_route_m, min_straight, max_straight,
                               across)
    found: list[Episode] = []
    planned = 0
    pairs = candidate_pairs(grid, rng, max(20_000, 50 * config.pair_attempts), min_straight, max_straight,
                            constants.FOOTPRINT_RADIUS_M + config.obstacle_margin_m, through=across)
    if across is not None:
        pairs = lines_across(grid, pairs, across)
    for start, goal in pairs:
        if any(_same_task(e, start, goal, across is not None) for e in found):
            continue
        planned += 1
        episode = _evaluate_pair(grid, graph, start, goal, config, max_route_m)
        if episode is not None and (across is None or _goes_round(grid, across, episode)):
            found.append(episode)
        if len(found) == num or planned >= config.pair_attempts:
            break
    if len(found) < num:
        raise VrlpapError(
            f"world {world.name!r} (seed {int(world.seed)}): found {len(found)} of {num} informative start/goal "
            f"pairs in {planned} planned candidates (straight line >= {config.min_cost_ratio}x the route's hidden "
            f"cost, detour >= {config.min_detour_m} m, route <= {max_route_m:.1f} m for a {episode_s:g} s "
            f"episode{', across the given cells' if across is not None else ''}); try a longer episode, a larger "
            "world or another seed")
    return found


def lines_across(grid: CostGrid, pairs: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """The (start, goal) pairs (N, 2, 2) whose straight line crosses `cells` (rows, cols) bool for at
    least MIN_ACROSS_M and whose ends are both ACROSS_END_CLEARANCE_M from them."""
    clear_m = ndimage.distance_transform_edt(~cells) * grid.cell_m
    keep = [metres_on(grid, cells, p) >= MIN_ACROSS_M and clear_m[grid.cell_of(p)].min() >= ACROSS_END_CLEARANCE_M
            for p in pairs]
    return np.asarray(pairs)[np.asarray(keep, bool)]


def _same_task(kept: Episode, start: np.ndarray, goal: np.ndarray, across: bool) -> bool:
    """Whether (start, goal) repeats a kept episode: both ends within SAME_TASK_END_M of its ends or,
    for trajectories across a terrain, any end within ACROSS_DISTINCT_END_M of either of its ends."""
    if not across:
        return bool(np.linalg.norm(kept.start_xy - start) < SAME_TASK_END_M
                    and np.linalg.norm(kept.goal_xy - goal) < SAME_TASK_END_M)
    ends = np.stack([kept.start_xy, kept.goal_xy])
    return bool(np.min(np.linalg.norm(ends[:, None] - np.stack([start, goal])[None], axis=-1)) < ACROSS_DISTINCT_END_M)


def _goes_round(grid: CostGrid, cells: np.ndarray, episode: Episode) -> bool:
    straight = metres_on(grid, cells, np.stack([episode.start_xy, episode.goal_xy]))
    return metres_on(grid, cells, episode.route.points) <= AROUND_SHARE * straight


def candidate_pairs(grid: CostGrid, rng: np.random.Generator, count: int, min_length_m: float,
                    max_length_m: float, clearance_m: float, kind: str = "detour", end_cost_quantile: float = 0.25,
                    shuffle: bool = False, through: np.ndarray | None = None) -> np.ndarray:
    """Up to `count` (start, goal) pairs (N, 2, 2), most promising first, from `count` random draws.

    Ends: allowed cells in the cheapest `end_cost_quantile` of the allowed terrain. Straight line:
    within the length limits, never leaving the map, and by `kind`: "detour", clear of obstacles
    by clearance_m and its mean cost per metre at least 1.5x the ends' (it crosses undesirable
    terrain); "straight", clear and on the ends' cheap terrain all along (the line is the route);
    "blocked", through an obstacle (BLOCKED_DEPTH_M deep, so odometry drift cannot clear it).
    Sorted by that cost contrast (shuffle: random order). With `through` (rows, cols) bool, each
    line is aimed through a random one of those cells and runs on past it.
    """
    allowed = ~grid.forbidden
    if not allowed.any():
        return np.zeros((0, 2, 2))
    cheap_cost = np.quantile(grid.cost[allowed], end_cost_quantile)
    r, c = np.nonzero(allowed & (grid.cost <= cheap_cost + 1e-9))
    cells = grid.origin_m + (np.stack([c, r], -1) + 0.5) * grid.cell_m
    a = cells[rng.integers(len(cells), size=count)] + rng.uniform(-0.5, 0.5, (count, 2)) * grid.cell_m
    angle = rng.uniform(-np.pi, np.pi, count)
    length = rng.uniform(min_length_m, max(max_length_m, min_length_m), count)
    if through is not None:
        if not through.any():
            return np.zeros((0, 2, 2))
        tr, tc = np.nonzero(through)
        pick = rng.integers(len(tr), size=count)
        aim = grid.origin_m + (np.stack([tc[pick], tr[pick]], -1) + 0.5) * grid.cell_m - a
        angle = np.arctan2(aim[:, 1], aim[:, 0])
        length = np.maximum(length, np.linalg.norm(aim, axis=1) + rng.uniform(0.0, 0.5 * max_length_m, count))
    b = a + np.stack([np.cos(angle), np.sin(angle)], -1) * length[:, None]
    t = np.linspace(0.0, 1.0, 64)[None, :, None]
    line = a[:, None] + t * (b - a)[:, None]
    rows, cols = grid.shape
    rc = np.floor((line - grid.origin_m) / grid.cell_m).astype(int)
    inside = np.all((rc[..., 0] >= 0) & (rc[..., 0] < cols) & (rc[..., 1] >= 0) & (rc[..., 1] < rows), axis=1)
    line_cost = grid.cost_at(line)
    closest = np.min(grid.obstacle_distance_m[grid.cell_of(line)], axis=1)
    clear = closest >= clearance_m
    ends_ok = ~grid.forbidden_at(b) & (grid.cost_at(b) <= cheap_cost + 1e-9)
    contrast = line_cost.mean(1) / np.maximum(0.5 * (line_cost[:, 0] + line_cost[:, -1]), 1e-6)
    shape_ok = {"detour": clear & (contrast >= 1.5),
                "straight": clear & np.all(line_cost <= cheap_cost + 1e-9, axis=1),
                "blocked": closest < -BLOCKED_DEPTH_M}[kind]
    ok = inside & ends_ok & shape_ok & (length <= max(max_length_m, min_length_m))
    order = rng.permutation(int(ok.sum())) if shuffle else np.argsort(-contrast[ok], kind="stable")
    return np.stack([a[ok], b[ok]], 1)[order]


def _evaluate_pair(grid, graph, start, goal, config: DemonstratorConfig, max_route_m: float) -> Episode | None:
    route = plan_route(grid, start, goal, config.route_spacing_m, graph)
    if route is None or route.length_m > max_route_m:
        return None
    straight = np.stack([start, goal])
    straight_cost = path_cost(grid, straight)
    deviation = max_deviation(route.points, start, goal)
    if straight_cost < config.min_cost_ratio * route.cost or deviation < config.min_detour_m:
        return None
    return Episode(start_xy=start, goal_xy=goal, route=route, straight_cost=straight_cost,
                   straight_length_m=float(np.linalg.norm(goal - start)), deviation_m=deviation)


# --------------------------------------------------------------------------- class-balanced choice (host)

# A "blocked" demo's straight line runs at least this far inside an obstacle footprint, so that
# mining's obstacle check (clearance 0 in the drifting odometry frame, sim/obstacle_checks.py)
# still finds it blocked after a few decimetres of drift.
BLOCKED_DEPTH_M = 0.1


@dataclasses.dataclass
class ClassCoverage:
    """Metres per terrain class name that the episodes chosen so far drive on (their routes) and
    avoid (their straight lines where farther than min_detour_m from the route: the ground mining
    will call dissimilar). plan_demos carries one across all worlds of a run."""

    driven_m: dict[str, float] = dataclasses.field(default_factory=dict)
    avoided_m: dict[str, float] = dataclasses.field(default_factory=dict)
    chosen: int = 0  # balanced episodes chosen so far (straight_every / blocked_every count these)

    def gain(self, driven: dict[str, float], avoided: dict[str, float], scale_m: float) -> float:
        """Diminishing-returns value of adding an episode: sum of log1p(m / scale) increments, so
        metres of a class seen little so far count more than metres of a common one."""
        def part(have, add):
            return sum(np.log1p((have.get(k, 0.0) + v) / scale_m) - np.log1p(have.get(k, 0.0) / scale_m)
                       for k, v in add.items())
        return float(part(self.driven_m, driven) + part(self.avoided_m, avoided))

    def add(self, driven: dict[str, float], avoided: dict[str, float]) -> None:
        for have, add in ((self.driven_m, driven), (self.avoided_m, avoided)):
            for k, v in add.items():
                have[k] = have.get(k, 0.0) + v
        self.chosen += 1

    def next_kind(self, config: DemonstratorConfig) -> str:
        """"straight", "blocked" or "detour": the kind of the next balanced episode."""
        i = self.chosen
        if config.straight_every and i % config.straight_every == config.straight_every - 1:
            return "straight"
        if config.blocked_every and i % config.blocked_every == max(config.blocked_every // 2 - 1, 0):
            return "blocked"
        return "detour"


def class_metres(world: World, grid: CostGrid, points: np.ndarray, step_m: float) -> dict[str, float]:
    """{class name: metres} of points (P, 2) sampled every step_m, by the class map's dominant class."""
    r, c = grid.cell_of(points)
    counts = np.bincount(np.asarray(world.class_map)[r, c], minlength=len(world.class_names))
    return {n: float(k * step_m) for n, k in zip(world.class_names, counts, strict=True) if k}


def episode_class_metres(world: World, grid: CostGrid, episode: Episode, separation_m: float,
                         step_m: float = 0.1) -> tuple[dict[str, float], dict[str, float]]:
    """(driven, avoided) {class: metres}: along the route, and along the straight line where it is
    farther than separation_m from the route."""
    from vrlpap_jax.triplets import distance_to_path

    route = resample_polyline(episode.route.points, step_m)
    line = resample_polyline(np.stack([episode.start_xy, episode.goal_xy]), step_m)
    far = line[distance_to_path(line, route) > separation_m]
    return class_metres(world, grid, route, step_m), class_metres(world, grid, far, step_m)


def _evaluate_kind(grid, graph, start, goal, config: DemonstratorConfig, max_route_m: float,
                   kind: str) -> Episode | None:
    """_evaluate_pair for detours; "straight": the route stays within min_detour_m of the line;
    "blocked": the route leaves it by >= min_detour_m (whatever the cost ratio)."""
    if kind == "detour":
        return _evaluate_pair(grid, graph, start, goal, config, max_route_m)
    route = plan_route(grid, start, goal, config.route_spacing_m, graph)
    if route is None or route.length_m > max_route_m:
        return None
    deviation = max_deviation(route.points, start, goal)
    if (deviation >= config.min_detour_m) != (kind == "blocked"):
        return None
    return Episode(start_xy=start, goal_xy=goal, route=route, straight_cost=path_cost(grid, np.stack([start, goal])),
                   straight_length_m=float(np.linalg.norm(goal - start)), deviation_m=deviation, kind=kind)


def choose_balanced(world: World, grid: CostGrid, graph, rng: np.random.Generator, num: int,
                    config: DemonstratorConfig, coverage: ClassCoverage, max_route_m: float, min_straight: float,
                    max_straight: float, across: np.ndarray | None = None) -> list[Episode]:
    """`num` episodes, each the best of up to balance_candidates planned pairs by coverage gain.

    The demonstrator knows the world's terrain (it is the person whose preferences are learned),
    so it may aim its demos at the classes taught least so far. Every `straight_every`-th episode
    is a straight-line route and every `blocked_every`-th one detours an obstacle (mining discards
    both: no shorter path, no obstacle-free one); a world without such a pair gives a detour instead.
    With `across` (rows, cols) bool, every episode is a detour across those cells as in
    `choose_episodes` (its line crosses them, its route goes round, no shared end): a person showing
    the robot one terrain, choosing among such demos by the same coverage gain.
    """
    found: list[Episode] = []
    for _ in range(num):
        kind = coverage.next_kind(config) if across is None else "detour"
        pool = []
        for k in dict.fromkeys((kind, "detour")):
            pool = _balanced_pool(world, grid, graph, rng, config, k, found, max_route_m, min_straight, max_straight,
                                  across)
            if pool:
                break
        if not pool:
            raise VrlpapError(f"world {world.name!r} (seed {int(world.seed)}): no {kind} or detour start/goal pair "
                              f"{'across the given cells ' if across is not None else ''}among "
                              f"{max(config.pair_attempts, config.balance_candidates)} planned candidates; try "
                              "a longer episode, a larger world or another seed")
        if pool[0][2] == "detour":
            episode, (driven, avoided), _ = max(pool, key=lambda p: coverage.gain(*p[1], config.balance_scale_m))
            coverage.add(driven, avoided)
        else:
            episode = pool[0][0]
            coverage.add({}, {})  # mining discards it: it teaches no class
        found.append(episode)
    return found


def _balanced_pool(world: World, grid: CostGrid, graph, rng: np.random.Generator, config: DemonstratorConfig,
                   kind: str, found: list[Episode], max_route_m: float, min_straight: float, max_straight: float,
                   across: np.ndarray | None) -> list[tuple[Episode, tuple[dict, dict], str]]:
    """The valid episodes of `kind` among one draw of candidates, with their (driven, avoided) class
    metres: at least balance_candidates planned for detours, more (up to pair_attempts) until one is
    valid; the first valid one for the other kinds."""
    clearance = constants.FOOTPRINT_RADIUS_M + config.obstacle_margin_m
    candidates = candidate_pairs(grid, rng, max(20_000, 50 * config.pair_attempts), min_straight, max_straight,
                                 clearance, kind=kind, end_cost_quantile=config.end_cost_quantile, shuffle=True,
                                 through=across)
    if across is not None:
        candidates = lines_across(grid, candidates, across)
    pool, planned = [], 0
    for start, goal in candidates:
        if (pool and (planned >= config.balance_candidates or kind != "detour")) or planned >= max(
                config.pair_attempts, config.balance_candidates):
            break
        if any(_same_task(e, start, goal, across is not None) for e in found):
            continue
        planned += 1
        episode = _evaluate_kind(grid, graph, start, goal, config, max_route_m, kind)
        if episode is not None and (across is None or _goes_round(grid, across, episode)):
            pool.append((episode, episode_class_metres(world, grid, episode, config.min_detour_m), kind))
    return pool


# --------------------------------------------------------------------------- driver (JAX)


@struct.dataclass
class Route:
    """A route as jitted code sees it: points (M, 2) world metres, spaced `spacing_m`, padded
    with the goal beyond num_points (so every episode of a batch has the same M)."""

    points: jax.Array
    num_points: jax.Array  # () int32

    @property
    def goal(self) -> jax.Array:
        return self.points[self.num_points - 1]


def pad_route(points: np.ndarray, max_points: int) -> Route:
    """Host: a PlannedRoute's points -> a fixed-size Route (raises if the route is longer)."""
    if len(points) > max_points:
        raise VrlpapError(f"route of {len(points)} points exceeds the {max_points} a batch holds")
    padded = np.concatenate([points, np.repeat(points[-1:], max_points - len(points), 0)])
    return Route(points=jnp.asarray(padded, jnp.float32), num_points=jnp.asarray(len(points), jnp.int32))


@struct.dataclass
class DriverState:
    """The person's state while driving: progress along the route and slowly varying moods."""

    index: jax.Array  # () int32, nearest route point reached so far
    speed_factor: jax.Array  # () OU deviation of the speed factor from 1
    lateral_offset: jax.Array  # () m, OU lateral offset of the aim point
    wobble_phase: jax.Array  # () rad
    wobble_rate: jax.Array  # () rad per second of the weave
    done: jax.Array  # () bool, the goal was reached


def driver_init(key: jax.Array, config: DemonstratorConfig) -> DriverState:
    """Fresh driver with a random weave period (+-30 %) and phase, and random initial moods."""
    period_key, phase_key, speed_key, lateral_key = jax.random.split(key, 4)
    period = config.wobble_period_s * jax.random.uniform(period_key, (), minval=0.7, maxval=1.3)
    return DriverState(
        index=jnp.zeros((), jnp.int32),
        speed_factor=config.speed_variation * jax.random.normal(speed_key, ()),
        lateral_offset=config.lateral_noise_m * jax.random.normal(lateral_key, ()),
        wobble_phase=jax.random.uniform(phase_key, (), minval=0.0, maxval=2 * jnp.pi),
        wobble_rate=2 * jnp.pi / period,
        done=jnp.zeros((), bool),
    )


def _ou_step(x, key, std, correlation_s, dt):
    """Ornstein-Uhlenbeck step with stationary std `std` and correlation time `correlation_s`."""
    a = jnp.exp(-dt / correlation_s)
    return a * x + std * jnp.sqrt(1 - a * a) * jax.random.normal(key, ())


# Route points searched ahead of the current index for the nearest one (limits the search, and
# keeps the driver from jumping across a route that doubles back).
SEARCH_WINDOW = 40


def driver_command(config: DemonstratorConfig, route: Route, driver: DriverState, pose: jax.Array,
                   key: jax.Array, dt_s: float) -> tuple[jax.Array, DriverState]:
    """One control period of the person: (v m/s, omega rad/s) (2,) and the next driver state.

    Pure pursuit: aim at the route point lookahead_m ahead of the nearest one, shifted sideways by
    the weave; curvature k = 2 y / L^2 of the aim point in the robot frame; speed = cruise x the
    OU speed factor, capped by sqrt(a_lat / |k|) in bends and by the distance to the goal.
    """
    speed_key, lateral_key = jax.random.split(key)
    M = route.points.shape[0]
    ahead = driver.index + jnp.arange(SEARCH_WINDOW)
    ahead = jnp.minimum(ahead, route.num_points - 1)
    d2 = jnp.sum((route.points[ahead] - pose[:2]) ** 2, axis=-1)
    index = jnp.maximum(driver.index, ahead[jnp.argmin(d2)])
    look = max(1, round(config.lookahead_m / config.route_spacing_m))
    aim_i = jnp.minimum(index + look, route.num_points - 1)
    aim = route.points[aim_i]
    tangent = route.points[jnp.minimum(aim_i + 1, M - 1)] - route.points[jnp.maximum(aim_i - 1, 0)]
    tangent = tangent / jnp.maximum(jnp.linalg.norm(tangent), 1e-6)
    normal = jnp.stack([-tangent[1], tangent[0]])
    phase = driver.wobble_phase + driver.wobble_rate * dt_s
    lateral = _ou_step(driver.lateral_offset, lateral_key, config.lateral_noise_m, config.speed_correlation_s, dt_s)
    goal = route.goal
    to_goal = jnp.linalg.norm(goal - pose[:2])
    # The weave fades out near the goal so that the person stops on it.
    fade = jnp.clip(to_goal / (2.0 * config.lookahead_m), 0.0, 1.0)
    aim = aim + normal * fade * (config.wobble_amplitude_m * jnp.sin(phase) + lateral)

    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    d = aim - pose[:2]
    x_r, y_r = c * d[0] + s * d[1], -s * d[0] + c * d[1]
    L2 = jnp.maximum(x_r * x_r + y_r * y_r, 1e-4)
    curvature = 2.0 * y_r / L2
    speed_factor = _ou_step(driver.speed_factor, speed_key, config.speed_variation, config.speed_correlation_s, dt_s)
    v = config.cruise_speed_mps * jnp.clip(1.0 + speed_factor, 0.5, 1.5)
    v = jnp.minimum(v, jnp.sqrt(config.max_lateral_accel_mps2 / jnp.maximum(jnp.abs(curvature), 1e-6)))
    v = jnp.minimum(v, 0.3 + 0.8 * to_goal)  # ease in to the goal
    # Aim behind the robot (start or a sharp bend): turn on the spot first.
    v = jnp.where(x_r < 0.1 * jnp.sqrt(L2), 0.0, v)
    omega = jnp.where(v > 0, v * curvature, 1.5 * jnp.sign(y_r + 1e-9))
    done = driver.done | (to_goal < config.goal_tolerance_m)
    command = jnp.where(done, jnp.zeros(2), jnp.stack([v, omega]))
    new = DriverState(index=index, speed_factor=speed_factor, lateral_offset=lateral, wobble_phase=phase,
                      wobble_rate=driver.wobble_rate, done=done)
    return command, new
