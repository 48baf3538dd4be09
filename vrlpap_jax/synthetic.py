"""A flat textured ground seen through the camera model: synthetic images with a known answer.

Used to check calibrations by eye (`vrlpap bev` without --image) and in tests of the projection
(viewpoint consistency). The simulator's renderer (sim/) adds obstacles, shadows and filtering.

Texture convention: texel [row, col] covers the world square whose lower corner is
origin_m + (col, row) * texel_m, i.e. columns run along world x and rows along world y.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vrlpap_jax.camera import Camera, normalized_from_pixels, pixels_from_normalized, undistort_normalized
from vrlpap_jax.geometry import base_to_world
from vrlpap_jax.projection import bilinear_sample

SKY_RGB = (170.0, 200.0, 235.0)


def pixel_ground_points(camera: Camera) -> tuple[jax.Array, jax.Array]:
    """Where each raw pixel's ray meets the ground: (H, W, 2) base-frame metres and hits (H, W)."""
    v, u = jnp.meshgrid(jnp.arange(camera.height, dtype=jnp.float32),
                        jnp.arange(camera.width, dtype=jnp.float32), indexing="ij")
    xy = undistort_normalized(normalized_from_pixels(camera.K, jnp.stack([u, v], -1)), camera.dist)
    uv = pixels_from_normalized(camera.K, xy)
    g = jnp.einsum("ij,hwj->hwi", jnp.linalg.inv(camera.ground_to_pixel),
                   jnp.concatenate([uv, jnp.ones_like(uv[..., :1])], -1))
    hits = g[..., 2] > 1e-6  # (H^-1 p)_z > 0: the ray meets the ground in front (camera.py)
    return g[..., :2] / jnp.where(hits, g[..., 2], 1.0)[..., None], hits


def sample_texture(texture: jax.Array, origin_m: jax.Array, texel_m: float, xy_world: jax.Array) -> jax.Array:
    """Texture colour (..., C) float32 at world points (..., 2)."""
    uv = (xy_world - origin_m) / texel_m - 0.5
    return bilinear_sample(texture, uv)[0]


def render_ground(camera: Camera, texture: jax.Array, origin_m: jax.Array, texel_m: float,
                  camera_pose: jax.Array) -> jax.Array:
    """(H, W, 3) uint8 image of the textured ground from the robot at `camera_pose` (x, y, theta)."""
    xy, hits = pixel_ground_points(camera)
    colour = sample_texture(texture, origin_m, texel_m, base_to_world(camera_pose, xy))
    image = jnp.where(hits[..., None], colour, jnp.asarray(SKY_RGB))
    return jnp.clip(jnp.round(image), 0, 255).astype(jnp.uint8)


def sample_texture_image(size_px: int = 1024, seed: int = 0) -> np.ndarray:
    """A ground texture with structure at every scale: paving slabs, a path edge and noise.

    Built from NumPy alone (no data files); (size_px, size_px, 3) uint8.
    """
    rng = np.random.default_rng(seed)
    i, j = np.mgrid[0:size_px, 0:size_px]
    slabs = ((i // 64 + j // 64) % 2).astype(float)
    grout = ((i % 64 < 3) | (j % 64 < 3)).astype(float)
    noise = rng.normal(0.0, 1.0, (size_px // 8, size_px // 8))
    noise = np.kron(noise, np.ones((8, 8)))[:size_px, :size_px]
    grass = (np.abs(i - size_px / 2 - 80 * np.sin(j / 90.0)) > size_px / 5).astype(float)
    rgb = np.empty((size_px, size_px, 3))
    pavement = 150 + 40 * slabs[..., None] - 90 * grout[..., None] + 8 * noise[..., None]
    turf = np.stack([60 + 10 * noise, 120 + 25 * noise, 45 + 8 * noise], -1)
    rgb[:] = np.where(grass[..., None] > 0, turf, pavement)
    return np.clip(rgb, 0, 255).astype(np.uint8)
