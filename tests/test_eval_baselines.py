"""Baselines: the annotated navigation graph and the segmentation classifier."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sim.eval.baselines import (
    SegmentationConfig,
    graph_route,
    lookahead_goal,
    navigation_graph,
    segmentation_cost_fn,
    train_classifier,
)
from sim.world.worlds import make_world, sample_start_goal, terrain_at
from vrlpap_jax.geometry import polyline_length
from vrlpap_jax.models import ModelConfig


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
