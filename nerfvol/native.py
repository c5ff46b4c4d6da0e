"""The fused CPU compositing kernel: build it, load it, say whether it is in use.

:func:`nerfvol.composite.composite` on the CPU runs its medium (the interval terms, the
depth moment, the transmittances, the weights and every sum over samples, forward and
reverse) in one C++ kernel, ``nerfvol/_native/composite.cc``, called through XLA's FFI.
XLA's CPU backend cannot fuse across a cumulative sum, so the pure-JAX kernel writes and
re-reads several ``[rays, n]`` arrays that the fused kernel keeps in cache
(``benchmarks/composite.json``).
Both kernels compute the same function; tests/test_native.py holds them to each other,
values and gradients, from ordinary to extreme scales (the rest of the suite, the extremes
matrix and the float64 references included, runs on whichever kernel the machine uses).

The kernel is compiled on first use with the machine's C++ compiler (``$CXX``, else
``c++``; about 10 s) against the XLA FFI headers that ship with jaxlib, and cached under
``$NERFVOL_CACHE`` (default ``~/.cache/nerfvol``), keyed by the source, the compiler
command, jaxlib's version and the CPU; an existing build is loaded in milliseconds.

``NERFVOL_NATIVE`` chooses:

- ``auto`` (default): use the kernel if it builds; if not, warn once (with the compiler's
  message) and use the pure-JAX kernel, which gives the same results more slowly;
- ``0`` (or ``off``): never build or use it;
- ``1`` (or ``require``): raise if it cannot be built (what CI sets, so that a broken build
  fails the tests instead of silently testing the fallback).

Other platforms (GPU) always get the pure-JAX kernel: the FFI target is CPU-only and
``composite`` picks per platform at lowering time.
"""

from __future__ import annotations

import contextlib
import contextvars
import ctypes
import hashlib
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import threading
import warnings
from pathlib import Path

__all__ = ["ENV", "SOURCE", "TARGETS", "disabled", "enabled", "library_path", "mode", "status"]

ENV = "NERFVOL_NATIVE"
SOURCE = Path(__file__).resolve().parent / "_native" / "composite.cc"
TARGETS = {
    # (rule, call) -> FFI target name; the C++ symbols carry the same names.
    ("constant", "sums"): "NerfvolCompositeSums",
    ("linear", "sums"): "NerfvolCompositeSumsLinear",
    ("constant", "fields"): "NerfvolCompositeFields",
    ("linear", "fields"): "NerfvolCompositeFieldsLinear",
    ("constant", "backward"): "NerfvolCompositeBackward",
    ("linear", "backward"): "NerfvolCompositeBackwardLinear",
}
FLAGS = (
    "-O3",
    "-march=native",
    "-std=c++20",
    "-shared",
    "-fPIC",
    "-fno-math-errno",
    "-fno-trapping-math",
)

_lock = threading.Lock()
_state: dict = {}  # "ok": bool, "path": str, "error": str
_off = contextvars.ContextVar("nerfvol_native_off", default=False)


@contextlib.contextmanager
def disabled():
    """Functions traced inside this block use the pure-JAX kernel (for comparisons; a
    function already compiled keeps the kernel it was traced with)."""
    token = _off.set(True)
    try:
        yield
    finally:
        _off.reset(token)


def mode() -> str:
    """``NERFVOL_NATIVE`` read: ``"auto"``, ``"off"`` or ``"require"``; any other value is a
    one-line ``ValueError`` naming the allowed values. Entry points call this before any
    tracing (raised inside a traced function, the error reaches the user as a traceback)."""
    raw = os.environ.get(ENV, "auto").strip().lower()
    modes = {"auto": "auto", "": "auto", "0": "off", "off": "off", "1": "require",
             "require": "require"}  # fmt: skip
    if raw not in modes:
        raise ValueError(f"{ENV}={raw!r}: allowed values are auto, 0 (off), 1 (require)")
    return modes[raw]


_mode = mode


def _compiler() -> list[str]:
    return shlex.split(os.environ.get("CXX", "c++"))


def _cpu_id() -> str:
    """What -march=native depends on: the CPU model and its feature flags."""
    try:
        text = Path("/proc/cpuinfo").read_text()
        lines = [ln for ln in text.splitlines() if ln.startswith(("model name", "flags"))]
        return "\n".join(sorted(set(lines)))
    except OSError:
        return platform.processor()


def library_path() -> Path:
    """Where the build for this source, compiler, jaxlib and CPU lives (built or not)."""
    import jaxlib

    key = hashlib.sha256()
    for part in (SOURCE.read_bytes(), " ".join(_compiler() + list(FLAGS)).encode(),
                 jaxlib.__version__.encode(), platform.machine().encode(), _cpu_id().encode()):  # fmt: skip
        key.update(part)
        key.update(b"\0")
    root = Path(os.environ.get("NERFVOL_CACHE") or Path.home() / ".cache" / "nerfvol")
    return root / f"composite-{key.hexdigest()[:16]}.so"


def _build(path: Path) -> None:
    import jax.ffi

    path.parent.mkdir(parents=True, exist_ok=True)
    # Compile next to the target and rename: concurrent builders (pytest workers) never
    # load a half-written library.
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=path.parent)
    os.close(fd)
    cmd = _compiler() + list(FLAGS) + ["-I", jax.ffi.include_dir(), str(SOURCE), "-o", tmp]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if proc.returncode != 0:
            raise RuntimeError(
                f"compiling the fused composite kernel failed ({shlex.join(cmd)}):\n"
                + proc.stderr[-4000:]
            )
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _load() -> None:
    import jax.ffi

    path = library_path()
    if not path.exists():
        _build(path)
    lib = ctypes.cdll.LoadLibrary(str(path))
    for name in TARGETS.values():
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, name)), platform="cpu")
    _state["path"] = str(path)


def enabled() -> bool:
    """Whether ``composite`` uses the fused kernel on the CPU (builds and loads it once)."""
    mode = _mode()
    if mode == "off" or _off.get():
        return False
    with _lock:
        if "ok" not in _state:
            try:
                _load()
                _state["ok"] = True
            except (OSError, RuntimeError, subprocess.SubprocessError) as e:
                _state["ok"] = False
                _state["error"] = str(e)
                if mode == "auto":
                    warnings.warn(
                        f"nerfvol: the fused CPU compositing kernel is unavailable, using the "
                        f"pure-JAX kernel (same results, slower). Set {ENV}=0 to silence "
                        f"this. Reason: {e}",
                        RuntimeWarning,
                        stacklevel=3,
                    )
        if not _state["ok"] and mode == "require":
            raise RuntimeError(f"{ENV}=1 but the fused kernel is unavailable: {_state['error']}")
        return _state["ok"]


def status() -> dict:
    """What was decided, for metrics.json and benchmarks: mode, in use, library or error."""
    used = enabled()
    return {"mode": _mode(), "in_use": used, **{k: v for k, v in _state.items() if k != "ok"}}


if __name__ == "__main__":  # python -m nerfvol.native: build now and report
    print(status())
    sys.exit(0 if _state.get("ok") else 1)
