"""The ROS 2 node (vrlpap_jax/ros2/node.py): its ROS-free parts on rosbags messages, and, with
real rclpy, the node and the simulator bridge closed loop in two processes.

The closed-loop test keeps its traffic on this machine: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST,
a random ROS_DOMAIN_ID, and, as root where `unshare` works, a private network namespace.
"""

import dataclasses
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from vrlpap_jax.config import load_config
from vrlpap_jax.planner import make_planner
from vrlpap_jax.ros2 import convert
from vrlpap_jax.ros2.node import InputGate, NodeSettings, PlannerLoop, planner_calibration
from vrlpap_jax.testing import network_namespace_prefix, private_ros_env, quick_run

rosbags_typesys = pytest.importorskip("rosbags.typesys")
STORE = rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_KILTED)
HAVE_RCLPY = importlib.util.find_spec("rclpy") is not None
REPO = Path(__file__).resolve().parents[1]
COMMAND_TOL = 1e-6
CLOSED_LOOP_TIMEOUT_S = 420  # both processes compile (about 1 to 2 minutes on 2 busy cores), then ~20 s of driving


def msg(name, **fields):
    return STORE.types[name](**fields)


def header(frame, t):
    sec, ns = convert.seconds_to_stamp(t)
    return msg("std_msgs/msg/Header", stamp=msg("builtin_interfaces/msg/Time", sec=sec, nanosec=ns), frame_id=frame)


def pose(x, y, yaw=0.0):
    return msg("geometry_msgs/msg/Pose", position=msg("geometry_msgs/msg/Point", x=x, y=y, z=0.0),
               orientation=msg("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=np.sin(yaw / 2), w=np.cos(yaw / 2)))


def odometry(t, x=0.0, y=0.0, yaw=0.0, frame="odom", child="base_link"):
    zero = msg("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0)
    return msg("nav_msgs/msg/Odometry", header=header(frame, t), child_frame_id=child,
               pose=msg("geometry_msgs/msg/PoseWithCovariance", pose=pose(x, y, yaw), covariance=np.zeros(36)),
               twist=msg("geometry_msgs/msg/TwistWithCovariance",
                         twist=msg("geometry_msgs/msg/Twist", linear=zero, angular=zero), covariance=np.zeros(36)))


def image(t, frame="camera_optical"):
    return msg("sensor_msgs/msg/Image", header=header(frame, t), height=2, width=2, encoding="rgb8", is_bigendian=0,
               step=6, data=np.zeros(12, np.uint8))


def scan(t, n=8, frame="laser"):
    return msg("sensor_msgs/msg/LaserScan", header=header(frame, t), angle_min=-np.pi, angle_max=np.pi,
               angle_increment=2 * np.pi / n, time_increment=0.0, scan_time=0.1, range_min=0.1, range_max=10.0,
               ranges=np.full(n, 3.0, np.float32), intensities=np.zeros(0, np.float32))


# --------------------------------------------------------------------------- the input gate (no ROS)


def test_gate_drops_wrong_frames_and_skewed_stamps_and_counts_them():
    gate = InputGate(NodeSettings(camera_frame="camera_optical", scan_frame="laser"), load_config("tiny").planner.lidar)
    assert not gate.on_odometry(odometry(10.0, frame="map"), now_s=100.0)
    assert not gate.on_odometry(odometry(10.0, child="base_footprint"), now_s=100.0)
    assert gate.on_odometry(odometry(10.0, 1.0, 2.0, 0.5), now_s=100.0)
    np.testing.assert_allclose(gate.odom_pose, [1.0, 2.0, 0.5])
    assert not gate.on_scan(scan(10.0, frame="other"), now_s=100.0)
    assert gate.on_scan(scan(10.0), now_s=100.0)
    assert gate.check_frame(image(10.05))
    assert not gate.check_frame(image(10.5))  # 0.5 s from the odometry stamp
    assert not gate.check_frame(image(10.0, frame="camera_link"))
    assert dict(gate.counts) == {"odom_frame": 2, "scan_frame": 1, "stamp_skew": 1, "camera_frame": 1}


def test_gate_says_which_inputs_are_stale():
    s = NodeSettings(image_timeout_s=0.5, odom_timeout_s=0.3, scan_timeout_s=0.4)
    gate = InputGate(s, load_config("tiny").planner.lidar)
    assert gate.stale(0.0) == ["camera", "odometry", "scan"]  # nothing yet
    gate.on_odometry(odometry(1.0), now_s=1.0)
    gate.on_scan(scan(1.0), now_s=1.0)
    assert gate.check_frame(image(1.0)) and gate.stale(1.0) == ["camera"]  # checked is not yet used
    gate.frame_used(1.0)
    assert gate.stale(1.25) == []
    assert gate.stale(1.35) == ["odometry"]
    assert gate.stale(1.45) == ["odometry", "scan"]
    assert gate.stale(1.55) == ["camera", "odometry", "scan"]
    no_lidar = InputGate(dataclasses.replace(s, scan_topic=""), load_config("tiny").planner.lidar)
    no_lidar.on_odometry(odometry(1.0), now_s=1.0)
    no_lidar.frame_used(1.0)
    assert no_lidar.stale(1.1) == []


def test_gate_targets_goal_or_route_carrot_in_the_odometry_frame():
    gate = InputGate(NodeSettings(carrot_lookahead_m=1.0), load_config("tiny").planner.lidar)
    base_goal = msg("geometry_msgs/msg/PoseStamped", header=header("base_link", 0.0), pose=pose(2.0, 0.0))
    assert gate.on_goal(base_goal) and gate.target() is None  # kept until a pose puts it in the odometry frame
    gate.on_odometry(odometry(0.0, 1.0, 1.0, np.pi / 2), now_s=0.0)
    np.testing.assert_allclose(gate.target(), [1.0, 3.0], atol=1e-9)  # 2 m ahead of a robot facing +y
    gate.on_odometry(odometry(0.1, 1.0, 1.0, 0.0), now_s=0.1)  # turned: the goal stays where it was put
    np.testing.assert_allclose(gate.target(), [1.0, 3.0], atol=1e-9)
    waiting = InputGate(NodeSettings(), load_config("tiny").planner.lidar)
    odom_goal = msg("geometry_msgs/msg/PoseStamped", header=header("odom", 0.0), pose=pose(7.0, 0.0))
    assert waiting.on_goal(base_goal) and waiting.on_goal(odom_goal)  # a later goal replaces the waiting one
    waiting.on_odometry(odometry(0.0, 1.0, 1.0, 0.0), now_s=0.0)
    np.testing.assert_allclose(waiting.target(), [7.0, 0.0], atol=1e-9)
    route = msg("nav_msgs/msg/Path", header=header("odom", 0.0),
                poses=[msg("geometry_msgs/msg/PoseStamped", header=header("odom", 0.0), pose=pose(1.0, y))
                       for y in (0.0, 1.0, 2.0, 3.0, 4.0)])
    assert gate.on_path(route) and gate.goal is None
    np.testing.assert_allclose(gate.target(), [1.0, 2.0], atol=1e-9)  # closest point (1, 1), then 1 m on
    assert gate.on_path(msg("nav_msgs/msg/Path", header=header("odom", 0.0), poses=[]))
    assert gate.target() is None  # an empty route cancels


# --------------------------------------------------------------------------- the planner loop (no ROS)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    return quick_run("tiny", tmp_path_factory.mktemp("ros2") / "run")


def test_planner_loop_is_the_readme_loop_compiled_once(tiny_run):
    config = load_config("tiny")
    loop = PlannerLoop(config, planner_calibration(config, None), tiny_run)
    loop.warm_up()
    assert (loop.traces, loop.compiles) == (1, 1)
    # The README's loop, as written there, is the reference.
    run = loop.run
    planner = make_planner(config.planner, loop.camera, run.cost, dataclasses.replace(config.tiles, patch=run.patch))
    state, step = planner.init(), jax.jit(planner.step)
    rng = np.random.default_rng(0)
    w, h = loop.image_size
    for k in range(4):
        frame = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        odom = np.array([0.1 * k, 0.02 * k, 0.01 * k])
        ranges = np.full(config.planner.lidar.num_beams, np.inf, np.float32)
        ranges[k * 7: k * 7 + 5] = 1.5 + k
        goal = np.array([3.0, 1.0 - k])
        command = loop.tick(frame, odom, ranges, goal)
        state, ref = step(run.params, state, frame, odom.astype(np.float32), ranges, goal.astype(np.float32))
        np.testing.assert_allclose(command, np.asarray(ref), atol=COMMAND_TOL)
    assert (loop.traces, loop.compiles, loop.ticks) == (1, 1, 4)
    grid = loop.costmap(None)
    assert grid.data.size == grid.width * grid.height and (grid.data >= 0).any()  # the frames were scored
    arc = loop.chosen_arc()
    assert arc is None or np.allclose(arc[0, :2], np.asarray(loop.state.pose[:2]), atol=1e-5)


# --------------------------------------------------------------------------- real ROS 2


@pytest.mark.skipif(not HAVE_RCLPY, reason="rclpy is not installed (pip install -e '.[ros]'; CI installs it)")
def test_node_and_bridge_reach_a_goal_and_stop_when_the_camera_stops(tiny_run, tmp_path):
    out = tmp_path / "closed_loop.json"
    cmd = [*network_namespace_prefix(), sys.executable, str(REPO / "tests" / "ros2_closed_loop.py"), "--run",
           str(tiny_run), "--out", str(out), "--logs", str(tmp_path / "logs"), "--timeout-s",
           str(CLOSED_LOOP_TIMEOUT_S - 60)]
    subprocess.run(cmd, env=private_ros_env(), cwd=REPO, timeout=CLOSED_LOOP_TIMEOUT_S, check=True)
    r = json.loads(out.read_text())
    logs = "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted((tmp_path / "logs").glob("*.log")))
    assert "error" not in r, f"{r['error']}\n{logs}"
    goal = r["phases"]["goal"]
    assert goal["max_v"] > 0.5 and goal["last_v"] == 0.0, goal
    assert goal["distance_m"] < 0.5, goal  # planner tolerance 0.3 m plus odometry drift
    assert abs(goal["odom_speed"]) < 0.05, goal
    off = r["phases"]["camera_off"]
    assert off["zero_after_s"] is not None and off["zero_after_s"] < NodeSettings.image_timeout_s + 0.5, off
    assert all(v == 0.0 for v in off["commands_after_zero"]), off
    assert off["moved_m_in_1s"] < 0.02 and "camera" in off["stale_inputs"], off
    d = r["diagnostics"]
    assert int(d["ticks"]) > 10 and d["traces"] == "1" and d["compiles"] == "1", d
    assert "dropped_camera_info_changed" not in d and "dropped_aspect_ratio" not in d, d
    assert r["shutdown_twists"] and all(t == [0.0, 0.0] for t in r["shutdown_twists"]), r["shutdown_twists"]
    assert r["exit_codes"] == {"bridge": 0, "node": 0}, logs
