"""`vrlpap ros2`: registered in pyproject.toml; importing this is cheap (no JAX, no rclpy)."""

from __future__ import annotations

import argparse
from pathlib import Path

from vrlpap_jax.commands import add_config_arguments, config_from_args
from vrlpap_jax.errors import VrlpapError


def register_ros2(sub) -> None:
    p = sub.add_parser(
        "ros2", help="run the planner as a ROS 2 node (camera, odometry, lidar, goal in; /cmd_vel out)",
        description="Plans one command per camera frame with a trained run and publishes it on /cmd_vel, with the "
                    "local cost map (OccupancyGrid), the chosen arc (Path) and diagnostics. Topics, frames, timeouts "
                    "and rates are ROS parameters (docs/ros2.md); pass them after --ros-args, e.g. "
                    "--ros-args -r /odom:=/jackal_velocity_controller/odom -p image_timeout_s:=1.0. "
                    "Needs the [ros] extra: pip install -e '.[ros]'.")
    p.add_argument("--run", dest="run_dir", type=Path, required=True, metavar="RUN",
                   help="training run directory (made by `vrlpap train`)")
    p.add_argument("--calibration", type=Path, help="camera calibration file (intrinsics and extrinsics; "
                   "default: the config's camera); a camera_info message replaces its intrinsics")
    add_config_arguments(p)
    p.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                   help="everything after this goes to ROS (remappings -r, parameters -p, --log-level)")
    p.set_defaults(run=run_ros2)


def run_ros2(args: argparse.Namespace) -> int:
    from vrlpap_jax.ros2.node import run_node

    if not (args.run_dir / "run.json").is_file():
        raise VrlpapError(f"--run {args.run_dir}: not a training run (no run.json; made by `vrlpap train`)")
    if args.calibration is not None and not args.calibration.is_file():
        raise VrlpapError(f"--calibration {args.calibration}: no such file")
    return run_node(config_from_args(args), args.run_dir, args.calibration, args.ros_args)
