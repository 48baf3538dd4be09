"""A picture per demo for people to look at: the driven path over the terrain map, the planned
route and the straight line it avoided, and a few camera frames along the way."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sim.demos.demonstrator import Episode
from sim.world.worlds import World, legend_image, world_image, world_to_image_px
from vrlpap_jax.io.atomic import atomic_write_bytes

PX_PER_M = 12.0  # map resolution of the picture


def demo_figure(world: World, true_poses: np.ndarray, episode: Episode, frames: Sequence[np.ndarray],
                frame_times_s: Sequence[float] = (), title: str = ""):
    """A matplotlib Figure: map (left) with route, straight line and driven path; frames (right)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    # Crop the map to the demo's surroundings (plus 3 m).
    pts = np.concatenate([true_poses[:, :2], episode.route.points, episode.start_xy[None], episode.goal_xy[None]])
    lo, hi = pts.min(0) - 3.0, pts.max(0) + 3.0
    image = world_image(world, PX_PER_M)
    a = np.round(world_to_image_px(world, np.array([lo[0], hi[1]]), PX_PER_M)).astype(int)
    b = np.round(world_to_image_px(world, np.array([hi[0], lo[1]]), PX_PER_M)).astype(int)
    a = np.clip(a, 0, [image.shape[1] - 1, image.shape[0] - 1])
    b = np.clip(b, a + 1, [image.shape[1], image.shape[0]])
    crop = image[a[1]:b[1], a[0]:b[0]]

    def px(xy):
        return world_to_image_px(world, xy, PX_PER_M) - a

    n = len(frames)
    frame_rows = max(1, (n + 1) // 2)
    fig = plt.figure(figsize=(13, 6.5), dpi=100)
    grid = fig.add_gridspec(frame_rows + 1, 3, width_ratios=[2, 1, 1], height_ratios=[1] * frame_rows + [1.2])
    ax = fig.add_subplot(grid[:, 0])
    ax.imshow(crop)
    for xy, style, label in ((np.stack([episode.start_xy, episode.goal_xy]), "r--", "straight line (avoided)"),
                             (episode.route.points, "w:", "planned route"),
                             (true_poses[:, :2], "b-", "driven (true pose)")):
        p = px(xy)
        ax.plot(p[:, 0], p[:, 1], style, lw=2, label=label)
    for xy, marker, label in ((episode.start_xy, "go", "start"), (episode.goal_xy, "r*", "goal")):
        p = px(xy)
        ax.plot(p[0], p[1], marker, ms=12, mec="k", label=label)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.8)
    ax.set_title(title or f"{world.name}: route cost {episode.route.cost:.2f} vs straight {episode.straight_cost:.2f}",
                 fontsize=10)
    ax.set_xticks([])
    ax.set_yticks([])
    for i, frame in enumerate(frames):
        f = fig.add_subplot(grid[i // 2, 1 + i % 2])
        f.imshow(frame)
        f.set_xticks([])
        f.set_yticks([])
        if i < len(frame_times_s):
            f.set_title(f"t = {frame_times_s[i]:.1f} s", fontsize=9)
    classes = fig.add_subplot(grid[frame_rows, 1:])
    classes.imshow(legend_image(world))
    classes.set_title("terrain classes and hidden costs per metre", fontsize=9)
    classes.axis("off")
    fig.tight_layout()
    return fig


def demo_picture(demo_dir: str | Path, world: World, true_poses: np.ndarray, episode: Episode,
                 frames: Sequence[np.ndarray], frame_times_s: Sequence[float] = ()) -> Path:
    """Writes demo_dir/picture.png (atomically) and returns its path."""
    import io

    import matplotlib.pyplot as plt

    fig = demo_figure(world, np.asarray(true_poses), episode, frames, frame_times_s, title=Path(demo_dir).name)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return atomic_write_bytes(Path(demo_dir) / "picture.png", buf.getvalue())
