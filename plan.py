"""Drive the arc planner closed loop in a simulated world: `python plan.py --world campus --run RUN --out DIR`.

The same as `vrlpap plan ...` (sim/commands/plan.py); run `python plan.py --help` for the options.
"""

import sys

from vrlpap_jax.cli import main

if __name__ == "__main__":
    sys.exit(main(["plan", *sys.argv[1:]]))
