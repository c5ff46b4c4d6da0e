"""Safe numerical primitives shared by the kernels (rays, sampling, composite).

Every function here exists because the obvious one-liner fails somewhere: it overflows,
produces ``inf * 0 = nan`` in a backward pass, or loses accuracy.  Each docstring says
where.  Epsilons come from ``jnp.finfo`` of the working dtype, never from a magic ``1e-10``.

Two JAX facts drive most of the code:

- ``jnp.where(c, a, b)`` evaluates (and differentiates) both branches, so a branch that is
  ``nan`` or ``inf`` where it is *not* selected still poisons the gradient with
  ``0 * nan``.  We therefore guard the *argument* of the dangerous operation, not only the
  result.
- XLA on the CPU flushes float32 denormals (below ``finfo.tiny`` ~ 1.2e-38) to zero.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "color_activation",
    "cumsum",
    "density_activation",
    "exclusive_cumsum",
    "max_optical_depth",
    "safe_div",
    "safe_exp",
    "safe_normalize",
]


def _float_dtype(x) -> np.dtype:
    """The inexact dtype computations on ``x`` happen in (integers promote to float)."""
    return jnp.result_type(x, 0.0)


def max_optical_depth(dtype) -> float:
    """Optical depth past which ``exp(-tau)`` is exactly 0 in ``dtype``, subnormals included.

    Exists so that kernels can saturate per-interval optical depths at a *finite* value
    without changing any result: ``exp(-tau)`` and its derivative are already exactly zero
    there, and a finite cap keeps every intermediate (and every cumulative sum of at most
    ``finfo.max / cap`` intervals) finite, so no backward pass meets ``inf * 0``.
    About 105 for float32 and 746 for float64 (conservative where denormals are flushed,
    as XLA on the CPU does for both).
    """
    fi = jnp.finfo(dtype)
    return float(np.ceil(-np.log(float(fi.smallest_subnormal)))) + 1.0


def cumsum(x: jax.Array, axis: int = -1, *, method: str = "xla") -> jax.Array:
    """Inclusive cumulative sum with O(log n) rounding error per prefix, not O(n).

    Exists for accuracy: a sequential float32 running sum of n terms drifts by up to
    ``n * eps`` relative, which for 4096 samples is ~5e-4 in a transmittance.
    ``method="xla"`` (default) is ``jnp.cumsum``: this jax lowers it to a reduce-window
    that XLA rewrites into a log-depth tree, and its transpose is again a cumsum, which
    makes the backward pass ~1.3x faster than differentiating an explicit scan.  The
    n = 4096 test in tests/test_extremes.py guards that accuracy.  ``method="pairwise"``
    is an explicit ``associative_scan`` tree, for backends whose cumsum is sequential.
    """
    if method == "xla":
        return jnp.cumsum(x, axis=axis)
    if method == "pairwise":
        return jax.lax.associative_scan(jnp.add, x, axis=axis)
    raise ValueError(f"cumsum: unknown method {method!r}; allowed: ('xla', 'pairwise')")


def exclusive_cumsum(x: jax.Array, axis: int = -1) -> jax.Array:
    """``y_i = sum_{j < i} x_j`` along ``axis`` (same shape as ``x``; ``y_0 = 0``).

    Exists because transmittance T_i = exp(-sum_{j<i} sigma_j delta_j) needs the sum of the
    intervals *before* i, and writing it as ``cumsum(x) - x`` cancels catastrophically
    (``(1e30 + 1) - 1e30 = 0``, ``inf - inf = nan``).  As accurate as :func:`cumsum`.
    """
    x = jnp.asarray(x)
    axis = axis % x.ndim
    inclusive = cumsum(x, axis=axis)
    n = x.shape[axis]
    zeros = jnp.zeros_like(jax.lax.slice_in_dim(x, 0, 1, axis=axis))
    return jnp.concatenate([zeros, jax.lax.slice_in_dim(inclusive, 0, n - 1, axis=axis)], axis)


def safe_exp(x: jax.Array) -> jax.Array:
    """``exp(x)`` with the argument clipped at ``log(finfo.max)``, so it never returns inf.

    Exists because ``exp`` of a large argument is ``inf`` and its gradient ``inf`` too;
    multiplied by a zero cotangent that is ``nan``.  The clip is on the argument, so the
    gradient past the clip is exactly 0 instead.
    """
    x = jnp.asarray(x, _float_dtype(x))
    fi = jnp.finfo(x.dtype)
    # A few ulp below log(max): log(max) itself may round up in x.dtype and overflow.
    x_max = float(np.log(fi.max)) * (1 - 16 * float(fi.eps))
    return jnp.exp(jnp.minimum(x, x_max))


def safe_div(x: jax.Array, y: jax.Array) -> jax.Array:
    """``x / y`` where ``y != 0``, and exactly 0 (with zero gradient) where ``y == 0``.

    Exists because ``jnp.where(y == 0, 0, x / y)`` still differentiates ``x / y`` at
    ``y = 0`` and returns ``nan`` gradients; here the denominator itself is replaced by 1
    where it is 0, so neither branch ever divides by zero.  Shapes must match exactly or
    broadcast without rank promotion.
    """
    dtype = jnp.result_type(x, y, 0.0)
    x = jnp.asarray(x, dtype)
    y = jnp.asarray(y, dtype)
    nonzero = y != 0
    return jnp.where(nonzero, x / jnp.where(nonzero, y, 1), 0)


def safe_normalize(v: jax.Array, axis: int = -1) -> jax.Array:
    """Unit vector ``v / |v|`` along ``axis``; the zero vector maps to 0 with gradient 0.

    Exists because ``v / jnp.linalg.norm(v)`` is ``nan`` at 0 (value and gradient), and
    overflows to 0 once ``|v|^2`` exceeds ``finfo.max`` (``|v|`` > 1.8e19 in float32).  We
    divide by ``max|v_k|`` first (a scale the result does not depend on, so it is excluded
    from differentiation) and guard both divisions at the argument.  Never raises.
    """
    v = jnp.asarray(v, _float_dtype(v))
    scale = jax.lax.stop_gradient(jnp.max(jnp.abs(v), axis=axis, keepdims=True))
    nonzero = scale > 0
    u = v / jnp.where(nonzero, scale, 1)
    norm2 = jnp.sum(u * u, axis=axis, keepdims=True)  # in [1, dim] where nonzero
    return jnp.where(nonzero, u * jax.lax.rsqrt(jnp.where(nonzero, norm2, 1)), 0)


def density_activation(raw: jax.Array, bias: float = -1.0) -> jax.Array:
    """Density ``sigma = softplus(raw + bias) >= 0`` from an unconstrained network output.

    Exists to avoid *dead density*: with ``relu`` (original NeRF) a ray whose raw outputs
    are all negative gets exactly zero gradient and that region can never become occupied
    again.  ``softplus`` has a strictly positive slope everywhere.  The shift ``bias = -1``
    (mip-NeRF's density bias) starts a freshly initialised network with small density
    (softplus(-1) ~ 0.31) instead of 0.69, so early rays are not all opaque.
    ``jax.nn.softplus`` is evaluated as ``logaddexp(x, 0)``: finite with finite gradient
    (0 or 1) even for ``raw = +-1e30``, in float32 and float64.
    """
    raw = jnp.asarray(raw, _float_dtype(raw))
    return jax.nn.softplus(raw + bias)


def color_activation(raw: jax.Array) -> jax.Array:
    """Colour ``c = sigmoid(raw)`` in [0, 1] from an unconstrained network output.

    Exists to make the [0, 1] range (and the finite gradient ``s (1 - s)``, which is
    exactly 0, not ``nan``, at ``raw = +-1e30``) a property of one named function that the
    tests sweep, rather than of whichever expression a model happens to write.
    """
    raw = jnp.asarray(raw, _float_dtype(raw))
    return jax.nn.sigmoid(raw)
