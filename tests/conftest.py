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

Silent rank promotion is an error everywhere in the suite. nerfvol's persistent compilation
cache is on in every worker (as in the jobs the tests start). The fixtures of nerfvol.testing's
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
# Most of the suite's time is XLA compiling small programs once. With LLVM's expensive passes
# off (and for the jobs it starts: they inherit the variable) a compile takes about half as
# long; the programs compute the same HLO. The modules in FULLY_OPTIMISED (the numerics at
# the extremes and the kernels' equality) run at full optimisation, as users run them.
os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1"
FULLY_OPTIMISED = {
    "test_extremes",
    "test_numerics",
    "test_composite",
    "test_native",
    "test_sampling",
}

import jax  # noqa: E402  (after the scrub: jax reads JAX_* and XLA_FLAGS when it starts)
import pytest  # noqa: E402

pytest_plugins = ["nerfvol.testing.plugin"]

jax.config.update("jax_numpy_rank_promotion", "raise")

# The persistent compilation cache for the suite's own programs too (not only the jobs it
# starts): the xdist workers compile many of the same programs, and a second run loads them.
from nerfvol import compile_cache  # noqa: E402

compile_cache.enable()


@pytest.fixture(autouse=True)
def _xla_optimisation(request):
    """Full optimisation for the modules in FULLY_OPTIMISED, the fast compile elsewhere; on a
    switch the in-memory compiled programs are dropped (they were built the other way)."""
    full = request.module.__name__.rsplit(".", 1)[-1] in FULLY_OPTIMISED
    if jax.config.read("jax_disable_most_optimizations") == full:
        jax.clear_caches()
        jax.config.update("jax_disable_most_optimizations", not full)
    yield
