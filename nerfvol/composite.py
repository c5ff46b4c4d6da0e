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

Quadrature (see :func:`composite`): ``tau_i`` the optical depth of interval i,
``T_i = exp(-sum_{j<i} tau_j)``, ``alpha_i = -expm1(-tau_i)``, ``w_i = T_i alpha_i``,
``color = sum_i w_i c_i + T_n L_bg``.  Depth is the expected termination distance with
the exact in-interval mean of the assumed medium, ``sum_i T_i (t_i alpha_i + delta_i
h(tau_i))``, ``h(tau) = (1 - e^-tau (1 + tau)) / tau`` (the conditional mean in interval i
is ``t_i + delta_i (1/tau_i - 1/expm1(tau_i))``, not the midpoint), plus the leftover mass
``T_n`` at ``t_far`` (``depth_when_empty="far"``), nothing (``"zero"``), or divided by
the opacity (``"normalized"``).

Where sigma and c are *evaluated* inside an interval is a sampling choice (see
``nerfvol.sampling``); this module only integrates the values it is given.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol import native
from nerfvol.numerics import (
    cumsum,
    depth_factor,
    depth_skew_factor,
    fold_reduce,
    is_concrete,
    max_optical_depth,
    weighted_sum,
)

__all__ = ["RULES", "DEPTH_WHEN_EMPTY", "Composited", "check_sorted", "composite"]

RULES = ("constant", "linear")
DEPTH_WHEN_EMPTY = ("far", "zero", "normalized")


class Composited(NamedTuple):
    """Outputs of :func:`composite` (``...`` are the batch axes of the inputs).

    Attributes:
      color: ``[..., C]`` composited radiance, background included.
      depth: ``[...]`` expected termination distance, see ``depth_when_empty``.
      opacity: ``[...]`` the probability that the ray terminates in ``[near, far]``, 1 with
        ``opaque_far``: ``1 - T(near, far)``, taken as ``-expm1(-sum_i tau_i)`` (accurate for
        a faint ray), which is ``sum(weights)`` up to rounding.
      weights: ``[..., n]`` per-interval termination probabilities ``w_i``.
      transmittance: ``[...]`` final transmittance ``T(near, far)`` that the background is
        seen through (0 with ``opaque_far``).
      fencepost_transmittance: ``[..., n + 1]`` ``T(near, t_i)`` of the medium alone, first
        entry 1 (the opaque far plane is not included, so the last entry is the
        transmittance just in front of it).  Non-increasing up to rounding: prefix sums
        (blocked matmul or tree) may step down by a few ulp, so T can rise by a relative
        ~log2(n) eps tau; the weights are non-negative regardless.
    """

    color: jax.Array
    depth: jax.Array
    opacity: jax.Array
    weights: jax.Array
    transmittance: jax.Array
    fencepost_transmittance: jax.Array


def check_sorted(t) -> None:
    """Raise ValueError if a *concrete* ``t [..., n + 1]`` is not finite and non-decreasing.

    Under ``jit``/``vmap``/``grad`` the values are not known at trace time and the check is
    skipped silently (a traced program cannot raise on data).  Inside :func:`composite`
    negative intervals are then clamped to length 0, which is also what absorbs the
    harmless ``-1 ulp`` deltas that float32 rounding of fenceposts can produce, and a
    non-finite fencepost is replaced by the ray's largest (``-inf``: smallest) finite one.
    """
    if not is_concrete(t):
        return
    t = np.asarray(t)
    finite = np.isfinite(t)
    if not np.all(finite):
        idx = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise ValueError(
            f"t must be finite (no inf or NaN fenceposts); t has shape {t.shape} and "
            f"t{list(idx)} = {float(t[idx])}. Clip the far bound to a finite distance (an "
            "unbounded ray needs a finite far plane; use opaque_far=True for a backdrop)"
        )
    if t.shape[-1] < 2:
        return
    delta = np.diff(t, axis=-1)
    bad = ~(delta >= 0)
    if np.any(bad):
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        batch, i = idx[:-1], idx[-1]
        raise ValueError(
            f"t must be sorted (non-decreasing) along the last axis; t has shape "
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


def _check_background(rule, background, dtype, shape):
    """``background`` (a scalar, ``[C]`` or ``[..., C]``) broadcast to ``shape = [..., C]``;
    ValueError naming the shapes otherwise."""
    background = jnp.asarray(background, dtype)
    try:
        np.broadcast_shapes(background.shape, shape)
        if background.ndim > len(shape):
            raise ValueError
    except ValueError:
        raise ValueError(
            f"composite(rule={rule!r}): background has shape {background.shape}; expected "
            f"a scalar, [C] = ({shape[-1]},) or [..., C] = {shape}"
        ) from None
    return jnp.broadcast_to(background, shape)


def _check_values(rule, t, sigma) -> None:
    """Eager calls: ``t`` finite and sorted (:func:`check_sorted`), ``sigma >= 0``."""
    check_sorted(t)
    if is_concrete(sigma) and not np.all(np.asarray(sigma) >= 0):
        raise ValueError(
            f"composite(rule={rule!r}): sigma must be non-negative and not NaN "
            f"(min {np.nanmin(np.asarray(sigma))!r}); use density_activation"
        )


def _normalized_depth(depth_medium, opacity, t_far):
    """``depth_medium / opacity`` (``t_far`` where opacity <= finfo.tiny), finite gradients.

    The quotient rule's ``-x / y^2`` underflows to ``x / 0 = inf`` once ``y = opacity`` is
    below ``sqrt(finfo.tiny)`` (sigma ~ 1e-20 in float32), although the true gradient
    ``(m_i - depth) / opacity`` is finite.  Numerator and denominator are therefore both
    scaled by ``1 / opacity`` held constant (stop_gradient): the value is unchanged and the
    denominator that gets squared is ~1.  Opacities at or below ``finfo.tiny`` (denormal,
    flushed to 0 on the CPU) count as empty.
    """
    ok = opacity > float(jnp.finfo(opacity.dtype).tiny)
    scale = jax.lax.stop_gradient(1 / jnp.where(ok, opacity, 1))
    return jnp.where(ok, (depth_medium * scale) / jnp.where(ok, opacity * scale, 1), t_far)


def _replace_nonfinite(t):
    """Each non-finite fencepost -> its ray's largest finite one (``-inf``: smallest; NaN
    counts as ``+inf``).  A ray without finite fenceposts gets ``-+finfo.max``: reversed, so
    all its intervals are empty."""
    fmax = float(jnp.finfo(t.dtype).max)
    finite = jnp.isfinite(t)
    hi = fold_reduce(jnp.where(finite, t, -fmax), jnp.maximum)[..., None]
    lo = fold_reduce(jnp.where(finite, t, fmax), jnp.minimum)[..., None]
    return jnp.where(finite, t, jnp.where(t == -jnp.inf, lo, hi))


def _prefix_method(n: int) -> str:
    """The cumulative-sum method for n samples: blocked matmul up to 256, tree above."""
    return "blocked" if n <= 256 else "xla"


def _sample_weights(weights, mix):
    """Weights per colour sample: ``w`` itself (colour per interval, ``mix`` None), or, with
    colour per fencepost and interval i's colour ``mix_i c_i + (1 - mix_i) c_{i+1}``,
    ``u_j = w_j mix_j + w_{j-1} (1 - mix_{j-1})`` (``[..., n + 1]``), so that
    ``sum_i w_i c_interval_i = sum_j u_j c_j`` without forming ``c_interval``."""
    if mix is None:
        return weights
    pad = [(0, 0)] * (weights.ndim - 1)
    return jnp.pad(weights * mix, pad + [(0, 1)]) + jnp.pad(weights * (1 - mix), pad + [(1, 0)])


@jax.custom_jvp
def _transmittance_sums(tau, alpha, color, q, mix):
    """Transmittance-weighted sums along the ray.

    With ``T_i = exp(-sum_{j<i} tau_j)`` (i = 0..n) and ``w_i = T_i alpha_i`` returns
    ``(sum_i w_i c_i [..., C], sum_i T_i q_i [...], 1 - T_n [...], w [..., n],
    T_0..T_{n-1} [..., n], T_n [...])``, where ``c_i`` is ``color[..., i, :]`` (``mix``
    None) or the mix of the fencepost colours of interval i (see :func:`_sample_weights`).

    ``T_n`` and ``1 - T_n = sum_i w_i`` (telescoping) come from the prefix sum's last entry
    plus ``tau_{n-1}``: no pass over the samples of their own.  The sums over samples are
    folds (:func:`nerfvol.numerics.weighted_sum`, :func:`~nerfvol.numerics.fold_reduce`):
    pairwise, and one vectorised loop each on the CPU.
    A fold's transpose, though, is a chain of pads, so the derivative is given in closed form
    (:func:`_transmittance_sums_jvp`) with plain reductions, whose transposes (the reverse
    pass) are broadcasts.
    """
    method = _prefix_method(tau.shape[-1])
    before = cumsum(tau, axis=-1, method=method, exclusive=True)
    total = before[..., -1] + tau[..., -1]
    trans = jnp.exp(-before)
    weights = trans * alpha
    rgb = weighted_sum(_sample_weights(weights, mix), color)
    depth = fold_reduce(trans * q)
    return rgb, depth, -jnp.expm1(-total), weights, trans, jnp.exp(-total)


@_transmittance_sums.defjvp
def _transmittance_sums_jvp(primals, tangents):
    """Forward derivative of :func:`_transmittance_sums`, written so that reverse mode (its
    transpose) is cheap on the CPU.

    ``dT_i = -T_i sum_{j<i} dtau_j`` (one exclusive prefix sum; transposed: one suffix sum),
    ``dw_i = dT_i alpha_i + T_i dalpha_i``, ``d rgb = sum_j du_j c_j + u_j dc_j`` (u the
    per-sample weights), ``dD = sum_i dT_i q_i + T_i dq_i``, ``dT_n = -T_n sum_i dtau_i``
    (and the opacity ``1 - T_n`` by ``-dT_n``).
    The colour term is written per channel (``sum_j du_j c_j[k]``), so its transpose
    ``sum_k g_k c_j[k]`` is a fused multiply-add over strided channels instead of a reduction
    over a minor axis of 3.
    """
    tau, alpha, color, q, mix = primals
    d_tau, d_alpha, d_color, d_q, d_mix = tangents
    out = _transmittance_sums(tau, alpha, color, q, mix)
    _, _, _, weights, trans, t_final = out
    method = _prefix_method(tau.shape[-1])
    d_trans = -trans * cumsum(d_tau, axis=-1, method=method, exclusive=True)
    d_weights = d_trans * alpha + trans * d_alpha
    u = _sample_weights(weights, mix)
    if mix is None:
        d_u = d_weights
    else:  # the product rule: u is linear in w, and d_mix moves weight from c_{i+1} to c_i
        pad = [(0, 0)] * (weights.ndim - 1)
        moved = weights * d_mix
        d_u = (
            _sample_weights(d_weights, mix)
            + jnp.pad(moved, pad + [(0, 1)])
            - jnp.pad(moved, pad + [(1, 0)])
        )
    d_rgb = jnp.stack(
        [jnp.sum(d_u * color[..., k], -1) for k in range(color.shape[-1])], -1
    ) + jnp.sum(u[..., None] * d_color, -2)
    d_depth = jnp.sum(d_trans * q + trans * d_q, -1)
    d_opacity = t_final * jnp.sum(d_tau, -1)
    return out, (d_rgb, d_depth, d_opacity, d_weights, d_trans, -d_opacity)


def _medium_xla(t, sigma, color, rule, checked=False):
    """The medium's part of :func:`composite` in pure JAX (every platform): from fenceposts,
    densities and colours to ``(rgb, depth, opacity, weights, trans, T_n, t_far)`` of the
    medium alone (no background, no opaque far plane, depth ``"zero"``; ``t_far`` the last
    fencepost after the non-finite repair).  ``checked``: t is known to be finite."""
    # Non-finite fenceposts (only reachable under jit, or with validate=False) are replaced by
    # the ray's largest finite fencepost (-inf by its smallest; NaN counts as +inf): an
    # infinite far plane acts as a far plane at the last finite fencepost, the intervals
    # reaching it are empty, and every value and gradient stays finite (see the docstring).
    # The replacement runs only when some fencepost is not finite (a cond, not a select:
    # the common all-finite batch pays one library reduction over t, not five passes over
    # it); a sum that overflows on finite t only sends the batch down the (correct, slower)
    # repair.
    if not checked:
        t = jax.lax.cond(jnp.isfinite(jnp.sum(t)), lambda t: t, _replace_nonfinite, t)
    # Interval lengths; a negative delta (unsorted t, or float32 rounding) counts as 0.  The
    # `where` (not `maximum`) keeps the full derivative of the sorted side at delta = 0.
    delta = t[..., 1:] - t[..., :-1]
    delta = jnp.where(delta >= 0, delta, 0)
    t_left = t[..., :-1]
    if rule == "constant":
        tau_raw = sigma * delta
        mix = None
    else:
        # Average first so that sigma_i + sigma_{i+1} cannot overflow.
        mean_sigma = 0.5 * sigma[..., :-1] + 0.5 * sigma[..., 1:]
        tau_raw = mean_sigma * delta
        # Density-weighted end colours (the trapezoid rule on sigma*c over the trapezoid rule on
        # sigma): an interval entering an opaque surface takes the surface's colour, not half
        # of it; empty intervals (both ends sigma = 0) fall back to the plain mean.
        # The weight a = s0 / (s0 + s1) is taken on operands rescaled by 1 / mean (held
        # constant), so its gradient ~ 1 / mean never squares a tiny or huge mean: finite
        # for every mean above finfo.tiny (below, denormal: the plain mean).
        ok = mean_sigma > float(jnp.finfo(t.dtype).tiny)
        scale = jax.lax.stop_gradient(1 / jnp.where(ok, mean_sigma, 1))
        left = 0.5 * sigma[..., :-1] * scale
        a = jnp.where(ok, left / jnp.where(ok, mean_sigma * scale, 1), 0.5)
        mix = a  # interval colour a c_i + (1 - a) c_{i+1}, folded into the weights
    # Saturate where exp(-tau) is exactly 0 already: same values, no inf downstream.
    tau = jnp.minimum(tau_raw, max_optical_depth(t.dtype))
    alpha = -jnp.expm1(-tau)
    # Depth moment of interval i: E[u 1{terminate in i}] / T_i = t_i alpha_i + delta_i h,
    # h from the unsaturated tau (a dense interval's offset is ~ delta / tau, not delta / cap).
    # Rule "linear" adds the first-order skew term r K(tau), r = (s1 - s0) / (s1 + s0) = 1 - 2a.
    moment = depth_factor(tau_raw, alpha)
    skew = None
    if rule == "linear":
        skew = 1 - 2 * a
        moment = moment + skew * depth_skew_factor(tau_raw, alpha)
    offset = delta * moment
    q = t_left * alpha + offset

    return (*_transmittance_sums(tau, alpha, color, q, mix), t[..., -1])


def _medium(t, sigma, color, rule, checked):
    """The fused kernel where it runs (CPU, float32 or float64, built), else pure JAX; the
    platform is chosen when the program is lowered.  The fused kernel repairs non-finite
    fenceposts itself, ray by ray."""
    xla = functools.partial(_medium_xla, rule=rule, checked=checked)
    if t.dtype not in (jnp.float32, jnp.float64) or not native.enabled():
        return xla(t, sigma, color)
    fused = functools.partial(native.fused_medium, rule=rule, reference=_medium_xla)
    return jax.lax.platform_dependent(t, sigma, color, cpu=fused, default=xla)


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
        T_i     = exp(-sum_{j<i} tau_j)              (exclusive cumulative sum, log-depth error)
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

    Depth is the expected termination distance, with the exact in-interval mean for the
    medium the rule assumes.  Interval i contributes its first moment

        E[u; terminate in i] = T_i mu_i,   mu_i = t_i alpha_i + delta_i h(tau_i),
        h(tau) = (1 - e^-tau (1 + tau)) / tau           (nerfvol.numerics.depth_factor),

    so the mean termination point given termination in i is ``t_i + delta_i g(tau_i)``,
    ``g = h / alpha = 1/tau - 1/expm1(tau)`` (the midpoint for tau -> 0, ``t_i + 1/sigma_i``
    for a dense interval).  Rule ``"constant"``: exact for piecewise-constant media with
    jumps on fenceposts.  Rule ``"linear"``: sigma linear inside the interval adds the
    first-order term ``r_i K(tau_i)`` to h, ``r_i = (sigma_{i+1} - sigma_i) / (sigma_i +
    sigma_{i+1})`` (nerfvol.numerics.depth_skew_factor); exact for constant sigma, exact to
    first order in tau for any r (a thin interval's trapezoid centroid), and with remainder
    O(r^2 tau^2) delta per interval: for piecewise-linear sigma the depth error falls like
    delta^4 (tested).  Where sigma jumps from ~0 to a large value inside one interval (r ~ 1,
    tau >> 1) the offset from t_i is ~2 delta / tau against the true ~0.886 delta /
    sqrt(tau): a small fraction of delta either way.  ``D = sum_i T_i mu_i`` is completed
    according to ``depth_when_empty`` for the probability ``T_final`` of not terminating:

    - ``"far"`` (default): ``D + T_final t_far``, i.e. the leftover mass ends at the far
      plane.  Smooth in the inputs; equals ``t_far`` for an empty ray.
    - ``"zero"``: ``D`` (NeRF's depth map); 0 for an empty ray.
    - ``"normalized"``: ``D / opacity``, the mean depth *given* termination in [near, far];
      ``t_far`` where opacity <= finfo.tiny.  Finite gradients down to that opacity (the
      quotient is taken on operands rescaled by 1/opacity, so no ``opacity^2`` underflows:
      sigma = 1e-20 is fine in float32); the gradient genuinely scales like 1/opacity.
    - with ``opaque_far`` the leftover mass ends at ``t_far`` (as ``"far"``).

    Numerics: per-interval optical depths are saturated at
    :func:`nerfvol.numerics.max_optical_depth` (about 105 in float32), where ``exp(-tau)``
    is already exactly 0, so no output or gradient changes, but ``sigma = 1e30`` times
    ``delta = 1e10`` (``inf`` in float32) never reaches the cumulative sum and no backward
    pass sees ``inf * 0`` (the depth moment uses the unsaturated tau, where ``h`` handles
    ``inf``).  Negative deltas (unsorted t) are clamped to 0; with ``validate=True`` a
    concrete unsorted or non-finite ``t`` raises instead (skipped under jit).  Under jit a
    non-finite fencepost is replaced by the ray's largest finite fencepost (``-inf`` by the
    smallest; NaN counts as ``+inf``): ``t_far = inf`` acts as a far plane at the last
    finite fencepost, the intervals reaching it are empty (the background shows through
    what is left), and every output and gradient is finite.  (Clamping to ``finfo.max``
    instead would make the true gradient w.r.t. sigma of that interval overflow.)

    Two kernels compute this, with the same results (tests/test_native.py holds them to
    each other, values and gradients, at every scale the extremes matrix uses):

    - on the CPU, a fused C++ kernel (``nerfvol/_native/composite.cc``, compiled on first
      use, see :mod:`nerfvol.native`): one pass over each ray, everything in double, sums
      over samples in double (float32) or compensated (float64), and a closed-form reverse
      pass; forward mode is the pure-JAX kernel's JVP.  It repairs non-finite fenceposts
      ray by ray as described above;
    - elsewhere (or with ``NERFVOL_NATIVE=0``, or inside :func:`nerfvol.native.disabled`),
      pure JAX: the cumulative sum is :func:`nerfvol.numerics.cumsum` ``method="blocked"``
      for n <= 256 (triangular-matmul blocks) and the tree above; the final transmittance
      and the opacity come from its last entry; the sums over samples (colour, depth) are
      pairwise folds (:func:`nerfvol.numerics.weighted_sum`,
      :func:`~nerfvol.numerics.fold_reduce`), and the derivative is a closed-form JVP whose
      transpose (the reverse pass) is one suffix sum and broadcasts.  Rule ``"linear"``
      never forms the interval colours: their mix is folded into per-fencepost weights.

    ``benchmarks/composite.json`` says how fast each is and where the time goes.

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
      validate: check that a concrete ``t`` is finite and sorted and a concrete ``sigma``
        is non-negative, raising ValueError (eager calls only; silently skipped when traced).

    Returns:
      :class:`Composited` with ``color [..., C]``, ``depth [...]``, ``opacity [...]``,
      ``weights [..., n]``, ``transmittance [...]``, ``fencepost_transmittance [..., n+1]``.

    Raises:
      ValueError: at trace time for an unknown rule/option or inconsistent shapes (the
        message names the shapes); eagerly for non-finite or unsorted t or negative sigma
        if validate.

    Example: one interval of length 1 with sigma = ln 2 has tau = ln 2, alpha = 0.5; the
    terminating half ends on average at g(ln 2) = 1/ln 2 - 1 = 0.4427 (not the midpoint),
    the other half at t_far = 1, so depth = 0.5 * 0.4427 + 0.5 * 1:

    >>> import jax.numpy as jnp
    >>> out = composite(jnp.array([0.0, 1.0]), jnp.array([jnp.log(2.0)]),
    ...                 jnp.array([[1.0, 0.0, 0.0]]), background=jnp.array([0.0, 0.0, 1.0]))
    >>> out.weights, out.opacity, out.transmittance, out.depth
    (Array([0.5], dtype=float32), Array(0.5, dtype=float32), Array(0.5, dtype=float32), \
Array(0.7213475, dtype=float32))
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
    background = _check_background(rule, background, dtype, batch + (n_channels,))
    if validate:
        _check_values(rule, t, sigma)

    # A concrete (eager) t was checked on the host (by check_sorted when validating), which
    # spares the non-finite repair its compiled check.
    checked = is_concrete(t) and (validate or bool(np.all(np.isfinite(np.asarray(t)))))
    medium = _medium(t, sigma, color, rule, checked)
    rgb_medium, depth_medium, opacity, weights, trans, t_final, t_far = medium
    fence_trans = jnp.concatenate([trans, t_final[..., None]], axis=-1)

    if opaque_far:
        far_color = color[..., -1, :]
        rgb = rgb_medium + t_final[..., None] * far_color
        depth = depth_medium + t_final * t_far
        last = jnp.concatenate([jnp.zeros(batch + (n - 1,), dtype), t_final[..., None]], -1)
        weights = weights + last
        opacity = opacity + t_final
        transmittance = jnp.zeros_like(t_final)
    else:
        rgb = rgb_medium + t_final[..., None] * background
        transmittance = t_final
        if depth_when_empty == "far":
            depth = depth_medium + t_final * t_far
        elif depth_when_empty == "zero":
            depth = depth_medium
        else:  # "normalized"
            depth = _normalized_depth(depth_medium, opacity, t_far)
    return Composited(
        color=rgb,
        depth=depth,
        opacity=opacity,
        weights=weights,
        transmittance=transmittance,
        fencepost_transmittance=fence_trans,
    )
