"""The experiment config (a robot config plus `sim` and `eval`) and its two world-side sections:
the simulator's physics, the demonstrator and demo generation (`sim`), the evaluation (`eval`).

Built-in experiment configs are the modules `configs.experiment.<name>`; `load_experiment_config`
finds them like `vrlpap_jax.config.load_config` finds robot configs.

The camera that renders the frames is the robot's camera, `Config.camera` (calibration and
`image_scale`), so simulated demos and training see the same image size; it is not repeated here.
"""

from __future__ import annotations

import dataclasses
import typing

import numpy as np

from sim.eval.baselines import SegmentationConfig
from sim.eval.operator import OperatorConfig
from sim.eval.route import RouteConfig
from sim.world.lidar import LidarNoise
from sim.world.odometry import OdometryNoise
from sim.world.render import RenderSpec
from sim.world.worlds import WORLD_NAMES
from vrlpap_jax.config import RobotConfig, load_config
from vrlpap_jax.lidar import LidarSpec
from vrlpap_jax.validate import Relation, Rule, above, at_least, checked, each, one_of, within


@checked(within(0, 2, "cruise_speed_mps", low_open=True),
         at_least(0.0, "speed_variation", "wobble_amplitude_m", "lateral_noise_m", "obstacle_margin_m",
                  "edge_clearance_m", "min_detour_m"),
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
    # The robot's centre stays this far inside the map's edge (at least the footprint's radius, the
    # band kept when this is below it): a person keeps off a site's border, as the routes do
    # (eval.route.edge_clearance_m).
    edge_clearance_m: float = 0.0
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
    # A terrain class to put in every demo's way ("": none): each straight line crosses it and each
    # route goes round it (choose_episodes' `across`), as a person shows a robot one new terrain.
    across_class: str = ""


@checked(above(0, "world_size_m"),  # world: checked by sim.worlds.world_class_names before any work
         at_least(0, "max_obstacles", "forks", "planting_strips", "box_slots", "cylinder_slots", "wheel_speed_std"),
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

    world: str = "campus"  # world kind (sim.world.worlds.WORLD_NAMES: campus, park, campus-novel, park-novel)
    world_size_m: float | None = None  # side of the square world; None: the kind's default (40 m / 60 m)
    # Campus demo worlds: sidewalks that fork round a flower bed, one branch of another material (a
    # choice between sidewalks the plain campus never offers). Evaluation worlds never fork.
    forks: int = 0
    # Campus demo worlds: mulch strips along the sidewalks with flower clusters and drivable gaps
    # (mulch driven beside flowers avoided, a lesson the plain campus lacks). Evaluation worlds have none.
    planting_strips: int = 0
    max_obstacles: int = 64  # obstacle slots per world (sim.world.worlds.make_world)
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
    render: RenderSpec = RenderSpec()  # camera renderer settings, incl. exposure variation (sim/world/render.py)
    # The demos' 2-D scan; closed-loop runs give the simulator the planner's lidar instead
    # (sim.eval.episode.closed_loop_config), so an evaluation's config.json records the planner's beams.
    lidar: LidarSpec = LidarSpec(num_beams=180, angle_max_rad=float(np.pi * (1 - 2 / 180)))
    odometry: OdometryNoise = OdometryNoise()  # wheel-odometry drift, terrain-dependent slip (sim/world/odometry.py)
    lidar_noise: LidarNoise = LidarNoise()  # lidar range noise and dropouts, drawn per scan (sim/world/lidar.py)
    wheel_speed_std: float = 0.03  # each wheel's speed error per control period, relative to its command


@checked(each(one_of(WORLD_NAMES, "train_worlds"), non_empty=True),
         one_of(WORLD_NAMES, "adapt_world"),
         at_least(1, "train_demos", "trajectories", "trials", "park_trajectories", "adapt_demos", "adapt_cost_steps",
                  "adapt_trajectories", "extended_goals"),
         at_least(0, "adapt_steps", "adapt_joint_steps"),
         above(0, "trajectory_s", "carrot_m", "adapt_demo_s", "extended_world_size_m", "extended_s", "within_m",
               "goal_tolerance_m"))
@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """The closed-loop evaluation (`vrlpap eval`)."""

    train_worlds: tuple[str, ...] = ("campus", "park")  # world kinds of the training demos
    train_demos: int = 8  # demos per training world kind (each at most sim.episode_s long)
    world_seed: int = 777  # seed of the evaluation worlds (training worlds use other seeds)
    trajectories: int = 4  # evaluation trajectories in campus (Table 1)
    trials: int = 2  # trials per trajectory and planner (sensor noise, exposure, odometry and wheels differ)
    trajectory_s: float = 60.0  # time limit of one evaluation trajectory
    carrot_m: float = 6.0  # every planner: look-ahead of the carrot on its global route (chosen on validation worlds)
    route: RouteConfig = RouteConfig()  # the unannotated occupancy route of VRL-PAP, pure geometric, segmentation
    operator: OperatorConfig = OperatorConfig()  # interventions: collision, unsafe terrain, no progress
    segmentation: SegmentationConfig = SegmentationConfig()  # the supervised baseline's training
    park_trajectories: int = 2  # park trajectories for the distance CDF
    adapt_world: str = "campus-novel"  # world with a terrain the training never saw
    adapt_demos: int = 3  # fine-tuning demos in it (the paper: 3)
    adapt_demo_s: float = 20.0  # length limit of each, so the total stays <= 60 s
    adapt_steps: int = 300  # fine-tuning steps of f_vis (phase 1; 0: f_vis frozen)
    adapt_cost_steps: int = 300  # fine-tuning steps of J_c, f_vis frozen (phase 2)
    # Then steps of both networks (phase 3: L_vis + L_c, and L_a with replay): the cost loss moves the
    # new ground's embedding away from old ground that looks like it but is anchored cheap.
    adapt_joint_steps: int = 0
    adapt_replay: bool = False  # replay the training demos while fine-tuning (train.replay_share of the triplets)
    # The fine-tuning demos put the novel terrain in the way (sim.demonstrator.across_class), as a
    # person shows a robot a new terrain; off: chosen as the training demos are.
    adapt_across: bool = False
    adapt_trajectories: int = 2  # evaluation trajectories across the novel terrain
    extended_world_size_m: float = 140.0  # side of the park of the extended run (one lap around it)
    extended_goals: int = 4  # sequential goals of the extended run (4: the corners, back to the start)
    extended_min_reference_m: float = 440.0  # the lap's reference must be at least this long (the paper: 440 m)
    extended_s: float = 900.0  # time limit of the extended run
    within_m: float = 1.0  # "within 1 m of the reference"
    texture_seed: int | None = None  # texture seed of the evaluation worlds (None: sim.texture_seed, as training)
    goal_tolerance_m: float = 0.6  # a goal counts as reached this close (true position), every closed loop


@dataclasses.dataclass(frozen=True)
class ExperimentConfig(RobotConfig):
    """A robot config plus the world side: what `vrlpap demos`, `plan`, `eval` and `bench` take.
    It is a RobotConfig, so robot-side functions take it as it is."""

    sim: SimConfig = SimConfig()  # simulated worlds, physics, demonstrator, demo generation (above)
    eval: EvalConfig = EvalConfig()  # closed-loop evaluation, baselines and report (above)

    @classmethod
    def extend(cls, robot: RobotConfig, **sections) -> ExperimentConfig:
        """`robot`'s sections with `sections` (sim=..., eval=...) added."""
        return cls(**{f.name: getattr(robot, f.name) for f in dataclasses.fields(RobotConfig)}, **sections)


def load_experiment_config(name_or_path: str = "default", overrides: typing.Sequence[str] = ()) -> ExperimentConfig:
    """configs.experiment.<name>, a .py file or a saved config.json, with `overrides` applied. A robot
    config given here runs with the default sim and eval sections."""
    return load_config(name_or_path, overrides, config_type=ExperimentConfig, package="configs.experiment")
