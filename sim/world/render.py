"""A batched camera renderer in pure JAX: the robot's camera looking at a terrain world.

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

Entry points:
    rays = camera_rays(camera, base_from_camera)        # per camera, once (pose-independent)
    image = render_rays(rays, world, pose, key, spec)    # per frame: jit, vmap over poses/worlds
    image = render_camera(camera, base_from_camera, world, pose, key, spec)   # both in one
    ortho = render_ground(world, xy, resolution_m, spec)  # the ground from straight above (a site map)
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sim.world import textures as tex
from sim.world.worlds import BOX, CYLINDER, World
from vrlpap_jax.camera import Camera, normalized_from_pixels, undistort_normalized
from vrlpap_jax.geometry import wrap_angle

# Ground hits farther than this (metres) are clamped: they only see the coarsest mip and haze,
# and the clamp keeps texel indices far inside int32.
MAX_GROUND_RANGE_M = 2000.0
# Rays whose direction's z is above this (pointing up or almost level) miss the ground.
HORIZON_DZ = -1e-6
# Hits closer than this along the ray are ignored (the ray starts at the camera centre).
MIN_HIT_M = 1e-3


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
    noise: (2H, 2W, 3) int8 sensor-noise pattern (`noise_pattern`) tiled 2 x 2 (`frame_noise`).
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
                      noise=jnp.tile(noise_pattern(camera.height, camera.width), (2, 2, 1)), strip_columns=columns)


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


def render_ground(world: World, xy: jax.Array, resolution_m: float, spec: RenderSpec = RenderSpec()) -> jax.Array:
    """(..., 3) uint8 ground seen straight from above at world points xy (..., 2): an orthophoto
    whose pixels are `resolution_m` across (texture mip level, shadows and albedo as the camera
    sees them; no obstacles, exposure or noise). Samples the same texture pyramids as the camera."""
    shape = xy.shape[:-1]
    major = jnp.broadcast_to(jnp.asarray([resolution_m, 0.0], jnp.float32), (*shape, 2))
    minor = jnp.full(shape, resolution_m, jnp.float32)
    top_down = dataclasses.replace(spec, aniso_taps=1)
    linear = _ground_colour(world, xy[..., 0], xy[..., 1], major[..., 0], major[..., 1], major, minor, top_down,
                            _frame_params(None, top_down))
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
    needs only the right scale and no structure, not fresh draws per pixel. The roll is one
    window of the 2 x 2 tiled pattern, the same values as `jnp.roll`: XLA fused jnp.roll's dynamic
    wrap-around into the whole frame's computation, which then took twice as long on a CPU.
    """
    shift_key, sign_key = jax.random.split(key)
    h, w = rays.noise.shape[0] // 2, rays.noise.shape[1] // 2
    shift = jax.random.randint(shift_key, (2,), 0, jnp.array([h, w]))
    sign = jnp.where(jax.random.bernoulli(sign_key), 1.0, -1.0) / NOISE_SCALE
    window = jax.lax.dynamic_slice(rays.noise, (h - shift[0], w - shift[1], 0), (h, w, 3))
    return window.astype(jnp.float32) * sign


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
    """(H, W, 3) float32 colours before noise and quantisation.

    Works in the robot's base frame, where the rays are fixed: per frame only the ground points
    (for the terrain lookup) and the few visible obstacles are moved, the rays never are.
    """
    cos_t, sin_t = jnp.cos(pose[2]), jnp.sin(pose[2])
    gx, gy = _rotate(rays.ground_xy[..., 0], rays.ground_xy[..., 1], cos_t, sin_t)
    mx, my = _rotate(rays.footprint_major[..., 0], rays.footprint_major[..., 1], cos_t, sin_t)
    ground = _ground_colour(world, gx + pose[0], gy + pose[1], mx, my, rays.footprint_major, rays.footprint_minor,
                            spec, params)
    hit_t, hit_rgb = _obstacle_hits(world, rays, pose, spec)
    sky = _sky_colour(rays.dirs, spec)
    horizon = jnp.asarray(spec.sky_horizon_rgb, jnp.float32)

    obstacle_first = hit_t < rays.ground_t
    t = jnp.minimum(hit_t, rays.ground_t)
    colour = jnp.where(obstacle_first[..., None], hit_rgb, ground)
    haze = 1.0 - jnp.exp(-jnp.where(jnp.isfinite(t), t, 0.0) / spec.haze_m)
    colour = colour + haze[..., None] * (horizon - colour)
    colour = jnp.where(jnp.isfinite(t)[..., None], colour, sky)
    return colour * params.gain


def _rotate(x: jax.Array, y: jax.Array, cos_t: jax.Array, sin_t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(x, y) rotated by the angle of (cos_t, sin_t), written out: a matmul with a 2-long inner
    axis is far slower on a CPU than four multiply-adds."""
    return cos_t * x - sin_t * y, sin_t * x + cos_t * y


# --------------------------------------------------------------------------- ground


def _ground_colour(world: World, x: jax.Array, y: jax.Array, major_x: jax.Array, major_y: jax.Array,
                   major_base: jax.Array, minor: jax.Array, spec: RenderSpec, params: FrameParams) -> jax.Array:
    """(H, W, 3) lit ground colour at world points (x, y); major_x/y: the footprint's long axis
    in the world frame, major_base (H, W, 2) the same in the base frame (its length sets the mip level)."""
    a, b, w = blend_classes(world, x, y)
    taps = spec.aniso_taps
    major_len = jnp.sqrt(major_base[..., 0] ** 2 + major_base[..., 1] ** 2)
    footprint = jnp.maximum(jnp.maximum(major_len / taps, minor), major_len / spec.max_anisotropy)
    lod = jnp.log2(jnp.maximum(footprint, 1e-9) / world.texture_m) + spec.lod_bias
    offsets = (np.arange(taps, dtype=np.float32) + 0.5) / taps - 0.5

    def texel_coords(px, py):
        return jnp.stack([(px - world.origin_m[0]) / world.texture_m, (py - world.origin_m[1]) / world.texture_m], -1)

    def tap(offset):
        return texel_coords(x + offset * major_x, y + offset * major_y) if taps > 1 else texel_coords(x, y)

    mips, size = world.texture_mips, world.texture_size
    colour = sum(_sample_mips(mips, size, a, tap(o), lod) for o in offsets) / taps
    # The second class of hybrid cells (weight <= 0.5, most cells pure) with one tap: half the cost.
    colour = colour + w[..., None] * (_sample_mips(mips, size, b, texel_coords(x, y), lod) - colour)
    shadow, albedo = _sample_light(world.light_map, (x - world.origin_m[0]) / world.cell_m - 0.5,
                                   (y - world.origin_m[1]) / world.cell_m - 0.5)
    shade = 1.0 - params.shadow_strength * shadow
    return colour * (shade * albedo)[..., None]


def blend_classes(world: World, x: jax.Array, y: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`sim.world.worlds.blend_at` at world points (x, y) (...,), the same result with fewer gathers.

    The four cells' classes come from one flat gather each; the winner is picked by a chain of
    selects (first of equal keys wins, as argmax does) instead of stacking and an argmax, and
    only its blend class and weight are gathered.
    """
    rows, cols = world.shape
    u = (x - world.origin_m[0]) / world.cell_m - 0.5
    v = (y - world.origin_m[1]) / world.cell_m - 0.5
    u0f, v0f = jnp.floor(u), jnp.floor(v)
    fu, fv = jnp.clip(u - u0f, 0.0, 1.0), jnp.clip(v - v0f, 0.0, 1.0)
    u0, v0 = u0f.astype(jnp.int32), v0f.astype(jnp.int32)
    c0, c1 = jnp.clip(u0, 0, cols - 1), jnp.clip(u0 + 1, 0, cols - 1)
    r0, r1 = jnp.clip(v0, 0, rows - 1) * cols, jnp.clip(v0 + 1, 0, rows - 1) * cols
    cells = [r0 + c0, r0 + c1, r1 + c0, r1 + c1]
    weights = [(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv]
    classes = [_take(world.class_map.reshape(-1), cell) for cell in cells]
    # The same sums in the same order as blend_at, so ties break the same way.
    scores = [sum(jnp.where(classes[i] == classes[j], weights[i], 0.0) for i in range(4)) for j in range(4)]
    best_key, best_cell, best_class = scores[0] + 1e-3 * weights[0], cells[0], classes[0]
    for j in range(1, 4):
        key = scores[j] + 1e-3 * weights[j]
        better = key > best_key
        best_key = jnp.where(better, key, best_key)
        best_cell = jnp.where(better, cells[j], best_cell)
        best_class = jnp.where(better, classes[j], best_class)
    return (best_class, _take(world.blend_class.reshape(-1), best_cell),
            _take(world.blend_weight.reshape(-1), best_cell))


def _take(table: jax.Array, index: jax.Array) -> jax.Array:
    """table[index] along the first axis for indices the caller keeps in range (no clamping)."""
    return table.at[index].get(mode="promise_in_bounds")


def _sample_mips(mips: jax.Array, size: int, cls: jax.Array, uv0: jax.Array, lod: jax.Array) -> jax.Array:
    """Trilinear sample of packed mip pyramids (C, M, 3) at level-0 texel coords uv0 (..., 2).

    Textures wrap around (they tile the world); texel centres sit at integer + 0.5.
    """
    levels = tex.mip_levels(size)
    lod = jnp.clip(lod, 0.0, levels - 1.0)
    l0 = jnp.floor(lod).astype(jnp.int32)
    l1 = jnp.minimum(l0 + 1, levels - 1)
    frac = (lod - l0)[..., None]
    C, M = mips.shape[0], mips.shape[1]
    flat = mips.reshape(C * M, 3)
    base = cls * M

    def level(lv):
        n = jnp.right_shift(jnp.int32(size), lv)
        mask = n - 1  # sizes are powers of two: wrapping is a bitwise and
        # 2^-lv from its exponent bits, and the level's start in closed form (the sum of the
        # larger levels' n^2 is 4 (size^2 - n^2) / 3): no per-pixel table lookups or ldexp.
        scale = jax.lax.bitcast_convert_type(jnp.left_shift(127 - lv, 23), jnp.float32)
        start = base + 4 * (size * size - n * n) // 3
        u = uv0[..., 0] * scale - 0.5
        v = uv0[..., 1] * scale - 0.5
        u0f, v0f = jnp.floor(u), jnp.floor(v)
        fu, fv = (u - u0f)[..., None], (v - v0f)[..., None]
        u0, v0 = u0f.astype(jnp.int32), v0f.astype(jnp.int32)
        u1, v1 = (u0 + 1) & mask, (v0 + 1) & mask
        u0, v0 = u0 & mask, v0 & mask
        row0, row1 = start + v0 * n, start + v1 * n

        def tap(row, uu):
            return _take(flat, row + uu).astype(jnp.float32)

        t00, t01 = tap(row0, u0), tap(row0, u1)
        t10, t11 = tap(row1, u0), tap(row1, u1)
        top = t00 + fu * (t01 - t00)
        bottom = t10 + fu * (t11 - t10)
        return top + fv * (bottom - top)

    c0 = level(l0)
    c1 = level(l1)
    return c0 + frac * (c1 - c0)


def _sample_light(light_map: jax.Array, u: jax.Array, v: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Bilinear (shadow, albedo) of the (rows, cols, 2) light map at (col, row) coords, clamped
    at the edges; one flat gather per corner."""
    rows, cols = light_map.shape[:2]
    u = jnp.clip(u, 0.0, cols - 1.0)
    v = jnp.clip(v, 0.0, rows - 1.0)
    # Clipped after the conversion too: a NaN coordinate must not index outside the map.
    u0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, cols - 2)
    v0 = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, rows - 2)
    fu, fv = (u - u0)[..., None], (v - v0)[..., None]
    flat = light_map.reshape(rows * cols, 2)
    i00 = v0 * cols + u0
    g00, g01 = _take(flat, i00), _take(flat, i00 + 1)
    g10, g11 = _take(flat, i00 + cols), _take(flat, i00 + cols + 1)
    top = g00 + fu * (g01 - g00)
    bottom = g10 + fu * (g11 - g10)
    light = top + fv * (bottom - top)
    return light[..., 0], light[..., 1]


# --------------------------------------------------------------------------- obstacles


def strip_width(width: int, target: int = 16) -> int:
    """Columns per culling strip: the largest divisor of the image width up to `target`."""
    return max(d for d in range(1, min(target, width) + 1) if width % d == 0)


def _strip_bearings(d: jax.Array, view_az: jax.Array, columns: int) -> jax.Array:
    """(S, 2) smallest and largest horizontal bearing (relative to view_az) of each strip's rays."""
    az = jnp.arctan2(d[..., 1], d[..., 0]) - view_az
    az = wrap_angle(az)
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


def _obstacle_hits(world: World, rays: CameraRays, pose: jax.Array, spec: RenderSpec):
    """Nearest obstacle hit per ray: distance (H, W) (inf: none) and shaded colour (H, W, 3).

    The image is cut into vertical strips of `strip_columns` columns; each strip tests only the
    few obstacles that can appear in it (`visible_obstacles`), nearest first. The tests run in
    the base frame, on the fixed rays, with each strip's candidates (and the sun) moved into it;
    per ray they keep only the nearest hit's distance, its cosine to the sun and what it was
    (slot k, or K + k for slot k's canopy), so shading happens once at the end.
    """
    H, W = rays.dirs.shape[:2]
    columns = rays.strip_columns
    S = W // columns
    K = world.max_obstacles
    cos_t, sin_t = jnp.cos(pose[2]), jnp.sin(pose[2])
    cam_x, cam_y = _rotate(rays.origin[0], rays.origin[1], cos_t, sin_t)
    cam_xy = jnp.stack([cam_x + pose[0], cam_y + pose[1]])
    heading = pose[2] + rays.view_azimuth
    centre_x, centre_y = _rotate(world.obstacle_xy[:, 0] - pose[0], world.obstacle_xy[:, 1] - pose[1], cos_t, -sin_t)
    sun_x, sun_y = _rotate(world.sun_dir[0], world.sun_dir[1], cos_t, -sin_t)
    sun = (sun_x, sun_y, world.sun_dir[2])
    yaw = world.obstacle_yaw - pose[2]
    o = rays.origin
    ray = _StripRays.of(rays.dirs, S, columns)

    def candidates(kind, count):
        """Per candidate j (leading axis) and strip, the slot to test and whether it is in view, shaped
        (J, 1, S, 1) to broadcast over the strip's rays."""
        slots, valid = visible_obstacles(world, cam_xy, heading, rays.strip_bearings, kind, min(count, K))
        return slots.T[:, None, :, None], valid.T[:, None, :, None]

    def keep_nearest(best, t, cos_sun, code):
        best_t, best_cos, best_code = best
        closer = t < best_t
        return jnp.where(closer, t, best_t), jnp.where(closer, cos_sun, best_cos), jnp.where(closer, code, best_code)

    # One lax.scan step per candidate: the loop keeps XLA from fusing all candidates' tests into
    # each of the three running minima (which recomputes them several times over).
    def cylinder_step(best, slot_valid):
        k, valid = slot_valid
        cx, cy = _take(centre_x, k), _take(centre_y, k)
        t, cos_sun = _cylinder_hit(o, ray, cx, cy, _take(world.obstacle_size[:, 0], k),
                                   _take(world.obstacle_height, k), sun)
        best = keep_nearest(best, jnp.where(valid, t, jnp.inf), cos_sun, k)
        if spec.canopies:
            radius = _take(world.canopy_radius, k)
            t, cos_sun = _spheroid_hit(o, ray, cx, cy, radius, _take(world.canopy_z[:, 0], k),
                                       _take(world.canopy_z[:, 1], k), sun)
            best = keep_nearest(best, jnp.where(valid & (radius > 0), t, jnp.inf), cos_sun, K + k)
        return best, None

    def box_step(best, slot_valid):
        k, valid = slot_valid
        t, cos_sun = _box_hit(o, ray, _take(centre_x, k), _take(centre_y, k), _take(world.obstacle_size[:, 0], k),
                              _take(world.obstacle_size[:, 1], k), _take(yaw, k), _take(world.obstacle_height, k), sun)
        return keep_nearest(best, jnp.where(valid, t, jnp.inf), cos_sun, k), None

    best = (jnp.full((H, S, columns), jnp.inf, jnp.float32), jnp.zeros((H, S, columns), jnp.float32),
            jnp.zeros((H, S, columns), jnp.int32))
    if spec.max_visible_cylinders > 0:
        best, _ = jax.lax.scan(cylinder_step, best, candidates(CYLINDER, spec.max_visible_cylinders))
    if spec.max_visible_boxes > 0:
        best, _ = jax.lax.scan(box_step, best, candidates(BOX, spec.max_visible_boxes))
    t, cos_sun, code = (a.reshape(H, W) for a in best)

    # Lambert from the sun plus ambient; trunks and boxes darker near the ground (occlusion).
    lit = spec.ambient + (1 - spec.ambient) * jnp.maximum(cos_sun, 0.0)
    z = o[2] + jnp.where(jnp.isfinite(t), t, 0.0) * rays.dirs[..., 2]
    is_canopy = code >= K
    occlusion = jnp.where(is_canopy, 1.0, 0.7 + 0.3 * jnp.clip(z / 0.4, 0.0, 1.0))
    base = jnp.where(is_canopy[..., None], jnp.asarray(spec.canopy_rgb, jnp.float32),
                     _take(world.obstacle_rgb, jnp.where(is_canopy, code - K, code)))
    return t, base * (lit * occlusion)[..., None]


@struct.dataclass
class _StripRays:
    """The fixed base-frame rays cut into culling strips, (H, S, columns) per component, with
    the per-ray terms the shape tests share (so each test is a few multiply-adds per ray)."""

    dx: jax.Array
    dy: jax.Array
    dz: jax.Array
    a_xy: jax.Array  # dx^2 + dy^2, at least 1e-12
    inv_a_xy: jax.Array
    inv_dz_cap: jax.Array  # 1 / dz, dz near 0 taken as -1e-9 (top caps are seen from above)
    inv_dz_slab: jax.Array  # 1 / dz, dz near 0 taken as +-1e-9 with dz's sign (box slabs)

    @classmethod
    def of(cls, dirs: jax.Array, strips: int, columns: int) -> _StripRays:
        H = dirs.shape[0]
        dx, dy, dz = (dirs[..., i].reshape(H, strips, columns) for i in range(3))
        a_xy = jnp.maximum(dx * dx + dy * dy, 1e-12)
        return cls(dx=dx, dy=dy, dz=dz, a_xy=a_xy, inv_a_xy=1.0 / a_xy,
                   inv_dz_cap=1.0 / jnp.where(jnp.abs(dz) > 1e-9, dz, -1e-9), inv_dz_slab=1.0 / _away_from_zero(dz))


def _away_from_zero(d: jax.Array) -> jax.Array:
    return jnp.where(jnp.abs(d) > 1e-9, d, jnp.where(d >= 0, 1e-9, -1e-9))


def _cylinder_hit(o, ray: _StripRays, cx, cy, radius, height, sun):
    """`_ray_cylinder` on strip rays from o (3,) in the base frame: (t, cosine of the hit normal to
    the sun); t inf on a miss."""
    ox, oy = o[0] - cx, o[1] - cy
    b = ox * ray.dx + oy * ray.dy
    c = ox * ox + oy * oy - radius * radius
    disc = b * b - ray.a_xy * c
    t_side = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) * ray.inv_a_xy
    z_side = o[2] + t_side * ray.dz
    side_ok = (disc >= 0) & (t_side > MIN_HIT_M) & (z_side >= 0) & (z_side <= height)
    t_cap = (height - o[2]) * ray.inv_dz_cap
    qx, qy = ox + t_cap * ray.dx, oy + t_cap * ray.dy
    cap_ok = (o[2] > height) & (t_cap > MIN_HIT_M) & (qx * qx + qy * qy <= radius * radius)
    t_side = jnp.where(side_ok, t_side, jnp.inf)
    t_cap = jnp.where(cap_ok, t_cap, jnp.inf)
    side_cos = ((ox + t_side * ray.dx) * sun[0] + (oy + t_side * ray.dy) * sun[1]) / radius
    return jnp.minimum(t_side, t_cap), jnp.where(t_cap < t_side, sun[2], side_cos)


def _spheroid_hit(o, ray: _StripRays, cx, cy, radius, z_bottom, z_top, sun):
    """`_ray_spheroid` on strip rays: (t, cosine of the hit normal to the sun); t inf on a miss."""
    zc = 0.5 * (z_bottom + z_top)
    inv_r = 1.0 / jnp.maximum(radius, 1e-3)
    inv_rz = 1.0 / jnp.maximum(0.5 * (z_top - z_bottom), 1e-3)
    ocx, ocy, ocz = (o[0] - cx) * inv_r, (o[1] - cy) * inv_r, (o[2] - zc) * inv_rz
    dsx, dsy, dsz = ray.dx * inv_r, ray.dy * inv_r, ray.dz * inv_rz
    a = dsx * dsx + dsy * dsy + dsz * dsz
    b = dsx * ocx + dsy * ocy + dsz * ocz
    c = ocx * ocx + ocy * ocy + ocz * ocz - 1.0
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a
    ok = (disc >= 0) & (t > MIN_HIT_M)
    px, py, pz = (ocx + t * dsx) * inv_r, (ocy + t * dsy) * inv_r, (ocz + t * dsz) * inv_rz  # ~ the normal
    cos_sun = (px * sun[0] + py * sun[1] + pz * sun[2]) / jnp.maximum(jnp.sqrt(px * px + py * py + pz * pz), 1e-9)
    return jnp.where(ok, t, jnp.inf), cos_sun


def _box_hit(o, ray: _StripRays, cx, cy, half_x, half_y, yaw, height, sun):
    """`_ray_box` on strip rays (yaw in the base frame): (t, cosine of the hit face's normal to the
    sun); t inf on a miss."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    px, py = o[0] - cx, o[1] - cy
    lox, loy = c * px + s * py, -s * px + c * py
    ldx = c * ray.dx + s * ray.dy
    ldy = -s * ray.dx + c * ray.dy

    def slab(lo, inv, a, b):
        t0, t1 = (a - lo) * inv, (b - lo) * inv
        return jnp.minimum(t0, t1), jnp.maximum(t0, t1)

    nx, fx = slab(lox, 1.0 / _away_from_zero(ldx), -half_x, half_x)
    ny, fy = slab(loy, 1.0 / _away_from_zero(ldy), -half_y, half_y)
    nz, fz = slab(o[2], ray.inv_dz_slab, 0.0, height)
    t_near = jnp.maximum(jnp.maximum(nx, ny), nz)
    t_far = jnp.minimum(jnp.minimum(fx, fy), fz)
    hit = (t_near <= t_far) & (t_near > MIN_HIT_M)
    # The face hit last among the three entering slabs; its normal faces the ray.
    on_x = nx >= jnp.maximum(ny, nz)
    on_y = ~on_x & (ny >= nz)
    cos_sun = jnp.where(on_x, -jnp.sign(ldx) * (c * sun[0] + s * sun[1]),
                        jnp.where(on_y, -jnp.sign(ldy) * (-s * sun[0] + c * sun[1]), -jnp.sign(ray.dz) * sun[2]))
    return jnp.where(hit, t_near, jnp.inf), cos_sun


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
