"""The fused CPU kernels (compositing, hash-grid encoding): build, load, say if in use.

:func:`nerfvol.composite.composite` on the CPU runs its medium (the interval terms, the
depth moment, the transmittances, the weights and every sum over samples, forward and
reverse) in one C++ kernel, ``nerfvol/_native/composite.cc``, called through XLA's FFI.
XLA's CPU backend cannot fuse across a cumulative sum, so the pure-JAX kernel writes and
re-reads several ``[rays, n]`` arrays that the fused kernel keeps in cache
(``benchmarks/composite.json``).
Both kernels compute the same function; tests/test_native.py holds them to each other,
values and gradients, from ordinary to extreme scales (the rest of the suite, the extremes
matrix and the float64 references included, runs on whichever kernel the machine uses).
Likewise :func:`nerfvol.encoding.hashgrid_encode` runs every level of the grid, forward and
reverse, in ``nerfvol/_native/hashgrid.cc`` (:func:`fused_hashgrid`; its tests are
tests/test_native_hashgrid.py).  Both kernels are one library, built, cached and switched
together.

The kernel is compiled once per machine with its C++ compiler (``$CXX``, else ``c++``;
under a minute on 2 cores, with a one-line message) against the XLA FFI headers that ship with jaxlib, and
cached under ``$NERFVOL_CACHE`` (default ``~/.cache/nerfvol``), keyed by the source, the
compiler command, jaxlib's version and the CPU; an existing build is loaded in
milliseconds. ``nerfvol.train.setup`` builds it (:func:`prepare`) before training starts,
so the build is never training time (``metrics.json`` reports it as ``build_seconds``);
``python -m nerfvol.native`` builds it ahead; otherwise the first traced ``composite``
does.

The second half of this module is the FFI plumbing that makes the kernel a JAX function
with every transform ``composite`` offers: the reverse pass, forward mode and higher
orders, vmap, and partitioning over sharded rays (:func:`fused_medium`, :func:`shard_rays`).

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
import functools
import hashlib
import math
import os
import platform
import shlex
import struct
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path
from typing import NamedTuple

__all__ = [
    "ENV",
    "HASHGRID_STRATEGIES",
    "SOURCES",
    "TARGETS",
    "cache_root",
    "cpu_id",
    "disabled",
    "enabled",
    "fused_adam",
    "fused_hashgrid",
    "fused_medium",
    "library_path",
    "mode",
    "prepare",
    "shard_rays",
    "sharding_rays",
    "status",
]

ENV = "NERFVOL_NATIVE"
_DIR = Path(__file__).resolve().parent / "_native"
SOURCES = (  # compiled into one library
    _DIR / "composite.cc",
    _DIR / "hashgrid.cc",
    _DIR / "adam.cc",
)
HEADERS = (_DIR / "common.h",)  # what they share (part of the cache key)
TARGETS = {
    # (rule or kernel, call) -> FFI target name; the C++ symbols carry the same names.
    ("constant", "sums"): "NerfvolCompositeSums",
    ("linear", "sums"): "NerfvolCompositeSumsLinear",
    ("constant", "fields"): "NerfvolCompositeFields",
    ("linear", "fields"): "NerfvolCompositeFieldsLinear",
    ("constant", "backward"): "NerfvolCompositeBackward",
    ("linear", "backward"): "NerfvolCompositeBackwardLinear",
    ("hashgrid", "forward"): "NerfvolHashgridForward",
    ("hashgrid", "backward"): "NerfvolHashgridBackward",
    ("adam", "update"): "NerfvolAdam",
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


def cpu_id() -> str:
    """What -march=native depends on: the CPU model and its feature flags."""
    try:
        text = Path("/proc/cpuinfo").read_text()
        lines = [ln for ln in text.splitlines() if ln.startswith(("model name", "flags"))]
        return "\n".join(sorted(set(lines)))
    except OSError:
        return platform.processor()


def library_path() -> Path:
    """Where the build for these sources, compiler, jaxlib and CPU lives (built or not)."""
    import jaxlib

    key = hashlib.sha256()
    sources = [f.read_bytes() for f in SOURCES + HEADERS]
    for part in (*sources, " ".join(_compiler() + list(FLAGS)).encode(),
                 jaxlib.__version__.encode(), platform.machine().encode(), cpu_id().encode()):  # fmt: skip
        key.update(part)
        key.update(b"\0")
    return cache_root() / f"kernels-{key.hexdigest()[:16]}.so"


def cache_root() -> Path:
    """nerfvol's cache folder: ``$NERFVOL_CACHE``, default ``~/.cache/nerfvol``."""
    return Path(os.environ.get("NERFVOL_CACHE") or Path.home() / ".cache" / "nerfvol")


def _build(path: Path) -> None:
    """Compile each source to an object file in its own compiler process (all at once: the
    build takes the longest source's time, not their sum), then link them into ``path``."""
    import jax.ffi

    path.parent.mkdir(parents=True, exist_ok=True)
    # Compile next to the target and rename: concurrent builders (pytest workers) never
    # load a half-written library.
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=path.parent)
    os.close(fd)
    base = _compiler() + list(FLAGS) + ["-I", jax.ffi.include_dir()]
    try:
        with tempfile.TemporaryDirectory(dir=path.parent) as work:
            objects = [str(Path(work) / f"{src.stem}.o") for src in SOURCES]
            jobs = [
                base + ["-c", str(src), "-o", obj]
                for src, obj in zip(SOURCES, objects, strict=True)
            ]
            procs = [subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                      text=True) for cmd in jobs]  # fmt: skip
            try:
                for cmd, proc in zip(jobs, procs, strict=True):
                    err = proc.communicate(timeout=600)[1]
                    _check_compiler(cmd, proc.returncode, err)
            finally:
                for proc in procs:  # a failed or timed-out source: stop the others
                    if proc.poll() is None:
                        proc.kill()
                        proc.wait()
            cmd = base + objects + ["-o", tmp]
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
            _check_compiler(cmd, proc.returncode, proc.stderr)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@contextlib.contextmanager
def _build_lock(path: Path):
    """One builder at a time per library (an exclusive ``flock`` on ``<path>.lock``): the
    processes that start together (pytest workers, two runs) build it once, not each on the
    same cores. Without ``fcntl`` (not POSIX) no lock: each builds, the rename keeps it safe."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.parent / (path.name + ".lock"), "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _check_compiler(cmd, returncode, stderr) -> None:
    if returncode != 0:
        raise RuntimeError(
            f"compiling the fused kernels failed ({shlex.join(cmd)}):\n" + stderr[-4000:]
        )


BUILD_NOTICE = "nerfvol: building the fused CPU kernels"  # its stderr line starts so


def elf_damage(path: Path) -> str | None:
    """Why the shared library ``path`` cannot be a complete ELF file (None: it can be): not
    ELF, or shorter than its own section or segment tables say (a truncated copy, which
    ``dlopen`` maps and then dies on with SIGBUS instead of raising)."""
    data = path.read_bytes()
    if data[:4] != b"\x7fELF" or data[4] != 2 or len(data) < 64:
        return "not a 64-bit ELF file"
    end = "<" if data[5] == 1 else ">"
    phoff, shoff = struct.unpack_from(end + "QQ", data, 0x20)
    phsize, phnum, shsize, shnum = struct.unpack_from(end + "HHHH", data, 0x36)
    need = shoff + shsize * shnum
    for i in range(phnum):
        off = phoff + i * phsize
        if off + 40 > len(data):
            return f"truncated: {len(data)} bytes, the program headers need more"
        p_offset, _, _, p_filesz = struct.unpack_from(end + "QQQQ", data, off + 8)
        need = max(need, p_offset + p_filesz)
    return f"truncated: {len(data)} bytes of {need}" if need > len(data) else None


def _load() -> None:
    import jax.ffi

    path = library_path()
    why = elf_damage(path) if path.is_file() else None
    if why:  # dlopen maps a truncated copy and dies on it with SIGBUS instead of raising
        warnings.warn(
            f"the cached fused kernel {path} is damaged ({why}); rebuilding it",
            RuntimeWarning,
            stacklevel=4,
        )
        path.unlink(missing_ok=True)
    if not path.exists():
        with _build_lock(path):
            if not path.exists():  # else another process built it while this one waited
                t0 = time.perf_counter()
                print(
                    f"{BUILD_NOTICE}, once (under a minute; cached in "
                    f"{path.parent}; `python -m nerfvol.native` builds it ahead)",
                    file=sys.stderr,
                    flush=True,
                )
                _build(path)
                _state["build_seconds"] = time.perf_counter() - t0
    lib = ctypes.cdll.LoadLibrary(str(path))
    for name in TARGETS.values():
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, name)), platform="cpu")
    _state["path"] = str(path)


def enabled() -> bool:
    """Whether ``composite`` and ``hashgrid_encode`` use the fused kernels on the CPU (builds
    and loads them once)."""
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
                        f"nerfvol: the fused CPU kernels are unavailable, using the "
                        f"pure-JAX kernels (same results, slower). Set {ENV}=0 to silence "
                        f"this. Reason: {e}",
                        RuntimeWarning,
                        stacklevel=3,
                    )
        if not _state["ok"] and mode == "require":
            raise RuntimeError(f"{ENV}=1 but the fused kernel is unavailable: {_state['error']}")
        return _state["ok"]


def prepare() -> float:
    """Build (once per machine, with a one-line message) and load the kernel now if it is
    used, instead of inside the first traced program; returns the seconds this process
    spent building it (0.0: loaded an existing build, or not used)."""
    enabled()
    return float(_state.get("build_seconds", 0.0))


def status() -> dict:
    """What was decided, for metrics.json and benchmarks: mode, in use, library or error."""
    used = enabled()
    return {"mode": _mode(), "in_use": used, **{k: v for k, v in _state.items() if k != "ok"}}


# ----------------------------------------------------------------------------- FFI plumbing
#
# The kernel as a JAX function of (t, sigma, color) with every transform composite offers.
# Three FFI calls: the per-ray sums, the per-sample fields (weights and transmittances: a
# call of its own so that XLA drops it when they are unused) and the reverse pass.  The
# derivative is a primitive, ``_medium_tangents_p``, linear in the tangents: evaluated
# (forward mode) it is the JVP of the pure-JAX ``reference``; transposed (reverse mode: grad
# never evaluates it) it is the kernel's closed-form reverse pass.  So both modes work, and
# reverse mode runs fused.  ``reference(t, sigma, color, rule=rule)`` is composite's
# pure-JAX medium (passed in, so that this module never imports the compositing math).
# jax is imported inside the functions and the transforms are made on first use
# (:func:`_transforms`): importing this module must not start jax (``nerfvol.cli`` reads the
# switch before jax is imported, since the host device count is fixed when it starts).


def fused_medium(t, sigma, color, rule: str, reference):
    """``reference(t, sigma, color, rule=rule)`` -- the medium's ``(rgb, depth, opacity,
    weights, trans, T_n, t_far)`` -- computed by the fused kernel (CPU only; float32 or
    float64; call :func:`enabled` first).  Differentiable in both modes (reverse fused,
    forward and higher orders through ``reference``), batchable under vmap (the mapped axis
    joins the rays), and partitioned ray by ray when the rays are sharded (see
    :func:`shard_rays`)."""
    return _transforms().fused(t, sigma, color, rule, reference)


_ray_mesh = contextvars.ContextVar("nerfvol_native_ray_mesh", default=None)


@contextlib.contextmanager
def shard_rays(mesh, axis: str = "data"):
    """Functions traced inside this block run the kernel on each device's own rays, the ray
    axis split over ``axis`` of ``mesh`` (``shard_map``); where the ray count does not divide
    by the axis size they fall back to ``custom_partitioning`` (what runs without this
    block: the same split, chosen by XLA's sharding propagation).

    The training step traces under it because ``custom_partitioning`` puts a per-process
    callback id into the program, so a program holding it gets a different persistent
    compilation cache key in every process and is compiled again on every run; a
    ``shard_map`` program's key is the same.  Same kernel on the same rays: same results,
    bit for bit."""
    token = _ray_mesh.set((mesh, axis))
    try:
        yield
    finally:
        _ray_mesh.reset(token)


def sharding_rays(fn, mesh, axis: str = "data"):
    """``fn`` traced under :func:`shard_rays` (same name: jit names its program after it)."""

    @functools.wraps(fn)
    def traced(*args, **kwargs):
        with shard_rays(mesh, axis):
            return fn(*args, **kwargs)

    return traced


def _attrs(dtype):
    import jax.numpy as jnp
    import numpy as np

    from nerfvol.numerics import max_optical_depth

    fi = jnp.finfo(dtype)
    return {"cap": np.float64(max_optical_depth(dtype)), "tiny": np.float64(fi.tiny),
            "fmax": np.float64(fi.max)}  # fmt: skip


def _ffi(name, rule, shapes, dtype, *args, shared=(), summed=(), partition=True, **attrs):
    """One kernel call: every operand and result has the same leading (ray) axes; they are
    flattened to one for the kernel and restored on the results.  Except: the operands
    numbered in ``shared`` (a table every ray reads) and the results numbered in ``summed``
    (that table's gradient: a sum over all rays) are whole arrays, ``shapes`` giving the
    latter in full.  Attribute values are scalars or tuples of ints (int64 arrays).
    ``partition=False``: outside :func:`shard_rays` no ``custom_partitioning`` (XLA runs the
    call on whole arrays), so that a program holding it keeps one persistent-cache key."""
    import jax.numpy as jnp

    batch = args[0].shape[:-1]
    rays = math.prod(batch)
    flat = [a if k in shared else a.reshape((rays,) + a.shape[len(batch) :])
            for k, a in enumerate(args)]  # fmt: skip
    in_tails = tuple(a.shape if k in shared else a.shape[1:] for k, a in enumerate(flat))
    out_tails = tuple(tuple(s) if k in summed else tuple(s[len(batch) :])
                      for k, s in enumerate(shapes))  # fmt: skip
    roles = (tuple(k in shared for k in range(len(args))),
             tuple(k in summed for k in range(len(shapes))), partition)  # fmt: skip
    key = (TARGETS[(rule, name)], jnp.dtype(dtype).name, tuple(sorted(attrs.items())),
           in_tails, out_tails, roles)  # fmt: skip
    outs = _kernel_call(*key)(*flat)
    return tuple(o if k in summed else o.reshape(batch + o.shape[1:]) for k, o in enumerate(outs))


@functools.cache
def _kernel_call(target, dtype, attrs, in_tails, out_tails, roles):
    """The FFI call on ``[rays, ...]`` operands (``roles``: which operands are shared, which
    results summed, see :func:`_ffi`): on each device's own rays when they are sharded
    (:func:`_sharded`), batched under vmap by folding the mapped axis into the rays
    (``custom_vmap``), or one batch element after another (``lax.map``) where a shared
    operand is mapped or a result is summed (a sum per batch element)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    shared, summed, _ = roles
    attrs = {k: np.asarray(v, np.int64) if isinstance(v, tuple) else v for k, v in attrs}

    def local(*flat):
        rays = next(a for a, s in zip(flat, shared, strict=True) if not s).shape[0]
        types = [jax.ShapeDtypeStruct(tail if s else (rays,) + tail, dtype)
                 for tail, s in zip(out_tails, summed, strict=True)]  # fmt: skip
        return tuple(jax.ffi.ffi_call(target, types)(*flat, **attrs))

    sharded = _sharded(local, in_tails, out_tails, roles)

    @jax.custom_batching.custom_vmap
    def call(*flat):
        return sharded(*flat)

    @call.def_vmap
    def _(axis_size, in_batched, *flat):
        whole = lambda a, b: a if b else jnp.broadcast_to(a, (axis_size,) + a.shape)  # noqa: E731
        if any(summed) or any(b and s for b, s in zip(in_batched, shared, strict=True)):
            outs = jax.lax.map(lambda args: call(*args), tuple(map(whole, flat, in_batched)))
            return tuple(outs), (True,) * len(outs)
        merged = [a if s else whole(a, b).reshape((-1,) + a.shape[1 + b :])
                  for a, b, s in zip(flat, in_batched, shared, strict=True)]  # fmt: skip
        outs = call(*merged)
        outs = tuple(o.reshape((axis_size, -1) + o.shape[1:]) for o in outs)
        return outs, (True,) * len(outs)

    return call


def _sharded(local, in_tails, out_tails, roles):
    """``local`` on ``[rays, ...]`` operands, run on each device's own rays: with
    ``shard_map`` under :func:`shard_rays`, else through ``custom_partitioning`` with a
    Shardy rule (every per-ray operand and result split along the ray axis, no all-gather;
    shared operands replicated, summed results added over the devices)."""
    import jax
    from jax.experimental.custom_partitioning import custom_partitioning
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    shared, summed, partitioned = roles

    def summing(axis):
        def fn(*flat):
            outs = local(*flat)
            if axis is None or not any(summed):
                return outs
            return tuple(jax.lax.psum(o, axis) if s else o
                         for o, s in zip(outs, summed, strict=True))  # fmt: skip

        return fn

    def specs(axis, tails, whole):
        return [
            P() if w else P(axis, *([None] * len(t))) for t, w in zip(tails, whole, strict=True)
        ]

    def shardings(mesh, arg_shapes, result_shape):
        first = next(a for a, s in zip(arg_shapes, shared, strict=True) if not s)
        spec = getattr(first.sharding, "spec", ())
        axis = spec[0] if len(spec) else None
        named = lambda ps: [NamedSharding(mesh, p) for p in ps]  # noqa: E731
        return axis, named(specs(axis, in_tails, shared)), named(specs(axis, out_tails, summed))

    def partition(mesh, arg_shapes, result_shape):
        axis, args, results = shardings(mesh, arg_shapes, result_shape)
        return mesh, summing(axis), tuple(results), tuple(args)

    letters = iter("abcdefghjklmnopqrstuvwxyz")
    factors = lambda tails, whole: ", ".join(  # noqa: E731
        " ".join(([] if w else ["i"]) + [next(letters) for _ in t])
        for t, w in zip(tails, whole, strict=True)
    )
    part = custom_partitioning(local)
    part.def_partition(
        partition=partition,
        infer_sharding_from_operands=lambda *a: tuple(shardings(*a)[2]),
        sharding_rule=f"{factors(in_tails, shared)} -> {factors(out_tails, summed)}",
    )

    def run(*flat):
        hint = _ray_mesh.get()
        first = next(a for a, s in zip(flat, shared, strict=True) if not s)
        if hint is not None:
            mesh, axis = hint
            size = mesh.shape[axis]
            if size > 1 and first.shape[0] % size == 0:
                ins, outs = specs(axis, in_tails, shared), specs(axis, out_tails, summed)
                mapped = jax.shard_map(summing(axis), mesh=mesh, in_specs=tuple(ins),
                                       out_specs=tuple(outs), check_vma=False)  # fmt: skip
                return mapped(*flat)
        return part(*flat) if partitioned else local(*flat)

    return run


def _medium_shapes(t, color):
    batch, n = t.shape[:-1], t.shape[-1] - 1
    return batch + color.shape[-1:], batch, batch, batch + (n,), batch + (n,), batch, batch


def _medium_native_eval(t, sigma, color, rule):
    rgb_s, b, _, w_s, *_ = _medium_shapes(t, color)
    attrs = _attrs(t.dtype)
    sums = _ffi("sums", rule, (rgb_s, b, b, b, b), t.dtype, t, sigma, color, **attrs)
    rgb, depth, opacity, t_final, t_far = sums
    weights, trans = _ffi("fields", rule, (w_s, w_s), t.dtype, t, sigma, **attrs)
    return rgb, depth, opacity, weights, trans, t_final, t_far


def _medium_tangents_eval(t, sigma, color, dt, dsigma, dcolor, *, rule, reference):
    import jax

    fn = functools.partial(reference, rule=rule)
    return list(jax.jvp(fn, (t, sigma, color), (dt, dsigma, dcolor))[1])


def _medium_tangents_abstract(t, sigma, color, *tangents, rule, reference):
    import jax

    return [jax.core.ShapedArray(s, t.dtype) for s in _medium_shapes(t, color)]


def _medium_tangents_transpose(cts, t, sigma, color, dt, dsigma, dcolor, *, rule, reference):
    import jax.numpy as jnp
    from jax.interpreters import ad

    g_rgb, g_depth, g_opacity, g_weights, g_trans, g_final, g_far = cts
    has_gw, has_gt = (not isinstance(g, ad.Zero) for g in (g_weights, g_trans))
    dummy = jnp.zeros(t.shape[:-1] + (1,), t.dtype)  # an absent per-sample cotangent
    g_weights = g_weights if has_gw else dummy
    g_trans = g_trans if has_gt else dummy
    per_ray = [ad.instantiate_zeros(g) for g in (g_rgb, g_depth, g_opacity, g_final, g_far)]
    # Only the differentiated inputs' cotangents are written (an unneeded one is a dummy).
    need = [ad.is_undefined_primal(x) for x in (dt, dsigma, dcolor)]
    flags = dict(has_gw=has_gw, has_gt=has_gt, need_dt=need[0], need_ds=need[1],
                 need_dc=need[2])  # fmt: skip
    grads = _transforms().backward(rule, tuple(flags.items()), reference, t, sigma, color, *per_ray,
                             g_weights, g_trans)  # fmt: skip
    return [None, None, None] + [g if k else None for g, k in zip(grads, need, strict=True)]


def _native_backward(rule, flags, reference, t, sigma, color, g_rgb, g_depth, g_opacity,
                     g_final, g_far, g_weights, g_trans):  # fmt: skip
    """The fused reverse pass: cotangents of the medium's outputs -> (d t, d sigma, d color),
    an unneeded one a ``[..., 1]`` dummy (``flags``)."""
    f = dict(flags)
    shapes = [x.shape if f[k] else t.shape[:-1] + (1,)
              for x, k in zip((t, sigma, color), ("need_dt", "need_ds", "need_dc"), strict=True)]  # fmt: skip
    return _ffi("backward", rule, shapes, t.dtype, t, sigma, color, g_rgb, g_depth, g_opacity,
                g_final, g_far, g_weights, g_trans, **_attrs(t.dtype), **f)  # fmt: skip


def _native_backward_jvp(rule, flags, reference, primals, tangents):
    """Second order (e.g. a Hessian): the derivative of the pure-JAX kernel's reverse pass."""
    import jax
    import jax.numpy as jnp

    f = dict(flags)

    def ref(t, sigma, color, g_rgb, g_depth, g_opacity, g_final, g_far, g_w, g_t):
        n = t.shape[-1] - 1
        full = lambda g, used: g if used else jnp.zeros(t.shape[:-1] + (n,), t.dtype)  # noqa: E731
        cts = (g_rgb, g_depth, g_opacity, full(g_w, f["has_gw"]), full(g_t, f["has_gt"]),
               g_final, g_far)  # fmt: skip
        _, vjp = jax.vjp(functools.partial(reference, rule=rule), t, sigma, color)
        grads = vjp(cts)
        keys = ("need_dt", "need_ds", "need_dc")
        return tuple(g if f[k] else jnp.zeros(t.shape[:-1] + (1,), t.dtype)
                     for g, k in zip(grads, keys, strict=True))  # fmt: skip

    out = _transforms().backward(rule, flags, reference, *primals)
    return out, jax.jvp(ref, primals, tangents)[1]


def _medium_native(t, sigma, color, rule, reference):
    """The medium in the fused kernel (see :func:`fused_medium`)."""
    return _medium_native_eval(t, sigma, color, rule)


def _medium_native_jvp(rule, reference, primals, tangents):
    f = _transforms()
    out = f.fused(*primals, rule, reference)
    return out, tuple(f.tangents.bind(*primals, *tangents, rule=rule, reference=reference))


def _medium_tangents_batch(args, dims, *, rule, reference):
    from jax.interpreters import batching

    size = next(a.shape[d] for a, d in zip(args, dims, strict=True) if d is not None)
    args = [batching.bdim_at_front(a, d, size) for a, d in zip(args, dims, strict=True)]
    return _transforms().tangents.bind(*args, rule=rule, reference=reference), [0] * 7


class _Transforms(NamedTuple):
    fused: object  # custom_jvp: the fused forward pass, its JVP the tangent primitive
    backward: object  # custom_jvp: the fused reverse pass, its JVP the reference's
    tangents: object  # Primitive: evaluated, the reference's JVP; transposed, `backward`


def _make_transforms(name, fused, backward, tangents, multiple_results) -> _Transforms:
    """A fused kernel's custom derivatives and tangent primitive, made (and registered) once
    per kernel.  ``fused`` and ``backward``: ``(fn, nondiff_argnums, jvp)``; ``tangents``:
    ``(eval, abstract_eval, transpose, batcher, jvp or None)`` of the primitive ``name``."""
    import jax
    from jax.extend.core import Primitive
    from jax.interpreters import ad, batching, mlir

    fwd, bwd = (jax.custom_jvp(fn, nondiff_argnums=nd) for fn, nd, _ in (fused, backward))
    fwd.defjvp(fused[2])
    bwd.defjvp(backward[2])
    impl, abstract, transpose, batcher, jvp = tangents
    p = Primitive(name)
    p.multiple_results = multiple_results
    p.def_impl(impl)
    p.def_abstract_eval(abstract)
    mlir.register_lowering(p, mlir.lower_fun(impl, multiple_results=multiple_results))
    ad.primitive_transposes[p] = transpose
    batching.primitive_batchers[p] = batcher
    if jvp is not None:
        ad.primitive_jvps[p] = jvp
    return _Transforms(fwd, bwd, p)


@functools.cache
def _transforms() -> _Transforms:
    """The medium's custom derivatives and tangent primitive."""
    return _make_transforms(
        "nerfvol_composite_tangents",
        (_medium_native, (3, 4), _medium_native_jvp),
        (_native_backward, (0, 1, 2), _native_backward_jvp),
        (_medium_tangents_eval, _medium_tangents_abstract, _medium_tangents_transpose,
         _medium_tangents_batch, None),
        multiple_results=True,
    )  # fmt: skip


# ----------------------------------------------------------------------------- table Adam


def fused_adam(p, m, v, g, scalars, *, b1: float, b2: float, eps: float):
    """One Adam step on an array in one pass (``_native/adam.cc``): ``(p, m, v)`` updated
    from the gradient ``g`` and ``scalars = [clip, step, bc1, bc2]`` (clipping factor,
    minus the learning rate, both bias corrections), all of one dtype (float32 or float64;
    call :func:`enabled` first).  The results alias ``p, m, v``: with those donated (a
    training step's state) the update is in place.  Not differentiable (an optimiser step)."""
    import jax

    out = tuple(jax.ShapeDtypeStruct(a.shape, a.dtype) for a in (p, m, v))
    call = jax.ffi.ffi_call(
        TARGETS[("adam", "update")], out, input_output_aliases={0: 0, 1: 1, 2: 2}
    )
    return tuple(call(p, m, v, g, scalars, b1=float(b1), b2=float(b2), eps=float(eps)))


# ----------------------------------------------------------------------------- the hash grid
#
# The encoding kernel as a JAX function of (table, x), made differentiable the same way as
# the medium: a custom_jvp whose tangent is a primitive linear in (d table, d x), evaluated
# (forward mode) as the JVP of the pure-JAX ``reference(table, x, spec)`` and transposed
# (reverse mode) as the fused reverse pass, itself a custom_jvp for second order.  The table
# is a shared operand of the kernel calls and its gradient a summed result (:func:`_ffi`).

HASHGRID_STRATEGIES = {"auto": 2, "levels": 0, "partial_tables": 1}  # hashgrid.cc's `strategy`


def fused_hashgrid(table, x, spec, reference, strategy: str = "auto"):
    """``reference(table, x, spec)`` -- the grid features ``[..., L * F]`` of positions
    ``x [..., 3]`` (``spec`` a ``nerfvol.encoding.GridSpec``, ``table [spec.num_rows, F]`` of
    x's dtype) -- computed by the fused kernel (CPU only; float32 or float64; call
    :func:`enabled` first).  Differentiable in both modes (reverse fused, forward and higher
    orders through ``reference``), batchable under vmap (mapped positions join the points; a
    mapped table runs the batch one element after another), and run on each device's own
    points under :func:`shard_rays` (the table replicated, its gradient summed over the
    devices).  Outside it there is no ``custom_partitioning`` (unlike the medium): the
    field is also evaluated in unsharded programs (geometry metrics, occupancy) whose
    persistent-cache key its callback id would change in every process; a sharded jit there
    runs the kernel on whole arrays.
    ``strategy`` is how the reverse pass accumulates the table gradient without atomics
    (``HASHGRID_STRATEGIES``: tasks owning levels, or a partial table per task; ``auto``
    takes partial tables up to 1 MiB of table, where they measured faster, else levels:
    ``benchmarks/hashgrid.json``)."""
    return _grid_transforms().fused(table, x, spec, reference, HASHGRID_STRATEGIES[strategy])


def _grid_attrs(spec):
    return dict(res=tuple(spec.resolutions), offsets=tuple(spec.offsets),
                dense=tuple(int(d) for d in spec.dense),
                log2_table_size=int(spec.log2_table_size))  # fmt: skip


def _grid_native(table, x, spec, reference, strategy):
    shape = x.shape[:-1] + (spec.output_size,)
    return _ffi("forward", "hashgrid", (shape,), x.dtype, x, table, shared=(1,),
                partition=False, **_grid_attrs(spec))[0]  # fmt: skip


def _grid_native_jvp(spec, reference, strategy, primals, tangents):
    f = _grid_transforms()
    out = f.fused(*primals, spec, reference, strategy)
    return out, f.tangents.bind(*primals, *tangents, spec=spec, reference=reference,
                                strategy=strategy)  # fmt: skip


def _grid_tangents_eval(table, x, d_table, dx, *, spec, reference, strategy):
    import jax

    fn = functools.partial(reference, spec=spec)
    return jax.jvp(fn, (table, x), (d_table, dx))[1]


def _grid_tangents_abstract(table, x, d_table, dx, *, spec, reference, strategy):
    import jax

    return jax.core.ShapedArray(x.shape[:-1] + (spec.output_size,), table.dtype)


def _grid_tangents_transpose(ct, table, x, d_table, dx, *, spec, reference, strategy):
    from jax.interpreters import ad

    need = (ad.is_undefined_primal(d_table), ad.is_undefined_primal(dx))
    if isinstance(ct, ad.Zero):
        return [None] * 4
    grads = _grid_transforms().backward(spec, reference, strategy, need, table, x, ct)
    return [None, None] + [g if k else None for g, k in zip(grads, need, strict=True)]


def _grid_backward(spec, reference, strategy, need, table, x, g):
    """The fused reverse pass: the features' cotangent ``g [..., L F]`` -> (d table, d x),
    an unneeded one a dummy (``[1, 1]``, ``[..., 1]``)."""
    shapes = (table.shape if need[0] else (1, 1), x.shape if need[1] else x.shape[:-1] + (1,))
    return _ffi("backward", "hashgrid", shapes, x.dtype, x, table, g, shared=(1,),
                summed=(0,), partition=False, need_dt=need[0], need_dx=need[1], strategy=strategy,
                **_grid_attrs(spec))  # fmt: skip


def _grid_backward_jvp(spec, reference, strategy, need, primals, tangents):
    """Second order (e.g. a Hessian in x): the derivative of the pure-JAX reverse pass."""
    import jax
    import jax.numpy as jnp

    def ref(table, x, g):
        _, vjp = jax.vjp(functools.partial(reference, spec=spec), table, x)
        d_table, dx = vjp(g)
        return (d_table if need[0] else jnp.zeros((1, 1), x.dtype),
                dx if need[1] else jnp.zeros(x.shape[:-1] + (1,), x.dtype))  # fmt: skip

    out = _grid_transforms().backward(spec, reference, strategy, need, *primals)
    return out, jax.jvp(ref, primals, tangents)[1]


def _grid_tangents_jvp(primals, tangents, **params):
    """Forward over forward mode: the derivative of the reference's JVP."""
    import jax
    from jax.interpreters import ad

    tangents = tuple(ad.instantiate_zeros(t) for t in tangents)
    return jax.jvp(functools.partial(_grid_tangents_eval, **params), tuple(primals), tangents)


def _grid_tangents_batch(args, dims, *, spec, reference, strategy):
    import jax
    from jax.interpreters import batching

    params = dict(spec=spec, reference=reference, strategy=strategy)
    if dims[0] is not None or dims[2] is not None:  # mapped tables: the reference's JVP
        fn = functools.partial(_grid_tangents_eval, **params)
        return jax.vmap(fn, in_axes=tuple(dims))(*args), 0
    size = next(a.shape[d] for a, d in zip(args, dims, strict=True) if d is not None)
    table, x, d_table, dx = args
    x, dx = (batching.bdim_at_front(a, d, size) for a, d in ((x, dims[1]), (dx, dims[3])))
    return _grid_transforms().tangents.bind(table, x, d_table, dx, **params), 0


@functools.cache
def _grid_transforms() -> _Transforms:
    """The hash grid's custom derivatives and tangent primitive."""
    return _make_transforms(
        "nerfvol_hashgrid_tangents",
        (_grid_native, (2, 3, 4), _grid_native_jvp),
        (_grid_backward, (0, 1, 2, 3), _grid_backward_jvp),
        (_grid_tangents_eval, _grid_tangents_abstract, _grid_tangents_transpose,
         _grid_tangents_batch, _grid_tangents_jvp),
        multiple_results=False,
    )  # fmt: skip


if __name__ == "__main__":  # python -m nerfvol.native: build now and report
    print(status())
    sys.exit(0 if _state.get("ok") else 1)
