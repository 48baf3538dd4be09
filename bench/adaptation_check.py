"""Issue 13 item 5, checked as a new user would: does fine-tuning on 3 novel demos keep what the model knew?

    python -m bench.adaptation_check --photos ../shared/data/terrain_patches --out /tmp/adapt [--config tiny]

1. campus demos textured with the five real photo classes (pavers, concrete, brick, grass, mulch
   from --photos; read from there, never copied), a model trained on them (`before`);
2. 3 demos of <= 20 s in campus-novel, the novel terrain textured with scikit-image's gravel
   photo and a hidden cost of 10; fine-tuned from `before` three ways:
   `plain` (--init only, the issue's check), `replay` (--init with the old demos replayed,
   train.replay_share of the triplets), `frozen_replay` (replay and f_vis frozen: no vis phase),
   `anchored_replay` (replay, the replayed ground anchored to `before`'s costs with the main job's
   train.anchor_weight);
3. every run scores the real photos of each class and the novel texture's patches
   (`vrlpap_jax.inference`, as `vrlpap cost` does); per run: the mean cost per class, Kendall
   tau of the known classes against `before`, and whether the novel terrain costs more than
   every sidewalk class (pavers, concrete, brick).
Writes OUT/adaptation.json and prints a table. No ground truth is used in training; the photo
class names are only read to group the scores.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

PHOTO_CLASSES = ("pavers", "concrete", "brick", "grass", "mulch")
SIDEWALKS = ("pavers", "concrete", "brick")


def photo_patches(folder: Path, size_px: int) -> np.ndarray:
    from sim.world.textures import list_images
    from vrlpap_jax.inference import resize_patches
    from vrlpap_jax.io.images import read_image

    return resize_patches([read_image(p) for p in list_images(folder)], size_px)


def novel_patches(size_px: int, count: int = 25, seed: int = 0) -> np.ndarray:
    """Patches of the novel terrain's texture (the gravel photo), 0.4 m of ground like a patch."""
    from sim.world.textures import default_texture
    from vrlpap_jax.inference import resize_patches

    texture = default_texture("novel", 512, 0.01)
    rng = np.random.default_rng(seed)
    corners = rng.integers(0, 512 - 40, (count, 2))
    return resize_patches([texture[r:r + 40, c:c + 40] for r, c in corners], size_px)


def scores(run_dir: Path, patches: dict[str, np.ndarray]) -> dict[str, float]:
    import jax
    import jax.numpy as jnp

    from vrlpap_jax.inference import load_run

    run = load_run(run_dir)
    cost = jax.jit(run.cost)
    return {k: float(np.mean(np.asarray(cost(run.params, jnp.asarray(v))))) for k, v in patches.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--photos", type=Path, required=True, help="folder with pavers/ concrete/ brick/ grass/ mulch/")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--config", default="tiny")
    p.add_argument("--demos", type=int, default=8, help="campus training demos")
    p.add_argument("--adapt-steps", type=int, default=None, help="fine-tuning steps per phase (default eval's)")
    args = p.parse_args(argv)

    from sim.config import load_experiment_config
    from sim.demos.obstacle_checks import demo_obstacle_checks
    from sim.eval.evaluation import simulate_demos
    from sim.eval.quality import kendall_tau
    from vrlpap_jax.training import train

    config = load_experiment_config(args.config)
    terrain = tuple(f"{c}={args.photos / c}" for c in PHOTO_CLASSES)
    base = dataclasses.replace(config, sim=dataclasses.replace(config.sim, terrain=terrain))
    novel = dataclasses.replace(base, sim=dataclasses.replace(base.sim, costs=("novel=10",)))
    args.out.mkdir(parents=True, exist_ok=True)
    demos, worlds = simulate_demos(base, "campus", args.demos, 11)
    adapt, adapt_worlds = simulate_demos(novel, "campus-novel", 3, 17, 20.0)
    train(base, demos, args.out / "before", is_free=demo_obstacle_checks(demos, worlds))
    tune = dataclasses.replace(config.train, vis_steps=args.adapt_steps or config.eval.adapt_steps,
                               cost_steps=args.adapt_steps or config.eval.adapt_cost_steps)
    checks = demo_obstacle_checks([*adapt, *demos], {**adapt_worlds, **worlds})
    main_job_anchor = load_experiment_config("default").train.anchor_weight  # the tiny config leaves it off
    variants = {"plain": (tune, ()), "replay": (tune, demos),
                "frozen_replay": (dataclasses.replace(tune, vis_steps=0), demos),
                "anchored_replay": (dataclasses.replace(tune, anchor_weight=main_job_anchor), demos)}
    for name, (train_config, replay) in variants.items():
        train(dataclasses.replace(base, train=train_config), adapt, args.out / name, init_run=args.out / "before",
              replay_demos=replay, is_free=checks)
    size = base.tiles.patch.size_px
    patches = {c: photo_patches(args.photos / c, size) for c in PHOTO_CLASSES} | {"novel": novel_patches(size)}
    result = {"driving_s": {"train": float(sum(d.duration_s for d in demos)),
                            "adapt": float(sum(d.duration_s for d in adapt))}}
    before = scores(args.out / "before", patches)
    result["before"] = before
    print(f"{'run':14s} " + " ".join(f"{c:>9s}" for c in patches) + "  tau_known  novel>sidewalks")
    for name in ("before", *variants):
        s = before if name == "before" else scores(args.out / name, patches)
        tau = kendall_tau([s[c] for c in PHOTO_CLASSES], [before[c] for c in PHOTO_CLASSES])
        novel_dearer = bool(s["novel"] > max(s[c] for c in SIDEWALKS))
        result[name] = {"costs": s, "tau_known_vs_before": tau, "novel_dearer_than_sidewalks": novel_dearer}
        print(f"{name:14s} " + " ".join(f"{s[c]:9.2f}" for c in patches) + f"  {tau:9.2f}  {novel_dearer}")
    (args.out / "adaptation.json").write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
