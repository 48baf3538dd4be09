"""The embedded default: the main job (`vrlpap eval`) end to end in <= 30 minutes on a 2-core CPU.

The paper-sized setup (1280x720 camera, 40 px patches at 1 cm, the reference network, more demos
and trials) is configs/full.py, for a GPU. What is smaller here and why:
- camera at quarter resolution (320x180): rendering and patch cutting scale with pixels;
- patches of 16 px at 2.5 cm (still 0.4 m of ground, the paper's size): at 320x180 the camera
  has about 2 cm/px at 3 m, so 1 cm patches would only interpolate;
- f_vis with the reference layout but narrower (8/16 channels, 64-wide dense layers), trained
  for 500 + 300 steps of 128 triplets: XLA's CPU convolutions train the reference net at under
  100 triplets/s on 2 cores, so the reference net is for the GPU;
- 2 x 12 demos of <= 40 s, 4 evaluation trajectories x 2 trials.
What the learner is taught (issue 13, measured in docs/preferences.md with `vrlpap diagnose`):
- the demonstrator picks its start/goal pairs class-balanced (each world's classes driven on and
  avoided, diminishing returns per class), and 1 in 12 demos is a straight-line route and 1 in
  12 detours an obstacle (mining discards both, as the paper does);
- training worlds use 4 texture samples (texture seeds 2-8, top halves of the photos), the
  evaluation worlds another (texture seed 1, bottom halves);
- triplets are rebalanced over 8 appearance clusters (square-root balancing, power 0.5); a joint
  phase of L_vis + L_c (train.joint_steps=300) was measured and left off: it lowered Kendall tau
  on the validation world from 0.67 to 0.33 (docs/preferences.md);
- fine-tuning on the novel terrain replays the training demos (half of its triplets).
"""

import dataclasses

from configs.base import Config
from sim.config import DemonstratorConfig, SimConfig
from sim.evaluation import EvalConfig
from vrlpap_jax.balance import BalanceConfig
from vrlpap_jax.calibration import CameraConfig
from vrlpap_jax.models import ModelConfig
from vrlpap_jax.planner.config import PlannerConfig
from vrlpap_jax.projection import PatchSpec, TileSpec
from vrlpap_jax.training import TrainConfig


def get_config() -> Config:
    return dataclasses.replace(
        Config(),
        camera=CameraConfig(image_scale=0.25),
        tiles=TileSpec(x_range_m=(0.6, 4.2), y_range_m=(-2.0, 2.0), patch=PatchSpec(size_px=16, resolution_m=0.025)),
        model=ModelConfig(conv_features=(8, 16), dense_features=(64, 64), cost_features=(16, 16, 8)),
        planner=PlannerConfig(samples_per_arc=40, weight_preference=8.0),
        train=TrainConfig(batch_size=128, vis_steps=500, cost_steps=300, progress=False,
                          balance=BalanceConfig(clusters=8, power=0.5)),
        sim=SimConfig(episode_s=40.0, num_worlds=4, texture_px=128, texture_seed=2, texture_variants=4,
                      demonstrator=DemonstratorConfig(balance_classes=True, balance_candidates=12,
                                                      end_cost_quantile=0.5, straight_every=12, blocked_every=12)),
        eval=EvalConfig(train_demos=12, trajectories=4, trials=2, trajectory_s=60.0, park_trajectories=2,
                        adapt_demos=3, adapt_demo_s=20.0, adapt_steps=300, adapt_trajectories=2, adapt_replay=True,
                        extended_world_size_m=100.0, extended_s=600.0, texture_seed=1),
    )
