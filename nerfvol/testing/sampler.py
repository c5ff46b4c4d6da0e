"""``check_sampler``: an inverse-CDF (hierarchical) sampler against its piecewise-constant PDF.

The sampler is ``fn(key, t [..., n_c + 1], weights [..., n_c], n) -> positions [..., m]`` (or
a tuple whose first element is the positions, as :func:`nerfvol.sampling.hierarchical`
returns ``(t_fine, s_fine)``). The weights define a PDF constant on each bin ``[t_i,
t_{i+1}]`` with mass ``w_i / sum(w)``. Checked, in each dtype:

- ``ks``: positions pooled over many rays and keys follow that PDF (one-sample
  Kolmogorov-Smirnov test against its exact CDF at level ``alpha``; the seeds are fixed, so
  the test is deterministic);
- ``quantiles``: with ``key=None`` the positions' empirical CDF is within ``2 / m`` of the
  exact one (evenly spaced quantiles);
- ``sorted`` and ``bounds``: non-decreasing along the ray, inside ``[t_0, t_n]``, and never
  inside a bin of weight 0;
- ``zero_weights``: all weights 0 gives finite positions uniform in length (KS again);
- ``inf_weights``: a bin of weight ``+inf`` takes every position; huge finite weights
  (``3e38`` in float32) do not overflow.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol.testing.kernel import precision
from nerfvol.testing.report import CheckError, Recorder, Report

__all__ = ["check_sampler"]

_T = np.array([0.5, 0.8, 1.0, 1.6, 1.7, 2.4, 3.0])  # uneven bins
_W = np.array([0.3, 0.0, 1.2, 2.0, 0.5, 0.1])  # one empty bin of positive width
HINT_KS = (
    "positions do not follow the weights' PDF: invert the CDF of w / sum(w) at the fenceposts "
    "(bin found with cdf[i] <= u < cdf[i + 1], then linear inside the bin)"
)
HINT_DEGENERATE = (
    "zero, inf and huge weights need explicit cases: all-zero weights -> uniform in length, "
    "+inf -> those bins share the mass, divide by max(w) before summing"
)


def _cdf(t, w):
    """The exact CDF of the piecewise-constant PDF (numpy, float64) as a callable."""
    c = np.concatenate([[0.0], np.cumsum(w) / np.sum(w)])
    return lambda x: np.interp(x, t, c)


def _positions(fn, key, t, w, n):
    out = fn(key, t, w, n)
    return np.asarray(out[0] if isinstance(out, tuple) else out, np.float64)


def _check_layout(rec, x, t, w, hint=HINT_KS):
    if rec.true("finite", np.isfinite(x), hint=hint):
        rec.true("sorted", np.diff(x, axis=-1) >= 0, detail="positions must be non-decreasing")
        rec.true("bounds", (x >= t[0]) & (x <= t[-1]), detail=f"inside [{t[0]}, {t[-1]}]")
        empty = [(a, b) for a, b, wi in zip(t[:-1], t[1:], w, strict=True) if wi == 0 and b > a]
        inside = np.zeros(x.shape, bool)
        for a, b in empty:
            inside |= (x > a) & (x < b)
        rec.true("no position in a bin of weight 0", ~inside, hint=hint)


def _ks(rec, x, cdf, alpha, quantity="KS test"):
    from scipy import stats

    res = stats.kstest(x.ravel(), cdf)
    detail = f"D = {res.statistic:.4g}, p = {res.pvalue:.3g} over {x.size} positions"
    rec.add(
        quantity, res.pvalue >= alpha, res.statistic, alpha / max(res.pvalue, 1e-300), "", detail
    )


def _run(fn, report, dtype, n, rays, alpha):
    rec = lambda case, hint=HINT_KS: Recorder(report, case, "-", dtype, hint)
    with precision(dtype) as dt:
        t = jnp.asarray(np.broadcast_to(_T, (rays, _T.size)), dt)
        w = jnp.asarray(np.broadcast_to(_W, (rays, _W.size)), dt)
        xs = np.stack([_positions(fn, jax.random.key(k), t, w, n) for k in range(4)])
        r = rec("ks")
        _check_layout(r, xs, _T, _W)
        _ks(r, xs, _cdf(_T, _W), alpha)
        x = _positions(fn, None, t[:1], w[:1], n)
        r = rec("quantiles")
        emp = np.arange(1, x.size + 1) / x.size
        r.close("empirical CDF", _cdf(_T, _W)(np.sort(x.ravel())), emp, 0.0, 2.0 / x.size)
        r = rec("zero_weights", HINT_DEGENERATE)
        x = _positions(fn, jax.random.key(7), t, jnp.zeros_like(w), n)
        _check_layout(r, x, _T, np.ones_like(_W), HINT_DEGENERATE)
        _ks(r, x, _cdf(_T, np.diff(_T)), alpha, "uniform in length (KS)")
        r = rec("inf_weights", HINT_DEGENERATE)
        x = _positions(fn, jax.random.key(8), t, w.at[..., 3].set(jnp.inf), n)
        r.true("all positions in the +inf bin", (x >= _T[3]) & (x <= _T[4]))
        big = float(jnp.finfo(dt).max) / 1.5
        x = _positions(
            fn, jax.random.key(9), t, jnp.asarray(np.broadcast_to(_W > 0, w.shape) * big, dt), n
        )
        r.true("huge weights: finite", np.isfinite(x))
        _ks(r, x, _cdf(_T, (_W > 0).astype(float)), alpha, "huge weights (KS)")


def check_sampler(
    fn,
    *,
    n: int = 64,
    rays: int = 256,
    dtypes=("float32", "float64"),
    alpha: float = 1e-3,
    raise_on_failure: bool = True,
) -> Report:
    """Check an inverse-CDF sampler ``fn(key, t, weights, n)`` (see the module docstring).

    Returns a :class:`~nerfvol.testing.report.Report`; raises
    :class:`~nerfvol.testing.report.CheckError` on a failure if ``raise_on_failure``.
    """
    report = Report(f"check_sampler({getattr(fn, '__qualname__', repr(fn))})")
    for dtype in dtypes:
        try:
            _run(fn, report, dtype, n, rays, alpha)
        except Exception as e:  # the user's sampler failed: report it
            Recorder(report, "runs", "-", dtype).add(
                "runs", False, np.inf, np.inf, detail=f"{type(e).__name__}: {e}"
            )
    if raise_on_failure and not report.passed:
        raise CheckError(report)
    return report
