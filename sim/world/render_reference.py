"""Frozen reference: the camera renderer as it was before the fast path (sim/render.py at cf7a8d2).

Kept verbatim (only this docstring differs) so tests/test_sim_render_reference.py can compare
frames of the fast renderer against it and bench/bench_render_reference.py can time both in one
run. Do not optimise or change this file; change sim/world/render.py.

The original module docstring follows.

A batched camera renderer in pure JAX: the robot's camera looking at a terrain world.

Each raw (distorted) pixel is undistorted with the calibration's lens model (the inverse of what
`vrlpap_jax.camera.project_ground` applies), giving a ray from the camera centre. The ray meets
the ground plane z = 0 and the obstacles (vertical cylinders, oriented boxes, tree canopies as
spheroids); the nearest hit wins. Ground colour: the hit cell's class texture (and the second
class of a hybrid cell, blended), sampled trilinearly from its mip pyramid at the level that
matches the pixel's footprint on the ground, optionally with several taps along the footprint's
long axis (anisotropic filtering), times the baked light map (shadows, albedo variation).
Obstacles are Lambert-shaded from the world's sun. Rays above the horizon see a sky gradient;
far hits fade into haze. Per-frame exposure gain, shadow strength and sensor noise vary with an
optional key, so `warp_to_bev` / `project_patch` of a rendered frame undo exactly this camera.

Two entry points:
    rays = camera_rays(camera, base_from_camera)        # per camera, once (pose-independent)
    image = render_rays(rays, world, pose, key, spec)    # per frame: jit, vmap over poses/worlds
    image = render_camera(camera, base_from_camera, world, pose, key, spec)   # both in one
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sim.world import textures as tex
from sim.world.worlds import BOX, CYLINDER, World, blend_at
from vrlpap_jax.camera import Camera, normalized_from_pixels, undistort_normalized
from vrlpap_jax.validate import above, at_least, checked, each, within

# Ground hits farther than this (metres) are clamped: they only see the coarsest mip and haze,
# and the clamp keeps texel indices far inside int32.
MAX_GROUND_RANGE_M = 2000.0
# Rays whose direction's z is above this (pointing up or almost level) miss the ground.
HORIZON_DZ = -1e-6
# Hits closer than this along the ray are ignored (the ray starts at the camera centre).
MIN_HIT_M = 1e-3


@checked(at_least(1, "max_visible_cylinders", "max_visible_boxes", "strip_columns", "aniso_taps"),
         at_least(1.0, "max_anisotropy"),
         above(0, "haze_m"),
         within(0, 1, "shadow_strength", "ambient"),
         each(within(0, 255, "sky_horizon_rgb", "sky_zenith_rgb", "canopy_rgb")),
         at_least(0.0, "exposure_std", "shadow_strength_std", "noise_std"))
@dataclasses.dataclass(frozen=True)
class RenderSpec:
    """Static renderer settings (hashable: a jit static argument or closed over)."""

    max_visible_cylinders: int = 4  # cylinders (trees, bollards) tested per pixel: the nearest that can be in its strip
    max_visible_boxes: int = 2  # boxes (benches, tables) tested per pixel, likewise
    strip_columns: int = 16  # image columns per culling strip (rounded down to a divisor of the width)
    aniso_taps: int = 2  # texture taps along the footprint's long axis (1: plain trilinear mip)
    max_anisotropy: float = 4.0  # the mip level follows at least long_axis / this (limits aliasing)
    lod_bias: float = 0.0  # added to the mip level (positive: blurrier)
    canopies: bool = True  # render tree canopies (they cast the baked shadows either way)
    shadow_strength: float = 0.55  # share of the light a full shadow removes (ambient light stays)
    ambient: float = 0.45  # obstacle shading: light reaching faces turned away from the sun
    haze_m: float = 150.0  # distance over which far ground fades towards the horizon colour (1/e)
    sky_horizon_rgb: tuple[float, float, float] = (200.0, 215.0, 230.0)
    sky_zenith_rgb: tuple[float, float, float] = (95.0, 140.0, 205.0)
    canopy_rgb: tuple[float, float, float] = (55.0, 95.0, 40.0)
    # Per-frame variation, used only when a key is given:
    exposure_std: float = 0.12  # relative std of the exposure gain (log-normal)
    shadow_strength_std: float = 0.1  # std of the shadow strength (clouds, time of day)
    noise_std: float = 2.0  # per-pixel sensor noise, 8-bit levels


@struct.dataclass
class CameraRays:
    """Per-pixel rays of a camera in the robot base frame (pose-independent).

    origin: (3,) camera centre. dirs: (H, W, 3) unit ray directions. ground_xy: (H, W, 2) where
    the ray meets the ground (clamped far away), ground_t: (H, W) distance along the ray to it
    (inf: no ground hit). footprint_major: (H, W, 2) ground-plane vector of the pixel's long
    footprint axis (metres per pixel), footprint_minor: (H, W) length of its short axis.
    view_azimuth: () bearing of the view's centre from the base x axis; strip_bearings: (S, 2)
    smallest and largest bearing of the rays of each strip of `strip_columns` image columns,
    relative to view_azimuth (radians; each strip tests only the obstacles it can see).
    noise: (H, W, 3) int8 sensor-noise pattern (`noise_pattern`).
    """

    origin: jax.Array
    dirs: jax.Array
    ground_xy: jax.Array
    ground_t: jax.Array
    footprint_major: jax.Array
    footprint_minor: jax.Array
    view_azimuth: jax.Array
    strip_bearings: jax.Array
    noise: jax.Array
    strip_columns: int = struct.field(pytree_node=False)


def camera_rays(camera: Camera, base_from_camera: jax.Array,
                strip_target: int = RenderSpec.strip_columns) -> CameraRays:
    """The rays of every raw pixel (distortion removed the camera's way). base_from_camera: (4, 4);
    strip_target: columns per obstacle-culling strip (rounded down to a divisor of the width)."""
    T = jnp.asarray(base_from_camera, jnp.float32)
    v, u = jnp.meshgrid(jnp.arange(camera.height, dtype=jnp.float32),
                        jnp.arange(camera.width, dtype=jnp.float32), indexing="ij")
    xy = undistort_normalized(normalized_from_pixels(camera.K, jnp.stack([u, v], -1)), camera.dist)
    d_cam = jnp.concatenate([xy, jnp.ones_like(xy[..., :1])], -1)
    d = d_cam @ T[:3, :3].T
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    o = T[:3, 3]
    hits = d[..., 2] < HORIZON_DZ
    t = jnp.where(hits, -o[2] / jnp.where(hits, d[..., 2], -1.0), jnp.inf)
    t_clamped = jnp.minimum(t, MAX_GROUND_RANGE_M)
    g = o[:2] + t_clamped[..., None] * d[..., :2]

    # Footprint from finite differences of neighbouring pixels' ground points (includes the lens).
    du = _central_diff(g, axis=1)
    dv = _central_diff(g, axis=0)
    fx, fy = camera.K[0, 0], camera.K[1, 1]
    # Where a neighbour misses the ground, fall back to the pinhole estimate t / f / |cos|.
    approx_minor = t_clamped / jnp.sqrt(fx * fy)
    approx_major = approx_minor / jnp.maximum(jnp.abs(d[..., 2]), 1e-3)
    nu, nv = jnp.linalg.norm(du, axis=-1), jnp.linalg.norm(dv, axis=-1)
    ok = hits & _neighbours_hit(hits) & jnp.isfinite(nu) & jnp.isfinite(nv) & (t < MAX_GROUND_RANGE_M)
    major_vec = jnp.where((nv >= nu)[..., None], dv, du)
    major_vec = jnp.where(ok[..., None], major_vec, jnp.stack([approx_major * d[..., 0], approx_major * d[..., 1]], -1)
                          / jnp.maximum(jnp.linalg.norm(d[..., :2], axis=-1, keepdims=True), 1e-6))
    minor = jnp.where(ok, jnp.minimum(nu, nv), approx_minor)
    centre = jnp.mean(d[..., :2].reshape(-1, 2), axis=0)
    view_az = jnp.arctan2(centre[1], centre[0])
    columns = strip_width(camera.width, strip_target)
    return CameraRays(origin=o, dirs=d, ground_xy=g, ground_t=t, footprint_major=major_vec, footprint_minor=minor,
                      view_azimuth=view_az, strip_bearings=_strip_bearings(d, view_az, columns),
                      noise=noise_pattern(camera.height, camera.width), strip_columns=columns)


def _central_diff(a: jax.Array, axis: int) -> jax.Array:
    """Derivative per pixel along `axis`: central differences inside, one-sided at the borders."""
    n = a.shape[axis]
    nxt = jnp.take(a, jnp.minimum(jnp.arange(n) + 1, n - 1), axis=axis)
    prv = jnp.take(a, jnp.maximum(jnp.arange(n) - 1, 0), axis=axis)
    span = jnp.where((jnp.arange(n) == 0) | (jnp.arange(n) == n - 1), 1.0, 2.0)
    shape = [1] * a.ndim
    shape[axis] = n
    return (nxt - prv) / span.reshape(shape)


def _neighbours_hit(hits: jax.Array) -> jax.Array:
    p = jnp.pad(hits, 1, mode="edge")
    return p[:-2, 1:-1] & p[2:, 1:-1] & p[1:-1, :-2] & p[1:-1, 2:]


# --------------------------------------------------------------------------- public renderers


def render_camera(camera: Camera, base_from_camera: jax.Array, world: World, pose: jax.Array,
                  key: jax.Array | None = None, spec: RenderSpec = RenderSpec()) -> jax.Array:
    """(H, W, 3) uint8 image seen by the camera on the robot at pose (x, y, theta) in `world`.

    key: a typed PRNG key for per-frame exposure, shadow strength and sensor noise (None: the
    nominal frame, deterministic). Vmappable over pose, world and key.
    """
    return render_rays(camera_rays(camera, base_from_camera, spec.strip_columns), world, pose, key, spec)


def render_rays(rays: CameraRays, world: World, pose: jax.Array, key: jax.Array | None = None,
                spec: RenderSpec = RenderSpec()) -> jax.Array:
    """`render_camera` with precomputed `camera_rays` (the fast path for many frames)."""
    linear = render_linear(rays, world, pose, spec, _frame_params(key, spec))
    if key is not None and spec.noise_std > 0:
        linear = linear + spec.noise_std * frame_noise(rays, jax.random.fold_in(key, 3))
    return jnp.clip(jnp.round(linear), 0, 255).astype(jnp.uint8)


# The stored noise pattern holds unit-std noise scaled by this into int8.
NOISE_SCALE = 32.0


def noise_pattern(height: int, width: int) -> jax.Array:
    """(H, W, 3) int8 unit-std Gaussian noise times NOISE_SCALE (clipped at 4 std)."""
    noise = jax.random.normal(jax.random.key(20240613), (height, width, 3))
    return jnp.round(jnp.clip(noise, -3.97, 3.97) * NOISE_SCALE).astype(jnp.int8)


def frame_noise(rays: CameraRays, key: jax.Array) -> jax.Array:
    """(H, W, 3) zero-mean unit-std sensor noise for one frame.

    The camera's stored noise pattern, rolled by a random offset and flipped in sign at random:
    per-pixel random numbers cost more than the rest of the frame on a CPU, and sensor noise
    needs only the right scale and no structure, not fresh draws per pixel.
    """
    shift_key, sign_key = jax.random.split(key)
    h, w, _ = rays.noise.shape
    shift = jax.random.randint(shift_key, (2,), 0, jnp.array([h, w]))
    sign = jnp.where(jax.random.bernoulli(sign_key), 1.0, -1.0) / NOISE_SCALE
    return jnp.roll(rays.noise, (shift[0], shift[1]), axis=(0, 1)).astype(jnp.float32) * sign


@struct.dataclass
class FrameParams:
    """Per-frame appearance: exposure gain and shadow strength."""

    gain: jax.Array
    shadow_strength: jax.Array


def _frame_params(key, spec: RenderSpec) -> FrameParams:
    if key is None:
        return FrameParams(jnp.float32(1.0), jnp.float32(spec.shadow_strength))
    gain_key, shadow_key = jax.random.split(key)
    gain = jnp.exp(spec.exposure_std * jax.random.normal(gain_key))
    strength = jnp.clip(spec.shadow_strength + spec.shadow_strength_std * jax.random.normal(shadow_key), 0.0, 0.9)
    return FrameParams(gain.astype(jnp.float32), strength.astype(jnp.float32))


def render_linear(rays: CameraRays, world: World, pose: jax.Array, spec: RenderSpec,
                  params: FrameParams) -> jax.Array:
    """(H, W, 3) float32 colours before noise and quantisation."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    R = jnp.array([[c, -s], [s, c]])
    origin_xy = R @ rays.origin[:2] + pose[:2]
    origin = jnp.concatenate([origin_xy, rays.origin[2:]])
    dirs_xy = rays.dirs[..., :2] @ R.T
    dirs = jnp.concatenate([dirs_xy, rays.dirs[..., 2:]], -1)
    ground_xy = rays.ground_xy @ R.T + pose[:2]
    major = rays.footprint_major @ R.T

    ground = _ground_colour(world, ground_xy, major, rays.footprint_minor, spec, params)
    hit_t, hit_rgb = _obstacle_hits(world, origin, dirs, pose[2] + rays.view_azimuth, rays.strip_bearings,
                                    rays.strip_columns, spec)
    sky = _sky_colour(dirs, spec)
    horizon = jnp.asarray(spec.sky_horizon_rgb, jnp.float32)

    obstacle_first = hit_t < rays.ground_t
    t = jnp.minimum(hit_t, rays.ground_t)
    colour = jnp.where(obstacle_first[..., None], hit_rgb, ground)
    haze = 1.0 - jnp.exp(-jnp.where(jnp.isfinite(t), t, 0.0) / spec.haze_m)
    colour = colour + haze[..., None] * (horizon - colour)
    colour = jnp.where(jnp.isfinite(t)[..., None], colour, sky)
    return colour * params.gain


# --------------------------------------------------------------------------- ground


def _ground_colour(world: World, xy: jax.Array, major: jax.Array, minor: jax.Array, spec: RenderSpec,
                   params: FrameParams) -> jax.Array:
    a, b, w = blend_at(world, xy)
    taps = spec.aniso_taps
    major_len = jnp.linalg.norm(major, axis=-1)
    footprint = jnp.maximum(jnp.maximum(major_len / taps, minor), major_len / spec.max_anisotropy)
    lod = jnp.log2(jnp.maximum(footprint, 1e-9) / world.texture_m) + spec.lod_bias
    offsets = (jnp.arange(taps, dtype=jnp.float32) + 0.5) / taps - 0.5
    mips = world.texture_mips

    def sample(cls, taps):
        total = 0.0
        for k in range(taps):
            p = xy + offsets[k] * major if taps > 1 else xy
            total = total + _sample_mips(mips, world.texture_size, cls, (p - world.origin_m) / world.texture_m, lod)
        return total / taps

    colour = sample(a, taps)
    # The second class of hybrid cells (weight <= 0.5, most cells pure) with one tap: half the cost.
    colour = colour + w[..., None] * (sample(b, 1) - colour)
    light = _sample_clamped(world.light_map, (xy - world.origin_m) / world.cell_m - 0.5)
    shade = 1.0 - params.shadow_strength * light[..., 0]
    return colour * (shade * light[..., 1])[..., None]


def _sample_mips(mips: jax.Array, size: int, cls: jax.Array, uv0: jax.Array, lod: jax.Array) -> jax.Array:
    """Trilinear sample of packed mip pyramids (C, M, 3) at level-0 texel coords uv0 (..., 2).

    Textures wrap around (they tile the world); texel centres sit at integer + 0.5.
    """
    levels = tex.mip_levels(size)
    lod = jnp.clip(lod, 0.0, levels - 1.0)
    l0 = jnp.floor(lod).astype(jnp.int32)
    l1 = jnp.minimum(l0 + 1, levels - 1)
    frac = (lod - l0)[..., None]
    offsets = jnp.asarray(tex.mip_offsets(size))
    C, M = mips.shape[0], mips.shape[1]
    flat = mips.reshape(C * M, 3)
    base = cls * M

    def level(lv):
        n = jnp.right_shift(jnp.int32(size), lv)
        mask = n - 1  # sizes are powers of two: wrapping is a bitwise and
        scale = jnp.ldexp(jnp.float32(1.0), -lv)
        u = uv0[..., 0] * scale - 0.5
        v = uv0[..., 1] * scale - 0.5
        u0f, v0f = jnp.floor(u), jnp.floor(v)
        fu, fv = (u - u0f)[..., None], (v - v0f)[..., None]
        u0, v0 = u0f.astype(jnp.int32), v0f.astype(jnp.int32)
        u1, v1 = (u0 + 1) & mask, (v0 + 1) & mask
        u0, v0 = u0 & mask, v0 & mask
        start = base + offsets[lv]
        row0, row1 = start + v0 * n, start + v1 * n

        def tap(row, uu):
            return flat[row + uu].astype(jnp.float32)

        t00, t01 = tap(row0, u0), tap(row0, u1)
        t10, t11 = tap(row1, u0), tap(row1, u1)
        top = t00 + fu * (t01 - t00)
        bottom = t10 + fu * (t11 - t10)
        return top + fv * (bottom - top)

    c0 = level(l0)
    c1 = level(l1)
    return c0 + frac * (c1 - c0)


def _sample_clamped(grid: jax.Array, uv: jax.Array) -> jax.Array:
    """Bilinear sample of a (rows, cols, D) grid at (col, row) coords, clamped at the edges."""
    rows, cols = grid.shape[:2]
    u = jnp.clip(uv[..., 0], 0.0, cols - 1.0)
    v = jnp.clip(uv[..., 1], 0.0, rows - 1.0)
    u0 = jnp.minimum(jnp.floor(u).astype(jnp.int32), cols - 2)
    v0 = jnp.minimum(jnp.floor(v).astype(jnp.int32), rows - 2)
    fu, fv = (u - u0)[..., None], (v - v0)[..., None]
    g00, g01 = grid[v0, u0], grid[v0, u0 + 1]
    g10, g11 = grid[v0 + 1, u0], grid[v0 + 1, u0 + 1]
    top = g00 + fu * (g01 - g00)
    bottom = g10 + fu * (g11 - g10)
    return top + fv * (bottom - top)


# --------------------------------------------------------------------------- obstacles


def strip_width(width: int, target: int = 16) -> int:
    """Columns per culling strip: the largest divisor of the image width up to `target`."""
    return max(d for d in range(1, min(target, width) + 1) if width % d == 0)


def _strip_bearings(d: jax.Array, view_az: jax.Array, columns: int) -> jax.Array:
    """(S, 2) smallest and largest horizontal bearing (relative to view_az) of each strip's rays."""
    az = jnp.arctan2(d[..., 1], d[..., 0]) - view_az
    az = jnp.mod(az + jnp.pi, 2 * jnp.pi) - jnp.pi
    H, W = az.shape
    strips = az.reshape(H, W // columns, columns)
    lo, hi = jnp.min(strips, axis=(0, 2)), jnp.max(strips, axis=(0, 2))
    # A ray close to vertical has an ill-defined bearing: its strip may see any bearing.
    steep = jnp.min(jnp.linalg.norm(d[..., :2], axis=-1).reshape(H, W // columns, columns), axis=(0, 2)) < 0.05
    return jnp.stack([jnp.where(steep, -jnp.pi, lo), jnp.where(steep, jnp.pi, hi)], -1)


def visible_obstacles(world: World, origin_xy: jax.Array, heading: jax.Array, bearings: jax.Array, kind: int,
                      count: int) -> tuple[jax.Array, jax.Array]:
    """Per culling strip, the `count` obstacle slots of `kind` nearest the camera that it can see.

    A strip sees a slot when the slot's bounding circle (canopy included) overlaps the strip's
    wedge of bearings, `bearings` (S, 2) relative to `heading`. Returns slots (S, count) int32
    and valid (S, count) bool (False pads when fewer are in view).
    """
    v = world.obstacle_xy - origin_xy
    dist = jnp.linalg.norm(v, axis=-1)
    bound = jnp.where(world.obstacle_kind == BOX, jnp.linalg.norm(world.obstacle_size, axis=-1),
                      jnp.maximum(world.obstacle_size[:, 0], world.canopy_radius))
    spread = jnp.where(dist > bound, jnp.arcsin(jnp.clip(bound / jnp.maximum(dist, 1e-6), 0.0, 1.0)), jnp.pi)
    bearing = jnp.arctan2(v[:, 1], v[:, 0]) - heading
    centre = 0.5 * (bearings[:, 0] + bearings[:, 1])
    half = 0.5 * (bearings[:, 1] - bearings[:, 0])
    off = jnp.abs(jnp.mod(bearing[None, :] - centre[:, None] + jnp.pi, 2 * jnp.pi) - jnp.pi)  # (S, K)
    seen = (world.obstacle_kind == kind)[None, :] & (off <= half[:, None] + spread[None, :])
    score = jnp.where(seen, -dist[None, :], -jnp.inf)
    values, slots = jax.lax.top_k(score, count)
    return slots, jnp.isfinite(values)


def _obstacle_hits(world: World, origin: jax.Array, dirs: jax.Array, heading: jax.Array, bearings: jax.Array,
                   columns: int, spec: RenderSpec):
    """Nearest obstacle hit per ray: distance (H, W) (inf: none) and shaded colour (H, W, 3).

    The image is cut into vertical strips of `columns` columns; each strip tests only the few
    obstacles that can appear in it (`visible_obstacles`), nearest first.
    """
    H, W = dirs.shape[:2]
    S = W // columns
    strip_dirs = dirs.reshape(H, S, columns, 3).transpose(1, 0, 2, 3)  # (S, H, columns, 3)
    K = world.max_obstacles

    # The scans keep only the nearest hit's distance, normal and what it was (slot k, or K + k
    # for slot k's canopy); shading happens once at the end, not per candidate.
    def keep_nearest(carry, t, n, code):
        best_t, best_n, best_code = carry
        closer = t < best_t
        return (jnp.where(closer, t, best_t), jnp.where(closer[..., None], n, best_n),
                jnp.where(closer, code, best_code))

    def one_strip(d, cyl_slots, cyl_ok, box_slots, box_ok):
        def cylinder(carry, p):
            ok, k = p
            xy = world.obstacle_xy[k]
            t, n = _ray_cylinder(origin, d, xy, world.obstacle_size[k, 0], world.obstacle_height[k])
            carry = keep_nearest(carry, jnp.where(ok, t, jnp.inf), n, k)
            if spec.canopies:
                c_radius = world.canopy_radius[k]
                t_can, n_can = _ray_spheroid(origin, d, xy, c_radius, world.canopy_z[k])
                carry = keep_nearest(carry, jnp.where(ok & (c_radius > 0), t_can, jnp.inf), n_can, K + k)
            return carry, None

        def box(carry, p):
            ok, k = p
            t, n = _ray_box(origin, d, world.obstacle_xy[k], world.obstacle_size[k], world.obstacle_yaw[k],
                            world.obstacle_height[k])
            return keep_nearest(carry, jnp.where(ok, t, jnp.inf), n, k), None

        carry = (jnp.full(d.shape[:-1], jnp.inf, jnp.float32), jnp.zeros(d.shape, jnp.float32),
                 jnp.zeros(d.shape[:-1], jnp.int32))
        if cyl_slots is not None:
            carry, _ = jax.lax.scan(cylinder, carry, (cyl_ok, cyl_slots))
        if box_slots is not None:
            carry, _ = jax.lax.scan(box, carry, (box_ok, box_slots))
        return carry

    def select(kind, count):
        if count <= 0:
            return None, None
        return visible_obstacles(world, origin[:2], heading, bearings, kind, min(count, K))

    cyl_slots, cyl_ok = select(CYLINDER, spec.max_visible_cylinders)
    box_slots, box_ok = select(BOX, spec.max_visible_boxes)
    in_axes = (0, *(None if a is None else 0 for a in (cyl_slots, cyl_ok, box_slots, box_ok)))
    t, n, code = jax.vmap(one_strip, in_axes=in_axes)(strip_dirs, cyl_slots, cyl_ok, box_slots, box_ok)
    t = t.transpose(1, 0, 2).reshape(H, W)
    n = n.transpose(1, 0, 2, 3).reshape(H, W, 3)
    code = code.transpose(1, 0, 2).reshape(H, W)

    # Lambert from the sun plus ambient; trunks and boxes darker near the ground (occlusion).
    lit = spec.ambient + (1 - spec.ambient) * jnp.maximum(jnp.sum(n * world.sun_dir, -1), 0.0)
    z = origin[2] + jnp.where(jnp.isfinite(t), t, 0.0) * dirs[..., 2]
    is_canopy = code >= K
    occlusion = jnp.where(is_canopy, 1.0, 0.7 + 0.3 * jnp.clip(z / 0.4, 0.0, 1.0))
    base = jnp.where(is_canopy[..., None], jnp.asarray(spec.canopy_rgb, jnp.float32),
                     world.obstacle_rgb[jnp.where(is_canopy, code - K, code)])
    return t, base * (lit * occlusion)[..., None]


def _ray_cylinder(o, d, centre, radius, height):
    """First hit of rays o + t d with a vertical cylinder (side or top cap) standing on z = 0.

    Returns t (...,) (inf: miss) and the unit normal (..., 3) there.
    """
    ox, oy = o[0] - centre[0], o[1] - centre[1]
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    a = jnp.maximum(dx * dx + dy * dy, 1e-12)
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - radius * radius
    disc = b * b - a * c
    t_side = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a
    z_side = o[2] + t_side * dz
    side_ok = (disc >= 0) & (t_side > MIN_HIT_M) & (z_side >= 0) & (z_side <= height)
    # The top cap, seen from above.
    safe_dz = jnp.where(jnp.abs(dz) > 1e-9, dz, -1e-9)
    t_cap = (height - o[2]) / safe_dz
    cx, cy = ox + t_cap * dx, oy + t_cap * dy
    cap_ok = (o[2] > height) & (t_cap > MIN_HIT_M) & (cx * cx + cy * cy <= radius * radius)
    t_side = jnp.where(side_ok, t_side, jnp.inf)
    t_cap = jnp.where(cap_ok, t_cap, jnp.inf)
    use_cap = t_cap < t_side
    n_side = jnp.stack([(ox + t_side * dx) / radius, (oy + t_side * dy) / radius, jnp.zeros_like(dx)], -1)
    n_cap = jnp.stack([jnp.zeros_like(dx), jnp.zeros_like(dx), jnp.ones_like(dx)], -1)
    n = jnp.where(use_cap[..., None], n_cap, n_side)
    n = jnp.where(jnp.isfinite(n), n, 0.0)
    return jnp.minimum(t_side, t_cap), n


def _ray_box(o, d, centre, half, yaw, height):
    """First hit of rays with an oriented box (half extents `half`, yaw) on z = 0, `height` tall.

    Slab test in the box frame. Returns t (...,) (inf: miss) and the unit normal (..., 3).
    """
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    px, py = o[0] - centre[0], o[1] - centre[1]
    lox, loy = c * px + s * py, -s * px + c * py
    ldx = c * d[..., 0] + s * d[..., 1]
    ldy = -s * d[..., 0] + c * d[..., 1]
    ldz = d[..., 2]

    def slab(lo, ld, a, b):
        inv = 1.0 / jnp.where(jnp.abs(ld) > 1e-9, ld, jnp.where(ld >= 0, 1e-9, -1e-9))
        t0, t1 = (a - lo) * inv, (b - lo) * inv
        return jnp.minimum(t0, t1), jnp.maximum(t0, t1)

    nx, fx = slab(lox, ldx, -half[0], half[0])
    ny, fy = slab(loy, ldy, -half[1], half[1])
    nz, fz = slab(o[2], ldz, 0.0, height)
    t_near = jnp.maximum(jnp.maximum(nx, ny), nz)
    t_far = jnp.minimum(jnp.minimum(fx, fy), fz)
    hit = (t_near <= t_far) & (t_near > MIN_HIT_M)
    # The face hit last among the three entering slabs; its normal faces the ray.
    on_x = nx >= jnp.maximum(ny, nz)
    on_y = ~on_x & (ny >= nz)
    sx = jnp.where(on_x, -jnp.sign(ldx), 0.0)
    sy = jnp.where(on_y, -jnp.sign(ldy), 0.0)
    sz = jnp.where(on_x | on_y, 0.0, -jnp.sign(ldz))
    n = jnp.stack([c * sx - s * sy, s * sx + c * sy, sz], -1)
    return jnp.where(hit, t_near, jnp.inf), n


def _ray_spheroid(o, d, centre, radius, z_range):
    """First hit of rays with the spheroid of horizontal radius `radius` spanning z_range."""
    zc = 0.5 * (z_range[0] + z_range[1])
    rz = jnp.maximum(0.5 * (z_range[1] - z_range[0]), 1e-3)
    r = jnp.maximum(radius, 1e-3)
    scale = jnp.stack([1.0 / r, 1.0 / r, 1.0 / rz])
    oc = (o - jnp.stack([centre[0], centre[1], zc])) * scale
    ds = d * scale
    a = jnp.sum(ds * ds, -1)
    b = jnp.sum(ds * oc, -1)
    c = jnp.sum(oc * oc) - 1.0
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a
    ok = (disc >= 0) & (t > MIN_HIT_M)
    p = (oc + t[..., None] * ds) * scale  # gradient of the implicit surface ~ normal
    n = p / jnp.maximum(jnp.linalg.norm(p, axis=-1, keepdims=True), 1e-9)
    return jnp.where(ok, t, jnp.inf), n


def _sky_colour(dirs: jax.Array, spec: RenderSpec) -> jax.Array:
    up = jnp.clip(dirs[..., 2] / 0.5, 0.0, 1.0)[..., None]
    h = jnp.asarray(spec.sky_horizon_rgb, jnp.float32)
    z = jnp.asarray(spec.sky_zenith_rgb, jnp.float32)
    return h + up * (z - h)


# --------------------------------------------------------------------------- host helpers


def base_from_camera_of(calibration) -> np.ndarray:
    """(4, 4) base_from_camera of a Calibration (raises if it has only point correspondences)."""
    from vrlpap_jax.errors import CalibrationError

    if calibration.base_from_camera is None:
        raise CalibrationError("rendering needs the camera's pose on the robot (calibration base_from_camera); "
                               "this calibration has only ground/image point correspondences")
    return np.asarray(calibration.base_from_camera, np.float32)
