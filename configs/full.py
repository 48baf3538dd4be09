"""Paper-sized, for a GPU: the Azure-Kinect-like camera at 1280x720, 40 px patches at 1 cm, the
reference f_vis (Conv 32/64, Dense 3136-256-256-6) and J_c, more demos and trials.

    vrlpap eval --out REPORT --config full
"""

import dataclasses

from configs.base import Config
from sim.config import SimConfig
from sim.evaluation import EvalConfig
from vrlpap_jax.planner.config import PlannerConfig
from vrlpap_jax.training import TrainConfig


def get_config() -> Config:
    return dataclasses.replace(
        Config(),
        planner=PlannerConfig(weight_preference=8.0),
        train=TrainConfig(batch_size=4096, vis_steps=4000, cost_steps=2000, progress=False),
        sim=SimConfig(episode_s=60.0, num_worlds=16),
        eval=EvalConfig(train_demos=32, trajectories=4, trials=5, trajectory_s=90.0, park_trajectories=4,
                        adapt_demos=3, adapt_demo_s=20.0, adapt_steps=500, adapt_trajectories=4,
                        extended_world_size_m=100.0, extended_s=600.0),
    )
