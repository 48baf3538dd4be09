"""Paper-sized experiment, for a GPU (configs/robot/full.py plus more demos and trials; the default's
demonstrations: class-balanced pairs, forked campus sidewalks, 4 training texture samples, the
evaluation's another, replayed and anchored fine-tuning) and the fine-tune the validation worlds chose
(demos across the novel terrain, then 1000 joint steps of f_vis and J_c: docs/preferences.md), with
the route pairs' views back-propagated through f_vis in the joint phase (the default holds them fixed
for its 30 min budget):

    vrlpap eval --out REPORT --config full
"""

from configs.experiment.default import EDGE_CLEARANCE_M, ROUTE  # the edge margin and routes chosen there
from configs.robot import full as robot
from sim.config import DemonstratorConfig, EvalConfig, ExperimentConfig, SimConfig


def get_config() -> ExperimentConfig:
    return ExperimentConfig.extend(
        robot.get_config(),
        sim=SimConfig(episode_s=60.0, num_worlds=16, texture_seed=2, texture_variants=4, forks=4,
                      demonstrator=DemonstratorConfig(balance_classes=True, balance_candidates=12,
                                                      end_cost_quantile=0.5, straight_every=12, blocked_every=12,
                                                      edge_clearance_m=EDGE_CLEARANCE_M)),
        eval=EvalConfig(train_demos=32, trajectories=4, trials=5, trajectory_s=90.0, park_trajectories=4,
                        adapt_demos=3, adapt_demo_s=20.0, adapt_steps=300, adapt_cost_steps=300, adapt_joint_steps=1000,
                        adapt_trajectories=4, adapt_replay=True, adapt_across=True, extended_world_size_m=140.0,
                        extended_s=900.0, texture_seed=1,
                        route=ROUTE),
    )
