"""Figure: a lap's reference with one string-pulling pass (before 2026-12-20) and with the passes
repeated until none drops a point (`sim.demos.demonstrator.string_pull`), over the hidden cost.

    python -m sim.eval.reference_figure --out docs/evaluation/reference_straight.png [--world-seed 4242]
"""

from __future__ import annotations

import argparse
import contextlib
import functools
from pathlib import Path

import numpy as np

import sim.demos.demonstrator as demonstrator
from sim.config import load_experiment_config
from sim.eval.episode import closed_loop_config
from sim.eval.evaluation import driving_experiment
from sim.eval.figures import pyplot, save_figure
from vrlpap_jax.geometry import polyline_length


@contextlib.contextmanager
def one_pull_pass():
    """The demonstrator's string pulling as it was: a single greedy pass."""
    repeated = demonstrator.string_pull
    demonstrator.string_pull = functools.partial(repeated, max_passes=1)
    try:
        yield
    finally:
        demonstrator.string_pull = repeated


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--world-seed", type=int, default=4242, help="the lap is of park seed world-seed + 3")
    args = p.parse_args(argv)
    config = closed_loop_config(load_experiment_config("default", ["eval.texture_seed=3"]))
    with one_pull_pass():
        world, (before,), _, _ = driving_experiment(config, "extended", args.world_seed)
    _, (now,), _, _ = driving_experiment(config, "extended", args.world_seed)
    grid = demonstrator.cost_grid(world, config.sim.demonstrator)
    x0, y0 = grid.origin_m
    extent = [x0, x0 + grid.shape[1] * grid.cell_m, y0, y0 + grid.shape[0] * grid.cell_m]
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 6.2))
    for ax, name, task in zip(axes, ("one pass (before)", "passes until none drops a point (now)"), (before, now),
                              strict=True):
        ax.imshow(np.where(grid.forbidden, np.nan, grid.cost), origin="lower", extent=extent, cmap="viridis")
        ax.plot(*task.reference.T, "w-", lw=1.2)
        ax.set_title(f"reference, {name}\n{polyline_length(task.reference):.0f} m, hidden cost "
                     f"{demonstrator.path_cost(grid, task.reference):.0f}", fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"Lap of park seed {args.world_seed + 3}: hidden cost per metre (dirt < grass < mulch), "
                 "obstacles white", fontsize=10)
    print(f"wrote {save_figure(fig, args.out, dpi=70)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
