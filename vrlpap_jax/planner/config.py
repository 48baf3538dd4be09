"""Static settings of the arc planner: one frozen dataclass, the robot config's `planner` section."""

from __future__ import annotations

import dataclasses
import math

from vrlpap_jax.lidar import LidarSpec
from vrlpap_jax.validate import Relation, above, at_least, checked, each, validate_config, within


@checked(at_least(1, "num_arcs", "samples_per_arc"),
         at_least(0.0, "max_curvature", "footprint_margin_m", "goal_tolerance_m", "uncertainty_cost", "backup_m"),
         above(0, "horizon_m", "horizon_s", "clearance_max_m", "min_free_length_m", "footprint_length_m",
               "footprint_width_m", "max_speed_mps", "max_accel_mps2", "max_decel_mps2", "max_angular_speed_radps",
               "control_period_s", "costmap_resolution_m", "backup_speed_mps", "turn_speed_radps"),
         each(within(0, 1, "speed_options", low_open=True), non_empty=True),
         within(0, 1, "discount", low_open=True),  # a discount that never turns negative
         within(0, 0.5, "arc_blur"),  # a convex blend of neighbours
         at_least(0.0, "weight_progress", "weight_free_path", "weight_clearance", "weight_preference"),
         Relation("costmap_size_m", lambda c: c.costmap_size_m >= 2 * c.horizon_m + c.footprint_length_m,
                  lambda c: f"a number >= 2 * horizon_m + footprint_length_m = "
                            f"{2 * c.horizon_m + c.footprint_length_m:g} m (the arcs must fit)"),
         within(0, 1, "map_blend", low_open=True),
         within(0, math.pi, "turn_within_rad", "turn_beyond_rad"),
         Relation("turn_beyond_rad", lambda c: c.turn_beyond_rad >= c.turn_within_rad,
                  lambda c: f"a number >= turn_within_rad ({c.turn_within_rad:g}): a turn that starts beyond it "
                            "must be able to end"),
         Relation("backup_speed_mps", lambda c: c.backup_speed_mps <= c.max_speed_mps,
                  lambda c: f"a number <= max_speed_mps ({c.max_speed_mps:g})"),
         Relation("turn_speed_radps", lambda c: c.turn_speed_radps <= c.max_angular_speed_radps,
                  lambda c: f"a number <= max_angular_speed_radps ({c.max_angular_speed_radps:g})"))
@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Arcs, cost weights, robot limits and the local cost map. Lengths in metres, angles in radians."""

    # --- candidate arcs
    num_arcs: int = 31  # constant-curvature arcs, evenly spaced over [-max_curvature, +max_curvature]
    max_curvature: float = 2.5  # 1/m; largest |curvature| (left positive); 2.5 = 0.4 m turning radius
    horizon_m: float = 4.0  # longest arc; arcs are also capped by the goal and a quarter turn
    horizon_s: float = 2.0  # arcs are also capped at speed * horizon_s (matters with several speed options)
    samples_per_arc: int = 80  # points read from the cost map along each arc (J_p)
    speed_options: tuple[float, ...] = (1.0,)  # candidate speed caps as fractions of max_speed; arcs x options
    # --- cost weights: J = w_f J_f + w_l J_l + w_cl J_cl + w_p J_p, each term in its own units
    weight_progress: float = 1.0  # J_f: distance (m) from the free end of the arc to the goal
    weight_free_path: float = 0.5  # J_l: horizon_m minus the free path length (m)
    weight_clearance: float = 0.5  # J_cl: clearance_max_m minus the lateral clearance along the free part (m)
    weight_preference: float = 2.0  # J_p: discounted mean learned cost along the arc (cost units)
    discount: float = 0.8  # gamma per metre of arc: sample at distance s weighs gamma**s (0 < gamma <= 1)
    arc_blur: float = 0.0  # J_p_i += arc_blur * sum over neighbour arcs (J_p_n - J_p_i); 0 = off, <= 0.5
    clearance_max_m: float = 0.5  # clearance beyond this earns nothing more
    min_free_length_m: float = 0.05  # an arc is "free" if it can move this far (or to its end) without contact
    # --- recovery: with no forward arc free (an obstacle against the footprint's front corners, where
    # every arc and a turn on the spot would sweep a corner into it) back straight up this far at
    # backup_speed_mps, where the rear is free, before planning forward again. 0: stop and wait.
    backup_m: float = 0.0
    backup_speed_mps: float = 0.3
    # --- turns on the spot towards the goal at turn_speed_radps, while nothing lies within the
    # footprint's reach, until the goal's bearing is within turn_within_rad (pi: never turn). A turn
    # follows a backup, or starts when the goal lies more than turn_beyond_rad off the heading (pi:
    # never), after braking along the chosen arc: where the route doubles back at a lap's goal, every
    # forward arc would take the robot round in a wide loop.
    turn_within_rad: float = math.pi
    turn_beyond_rad: float = math.pi
    turn_speed_radps: float = 1.0
    # --- robot (Clearpath Jackal): rectangular footprint centred on the base origin
    footprint_length_m: float = 0.51  # along x
    footprint_width_m: float = 0.43  # along y
    footprint_margin_m: float = 0.05  # added on every side for the free-path test
    max_speed_mps: float = 2.0  # Jackal top speed
    max_accel_mps2: float = 1.5  # speed-up limit for the 1-D speed profile
    max_decel_mps2: float = 2.0  # braking limit: the robot always keeps v^2 / (2 decel) <= free length
    max_angular_speed_radps: float = 2.5  # caps speed on curved arcs at max_angular_speed / |curvature|
    control_period_s: float = 0.1  # time between plan_step calls (10 Hz: the camera rate; sim: 1 / camera_hz)
    goal_tolerance_m: float = 0.3  # within this distance of the goal the command is (0, 0)
    # --- local cost map (robot-centred rolling window, axes aligned with the odometry frame)
    costmap_size_m: float = 10.0  # side of the square window; must hold the arcs (>= 2 horizon_m)
    costmap_resolution_m: float = 0.1  # metres per cell
    uncertainty_cost: float = 0.5  # cost of cells never seen (same units as the learned cost)
    map_blend: float = 1.0  # weight of a new observation over a remembered one (1 = overwrite)
    geometric: bool = False  # True: no J_p (pure geometric baseline); the image is ignored
    # --- lidar
    lidar: LidarSpec = LidarSpec()  # beam angles of the `scan` given to plan_step

    @property
    def num_candidates(self) -> int:
        return self.num_arcs * len(self.speed_options)

    @property
    def costmap_cells(self) -> int:
        return round(self.costmap_size_m / self.costmap_resolution_m)

    @property
    def footprint_box(self) -> tuple[float, float, float]:
        """(front, rear, half_width) of the footprint plus margin, metres from the base origin."""
        m = self.footprint_margin_m
        return (0.5 * self.footprint_length_m + m, 0.5 * self.footprint_length_m + m, 0.5 * self.footprint_width_m + m)


def validate_planner_config(c: PlannerConfig) -> None:
    """Raises ConfigError naming the field for settings the planner cannot run with (the rules above)."""
    validate_config(c, "planner")
