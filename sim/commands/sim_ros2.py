"""`vrlpap sim-ros2`: the simulated Jackal as a ROS 2 robot, for the planner node closed loop.

    vrlpap sim-ros2 --world campus [--start X Y THETA] [--config tiny] [--ros-args -p camera_enabled:=false]

Every control period (1 / sim.camera_hz of simulated time, paced by the wall clock) the bridge
holds the newest /cmd_vel for one `env.advance` (MJX physics and odometry), then `env.sense`s
the camera frame and the lidar scan, and publishes what a Jackal would:

    /camera/image_raw (sensor_msgs/Image rgb8, frame camera_optical), /camera/camera_info,
    /odom (nav_msgs/Odometry odom -> base_link: the drifting odometry pose, the true velocity),
    /scan (sensor_msgs/LaserScan, frame base_link, the config's planner.lidar beams),
    /sim/true_pose (geometry_msgs/PoseStamped, frame world: ground truth for tests).

All stamps of one period are the same wall-clock time. A /cmd_vel older than cmd_vel_timeout_s
counts as zero (as the Jackal's base controller does). The ROS parameter camera_enabled
(settable while running: `ros2 param set /vrlpap_sim camera_enabled false`) stops the camera
stream, as an unplugged camera would, while odometry and lidar go on.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from sim.commands import WORLD_CHOICES, add_experiment_arguments, experiment_config_from_args
from vrlpap_jax.errors import VrlpapError

OPEN_GROUND_GRID_M = 0.5  # spacing of the candidate starts searched for the most open one
SPIN_POLL_S = 0.1  # how soon the bridge notices Ctrl-C or SIGTERM when no timer is due


def register_sim_ros2(sub) -> None:
    p = sub.add_parser(
        "sim-ros2", help="the simulated Jackal as a ROS 2 robot (camera, odometry, lidar out; /cmd_vel in)",
        description="Publishes the MJX Jackal's camera frames, camera_info, odometry and lidar scans and drives it "
                    "from /cmd_vel, in real time (docs/ros2.md). Needs the [ros] extra.")
    p.add_argument("--world", help=f"world kind: {', '.join(WORLD_CHOICES)} (default: the config's sim.world)")
    p.add_argument("--start", type=float, nargs=3, metavar=("X", "Y", "THETA_DEG"),
                   help="start pose in world metres and degrees (default: the point farthest from any obstacle, "
                        "facing +x)")
    p.add_argument("--seed", type=int, help="world seed and sensor noise (default: the config's seed)")
    add_experiment_arguments(p)
    p.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                   help="everything after this goes to ROS (remappings -r, parameters -p)")
    p.set_defaults(run=run_sim_ros2)


def most_open_start(world) -> np.ndarray:
    """(3,) world pose: the grid point farthest from every obstacle (inside the world), facing +x."""
    import jax.numpy as jnp

    from sim.world.worlds import obstacle_distance, world_bounds

    x0, y0, x1, y1 = world_bounds(world)
    margin = 2.0  # keep the start off the world's edge
    xs = np.arange(x0 + margin, x1 - margin, OPEN_GROUND_GRID_M)
    ys = np.arange(y0 + margin, y1 - margin, OPEN_GROUND_GRID_M)
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2).astype(np.float32)
    # Room to drive ahead: the clearance of the point and of the points 2 and 4 m ahead of it.
    ahead = [np.asarray(obstacle_distance(world, jnp.asarray(grid + [d, 0.0]))) for d in (0.0, 2.0, 4.0)]
    clearance = np.minimum.reduce(ahead)
    best = grid[int(np.argmax(clearance))]
    return np.array([best[0], best[1], 0.0], np.float32)


def camera_info_fields(calibration) -> dict:
    """sensor_msgs/CameraInfo fields of a calibration (plumb_bob, unrectified)."""
    K = np.asarray(calibration.K, float)
    return {"width": int(calibration.width), "height": int(calibration.height), "distortion_model": "plumb_bob",
            "d": [float(v) for v in calibration.dist], "k": K.ravel().tolist(), "r": np.eye(3).ravel().tolist(),
            "p": np.concatenate([K, np.zeros((3, 1))], 1).ravel().tolist()}


def run_sim_ros2(args: argparse.Namespace) -> int:
    import jax

    from sim.demos.generate import world_options
    from sim.eval.episode import closed_loop_config
    from sim.world import env
    from sim.world.worlds import make_world
    from vrlpap_jax.calibration import calibration_from_config

    try:
        import rclpy
        from rclpy.signals import SignalHandlerOptions
    except ImportError as e:
        raise VrlpapError(f"`vrlpap sim-ros2` needs rclpy ({e}); pip install -e '.[ros]' (docs/ros2.md)") from e

    config = closed_loop_config(experiment_config_from_args(args))
    seed = config.seed if args.seed is None else args.seed
    sim_config = dataclasses.replace(config.sim, world=args.world or config.sim.world)
    world = make_world(sim_config.world, seed, **world_options(sim_config))
    start = (most_open_start(world) if args.start is None else
             np.array([args.start[0], args.start[1], np.deg2rad(args.start[2])], np.float32))
    calibration = calibration_from_config(config.camera)
    sim = env.make_sim(sim_config, calibration)
    # One compile each: reset (physics forward), advance (physics), sense (camera and lidar).
    reset_state = jax.jit(lambda pose, key: env.reset_state(sim, world, pose, key))
    advance = jax.jit(lambda state, command: env.advance(sim, world, state, command))
    sense = jax.jit(lambda state: env.sense(sim, world, state))

    import signal
    import threading

    stop_requested = threading.Event()
    node = None

    # As the planner node does (vrlpap_jax/ros2/node.py): once the bridge spins, a signal only sets
    # a flag the spin loop checks, so no interrupt is raised inside a timer callback or rclpy's C code.
    def interrupt(signum, frame):
        if node is None:
            raise KeyboardInterrupt  # still compiling: nothing to stop
        stop_requested.set()

    rclpy.init(args=["vrlpap_sim_ros2", "--ros-args", *args.ros_args], signal_handler_options=SignalHandlerOptions.NO)
    previous = {sig: signal.signal(sig, interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        state = reset_state(jax.numpy.asarray(start), jax.random.key(seed))
        print(f"vrlpap sim-ros2: {world.name} (seed {seed}), start {start[0]:.2f} {start[1]:.2f} "
              f"{np.rad2deg(start[2]):.0f} deg; compiling", flush=True)
        state, obs = sense(state)
        jax.block_until_ready(advance(state, jax.numpy.zeros(2)).odom_pose)  # compile before the first period
        node = make_bridge_node(sim, calibration, config, advance, sense, state, obs)
        print("vrlpap sim-ros2: running", flush=True)
        while not stop_requested.is_set():
            rclpy.spin_once(node, timeout_sec=SPIN_POLL_S)
    except KeyboardInterrupt:
        pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def make_bridge_node(sim, calibration, config, advance, sense, state, obs):
    """The rclpy node that steps the simulation on a wall-clock timer (rclpy.init must have run)."""
    import jax.numpy as jnp
    from geometry_msgs.msg import PoseStamped, Twist
    from nav_msgs.msg import Odometry
    from rcl_interfaces.msg import SetParametersResult
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image, LaserScan

    from vrlpap_jax.ros2.convert import yaw_quaternion

    lidar = config.planner.lidar
    info_fields = camera_info_fields(calibration)

    class SimBridge(Node):
        def __init__(self):
            super().__init__("vrlpap_sim")
            self.camera_enabled = self.declare_parameter("camera_enabled", True).value
            self.cmd_timeout_s = self.declare_parameter("cmd_vel_timeout_s", 0.5).value
            self.add_on_set_parameters_callback(self.on_parameters)
            self.state, self.obs = state, obs
            self.command = np.zeros(2, np.float32)
            self.command_time = None
            self.image_pub = self.create_publisher(Image, "/camera/image_raw", qos_profile_sensor_data)
            self.info_pub = self.create_publisher(CameraInfo, "/camera/camera_info", 10)
            self.odom_pub = self.create_publisher(Odometry, "/odom", 20)
            self.scan_pub = self.create_publisher(LaserScan, "/scan", qos_profile_sensor_data)
            self.truth_pub = self.create_publisher(PoseStamped, "/sim/true_pose", 10)
            self.create_subscription(Twist, "/cmd_vel", self.on_cmd_vel, 10)
            self.create_timer(sim.control_dt_s, self.period)

        def on_parameters(self, params):
            for p in params:
                if p.name == "camera_enabled":
                    self.camera_enabled = bool(p.value)
                    self.get_logger().info(f"camera {'on' if self.camera_enabled else 'off'}")
                elif p.name == "cmd_vel_timeout_s":
                    self.cmd_timeout_s = float(p.value)
            return SetParametersResult(successful=True)

        def on_cmd_vel(self, msg):
            self.command = np.array([msg.linear.x, msg.angular.z], np.float32)
            self.command_time = self.get_clock().now()

        def period(self):
            now = self.get_clock().now()
            fresh = (self.command_time is not None
                     and (now - self.command_time).nanoseconds * 1e-9 <= self.cmd_timeout_s)
            command = self.command if fresh else np.zeros(2, np.float32)
            self.state, self.obs = sense(advance(self.state, jnp.asarray(command)))
            self.publish(now.to_msg())

        def publish(self, stamp):
            o = jax_to_numpy(self.obs)
            odom = Odometry()
            odom.header.stamp, odom.header.frame_id, odom.child_frame_id = stamp, "odom", "base_link"
            x, y, theta = (float(v) for v in o["odom_pose"])
            odom.pose.pose.position.x, odom.pose.pose.position.y = x, y
            _, _, odom.pose.pose.orientation.z, odom.pose.pose.orientation.w = yaw_quaternion(theta)
            odom.twist.twist.linear.x, odom.twist.twist.angular.z = (float(v) for v in o["velocity"])
            self.odom_pub.publish(odom)
            scan = LaserScan()
            scan.header.stamp, scan.header.frame_id = stamp, "base_link"
            scan.angle_min, scan.angle_max = float(lidar.angle_min_rad), float(lidar.angle_max_rad)
            scan.angle_increment = float((lidar.angle_max_rad - lidar.angle_min_rad) / max(lidar.num_beams - 1, 1))
            scan.scan_time = float(sim.control_dt_s)
            scan.range_min, scan.range_max = 0.05, float(lidar.range_max_m)
            scan.ranges = o["scan"].astype(np.float32).tolist()
            self.scan_pub.publish(scan)
            truth = PoseStamped()
            truth.header.stamp, truth.header.frame_id = stamp, "world"
            tx, ty, tt = (float(v) for v in o["true_pose"])
            truth.pose.position.x, truth.pose.position.y = tx, ty
            _, _, truth.pose.orientation.z, truth.pose.orientation.w = yaw_quaternion(tt)
            self.truth_pub.publish(truth)
            # The frame last: odometry and scan of its period are there when the planner gets it.
            if self.camera_enabled:
                img = Image()
                img.header.stamp, img.header.frame_id = stamp, "camera_optical"
                img.height, img.width = o["frame"].shape[:2]
                img.encoding, img.is_bigendian, img.step = "rgb8", 0, 3 * img.width
                img.data = o["frame"].tobytes()
                self.image_pub.publish(img)
                info = CameraInfo(**info_fields)
                info.header = img.header
                self.info_pub.publish(info)

    return SimBridge()


def jax_to_numpy(obs) -> dict:
    """The observation's fields the bridge publishes, on the host."""
    import jax

    fields = ("frame", "odom_pose", "velocity", "scan", "true_pose")
    return dict(zip(fields, jax.device_get([getattr(obs, f) for f in fields]), strict=True))
