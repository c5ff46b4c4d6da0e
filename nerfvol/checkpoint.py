"""Checkpoints of a training run: atomic save, load into a template, rotation.

- ``save`` writes atomically (temporary file in the same folder, flush, fsync, rename, fsync of
  the folder): a crash or a full disk in the middle of a save leaves the previous checkpoint
  loadable, and no reader ever sees a half-written file under a checkpoint's name; a write
  that fails (``ENOSPC``, read-only folder, ...) is a ``CheckpointError`` naming the file and
  the cause, with the temporary file removed (a process killed mid-write can leave a
  ``.step_<N>.npz.tmp-<pid>`` file, which no reader ever opens);
- ``load`` restores into the pytree structure (and dtypes) of a template state and refuses a
  checkpoint whose shapes do not match;
- ``Rotation`` is the run folder's policy: ``checkpoints/step_<N>.npz``, the newest ``keep``
  kept.

A checkpoint damaged after it was written (truncated by a copy, a bad disk: anything ``save``
cannot prevent) is never trusted and never deleted:

- ``load`` and ``meta`` raise ``CheckpointError`` naming the file and saying it is damaged
  (every array is read and its CRC checked, so a flipped byte is found too);
- ``latest`` returns the newest *intact* checkpoint and warns (``DamagedCheckpoint``, one line)
  for each newer damaged one; with checkpoints present but none intact it raises;
- ``Rotation`` (the run's one writer: see ``nerfvol.runlock``) moves damaged files into
  ``checkpoints/damaged/`` when it starts, with a warning, so that a resumed run neither
  overwrites them nor counts them among the ``keep`` it keeps: every intact checkpoint and
  every damaged file stay on disk.
"""

from __future__ import annotations

import errno
import json
import os
import re
import struct
import warnings
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


class CheckpointError(RuntimeError):
    """A checkpoint cannot be read or does not fit the model; the message says why."""


class DamagedCheckpoint(UserWarning):
    """A checkpoint file is damaged and is passed over (the message names it and the cause)."""


_NAME = re.compile(r"step_(\d+)\.npz")
# What reading a file that is not a complete checkpoint raises (truncated: EOFError or
# BadZipFile; a flipped byte: BadZipFile "Bad CRC-32"; other bytes: ValueError, KeyError, ...).
_DAMAGE = (EOFError, zipfile.BadZipFile, ValueError, KeyError, TypeError, struct.error)


def _os_error(e: OSError) -> str:
    name = errno.errorcode.get(e.errno, "") if e.errno else ""
    return f"{e.strerror or e}" + (f" ({name})" if name else "")


def save(path: str | Path, state, config: dict, extra: dict | None = None) -> Path:
    """Write ``state`` atomically: temp file in the same folder, flush + fsync, then rename.

    ``config`` and the ``extra`` keys are stored as JSON metadata (see :func:`meta`).
    Any ``OSError`` while writing (disk full ``ENOSPC``, quota, read-only or missing folder)
    raises ``CheckpointError`` naming the file and the cause; the temporary file is removed
    and nothing under ``path`` (nor any other checkpoint) has changed.
    """
    path = Path(path)
    leaves = jax.tree_util.tree_leaves(jax.device_get(state))
    arrays = {f"leaf_{i:04d}": np.asarray(x) for i, x in enumerate(leaves)}
    arrays["meta"] = np.frombuffer(
        json.dumps({**(extra or {}), "config": config, "num_leaves": len(leaves)}).encode(),
        np.uint8,
    )
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as e:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise CheckpointError(
            f"cannot write checkpoint {path}: {_os_error(e)}; existing checkpoints are unchanged"
        ) from e
    try:  # make the rename itself durable
        dir_fd = os.open(path.parent, os.O_RDONLY)
        os.fsync(dir_fd)
        os.close(dir_fd)
    except OSError:
        pass
    return path


def load(path: str | Path, template) -> tuple[object, dict]:
    """Restore a state saved by ``save`` into the structure of ``template``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    meta, leaves = _read(path)
    treedef = jax.tree_util.tree_structure(template)
    ref = jax.tree_util.tree_leaves(template)
    if len(ref) != len(leaves) or any(
        np.shape(a) != np.shape(b) for a, b in zip(ref, leaves, strict=True)
    ):
        raise CheckpointError(
            f"checkpoint {path} does not match this config's model/optimiser shapes"
        )
    restored = [jnp.asarray(x, dtype=np.asarray(r).dtype) for x, r in zip(leaves, ref, strict=True)]
    return jax.tree_util.tree_unflatten(treedef, restored), meta


def _read(path: Path) -> tuple[dict, list]:
    """``(meta, leaves)`` of a checkpoint, every array read (zip CRCs checked); a file that is
    not a complete checkpoint is a ``CheckpointError`` saying it is damaged."""
    try:
        # Our own handle: np.load leaves its own open when the zip cannot be parsed.
        with open(path, "rb") as fh, np.load(fh) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            leaves = [z[f"leaf_{i:04d}"] for i in range(int(meta["num_leaves"]))]
    except _DAMAGE as e:
        raise CheckpointError(
            f"checkpoint {path} is damaged (not a complete checkpoint file: "
            f"{type(e).__name__}: {e})"
        ) from None
    except FileNotFoundError:
        raise
    except OSError as e:
        raise CheckpointError(f"cannot read checkpoint {path}: {_os_error(e)}") from None
    return meta, leaves


def step_of(path: str | Path) -> int:
    """The step in a checkpoint's file name ``step_<N>.npz``."""
    m = _NAME.fullmatch(Path(path).name)
    if m is None:
        raise ValueError(f"{path} is not a checkpoint name (step_<N>.npz)")
    return int(m.group(1))


def meta(path: str | Path) -> dict:
    """The metadata (``config``, ...) saved with a checkpoint; ``CheckpointError`` if the file
    is damaged (the arrays are read too, to check it)."""
    return _read(Path(path))[0]


def checkpoints(run_dir: str | Path) -> list[Path]:
    """Every ``run_dir/checkpoints/step_<N>.npz``, oldest first (other names are ignored)."""
    folder = Path(run_dir, "checkpoints")
    found = [p for p in folder.glob("step_*.npz") if _NAME.fullmatch(p.name)]
    return sorted(found, key=step_of)


def damage(path: str | Path) -> str | None:
    """Why ``path`` is not an intact checkpoint (None: it is, or it has gone: rotated away)."""
    try:
        _read(Path(path))
    except FileNotFoundError:
        return None
    except CheckpointError as e:
        return str(e)
    return None


def latest(run_dir: str | Path) -> Path | None:
    """The newest intact checkpoint in ``run_dir/checkpoints`` (None if there is none at all).

    Each newer damaged one gets a ``DamagedCheckpoint`` warning naming it; checkpoints that are
    all damaged are a ``CheckpointError``. Nothing is moved or deleted (see ``Rotation``)."""
    damaged = []
    for path in reversed(checkpoints(run_dir)):
        why = damage(path)
        if why is None and path.is_file():
            for bad in damaged:
                # stacklevel 1: one location, so a repeat of the same message is shown once
                msg = f"{bad}; using the newest intact one, {path}"
                warnings.warn(msg, DamagedCheckpoint, stacklevel=1)
            return path
        if why is not None:
            damaged.append(why)
    if damaged:
        raise CheckpointError(
            f"no intact checkpoint in {Path(run_dir, 'checkpoints')}: " + "; ".join(damaged)
        )
    return None


class Rotation:
    """Save ``run_dir/checkpoints/step_<N>.npz`` and keep the newest ``keep`` of them."""

    def __init__(self, run_dir: str | Path, config: dict, keep: int = 2, extra: dict | None = None):
        self.dir = Path(run_dir) / "checkpoints"
        self.config = config
        self.keep = keep
        self.extra = extra
        self._set_aside_damaged()

    def _set_aside_damaged(self) -> None:
        """Move damaged checkpoints to ``checkpoints/damaged/`` (kept, never overwritten by a
        later save nor counted among the ``keep`` newest), with a warning each."""
        for path in checkpoints(self.dir.parent):
            why = damage(path)
            if why is None:
                continue
            aside = self.dir / "damaged" / path.name
            n = 1
            while aside.exists():
                aside, n = self.dir / "damaged" / f"{path.stem}.{n}.npz", n + 1
            try:
                aside.parent.mkdir(exist_ok=True)
                os.replace(path, aside)
            except OSError as e:
                raise CheckpointError(f"{why}; cannot move it aside: {_os_error(e)}") from None
            msg = f"moved the damaged checkpoint {path} to {aside} (kept, never used)"
            warnings.warn(msg, DamagedCheckpoint, stacklevel=1)

    def __call__(self, state) -> Path:
        step = int(state.step)
        try:
            path = save(self.dir / f"step_{step:09d}.npz", state, self.config, self.extra)
        except CheckpointError as e:
            prev = next(
                (p for p in reversed(checkpoints(self.dir.parent)) if damage(p) is None), None
            )
            kept = f"the previous checkpoint {prev} is intact" if prev else "no earlier checkpoint"
            raise CheckpointError(f"{e} ({kept})") from e.__cause__
        older = [p for p in checkpoints(self.dir.parent) if step_of(p) < step]
        for old in older[: max(len(older) - (self.keep - 1), 0)]:
            old.unlink()
        # Temporary files of a writer that was killed mid-save (one writer per run folder, held
        # by nerfvol.runlock, and this save has finished, so any left are stale; none was ever
        # readable by its name).
        for stale in self.dir.glob(".step_*.npz.tmp-*"):
            stale.unlink(missing_ok=True)
        return path
