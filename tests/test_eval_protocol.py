"""The report's protocol text says what ran: each choices() line names a run's value and marks the
values that differ from the default config's (the validated ones); the route line names the site grid."""

from __future__ import annotations

import pytest

from sim.config import load_experiment_config
from sim.eval.protocol import choices, planner_setup

NOTE = "set for this run"
TRAINING = {"demos": 24, "driving_s": 600.0, "worlds": ["campus", "park"]}


def test_the_default_config_is_the_validated_one():
    lines = choices(load_experiment_config("default"))
    assert not any(NOTE in x for x in lines)
    assert any("eval.route.site_cell_m = 0.25 m and eval.route.cost_median_cells = 5" in x for x in lines)


@pytest.mark.parametrize("override, field", [
    ("planner.weight_preference=16", "planner.weight_preference ="),
    ("eval.carrot_m=4", "planner.weight_preference ="),
    ("eval.route.terrain_weight=4", "eval.route.terrain_weight ="),
    ("planner.backup_m=1", "Edge margins"),
    ("sim.demonstrator.edge_clearance_m=0.5", "Edge margins"),
    ("eval.route.cost_median_cells=3", "eval.route.site_cell_m ="),
    ("eval.route.site_cell_m=0.5", "eval.route.site_cell_m ="),
])
def test_a_value_other_than_the_validated_one_is_marked_on_its_line_only(override, field):
    lines = choices(load_experiment_config("default", [override]))
    marked = [x for x in lines if NOTE in x]
    assert len(marked) == 1 and field in marked[0]


def test_the_route_line_names_the_site_grid():
    default = planner_setup(load_experiment_config("default"), TRAINING)[0]
    assert "at 0.25 m cells" in default and "median-filtered over 5 x 5 cells" in default
    same = planner_setup(load_experiment_config("default", ["eval.route.site_cell_m=0.5",
                                                            "eval.route.cost_median_cells=1"]), TRAINING)[0]
    assert "over the same grid," in same and "median" not in same
