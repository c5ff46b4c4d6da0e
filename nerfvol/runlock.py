"""One writer per run folder: an advisory lock that a killed process cannot leave behind.

``hold(run_dir)`` takes an exclusive ``fcntl.flock`` on ``run_dir/.lock`` for the length of a
``with`` block and writes the owner into the file (pid, host, command, start time); a second
writer, in this process or another, gets ``RunFolderBusy`` at once (no waiting), with a
message that names the owner. The kernel releases a ``flock`` when its file is closed, so a
process that dies in any way (SIGKILL included) frees the folder: the file itself stays (its
text then names a process that has gone; the next owner overwrites it) and is never deleted,
because deleting a lock file races with a process that has it open.

``flock`` is reliable on local file systems; over NFS it depends on the server (Linux maps it
to POSIX locks there). The lock is advisory: it keeps out nerfvol's writers
(``nerfvol.experiment.run``), not a user's ``rm``.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import shlex
import socket
import sys
from pathlib import Path

NAME = ".lock"


class RunFolderBusy(RuntimeError):
    """The run folder is held by another writer; the message names it."""


def owner(run_dir: str | Path) -> dict | None:
    """What the lock file says about its (last) owner, or None if it says nothing readable."""
    try:
        return json.loads(Path(run_dir, NAME).read_text())
    except (OSError, ValueError):
        return None


def _describe(info: dict | None) -> str:
    if not info:
        return "another process (its lock file names no owner yet)"
    return (
        f"pid {info.get('pid')} on {info.get('host')} since {info.get('since')} "
        f"({info.get('command')})"
    )


@contextlib.contextmanager
def hold(run_dir: str | Path):
    """Own ``run_dir`` (created if missing) for the ``with`` block; ``RunFolderBusy`` if
    another writer owns it."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise NotADirectoryError(f"run folder {run_dir} exists and is not a folder")
    run_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(run_dir / NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunFolderBusy(
                f"run folder {run_dir} is in use by {_describe(owner(run_dir))}: one writer "
                f"at a time; wait for it to finish (or stop it), or choose another --out"
            ) from None
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "command": shlex.join(sys.argv) if sys.argv and sys.argv[0] else sys.executable,
            "since": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        yield info
    finally:
        os.close(fd)  # releases the lock (if taken)
