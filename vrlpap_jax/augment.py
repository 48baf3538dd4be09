"""Random symmetries and brightness of ground patches, drawn per patch inside the jitted training step.

A top-down patch of ground has no up: the same grass seen with the robot turned 90 degrees, or its
mirror image, is still grass. And a class's look varies with the light and with the texture sample
a world draws. Training f_vis on each patch under one of the eight symmetries of the square (rotations
by k x 90 degrees, with or without a flip) and a brightness gain in [1 - b, 1 + b] asks it to tell
classes apart by what does not change with either, so what it learns of one sample can carry to
another (`train.augment_symmetries`, `train.augment_brightness`; both off by default).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

SYMMETRIES = 8  # the dihedral group of the square: k x 90 degrees (k = 0..3), then a left-right flip or not


def symmetry_indices(size: int) -> np.ndarray:
    """(8, size * size) int32: for symmetry k, the flat source pixel of each flat output pixel, so that
    patch.reshape(S * S, 3)[table[k]] is np.rot90(patch, k % 4), flipped left-right for k >= 4."""
    flat = np.arange(size * size).reshape(size, size)
    tables = []
    for k in range(SYMMETRIES):
        turned = np.rot90(flat, k % 4)
        tables.append((np.fliplr(turned) if k >= 4 else turned).reshape(-1))
    return np.stack(tables).astype(np.int32)


def augmented(key: jax.Array, patches: jax.Array, symmetries: bool, brightness: float) -> jax.Array:
    """patches (..., S, S, 3) uint8, each under its own random symmetry (if `symmetries`) and brightness
    gain drawn uniformly from [1 - brightness, 1 + brightness] (rounded, clipped to 0..255). With both
    off, `patches` itself."""
    if not symmetries and not brightness:
        return patches
    size, channels = patches.shape[-2], patches.shape[-1]
    flat = patches.reshape(-1, size * size, channels)
    key_symmetry, key_gain = jax.random.split(key)
    if symmetries:
        k = jax.random.randint(key_symmetry, (flat.shape[0],), 0, SYMMETRIES)
        flat = jnp.take_along_axis(flat, jnp.asarray(symmetry_indices(size))[k][..., None], axis=1)
    if brightness:
        gain = jax.random.uniform(key_gain, (flat.shape[0], 1, 1), minval=1.0 - brightness, maxval=1.0 + brightness)
        flat = jnp.clip(jnp.round(flat.astype(jnp.float32) * gain), 0, 255).astype(patches.dtype)
    return flat.reshape(patches.shape)
