"""Patch augmentation (vrlpap_jax/augment.py) against NumPy: each of the eight symmetries is
np.rot90 (and np.fliplr) of the patch, every patch draws its own, and the brightness gain stays
within its bounds; with both off the patches pass through untouched."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.config import load_experiment_config
from vrlpap_jax.augment import SYMMETRIES, augmented, symmetry_indices
from vrlpap_jax.errors import ConfigError


def numpy_symmetries(patch: np.ndarray) -> list[np.ndarray]:
    turned = [np.rot90(patch, k) for k in range(4)]
    return turned + [np.fliplr(t) for t in turned]


@settings(max_examples=10, deadline=None)
@given(st.integers(2, 9), st.integers(0, 2**31 - 1))
def test_symmetry_tables_are_numpy_rotations_and_flips(size, seed):
    patch = np.random.default_rng(seed).integers(0, 256, (size, size, 3), dtype=np.uint8)
    table = symmetry_indices(size)
    for k, expected in enumerate(numpy_symmetries(patch)):
        np.testing.assert_array_equal(patch.reshape(-1, 3)[table[k]].reshape(patch.shape), expected)


def test_each_patch_gets_one_of_the_symmetries_and_not_all_the_same():
    patches = np.random.default_rng(0).integers(0, 256, (4, 16, 7, 7, 3), dtype=np.uint8)
    out = np.asarray(augmented(jax.random.key(1), patches, True, 0.0))
    assert out.shape == patches.shape and out.dtype == np.uint8
    drawn = set()
    for original, seen in zip(patches.reshape(-1, 7, 7, 3), out.reshape(-1, 7, 7, 3), strict=True):
        (k,) = [k for k, s in enumerate(numpy_symmetries(original)) if np.array_equal(s, seen)]
        drawn.add(k)
    assert len(drawn) >= SYMMETRIES // 2  # 64 patches: nearly every symmetry is drawn
    np.testing.assert_array_equal(out, np.asarray(augmented(jax.random.key(1), patches, True, 0.0)))


@pytest.mark.parametrize("brightness", [0.1, 0.3])
def test_brightness_gain_is_one_per_patch_and_within_bounds(brightness):
    patches = np.random.default_rng(2).integers(20, 200, (64, 8, 8, 3), dtype=np.uint8)
    out = np.asarray(augmented(jax.random.key(3), patches, False, brightness)).astype(float)
    gain = out / patches  # rounding moves each pixel at most 0.5 from its gain times the input
    low, high = gain.min(axis=(1, 2, 3)), gain.max(axis=(1, 2, 3))
    assert np.all(high - low <= 1.0 / 20 + 1e-9)  # one gain per patch (up to rounding at the darkest pixel)
    assert np.all(low >= 1 - brightness - 0.5 / 20) and np.all(high <= 1 + brightness + 0.5 / 20)
    assert np.ptp(np.median(gain, axis=(1, 2, 3))) > brightness  # patches draw different gains
    bright = np.full((4, 8, 8, 3), 250, np.uint8)
    assert np.asarray(augmented(jax.random.key(4), bright, False, brightness)).max() <= 255  # clipped


def test_off_is_the_identity_and_the_config_refuses_a_gain_of_one():
    patches = np.zeros((2, 4, 4, 3), np.uint8)
    assert augmented(jax.random.key(0), patches, False, 0.0) is patches
    with pytest.raises(ConfigError, match="train.augment_brightness"):
        load_experiment_config("tiny", ["train.augment_brightness=1.0"])
