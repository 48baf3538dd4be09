"""Paper-sized robot, for a GPU: the Azure-Kinect-like camera at 1280x720, 40 px patches at 1 cm, the
reference f_vis (Conv 32/64, Dense 3136-256-256-6) and J_c, large training batches; the default's
training method (configs/robot/default.py: route pairs with mirror images, softplus output,
label-free triplet balancing, never-driven ground in f_vis, anchored fine-tuning), phase lengths and
the planner's recovery.
Not run end to end here."""

import dataclasses

from configs.robot.default import RECOVERY
from vrlpap_jax.balance import BalanceConfig
from vrlpap_jax.config import RobotConfig
from vrlpap_jax.models import ModelConfig
from vrlpap_jax.planner.config import PlannerConfig
from vrlpap_jax.training import TrainConfig
from vrlpap_jax.triplets import TripletConfig


def get_config() -> RobotConfig:
    return dataclasses.replace(
        RobotConfig(),
        planner=PlannerConfig(weight_preference=8.0, **RECOVERY),
        model=ModelConfig(cost_output="softplus", cost_head_init="zero"),
        triplets=TripletConfig(route_pairs_per_demo=200, route_mirrors=True),
        train=TrainConfig(batch_size=4096, vis_steps=4000, cost_steps=4000, progress=False, route_weight=4.0,
                          undriven_weight=1.0, anchor_weight=1.0,
                          balance=BalanceConfig(clusters=8, power=0.5, undriven_rule="embedding",
                                                undriven_max_share=0.1)),
    )
