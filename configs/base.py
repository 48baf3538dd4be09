"""The project-wide config type that every file in configs/ returns.

Each section is the config dataclass of the module that uses it, with its fields commented
there; the files next to this one only choose values.
"""

import dataclasses

from sim.config import SimConfig
from sim.evaluation import EvalConfig
from vrlpap_jax.calibration import CameraConfig
from vrlpap_jax.io.bags import BagImportConfig
from vrlpap_jax.models import ModelConfig
from vrlpap_jax.planner.config import PlannerConfig
from vrlpap_jax.projection import BevSpec, TileSpec
from vrlpap_jax.training import TrainConfig
from vrlpap_jax.triplets import TripletConfig


@dataclasses.dataclass(frozen=True)
class Config:
    seed: int = 0  # root of every random key in a run
    camera: CameraConfig = CameraConfig()  # the robot's camera (vrlpap_jax/calibration.py)
    bev: BevSpec = BevSpec()  # bird's-eye views for people to look at (vrlpap_jax/projection.py)
    tiles: TileSpec = TileSpec()  # patch size and the per-frame tile grid (vrlpap_jax/projection.py)
    planner: PlannerConfig = PlannerConfig()  # arcs, costs, robot limits, cost map (vrlpap_jax/planner/config.py)
    model: ModelConfig = ModelConfig()  # f_vis and J_c dimensions (vrlpap_jax/models.py)
    triplets: TripletConfig = TripletConfig()  # triplet mining from demos (vrlpap_jax/triplets.py)
    train: TrainConfig = TrainConfig()  # losses, optimiser, steps, checkpoints (vrlpap_jax/training.py)
    bag_import: BagImportConfig = BagImportConfig()  # ROS bag -> demos: rate, clocks, splits (vrlpap_jax/io/bags.py)
    sim: SimConfig = SimConfig()  # simulated worlds, physics, demonstrator, demo generation (sim/config.py)
    eval: EvalConfig = EvalConfig()  # closed-loop evaluation, baselines and report (sim/evaluation.py)
