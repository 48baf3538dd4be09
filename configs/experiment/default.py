"""The embedded default experiment: the main job (`vrlpap eval`) end to end in <= 30 minutes on a 2-core
CPU. The robot is configs/robot/default.py; here: 2 x 8 demos of <= 40 s, 4 evaluation trajectories x 2
trials, a 140 m park for the extended run (one lap, reference >= 440 m)."""

from configs.robot import default as robot
from sim.config import EvalConfig, ExperimentConfig, SimConfig


def get_config() -> ExperimentConfig:
    return ExperimentConfig.extend(
        robot.get_config(),
        sim=SimConfig(episode_s=40.0, num_worlds=4, texture_px=128),
        eval=EvalConfig(train_demos=8, trajectories=4, trials=2, trajectory_s=60.0, park_trajectories=2,
                        adapt_demos=3, adapt_demo_s=20.0, adapt_steps=300, adapt_trajectories=2,
                        extended_world_size_m=140.0, extended_s=900.0),
    )
