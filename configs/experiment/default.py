"""The embedded default experiment: the main job (`vrlpap eval`) end to end on a 2-core CPU. The robot is
configs/robot/default.py; here: 2 x 12 demos of <= 40 s, 4 evaluation trajectories x 2 trials, a 140 m
park for the extended run (one lap, reference >= 440 m).

What the demonstrations teach (issue 13, measured in docs/preferences.md with `vrlpap diagnose`):
- the demonstrator picks its start/goal pairs class-balanced (each world's classes driven on and
  avoided, diminishing returns per class), and 1 in 12 demos is a straight-line route and 1 in
  12 detours an obstacle (mining discards both, as the paper does);
- training worlds use 4 texture samples (texture seeds 2-8, top halves of the photos), the
  evaluation worlds another (texture seed 1, bottom halves); the segmentation baseline's labelled
  site a third (eval.segmentation.labelled_texture_seed 10);
- up to 4 sidewalks of each campus demo world fork round a flower bed, one branch of another
  sidewalk material (sim.forks; never in the evaluation worlds): a choice between sidewalks the plain
  campus never offers, which the route pairs against mirror images teach (robot config);
- fine-tuning on the novel terrain replays the training demos (half of its triplets): demos across
  the novel terrain, 300 f_vis steps, 300 J_c steps, then 1000 joint steps of both, anchored with
  weight 2 and the route pairs' views held fixed in f_vis there (the robot config's train section:
  a joint step 2.4x cheaper, so the job fits its 30 min; configs/full.py back-propagates them).
  Chosen on the validation worlds (docs/preferences.md, "A cheaper joint phase").
"""

from configs.robot import default as robot
from sim.config import DemonstratorConfig, EvalConfig, ExperimentConfig, SimConfig
from sim.eval.route import RouteConfig

# The demonstrator and every planner's route keep this far inside the map's edge: the robot left
# the map following routes laid along it (docs/evaluation.md, "The map's edge on nine validation laps").
EDGE_CLEARANCE_M = 1.0
# The site-map planners route over cells of 0.25 m (the occupancy route keeps 0.5 m), their cost
# median-filtered over 5 x 5 cells: one patch's learned cost scatters within a class, and the route wove
# between cells that scored cheap by chance; at 0.5 m a 3 x 3 median did, but erased trails one cell wide
# (docs/evaluation.md, "The site cost's scatter", "Finer route cells with a wider median").
ROUTE = RouteConfig(edge_clearance_m=EDGE_CLEARANCE_M, site_cell_m=0.25, cost_median_cells=5)


def get_config() -> ExperimentConfig:
    return ExperimentConfig.extend(
        robot.get_config(),
        sim=SimConfig(episode_s=40.0, num_worlds=4, texture_px=128, texture_seed=2, texture_variants=4, forks=4,
                      demonstrator=DemonstratorConfig(balance_classes=True, balance_candidates=12,
                                                      end_cost_quantile=0.5, straight_every=12, blocked_every=12,
                                                      edge_clearance_m=EDGE_CLEARANCE_M)),
        eval=EvalConfig(train_demos=12, trajectories=4, trials=2, trajectory_s=60.0, park_trajectories=2,
                        adapt_demos=3, adapt_demo_s=20.0, adapt_steps=300, adapt_cost_steps=300, adapt_joint_steps=1000,
                        adapt_trajectories=2, adapt_replay=True, adapt_across=True,
                        extended_world_size_m=140.0, extended_s=900.0, texture_seed=1,
                        route=ROUTE),
    )
