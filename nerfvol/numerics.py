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
    "depth_factor",
    "depth_skew_factor",
    "density_activation",
    "exclusive_cumsum",
    "fold_reduce",
    "max_optical_depth",
    "safe_div",
    "safe_exp",
    "safe_normalize",
    "weighted_sum",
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


CUMSUM_METHODS = ("xla", "pairwise", "blocked")


def cumsum(
    x: jax.Array,
    axis: int = -1,
    *,
    method: str = "xla",
    reverse: bool = False,
    exclusive: bool = False,
) -> jax.Array:
    """Cumulative sum with O(log n) rounding error per prefix, not O(n).

    Exists for accuracy: a sequential float32 running sum of n terms drifts by up to
    ``n * eps`` relative, which for 4096 samples is ~5e-4 in a transmittance.
    ``reverse=True`` gives suffix sums ``y_i = sum_{j >= i} x_j``; ``exclusive=True`` leaves
    out ``x_i`` itself (``y_i = sum_{j < i} x_j``, or ``j > i`` reversed) by a shift or a
    strictly triangular block, never by subtracting ``x_i`` (see :func:`exclusive_cumsum`).

    - ``method="xla"`` (default) is ``jnp.cumsum``: this jax lowers it to a reduce-window
      that XLA rewrites into a log-depth tree (max relative error ~2.5e-7 for float32 at
      any n up to 4096, see tests/test_numerics.py).
    - ``method="pairwise"`` is an explicit ``associative_scan`` tree, for backends whose
      cumsum is sequential.
    - ``method="blocked"`` exists for speed on XLA's CPU backend, where the reduce-window
      tree makes several passes over the data (~7 ms for 2^16 x 64 float32): the axis is
      cut into blocks of ``b`` (16 up to n = 64, else 32) elements, each block's prefix
      sums are one matmul with a (strictly, if exclusive) triangular ones matrix (``b``
      fused multiply-adds per output, run by the CPU's matmul kernel), and each block is
      offset by the tree-summed exclusive prefix of the block totals (each total a
      separate ``sum``).  Within a block the rounding is that of a ``b``-term dot product
      in the order of the CPU's matmul kernel (at worst sequential, ``b`` eps), so for
      n <= 256 it is within a factor 2 of the tree and below 4e-7 relative in float32
      (tested against float64; the factor depends on the CPU's kernel: 1.0 on one machine,
      1.5 at n = 16 on another), and ~3x faster at n = 64; meant for n <= 256 (the work
      grows like n b).  Inputs must
      be finite: the matmul multiplies every entry by 0 or 1, and ``inf * 0`` is NaN.
      Its transpose (the backward pass) is again a blocked matmul.
    """
    if method not in CUMSUM_METHODS:
        raise ValueError(f"cumsum: unknown method {method!r}; allowed: {CUMSUM_METHODS}")
    x = jnp.asarray(x)
    axis = axis % x.ndim
    if method == "blocked":
        y = jnp.moveaxis(x, axis, -1) if axis != x.ndim - 1 else x
        y = _blocked_cumsum_last(y, reverse, exclusive)
        return jnp.moveaxis(y, -1, axis) if axis != x.ndim - 1 else y
    if method == "xla":
        xs = jnp.flip(x, axis) if reverse else x
        y = jnp.cumsum(xs, axis=axis)
    else:
        y = jax.lax.associative_scan(jnp.add, x, axis=axis, reverse=reverse)
    if exclusive:
        y = jnp.moveaxis(_shift(jnp.moveaxis(y, axis, -1), reverse and method != "xla"), -1, axis)
    return jnp.flip(y, axis) if (method == "xla" and reverse) else y


def _blocked_cumsum_last(x: jax.Array, reverse: bool, exclusive: bool) -> jax.Array:
    """:func:`cumsum` ``method="blocked"`` along the last axis."""
    n = x.shape[-1]
    if n == 0:
        return x
    b = min(16 if n <= 64 else 32, n)
    n_blocks = -(-n // b)
    pad = n_blocks * b - n
    batch = x.shape[:-1]
    if pad:
        widths = [(0, 0)] * (x.ndim - 1) + ([(pad, 0)] if reverse else [(0, pad)])
        x = jnp.pad(x, widths)
    xb = x.reshape(batch + (n_blocks, b))
    ones = np.triu(np.ones((b, b), x.dtype), k=1 if exclusive else 0)  # [j, i]: j <= i (<)
    tri = ones.T if reverse else ones
    if n_blocks > 1:  # one more column of ones: the block totals come out of the same matmul
        tri = np.concatenate([tri, np.ones((b, 1), x.dtype)], axis=1)
    within = jax.lax.dot_general(
        xb,
        jnp.asarray(tri),
        (((xb.ndim - 1,), (0,)), ((), ())),
        precision=jax.lax.Precision.HIGHEST,
    )
    if n_blocks > 1:
        totals = within[..., b]
        carry = cumsum(totals, axis=-1, method="xla", reverse=reverse, exclusive=True)
        within = within[..., :b] + carry[..., None]
    out = within.reshape(batch + (n_blocks * b,))
    if pad:
        out = out[..., pad:] if reverse else out[..., :n]
    return out


def _fold(p: jax.Array, groups: int, op) -> jax.Array:
    """Reduce ``p [..., groups * C]`` over its ``groups`` contiguous groups of C with ``op``,
    by folding in halves (``op(p[:h], p[h:])`` on contiguous slices; an odd length carries its
    last group to the next level): returns ``[..., C]``."""
    c = p.shape[-1] // groups
    m = groups
    while m > 1:
        h = m // 2
        folded = op(p[..., : h * c], p[..., h * c : 2 * h * c])
        p = jnp.concatenate([folded, p[..., 2 * h * c :]], axis=-1) if m % 2 else folded
        m = h + m % 2
    return p


def fold_reduce(x: jax.Array, op=jnp.add) -> jax.Array:
    """Reduce the last axis of ``x`` with the associative ``op`` (``jnp.add``, ``jnp.maximum``,
    ``jnp.minimum``) by pairwise folding; ``[..., n] -> [...]``.

    Exists for speed on XLA's CPU backend, where a reduction whose input is an elementwise
    expression is lowered to a library reduction over a materialised copy (~3 ms per 2^22
    float32 elements for ``max``); folding contiguous halves stays one vectorised loop
    fusion with its producer.  For sums this is pairwise summation: rounding error
    ~log2(n) eps, not n eps.
    """
    return _fold(x, x.shape[-1], op)[..., 0]


def weighted_sum(w: jax.Array, values: jax.Array) -> jax.Array:
    """``sum_i w[..., i] values[..., i, :]`` (``w [..., n]``, ``values [..., n, C]`` -> ``[..., C]``).

    Exists for speed and accuracy on XLA's CPU backend.  Reducing ``w[..., None] * values``
    over the sample axis (a non-minor axis with a minor axis of C = 3) runs at a small
    fraction of memory bandwidth, and a contraction (``einsum``, a batched matrix-vector
    product) pays a per-ray call (~3x slower than this at n = 64).  Here the products are
    laid out flat, ``[..., n C]`` (a free reshape), and folded in halves (see
    :func:`fold_reduce`): pairwise summation, rounding error ~log2(n) eps.
    """
    n, c = values.shape[-2], values.shape[-1]
    return _fold((w[..., None] * values).reshape(values.shape[:-2] + (n * c,)), n, jnp.add)


def _shift(inclusive: jax.Array, reverse: bool) -> jax.Array:
    """Exclusive prefix (or suffix) from an inclusive one by a shift, not a subtraction."""
    zero = jnp.zeros_like(inclusive[..., :1])
    if reverse:
        return jnp.concatenate([inclusive[..., 1:], zero], axis=-1)
    return jnp.concatenate([zero, inclusive[..., :-1]], axis=-1)


def exclusive_cumsum(x: jax.Array, axis: int = -1, *, method: str = "xla") -> jax.Array:
    """``y_i = sum_{j < i} x_j`` along ``axis`` (same shape as ``x``; ``y_0 = 0``).

    Exists because transmittance T_i = exp(-sum_{j<i} sigma_j delta_j) needs the sum of the
    intervals *before* i, and writing it as ``cumsum(x) - x`` cancels catastrophically
    (``(1e30 + 1) - 1e30 = 0``, ``inf - inf = nan``).  As accurate as :func:`cumsum`, whose
    ``method`` it takes.
    """
    return cumsum(x, axis=axis, method=method, exclusive=True)


def _series_coeffs(kind: str, dtype) -> np.ndarray:
    """Taylor coefficients of tau^1, tau^2, ... for :func:`depth_factor` / skew factor."""
    from math import factorial

    f64 = np.dtype(dtype) == np.float64
    if kind == "depth":  # sum_{k>=2} (-1)^k (k - 1) tau^(k-1) / k!
        terms = 14 if f64 else 8  # truncation < eps / 4 relative below the switch 0.25
        return np.array([(-1) ** k * (k - 1) / factorial(k) for k in range(2, terms + 2)])
    # skew: sum_{k>=0} (-1)^k tau^(k+1) / (k! (k+2) (k+3)), truncation < eps / 4 below 1
    terms = 18 if f64 else 11
    return np.array([(-1) ** k / (factorial(k) * (k + 2) * (k + 3)) for k in range(terms)])


def _horner_times_tau(coeffs: np.ndarray, ts: jax.Array) -> jax.Array:
    """``sum_k coeffs[k] ts^(k + 1)`` by Horner's rule, in the dtype of ``ts`` (the
    coefficients are Python floats, weakly typed: a NumPy float64 would promote float32
    under x64)."""
    acc = jnp.full_like(ts, float(coeffs[-1]))
    for c in coeffs[-2::-1]:
        acc = acc * ts + float(c)
    return acc * ts


_DEPTH_SWITCH = 0.25
_SKEW_SWITCH = 1.0


def _series_or_closed_form(tau, alpha, switch, kind, closed):
    """``kind``'s Taylor series below ``switch``, ``closed(tau, alpha)`` above, each branch on
    a guarded argument (series: 0 above the switch; closed form: 1 below it, and tau clipped
    to ``finfo.max`` so that an overflowed ``sigma * delta = inf`` stays finite): finite
    value and gradient for every tau in ``[0, inf]``. ``alpha = -expm1(-tau)`` if None."""
    tau = jnp.asarray(tau, _float_dtype(tau))
    if alpha is None:
        alpha = -jnp.expm1(-tau)
    small = tau < switch
    ts = jnp.where(small, tau, 0)
    tl = jnp.where(small, 1, jnp.minimum(tau, float(jnp.finfo(tau.dtype).max)))
    return jnp.where(
        small, _horner_times_tau(_series_coeffs(kind, tau.dtype), ts), closed(tl, alpha)
    )


def depth_factor(tau: jax.Array, alpha: jax.Array | None = None) -> jax.Array:
    """``h(tau) = (1 - e^-tau (1 + tau)) / tau`` for ``tau >= 0`` (``h(0) = 0``, ``-> 1/tau``).

    The depth moment of a homogeneous interval: with density sigma on ``[a, a + D]``,
    ``tau = sigma D``, ``int_a^(a+D) (u - a) sigma e^(-sigma (u - a)) du = D h(tau)``, so the
    mean termination point *given* termination in the interval is ``a + D g(tau)`` with
    ``g(tau) = h(tau) / alpha = 1/tau - 1/expm1(tau)`` (1/2 at 0, ~1/tau for large tau).
    Shared by the exact solver and the compositing kernel.

    Exists because the closed form cancels catastrophically as tau -> 0 (``1 - e^-tau (1 +
    tau)`` ~ tau^2 / 2) and is ``inf * 0`` at tau = inf.  Taylor series below 0.25 (8 terms
    in float32, 14 in float64: truncation below eps / 4), ``(alpha - tau (1 - alpha)) / tau``
    above (``alpha = -expm1(-tau)``, passed in when known; at most a factor ~8 cancellation
    at the switch), with tau clipped to ``finfo.max`` in that branch so that an overflowed
    ``sigma * delta = inf`` gives 0, not NaN.  Value and gradient are finite for every tau
    in ``[0, inf]``; both branches are evaluated on guarded arguments.
    """
    return _series_or_closed_form(
        tau, alpha, _DEPTH_SWITCH, "depth", lambda t, a: (a - t * (1 - a)) / t
    )


def depth_skew_factor(tau: jax.Array, alpha: jax.Array | None = None) -> jax.Array:
    """``K(tau) = (tau - 2 + (tau + 2) e^-tau) / tau^2`` for ``tau >= 0`` (``K(0) = 0``).

    ``K = tau J(tau)`` with ``J(tau) = int_0^1 x (1 - x) e^(-tau x) dx``: the first-order
    change of the depth moment :func:`depth_factor` when the density inside an interval
    is linear instead of constant (same optical depth tau).  With end densities s0, s1 and
    ``r = (s1 - s0) / (s1 + s0)`` in [-1, 1], the moment is ``h(tau) + r K(tau) +
    O(r^2)``: exact for r = 0 and, to first order in tau, for every r (the centroid of a
    trapezoid).  ``0 <= K <= min(tau / 6, 1 / tau)``.

    Exists for the same reasons as :func:`depth_factor`: the closed form cancels like
    tau^3 / tau^3 as tau -> 0 and overflows as tau -> inf.  Taylor series below 1 (11
    terms in float32, 18 in float64), ``((1 - 2/tau) + (1 + 2/tau)(1 - alpha)) / tau``
    above (at most ~20x cancellation at the switch), tau clipped to ``finfo.max`` there.
    """

    def closed(t, a):
        inv = 1 / t
        return ((1 - 2 * inv) + (1 + 2 * inv) * (1 - a)) * inv

    return _series_or_closed_form(tau, alpha, _SKEW_SWITCH, "skew", closed)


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


def is_concrete(x) -> bool:
    """True when ``x`` holds values we can look at now (not a tracer under jit/vmap/grad):
    eager input checks run only then, since a traced program cannot raise on data."""
    return not isinstance(x, jax.core.Tracer)
