"""Tests of the safe numerical helpers in nerfvol.numerics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol.numerics import (
    cumsum,
    exclusive_cumsum,
    max_optical_depth,
    safe_div,
    safe_exp,
    safe_normalize,
)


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


@pytest.mark.parametrize("method", ["xla", "pairwise"])
def test_cumsum_accuracy_float32(method):
    x = jnp.asarray(10.0 ** np.random.default_rng(0).uniform(-6, 2, (8, 4096)), jnp.float32)
    ref = np.cumsum(np.asarray(x, np.float64), axis=-1)
    np.testing.assert_allclose(cumsum(x, method=method), ref, rtol=1e-6)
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
