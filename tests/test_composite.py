"""Tests of nerfvol.composite against closed forms and a float64 brute-force reference.

The closed forms of the medium (homogeneous, piecewise-constant / -linear, empty, opaque far
plane, the float64 loop) run through ``nerfvol.testing.check_composite``, the check users run
on their own kernels; the depth's closed forms, the options, errors and transformations are
nerfvol's own and stay here."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

from nerfvol import testing as NT
from nerfvol.composite import Composited
from nerfvol.composite import composite as composite_eager

# Eager calls dispatch the kernel op by op (slow); tests that do not test eager validation
# use the jitted kernel.
composite = jax.jit(
    composite_eager, static_argnames=("rule", "opaque_far", "depth_when_empty", "validate")
)


def random_inputs(key, batch, n, channels=3, rule="constant", dtype=jnp.float32):
    k1, k2, k3 = jax.random.split(key, 3)
    m = n if rule == "constant" else n + 1
    gaps = jax.random.uniform(k1, batch + (n,), dtype, 0.05, 0.5)
    t = jnp.concatenate([jnp.full(batch + (1,), 0.5, dtype), 0.5 + jnp.cumsum(gaps, -1)], -1)
    sigma = jax.random.uniform(k2, batch + (m,), dtype, 0.0, 3.0)
    color = jax.random.uniform(k3, batch + (m, channels), dtype)
    return t, sigma, color


# --- exactness -------------------------------------------------------------------------


CLOSED_FORMS = ("homogeneous", "piecewise", "opaque_far", "brute_force")


@pytest.mark.parametrize(
    "case, rule, dtype",
    [
        pytest.param(c, r, d, id=f"{c}-{r}-{d}")
        for c in CLOSED_FORMS
        for r in NT.CASES[c].rules
        for d in NT.DTYPES
    ],
)
@pytest.mark.slow
def test_closed_forms(case, rule, dtype):
    """nerfvol.testing's closed forms: a homogeneous medium (n = 1, 2, 7, 64), jumps on
    fenceposts (constant rule) and sigma = a + b t (linear rule, n = 1, 3, 50) exact, an
    opaque far plane, random media against a float64 loop; outputs and gradients."""
    report = NT.check_composite(composite_eager, cases=[case], rules=[rule], dtypes=[dtype])
    assert report.findings and report.passed, report


@pytest.mark.parametrize("n", [1, 3])
def test_constant_rule_is_not_exact_for_linear_sigma(n):
    """The linear rule is exact for sigma = a + b t (the "piecewise" closed form); the
    constant rule with the same samples (left ends) is not."""
    a, b = 0.3, 1.7
    u = np.sort(np.random.default_rng(n).uniform(0.5, 2.5, n - 1)) if n > 1 else np.zeros(0)
    t = np.concatenate([[0.5], u, [2.5]])
    integral = a * (2.5 - 0.5) + b * (2.5**2 - 0.5**2) / 2
    const = composite(
        jnp.asarray(t, jnp.float32),
        jnp.asarray((a + b * t)[:-1], jnp.float32),
        jnp.ones((n, 3)),
    )
    assert abs(float(const.opacity) - (1 - np.exp(-integral))) > 1e-3


def conditional_mean_offset(tau):
    """g(tau) = 1/tau - 1/expm1(tau) in float64 numpy (the closed form, no series)."""
    tau = np.asarray(tau, np.float64)
    return 1 / tau - np.exp(-tau) / -np.expm1(-tau)  # 1 / expm1(tau) without overflow


def brute_force_depth(t, sigma, rule, substeps=20000):
    """Float64 ``sum_i T_i mu_i`` (depth mode "zero") and opacity on a fine sub-grid.

    Each interval is cut into ``substeps`` equal pieces; a piece gets the density at its
    midpoint (exact optical depth for constant and for linear sigma), and its mass sits at
    the piece's exact constant-density mean.  Independent of the kernel's closed forms up
    to O(piece^2) (~1e-10 here).
    """
    t, sigma = np.asarray(t, np.float64), np.asarray(sigma, np.float64)
    depth, trans = 0.0, 1.0
    for i in range(len(t) - 1):
        h = (t[i + 1] - t[i]) / substeps
        x = (np.arange(substeps) + 0.5) / substeps
        if rule == "constant":
            sig = np.full(substeps, sigma[i])
        else:
            sig = sigma[i] + (sigma[i + 1] - sigma[i]) * x
        tau = sig * h
        before = np.concatenate([[0.0], np.cumsum(tau)[:-1]])
        w = trans * np.exp(-before) * -np.expm1(-tau)
        small = tau < 1e-4
        g = np.where(small, 0.5 - tau / 12, conditional_mean_offset(np.where(small, 1, tau)))
        depth += np.sum(w * (t[i] + h * (np.arange(substeps) + g)))
        trans *= np.exp(-np.sum(tau))
    return depth, 1 - trans


def test_slab_depth_is_exact_in_float64():
    # A sigma = 50 slab filling [1, 2] exactly: depth 1 + g(50) = 1.02, not the midpoint.
    with jax.enable_x64(True):
        t = jnp.array([0.0, 1.0, 2.0, 3.0])
        sigma = jnp.array([0.0, 50.0, 0.0])
        alpha = -np.expm1(-50.0)
        mean = 1 + conditional_mean_offset(50.0)
        assert abs(mean - 1.02) < 1e-15  # 1/50 - 1/expm1(50) = 0.02 - 2e-22
        for mode, expected in [
            ("normalized", mean),
            ("zero", alpha * mean),
            ("far", alpha * mean + (1 - alpha) * 3.0),
        ]:
            out = composite(t, sigma, jnp.ones((3, 3)), depth_when_empty=mode)
            assert out.depth.dtype == jnp.float64
            np.testing.assert_allclose(float(out.depth), expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("rule", ["constant", "linear"])
def test_depth_of_one_hot_weights_is_the_interval_mean(rule):
    t = jnp.array([1.0, 1.5, 2.5, 4.0, 4.25])
    for k in range(4):
        if rule == "constant":
            sigma = jnp.zeros(4).at[k].set(1e4)
        else:  # a spike at the far end of interval k: the ray terminates inside k
            sigma = jnp.zeros(5).at[k + 1].set(1e6)
        m = 4 if rule == "constant" else 5
        out = composite(t, sigma, jnp.ones((m, 3)), rule=rule, depth_when_empty="zero")
        np.testing.assert_allclose(out.weights, np.eye(4)[k], atol=1e-6)
        delta = float(t[k + 1] - t[k])
        if rule == "constant":  # t_k + delta g(sigma delta) = t_k + 1/sigma, exactly
            expected = float(t[k]) + delta * conditional_mean_offset(1e4 * delta)
            np.testing.assert_allclose(out.depth, expected, rtol=1e-6)
        else:  # sigma ramps 0 -> 1e6: true offset ~0.886 delta / sqrt(tau), ours ~2 delta / tau
            with jax.enable_x64(True):
                ref, _ = brute_force_depth(np.asarray(t), np.asarray(sigma), "linear", 200000)
            tau = 0.5e6 * delta
            assert float(t[k]) <= float(out.depth) <= ref
            assert ref - float(out.depth) < 0.9 * delta / np.sqrt(tau)  # << midpoint's delta/2


def test_piecewise_constant_depth_is_exact():
    # Jumps on fenceposts, densities from empty to opaque, non-uniform intervals, float64.
    rng = np.random.default_rng(7)
    with jax.enable_x64(True):
        for _ in range(3):
            t = np.concatenate([[0.3], 0.3 + np.cumsum(rng.uniform(0.01, 0.6, 9))])
            sigma = np.where(rng.uniform(size=9) < 0.3, 0.0, 10 ** rng.uniform(-3, 1.5, 9))
            ref, ref_opacity = brute_force_depth(t, sigma, "constant")
            out = composite(jnp.asarray(t), jnp.asarray(sigma), jnp.ones((9, 1)))
            zero = composite(
                jnp.asarray(t), jnp.asarray(sigma), jnp.ones((9, 1)), depth_when_empty="zero"
            )
            np.testing.assert_allclose(float(zero.depth), ref, rtol=1e-9)
            np.testing.assert_allclose(float(out.opacity), ref_opacity, rtol=1e-12)
            far = ref + (1 - ref_opacity) * t[-1]
            np.testing.assert_allclose(float(out.depth), far, rtol=1e-9)


def test_linear_rule_depth_error_falls_like_delta_to_the_fourth():
    # Piecewise-linear sigma with kinks on the coarse fenceposts: refining keeps the medium
    # (transmittance exact), and the depth's first-order skew term leaves O(delta^4).
    with jax.enable_x64(True):
        tk, sk = np.array([0.5, 1.0, 1.7, 2.5]), np.array([0.0, 3.0, 0.5, 2.0])
        ref, ref_opacity = brute_force_depth(tk, sk, "linear", 200000)
        errors = []
        for k in (2, 4, 8):
            t = np.concatenate([np.linspace(a, b, k + 1)[:-1] for a, b in zip(tk, tk[1:])])
            t = np.concatenate([t, tk[-1:]])
            s = np.interp(t, tk, sk)
            out = composite(
                jnp.asarray(t),
                jnp.asarray(s),
                jnp.ones((len(t), 1)),
                rule="linear",
                depth_when_empty="zero",
            )
            np.testing.assert_allclose(float(out.opacity), ref_opacity, rtol=1e-12)
            errors.append(abs(float(out.depth) - ref))
        orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
        assert np.all(orders > 3.8), (errors, orders)
        assert errors[-1] < 2e-6


def test_depth_modes():
    t = jnp.array([1.0, 2.0, 3.0])
    sigma = jnp.array([0.0, 0.7])
    out = {
        m: composite(t, sigma, jnp.ones((2, 3)), depth_when_empty=m)
        for m in ("far", "zero", "normalized")
    }
    w1 = 1 - np.exp(-0.7)
    mean = 2.0 + conditional_mean_offset(0.7)  # 2.4427..., below the midpoint 2.5
    np.testing.assert_allclose(out["zero"].depth, w1 * mean, rtol=1e-6)
    np.testing.assert_allclose(out["far"].depth, w1 * mean + (1 - w1) * 3.0, rtol=1e-6)
    np.testing.assert_allclose(out["normalized"].depth, mean, rtol=1e-6)


# --- options -----------------------------------------------------------------------------


@pytest.mark.slow
def test_background_scalar_channel_and_per_ray():
    t, sigma, color = random_inputs(jax.random.key(2), (4,), 5)
    trans = np.asarray(composite(t, sigma, color).transmittance)
    base = np.asarray(composite(t, sigma, color).color)
    s = composite(t, sigma, color, background=0.5).color
    np.testing.assert_allclose(s, base + 0.5 * trans[:, None], rtol=1e-6)
    per_channel = np.array([1.0, 0.0, 0.5])
    c = composite(t, sigma, color, background=per_channel).color
    np.testing.assert_allclose(c, base + trans[:, None] * per_channel, rtol=1e-6)
    per_ray = np.arange(12.0).reshape(4, 3)
    r = composite(t, sigma, color, background=per_ray).color
    np.testing.assert_allclose(r, base + trans[:, None] * per_ray, rtol=1e-6)
    with pytest.raises(ValueError, match=r"background has shape \(2, 3\)"):
        composite(t, sigma, color, background=jnp.zeros((2, 3)))


# --- errors ------------------------------------------------------------------------------


def test_shape_errors_name_the_shapes():
    with pytest.raises(ValueError, match=r"sigma has shape \(4, 7\) but t has shape \(4, 9\)"):
        composite_eager(jnp.zeros((4, 9)), jnp.zeros((4, 7)), jnp.zeros((4, 8, 3)))
    with pytest.raises(ValueError, match=r"expected sigma \[\.\.\., n \+ 1\] = \(4, 9\)"):
        composite(jnp.zeros((4, 9)), jnp.zeros((4, 8)), jnp.zeros((4, 8, 3)), rule="linear")
    with pytest.raises(ValueError, match=r"color has shape \(4, 8\)"):
        composite(jnp.zeros((4, 9)), jnp.zeros((4, 8)), jnp.zeros((4, 8)))
    with pytest.raises(ValueError, match=r"color has shape \(3, 8, 3\)"):
        composite(jnp.zeros((4, 9)), jnp.zeros((4, 8)), jnp.zeros((3, 8, 3)))
    with pytest.raises(ValueError, match=r"t has shape \(1,\)"):
        composite(jnp.zeros((1,)), jnp.zeros((0,)), jnp.zeros((0, 3)))
    # Checked at trace time too.
    with pytest.raises(ValueError, match="sigma has shape"):
        jax.jit(composite_eager)(jnp.zeros((4, 9)), jnp.zeros((4, 7)), jnp.zeros((4, 8, 3)))


def test_unknown_options_list_the_allowed_ones():
    args = (jnp.zeros(3), jnp.zeros(2), jnp.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"allowed rules are \('constant', 'linear'\)"):
        composite(*args, rule="quadratic")
    with pytest.raises(ValueError, match="allowed values are"):
        composite(*args, depth_when_empty="nan")


def test_validate_unsorted_and_negative_sigma():
    t = jnp.array([0.0, 2.0, 1.0, 3.0])
    with pytest.raises(ValueError, match=r"sorted.*t\[1\] = 2.0 > t\[2\] = 1.0"):
        composite_eager(t, jnp.ones(3), jnp.ones((3, 3)))
    with pytest.raises(ValueError, match="non-negative"):
        composite_eager(jnp.sort(t), -jnp.ones(3), jnp.ones((3, 3)))
    # Under jit the check is skipped and negative intervals count as empty.
    out = jax.jit(composite)(t, jnp.ones(3), jnp.ones((3, 3)))
    ok = composite_eager(jnp.array([0.0, 2.0, 2.0, 4.0]), jnp.ones(3), jnp.ones((3, 3)))
    np.testing.assert_allclose(
        out.weights[np.array([0, 2])], ok.weights[np.array([0, 2])], rtol=1e-6
    )
    assert out.weights[1] == 0
    composite_eager(t, jnp.ones(3), jnp.ones((3, 3)), validate=False)  # no raise


# --- transformations ---------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("rule", ["constant", "linear"])
@pytest.mark.parametrize("opaque_far", [False, True])
def test_check_grads(rule, opaque_far):
    """Numerical derivatives of every output, forward and reverse: this checks the kernel's
    hand-written JVP (and, through its transpose, the reverse pass)."""
    with jax.enable_x64(True):
        t, sigma, color = random_inputs(jax.random.key(4), (2,), 5, rule=rule, dtype=jnp.float64)
        bg = jnp.array([0.2, 0.4, 0.6])

        def f(t, sigma, color, bg):
            out = composite(
                t, sigma, color, rule=rule, background=bg, opaque_far=opaque_far, validate=False
            )
            return tuple(out)

        check_grads(f, (t, sigma, color, bg), order=1, modes=("rev", "fwd"))


@pytest.mark.slow
@pytest.mark.parametrize("rule", ["constant", "linear"])
def test_jit_and_vmap_agree(rule):
    t, sigma, color = random_inputs(jax.random.key(5), (6,), 9, rule=rule)
    bg = jnp.linspace(0, 1, 18).reshape(6, 3)
    f = lambda t, s, c, b: composite_eager(t, s, c, rule=rule, background=b)
    eager = f(t, sigma, color, bg)
    jitted = jax.jit(f)(t, sigma, color, bg)
    vmapped = jax.vmap(f)(t, sigma, color, bg)
    assert isinstance(jitted, Composited)
    for a, b, c in zip(eager, jitted, vmapped, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(a, c, rtol=1e-6, atol=1e-7)


# --- properties --------------------------------------------------------------------------

_N = 8
_prop_fn = jax.jit(lambda t, s, c: composite_eager(t, s, c))
_prop_lin = jax.jit(lambda t, s, c: composite_eager(t, s, c, rule="linear"))

_log_sigma = st.floats(-6.0, 4.0)
_gap = st.floats(0.0, 3.0)


@settings(max_examples=60, deadline=None)
@given(
    gaps=st.lists(_gap, min_size=_N, max_size=_N),
    log_sigma=st.lists(_log_sigma, min_size=_N + 1, max_size=_N + 1),
    zero_mask=st.lists(st.booleans(), min_size=_N + 1, max_size=_N + 1),
    linear=st.booleans(),
)
def test_weight_properties(gaps, log_sigma, zero_mask, linear):
    t = jnp.asarray(np.concatenate([[0.0], np.cumsum(gaps)]), jnp.float32)
    sigma = np.where(zero_mask, 0.0, 10.0 ** np.asarray(log_sigma))
    if linear:
        out = _prop_lin(t, jnp.asarray(sigma, jnp.float32), jnp.ones((_N + 1, 3)))
    else:
        out = _prop_fn(t, jnp.asarray(sigma[:-1], jnp.float32), jnp.ones((_N, 3)))
    w = np.asarray(out.weights, np.float64)
    ft = np.asarray(out.fencepost_transmittance)
    assert np.all(np.isfinite(w)) and np.all(w >= 0)
    assert w.sum() <= 1 + 1e-6
    # Non-increasing up to the rounding of the prefix sum of optical depths.
    assert np.all(
        np.diff(ft) <= 1e-6 * np.maximum(1, -np.log(np.maximum(ft[:-1], 1e-30))) * ft[:-1]
    )
    assert ft[0] == 1 and ft[-1] == out.transmittance
    np.testing.assert_allclose(w.sum() + float(out.transmittance), 1.0, atol=1e-6)
    assert 0 <= float(out.opacity) <= 1 + 1e-6
    assert float(t[0]) <= float(out.depth) <= float(t[-1]) * (1 + 1e-6)


def test_linear_rule_takes_full_colour_of_a_surface_entered_mid_interval():
    # Empty space (sigma = 0, emission 0) then an opaque surface: the interval that enters it
    # must carry the surface's colour, not the mean of "nothing" and the surface.
    t = jnp.array([0.0, 1.0, 2.0])
    sigma = jnp.array([0.0, 1e4, 1e4])
    color = jnp.array([[0.0, 0.0, 0.0], [0.9, 0.8, 0.25], [0.9, 0.8, 0.25]])
    out = composite(t, sigma, color, rule="linear")
    np.testing.assert_allclose(out.color, [0.9, 0.8, 0.25], rtol=1e-6)
    g = jax.grad(lambda s: jnp.sum(composite(t, s, color, rule="linear").color))(sigma)
    assert bool(jnp.all(jnp.isfinite(g)))
