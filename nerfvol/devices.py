"""Use every CPU core: split the host into several XLA devices before jax starts.

XLA's CPU backend runs each fused elementwise loop of a program on one thread; only a few
ops (large dots, sorts) use its intra-op thread pool. A training step at 1024 rays x 32
samples is a chain of such fusions, so one device keeps about one core busy however many
the machine has. The training step is data parallel over a ``jax.sharding.Mesh`` whose
result does not depend on the device count (same batch, same keys; only the order of the
gradient reduction changes), so the fix is to give XLA several host devices: each runs its
share of the batch on its own thread.

This module does only that, and must run **before jax is imported** (the device count is
fixed when XLA starts):

- :func:`configure` sets ``--xla_force_host_platform_device_count`` in ``XLA_FLAGS`` to
  :func:`choose` ``(cores)`` unless the user has set that flag already (their choice is used)
  or turned it off with ``NERFVOL_HOST_DEVICES=1`` (any integer N forces N devices; ``auto``
  or unset chooses). A bad value is an error even when ``XLA_FLAGS`` decides, and so is an
  explicit count that contradicts ``XLA_FLAGS`` (one of the two would be ignored silently);
- :func:`describe` reports what was decided (devices, cores, flags, who chose), for
  ``metrics.json``.

It imports nothing from jax (by design) and is called by the CPU entry points:
``scripts/train.py`` and the bench scripts. A library user who imports nerfvol into their
own program keeps full control: nothing happens unless they call :func:`configure`.
"""

from __future__ import annotations

import ctypes
import os
import re
import sys

ENV = "NERFVOL_HOST_DEVICES"
FLAG = "--xla_force_host_platform_device_count"
DEVICES_PER_CORE = 1  # measured with the fused kernels: see devices.choose

_decision: dict = {}


def release_free_heap() -> bool:
    """Give the C heap's free pages back to the OS (glibc ``malloc_trim(0)``; False where
    there is none). The phases of a run (training, final evaluation, floater metrics) free
    large blocks that the next one's allocations cannot all reuse; without this the peak of
    a 4-device run at 400 px grew by 0.15 GB a phase."""
    try:
        trim = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):
        return False
    trim(0)
    return True


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask, e.g. under ``taskset``)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def choose(cores: int) -> int:
    """Host devices for ``cores`` usable cores: ``DEVICES_PER_CORE`` per core (a single core
    gets 1: several devices on one core only add overhead).

    One per core since the fused hash-grid kernel, which spreads its own work over XLA's
    thread pool. Measured on 2 cores (warm steps/s, 1 / 2 / 4 devices, one process each,
    issue 24's session): the default config 25.6 / 32.4 / 28.5; the bricks config at
    400 px, 1024 rays a step, 19.0 / 16.0 / 13.9. (Every device also runs the whole
    occupancy update: see ``occupancy._sample_blocks``.)"""
    return 1 if cores <= 1 else DEVICES_PER_CORE * cores


def _flag_value(flags: str) -> int | None:
    """The device count ``XLA_FLAGS`` sets (its last ``FLAG=``), None if it sets none;
    ``ValueError`` for a value XLA would abort on (not a positive integer)."""
    found = re.findall(rf"{FLAG}=(\S*)", flags)
    if not found:
        return None
    if not found[-1].isdigit() or int(found[-1]) < 1:
        raise ValueError(
            f"XLA_FLAGS sets {FLAG}={found[-1]}: the device count must be a positive integer"
        )
    return int(found[-1])


def _parse(requested, what: str) -> int | None:
    """An explicit device count, or None for ``auto``; ``ValueError`` naming ``what``."""
    text = str(requested).strip().lower()
    if text == "auto":
        return None
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"{what} must be 'auto' or a positive integer, got {requested!r}")
    return n


def configure(requested: str | int | None = None, *, what: str | None = None) -> dict:
    """Choose the number of host devices and put it into ``XLA_FLAGS`` (before jax starts).

    ``requested``: an int, ``"auto"``, or None (read ``NERFVOL_HOST_DEVICES``; default auto);
    ``what`` names it in errors (default ``NERFVOL_HOST_DEVICES``; ``scripts/train.py`` passes
    ``--host-devices``). A value that is neither ``auto`` nor a positive integer is a
    ``ValueError`` whatever ``XLA_FLAGS`` says; a device count already in ``XLA_FLAGS`` is
    used, and an explicit request for another count is a ``ValueError`` naming both (one of
    them would be silently ignored). Returns :func:`describe`'s record. If jax is already
    running its device count is kept (an explicit request that differs: ``RuntimeError``).
    """
    if requested is None:
        requested, what = os.environ.get(ENV, "auto"), what or ENV
    what = what or "the host device count"
    asked = _parse(requested, what)
    flags = os.environ.get("XLA_FLAGS", "")
    cores = usable_cores()
    user = _flag_value(flags)
    if user is not None:
        if asked is not None and asked != user:
            raise ValueError(
                f"{what}={asked} contradicts XLA_FLAGS, which sets {FLAG}={user}: give one of "
                f"them (or the same count in both)"
            )
        n, source = user, f"XLA_FLAGS ({FLAG}={user}) set by the user"
    elif asked is None:
        n, source = choose(cores), f"auto: {DEVICES_PER_CORE} per usable core"
    else:
        n, source = asked, f"{what}={asked}"
    if "jax" in sys.modules:
        # Too late to change XLA's device count: keep the running one. Only an explicit
        # request that it cannot honour is an error.
        import jax

        have = len(jax.devices())
        if asked is not None and n != have:
            raise RuntimeError(
                f"{what}={n} cannot take effect: jax is already running with {have} device(s) "
                "(nerfvol.devices.configure must run before jax is imported)"
            )
        n, source = have, f"jax already running: its {have} device(s) kept"
    elif user is None and n > 1:
        os.environ["XLA_FLAGS"] = f"{flags} {FLAG}={n}".strip()
    _decision.clear()
    _decision.update(host_devices=n, usable_cores=cores, source=source)
    return describe()


def describe() -> dict:
    """What :func:`configure` decided plus the live ``XLA_FLAGS`` and jax's device count
    (if jax is running): a record for ``metrics.json``."""
    out = dict(_decision) if _decision else {"source": "not configured (library default)"}
    out["usable_cores"] = usable_cores()
    out["xla_flags"] = os.environ.get("XLA_FLAGS", "")
    if "jax" in sys.modules:
        import jax

        out["jax_devices"] = len(jax.devices())
        out["platform"] = jax.devices()[0].platform
    return out
