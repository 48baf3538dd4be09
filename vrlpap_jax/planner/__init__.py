"""The arc planner: constant-curvature arcs scored by progress, free path length, clearance and
the learned preference cost read from a local cost map; one jitted step per control tick.

    planner = make_planner(config.planner, camera, cost_fn, config.tiles)   # static settings, built once
    state = planner.init()
    step = jax.jit(planner.step)
    state, (v, omega) = step(params, state, image, odometry, scan, goal)

Fixes of the original C++ runtime's quirks (docs/architecture.md), each tested in
tests/test_planner_*.py: the neighbour-arc blur subtracts the arc's own cost (`blur_neighbours`);
the distance discount is gamma ** s, positive at any length (`discount_weights`); every arc,
straight ones included, reads each sample's own cost-map cell (`preference_cost` on
`arc_samples`); the free path length handles obstacles on curved arcs (`contact_distance`).
"""

from vrlpap_jax.planner.arcs import Candidates, along_arc, arc_curvatures, arc_length, arc_pose, arc_samples, candidates
from vrlpap_jax.planner.config import PlannerConfig, validate_planner_config
from vrlpap_jax.planner.costmap import (
    CostMap,
    init_costmap,
    local_costmap,
    lookup,
    read_cells,
    recentre,
    update_from_tiles,
)
from vrlpap_jax.planner.costs import (
    blur_neighbours,
    clearance,
    contact_distance,
    discount_weights,
    free_path_length,
    preference_cost,
    progress_cost,
)
from vrlpap_jax.planner.speed import next_speed, speed_cap
from vrlpap_jax.planner.step import ArcScores, Planner, PlannerState, evaluate_arcs, make_planner
from vrlpap_jax.planner.viz import costmap_array, costmap_image, draw_costmap

__all__ = [
    "ArcScores", "Candidates", "CostMap", "Planner", "PlannerConfig", "PlannerState", "along_arc", "arc_curvatures",
    "arc_length", "arc_pose", "arc_samples", "blur_neighbours", "candidates", "clearance", "contact_distance",
    "costmap_array", "costmap_image", "discount_weights", "draw_costmap", "evaluate_arcs", "free_path_length",
    "init_costmap", "local_costmap", "lookup", "make_planner", "next_speed", "preference_cost", "progress_cost",
    "read_cells", "recentre", "speed_cap", "update_from_tiles", "validate_planner_config",
]
