"""Baselines: the annotated navigation graph and the segmentation classifier."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sim.config import load_experiment_config
from sim.eval.baselines import (
    SegmentationConfig,
    graph_route,
    labelled_set,
    lookahead_goal,
    navigation_graph,
    segmentation_classes,
    segmentation_cost_fn,
    train_classifier,
)
from sim.eval.evaluation import eval_world, labelled_worlds
from sim.world import env
from sim.world.worlds import DEFAULT_COSTS, WORLD_NAMES, make_world, sample_start_goal, terrain_at, world_class_names
from vrlpap_jax.calibration import calibration_from_config
from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.geometry import polyline_length
from vrlpap_jax.models import ModelConfig

WORLD_TERRAIN = tuple(dict.fromkeys(n for kind in WORLD_NAMES for n in world_class_names(kind)))


@pytest.fixture(scope="module")
def campus():
    return make_world("campus", seed=0)


def test_graph_route_follows_the_sidewalks(campus):
    nodes, adjacency = navigation_graph(campus)
    sidewalks = [campus.class_names.index(c) for c in ("pavers", "concrete", "brick")]
    for start, goal in sample_start_goal(campus, 1, 3):
        route = graph_route(nodes, adjacency, start, goal, spacing_m=0.5)
        np.testing.assert_allclose(route[0], start)
        np.testing.assert_allclose(route[-1], goal)
        assert np.all(np.linalg.norm(np.diff(route, axis=0), axis=1) <= 0.5 + 1e-6)
        inner = np.asarray(terrain_at(campus, jnp.asarray(route[3:-3], jnp.float32)))
        assert np.mean(np.isin(inner, sidewalks)) > 0.95
        assert polyline_length(route) > np.linalg.norm(goal - start)  # a detour, not the shortcut


def test_lookahead_goal_moves_along_the_route():
    route = np.column_stack([np.linspace(0, 10, 21), np.zeros(21)])
    np.testing.assert_allclose(lookahead_goal(route, np.array([2.1, 0.4]), 3.0), [5.0, 0.0])
    np.testing.assert_allclose(lookahead_goal(route, np.array([9.9, 0.0]), 3.0), [10.0, 0.0])


def test_segmentation_classifier_learns_textures_and_maps_them_to_costs():
    rng = np.random.default_rng(0)
    n, s = 256, 16
    stripes = (np.indices((s, s)).sum(0) % 4 < 2)[..., None] * np.array([200, 60, 60])
    dots = rng.uniform(0, 1, (n, s, s, 1)) * np.array([40, 160, 40])
    a = np.clip(stripes[None] + rng.normal(0, 15, (n, s, s, 3)), 0, 255)
    b = np.clip(dots + 40, 0, 255)
    patches = np.concatenate([a, b]).astype(np.uint8)
    labels = np.repeat([0, 1], n)
    model = ModelConfig(conv_features=(8, 16), dense_features=(32,))
    params, losses = train_classifier(patches, labels, 2, model, SegmentationConfig(steps=150, batch_size=64),
                                      jax.random.key(0))
    assert losses[-10:].mean() < 0.2 * losses[:10].mean()
    cost = jax.jit(segmentation_cost_fn(s, model, [0.1, 2.0]))
    c = np.asarray(cost(params, jnp.asarray(patches)))
    assert np.mean(c[:n] == np.float32(0.1)) > 0.95 and np.mean(c[n:] == np.float32(2.0)) > 0.95


def test_segmentation_table_is_a_persons_and_lacks_evaluation_terrain():
    names, costs = segmentation_classes(SegmentationConfig(), WORLD_TERRAIN)
    assert {"shrubs", "brick", "novel"}.isdisjoint(names)  # it must call them something it knows
    assert any(DEFAULT_COSTS[n] != c for n, c in zip(names, costs, strict=True))  # not the hidden costs
    assert segmentation_classes(SegmentationConfig(class_costs=("grass=1", "dirt=0.5")), WORLD_TERRAIN) == (
        ("grass", "dirt"), (1.0, 0.5))
    for bad, match in ((("grass=1",), "at least two"), (("grass=-1", "dirt=0"), ">= 0"),
                       (("grass", "dirt=0"), "NAME=VALUE"), (("lava=1", "dirt=0"), "unknown terrain class")):
        with pytest.raises(VrlpapError, match=match):
            segmentation_classes(SegmentationConfig(class_costs=bad), WORLD_TERRAIN)


def test_labelled_site_is_not_the_evaluation_site_and_cost_overrides_do_not_reach_it():
    cfg = load_experiment_config("tiny", ["eval.segmentation.worlds_per_kind=1", "sim.costs=['grass=9.0']"])
    worlds = labelled_worlds(cfg)
    evaluation = eval_world(cfg, "campus", cfg.eval.world_seed)
    assert [w.name for w in worlds] == ["campus", "park"]
    assert all(int(w.seed) not in range(cfg.eval.world_seed, cfg.eval.world_seed + 4) for w in worlds)
    campus = worlds[0]
    assert not np.array_equal(np.asarray(campus.texture_mips), np.asarray(evaluation.texture_mips))  # other samples
    assert float(campus.class_costs[campus.class_id("grass")]) == DEFAULT_COSTS["grass"]  # --cost: demonstrator only
    clash = dataclasses.replace(cfg.eval.segmentation, labelled_seed=cfg.eval.world_seed + 2)
    with pytest.raises(VrlpapError, match="share seeds"):
        labelled_worlds(dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, segmentation=clash)))


def test_labelled_set_has_only_the_tables_classes():
    """Frames rendered in a campus (which has shrubs, brick and flowers): every label indexes the
    table's classes (patches of classes not in it are dropped), and more than one class is seen."""
    cfg = load_experiment_config("tiny")
    calibration = calibration_from_config(cfg.camera)
    sim = env.make_sim(cfg.sim, calibration)
    world = make_world("campus", seed=5, size_m=20.0, max_obstacles=16, texture_px=64, texture_seed=1)
    names = ("pavers", "concrete", "grass", "mulch", "dirt")
    patches, labels = labelled_set(sim.rays, sim.render, calibration.camera(), [world], names, cfg.tiles, 6,
                                   cfg.eval.segmentation.purity_points, jax.random.key(0))
    assert patches.shape[0] == labels.shape[0] > 20 and patches.dtype == np.uint8
    assert set(labels.tolist()) <= set(range(len(names))) and len(set(labels.tolist())) >= 2
