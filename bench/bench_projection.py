"""Projection benchmark: BEV warp + tiling of one frame, and P over many (s1, s2) pairs.

    python bench/bench_projection.py [--pairs 10000] [--frames 16] [--out bench/out/projection.json]

Baseline in the same run: the same BEV warp with OpenCV on the host (cv2.undistort +
cv2.warpPerspective), so the ratio says what the jitted path costs relative to the usual tool.
"""

from __future__ import annotations

import argparse

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from bench.common import report, time_call
from vrlpap_jax.camera import jackal_calibration
from vrlpap_jax.projection import (
    BevSpec,
    PatchSpec,
    TileSpec,
    bev_image_homography,
    project_patches_from_frames,
    tile_frame,
    warp_to_bev,
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, nargs="+", default=[10_000])
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()

    cal = jackal_calibration()
    camera = cal.camera()
    rng = np.random.default_rng(0)
    image_np = cv2.GaussianBlur(rng.integers(0, 255, (720, 1280, 3), dtype=np.uint8), (0, 0), 2)
    image = jnp.asarray(image_np)
    bev, tiles, patch = BevSpec(), TileSpec(), PatchSpec()
    rows = []

    warp = jax.jit(lambda im: warp_to_bev(camera, im, bev))
    t = time_call(warp, image)
    M = bev_image_homography(cal.ground_homography(), bev)
    r, c = bev.shape
    maps = cv2.initUndistortRectifyMap(cal.K, cal.dist, None, cal.K, (1280, 720), cv2.CV_32FC1)

    def opencv():
        und = cv2.remap(image_np, *maps, cv2.INTER_LINEAR)
        return cv2.warpPerspective(und, M, (c, r), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)

    import time
    opencv()
    t0 = time.perf_counter()
    for _ in range(20):
        opencv()
    cv_s = (time.perf_counter() - t0) / 20
    rows.append({"work": f"BEV warp 1280x720 -> {c}x{r}", "ms": t["median_s"] * 1e3, "per_s": 1 / t["median_s"],
                 "baseline": "cv2 remap+warpPerspective", "baseline_ms": cv_s * 1e3, "ratio": cv_s / t["median_s"]})

    tile = jax.jit(lambda im: tile_frame(camera, im, tiles))
    t = time_call(tile, image)
    n = tiles.grid_shape[0] * tiles.grid_shape[1]
    rows.append({"work": f"tile frame ({n} patches 40x40)", "ms": t["median_s"] * 1e3,
                 "per_s": n / t["median_s"], "unit": "patches/s"})

    frames = jnp.asarray(np.stack([np.roll(image_np, 7 * i, axis=1) for i in range(args.frames)]))
    for num in args.pairs:
        index = jnp.asarray(rng.integers(0, args.frames, num))
        cams = jnp.asarray(rng.uniform([-0.5, -0.5, -0.3], [0.5, 0.5, 0.3], (num, 3)), jnp.float32)
        grounds = jnp.asarray(np.column_stack([rng.uniform(1, 4, num), rng.uniform(-1.5, 1.5, num),
                                               rng.uniform(-np.pi, np.pi, num)]), jnp.float32)
        f = jax.jit(lambda fr, i, c2, g: project_patches_from_frames(camera, fr, i, c2, g, patch))
        t = time_call(f, frames, index, cams, grounds)
        rows.append({"work": f"P(s1, s2) x {num} pairs over {args.frames} frames", "ms": t["median_s"] * 1e3,
                     "per_s": num / t["median_s"], "unit": "patches/s"})
    report("projection", rows, ["work", "ms", "per_s", "unit", "baseline_ms", "ratio"], args.out)


if __name__ == "__main__":
    main()
