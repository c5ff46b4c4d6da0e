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
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


class CheckpointError(RuntimeError):
    """A checkpoint cannot be read or does not fit the model; the message says why."""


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
    with np.load(path) as z:
        meta = json.loads(bytes(z["meta"]).decode())
        leaves = [z[f"leaf_{i:04d}"] for i in range(meta["num_leaves"])]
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


def step_of(path: str | Path) -> int:
    """The step in a checkpoint's file name ``step_<N>.npz``."""
    return int(Path(path).stem.split("_", 1)[1])


def meta(path: str | Path) -> dict:
    """The metadata (``config``, ...) saved with a checkpoint, without loading the arrays."""
    with np.load(path) as z:
        return json.loads(bytes(z["meta"]).decode())


def latest(run_dir: str | Path) -> Path | None:
    """The checkpoint with the highest step in ``run_dir/checkpoints`` (None if there is none)."""
    ckpts = sorted(Path(run_dir, "checkpoints").glob("step_*.npz"), key=step_of)
    return ckpts[-1] if ckpts else None


class Rotation:
    """Save ``run_dir/checkpoints/step_<N>.npz`` and keep the newest ``keep`` of them."""

    def __init__(self, run_dir: str | Path, config: dict, keep: int = 2, extra: dict | None = None):
        self.dir = Path(run_dir) / "checkpoints"
        self.config = config
        self.keep = keep
        self.extra = extra

    def __call__(self, state) -> Path:
        step = int(state.step)
        try:
            path = save(self.dir / f"step_{step:09d}.npz", state, self.config, self.extra)
        except CheckpointError as e:
            prev = latest(self.dir.parent)
            kept = f"the previous checkpoint {prev} is intact" if prev else "no earlier checkpoint"
            raise CheckpointError(f"{e} ({kept})") from e.__cause__
        older = sorted(p for p in self.dir.glob("step_*.npz") if step_of(p) < step)
        for old in older[: max(len(older) - (self.keep - 1), 0)]:
            old.unlink()
        # Temporary files of a writer that was killed mid-save (one writer per run folder, and
        # this save has finished, so any left are stale; none was ever readable by its name).
        for stale in self.dir.glob(".step_*.npz.tmp-*"):
            stale.unlink(missing_ok=True)
        return path
