"""Interrupted work cleans up after itself: SIGTERM unwinds like Ctrl-C, staging folders are removed.

`terminate_as_interrupt()` turns SIGTERM into KeyboardInterrupt for the duration of a command, so
the `finally` blocks that remove staging folders run for `kill PID` as they do for Ctrl-C.
SIGKILL cannot be caught: `staging_dir` also removes, when it starts, the staging folders left by
earlier runs whose process is gone (their name carries the PID).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import threading
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be set from the main thread
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's live process
    return True


def remove_stale_staging(parent: Path, prefix: str) -> list[Path]:
    """Removes `parent/{prefix}PID*` folders of processes that no longer run; returns them."""
    pattern = re.compile(re.escape(prefix) + r"(\d+)")
    removed = []
    if not parent.is_dir():
        return removed
    for path in parent.iterdir():
        m = pattern.match(path.name)
        if m and path.is_dir() and not _process_alive(int(m.group(1))):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


@contextlib.contextmanager
def staging_dir(parent: Path, prefix: str = ".staging-") -> Iterator[Path]:
    """`parent/{prefix}PID`: made empty on entry (stale ones of dead runs removed), removed on exit."""
    parent = Path(parent)
    parent.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(parent, prefix)
    path = parent / f"{prefix}{os.getpid()}"
    shutil.rmtree(path, ignore_errors=True)
    path.mkdir()
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)
