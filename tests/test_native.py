"""The fused CPU compositing kernel (nerfvol/_native/composite.cc) against the pure-JAX one.

Both compute ``composite``'s medium sums; the pure-JAX kernel is the reference (it runs on
every other platform and is what the rest of the suite was written against, with its own
closed-form and float64 tests).  Every output and every gradient (t, sigma, colour, from
random cotangents on every output) must agree, both rules, float32 and float64, at ordinary
and extreme scales, with non-finite fenceposts, ray and sample counts that are not
multiples of the kernel's 4-ray blocks, and under vmap and forward mode.

CI sets NERFVOL_NATIVE=1, so a kernel that fails to build fails here instead of silently
testing the fallback twice.
"""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol import native
from nerfvol.composite import composite

OUTPUTS = ("color", "depth", "opacity", "weights", "transmittance", "fencepost_transmittance")


def pure_jax(monkeypatch):
    """Trace composite with the pure-JAX kernel (what every non-CPU platform runs)."""
    return native.disabled()


def _inputs(rays, n, rule, dtype, seed=0, sigma_scale=2.0, channels=3):
    rng = np.random.default_rng(seed)
    m = n + 1 if rule == "linear" else n
    gaps = rng.uniform(0.5, 1.5, (rays, n)) * (4.0 / n)
    t = np.concatenate([np.full((rays, 1), 2.0), 2.0 + np.cumsum(gaps, -1)], -1)
    sigma = np.log1p(np.exp(rng.normal(size=(rays, m)) * sigma_scale))
    sigma[rng.uniform(size=sigma.shape) < 0.2] = 0.0  # empty samples
    color = rng.uniform(size=(rays, m, channels))
    return tuple(jnp.asarray(a, dtype) for a in (t, sigma, color))


def _outputs_and_grads(t, sigma, color, rule, **kw):
    """All outputs, and the gradients w.r.t. (t, sigma, color) of random projections of
    every output (so each output's cotangent is exercised, including weights and T)."""

    def loss(t, sigma, color):
        out = composite(t, sigma, color, rule=rule, validate=False, **kw)
        total = 0.0
        for k, name in enumerate(OUTPUTS):
            x = getattr(out, name)
            r = jax.random.normal(jax.random.key(k), x.shape, x.dtype)
            total = total + jnp.sum(x * r)
        return total, out

    (_, out), grads = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True))(
        t, sigma, color
    )
    return out, grads


def _compare(monkeypatch, args, rule, rtol, **kw):
    nat_out, nat_grads = _outputs_and_grads(*args, rule, **kw)
    with pure_jax(monkeypatch):
        ref_out, ref_grads = _outputs_and_grads(*args, rule, **kw)
    for name in OUTPUTS:
        a, b = np.asarray(getattr(nat_out, name)), np.asarray(getattr(ref_out, name))
        assert np.all(np.isfinite(a)), name
        np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * 1e-3, err_msg=name)
    for name, a, b in zip(("t", "sigma", "color"), nat_grads, ref_grads, strict=True):
        a, b = np.asarray(a), np.asarray(b)
        assert np.all(np.isfinite(a)), f"d/d{name}"
        scale = np.max(np.abs(b)) + 1e-30
        np.testing.assert_allclose(a / scale, b / scale, rtol=0, atol=rtol, err_msg=f"d/d{name}")


@pytest.mark.slow
def test_kernel_is_built_and_used():
    """The build works on this machine and a jitted composite on the CPU calls it."""
    assert native.enabled(), native.status()
    t, sigma, color = _inputs(5, 8, "constant", jnp.float32)
    hlo = jax.jit(lambda *a: composite(*a).color).lower(t, sigma, color).as_text()
    assert native.TARGETS[("constant", "sums")] in hlo
    assert native.TARGETS[("constant", "fields")] not in hlo  # unused weights: dropped
    status = native.status()
    assert status["in_use"] and os.path.exists(status["path"])


def test_pure_jax_switch(monkeypatch):
    t, sigma, color = _inputs(5, 8, "constant", jnp.float32)
    for off in (native.disabled(), monkeypatch.context()):
        with off as m:
            if m is not None:
                m.setenv(native.ENV, "0")
            hlo = jax.jit(lambda *a: composite(*a).color).lower(t, sigma, color).as_text()
        assert "Nerfvol" not in hlo


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("rule", ["constant", "linear"])
@pytest.mark.parametrize("rays,n", [(7, 1), (9, 3), (33, 64)])
def test_matches_pure_jax(monkeypatch, rule, dtype, rays, n):
    rtol = 2e-5 if dtype == "float32" else 1e-11
    with jax.enable_x64(dtype == "float64"):
        args = _inputs(rays, n, rule, jnp.dtype(dtype), seed=n)
        _compare(monkeypatch, args, rule, rtol, background=jnp.array([0.2, 0.5, 0.9]))


@pytest.mark.parametrize(
    "rule,options",
    [
        ("constant", dict(opaque_far=True)),
        ("linear", dict(opaque_far=True)),
        ("constant", dict(depth_when_empty="zero")),
        ("linear", dict(depth_when_empty="normalized")),
    ],
)
@pytest.mark.slow
def test_options_match_pure_jax(monkeypatch, rule, options):
    _compare(monkeypatch, _inputs(11, 16, rule, jnp.float32, seed=3), rule, 2e-5, **options)


@pytest.mark.slow
@pytest.mark.parametrize("channels", [1, 5])
def test_any_channel_count(monkeypatch, channels):
    args = _inputs(6, 10, "linear", jnp.float32, channels=channels)
    _compare(monkeypatch, args, "linear", 2e-5, background=0.3)


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("rule", ["constant", "linear"])
def test_extreme_densities_and_intervals_match(monkeypatch, rule, dtype):
    """sigma from 0 to 1e30 and intervals from 0 to 1e10 (x = sigma delta overflows float32):
    both kernels finite and equal, values and gradients."""
    with jax.enable_x64(dtype == "float64"):
        dt = jnp.dtype(dtype)
        sig = np.array([0.0, 1e-30, 1e-8, 1e-3, 0.3, 1.0, 30.0, 1e4, 1e12, 1e30])
        gaps = np.array([0.0, 1e-12, 1e-6, 0.01, 0.5, 1.0, 3.0, 1e3, 1e10])
        ends = [np.concatenate([[0.0], np.cumsum(g)]) for g in (gaps, gaps[::-1])]
        t = np.stack([ends[k % 2] for k in range(len(sig))])  # tiny-to-huge and back
        sigma = np.repeat(sig[:, None], len(gaps), 1)
        if rule == "linear":
            sigma = np.concatenate([sigma, sigma[:, -1:]], -1)
            sigma[:, ::2] *= 0.5  # a skew in every interval
        color = np.random.default_rng(0).uniform(size=sigma.shape + (3,))
        args = tuple(jnp.asarray(a, dt) for a in (t, sigma, color))
        _compare(monkeypatch, args, rule, 2e-5 if dtype == "float32" else 1e-10)


@pytest.mark.slow
@pytest.mark.parametrize("rule", ["constant", "linear"])
def test_nonfinite_fenceposts_match(monkeypatch, rule):
    """The kernel repairs inf / NaN fenceposts ray by ray as the pure-JAX kernel does (the
    ray's last finite fencepost becomes the far plane), values and gradients."""
    t, sigma, color = (np.array(a) for a in _inputs(8, 6, rule, jnp.float32, seed=5))
    t[0, -1] = np.inf  # an infinite far plane
    t[1, -2:] = np.inf
    t[2, 3] = np.nan  # NaN counts as +inf (then unsorted: clamped to empty intervals)
    t[3, 0] = -np.inf  # -inf takes the smallest finite fencepost
    args = tuple(jnp.asarray(a) for a in (t, sigma, color))
    _compare(monkeypatch, args, rule, 2e-5, background=0.5)
    # No finite fencepost at all: the ray becomes -finfo.max everywhere (every interval
    # empty, the background shows).  Its depth ("far") is then -finfo.max, so a cotangent
    # above 1 on it overflows in either kernel; unit cotangents, as in test_extremes.
    t[4, :] = np.inf
    args = tuple(jnp.asarray(a) for a in (t, sigma, color))

    def unit(t, s, c):
        out = composite(t, s, c, rule=rule, background=0.5, validate=False)
        return sum(jnp.sum(getattr(out, k)) for k in OUTPUTS), out

    f = jax.value_and_grad(unit, argnums=(0, 1, 2), has_aux=True)
    (_, nat), nat_g = jax.jit(f)(*args)
    with native.disabled():
        (_, ref), ref_g = jax.jit(f)(*args)
    for name in OUTPUTS:
        np.testing.assert_allclose(getattr(nat, name), getattr(ref, name), rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(nat.opacity[4], 0.0)
    np.testing.assert_allclose(nat.color[4], 0.5)
    for a, b in zip(nat_g, ref_g, strict=True):
        assert np.all(np.isfinite(np.asarray(a)))
        np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-5)


@pytest.mark.slow
def test_vmap_and_forward_mode(monkeypatch):
    t, sigma, color = _inputs(12, 9, "linear", jnp.float32)
    f = lambda t, s, c: composite(t, s, c, rule="linear", validate=False).depth  # noqa: E731
    batched = jax.vmap(f)(t.reshape(3, 4, 10), sigma.reshape(3, 4, 10), color.reshape(3, 4, 10, 3))
    np.testing.assert_allclose(batched.reshape(-1), f(t, sigma, color), rtol=1e-6)
    g = jax.grad(lambda s: jnp.sum(f(t, s, color)))
    per_ray = jax.vmap(jax.grad(lambda t1, s1, c1: f(t1, s1, c1), argnums=1))(t, sigma, color)
    np.testing.assert_allclose(per_ray, g(sigma), rtol=1e-5, atol=1e-7)  # vmap of grad
    tangent = jnp.ones_like(sigma)
    _, nat = jax.jvp(lambda s: f(t, s, color), (sigma,), (tangent,))
    with pure_jax(monkeypatch):
        _, ref = jax.jvp(lambda s: f(t, s, color), (sigma,), (tangent,))
    np.testing.assert_allclose(nat, ref, rtol=1e-5, atol=1e-6)


def test_transmittance_never_rises_and_weights_sum_to_opacity():
    t, sigma, color = _inputs(16, 1024, "constant", jnp.float32, sigma_scale=4.0)
    out = jax.jit(composite)(t, sigma, color)
    ft = np.asarray(out.fencepost_transmittance)
    assert np.all(np.diff(ft, axis=-1) <= 0)
    np.testing.assert_allclose(np.sum(np.asarray(out.weights), -1), out.opacity, atol=2e-6)


def _run(code, env):
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env,
                          capture_output=True, text=True, timeout=300)  # fmt: skip


@pytest.mark.slow
def test_failed_build_falls_back_or_raises(tmp_path):
    """No working compiler: ``auto`` warns once and composite still works (pure JAX);
    ``require`` raises with the compiler's message."""
    env = dict(os.environ, NERFVOL_CACHE=str(tmp_path), CXX="false")
    code = """
        import warnings, jax.numpy as jnp
        from nerfvol import composite, native
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            out = composite(jnp.array([0.0, 1.0]), jnp.array([1.0]), jnp.ones((1, 3)))
        assert abs(float(out.opacity) - 0.6321205) < 1e-6, out.opacity
        assert not native.status()["in_use"]
        assert any("pure-JAX" in str(x.message) for x in w), [str(x.message) for x in w]
        print("fallback ok")
    """
    proc = _run(code, dict(env, NERFVOL_NATIVE="auto"))
    assert proc.returncode == 0 and "fallback ok" in proc.stdout, proc.stderr[-2000:]
    proc = _run("import nerfvol.native as n; n.enabled()", dict(env, NERFVOL_NATIVE="1"))
    assert proc.returncode != 0 and "compiling the fused kernels failed" in proc.stderr
    proc = _run("import nerfvol.native as n; n.enabled()", dict(env, NERFVOL_NATIVE="maybe"))
    assert proc.returncode != 0 and "allowed values are auto, 0 (off), 1 (require)" in proc.stderr


@pytest.mark.slow
def test_second_order_and_remat(monkeypatch):
    """A Hessian (forward over the fused reverse pass: the pure-JAX kernel's second
    derivative) and a rematerialised gradient both match the pure-JAX kernel."""
    with jax.enable_x64(True):
        t, sigma, color = _inputs(2, 5, "linear", jnp.float64, seed=9)
        f = lambda s: jnp.sum(composite(t, s, color, rule="linear", validate=False).depth)  # noqa: E731
        nat = jax.jit(jax.hessian(f))(sigma)
        nat_remat = jax.jit(jax.grad(jax.checkpoint(f)))(sigma)
        with pure_jax(monkeypatch):
            ref = jax.jit(jax.hessian(f))(sigma)
            ref_grad = jax.jit(jax.grad(f))(sigma)
    np.testing.assert_allclose(nat, ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(nat_remat, ref_grad, rtol=1e-10, atol=1e-12)
    assert np.any(np.abs(np.asarray(ref)) > 1e-3)  # a Hessian that is not trivially zero


def test_other_platforms_lower_the_pure_jax_kernel():
    """The kernel is chosen per platform at lowering: a program lowered for a GPU (no GPU
    needed to lower) contains no FFI call, one lowered for CPU and GPU contains both."""
    t, sigma, color = _inputs(8, 16, "constant", jnp.float32)
    f = jax.jit(jax.grad(lambda s: jnp.sum(composite(t, s, color, validate=False).color)))
    gpu = f.trace(sigma).lower(lowering_platforms=("cuda",)).as_text()
    both = f.trace(sigma).lower(lowering_platforms=("cpu", "cuda")).as_text()
    assert "Nerfvol" not in gpu and "exponential" in gpu
    assert native.TARGETS[("constant", "backward")] in both


def test_processes_that_start_together_build_the_kernel_once(tmp_path, stand_in_cxx):
    """Two processes needing the kernel at once, an empty cache: one builds it (its notice,
    its build_seconds), the other waits on the build lock and loads that library. The
    compiler is a stand-in (``CXX``) that takes a second a call and links the real build."""
    fake = stand_in_cxx
    env = dict(os.environ, NERFVOL_CACHE=str(tmp_path / "cache"), NERFVOL_NATIVE="1", CXX=str(fake))
    env["STAND_IN_SECONDS"] = "1"
    code = "from nerfvol import native; print('BUILD', native.prepare())"
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]  # fmt: skip
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), [err[-2000:] for _, err in outs]
    built = [float(out.split("BUILD")[1]) for out, _ in outs]
    notices = [err.count(native.BUILD_NOTICE) for _, err in outs]
    assert sorted(notices) == [0, 1] and sorted(b > 0 for b in built) == [False, True]
    assert len(list((tmp_path / "cache").glob("kernels-*.so"))) == 1
