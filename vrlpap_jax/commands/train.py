"""`vrlpap train`, `vrlpap cost` and `vrlpap site-cost`: learn f_vis and J_c from demos; score a folder of
patch photos, or the patches of a whole site's orthophoto (a global cost layer).

register_* only declare arguments (no JAX import); run_* do the work.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from vrlpap_jax.arguments import (
    add_overwrite_argument,
    check_output,
    finite_float,
    odd_positive_int,
    positive_float,
    positive_int,
)
from vrlpap_jax.commands import add_config_arguments, config_from_args

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


def register_train(sub) -> None:
    p = sub.add_parser("train", help="learn the visual embedding and the preference cost from demonstrations",
                       description="Mines triplets from the demos, trains f_vis (L_vis) then J_c (L_c), writing "
                                   "checkpoints, the resolved config and metrics.jsonl into --out.")
    p.add_argument("--demos", type=Path, nargs="+", required=True, metavar="DIR",
                   help="demo directories, or directories holding demos (vrlpap_jax.io.demo format)")
    p.add_argument("--out", type=Path, required=True, metavar="RUN", help="run directory to write")
    p.add_argument("--resume", action="store_true", help="continue RUN from its latest checkpoint")
    p.add_argument("--overwrite", action="store_true",
                   help="start RUN afresh: remove its checkpoints, metrics and records first")
    p.add_argument("--init", type=Path, metavar="RUN", help="start from another run's params (fine-tuning)")
    p.add_argument("--replay", type=Path, nargs="+", default=[], metavar="DIR",
                   help="old demos replayed while fine-tuning, train.replay_share of the triplets (keeps what "
                        "the --init run knew)")
    add_config_arguments(p)
    p.set_defaults(run=run_train)


def run_train(args: argparse.Namespace) -> int:
    from vrlpap_jax.errors import VrlpapError
    from vrlpap_jax.training import clear_run_dir, load_demos, train

    config = config_from_args(args)
    if args.resume and args.overwrite:
        raise VrlpapError("pass only one of --resume (continue RUN) and --overwrite (start RUN afresh)")
    if not (args.resume or args.overwrite):
        check_output(args.out, False, other_choice=", --resume to continue it,")  # before loading any demo
    demos = load_demos(args.demos)
    if args.overwrite:
        clear_run_dir(args.out)
    try:
        result = train(config, demos, args.out, resume=args.resume, init_run=args.init,
                       replay_demos=load_demos(args.replay) if args.replay else ())
    except KeyboardInterrupt:
        print(interrupted_message(args), file=sys.stderr, flush=True)
        raise
    last = result.metrics[-1] if result.metrics else {}
    summary = ", ".join(f"{k} {last[k]:.4f}" for k in ("loss_vis", "loss_cost", "cost_order") if k in last)
    print(f"trained {result.step} steps into {result.run_dir}" + (f" ({summary})" if summary else ""))
    return 0


def interrupted_message(args: argparse.Namespace) -> str:
    """What was saved, and the command line that continues the run."""
    from vrlpap_jax.checkpoint import latest_step

    step = latest_step(args.out)
    if step is None:
        return f"interrupted before the first checkpoint: nothing to resume in {args.out}; run the same command again"
    again = ["vrlpap", "train", "--demos", *map(str, args.demos), "--out", str(args.out), "--config", args.config,
             *(f"--set={o}" for o in args.overrides), *(["--init", str(args.init)] if args.init else []), "--resume"]
    return f"interrupted: {args.out} holds checkpoint {step}; continue with: {shlex.join(again)}"


def register_cost(sub) -> None:
    p = sub.add_parser("cost", help="score a folder of top-down ground patch photos with a trained model",
                       description="Resizes every image in --images to the model's patch size and writes "
                                   '{"file name": cost} as JSON.')
    p.add_argument("--run", dest="run_dir", metavar="RUN", type=Path, required=True,
                   help="training run directory (from vrlpap train)")
    p.add_argument("--images", type=Path, required=True, help="folder of top-down patch photos (PNG/JPEG)")
    p.add_argument("--out", type=Path, required=True, help="output JSON file")
    add_overwrite_argument(p)
    p.add_argument("--batch-size", type=positive_int, default=256, help="patches per forward pass (default 256)")
    p.set_defaults(run=run_cost)


def run_cost(args: argparse.Namespace) -> int:
    import json

    import jax
    import numpy as np

    from vrlpap_jax.errors import VrlpapError
    from vrlpap_jax.inference import load_run, resize_patches
    from vrlpap_jax.io.atomic import atomic_write_text
    from vrlpap_jax.io.images import read_image

    check_output(args.out, args.overwrite, file=True)
    if not args.images.is_dir():
        raise VrlpapError(f"{args.images}: no such directory (expected a folder of patch photos)")
    files = sorted(p for p in args.images.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise VrlpapError(f"{args.images}: no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")
    run = load_run(args.run_dir)
    cost = jax.jit(run.cost)
    scores: dict[str, float] = {}
    for start in range(0, len(files), args.batch_size):
        chunk = files[start:start + args.batch_size]
        patches = resize_patches([read_image(p) for p in chunk], run.patch.size_px)
        padded = np.zeros((args.batch_size, *patches.shape[1:]), np.uint8)  # one shape: one compile
        padded[:len(chunk)] = patches
        values = np.asarray(cost(run.params, padded))[:len(chunk)]
        scores.update({p.name: float(v) for p, v in zip(chunk, values, strict=True)})
    atomic_write_text(args.out, json.dumps(scores, indent=2))
    print(f"scored {len(scores)} images with {args.run_dir} (step {run.step}): {args.out}")
    return 0


def register_site_cost(sub) -> None:
    p = sub.add_parser("site-cost", help="a cost map of a whole site from a top-down photo of it (a global cost "
                                         "layer)",
                       description="Scores the patch around every cell of a grid over an orthophoto (an aerial or "
                                   "drone image, north up) with a trained model and writes the 2-D float .npy "
                                   "(rows along +y, NaN where a cell's patch leaves the photo) that vrlpap "
                                   "export-costmap turns into a Nav2 / map_server layer.")
    p.add_argument("--run", dest="run_dir", metavar="RUN", type=Path, required=True,
                   help="training run directory (from vrlpap train)")
    p.add_argument("--image", type=Path, required=True, help="orthophoto (PNG/JPEG), north up")
    p.add_argument("--resolution", type=positive_float, required=True, help="metres per photo pixel")
    p.add_argument("--origin", type=finite_float, nargs=2, default=(0.0, 0.0), metavar=("X", "Y"),
                   help="map-frame position of the photo's lower-left corner (metres; default 0 0)")
    p.add_argument("--cell", type=positive_float, default=0.5, help="cost map cell side in metres (default 0.5)")
    p.add_argument("--median", type=odd_positive_int, default=1, metavar="K",
                   help="median-filter each cell's cost over its K x K neighbourhood (odd; default 1: off), as "
                        "the evaluation's route does with eval.route.cost_median_cells")
    p.add_argument("--out", type=Path, required=True, help="output .npy cost map")
    add_overwrite_argument(p)
    p.set_defaults(run=run_site_cost)


def run_site_cost(args: argparse.Namespace) -> int:
    import numpy as np

    from vrlpap_jax.errors import VrlpapError
    from vrlpap_jax.inference import load_run
    from vrlpap_jax.io.atomic import atomic_write_npy
    from vrlpap_jax.io.images import read_image
    from vrlpap_jax.site_map import Orthophoto, cost_map, median_filtered, photo_cells

    check_output(args.out, args.overwrite, file=True)
    run = load_run(args.run_dir)
    photo = Orthophoto(np.ascontiguousarray(read_image(args.image)[::-1]), tuple(args.origin), args.resolution)
    centres, inside = photo_cells(photo, args.cell, run.patch)
    if not inside.any():
        raise VrlpapError(f"{args.image}: no {args.cell:g} m cell whose {run.patch.size_m:g} m patch fits in the "
                          f"photo ({photo.image.shape[1]}x{photo.image.shape[0]} px at {args.resolution:g} m)")
    ratio = args.resolution / run.patch.resolution_m
    if not 0.5 <= ratio <= 2.0:
        print(f"vrlpap site-cost: note: the photo has {args.resolution:g} m a pixel, the model's patches "
              f"{run.patch.resolution_m:g} m; patches are resampled bilinearly, so costs may be off", file=sys.stderr)
    cost = median_filtered(cost_map(photo, centres, inside, run.patch, run.cost, run.params), inside, args.median)
    cost = np.where(inside, cost, np.nan)
    atomic_write_npy(args.out, cost.astype(np.float32))
    x, y = args.origin
    print(f"wrote {args.out}: {cost.shape[1]}x{cost.shape[0]} cells of {args.cell:g} m, "
          f"{int((~inside).sum())} unknown; for Nav2: vrlpap export-costmap {args.out} --resolution {args.cell:g} "
          f"--origin {x:g} {y:g} 0 --out STEM")
    return 0
