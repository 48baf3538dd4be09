"""What `vrlpap plan` writes about one drive (a log of the closed loop, sim/eval/episode.py, with
pictures): the trajectory (npz, CSV), a summary (length, time, collisions, seconds on each terrain
class), a strip of BEV / cost map / arc pictures and the trajectory over the terrain map.

    log = drive(sim, world, planner, params, spec, inputs, camera)     # spec.pictures set
    write_outputs(out_dir, log, world, planner.config, start, goal, dt_s, extra)
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import cv2
import jax
import numpy as np

from sim.eval.episode import EpisodeLog
from sim.world.worlds import World, world_bounds, world_image, world_to_image_px
from vrlpap_jax.io.atomic import atomic_write_bytes, atomic_write_text
from vrlpap_jax.io.images import write_image
from vrlpap_jax.planner.viz import draw_costmap


def trim(log: EpisodeLog) -> EpisodeLog:
    """The log up to the tick that reached the goal (all of it if never)."""
    end = int(np.argmax(log.done)) + 1 if log.done.any() else len(log.done)
    return jax.tree.map(lambda x: np.asarray(x)[:end], log)


def summarise(log: EpisodeLog, world: World, start: np.ndarray, goal: np.ndarray, dt_s: float) -> dict:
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


def write_trajectory(out: Path, log: EpisodeLog, world: World) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, time_s=log.time_s, pose=log.pose, odom=log.odom,
                        command=log.command, terrain=log.terrain, collision=log.collision, chosen=log.pictures.chosen,
                        class_names=np.asarray(world.class_names))
    atomic_write_bytes(out / "trajectory.npz", buf.getvalue())
    lines = [["time_s", "x_m", "y_m", "theta_rad", "odom_x_m", "odom_y_m", "odom_theta_rad", "v_mps", "omega_radps",
              "terrain", "collision"]]
    for k in range(len(log.time_s)):
        lines.append([f"{log.time_s[k]:.3f}", *(f"{v:.4f}" for v in log.pose[k]), *(f"{v:.4f}" for v in log.odom[k]),
                      *(f"{v:.4f}" for v in log.command[k]), world.class_names[int(log.terrain[k])],
                      int(log.collision[k])])
    text = io.StringIO(newline="")
    csv.writer(text).writerows(lines)
    atomic_write_text(out / "trajectory.csv", text.getvalue())


def strip_image(log: EpisodeLog, planner_config, panels: int = 8, panel_px: int = 240) -> np.ndarray:
    """A video-like strip: `panels` ticks evenly spread over the drive, each a column of the
    BEV of the camera frame (top) and the local cost map with the arcs (bottom), labelled."""
    ticks = np.unique(np.linspace(0, len(log.time_s) - 1, min(panels, len(log.time_s))).round().astype(int))
    pictures = log.pictures
    vmax = float(np.max(pictures.costmap[pictures.seen])) if pictures.seen.any() else 1.0
    columns = []
    for k in ticks:
        bev = cv2.resize(pictures.bev[k], (panel_px, panel_px), interpolation=cv2.INTER_AREA)
        cm = draw_costmap(pictures.costmap[k], pictures.seen[k], planner_config, pictures.curvature[k],
                          pictures.length[k], pictures.free_length[k], int(pictures.chosen[k]), vmax=vmax, scale=4)
        cm = cv2.resize(cm, (panel_px, panel_px), interpolation=cv2.INTER_AREA)
        label = np.full((22, panel_px, 3), 255, np.uint8)
        v, w = log.command[k]
        cv2.putText(label, f"t={log.time_s[k]:.1f}s v={v:.2f} w={w:+.2f}", (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.42,
                    (0, 0, 0), 1, cv2.LINE_AA)
        columns.append(np.concatenate([label, bev, cm], axis=0))
        columns.append(np.full((columns[-1].shape[0], 4, 3), 255, np.uint8))
    return np.concatenate(columns[:-1], axis=1)


def map_image(log: EpisodeLog, world: World, start, goal, px_per_m: float | None = None) -> np.ndarray:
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


def write_outputs(out: Path, log: EpisodeLog, world: World, planner_config, start, goal, dt_s: float,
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
