"""Paper-sized robot, for a GPU: the Azure-Kinect-like camera at 1280x720, 40 px patches at 1 cm, the
reference f_vis (Conv 32/64, Dense 3136-256-256-6) and J_c, large training batches; route pairs and the
softplus cost output as in the default (configs/robot/default.py)."""

import dataclasses

from vrlpap_jax.config import RobotConfig
from vrlpap_jax.models import ModelConfig
from vrlpap_jax.planner.config import PlannerConfig
from vrlpap_jax.training import TrainConfig
from vrlpap_jax.triplets import TripletConfig


def get_config() -> RobotConfig:
    return dataclasses.replace(
        RobotConfig(),
        planner=PlannerConfig(weight_preference=8.0),
        model=ModelConfig(cost_output="softplus"),
        triplets=TripletConfig(route_pairs_per_demo=200),
        train=TrainConfig(batch_size=4096, vis_steps=4000, cost_steps=2000, progress=False, route_weight=4.0),
    )
