"""Outputs and gradients of the compositing kernel at extreme scales, float32 and float64.

Every case is evaluated by one jitted function that returns the outputs *and* the gradients
of a scalar that touches every output, so each (shape, dtype, options) compiles once.
XLA on the CPU flushes float32 denormals to zero (1e-30 * 1e-10 = 0): the expectations
below allow for that rather than fight it.
"""

import contextlib
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol.composite import composite
from nerfvol.numerics import color_activation, density_activation

DTYPES = ["float32", "float64"]


@contextlib.contextmanager
def precision(dtype):
    with jax.enable_x64(dtype == "float64"):
        yield jnp.dtype(dtype)


def _loss(t, sigma, color, bg, rule, opaque_far, depth_when_empty):
    out = composite(
        t,
        sigma,
        color,
        rule=rule,
        background=bg,
        opaque_far=opaque_far,
        depth_when_empty=depth_when_empty,
    )
    n = out.weights.shape[-1]
    ramp = jnp.broadcast_to(jnp.linspace(0.0, 1.0, n, dtype=out.weights.dtype), out.weights.shape)
    scalar = (
        jnp.sum(out.color)
        + jnp.sum(out.depth)
        + jnp.sum(out.opacity)
        + jnp.sum(out.weights * ramp)
        + jnp.sum(out.transmittance)
    )
    return scalar, out


@jax.jit(static_argnames=("rule", "opaque_far", "depth_when_empty"))
def evaluate(t, sigma, color, bg, rule="constant", opaque_far=False, depth_when_empty="far"):
    """Outputs plus gradients w.r.t. (t, sigma, color, bg) of a scalar using every output."""
    grad_fn = jax.value_and_grad(_loss, argnums=(0, 1, 2, 3), has_aux=True)
    (_, out), grads = grad_fn(t, sigma, color, bg, rule, opaque_far, depth_when_empty)
    return out, grads


def assert_all_finite(out, grads):
    for name, a in zip(out._fields, out, strict=True):
        assert np.all(np.isfinite(np.asarray(a))), f"output {name} not finite: {a}"
    for name, g in zip(("t", "sigma", "color", "background"), grads, strict=True):
        assert np.all(np.isfinite(np.asarray(g))), f"gradient w.r.t. {name} not finite: {g}"


def assert_conservation(out, tol=1e-6):
    w = np.asarray(out.weights, np.float64)
    assert np.all(w >= 0) and np.all(w <= 1), w
    total = w.sum(-1) + np.asarray(out.transmittance, np.float64)
    np.testing.assert_allclose(total, 1.0, atol=tol)


def assert_non_increasing(ft):
    """T(near, t_i) is non-increasing up to the rounding of the tree-shaped optical depth sum.

    Prefix sums from a tree are not exactly monotone: S_{i+1} can round ~log2(n) ulp below
    S_i, so T may rise by a relative ~log2(n) eps S.  Enforcing exact monotonicity
    (cummax) would cost an extra scan forward and backward for a cosmetic property.
    """
    eps = 1e-7 if ft.dtype == np.float32 else 1e-15
    ft = np.asarray(ft, np.float64)
    depth = -np.log(np.maximum(ft[..., :-1], 1e-300))
    slack = 20 * eps * np.maximum(1.0, depth) * ft[..., :-1]
    assert np.all(np.diff(ft, axis=-1) <= slack)


# 1. --------------------------------------------------------------------------------------
@pytest.mark.parametrize("rule", ["constant", "linear"])
@pytest.mark.parametrize("dtype", DTYPES)
def test_zero_density_shows_background_exactly(dtype, rule):
    with precision(dtype) as dt:
        n = 16
        m = n if rule == "constant" else n + 1
        t = jnp.linspace(0.5, 3.0, n + 1, dtype=dt)
        color = jax.random.uniform(jax.random.key(0), (m, 3), dt)
        bg = jnp.array([0.1, 0.7, 0.3], dt)
        out, grads = evaluate(t, jnp.zeros((m,), dt), color, bg, rule=rule)
        np.testing.assert_array_equal(out.color, bg)
        np.testing.assert_array_equal(out.weights, 0)
        np.testing.assert_array_equal(out.transmittance, 1)
        assert_all_finite(out, grads)


# 2. --------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 64])
@pytest.mark.parametrize("dtype", DTYPES)
def test_tiny_optical_depth_alpha_is_sigma_delta(dtype, n):
    with precision(dtype) as dt:
        # Integer fenceposts: delta = 1 exactly, so sigma delta = 1e-9 exactly.
        t = jnp.arange(n + 1, dtype=dt)
        out, grads = evaluate(t, jnp.full((n,), 1e-9, dt), jnp.ones((n, 3), dt), jnp.zeros(3, dt))
        np.testing.assert_allclose(out.weights, 1e-9, rtol=1e-6)
        np.testing.assert_allclose(out.opacity, n * 1e-9, rtol=1e-6)
        assert_all_finite(out, grads)


# 3. --------------------------------------------------------------------------------------
SIGMAS = [0.0, 1e-30, 1e-10, 1.0, 1e10, 1e30]
DELTAS = [0.0, 1e-10, 1.0, 1e10]


@pytest.mark.parametrize("rule", ["constant", "linear"])
@pytest.mark.parametrize("dtype", DTYPES)
def test_sweep_sigma_by_delta(dtype, rule):
    """All 24 (sigma, delta) pairs as one batch of uniform rays with n = 4."""
    n = 4
    m = n if rule == "constant" else n + 1
    with precision(dtype) as dt:
        pairs = list(itertools.product(SIGMAS, DELTAS))
        t = jnp.asarray([1.0 + d * np.arange(n + 1) for _, d in pairs], dt)
        sigma = jnp.asarray([[s] * m for s, _ in pairs], dt)
        color = jnp.full((len(pairs), m, 3), 0.5, dt)
        out, grads = evaluate(t, sigma, color, jnp.zeros(3, dt), rule=rule)
        assert_all_finite(out, grads)
        assert_conservation(out)
        # Closed form for the uniform medium, from the fenceposts as rounded to dtype (in
        # float32 1 + 1e-10 == 1, so those intervals are empty), flushing denormals as XLA.
        delta = np.diff(np.asarray(t, np.float64), axis=-1)
        tau = np.asarray(sigma, np.float64)[:, :n] * delta  # uniform: sigma_i = sigma_{i+1}
        tau[tau < jnp.finfo(dt).tiny] = 0
        np.testing.assert_allclose(out.transmittance, np.exp(-tau.sum(-1)), rtol=1e-5, atol=1e-30)


# 4. --------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", DTYPES)
def test_one_dense_interval_is_one_hot(dtype):
    with precision(dtype) as dt:
        n = 8
        for k in (0, 3, 7):
            t = jnp.linspace(0.0, 2.0, n + 1, dtype=dt)
            sigma = jnp.zeros((n,), dt).at[k].set(1e10)
            out, grads = evaluate(t, sigma, jnp.ones((n, 3), dt), jnp.zeros(3, dt))
            np.testing.assert_allclose(out.weights, np.eye(n)[k], atol=1e-5)
            assert_all_finite(out, grads)


# 5. --------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", DTYPES)
def test_many_thin_intervals_do_not_drift(dtype):
    """4096 intervals with sigma delta = 1e-3: T_final = exp(-4.096) to 1e-5 relative.

    A sequential float32 running sum of 4096 terms drifts by up to ~n eps; the tree-shaped
    sum in nerfvol.numerics.cumsum keeps the error O(log n eps).
    """
    n = 4096
    with precision(dtype) as dt:
        # (a) exact deltas (integer fenceposts), (b) float32-rounded fenceposts of 1e-3.
        t = jnp.stack([jnp.arange(n + 1, dtype=dt), jnp.linspace(0.0, 4.096, n + 1, dtype=dt)])
        sigma = jnp.stack([jnp.full((n,), 1e-3, dt), jnp.ones((n,), dt)])
        out, grads = evaluate(t, sigma, jnp.ones((2, n, 3), dt), jnp.zeros(3, dt))
        np.testing.assert_allclose(out.transmittance, np.exp(-4.096), rtol=1e-5)
        np.testing.assert_allclose(out.opacity, -np.expm1(-4.096), rtol=1e-5)
        assert_conservation(out, tol=1e-5 if dtype == "float32" else 1e-12)
        assert_all_finite(out, grads)


# 6. --------------------------------------------------------------------------------------
@pytest.mark.parametrize("rule", ["constant", "linear"])
@pytest.mark.parametrize("dtype", DTYPES)
def test_total_optical_depth_1e4_is_opaque(dtype, rule):
    n = 64
    m = n if rule == "constant" else n + 1
    with precision(dtype) as dt:
        t = jnp.stack([jnp.linspace(0.0, 1.0, n + 1, dtype=dt)] * 2)
        # (a) spread evenly, (b) all in one interval.
        sigma = jnp.stack([jnp.full((m,), 1e4, dt), jnp.zeros((m,), dt).at[5].set(1e4 * n)])
        out, grads = evaluate(t, sigma, jnp.ones((2, m, 3), dt), jnp.ones(3, dt), rule=rule)
        np.testing.assert_array_equal(out.transmittance, 0)
        np.testing.assert_allclose(out.opacity, 1, rtol=1e-6)
        assert_all_finite(out, grads)


# 7. --------------------------------------------------------------------------------------
@pytest.mark.parametrize("big", [1e10, 1e30])
@pytest.mark.parametrize("dtype", DTYPES)
def test_duplicate_fenceposts_with_large_sigma(dtype, big):
    with precision(dtype) as dt:
        t = jnp.array([0.0, 1.0, 1.0, 1.0, 2.0], dt)
        sigma = jnp.array([0.5, big, big, 0.5], dt)
        out, grads = evaluate(t, sigma, jnp.ones((4, 3), dt), jnp.zeros(3, dt))
        np.testing.assert_array_equal(out.weights[1:3], 0)
        np.testing.assert_allclose(out.opacity, 1 - np.exp(-1.0), rtol=1e-6)
        assert_all_finite(out, grads)
        # The derivative w.r.t. the sigma of an empty interval is exactly 0.
        np.testing.assert_array_equal(grads[1][1:3], 0)


# 8. --------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode, expected", [("far", 3.0), ("zero", 0.0), ("normalized", 3.0)])
@pytest.mark.parametrize("dtype", DTYPES)
def test_empty_ray_depth(dtype, mode, expected):
    with precision(dtype) as dt:
        t = jnp.linspace(0.5, 3.0, 9, dtype=dt)
        out, grads = evaluate(
            t, jnp.zeros((8,), dt), jnp.ones((8, 3), dt), jnp.zeros(3, dt), depth_when_empty=mode
        )
        np.testing.assert_array_equal(out.opacity, 0)
        np.testing.assert_allclose(out.depth, expected, rtol=1e-7)
        assert_all_finite(out, grads)


# 9. --------------------------------------------------------------------------------------
RAW = [-1e30, -1e10, -1.0, 0.0, 1.0, 1e10, 1e30]


@pytest.mark.parametrize("dtype", DTYPES)
def test_activations_extreme_inputs(dtype):
    with precision(dtype) as dt:
        raw = jnp.asarray(RAW, dt)
        sigma = density_activation(raw)
        c = color_activation(raw)
        d_sigma = jax.vmap(jax.grad(density_activation))(raw)
        d_c = jax.vmap(jax.grad(color_activation))(raw)
        for a in (sigma, c, d_sigma, d_c):
            assert a.dtype == dt
            assert np.all(np.isfinite(np.asarray(a)))
        assert np.all(np.asarray(sigma) >= 0)
        assert np.all((np.asarray(c) >= 0) & (np.asarray(c) <= 1))
        np.testing.assert_allclose(sigma[-1], 1e30, rtol=1e-6)
        np.testing.assert_allclose(d_sigma[np.array([0, -1])], [0, 1])
        np.testing.assert_allclose(d_c[np.array([0, -1])], [0, 0])
        np.testing.assert_allclose(sigma[3], np.log1p(np.exp(-1.0)), rtol=1e-6)
        # An activated field composites with finite gradients w.r.t. the raw outputs.
        n = len(RAW)

        def loss(raw_s, raw_c):
            t = jnp.linspace(0.0, 1.0, n + 1, dtype=dt)
            c3 = jnp.broadcast_to(color_activation(raw_c)[:, None], (n, 3))
            return composite(t, density_activation(raw_s), c3).color.sum()

        g = jax.jit(jax.grad(loss, argnums=(0, 1)))(raw, raw[::-1])
        assert all(np.all(np.isfinite(np.asarray(x))) for x in g)


# 10. -------------------------------------------------------------------------------------
# Every (n, batch) pair except (4096, (7,)): that one adds a slow compile and nothing that
# (4096, ()) and (4096, (3, 5)) do not already cover.
SHAPE_CASES = [
    (n, b) for n in (1, 2, 64, 4096) for b in ((), (7,), (3, 5)) if (n, b) != (4096, (7,))
]


@pytest.mark.parametrize("n, batch", SHAPE_CASES)
@pytest.mark.parametrize("rule", ["constant", "linear"])
def test_shapes_rules_random_wide_inputs(rule, n, batch):
    """Wide-range random media (zeros, duplicate fenceposts, sigma in 1e-6..1e6)."""
    dtype = "float64" if n == 64 else "float32"  # one float64 size keeps the suite fast
    m = n if rule == "constant" else n + 1
    rng = np.random.default_rng(n + len(batch))
    with precision(dtype) as dt:
        gaps = rng.uniform(0, 2.0 / n, batch + (n,)) * (rng.uniform(size=batch + (n,)) > 0.1)
        t = np.concatenate([np.full(batch + (1,), 0.5), 0.5 + np.cumsum(gaps, -1)], -1)
        sigma = 10.0 ** rng.uniform(-6, 6, batch + (m,)) * (rng.uniform(size=batch + (m,)) > 0.2)
        color = rng.uniform(size=batch + (m, 3))
        bg = rng.uniform(size=batch + (3,))
        args = [jnp.asarray(a, dt) for a in (t, sigma, color, bg)]
        out, grads = evaluate(*args, rule=rule)
        assert out.color.shape == batch + (3,)
        assert out.weights.shape == batch + (n,)
        assert out.depth.shape == out.opacity.shape == out.transmittance.shape == batch
        assert_all_finite(out, grads)
        assert_conservation(out, tol=1e-5)
        assert_non_increasing(out.fencepost_transmittance)


# 11. -------------------------------------------------------------------------------------
@pytest.mark.parametrize("rule", ["constant", "linear"])
@pytest.mark.parametrize("dtype", DTYPES)
def test_normalized_depth_gradient_at_tiny_density(dtype, rule):
    """sigma = 1e-20: opacity ~1e-20, whose square underflows float32; the gradient of the
    normalized depth (~(m_i - depth) / opacity * d w_i) is finite and equals float64's."""
    n = 6
    m = n if rule == "constant" else n + 1
    t = np.linspace(0.5, 3.0, n + 1)
    sigma = 1e-20 * np.linspace(1.0, 2.0, m)

    def grads(dt):
        with precision(dt) as d:
            args = (jnp.asarray(t, d), jnp.asarray(sigma, d), jnp.ones((m, 3), d), jnp.zeros(3, d))
            out, g = evaluate(*args, rule=rule, depth_when_empty="normalized")
            assert_all_finite(out, g)
            return out, [np.asarray(x, np.float64) for x in g]

    out32, g32 = grads(dtype)
    out64, g64 = grads("float64")
    # Linear rule in float32: end densities below sqrt(finfo.tiny) weigh equally (documented),
    # which drops the in-interval skew term: a ~0.2% depth change here.
    rtol = 1e-5 if rule == "constant" or dtype == "float64" else 5e-3
    np.testing.assert_allclose(out32.depth, out64.depth, rtol=rtol)
    assert 0.5 < float(out32.depth) < 3.0
    for a, b in zip(g32, g64, strict=True):
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=max(1e-6, rtol) * np.max(np.abs(b)))
    assert np.max(np.abs(g32[1])) > 1e18  # the 1/opacity scaling is real, not clipped


# 12. -------------------------------------------------------------------------------------
@pytest.mark.parametrize("far", [np.inf, np.nan])
@pytest.mark.parametrize("rule", ["constant", "linear"])
@pytest.mark.parametrize("dtype", DTYPES)
def test_non_finite_far_plane(dtype, rule, far):
    """Eagerly a clear error; under jit clamped to finfo.max: finite, documented values."""
    with precision(dtype) as dt:
        t = jnp.asarray([0.0, 1.0, 2.0, far], dt)
        m = 3 if rule == "constant" else 4
        color = jnp.asarray([[0.1, 0.2, 0.3]] * (m - 1) + [[0.9, 0.5, 0.25]], dt)
        with pytest.raises(ValueError, match=r"t must be finite .*t\[3\] = (inf|nan)"):
            composite(t, jnp.ones((m,), dt), color, rule=rule)
        bg = jnp.asarray([0.0, 1.0, 0.0], dt)
        # Under jit: the far plane moves to the last finite fencepost (t = [0, 1, 2, 2]), the
        # interval reaching "infinity" is empty, values and gradients are finite.
        same = jnp.asarray([0.0, 1.0, 2.0, 2.0], dt)
        for sigma in (jnp.asarray([0.0, 1.5, 2.0, 2.0][:m], dt), jnp.zeros((m,), dt)):
            for mode in ("far", "zero", "normalized"):
                out, grads = evaluate(t, sigma, color, bg, rule=rule, depth_when_empty=mode)
                assert_all_finite(out, grads)
                ref, _ = evaluate(same, sigma, color, bg, rule=rule, depth_when_empty=mode)
                for a, b in zip(out, ref, strict=True):
                    np.testing.assert_array_equal(a, b)
        np.testing.assert_allclose(out.color, bg)  # the empty ray shows the background


@pytest.mark.parametrize("rule", ["constant", "linear"])
@pytest.mark.parametrize("dtype", DTYPES)
def test_finite_fenceposts_whose_sum_overflows(dtype, rule):
    """Under jit the all-finite check is one sum over t.  An empty ray with fenceposts near
    finfo.max overflows that sum and sends the batch down the repair, which must leave
    finite fenceposts unchanged: the jitted result equals the eager one (checked on the
    host, no repair compiled), the far ray's depth is its own far plane."""
    with precision(dtype) as dt:
        big = float(jnp.finfo(dt).max) / 4
        t = jnp.asarray([[0.0, 1.0, 2.0, 3.0], [big, 1.5 * big, 2 * big, 3 * big]], dt)
        assert not np.isfinite(float(jnp.sum(t)))
        m = 3 if rule == "constant" else 4
        sigma = jnp.asarray([[0.5, 1.0, 2.0, 1.0][:m], [0.0] * m], dt)
        color = jnp.broadcast_to(jnp.asarray([0.9, 0.5, 0.25], dt), (2, m, 3))
        bg = jnp.asarray([0.0, 1.0, 0.0], dt)
        out, grads = evaluate(t, sigma, color, bg, rule=rule)
        # The near ray's gradients are finite; the far ray's d depth / d sigma ~ t delta ~
        # big^2 genuinely overflows.
        assert_all_finite(out, [g[0] for g in grads[:3]] + [grads[3]])
        ref = composite(t, sigma, color, rule=rule, background=bg)
        assert 0.5 < float(ref.opacity[0]) < 1.0 and float(ref.opacity[1]) == 0.0
        assert float(ref.depth[1]) == float(t[1, -1])
        for a, b in zip(out, ref, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-6 if dtype == "float32" else 1e-12)
