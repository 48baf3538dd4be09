"""The camera renderer against the camera model: markers land where `project_ground` and
cv2.projectPoints say, the BEV of a frame is the terrain map, obstacles occlude (silhouettes
match projected geometry), shadows darken, mips stop aliasing, jit == eager, vmap == stacked."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from sim.world import render as rd
from sim.world import textures as tex
from sim.world import worlds as wl
from vrlpap_jax.camera import jackal_calibration, project_ground, scaled_calibration
from vrlpap_jax.projection import BevSpec, bev_ground_points, warp_to_bev

MARKER_TOL_PX = 0.5  # centroid of a rendered 10 cm marker (a binary ~20-pixel blob) vs its projected centre
EDGE_MARGIN_PX = 0.25  # pixel centres this close to the projected outline may go either way
SILHOUETTE_IOU = 0.9  # changed pixels vs the projected obstacle's hull
SHADOW_TOL = 0.02  # relative darkening vs 1 - shadow_strength
RAY_TOL_M = 2e-4  # float32 ray/shape distances vs float64 reference
POSE = np.array([2.0, 6.0, 0.0], np.float32)

COLOURS = np.array([[200, 40, 40], [40, 200, 40], [40, 40, 200], [220, 220, 40], [200, 40, 220],
                    [40, 210, 210], [120, 60, 20], [250, 250, 250]], np.float32)


@pytest.fixture(scope="module")
def calibration():
    return scaled_calibration(jackal_calibration(), 0.125)  # 160 x 90


@pytest.fixture(scope="module")
def camera(calibration):
    return calibration.camera()


@pytest.fixture(scope="module")
def rays(camera, calibration):
    return rd.camera_rays(camera, calibration.base_from_camera)


@pytest.fixture(scope="module")
def base_world():
    return wl.make_world("campus", seed=2, size_m=12.0, texture_px=16, max_obstacles=4)


@pytest.fixture(scope="module")
def render(rays):
    """One compiled renderer for every small test world: (world, pose, gain, shadow) -> float image."""
    spec = rd.RenderSpec()

    @jax.jit
    def f(world, pose, gain=1.0, shadow=spec.shadow_strength):
        return rd.render_linear(rays, world, pose, spec, rd.FrameParams(jnp.float32(gain), jnp.float32(shadow)))

    return f


def flat_world(base, colours=COLOURS, class_map=None):
    """`base` with uniform class colours, no obstacles, no shadows, no albedo variation."""
    C = base.num_classes
    textures = np.broadcast_to(colours[:C, None, None, :], (C, 16, 16, 3)).astype(np.uint8)
    cm = base.class_map if class_map is None else jnp.asarray(class_map, jnp.int32)
    light = jnp.stack([jnp.zeros(base.shape), jnp.ones(base.shape)], -1)
    return base.replace(class_map=cm, blend_class=cm, blend_weight=jnp.zeros(base.shape), light_map=light,
                        texture_mips=jnp.asarray(tex.build_mips(textures)),
                        obstacle_kind=jnp.zeros_like(base.obstacle_kind),
                        canopy_radius=jnp.zeros_like(base.canopy_radius))


def with_obstacle(world, kind, xy, size, yaw, height, rgb=(250.0, 30.0, 250.0)):
    return world.replace(
        obstacle_kind=world.obstacle_kind.at[0].set(kind), obstacle_xy=world.obstacle_xy.at[0].set(jnp.asarray(xy)),
        obstacle_size=world.obstacle_size.at[0].set(jnp.asarray(size)), obstacle_yaw=world.obstacle_yaw.at[0].set(yaw),
        obstacle_height=world.obstacle_height.at[0].set(height),
        obstacle_rgb=world.obstacle_rgb.at[0].set(jnp.asarray(rgb)))


def base_to_world_np(pose, xy):
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.stack([c * xy[..., 0] - s * xy[..., 1] + pose[0], s * xy[..., 0] + c * xy[..., 1] + pose[1]], -1)


def cv2_project(calibration, points_base):
    """Base-frame 3-D points -> raw pixels with OpenCV (the independent reference)."""
    cam_from_base = np.linalg.inv(calibration.base_from_camera)
    rvec, _ = cv2.Rodrigues(cam_from_base[:3, :3])
    uv, _ = cv2.projectPoints(np.asarray(points_base, np.float64).reshape(-1, 1, 3), rvec, cam_from_base[:3, 3],
                              calibration.K, calibration.dist)
    return uv.reshape(-1, 2)


# --------------------------------------------------------------------------- geometry


@pytest.mark.parametrize("marker_base", [(1.5, 0.3), (2.1, -0.9), (1.0, 0.55), (1.3, -0.6)])
def test_marker_lands_on_projected_pixel(base_world, render, camera, calibration, marker_base):
    cell = base_world.cell_m
    centre_world = base_to_world_np(POSE, np.asarray(marker_base))
    rc = np.floor(centre_world / cell).astype(int)  # (col, row) of the marker cell
    centre_world = (rc + 0.5) * cell
    cm = np.zeros(base_world.shape, np.int32)
    cm[rc[1], rc[0]] = 7  # white, on red
    world = flat_world(base_world, class_map=cm)
    image = np.asarray(render(world, jnp.asarray(POSE)))
    background = np.asarray(render(flat_world(base_world, class_map=np.zeros_like(cm)), jnp.asarray(POSE)))
    weight = np.abs(image - background).sum(-1)  # the marker's own light, nothing else
    assert np.sum(weight > 0.5 * weight.max()) >= 3, "the marker should cover a few pixels"
    v, u = np.mgrid[0:image.shape[0], 0:image.shape[1]]
    centroid = np.array([np.sum(u * weight), np.sum(v * weight)]) / np.sum(weight)
    c, s = np.cos(-POSE[2]), np.sin(-POSE[2])
    d = centre_world - POSE[:2]
    centre_base = np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])
    uv, in_front = project_ground(camera, jnp.asarray(centre_base, jnp.float32))
    assert bool(in_front)
    if np.sum(weight > 0.5 * weight.max()) >= 12:  # smaller blobs: the pixel test below only
        np.testing.assert_allclose(centroid, np.asarray(uv), atol=MARKER_TOL_PX)
        np.testing.assert_allclose(centroid, cv2_project(calibration, [[*centre_base, 0.0]])[0], atol=MARKER_TOL_PX)
    # Pixel by pixel: a pixel centre clearly inside the projected marker outline is the marker,
    # one clearly outside is not. A lone cell reads as the curved diamond (1 - |dx|)(1 - |dy|)
    # > 1/2 in cell units (sim.world.worlds.blend_at); its outline, 400 points, projected.
    dx = np.linspace(-0.5, 0.5, 200)
    dy = 1 - 0.5 / (1 - np.abs(dx))
    edge = np.concatenate([np.stack([dx, dy], -1), np.stack([dx[::-1], -dy[::-1]], -1)])
    outline_world = centre_world + edge * cell
    d = outline_world - POSE[:2]
    outline_base = np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]], -1)
    outline = np.asarray(project_ground(camera, jnp.asarray(outline_base, jnp.float32))[0], np.float32)
    marker = weight > 0.5 * weight.max()
    for vv, uu in zip(v.ravel(), u.ravel(), strict=True):
        dist = cv2.pointPolygonTest(outline.reshape(-1, 1, 2), (float(uu), float(vv)), True)
        if abs(dist) > EDGE_MARGIN_PX:
            assert marker[vv, uu] == (dist > 0), (uu, vv, dist)


def test_bev_of_frame_is_the_terrain_map(base_world, render, camera):
    world = flat_world(base_world)
    pose = np.array([1.0, 4.0, 0.6], np.float32)
    image = np.asarray(jnp.clip(jnp.round(render(world, jnp.asarray(pose))), 0, 255).astype(jnp.uint8))
    bev = BevSpec(x_range_m=(0.7, 3.5), y_range_m=(-1.5, 1.5), resolution_m=0.02)
    bev_img, visible = (np.asarray(x) for x in warp_to_bev(camera, jnp.asarray(image), bev))
    ground = base_to_world_np(pose, bev_ground_points(bev).astype(np.float64))
    truth = np.asarray(wl.terrain_at(world, jnp.asarray(ground, jnp.float32)))
    # Leave out pixels within 3 cm of a class boundary (interpolation mixes colours there).
    near = [np.asarray(wl.terrain_at(world, jnp.asarray(ground + off, jnp.float32)))
            for off in ((0.03, 0), (-0.03, 0), (0, 0.03), (0, -0.03))]
    interior = visible & np.all([n == truth for n in near], axis=0)
    C = world.num_classes
    dist = np.linalg.norm(bev_img[..., None, :].astype(float) - COLOURS[None, None, :C], axis=-1)
    predicted = np.argmin(dist, -1)
    assert interior.sum() > 0.5 * visible.sum() > 1000
    assert len(np.unique(truth[interior])) >= 2, "the view should cover several classes"
    assert np.mean(predicted[interior] == truth[interior]) > 0.99


def test_bev_of_textured_frame_matches_texture(calibration):
    """320x180 frame of the real default textures: the BEV near the robot is the texture itself."""
    cal = scaled_calibration(jackal_calibration(), 0.25)
    cam = cal.camera()
    world = wl.make_world("campus", seed=4, size_m=12.0, max_obstacles=4)
    world = world.replace(obstacle_kind=jnp.zeros_like(world.obstacle_kind),
                          canopy_radius=jnp.zeros_like(world.canopy_radius))
    pose = jnp.array([3.0, 3.0, 0.8])
    image = rd.render_camera(cam, cal.base_from_camera, world, pose, None, rd.RenderSpec())
    bev = BevSpec(x_range_m=(0.7, 1.2), y_range_m=(-0.3, 0.3), resolution_m=0.01)
    bev_img, visible = warp_to_bev(cam, image, bev)
    bev_img, visible = np.asarray(bev_img, np.float64), np.asarray(visible)
    ground = base_to_world_np(np.asarray(pose), bev_ground_points(bev).astype(np.float64))
    # NumPy reference: class texture, bilinear at level 0, times the light map (shadow, albedo).
    T = world.texture_size
    mips = np.asarray(world.texture_mips, np.float64)[:, :T * T].reshape(-1, T, T, 3)
    cls = np.asarray(wl.terrain_at(world, jnp.asarray(ground, jnp.float32)))
    uv = ground / world.texture_m - 0.5
    u0, v0 = np.floor(uv[..., 0]).astype(int), np.floor(uv[..., 1]).astype(int)
    fu, fv = (uv[..., 0] - u0)[..., None], (uv[..., 1] - v0)[..., None]
    tx = lambda du, dv: mips[cls, (v0 + dv) % T, (u0 + du) % T]  # noqa: E731
    ref = (tx(0, 0) * (1 - fu) + tx(1, 0) * fu) * (1 - fv) + (tx(0, 1) * (1 - fu) + tx(1, 1) * fu) * fv
    light = np.asarray(world.light_map, np.float64)
    lu = np.clip(ground / world.cell_m - 0.5, 0, world.shape[0] - 1.001)
    l0 = np.floor(lu).astype(int)
    au, av = (lu - l0)[..., :1], (lu - l0)[..., 1:]
    lm = lambda dc, dr: light[l0[..., 1] + dr, l0[..., 0] + dc]  # noqa: E731
    lit = (lm(0, 0) * (1 - au) + lm(1, 0) * au) * (1 - av) + (lm(0, 1) * (1 - au) + lm(1, 1) * au) * av
    shade = (1 - rd.RenderSpec().shadow_strength * lit[..., 0]) * lit[..., 1]
    ref = ref * shade[..., None]
    err = np.abs(bev_img - ref)[visible]
    corr = np.corrcoef(bev_img[visible].ravel(), ref[visible].ravel())[0, 1]
    assert visible.mean() > 0.95
    assert np.median(err) < 6.0 and corr > 0.95, (np.median(err), corr)


@pytest.mark.parametrize("kind", [wl.CYLINDER, wl.BOX])
def test_obstacle_occludes_and_silhouette_matches_projection(base_world, render, calibration, kind):
    world = flat_world(base_world)
    xy_base = np.array([2.0, 0.2])
    xy = base_to_world_np(POSE, xy_base)
    size, yaw, height = ((0.25, 0.25), 0.0, 1.2) if kind == wl.CYLINDER else ((0.4, 0.2), 0.5, 0.45)
    with_ob = with_obstacle(world, kind, xy, size, yaw, height)
    plain = np.asarray(render(world, jnp.asarray(POSE)))
    seen = np.asarray(render(with_ob, jnp.asarray(POSE)))
    changed = np.abs(seen - plain).max(-1) > 1.0
    # Ground behind the obstacle is hidden, ground in front is not.
    uv_behind = np.round(cv2_project(calibration, [[3.2, 0.32, 0.0]])[0]).astype(int)
    uv_front = np.round(cv2_project(calibration, [[1.2, 0.1, 0.0]])[0]).astype(int)
    if kind == wl.CYLINDER:
        assert changed[uv_behind[1], uv_behind[0]]
    assert not changed[uv_front[1], uv_front[0]]
    # Silhouette: the hull of the obstacle's projected surface points (clipped to the image).
    if kind == wl.CYLINDER:
        a, z = np.meshgrid(np.linspace(0, 2 * np.pi, 72), np.linspace(0, height, 40))
        pts = np.stack([xy_base[0] + size[0] * np.cos(a), xy_base[1] + size[0] * np.sin(a), z], -1).reshape(-1, 3)
    else:
        g = np.stack(np.meshgrid(*[np.linspace(-1, 1, 9)] * 2 + [np.linspace(0, 1, 9)]), -1).reshape(-1, 3)
        c, s = np.cos(yaw), np.sin(yaw)
        local = g[:, :2] * np.asarray(size)
        pts = np.column_stack([xy_base[0] + c * local[:, 0] - s * local[:, 1],
                               xy_base[1] + s * local[:, 0] + c * local[:, 1], g[:, 2] * height])
    uv = cv2_project(calibration, pts)
    hull = np.zeros(changed.shape, np.uint8)
    cv2.fillConvexPoly(hull, np.round(cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2) - 0).astype(np.int32), 1)
    hull = hull.astype(bool)
    iou = (hull & changed).sum() / (hull | changed).sum()
    assert iou > SILHOUETTE_IOU, iou


def test_sky_above_the_horizon(base_world, render, rays):
    image = np.asarray(render(flat_world(base_world), jnp.asarray(POSE)))
    up = np.asarray(rays.dirs)[..., 2] > 0.02
    assert up.sum() > 10
    spec = rd.RenderSpec()
    sky = np.asarray(rd._sky_colour(rays.dirs, spec))
    np.testing.assert_allclose(image[up], sky[up], atol=1e-3)
    down = np.asarray(rays.dirs)[..., 2] < -0.02
    assert np.all(np.isfinite(np.asarray(rays.ground_t))[down])


# --------------------------------------------------------------------------- appearance


def test_shadows_darken_by_the_shadow_strength(base_world, render, rays):
    world = flat_world(base_world)
    shaded = world.replace(light_map=world.light_map.at[..., 0].set(1.0))
    lit = np.asarray(render(world, jnp.asarray(POSE), 1.0, 0.5))
    dark = np.asarray(render(shaded, jnp.asarray(POSE), 1.0, 0.5))
    near = np.isfinite(np.asarray(rays.ground_t)) & (np.asarray(rays.ground_t) < 2.0)
    ratio = dark[near].sum(-1) / lit[near].sum(-1)
    haze = 1 - np.exp(-2.0 / rd.RenderSpec().haze_m)  # the haze term does not darken
    assert np.all(ratio <= 0.5 + SHADOW_TOL + haze) and np.all(ratio >= 0.5 - SHADOW_TOL)


def test_tree_shadows_fall_on_the_rendered_ground(render, rays):
    world = wl.make_world("campus", seed=2, size_m=12.0, texture_px=16, max_obstacles=4)
    world = world.replace(obstacle_kind=jnp.zeros_like(world.obstacle_kind),
                          canopy_radius=jnp.zeros_like(world.canopy_radius))
    shadow = np.asarray(world.light_map[..., 0])
    r, c = np.unravel_index(np.argmax(shadow), shadow.shape)
    assert shadow[r, c] > 0.5
    # Stand 1.5 m from the shadiest cell, facing it.
    target = (np.array([c, r]) + 0.5) * world.cell_m
    pose = jnp.asarray([*(target - [1.5, 0.0]), 0.0], jnp.float32)
    on = np.asarray(render(world, pose, 1.0, 0.6))
    off = np.asarray(render(world, pose, 1.0, 0.0))
    ground = base_to_world_np(np.asarray(pose), np.asarray(rays.ground_xy, np.float64))
    rr = np.clip((ground[..., 1] / world.cell_m).astype(int), 0, world.shape[0] - 1)
    cc = np.clip((ground[..., 0] / world.cell_m).astype(int), 0, world.shape[1] - 1)
    deep = ndimage.minimum_filter(shadow, 3)  # every cell the bilinear lookup touches is shaded
    in_shadow = (deep[rr, cc] > 0.9) & (np.asarray(rays.ground_t) < 5.0)  # near: little haze
    assert in_shadow.sum() > 20
    # Expected ratio 1 - 0.6 * shadow <= 0.46, plus a little haze.
    assert np.all(on[in_shadow].sum(-1) < 0.5 * off[in_shadow].sum(-1))


def test_exposure_and_noise_vary_with_the_key(base_world, rays, render):
    world = flat_world(base_world)
    f = jax.jit(lambda key: rd.render_rays(rays, world, jnp.asarray(POSE), key))
    a, b = np.asarray(f(jax.random.key(0))), np.asarray(f(jax.random.key(1)))
    np.testing.assert_array_equal(a, np.asarray(f(jax.random.key(0))))
    assert abs(a.astype(float).mean() - b.astype(float).mean()) > 0.5
    params = rd._frame_params(jax.random.key(0), rd.RenderSpec())
    expected = np.asarray(render(world, jnp.asarray(POSE), params.gain, params.shadow_strength))
    residual = a.astype(float) - expected
    unclipped = (expected > 10) & (expected < 245)
    assert abs(residual[unclipped].mean()) < 0.5  # the same gain, zero-mean noise
    assert 1.0 < residual[unclipped].std() < 3.0  # sensor noise std 2 levels (+ rounding)


def test_mips_stop_distant_ground_aliasing(base_world, rays):
    checker = ((np.indices((16, 16)) // 2).sum(0) % 2 * 255).astype(np.uint8)  # 2 cm squares
    textures = np.broadcast_to(checker[None, :, :, None], (base_world.num_classes, 16, 16, 3))
    world = flat_world(base_world).replace(texture_mips=jnp.asarray(tex.build_mips(textures)))
    far = np.isfinite(np.asarray(rays.ground_t)) & (np.asarray(rays.ground_t) > 4.0) & (
        np.asarray(rays.ground_t) < 20.0)
    filtered = np.asarray(jax.jit(rd.render_rays)(rays, world, jnp.asarray(POSE)), float)
    no_mips = rd.RenderSpec(lod_bias=-40.0, aniso_taps=1)
    aliased = jax.jit(rd.render_rays, static_argnums=4)(rays, world, jnp.asarray(POSE), None, no_mips)
    aliased = np.asarray(aliased, float)
    assert far.sum() > 100
    assert filtered[far].std() < 20.0, "distant checkerboard should blur to grey"
    assert aliased[far].std() > 60.0, "without mips the checkerboard aliases (sanity check of the test)"
    assert abs(filtered[far].mean() - aliased[far].mean()) < 20.0


# --------------------------------------------------------------------------- jit, vmap


@pytest.fixture(scope="module")
def tiny():
    cal = scaled_calibration(jackal_calibration(), 1 / 32)  # 40 x 22: eager execution is slow
    camera = cal.camera()
    world = wl.make_world("campus", seed=2, size_m=12.0, texture_px=16, max_obstacles=4)
    jitted = jax.jit(lambda w, p: rd.render_camera(camera, cal.base_from_camera, w, p))
    return cal, camera, world, jitted


POSES = np.array([[2.0, 6.0, 0.0], [5.0, 5.0, 2.0], [8.0, 3.0, -1.0]], np.float32)


@pytest.mark.slow  # ~25 s of op-by-op compilation on 2 cores
def test_jit_equals_eager(tiny):
    cal, camera, world, jitted = tiny
    with jax.disable_jit():
        eager = np.asarray(rd.render_camera(camera, cal.base_from_camera, world, jnp.asarray(POSES[1]))).astype(int)
    one = np.asarray(jitted(world, jnp.asarray(POSES[1]))).astype(int)
    assert np.abs(eager - one).max() <= 1 and np.mean(eager != one) < 1e-2


def test_jit_equals_eager_for_the_parts():
    """The cheap half of jit == eager (the whole frame is the slow test above)."""
    rng = np.random.default_rng(0)
    mips = jnp.asarray(tex.build_mips(rng.integers(0, 256, (3, 16, 16, 3)).astype(np.uint8)))
    cls = jnp.asarray(rng.integers(0, 3, 50), jnp.int32)
    uv = jnp.asarray(rng.uniform(-40, 40, (50, 2)), jnp.float32)
    lod = jnp.asarray(rng.uniform(-1, 5, 50), jnp.float32)
    np.testing.assert_allclose(np.asarray(jax.jit(rd._sample_mips, static_argnums=1)(mips, 16, cls, uv, lod)),
                               np.asarray(rd._sample_mips(mips, 16, cls, uv, lod)), atol=1e-3)
    o = jnp.array([0.0, 0.0, 0.6])
    d = jnp.asarray(rng.normal(size=(50, 3)), jnp.float32)
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    args = (o, d, jnp.array([1.0, 0.5]), jnp.array([0.4, 0.3]), jnp.float32(0.3), jnp.float32(1.0))
    for f in (rd._ray_box, lambda *a: rd._ray_cylinder(*a[:3], a[3][0], a[5])):
        np.testing.assert_allclose(np.asarray(jax.jit(f)(*args)[0]), np.asarray(f(*args)[0]), rtol=1e-5)


def test_vmap_equals_stacked(tiny):
    _, _, world, jitted = tiny
    poses = jnp.asarray(POSES)
    singles = [np.asarray(jitted(world, p)).astype(int) for p in poses]
    batched = np.asarray(jax.vmap(jitted, in_axes=(None, 0))(world, poses)).astype(int)
    for i in range(len(poses)):
        assert np.abs(batched[i] - singles[i]).max() <= 1
    other = wl.make_world("campus", seed=3, size_m=12.0, texture_px=16, max_obstacles=4)
    stack = wl.stack_worlds([world, other], share_textures=True)
    per_world = np.asarray(jax.vmap(jitted, in_axes=(wl.world_in_axes(stack), 0))(stack, poses[:2])).astype(int)
    assert np.abs(per_world[0] - singles[0]).max() <= 1
    assert np.abs(per_world[1] - np.asarray(jitted(other, poses[1])).astype(int)).max() <= 1
    assert np.abs(per_world[1] - singles[1]).max() > 10, "another world should look different"


# --------------------------------------------------------------------------- ray / shape math


def box_hit_reference(o, d, centre, half, yaw, height):
    """Face-by-face intersection in float64: each of the 6 face planes, inside-the-face test."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    lo, ld = R.T @ (o - [centre[0], centre[1], 0]), R.T @ d
    ext = np.array([half[0], half[1], height])
    best = np.inf
    for axis in range(3):
        for value in ((-ext[axis], ext[axis]) if axis < 2 else (0.0, height)):
            if abs(ld[axis]) < 1e-12:
                continue
            t = (value - lo[axis]) / ld[axis]
            p = lo + t * ld
            others = [i for i in range(3) if i != axis]
            inside = all((0 <= p[i] <= height) if i == 2 else (abs(p[i]) <= ext[i]) for i in others)
            if t > rd.MIN_HIT_M and inside:
                best = min(best, t)
    return best


def cylinder_hit_reference(o, d, centre, radius, height):
    """Side (float64 quadratic) and top disc."""
    best = np.inf
    p = o[:2] - centre
    a, b, c = d[:2] @ d[:2], 2 * p @ d[:2], p @ p - radius**2
    disc = b * b - 4 * a * c
    if disc >= 0 and a > 0:
        for t in sorted([(-b - np.sqrt(disc)) / (2 * a), (-b + np.sqrt(disc)) / (2 * a)]):
            if t > rd.MIN_HIT_M and 0 <= o[2] + t * d[2] <= height:
                best = min(best, t)
                break
    if abs(d[2]) > 1e-12:
        t = (height - o[2]) / d[2]
        q = o + t * d
        if t > rd.MIN_HIT_M and np.hypot(*(q[:2] - centre)) <= radius:
            best = min(best, t)
    return best


@settings(max_examples=40, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(0.1, 1.0), st.floats(0.1, 1.0), st.floats(-3.2, 3.2),
       st.floats(0.2, 1.5), st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(0.05, 0.95)),
                                     min_size=4, max_size=4), st.booleans())
def test_ray_box_and_cylinder_match_reference(cx, cy, hx, hy, yaw, height, targets, aim_away):
    """Rays from a camera at 0.6 m aimed at points inside the shape (hits) or far beside it."""
    o = np.array([6.0, 1.0, 0.6])
    for shape in ("box", "cylinder"):
        dirs = []
        for tx, ty, tz in targets:
            if shape == "box":
                local = np.array([tx * hx * 0.9, ty * hy * 0.9])
                p = np.array([cx + np.cos(yaw) * local[0] - np.sin(yaw) * local[1],
                              cy + np.sin(yaw) * local[0] + np.cos(yaw) * local[1], tz * height])
            else:
                r = hx * 0.9 * np.sqrt((tx + 1) / 2)
                p = np.array([cx + r * np.cos(np.pi * ty), cy + r * np.sin(np.pi * ty), tz * height])
            if aim_away:
                p = p + np.array([0.0, 0.0, 5.0 + height])  # far above: a miss
            dirs.append((p - o) / np.linalg.norm(p - o))
        d = np.asarray(dirs)
        if shape == "box":
            t, _ = rd._ray_box(jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32), jnp.array([cx, cy]),
                               jnp.array([hx, hy]), jnp.float32(yaw), jnp.float32(height))
            ref = [box_hit_reference(o, di, (cx, cy), (hx, hy), yaw, height) for di in d]
        else:
            t, _ = rd._ray_cylinder(jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32), jnp.array([cx, cy]),
                                    jnp.float32(hx), jnp.float32(height))
            ref = [cylinder_hit_reference(o, di, np.array([cx, cy]), hx, height) for di in d]
        t, ref = np.asarray(t, float), np.asarray(ref)
        assert np.array_equal(np.isfinite(t), np.isfinite(ref)), (shape, t, ref)
        if not aim_away:
            assert np.all(np.isfinite(ref))
        np.testing.assert_allclose(t[np.isfinite(t)], ref[np.isfinite(ref)], atol=RAY_TOL_M, rtol=1e-5)
