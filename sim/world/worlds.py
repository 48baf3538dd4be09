"""Terrain worlds: a class map with hybrid cells, obstacles in fixed slots, textures, hidden costs.

A `World` is a flax.struct pytree of device arrays, so batches of worlds are stacked pytrees
that jitted code (renderer, lidar, physics, demonstrator) vmaps over. Worlds are generated on
the host with NumPy from a name and a seed (`make_world`), deterministically.

Grid convention (as `vrlpap_jax.synthetic` textures): cell [row, col] covers the world square
whose lower-left corner is origin_m + (col, row) * cell_m, so columns run along world x and rows
along world y (row 0 is the southern edge). World frame: x east, y north, z up, metres.

Hybrid cells: `class_map` holds the dominant class and `blend_class` the other one with its
share `blend_weight` in [0, 0.5]; pure cells have weight 0 (and blend_class = class_map).

Obstacles: K fixed slots so that every world of a kind batches. Slot k is empty when
obstacle_kind[k] == EMPTY; cylinders (trees, bollards) use obstacle_size[k, 0] as the radius;
boxes (benches, tables, boxes) use obstacle_size as half extents along their own x and y
(turned by obstacle_yaw). All stand on the ground and are obstacle_height tall. Trees also
have a canopy (above the robot) that only casts shadows; shadows are baked into `light_map`.

World names: "campus", "park", and "campus-novel", "park-novel" which add the class "novel"
across the natural shortcut (the default training worlds never contain it).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping, Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from scipy import ndimage

from sim.world import textures as tex
from vrlpap_jax.errors import VrlpapError

WORLD_NAMES = ("campus", "park", "campus-novel", "park-novel")

CAMPUS_CLASSES = ("pavers", "concrete", "brick", "grass", "mulch", "flowers", "shrubs", "dirt")
PARK_CLASSES = ("dirt", "grass", "mulch", "mud")
NOVEL_CLASS = "novel"

# Hidden preference costs per metre driven (the demonstrator's; the learner never sees them):
# sidewalks cheap (pavers < concrete < brick), dirt moderate, grass / mulch / mud higher,
# flowers and shrubs very high (and unsafe), the novel terrain high.
DEFAULT_COSTS = {
    "pavers": 0.10, "concrete": 0.15, "brick": 0.25, "dirt": 0.5, "grass": 1.0, "mulch": 1.5,
    "mud": 2.0, "novel": 3.0, "flowers": 8.0, "shrubs": 10.0,
}
UNSAFE_CLASSES = ("flowers", "shrubs")  # never to be driven on: a demo entering them is a failure
# Sliding friction coefficient of the wheels on each class (MuJoCo's first friction term): mud is
# slippery, loose gravel and mulch less grippy than pavement.
DEFAULT_FRICTION = {
    "pavers": 1.0, "concrete": 1.0, "brick": 0.95, "dirt": 0.8, "grass": 0.75, "mulch": 0.7,
    "mud": 0.35, "novel": 0.6, "flowers": 0.7, "shrubs": 0.7,
}
# Rolling resistance as a fraction of the weight (grass and mulch drag, pavement rolls freely).
DEFAULT_DRAG = {
    "pavers": 0.015, "concrete": 0.012, "brick": 0.02, "dirt": 0.04, "grass": 0.08, "mulch": 0.10,
    "mud": 0.12, "novel": 0.06, "flowers": 0.08, "shrubs": 0.15,
}

EMPTY, CYLINDER, BOX = 0, 1, 2  # obstacle_kind values

DEFAULT_SIZE_M = {"campus": 40.0, "park": 60.0}  # square worlds; park is larger for long drives


@struct.dataclass
class World:
    """One terrain world (or a batch of them, with a leading world axis on every array).

    Terrain (rows, cols) grid, cell [r, c] covering origin_m + (c, r) * cell_m:
      class_map: (rows, cols) int32 dominant class id; blend_class: (rows, cols) int32 second
      class of hybrid cells; blend_weight: (rows, cols) float32 its share in [0, 0.5] (0: pure);
      light_map: (rows, cols, 2) float32 [shadow fraction in [0, 1], albedo gain ~1].
    Per class (C,): class_costs float32 hidden costs per metre, unsafe bool, friction float32
      sliding friction, drag float32 rolling resistance fraction.
    Obstacles (K,): obstacle_xy (K, 2) m, obstacle_size (K, 2) m (radius, _) or half extents,
      obstacle_yaw (K,) rad, obstacle_kind (K,) int32 (EMPTY, CYLINDER, BOX), obstacle_height (K,)
      m, obstacle_rgb (K, 3) float32 colour.
    Canopies (K,): canopy_xy (K, 2), canopy_radius (K,) (0: none), canopy_z (K, 2) bottom, top m.
    Textures: texture_mips (C, M, 3) uint8, the packed mip pyramids of (T, T) textures
      (`sim.world.textures.build_mips`), texel [row, col] at origin_m + (col, row) * texture_m, tiled.
    sun_dir: (3,) unit vector towards the sun. origin_m: (2,). seed: () int32.
    Static: name, class_names, cell_m, texture_size (T), texture_m.
    """

    class_map: jax.Array
    blend_class: jax.Array
    blend_weight: jax.Array
    light_map: jax.Array
    origin_m: jax.Array
    class_costs: jax.Array
    unsafe: jax.Array
    friction: jax.Array
    drag: jax.Array
    obstacle_xy: jax.Array
    obstacle_size: jax.Array
    obstacle_yaw: jax.Array
    obstacle_kind: jax.Array
    obstacle_height: jax.Array
    obstacle_rgb: jax.Array
    canopy_xy: jax.Array
    canopy_radius: jax.Array
    canopy_z: jax.Array
    texture_mips: jax.Array
    sun_dir: jax.Array
    seed: jax.Array
    name: str = struct.field(pytree_node=False)
    class_names: tuple[str, ...] = struct.field(pytree_node=False)
    cell_m: float = struct.field(pytree_node=False)
    texture_size: int = struct.field(pytree_node=False)
    texture_m: float = struct.field(pytree_node=False)

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the terrain grid (the last two axes of class_map)."""
        return tuple(self.class_map.shape[-2:])

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    @property
    def max_obstacles(self) -> int:
        return self.obstacle_kind.shape[-1]

    def class_id(self, name: str) -> int:
        if name not in self.class_names:
            raise VrlpapError(f"world {self.name!r} has no terrain class {name!r} "
                              f"(it has: {', '.join(self.class_names)})")
        return self.class_names.index(name)


# --------------------------------------------------------------------------- lookups (jit-able)


def cell_index(world: World, xy_world: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(row, col) int32 of the cells holding world points (..., 2); clamped to the grid edge."""
    rows, cols = world.shape
    rc = jnp.floor((xy_world - world.origin_m) / world.cell_m).astype(jnp.int32)
    return jnp.clip(rc[..., 1], 0, rows - 1), jnp.clip(rc[..., 0], 0, cols - 1)


def terrain_at(world: World, xy_world: jax.Array) -> jax.Array:
    """Terrain class id (...,) int32 at world points (..., 2) (`blend_at`'s dominant class)."""
    return blend_at(world, xy_world)[0]


def blend_at(world: World, xy_world: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(class, blend_class, blend_weight) at world points (..., 2).

    Class boundaries are smooth rather than stepped along the cell grid: of the four cells
    around the point (by cell centre), each class scores the bilinear weights of its cells and
    the best-scoring class wins (ties: the lower cell index); its nearest such cell gives the
    hybrid blend. A cell's centre always reads its own cell; a straight boundary between cells
    stays where it is, corners round off and single-cell specks shrink to a curved diamond
    ((1 - |dx|)(1 - |dy|) > 1/2 in cell units). Points off the map read the edge cells.
    """
    rows, cols = world.shape
    uv = (xy_world - world.origin_m) / world.cell_m - 0.5
    u0f, v0f = jnp.floor(uv[..., 0]), jnp.floor(uv[..., 1])
    fu, fv = jnp.clip(uv[..., 0] - u0f, 0.0, 1.0), jnp.clip(uv[..., 1] - v0f, 0.0, 1.0)
    u0, v0 = u0f.astype(jnp.int32), v0f.astype(jnp.int32)
    cs = [jnp.clip(u0, 0, cols - 1), jnp.clip(u0 + 1, 0, cols - 1)]
    rs = [jnp.clip(v0, 0, rows - 1), jnp.clip(v0 + 1, 0, rows - 1)]
    cells = [(rs[0], cs[0]), (rs[0], cs[1]), (rs[1], cs[0]), (rs[1], cs[1])]
    weights = [(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv]
    classes = [world.class_map[r, c] for r, c in cells]
    scores = [sum(jnp.where(classes[i] == classes[j], weights[i], 0.0) for i in range(4)) for j in range(4)]
    # Among the winning class's cells, the one with the largest weight (nearest) gives the blend.
    keys = jnp.stack([scores[j] + 1e-3 * weights[j] for j in range(4)], -1)
    best = jnp.argmax(keys, axis=-1)
    r = jnp.choose(best, [c[0] for c in cells], mode="clip")
    c = jnp.choose(best, [c[1] for c in cells], mode="clip")
    return world.class_map[r, c], world.blend_class[r, c], world.blend_weight[r, c]


def cost_at(world: World, xy_world: jax.Array) -> jax.Array:
    """Hidden cost per metre (...,) float32 at world points, blended over hybrid cells."""
    a, b, w = blend_at(world, xy_world)
    return (1 - w) * world.class_costs[a] + w * world.class_costs[b]


@functools.partial(jax.jit, static_argnums=0)
def _at_points(fn, world: World, xy_world: jax.Array) -> jax.Array:
    return fn(world, xy_world)


def at_host_points(fn, world: World, xy_world: np.ndarray) -> np.ndarray:
    """fn(world, points) (`cost_at`, `terrain_at`, ...) at host points (..., 2), jitted over their number
    padded to a power of two: called eagerly, its ops compile again for every new number of points
    (about 1 s on the CPU for each trajectory an evaluation scores)."""
    points = np.asarray(xy_world, np.float32)
    flat = points.reshape(-1, 2)
    padded = np.zeros((max(64, 1 << max(len(flat) - 1, 0).bit_length()), 2), np.float32)
    padded[:len(flat)] = flat
    return np.asarray(_at_points(fn, world, jnp.asarray(padded)))[:len(flat)].reshape(points.shape[:-1])


# A hybrid cell counts as unsafe when an unsafe class has at least this share of it.
UNSAFE_SHARE = 0.25


def is_unsafe_at(world: World, xy_world: jax.Array) -> jax.Array:
    """(...,) bool: the ground at world points is unsafe to enter (flowers, shrubs) or off the map."""
    a, b, w = blend_at(world, xy_world)
    (x0, y0), (x1, y1) = _bounds_arrays(world)
    outside = (xy_world[..., 0] < x0) | (xy_world[..., 0] > x1) | (xy_world[..., 1] < y0) | (xy_world[..., 1] > y1)
    return world.unsafe[a] | (world.unsafe[b] & (w >= UNSAFE_SHARE)) | outside


def _bounds_arrays(world: World):
    rows, cols = world.shape
    return world.origin_m, world.origin_m + jnp.array([cols, rows], jnp.float32) * world.cell_m


def world_bounds(world: World) -> tuple[float, float, float, float]:
    """(x_min, y_min, x_max, y_max) metres of an unbatched world's terrain map (host floats)."""
    lo, hi = _bounds_arrays(world)
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def edge_distance_m(world: World, xy_world: np.ndarray) -> np.ndarray:
    """(...,) host distance of world points (..., 2) inside the map's edge (negative outside)."""
    x0, y0, x1, y1 = world_bounds(world)
    x, y = xy_world[..., 0], xy_world[..., 1]
    return np.minimum(np.minimum(x - x0, x1 - x), np.minimum(y - y0, y1 - y))


def obstacle_distance(world: World, xy_world: jax.Array) -> jax.Array:
    """Signed distance (...,) m from world points to the nearest obstacle footprint.

    Negative inside an obstacle; +inf when the world has no obstacles. Circles and oriented
    boxes in the ground plane (heights ignored).
    """
    d = obstacle_sdf(world, xy_world[..., None, :])
    return jnp.min(d, axis=-1)


def obstacle_sdf(world: World, xy_world: jax.Array) -> jax.Array:
    """Signed distance (..., K) from points (..., 2) (broadcast against the slots) to each slot."""
    p = xy_world - world.obstacle_xy
    c, s = jnp.cos(world.obstacle_yaw), jnp.sin(world.obstacle_yaw)
    local = jnp.stack([c * p[..., 0] + s * p[..., 1], -s * p[..., 0] + c * p[..., 1]], -1)
    q = jnp.abs(local) - world.obstacle_size
    box = jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1) + jnp.minimum(jnp.max(q, axis=-1), 0.0)
    circle = jnp.linalg.norm(p, axis=-1) - world.obstacle_size[..., 0]
    d = jnp.where(world.obstacle_kind == BOX, box, circle)
    return jnp.where(world.obstacle_kind == EMPTY, jnp.inf, d)


# --------------------------------------------------------------------------- batching


def stack_worlds(worlds: Sequence[World], share_textures: bool = False) -> World:
    """Stacks worlds of one kind into a batched World (leading axis = world).

    All must share the static fields and array shapes (same name and class names, grid,
    obstacle slots, texture size). With share_textures, the worlds must have identical
    textures and the batch keeps one unbatched copy: use `world_in_axes` to vmap over it.
    """
    if not worlds:
        raise VrlpapError("stack_worlds: needs at least one world")
    first = worlds[0]
    statics = ("name", "class_names", "cell_m", "texture_size", "texture_m")
    for i, w in enumerate(worlds):
        for f in statics:
            if getattr(w, f) != getattr(first, f):
                raise VrlpapError(f"stack_worlds: world {i} has {f}={getattr(w, f)!r}, world 0 has "
                                  f"{getattr(first, f)!r}; only worlds of one kind batch")
        if w.shape != first.shape or w.max_obstacles != first.max_obstacles:
            raise VrlpapError(f"stack_worlds: world {i} has grid {w.shape} and {w.max_obstacles} obstacle slots, "
                              f"world 0 has {first.shape} and {first.max_obstacles}")
    if share_textures:
        for i, w in enumerate(worlds):
            if not np.array_equal(np.asarray(w.texture_mips), np.asarray(first.texture_mips)):
                raise VrlpapError(f"stack_worlds: world {i} has other textures than world 0; "
                                  "share_textures needs identical textures (same terrain folders and texture seed)")
        rest = [w.replace(texture_mips=jnp.zeros((0,), jnp.uint8)) for w in worlds]
        stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *rest)
        return stacked.replace(texture_mips=first.texture_mips)
    return jax.tree.map(lambda *xs: jnp.stack(xs), *worlds)


def world_in_axes(batched: World) -> World:
    """vmap in_axes for a batched World: 0 everywhere, None for textures shared by `stack_worlds`."""
    axes = jax.tree.map(lambda _: 0, batched)
    shared = batched.texture_mips.ndim == 3
    return axes.replace(texture_mips=None if shared else 0)


def unstack_world(batched: World, index: int) -> World:
    """World `index` of a batch made by `stack_worlds` (either texture layout)."""
    axes = world_in_axes(batched)
    return jax.tree.map(lambda x, a: x if a is None else x[index], batched, axes)


# --------------------------------------------------------------------------- construction


def world_class_names(name: str) -> tuple[str, ...]:
    """The terrain class names of a world kind, in class-id order."""
    base = _base_name(name)
    classes = CAMPUS_CLASSES if base == "campus" else PARK_CLASSES
    return (*classes, NOVEL_CLASS) if name.endswith("-novel") else classes


def _base_name(name: str) -> str:
    if name not in WORLD_NAMES:
        raise VrlpapError(f"unknown world {name!r}: expected one of {', '.join(WORLD_NAMES)}")
    return name.removesuffix("-novel")


def make_world(name: str, seed: int = 0, terrain_folders: Mapping[str, str] | None = None,
               costs: Mapping[str, float] | None = None, size_m: float | None = None, cell_m: float = 0.1,
               max_obstacles: int = 64, texture_px: int = 256, texture_m: float = 0.01,
               texture_seed: int = 0, forks: int = 0, planting_strips: int = 0) -> World:
    """Generates a world procedurally from its name and seed (deterministic).

    terrain_folders: {class name: folder of top-down photos} replacing that class's texture
    (`--terrain NAME=FOLDER`); costs: {class name: hidden cost per metre} overriding
    `DEFAULT_COSTS` (`--cost NAME=VALUE`). size_m: side of the square world (default 40 m
    campus, 60 m park). cell_m: terrain cell size. max_obstacles: obstacle slots K (worlds
    batch only with equal K). texture_px (power of two) x texture_px texels of texture_m metres
    per class; textures depend on texture_seed and the folders only, not on `seed`, so worlds of
    one kind can share them (`stack_worlds(..., share_textures=True)`). forks (campus only): up to
    this many sidewalks fork round a flower bed, one branch of another sidewalk material (drawn from
    their own random stream, so that worlds without forks are as before). planting_strips (campus
    only): up to this many mulch strips with flower clusters along the sidewalks (`_planting_strip`,
    their own random stream too).
    Raises VrlpapError for unknown names, classes, bad costs or texture folders.
    """
    base = _base_name(name)
    class_names = world_class_names(name)
    terrain_folders = dict(terrain_folders or {})
    costs = dict(costs or {})
    _check_class_keys(terrain_folders, class_names, name, "--terrain")
    _check_class_keys(costs, class_names, name, "--cost")
    for k, v in costs.items():
        if not np.isfinite(v) or v < 0:
            raise VrlpapError(f"--cost {k}={v}: hidden costs must be finite and >= 0")
    size = float(size_m if size_m is not None else DEFAULT_SIZE_M[base])
    if not (10.0 <= size <= 1000.0) or cell_m <= 0 or size / cell_m > 4096:
        raise VrlpapError(f"world size {size} m with cells of {cell_m} m: expected 10..1000 m and at most "
                          "4096 cells a side")
    if max_obstacles < 1:
        raise VrlpapError(f"max_obstacles must be >= 1, got {max_obstacles}")
    if forks < 0 or planting_strips < 0:
        raise VrlpapError(f"forks and planting_strips must be >= 0, got {forks} and {planting_strips}")
    if texture_px < 4 or texture_px & (texture_px - 1):
        raise VrlpapError(f"texture_px must be a power of two >= 4, got {texture_px}")

    n = round(size / cell_m)
    rng = np.random.default_rng([seed, WORLD_NAMES.index(base), 7919])
    grid = _Grid(n, cell_m)
    layout = _campus_layout if base == "campus" else _park_layout
    extra = {"forks": (forks, np.random.default_rng([seed, 104729])),
             "strips": (planting_strips, np.random.default_rng([seed, 130363]))} if base == "campus" else {}
    terrain = layout(rng, grid, class_names, novel=name.endswith("-novel"), **extra)
    obstacles = terrain.obstacles[:max_obstacles]
    sun = _sun_direction(rng)
    light = np.stack([_shadow_map(grid, obstacles, sun, rng), _albedo_map(rng, grid)], axis=-1)

    textures = np.stack([
        _class_texture(c, terrain_folders.get(c), texture_px, texture_m, texture_seed) for c in class_names])
    cost = {**DEFAULT_COSTS, **costs}
    return World(
        class_map=jnp.asarray(terrain.cls, jnp.int32),
        blend_class=jnp.asarray(terrain.blend, jnp.int32),
        blend_weight=jnp.asarray(terrain.weight, jnp.float32),
        light_map=jnp.asarray(light, jnp.float32),
        origin_m=jnp.zeros(2, jnp.float32),
        class_costs=jnp.asarray([cost[c] for c in class_names], jnp.float32),
        unsafe=jnp.asarray([c in UNSAFE_CLASSES for c in class_names]),
        friction=jnp.asarray([DEFAULT_FRICTION[c] for c in class_names], jnp.float32),
        drag=jnp.asarray([DEFAULT_DRAG[c] for c in class_names], jnp.float32),
        **_obstacle_arrays(obstacles, max_obstacles),
        texture_mips=jnp.asarray(tex.build_mips(textures)),
        sun_dir=jnp.asarray(sun, jnp.float32),
        seed=jnp.asarray(seed, jnp.int32),
        name=name,
        class_names=class_names,
        cell_m=float(cell_m),
        texture_size=int(texture_px),
        texture_m=float(texture_m),
    )


def _check_class_keys(mapping, class_names, name, flag):
    for k in mapping:
        if k not in class_names:
            raise VrlpapError(f"{flag} {k}=...: world {name!r} has no terrain class {k!r} "
                              f"(it has: {', '.join(class_names)})")


@functools.lru_cache(maxsize=64)
def _cached_default_texture(class_name: str, size: int, texture_m: float, seed: int) -> np.ndarray:
    return tex.default_texture(class_name, size, texture_m, seed)


def _class_texture(class_name, folder, size, texture_m, seed) -> np.ndarray:
    if folder is None:
        return _cached_default_texture(class_name, size, texture_m, seed)
    patch_px = min(size, 64)
    return tex.texture_from_folder(folder, size, seed=seed, patch_px=patch_px)


# --------------------------------------------------------------------------- layout helpers


@dataclasses.dataclass
class _Obstacle:
    kind: int
    xy: tuple[float, float]
    size: tuple[float, float]
    yaw: float
    height: float
    rgb: tuple[float, float, float]
    canopy_radius: float = 0.0  # trees only
    canopy_z: tuple[float, float] = (0.0, 0.0)

    @property
    def bound_radius(self) -> float:
        return self.size[0] if self.kind == CYLINDER else float(np.hypot(*self.size))


@dataclasses.dataclass
class _Terrain:
    cls: np.ndarray
    blend: np.ndarray
    weight: np.ndarray
    obstacles: list[_Obstacle]


class _Grid:
    """Cell-centre coordinates of an n x n grid with origin (0, 0)."""

    def __init__(self, n: int, cell_m: float):
        self.n, self.cell_m, self.size_m = n, cell_m, n * cell_m
        c = (np.arange(n) + 0.5) * cell_m
        self.X, self.Y = np.meshgrid(c, c)  # X[r, c] = x of column c, Y[r, c] = y of row r

    def cells_in(self, xy, radius):
        """Index slices of the square window of cells within `radius` of xy."""
        r0 = max(0, int((xy[1] - radius) / self.cell_m))
        r1 = min(self.n, int((xy[1] + radius) / self.cell_m) + 1)
        c0 = max(0, int((xy[0] - radius) / self.cell_m))
        c1 = min(self.n, int((xy[0] + radius) / self.cell_m) + 1)
        return slice(r0, r1), slice(c0, c1)


def _segment_distance(X, Y, p0, p1):
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    t = np.clip(((X - p0[0]) * d[0] + (Y - p0[1]) * d[1]) / max(d @ d, 1e-12), 0, 1)
    return np.hypot(X - p0[0] - t * d[0], Y - p0[1] - t * d[1])


def _ellipse(grid, centre, radii, angle):
    c, s = np.cos(angle), np.sin(angle)
    dx, dy = grid.X - centre[0], grid.Y - centre[1]
    u, v = (c * dx + s * dy) / radii[0], (-s * dx + c * dy) / radii[1]
    return np.sqrt(u * u + v * v)  # < 1 inside


def _grid_noise(rng, grid, scale_m):
    """Smooth noise over the grid, zero mean, unit std, features of ~scale_m metres."""
    return tex.periodic_noise(rng, grid.n, scale_m / grid.cell_m)


def _footprint_clear(grid, cls, allowed, obstacle, others, gap):
    """The obstacle's footprint lies on allowed classes and keeps `gap` from the other obstacles."""
    x, y = obstacle.xy
    r = obstacle.bound_radius
    if not (r < x < grid.size_m - r and r < y < grid.size_m - r):
        return False
    rs, cs = grid.cells_in(obstacle.xy, r + 0.2)
    near = np.hypot(grid.X[rs, cs] - x, grid.Y[rs, cs] - y) <= r + 0.2
    if not np.all(np.isin(cls[rs, cs][near], allowed)):
        return False
    return all(np.hypot(x - o.xy[0], y - o.xy[1]) > r + o.bound_radius + gap for o in others)


def _tree(rng, xy, trunk=(0.12, 0.25), canopy=(1.5, 3.0)):
    r = float(rng.uniform(*trunk))
    bottom = float(rng.uniform(2.0, 3.0))
    return _Obstacle(CYLINDER, (float(xy[0]), float(xy[1])), (r, r), 0.0, bottom,
                     tuple(rng.uniform([75, 50, 30], [110, 80, 55])),
                     canopy_radius=float(rng.uniform(*canopy)), canopy_z=(bottom, bottom + float(rng.uniform(2, 4))))


def _bench(rng, xy, yaw):
    return _Obstacle(BOX, (float(xy[0]), float(xy[1])), (0.75, 0.25), float(yaw), 0.45,
                     tuple(rng.uniform([120, 80, 45], [150, 105, 65])))


def _box(rng, xy):
    half = rng.uniform(0.2, 0.4, 2)
    return _Obstacle(BOX, (float(xy[0]), float(xy[1])), (float(half[0]), float(half[1])),
                     float(rng.uniform(-np.pi, np.pi)), float(rng.uniform(0.3, 0.6)),
                     tuple(rng.uniform([150, 110, 70], [190, 150, 100])))


def _bollard(xy):
    return _Obstacle(CYLINDER, (float(xy[0]), float(xy[1])), (0.1, 0.1), 0.0, 0.9, (70.0, 72.0, 78.0))


def _place(rng, grid, cls, allowed, obstacles, make, tries, gap=0.8):
    """Tries `make(rng)` up to `tries` times; appends and returns the first obstacle that fits."""
    for _ in range(tries):
        ob = make(rng)
        if _footprint_clear(grid, cls, allowed, ob, obstacles, gap):
            obstacles.append(ob)
            return ob
    return None


def _ids(class_names, *names):
    return [class_names.index(n) for n in names]


# --------------------------------------------------------------------------- campus


def _campus_layout(rng, grid, class_names, novel, forks=(0, None), strips=(0, None)) -> _Terrain:  # noqa: C901, PLR0915  # one layout recipe read top to bottom: paths, beds, then obstacles
    """Sidewalks of pavers, concrete and brick in a grid through grass; mulch beds with shrubs,
    flower beds, a dirt desire path cutting a corner, trees along the paths, benches, bollards.
    forks: (count, rng), sidewalks that fork round a flower bed (`_fork`); strips: (count, rng),
    planting strips along the sidewalks (`_planting_strip`)."""
    L = grid.size_m
    cid = {c: i for i, c in enumerate(class_names)}
    cls = np.full((grid.n, grid.n), cid["grass"], np.int32)
    materials = ("pavers", "concrete", "brick")

    paths = []  # (p0, p1, width, material)
    xs = [rng.uniform(0.15, 0.38) * L, rng.uniform(0.62, 0.85) * L]
    ys = [rng.uniform(0.15, 0.38) * L, rng.uniform(0.62, 0.85) * L]
    # Every sidewalk material appears: the four long paths take a permutation of the three plus one.
    kinds = [materials[i] for i in rng.permutation(3)] + [materials[rng.integers(3)]]
    kinds = [kinds[i] for i in rng.permutation(4)]
    for i, y in enumerate(ys):
        paths.append(((0.0, y), (L, y), rng.uniform(1.8, 3.0), kinds[i]))
    for i, x in enumerate(xs):
        paths.append(((x, 0.0), (x, L), rng.uniform(1.8, 3.0), kinds[2 + i]))
    # A short spur from the middle of one block to a boundary: a dead end the planner must not take.
    sx = xs[0] + rng.uniform(0.3, 0.7) * (xs[1] - xs[0])
    paths.append(((sx, ys[1]), (sx, L), rng.uniform(1.5, 2.2), materials[rng.integers(3)]))
    for p0, p1, w, m in paths:
        cls[_segment_distance(grid.X, grid.Y, p0, p1) < w / 2] = cid[m]
    # A plaza of pavers at one intersection.
    ix, iy = xs[rng.integers(2)], ys[rng.integers(2)]
    plaza = (ix, iy, rng.uniform(2.5, 4.0))
    cls[np.hypot(grid.X - ix, grid.Y - iy) < plaza[2]] = cid["pavers"]
    count, fork_rng = forks
    for path in (fork_rng.permutation(4)[:count] if count else ()):
        _fork(fork_rng, grid, cls, cid, paths, paths[path], plaza, materials)
    sidewalk = np.isin(cls, _ids(class_names, *materials))

    # The natural shortcut: a worn dirt path across the grass, cutting the corner of an intersection.
    cx, cy = xs[rng.integers(2)], ys[rng.integers(2)]
    sgn = rng.choice([-1.0, 1.0], 2)
    a = (cx + sgn[0] * rng.uniform(6, 9), cy)
    b = (cx, cy + sgn[1] * rng.uniform(6, 9))
    wobble = 0.25 * _grid_noise(rng, grid, 1.5)
    desire = (_segment_distance(grid.X, grid.Y, a, b) + wobble < rng.uniform(0.35, 0.5)) & ~sidewalk
    cls[desire] = cid["dirt"]
    # Worn patches at the path corners.
    for _ in range(3):
        px, py = xs[rng.integers(2)] + rng.normal(0, 2.0), ys[rng.integers(2)] + rng.normal(0, 2.0)
        worn = (_ellipse(grid, (px, py), rng.uniform(0.6, 1.4, 2), rng.uniform(0, np.pi))
                + 0.3 * wobble < 1) & ~sidewalk
        cls[worn] = cid["dirt"]

    grass_only = _ids(class_names, "grass")
    # Mulch beds with shrubs; flower beds edged with mulch.
    for _ in range(rng.integers(4, 7)):
        _bed(rng, grid, cls, cid, grass_only, inner="shrubs", wobble=wobble)
    for _ in range(rng.integers(3, 5)):
        _bed(rng, grid, cls, cid, grass_only, inner="flowers", wobble=wobble)
    count, strip_rng = strips
    for _ in range(count):
        _planting_strip(strip_rng, grid, cls, cid, paths, _ids(class_names, "grass", "dirt", *materials))

    obstacles: list[_Obstacle] = []
    soft = _ids(class_names, "grass", "mulch")
    # Trees along the sidewalks, close enough that their canopies shade the paths.
    for _ in range(rng.integers(14, 20)):
        def tree(r, paths=paths):
            p0, p1, w, _ = paths[r.integers(len(paths))]
            t = r.uniform(0.05, 0.95)
            along = np.asarray(p0) + t * (np.asarray(p1) - np.asarray(p0))
            normal = np.array([-(p1[1] - p0[1]), p1[0] - p0[0]]) / np.hypot(p1[0] - p0[0], p1[1] - p0[1])
            return _tree(r, along + normal * r.choice([-1, 1]) * (w / 2 + r.uniform(0.8, 2.5)))
        _place(rng, grid, cls, soft, obstacles, tree, 30, gap=1.5)
    # Benches beside the paths, facing them.
    for _ in range(rng.integers(3, 6)):
        def bench(r, paths=paths):
            p0, p1, w, _ = paths[r.integers(len(paths))]
            yaw = np.arctan2(p1[1] - p0[1], p1[0] - p0[0])
            along = np.asarray(p0) + r.uniform(0.1, 0.9) * (np.asarray(p1) - np.asarray(p0))
            normal = np.array([-np.sin(yaw), np.cos(yaw)])
            return _bench(r, along + normal * r.choice([-1, 1]) * (w / 2 + 0.5), yaw)
        _place(rng, grid, cls, grass_only, obstacles, bench, 30)
    # Bollards at the corners of intersections, on the grass.
    for x in xs:
        for y in ys:
            for _ in range(rng.integers(0, 3)):
                def bollard(r, x=x, y=y):
                    off = r.choice([-1, 1], 2) * r.uniform(1.6, 2.4, 2)
                    return _bollard((x + off[0], y + off[1]))
                _place(rng, grid, cls, grass_only, obstacles, bollard, 10, gap=0.6)
    for _ in range(rng.integers(2, 5)):
        _place(rng, grid, cls, grass_only + _ids(class_names, "dirt"), obstacles,
               lambda r: _box(r, r.uniform(1, L - 1, 2)), 30)

    weight = np.zeros(cls.shape, np.float32)
    blend = cls.copy()
    novel_rng = np.random.default_rng(rng.integers(1 << 32))  # drawn either way: same layout with or without
    if novel:
        # Novel terrain over the shortcut: the desire path's corner block, off the sidewalks.
        mid = 0.5 * (np.asarray(a) + np.asarray(b))
        half = 0.5 * np.hypot(a[0] - b[0], a[1] - b[1])
        inside = _ellipse(grid, mid, (half + 1.0, novel_rng.uniform(2.0, 3.0)), np.arctan2(b[1] - a[1], b[0] - a[0]))
        cls[(inside + 0.1 * wobble < 1) & ~sidewalk & np.isin(cls, _ids(class_names, "grass", "dirt"))] = cid["novel"]
        blend = cls.copy()
        obstacles = [o for o in obstacles if _cell_class(grid, cls, o.xy) != cid["novel"]]
    return _Terrain(cls, blend, weight, obstacles)


def _fork(rng, grid, cls, cid, paths, path, plaza, materials, tries=30):
    """Where `path` (p0, p1, width, material) runs clear of the other paths and the plaza, it forks
    round a round flower bed edged with mulch: two half rings as wide as the path, one of its own
    material, one of another. Both branches are equally long, so a person who takes one prefers its
    ground; nothing is drawn if no place is clear."""
    p0, p1, width, material = np.asarray(path[0], float), np.asarray(path[1], float), path[2], path[3]
    along = (p1 - p0) / np.linalg.norm(p1 - p0)
    normal = np.array([-along[1], along[0]])
    inner = rng.uniform(1.2, 1.8)
    outer = inner + width
    other = materials[rng.choice([i for i, m in enumerate(materials) if m != material])]
    side = rng.choice([-1.0, 1.0])  # which side the other material takes
    for _ in range(tries):
        centre = p0 + rng.uniform(0.1, 0.9) * (p1 - p0)
        clear = [_segment_distance(centre[0], centre[1], q[0], q[1]) - q[2] / 2 for q in paths if q is not path]
        if min(clear, default=np.inf) > outer + 1.0 and np.hypot(*(centre - plaza[:2])) > plaza[2] + outer + 1.0 \
                and np.all((centre > outer + 1.0) & (centre < grid.size_m - outer - 1.0)):
            break
    else:
        return
    dx, dy = grid.X - centre[0], grid.Y - centre[1]
    d = np.hypot(dx, dy)
    ring = (d >= inner) & (d < outer)
    cls[ring] = cid[material]
    cls[ring & (side * (dx * normal[0] + dy * normal[1]) > 0)] = cid[other]
    cls[d < inner] = cid["mulch"]
    cls[d < inner - 0.35] = cid["flowers"]


def _planting_strip(rng, grid, cls, cid, paths, allowed, tries=60):
    """A planting strip beside one of `paths`: a mulch band on the grass past a 0.3 m verge, with
    flower clusters along it and bare mulch gaps between them wide enough to drive. Crossing from
    the lawn to the sidewalk, a person takes a gap: mulch driven beside flowers avoided, a choice
    the plain campus never offers (its flower beds are edged with mulch too narrow to drive).
    Nothing is drawn if no place is clear of other paths, beds and the map edge."""
    length, depth = rng.uniform(10.0, 14.0), rng.uniform(1.4, 2.0)
    for _ in range(tries):
        p0, p1, width, _ = paths[rng.integers(len(paths))]
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        along = (p1 - p0) / np.linalg.norm(p1 - p0)
        normal = np.array([-along[1], along[0]]) * rng.choice([-1.0, 1.0])
        centre = p0 + rng.uniform(0.15, 0.85) * (p1 - p0) + normal * (width / 2 + 0.3 + depth / 2)
        u = (grid.X - centre[0]) * along[0] + (grid.Y - centre[1]) * along[1]
        v = (grid.X - centre[0]) * normal[0] + (grid.Y - centre[1]) * normal[1]
        strip = (np.abs(u) < length / 2) & (np.abs(v) < depth / 2)
        near = (np.abs(u) < length / 2 + 0.5) & (np.abs(v) < depth / 2 + 0.5)
        reach = np.abs(along) * length / 2 + np.abs(normal) * depth / 2 + 1.0  # half extents in x, y, with a margin
        if np.all((centre > reach) & (centre < grid.size_m - reach)) and np.all(cls[strip] == cid["grass"]) \
                and np.all(np.isin(cls[near], allowed)):
            break
    else:
        return
    cls[strip] = cid["mulch"]
    start = -length / 2 + rng.uniform(0.3, 1.0)  # short bare ends
    while (flowers := min(rng.uniform(3.0, 4.5), length / 2 - 0.3 - start)) >= 1.5:
        inside = ((u - start - flowers / 2) / (flowers / 2)) ** 2 + (v / (depth / 2 - 0.3)) ** 2 < 1
        cls[inside & strip] = cid["flowers"]
        start += flowers + rng.uniform(1.6, 2.0)


def _cell_class(grid, cls, xy):
    r = min(grid.n - 1, max(0, int(xy[1] / grid.cell_m)))
    c = min(grid.n - 1, max(0, int(xy[0] / grid.cell_m)))
    return cls[r, c]


def _bed(rng, grid, cls, cid, allowed, inner, wobble):
    """A mulch bed (ellipse) on grass with `inner` (shrubs or flowers) planted inside it."""
    for _ in range(40):
        centre = rng.uniform(2, grid.size_m - 2, 2)
        radii = rng.uniform(1.0, 2.8, 2)
        angle = rng.uniform(0, np.pi)
        e = _ellipse(grid, centre, radii + 0.6, angle)  # with a grass margin
        if np.all(np.isin(cls[e < 1], allowed)):
            bed = _ellipse(grid, centre, radii, angle) + 0.08 * wobble < 1
            cls[bed] = cid["mulch"]
            if inner == "flowers":
                cls[_ellipse(grid, centre, radii - 0.35, angle) + 0.08 * wobble < 1] = cid["flowers"]
            else:
                for _ in range(rng.integers(1, 4)):
                    off = rng.uniform(-0.5, 0.5, 2) * radii
                    shrub = _ellipse(grid, centre + off, rng.uniform(0.35, 0.8, 2), rng.uniform(0, np.pi))
                    cls[(shrub + 0.1 * wobble < 1) & bed] = cid["shrubs"]
            return


# --------------------------------------------------------------------------- park


def _park_layout(rng, grid, class_names, novel) -> _Terrain:  # noqa: C901, PLR0915  # one layout recipe read top to bottom: paths, beds, then obstacles
    """Less delineated dirt trails through grass and mulch with hybrid grass/dirt edges, mud
    puddles on the trails, clusters of trees, benches along the trails, picnic tables, boulders."""
    L = grid.size_m
    cid = {c: i for i, c in enumerate(class_names)}
    cls = np.full((grid.n, grid.n), cid["grass"], np.int32)
    cls[_grid_noise(rng, grid, 6.0) > 1.0] = cid["mulch"]

    # Trails: smooth curves between points on the boundary, through interior waypoints.
    trail_mask = np.zeros(cls.shape, bool)
    polylines = []
    edges = rng.permutation(4)
    for k in range(3):
        start = _boundary_point(rng, L, edges[k])
        end = _boundary_point(rng, L, edges[(k + 2) % 4] if k < 2 else edges[3])
        mids = [start + (end - start) * t + rng.normal(0, 0.12 * L, 2) for t in (0.33, 0.66)]
        pts = _catmull_rom(np.array([start, *mids, end]), 60)
        pts = np.clip(pts, 0.0, L - 1e-3)
        polylines.append(pts)
        idx = np.clip((pts / grid.cell_m).astype(int), 0, grid.n - 1)
        trail_mask[idx[:, 1], idx[:, 0]] = True
    dist = ndimage.distance_transform_edt(~trail_mask) * grid.cell_m
    half_width = 0.75 + 0.25 * _grid_noise(rng, grid, 4.0)
    band = 0.5 + 0.15 * _grid_noise(rng, grid, 2.0)
    dirt_share = np.clip(0.5 - (dist - half_width) / np.maximum(band, 0.2), 0.0, 1.0)
    # Grass creeps into the trail in patches: less delineated than a sidewalk.
    dirt_share = np.clip(dirt_share - 0.35 * np.clip(_grid_noise(rng, grid, 0.8), 0, None), 0.0, 1.0)

    other = cls.copy()  # what lies under the trail's edges (grass or mulch)
    dirt = np.full_like(cls, cid["dirt"])
    share = dirt_share
    # Mud puddles on the trails, with muddy-dirt edges.
    mud_share = np.zeros(cls.shape)
    for _ in range(rng.integers(3, 6)):
        line = polylines[rng.integers(len(polylines))]
        centre = line[rng.integers(len(line) // 8, len(line) - len(line) // 8)]
        e = _ellipse(grid, centre, rng.uniform(0.6, 1.5, 2), rng.uniform(0, np.pi))
        mud_share = np.maximum(mud_share, np.clip((1.15 - e) / 0.3, 0, 1))
    mud_share *= dirt_share > 0.5
    dirt = np.where(mud_share > 0, cid["mud"], dirt)
    second = np.where(mud_share > 0, cid["dirt"], other)
    share = np.where(mud_share > 0, mud_share, dirt_share)

    novel_rng = np.random.default_rng(rng.integers(1 << 32))  # drawn either way: same layout with or without
    cls, blend, weight = _mix(dirt, second, share)

    obstacles: list[_Obstacle] = []
    off_trail = (share < 0.01)
    cls_for_place = np.where(off_trail, cls, -1)  # obstacles stay off the trails and their edges
    soft = _ids(class_names, "grass", "mulch")
    for _ in range(rng.integers(6, 9)):
        centre = rng.uniform(5, L - 5, 2)
        spread = rng.uniform(2.5, 5.0)
        for _ in range(rng.integers(3, 7)):
            _place(rng, grid, cls_for_place, soft, obstacles,
                   lambda r, c=centre, s=spread: _tree(r, c + r.normal(0, s, 2), trunk=(0.15, 0.35),
                                                       canopy=(2.0, 3.5)), 10, gap=1.5)
    for _ in range(rng.integers(4, 7)):
        def bench(r):
            line = polylines[r.integers(len(polylines))]
            i = r.integers(1, len(line) - 1)
            d = line[i + 1] - line[i - 1]
            yaw = np.arctan2(d[1], d[0])
            normal = np.array([-np.sin(yaw), np.cos(yaw)])
            return _bench(r, line[i] + normal * r.choice([-1, 1]) * r.uniform(1.9, 2.6), yaw)
        _place(rng, grid, cls_for_place, soft, obstacles, bench, 30)
    for _ in range(rng.integers(2, 4)):
        def table(r):
            ob = _box(r, r.uniform(3, L - 3, 2))
            return dataclasses.replace(ob, size=(0.9, 0.4), height=0.75, rgb=(110.0, 85.0, 60.0))
        _place(rng, grid, cls_for_place, soft, obstacles, table, 30)
    for _ in range(rng.integers(3, 6)):
        def boulder(r):
            rad = float(r.uniform(0.3, 0.6))
            return _Obstacle(CYLINDER, tuple(r.uniform(2, L - 2, 2)), (rad, rad), 0.0, float(r.uniform(0.4, 0.8)),
                             tuple(r.uniform([105, 100, 95], [140, 135, 130])))
        _place(rng, grid, cls_for_place, soft, obstacles, boulder, 30)
    if novel:
        # Novel terrain across a trail near the middle of the park: the natural shortcut.
        line = polylines[0]
        centre = line[np.argmin(np.hypot(line[:, 0] - L / 2, line[:, 1] - L / 2))]
        e = _ellipse(grid, centre, novel_rng.uniform(3.0, 4.0, 2), novel_rng.uniform(0, np.pi)) \
            + 0.08 * _grid_noise(novel_rng, grid, 1.0)
        novel_share = np.clip((1.0 - e) / 0.15, 0, 1)
        dirt = np.where(novel_share > 0, cid["novel"], dirt)
        second = np.where(novel_share > 0, np.where(dirt_share > 0.5, cid["dirt"], other), second)
        share = np.where(novel_share > 0, novel_share, share)
        cls, blend, weight = _mix(dirt, second, share)
        obstacles = [o for o in obstacles if _cell_class(grid, cls, o.xy) != cid["novel"]]
    return _Terrain(cls, blend, weight, obstacles)


def _mix(first, second, share):
    """Class map, blend class and blend weight from two class layers and the first's share."""
    cls = np.where(share >= 0.5, first, second).astype(np.int32)
    blend = np.where(share >= 0.5, second, first).astype(np.int32)
    weight = np.where(share >= 0.5, 1 - share, share).astype(np.float32)
    return cls, np.where(weight > 0, blend, cls).astype(np.int32), weight


def _boundary_point(rng, L, edge):
    t = rng.uniform(0.2, 0.8) * L
    return np.array([(t, 0.0), (L, t), (t, L), (0.0, t)][edge])


def _catmull_rom(points, samples_per_segment):
    """Dense points on the Catmull-Rom spline through `points` (N, 2)."""
    p = np.vstack([2 * points[0] - points[1], points, 2 * points[-1] - points[-2]])
    out = []
    t = np.linspace(0, 1, samples_per_segment, endpoint=False)[:, None]
    for i in range(1, len(p) - 2):
        p0, p1, p2, p3 = p[i - 1], p[i], p[i + 1], p[i + 2]
        out.append(0.5 * (2 * p1 + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2
                          + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3))
    out.append(points[-1:])
    return np.vstack(out)


# --------------------------------------------------------------------------- light


def _sun_direction(rng) -> np.ndarray:
    """Unit vector towards the sun: random azimuth, 40-65 degrees elevation."""
    az, el = rng.uniform(-np.pi, np.pi), np.deg2rad(rng.uniform(40, 65))
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def _shadow_map(grid, obstacles, sun, rng, heights=12) -> np.ndarray:
    """(n, n) fraction of each cell in shadow, from obstacles and tree canopies.

    A point at height z shades the ground at its xy minus z * sun_xy / sun_z; sweeping z over
    the object's height range gives the shadow's footprint. Rasterised at 2x the cell
    resolution and averaged (soft edges). Canopies let some light through in a dappled pattern.
    """
    k = 2
    n = grid.n * k
    scale = k / grid.cell_m  # cells of the fine raster per metre
    shift = -np.asarray(sun[:2]) / sun[2]
    solid = np.zeros((n, n), np.uint8)  # union of the solid objects' shadows
    leaves = np.zeros((n, n), np.uint8)  # union of the canopies' shadows
    for o in obstacles:
        for z in np.linspace(0.0, o.height, heights):
            _draw_footprint(solid, o, np.asarray(o.xy) + z * shift, scale, o.size)
        if o.canopy_radius > 0:
            bottom, top = o.canopy_z
            for z in np.linspace(bottom, top, heights):
                r = o.canopy_radius * np.sqrt(max(0.0, 1 - ((2 * z - bottom - top) / (top - bottom)) ** 2))
                cv2.circle(leaves, _px(np.asarray(o.xy) + z * shift, scale), max(1, round(r * scale)), 1, -1)
    # Canopies let some light through, dappled.
    dapple = np.kron(0.15 * np.clip(tex.periodic_noise(rng, grid.n, 1.5), -1, 1), np.ones((k, k)))
    shade = np.maximum(solid.astype(np.float32), np.where(leaves > 0, np.clip(0.8 + dapple, 0.0, 1.0), 0.0))
    return shade.reshape(grid.n, k, grid.n, k).mean(axis=(1, 3))


def _px(xy, scale):
    return (int(round(xy[0] * scale - 0.5)), int(round(xy[1] * scale - 0.5)))


def _draw_footprint(canvas, o, centre, scale, size):
    if o.kind == CYLINDER:
        cv2.circle(canvas, _px(centre, scale), max(1, round(size[0] * scale)), 1, -1)
    else:
        c, s = np.cos(o.yaw), np.sin(o.yaw)
        corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * np.asarray(size)
        pts = corners @ np.array([[c, s], [-s, c]]) + centre
        cv2.fillPoly(canvas, [np.round(pts * scale - 0.5).astype(np.int32)], 1)


def _albedo_map(rng, grid) -> np.ndarray:
    """(n, n) brightness gain ~1: large-scale variation that breaks up texture repetition."""
    return (1.0 + 0.07 * _grid_noise(rng, grid, 3.0) + 0.04 * _grid_noise(rng, grid, 0.7)).astype(np.float32)


def _obstacle_arrays(obstacles, K) -> dict:
    def pad(values, shape, dtype):
        out = np.zeros((K, *shape), dtype)
        if values:
            out[:len(values)] = np.asarray(values, dtype).reshape(len(values), *shape)
        return jnp.asarray(out)

    return dict(
        obstacle_xy=pad([o.xy for o in obstacles], (2,), np.float32),
        obstacle_size=pad([o.size for o in obstacles], (2,), np.float32),
        obstacle_yaw=pad([o.yaw for o in obstacles], (), np.float32),
        obstacle_kind=pad([o.kind for o in obstacles], (), np.int32),
        obstacle_height=pad([o.height for o in obstacles], (), np.float32),
        obstacle_rgb=pad([o.rgb for o in obstacles], (3,), np.float32),
        canopy_xy=pad([o.xy for o in obstacles], (2,), np.float32),
        canopy_radius=pad([o.canopy_radius for o in obstacles], (), np.float32),
        canopy_z=pad([o.canopy_z for o in obstacles], (2,), np.float32),
    )


# --------------------------------------------------------------------------- start/goal pairs


def sample_start_goal(world: World, seed: int, num: int, min_length_m: float = 8.0,
                      max_length_m: float | None = None, clearance_m: float = 0.6,
                      min_detour_cost: float = 0.3, tries: int = 20000) -> np.ndarray:
    """(num, 2, 2) start and goal xy pairs whose straight line is a tempting but bad shortcut.

    Both ends lie at cell centres of the world's cheapest terrain present (cost at most 1.6
    times the cheapest class's: sidewalks in campus, trails in park), not unsafe, at least
    clearance_m from every obstacle and 1 m inside the map; the straight line between them is
    obstacle-free with that clearance (a valid hypothesised path) and its mean hidden cost per
    metre exceeds the ends' mean by at least min_detour_cost (it crosses undesirable terrain).
    Host-side; deterministic under seed. Raises VrlpapError if fewer than `num` pairs are found
    in `tries` candidate pairs.
    """
    rng = np.random.default_rng([seed, 104729])
    x0, y0, x1, y1 = world_bounds(world)
    costs = np.asarray(world.class_costs)
    cm = np.asarray(world.class_map)
    cheap = float(np.min(costs[np.unique(cm)]))
    max_len = max_length_m if max_length_m is not None else 0.7 * min(x1 - x0, y1 - y0)
    cost_fn = jax.jit(lambda xy: cost_at(world, xy))
    clear_fn = jax.jit(lambda xy: obstacle_distance(world, xy))
    unsafe_fn = jax.jit(lambda xy: is_unsafe_at(world, xy))

    rows, cols = world.shape
    r, c = np.mgrid[0:rows, 0:cols]
    centres = (np.asarray(world.origin_m) + (np.stack([c, r], -1) + 0.5) * world.cell_m).astype(np.float32)
    ok = np.asarray(cost_fn(jnp.asarray(centres))) <= 1.6 * cheap + 1e-6
    ok &= ~np.asarray(unsafe_fn(jnp.asarray(centres)))
    ok &= np.asarray(clear_fn(jnp.asarray(centres))) >= clearance_m
    candidates = centres[ok & (edge_distance_m(world, centres) > 1)]
    if len(candidates) < 2:
        raise VrlpapError(f"world {world.name!r}: no cheap, obstacle-free cells to start or end a demo on")
    batch = 512
    found = []
    t = np.linspace(0, 1, 64, dtype=np.float32)[None, :, None]
    for _ in range(max(1, tries // batch)):
        a = candidates[rng.integers(len(candidates), size=batch)]
        b = candidates[rng.integers(len(candidates), size=batch)]
        length = np.linalg.norm(b - a, axis=-1)
        line = a[:, None] + t * (b - a)[:, None]
        c_line = np.asarray(cost_fn(jnp.asarray(line)))
        clear = np.asarray(clear_fn(jnp.asarray(line)))
        good = ((length >= min_length_m) & (length <= max_len) & (clear.min(1) >= clearance_m)
                & (c_line.mean(1) - 0.5 * (c_line[:, 0] + c_line[:, -1]) >= min_detour_cost))
        found.extend(np.stack([a[good], b[good]], 1))
        if len(found) >= num:
            return np.asarray(found[:num], np.float32)
    raise VrlpapError(f"world {world.name!r} (seed {int(world.seed)}): found only {len(found)} of {num} start/goal "
                      f"pairs whose straight line crosses costly terrain (min_length_m={min_length_m}, "
                      f"clearance_m={clearance_m}, min_detour_cost={min_detour_cost})")


# --------------------------------------------------------------------------- pictures


def class_colours(world: World) -> np.ndarray:
    """(C, 3) uint8 mean colour of each class's texture (the coarsest mip level)."""
    return np.asarray(world.texture_mips)[:, -1, :]


def world_to_image_px(world: World, xy_world, px_per_m: float) -> np.ndarray:
    """World points (..., 2) -> (col, row) pixels of `world_image`: north (+y) up, east right."""
    x0, _, _, y1 = world_bounds(world)
    xy = np.asarray(xy_world, float)
    return np.stack([(xy[..., 0] - x0) * px_per_m - 0.5, (y1 - xy[..., 1]) * px_per_m - 0.5], -1)


def world_image(world: World, px_per_m: float = 10.0, shadows: bool = True) -> np.ndarray:
    """(H, W, 3) uint8 top-down picture of the terrain (class colours, blended over hybrid
    cells, shadows) with obstacles drawn on top and tree canopies outlined. North (+y) up."""
    colours = class_colours(world).astype(np.float32)
    a, b = np.asarray(world.class_map), np.asarray(world.blend_class)
    w = np.asarray(world.blend_weight)[..., None]
    rgb = (1 - w) * colours[a] + w * colours[b]
    light = np.asarray(world.light_map)
    if shadows:
        rgb = rgb * (1 - 0.45 * light[..., :1]) * light[..., 1:]
    rgb = np.clip(rgb[::-1], 0, 255).astype(np.uint8)  # row 0 = north
    rows, cols = world.shape
    W, H = round(cols * world.cell_m * px_per_m), round(rows * world.cell_m * px_per_m)
    img = cv2.resize(rgb, (W, H), interpolation=cv2.INTER_NEAREST if px_per_m >= 1 / world.cell_m else cv2.INTER_AREA)
    img = np.ascontiguousarray(img)
    kind = np.asarray(world.obstacle_kind)
    for k in np.nonzero(kind != EMPTY)[0]:
        xy = np.asarray(world.obstacle_xy[k])
        size = np.asarray(world.obstacle_size[k])
        colour = tuple(int(v) for v in np.asarray(world.obstacle_rgb[k]))
        if world.canopy_radius[k] > 0:
            cv2.circle(img, _img_pt(world, xy, px_per_m), max(1, round(float(world.canopy_radius[k]) * px_per_m)),
                       (25, 70, 25), 1, cv2.LINE_AA)
        if kind[k] == CYLINDER:
            cv2.circle(img, _img_pt(world, xy, px_per_m), max(1, round(size[0] * px_per_m)), colour, -1, cv2.LINE_AA)
        else:
            yaw = float(world.obstacle_yaw[k])
            c, s = np.cos(yaw), np.sin(yaw)
            corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * size
            pts = corners @ np.array([[c, s], [-s, c]]) + xy
            px = np.round(world_to_image_px(world, pts, px_per_m)).astype(np.int32)
            cv2.fillPoly(img, [px], colour, cv2.LINE_AA)
            cv2.polylines(img, [px], True, (40, 30, 20), 1, cv2.LINE_AA)
    return img


def _img_pt(world, xy, px_per_m):
    p = world_to_image_px(world, xy, px_per_m)
    return int(round(p[0])), int(round(p[1]))


def legend_image(world: World, width: int = 220, row_px: int = 22) -> np.ndarray:
    """(H, width, 3) uint8 legend: class colour swatch, name, hidden cost, unsafe flag."""
    colours = class_colours(world)
    img = np.full((row_px * world.num_classes + 6, width, 3), 255, np.uint8)
    for i, name in enumerate(world.class_names):
        y = 3 + i * row_px
        cv2.rectangle(img, (4, y + 2), (4 + row_px - 6, y + row_px - 4), tuple(int(v) for v in colours[i]), -1)
        label = f"{name}  {float(world.class_costs[i]):.2f}" + ("  unsafe" if bool(world.unsafe[i]) else "")
        cv2.putText(img, label, (row_px + 4, y + row_px - 7), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return img
