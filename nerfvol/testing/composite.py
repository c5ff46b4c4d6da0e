"""``check_composite``: a compositing function against closed forms and at the extremes.

Every case builds its inputs in float32 or float64 (x64 enabled for float64 only inside the
case), runs the kernel once through :func:`nerfvol.testing.kernel.evaluate` (outputs and
the gradients of a scalar that uses every output, jitted once per shape) and compares with
a reference that cannot share the kernel's bug: a closed form, or a float64 loop.

Closed forms (``CLOSED_FORMS``): a homogeneous medium (``T = exp(-sigma L)``, the weights
``exp(-sigma (t_i - near)) (1 - exp(-sigma delta_i))``, ``depth = near + (1 - T) / sigma``),
a piecewise-constant medium with its jumps on fenceposts (constant rule) or a
piecewise-linear one (linear rule), an empty ray (the background, exactly), an opaque far
plane, and random media against a float64 loop.

Extremes (``EXTREMES``): sigma from 0 to 1e30 by delta from 0 to 1e10, tiny optical depths
(alpha = sigma delta, not 0), one dense interval (one-hot weights), 4096 thin intervals (no
drift), total optical depth 1e4 (T exactly 0), duplicate fenceposts with huge sigma, faint
to opaque rays (opacity to relative eps), random wide-range media of every batch shape;
all with finite outputs and gradients, ``0 <= w <= 1`` and ``sum(w) + T = 1``.

XLA on the CPU flushes float32 denormals to zero (1e-30 * 1e-10 = 0): references do the
same rather than fight it.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from nerfvol.testing.kernel import Kernel, as_kernel, evaluate, precision
from nerfvol.testing.report import CheckError, Recorder, Report

__all__ = [
    "CASES",
    "CLOSED_FORMS",
    "DELTAS",
    "DTYPES",
    "EXTREMES",
    "RULES",
    "SHAPE_CASES",
    "SIGMAS",
    "assert_finite",
    "check_composite",
    "check_finite",
]

DTYPES = ("float32", "float64")
RULES = ("constant", "linear")
SIGMAS = (0.0, 1e-30, 1e-10, 1.0, 1e10, 1e30)
DELTAS = (0.0, 1e-10, 1.0, 1e10)
# Every (n, batch) pair but (4096, (7,)): it adds a slow compile and nothing that (4096, ())
# and (4096, (3, 5)) do not already cover.
SHAPE_CASES = tuple(
    (n, b) for n in (1, 2, 64, 4096) for b in ((), (7,), (3, 5)) if (n, b) != (4096, (7,))
)

HINT_T = (
    "T_i must be exclusive (T_0 = 1, T_i = exp(-sum_{j<i} tau_j)) and the last interval must "
    "have its real length t_n - t_{n-1}: a 1e10 last interval makes the far bound opaque"
)
HINT_ALPHA = "alpha = 1 - exp(-x) rounds to 0 for x below eps: use alpha = -expm1(-x)"
HINT_DRIFT = (
    "a running product (or a sequential float32 sum) over n intervals drifts by ~n eps: use "
    "T = exp(-exclusive cumsum of tau) with a pairwise/tree sum, no cumprod(1 - alpha + eps)"
)
HINT_FINITE = (
    "an output or gradient is inf/NaN: inf * 0 in a product (sigma * delta with sigma = 1e30), "
    "exp overflow, or jnp.where over an unguarded argument (guard the argument, not the result)"
)
HINT_SUM = "sum(w) + T must be 1: T_final = T_n = exp(-sum_i tau_i), w_i = T_i alpha_i"
HINT_EPS = (
    "light is left behind an opaque ray (T != 0) or added to an empty one: an epsilon inside "
    "the product (cumprod(1 - alpha + 1e-10)) or the weights; use T = exp(-exclusive cumsum)"
)
HINT_EMPTY = "sigma = 0 must give weights exactly 0, T exactly 1 and the background exactly"
HINT_OPAQUE_FAR = (
    "opaque_far: what is left of T ends at t_far with the colour at the far end (added to the "
    "last weight); the background is not seen"
)
HINT_FORMS = "the closed form of this medium differs: " + HINT_T


def _m(n, rule):
    return n if rule == "constant" else n + 1


def _tol(dtype, f32, f64):
    return f32 if dtype == "float32" else f64


def check_finite(rec: Recorder, out, grads, labels=None, skip_grads=()):
    """Every output and every gradient (w.r.t. t, sigma, color, background) is finite."""
    ok = True
    for name, a in zip(out._fields, out, strict=True):
        if a is not None:
            ok &= rec.true(f"{name} finite", np.isfinite(np.asarray(a)), labels, hint=HINT_FINITE)
    for name, g in zip(("t", "sigma", "color", "background"), grads, strict=False):
        if name not in skip_grads:
            good = np.isfinite(np.asarray(g))
            ok &= rec.true(f"d/d{name} finite", good, labels, hint=HINT_FINITE)
    return ok


def assert_finite(out, grads=(), skip_grads=()):
    """Raise :class:`CheckError` unless every output and gradient is finite (``grads``
    w.r.t. t, sigma, color, background, as :func:`~nerfvol.testing.evaluate` returns)."""
    report = Report("finite outputs and gradients")
    check_finite(Recorder(report, "finite", "-", "-"), out, grads, skip_grads=skip_grads)
    if not report.passed:
        raise CheckError(report)


def check_conservation(rec: Recorder, out, tol, labels=None):
    """``0 <= w <= 1`` and ``sum(w) + T = 1`` within ``tol``."""
    w = np.asarray(out.weights, np.float64)
    rec.true("0 <= weights <= 1", (w >= 0) & (w <= 1), labels, hint=HINT_SUM)
    total = w.sum(-1) + np.asarray(out.transmittance, np.float64)
    rec.close("sum(w) + T", total, 1.0, atol=tol, labels=labels, hint=HINT_SUM)


def check_non_increasing(rec: Recorder, ft, labels=None):
    """T(near, t_i) is non-increasing up to the rounding of a tree-shaped optical depth sum.

    Prefix sums from a tree are not exactly monotone: S_{i+1} can round ~log2(n) ulp below
    S_i, so T may rise by a relative ~log2(n) eps S.
    """
    eps = 1e-7 if ft.dtype == np.float32 else 1e-15
    ft = np.asarray(ft, np.float64)
    depth = -np.log(np.maximum(ft[..., :-1], 1e-300))
    slack = 20 * eps * np.maximum(1.0, depth) * ft[..., :-1]
    rec.true("fencepost T non-increasing", np.diff(ft, axis=-1) <= slack, labels, hint=HINT_DRIFT)


# ----------------------------------------------------------------------------- helpers


def _arrays(dt, *arrays):
    return tuple(jnp.asarray(a, dt) for a in arrays)


def _t_atol(kernel: Kernel, dt, n: int) -> float:
    """The absolute accuracy of a transmittance derived as ``1 - sum(w)`` (the common form:
    ``4 n eps``); 0 for a kernel that returns its own."""
    return 4 * n * float(jnp.finfo(dt).eps) if kernel.form == "weights" else 0.0


def _opacity(out):
    """The kernel's opacity, or sum(w) where its form gives none."""
    return out.opacity if out.opacity is not None else jnp.sum(out.weights, -1)


def _depth_mode(kernel: Kernel) -> str | None:
    """The depth convention to check: nerfvol's default "far", or None (not checkable)."""
    mode = dict(kernel.options).get("depth_when_empty", "far")
    return mode if mode in ("far", "zero", "normalized") else None


def _rays(labels):
    """Labels of a batch of rays: the first index picks ``labels[i]``."""
    return lambda i: labels[int(i[0])] if len(i) else labels[0]


def _flush(tau, dt):
    """XLA on the CPU flushes denormal products to 0: the reference does the same."""
    tau = np.array(tau, np.float64)
    tau[tau < np.finfo(dt).tiny] = 0
    return tau


# ----------------------------------------------------------------------------- closed forms


def _homogeneous(kernel, rec, dt, rule):
    """Uniform sigma = 1.3 over [0.25, 2.25], n = 1, 2, 7, 64: T, weights, colour, depth."""
    sig, length, near = 1.3, 2.0, 0.25
    c, bg = np.array([0.2, 0.5, 0.9]), np.array([1.0, 0.0, 0.25])
    tol = _tol(dt.name, 2e-6, 1e-12)
    for n in (1, 2, 7, 64):
        m = _m(n, rule)
        t = near + jnp.linspace(0.0, length, n + 1, dtype=dt)
        args = _arrays(dt, np.full(m, sig), np.broadcast_to(c, (m, 3)), bg)
        out, grads = evaluate(kernel, t, *args, rule=rule)
        trans = np.exp(-sig * length)
        where = lambda i, n=n: f"n = {n}, sigma = {sig}, length = {length}"
        ta = _t_atol(kernel, dt, n)
        rec.close("transmittance", out.transmittance, trans, tol, ta, labels=where)
        rec.close("opacity", _opacity(out), 1 - trans, tol, labels=where)
        rec.close("color", out.color, c * (1 - trans) + bg * trans, tol, tol / 20 + ta, where)
        tn = np.asarray(t, np.float64)  # the reference from the fenceposts as rounded
        w = np.exp(-sig * (tn[:-1] - tn[0])) * -np.expm1(-sig * np.diff(tn))
        rec.close("weights", out.weights, w, _tol(dt.name, 1e-5, 1e-12), 1e-7, where)
        if out.depth is not None and _depth_mode(kernel) == "far":
            d = near + (1 - trans) / sig  # near + int (t - near) sigma T dt + T far
            rec.close("depth", out.depth, d, _tol(dt.name, 1e-5, 1e-12), labels=where)
        check_finite(rec, out, grads, where)


def _piecewise(kernel, rec, dt, rule):
    """Constant rule: jumps on fenceposts are exact. Linear rule: sigma = a + b t is exact."""
    if rule == "constant":
        t = np.array([0.0, 0.5, 0.7, 1.5, 3.0])
        sigma = np.array([0.0, 4.0, 0.5, 2.0])
        cols = np.array([[1.0, 1.0, 1.0], [0.9, 0.2, 0.1], [0.1, 0.8, 0.3], [0.2, 0.3, 0.9]])
        tau = sigma * np.diff(t)
        before = np.concatenate([[0.0], np.cumsum(tau)[:-1]])
        w = np.exp(-before) * -np.expm1(-tau)
        cases = [(t, sigma, cols, tau.sum(), w @ cols, "sigma = [0, 4, 0.5, 2] on t = " + str(t))]
        tol = _tol(dt.name, 2e-6, 1e-12)
    else:
        a, b, c = 0.3, 1.7, np.array([0.1, 0.6, 0.8])
        cases, tol = [], _tol(dt.name, 3e-6, 1e-12)
        for n in (1, 3, 50):
            u = np.sort(np.random.default_rng(n).uniform(0.5, 2.5, n - 1))
            t = np.concatenate([[0.5], u, [2.5]])
            total = a * 2.0 + b * (2.5**2 - 0.5**2) / 2
            col = np.broadcast_to(c, (n + 1, 3))
            cases.append(
                (t, a + b * t, col, total, c * -np.expm1(-total), f"sigma = a + b t, n = {n}")
            )
    for t, sigma, col, total, color, label in cases:
        out, grads = evaluate(kernel, *_arrays(dt, t, sigma, col, np.zeros(3)), rule=rule)
        where = lambda i, label=label: label
        ta = _t_atol(kernel, dt, len(t))
        rec.close("transmittance", out.transmittance, np.exp(-total), tol, ta, labels=where)
        rec.close("opacity", _opacity(out), -np.expm1(-total), tol, labels=where)
        rec.close("color", out.color, color, tol, labels=where)
        if rule == "constant":
            rec.close("weights", out.weights, w, tol, 1e-7, where)
        check_finite(rec, out, grads, where)


def _empty(kernel, rec, dt, rule):
    """sigma = 0: the background exactly, weights 0, T 1, depth t_far, finite gradients."""
    n = 16
    m = _m(n, rule)
    t = jnp.linspace(0.5, 3.0, n + 1, dtype=dt)
    color = np.random.default_rng(0).uniform(size=(m, 3))
    bg = np.array([0.1, 0.7, 0.3])
    out, grads = evaluate(kernel, t, *_arrays(dt, np.zeros(m), color, bg), rule=rule)
    rec.equal("color = background", out.color, np.asarray(jnp.asarray(bg, dt)))
    rec.equal("weights", out.weights, 0)
    rec.equal("transmittance", out.transmittance, 1)
    rec.equal("opacity", _opacity(out), 0)
    if out.depth is not None and _depth_mode(kernel) in ("far", "normalized"):
        rec.close("depth = t_far", out.depth, 3.0, 1e-7)
    check_finite(rec, out, grads)


def _random_media(rng, batch, n, rule, scale=3.0):
    m = _m(n, rule)
    gaps = rng.uniform(0.05, 0.5, batch + (n,))
    t = np.concatenate([np.full(batch + (1,), 0.5), 0.5 + np.cumsum(gaps, -1)], -1)
    return t, rng.uniform(0.0, scale, batch + (m,)), rng.uniform(size=batch + (m, 3))


def _opaque_far(kernel, rec, dt, rule):
    """An opaque far plane: what is left of T ends at t_far with the far end's colour."""
    t, sigma, color = _random_media(np.random.default_rng(3), (6,), 4, rule, scale=0.3)
    t, sigma, color, zero, seven = _arrays(dt, t, sigma, color, np.zeros(3), np.full(3, 7.0))
    plain, _ = evaluate(kernel, t, sigma, color, zero, rule=rule)
    out, grads = evaluate(kernel, t, sigma, color, seven, rule=rule, opaque_far=True)
    far_c = np.asarray(color[:, -1])
    rec.close("sum(weights) = 1", np.sum(out.weights, -1), 1.0, 1e-6)
    rec.close("opacity = 1", _opacity(out), 1.0, 1e-6)
    rec.equal("transmittance = 0", out.transmittance, 0.0)
    want = np.asarray(plain.color) + np.asarray(plain.transmittance)[:, None] * far_c
    rec.close("color (no background)", out.color, want, 1e-5)
    if out.depth is not None and plain.depth is not None and _depth_mode(kernel) == "far":
        rec.close("depth = the far mode's", out.depth, plain.depth, 1e-5)
    check_finite(rec, out, grads)
    empty, grads = evaluate(
        kernel, t, jnp.zeros_like(sigma), color, zero, rule=rule, opaque_far=True
    )
    rec.close("empty: color = far colour", empty.color, far_c, 1e-6)
    rec.close("empty: last weight = 1", empty.weights[:, -1], 1.0, 1e-7)
    if empty.depth is not None:
        rec.close("empty: depth = t_far", empty.depth, np.asarray(t[:, -1]), 1e-6)
    check_finite(rec, empty, grads)


def brute_force_constant(t, sigma, color, background=0.0):
    """Float64 loop over intervals (constant rule): T *= exp(-sigma delta) -> (color, w)."""
    t, sigma, color = (np.asarray(a, np.float64) for a in (t, sigma, color))
    batch = t.shape[:-1]
    out_c = np.zeros(batch + color.shape[-1:])
    out_w = np.zeros(sigma.shape)
    for idx in np.ndindex(*batch):
        trans = 1.0
        for i in range(sigma.shape[-1]):
            d = t[idx + (i + 1,)] - t[idx + (i,)]
            a = 1.0 - np.exp(-sigma[idx + (i,)] * d)
            out_w[idx + (i,)] = trans * a
            out_c[idx] += trans * a * color[idx + (i,)]
            trans *= 1.0 - a
        out_c[idx] += trans * np.broadcast_to(np.asarray(background, np.float64), color.shape[-1:])
    return out_c, out_w


def _brute_force(kernel, rec, dt, rule):
    """Random media (n = 17, batches (), (5,), (2, 3)) against the float64 loop."""
    rng = np.random.default_rng(1)
    bg = np.array([0.3, 0.2, 0.1])
    tol = _tol(dt.name, 1e-5, 1e-12)
    for batch in ((), (5,), (2, 3)):
        t, sigma, color = _arrays(dt, *_random_media(rng, batch, 17, rule))
        out, grads = evaluate(kernel, t, sigma, color, jnp.asarray(bg, dt), rule=rule)
        ref_c, ref_w = brute_force_constant(t, sigma, color, bg)
        where = lambda i, b=batch: f"batch {b}, ray {tuple(int(k) for k in i[: len(b)])}"
        rec.close("color", out.color, ref_c, tol, tol / 10, where)
        rec.close("weights", out.weights, ref_w, tol, tol / 100, where)
        rec.close("opacity", _opacity(out), ref_w.sum(-1), tol, tol / 100, where)
        check_finite(rec, out, grads, where)


# ----------------------------------------------------------------------------- extremes


def _sigma_by_delta(kernel, rec, dt, rule):
    """All 24 (sigma, delta) pairs as one batch of uniform rays with n = 4."""
    n = 4
    m = _m(n, rule)
    pairs = list(itertools.product(SIGMAS, DELTAS))
    t = jnp.asarray([1.0 + d * np.arange(n + 1) for _, d in pairs], dt)
    sigma = jnp.asarray([[s] * m for s, _ in pairs], dt)
    color = jnp.full((len(pairs), m, 3), 0.5, dt)
    out, grads = evaluate(kernel, t, sigma, color, jnp.zeros(3, dt), rule=rule)
    where = _rays([f"sigma = {s:g}, delta = {d:g}" for s, d in pairs])
    check_finite(rec, out, grads, where)
    check_conservation(rec, out, 1e-6, where)
    # The uniform medium's closed form from the fenceposts as rounded to dtype (in float32
    # 1 + 1e-10 == 1, so those intervals are empty), flushing denormals as XLA does.
    delta = np.diff(np.asarray(t, np.float64), axis=-1)
    tau = _flush(np.asarray(sigma, np.float64)[:, :n] * delta, dt)
    want = np.exp(-tau.sum(-1))
    ta = max(1e-30, _t_atol(kernel, dt, n))
    rec.close("transmittance", out.transmittance, want, 1e-5, ta, where, HINT_T)


def _tiny_optical_depth(kernel, rec, dt, rule):
    """sigma delta = 1e-9 exactly (integer fenceposts): alpha = 1e-9, not 0."""
    for n in (1, 64):
        m = _m(n, rule)
        t = jnp.arange(n + 1, dtype=dt)
        args = _arrays(dt, np.full(m, 1e-9), np.ones((m, 3)), np.zeros(3))
        out, grads = evaluate(kernel, t, *args, rule=rule)
        where = lambda i, n=n: f"n = {n}, sigma delta = 1e-9"
        rec.close("weights = 1e-9", out.weights, 1e-9, 1e-6, labels=where, hint=HINT_ALPHA)
        rec.close("opacity", _opacity(out), n * 1e-9, 1e-6, labels=where, hint=HINT_ALPHA)
        check_finite(rec, out, grads, where)


def _one_hot(kernel, rec, dt, rule):
    """One interval of sigma = 1e10 among empty ones: its weight is 1, the others 0."""
    n, ks = 8, (0, 3, 7)
    t = jnp.broadcast_to(jnp.linspace(0.0, 2.0, n + 1, dtype=dt), (len(ks), n + 1))
    sigma = jnp.asarray(np.eye(n)[list(ks)] * 1e10, dt)
    out, grads = evaluate(kernel, t, sigma, jnp.ones((len(ks), n, 3), dt), jnp.zeros(3, dt))
    where = _rays([f"sigma = 1e10 in interval {k} of {n}" for k in ks])
    rec.close("weights one-hot", out.weights, np.eye(n)[list(ks)], 0.0, 1e-5, where, HINT_T)
    check_finite(rec, out, grads, where)


def _thin_intervals(kernel, rec, dt, rule):
    """4096 intervals with sigma delta = 1e-3: T_final = exp(-4.096) to 1e-5 relative.

    A sequential float32 running sum or product of 4096 terms drifts by up to ~n eps; a
    tree-shaped sum keeps the error O(log n eps). (a) exact deltas (integer fenceposts),
    (b) float32-rounded fenceposts of 1e-3.
    """
    n = 4096
    t = jnp.stack([jnp.arange(n + 1, dtype=dt), jnp.linspace(0.0, 4.096, n + 1, dtype=dt)])
    sigma = jnp.stack([jnp.full((n,), 1e-3, dt), jnp.ones((n,), dt)])
    out, grads = evaluate(kernel, t, sigma, jnp.ones((2, n, 3), dt), jnp.zeros(3, dt))
    where = _rays(["integer fenceposts, sigma = 1e-3", "linspace(0, 4.096), sigma = 1"])
    ta = _t_atol(kernel, dt, n)
    rec.close("transmittance", out.transmittance, np.exp(-4.096), 1e-5, ta, where, HINT_DRIFT)
    rec.close("opacity", _opacity(out), -np.expm1(-4.096), 1e-5, labels=where, hint=HINT_DRIFT)
    check_conservation(rec, out, _tol(dt.name, 1e-5, 1e-12), where)
    check_finite(rec, out, grads, where)


def _opaque_1e4(kernel, rec, dt, rule):
    """Total optical depth 1e4, (a) spread evenly, (b) in one interval: T exactly 0."""
    n = 64
    m = _m(n, rule)
    t = jnp.stack([jnp.linspace(0.0, 1.0, n + 1, dtype=dt)] * 2)
    sigma = jnp.stack([jnp.full((m,), 1e4, dt), jnp.zeros((m,), dt).at[5].set(1e4 * n)])
    out, grads = evaluate(kernel, t, sigma, jnp.ones((2, m, 3), dt), jnp.ones(3, dt), rule=rule)
    where = _rays(["sigma = 1e4 everywhere", "sigma = 6.4e5 at sample 5"])
    rec.equal("transmittance = 0", out.transmittance, 0.0, where, HINT_EPS)
    rec.close("opacity = 1", _opacity(out), 1.0, 1e-6, labels=where)
    check_finite(rec, out, grads, where)


def _duplicate_fenceposts(kernel, rec, dt, rule):
    """Empty intervals (t = [0, 1, 1, 1, 2]) of sigma 1e10 or 1e30: weight and gradient 0."""
    bigs = (1e10, 1e30)
    t = jnp.asarray([[0.0, 1.0, 1.0, 1.0, 2.0]] * 2, dt)
    sigma = jnp.asarray([[0.5, b, b, 0.5] for b in bigs], dt)
    out, grads = evaluate(kernel, t, sigma, jnp.ones((2, 4, 3), dt), jnp.zeros(3, dt))
    where = _rays([f"sigma = {b:g} on delta = 0" for b in bigs])
    hint = "an interval of length 0 must get weight 0 and d/dsigma 0 whatever sigma (inf * 0)"
    rec.equal("weights of empty intervals", out.weights[:, 1:3], 0.0, where, hint)
    rec.close("opacity", _opacity(out), 1 - np.exp(-1.0), 1e-6, labels=where)
    check_finite(rec, out, grads, where)
    rec.equal("d/dsigma of empty intervals", grads[1][:, 1:3], 0.0, where, hint)


def _faint_to_opaque(kernel, rec, dt, rule):
    """Rays from sigma ~1e-30 (opacity ~1e-30, where 1 - exp(-x) rounds to 0) to ~1e30:
    opacity and T to relative ~eps, opacity = sum(weights)."""
    n, rng = 64, np.random.default_rng(0)
    scales = 10.0 ** np.arange(-30, 31, 5)
    m = _m(n, rule)
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.5, 1.5, n) / n)])
    sigma = scales[:, None] * rng.uniform(0.5, 2.0, (scales.size, m))
    tau = (
        sigma * np.diff(t)
        if rule == "constant"
        else 0.5 * (sigma[:, :-1] + sigma[:, 1:]) * np.diff(t)
    )
    total = tau.sum(-1)
    args = _arrays(
        dt, np.broadcast_to(t, (scales.size, n + 1)), sigma, np.ones((scales.size, m, 3))
    )
    out, grads = evaluate(kernel, *args, jnp.zeros(3, dt), rule=rule)
    where = _rays([f"sigma ~ {s:g}" for s in scales])
    opacity = _opacity(out)
    rec.close("opacity", opacity, -np.expm1(-total), 2e-6, labels=where, hint=HINT_ALPHA)
    ta = max(1e-37, _t_atol(kernel, dt, n))
    rec.close("transmittance", out.transmittance, np.exp(-total), 2e-6, ta, where)
    rec.close("opacity = sum(weights)", opacity, np.sum(out.weights, -1), 2e-6, labels=where)
    rec.true("opacity > 0 at sigma ~ 1e-30", np.asarray(opacity)[0] > 0, hint=HINT_ALPHA)
    check_finite(rec, out, grads, where)


def _random_wide(kernel, rec, dt, rule, shapes=None):
    """Wide-range random media (zeros, duplicate fenceposts, sigma in 1e-6..1e6) of every
    ``(n, batch)`` in ``SHAPE_CASES``: n = 64 in float64, the others in float32 (the float64
    compiles of the large sizes would add minutes and no coverage)."""
    if shapes is None:
        shapes = [(n, b) for n, b in SHAPE_CASES if (n == 64) == (dt.name == "float64")]
    m_of = lambda n: _m(n, rule)
    for n, batch in shapes:
        rng, m = np.random.default_rng(n + len(batch)), m_of(n)
        gaps = rng.uniform(0, 2.0 / n, batch + (n,)) * (rng.uniform(size=batch + (n,)) > 0.1)
        t = np.concatenate([np.full(batch + (1,), 0.5), 0.5 + np.cumsum(gaps, -1)], -1)
        sigma = 10.0 ** rng.uniform(-6, 6, batch + (m,)) * (rng.uniform(size=batch + (m,)) > 0.2)
        color, bg = rng.uniform(size=batch + (m, 3)), rng.uniform(size=batch + (3,))
        out, grads = evaluate(kernel, *_arrays(dt, t, sigma, color, bg), rule=rule)
        where = lambda i, n=n, b=batch: f"n = {n}, batch {b}, index {tuple(int(k) for k in i)}"
        shapes_ok = (
            out.color.shape == batch + (3,)
            and out.weights.shape == batch + (n,)
            and out.transmittance.shape == batch
            and all(
                getattr(out, k) is None or getattr(out, k).shape == batch
                for k in ("depth", "opacity")
            )
        )
        rec.true("output shapes", shapes_ok, detail=f"n = {n}, batch {batch}")
        check_finite(rec, out, grads, where)
        check_conservation(rec, out, 1e-5, where)
        if out.fencepost_transmittance is not None:
            check_non_increasing(rec, out.fencepost_transmittance, where)


# ----------------------------------------------------------------------------- the check


class Case(NamedTuple):
    """A named check: ``run(kernel, recorder, dtype, rule)``, the rules it applies to, and
    whether it needs a kernel that takes ``opaque_far``."""

    run: object
    rules: tuple[str, ...] = RULES
    needs_opaque_far: bool = False
    hint: str = ""


CLOSED_FORMS = {
    "homogeneous": Case(_homogeneous, hint=HINT_FORMS),
    "piecewise": Case(_piecewise, hint=HINT_FORMS),
    "empty": Case(_empty, hint=HINT_EMPTY),
    "opaque_far": Case(_opaque_far, needs_opaque_far=True, hint=HINT_OPAQUE_FAR),
    "brute_force": Case(_brute_force, ("constant",), hint=HINT_FORMS),
}
EXTREMES = {
    "sigma_by_delta": Case(_sigma_by_delta),
    "tiny_optical_depth": Case(_tiny_optical_depth),
    "one_hot": Case(_one_hot, ("constant",)),
    "thin_intervals": Case(_thin_intervals, ("constant",)),
    "opaque_1e4": Case(_opaque_1e4),
    "duplicate_fenceposts": Case(_duplicate_fenceposts, ("constant",)),
    "faint_to_opaque": Case(_faint_to_opaque),
    "random_wide": Case(_random_wide),
}
CASES = {**CLOSED_FORMS, **EXTREMES}


def applies(kernel: Kernel, name: str, rule: str) -> bool:
    """Whether case ``name`` runs for ``kernel`` at ``rule``."""
    case = CASES[name]
    return (
        rule in case.rules
        and rule in kernel.rules
        and (kernel.opaque_far or not case.needs_opaque_far)
    )


def _run(case_name, kernel, rec, dt, rule, max_n):
    if case_name == "random_wide":
        shapes = [(n, b) for n, b in SHAPE_CASES if (n == 64) == (dt.name == "float64")]
        return _random_wide(kernel, rec, dt, rule, [(n, b) for n, b in shapes if n <= max_n])
    if case_name == "thin_intervals" and max_n < 4096:
        return None
    return CASES[case_name].run(kernel, rec, dt, rule)


def check_composite(
    fn,
    *,
    rules=None,
    dtypes=DTYPES,
    cases=None,
    max_n: int = 4096,
    raise_on_failure: bool = True,
) -> Report:
    """Run a compositing function through the closed forms and the extremes matrix.

    ``fn``: nerfvol's form ``fn(t, sigma, color, *, rule, background, opaque_far)`` (such as
    :func:`nerfvol.composite`), or a :class:`~nerfvol.testing.kernel.Kernel` from
    :func:`~nerfvol.testing.as_kernel` / :func:`~nerfvol.testing.from_weights` (the common
    ``(sigma, delta, color) -> (rgb, weights)`` form). ``rules``: the rules to check (default:
    the kernel's); ``dtypes``: ``"float32"``, ``"float64"``; ``cases``: names from
    ``CASES`` (default: all); ``max_n``: skip cases with more intervals (4096 is the
    largest; a smaller value skips the slowest compiles).

    Returns a :class:`~nerfvol.testing.report.Report` (every comparison, the worst error and
    where it was); raises :class:`~nerfvol.testing.report.CheckError` (an AssertionError
    whose message lists the failures and what usually causes them) if any check failed and
    ``raise_on_failure``. A kernel that raises is a failure of that case, not a crash.
    """
    kernel = as_kernel(fn)
    rules = kernel.rules if rules is None else tuple(rules)
    names = tuple(CASES) if cases is None else tuple(cases)
    unknown = [c for c in names if c not in CASES] + [r for r in rules if r not in RULES]
    if unknown or any(d not in DTYPES for d in dtypes):
        raise ValueError(
            f"check_composite: unknown {unknown or list(dtypes)}; cases: {', '.join(CASES)}; "
            f"rules: {RULES}; dtypes: {DTYPES}"
        )
    report = Report(f"check_composite({kernel.name})")
    for name in names:
        for rule in rules:
            if not applies(kernel, name, rule):
                continue
            for dtype in dtypes:
                rec = Recorder(report, name, rule, dtype, CASES[name].hint)
                try:
                    with precision(dtype) as dt:
                        _run(name, kernel, rec, dt, rule, max_n)
                except Exception as e:  # the user's kernel failed: report it, go on
                    rec.add("runs", False, np.inf, np.inf, detail=f"{type(e).__name__}: {e}")
    if raise_on_failure and not report.passed:
        raise CheckError(report)
    return report
