"""CI-sized: a 320x180 image, small patches, so everything compiles and runs in seconds on 2 CPUs."""

import dataclasses

from configs.base import Config
from vrlpap_jax.calibration import CameraConfig
from vrlpap_jax.io.align import SplitConfig
from vrlpap_jax.io.bags import BagImportConfig
from vrlpap_jax.planner.config import PlannerConfig
from vrlpap_jax.projection import PatchSpec, TileSpec


def get_config() -> Config:
    return dataclasses.replace(
        Config(),
        camera=CameraConfig(image_scale=0.25),  # 1280x720 -> 320x180
        tiles=TileSpec(x_range_m=(0.6, 3.0), y_range_m=(-1.2, 1.2), patch=PatchSpec(size_px=16, resolution_m=0.025)),
        planner=PlannerConfig(num_arcs=11, samples_per_arc=24, horizon_m=3.0, costmap_size_m=7.0,
                              costmap_resolution_m=0.2),
        bag_import=BagImportConfig(max_rate_hz=5.0, split=SplitConfig(min_frames=5, min_length_m=0.2)),
    )
