"""Where a result came from: the source commit, recorded next to reports and benchmark figures."""

from __future__ import annotations

import subprocess
from pathlib import Path


def git_commit(where: str | Path | None = None) -> str:
    """The short commit of the checkout holding `where` (default: this package), with "+changes" when
    tracked files differ from it, or "unknown" outside a git checkout (an installed wheel)."""
    where = Path(where) if where is not None else Path(__file__).resolve().parent
    cwd = where if where.is_dir() else where.parent
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True,
                                cwd=cwd).stdout.strip()
        changed = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                                 text=True, check=True, cwd=cwd).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return f"{commit}+changes" if changed else commit
