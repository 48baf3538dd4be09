"""Paper-sized experiment, for a GPU (configs/robot/full.py plus more demos and trials):

    vrlpap eval --out REPORT --config full
"""

from configs.robot import full as robot
from sim.config import EvalConfig, ExperimentConfig, SimConfig


def get_config() -> ExperimentConfig:
    return ExperimentConfig.extend(
        robot.get_config(),
        sim=SimConfig(episode_s=60.0, num_worlds=16),
        eval=EvalConfig(train_demos=32, trajectories=4, trials=5, trajectory_s=90.0, park_trajectories=4,
                        adapt_demos=3, adapt_demo_s=20.0, adapt_steps=500, adapt_cost_steps=1000, adapt_trajectories=4,
                        extended_world_size_m=140.0, extended_s=900.0),
    )
