"""The fast renderer (sim/world/render.py) against the frozen one it replaced (sim/world/render_reference.py):
the same frames for the same scenes (worlds, poses looking at trees and benches, exposure, noise,
shadow strength), and blend_classes == sim.world.worlds.blend_at exactly."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sim.world import render as rd
from sim.world import render_reference as ref
from sim.world import worlds as wl
from vrlpap_jax.camera import jackal_calibration, scaled_calibration

# uint8 frames of the two renderers: the math is the same up to float32 rounding (base frame
# instead of world frame, reciprocals instead of divisions), so pixels may differ by a level
# where a value sits on a rounding edge, and rarely more where a ray grazes an obstacle's outline.
MEAN_ABS_LEVELS = 0.05
P999_LEVELS = 1.0
OFF_BY_MORE_THAN_ONE_SHARE = 1e-3


@pytest.fixture(scope="module")
def calibration():
    return scaled_calibration(jackal_calibration(), 0.125)  # 160 x 90


def facing(world: wl.World, slot: int, distance_m: float, side_m: float) -> np.ndarray:
    """A pose distance_m from obstacle `slot`, facing it, shifted sideways by side_m."""
    xy = np.asarray(world.obstacle_xy[slot], np.float64)
    heading = 0.7 * slot
    forward = np.array([np.cos(heading), np.sin(heading)])
    left = np.array([-forward[1], forward[0]])
    return np.array([*(xy - distance_m * forward + side_m * left), heading], np.float32)


def scenes():
    """Three campus worlds, each with poses looking at a tree (trunk and canopy), at a box, and
    one at open ground; the worlds share textures so they stack."""
    worlds = [wl.make_world("campus", seed=s, size_m=16.0, texture_px=32, max_obstacles=8) for s in (1, 5, 9)]
    world_index, poses = [], []
    for w, world in enumerate(worlds):
        kinds = np.asarray(world.obstacle_kind)
        trees = np.flatnonzero((kinds == wl.CYLINDER) & (np.asarray(world.canopy_radius) > 0))
        boxes = np.flatnonzero(kinds == wl.BOX)
        for slot, distance, side in ((trees[0], 3.0, 0.3), (trees[-1], 6.0, -0.5)):
            world_index.append(w), poses.append(facing(world, int(slot), distance, side))
        if len(boxes):
            world_index.append(w), poses.append(facing(world, int(boxes[0]), 2.0, 0.1))
        world_index.append(w), poses.append(np.array([8.0, 8.0, 0.3 + w], np.float32))
    return worlds, np.asarray(world_index), np.stack(poses)


@pytest.fixture(scope="module")
def frames(calibration):
    """(reference, fast, reference without obstacles) uint8 frames of every scene, with a key."""
    worlds, world_index, poses = scenes()
    stack = wl.stack_worlds([worlds[i] for i in world_index], share_textures=True)
    axes = wl.world_in_axes(stack)
    camera, base_from_camera = calibration.camera(), calibration.base_from_camera
    keys = jax.random.split(jax.random.key(3), len(poses))

    def batch(module):
        rays = module.camera_rays(camera, base_from_camera)
        return jax.jit(jax.vmap(lambda w, p, k: module.render_rays(rays, w, p, k), in_axes=(axes, 0, 0)))

    old, new = batch(ref), batch(rd)
    bare = stack.replace(obstacle_kind=jnp.zeros_like(stack.obstacle_kind))
    poses = jnp.asarray(poses)
    return (np.asarray(old(stack, poses, keys)).astype(int), np.asarray(new(stack, poses, keys)).astype(int),
            np.asarray(old(bare, poses, keys)).astype(int))


def test_scenes_show_obstacles(frames):
    """The comparison is only worth something if the obstacles are in the pictures."""
    old, _, bare = frames
    covered = np.mean(np.abs(old - bare).max(-1) > 10, axis=(1, 2))
    assert np.sum(covered > 0.02) >= 6, covered


def test_fast_renderer_matches_the_reference(frames):
    old, new, _ = frames
    for i, (a, b) in enumerate(zip(old, new, strict=True)):
        diff = np.abs(a - b)
        assert diff.mean() <= MEAN_ABS_LEVELS, (i, diff.mean())
        assert np.percentile(diff, 99.9) <= P999_LEVELS, (i, np.percentile(diff, 99.9))
        assert np.mean(diff > 1) <= OFF_BY_MORE_THAN_ONE_SHARE, (i, np.mean(diff > 1))


def test_nominal_frame_matches_the_reference(calibration):
    """No key, a park world: the deterministic frame, with canopies off and a single texture tap
    (the other spec paths)."""
    world = wl.make_world("park", seed=4, size_m=16.0, texture_px=32, max_obstacles=8)
    pose = jnp.asarray(facing(world, 0, 4.0, 0.0))
    spec = rd.RenderSpec(canopies=False, aniso_taps=1, max_visible_boxes=1)
    old_spec = ref.RenderSpec(canopies=False, aniso_taps=1, max_visible_boxes=1)
    camera, base_from_camera = calibration.camera(), calibration.base_from_camera
    a = np.asarray(jax.jit(lambda p: ref.render_camera(camera, base_from_camera, world, p, None, old_spec))(pose))
    b = np.asarray(jax.jit(lambda p: rd.render_camera(camera, base_from_camera, world, p, None, spec))(pose))
    diff = np.abs(a.astype(int) - b.astype(int))
    assert diff.mean() <= MEAN_ABS_LEVELS and np.percentile(diff, 99.9) <= P999_LEVELS


def test_blend_classes_is_blend_at():
    world = wl.make_world("campus", seed=1, size_m=12.0, texture_px=16, max_obstacles=4)
    rng = np.random.default_rng(0)
    # Points over the map and past its edges, and points on cell centres and cell corners (ties).
    inside = rng.uniform(-1.0, 13.0, (4000, 2))
    lattice = (rng.integers(0, 120, (1000, 2)) + rng.choice([0.0, 0.5], (1000, 2))) * world.cell_m
    xy = jnp.asarray(np.concatenate([inside, lattice]), jnp.float32)
    expected = wl.blend_at(world, xy)
    got = jax.jit(rd.blend_classes)(world, xy[:, 0], xy[:, 1])
    for e, g in zip(expected, got, strict=True):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(e))


def test_frame_noise_is_the_stored_pattern_rolled(calibration):
    """The noise window of the tiled pattern holds what np.roll of the pattern gives (the frozen
    renderer rolls it), for any shift the key draws."""
    rays = rd.camera_rays(calibration.camera(), calibration.base_from_camera)
    pattern = np.asarray(rd.noise_pattern(calibration.height, calibration.width))
    noise = jax.jit(rd.frame_noise)
    for key in jax.random.split(jax.random.key(5), 16):
        shift_key, sign_key = jax.random.split(key)
        shift = np.asarray(jax.random.randint(shift_key, (2,), 0, jnp.array(pattern.shape[:2])))
        sign = 1.0 if bool(jax.random.bernoulli(sign_key)) else -1.0
        expected = np.roll(pattern, tuple(shift), axis=(0, 1)).astype(np.float32) * sign / rd.NOISE_SCALE
        np.testing.assert_array_equal(np.asarray(noise(rays, key)), expected)
