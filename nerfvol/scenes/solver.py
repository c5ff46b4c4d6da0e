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

with ``g`` from its Taylor series for ``tau < 0.5`` (no cancellation as sigma -> 0) and
``-expm1`` for ``alpha``. Membership of a segment in an interval is decided on the event values
themselves (each event carries its interval's bit through the sort; the running XOR is the set
of intervals containing the segment), never by evaluating the field, and each segment's
``sigma`` is a plain sum over that set (no running sum of signed deltas), so the result is exact
to float64 rounding.

Gaussian blobs add a smooth density whose optical depth over any ``[a, b]`` is a closed form in
``erf`` (``primitives.gauss_optical_depth``), so ``T`` and ``opacity`` stay exact. When all
emitting matter shares one colour ``c``, ``color = c opacity + L_bg T`` is exact too. Otherwise
(and for ``depth`` whenever blobs are present) the integrals over each constant segment are
computed by vectorised adaptive bisection with Gauss-Legendre rules of order 8 and 16 (the
difference is the error estimate; the 16-point value is kept), using the closed-form ``T`` at
every node. A panel is accepted when its estimate is below ``tol * (panel length) / (far -
near)``; ``error_bound`` is the per-ray sum of accepted estimates (``<= tol`` unless the
rounding floor of the integrand dominates, which is added to the bound).

Everything runs in float64 (``jax.enable_x64``), vectorised over rays, in fixed-size jitted
chunks. Inputs may be any float dtype; outputs are float64 numpy arrays.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol.numerics import depth_factor, exclusive_cumsum
from nerfvol.rays import check_directions
from nerfvol.scenes import primitives as P

CHUNK = 1 << 13  # rays per jitted call (padded): fixed shapes, no retracing
SMALL_CHUNK = 1 << 11  # shape used when all rays fit in it
PANEL_CHUNK = 1 << 15  # quadrature panels per jitted call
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


@jax.jit
def _solve_blob_segments(p, o, d, near, far, background):
    """Segments ``[R, S]`` with the exact blob optical depth; ``opacity`` is exact."""
    a, b, s, sc = _segments(p, list(o.T), list(d.T), near, far, cover=True)
    g = P.gauss_on_ray(p, o, d)  # [R, G]
    a, b, s = (jnp.stack(v, axis=-1) for v in (a, b, s))
    sc = jnp.stack([jnp.stack(v, axis=-1) for v in sc], axis=1)  # [R, S, 3]
    g_s = P.GaussRay(*(x[:, None, :] for x in g))  # [R, 1, G]
    tau_g = jnp.sum(P.gauss_optical_depth(g_s, a, b), axis=-1)  # [R, S]
    tau = s * (b - a) + tau_g
    before = exclusive_cumsum(tau, axis=-1)  # not cumsum - tau: no cancellation
    T = jnp.exp(-before)  # at each segment start
    total = before[:, -1] + tau[:, -1]
    return a, b, s, sc, T, total, -jnp.expm1(-total), g


# ----------------------------------------------------------------------------- quadrature

_X8, _W8 = np.polynomial.legendre.leggauss(8)
_X16, _W16 = np.polynomial.legendre.leggauss(16)


@jax.jit
def _panel_eval(g: P.GaussRay, gcolor, a, Ta, s, sc, lo, hi):
    """Integrate ``[T sigma c, t sigma T]`` over panels ``[lo, hi]`` (all ``[P]``; ``g [P, G]``).

    ``T(t) = Ta exp(-(s (t - a) + sum_g tau_g(a, t)))`` with the closed-form blob depth.
    Returns the 16-point values ``[P, 4]`` and the error estimate ``|Q16 - Q8|`` max over
    components ``[P]``, and ``sum |Q16|`` ``[P]`` (for the rounding floor).
    """
    x = jnp.concatenate([jnp.asarray(_X8), jnp.asarray(_X16)])  # [24]
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    t = mid[:, None] + half[:, None] * x[None, :]  # [P, 24]
    gg = P.GaussRay(*(q[:, None, :] for q in g))  # [P, 1, G]
    aa = jnp.broadcast_to(a[:, None], t.shape)
    tau = s[:, None] * (t - aa) + jnp.sum(P.gauss_optical_depth(gg, aa, t), axis=-1)
    T = Ta[:, None] * jnp.exp(-tau)
    sg = P.gauss_sigma_at(gg, t)  # [P, 24, G]
    sigma = s[:, None] + jnp.sum(sg, axis=-1)
    sigc = sc[:, None, :] + jnp.einsum("png,gc->pnc", sg, gcolor)
    f = jnp.concatenate([T[..., None] * sigc, (t * T * sigma)[..., None]], axis=-1)  # [P,24,4]
    q8 = jnp.einsum("pnc,n->pc", f[:, :8], jnp.asarray(_W8)) * half[:, None]
    q16 = jnp.einsum("pnc,n->pc", f[:, 8:], jnp.asarray(_W16)) * half[:, None]
    err = jnp.max(jnp.abs(q16 - q8), axis=-1)
    return q16, err, jnp.sum(jnp.abs(q16), axis=-1)


def _pad_to(n: int, cap: int) -> int:
    size = 256
    while size < n and size < cap:
        size *= 2
    return size


def _eval_panels(g, gcolor, a, Ta, s, sc, lo, hi):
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
        r = _panel_eval(gp, gcolor, pad(a), pad(Ta), pad(s), pad(sc), pad(lo), pad(hi))
        outs.append([np.asarray(v)[:m] for v in r])
    return [np.concatenate(v) for v in zip(*outs, strict=True)]


def _integrate_numerically(g, gcolor, a, b, s, sc, T, near, far, tol):
    """Adaptive bisection over all (ray, segment) pairs at once. Returns ``[R, 4]``, ``[R]``."""
    R = a.shape[0]
    ray, seg = np.nonzero((b > a) & (T > 0))
    length = np.maximum(far - near, np.finfo(np.float64).tiny)
    g_all = g
    p_ray, p_a, p_Ta = ray, a[ray, seg], T[ray, seg]
    p_s, p_sc, p_lo, p_hi = s[ray, seg], sc[ray, seg], a[ray, seg], b[ray, seg]
    value = np.zeros((R, 4))
    bound = np.zeros(R)
    eps = np.finfo(np.float64).eps
    for level in range(MAX_LEVELS):
        if len(p_ray) == 0:
            break
        gp = P.GaussRay(*(np.asarray(x)[p_ray] for x in g_all))
        q, err, qabs = _eval_panels(gp, gcolor, p_a, p_Ta, p_s, p_sc, p_lo, p_hi)
        allowed = tol * (p_hi - p_lo) / length[p_ray]
        floor = 64 * eps * qabs
        ok = (err <= np.maximum(allowed, floor)) | (level == MAX_LEVELS - 1)
        np.add.at(value, p_ray[ok], q[ok])
        np.add.at(bound, p_ray[ok], np.maximum(err[ok], floor[ok]))
        keep = ~ok
        mid = 0.5 * (p_lo[keep] + p_hi[keep])
        p_lo = np.concatenate([p_lo[keep], mid])
        p_hi = np.concatenate([mid, p_hi[keep]])
        p_ray, p_a, p_Ta, p_s, p_sc = (
            np.concatenate([x[keep], x[keep]]) for x in (p_ray, p_a, p_Ta, p_s, p_sc)
        )
    return value, bound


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


def solve(
    scene,
    origins,
    directions,
    near=None,
    far=None,
    *,
    tol: float = 1e-11,
) -> GroundTruth:
    """Ground truth for rays ``origins, directions [..., 3]`` (unit directions) over
    ``[near, far] [...]`` (default: the scene's bounds box, ``scene.ray_bounds``).

    Float64 throughout; see the module docstring for the definitions and the method. ``tol`` is
    the absolute error target per ray for the numerical parts (blob scenes only).
    """
    with jax.enable_x64(True):
        o = np.asarray(origins, dtype=np.float64)
        d = np.asarray(directions, dtype=np.float64)
        if o.shape != d.shape or o.shape[-1:] != (3,):
            raise ValueError(f"origins {o.shape} and directions {d.shape} must both be [..., 3]")
        shape = o.shape[:-1]
        o, d = o.reshape(-1, 3), d.reshape(-1, 3)
        check_directions(d)
        bad = np.abs(np.linalg.norm(d, axis=-1) - 1.0) > 1e-6
        if np.any(bad):
            raise ValueError(
                f"solve: {int(bad.sum())} direction(s) are not unit length (|d| must be 1: t is a distance)"
            )
        if near is None or far is None:
            n0, f0, _ = scene.ray_bounds(o, d)
            near = np.asarray(n0).reshape(shape) if near is None else near
            far = np.asarray(f0).reshape(shape) if far is None else far
        near = np.broadcast_to(np.asarray(near, np.float64), shape).reshape(-1)
        far = np.broadcast_to(np.asarray(far, np.float64), shape).reshape(-1)
        if np.any(far < near):
            raise ValueError("solve: far < near for some rays")
        far = np.maximum(far, near)
        packed = P.cast(scene.packed, jnp.float64)
        bg = jnp.asarray(scene.background, jnp.float64)
        n = o.shape[0]
        color, opacity, depth = np.zeros((n, 3)), np.zeros(n), np.zeros(n)
        bound = np.zeros(n)

        def padded(sl):
            m = sl.stop - sl.start
            pad = (SMALL_CHUNK if n <= SMALL_CHUNK else CHUNK) - m  # two shapes: few compiles
            oo = np.pad(o[sl], ((0, pad), (0, 0)))
            dd = np.pad(d[sl], ((0, pad), (0, 0)), constant_values=1.0 / np.sqrt(3.0))
            return m, oo, dd, np.pad(near[sl], (0, pad)), np.pad(far[sl], (0, pad))

        if not scene.has_blobs:

            def work(sl):
                with jax.enable_x64(True):
                    m, oo, dd, nn, ff = padded(sl)
                    out = _solve_hard(packed, list(oo.T), list(dd.T), nn, ff, bg)
                    out = [np.asarray(v)[:m] for v in out]
                color[sl] = np.stack(out[:3], axis=-1)
                opacity[sl], depth[sl] = out[3], out[4]

            _run_parallel(work, list(_chunks(n)))
        else:
            single = scene.single_color
            emit = [pr.color for pr in scene.primitives if pr.sigma > 0]
            c_single = np.asarray(emit[0] if emit else (0.0, 0.0, 0.0))
            for sl in _chunks(n):
                m, oo, dd, nn, ff = padded(sl)
                out = _solve_blob_segments(packed, oo, dd, nn, ff, bg)
                a, b, s, sc, T, total, op, g = (
                    jax.tree_util.tree_map(lambda v, m=m: np.asarray(v)[:m], x) for x in out
                )
                val, err = _integrate_numerically(
                    g, packed.gauss_color, a, b, s, sc, T, near[sl], far[sl], tol
                )
                T_end = np.exp(-total)
                opacity[sl] = op
                depth[sl] = val[:, 3]
                if single:
                    color[sl] = c_single * op[:, None] + T_end[:, None] * np.asarray(bg)
                else:
                    color[sl] = val[:, :3] + T_end[:, None] * np.asarray(bg)
                bound[sl] = err
        ok = opacity > 0
        depth_n = np.where(ok, depth / np.where(ok, opacity, 1.0), 0.0)
        return GroundTruth(
            color.reshape(*shape, 3),
            opacity.reshape(shape),
            depth.reshape(shape),
            depth_n.reshape(shape),
            bound.reshape(shape),
        )
