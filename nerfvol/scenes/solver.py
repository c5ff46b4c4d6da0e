"""Exact (or certified numerical) emission-absorption ground truth for analytic scenes.

Along each ray ``x(t) = o + t d`` (``|d| = 1``) from ``near`` to ``far``::

    color   = L_bg T(near, far) + int_near^far T(near, t) sigma(t) c(t) dt
    opacity = 1 - T(near, far)
    depth   = int_near^far t sigma(t) T(near, t) dt       (unnormalised: E[t; ray terminates])
    depth_normalized = depth / opacity                      (0 where opacity == 0)

``depth`` has the same meaning as a compositor's ``sum_i w_i s_i`` with nothing added for the
transmitted part: a ray that meets no matter has ``depth = 0`` (never ``far``).

Method
------
Hard primitives (spheres, ellipsoids, boxes, shells) give intervals ``[enter, exit]`` per ray.
All interval ends, clipped to ``[near, far]``, are sorted per ray; between consecutive events the
medium is constant (``sigma_i``, ``c_i``) and each segment ``[a_i, b_i]`` (``D_i = b_i - a_i``,
``tau_i = sigma_i D_i``) is solved in closed form::

    alpha_i = -expm1(-tau_i),      T_i = exp(-sum_{j<i} tau_j)
    color  += T_i alpha_i c_i
    depth  += T_i (a_i alpha_i + D_i g(tau_i)),   g(tau) = (1 - e^-tau (1 + tau)) / tau

with ``g`` = ``nerfvol.numerics.depth_factor`` (its series below ``tau = 0.25``: no
cancellation as sigma -> 0) and
``-expm1`` for ``alpha``. Membership of a segment in an interval is decided on the event values
themselves (each event carries its interval's bit through the sort; the running XOR is the set
of intervals containing the segment), never by evaluating the field, and each segment's
``sigma`` is a plain sum over that set (no running sum of signed deltas), so the result is exact
to float64 rounding.

Gaussian blobs add a smooth density whose optical depth over any ``[a, b]`` is a closed form in
``erf`` (``primitives.gauss_optical_depth``), so ``T`` and ``opacity`` stay exact. When all
emitting matter shares one colour ``c``, ``color = c opacity + L_bg T`` is exact too. Otherwise
(and for ``depth = near opacity + int (t - near) T sigma dt`` whenever blobs are present) the
integrals are numerical, on *panels*:

- Breakpoints. Along a ray, blob ``g`` is ``A exp(-(t - tc)^2 / (2 s^2))`` (closest approach
  ``tc``, along-ray standard deviation ``s``). Every constant segment of the hard primitives is
  split at ``tc +- u s`` for ``u`` in ``0, 2.5, 5, 8, (8 + W) / 2, W`` for every blob, so each
  panel is smooth on its own scale however narrow a blob is (a std of 1e-6 of the segment, a
  sheet seen face-on). ``W = max(8, sqrt(2 ln(tau_line / 1e-13)))`` is the blob's window:
  outside it the blob's density leaves the integrand (never ``T``); the optical depth dropped,
  ``tau_line erfc(W / sqrt 2)`` per blob, times the largest colour or distance, is added to
  ``error_bound``.
- Rule. Gauss-Kronrod 21 with its embedded Gauss 10 on every panel at once (static shapes, one
  jitted kernel); the Kronrod value is kept and ``|K21 - G10|`` is the estimate (that of the
  10-point rule: pessimistic for the 21-point value). ``T`` at every node is the closed form
  from the panel start (exact ``T`` there), with node offsets taken from the panel start so
  that panels much narrower than ``|t|`` keep their nodes where the rule puts them.
- Refinement. A ray's ``tol`` is shared equally by its panels; a panel whose estimate exceeds
  its share (or a rounding floor ``64 eps sum |Q|``) is bisected at its float midpoint (where
  ``T`` is computed exactly too), each half getting half the share. On the shipped scenes no
  panel needs it; dense blobs (optical depth >~ 10) do.
- ``error_bound`` is the per-ray sum of the accepted estimates (``<= tol`` unless the rounding
  floor dominates) plus the window term. It is tested against a graded float64 brute force
  (``tests/test_solver.py``) on narrow blobs, sheets face-on and at grazing angles, blobs inside
  blobs, std down to 1e-6 of the segment.

Input contract (``solve``): origins, directions, near and far must be finite; directions must
have length 1 within ``DIRECTION_TOL = 1e-5`` and are renormalised in float64; ``far >= near``.
Anything else is a ``ValueError`` naming the input.

Everything runs in float64 (``jax.enable_x64``), vectorised over rays, in fixed-size jitted
chunks. Inputs may be any float dtype; outputs are float64 numpy arrays.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import erfc

from nerfvol.numerics import depth_factor, exclusive_cumsum
from nerfvol.rays import check_directions
from nerfvol.scenes import primitives as P

CHUNK = 1 << 13  # rays per jitted call (padded): fixed shapes, no retracing
SMALL_CHUNK = 1 << 11  # shape used when all rays fit in it
PANEL_CHUNK = 1 << 14  # quadrature panels per jitted call
MAX_LEVELS = 48


class GroundTruth(NamedTuple):
    """Per-ray ground truth (float64 numpy), leading shape = the rays' shape.

    ``color [..., 3]`` (including the background), ``opacity [...]``, ``depth [...]``
    (unnormalised, see module docstring), ``depth_normalized [...]`` and ``error_bound [...]``
    (estimated absolute error of the numerical parts of color and depth; 0 for closed forms).
    """

    color: np.ndarray
    opacity: np.ndarray
    depth: np.ndarray
    depth_normalized: np.ndarray
    error_bound: np.ndarray


# ----------------------------------------------------------------------------- closed forms


def _batcher_layers(n: int) -> list[list[tuple[int, int]]]:
    """Batcher's odd-even merge sort network for ``n`` keys, as layers of disjoint comparators."""
    size = 1
    while size < n:
        size *= 2
    layers = []
    p = 1
    while p < size:
        k = p
        while k >= 1:
            layer = []
            for j in range(k % p, size - k, 2 * k):
                for i in range(min(k, size - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p) and i + j + k < n:
                        layer.append((i + j, i + j + k))  # keys >= n would be +inf: never move
            if layer:
                layers.append(layer)
            k //= 2
        p *= 2
    return layers


def _sort_columns(cols: list) -> list:
    """Sort a list of ``[R]`` arrays elementwise (per ray) with a sorting network.

    Plain ``minimum``/``maximum`` on ``[R]`` arrays fuse with the rest of the solver;
    ``jnp.sort`` along a short axis is ~10x slower on the CPU.
    """
    cols = list(cols)
    for layer in _batcher_layers(len(cols)):
        for i, j in layer:
            cols[i], cols[j] = jnp.minimum(cols[i], cols[j]), jnp.maximum(cols[i], cols[j])
    return cols


MAX_MASK_INTERVALS = 12  # up to 2^12-entry lookup tables of per-subset sigma, sigma c


def _fenced(fn, pred, *args):
    """``fn(*args)`` as a separately compiled block whose outputs are materialised.

    XLA on the CPU otherwise fuses each consumer with its whole (cheap, elementwise) producer
    graph, recomputing a sorting network once per output. ``pred`` is a runtime boolean (its
    value does not matter: both branches are ``fn``).
    """
    return jax.lax.cond(pred, fn, fn, *args)


def _sort_columns_with(cols: list, payload: list, pred) -> tuple[list, list]:
    """``_sort_columns`` carrying one payload ``[R]`` array per key along (same network), one
    fenced block per layer."""
    cols, payload = list(cols), list(payload)
    for layer in _batcher_layers(len(cols)):

        def step(cols, payload, layer=layer):
            cols, payload = list(cols), list(payload)
            for i, j in layer:
                swap = cols[i] > cols[j]
                cols[i], cols[j] = jnp.minimum(cols[i], cols[j]), jnp.maximum(cols[i], cols[j])
                payload[i], payload[j] = (
                    jnp.where(swap, payload[j], payload[i]),
                    jnp.where(swap, payload[i], payload[j]),
                )
            return cols, payload

        cols, payload = _fenced(step, pred, cols, payload)
    return list(cols), list(payload)


def _subset_tables(intervals):
    """``sigma`` and ``sigma c`` summed over every subset of the intervals (bit ``j`` = interval
    ``j``): ``[2^J]`` and 3 ``[2^J]`` tables, each entry a plain sum of its members."""
    J = len(intervals)
    bits = (np.arange(1 << J)[:, None] >> np.arange(J)[None, :]) & 1  # [2^J, J]
    bits = jnp.asarray(bits, jnp.float64)
    sig = jnp.stack([jnp.asarray(iv[3], jnp.float64) for iv in intervals])  # [J]
    sigc = jnp.stack([jnp.asarray(iv[4], jnp.float64) for iv in intervals])  # [J, 3]
    t_s = jnp.sum(bits * sig[None, :], axis=-1)
    t_sc = [jnp.sum(bits * sigc[None, :, c], axis=-1) for c in range(3)]
    return t_s, t_sc


def _segments(p: P.PackedScene, o, d, near, far, cover: bool = False):
    """Constant segments of rays ``o, d`` (lists of 3 ``[R]``) over ``[near, far] [R]``.

    Returns lists (one ``[R]`` array per segment, ``S = 2 J - 1``): ``a, b`` (sorted segment
    ends), ``sigma`` and ``sigma * c`` (a list of 3 per segment). With no hard primitive, one
    empty segment ``[near, near]``. With ``cover``, ``near`` and ``far`` are added as events so
    that the segments tile ``[near, far]`` (needed when blobs fill the gaps). Interval ends
    outside ``[near, far]`` are clipped; missed primitives contribute an empty interval at
    ``near``.

    Membership is exact: each event carries its interval's bit through the sorting network and
    the running XOR of the bits after event ``i`` is the set of intervals with ``enter <= a_i <
    exit``, which for a segment of positive length is exactly the set containing it (all events
    equal to ``a_i`` sort before ``b_i > a_i``; zero-length segments contribute nothing). The
    segment's ``sigma``, ``sigma c`` are looked up in per-subset tables of plain sums (no
    running sum of signed deltas: no cancellation when sigma spans many decades). Beyond
    ``MAX_MASK_INTERVALS`` intervals, every segment is tested against every interval instead.
    """
    intervals = P.hard_intervals_soa(p, o, d)
    zero = jnp.zeros_like(near)
    if not intervals:
        return [near], [far if cover else near], [zero], [[zero] * 3]
    lo, hi = [], []
    for enter, exit_, hit, _, _ in intervals:
        lj = jnp.clip(enter, near, far)
        hj = jnp.clip(exit_, near, far)
        ok = hit & (hj > lj)
        lo.append(jnp.where(ok, lj, near))
        hi.append(jnp.where(ok, hj, near))
    J = len(intervals)
    if J <= MAX_MASK_INTERVALS:
        ids = [jnp.full(near.shape, 1 << j, jnp.int32) for j in range(J)]
        pred = near[0] == near[0]
        ev, bit = _sort_columns_with(lo + hi, ids + ids, pred)

        def lookup(bit, t_s, t_sc):
            masks, m = [], None
            for bi in bit[:-1]:
                m = bi if m is None else m ^ bi
                masks.append(m)
            s_seg = [jnp.take(t_s, m, mode="clip") for m in masks]
            sc_seg = [[jnp.take(t_sc[c], m, mode="clip") for c in range(3)] for m in masks]
            return s_seg, sc_seg

        s_seg, sc_seg = _fenced(lookup, pred, bit, *_subset_tables(intervals))
        if cover:
            s_seg, sc_seg = [zero, *s_seg, zero], [[zero] * 3, *sc_seg, [zero] * 3]
            ev = [near, *ev, far]
        return ev[:-1], ev[1:], s_seg, sc_seg
    ev = _sort_columns(lo + hi)
    if cover:
        ev = [near, *ev, far]
    a, b = ev[:-1], ev[1:]
    s_seg, sc_seg = [], []
    for ai, bi in zip(a, b, strict=True):
        s, sc = zero, [zero] * 3
        for j, (_, _, _, sig, sigc) in enumerate(intervals):
            m = jnp.where((lo[j] <= ai) & (bi <= hi[j]), 1.0, 0.0)
            s = s + m * sig
            sc = [sc[c] + m * sigc[c] for c in range(3)]
        s_seg.append(s)
        sc_seg.append(sc)
    return a, b, s_seg, sc_seg


def _closed_form(a, b, s, sc, background):
    """Composite the constant segments from ``_segments`` (no blobs).

    Returns ``color`` (3 ``[R]``), ``opacity [R]``, ``depth [R]``. Scalar code on ``[R]``
    arrays: XLA fuses it with ``_segments`` into one loop.
    """
    zero = jnp.zeros_like(a[0])
    cum, depth, color = zero, zero, [zero] * 3
    for i in range(len(a)):
        D = b[i] - a[i]
        tau = s[i] * D
        T = jnp.exp(-cum)
        alpha = -jnp.expm1(-tau)
        w = T * alpha / jnp.where(s[i] > 0, s[i], 1.0)  # T alpha c = (T alpha / sigma) sigma c
        color = [color[c] + w * sc[i][c] for c in range(3)]
        depth = depth + T * (a[i] * alpha + D * depth_factor(tau, alpha))
        cum = cum + tau
    T_end = jnp.exp(-cum)
    color = [color[c] + T_end * background[c] for c in range(3)]
    return color, -jnp.expm1(-cum), depth


@jax.jit
def _solve_hard(p, o, d, near, far, background):
    """Hard-primitive scenes: ``o, d`` lists of 3 ``[R]``; returns 5 ``[R]`` arrays."""
    a, b, s, sc = _segments(p, o, d, near, far)
    color, opacity, depth = _fenced(_closed_form, near[0] == near[0], a, b, s, sc, background)
    return (*color, opacity, depth)


# ----------------------------------------------------------------------------- blob panels

BREAK_U = (0.0, 2.5, 5.0, 8.0)  # breakpoints at +-these along-ray std, then +-(8 + W) / 2, +-W
TAIL_U = 8.0  # the window W: at least this many std ...
TAIL_DEPTH = 1e-13  # ... and enough that the optical depth left outside it is below this


def _window(k, A):
    """Half-width ``W`` (in along-ray std) of each blob's window: ``max(TAIL_U, sqrt(2
    ln(tau_line / TAIL_DEPTH)))``, so ``tau_line erfc(W / sqrt 2) <= TAIL_DEPTH`` for a blob of
    line optical depth ``tau_line = A sqrt(pi) / k`` (``erfc(x) <= exp(-x^2)``). Outside it the
    blob's density leaves the integrand (never ``T``); what that drops is added to the bound."""
    line = A * np.sqrt(np.pi) / k
    w = jnp.sqrt(2.0 * jnp.log(jnp.maximum(line, TAIL_DEPTH) / TAIL_DEPTH))
    return jnp.maximum(w, TAIL_U)


def _break_offsets(W):
    """All breakpoint offsets of one blob, in along-ray std (list of arrays like ``W``)."""
    inner = [jnp.full_like(W, u) for u in BREAK_U[:-1]]
    outer = [0.5 * (TAIL_U + W), W]
    pos = [*inner[1:], jnp.full_like(W, TAIL_U), *outer]
    return [-x for x in pos[::-1]] + [inner[0]] + pos


def _erf_diff_at_nodes(u1, e1, u2, e2):
    """``erf(u2) - erf(u1)`` for ``u1 <= u2`` from ``e = erfc(|u|)``: the difference of the two
    small tails when both ends are on one side of 0 (no ``1 - erfc`` cancellation in the
    tails), ``2 - e1 - e2`` when they straddle it."""
    return jnp.where(u1 >= 0, e1 - e2, jnp.where(u2 <= 0, e2 - e1, 2.0 - e1 - e2))


@jax.jit
def _blob_segments(p, o, d, near, far):
    """First half of ``_blob_panels``: the constant segments ``a, b, s [R, S]``, ``sc [R, S,
    3]``, the exact optical depth before each segment and ``total [R]`` of the ray, the blobs on
    the rays ``g``, their ``A [R, G]``, the unsorted breakpoints ``beta [R, M]`` and ``tail``."""
    a, b, s, sc = _segments(p, list(o.T), list(d.T), near, far, cover=True)
    g = P.gauss_on_ray(p, o, d)  # [R, G]
    a, b, s = (jnp.stack(v, axis=-1) for v in (a, b, s))  # [R, S]
    sc = jnp.stack([jnp.stack(v, axis=-1) for v in sc], axis=1)  # [R, S, 3]
    g_s = P.GaussRay(*(x[:, None, :] for x in g))  # [R, 1, G]
    tau = s * (b - a) + jnp.sum(P.gauss_optical_depth(g_s, a, b), axis=-1)  # [R, S]
    before = exclusive_cumsum(tau, axis=-1)  # not cumsum - tau: no cancellation
    total = before[:, -1] + tau[:, -1]
    A = g.peak * jnp.exp(-0.5 * g.qmin)  # [R, G]
    W = _window(g.k, A)
    beta = [g.tc + u / (np.sqrt(2.0) * g.k) for u in _break_offsets(W)]
    beta = jnp.concatenate(beta, axis=-1)  # [R, M], unsorted: numpy sorts ~20x faster
    line = A * np.sqrt(np.pi) / g.k  # [R, G]
    tail = line * erfc(W / np.sqrt(2.0))  # [R, G], depth outside the windows
    return a, b, s, sc, before, total, g, A, beta, tail


@jax.jit
def _blob_panel_starts(a, b, s, before, g, A, beta):
    """Second half of ``_blob_panels``: panels and exact ``T`` at their starts from the sorted
    breakpoints ``beta [R, M]``."""
    inner = jnp.clip(beta[:, None, :], a[..., None], b[..., None])  # [R, S, M]
    edges = jnp.concatenate([a[..., None], inner, b[..., None]], axis=-1)  # [R, S, M + 2]
    lo, hi = edges[..., :-1], edges[..., 1:]
    tau_lo = s[..., None] * (lo - a[..., None])
    for j in range(g.tc.shape[1]):
        k, tc = g.k[:, j, None, None], g.tc[:, j, None, None]  # [R, 1, 1]
        u1 = k * (a[..., None] - tc)  # [R, S, 1]
        u2 = k * (lo - tc)
        diff = _erf_diff_at_nodes(u1, erfc(jnp.abs(u1)), u2, erfc(jnp.abs(u2)))
        tau_lo = tau_lo + A[:, j, None, None] * (0.5 * np.sqrt(np.pi)) / k * diff
    return lo, hi, jnp.exp(-(before[..., None] + tau_lo))


def _blob_panels(p, o, d, near, far):
    """Panels of the blob quadrature for rays ``o, d [R, 3]`` over ``[near, far] [R]``.

    Every constant segment ``[a, b]`` of the hard primitives (tiling ``[near, far]``) is split
    at every blob's ``tc + u std`` for ``u`` in ``_break_offsets`` (``tc`` the closest approach
    along the ray, ``std = 1 / (sqrt(2) k)`` the blob's standard deviation along the ray),
    clipped to ``[a, b]``: ``lo, hi [R, S, M + 1]`` (``M = 11 G``; most are empty, no panel
    contains a breakpoint). ``T_lo [R, S, M + 1]`` is the transmittance at ``lo`` (closed-form
    blob optical depth), ``s, sc [R, S(, 3)]`` the segment's hard density and emission,
    ``total [R]`` the exact optical depth of the ray (``P.gauss_optical_depth``: accurate also
    far in the tails), ``g`` the blobs on the rays, ``tail [R, G]`` each blob's optical depth
    outside its window. Numpy arrays (the breakpoints are sorted by numpy between two jits).
    """
    a, b, s, sc, before, total, g, A, beta, tail = _blob_segments(p, o, d, near, far)
    beta = np.sort(np.asarray(beta), axis=-1)
    lo, hi, T_lo = _blob_panel_starts(a, b, s, before, g, A, beta)
    g = P.GaussRay(*(np.asarray(x) for x in g))
    return tuple(np.asarray(x) for x in (lo, hi, T_lo, s, sc, total)) + (g, np.asarray(tail))


# ----------------------------------------------------------------------------- quadrature


def _gauss_kronrod(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Kronrod rule on ``[-1, 1]``: ``2 n + 1`` ascending nodes, their Kronrod weights
    (exact for polynomials of degree ``3 n + 1``) and the ``n``-point Gauss weights on the odd
    nodes (degree ``2 n - 1``).

    The ``n + 1`` new nodes interlace with the Gauss nodes; they (and all weights) are found by
    Newton's method on the exactness conditions for Legendre polynomials of degree ``2 n + 1 ..
    3 n + 1`` (the weights solve those of degree ``0 .. 2 n``), started from the midpoints.
    """
    leg = np.polynomial.legendre
    xg, wg = leg.leggauss(n)
    m = 3 * n + 2
    rhs = np.zeros(m)
    rhs[0] = 2.0

    def solve_weights(y):
        x = np.concatenate([xg, y])
        V = leg.legvander(x, m - 1).T  # [m, 2n + 1]
        w = np.linalg.solve(V[: 2 * n + 1], rhs[: 2 * n + 1])
        return x, w, V[2 * n + 1 :] @ w - rhs[2 * n + 1 :]

    ends = np.concatenate([[-1.0], xg, [1.0]])
    y = 0.5 * (ends[:-1] + ends[1:])
    for _ in range(60):
        r = solve_weights(y)[2]
        h = 1e-7
        J = np.stack([(solve_weights(y + h * e)[2] - r) / h for e in np.eye(n + 1)], axis=1)
        step = np.linalg.solve(J, -r)
        y = y + step
        if np.max(np.abs(step)) < 1e-15:
            break
    x, w, r = solve_weights(y)
    order = np.argsort(x)
    x, w = x[order], w[order]
    x, w = 0.5 * (x - x[::-1]), 0.5 * (w + w[::-1])  # exactly symmetric
    if np.max(np.abs(r)) > 1e-13 or np.any(w <= 0) or not np.allclose(x[1::2], xg, atol=1e-14):
        raise RuntimeError(f"Gauss-Kronrod {n}/{2 * n + 1} construction failed")
    return x, w, wg


GK_N = 10  # Gauss 10 / Kronrod 21: the Kronrod value is kept, |K21 - G10| is the estimate
_XK, _WK, _WG = _gauss_kronrod(GK_N)


@partial(jax.jit, static_argnames="depth_only")
def _panel_eval(g: P.GaussRay, gcolor, lo, hi, T_lo, s, sc, near, depth_only=False):
    """Integrate ``[T sigma c, (t - near) T sigma]`` over panels ``[lo, hi]`` (all ``[P]``,
    ``sc [P, 3]``, ``g [P, G]``) with Gauss-Kronrod 21 and its embedded Gauss 10.

    ``T(t) = T_lo exp(-(s (t - lo) + sum_g tau_g(lo, t)))`` at every node, with the closed-form
    blob depth ``tau_g(lo, t) = A_g sqrt(pi) / (2 k_g) (erf(u(t)) - erf(u(lo)))``, ``u = k_g (t -
    tc_g)``, ``A_g = peak_g exp(-qmin_g / 2)``, density ``sigma_g = A_g exp(-u^2)`` (dropped
    beyond ``TAIL_U`` standard deviations). One blob at a time on ``[P, 21]`` arrays (XLA on
    the CPU is slow on small trailing axes). Returns the Kronrod values ``[P, 4]``, the
    estimate ``|K21 - G10|`` (max over components) ``[P]``, ``sum |K21|`` ``[P]`` (for the
    rounding floor) and ``T`` at the panel's float midpoint ``lo + half`` ``[P]`` (where a
    bisected panel's right half starts).
    """
    half = 0.5 * (hi - lo)
    # Node offsets from lo: every distance below is (lo - reference) + offset, so that a panel
    # much narrower than |t| keeps its nodes exactly where the rule puts them.
    off = half[:, None] * jnp.asarray(1.0 + _XK)[None, :]  # t - lo, [P, 2 N + 1]
    tau = s[:, None] * off
    # The float midpoint lo + half (where a bisected panel's right half starts), as an exact
    # offset: T there must belong to that float, not to the real lo + half.
    off_mid = (lo + half) - lo
    tau_mid = s * off_mid
    sigma = jnp.broadcast_to(s[:, None], off.shape)
    sigc = [jnp.broadcast_to(sc[:, c, None], off.shape) for c in range(3)]
    for j in range(g.tc.shape[1]):
        k, tc = g.k[:, j], g.tc[:, j]
        A = g.peak[:, j] * jnp.exp(-0.5 * g.qmin[:, j])
        u1 = k * (lo - tc)
        u2 = k[:, None] * ((lo - tc)[:, None] + off)
        diff = _erf_diff_at_nodes(u1[:, None], erfc(jnp.abs(u1))[:, None], u2, erfc(jnp.abs(u2)))
        coef = A * (0.5 * np.sqrt(np.pi)) / k
        tau = tau + coef[:, None] * diff
        u_mid = k * ((lo - tc) + off_mid)
        tau_mid = tau_mid + coef * _erf_diff_at_nodes(
            u1, erfc(jnp.abs(u1)), u_mid, erfc(jnp.abs(u_mid))
        )
        W = _window(k, A)
        sg = jnp.where(u2 * u2 <= (0.5 * W * W)[:, None], A[:, None] * jnp.exp(-u2 * u2), 0.0)
        sigma = sigma + sg
        if not depth_only:
            sigc = [sigc[c] + sg * gcolor[j, c] for c in range(3)]
    T = T_lo[:, None] * jnp.exp(-tau)
    f = [((lo - near)[:, None] + off) * T * sigma]
    if not depth_only:  # single-colour scenes: colour is a closed form, only depth is integrated
        f = [T * sigc[c] for c in range(3)] + f
    q = jnp.stack([jnp.dot(fc, jnp.asarray(_WK)) for fc in f], axis=-1) * half[:, None]
    q_g = jnp.stack([jnp.dot(fc[:, 1::2], jnp.asarray(_WG)) for fc in f], axis=-1)
    err = jnp.max(jnp.abs(q - q_g * half[:, None]), axis=-1)
    if depth_only:
        q = jnp.concatenate([jnp.zeros_like(q), jnp.zeros_like(q), jnp.zeros_like(q), q], axis=-1)
    return q, err, jnp.sum(jnp.abs(q), axis=-1), T_lo * jnp.exp(-tau_mid)


def _pad_to(n: int, cap: int) -> int:
    size = 256
    while size < n and size < cap:
        size *= 2
    return size


def _eval_panels(g, gcolor, lo, hi, T_lo, s, sc, near, depth_only=False):
    """``_panel_eval`` in padded power-of-two chunks (bounded memory, few compilations)."""
    n = len(lo)
    outs = []
    for start in range(0, n, PANEL_CHUNK):
        sl = slice(start, min(n, start + PANEL_CHUNK))
        m = sl.stop - sl.start
        size = _pad_to(m, PANEL_CHUNK)

        def pad(x, fill=0.0, size=size, sl=sl, m=m):
            x = x[sl]
            width = [(0, size - m)] + [(0, 0)] * (x.ndim - 1)
            return np.pad(x, width, constant_values=fill)

        gp = P.GaussRay(pad(g.tc), pad(g.k, 1.0), pad(g.qmin), pad(g.peak))
        r = _panel_eval(
            gp, gcolor, pad(lo), pad(hi), pad(T_lo), pad(s), pad(sc), pad(near), depth_only
        )
        outs.append([np.asarray(v)[:m] for v in r])
    return [np.concatenate(v) for v in zip(*outs, strict=True)]


def _integrate_panels(g, gcolor, lo, hi, T_lo, s, sc, near, tol, depth_only=False):
    """Integrate all non-empty panels of ``_blob_panels``; bisect those whose estimate fails.

    A ray's ``tol`` is shared equally by its initial panels and halved at each bisection, so the
    accepted estimates of a ray sum to at most ``tol`` (unless the rounding floor, ``64 eps
    sum |Q|`` per panel, dominates: it is then what is added). Returns ``[R, 4]``, ``[R]``,
    and the number of panel evaluations.
    """
    R = lo.shape[0]
    ray, seg, k = np.nonzero((hi > lo) & (T_lo > 0))
    count = np.bincount(ray, minlength=R)
    p_ray = ray
    p_lo, p_hi, p_T = lo[ray, seg, k], hi[ray, seg, k], T_lo[ray, seg, k]
    p_s, p_sc = s[ray, seg], sc[ray, seg]
    p_allowed = tol / np.maximum(count[ray], 1)
    value, bound = np.zeros((R, 4)), np.zeros(R)
    eps = np.finfo(np.float64).eps
    evaluated = 0
    for level in range(MAX_LEVELS):
        if len(p_ray) == 0:
            break
        evaluated += len(p_ray)
        gp = P.GaussRay(*(np.asarray(x)[p_ray] for x in g))
        q, err, qabs, T_mid = _eval_panels(
            gp, gcolor, p_lo, p_hi, p_T, p_s, p_sc, near[p_ray], depth_only
        )
        floor = 64 * eps * qabs
        ok = (err <= np.maximum(p_allowed, floor)) | (level == MAX_LEVELS - 1)
        r_ok = p_ray[ok]
        for c in range(4):
            value[:, c] += np.bincount(r_ok, weights=q[ok, c], minlength=R)
        bound += np.bincount(r_ok, weights=np.maximum(err[ok], floor[ok]), minlength=R)
        keep = ~ok
        mid = p_lo[keep] + 0.5 * (p_hi[keep] - p_lo[keep])  # the kernel's middle node, bit for bit
        p_lo = np.concatenate([p_lo[keep], mid])
        p_hi = np.concatenate([mid, p_hi[keep]])
        p_T = np.concatenate([p_T[keep], T_mid[keep]])
        p_ray, p_s, p_sc = (np.concatenate([x[keep], x[keep]]) for x in (p_ray, p_s, p_sc))
        p_allowed = np.concatenate([p_allowed[keep], p_allowed[keep]]) * 0.5
    return value, bound, evaluated


# ----------------------------------------------------------------------------- entry point


def _chunks(n: int):
    if n <= SMALL_CHUNK:
        yield slice(0, n)
        return
    for start in range(0, n, CHUNK):
        yield slice(start, min(n, start + CHUNK))


def solver_threads() -> int:
    """Threads ``solve`` runs its chunks on: one per core this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def _run_parallel(work, items) -> None:
    """Run ``work(item)`` for all items on one thread per core (XLA releases the GIL; each
    thread enters ``enable_x64`` itself, the flag being thread-local)."""
    workers = min(len(items), solver_threads())
    if workers <= 1:
        for item in items:
            work(item)
        return
    with ThreadPoolExecutor(workers) as pool:
        list(pool.map(work, items))


DIRECTION_TOL = 1e-5  # | |d| - 1 | accepted (and renormalised); beyond it a ValueError


def _validate(o, d, near, far):
    """The input contract of ``solve`` (see its docstring); returns unit ``d`` (float64)."""
    for name, v in (("origins", o), ("directions", d), ("near", near), ("far", far)):
        bad = ~np.isfinite(v)
        if v.ndim > 1:
            bad = np.any(bad, axis=-1)
        if np.any(bad):
            first = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"solve: {int(bad.sum())} ray(s) have a NaN or infinite {name} (first: ray "
                f"{first}); origins, directions, near and far must all be finite"
            )
    check_directions(d)
    norm = np.linalg.norm(d, axis=-1)
    off = np.abs(norm - 1.0) > DIRECTION_TOL
    if np.any(off):
        worst = float(norm[off][np.argmax(np.abs(norm[off] - 1.0))])
        raise ValueError(
            f"solve: {int(off.sum())} direction(s) are not unit length (|d| = {worst!r}); "
            f"|d| must be 1 within {DIRECTION_TOL:g} (t is a distance along the ray)"
        )
    if np.any(far < near):
        i = int(np.flatnonzero(far < near)[0])
        raise ValueError(f"solve: far < near for some rays (ray {i}: near {near[i]}, far {far[i]})")
    return d / norm[:, None]


def _rays(scene, origins, directions, near, far):
    """Flat float64 rays ``o, d [N, 3]`` (unit ``d``), ``near, far [N]`` and the rays' shape,
    under ``solve``'s input contract (defaults: the scene's ``ray_bounds``)."""
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    if o.shape != d.shape or o.shape[-1:] != (3,):
        raise ValueError(f"origins {o.shape} and directions {d.shape} must both be [..., 3]")
    shape = o.shape[:-1]
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    for name, v in (("near", near), ("far", far)):
        if v is not None and np.shape(v) != () and np.shape(v) != shape:
            try:
                np.broadcast_to(np.asarray(v), shape)
            except ValueError:
                raise ValueError(
                    f"solve: {name} {np.shape(v)} does not broadcast to the rays' shape {shape}"
                ) from None

    def flat(v):
        return np.broadcast_to(np.asarray(v, np.float64), shape).reshape(-1)

    zeros = np.zeros(o.shape[0])
    _validate(o, d, zeros if near is None else flat(near), zeros if far is None else flat(far))
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    if near is None or far is None:
        n0, f0, _ = scene.ray_bounds(o, d)
        near = np.asarray(n0).reshape(shape) if near is None else near
        far = np.asarray(f0).reshape(shape) if far is None else far
    near, far = flat(near), flat(far)
    if np.any(far < near):
        i = int(np.flatnonzero(far < near)[0])
        raise ValueError(f"solve: far < near for some rays (ray {i}: near {near[i]}, far {far[i]})")
    return o, d, near, far, shape


def _hard_work(packed, bg, padded, out):
    """``work(sl)`` for scenes of hard primitives only: closed forms (``_solve_hard``)."""
    color, opacity, depth, _ = out

    def work(sl):
        with jax.enable_x64(True):
            m, oo, dd, nn, ff = padded(sl)
            res = _solve_hard(packed, list(oo.T), list(dd.T), nn, ff, bg)
            res = [np.asarray(v)[:m] for v in res]
        color[sl] = np.stack(res[:3], axis=-1)
        opacity[sl], depth[sl] = res[3], res[4]

    return work


def _blob_work(scene, packed, bg, padded, near, far, tol, out):
    """``work(sl)`` for scenes with blobs: exact ``T``, panels for the integrals."""
    color, opacity, depth, bound = out
    single = scene.single_color
    emit = [pr.color for pr in scene.primitives if pr.sigma > 0]
    c_single = np.asarray(emit[0] if emit else (0.0, 0.0, 0.0))
    bg_np = np.asarray(bg)
    gcolor = np.asarray(packed.gauss.color)
    c_max = max(1.0, float(np.max(np.abs(gcolor))))

    def work(sl):
        with jax.enable_x64(True):
            m, oo, dd, nn, ff = padded(sl)
            res = _blob_panels(packed, oo, dd, nn, ff)
            lo, hi, T_lo, s, sc, total, g, tail = (
                jax.tree_util.tree_map(lambda v, m=m: v[:m], x) for x in res
            )
            val, err, _ = _integrate_panels(g, gcolor, lo, hi, T_lo, s, sc, near[sl], tol, single)
        op = -np.expm1(-total)
        T_end = np.exp(-total)
        opacity[sl] = op
        depth[sl] = near[sl] * op + val[:, 3]
        if single:
            color[sl] = c_single * op[:, None] + T_end[:, None] * bg_np
        else:
            color[sl] = val[:, :3] + T_end[:, None] * bg_np
        # Blob tails outside the windows, left out of the integrand (module docstring):
        # each adds at most its optical depth times the largest colour or distance.
        scale = np.maximum(c_max, far[sl] - near[sl])
        bound[sl] = err + np.sum(tail, axis=-1) * scale

    return work


def solve(
    scene,
    origins,
    directions,
    near=None,
    far=None,
    *,
    tol: float = P.SOLVER_TOL,
) -> GroundTruth:
    """Ground truth for rays ``origins, directions [..., 3]`` (unit directions) over
    ``[near, far] [...]`` (default: the scene's bounds box, ``scene.ray_bounds``).

    Float64 throughout; see the module docstring for the definitions and the method. ``tol`` is
    the absolute error target per ray for the numerical parts (blob scenes only).

    Input contract: origins, directions, near and far must be finite (NaN or inf is a
    ``ValueError`` naming which and how many). Directions must have length 1 within
    ``DIRECTION_TOL = 1e-5`` (float32-normalised vectors are within ~3e-7); they are then
    renormalised in float64, so ``t`` is exactly a distance and ``depth`` does not move with the
    rounding of ``|d|``. A longer or shorter direction is a ``ValueError`` (it would make ``t``
    a non-distance), as is ``far < near``.

    A scene of many hard primitives (more than ``MAX_MASK_INTERVALS`` intervals a ray), over
    its bounds box, goes to ``culled.solve_culled``: the same result, each ray solved with
    only the primitives it can meet.
    """
    if near is None and far is None and not scene.has_blobs:
        if scene.packed.n_hard_intervals > MAX_MASK_INTERVALS:
            # Many primitives: each ray keeps those it can meet (the same result; see culled).
            from nerfvol.scenes.culled import solve_culled

            return solve_culled(scene, origins, directions)
    with jax.enable_x64(True):
        o, d, near, far, shape = _rays(scene, origins, directions, near, far)
        packed = P.cast(scene.packed, jnp.float64)
        bg = jnp.asarray(scene.background, jnp.float64)
        n = o.shape[0]
        out = np.zeros((n, 3)), np.zeros(n), np.zeros(n), np.zeros(n)

        def padded(sl):
            m = sl.stop - sl.start
            pad = (SMALL_CHUNK if n <= SMALL_CHUNK else CHUNK) - m  # two shapes: few compiles
            oo = np.pad(o[sl], ((0, pad), (0, 0)))
            dd = np.pad(d[sl], ((0, pad), (0, 0)), constant_values=1.0 / np.sqrt(3.0))
            return m, oo, dd, np.pad(near[sl], (0, pad)), np.pad(far[sl], (0, pad))

        if scene.has_blobs:
            work = _blob_work(scene, packed, bg, padded, near, far, tol, out)
        else:
            work = _hard_work(packed, bg, padded, out)
        _run_parallel(work, list(_chunks(n)))
        color, opacity, depth, bound = out
        ok = opacity > 0
        depth_n = np.where(ok, depth / np.where(ok, opacity, 1.0), 0.0)
        return GroundTruth(
            color.reshape(*shape, 3),
            opacity.reshape(shape),
            depth.reshape(shape),
            depth_n.reshape(shape),
            bound.reshape(shape),
        )
