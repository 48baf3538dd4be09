"""The main job end to end at CI size: demos -> training -> four planners closed loop -> report."""

import json
import math

import pytest

from sim.config import load_experiment_config
from sim.eval.evaluation import PLANNERS, run_evaluation

OVERRIDES = ["eval.trajectories=2", "eval.trials=1", "eval.trajectory_s=15.0", "eval.extended_s=30.0",
             "eval.adapt_steps=20", "eval.adapt_cost_steps=20", "eval.adapt_joint_steps=20", "train.vis_steps=150",
             "train.cost_steps=100"]


# Every planner now drives the park and the extended lap too: ~11 closed-loop compiles (3 planner
# programs x campus, park, extended; 2 in the novel campus), over 20 min on the loaded 2-core CPU.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    results = run_evaluation(load_experiment_config("tiny", OVERRIDES), out)
    return out, results


def test_results_follow_the_schema(report):
    out, results = report
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["table"] == json.loads(json.dumps(results["table"]))
    rows = on_disk["table"]
    assert {r["planner"] for r in rows} == set(PLANNERS)
    assert {r["trajectory"] for r in rows} == {1, 2}
    for r in rows:
        assert r["hausdorff_m"] >= r["hausdorff_max_m"] >= 0  # sum of two directed distances >= their max
        assert r["off_path_s"] >= 0 and r["interventions"] >= 0
        assert r["cost_ratio"] > 0  # the person's cost over the reference's
    for name in ("initial", "augmented", "segmentation"):
        assert {"hausdorff_m", "hausdorff_max_m", "off_path_s", "interventions", "novel_s", "cost_ratio"} <= set(
            on_disk["adaptability"][name])
    assert on_disk["adaptability"]["fine_tune"]["driving_s"] <= 60.0
    assert on_disk["adaptability"]["fine_tune"]["joint_steps"] == 20
    assert on_disk["adaptability"]["trajectories"]["count"] >= 1
    fine_tune = on_disk["adaptability"]["class_costs"]
    assert set(fine_tune["before"]) == set(fine_tune["after"]) == set(fine_tune["hidden"])
    assert set(fine_tune["reordered"]) == {"toward", "away"} and -1 <= fine_tune["tau_known_vs_before"] <= 1
    assert set(on_disk["extended"]) == set(PLANNERS) == set(on_disk["park"])  # every planner, both CDFs
    for ext in on_disk["extended"].values():
        assert ext["goals"] == 4 and 0 <= ext["within_1m_fraction"] <= 1 and ext["length_m"] > 0
        assert ext["cdf"]["fraction"][-1] <= 1.0 and ext["cost_ratio"] > 0
        assert len(ext["lifted_at"]) <= ext["interventions"]  # a place for each carry (none after the last step)
    for park in on_disk["park"].values():
        assert park["trials"] >= 1 and 0 <= park["within_1m_fraction"] <= 1 and park["cost_ratio"] > 0
    costs = on_disk["class_costs"]
    assert costs["frequent_classes"] == [n for n in costs["learned"] if costs["patches"][n] >= 100]
    tau = costs["kendall_tau_frequent"]
    assert math.isnan(tau) or -1 <= tau <= 1  # NaN below two frequent classes
    training = on_disk["training"]
    assert "shrubs" in training["segmentation_unknown"]  # it must call shrubs something it knows


def test_report_and_figures_are_written(report):
    out, _ = report
    text = (out / "report.md").read_text()
    assert "Table 1" in text and "Kendall" in text and "with >= 100 patches (" in text and "Extended deployment" in text
    assert "What changed from the paper's protocol" in text and "How each planner was set up" in text
    assert "What the fine-tune did to the learned costs" in text and "person's cost" in text
    for name in ("campus_trajectories.png", "campus_costmap.png", "park_cdf.png", "adaptability.png",
                 "extended.png", "extended_cdf.png", "class_costs.png"):
        assert (out / name).stat().st_size > 10_000, name
        assert f"({name})" in text
    assert (out / "config.json").is_file() and (out / "run_vrlpap" / "run.json").is_file()
