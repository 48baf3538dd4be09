"""The robot side of the embedded default: the main job (`vrlpap eval`) end to end in <= 30 minutes on
a 2-core CPU (configs/experiment/default.py adds the simulator and the evaluation).

The paper-sized setup (1280x720 camera, 40 px patches at 1 cm, the reference network) is
configs/robot/full.py, for a GPU. What is smaller here and why:
- camera at quarter resolution (320x180): rendering and patch cutting scale with pixels;
- patches of 16 px at 2.5 cm (still 0.4 m of ground, the paper's size): at 320x180 the camera
  has about 2 cm/px at 3 m, so 1 cm patches would only interpolate;
- f_vis with the reference layout but narrower (8/16 channels, 64-wide dense layers), trained
  for 4000 + 4000 steps of 128 triplets: XLA's CPU convolutions train the reference net at under
  100 triplets/s on 2 cores, so the reference net is for the GPU; 4000 f_vis steps (was 500) order
  the sidewalks (docs/preferences.md), 8000 did too but do not fit the budget;
- triplets are rebalanced over 8 appearance clusters (square-root balancing, power 0.5; label-free,
  vrlpap_jax/balance.py); a joint phase of L_vis + L_c (train.joint_steps=300) was measured and left
  off: it lowered Kendall tau on the validation world from 0.67 to 0.33 (docs/preferences.md);
- the cost phase also ranks route pairs (200 per demo: a demo's stretch against its straight shortcut,
  route_weight 4) and J_c ends in a softplus: chosen on the validation world (Kendall tau 0.43 ->
  0.79, docs/preferences.md), and each stretch also against its mirror image across its chord
  (route_mirrors: with the forked campus demo worlds it ordered the frequent classes on the validation
  world in 4 of 5 H100 draws, the plain default in 2 of the same 5 seeds); it also ranks
  never-driven ground above driven ground (L_u), the avoided patches whose neighbours in f_vis from
  other demos are at most 10 % driven;
- J_c's last layer starts at zero (model.cost_head_init): with a random start, whole classes can begin
  in the softplus's flat tail and never move (seed 2 learned every class at 0); zero kept the frequent
  classes' order on the validation world in 6 of 7 paired GPU draws against 5 of 7 (docs/preferences.md);
- fine-tunes (`vrlpap train --init RUN --replay DEMOS`; the main job's, eval.adapt_*) anchor the replayed
  ground with weight 2 and, in a joint phase, hold the route pairs' and never-driven views' embeddings
  fixed (a joint step 2.4x cheaper on the CPU): chosen with the main job's fine-tune on the validation
  campus-novel worlds (docs/preferences.md, "A cheaper joint phase"; without a joint phase, weight 1
  had been chosen among 0, 1, 4, 16); the new demos' triplets are ranked with a margin of 12
  (train.new_margin_cost; the replayed ones keep 1): of 6, 12 and 24 on six closed-loop validation
  worlds, all three less time on the novel terrain in sum than the initial planner and
  segmentation (8.05-8.15 s against 14.25 and 15.15 s); 24 drops the known order on the pooled
  validation worlds (tau against the trained run 0.71, flowers below grass) and 6 leaves the novel
  terrain level with grass there (-0.01), 12 keeps the order (0.86, only corrections) with it 0.87
  above grass and the least sum of the two (docs/preferences.md, "The margin on six validation
  worlds"; before: 6, chosen on two worlds in "A wider margin for the new demos");
- the planner's recovery (RECOVERY below): with no forward arc free, back up 0.5 m, then turn on the
  spot towards the goal until within 0.5 rad; a goal more than 90 degrees off the heading is turned to
  on the spot as well. Chosen on nine validation laps with two trained runs, before and after the
  operator's spur fix: interventions 3 to 2 and then 1 to 0, the mean share within 1 m 0.548 to 0.547
  and then 0.548 to 0.571 (docs/evaluation.md, "The recovery and a turn towards a goal behind");
- planner.weight_preference 8 (with the evaluation's 6 m carrot), chosen on the validation worlds (campus
  and park seed 4242, texture seed 3, and their lap) among 8 and 16 x carrots 2, 4, 6 with a run of this
  config's training before 4000-step phases (not swept again since): the fewest interventions
  (docs/evaluation.md), never on the evaluation trajectories.
"""

import dataclasses
import math

from vrlpap_jax.balance import BalanceConfig
from vrlpap_jax.calibration import CameraConfig
from vrlpap_jax.config import RobotConfig
from vrlpap_jax.models import ModelConfig
from vrlpap_jax.planner.config import PlannerConfig
from vrlpap_jax.projection import PatchSpec, TileSpec
from vrlpap_jax.training import TrainConfig
from vrlpap_jax.triplets import TripletConfig

# The planner's recovery (docs/planner.md): back up, turn on the spot to the goal, and turn to a goal behind.
RECOVERY = {"backup_m": 0.5, "turn_within_rad": 0.5, "turn_beyond_rad": math.pi / 2}


def get_config() -> RobotConfig:
    return dataclasses.replace(
        RobotConfig(),
        camera=CameraConfig(image_scale=0.25),
        tiles=TileSpec(x_range_m=(0.6, 4.2), y_range_m=(-2.0, 2.0), patch=PatchSpec(size_px=16, resolution_m=0.025)),
        model=ModelConfig(conv_features=(8, 16), dense_features=(64, 64), cost_features=(16, 16, 8),
                          cost_output="softplus", cost_head_init="zero"),
        planner=PlannerConfig(samples_per_arc=40, weight_preference=8.0, **RECOVERY),
        triplets=TripletConfig(route_pairs_per_demo=200, route_mirrors=True),
        train=TrainConfig(batch_size=128, vis_steps=4000, cost_steps=4000, progress=False, route_weight=4.0,
                          undriven_weight=1.0, anchor_weight=2.0, new_margin_cost=12.0, joint_route_gradients=False,
                          balance=BalanceConfig(clusters=8, power=0.5, undriven_rule="embedding",
                                                undriven_max_share=0.1)),
    )
