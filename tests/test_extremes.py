"""Outputs and gradients of the compositing kernel at extreme scales, float32 and float64.

The extremes matrix (sigma 0 .. 1e30 by delta 0 .. 1e10, tiny optical depths, one-hot
weights, 4096 thin intervals, total optical depth 1e4, duplicate fenceposts, faint to opaque
rays, random wide-range media of every batch shape) and its expectations live in
``nerfvol.testing`` (``check_composite``'s ``EXTREMES`` cases, the module users run on their
own kernels); this file runs every case on nerfvol's kernel, each (case, rule, dtype) its own
test, and keeps the checks of nerfvol's own options (depth modes, activations, non-finite
fenceposts). Every case is evaluated by one jitted function that returns the outputs *and*
the gradients of a scalar that touches every output (``nerfvol.testing.evaluate``), so each
(shape, dtype, options) compiles once. XLA on the CPU flushes float32 denormals to zero
(1e-30 * 1e-10 = 0): the expectations allow for that rather than fight it.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol import testing as NT
from nerfvol.composite import composite
from nerfvol.numerics import color_activation, density_activation

DTYPES = NT.DTYPES
precision = NT.precision
assert_all_finite = NT.assert_finite


def evaluate(t, sigma, color, bg, rule="constant", opaque_far=False, depth_when_empty="far"):
    """Outputs plus gradients w.r.t. (t, sigma, color, bg) of a scalar using every output."""
    kernel = NT.as_kernel(composite, depth_when_empty=depth_when_empty)
    return NT.evaluate(kernel, t, sigma, color, bg, rule=rule, opaque_far=opaque_far)


def cases(names):
    """Every (case, rule, dtype) of ``names`` that applies to nerfvol's kernel."""
    return [
        pytest.param(c, r, d, id=f"{c}-{r}-{d}")
        for c in names
        for r in NT.CASES[c].rules
        for d in DTYPES
    ]


# 1.-7., 10. ---------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("case, rule, dtype", cases(["empty", *NT.EXTREMES]))
def test_extremes_matrix(case, rule, dtype):
    report = NT.check_composite(composite, cases=[case], rules=[rule], dtypes=[dtype])
    assert report.findings and report.passed, report


# 8. --------------------------------------------------------------------------------------
@pytest.mark.slow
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


@pytest.mark.slow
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


# 11. -------------------------------------------------------------------------------------
@pytest.mark.slow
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
@pytest.mark.slow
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


@pytest.mark.slow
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
