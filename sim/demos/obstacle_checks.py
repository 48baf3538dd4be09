"""Obstacle checks for triplet mining from the simulator's obstacle map (a lidar map's stand-in).

Mining keeps a hypothesised path only when it is free of geometric obstacles (DESIGN.md section
1); a demo whose every hypothesis crosses an obstacle is discarded. Robot-side demos carry no
map, so the simulator hands mining one check per demo: the demo's odometry starts at the true
pose (sim.world.env), so a state in the demo's shifted odometry frame plus the first odometry pose is a
world point, and the path is free when every state keeps `clearance_m` from every obstacle.
Only obstacle geometry is read (what a lidar sees), never terrain labels or hidden costs.

The default clearance is 0 (the path does not run into an obstacle footprint): the demo's
odometry drifts by a few decimetres over a demo, so the hypothesised straight line, drawn
between odometry poses, is that far off its world position; a clearance of the robot's radius
(0.33 m) discarded 2 of 22 informative default demos whose lines pass 0.5 m from a tree.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from sim.world.worlds import World, at_host_points, obstacle_distance


def obstacle_check(world: World, start_xy: np.ndarray, clearance_m: float) -> Callable[[np.ndarray], bool]:
    """is_free(states (M, 3) in the shifted odometry frame) -> every state >= clearance_m from obstacles."""
    offset = np.asarray(start_xy, np.float64)

    def is_free(states: np.ndarray) -> bool:
        xy = np.asarray(states, np.float64)[:, :2] + offset
        # one compile per size class of paths and kind of world, not per path length and world
        return bool(np.min(at_host_points(obstacle_distance, world, xy)) >= clearance_m)

    return is_free


def demo_obstacle_checks(demos: Sequence, worlds: dict, clearance_m: float = 0.0
                         ) -> dict[str, Callable[[np.ndarray], bool]]:
    """{demo name: is_free} for simulated demos; worlds is {world seed: World} (as simulated), and
    each demo names its world seed in its provenance."""
    return {d.name: obstacle_check(worlds[int(d.provenance["world_seed"])], np.asarray(d.odom_poses)[0, :2],
                                   clearance_m) for d in demos}
