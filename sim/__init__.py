"""The world side: terrain worlds, textures and sensors (camera renderer, lidar, odometry).

The MJX Jackal model, the demonstrator and demo generation live in their own modules here and
import these.
"""

from sim.lidar import lidar_scan
from sim.odometry import OdometryNoise, odometry_step, odometry_track
from sim.render import CameraRays, RenderSpec, camera_rays, render_camera, render_rays
from sim.textures import parse_assignments, texture_from_folder
from sim.worlds import (
    BOX,
    CYLINDER,
    EMPTY,
    WORLD_NAMES,
    World,
    blend_at,
    cost_at,
    is_unsafe_at,
    legend_image,
    make_world,
    obstacle_distance,
    sample_start_goal,
    stack_worlds,
    terrain_at,
    unstack_world,
    world_bounds,
    world_class_names,
    world_image,
    world_in_axes,
    world_to_image_px,
)

__all__ = [
    "BOX",
    "CYLINDER",
    "EMPTY",
    "WORLD_NAMES",
    "CameraRays",
    "OdometryNoise",
    "RenderSpec",
    "World",
    "blend_at",
    "camera_rays",
    "cost_at",
    "is_unsafe_at",
    "legend_image",
    "lidar_scan",
    "make_world",
    "obstacle_distance",
    "odometry_step",
    "odometry_track",
    "parse_assignments",
    "render_camera",
    "render_rays",
    "sample_start_goal",
    "stack_worlds",
    "terrain_at",
    "texture_from_folder",
    "unstack_world",
    "world_bounds",
    "world_class_names",
    "world_image",
    "world_in_axes",
    "world_to_image_px",
]
