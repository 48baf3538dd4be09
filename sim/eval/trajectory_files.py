"""`vrlpap plan`: the arc planner driving the simulated Jackal to a goal, with pictures.

One drive is a `lax.scan` over control ticks, run in jitted chunks so that progress shows and a
reached goal ends it early. Per tick the planner gets exactly what a robot would: the camera
frame, the lidar scan, the drifting odometry pose and the goal in its odometry frame; the log
adds ground truth (true pose, terrain, collisions) and small pictures for people (a BEV of the
frame the planner saw, its local cost map and its arcs). No safety operator: a collision is
counted, not undone.

    drive = make_drive(sim, world, planner, camera, spec)
    log = drive(params, start_pose, goal_xy, key)          # host loop over jitted chunks
    write_outputs(out_dir, log, world, planner.config, spec, ...)
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from sim.eval.episode import collides
from sim.world import env
from sim.world.worlds import World, terrain_at, world_bounds, world_image, world_to_image_px
from vrlpap_jax.camera import Camera
from vrlpap_jax.io.atomic import atomic_write_text
from vrlpap_jax.io.images import write_image
from vrlpap_jax.planner import Planner, local_costmap
from vrlpap_jax.planner.viz import draw_costmap
from vrlpap_jax.projection import BevSpec, base_to_world, warp_to_bev, world_to_base


@dataclasses.dataclass(frozen=True)
class DriveSpec:
    max_steps: int = 600  # control ticks (at the camera rate: 600 = 60 s at 10 Hz)
    chunk_steps: int = 50  # ticks per jitted call (progress granularity; the drive stops after the chunk
    # in which the goal is reached)
    goal_tolerance_m: float = 0.4  # the goal counts as reached this close (true position)
    bev: BevSpec = BevSpec(x_range_m=(0.5, 4.5), y_range_m=(-2.0, 2.0), resolution_m=0.05)  # logged BEV pictures
    map_size_m: float = 8.0  # side of the logged robot-frame cost map


class DriveLog(NamedTuple):
    """Per tick (T,): what the robot did and saw. Pictures are the ones behind the tick's command."""

    pose: np.ndarray  # (T, 3) true world pose after the tick
    odom: np.ndarray  # (T, 3) odometry pose the planner was given
    command: np.ndarray  # (T, 2) (v m/s, omega rad/s)
    terrain: np.ndarray  # (T,) int32 class under the robot after the tick
    collision: np.ndarray  # (T,) bool: the footprint touches an obstacle after the tick
    done: np.ndarray  # (T,) bool: the goal was reached at or before this tick
    time_s: np.ndarray  # (T,) simulated time after the tick
    bev: np.ndarray  # (T, rows, cols, 3) uint8 BEV of the frame the planner saw
    costmap: np.ndarray  # (T, M, M) float32 robot-frame cost map after the update
    seen: np.ndarray  # (T, M, M) bool
    curvature: np.ndarray  # (T, C)
    length: np.ndarray  # (T, C) arc lengths
    free_length: np.ndarray  # (T, C)
    chosen: np.ndarray  # (T,) int32 (-1: stopped)


def make_drive(sim: env.Sim, world: World, planner: Planner, camera: Camera,
               spec: DriveSpec) -> Callable[..., DriveLog]:
    """Host: a function (params, start (3,) world pose, goal (2,) world xy, key) -> DriveLog that
    runs the closed loop in jitted chunks of spec.chunk_steps ticks."""
    cfg = planner.config

    def chunk(params, goal, carry):
        """spec.chunk_steps ticks of the closed loop from `carry` = (sim state, observation,
        planner state, done)."""

        def tick(carry, _):
            state, obs, pstate, done = carry
            goal_odom = base_to_world(obs.odom_pose, world_to_base(obs.true_pose, goal))
            pstate, command = planner.step(params, pstate, obs.frame, obs.odom_pose, obs.scan, goal_odom)
            command = jnp.where(done, 0.0, command)
            bev, _ = warp_to_bev(camera, obs.frame, spec.bev)
            costs, seen = local_costmap(pstate.costmap, pstate.pose, cfg, spec.map_size_m)
            state, obs = env.step(sim, world, state, command)
            pose = obs.true_pose
            done = done | (jnp.linalg.norm(pose[:2] - goal) < spec.goal_tolerance_m)
            sc = pstate.scores
            log = (pose, pstate.pose, command, terrain_at(world, pose[:2]), collides(world, pose), done, obs.time_s,
                   bev, costs, seen, sc.curvature, sc.length, sc.free_length, sc.chosen)
            return (state, obs, pstate, done), log

        return jax.lax.scan(tick, carry, None, length=spec.chunk_steps)

    chunk_jit = jax.jit(chunk)
    reset_jit = jax.jit(lambda start, key: env.reset(sim, world, start, key))

    def drive(params, start, goal, key, progress: Callable[[str], None] | None = None) -> DriveLog:
        state, obs = reset_jit(jnp.asarray(start, jnp.float32), key)
        carry = (state, obs, planner.init(), jnp.asarray(False))
        goal = jnp.asarray(goal, jnp.float32)
        logs = []
        wall0 = time.perf_counter()
        for k in range(0, spec.max_steps, spec.chunk_steps):
            carry, log = chunk_jit(params, goal, carry)
            logs.append(jax.device_get(log))
            if progress:
                t = float(logs[-1][6][-1])
                d = float(np.linalg.norm(np.asarray(logs[-1][0][-1, :2]) - np.asarray(goal)))
                done_ticks = k + spec.chunk_steps
                rate = done_ticks / max(time.perf_counter() - wall0, 1e-9)  # includes the first chunk's compile
                eta = (spec.max_steps - done_ticks) / rate
                progress(f"tick {done_ticks}/{spec.max_steps}: t = {t:.1f} s, {d:.1f} m to the goal, "
                         f"{rate:.1f} ticks/s, at most {eta:.0f} s left")
            if bool(carry[3]):
                break
        fields = [np.concatenate([np.asarray(c[i]) for c in logs]) for i in range(len(DriveLog._fields))]
        return DriveLog(*fields)

    return drive


# --------------------------------------------------------------------------- outputs


def trim(log: DriveLog) -> DriveLog:
    """The log up to the tick that reached the goal (all of it if never)."""
    end = int(np.argmax(log.done)) + 1 if log.done.any() else len(log.done)
    return DriveLog(*(np.asarray(x)[:end] for x in log))


def summarise(log: DriveLog, world: World, start: np.ndarray, goal: np.ndarray, dt_s: float) -> dict:
    """Length, time, collisions and seconds on each terrain class of a trimmed log."""
    xy = np.concatenate([np.asarray(start, float)[None, :2], log.pose[:, :2]])
    onsets = int(np.sum(log.collision & ~np.concatenate([[False], log.collision[:-1]])))
    terrain_s = {name: float(np.sum(log.terrain == i) * dt_s) for i, name in enumerate(world.class_names)}
    return {
        "reached": bool(log.done.any()),
        "length_m": float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1))),
        "time_s": float(log.time_s[-1]) if len(log.time_s) else 0.0,
        "ticks": len(log.time_s),
        "final_distance_m": float(np.linalg.norm(log.pose[-1, :2] - np.asarray(goal))),
        "collisions": onsets,
        "collision_s": float(np.sum(log.collision) * dt_s),
        "stopped_s": float(np.sum(log.command[:, 0] == 0) * dt_s),
        "mean_speed_mps": float(np.mean(log.command[:, 0])),
        "terrain_s": {k: v for k, v in terrain_s.items() if v > 0},
        "terrain_hidden_cost_per_m": {name: float(world.class_costs[i]) for i, name in enumerate(world.class_names)},
        "start": [float(v) for v in start], "goal": [float(v) for v in goal],
    }


def write_trajectory(out: Path, log: DriveLog, world: World) -> None:
    np.savez_compressed(out / "trajectory.npz", time_s=log.time_s, pose=log.pose, odom=log.odom,
                        command=log.command, terrain=log.terrain, collision=log.collision, chosen=log.chosen,
                        class_names=np.asarray(world.class_names))
    lines = [["time_s", "x_m", "y_m", "theta_rad", "odom_x_m", "odom_y_m", "odom_theta_rad", "v_mps", "omega_radps",
              "terrain", "collision"]]
    for k in range(len(log.time_s)):
        lines.append([f"{log.time_s[k]:.3f}", *(f"{v:.4f}" for v in log.pose[k]), *(f"{v:.4f}" for v in log.odom[k]),
                      *(f"{v:.4f}" for v in log.command[k]), world.class_names[int(log.terrain[k])],
                      int(log.collision[k])])
    tmp = out / "trajectory.csv.tmp"
    with open(tmp, "w", newline="") as f:
        csv.writer(f).writerows(lines)
    tmp.replace(out / "trajectory.csv")


def strip_image(log: DriveLog, planner_config, panels: int = 8, panel_px: int = 240) -> np.ndarray:
    """A video-like strip: `panels` ticks evenly spread over the drive, each a column of the
    BEV of the camera frame (top) and the local cost map with the arcs (bottom), labelled."""
    ticks = np.unique(np.linspace(0, len(log.time_s) - 1, min(panels, len(log.time_s))).round().astype(int))
    vmax = float(np.max(log.costmap[log.seen])) if log.seen.any() else 1.0
    columns = []
    for k in ticks:
        bev = cv2.resize(log.bev[k], (panel_px, panel_px), interpolation=cv2.INTER_AREA)
        cm = draw_costmap(log.costmap[k], log.seen[k], planner_config, log.curvature[k], log.length[k],
                          log.free_length[k], int(log.chosen[k]), vmax=vmax, scale=4)
        cm = cv2.resize(cm, (panel_px, panel_px), interpolation=cv2.INTER_AREA)
        label = np.full((22, panel_px, 3), 255, np.uint8)
        v, w = log.command[k]
        cv2.putText(label, f"t={log.time_s[k]:.1f}s v={v:.2f} w={w:+.2f}", (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.42,
                    (0, 0, 0), 1, cv2.LINE_AA)
        columns.append(np.concatenate([label, bev, cm], axis=0))
        columns.append(np.full((columns[-1].shape[0], 4, 3), 255, np.uint8))
    return np.concatenate(columns[:-1], axis=1)


def map_image(log: DriveLog, world: World, start, goal, px_per_m: float | None = None) -> np.ndarray:
    """The trajectory over the world's terrain map: start green, goal red, collisions magenta.
    px_per_m: default about 800 pixels a side."""
    if px_per_m is None:
        x0, _, x1, _ = world_bounds(world)
        px_per_m = float(np.clip(800.0 / (x1 - x0), 2.0, 40.0))
    img = world_image(world, px_per_m)
    pts = np.round(world_to_image_px(world, log.pose[:, :2], px_per_m)).astype(np.int32)
    cv2.polylines(img, [pts], False, (255, 255, 255), 2, cv2.LINE_AA)
    cv2.polylines(img, [pts], False, (20, 60, 230), 1, cv2.LINE_AA)
    for p in pts[log.collision]:
        cv2.circle(img, tuple(int(v) for v in p), 3, (255, 0, 255), -1)
    for xy, colour in ((start[:2], (0, 200, 0)), (goal, (230, 0, 0))):
        p = np.round(world_to_image_px(world, np.asarray(xy), px_per_m)).astype(int)
        cv2.circle(img, (int(p[0]), int(p[1])), 6, colour, 2, cv2.LINE_AA)
    return img


def write_outputs(out: Path, log: DriveLog, world: World, planner_config, start, goal, dt_s: float,
                  extra: dict | None = None) -> dict:
    """Writes trajectory.npz/.csv, summary.json, strip.png and map.png into `out`; returns the summary."""
    out.mkdir(parents=True, exist_ok=True)
    log = trim(log)
    summary = {**summarise(log, world, np.asarray(start), np.asarray(goal), dt_s), **(extra or {})}
    write_trajectory(out, log, world)
    write_image(out / "strip.png", strip_image(log, planner_config))
    write_image(out / "map.png", map_image(log, world, np.asarray(start), np.asarray(goal)))
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    return summary
