"""CI-sized robot: a 320x180 image, small patches and nets, so everything compiles and runs in seconds on
2 CPUs; route pairs and the softplus cost output as in the default, with a small route batch."""

import dataclasses

from vrlpap_jax.calibration import CameraConfig
from vrlpap_jax.config import RobotConfig
from vrlpap_jax.io.align import SplitConfig
from vrlpap_jax.io.bags import BagImportConfig
from vrlpap_jax.models import ModelConfig
from vrlpap_jax.planner.config import PlannerConfig
from vrlpap_jax.projection import PatchSpec, TileSpec
from vrlpap_jax.training import TrainConfig
from vrlpap_jax.triplets import TripletConfig


def get_config() -> RobotConfig:
    return dataclasses.replace(
        RobotConfig(),
        camera=CameraConfig(image_scale=0.25),  # 1280x720 -> 320x180
        tiles=TileSpec(x_range_m=(0.6, 3.0), y_range_m=(-1.2, 1.2), patch=PatchSpec(size_px=16, resolution_m=0.025)),
        planner=PlannerConfig(num_arcs=11, samples_per_arc=24, horizon_m=3.0, costmap_size_m=7.0,
                              costmap_resolution_m=0.2),
        model=ModelConfig(conv_features=(8, 16), dense_features=(32, 32), cost_features=(16, 16, 8),
                          cost_output="softplus"),
        triplets=TripletConfig(max_triples_per_demo=20_000, max_frames_back=60, route_pairs_per_demo=50),
        train=TrainConfig(batch_size=64, vis_steps=300, cost_steps=200, steps_per_call=50, warmup_steps=20,
                          checkpoint_every_steps=250, progress=False, route_weight=4.0, route_batch=8),
        bag_import=BagImportConfig(max_rate_hz=5.0, split=SplitConfig(min_frames=5, min_length_m=0.2)),
    )
