"""ROS 2 latency: camera message published -> Twist received, through `vrlpap ros2` in its own process.

    python -m bench.bench_ros2 [--configs default full] [--ticks 100] [--run CONFIG=RUN ...] [--out bench/out/ros2.json]

Needs the [ros] extra. For each config the node runs with a run of that config's architecture
(a few training steps unless --run gives one: latency does not depend on the weights). This
process is the robot: per tick it publishes odometry and a scan, then a camera frame (rgb8 at the
planner's size, and a 1280x720 JPEG that the node decodes and scales), and waits for the Twist
before the next tick (ping-pong at <= 10 Hz, so the latencies do not queue). The goal stays 5 m
ahead of a robot that does not move: every tick plans a full step. Traffic stays on this machine
(ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, a random domain).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import report
from vrlpap_jax.testing import private_ros_env, quick_run

PERIOD_S = 0.1  # the camera rate of the configs (10 Hz)
READY_TIMEOUT_S = 600.0


def frames(config, count: int = 8) -> dict[str, list]:
    """Camera frames of a textured ground, rendered through the config's camera: raw RGB at the
    planner's size and JPEG bytes at 1280x720 (what a Jackal's camera sends compressed)."""
    import cv2
    import jax.numpy as jnp

    from vrlpap_jax.calibration import calibration_from_config
    from vrlpap_jax.camera import jackal_calibration
    from vrlpap_jax.synthetic import render_ground, sample_texture_image

    texture = jnp.asarray(sample_texture_image())
    out = {"rgb8": [], "jpeg": []}
    for name, cal in (("rgb8", calibration_from_config(config.camera)), ("jpeg", jackal_calibration())):
        camera = cal.camera()
        for k in range(count):
            img = np.asarray(render_ground(camera, texture, jnp.array([-1.0 - 0.1 * k, -5.0]), 0.01, jnp.zeros(3)))
            if name == "jpeg":
                img = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])[1]
            out[name].append(img)
    return out


# One measurement session in order: start the node, wait for it, ping-pong frames, collect, stop.
def measure(config_name: str, run_dir: Path, ticks: int, logs: Path, transports=("rgb8", "jpeg"),  # noqa: C901, PLR0915
            reliable: bool = False) -> list[dict]:
    env = private_ros_env()
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")})
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped, Twist
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import CompressedImage, Image, LaserScan

    from vrlpap_jax.config import load_config

    config = load_config(config_name)
    images = frames(config)
    log = open(logs / f"node_{config_name}.log", "w")  # noqa: SIM115 (closed in finally)
    node_proc = subprocess.Popen([sys.executable, "-m", "vrlpap_jax.cli", "ros2", "--run", str(run_dir), "--config",
                                  config_name, "--ros-args", "-p", "camera_info_wait_s:=0.0", "-p",
                                  f"image_reliable:={'true' if reliable else 'false'}"],
                                 env=env, stdout=log, stderr=subprocess.STDOUT)
    rclpy.init()
    node = rclpy.create_node("vrlpap_bench_robot")
    got: list[float] = []
    node.create_subscription(Twist, "/cmd_vel", lambda m: got.append(time.perf_counter()) if m.linear.x > 0 else None,
                             10)
    diagnostics: dict = {}
    node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: diagnostics.update(
        {kv.key: kv.value for kv in m.status[0].values}), 10)
    pubs = {"odom": node.create_publisher(Odometry, "/odom", 10),
            "scan": node.create_publisher(LaserScan, "/scan", qos_profile_sensor_data),
            "goal": node.create_publisher(PoseStamped, "/goal_pose", 10)}
    camera_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE if reliable else
                            ReliabilityPolicy.BEST_EFFORT)
    pubs["rgb8"] = node.create_publisher(Image, "/camera/image_raw", camera_qos)
    pubs["jpeg"] = node.create_publisher(CompressedImage, "/camera/image_raw/compressed", camera_qos)
    lidar = config.planner.lidar
    rows = []
    try:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while pubs["rgb8"].get_subscription_count() == 0:  # the node subscribes once it has compiled
            if node_proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the node did not come up; see {log.name}")
            rclpy.spin_once(node, timeout_sec=0.1)

        def sensors(stamp):
            o = Odometry()
            o.header.stamp, o.header.frame_id, o.child_frame_id = stamp, "odom", "base_link"
            o.pose.pose.orientation.w = 1.0
            pubs["odom"].publish(o)
            s = LaserScan()
            s.header.stamp, s.header.frame_id = stamp, "base_link"
            s.angle_min, s.angle_max = float(lidar.angle_min_rad), float(lidar.angle_max_rad)
            s.angle_increment = float((lidar.angle_max_rad - lidar.angle_min_rad) / (lidar.num_beams - 1))
            s.range_min, s.range_max = 0.05, float(lidar.range_max_m)
            s.ranges = [float("inf")] * lidar.num_beams
            pubs["scan"].publish(s)

        for transport in transports:
            latencies, lost = [], 0
            for k in range(ticks + 5):  # the first 5: the goal arrives, the speed ramps up
                stamp = node.get_clock().now().to_msg()
                sensors(stamp)
                if k == 0:
                    g = PoseStamped()
                    g.header.frame_id, g.pose.position.x, g.pose.orientation.w = "odom", 5.0, 1.0
                    pubs["goal"].publish(g)
                    rclpy.spin_once(node, timeout_sec=0.05)
                frame = images[transport][k % len(images[transport])]
                if transport == "rgb8":
                    m = Image()
                    m.height, m.width = frame.shape[:2]
                    m.encoding, m.step, m.data = "rgb8", 3 * frame.shape[1], frame.tobytes()
                else:
                    m = CompressedImage()
                    m.format, m.data = "jpeg", frame.tobytes()
                m.header.stamp, m.header.frame_id = stamp, "camera_optical"
                got.clear()
                t0 = time.perf_counter()
                pubs[transport].publish(m)
                while not got and time.perf_counter() - t0 < 2.0:
                    rclpy.spin_once(node, timeout_sec=0.005)
                if got and k >= 5:
                    latencies.append(got[0] - t0)
                elif k >= 5:
                    lost += 1
                time.sleep(max(0.0, PERIOD_S - (time.perf_counter() - t0)))
            diagnostics.clear()
            end = time.perf_counter() + 3.0
            while not diagnostics and time.perf_counter() < end:
                rclpy.spin_once(node, timeout_sec=0.05)
            ms = 1e3 * np.asarray(latencies) if latencies else np.full(1, np.nan)
            size = (f"{images[transport][0].shape[1]}x{images[transport][0].shape[0]}" if transport == "rgb8"
                    else "1280x720")
            qos = "reliable" if reliable else "best effort"
            rows.append({"config": config_name, "camera": f"{transport} {size}", "qos": qos, "ticks": len(latencies),
                         "no_twist": lost, "median_ms": round(float(np.median(ms)), 1),
                         "p99_ms": round(float(np.percentile(ms, 99)), 1), "max_ms": round(float(ms.max()), 1),
                         "step_ms_median": diagnostics.get("tick_ms_median"),
                         "drops": {k[len("dropped_"):]: v for k, v in diagnostics.items() if k.startswith("dropped_")},
                         "load_avg_1min": round(os.getloadavg()[0], 2)})
            print(rows[-1], flush=True)
    finally:
        node.destroy_node()
        rclpy.shutdown()
        node_proc.send_signal(2)
        try:
            node_proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            node_proc.kill()
        log.close()
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", nargs="+", default=["default", "full"])
    ap.add_argument("--ticks", type=int, default=100, help="timed frames per config and camera transport")
    ap.add_argument("--run", action="append", default=[], metavar="CONFIG=RUN", help="a trained run to use")
    ap.add_argument("--transports", nargs="+", default=["rgb8", "jpeg"], choices=["rgb8", "jpeg"])
    ap.add_argument("--reliable", action="store_true", help="RELIABLE camera QoS on both sides (default best effort)")
    ap.add_argument("--out", default=None, help="JSON output file")
    ap.add_argument("--logs", type=Path, default=Path("bench/out/ros2_logs"), help="the node's log, per config")
    args = ap.parse_args()
    given = dict(a.split("=", 1) for a in args.run)
    rows = []
    args.logs.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="bench_ros2_") as tmp:
        for name in args.configs:
            run = Path(given[name]) if name in given else quick_run(name, Path(tmp) / f"run_{name}")
            rows.extend(measure_in_child(name, run, args.ticks, args.logs, args.transports, args.reliable))
    report("ros2 camera -> Twist latency", rows, ["config", "camera", "qos", "ticks", "no_twist", "median_ms", "p99_ms",
                                                  "max_ms", "step_ms_median", "drops", "load_avg_1min"], args.out)
    return 0


def measure_in_child(name: str, run: Path, ticks: int, logs: Path, transports, reliable: bool) -> list[dict]:
    """`measure` in a fresh interpreter: each config gets its own ROS domain and rclpy context."""
    import json

    out = logs / f"rows_{name}.json"
    code = ("import json, sys; from pathlib import Path; import bench.bench_ros2 as b; "
            f"json.dump(b.measure({name!r}, Path({str(run)!r}), {ticks}, Path({str(logs)!r}), {tuple(transports)!r}, "
            f"{reliable!r}), open({str(out)!r}, 'w'))")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])
    return json.loads(out.read_text())


if __name__ == "__main__":
    sys.exit(main())
