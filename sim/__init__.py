"""The world side: terrain worlds, textures and sensors (camera renderer, lidar, odometry).

The MJX Jackal model, the demonstrator and demo generation live in their own modules here and
import these.
"""

from sim.worlds import (
    BOX,
    CYLINDER,
    EMPTY,
    WORLD_NAMES,
    World,
    blend_at,
    cost_at,
    is_unsafe_at,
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
)

__all__ = [
    "BOX",
    "CYLINDER",
    "EMPTY",
    "WORLD_NAMES",
    "World",
    "blend_at",
    "cost_at",
    "is_unsafe_at",
    "make_world",
    "obstacle_distance",
    "sample_start_goal",
    "stack_worlds",
    "terrain_at",
    "unstack_world",
    "world_bounds",
    "world_class_names",
    "world_image",
    "world_in_axes",
]
