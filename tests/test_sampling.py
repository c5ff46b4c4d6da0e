"""Samplers: stratified placement and the hierarchical inverse-CDF sampler.

The hierarchical sampler is checked against a numpy reference CDF with a Kolmogorov–Smirnov
statistic, and for each degenerate PDF explicitly.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol.sampling import hierarchical, invert_cdf, place_samples, stratified, weights_to_cdf


def test_stratified_deterministic_midpoints():
    t, s = stratified(None, jnp.array([1.0, 2.0]), jnp.array([3.0, 6.0]), 4)
    np.testing.assert_allclose(t[0], [1.0, 1.5, 2.0, 2.5, 3.0])
    np.testing.assert_allclose(s[1], [2.5, 3.5, 4.5, 5.5])


@pytest.mark.slow
@pytest.mark.parametrize("shape", [(), (7,), (3, 5)])
def test_stratified_jitter_inside_own_interval(shape):
    key = jax.random.PRNGKey(0)
    near = jnp.full(shape, 2.0)
    far = jnp.full(shape, 5.0)
    t, s = stratified(key, near, far, 16)
    assert t.shape == shape + (17,) and s.shape == shape + (16,)
    assert bool(jnp.all((s >= t[..., :-1]) & (s <= t[..., 1:])))
    assert not bool(jnp.allclose(s, 0.5 * (t[..., 1:] + t[..., :-1])))
    # Uniform within its interval: normalised offsets have mean ~1/2 and variance ~1/12.
    _, s_big = stratified(key, jnp.zeros(4000), jnp.ones(4000), 8)
    frac = np.asarray(s_big) * 8 - np.arange(8)
    assert abs(frac.mean() - 0.5) < 0.01 and abs(frac.var() - 1 / 12) < 0.005


def test_stratified_disparity():
    t, _ = stratified(None, jnp.array(1.0), jnp.array(4.0), 3, spacing="disparity")
    np.testing.assert_allclose(1.0 / t, np.linspace(1.0, 0.25, 4), rtol=1e-6)


def test_stratified_far_from_origin_has_no_negative_delta():
    t, _ = stratified(None, jnp.array(1e4, jnp.float32), jnp.array(1e4 + 0.01, jnp.float32), 64)
    assert bool(jnp.all(jnp.diff(t) >= 0))
    assert float(t[0]) == 1e4 and float(t[-1]) == np.float32(1e4 + 0.01)


def test_placement_left_and_errors():
    t = jnp.array([0.0, 1.0, 3.0])
    np.testing.assert_allclose(place_samples(None, t, "left"), [0.0, 1.0])
    with pytest.raises(ValueError, match="allowed"):
        place_samples(None, t, "centre")
    with pytest.raises(ValueError, match="key"):
        place_samples(None, t, "jitter")
    with pytest.raises(ValueError, match="spacing"):
        stratified(None, jnp.array(1.0), jnp.array(2.0), 4, spacing="log")


def _reference_cdf(t, w, x):
    """numpy: CDF of the piecewise-constant PDF with bin masses w on bins t."""
    w = np.asarray(w, np.float64) / np.sum(w)
    c = np.concatenate([[0.0], np.cumsum(w)])
    return np.interp(x, t, c)


@pytest.mark.slow
def test_hierarchical_matches_pdf_ks():
    t = jnp.array([0.0, 0.5, 1.0, 2.0, 2.2, 4.0])
    w = jnp.array([0.1, 0.0, 0.5, 0.3, 0.1])
    n_rays, n = 400, 32
    tb = jnp.broadcast_to(t, (n_rays, 6))
    wb = jnp.broadcast_to(w, (n_rays, 5))
    # The inverse-CDF fenceposts are the draws from the PDF (the samples inside the fine
    # intervals are then placed uniformly within them).
    tf, _ = hierarchical(jax.random.PRNGKey(3), tb, wb, n)
    x = np.sort(np.asarray(tf).ravel())
    ecdf = np.arange(1, x.size + 1) / x.size
    d = np.max(
        np.maximum(
            np.abs(ecdf - _reference_cdf(t, w, x)),
            np.abs(ecdf - 1 / x.size - _reference_cdf(t, w, x)),
        )
    )
    # KS critical value at alpha = 1e-3 is 1.95 / sqrt(N); stratified u is tighter than iid.
    assert d < 1.95 / np.sqrt(x.size), d
    # A wrong PDF (uniform in length) must be rejected by the same test: the test has power.
    wrong = _reference_cdf(t, np.diff(np.asarray(t)), x)
    assert np.max(np.abs(ecdf - wrong)) > 5 * 1.95 / np.sqrt(x.size)


@pytest.mark.slow
def test_hierarchical_outputs_sorted_and_in_bounds():
    key = jax.random.PRNGKey(1)
    t, _ = stratified(None, jnp.full((3, 5), 2.0), jnp.full((3, 5), 6.0), 16)
    w = jax.random.uniform(key, (3, 5, 16)) ** 4
    for merge in (False, True):
        tf, s = hierarchical(key, t, w, 24, merge=merge)
        assert tf.shape == (3, 5, 25 + (17 if merge else 0))
        assert bool(jnp.all(jnp.diff(tf, axis=-1) >= 0))
        assert bool(jnp.all((tf >= 2.0) & (tf <= 6.0)))
        assert bool(jnp.all((s >= tf[..., :-1]) & (s <= tf[..., 1:])))


def test_hierarchical_all_zero_weights_uniform_fallback():
    t = jnp.array([1.0, 2.0, 4.0, 5.0])
    tf, s = hierarchical(None, t, jnp.zeros(3), 8)
    assert bool(jnp.all(jnp.isfinite(tf))) and bool(jnp.all(jnp.isfinite(s)))
    np.testing.assert_allclose(tf, np.linspace(1.0, 5.0, 9), atol=1e-5)  # uniform in length


def test_hierarchical_zero_length_ray():
    tf, s = hierarchical(jax.random.PRNGKey(0), jnp.full(5, 3.0), jnp.zeros(4), 6)
    np.testing.assert_array_equal(tf, 3.0)
    np.testing.assert_array_equal(s, 3.0)


def test_hierarchical_one_hot_puts_every_sample_in_that_bin():
    t = jnp.linspace(0.0, 1.0, 11)
    w = jnp.zeros(10).at[6].set(1.0)
    tf, s = hierarchical(jax.random.PRNGKey(2), t, w, 32)
    assert bool(jnp.all((tf >= 0.6 - 1e-6) & (tf <= 0.7 + 1e-6)))
    assert bool(jnp.all((s >= 0.6 - 1e-6) & (s <= 0.7 + 1e-6)))


@pytest.mark.slow
def test_zero_width_bins_never_chosen():
    t = jnp.array([0.0, 1.0, 1.0, 1.0, 2.0])  # bins 1 and 2 have zero width, positive weight
    w = jnp.array([0.2, 0.5, 0.5, 0.2])
    cdf = weights_to_cdf(t, w)
    np.testing.assert_allclose(cdf, [0.0, 0.5, 0.5, 0.5, 1.0])
    u = jnp.linspace(0.0, 1.0, 1001)
    x = np.asarray(invert_cdf(u, t, cdf))
    # The mass of the zero-width bins went nowhere: half the samples on each real bin.
    assert abs(np.mean(x < 1.0) - 0.5) < 0.002
    np.testing.assert_allclose(x[:500], np.asarray(u[:500]) * 2.0, atol=1e-6)
    np.testing.assert_allclose(x[501:], 1.0 + (np.asarray(u[501:]) - 0.5) * 2.0, atol=1e-6)
    assert np.all(np.diff(x) >= 0)


@pytest.mark.slow
def test_trailing_zero_bins_never_chosen():
    t = jnp.linspace(0.0, 1.0, 6)
    w = jnp.array([0.3, 0.7, 0.0, 0.0, 0.0])
    tf, _ = hierarchical(
        jax.random.PRNGKey(5), jnp.broadcast_to(t, (100, 6)), jnp.broadcast_to(w, (100, 5)), 16
    )
    assert float(jnp.max(tf)) <= 0.4 + 1e-6


def test_no_gradient_through_sample_positions():
    t = jnp.linspace(0.0, 1.0, 9)

    def f(w, near):
        tf, s = hierarchical(jax.random.PRNGKey(0), t, w, 8)
        t2, s2 = stratified(None, near, near + 1.0, 4)
        return jnp.sum(tf) + jnp.sum(s) + jnp.sum(s2) + jnp.sum(t2)

    gw, gn = jax.grad(f, argnums=(0, 1))(jnp.ones(8), jnp.array(0.5))
    np.testing.assert_array_equal(gw, 0.0)
    assert float(gn) == 0.0


def test_hierarchical_shape_error_names_shapes():
    with pytest.raises(ValueError, match=r"\(3, 8\)"):
        hierarchical(None, jnp.zeros((3, 9)), jnp.zeros((3, 7)), 4)


def _numpy_inverse_cdf(t, w, u):
    """float64 numpy reference: positions with CDF value u of the PDF with bin masses w."""
    t = np.asarray(t, np.float64)
    c = np.concatenate([[0.0], np.cumsum(np.asarray(w, np.float64))])
    c /= c[-1]
    return np.interp(np.asarray(u, np.float64), c, t)


@pytest.mark.slow
def test_hierarchical_jit_vmap():
    """jit(vmap(hierarchical)) over rays == a Python loop over rays, each ray on its own."""
    n_rays, n_c, n = 5, 8, 12
    kt, kw = jax.random.split(jax.random.PRNGKey(11))
    # Every ray has its own fenceposts and its own (very different) weights, so a vmap that
    # mixed rays, or broadcast one ray's values to all, would be caught.
    near = 1.0 + jnp.arange(n_rays, dtype=jnp.float32)
    t, _ = stratified(kt, near, near + 2.0, n_c)
    w = jax.random.uniform(kw, (n_rays, n_c)) ** 6
    keys = jax.random.split(jax.random.PRNGKey(0), n_rays)

    batched = jax.jit(jax.vmap(lambda k, tt, ww: hierarchical(k, tt, ww, n, merge=True)))
    tf, s = batched(keys, t, w)
    assert tf.shape == (n_rays, n_c + n + 2) and s.shape == (n_rays, n_c + n + 1)
    for i in range(n_rays):
        tf_i, s_i = hierarchical(keys[i], t[i], w[i], n, merge=True)
        np.testing.assert_allclose(tf[i], tf_i, rtol=1e-6)
        np.testing.assert_allclose(s[i], s_i, rtol=1e-6)
    assert len({round(float(x), 4) for x in tf[:, 3]}) == n_rays  # rays really differ

    # Deterministic fine fenceposts under jit(vmap): the inverse CDF of evenly spaced u,
    # against a float64 numpy inverse CDF ray by ray (a reference that shares no code).
    tf0, _ = jax.jit(jax.vmap(lambda tt, ww: hierarchical(None, tt, ww, n)))(t, w)
    u = np.linspace(0.0, 1.0, n + 1)
    for i in range(n_rays):
        ref = _numpy_inverse_cdf(t[i], w[i], u)
        np.testing.assert_allclose(tf0[i], ref, rtol=2e-5, atol=2e-5)


def test_hierarchical_infinite_weights_share_the_mass():
    t = jnp.linspace(0.0, 4.0, 5)
    w = jnp.array([1.0, jnp.inf, 5.0, jnp.inf])
    tf, s = hierarchical(None, t, w, 64)
    x = np.asarray(tf)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(np.asarray(s)))
    # All mass on bins 1 and 3, half each; none on the finite bins 0 and 2.
    assert np.all(((x >= 1.0) & (x <= 2.0)) | ((x >= 3.0) & (x <= 4.0)))
    assert abs(np.mean(x <= 2.0) - 0.5) <= 1.0 / 64
    np.testing.assert_allclose(weights_to_cdf(t, w), [0.0, 0.0, 0.5, 0.5, 1.0])
    # -inf and NaN count as 0; an inf on a zero-width bin is never chosen.
    t2 = jnp.array([0.0, 1.0, 1.0, 2.0])
    cdf = weights_to_cdf(t2, jnp.array([jnp.nan, jnp.inf, -jnp.inf]))
    np.testing.assert_allclose(cdf, [0.0, 0.5, 0.5, 1.0])  # no weight left: uniform in length


def test_hierarchical_huge_finite_weights_do_not_overflow():
    t = jnp.linspace(0.0, 3.0, 4)
    big = float(jnp.finfo(jnp.float32).max)
    cdf = weights_to_cdf(t, jnp.array([big, big, big]))  # the sum alone would be inf
    np.testing.assert_allclose(cdf, [0.0, 1 / 3, 2 / 3, 1.0], rtol=1e-6)
    tf, _ = hierarchical(jax.random.PRNGKey(0), t, jnp.array([big, 0.0, big]), 16)
    assert bool(jnp.all(jnp.isfinite(tf)))


def test_stratified_disparity_rejects_nonpositive_near_eagerly():
    with pytest.raises(ValueError, match=r"near > 0.*near = 0\.0"):
        stratified(None, jnp.array([1.0, 0.0]), jnp.array([4.0, 4.0]), 8, spacing="disparity")
    with pytest.raises(ValueError, match="far = -1.0"):
        stratified(None, jnp.array(1.0), jnp.array(-1.0), 8, spacing="disparity")
    # Depth spacing is defined for near = 0.
    t, _ = stratified(None, jnp.array(0.0), jnp.array(4.0), 4)
    np.testing.assert_allclose(t, [0.0, 1.0, 2.0, 3.0, 4.0])


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_stratified_disparity_near_zero_under_jit_is_finite_and_documented(dtype):
    from nerfvol.sampling import DISPARITY_NEAR_FRACTION

    with jax.enable_x64(dtype == jnp.float64):
        near = jnp.array([0.0, 1.0, -2.0, 0.0], dtype)
        far = jnp.array([4.0, 4.0, 4.0, 0.0], dtype)
        n = 8
        f = jax.jit(lambda a, b: stratified(None, a, b, n, spacing="disparity"))
        t, s = f(near, far)
        assert t.dtype == dtype
        assert bool(jnp.all(jnp.isfinite(t))) and bool(jnp.all(jnp.isfinite(s)))
        assert bool(jnp.all(jnp.diff(t, axis=-1) >= 0))
        np.testing.assert_array_equal(t[:, 0], near)  # first fencepost pinned at near
        np.testing.assert_array_equal(t[:, -1], far)
        # near <= 0: the grid is uniform in 1/t from DISPARITY_NEAR_FRACTION * far to far.
        lo = DISPARITY_NEAR_FRACTION * 4.0
        ref = 1.0 / np.linspace(1.0 / lo, 1.0 / 4.0, n + 1)
        for row in (0, 2):
            np.testing.assert_allclose(t[row, 1:], ref[1:], rtol=1e-5)
        # A positive near is untouched by the rule: same as the eager call.
        np.testing.assert_allclose(
            t[1], stratified(None, near[1], far[1], n, spacing="disparity")[0]
        )
        # far <= 0 cannot be spaced in disparity: depth spacing (here a zero-length ray).
        np.testing.assert_array_equal(t[3], 0.0)


@pytest.mark.slow
def test_cdf_ends_exactly_at_one_for_awkward_totals():
    # Totals whose reciprocal is inexact: c / total can round to 1 - ulp.
    key = jax.random.PRNGKey(7)
    w = jax.random.uniform(key, (2000, 16)) ** 3
    w = w.at[:, 12:].set(0.0)
    t = jnp.broadcast_to(jnp.linspace(2.0, 5.0, 17), (2000, 17))
    cdf = weights_to_cdf(t, w)
    assert bool(jnp.all(cdf[:, 12:] == 1.0))
    tf, s = hierarchical(key, t, w, 16)
    assert bool(jnp.all(jnp.isfinite(tf))) and bool(jnp.all(tf <= t[:, 12:13] + 1e-6))
