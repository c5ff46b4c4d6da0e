"""Test configuration: one environment for the suite, whatever the user's shell says.

Before jax is imported (it reads its settings from the environment once), the variables that
change what nerfvol or jax do are removed from ``os.environ``, for this process and for every
subprocess a test starts (they inherit it): ``XLA_FLAGS`` (a device count, fast-math flags),
every ``JAX_*`` (platforms, x64, disabled jit, NaN checks, a multi-host coordinator that
``scripts/train.py`` would try to join), ``CXX`` (the fused kernel's compiler),
``NERFVOL_HOST_DEVICES`` and ``NERFVOL_TEST_FAULT``. A test that needs one of them sets it
itself (tests/test_native.py: a broken compiler). ``XLA_FLAGS`` then holds the suite's fast
compile only (below); a test that needs a device count adds it to them
(tests/test_sharding.py).

``NERFVOL_NATIVE`` is kept at ``1`` / ``require`` (what CI sets, so that a kernel that fails to
build fails the suite) and is ``auto`` otherwise: the kernel tests compare the fused kernel with
the pure-JAX one, so an inherited ``0`` (or a value that is not valid) must not turn them into
comparisons of the pure-JAX kernel with itself.

Silent rank promotion is an error everywhere in the suite. nerfvol's persistent compilation
cache is on in every worker (as in the jobs the tests start). The fixtures of nerfvol.testing's
pytest plugin are loaded here (also an installed ``pytest11`` entry point of the same name,
which pytest then loads only once).
"""

import collections
import os
import subprocess
import sys
import textwrap
from pathlib import Path

SCRUBBED = ("XLA_FLAGS", "CXX", "NERFVOL_HOST_DEVICES", "NERFVOL_TEST_FAULT")


def scrub(env) -> None:
    """Remove the settings above from the mapping ``env`` (in place); normalise the switch."""
    for key in [k for k in env if k.startswith("JAX_") or k in SCRUBBED]:
        del env[key]
    require = env.get("NERFVOL_NATIVE", "").strip().lower() in ("1", "require")
    env["NERFVOL_NATIVE"] = "1" if require else "auto"


scrub(os.environ)
# Most of the suite's time is XLA compiling small programs once. The fast compile, here and
# in the jobs the suite starts (they inherit both variables): LLVM's expensive passes off, and
# XLA's CPU fusions emitted by its older emitters instead of its fusion emitters. Each halves
# the compile time (the emitters: 39 -> 20 s of XLA compile in four test modules; the cold
# suite 403 -> 324 s on 2 cores). The programs compute the same HLO; results may differ by an
# ulp (a multiply-add fused or not). The modules in FULLY_OPTIMISED (the numerics at the
# extremes, the compositing quadrature against its closed forms, the samplers) are compiled
# as users compile them: full optimisation and the fusion emitters (``_compile_options``).
# tests/test_native.py is not: the fused kernel is C++ built at -O3 whatever XLA's setting,
# and its pure-JAX reference is the better reference for not sharing LLVM's optimised code.
# In every module, a program's machine code is generated as one LLVM module, not split into
# parts compiled in parallel threads: the two workers keep both cores busy already, and the
# parts cost CPU of their own (tests/test_native.py and test_numerics.py, compile cache off,
# runs alternated: 53.5 -> 43.2 s and 76.3 -> 68.6 s of CPU). It changes how the code is
# compiled, not what it computes; for the main job (full optimisation) it changed nothing
# measurable (first step 2.3-2.7 s either way), so nerfvol leaves it to users.
os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1"
os.environ["XLA_FLAGS"] = (
    "--xla_cpu_use_fusion_emitters=false --xla_cpu_parallel_codegen_split_count=1"
)
FULLY_OPTIMISED = {
    "test_extremes",
    "test_numerics",
    "test_composite",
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
from jax._src import compiler as _jax_compiler  # noqa: E402

from nerfvol import native  # noqa: E402

_default_compile_options = _jax_compiler.get_compile_options


def _compile_options(*args, env_options_overrides=None, **kwargs):
    """jax's compile options, with XLA's fusion emitters back on (``XLA_FLAGS`` above holds
    them off for the whole process) while the full optimisation is on: every compilation of
    a FULLY_OPTIMISED module as users compile it. jax has no global setting for XLA's options:
    this wraps its private ``get_compile_options``, the function that carries the per-jit
    ``jax.jit(..., compiler_options=...)`` to XLA (its compilation-cache key includes them)."""
    if not jax.config.read("jax_disable_most_optimizations"):
        env_options_overrides = {
            "xla_cpu_use_fusion_emitters": True,
            **(env_options_overrides or {}),
        }
    return _default_compile_options(*args, env_options_overrides=env_options_overrides, **kwargs)


_jax_compiler.get_compile_options = _compile_options


@pytest.fixture(scope="module", autouse=True)
def _xla_optimisation(request):
    """Full optimisation for the modules in FULLY_OPTIMISED, the fast compile elsewhere; on a
    switch the in-memory compiled programs are dropped (they were built the other way).
    Module-scoped, so that it switches before a module's own module-scoped fixtures run
    (pytest sets up an autouse fixture before the other fixtures of its scope): a trained run
    of a fixture and the test that evaluates it again compile alike."""
    full = request.module.__name__.rsplit(".", 1)[-1] in FULLY_OPTIMISED
    if jax.config.read("jax_disable_most_optimizations") == full:
        jax.clear_caches()
        jax.config.update("jax_disable_most_optimizations", not full)
    yield


def pytest_sessionstart(session):
    """The fused kernel's build (about 12 s on 2 cores, a fresh cache) starts in the background
    as the session starts, in the controller only: the xdist workers run the tests that do
    not need it meanwhile, and a worker that needs it waits on its build lock instead of
    building it (nothing to do when it is cached: the process checks and exits)."""
    if hasattr(session.config, "workerinput") or os.environ["NERFVOL_NATIVE"] == "0":
        return
    cmd = [sys.executable, "-m", "nerfvol.native"]
    session.config._nerfvol_build = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )


# Test modules that never use the fused kernels (nor start a job that does): they run first, so
# that the xdist workers have work while the controller builds the kernels on a cold machine
# instead of waiting on its build lock (the build takes about 12-25 s of the 2 cores).
KERNEL_FREE = {
    "test_config",
    "test_data",
    "test_geometry",
    "test_house",
    "test_rays",
    "test_readme",
    "test_scenes",
    "test_solver",
}


def pytest_collection_modifyitems(session, config, items):
    """Modules in the order the workers take them (``--dist loadfile
    --no-loadscope-reorder``): the KERNEL_FREE ones first, then the rest; within each group the
    modules with more tests first (xdist's own order, which alone would start with the kernels'
    tests and wait on the build)."""
    counts = collections.Counter(item.module.__name__ for item in items)

    def key(item):
        name = item.module.__name__
        return name.rsplit(".", 1)[-1] not in KERNEL_FREE, -counts[name], name

    items.sort(key=key)  # stable: a module's tests keep their order


def pytest_sessionfinish(session):
    build = getattr(session.config, "_nerfvol_build", None)
    if build is not None:
        build.wait()


@pytest.fixture(scope="session")
def dataset_cache() -> str:
    """The rendered-dataset cache the whole run shares (the repository's ``.cache/datasets``,
    the configs' default): a test that only needs a scene's views renders them once per machine,
    not once per test. ``data.ensure_dataset`` renders to a temporary folder and renames it,
    so workers that render the same views at once each end with a complete copy."""
    from nerfvol.config import Config

    return str(Path(__file__).resolve().parents[1] / Config().scene.cache_dir)


@pytest.fixture
def host_devices_env():
    """``env(n)``: this process's environment for a job on ``n`` host devices, the device
    count added to the suite's ``XLA_FLAGS`` (the fast compile kept) and the CPU platform."""

    def env(n: int) -> dict:
        flags = f"{os.environ['XLA_FLAGS']} --xla_force_host_platform_device_count={n}"
        return dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")

    return env


@pytest.fixture
def stand_in_cxx(tmp_path):
    """A stand-in for the C++ compiler (for ``CXX``) that takes ``STAND_IN_SECONDS`` a call and
    "builds" the fused kernels by linking a copy of the real build: tests of the build's
    bookkeeping (its lock, a damaged cache) without a 12-second compile each."""
    if not native.enabled():
        pytest.skip("no fused kernel on this machine (CI builds it: NERFVOL_NATIVE=1)")
    real = native.status()  # the real build, to link
    fake = tmp_path / "cxx"
    fake.write_text(
        textwrap.dedent(f"""\
        #!{sys.executable}
        import os, shutil, sys, time
        args = sys.argv[1:]
        out = args[args.index("-o") + 1]
        time.sleep(float(os.environ.get("STAND_IN_SECONDS", "0")))
        if "-c" in args:
            open(out, "wb").close()
        else:
            shutil.copyfile({real["path"]!r}, out)
        """)
    )
    fake.chmod(0o755)
    return fake
