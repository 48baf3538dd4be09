"""Train f_vis and J_c from demonstrations: the same as `vrlpap train ...`.

    python train.py --demos DEMOS_DIR --out runs/my_run --config tiny
"""

import sys

from vrlpap_jax.cli import main

if __name__ == "__main__":
    sys.exit(main(["train", *sys.argv[1:]]))
