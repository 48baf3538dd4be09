"""CI-sized experiment: configs/robot/tiny.py in 20 m worlds with short episodes, 2 demos, 1 trial."""

from configs.robot import tiny as robot
from sim.config import DemonstratorConfig, EvalConfig, ExperimentConfig, SimConfig
from sim.eval.baselines import SegmentationConfig


def get_config() -> ExperimentConfig:
    return ExperimentConfig.extend(
        robot.get_config(),
        sim=SimConfig(world_size_m=20.0, max_obstacles=16, texture_px=64, episode_s=15.0, num_worlds=2,
                      frames_per_chunk=25, demonstrator=DemonstratorConfig(min_straight_m=4.0, pair_attempts=60)),
        eval=EvalConfig(train_demos=2, trajectories=2, trials=1, trajectory_s=20.0, park_trajectories=1,
                        adapt_demos=3, adapt_demo_s=10.0, adapt_steps=30, adapt_cost_steps=30, adapt_trajectories=1,
                        extended_world_size_m=40.0, extended_min_reference_m=0.0, extended_s=90.0,
                        segmentation=SegmentationConfig(steps=60, batch_size=64, worlds_per_kind=1,
                                                        frames_per_world=12)),
    )
