"""Command-line argument helpers shared by every subcommand: checked numbers, one-line errors, --out.

Numbers typed on the command line are refused by argparse itself, before any work, with the flag,
the value and the allowed range in one line (`argument --num: expected an integer >= 1, got '-5'`).
Every command's output follows one rule: an existing output (a file, or a directory that is not
empty) is refused unless `--overwrite` is given; `--overwrite` lets the command replace what it
writes there (it never empties a directory of other files).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from vrlpap_jax.errors import VrlpapError


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr (no usage block) and exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _number_type(kind: type, expected: str, ok):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if (isinstance(value, float) and not math.isfinite(value)) or not ok(value):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value

    parse.__name__ = expected  # argparse names the type in some messages
    return parse


positive_int = _number_type(int, "an integer >= 1", lambda v: v >= 1)
non_negative_int = _number_type(int, "an integer >= 0", lambda v: v >= 0)
odd_positive_int = _number_type(int, "an odd integer >= 1", lambda v: v >= 1 and v % 2 == 1)
positive_float = _number_type(float, "a number > 0", lambda v: v > 0)
non_negative_float = _number_type(float, "a number >= 0", lambda v: v >= 0)
finite_float = _number_type(float, "a finite number", lambda v: True)
duration_s = _number_type(float, "a positive duration in seconds", lambda v: v > 0)


# --------------------------------------------------------------------------- outputs


def add_overwrite_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing output (default: an existing --out is refused)")


def output_exists(path: Path) -> bool:
    """A file, or a directory with anything in it (an empty directory made beforehand is no output)."""
    path = Path(path)
    if path.is_dir():
        return any(path.iterdir())
    return path.exists()


def check_output(path: Path, overwrite: bool, flag: str = "--out", also: tuple[Path, ...] = (),
                 other_choice: str = "", file: bool = False) -> None:
    """Refuses an existing output (or one of the files written beside it) unless overwrite;
    file: the output is a file, so a directory there is refused even with overwrite."""
    if file and Path(path).is_dir():
        raise VrlpapError(f"{flag} {path}: is a directory; expected the path of the file to write")
    if overwrite:
        return
    for p in (Path(path), *also):
        if output_exists(p):
            kind = "directory" if p.is_dir() else "file"
            raise VrlpapError(f"{flag} {p}: this {kind} already exists; pass --overwrite to replace it{other_choice} "
                              "or choose another path")

