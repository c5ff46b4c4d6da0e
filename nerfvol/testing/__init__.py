"""Test your own component against exact truth: compositing kernels, samplers, fields.

nerfvol's own suite runs on this module (tests/test_extremes.py, test_composite.py,
test_quadrature_orders.py, the training tests), so what it checks for you is what it checks
for itself.

- :func:`check_composite` runs a compositing function through closed forms (homogeneous,
  piecewise-constant / -linear media, an empty ray, an opaque far plane, a float64 loop) and
  the extremes matrix (sigma 0 .. 1e30, delta 0 .. 1e10, n up to 4096, float32 and float64),
  outputs and gradients, and ``sum(w) + T = 1``. It takes nerfvol's
  ``composite(t, sigma, color, *, rule, background, opaque_far)`` form, or the common
  ``(sigma, delta, color) -> (rgb, weights)`` one through :func:`from_weights`.
- :func:`check_sampler`: an inverse-CDF sampler's sortedness, bounds, a Kolmogorov-Smirnov
  test against its PDF, zero and infinite weights.
- :func:`converges`: train a field on a tiny built-in scene (:func:`tiny_scene`, exact
  renders cached on disk) for a fixed number of steps; the PSNR curve against exact truth.
- :func:`quadrature_order`: the order of a renderer's error against the exact solver.

Each check returns a :class:`Report` (every comparison, the worst error and where) and raises
:class:`CheckError` (an ``AssertionError``) with a message that says what failed and what
usually causes it. The pytest plugin (:mod:`nerfvol.testing.plugin`, registered as a
``pytest11`` entry point) adds the fixtures ``nerfvol_scene``, ``nerfvol_x64`` and
``nerfvol_precision``.

Example::

    import jax.numpy as jnp
    from nerfvol.testing import check_composite, from_weights

    def my_composite(sigma, delta, color):
        tau = sigma * delta
        before = jnp.cumsum(tau[..., :-1], -1)  # exclusive: T_0 = 1
        trans = jnp.exp(-jnp.concatenate([jnp.zeros_like(tau[..., :1]), before], -1))
        w = trans * -jnp.expm1(-tau)
        return jnp.sum(w[..., None] * color, -2), w

    report = check_composite(from_weights(my_composite))  # raises with a report if wrong
"""

from nerfvol._lazy import getattr_for

# Loaded on first use (as nerfvol's own re-exports): pytest loads this package's plugin
# (entry point pytest11) before any conftest runs, so importing it must not start jax.
_EXPORTS = {
    "CASES": "nerfvol.testing.composite",
    "CLOSED_FORMS": "nerfvol.testing.composite",
    "CheckError": "nerfvol.testing.report",
    "ConvergenceError": "nerfvol.testing.convergence",
    "ConvergenceResult": "nerfvol.testing.convergence",
    "DTYPES": "nerfvol.testing.composite",
    "EXTREMES": "nerfvol.testing.composite",
    "Finding": "nerfvol.testing.report",
    "Kernel": "nerfvol.testing.kernel",
    "Outputs": "nerfvol.testing.kernel",
    "QuadratureOrder": "nerfvol.testing.convergence",
    "Report": "nerfvol.testing.report",
    "TinyScene": "nerfvol.testing.scenes",
    "as_kernel": "nerfvol.testing.kernel",
    "as_tiny_scene": "nerfvol.testing.scenes",
    "assert_finite": "nerfvol.testing.composite",
    "check_composite": "nerfvol.testing.composite",
    "check_sampler": "nerfvol.testing.sampler",
    "converges": "nerfvol.testing.convergence",
    "evaluate": "nerfvol.testing.kernel",
    "exact_views": "nerfvol.testing.scenes",
    "from_weights": "nerfvol.testing.kernel",
    "one_sphere": "nerfvol.testing.scenes",
    "precision": "nerfvol.testing.kernel",
    "quadrature_errors": "nerfvol.testing.convergence",
    "quadrature_order": "nerfvol.testing.convergence",
    "ray_set": "nerfvol.testing.convergence",
    "scene_names": "nerfvol.testing.scenes",
    "tiny_config": "nerfvol.testing.scenes",
    "tiny_scene": "nerfvol.testing.scenes",
}


__all__ = [
    "CASES",
    "CLOSED_FORMS",
    "DTYPES",
    "EXTREMES",
    "CheckError",
    "ConvergenceError",
    "ConvergenceResult",
    "Finding",
    "Kernel",
    "Outputs",
    "QuadratureOrder",
    "Report",
    "TinyScene",
    "as_kernel",
    "as_tiny_scene",
    "assert_finite",
    "check_composite",
    "check_sampler",
    "converges",
    "evaluate",
    "exact_views",
    "from_weights",
    "one_sphere",
    "precision",
    "quadrature_errors",
    "quadrature_order",
    "ray_set",
    "scene_names",
    "tiny_config",
    "tiny_scene",
]


__getattr__ = getattr_for(__name__, globals(), _EXPORTS)
