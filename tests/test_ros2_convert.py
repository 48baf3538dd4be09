"""ROS 2 message conversions (vrlpap_jax/ros2/convert.py) on messages built, CDR-serialised and
decoded by rosbags (ROS 2 Kilted types), against NumPy / OpenCV / SciPy references. No ROS needed."""

import itertools

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vrlpap_jax.camera import jackal_calibration, scaled_calibration
from vrlpap_jax.lidar import LidarSpec
from vrlpap_jax.planner.arcs import arc_pose
from vrlpap_jax.ros2 import convert
from vrlpap_jax.ros2.convert import RejectedMessageError

rosbags_typesys = pytest.importorskip("rosbags.typesys")
STORE = rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_KILTED)
POSE_TOL = 1e-9
ARC_TOL = 1e-5  # float32 JAX reference
YUV_TOL = 2  # uint8 levels: BT.601 integer rounding


def msg(name, **fields):
    return STORE.types[name](**fields)


def header(frame="odom", t=12.5):
    sec, ns = convert.seconds_to_stamp(t)
    return msg("std_msgs/msg/Header", stamp=msg("builtin_interfaces/msg/Time", sec=sec, nanosec=ns), frame_id=frame)


def wire(m):
    """The message through CDR and back, as a node would receive it."""
    return STORE.deserialize_cdr(STORE.serialize_cdr(m, m.__msgtype__), m.__msgtype__)


def pose_msg(x, y, yaw, z=0.0):
    qx, qy, qz, qw = Rotation.from_euler("xyz", [0.0, 0.0, yaw]).as_quat()
    return msg("geometry_msgs/msg/Pose", position=msg("geometry_msgs/msg/Point", x=x, y=y, z=z),
               orientation=msg("geometry_msgs/msg/Quaternion", x=qx, y=qy, z=qz, w=qw))


def image_msg(encoding, pixels: np.ndarray, pad=0):
    h, w = pixels.shape[:2]
    rows = pixels.reshape(h, -1)
    rows = np.concatenate([rows, np.zeros((h, pad), np.uint8)], 1)
    return wire(msg("sensor_msgs/msg/Image", header=header("camera"), height=h, width=w, encoding=encoding,
                    is_bigendian=0, step=rows.shape[1], data=rows.ravel()))


@pytest.fixture(scope="module")
def rgb():
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (18, 32, 3), dtype=np.uint8)


# --------------------------------------------------------------------------- images


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8"])
def test_colour_encodings_decode_to_the_same_rgb(encoding, rgb):
    alpha = np.full(rgb.shape[:2] + (1,), 77, np.uint8)
    pixels = {"rgb8": rgb, "bgr8": rgb[..., ::-1], "rgba8": np.concatenate([rgb, alpha], -1),
              "bgra8": np.concatenate([rgb[..., ::-1], alpha], -1)}[encoding]
    np.testing.assert_array_equal(convert.image_rgb(image_msg(encoding, np.ascontiguousarray(pixels), pad=8)), rgb)


def test_mono8_is_grey_in_all_three_channels(rgb):
    grey = rgb[..., 0]
    out = convert.image_rgb(image_msg("mono8", grey))
    np.testing.assert_array_equal(out, np.repeat(grey[..., None], 3, -1))


def _yuv_bt601(rgb):
    """NumPy reference: RGB -> Y'CbCr (BT.601, video range), as cameras send in YUV422."""
    r, g, b = (rgb[..., k].astype(float) for k in range(3))
    y = 16 + (65.481 * r + 128.553 * g + 24.966 * b) / 255
    u = 128 + (-37.797 * r - 74.203 * g + 112.0 * b) / 255
    v = 128 + (112.0 * r - 93.786 * g - 18.214 * b) / 255
    return [np.clip(np.round(c), 0, 255).astype(np.uint8) for c in (y, u, v)]


@pytest.mark.parametrize("encoding", ["yuv422", "yuv422_yuy2"])
def test_yuv422_decodes_within_rounding_of_a_bt601_reference(encoding):
    # Two equal pixels per pair, so the shared chroma is exact and only rounding remains.
    colours = np.random.default_rng(1).integers(30, 220, (6, 8, 3), dtype=np.uint8)
    rgb = np.repeat(colours, 2, axis=1)
    y, u, v = _yuv_bt601(rgb)
    h, w = y.shape
    packed = np.zeros((h, w, 2), np.uint8)
    if encoding == "yuv422":  # UYVY: U Y0 V Y1
        packed[:, 0::2, 0], packed[:, 1::2, 0] = u[:, 0::2], v[:, 0::2]
        packed[..., 1] = y
    else:  # YUYV: Y0 U Y1 V
        packed[..., 0] = y
        packed[:, 0::2, 1], packed[:, 1::2, 1] = u[:, 0::2], v[:, 0::2]
    out = convert.image_rgb(image_msg(encoding, packed))
    assert np.max(np.abs(out.astype(int) - rgb.astype(int))) <= YUV_TOL


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_bayer_patterns_recover_flat_colours(pattern):
    """A mosaic made in NumPy (ROS names the first row's two pixels) demosaics back to the colour
    inside each flat block (OpenCV's interpolation is exact where the colour does not change)."""
    colours = np.array([[200, 40, 90], [10, 180, 60], [120, 120, 250], [90, 60, 30]], np.uint8)
    rgb = np.repeat(np.repeat(colours.reshape(2, 2, 3), 16, 0), 16, 1)  # 32 x 32, four flat blocks
    channel = {"r": 0, "g": 1, "b": 2}
    mosaic = np.zeros(rgb.shape[:2], np.uint8)
    for k, c in enumerate(pattern):
        i, j = divmod(k, 2)
        mosaic[i::2, j::2] = rgb[i::2, j::2, channel[c]]
    out = convert.image_rgb(image_msg(f"bayer_{pattern}8", mosaic))
    for bi in range(2):
        for bj in range(2):
            inner = out[bi * 16 + 3: bi * 16 + 13, bj * 16 + 3: bj * 16 + 13]
            np.testing.assert_array_equal(inner, np.broadcast_to(colours[bi * 2 + bj], inner.shape))


def test_unknown_encoding_and_short_data_are_rejected_with_a_reason(rgb):
    with pytest.raises(RejectedMessageError) as e:
        convert.image_rgb(image_msg("32FC1", rgb[..., 0]))
    assert e.value.reason == "encoding"
    short = image_msg("rgb8", rgb)
    short.data = short.data[:-10]
    with pytest.raises(RejectedMessageError, match="holds only"):
        convert.image_rgb(short)


@pytest.mark.parametrize("fmt,ext", [("jpeg", ".jpg"), ("png", ".png"), ("rgb8; jpeg compressed bgr8", ".jpg")])
def test_compressed_images_decode_like_opencv(fmt, ext, rgb):
    ok, data = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    m = wire(msg("sensor_msgs/msg/CompressedImage", header=header("camera"), format=fmt, data=data.ravel()))
    expected = cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(convert.compressed_image_rgb(m), expected)
    if ext == ".png":
        np.testing.assert_array_equal(expected, rgb)


def test_broken_compressed_image_is_rejected():
    m = wire(msg("sensor_msgs/msg/CompressedImage", header=header(), format="jpeg",
                 data=np.frombuffer(b"not a jpeg at all", np.uint8)))
    with pytest.raises(RejectedMessageError) as e:
        convert.compressed_image_rgb(m)
    assert e.value.reason == "decode"


def test_images_of_the_calibrations_aspect_are_scaled_like_cv2_resize(rgb):
    big = cv2.resize(rgb, (64, 36), interpolation=cv2.INTER_NEAREST)
    np.testing.assert_array_equal(convert.fit_to_camera(big, 32, 18), cv2.resize(big, (32, 18),
                                                                                 interpolation=cv2.INTER_AREA))
    np.testing.assert_array_equal(convert.fit_to_camera(rgb, 64, 36), cv2.resize(rgb, (64, 36),
                                                                                 interpolation=cv2.INTER_LINEAR))
    assert convert.fit_to_camera(rgb, 32, 18) is rgb
    with pytest.raises(RejectedMessageError) as e:
        convert.fit_to_camera(np.zeros((24, 32, 3), np.uint8), 32, 18)  # 4:3 into 16:9
    assert e.value.reason == "aspect_ratio"


def test_camera_info_intrinsics_with_the_calibrations_extrinsics():
    full = jackal_calibration()
    K = full.K.copy()
    K[0, 0] += 5.0  # a slightly different lens than the built-in one
    P = np.concatenate([K, np.zeros((3, 1))], 1)
    info = wire(msg("sensor_msgs/msg/CameraInfo", header=header("camera"), height=720, width=1280,
                    distortion_model="plumb_bob", d=full.dist.copy(), k=K.ravel(), r=np.eye(3).ravel(), p=P.ravel(),
                    binning_x=0, binning_y=0,
                    roi=msg("sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0,
                            do_rectify=False)))
    cal = convert.calibration_from_info(info, scaled_calibration(full, 0.25), 320, 180)
    expected = scaled_calibration(full, 0.25)
    expected_K = scaled_calibration(type(full)(K=K, dist=full.dist, width=1280, height=720,
                                               base_from_camera=full.base_from_camera), 0.25).K
    np.testing.assert_allclose(cal.K, expected_K, atol=1e-9)
    np.testing.assert_allclose(cal.base_from_camera, expected.base_from_camera)
    assert (cal.width, cal.height) == (320, 180)
    info.width = 1000
    with pytest.raises(RejectedMessageError):
        convert.calibration_from_info(info, expected, 320, 180)


# --------------------------------------------------------------------------- poses


def test_odometry_pose_matches_scipy_yaw():
    for yaw in (-3.0, -0.4, 0.0, 1.2, 3.1):
        odom = wire(msg("nav_msgs/msg/Odometry", header=header("odom"), child_frame_id="base_link",
                        pose=msg("geometry_msgs/msg/PoseWithCovariance", pose=pose_msg(1.5, -2.0, yaw, 0.1),
                                 covariance=np.zeros(36)),
                        twist=msg("geometry_msgs/msg/TwistWithCovariance",
                                  twist=msg("geometry_msgs/msg/Twist", linear=msg("geometry_msgs/msg/Vector3", x=0.0,
                                                                                   y=0.0, z=0.0),
                                            angular=msg("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0)),
                                  covariance=np.zeros(36))))
        np.testing.assert_allclose(convert.odometry_pose(odom), [1.5, -2.0, yaw], atol=POSE_TOL)
    qx, qy, qz, qw = convert.yaw_quaternion(0.7)
    np.testing.assert_allclose(Rotation.from_quat([qx, qy, qz, qw]).as_euler("xyz"), [0, 0, 0.7], atol=POSE_TOL)


def test_goal_in_the_base_frame_goes_through_the_odometry_pose():
    robot = np.array([2.0, 1.0, np.pi / 2])
    ps = wire(msg("geometry_msgs/msg/PoseStamped", header=header("base_link"), pose=pose_msg(3.0, 0.5, 0.0)))
    # 3 m ahead and 0.5 m left of a robot facing +y: odometry (2 - 0.5, 1 + 3).
    np.testing.assert_allclose(convert.goal_xy(ps, "odom", "base_link", robot), [1.5, 4.0], atol=POSE_TOL)
    ps.header.frame_id = "odom"
    np.testing.assert_allclose(convert.goal_xy(ps, "odom", "base_link", robot), [3.0, 0.5], atol=POSE_TOL)
    ps.header.frame_id = "map"
    with pytest.raises(RejectedMessageError) as e:
        convert.goal_xy(ps, "odom", "base_link", robot)
    assert e.value.reason == "frame"


def _carrot_reference(route, robot, lookahead, step=1e-4):
    """Dense resampling of the polyline: the nearest sample, then `lookahead` further along."""
    pts, s = [route[0]], [0.0]
    for a, b in itertools.pairwise(route):
        n = max(int(np.linalg.norm(b - a) / step), 1)
        t = np.arange(1, n + 1) / n
        pts.extend(a + t[:, None] * (b - a))
        s.extend(s[-1] + t * np.linalg.norm(b - a))
    pts, s = np.array(pts), np.array(s)
    k = np.argmin(np.linalg.norm(pts - robot, axis=1))
    return pts[min(np.searchsorted(s, s[k] + lookahead), len(s) - 1)]


def test_route_carrot_matches_a_dense_resampling():
    route = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 3.0], [5.0, 3.0]])
    path = wire(msg("nav_msgs/msg/Path", header=header("odom"),
                    poses=[msg("geometry_msgs/msg/PoseStamped", header=header("odom"), pose=pose_msg(x, y, 0.0))
                           for x, y in route]))
    xy = convert.path_xy(path, "odom", "base_link", np.zeros(3))
    np.testing.assert_allclose(xy, route)
    for robot, lookahead in (((0.3, 0.4), 1.0), ((1.9, 0.2), 1.5), ((2.5, 1.0), 0.7), ((4.0, 3.5), 5.0)):
        robot = np.asarray(robot)
        np.testing.assert_allclose(convert.carrot(xy, robot, lookahead), _carrot_reference(route, robot, lookahead),
                                   atol=1e-3)
    np.testing.assert_allclose(convert.carrot(route[:1], np.zeros(2), 1.0), route[0])


# --------------------------------------------------------------------------- lidar


def _scan_reference(ranges, angle_min, inc, range_min, range_max, spec):
    """Loops: each planner beam, the nearest valid return within half a planner spacing."""
    angles = spec.angles().astype(float)
    step = angles[1] - angles[0]
    out = []
    for b in angles:
        best = np.inf
        for i, r in enumerate(ranges):
            d = abs((angle_min + i * inc - b + np.pi) % (2 * np.pi) - np.pi)
            if d <= 0.5 * step and np.isfinite(r) and range_min <= r <= range_max:
                best = min(best, r)
        out.append(best)
    return np.array(out, np.float32)


def test_dense_scan_downsamples_to_the_nearest_return_per_beam():
    spec = LidarSpec(num_beams=90, angle_min_rad=-np.pi, angle_max_rad=np.pi * (1 - 2 / 90))
    rng = np.random.default_rng(2)
    n = 1081  # a Hokuyo UST-10LX: 270 degrees at 0.25 degrees
    inc, amin = np.deg2rad(0.25) * 1.0001, np.deg2rad(-135.0) + 1e-4  # avoid exact half-spacing ties
    ranges = rng.uniform(0.2, 12.0, n).astype(np.float32)
    ranges[rng.integers(0, n, 60)] = np.nan
    ranges[rng.integers(0, n, 60)] = np.inf
    ranges[rng.integers(0, n, 30)] = 0.01  # below range_min: no return
    scan = wire(msg("sensor_msgs/msg/LaserScan", header=header("laser"), angle_min=amin, angle_max=amin + inc * (n - 1),
                    angle_increment=inc, time_increment=0.0, scan_time=0.1, range_min=0.06, range_max=10.0,
                    ranges=ranges, intensities=np.zeros(0, np.float32)))
    out = convert.laser_scan_ranges(scan, spec)
    ref = _scan_reference(ranges.astype(float), amin, inc, 0.06, 10.0, spec)
    np.testing.assert_allclose(out, ref, rtol=1e-6)
    behind = np.abs(spec.angles()) > np.deg2rad(136)
    assert np.all(np.isinf(out[behind]))  # outside a 270-degree fan: no obstacle known


def test_sparse_scan_fills_beams_from_the_nearest_scan_beam():
    spec = LidarSpec()  # 360 beams
    amin, inc = -np.pi, 2 * np.pi / 180
    ranges = np.linspace(1.0, 5.0, 180)
    out = convert.scan_ranges(ranges, amin, inc, 0.1, 10.0, spec)
    angles = spec.angles().astype(float)
    nearest = np.argmin(np.abs(np.mod(angles[:, None] - (amin + inc * np.arange(180))[None] + np.pi, 2 * np.pi)
                               - np.pi), axis=1)
    np.testing.assert_allclose(out, ranges[nearest], rtol=1e-6)
    too_close = convert.scan_ranges(np.full(180, -np.inf), amin, inc, 0.1, 10.0, spec)
    np.testing.assert_allclose(too_close, 0.1)  # REP 117: -inf is an obstacle too close to measure


# --------------------------------------------------------------------------- outputs


def test_costmap_window_becomes_an_occupancy_grid_in_the_odometry_frame():
    n, res = 6, 0.2
    costs = np.arange(n * n, dtype=np.float32).reshape(n, n) / 10
    seen = np.ones((n, n), bool)
    seen[0, :] = False  # odometry x cell 0 never seen
    origin = np.array([-3, 5])
    fields = convert.occupancy_grid(costs, seen, origin, res, max_cost=2.0)
    grid = msg("nav_msgs/msg/OccupancyGrid", header=header("odom"),
               info=msg("nav_msgs/msg/MapMetaData", map_load_time=header().stamp, resolution=fields.resolution_m,
                        width=fields.width, height=fields.height,
                        origin=pose_msg(fields.origin_xy[0], fields.origin_xy[1], 0.0)),
               data=fields.data)
    back = wire(grid)
    data = np.asarray(back.data).reshape(back.info.height, back.info.width)
    np.testing.assert_allclose([back.info.origin.position.x, back.info.origin.position.y], [-0.6, 1.0], atol=1e-9)
    # Reference: cell at odometry (x cell i, y cell j) is data row j, column i; 0..100 over [0, max_cost].
    for i in range(n):
        for j in range(n):
            expected = -1 if not seen[i, j] else round(100 * min(costs[i, j] / 2.0, 1.0))
            assert data[j, i] == expected, (i, j)
    auto = convert.occupancy_grid(costs, seen, origin, res)
    assert auto.max_cost == pytest.approx(costs[seen].max()) and auto.data.max() == 100


def test_arc_poses_follow_the_planners_arc():
    robot = np.array([1.0, -2.0, 0.6])
    for curvature in (-1.5, 0.0, 0.8):
        poses = convert.arc_poses(curvature, 2.5, robot, num=15)
        s = np.linspace(0, 2.5, 15)
        local = np.asarray(arc_pose(np.float32(curvature), s.astype(np.float32)))  # the planner's own (sinc) form
        c, sn = np.cos(robot[2]), np.sin(robot[2])
        ref_xy = local[:, :2] @ np.array([[c, sn], [-sn, c]]) + robot[:2]
        np.testing.assert_allclose(poses[:, :2], ref_xy, atol=ARC_TOL)
        np.testing.assert_allclose(poses[:, 2], robot[2] + local[:, 2], atol=ARC_TOL)


def test_twist_fields_through_the_wire():
    f = convert.twist_fields(0.8, -0.3)
    t = wire(msg("geometry_msgs/msg/Twist", linear=msg("geometry_msgs/msg/Vector3", x=f["linear"][0], y=0.0, z=0.0),
                 angular=msg("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=f["angular"][2])))
    assert (t.linear.x, t.angular.z) == (0.8, -0.3)
    assert convert.seconds_to_stamp(12.5) == (12, 500_000_000)
    assert convert.stamp_seconds(header(t=7.25).stamp) == 7.25


# --------------------------------------------------------------------------- the commands


def test_commands_register_without_importing_rclpy():
    import subprocess
    import sys

    code = ("import sys; from vrlpap_jax.cli import build_parser; p = build_parser(); "
            "a = p.parse_args(['ros2', '--run', 'R', '--ros-args', '-r', '/odom:=/j/odom', '-p', 'x:=1.0']); "
            "print('rclpy' in sys.modules, a.ros_args)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False ['-r', '/odom:=/j/odom', '-p', 'x:=1.0']"


def test_ros2_command_refuses_a_directory_that_is_not_a_run(tmp_path, capsys):
    from vrlpap_jax.cli import main

    assert main(["ros2", "--run", str(tmp_path)]) == 2
    assert "not a training run" in capsys.readouterr().err
