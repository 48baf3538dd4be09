"""Settings of the simulator's physics, the demonstrator and demo generation (`Config.sim`).

The camera that renders the frames is the robot's camera, `Config.camera` (calibration and
`image_scale`), so simulated demos and training see the same image size; it is not repeated here.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from sim.odometry import OdometryNoise
from sim.render import RenderSpec
from vrlpap_jax.lidar import LidarSpec


@dataclasses.dataclass(frozen=True)
class DemonstratorConfig:
    """The hidden-preference driver: route choice and how imperfectly a person tracks it."""

    cruise_speed_mps: float = 1.2  # mean forward speed on straight stretches (top speed is 2 m/s)
    speed_variation: float = 0.15  # std of the slowly varying speed factor, relative to cruise
    speed_correlation_s: float = 4.0  # correlation time of the speed factor (Ornstein-Uhlenbeck)
    wobble_amplitude_m: float = 0.12  # amplitude of the lateral weave around the route
    wobble_period_s: float = 6.0  # mean period of the weave (each episode draws its own, +-30 %)
    lateral_noise_m: float = 0.05  # std of an extra slowly varying lateral offset (OU, same correlation)
    lookahead_m: float = 0.8  # pure-pursuit look-ahead distance along the route
    max_lateral_accel_mps2: float = 1.5  # slows down in bends so v^2 * curvature stays below this
    goal_tolerance_m: float = 0.4  # the demo ends when the robot is this close to the goal
    route_spacing_m: float = 0.1  # spacing of the resampled route points the tracker follows
    obstacle_margin_m: float = 0.15  # clearance kept from obstacles beyond the robot's radius
    min_straight_m: float = 6.0  # start and goal at least this far apart
    max_route_fraction: float = 0.75  # the route may take at most this share of the episode at cruise speed
    min_detour_m: float = 1.0  # the route must leave the straight line by at least this (the paper's T)
    min_cost_ratio: float = 1.3  # straight line must cost at least this many times the route
    pair_attempts: int = 400  # random start/goal pairs tried per episode before giving up
    # Class-balanced demo choice (plan_demos; evaluation tasks never use it). Off: the most
    # contrasting informative pair of each world. On: among `balance_candidates` planned pairs,
    # the one that adds most to the classes driven on and avoided least so far (sim.demonstrator).
    balance_classes: bool = False
    balance_candidates: int = 24  # pairs planned per balanced episode (each a Dijkstra over the world)
    balance_scale_m: float = 5.0  # metres of a class at which its next metres count half (log1p(m / scale))
    end_cost_quantile: float = 0.25  # ends on allowed cells at most this quantile of cost (balanced: wider)
    straight_every: int = 0  # every n-th balanced demo is one whose straight line IS the route (0: none)
    blocked_every: int = 0  # every n-th balanced demo detours an obstacle on its straight line (0: none)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Simulated worlds and demo generation (sim/)."""

    world: str = "campus"  # world kind (sim.worlds.WORLD_NAMES: campus, park, campus-novel, park-novel)
    world_size_m: float | None = None  # side of the square world; None: the kind's default (40 m / 60 m)
    max_obstacles: int = 64  # obstacle slots per world (sim.worlds.make_world)
    texture_px: int = 256  # texels a side of each class texture (power of two)
    # Texture samples of the demo worlds: world w of a run uses texture seed texture_seed + 2 (w %
    # texture_variants). Even seeds take photo textures from the top half of each photo, odd ones
    # from the bottom half (sim.textures.photo_sample); eval.texture_seed picks the evaluation's.
    texture_seed: int = 0
    texture_variants: int = 1
    terrain: tuple[str, ...] = ()  # NAME=FOLDER: a class's texture from a folder of top-down photos
    costs: tuple[str, ...] = ()  # NAME=VALUE: a class's hidden cost per metre (the demonstrator's)
    physics_hz: int = 100  # MJX physics rate (>= 100 Hz); must be a multiple of camera_hz
    camera_hz: int = 10  # camera frames per second; also the control rate of the driver
    episode_s: float = 60.0  # length of one episode (a demo ends earlier when its goal is reached)
    num_worlds: int = 4  # worlds simulated side by side (each its own seed); demos = worlds x episodes
    episodes_per_world: int = 1  # start/goal pairs per world, simulated side by side too
    frames_per_chunk: int = 20  # frames per jitted scan call: bounds device memory, paces the progress bar
    box_slots: int = 4  # physics geom slots for the boxes nearest the robot (benches, tables)
    cylinder_slots: int = 4  # physics geom slots for the cylinders nearest the robot (trees, bollards)
    frame_format: str = "png"  # on-disk frame encoding: png (lossless) or jpg
    pictures: bool = True  # write a picture per demo (route over the terrain map, a few frames)
    demonstrator: DemonstratorConfig = DemonstratorConfig()  # the hidden-preference driver
    render: RenderSpec = RenderSpec()  # camera renderer settings, incl. exposure variation (sim/render.py)
    lidar: LidarSpec = LidarSpec(num_beams=180, angle_max_rad=float(np.pi * (1 - 2 / 180)))  # 2-D scan
    odometry: OdometryNoise = OdometryNoise()  # wheel-odometry drift model (sim/odometry.py)
