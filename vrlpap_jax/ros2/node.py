"""`vrlpap ros2`: the jitted planner as a ROS 2 node (rclpy is imported only in `run_node`).

    vrlpap ros2 --run RUN [--calibration FILE] [--config NAME] [--ros-args -r /odom:=/jackal/odom -p ...]

One camera frame is one control tick: the frame, the newest odometry pose and lidar scan and the
goal (or the carrot of a route) go through `make_planner(...).step` under one `jax.jit`,
compiled on a blank frame before any subscription exists, and the command goes out on
/cmd_vel at once. The ROS-free parts (settings, the input gate that checks frames, stamps and
staleness, the planner loop) are plain classes here, tested without ROS; `run_node` wraps them
in an rclpy node. docs/ros2.md lists the topics, parameters and counters.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import threading
import time
from collections import Counter

import jax
import numpy as np

from vrlpap_jax.camera import Calibration
from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.ros2 import convert

SPIN_POLL_S = 0.1  # how soon the node notices Ctrl-C or SIGTERM when no callback is due


@dataclasses.dataclass(frozen=True)
class NodeSettings:
    """The node's ROS parameters (`-p NAME:=VALUE`) and their defaults."""

    image_topic: str = "/camera/image_raw"  # sensor_msgs/Image
    compressed_topic: str = "/camera/image_raw/compressed"  # sensor_msgs/CompressedImage ("" = off)
    camera_info_topic: str = "/camera/camera_info"  # sensor_msgs/CameraInfo ("" = off)
    odom_topic: str = "/odom"  # nav_msgs/Odometry
    scan_topic: str = "/scan"  # sensor_msgs/LaserScan ("" = no lidar: every beam a miss)
    goal_topic: str = "/goal_pose"  # geometry_msgs/PoseStamped (RViz's goal tool)
    path_topic: str = "/plan"  # nav_msgs/Path: a route whose carrot the planner follows
    cmd_vel_topic: str = "/cmd_vel"  # geometry_msgs/Twist, one per camera frame
    costmap_topic: str = "/vrlpap/costmap"  # nav_msgs/OccupancyGrid, odometry frame
    arc_topic: str = "/vrlpap/arc"  # nav_msgs/Path, the chosen arc in the odometry frame
    diagnostics_topic: str = "/diagnostics"  # diagnostic_msgs/DiagnosticArray
    odom_frame: str = "odom"  # Odometry header frame; goals and routes in it or in base_frame
    base_frame: str = "base_link"  # Odometry child frame
    camera_frame: str = ""  # Image header frame; "" = any
    scan_frame: str = ""  # LaserScan header frame; "" = any
    image_timeout_s: float = 0.5  # no frame for this long: zero velocity
    odom_timeout_s: float = 0.5  # odometry older than this at a tick: zero velocity
    scan_timeout_s: float = 0.5  # scan older than this at a tick: zero velocity
    max_stamp_skew_s: float = 0.2  # frame stamp vs odometry stamp; farther apart: the frame is dropped
    camera_info_wait_s: float = 2.0  # at start, wait this long for a camera_info (its intrinsics); 0 = don't
    watchdog_hz: float = 20.0  # how often staleness is checked between frames
    diagnostics_hz: float = 1.0  # diagnostics messages per second
    carrot_lookahead_m: float = 6.0  # route following: goal this far along the route past the closest point
    costmap_max_cost: float = 0.0  # learned cost shown as 100 in the OccupancyGrid; 0 = each map's largest
    costmap_every: int = 1  # publish the cost map every N ticks (it is the largest message)
    aspect_tolerance: float = convert.ASPECT_TOLERANCE  # images of another aspect ratio are refused
    image_reliable: bool = False  # camera subscriptions RELIABLE (only matches reliable publishers); else best effort

    @classmethod
    def describe(cls) -> dict[str, str]:
        """Parameter name -> its comment above, for `ros2 param describe` and docs."""
        import inspect

        try:
            lines = inspect.getsource(cls).splitlines()
        except OSError:  # no source (a frozen install): parameters without descriptions
            return {}
        out = {}
        for line in lines:
            name, _, rest = line.strip().partition(":")
            if "#" in rest and name in {f.name for f in dataclasses.fields(cls)}:
                out[name] = rest.split("#", 1)[1].strip()
        return out


# --------------------------------------------------------------------------- the input gate


class InputGate:
    """What a tick may use: the newest odometry, scan, goal and route, with their receive times.

    Drops (and counts, by reason) messages in the wrong frame and frames whose stamp is too far
    from the odometry's; says which inputs are stale. Times are seconds on the node's clock.
    """

    def __init__(self, settings: NodeSettings, spec):
        self.settings = settings
        self.lidar = spec  # the planner's LidarSpec
        self.counts: Counter[str] = Counter()
        self.odom_pose: np.ndarray | None = None
        self.odom_stamp_s = -np.inf
        self.odom_received_s = -np.inf
        self.scan: np.ndarray | None = None
        self.scan_received_s = -np.inf
        self.image_received_s = -np.inf
        self.goal: np.ndarray | None = None
        self.route: np.ndarray | None = None
        self.pending = None  # (handler, msg): a base-frame goal or route that came before any odometry
        self.last_reason = ""

    def reject(self, reason: str, detail: str) -> None:
        self.counts[reason] += 1
        self.last_reason = f"{reason}: {detail}"

    def on_odometry(self, msg, now_s: float) -> bool:
        s = self.settings
        if msg.header.frame_id != s.odom_frame or msg.child_frame_id != s.base_frame:
            self.reject("odom_frame", f"odometry {msg.header.frame_id!r} -> {msg.child_frame_id!r}, expected "
                                      f"{s.odom_frame!r} -> {s.base_frame!r}")
            return False
        try:
            self.odom_pose = convert.odometry_pose(msg)
        except convert.RejectedMessageError as e:
            self.reject(e.reason, str(e))
            return False
        self.odom_stamp_s = convert.stamp_seconds(msg.header.stamp)
        self.odom_received_s = now_s
        if self.pending is not None:  # the first pose: the base-frame goal that waited for it
            (handler, goal_msg), self.pending = self.pending, None
            handler(goal_msg)
        return True

    def on_scan(self, msg, now_s: float) -> bool:
        if self.settings.scan_frame and msg.header.frame_id != self.settings.scan_frame:
            self.reject("scan_frame", f"scan in {msg.header.frame_id!r}, expected {self.settings.scan_frame!r}")
            return False
        try:
            self.scan = convert.laser_scan_ranges(msg, self.lidar)
        except convert.RejectedMessageError as e:
            self.reject(e.reason, str(e))
            return False
        self.scan_received_s = now_s
        return True

    def on_goal(self, msg) -> bool:
        if self._defer_until_odometry(self.on_goal, msg):
            return True
        try:
            self.goal = convert.goal_xy(msg, self.settings.odom_frame, self.settings.base_frame, self._pose())
        except convert.RejectedMessageError as e:
            self.reject(e.reason, str(e))
            return False
        self.route = None
        return True

    def on_path(self, msg) -> bool:
        if len(msg.poses) == 0:  # an empty route cancels it (and the goal): stop
            self.route, self.goal, self.pending = None, None, None
            return True
        if self._defer_until_odometry(self.on_path, msg):
            return True
        try:
            self.route = convert.path_xy(msg, self.settings.odom_frame, self.settings.base_frame, self._pose())
        except convert.RejectedMessageError as e:
            self.reject(e.reason, str(e))
            return False
        self.goal = None
        return True

    def _defer_until_odometry(self, handler, msg) -> bool:
        """A base-frame goal or route before any odometry is kept (the newest one) and put into
        the odometry frame with the first pose; any other goal or route replaces it."""
        waits = msg.header.frame_id == self.settings.base_frame and self.odom_pose is None
        self.pending = (handler, msg) if waits else None
        return waits

    def _pose(self) -> np.ndarray:
        return np.zeros(3) if self.odom_pose is None else self.odom_pose

    def check_frame(self, msg) -> bool:
        """Whether a camera frame may be planned on: its frame id and its stamp against odometry's."""
        s = self.settings
        if s.camera_frame and msg.header.frame_id != s.camera_frame:
            self.reject("camera_frame", f"image in {msg.header.frame_id!r}, expected {s.camera_frame!r}")
            return False
        skew = abs(convert.stamp_seconds(msg.header.stamp) - self.odom_stamp_s)
        if self.odom_pose is not None and skew > s.max_stamp_skew_s:
            self.reject("stamp_skew", f"frame and odometry stamps {skew:.3f} s apart (max_stamp_skew_s "
                                      f"{s.max_stamp_skew_s})")
            return False
        return True

    def frame_used(self, now_s: float) -> None:
        """A frame passed the checks and decoded. Only such frames keep the camera fresh: a
        stream of dropped frames stops the robot like a silent camera."""
        self.image_received_s = now_s

    def stale(self, now_s: float) -> list[str]:
        """Inputs that are missing or older than their timeout (camera, odometry, scan)."""
        s = self.settings
        out = []
        if now_s - self.image_received_s > s.image_timeout_s:
            out.append("camera")
        if now_s - self.odom_received_s > s.odom_timeout_s:
            out.append("odometry")
        if s.scan_topic and now_s - self.scan_received_s > s.scan_timeout_s:
            out.append("scan")
        return out

    def target(self) -> np.ndarray | None:
        """The odometry-frame point to plan to: the route's carrot, the goal, or None."""
        if self.route is not None and self.odom_pose is not None:
            return convert.carrot(self.route, self.odom_pose[:2], self.settings.carrot_lookahead_m)
        return self.goal


# --------------------------------------------------------------------------- the planner loop


class PlannerLoop:
    """The README's control loop: `load_run`, `make_planner`, one `jax.jit(planner.step)`.

    `traces` counts how often the step was traced and `compiles` how many executables jit holds
    (both 1 after `warm_up`, and so they must stay). The state lives on the device (committed)
    and every tick passes NumPy arrays, so warm-up and ticks hit the same executable.
    """

    def __init__(self, config, calibration: Calibration, run_dir):
        from vrlpap_jax.inference import load_run
        from vrlpap_jax.planner import make_planner

        self.config = config
        self.calibration = calibration
        self.camera = calibration.camera()
        self.run = load_run(run_dir)
        tiles = dataclasses.replace(config.tiles, patch=self.run.patch)
        self.planner = make_planner(config.planner, self.camera, self.run.cost, tiles)
        self.traces = 0

        def counted_step(params, state, image, odometry, scan, goal):
            self.traces += 1  # runs only while tracing
            return self.planner.step(params, state, image, odometry, scan, goal)

        self.step = jax.jit(counted_step)
        self.device = jax.devices()[0]
        self.state = jax.device_put(self.planner.init(), self.device)
        self.ticks = 0
        self.tick_ms: list[float] = []

    @property
    def image_size(self) -> tuple[int, int]:
        return self.camera.width, self.camera.height

    @property
    def patches_per_tick(self) -> int:
        visible = self.planner.visible_tiles
        return len(self.planner.tiles.centres()) if visible is None else len(visible)

    @property
    def compiles(self) -> int:
        """Executables jit holds for the step (-1 where this JAX cannot tell)."""
        size = getattr(self.step, "_cache_size", None)
        return int(size()) if size else -1

    def warm_up(self) -> float:
        """Compiles the step on a blank frame, twice as a tick would call it (from the initial
        state, then from a returned one); the state is not kept. Returns the seconds it took."""
        start = time.perf_counter()
        blank = np.zeros((self.camera.height, self.camera.width, 3), np.uint8)
        scan = np.full((self.config.planner.lidar.num_beams,), np.inf, np.float32)
        state = self.state
        for _ in range(2):
            state, command = self.step(self.run.params, state, blank, np.zeros(3, np.float32), scan,
                                       np.ones(2, np.float32))
        jax.block_until_ready(command)
        return time.perf_counter() - start

    def tick(self, image: np.ndarray, odom_pose: np.ndarray, scan: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """One control tick; returns (v, omega) (2,) float."""
        start = time.perf_counter()
        self.state, command = self.step(self.run.params, self.state, np.asarray(image, np.uint8),
                                        np.asarray(odom_pose, np.float32), np.asarray(scan, np.float32),
                                        np.asarray(goal, np.float32))
        command = np.asarray(command, np.float64)
        self.tick_ms.append(1e3 * (time.perf_counter() - start))
        del self.tick_ms[:-100]
        self.ticks += 1
        return command

    def chosen_arc(self, num: int = 20) -> np.ndarray | None:
        """(num, 3) odometry-frame poses along the arc of the last command; None when stopped."""
        scores = jax.device_get(self.state.scores)
        k = int(scores.chosen)
        if k < 0:
            return None
        return convert.arc_poses(float(scores.curvature[k]), float(scores.free_length[k]),
                                 np.asarray(self.state.pose, np.float64), num)

    def costmap(self, max_cost: float | None) -> convert.OccupancyFields:
        cm = jax.device_get(self.state.costmap)
        return convert.occupancy_grid(cm.costs, cm.seen, cm.origin, self.config.planner.costmap_resolution_m, max_cost)


def planner_calibration(config, calibration_file) -> Calibration:
    """The planner's camera: the calibration file (or the config's camera) at the config's image scale."""
    from vrlpap_jax.calibration import calibration_from_config

    camera = config.camera if calibration_file is None else dataclasses.replace(config.camera,
                                                                                calibration=str(calibration_file))
    return calibration_from_config(camera)


def diagnostics_values(loop: PlannerLoop, gate: InputGate, stale: list[str], stopped_because: str) -> dict:
    ms = np.asarray(loop.tick_ms) if loop.tick_ms else np.zeros(1)
    return {
        "ticks": loop.ticks, "traces": loop.traces, "compiles": loop.compiles, "tick_ms_last": round(float(ms[-1]), 2),
        "tick_ms_median": round(float(np.median(ms)), 2), "tick_ms_max": round(float(ms.max()), 2),
        "patches_scored_per_tick": loop.patches_per_tick, "patches_scored": loop.patches_per_tick * loop.ticks,
        "stale_inputs": ",".join(stale), "stopped_because": stopped_because,
        "has_goal": gate.target() is not None, **{f"dropped_{k}": v for k, v in sorted(gate.counts.items())},
        "last_drop": gate.last_reason,
    }


# --------------------------------------------------------------------------- the rclpy node


def run_node(config, run_dir, calibration_file=None, ros_args: list[str] | None = None) -> int:
    """Runs the node until Ctrl-C or SIGTERM, then sends zero velocity and shuts down."""
    import signal

    try:
        import rclpy
        from rclpy.duration import Duration
        from rclpy.signals import SignalHandlerOptions
    except ImportError as e:
        raise VrlpapError(f"`vrlpap ros2` needs rclpy ({e}); install it with pip install -e '.[ros]' "
                          "(docs/ros2.md)") from e

    stop_requested = threading.Event()
    node = None

    # Our own handlers, not rclpy's: rclpy's would shut the context down before the zero command
    # goes out. Once the node spins they only set a flag: an exception raised inside rclpy's
    # message conversion comes out as a RuntimeError, not as the interrupt.
    def interrupt(signum, frame):
        if node is None:
            raise KeyboardInterrupt  # still waiting for camera_info or compiling: nothing to stop
        stop_requested.set()

    rclpy.init(args=["vrlpap_ros2", "--ros-args", *(ros_args or [])], signal_handler_options=SignalHandlerOptions.NO)
    previous = {sig: signal.signal(sig, interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        node = make_node(config, run_dir, calibration_file)
        while not stop_requested.is_set():
            rclpy.spin_once(node, timeout_sec=SPIN_POLL_S)
    except KeyboardInterrupt:
        pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if node is not None:
            try:
                node.stop("shutdown", always=True)
                # Destroying the publisher right after publishing can lose the message: wait (at most
                # 1 s) until every subscriber has acknowledged the zero command.
                node.cmd_pub.wait_for_all_acked(Duration(seconds=1.0))
            except Exception as e:  # a broken context must not hide why the node ended
                print(f"vrlpap ros2: could not send the zero command on shutdown: {e}", file=sys.stderr)
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


# The rclpy Node subclass is defined in here so that rclpy is imported only when a node runs;
# its callbacks are short methods, counted here as one function.
def make_node(config, run_dir, calibration_file=None):  # noqa: C901
    """The rclpy node (rclpy.init must have run). Blocks while it waits for camera_info and
    compiles the planner; subscribes to the camera only once that is done."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import PoseStamped, Twist
    from nav_msgs.msg import OccupancyGrid, Odometry, Path
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image, LaserScan

    class PlannerNode(Node):
        def __init__(self):
            super().__init__("vrlpap_planner")
            self.settings = self._declare_settings()
            s = self.settings
            log = self.get_logger()
            self.calibration = planner_calibration(config, calibration_file)
            self.info_calibration = self._wait_for_camera_info() if s.camera_info_topic else None
            calibration = self.info_calibration or self.calibration
            self.loop = PlannerLoop(config, calibration, run_dir)
            log.info(f"planner: run {run_dir} (step {self.loop.run.step}), camera {calibration.name} "
                     f"{calibration.width}x{calibration.height}, {self.loop.patches_per_tick} patches per frame; "
                     "compiling")
            log.info(f"compiled in {self.loop.warm_up():.1f} s")
            self.gate = InputGate(s, config.planner.lidar)
            self.checked_info: tuple = ()
            self.last_sent = np.zeros(2)
            self.stopped_because = "no goal"
            self.cmd_pub = self.create_publisher(Twist, s.cmd_vel_topic, 10)
            latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
            self.costmap_pub = self.create_publisher(OccupancyGrid, s.costmap_topic, latched)
            self.arc_pub = self.create_publisher(Path, s.arc_topic, 10)
            self.diag_pub = self.create_publisher(DiagnosticArray, s.diagnostics_topic, 10)
            self.create_subscription(Odometry, s.odom_topic, self.on_odometry, 20)
            if s.scan_topic:
                self.create_subscription(LaserScan, s.scan_topic, self.on_scan, qos_profile_sensor_data)
            self.create_subscription(PoseStamped, s.goal_topic, self.on_goal, 10)
            self.create_subscription(Path, s.path_topic, self.on_path, 10)
            if s.camera_info_topic:
                self.create_subscription(CameraInfo, s.camera_info_topic, self.on_camera_info, 1)
            # Subscribed last: no frame reaches the planner before it is compiled. Depth 1: a frame
            # that waited behind a slow tick is replaced by the newer one, not planned on late.
            reliability = ReliabilityPolicy.RELIABLE if s.image_reliable else ReliabilityPolicy.BEST_EFFORT
            newest = QoSProfile(depth=1, reliability=reliability, durability=DurabilityPolicy.VOLATILE)
            self.create_subscription(Image, s.image_topic, lambda m: self.on_frame(m, convert.image_rgb), newest)
            if s.compressed_topic:
                self.create_subscription(CompressedImage, s.compressed_topic,
                                         lambda m: self.on_frame(m, convert.compressed_image_rgb), newest)
            self.create_timer(1.0 / s.watchdog_hz, self.watchdog)
            self.create_timer(1.0 / s.diagnostics_hz, self.publish_diagnostics)
            log.info(f"ready: frames on {s.image_topic} / {s.compressed_topic} -> {s.cmd_vel_topic}")

        def _declare_settings(self) -> NodeSettings:
            from rcl_interfaces.msg import ParameterDescriptor

            docs = NodeSettings.describe()
            values = {}
            for f in dataclasses.fields(NodeSettings):
                default = getattr(NodeSettings, f.name)
                p = self.declare_parameter(f.name, default, ParameterDescriptor(description=docs.get(f.name, "")))
                values[f.name] = type(default)(p.value)
            s = NodeSettings(**values)
            for name in ("image_timeout_s", "odom_timeout_s", "scan_timeout_s", "watchdog_hz", "diagnostics_hz"):
                if not getattr(s, name) > 0:
                    raise VrlpapError(f"ROS parameter {name}: expected > 0, got {getattr(s, name)}")
            if s.costmap_every < 1:
                raise VrlpapError(f"ROS parameter costmap_every: expected an integer >= 1, got {s.costmap_every}")
            return s

        def now_s(self) -> float:
            return self.get_clock().now().nanoseconds * 1e-9

        def _wait_for_camera_info(self) -> Calibration | None:
            import rclpy

            got: list = []
            sub = self.create_subscription(CameraInfo, self.settings.camera_info_topic, got.append, 1)
            deadline = time.monotonic() + self.settings.camera_info_wait_s
            while not got and time.monotonic() < deadline:
                rclpy.spin_once(self, timeout_sec=0.05)
            self.destroy_subscription(sub)
            if not got:
                self.get_logger().info(f"no camera_info on {self.settings.camera_info_topic} within "
                                       f"{self.settings.camera_info_wait_s} s: intrinsics of {self.calibration.name}")
                return None
            try:
                cal = convert.calibration_from_info(got[0], self.calibration, self.calibration.width,
                                                    self.calibration.height)
            except convert.RejectedMessageError as e:
                self.get_logger().warning(f"camera_info not used ({e}): intrinsics of {self.calibration.name}")
                return None
            self.get_logger().info(f"intrinsics from {self.settings.camera_info_topic}")
            return cal

        # ---- inputs

        def on_odometry(self, msg):
            waited = self.gate.pending is not None
            if self._warn_unless(self.gate.on_odometry(msg, self.now_s())) and waited:
                self._log_target()

        def on_scan(self, msg):
            self._warn_unless(self.gate.on_scan(msg, self.now_s()))

        def on_goal(self, msg):
            if self._warn_unless(self.gate.on_goal(msg)):
                self._log_target()

        def on_path(self, msg):
            if self._warn_unless(self.gate.on_path(msg)):
                self._log_target()

        def _log_target(self):
            g = self.gate
            if g.pending is not None:
                self.get_logger().info(f"{self.settings.base_frame} goal waits for the first odometry")
            elif g.goal is not None:
                self.get_logger().info(f"goal {g.goal.round(2).tolist()} ({self.settings.odom_frame})")
            elif g.route is not None:
                self.get_logger().info(f"route of {len(g.route)} poses")

        def on_camera_info(self, msg):
            """Later camera_info messages are only compared: the planner was compiled for one camera."""
            k = tuple(np.asarray(msg.k, float).ravel())
            if k == self.checked_info:
                return
            self.checked_info = k
            used = self.loop.calibration
            scale = used.width / max(int(msg.width), 1)
            K = np.asarray(k).reshape(3, 3) * np.array([[scale], [scale], [1.0]])
            K[:2, 2] += 0.5 * scale - 0.5  # pixel centres move as u' = s (u + 0.5) - 0.5
            if not np.allclose(K, used.K, rtol=1e-3, atol=1e-3 * used.width):
                self.gate.reject("camera_info_changed", "camera_info intrinsics differ from the ones planned with; "
                                                        "restart the node to use them")
                self._warn_unless(False)

        def _warn_unless(self, ok: bool) -> bool:
            if not ok:
                self.get_logger().warning(f"dropped: {self.gate.last_reason} (counts: {dict(self.gate.counts)})",
                                          throttle_duration_sec=5.0)
            return ok

        # ---- the tick

        def on_frame(self, msg, decode):
            now = self.now_s()
            if not self._warn_unless(self.gate.check_frame(msg)):
                return
            try:
                w, h = self.loop.image_size
                image = convert.fit_to_camera(decode(msg), w, h, self.settings.aspect_tolerance)
            except convert.RejectedMessageError as e:
                self.gate.reject(e.reason, str(e))
                self._warn_unless(False)
                return
            self.gate.frame_used(now)
            stale = self.gate.stale(now)
            target = self.gate.target()
            if stale or target is None:
                self.stop("stale: " + ",".join(stale) if stale else "no goal")
                return
            scan = self.gate.scan if self.gate.scan is not None else np.full(
                config.planner.lidar.num_beams, np.inf, np.float32)
            command = self.loop.tick(image, self.gate.odom_pose, scan, target)
            self.send(command)
            self.stopped_because = "" if np.any(command != 0) else "at the goal or no free arc"
            self.publish_arc(msg.header.stamp)
            if self.loop.ticks % self.settings.costmap_every == 0:
                self.publish_costmap(msg.header.stamp)

        def watchdog(self):
            stale = self.gate.stale(self.now_s())
            if "camera" in stale:
                self.stop("stale: " + ",".join(stale))

        def stop(self, why: str, always: bool = False):
            """Zero velocity, sent once per stop (not repeated while stopped, unless always)."""
            self.stopped_because = why
            if always or np.any(self.last_sent != 0):
                self.send(np.zeros(2))
                self.get_logger().warning(f"stopping: {why}")

        def send(self, command):
            t = Twist()
            fields = convert.twist_fields(command[0], command[1])
            (t.linear.x, t.linear.y, t.linear.z), (t.angular.x, t.angular.y, t.angular.z) = (fields["linear"],
                                                                                         fields["angular"])
            self.cmd_pub.publish(t)
            self.last_sent = np.asarray(command, np.float64)

        # ---- outputs

        def publish_arc(self, stamp):
            path = Path()
            path.header.stamp, path.header.frame_id = stamp, self.settings.odom_frame
            poses = self.loop.chosen_arc()
            for x, y, theta in ([] if poses is None else poses):
                p = PoseStamped()
                p.header = path.header
                p.pose.position.x, p.pose.position.y = float(x), float(y)
                _, _, p.pose.orientation.z, p.pose.orientation.w = convert.yaw_quaternion(theta)
                path.poses.append(p)
            self.arc_pub.publish(path)

        def publish_costmap(self, stamp):
            f = self.loop.costmap(self.settings.costmap_max_cost or None)
            grid = OccupancyGrid()
            grid.header.stamp, grid.header.frame_id = stamp, self.settings.odom_frame
            grid.info.map_load_time = stamp
            grid.info.resolution = f.resolution_m
            grid.info.width, grid.info.height = f.width, f.height
            grid.info.origin.position.x, grid.info.origin.position.y = f.origin_xy
            grid.info.origin.orientation.w = 1.0
            grid.data = f.data.tolist()
            self.costmap_pub.publish(grid)

        def publish_diagnostics(self):
            values = diagnostics_values(self.loop, self.gate, self.gate.stale(self.now_s()), self.stopped_because)
            status = DiagnosticStatus(name="vrlpap: planner", hardware_id="vrlpap")
            status.level = DiagnosticStatus.WARN if values["stale_inputs"] else DiagnosticStatus.OK
            status.message = values["stopped_because"] or "driving"
            status.values = [KeyValue(key=k, value=json.dumps(v) if not isinstance(v, str) else v)
                             for k, v in values.items()]
            array = DiagnosticArray()
            array.header.stamp = self.get_clock().now().to_msg()
            array.status = [status]
            self.diag_pub.publish(array)

    return PlannerNode()
