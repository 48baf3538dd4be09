"""The planner step: sensors in, velocity command out, as one pure function.

    planner = make_planner(config.planner, camera, cost_fn, config.tiles)
    state = planner.init()
    step = jax.jit(planner.step)
    state, (v, omega) = step(params, state, image, odometry, scan, goal)

`Planner` holds only static settings (Hydrax style); `PlannerState` is a pytree (cost map,
previous pose and command, the last tick's arc scores for inspection), so `jax.vmap(planner.step,
in_axes=(None, 0, 0, 0, 0, 0))` plans for many robots at once.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vrlpap_jax.camera import Camera
from vrlpap_jax.errors import CalibrationError, VrlpapError
from vrlpap_jax.geometry import base_to_world, world_to_base, wrap_angle
from vrlpap_jax.lidar import scan_to_points
from vrlpap_jax.planner.arcs import arc_length, arc_pose, arc_samples, candidates
from vrlpap_jax.planner.config import PlannerConfig, validate_planner_config
from vrlpap_jax.planner.costmap import CostMap, init_costmap, lookup, recentre, update_from_tiles
from vrlpap_jax.planner.costs import blur_neighbours, clearance, free_path_length, preference_cost, progress_cost
from vrlpap_jax.planner.speed import next_speed, speed_cap
from vrlpap_jax.projection import TileSpec, extract_patches, tile_frame

# cost_fn(params, patches (N, S, S, 3) uint8) -> (N,) costs >= 0
CostFn = Callable[[object, jax.Array], jax.Array]

# Positions farther than this from the odometry origin (metres) are clamped: float32 keeps
# ~1 cm resolution up to here and the cost-map cell indices stay far inside int32.
MAX_POSITION_M = 1e5
# Slower than this the robot counts as stopped: a turn on the spot may start (float braking leaves ~1e-8).
STOPPED_MPS = 1e-3


@struct.dataclass
class ArcScores:
    """Every candidate's terms at the last tick (num_candidates,) each; chosen (): its index
    (-1 while stopped, or at the goal); free (): any arc was free."""

    curvature: jax.Array
    length: jax.Array
    free_length: jax.Array
    progress: jax.Array
    free_path: jax.Array
    clearance: jax.Array
    preference: jax.Array
    total: jax.Array
    chosen: jax.Array
    free: jax.Array


@struct.dataclass
class PlannerState:
    """costmap: CostMap; pose: (3,) odometry pose at the last tick; command: (2,) last (v, omega);
    started: () False until the first tick; scores: ArcScores of the last tick; backup_left_m: ()
    metres still to back up (config.backup_m); turning: () turning on the spot after a backup."""

    costmap: CostMap
    pose: jax.Array
    command: jax.Array
    started: jax.Array
    scores: ArcScores
    backup_left_m: jax.Array
    turning: jax.Array


def evaluate_arcs(config: PlannerConfig, points: jax.Array, hit: jax.Array, goal_base: jax.Array,
                  sample_cost: Callable[[jax.Array], jax.Array] | None) -> ArcScores:
    """Scores all candidates (vmapped), blurs J_p over neighbour arcs, picks the cheapest free one.

    points: (P, 2) base-frame obstacle points, hit: (P,); goal_base: (2,); sample_cost maps
    base-frame points (K, 2) to cost-map values (K,), None in geometric mode.
    """
    cand = candidates(config)
    front, rear, half_width = config.footprint_box

    def one(curvature, option_speed):
        length = arc_length(config, curvature, option_speed, goal_base)
        free = free_path_length(curvature, points, hit, (front, rear, half_width), length)
        end = arc_pose(curvature, free)[:2]
        cl = clearance(curvature, points, hit, half_width, free, config.clearance_max_m)
        if sample_cost is None:
            pref = jnp.zeros(())
        else:
            xy, s = arc_samples(curvature, length, config.samples_per_arc)
            pref = preference_cost(sample_cost(xy), s, config.discount)
        return length, free, progress_cost(end, goal_base), cl, pref

    curv, speeds = jnp.asarray(cand.curvature), jnp.asarray(cand.speed_cap)
    length, free, progress, cl, pref = jax.vmap(one)(curv, speeds)
    if config.arc_blur > 0 and sample_cost is not None:
        pref = blur_neighbours(pref.reshape(len(config.speed_options), config.num_arcs), config.arc_blur).ravel()
    free_path = config.horizon_m - free
    clear_cost = config.clearance_max_m - cl
    total = (config.weight_progress * progress + config.weight_free_path * free_path
             + config.weight_clearance * clear_cost + config.weight_preference * pref)
    is_free = (free >= jnp.minimum(config.min_free_length_m, length)) & (length > 0)
    total = jnp.where(jnp.isfinite(total), total, jnp.finfo(jnp.float32).max)
    chosen = jnp.argmin(jnp.where(is_free, total, jnp.inf)).astype(jnp.int32)
    any_free = jnp.any(is_free)
    return ArcScores(curv, length, free, progress, free_path, cl, pref, total,
                     jnp.where(any_free, chosen, -1), any_free)


def _empty_scores(config: PlannerConfig) -> ArcScores:
    z = jnp.zeros(config.num_candidates, jnp.float32)
    return ArcScores(jnp.asarray(candidates(config).curvature), z, z, z, z, z, z, z, jnp.asarray(-1, jnp.int32),
                     jnp.asarray(False))


def _sanitise_pose(pose: jax.Array) -> jax.Array:
    pose = jnp.nan_to_num(jnp.asarray(pose, jnp.float32))
    xy = jnp.clip(pose[:2], -MAX_POSITION_M, MAX_POSITION_M)
    theta = wrap_angle(pose[2])
    return jnp.concatenate([xy, theta[None]])


@dataclasses.dataclass(frozen=True, eq=False)
class Planner:
    """Static settings of the planner; `step` is pure and meant to be jitted by the caller.

    cost_fn None (or config.geometric) plans without J_p: the geometric baseline.
    """

    config: PlannerConfig
    camera: Camera | None
    cost_fn: CostFn | None = None
    tiles: TileSpec = TileSpec()
    # Indices of the tiles the camera can see at all (validity depends on the camera and the
    # tile grid, never on the pixels): only these are cut and scored. None: every tile.
    visible_tiles: tuple[int, ...] | None = None

    @property
    def geometric(self) -> bool:
        return self.cost_fn is None or self.config.geometric or self.camera is None

    def init(self) -> PlannerState:
        return PlannerState(costmap=init_costmap(self.config), pose=jnp.zeros(3, jnp.float32),
                            command=jnp.zeros(2, jnp.float32), started=jnp.asarray(False),
                            scores=_empty_scores(self.config), backup_left_m=jnp.zeros((), jnp.float32),
                            turning=jnp.asarray(False))

    def update_costmap(self, params, costmap: CostMap, image: jax.Array, pose: jax.Array) -> CostMap:
        """Scores every valid patch of the frame with cost_fn and writes them into the map."""
        ids = np.arange(len(self.tiles.centres())) if self.visible_tiles is None else np.asarray(self.visible_tiles)
        centres = self.tiles.centres()[ids]
        poses = jnp.asarray(np.concatenate([centres, np.zeros_like(centres[:, :1])], axis=-1))
        patches, validity = extract_patches(self.camera, image, jnp.zeros(3), poses, self.tiles.patch)
        costs = self.cost_fn(params, patches).reshape(-1).astype(jnp.float32)
        costs = jnp.maximum(jnp.nan_to_num(costs, nan=self.config.uncertainty_cost), 0.0)
        num_tiles = len(self.tiles.centres())
        all_costs = jnp.zeros(num_tiles, jnp.float32).at[ids].set(costs)
        valid = jnp.zeros(num_tiles, bool).at[ids].set(validity >= self.tiles.patch.min_validity)
        return update_from_tiles(costmap, all_costs, valid, pose, self.tiles, self.config)

    def step(self, params, state: PlannerState, image: jax.Array, odometry: jax.Array, scan: jax.Array,
             goal: jax.Array) -> tuple[PlannerState, jax.Array]:
        """One control tick.

        params: cost_fn's parameters (ignored in geometric mode). image: (H, W, 3) uint8 raw camera
        frame. odometry: (3,) base pose (x, y, theta) in the odometry frame. scan: (num_beams,)
        lidar ranges on config.lidar's beams (misses: inf, NaN or >= range_max). goal: (2,)
        odometry-frame goal. Returns the new state and command (2,) = (v m/s, omega rad/s).
        """
        cfg = self.config
        self._check_shapes(image, scan)
        pose = _sanitise_pose(odometry)
        goal = jnp.clip(jnp.nan_to_num(jnp.asarray(goal, jnp.float32)), -MAX_POSITION_M, MAX_POSITION_M)
        costmap = recentre(state.costmap, pose[:2], cfg)
        if self.geometric:
            sample_cost = None
        else:
            costmap = self.update_costmap(params, costmap, image, pose)

            def sample_cost(xy_base):
                return lookup(costmap, base_to_world(pose, xy_base), cfg)

        points, hit = scan_to_points(cfg.lidar, jnp.asarray(scan, jnp.float32))
        goal_base = world_to_base(pose, goal)
        scores = evaluate_arcs(cfg, points, hit, goal_base, sample_cost)
        command, backup_left, turning = self.recover(state, scores, points, hit, goal_base,
                                                     self.command(state.command[0], scores, goal_base))
        scores = scores.replace(chosen=jnp.where(command[0] > 0, scores.chosen, -1))
        new_state = PlannerState(costmap=costmap, pose=pose, command=command, started=jnp.asarray(True),
                                 scores=scores, backup_left_m=backup_left, turning=turning)
        return new_state, command

    def _check_shapes(self, image, scan) -> None:
        """Trace-time checks (shapes are static): a clear error instead of silent garbage."""
        if np.shape(scan) != (self.config.lidar.num_beams,):
            raise VrlpapError(f"plan_step scan: expected ({self.config.lidar.num_beams},) ranges on planner.lidar's "
                              f"beams, got shape {tuple(np.shape(scan))}")
        if not self.geometric and tuple(np.shape(image)) != (self.camera.height, self.camera.width, 3):
            raise VrlpapError(f"plan_step image: expected ({self.camera.height}, {self.camera.width}, 3) for the "
                              f"planner's camera, got shape {tuple(np.shape(image))}")

    def command(self, v_now: jax.Array, scores: ArcScores, goal_base: jax.Array) -> jax.Array:
        """(v, omega) (2,) along the chosen arc; (0, 0) when no arc is free or at the goal."""
        cfg = self.config
        k = jnp.maximum(scores.chosen, 0)
        curvature = scores.curvature[k]
        v_cap = speed_cap(curvature, jnp.asarray(candidates(cfg).speed_cap)[k], cfg.max_angular_speed_radps)
        v = next_speed(v_now, scores.free_length[k], v_cap, cfg.max_accel_mps2, cfg.max_decel_mps2,
                       cfg.control_period_s)
        go = scores.free & (jnp.linalg.norm(goal_base) > cfg.goal_tolerance_m)
        v = jnp.where(go, v, 0.0)
        return jnp.stack([v, v * curvature]).astype(jnp.float32)

    def recover(self, state: PlannerState, scores: ArcScores, points: jax.Array, hit: jax.Array,
                goal_base: jax.Array, forward: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(command (2,), metres still to back up (), turning ()): what the robot does instead of
        `forward` when planning forward cannot help.

        - Backup: once no forward arc is free, back straight up for config.backup_m while the rear
          is free. It starts from standstill (a tick after the forward command stopped) with the
          same speed profile, braking within the free length behind.
        - Turn on the spot towards the goal, after a backup or once the goal lies more than
          config.turn_beyond_rad off the heading, until its bearing is within config.turn_within_rad,
          while nothing lies within the footprint's reach. Moving forward, the robot first brakes
          along the chosen arc.
        """
        cfg = self.config
        backs_up, turns_to_goal = cfg.backup_m > 0, cfg.turn_beyond_rad < math.pi
        if not (backs_up or turns_to_goal):  # static: without a recovery the tick does none of its work
            return forward, jnp.zeros((), jnp.float32), jnp.asarray(False)
        front, rear, half_width = cfg.footprint_box
        at_goal = jnp.linalg.norm(goal_base) <= cfg.goal_tolerance_m
        if backs_up:
            stuck = ~scores.free & ~at_goal & (state.backup_left_m <= 0) & ~state.turning
            left = jnp.where(stuck, cfg.backup_m, state.backup_left_m)
            # Backing up is driving the straight arc forward in the mirrored scan with the box mirrored;
            # points ahead of the centre (one may lie inside the margin at the front) it moves away from.
            behind = free_path_length(jnp.zeros(()), points * jnp.asarray([-1.0, 1.0]), hit & (points[:, 0] <= 0),
                                      (rear, front, half_width), left)
            back_speed = next_speed(-state.command[0], behind, jnp.asarray(cfg.backup_speed_mps), cfg.max_accel_mps2,
                                    cfg.max_decel_mps2, cfg.control_period_s)
            reversing = ((left >= cfg.min_free_length_m) & ~at_goal & (state.command[0] <= 0)
                         & (behind >= cfg.min_free_length_m) & (back_speed > 0))
            left_next = jnp.where(reversing, left - back_speed * cfg.control_period_s, 0.0)
            backed_up = reversing & (left_next < cfg.min_free_length_m)
        else:
            back_speed = left_next = jnp.zeros(())
            reversing = backed_up = jnp.asarray(False)
        # A turn on the spot sweeps the circle through the footprint's corners: free if it is empty.
        reach = float(np.hypot(max(front, rear), half_width))
        can_turn = ~jnp.any(hit & (jnp.linalg.norm(points, axis=-1) <= reach))
        bearing = jnp.arctan2(goal_base[1], goal_base[0])
        goal_behind = jnp.abs(bearing) > cfg.turn_beyond_rad
        turning = ((state.turning | goal_behind) & ~reversing & ~at_goal & can_turn
                   & (jnp.abs(bearing) > cfg.turn_within_rad))
        # Braking along the chosen arc: `forward` scaled down, its curvature kept.
        braked = jnp.maximum(state.command[0] - cfg.max_decel_mps2 * cfg.control_period_s, 0.0)
        brake = forward * jnp.minimum(braked / jnp.maximum(forward[0], 1e-6), 1.0)
        spin = jnp.stack([jnp.zeros(()), jnp.sign(bearing) * cfg.turn_speed_radps])
        turn = jnp.where(state.command[0] > STOPPED_MPS, brake, spin)
        command = jnp.where(reversing, jnp.stack([-back_speed, jnp.zeros(())]), jnp.where(turning, turn, forward))
        return command.astype(jnp.float32), left_next.astype(jnp.float32), turning | backed_up


def make_planner(config: PlannerConfig, camera: Camera | None, cost_fn: CostFn | None = None,
                 tiles: TileSpec | None = None) -> Planner:
    """Builds the planner once. camera: the robot's Camera (None: geometric only); tiles: the patch
    grid cut from each frame (a robot config's `tiles`)."""
    validate_planner_config(config)
    tiles = tiles or TileSpec()
    visible = None if camera is None else visible_tile_ids(camera, tiles)
    if cost_fn is not None and not config.geometric and not visible:
        raise CalibrationError(
            f"the camera sees none of the {tiles.grid_shape[0]}x{tiles.grid_shape[1]} cost tiles (x {tiles.x_range_m} "
            f"m, y {tiles.y_range_m} m) with validity >= {tiles.patch.min_validity}: the learned cost would never be "
            "read (check the camera's height_m and pitch_deg, or the tiles section of the config)")
    return Planner(config=config, camera=camera, cost_fn=cost_fn, tiles=tiles, visible_tiles=visible)


def visible_tile_ids(camera: Camera, tiles: TileSpec) -> tuple[int, ...]:
    """Indices of the tiles whose validity reaches tiles.patch.min_validity for this camera."""
    blank = jnp.zeros((camera.height, camera.width, 3), jnp.uint8)
    validity = np.asarray(jax.jit(tile_frame, static_argnums=2)(camera, blank, tiles).validity)
    return tuple(int(k) for k in np.flatnonzero(validity >= tiles.patch.min_validity))
