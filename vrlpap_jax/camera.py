"""A pinhole camera with OpenCV lens distortion, mounted on the robot, looking at the ground.

Frames:
- robot base frame: x forward, y left, z up (ROS REP 103); the ground is the plane z = 0;
- camera optical frame: OpenCV's, x right, y down, z forward along the optical axis;
- pixels: (u, v) = (column, row), integer values at pixel centres (OpenCV's convention).

Two objects:
- `Calibration` is the host-side description a person writes down (NumPy, loaded from and saved
  to files by `vrlpap_jax.calibration`): intrinsics, distortion, image size, and either the
  camera's pose in the base frame or ground/pixel point correspondences.
- `Camera` is what jitted code takes: a pytree of the intrinsics, the distortion and the
  ground-plane homography, with the image size as static fields.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vrlpap_jax.errors import CalibrationError

# Optical axes expressed in the base frame when roll = pitch = yaw = 0: the camera looks along +x.
# Columns: optical x (right) = -y_base, optical y (down) = -z_base, optical z (forward) = +x_base.
BASE_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

# Ground points whose homogeneous depth is below this (metres along the optical axis) are
# treated as behind the camera: projecting them would divide by ~0.
MIN_DEPTH_M = 1e-3

# Points whose normalised radius exceeds the image corners' by this factor are outside the view.
# Without this guard the distortion polynomial folds far-off points back into the image.
RADIUS_MARGIN = 1.2


@struct.dataclass
class Camera:
    """The camera as jitted code sees it.

    K: (3, 3) intrinsics. dist: (5,) OpenCV k1, k2, p1, p2, k3.
    ground_to_pixel: (3, 3) homography from base-frame ground points (x, y, 1) to undistorted
      pixels (u, v, 1), scaled so that its third output is the depth along the optical axis
      (positive in front of the camera).
    max_radius2: squared normalised radius beyond which a point cannot be in the image.
    """

    K: jax.Array
    dist: jax.Array
    ground_to_pixel: jax.Array
    max_radius2: jax.Array
    width: int = struct.field(pytree_node=False)
    height: int = struct.field(pytree_node=False)


@dataclasses.dataclass(frozen=True)
class Calibration:
    """A camera calibration: intrinsics, distortion, image size and where the camera looks.

    K: (3, 3). dist: (5,) k1, k2, p1, p2, k3. base_from_camera: (4, 4) pose of the optical frame
    in the robot base frame, or None. ground_points: (N, 2) metres in the base frame and
    image_points: (N, 2) raw (distorted) pixels, N >= 4, or None. At least one of the two
    must be given; when both are, the extrinsics define the homography.
    """

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int
    base_from_camera: np.ndarray | None = None
    ground_points: np.ndarray | None = None
    image_points: np.ndarray | None = None
    name: str = "camera"

    def __post_init__(self):
        validate_intrinsics(self.K, self.dist, self.width, self.height)
        if self.base_from_camera is None and self.ground_points is None:
            raise CalibrationError(
                "calibration: needs extrinsics (base_from_camera, 4x4) or ground point "
                "correspondences (ground_points and image_points, N x 2 with N >= 4)"
            )
        if self.base_from_camera is not None:
            validate_rigid_transform(np.asarray(self.base_from_camera), "base_from_camera")
            if float(self.base_from_camera[2][3]) < 0:  # at 0 the homography is singular (refused in camera())
                raise CalibrationError(
                    f"calibration field base_from_camera: the camera is at height {self.base_from_camera[2][3]:g} m; "
                    "it must be above the ground (z > 0 in the base frame, whose ground is z = 0)")

    def ground_homography(self) -> np.ndarray:
        """(3, 3) homography from base-frame ground points to undistorted pixels."""
        if self.base_from_camera is not None:
            return homography_from_extrinsics(self.K, self.base_from_camera)
        undistorted = undistort_pixels(self.K, self.dist, self.image_points)
        return homography_from_correspondences(self.ground_points, undistorted, self.K)

    def camera(self) -> Camera:
        """The jit-ready camera; raises CalibrationError if it cannot see the ground."""
        H = self.ground_homography()
        check_sees_ground(H, self.width, self.height)
        return Camera(
            K=jnp.asarray(self.K, jnp.float32),
            dist=jnp.asarray(self.dist, jnp.float32),
            ground_to_pixel=jnp.asarray(H, jnp.float32),
            max_radius2=jnp.asarray(image_max_radius2(self.K, self.dist, self.width, self.height), jnp.float32),
            width=int(self.width),
            height=int(self.height),
        )


# --------------------------------------------------------------------------- constructors


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def rotation_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), radians (REP 103: positive pitch tips x down)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def base_from_camera_mounting(
    height_m: float, roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0, offset_m=(0.0, 0.0)
) -> np.ndarray:
    """(4, 4) pose of the optical frame for a camera `height_m` above the ground at base-frame
    (x, y) = `offset_m`, turned by roll/pitch/yaw (radians) from looking straight along +x."""
    T = np.eye(4)
    T[:3, :3] = rotation_rpy(roll, pitch, yaw) @ BASE_FROM_OPTICAL
    T[:3, 3] = [offset_m[0], offset_m[1], height_m]
    return T


def mounting_from_base_from_camera(base_from_camera: np.ndarray) -> dict:
    """Inverse of `base_from_camera_mounting`: height, roll, pitch, yaw (radians), offset."""
    R = np.asarray(base_from_camera)[:3, :3] @ BASE_FROM_OPTICAL.T
    pitch = np.arcsin(-np.clip(R[2, 0], -1.0, 1.0))
    roll = np.arctan2(R[2, 1], R[2, 2])
    yaw = np.arctan2(R[1, 0], R[0, 0])
    t = np.asarray(base_from_camera)[:3, 3]
    return {"height_m": float(t[2]), "roll": float(roll), "pitch": float(pitch), "yaw": float(yaw),
            "offset_m": [float(t[0]), float(t[1])]}


def jackal_calibration() -> Calibration:
    """Built-in calibration: a Jackal with an Azure-Kinect-like colour camera (1280x720).

    Mounted 0.6 m high, 0.15 m ahead of the base origin, pitched 25 degrees down: the top rows see
    the horizon, the ground from ~0.6 m to beyond 4 m ahead fills the lower two thirds.
    """
    return Calibration(
        K=intrinsics(623.0, 621.0, 639.0, 368.0),
        dist=np.array([0.093, -0.046, 0.0006, -0.0011, 0.0]),
        width=1280,
        height=720,
        base_from_camera=base_from_camera_mounting(0.6, pitch=np.deg2rad(25.0), offset_m=(0.15, 0.0)),
        name="jackal_azure_kinect",
    )


def scaled_calibration(calibration: Calibration, scale: float) -> Calibration:
    """The same camera with its image resized by `scale` (e.g. 0.5 for 640x360)."""
    S = np.diag([scale, scale, 1.0])
    # Pixel centres move as u' = s (u + 0.5) - 0.5.
    S[:2, 2] = 0.5 * scale - 0.5
    pts = None if calibration.image_points is None else calibration.image_points * scale + S[:2, 2]
    return dataclasses.replace(
        calibration, K=S @ calibration.K, width=round(calibration.width * scale),
        height=round(calibration.height * scale), image_points=pts,
    )


# --------------------------------------------------------------------------- validation

# A rotation written to 4 decimals is off by up to ~3e-4 in R R^T; 1e-3 still means < 0.1 % scale error.
ROTATION_TOL = 1e-3


def validate_intrinsics(K, dist, width, height) -> None:
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise CalibrationError(f"calibration field K: expected a finite 3x3 matrix, got {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-9 or np.any(K[1:, 0]) or K[2, 1]:
        raise CalibrationError(
            "calibration field K: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
            f"got {K.tolist()}"
        )
    dist = np.asarray(dist, dtype=float)
    if dist.shape != (5,) or not np.all(np.isfinite(dist)):
        raise CalibrationError(
            f"calibration field D: expected 5 finite coefficients (k1, k2, p1, p2, k3), got {dist.tolist()}"
        )
    if int(width) <= 0 or int(height) <= 0:
        raise CalibrationError(f"calibration image size: expected positive width and height, got {width}x{height}")


def validate_rigid_transform(T: np.ndarray, field: str) -> None:
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise CalibrationError(f"calibration field {field}: expected a finite 4x4 transform")
    R = T[:3, :3]
    error = float(np.max(np.abs(R @ R.T - np.eye(3))))
    if error > ROTATION_TOL or np.linalg.det(R) < 0:
        raise CalibrationError(
            f"calibration field {field}: the rotation part is not a proper rotation (max |R R^T - I| = {error:.1e}, "
            f"tolerance {ROTATION_TOL:g}; det {np.linalg.det(R):.3f}, expected +1)")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise CalibrationError(f"calibration field {field}: the last row must be 0 0 0 1, got {T[3].tolist()}")


def check_sees_ground(H: np.ndarray, width: int, height: int) -> None:
    """Raises CalibrationError for a singular homography or a camera that sees no ground."""
    H = np.asarray(H, dtype=float)
    if not np.all(np.isfinite(H)) or np.linalg.cond(H) > 1e12:
        raise CalibrationError(f"ground homography is singular or not finite: {H.tolist()}")
    # A pixel sees the ground in front of the camera iff (H^-1 [u, v, 1])_z > 0 (see homography sign).
    u, v = np.meshgrid(np.linspace(0, width - 1, 9), np.linspace(0, height - 1, 9))
    g = np.linalg.solve(H, np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))
    if not np.any(g[2] > 0):
        raise CalibrationError(
            "the camera sees no ground: every pixel's ray points above the horizon "
            "(check the mounting pitch, or the ground/image point correspondences)"
        )


# --------------------------------------------------------------------------- homographies


def homography_from_extrinsics(K: np.ndarray, base_from_camera: np.ndarray) -> np.ndarray:
    """Ground (x, y, 1) -> undistorted pixel: H = K [r1 r2 t] of camera_from_base.

    The third row gives the depth of the ground point along the optical axis.
    """
    camera_from_base = np.linalg.inv(np.asarray(base_from_camera, dtype=float))
    R, t = camera_from_base[:3, :3], camera_from_base[:3, 3]
    return np.asarray(K, dtype=float) @ np.column_stack([R[:, 0], R[:, 1], t])


def _normalising_transform(pts: np.ndarray) -> np.ndarray:
    """Hartley normalisation: centroid to the origin, mean distance sqrt(2)."""
    c = pts.mean(axis=0)
    d = np.linalg.norm(pts - c, axis=1).mean()
    s = np.sqrt(2.0) / max(d, 1e-12)
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1]])


def homography_from_correspondences(ground_xy, pixel_uv, K=None) -> np.ndarray:
    """Least-squares homography (normalised DLT) from N >= 4 ground/undistorted-pixel pairs.

    The sign makes the third output positive at the given points (they were seen, so they are in
    front). With the intrinsics K the scale is fixed as in `homography_from_extrinsics`
    (K^-1 H = [r1 r2 t] with unit r1, r2), so the third output is the depth in metres.
    """
    g = np.asarray(ground_xy, dtype=float)
    p = np.asarray(pixel_uv, dtype=float)
    if g.ndim != 2 or g.shape[1] != 2 or p.shape != g.shape or len(g) < 4:
        raise CalibrationError(
            f"ground/image point correspondences: expected two N x 2 arrays with N >= 4, got {g.shape} and {p.shape}"
        )
    if not (np.all(np.isfinite(g)) and np.all(np.isfinite(p))):
        raise CalibrationError("ground/image point correspondences: values must be finite")
    Tg, Tp = _normalising_transform(g), _normalising_transform(p)
    gn = (Tg @ np.column_stack([g, np.ones(len(g))]).T).T
    pn = (Tp @ np.column_stack([p, np.ones(len(p))]).T).T
    rows = []
    for (x, y, _), (u, v, _) in zip(gn, pn, strict=True):
        rows.append([x, y, 1, 0, 0, 0, -u * x, -u * y, -u])
        rows.append([0, 0, 0, x, y, 1, -v * x, -v * y, -v])
    _, s, vt = np.linalg.svd(np.asarray(rows))
    if s[-2] < 1e-9 * s[0]:
        raise CalibrationError("ground/image point correspondences are degenerate (collinear or repeated points)")
    H = np.linalg.solve(Tp, vt[-1].reshape(3, 3) @ Tg)
    M = H if K is None else np.linalg.solve(np.asarray(K, dtype=float), H)
    H = H / np.mean(np.linalg.norm(M[:, :2], axis=0))
    w = (H @ np.column_stack([g, np.ones(len(g))]).T)[2]
    return H if np.median(w) > 0 else -H


# --------------------------------------------------------------------------- distortion


def distort_normalized(xy: jax.Array, dist: jax.Array) -> jax.Array:
    """OpenCV's radial-tangential model on normalised coordinates. xy: (..., 2)."""
    k1, k2, p1, p2, k3 = (dist[i] for i in range(5))
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return jnp.stack([xd, yd], axis=-1)


def undistort_normalized(xy_d: jax.Array, dist: jax.Array, iterations: int = 20) -> jax.Array:
    """Inverse of `distort_normalized` by fixed-point iteration (as cv2.undistortPoints does)."""
    k1, k2, p1, p2, k3 = (dist[i] for i in range(5))

    def step(xy, _):
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return jnp.stack([(xy_d[..., 0] - dx) / radial, (xy_d[..., 1] - dy) / radial], axis=-1), None

    return jax.lax.scan(step, xy_d, None, length=iterations)[0]


def normalized_from_pixels(K: jax.Array, uv: jax.Array) -> jax.Array:
    return jnp.stack([(uv[..., 0] - K[0, 2] - K[0, 1] * (uv[..., 1] - K[1, 2]) / K[1, 1]) / K[0, 0],
                      (uv[..., 1] - K[1, 2]) / K[1, 1]], axis=-1)


def pixels_from_normalized(K: jax.Array, xy: jax.Array) -> jax.Array:
    return jnp.stack([K[0, 0] * xy[..., 0] + K[0, 1] * xy[..., 1] + K[0, 2], K[1, 1] * xy[..., 1] + K[1, 2]], axis=-1)


def undistort_pixels(K, dist, uv) -> np.ndarray:
    """Raw pixels -> undistorted pixels (host-side helper, NumPy in and out)."""
    K, dist = jnp.asarray(K, jnp.float64 if jax.config.x64_enabled else jnp.float32), jnp.asarray(dist)
    xy = undistort_normalized(normalized_from_pixels(K, jnp.asarray(uv, K.dtype)), dist.astype(K.dtype))
    return np.asarray(pixels_from_normalized(K, xy), dtype=float)


def image_max_radius2(K, dist, width, height) -> float:
    """Squared normalised radius of the farthest image corner, with `RADIUS_MARGIN`."""
    corners = np.array([[0, 0], [width - 1, 0], [0, height - 1], [width - 1, height - 1]], dtype=float)
    xy = undistort_normalized(normalized_from_pixels(jnp.asarray(K, jnp.float32), jnp.asarray(corners, jnp.float32)),
                              jnp.asarray(dist, jnp.float32))
    return float(np.max(np.sum(np.asarray(xy) ** 2, axis=-1))) * RADIUS_MARGIN**2


# --------------------------------------------------------------------------- projection


def project_ground(camera: Camera, xy: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Base-frame ground points -> raw (distorted) pixels.

    xy: (..., 2) metres. Returns uv: (..., 2) pixels (finite everywhere) and in_front: (...,)
    bool, False behind the camera or outside the lens's usable radius (where uv is meaningless).
    """
    h = xy[..., 0, None] * camera.ground_to_pixel[:, 0] + xy[..., 1, None] * camera.ground_to_pixel[:, 1]
    h = h + camera.ground_to_pixel[:, 2]
    depth = h[..., 2]
    ahead = depth > MIN_DEPTH_M
    safe_depth = jnp.where(ahead, depth, 1.0)
    uv_undistorted = h[..., :2] / safe_depth[..., None]
    xy_n = normalized_from_pixels(camera.K, uv_undistorted)
    within_lens = jnp.sum(xy_n**2, axis=-1) <= camera.max_radius2
    in_front = ahead & within_lens
    xy_n = jnp.where(in_front[..., None], xy_n, 0.0)
    return pixels_from_normalized(camera.K, distort_normalized(xy_n, camera.dist)), in_front


def project_points_base(K, dist, base_from_camera, points) -> tuple[jax.Array, jax.Array]:
    """Base-frame 3-D points (..., 3) -> raw pixels (..., 2) and depth (...,) along the axis."""
    camera_from_base = jnp.linalg.inv(jnp.asarray(base_from_camera, jnp.float32))
    p = points @ camera_from_base[:3, :3].T + camera_from_base[:3, 3]
    z = p[..., 2]
    xy = p[..., :2] / jnp.where(jnp.abs(z) > 1e-9, z, 1e-9)[..., None]
    uv = pixels_from_normalized(jnp.asarray(K, jnp.float32), distort_normalized(xy, jnp.asarray(dist, jnp.float32)))
    return uv, z
