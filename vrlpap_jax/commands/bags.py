"""`vrlpap import-bag`, `vrlpap bag-info` and `vrlpap export-costmap`.

`register_*` only declare arguments (no rosbags/JAX import); `run_*` do the work.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from vrlpap_jax.arguments import (
    add_overwrite_argument,
    check_output,
    finite_float,
    non_negative_float,
    positive_float,
)
from vrlpap_jax.commands import add_config_arguments, config_from_args
from vrlpap_jax.errors import VrlpapError

# --------------------------------------------------------------------------- bag-info


def register_bag_info(sub) -> None:
    p = sub.add_parser("bag-info", help="topics, types, counts and duration of a ROS bag, and whether it can "
                                        "become demos",
                       description="Reads a ROS 1 (.bag) or ROS 2 (directory, .db3, .mcap) bag without a ROS "
                                   "install and lists its topics; says whether it holds camera frames and poses.")
    p.add_argument("bags", nargs="+", type=Path, metavar="BAG",
                   help="a ROS 2 bag, or the .bag files of one ROS 1 recording")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(run=run_bag_info)


def run_bag_info(args: argparse.Namespace) -> int:
    from vrlpap_jax.io.bags import bag_info, format_bag_info

    summary = bag_info(args.bags)
    if args.json:
        doc = dataclasses.asdict(summary)
        doc.update(duration_s=summary.duration_s, ready=summary.ready)
        print(json.dumps(doc, indent=2))
    else:
        print(format_bag_info(summary))
    return 0


# --------------------------------------------------------------------------- bag-reindex


def register_bag_reindex(sub) -> None:
    p = sub.add_parser("bag-reindex", help="salvage a truncated ROS 1 .bag or ROS 2 .mcap (no ROS needed)",
                       description="A recording cut off before it was closed has no index (ROS 1) or no summary "
                                   "and footer (MCAP), and no reader opens it. This writes the complete messages "
                                   "it holds (including those of a partly written last chunk, where its "
                                   "compression allows) to a new bag.")
    p.add_argument("bag", type=Path, help="the damaged .bag or .mcap file")
    p.add_argument("--out", type=Path, required=True,
                   help="the new bag: a .bag file (ROS 1), or a ROS 2 bag directory (MCAP)")
    add_overwrite_argument(p)
    p.set_defaults(run=run_bag_reindex)


def run_bag_reindex(args: argparse.Namespace) -> int:
    from vrlpap_jax.io.reindex import reindex_bag

    check_output(args.out, args.overwrite)
    if args.out.resolve() == args.bag.resolve():
        raise VrlpapError(f"--out {args.out} is the damaged bag itself; choose another path")
    if args.overwrite and args.out.is_dir():
        import shutil

        shutil.rmtree(args.out)
    elif args.overwrite and args.out.exists():
        args.out.unlink()
    stats = reindex_bag(args.bag, args.out)
    print(f"wrote {args.out}: {stats['messages']} messages on {stats['connections']} connections from "
          f"{stats['chunks']} chunks of {args.bag}")
    return 0


# --------------------------------------------------------------------------- import-bag


def _mounting(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise VrlpapError(f"--mounting {pair}: expected KEY=VALUE (height_m, pitch_deg, roll_deg, yaw_deg, "
                              "x_m, y_m)")
        try:
            out[key.strip()] = float(value)
        except ValueError as e:
            raise VrlpapError(f"--mounting {pair}: {value!r} is not a number") from e
    return out


def register_import_bag(sub) -> None:
    p = sub.add_parser(
        "import-bag", help="ROS bag(s) -> demos: camera frames with time-aligned odometry, split at gaps and stops",
        description="Reads camera frames (sensor_msgs/Image or CompressedImage) and poses (nav_msgs/Odometry, "
                    "PoseStamped, PoseWithCovarianceStamped) from ROS 1 or ROS 2 bags (no ROS install), "
                    "interpolates the poses to the frame stamps in SE(2), cuts the recording at gaps and stops "
                    "and writes demos in the project's format. The camera: --calibration FILE, or "
                    "--camera-info-topic (intrinsics) with --mounting/--extrinsics/--calibration (extrinsics); "
                    "without either, <image topic namespace>/camera_info is used if the bag has it.")
    p.add_argument("bags", nargs="+", type=Path, metavar="BAG", help="ROS 1 .bag files and/or ROS 2 bags")
    p.add_argument("--out", type=Path, required=True, help="directory the demos are written into")
    p.add_argument("--image-topic", required=True, help="camera topic (sensor_msgs/Image or CompressedImage)")
    p.add_argument("--odom-topic", "--pose-topic", dest="pose_topic", required=True,
                   help="nav_msgs/Odometry, geometry_msgs/PoseStamped or PoseWithCovarianceStamped topic, "
                        "or /tf with --tf-frames")
    p.add_argument("--tf-frames", nargs=2, metavar=("PARENT", "CHILD"),
                   help="with --odom-topic /tf: the transform that is the robot's pose, e.g. odom base_link")
    p.add_argument("--camera-info-topic", help="sensor_msgs/CameraInfo topic for the intrinsics")
    p.add_argument("--calibration", type=Path,
                   help="calibration file (ROS YAML, OpenCV YAML, or the original runtime's K/D/H file); with "
                        "--camera-info-topic only its extrinsics are used")
    p.add_argument("--extrinsics", type=Path,
                   help="YAML with the camera's extrinsics block (height_m, pitch_deg, ...); replaces those of "
                        "--calibration")
    p.add_argument("--mounting", nargs="+", metavar="KEY=VALUE", default=None,
                   help="camera mounting in the base frame: height_m=0.6 pitch_deg=25 [roll_deg= yaw_deg= x_m= y_m=] "
                        "(metres, degrees; positive pitch looks down); replaces the extrinsics of --calibration")
    p.add_argument("--rectified", action="store_true",
                   help="the image topic is rectified (image_rect): intrinsics from camera_info's P, no distortion")
    p.add_argument("--start", type=non_negative_float,
                   help="start of the window, seconds after the bag's first message")
    p.add_argument("--end", type=positive_float, help="end of the window, seconds after the bag's first message")
    p.add_argument("--max-rate", type=non_negative_float, help="keep at most this many frames per second "
                                                  "(default: the config's bag_import.max_rate_hz)")
    p.add_argument("--time-source", choices=("header", "bag"),
                   help="stamp frames and poses by header stamps or by the bag's receive times")
    p.add_argument("--name", help="demo name prefix (default: the bag's file name)")
    p.add_argument("--overwrite", action="store_true",
                   help="write into an --out that holds files already, replacing demos of the same name")
    add_config_arguments(p)
    p.set_defaults(run=run_import_bag)


def _load_calibration_for_bag(path: Path, bags: list[Path], image_topic: str):
    """The calibration file; one without an image size (the original runtime's K/D/H form) takes
    the size of the bag's first frame."""
    from vrlpap_jax.calibration import load_calibration
    from vrlpap_jax.io.bags import first_frame_size

    try:
        return load_calibration(path)
    except VrlpapError as first:
        try:
            return load_calibration(path, image_size=first_frame_size(bags, image_topic))
        except VrlpapError:
            raise first from None


def run_import_bag(args: argparse.Namespace) -> int:
    from vrlpap_jax.calibration import extrinsics_from_mounting, load_extrinsics
    from vrlpap_jax.config import save_config
    from vrlpap_jax.interrupt import remove_stale
    from vrlpap_jax.io.bags import import_bag

    config = config_from_args(args)
    remove_stale(args.out)  # what an import killed before it finished left behind
    check_output(args.out, args.overwrite)
    settings = config.bag_import
    if args.max_rate is not None:
        settings = dataclasses.replace(settings, max_rate_hz=args.max_rate)
    if args.time_source is not None:
        settings = dataclasses.replace(settings, time_source=args.time_source)
    given = [n for n, v in (("--extrinsics", args.extrinsics), ("--mounting", args.mounting)) if v]
    if len(given) > 1:
        raise VrlpapError("pass only one of --extrinsics and --mounting")
    base_from_camera = (load_extrinsics(args.extrinsics) if args.extrinsics else
                        extrinsics_from_mounting(_mounting(args.mounting), "--mounting") if args.mounting else None)
    if base_from_camera is not None and args.camera_info_topic is None and args.calibration is None:
        raise VrlpapError(f"{given[0]} gives the extrinsics only: pass --camera-info-topic for the intrinsics")
    calibration = _load_calibration_for_bag(args.calibration, args.bags, args.image_topic) if args.calibration else None
    if args.start is not None and args.end is not None and args.end <= args.start:
        raise VrlpapError(f"--end ({args.end}) must be after --start ({args.start})")

    started = time.monotonic()

    def progress(done: int, total: int) -> None:
        rate = done / max(time.monotonic() - started, 1e-9)
        eta = (total - done) / rate if rate > 0 else float("inf")
        print(f"  frames {done}/{total} ({rate:.0f}/s, ETA {eta:.0f} s)", file=sys.stderr, flush=True)

    report = import_bag(args.bags, args.out, args.image_topic, args.pose_topic,
                        camera_info_topic=args.camera_info_topic, calibration=calibration,
                        base_from_camera=base_from_camera, start_s=args.start, end_s=args.end, config=settings,
                        rectified=args.rectified, name=args.name, overwrite=args.overwrite, progress=progress,
                        tf_frames=tuple(args.tf_frames) if args.tf_frames else None)
    print(report.summary())
    if not report.demos:
        raise VrlpapError("no demo written: every piece of the recording was too short, stopped or without poses "
                          f"(dropped: {report.dropped}); see --set bag_import.split.min_frames=... and friends")
    for demo in report.demos:
        save_config(dataclasses.replace(config, bag_import=settings), Path(demo["path"]) / "config.json")
    return 0


# --------------------------------------------------------------------------- export-costmap


def register_export_costmap(sub) -> None:
    p = sub.add_parser("export-costmap", help="a float cost map (.npy) -> Nav2 / map_server image + YAML",
                       description="Writes a cost map (2-D float .npy, rows along +y as in nav_msgs/OccupancyGrid, "
                                   "NaN = unknown) as Nav2 cost bytes (0 free .. 252, 254 lethal, 255 unknown) in "
                                   "a PNG or PGM with a map_server YAML, plus the float .npy and the mapping.")
    p.add_argument("cost", type=Path, help="2-D float .npy cost map")
    p.add_argument("--out", type=Path, required=True,
                   help="output stem (STEM.png/.pgm, STEM.yaml, STEM.npy, STEM.json)")
    p.add_argument("--resolution", type=positive_float, required=True, help="metres per cell")
    p.add_argument("--origin", type=finite_float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("X", "Y", "YAW"),
                   help="map-frame pose of cell [0, 0]'s lower-left corner (metres, radians; default 0 0 0)")
    p.add_argument("--max-cost", type=positive_float, help="learned cost mapped to 252 (default: the map's largest)")
    p.add_argument("--lethal-cost", type=finite_float, help="learned costs at or above this become lethal (254)")
    p.add_argument("--unknown-value", type=finite_float,
                   help="cells holding exactly this value are unknown too (e.g. the planner's uncertainty_cost)")
    p.add_argument("--format", choices=("png", "pgm"), default="png", help="image format (default png: keeps "
                                                                             "unknown cells unknown via alpha)")
    add_overwrite_argument(p)
    p.set_defaults(run=run_export_costmap)


def run_export_costmap(args: argparse.Namespace) -> int:
    import numpy as np

    from vrlpap_jax.io.costmap_export import Nav2CostMapping, write_nav2_costmap

    try:
        cost = np.load(args.cost, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise VrlpapError(f"{args.cost}: not a readable .npy array ({e})") from e
    if args.out.with_suffix(".npy").resolve() == args.cost.resolve():
        raise VrlpapError(f"--out {args.out} would overwrite the input {args.cost}; choose another stem")
    check_output(args.out, args.overwrite, file=True, also=tuple(args.out.with_suffix(s) for s in
                                                      (f".{args.format}", ".yaml", ".npy", ".json")))
    if cost.ndim != 2 or not np.issubdtype(cost.dtype, np.number):
        raise VrlpapError(f"{args.cost}: expected a 2-D numeric array, got {cost.dtype} of shape {cost.shape}")
    unknown = None if args.unknown_value is None else cost == np.asarray(args.unknown_value, cost.dtype)
    paths = write_nav2_costmap(args.out, cost, args.resolution, args.origin, unknown_mask=unknown,
                               mapping=Nav2CostMapping(args.max_cost, args.lethal_cost), image_format=args.format)
    meta = json.loads(paths["json"].read_text())
    print(f"wrote {paths['image']} + {paths['yaml'].name} ({cost.shape[1]}x{cost.shape[0]} cells at "
          f"{args.resolution} m, max_cost {meta['max_cost']:.4g}, {meta['unknown_cells']} unknown)")
    return 0
