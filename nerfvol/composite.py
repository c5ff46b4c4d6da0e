"""Emission-absorption compositing: from (t, sigma, color) along rays to pixel values.

Physics (emission-absorption only, |d| = 1 so t is arc length):

    L = L_bg T(near, far) + int_near^far T(near, t) sigma(t) c(t) dt,
    T(a, b) = exp(-int_a^b sigma(u) du).

Notation contract (shared by the whole package):

- ``t``: fencepost distances along the ray, ``[..., n + 1]``, sorted (non-decreasing), in
  world units; interval i is ``[t_i, t_{i+1}]`` with length ``delta_i = t_{i+1} - t_i``.
- ``sigma``: density, units 1/length: ``[..., n]`` (rule ``"constant"``: one value per
  interval) or ``[..., n + 1]`` (rule ``"linear"``: one value per fencepost).
- ``color``: emitted radiance, linear (not sRGB): ``[..., n, C]`` or ``[..., n + 1, C]``,
  with the same per-interval / per-fencepost convention as ``sigma``.
- ``w``: weights ``[..., n]``, ``w_i >= 0``, ``sum(w) <= 1``; ``T_final = 1 - sum(w)`` up to
  rounding.
- Leading ``...`` are batch axes (any number, including none); they must agree exactly
  between ``t``, ``sigma`` and ``color``.  The last axis (last two for colour) runs along
  the ray.

Where sigma and c are *evaluated* inside an interval is a sampling choice (see
``nerfvol.sampling``); this module only integrates the values it is given.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol.numerics import cumsum, max_optical_depth, safe_div

__all__ = ["RULES", "DEPTH_WHEN_EMPTY", "Composited", "check_sorted", "composite"]

RULES = ("constant", "linear")
DEPTH_WHEN_EMPTY = ("far", "zero", "normalized")


class Composited(NamedTuple):
    """Outputs of :func:`composite` (``...`` are the batch axes of the inputs).

    Attributes:
      color: ``[..., C]`` composited radiance, background included.
      depth: ``[...]`` expected termination distance, see ``depth_when_empty``.
      opacity: ``[...]`` ``sum(weights)``, the probability that the ray terminates in
        ``[near, far]`` (1 with ``opaque_far``).
      weights: ``[..., n]`` per-interval termination probabilities ``w_i``.
      transmittance: ``[...]`` final transmittance ``T(near, far)`` that the background is
        seen through (0 with ``opaque_far``).
      fencepost_transmittance: ``[..., n + 1]`` ``T(near, t_i)`` of the medium alone, first
        entry 1 (the opaque far plane is not included, so the last entry is the
        transmittance just in front of it).  Non-increasing up to rounding: prefix sums
        from the tree-shaped cumulative sum may step down by ~log2(n) ulp, so T can rise by a relative
        ~log2(n) eps tau; the weights are non-negative regardless.
    """

    color: jax.Array
    depth: jax.Array
    opacity: jax.Array
    weights: jax.Array
    transmittance: jax.Array
    fencepost_transmittance: jax.Array


def _is_concrete(x) -> bool:
    """True when ``x`` holds values we can look at now (not a tracer under jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def check_sorted(t) -> None:
    """Raise ValueError if a *concrete* ``t [..., n + 1]`` is not non-decreasing (or NaN).

    Under ``jit``/``vmap``/``grad`` the values are not known at trace time and the check is
    skipped silently (a traced program cannot raise on data).  Inside :func:`composite`
    negative intervals are then clamped to length 0, which is also what absorbs the
    harmless ``-1 ulp`` deltas that float32 rounding of fenceposts can produce.
    """
    if not _is_concrete(t):
        return
    t = np.asarray(t)
    if t.shape[-1] < 2:
        return
    delta = np.diff(t, axis=-1)
    bad = ~(delta >= 0)  # catches NaN too
    if np.any(bad):
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        batch, i = idx[:-1], idx[-1]
        raise ValueError(
            f"t must be sorted (non-decreasing, no NaN) along the last axis; t has shape "
            f"{t.shape} and at batch index {batch}: t[{i}] = {float(t[idx])} > "
            f"t[{i + 1}] = {float(t[batch + (i + 1,)])}"
        )


def _check_shapes(rule, t, sigma, color):
    """Trace-time shape checks; returns (batch_shape, n, C)."""
    if t.ndim < 1 or t.shape[-1] < 2:
        raise ValueError(
            f"composite(rule={rule!r}): t has shape {t.shape}; expected t [..., n + 1] "
            "with at least two fenceposts (n >= 1 intervals)"
        )
    batch, n = t.shape[:-1], t.shape[-1] - 1
    m = n if rule == "constant" else n + 1
    what = "n" if rule == "constant" else "n + 1"
    if sigma.shape != batch + (m,):
        raise ValueError(
            f"composite(rule={rule!r}): sigma has shape {sigma.shape} but t has shape "
            f"{t.shape}; expected sigma [..., {what}] = {batch + (m,)} for n = {n} intervals"
        )
    if color.ndim != sigma.ndim + 1 or color.shape[:-1] != batch + (m,):
        c = color.shape[-1] if color.ndim else "C"
        raise ValueError(
            f"composite(rule={rule!r}): color has shape {color.shape} but t has shape "
            f"{t.shape}; expected color [..., {what}, C] = {batch + (m, c)} for n = {n} "
            "intervals"
        )
    return batch, n, color.shape[-1]


def composite(
    t: jax.Array,
    sigma: jax.Array,
    color: jax.Array,
    *,
    rule: str = "constant",
    background=0.0,
    opaque_far: bool = False,
    depth_when_empty: str = "far",
    validate: bool = True,
) -> Composited:
    """Composite densities and colours along rays by emission-absorption quadrature.

    Rule ``"constant"`` (NeRF): sigma_i and c_i constant on interval i,

        tau_i   = sigma_i delta_i,                   delta_i = t_{i+1} - t_i
        T_i     = exp(-sum_{j<i} tau_j)              (exclusive cumulative sum, tree-shaped)
        alpha_i = 1 - exp(-tau_i) = -expm1(-tau_i)   (exact for tiny tau)
        w_i     = T_i alpha_i,      C = sum_i w_i c_i + T_n L_bg.

    Exact for piecewise-constant media whose jumps sit on fenceposts.

    Rule ``"linear"`` (Uy et al. 2023, "NeRF revisited: fixing quadrature instability in
    volume rendering", Eq. 11-13): sigma is given at fenceposts and linear in between, so
    ``tau_i = (sigma_i + sigma_{i+1}) delta_i / 2`` and T_i, w_i = T_i (1 - exp(-tau_i))
    are *exact* for piecewise-linear sigma.  Colour is also given at fenceposts; inside
    interval i it is the density-weighted mean
    ``(sigma_i c_i + sigma_{i+1} c_{i+1}) / (sigma_i + sigma_{i+1})`` of its end colours
    (the trapezoid rule on the emission sigma c over the trapezoid rule on sigma; the plain
    mean where both ends are empty).  That is exact for constant colour (any
    piecewise-linear sigma), second-order accurate in delta for smooth fields, and an
    interval that enters an opaque surface takes the surface's colour rather than half of
    it (the emission of empty space is 0).

    Depth is the expected termination distance ``sum_i w_i m_i`` with ``m_i`` the interval
    midpoint (a one-hot weight gives the interval centre), completed according to
    ``depth_when_empty`` for the probability ``T_final`` of not terminating:

    - ``"far"`` (default): ``sum_i w_i m_i + T_final t_far``, i.e. the leftover mass ends at
      the far plane.  Smooth in the inputs; equals ``t_far`` for an empty ray.
    - ``"zero"``: ``sum_i w_i m_i`` (NeRF's depth map); 0 for an empty ray.
    - ``"normalized"``: ``sum_i w_i m_i / opacity``, the mean depth *given* termination in
      [near, far]; ``t_far`` where opacity is exactly 0 (guarded, finite gradient).  Its
      gradient genuinely scales like 1/opacity, so it can overflow for nearly empty rays.

    Numerics: per-interval optical depths are saturated at
    :func:`nerfvol.numerics.max_optical_depth` (about 105 in float32), where ``exp(-tau)``
    is already exactly 0, so no output or gradient changes, but ``sigma = 1e30`` times
    ``delta = 1e10`` (``inf`` in float32) never reaches the cumulative sum and no backward
    pass sees ``inf * 0``.  Negative deltas (unsorted t) are clamped to 0; with
    ``validate=True`` a concrete unsorted ``t`` raises instead (skipped under jit).

    Args:
      t: ``[..., n + 1]`` sorted fenceposts, n >= 1.
      sigma: ``[..., n]`` (constant) or ``[..., n + 1]`` (linear), ``>= 0`` (use
        :func:`nerfvol.numerics.density_activation`; negative values are not clamped).
      color: ``[..., n, C]`` (constant) or ``[..., n + 1, C]`` (linear).
      rule: ``"constant"`` or ``"linear"``.
      background: background radiance seen through ``T_final``: a scalar, a ``[C]``
        colour, or a per-ray ``[..., C]`` colour (broadcast explicitly).
      opaque_far: if True the far plane is opaque (infinite optical depth right at
        ``t_far``): the leftover transmittance ``T(near, far)`` becomes termination at
        ``t_far`` with the colour at the far end of the ray (the last interval's colour for
        ``"constant"``, the last fencepost's for ``"linear"``).  It is added to the last
        weight (so ``sum(w) = 1``, ``transmittance = 0``), placed at ``t_far`` (not the
        interval midpoint) in the depth, and the background contributes nothing.
      depth_when_empty: ``"far"``, ``"zero"`` or ``"normalized"``, see above.
      validate: check that a concrete ``t`` is sorted and a concrete ``sigma`` is
        non-negative, raising ValueError (eager calls only; silently skipped when traced).

    Returns:
      :class:`Composited` with ``color [..., C]``, ``depth [...]``, ``opacity [...]``,
      ``weights [..., n]``, ``transmittance [...]``, ``fencepost_transmittance [..., n+1]``.

    Raises:
      ValueError: at trace time for an unknown rule/option or inconsistent shapes (the
        message names the shapes); eagerly for unsorted t or negative sigma if validate.

    Example: one interval of length 1 with sigma = ln 2 has tau = ln 2, alpha = 0.5:

    >>> import jax.numpy as jnp
    >>> out = composite(jnp.array([0.0, 1.0]), jnp.array([jnp.log(2.0)]),
    ...                 jnp.array([[1.0, 0.0, 0.0]]), background=jnp.array([0.0, 0.0, 1.0]))
    >>> out.weights, out.opacity, out.transmittance, out.depth
    (Array([0.5], dtype=float32), Array(0.5, dtype=float32), Array(0.5, dtype=float32), \
Array(0.75, dtype=float32))
    >>> out.color  # half red from the medium, half blue from the background
    Array([0.5, 0. , 0.5], dtype=float32)
    """
    if rule not in RULES:
        raise ValueError(f"composite: unknown rule {rule!r}; allowed rules are {RULES}")
    if depth_when_empty not in DEPTH_WHEN_EMPTY:
        raise ValueError(
            f"composite: unknown depth_when_empty {depth_when_empty!r}; allowed values are "
            f"{DEPTH_WHEN_EMPTY}"
        )
    dtype = jnp.result_type(t, sigma, color, 0.0)
    t, sigma, color = (jnp.asarray(a, dtype) for a in (t, sigma, color))
    batch, n, n_channels = _check_shapes(rule, t, sigma, color)
    background = jnp.asarray(background, dtype)
    try:
        np.broadcast_shapes(background.shape, batch + (n_channels,))
        if background.ndim > len(batch) + 1:
            raise ValueError
    except ValueError:
        raise ValueError(
            f"composite(rule={rule!r}): background has shape {background.shape}; expected "
            f"a scalar, [C] = ({n_channels},) or [..., C] = {batch + (n_channels,)}"
        ) from None
    background = jnp.broadcast_to(background, batch + (n_channels,))
    if validate:
        check_sorted(t)
        if _is_concrete(sigma) and not np.all(np.asarray(sigma) >= 0):
            raise ValueError(
                f"composite(rule={rule!r}): sigma must be non-negative and not NaN "
                f"(min {np.nanmin(np.asarray(sigma))!r}); use density_activation"
            )

    # Interval lengths; a negative delta (unsorted t, or float32 rounding) counts as 0.  The
    # `where` (not `maximum`) keeps the full derivative of the sorted side at delta = 0.
    delta = t[..., 1:] - t[..., :-1]
    delta = jnp.where(delta >= 0, delta, 0)
    if rule == "constant":
        tau = sigma * delta
        c_interval = color
    else:
        # Average first so that sigma_i + sigma_{i+1} cannot overflow.
        mean_sigma = 0.5 * sigma[..., :-1] + 0.5 * sigma[..., 1:]
        tau = mean_sigma * delta
        # Density-weighted end colours (the trapezoid rule on sigma*c over the trapezoid rule on
        # sigma): an interval entering an opaque surface takes the surface's colour, not half
        # of it; empty intervals (both ends sigma = 0) fall back to the plain mean.
        # The weight's gradient is ~ sigma / mean^2: keep the mean's square inside the float
        # range (sqrt(tiny) .. sqrt(max)) so the backward pass never meets inf * 0.  Densities
        # past sqrt(max) / 2 all weigh the same; below sqrt(tiny) the colour is the plain mean.
        fi = jnp.finfo(dtype)
        s_c = jnp.minimum(sigma, 0.5 * float(np.sqrt(fi.max)))
        m_c = 0.5 * s_c[..., :-1] + 0.5 * s_c[..., 1:]
        big_enough = m_c > float(np.sqrt(fi.tiny))
        a = jnp.where(big_enough, safe_div(0.5 * s_c[..., :-1], jnp.where(big_enough, m_c, 1)), 0.5)
        c_interval = a[..., None] * color[..., :-1, :] + (1 - a)[..., None] * color[..., 1:, :]
    # Saturate where exp(-tau) is exactly 0 already: same values, no inf downstream.
    tau = jnp.minimum(tau, max_optical_depth(dtype))

    # T(near, t_i) for i = 0..n from a tree-shaped cumulative sum (no cumprod, no epsilon).
    zero = jnp.zeros(batch + (1,), dtype)
    cum_tau = jnp.concatenate([zero, cumsum(tau, axis=-1)], axis=-1)
    fence_trans = jnp.exp(-cum_tau)
    alpha = -jnp.expm1(-tau)
    weights = fence_trans[..., :-1] * alpha
    t_final = fence_trans[..., -1]

    t_far = t[..., -1]
    midpoint = 0.5 * t[..., :-1] + 0.5 * t[..., 1:]
    depth_medium = jnp.sum(weights * midpoint, axis=-1)
    color_medium = jnp.sum(weights[..., None] * c_interval, axis=-2)

    if opaque_far:
        far_color = color[..., -1, :]
        rgb = color_medium + t_final[..., None] * far_color
        depth = depth_medium + t_final * t_far
        last = jnp.concatenate([jnp.zeros(batch + (n - 1,), dtype), t_final[..., None]], -1)
        weights = weights + last
        opacity = jnp.sum(weights, axis=-1)
        transmittance = jnp.zeros_like(t_final)
    else:
        rgb = color_medium + t_final[..., None] * background
        opacity = jnp.sum(weights, axis=-1)
        transmittance = t_final
        if depth_when_empty == "far":
            depth = depth_medium + t_final * t_far
        elif depth_when_empty == "zero":
            depth = depth_medium
        else:  # "normalized"
            depth = jnp.where(opacity > 0, safe_div(depth_medium, opacity), t_far)
    return Composited(
        color=rgb,
        depth=depth,
        opacity=opacity,
        weights=weights,
        transmittance=transmittance,
        fencepost_transmittance=fence_trans,
    )
