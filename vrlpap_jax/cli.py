"""The `vrlpap` command line. Subcommands are plugins found through the "vrlpap.commands" entry
point group (pyproject.toml), so robot-side and world-side packages each bring their own."""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points

from vrlpap_jax.errors import VrlpapError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vrlpap", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for ep in sorted(entry_points(group="vrlpap.commands"), key=lambda e: e.name):
        ep.load()(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except VrlpapError as e:
        print(f"vrlpap {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vrlpap {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
