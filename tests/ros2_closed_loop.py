"""The planner node and the simulator bridge closed loop through real ROS 2, as one script.

    python tests/ros2_closed_loop.py --run RUN --out result.json [--timeout-s 240]

Run by tests/test_ros2_node.py inside a private network namespace where it can make one (all
three ROS participants are its process tree, so they share it). Starts `vrlpap sim-ros2` and
`vrlpap ros2` as two processes, then, as a third participant:
1. sends a goal 2.5 m ahead of the robot (a base_link PoseStamped) and waits for the robot to
   stop there;
2. sends a goal 4 m ahead, waits until the robot drives, turns the bridge's camera off and
   records when the zero Twist comes and whether the robot stays stopped;
3. reads the node's diagnostics (ticks, traces, dropped counts), stops both with SIGINT and
   records the Twist the node sends on shutdown.
Writes what it saw as JSON; the test judges it.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

GOAL_AHEAD_M = 2.5
SECOND_GOAL_AHEAD_M = 4.0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", required=True)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--timeout-s", type=float, default=240.0)
    ap.add_argument("--logs", type=Path, required=True, help="directory for the two processes' output")
    args = ap.parse_args()
    args.logs.mkdir(parents=True, exist_ok=True)
    deadline = time.monotonic() + args.timeout_s
    cli = [sys.executable, "-m", "vrlpap_jax.cli"]
    commands = {
        "bridge": [*cli, "sim-ros2", "--world", "campus", "--config", args.config],
        "node": [*cli, "ros2", "--run", args.run, "--config", args.config, "--ros-args",
                 "-p", "diagnostics_hz:=4.0"],
    }
    result: dict = {"phases": {}}
    with open(args.logs / "bridge.log", "w") as bridge_log, open(args.logs / "node.log", "w") as node_log:
        logs = {"bridge": bridge_log, "node": node_log}
        procs = {name: subprocess.Popen(cmd, stdout=logs[name], stderr=subprocess.STDOUT)
                 for name, cmd in commands.items()}
        try:
            result.update(drive(args, deadline, procs))
        except Exception as e:  # the test reports it with the logs
            result["error"] = f"{type(e).__name__}: {e}"
        finally:
            result["exit_codes"] = stop_all(procs)
            args.out.write_text(json.dumps(result, indent=2))
    return 0


def stop_all(procs) -> dict:
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    codes = {}
    for name, p in procs.items():
        try:
            codes[name] = p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            codes[name] = "killed"
    return codes


# The closed-loop scenario in order: wait for both processes, drive to the goal, stop the camera, check.
def drive(args, deadline, procs) -> dict:  # noqa: PLR0915 (one scenario, step by step)
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped, Twist
    from nav_msgs.msg import Odometry
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    rclpy.init()
    node = rclpy.create_node("vrlpap_test_driver")
    seen = {"twist": [], "truth": None, "odom": None, "diag": None}
    node.create_subscription(Twist, "/cmd_vel", lambda m: seen["twist"].append(
        (time.monotonic(), m.linear.x, m.angular.z)), 50)
    node.create_subscription(PoseStamped, "/sim/true_pose", lambda m: seen.__setitem__("truth", m), 10)
    node.create_subscription(Odometry, "/odom", lambda m: seen.__setitem__("odom", m), 10)
    node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: seen.__setitem__("diag", m), 10)
    goal_pub = node.create_publisher(PoseStamped, "/goal_pose", 10)
    params = node.create_client(SetParameters, "/vrlpap_sim/set_parameters")

    def spin_until(predicate, what: str, limit_s: float | None = None, watch=procs):
        end = deadline if limit_s is None else min(deadline, time.monotonic() + limit_s)
        while time.monotonic() < end:
            for name, p in watch.items():
                if p.poll() is not None:
                    raise RuntimeError(f"{name} exited with {p.returncode} while waiting for {what}")
            rclpy.spin_once(node, timeout_sec=0.05)
            if predicate():
                return True
        if limit_s is None:
            raise TimeoutError(f"timed out waiting for {what}")
        return False

    def truth():
        p = seen["truth"].pose
        return np.array([p.position.x, p.position.y, 2 * np.arctan2(p.orientation.z, p.orientation.w)])

    def diag() -> dict:
        return {kv.key: kv.value for kv in seen["diag"].status[0].values} if seen["diag"] else {}

    def send_goal(ahead_m):
        g = PoseStamped()
        g.header.frame_id = "base_link"
        g.header.stamp = node.get_clock().now().to_msg()
        g.pose.position.x = ahead_m
        g.pose.orientation.w = 1.0
        pose = truth()
        goal_pub.publish(g)
        return pose[:2] + ahead_m * np.array([np.cos(pose[2]), np.sin(pose[2])])

    spin_until(lambda: seen["truth"] is not None and seen["diag"] is not None, "the bridge and the node")
    spin_until(lambda: goal_pub.get_subscription_count() > 0 and params.service_is_ready(), "the goal subscriber")
    out = {"phases": {}, "startup_s": args.timeout_s - (deadline - time.monotonic()), "start": truth().tolist()}

    # 1. a goal on open ground: drive there and stop.
    goal = send_goal(GOAL_AHEAD_M)
    t0 = time.monotonic()
    spin_until(lambda: any(v > 0.2 for _, v, _ in seen["twist"]), "a forward command", 30.0)
    spin_until(lambda: seen["twist"] and seen["twist"][-1][1] == 0.0 and time.monotonic() - t0 > 1.0
               and np.linalg.norm(truth()[:2] - goal) < 1.0, "the stop at the goal", 60.0)
    spin_until(lambda: False, "settling", 1.5)
    moving = [v for _, v, _ in seen["twist"]]
    out["phases"]["goal"] = {
        "goal_world": goal.tolist(), "final_world": truth().tolist(), "seconds": time.monotonic() - t0,
        "distance_m": float(np.linalg.norm(truth()[:2] - goal)), "max_v": max(moving, default=0.0),
        "last_v": moving[-1] if moving else None, "odom_speed": float(seen["odom"].twist.twist.linear.x),
        "stopped_because": diag().get("stopped_because"),
    }

    # 2. drive again, then the camera stops.
    send_goal(SECOND_GOAL_AHEAD_M)
    spin_until(lambda: seen["twist"][-1][1] > 0.3, "driving towards the second goal", 30.0)
    req = SetParameters.Request()
    req.parameters = [Parameter(name="camera_enabled",
                                value=ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=False))]
    future = params.call_async(req)
    spin_until(future.done, "the bridge's parameter service", 10.0)
    t_off = time.monotonic()
    n_before = len(seen["twist"])
    spin_until(lambda: any(v == 0.0 for _, v, _ in seen["twist"][n_before:]), "the zero command", 5.0)
    zeros = [t for t, v, _ in seen["twist"][n_before:] if v == 0.0]
    spin_until(lambda: False, "staying stopped", 2.0)
    after_zero = [v for t, v, _ in seen["twist"][n_before:] if zeros and t > zeros[0]]
    pose_a = truth()
    spin_until(lambda: False, "staying stopped", 1.0)
    out["phases"]["camera_off"] = {
        "zero_after_s": (zeros[0] - t_off) if zeros else None, "commands_after_zero": after_zero,
        "odom_speed": float(seen["odom"].twist.twist.linear.x),
        "moved_m_in_1s": float(np.linalg.norm(truth()[:2] - pose_a[:2])), "stopped_because": diag().get(
            "stopped_because"), "stale_inputs": diag().get("stale_inputs"),
    }
    spin_until(lambda: False, "fresh diagnostics", 0.6)
    out["diagnostics"] = diag()

    # 3. shutdown: the node's last word is a zero Twist.
    n_before = len(seen["twist"])
    procs["node"].send_signal(signal.SIGINT)
    bridge_only = {"bridge": procs["bridge"]}
    spin_until(lambda: procs["node"].poll() is not None, "the node's exit", 20.0, bridge_only)
    spin_until(lambda: False, "late messages", 0.5, bridge_only)
    out["shutdown_twists"] = [(v, w) for _, v, w in seen["twist"][n_before:]]
    node.destroy_node()
    rclpy.shutdown()
    return out


if __name__ == "__main__":
    sys.exit(main())
