"""Interrupted work cleans up after itself: SIGTERM unwinds like Ctrl-C, staging folders are removed.

`terminate_as_interrupt()` turns SIGTERM into KeyboardInterrupt for the duration of a command, so
the `finally` blocks that remove staging folders run for `kill PID` as they do for Ctrl-C.
SIGKILL cannot be caught: `remove_stale` (called by `demos` and `import-bag` on start)
removes the staging folders and atomic-write temps left by earlier runs whose process is gone
(their names carry the PID).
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


# What interrupted runs leave: staging folders (.staging-PID) and atomic-write temps
# (.NAME.pidPID.<mkstemp suffix>.tmp).
STALE = re.compile(r"^\.(?:staging-(\d+)|.+\.pid(\d+)\..*\.tmp)$")


def remove_stale(parent: Path) -> list[Path]:
    """Removes the staging folders and temp files in `parent` of processes that no longer run."""
    removed = []
    if not Path(parent).is_dir():
        return removed
    for path in Path(parent).iterdir():
        m = STALE.match(path.name)
        if m and not _process_alive(int(m.group(1) or m.group(2))):
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
            removed.append(path)
    return removed


def fresh_staging_dir(parent: Path) -> Path:
    """An empty `parent/.staging-PID` (what dead runs left in parent removed first); the caller
    removes it in a `finally` (which Ctrl-C and, under terminate_as_interrupt, SIGTERM run)."""
    parent = Path(parent)
    parent.mkdir(parents=True, exist_ok=True)
    remove_stale(parent)
    path = parent / f".staging-{os.getpid()}"
    shutil.rmtree(path, ignore_errors=True)
    path.mkdir()
    return path
