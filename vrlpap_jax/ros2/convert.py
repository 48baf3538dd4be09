"""ROS 2 message fields <-> the planner's arrays, without ROS.

Every function reads plain fields from a message object by attribute name (an rclpy message, a
rosbags message, or anything with the same fields), or takes NumPy values, so all of it is
tested without a ROS install. Frames follow REP 103 (x forward, y left, z up; yaw counter-
clockwise from +x); the planner's odometry frame is the frame of nav_msgs/Odometry's header.

A message the planner cannot use raises `RejectedMessageError`, whose `reason` is a short key the
node counts per reason (docs/ros2.md lists them).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from vrlpap_jax.camera import Calibration, scaled_calibration
from vrlpap_jax.errors import CalibrationError, VrlpapError
from vrlpap_jax.io.align import yaw_from_quaternion
from vrlpap_jax.io.bags import FrameError, decode_frame
from vrlpap_jax.io.costmap_export import Nav2CostMapping, odometry_window_to_grid, resolve_max_cost
from vrlpap_jax.lidar import LidarSpec

# Images whose width / height differs from the calibration's by more than this share are refused:
# scaling them to the planner's camera would stretch the ground.
ASPECT_TOLERANCE = 0.01
# Nav2's OccupancyGrid scale: 0 free .. 100 the costliest; -1 unknown.
OCCUPANCY_MAX = 100
OCCUPANCY_UNKNOWN = -1


class RejectedMessageError(VrlpapError):
    """A message the planner cannot use. reason: the counter it goes to (e.g. "encoding")."""

    def __init__(self, reason: str, detail: str):
        super().__init__(detail)
        self.reason = reason


# --------------------------------------------------------------------------- time


def stamp_seconds(stamp) -> float:
    """builtin_interfaces/Time (sec, nanosec) -> seconds."""
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def seconds_to_stamp(t_s: float) -> tuple[int, int]:
    """Seconds -> (sec, nanosec) of builtin_interfaces/Time (nanosec in [0, 1e9))."""
    ns = round(t_s * 1e9)
    return ns // 1_000_000_000, ns % 1_000_000_000


# --------------------------------------------------------------------------- camera


def image_rgb(msg) -> np.ndarray:
    """sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8, mono16, yuv422 (UYVY), yuv422_yuy2 /
    yuyv, bayer_rggb8/bggr8/gbrg8/grbg8; rows may be padded by `step`) -> (H, W, 3) uint8 RGB."""
    try:
        return decode_frame(msg, "sensor_msgs/msg/Image")[0]
    except FrameError as e:
        raise RejectedMessageError("encoding", f"sensor_msgs/Image: {e}") from e


def compressed_image_rgb(msg) -> np.ndarray:
    """sensor_msgs/CompressedImage (JPEG or PNG, whatever `format` says) -> (H, W, 3) uint8 RGB."""
    try:
        return decode_frame(msg, "sensor_msgs/msg/CompressedImage")[0]
    except FrameError as e:
        raise RejectedMessageError("decode", f"sensor_msgs/CompressedImage: {e}") from e


def aspect_matches(width: int, height: int, camera_width: int, camera_height: int,
                   tolerance: float = ASPECT_TOLERANCE) -> bool:
    """Whether a width x height image has the camera's aspect ratio within `tolerance` (relative)."""
    return abs((width / height) / (camera_width / camera_height) - 1.0) <= tolerance


def fit_to_camera(rgb: np.ndarray, width: int, height: int, tolerance: float = ASPECT_TOLERANCE) -> np.ndarray:
    """(h, w, 3) uint8 -> (height, width, 3): the image scaled to the planner's camera (area filter
    when shrinking, bilinear when enlarging). Raises RejectedMessageError("aspect_ratio") when its
    aspect ratio is not the camera's."""
    h, w = rgb.shape[:2]
    if (h, w) == (height, width):
        return rgb
    if not aspect_matches(w, h, width, height, tolerance):
        raise RejectedMessageError("aspect_ratio", f"image is {w}x{h}; the calibration's aspect ratio is "
                                                   f"{width}:{height} (accepted: within {tolerance:.0%} of it)")
    shrink = w > width
    return cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def calibration_from_info(msg, calibration: Calibration, width: int, height: int) -> Calibration:
    """The planner's camera from a sensor_msgs/CameraInfo: the message's intrinsics and distortion,
    the extrinsics of `calibration` (CameraInfo carries none), scaled to width x height.

    Raises RejectedMessageError("camera_info") when the message is uncalibrated, cropped, binned or
    has another aspect ratio than width x height.
    """
    from vrlpap_jax.calibration import calibration_from_camera_info

    w, h = int(msg.width), int(msg.height)
    if w <= 0 or h <= 0 or not aspect_matches(w, h, width, height):
        raise RejectedMessageError("camera_info", f"camera_info is for {w}x{h}; expected the aspect ratio of "
                                                  f"{width}x{height}")
    points = None if calibration.image_points is None else calibration.image_points * (w / calibration.width)
    try:
        info = calibration_from_camera_info(msg, base_from_camera=calibration.base_from_camera,
                                            ground_points=calibration.ground_points, image_points=points,
                                            name=f"{calibration.name}+camera_info")
        scaled = scaled_calibration(info, width / w)
        scaled.camera()  # the camera must still see the ground
    except CalibrationError as e:
        raise RejectedMessageError("camera_info", str(e)) from e
    return dataclasses.replace(scaled, width=width, height=height)


# --------------------------------------------------------------------------- poses


def pose_xytheta(pose) -> np.ndarray:
    """geometry_msgs/Pose -> (3,) float (x, y, yaw); raises RejectedMessageError("not_finite")."""
    p, q = pose.position, pose.orientation
    out = np.array([p.x, p.y, yaw_from_quaternion(q.x, q.y, q.z, q.w)], np.float64)
    if not np.all(np.isfinite(out)):
        raise RejectedMessageError("not_finite", f"pose has non-finite values {out.tolist()}")
    return out


def odometry_pose(msg) -> np.ndarray:
    """nav_msgs/Odometry -> (3,) (x, y, theta) of the base in the odometry frame."""
    return pose_xytheta(msg.pose.pose)


def yaw_quaternion(theta: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by theta about +z."""
    return 0.0, 0.0, float(np.sin(0.5 * theta)), float(np.cos(0.5 * theta))


def base_to_odom(odom_pose: np.ndarray, xy_base: np.ndarray) -> np.ndarray:
    """Base-frame points (..., 2) of the robot at odom_pose (3,) -> odometry-frame points."""
    c, s = np.cos(odom_pose[2]), np.sin(odom_pose[2])
    x, y = xy_base[..., 0], xy_base[..., 1]
    return np.stack([c * x - s * y + odom_pose[0], s * x + c * y + odom_pose[1]], -1)


def to_odom_frame(xy: np.ndarray, frame_id: str, odom_frame: str, base_frame: str, odom_pose: np.ndarray,
                  what: str) -> np.ndarray:
    """Points (..., 2) given in `frame_id` -> the odometry frame. The odometry frame passes as is;
    the base frame goes through the current odometry pose (3,); others raise
    RejectedMessageError("frame") (there is no tf lookup: see docs/ros2.md)."""
    xy = np.asarray(xy, np.float64)
    if frame_id in (odom_frame, ""):
        return xy
    if frame_id == base_frame:
        return base_to_odom(odom_pose, xy)
    raise RejectedMessageError("frame", f"{what} is in frame {frame_id!r}; expected {odom_frame!r} or {base_frame!r}")


def goal_xy(msg, odom_frame: str, base_frame: str, odom_pose: np.ndarray) -> np.ndarray:
    """geometry_msgs/PoseStamped goal -> (2,) goal in the odometry frame."""
    xy = pose_xytheta(msg.pose)[:2]
    return to_odom_frame(xy, str(msg.header.frame_id), odom_frame, base_frame, odom_pose, "goal")


def path_xy(msg, odom_frame: str, base_frame: str, odom_pose: np.ndarray) -> np.ndarray:
    """nav_msgs/Path -> (N, 2) route points in the odometry frame (N >= 1)."""
    if len(msg.poses) == 0:
        raise RejectedMessageError("empty_path", "nav_msgs/Path has no poses")
    xy = np.array([[p.pose.position.x, p.pose.position.y] for p in msg.poses], np.float64)
    if not np.all(np.isfinite(xy)):
        raise RejectedMessageError("not_finite", "nav_msgs/Path has non-finite positions")
    return to_odom_frame(xy, str(msg.header.frame_id), odom_frame, base_frame, odom_pose, "path")


def carrot(route: np.ndarray, robot_xy: np.ndarray, lookahead_m: float) -> np.ndarray:
    """The point (2,) `lookahead_m` further along the polyline route (N, 2) than the route's point
    closest to robot_xy (2,); the route's last point once that runs past its end."""
    route = np.asarray(route, np.float64)
    if len(route) == 1:
        return route[0].copy()
    a, b = route[:-1], route[1:]
    seg = b - a
    seg_len = np.linalg.norm(seg, axis=1)
    t = np.clip(np.einsum("ij,ij->i", np.asarray(robot_xy) - a, seg) / np.maximum(seg_len, 1e-12) ** 2, 0.0, 1.0)
    closest = a + t[:, None] * seg
    k = int(np.argmin(np.linalg.norm(closest - robot_xy, axis=1)))
    cumulative = np.concatenate([[0.0], np.cumsum(seg_len)])
    target = min(cumulative[k] + t[k] * seg_len[k] + lookahead_m, cumulative[-1])
    j = int(np.clip(np.searchsorted(cumulative, target, side="right") - 1, 0, len(seg) - 1))
    u = (target - cumulative[j]) / max(seg_len[j], 1e-12)
    return a[j] + min(u, 1.0) * seg[j]


# --------------------------------------------------------------------------- lidar


def scan_ranges(ranges, angle_min: float, angle_increment: float, range_min: float, range_max: float,
                spec: LidarSpec) -> np.ndarray:
    """sensor_msgs/LaserScan ranges -> (spec.num_beams,) float32 on the planner's beams.

    Each planner beam takes the nearest valid return among the scan's beams within half a planner
    beam spacing of it (shrinking never loses an obstacle); a planner beam that no scan beam falls
    on (a sparser scan) takes the nearest scan beam within half a scan spacing. Misses are inf:
    NaN, +inf, returns beyond range_max or below range_min, and planner beams outside the scan's
    fan. -inf ("too close", REP 117) is a return at range_min. Assumes the scanner sits at
    spec.offset_m, level, facing +x (the planner's lidar geometry).
    """
    r = np.asarray(ranges, np.float64).ravel()
    if r.size == 0 or not np.isfinite(angle_increment) or angle_increment == 0:
        raise RejectedMessageError("scan", f"LaserScan with {r.size} ranges and angle_increment {angle_increment}")
    near = max(float(range_min), 1e-3)
    r = np.where(np.isneginf(r), near, r)
    valid = np.isfinite(r) & (r >= near) & (r <= range_max)
    angles = angle_min + angle_increment * np.arange(r.size)
    n = spec.num_beams
    step = (spec.angle_max_rad - spec.angle_min_rad) / (n - 1) if n > 1 else 2 * np.pi
    full_circle = abs(n * step - 2 * np.pi) < 1e-3 * step
    rel = np.mod(angles - spec.angle_min_rad + 0.5 * step, 2 * np.pi) - 0.5 * step
    k = np.round(rel / step).astype(np.int64)
    if full_circle:
        k = np.mod(k, n)
    inside = (k >= 0) & (k < n)
    out = np.full(n, np.inf)
    np.minimum.at(out, k[valid & inside], r[valid & inside])
    covered = np.zeros(n, bool)
    covered[k[inside]] = True
    if not covered.all():  # a scan sparser than the planner's beams: nearest scan beam
        beams = spec.angles().astype(np.float64)[~covered]
        diff = np.abs(np.mod(beams[:, None] - angles[None, :] + np.pi, 2 * np.pi) - np.pi)
        nearest = np.argmin(diff, axis=1)
        ok = diff[np.arange(len(beams)), nearest] <= 0.5 * abs(angle_increment) * (1 + 1e-6)
        fill = np.where(ok & valid[nearest], r[nearest], np.inf)
        out[~covered] = fill
    return out.astype(np.float32)


def laser_scan_ranges(msg, spec: LidarSpec) -> np.ndarray:
    """sensor_msgs/LaserScan message -> (spec.num_beams,) ranges (see scan_ranges)."""
    return scan_ranges(np.asarray(msg.ranges, np.float32), float(msg.angle_min), float(msg.angle_increment),
                       float(msg.range_min), float(msg.range_max), spec)


# --------------------------------------------------------------------------- outputs


@dataclasses.dataclass(frozen=True)
class OccupancyFields:
    """nav_msgs/OccupancyGrid content: data (height * width,) int8 row-major, row r = y cell r
    (0..100, -1 unknown); origin: (x, y) of cell [0, 0]'s lower-left corner, yaw 0."""

    width: int
    height: int
    resolution_m: float
    origin_xy: tuple[float, float]
    data: np.ndarray
    max_cost: float


def occupancy_from_costs(grid: np.ndarray, max_cost: float | None = None) -> tuple[np.ndarray, float]:
    """(H, W) learned costs (NaN unknown) -> (H, W) int8 on Nav2's 0..100 scale (-1 unknown) and
    the max_cost used: round(100 * clip(cost / max_cost, 0, 1)); max_cost None: the largest
    known cost (as `vrlpap export-costmap` does)."""
    grid = np.asarray(grid, np.float64)
    known = np.isfinite(grid)
    top = resolve_max_cost(grid, known, Nav2CostMapping(max_cost=max_cost))
    scaled = np.round(OCCUPANCY_MAX * np.clip(np.where(known, grid, 0.0) / top, 0.0, 1.0)).astype(np.int8)
    return np.where(known, scaled, np.int8(OCCUPANCY_UNKNOWN)).astype(np.int8), top


def occupancy_grid(costs: np.ndarray, seen: np.ndarray, origin_cells, resolution_m: float,
                   max_cost: float | None = None) -> OccupancyFields:
    """The planner's rolling cost-map window (PlannerState.costmap: costs, seen (N, N), origin (2,))
    as an OccupancyGrid in the odometry frame."""
    grid, (ox, oy, _) = odometry_window_to_grid(costs, seen, origin_cells, resolution_m)
    data, top = occupancy_from_costs(grid, max_cost)
    return OccupancyFields(width=grid.shape[1], height=grid.shape[0], resolution_m=float(resolution_m),
                           origin_xy=(ox, oy), data=data.ravel(), max_cost=top)


def arc_poses(curvature: float, length_m: float, odom_pose: np.ndarray, num: int = 20) -> np.ndarray:
    """(num, 3) odometry-frame poses (x, y, theta) evenly along the arc of `curvature` (1/m, left
    positive) from the robot at odom_pose (3,) over length_m, starting at the robot."""
    s = np.linspace(0.0, max(float(length_m), 0.0), num)
    heading = curvature * s
    if abs(curvature) < 1e-9:
        x, y = s, np.zeros_like(s)
    else:
        x, y = np.sin(heading) / curvature, (1.0 - np.cos(heading)) / curvature
    xy = base_to_odom(np.asarray(odom_pose, np.float64), np.stack([x, y], -1))
    return np.concatenate([xy, (odom_pose[2] + heading)[:, None]], -1)


def twist_fields(v_mps: float, omega_radps: float) -> dict:
    """geometry_msgs/Twist fields of a planar command: linear.x = v, angular.z = omega."""
    return {"linear": (float(v_mps), 0.0, 0.0), "angular": (0.0, 0.0, float(omega_radps))}
