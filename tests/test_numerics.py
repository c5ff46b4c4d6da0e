"""Tests of the safe numerical helpers in nerfvol.numerics."""

import itertools
import math
from decimal import Decimal, localcontext

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol.numerics import (
    cumsum,
    depth_factor,
    depth_skew_factor,
    exclusive_cumsum,
    fold_reduce,
    max_optical_depth,
    safe_div,
    safe_exp,
    safe_normalize,
    weighted_sum,
)


@pytest.mark.slow
@pytest.mark.parametrize("shape, axis", [((7,), -1), ((3, 5), -1), ((3, 5), 0), ((2, 3, 4), 1)])
def test_exclusive_cumsum_matches_numpy(shape, axis):
    x = np.random.default_rng(0).normal(size=shape).astype(np.float32)
    ref = np.cumsum(x.astype(np.float64), axis=axis) - x
    np.testing.assert_allclose(exclusive_cumsum(jnp.asarray(x), axis=axis), ref, atol=1e-5)
    np.testing.assert_allclose(
        cumsum(jnp.asarray(x), axis=axis), np.cumsum(x, axis=axis), atol=1e-5
    )
    np.testing.assert_array_equal(
        np.take(np.asarray(exclusive_cumsum(jnp.asarray(x), axis)), 0, axis), 0
    )


def test_exclusive_cumsum_no_cancellation():
    x = jnp.array([1e30, 1.0, jnp.inf, 2.0], jnp.float32)
    np.testing.assert_array_equal(
        exclusive_cumsum(x), np.array([0.0, 1e30, 1e30, np.inf], np.float32)
    )


@pytest.mark.slow
@pytest.mark.parametrize("method", ["xla", "pairwise", "blocked"])
def test_cumsum_variants_match_numpy(method):
    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        for shape, axis in [((3, 100), -1), ((2, 17, 5), 1), ((4, 1), -1)]:
            x = rng.normal(size=shape)
            for reverse, exclusive in itertools.product((False, True), repeat=2):
                xs = np.flip(x, axis) if reverse else x
                ref = np.cumsum(xs, axis=axis) - (xs if exclusive else 0)
                ref = np.flip(ref, axis) if reverse else ref
                y = jax.jit(
                    lambda v, r=reverse, e=exclusive, a=axis: cumsum(
                        v, a, method=method, reverse=r, exclusive=e
                    )
                )(jnp.asarray(x))
                np.testing.assert_allclose(y, ref, rtol=1e-12, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("n", [16, 64, 100, 256])
def test_blocked_cumsum_is_as_accurate_as_the_tree(n):
    # Positive terms over 8 decades, float32 against float64: the blocked matmul scan must
    # stay within 2x of XLA's tree and below 4e-7 (a sequential scan is ~3x worse than the
    # tree at n = 256).  Inside a block the order is the CPU matmul kernel's: on one
    # machine the two tie, on another (AMD EPYC, n = 16) the blocks are 1.5x the tree.
    x = 10.0 ** np.random.default_rng(n).uniform(-3, 1, (512, n))
    x32 = jnp.asarray(x, jnp.float32)
    ref = np.cumsum(np.asarray(x32, np.float64), axis=-1)
    for reverse in (False, True):
        r = np.flip(np.cumsum(np.flip(np.asarray(x32, np.float64), -1), -1), -1) if reverse else ref

        def err(y, r=r):
            return float(np.max(np.abs(np.asarray(y, np.float64) - r) / r))

        tree = err(cumsum(x32, method="xla", reverse=reverse))
        blocked = err(cumsum(x32, method="blocked", reverse=reverse))
        assert blocked <= 2 * tree and blocked < 4e-7, (blocked, tree)


@pytest.mark.parametrize("method", ["xla", "pairwise"])
def test_cumsum_accuracy_float32(method):
    x = jnp.asarray(10.0 ** np.random.default_rng(0).uniform(-6, 2, (8, 4096)), jnp.float32)
    ref = np.cumsum(np.asarray(x, np.float64), axis=-1)
    # (jitted: eagerly, the pairwise tree's dozens of slices each dispatch on their own)
    y = jax.jit(cumsum, static_argnames="method")(x, method=method)
    np.testing.assert_allclose(y, ref, rtol=1e-6)
    with pytest.raises(ValueError, match="allowed"):
        cumsum(x, method="sequential")


def test_safe_div():
    x = jnp.array([1.0, 2.0, 0.0])
    y = jnp.array([2.0, 0.0, 0.0])
    np.testing.assert_array_equal(safe_div(x, y), [0.5, 0.0, 0.0])
    gx, gy = jax.grad(lambda x, y: safe_div(x, y).sum(), argnums=(0, 1))(x, y)
    np.testing.assert_array_equal(gx, [0.5, 0.0, 0.0])
    np.testing.assert_array_equal(gy, [-0.25, 0.0, 0.0])


def test_safe_exp_never_overflows():
    x = jnp.array([0.0, 80.0, 1e4, 1e30], jnp.float32)
    y = safe_exp(x)
    g = jax.vmap(jax.grad(safe_exp))(x)
    assert np.all(np.isfinite(y)) and np.all(np.isfinite(g))
    np.testing.assert_allclose(y[:2], np.exp([0.0, 80.0]), rtol=1e-6)
    np.testing.assert_array_equal(g[2:], 0)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_max_optical_depth_underflows_exp(dtype):
    with jax.enable_x64(dtype == "float64"):
        cap = max_optical_depth(dtype)
        assert float(jnp.exp(-jnp.asarray(cap, dtype))) == 0
        # Normal (non-denormal) transmittances are far below the cap.
        below = -np.log(float(jnp.finfo(dtype).tiny)) - 1
        assert below < cap and float(jnp.exp(-jnp.asarray(below, dtype))) > 0


def test_safe_normalize_values():
    v = jnp.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0], [1e30, 0.0, 1e30], [1e-30, 1e-30, 0.0]])
    u = safe_normalize(v)
    r = 1 / np.sqrt(2)
    np.testing.assert_allclose(u, [[0.6, 0.8, 0], [0, 0, 0], [r, 0, r], [r, r, 0]], rtol=1e-6)


@pytest.mark.slow
def test_safe_normalize_gradient():
    f = lambda v: jnp.sum(safe_normalize(v) * jnp.array([1.0, 2.0, 3.0]))
    g0 = jax.grad(f)(jnp.zeros(3))
    np.testing.assert_array_equal(g0, 0)
    v = jnp.array([1.0, -2.0, 0.5])
    g = jax.grad(f)(v)
    ref = jax.grad(lambda v: jnp.sum(v / jnp.linalg.norm(v) * jnp.array([1.0, 2.0, 3.0])))(v)
    np.testing.assert_allclose(g, ref, rtol=1e-6)
    # Normalisation is scale-invariant, so the gradient is orthogonal to v.
    np.testing.assert_allclose(jnp.dot(g, v), 0, atol=1e-6)


def test_safe_normalize_axis_and_rank():
    v = jnp.arange(24.0).reshape(2, 3, 4)
    u = safe_normalize(v, axis=1)
    np.testing.assert_allclose(jnp.linalg.norm(u, axis=1), 1, rtol=1e-6)


def _h_decimal(t):
    """h(tau) = (1 - e^-tau (1 + tau)) / tau in 60-digit decimal arithmetic."""
    with localcontext() as ctx:
        ctx.prec = 60
        t = Decimal(t)
        if t < Decimal("1e-3"):  # the series, exactly: the closed form cancels
            return float(
                sum((-1) ** k * (k - 1) * t ** (k - 1) / math.factorial(k) for k in range(2, 14))
            )
        return float((1 - (-t).exp() * (1 + t)) / t)


def _k_decimal(t):
    """K(tau) = (tau - 2 + (tau + 2) e^-tau) / tau^2 in 60-digit decimal arithmetic."""
    with localcontext() as ctx:
        ctx.prec = 60
        t = Decimal(t)
        if t < Decimal("1e-3"):
            return float(
                sum(
                    (-1) ** k * t ** (k + 1) / (math.factorial(k) * (k + 2) * (k + 3))
                    for k in range(12)
                )
            )
        return float((t - 2 + (t + 2) * (-t).exp()) / (t * t))


TAUS = [0.0, 1e-30, 1e-12, 1e-6, 1e-3, 0.1, 0.2499, 0.25, 0.2501, 0.5, 0.999, 1.0, 1.001]
TAUS += [2.0, 3.0, 17.0, 40.0, 105.0, 1e6, 1e30]


@pytest.mark.slow
@pytest.mark.parametrize("dtype, rtol", [("float32", 1.5e-6), ("float64", 4e-15)])
def test_depth_factors_match_decimal(dtype, rtol):
    with jax.enable_x64(dtype == "float64"):
        x = jnp.asarray(TAUS, dtype)
        taus = np.asarray(x, np.float64)  # as rounded to dtype
        for fn, ref_fn in [(depth_factor, _h_decimal), (depth_skew_factor, _k_decimal)]:
            ref = np.array([ref_fn(float(t)) for t in taus])
            got = np.asarray(fn(x), np.float64)
            np.testing.assert_allclose(got, ref, rtol=rtol, atol=0, err_msg=fn.__name__)


def value_at(fn, x, dtype):
    return float(jax.jit(fn)(jnp.asarray(x, dtype)))


def grad_at(fn, x, dtype):
    return float(jax.jit(jax.grad(fn))(jnp.asarray(x, dtype)))


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_depth_factors_finite_gradients_at_extremes(dtype):
    with jax.enable_x64(dtype == "float64"):
        x = jnp.asarray([0.0, 1e-30, 0.25, 1.0, 1e30, np.inf], dtype)
        for fn, slope0 in [(depth_factor, 0.5), (depth_skew_factor, 1 / 6)]:
            value = jax.jit(fn)(x)
            grad = jax.jit(jax.vmap(jax.grad(fn)))(x)
            assert np.all(np.isfinite(np.asarray(value))) and np.all(np.isfinite(grad))
            assert float(value[0]) == 0 and float(value[-1]) == 0
            np.testing.assert_allclose(grad[0], slope0, rtol=1e-6)
            # Analytic derivatives from the series / closed form, by central differences.
            tt = 0.7 if dtype == "float64" else 3.0
            eps = 1e-6 if dtype == "float64" else 1e-2
            fd = (value_at(fn, tt + eps, dtype) - value_at(fn, tt - eps, dtype)) / (2 * eps)
            np.testing.assert_allclose(grad_at(fn, tt, dtype), fd, rtol=1e-4)


def test_depth_factor_is_the_conditional_mean():
    # h / alpha = 1/tau - 1/expm1(tau): 1/2 at 0, 1/tau for large tau (float64).
    with jax.enable_x64(True):
        tau = jnp.asarray([1e-8, 0.3, 2.0, 50.0, 1e8])
        alpha = -jnp.expm1(-tau)
        g = np.asarray(depth_factor(tau, alpha) / alpha)
        tt = np.asarray(tau)
        ref = 1 / tt - np.exp(-tt) / -np.expm1(-tt)
        ref[0] = 0.5 - tt[0] / 12
        np.testing.assert_allclose(g, ref, rtol=1e-9)
        assert math.isclose(g[-1] * 1e8, 1.0, rel_tol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("n", [1, 2, 5, 64, 65, 257])
def test_folds_match_numpy(n):
    """fold_reduce (sum, max, min) and weighted_sum against numpy, odd lengths included."""
    rng = np.random.default_rng(n)
    x = rng.normal(size=(3, 4, n))
    w = rng.uniform(size=(3, n))
    v = rng.normal(size=(3, n, 3))
    with jax.enable_x64(True):
        np.testing.assert_allclose(fold_reduce(jnp.asarray(x)), x.sum(-1), rtol=1e-13, atol=1e-13)
        np.testing.assert_array_equal(fold_reduce(jnp.asarray(x), jnp.maximum), x.max(-1))
        np.testing.assert_array_equal(fold_reduce(jnp.asarray(x), jnp.minimum), x.min(-1))
        np.testing.assert_allclose(
            weighted_sum(jnp.asarray(w), jnp.asarray(v)),
            np.einsum("bn,bnc->bc", w, v),
            rtol=1e-13,
            atol=1e-13,
        )


@pytest.mark.slow
def test_fold_sum_is_pairwise_accurate():
    """float32 sums of 4096 positive terms: the fold's error stays at the tree's ~log2(n) eps
    level, where a sequential running sum (numpy's cumsum) drifts ~100x further."""
    rng = np.random.default_rng(0)
    x = rng.uniform(0.5, 1.5, size=(256, 4096)).astype(np.float32)
    exact = x.astype(np.float64).sum(-1)
    fold = np.asarray(fold_reduce(jnp.asarray(x)), np.float64)
    sequential = np.cumsum(x, -1, dtype=np.float32)[:, -1].astype(np.float64)
    err_fold = np.max(np.abs(fold - exact) / exact)
    err_seq = np.max(np.abs(sequential - exact) / exact)
    assert err_fold < 12 * np.finfo(np.float32).eps  # log2(4096) = 12
    assert err_seq > 10 * err_fold
