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
from vrlpap_jax.validate import Relation, Rule, above, at_least, checked, one_of, within


@checked(within(0, 2, "cruise_speed_mps", low_open=True),
         at_least(0.0, "speed_variation", "wobble_amplitude_m", "lateral_noise_m", "obstacle_margin_m", "min_detour_m"),
         above(0, "speed_correlation_s", "wobble_period_s", "lookahead_m", "max_lateral_accel_mps2",
               "goal_tolerance_m", "route_spacing_m", "min_straight_m"),
         within(0, 1, "max_route_fraction", low_open=True),
         at_least(1.0, "min_cost_ratio"),
         at_least(1, "pair_attempts"))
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


@checked(above(0, "world_size_m"),  # world: checked by sim.worlds.world_class_names before any work
         at_least(0, "max_obstacles", "box_slots", "cylinder_slots"),
         Rule(("texture_px",), lambda n: n >= 8 and n & (n - 1) == 0, "a power of two >= 8", refused=100),
         at_least(100, "physics_hz"),
         at_least(1, "camera_hz", "num_worlds", "episodes_per_world", "frames_per_chunk"),
         Relation("physics_hz", lambda s: s.physics_hz % s.camera_hz == 0,
                  lambda s: f"a whole multiple of camera_hz ({s.camera_hz})"),
         above(0, "episode_s"),
         one_of(("png", "jpg"), "frame_format"))
@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Simulated worlds and demo generation (sim/)."""

    world: str = "campus"  # world kind (sim.worlds.WORLD_NAMES: campus, park, campus-novel, park-novel)
    world_size_m: float | None = None  # side of the square world; None: the kind's default (40 m / 60 m)
    max_obstacles: int = 64  # obstacle slots per world (sim.worlds.make_world)
    texture_px: int = 256  # texels a side of each class texture (power of two)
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
