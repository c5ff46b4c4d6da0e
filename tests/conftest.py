"""Test configuration: one environment for the suite, whatever the user's shell says.

Before jax is imported (it reads its settings from the environment once), the variables that
change what nerfvol or jax do are removed from ``os.environ``, for this process and for every
subprocess a test starts (they inherit it): ``XLA_FLAGS`` (a device count, fast-math flags),
every ``JAX_*`` (platforms, x64, disabled jit, NaN checks, a multi-host coordinator that
``scripts/train.py`` would try to join), ``CXX`` (the fused kernel's compiler),
``NERFVOL_HOST_DEVICES`` and ``NERFVOL_TEST_FAULT``. A test that needs one of them sets it
itself (tests/test_sharding.py: a device count; tests/test_native.py: a broken compiler).

``NERFVOL_NATIVE`` is kept at ``1`` / ``require`` (what CI sets, so that a kernel that fails to
build fails the suite) and is ``auto`` otherwise: the kernel tests compare the fused kernel with
the pure-JAX one, so an inherited ``0`` (or a value that is not valid) must not turn them into
comparisons of the pure-JAX kernel with itself.

Silent rank promotion is an error everywhere in the suite. The fixtures of nerfvol.testing's
pytest plugin are loaded here (also an installed ``pytest11`` entry point of the same name,
which pytest then loads only once).
"""

import os

SCRUBBED = ("XLA_FLAGS", "CXX", "NERFVOL_HOST_DEVICES", "NERFVOL_TEST_FAULT")


def scrub(env) -> None:
    """Remove the settings above from the mapping ``env`` (in place); normalise the switch."""
    for key in [k for k in env if k.startswith("JAX_") or k in SCRUBBED]:
        del env[key]
    require = env.get("NERFVOL_NATIVE", "").strip().lower() in ("1", "require")
    env["NERFVOL_NATIVE"] = "1" if require else "auto"


scrub(os.environ)

import jax  # noqa: E402  (after the scrub: jax reads JAX_* and XLA_FLAGS when it starts)

pytest_plugins = ["nerfvol.testing.plugin"]

jax.config.update("jax_numpy_rank_promotion", "raise")
