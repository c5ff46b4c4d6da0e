"""JAX's persistent compilation cache, on by default: a second run loads its programs.

XLA compiles every program a run uses (the training step, the evaluation render, the small
eager operations of set-up) again in every new process: seconds of a short run on a CPU.
With the cache on, a compiled program is written to disk under a key of its HLO, the
compile options, the devices and the jax / jaxlib versions, and a later process that
builds the same program loads it instead (milliseconds). nerfvol keeps it next to the
fused kernel, in ``$NERFVOL_CACHE/xla-<cpu>`` (default ``~/.cache/nerfvol/xla-<cpu>``;
``<cpu>`` a hash of the CPU model and flags, as the kernel's build key: a cached CPU
executable is only valid for the CPU it was compiled for). A short run writes about 1 MB;
delete the folder to clear it.

``enable`` is called by every entry point (the scripts, before anything compiles) and by
``nerfvol.train.setup``. Off with ``NERFVOL_COMPILE_CACHE=0`` (or ``off``) or the config
key ``train.compile_cache = false``; ``NERFVOL_COMPILE_CACHE=DIR`` uses the folder DIR. A
cache directory the user gave jax itself (``JAX_COMPILATION_CACHE_DIR`` or
``jax.config``) is kept as it is. Every program is cached, however quick its compile
(``jax_persistent_cache_min_compile_time_secs = 0`` unless the user set it): the eager
operations of set-up add up to seconds.

``stats()`` counts, for this process, the compile requests that consulted the cache and
those it answered (``jax.monitoring`` events): ``misses = requests - hits`` is what the
tests assert to be 0 on a second run.

The training step is built so that its cache key is the same in every process: see
:func:`nerfvol.native.shard_rays` (``custom_partitioning``, which the fused kernel would
otherwise use on a multi-device mesh, puts a per-process callback id into the program).
"""

from __future__ import annotations

import hashlib
import os
import threading
from pathlib import Path

import jax
import jax.monitoring
from jax.experimental.compilation_cache import compilation_cache as cc

from nerfvol import native

__all__ = ["ENV", "describe", "directory", "enable", "stats"]

ENV = "NERFVOL_COMPILE_CACHE"
_OFF = ("0", "off", "false", "no")
_ON = ("", "1", "on", "true", "yes", "auto")

_lock = threading.Lock()
_counts = {"requests": 0, "hits": 0, "trace_seconds": 0.0, "lower_seconds": 0.0,
           "compile_seconds": 0.0}  # fmt: skip
_state: dict = {}  # "dir": the folder nerfvol set (None: off), "source": who decided
_EVENTS = {
    "/jax/compilation_cache/compile_requests_use_cache": "requests",
    "/jax/compilation_cache/cache_hits": "hits",
}


_DURATIONS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace_seconds",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_seconds",
    "/jax/core/compile/backend_compile_duration": "compile_seconds",  # or loading it
}


def _count(event: str, **kwargs) -> None:
    name = _EVENTS.get(event)
    if name is not None:
        with _lock:
            _counts[name] += 1


def _time(event: str, seconds: float, **kwargs) -> None:
    name = _DURATIONS.get(event)
    if name is not None:
        with _lock:
            _counts[name] += seconds


def directory() -> Path:
    """nerfvol's default cache folder for this CPU (see the module docstring)."""
    cpu = hashlib.sha256(native.cpu_id().encode()).hexdigest()[:12]
    return native.cache_root() / f"xla-{cpu}"


def _choose(enabled: bool) -> tuple[str | None, str]:
    """(folder or None, why) from the config flag and ``NERFVOL_COMPILE_CACHE``."""
    raw = os.environ.get(ENV, "").strip()
    if raw.lower() in _OFF:
        return None, f"off: {ENV}={raw}"
    if not enabled:
        return None, "off: train.compile_cache = false"
    if raw.lower() in _ON:
        return str(directory()), "nerfvol default"
    return str(Path(raw).expanduser()), f"{ENV}={raw}"


def enable(enabled: bool = True) -> dict:
    """Turn the persistent compilation cache on in nerfvol's folder (or off: ``enabled``
    False or ``NERFVOL_COMPILE_CACHE=0``) for the programs this process compiles from now
    on; returns :func:`describe`. Idempotent and cheap; call it before the first compile."""
    with _lock:  # not held by describe(): stats() takes it again
        if not _state:
            jax.monitoring.register_event_listener(_count)
            jax.monitoring.register_event_duration_secs_listener(_time)
            _state["user_dir"] = jax.config.jax_compilation_cache_dir
            _state["user_off"] = not jax.config.jax_enable_compilation_cache
        if _state["user_off"]:
            _state.update(dir=None, source="off: the user's jax_enable_compilation_cache")
        elif _state["user_dir"]:
            _state.update(dir=_state["user_dir"], source="the user's jax_compilation_cache_dir")
        else:
            _apply(*_choose(enabled))
    return describe()


def _apply(path: str | None, source: str) -> None:
    """Point jax's cache at ``path`` (None: off); the caller holds ``_lock``."""
    if "applied" not in _state or path != _state["dir"]:
        if path is not None:
            Path(path).mkdir(parents=True, exist_ok=True)
        # Off is off: no cache key is computed (and no request counted) either.
        jax.config.update("jax_enable_compilation_cache", path is not None)
        jax.config.update("jax_compilation_cache_dir", path)
        if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        cc.reset_cache()  # jax reads the folder once, at its first compile
    _state.update(dir=path, source=source, applied=True)


def stats() -> dict:
    """Since the first :func:`enable`: the compile requests that consulted the cache, its
    hits and misses, and the seconds spent tracing, lowering and compiling (or loading from
    the cache) all programs."""
    with _lock:
        return {**_counts, "misses": _counts["requests"] - _counts["hits"]}


def describe() -> dict:
    """What was decided and what it served, for ``metrics.json``."""
    return {"dir": _state.get("dir"), "source": _state.get("source", "not enabled"), **stats()}
