"""The `vrlpap` command line. Subcommands are plugins found through the "vrlpap.commands" entry
point group (pyproject.toml), so robot-side and world-side packages each bring their own."""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points

from vrlpap_jax.arguments import OneLineParser
from vrlpap_jax.errors import VrlpapError
from vrlpap_jax.interrupt import terminate_as_interrupt


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="vrlpap", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=OneLineParser)
    for ep in sorted(entry_points(group="vrlpap.commands"), key=lambda e: e.name):
        ep.load()(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # --help (0) or a refused argument (2, one line already printed)
        return e.code if isinstance(e.code, int) else 2
    try:
        with terminate_as_interrupt():  # SIGTERM unwinds like Ctrl-C: staging folders are removed
            return int(args.run(args) or 0)
    except VrlpapError as e:
        print(f"vrlpap {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a path the user gave that cannot be read or written (permissions, a full disk)
        print(f"vrlpap {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vrlpap {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
