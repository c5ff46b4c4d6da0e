"""pytest plugin of ``nerfvol.testing`` (entry point ``pytest11``: loaded by any pytest run
in an environment where nerfvol is installed; nerfvol's own tests/conftest.py also names it).

Fixtures:

- ``nerfvol_scene``: a tiny built-in scene with its cached exact renders
  (:func:`nerfvol.testing.tiny_scene`), ``"spheres"`` unless parametrized indirectly:
  ``@pytest.mark.parametrize("nerfvol_scene", ["blobs"], indirect=True)``. Session-scoped.
- ``nerfvol_x64``: float64 enabled for the test (``jax.enable_x64``), off again after.
- ``nerfvol_precision``: parametrized over float32 and float64; the test runs inside
  :func:`nerfvol.testing.precision` and gets the dtype.
"""

from __future__ import annotations

import pytest  # nothing here imports jax before a fixture runs (a conftest may set it up first)


@pytest.fixture(scope="session")
def nerfvol_scene(request):
    from nerfvol.testing.scenes import tiny_scene

    return tiny_scene(getattr(request, "param", "spheres"))


@pytest.fixture
def nerfvol_x64():
    import jax

    with jax.enable_x64(True):
        yield


@pytest.fixture(params=["float32", "float64"])
def nerfvol_precision(request):
    from nerfvol.testing.kernel import precision

    with precision(request.param) as dt:
        yield dt
