"""A terrain cost map of a whole site from a top-down picture of it: what a global route planner
needs from VRL-PAP.

A robot's stack plans its global route over a map of the site. Given an orthophoto of the site (an
aerial or drone image with a known ground resolution), the learned cost of the patch around each
cell of a planning grid is that cell's terrain cost:

    photo = Orthophoto(image, origin_m=(x0, y0), resolution_m=0.025)
    costs = cost_map(photo, centres, mask, run.patch, run.cost, run.params)   # (rows, cols)
    costs = median_filtered(costs, mask, 3)                                     # optional: less noise

Pixel [r, c] of `image` covers origin_m + (c, r) * resolution_m: rows run along +y, as the rows of
a map grid do (a north-up picture is `image[::-1]`). Patches are world-axis aligned and laid out as
`vrlpap_jax.projection.project_patch` lays out a patch of heading 0, so a model trained on camera
patches scores them unchanged. Sampling is bilinear with no area filter: give the photo about the
patch's resolution (`PatchSpec.resolution_m`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.projection import PatchSpec, patch_offsets

# Patches scored per jitted call: bounded memory for a large site.
CHUNK = 4096
# Grid rows median-filtered at once (`median_filtered`): bounded memory for a large site.
MEDIAN_ROWS = 256


@dataclasses.dataclass(frozen=True)
class Orthophoto:
    """A top-down picture of the ground: image (H, W, 3) uint8, pixel [r, c] covering origin_m +
    (c, r) * resolution_m (metres, world frame)."""

    image: np.ndarray
    origin_m: tuple[float, float]
    resolution_m: float

    def __post_init__(self):
        shape = np.shape(self.image)
        if len(shape) != 3 or shape[2] != 3 or shape[0] < 2 or shape[1] < 2:
            raise VrlpapError(f"orthophoto image: expected (H, W, 3) with H, W >= 2, got shape {shape}")
        if not self.resolution_m > 0:
            raise VrlpapError(f"orthophoto resolution_m: expected metres per pixel > 0, got {self.resolution_m}")


def orthophoto_patches(image: jax.Array, origin_m: jax.Array, resolution_m: float, centres: jax.Array,
                       patch: PatchSpec) -> jax.Array:
    """(N, S, S, 3) uint8 patches of an orthophoto's image (H, W, 3) centred on world points centres (N, 2),
    sampled bilinearly (edges clamped); supersampled patches are averaged over their k x k samples."""
    xy = centres[:, None, None, :] + jnp.asarray(patch_offsets(patch))[None]  # (N, S*k, S*k, 2)
    u = (xy[..., 0] - origin_m[0]) / resolution_m - 0.5
    v = (xy[..., 1] - origin_m[1]) / resolution_m - 0.5
    rows, cols = image.shape[:2]
    u, v = jnp.clip(u, 0.0, cols - 1.0), jnp.clip(v, 0.0, rows - 1.0)
    u0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, cols - 2)
    v0 = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, rows - 2)
    fu, fv = (u - u0)[..., None], (v - v0)[..., None]
    px = image.astype(jnp.float32)
    top = px[v0, u0] + fu * (px[v0, u0 + 1] - px[v0, u0])
    bottom = px[v0 + 1, u0] + fu * (px[v0 + 1, u0 + 1] - px[v0 + 1, u0])
    samples = top + fv * (bottom - top)
    n, k = patch.size_px, patch.supersample
    mean = samples.reshape(len(centres), n, k, n, k, 3).mean(axis=(2, 4))
    return jnp.clip(jnp.round(mean), 0, 255).astype(jnp.uint8)


def photo_cells(photo: Orthophoto, cell_m: float, patch: PatchSpec) -> tuple[np.ndarray, np.ndarray]:
    """A planning grid over the photo: (centres (rows, cols, 2) world metres of cells of cell_m from the
    photo's origin, inside (rows, cols) bool: the cell's patch lies wholly within the photo)."""
    height, width = np.shape(photo.image)[:2]
    size = np.array([width, height]) * photo.resolution_m
    cols, rows = (int(n) for n in np.floor(size / cell_m + 1e-9))
    c, r = np.meshgrid(np.arange(cols), np.arange(rows))
    centres = np.asarray(photo.origin_m) + (np.stack([c, r], -1) + 0.5) * cell_m
    offset = centres - np.asarray(photo.origin_m)
    half = 0.5 * patch.size_m - 1e-9
    inside = np.all((offset >= half) & (offset <= size - half), axis=-1)
    return centres, inside


def cost_map(photo: Orthophoto, centres: np.ndarray, mask: np.ndarray, patch: PatchSpec, cost_fn: Callable,
             params) -> np.ndarray:
    """(rows, cols) float32: cost_fn(params, patches (N, S, S, 3) uint8) -> (N,) of the patch centred on
    each True cell of mask (rows, cols), centres (rows, cols, 2) world metres; 0 elsewhere."""
    if np.shape(centres) != (*np.shape(mask), 2):
        raise VrlpapError(f"cost_map centres: expected shape {(*np.shape(mask), 2)} (the mask's and 2), "
                          f"got {np.shape(centres)}")
    points = np.asarray(centres, np.float32)[np.asarray(mask, bool)]
    image, origin = jnp.asarray(photo.image, jnp.uint8), jnp.asarray(photo.origin_m, jnp.float32)
    out = np.zeros(len(points), np.float32)
    for start in range(0, len(points), CHUNK):
        chunk = points[start:start + CHUNK]
        padded = np.concatenate([chunk, np.repeat(chunk[-1:], CHUNK - len(chunk), axis=0)])
        scores = _scores(cost_fn, params, image, origin, float(photo.resolution_m), jnp.asarray(padded), patch)
        out[start:start + len(chunk)] = np.asarray(scores)[:len(chunk)]
    grid = np.zeros(np.shape(mask), np.float32)
    grid[np.asarray(mask, bool)] = out
    return grid


@functools.partial(jax.jit, static_argnames=("cost_fn", "resolution_m", "patch"))
def _scores(cost_fn: Callable, params, image: jax.Array, origin: jax.Array, resolution_m: float, xy: jax.Array,
            patch: PatchSpec) -> jax.Array:
    """cost_fn's score of the patch around each of xy (CHUNK, 2); jitted once per cost function, patch
    and photo size, so every route grid of a run after the first reuses the compiled call."""
    return cost_fn(params, orthophoto_patches(image, origin, resolution_m, xy, patch))


def median_filtered(costs: np.ndarray, known: np.ndarray, size: int) -> np.ndarray:
    """(rows, cols), of costs' float type: each known cell's median cost over the known cells of the
    size x size neighbourhood around it (size odd); other cells as they were. One patch's learned cost scatters
    within a terrain class (a texture's detail), so a route over the raw map weaves between cells
    that score cheap by chance; the median removes that scatter and, unlike a blur, keeps a straight
    edge between two classes where it was. size 1: the costs unchanged."""
    costs, known = np.asarray(costs), np.asarray(known, bool)
    costs = costs.astype(np.result_type(costs, np.float32))
    if costs.ndim != 2 or known.shape != costs.shape:
        raise VrlpapError(f"median_filtered: expected costs and known of one (rows, cols) shape, got "
                          f"{costs.shape} and {known.shape}")
    if size < 1 or size % 2 == 0:
        raise VrlpapError(f"median_filtered size: expected an odd number of cells >= 1, got {size}")
    if size == 1 or not known.any():
        return costs.copy()
    padded = np.pad(np.where(known, costs, np.nan), size // 2, constant_values=np.nan)
    windows = np.lib.stride_tricks.sliding_window_view(padded, (size, size))  # (rows, cols, size, size), a view
    out = costs.copy()
    for r in range(0, costs.shape[0], MEDIAN_ROWS):  # in bands: a large site's windows would not fit in memory
        band, keep = out[r:r + MEDIAN_ROWS], known[r:r + MEDIAN_ROWS]
        band[keep] = np.nanmedian(windows[r:r + MEDIAN_ROWS][keep].reshape(-1, size * size), axis=-1)
    return out  # each known cell's window holds the cell itself, so no median is of NaNs alone
