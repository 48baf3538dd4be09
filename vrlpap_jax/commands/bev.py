"""`vrlpap bev`: the bird's-eye view of a camera image, to check a calibration by eye."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from vrlpap_jax.arguments import add_overwrite_argument, check_output, finite_float, positive_float
from vrlpap_jax.commands import add_config_arguments, config_from_args
from vrlpap_jax.errors import VrlpapError


def register_bev(sub) -> None:
    p = sub.add_parser("bev", help="write the bird's-eye view of a camera image (check a calibration by eye)",
                       description="Warps a camera image to a bird's-eye view with the calibration's ground "
                                   "homography. Without --image, renders a synthetic ground scene first.")
    p.add_argument("--image", type=Path, help="camera image (PNG/JPEG); default: a synthetic ground scene")
    p.add_argument("--out", type=Path, required=True, help="output BEV image (.png or .jpg)")
    p.add_argument("--calibration", type=Path, help="calibration YAML (default: the built-in Jackal camera)")
    add_overwrite_argument(p)
    p.add_argument("--resolution", type=positive_float, default=0.01, help="metres per BEV pixel (default 0.01)")
    p.add_argument("--x-range", type=finite_float, nargs=2, default=(0.5, 4.0), metavar=("NEAR", "FAR"),
                   help="forward extent in metres (default 0.5 4.0)")
    p.add_argument("--y-range", type=finite_float, nargs=2, default=(-2.0, 2.0), metavar=("RIGHT", "LEFT"),
                   help="lateral extent in metres, left positive (default -2.0 2.0)")
    p.add_argument("--grid", action="store_true", help="draw a metric grid and the patch tiles")
    add_config_arguments(p, default="full")  # the full-resolution camera unless told otherwise
    p.set_defaults(run=run_bev)


def run_bev(args: argparse.Namespace) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from vrlpap_jax.calibration import calibration_from_config, load_calibration
    from vrlpap_jax.errors import CalibrationError
    from vrlpap_jax.io.atomic import atomic_write_text
    from vrlpap_jax.io.images import read_image, write_image
    from vrlpap_jax.projection import BevSpec, tile_frame, warp_to_bev
    from vrlpap_jax.synthetic import render_ground, sample_texture_image
    from vrlpap_jax.viz import draw_metric_grid, draw_tiles

    config = config_from_args(args)
    if args.x_range[0] >= args.x_range[1] or args.y_range[0] >= args.y_range[1] or args.resolution <= 0:
        raise VrlpapError("--x-range and --y-range must be increasing (NEAR FAR, RIGHT LEFT), --resolution > 0")
    camera_path = args.out.with_name(args.out.stem + "_camera.png")
    check_output(args.out, args.overwrite, file=True,
                 also=(args.out.with_suffix(".json"), *((camera_path,) if args.image is None else ())))
    calibration = load_calibration(args.calibration) if args.calibration else calibration_from_config(config.camera)
    camera = calibration.camera()
    bev = BevSpec(tuple(args.x_range), tuple(args.y_range), args.resolution)
    if bev.shape[0] * bev.shape[1] > 64e6:
        raise VrlpapError(f"the BEV would be {bev.shape[1]}x{bev.shape[0]} pixels; use a coarser --resolution")

    if args.image is None:
        texture = jnp.asarray(sample_texture_image())
        image = np.asarray(render_ground(camera, texture, jnp.array([-1.0, -5.0]), 0.01, jnp.zeros(3)))
        write_image(camera_path, image)
        print(f"rendered a synthetic camera image: {camera_path}")
    else:
        image = read_image(args.image)
        if image.shape[:2] != (calibration.height, calibration.width):
            raise VrlpapError(
                f"{args.image}: image is {image.shape[1]}x{image.shape[0]} but the calibration "
                f"({args.calibration or 'built-in'}) is for {calibration.width}x{calibration.height}"
            )
    bev_image, visible = jax.jit(warp_to_bev, static_argnums=2)(camera, jnp.asarray(image), bev)
    out = np.asarray(bev_image)
    if not np.any(np.asarray(visible)):
        raise CalibrationError(
            f"{args.calibration or 'the built-in camera'}: sees none of the ground in the BEV range (x "
            f"{bev.x_range_m[0]:g}..{bev.x_range_m[1]:g} m, y {bev.y_range_m[0]:g}..{bev.y_range_m[1]:g} m): the "
            "picture would be black (check the mounting's height_m and pitch_deg, or --x-range/--y-range)")
    summary = {"image": str(args.image or camera_path), "calibration": str(args.calibration or calibration.name),
               "bev": dataclasses.asdict(bev), "visible_fraction": float(np.mean(np.asarray(visible)))}
    if args.grid:
        tiles = dataclasses.replace(config.tiles, x_range_m=bev.x_range_m, y_range_m=bev.y_range_m)
        validity = np.asarray(jax.jit(tile_frame, static_argnums=2)(camera, jnp.asarray(image), tiles).validity)
        out = draw_tiles(draw_metric_grid(out, bev), bev, tiles, validity)
        summary["valid_tiles"] = int(np.sum(validity >= tiles.patch.min_validity))
        summary["tiles"] = int(validity.size)
    write_image(args.out, out)
    atomic_write_text(args.out.with_suffix(".json"), json.dumps(summary, indent=2))
    print(f"wrote {args.out} ({out.shape[1]}x{out.shape[0]} px at {bev.resolution_m} m/px, "
          f"{summary['visible_fraction']:.0%} in view)")
    return 0
