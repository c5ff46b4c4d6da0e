"""What the command-line scripts share: every failure one line on stderr and exit status 2.

- :class:`ArgumentParser`: argparse with a one-line error (``error: ... (see PROG --help)``)
  instead of the usage block plus the error;
- :func:`prepare` (before jax is imported): warnings printed as one line each, the host
  device split (``nerfvol.devices.configure``) and ``NERFVOL_NATIVE`` checked;
- :func:`start_jax` (after ``jax.distributed.initialize``, if any): jax imported and its
  backend started, and with ``NERFVOL_NATIVE=1`` the fused kernel built or loaded, so that
  a bad ``JAX_*`` setting or a kernel that cannot load is a clear error here instead of a
  traceback from inside the first traced function (a damaged build in the kernel cache is
  ``native``'s to find: it is removed, with a warning, and rebuilt, for every caller).

Both raise ``StartError`` with the line to print; :func:`fail` prints it and returns 2.
Nothing here imports jax at module level (``prepare`` must run before jax starts).
"""

from __future__ import annotations

import argparse
import sys
import warnings

from nerfvol import devices, native


class StartError(ValueError):
    """The environment or the command line cannot start a run; the message says why."""


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are one line and exit status 2."""

    def error(self, message):
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")


def _one_line(message, category, filename, lineno, line=None) -> str:
    return f"warning: {message}\n"


def prepare(host_devices=None, what: str | None = None) -> dict:
    """Before jax starts: one-line warnings, the host devices (``devices.configure``;
    ``host_devices`` None reads ``NERFVOL_HOST_DEVICES``), ``NERFVOL_NATIVE`` checked."""
    warnings.formatwarning = _one_line
    try:
        decided = devices.configure(host_devices, what=what)
        native.mode()
    except (ValueError, RuntimeError) as e:
        raise StartError(str(e)) from None
    return decided


def start_jax() -> None:
    """Import jax and start its backend; with ``NERFVOL_NATIVE=1`` load the fused kernel."""
    try:
        import jax

        jax.devices()
    except (ValueError, RuntimeError) as e:  # JAX_PLATFORMS, JAX_ENABLE_X64, ... values
        raise StartError(f"jax cannot start: {str(e).splitlines()[0]}") from None
    try:
        mode = native.mode()
    except ValueError as e:
        raise StartError(str(e)) from None
    if mode == "require":
        try:
            native.enabled()
        except RuntimeError as e:
            lines = str(e).splitlines()
            more = (
                f" ({len(lines) - 1} lines of compiler output: python -m nerfvol.native shows them)"
                if len(lines) > 1
                else ""
            )
            raise StartError(
                f"{lines[0]}{more}; NERFVOL_NATIVE=auto falls back to the pure-JAX kernel"
            ) from None


def fail(error: BaseException) -> int:
    """Print ``error`` as ``error: ...`` on stderr; the exit status of bad input, 2."""
    print(f"error: {error}", file=sys.stderr)
    return 2
