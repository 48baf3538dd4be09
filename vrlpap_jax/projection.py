"""The projection operator P(s1, s2), bird's-eye views and patch tiling, as pure JAX.

Poses are SE(2) ground poses (x, y, theta) in metres and radians. A ground pose s1 is the centre
and heading of a patch; a camera pose s2 is the robot base pose at which the image was taken.

Image convention: images are (height, width, channels), uint8 in [0, 255] or float in the same
range; patches and BEV images come back in the image's dtype (uint8 rounded).

BEV and patch convention (tested in tests/test_projection.py): the top row is the far edge, the
columns run from the left (+y) to the right (-y), so the picture is the view from above with the
robot (or the patch's heading) driving up the page. Pixel (row i, column j) samples the ground
at the centre of its cell: forward = top - (i + 0.5) * resolution, left = left_edge - (j + 0.5) *
resolution.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vrlpap_jax.camera import Camera, distort_normalized, normalized_from_pixels, pixels_from_normalized, project_ground
from vrlpap_jax.errors import CalibrationError
from vrlpap_jax.geometry import base_to_world, world_to_base
from vrlpap_jax.validate import Relation, above, at_least, checked, increasing, within


@checked(increasing("x_range_m", "y_range_m"),
         above(0, "resolution_m"),
         Relation("resolution_m", lambda b: b.shape[0] * b.shape[1] <= 64e6, "a raster of at most 64 M pixels"))
@dataclasses.dataclass(frozen=True)
class BevSpec:
    """A bird's-eye-view raster of the ground in the robot base frame."""

    x_range_m: tuple[float, float] = (0.5, 4.0)  # forward extent, near to far
    y_range_m: tuple[float, float] = (-2.0, 2.0)  # lateral extent, right to left (left positive)
    resolution_m: float = 0.01  # metres per BEV pixel

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the BEV image."""
        return (round((self.x_range_m[1] - self.x_range_m[0]) / self.resolution_m),
                round((self.y_range_m[1] - self.y_range_m[0]) / self.resolution_m))

    def pixel_to_ground(self) -> np.ndarray:
        """(3, 3) affine map from BEV pixel (j, i, 1) = (col, row, 1) to base-frame ground (x, y, 1)."""
        r = self.resolution_m
        return np.array([[0.0, -r, self.x_range_m[1] - 0.5 * r],
                         [-r, 0.0, self.y_range_m[1] - 0.5 * r],
                         [0.0, 0.0, 1.0]])


@checked(at_least(1, "size_px", "supersample"),
         above(0, "resolution_m"),
         within(0, 1, "min_validity", low_open=True))
@dataclasses.dataclass(frozen=True)
class PatchSpec:
    """The square ground patch cut by P(s1, s2)."""

    size_px: int = 40  # patch side in pixels (paper: 40)
    resolution_m: float = 0.01  # metres per patch pixel (paper: 40 px ~ 0.4 m)
    heading_aligned: bool = True  # rotate the patch with s1's heading (else world-axis aligned)
    supersample: int = 1  # k x k samples per patch pixel, averaged: area filtering near the camera
    min_validity: float = 0.85  # patches with less of their area in view are invalid (runtime: 15 % empty)

    @property
    def size_m(self) -> float:
        return self.size_px * self.resolution_m


@checked(increasing("x_range_m", "y_range_m"),
         Relation("x_range_m", lambda t: min(t.grid_shape) >= 1,
                  lambda t: f"ranges that hold at least one {t.patch.size_m:g} m patch (patch.size_px x resolution_m)"))
@dataclasses.dataclass(frozen=True)
class TileSpec:
    """A grid of patches over the ground in front of the robot (one frame's "whole image")."""

    x_range_m: tuple[float, float] = (0.6, 4.2)  # forward extent covered by patch cells
    y_range_m: tuple[float, float] = (-2.0, 2.0)  # lateral extent covered by patch cells
    patch: PatchSpec = PatchSpec()

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(rows, cols): rows from far to near, cols from left to right, like the BEV."""
        s = self.patch.size_m
        return (math.floor((self.x_range_m[1] - self.x_range_m[0]) / s + 1e-9),
                math.floor((self.y_range_m[1] - self.y_range_m[0]) / s + 1e-9))

    def centres(self) -> np.ndarray:
        """(num_tiles, 2) base-frame centres, row-major over `grid_shape` (far row first)."""
        rows, cols = self.grid_shape
        s = self.patch.size_m
        x = self.x_range_m[1] - (np.arange(rows) + 0.5) * s
        y = self.y_range_m[1] - (np.arange(cols) + 0.5) * s
        X, Y = np.meshgrid(x, y, indexing="ij")
        return np.stack([X.ravel(), Y.ravel()], axis=-1).astype(np.float32)


class Tiles(NamedTuple):
    """All patches of one frame on the tile grid.

    patches: (num_tiles, size, size, C) in the image's dtype; centres_m: (num_tiles, 2) in the
    base frame; validity: (num_tiles,) share of each patch in view, in [0, 1].
    """

    patches: jax.Array
    centres_m: jax.Array
    validity: jax.Array


# --------------------------------------------------------------------------- sampling


def bilinear_sample(image: jax.Array, uv: jax.Array, frame: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Samples `image` (H, W, C) at pixel coordinates uv (..., 2) = (col, row).

    Like cv2.remap with INTER_LINEAR and BORDER_CONSTANT 0: neighbours outside the image count as
    zero. With `frame` (an int index, broadcastable to uv's leading shape), `image` is a stack
    (F, H, W, C) and each point reads its own frame: one gather, so that vmapping over points
    never copies whole frames. Returns float32 values (..., C) and inside (...,): the
    point lies within the image.
    """
    height, width = image.shape[-3:-1]
    u, v = uv[..., 0], uv[..., 1]
    inside = (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
    # Clamp far-off coordinates first so that floor/int conversion stays well defined.
    u = jnp.clip(u, -2.0, width + 1.0)
    v = jnp.clip(v, -2.0, height + 1.0)
    u0, v0 = jnp.floor(u), jnp.floor(v)
    fu, fv = (u - u0)[..., None], (v - v0)[..., None]
    u0, v0 = u0.astype(jnp.int32), v0.astype(jnp.int32)
    # Index (frame, row, column) rather than a flattened stack: a stack of full-resolution frames
    # holds more than 2**31 values, past what an int32 flat index reaches.
    frames = () if frame is None else (jnp.broadcast_to(jnp.asarray(frame, jnp.int32), u0.shape),)

    def tap(du, dv):
        uu, vv = u0 + du, v0 + dv
        ok = (uu >= 0) & (uu < width) & (vv >= 0) & (vv < height)
        at = (*frames, jnp.clip(vv, 0, height - 1), jnp.clip(uu, 0, width - 1))
        return jnp.where(ok[..., None], image.at[at].get(mode="promise_in_bounds").astype(jnp.float32), 0.0)

    top = tap(0, 0) * (1 - fu) + tap(1, 0) * fu
    bottom = tap(0, 1) * (1 - fu) + tap(1, 1) * fu
    return top * (1 - fv) + bottom * fv, inside


def check_image_size(camera: Camera, image, stacked: bool = False) -> None:
    """Shapes are static under jit, so this check costs nothing at run time."""
    if image.ndim != 3 + stacked or tuple(image.shape[-3:-1]) != (camera.height, camera.width):
        expected = "(frames, height, width, channels)" if stacked else "(height, width, channels)"
        raise CalibrationError(
            f"image has shape {tuple(image.shape)}; the calibration expects {expected} = "
            f"({'F, ' if stacked else ''}{camera.height}, {camera.width}, C)"
        )


def _as_image_dtype(values: jax.Array, dtype) -> jax.Array:
    if jnp.issubdtype(dtype, jnp.integer):
        info = jnp.iinfo(dtype)
        return jnp.clip(jnp.round(values), info.min, info.max).astype(dtype)
    return values.astype(dtype)


def sample_ground(camera: Camera, image: jax.Array, xy_base: jax.Array,
                  frame: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Colours of base-frame ground points (..., 2) in the raw image: (..., C) float32 and
    visible (...,): in front of the camera and inside the image. Invisible points read 0.
    With `frame`, `image` is a stack of frames and the points read that frame (bilinear_sample)."""
    check_image_size(camera, image, stacked=frame is not None)
    uv, in_front = project_ground(camera, xy_base)
    values, inside = bilinear_sample(image, uv, frame)
    visible = in_front & inside
    return jnp.where(visible[..., None], values, 0.0), visible


def undistort_image(camera: Camera, image: jax.Array) -> jax.Array:
    """The image as a distortion-free pinhole camera with the same K would see it.

    Equal to cv2.undistort(image, K, D) within interpolation error. image: (H, W, C).
    """
    check_image_size(camera, image)
    v, u = jnp.meshgrid(jnp.arange(camera.height, dtype=jnp.float32),
                        jnp.arange(camera.width, dtype=jnp.float32), indexing="ij")
    xy = normalized_from_pixels(camera.K, jnp.stack([u, v], axis=-1))
    src = pixels_from_normalized(camera.K, distort_normalized(xy, camera.dist))
    values, _ = bilinear_sample(image, src)
    return _as_image_dtype(values, image.dtype)


def bev_ground_points(bev: BevSpec) -> np.ndarray:
    """(rows, cols, 2) base-frame ground point at the centre of every BEV pixel."""
    rows, cols = bev.shape
    j, i = np.meshgrid(np.arange(cols), np.arange(rows))
    A = bev.pixel_to_ground()
    return np.stack([A[0, 0] * j + A[0, 1] * i + A[0, 2], A[1, 0] * j + A[1, 1] * i + A[1, 2]], axis=-1).astype(
        np.float32)


def bev_image_homography(camera_homography: np.ndarray, bev: BevSpec) -> np.ndarray:
    """(3, 3) map from BEV pixels to undistorted image pixels: for cv2.warpPerspective with
    WARP_INVERSE_MAP on an undistorted image (the reference `warp_to_bev` is tested against)."""
    return np.asarray(camera_homography, dtype=float) @ bev.pixel_to_ground()


def warp_to_bev(camera: Camera, image: jax.Array, bev: BevSpec = BevSpec()) -> tuple[jax.Array, jax.Array]:
    """Raw camera image -> bird's-eye view, sampled straight from the distorted image.

    Returns bev_image: (rows, cols, C) in the image's dtype and visible: (rows, cols) bool.
    """
    values, visible = sample_ground(camera, image, jnp.asarray(bev_ground_points(bev)))
    return _as_image_dtype(values, image.dtype), visible


# --------------------------------------------------------------------------- patches


def patch_offsets(spec: PatchSpec) -> np.ndarray:
    """(size*k, size*k, 2) sample offsets in the patch frame (forward, left) from its centre,
    k = spec.supersample; row 0 is the far edge, column 0 the left edge."""
    n = spec.size_px * spec.supersample
    step = spec.resolution_m / spec.supersample
    c = (np.arange(n) + 0.5) * step - 0.5 * spec.size_m
    forward, left = np.meshgrid(-c, -c, indexing="ij")
    return np.stack([forward, left], axis=-1).astype(np.float32)


def _patch_from_samples(values, visible, spec: PatchSpec, dtype):
    k = spec.supersample
    n = spec.size_px
    values = values.reshape(n, k, n, k, -1).mean(axis=(1, 3))
    validity = jnp.mean(visible.astype(jnp.float32))
    return _as_image_dtype(values, dtype), validity


def project_patch(camera: Camera, image: jax.Array, camera_pose: jax.Array, ground_pose: jax.Array,
                  spec: PatchSpec = PatchSpec()) -> tuple[jax.Array, jax.Array]:
    """P(s1, s2): the patch of ground at pose s1 = `ground_pose` as seen in `image`, taken at
    s2 = `camera_pose` (both (3,) world x, y, theta).

    Returns patch: (size, size, C) in the image's dtype, pixels out of view set to 0, and
    validity: () share of the patch's samples that are in front of the camera and in the image.
    """
    return _project_patch(camera, image, None, camera_pose, ground_pose, spec)


def _project_patch(camera, image, frame, camera_pose, ground_pose, spec):
    heading = ground_pose[2] if spec.heading_aligned else jnp.zeros_like(ground_pose[2])
    patch_frame = jnp.stack([ground_pose[0], ground_pose[1], heading])
    xy_world = base_to_world(patch_frame, jnp.asarray(patch_offsets(spec)))
    values, visible = sample_ground(camera, image, world_to_base(camera_pose, xy_world), frame)
    return _patch_from_samples(values, visible, spec, image.dtype)


def project_patches_from_frames(camera: Camera, frames: jax.Array, frame_index: jax.Array, camera_poses: jax.Array,
                                ground_poses: jax.Array, spec: PatchSpec = PatchSpec()) -> tuple[jax.Array, jax.Array]:
    """P(s1_n, s2_n) for N pairs over a stack of frames, as training cuts triplet patches on device.

    frames: (F, H, W, C); frame_index: (N,) int, the frame each pair reads; camera_poses: (N, 3)
    the pose s2 that frame was taken at; ground_poses: (N, 3). Returns (N, size, size, C), (N,).
    Reads pixels straight from the stack (no per-pair frame copies).
    """
    return jax.vmap(_project_patch, in_axes=(None, None, 0, 0, 0, None))(
        camera, frames, frame_index, camera_poses, ground_poses, spec)


def extract_patches(camera: Camera, image: jax.Array, camera_pose: jax.Array, ground_poses: jax.Array,
                    spec: PatchSpec = PatchSpec()) -> tuple[jax.Array, jax.Array]:
    """P(s1_n, s2) for many ground poses in one image: (N, 3) -> (N, size, size, C), (N,)."""
    return jax.vmap(project_patch, in_axes=(None, None, None, 0, None))(camera, image, camera_pose, ground_poses, spec)


def tile_frame(camera: Camera, image: jax.Array, tiles: TileSpec = TileSpec()) -> Tiles:
    """All patches of one frame on the robot-frame tile grid (heading = the robot's)."""
    centres = jnp.asarray(tiles.centres())
    poses = jnp.concatenate([centres, jnp.zeros_like(centres[:, :1])], axis=-1)
    patches, validity = extract_patches(camera, image, jnp.zeros(3), poses, tiles.patch)
    return Tiles(patches, centres, validity)
