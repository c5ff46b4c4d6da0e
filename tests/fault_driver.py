"""Test driver: ``scripts/train.py`` with one fault injected (used by tests/test_faults.py).

    NERFVOL_TEST_FAULT=kill_in_write:K python tests/fault_driver.py --config ... --out ...

``NERFVOL_TEST_FAULT`` is read here and only here (the library has no test hooks):

- ``kill_in_write:K``: the K-th checkpoint write of this process writes half of its bytes to
  the temporary file, flushes and fsyncs them, then the process SIGKILLs itself: a crash in
  the middle of a checkpoint write, deterministically.
- ``enospc:K``: the K-th checkpoint write fails with ``OSError(ENOSPC)``, as on a full disk.
- ``pause_in_write:K``: before the K-th checkpoint write, the process creates the file
  ``paused`` in its working folder and waits until that file is removed: a run held at a
  known point (mid-run, its run folder owned) for as long as a test needs it.

Everything else is the real main job: this calls ``scripts/train.py`` as ``__main__``.
"""

from __future__ import annotations

import errno
import io
import os
import runpy
import signal
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _install(fault: str) -> None:
    kind, _, k = fault.partition(":")
    if kind not in ("kill_in_write", "enospc", "pause_in_write") or not k.isdigit():
        raise SystemExit(f"fault_driver: bad NERFVOL_TEST_FAULT {fault!r}")
    target = int(k)
    real_savez = np.savez
    calls = [0]

    def savez(file, *args, **kwargs):  # checkpoints are the only np.savez writer of the job
        calls[0] += 1
        if calls[0] != target:
            return real_savez(file, *args, **kwargs)
        if kind == "enospc":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        if kind == "pause_in_write":
            flag = Path("paused")
            flag.touch()
            while flag.exists():
                time.sleep(0.01)
            return real_savez(file, *args, **kwargs)
        buf = io.BytesIO()
        real_savez(buf, *args, **kwargs)
        data = buf.getvalue()
        file.write(data[: len(data) // 2])
        file.flush()
        os.fsync(file.fileno())
        os.kill(os.getpid(), signal.SIGKILL)

    np.savez = savez


if __name__ == "__main__":
    if os.environ.get("NERFVOL_TEST_FAULT"):
        _install(os.environ["NERFVOL_TEST_FAULT"])
    sys.argv = [str(ROOT / "scripts" / "train.py"), *sys.argv[1:]]
    runpy.run_path(sys.argv[0], run_name="__main__")
