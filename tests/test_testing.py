"""nerfvol.testing on itself: the checks pass what is right and fail, clearly, what is wrong.

The kernels that must fail are the classic ones: jaxnerf's ``raw2outputs`` (``cumprod(1 -
alpha + 1e-10)``, ``alpha = 1 - exp(-sigma delta)``, a 1e10 last interval) and a kernel whose
transmittance includes its own interval. The README's example test runs as users run it
(pytest in a subprocess, the plugin's fixture), and again with a planted bug, which must fail.
"""

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol import native
from nerfvol import quadrature as Q
from nerfvol import testing as NT
from nerfvol.composite import composite
from nerfvol.sampling import hierarchical
from nerfvol.scenes import Rig, Scene, Sphere, packed_field

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "test_my_field.py"


# ----------------------------------------------------------------------------- kernels


def jaxnerf_classic(sigma, delta, color):
    """jaxnerf / NeRF (2020) raw2outputs, as users copy it."""
    delta = jnp.concatenate([delta[..., :-1], jnp.full_like(delta[..., -1:], 1e10)], -1)
    alpha = 1.0 - jnp.exp(-sigma * delta)
    trans = jnp.cumprod(1.0 - alpha + 1e-10, axis=-1)
    trans = jnp.concatenate([jnp.ones_like(trans[..., :1]), trans[..., :-1]], -1)
    w = alpha * trans
    return jnp.sum(w[..., None] * color, -2), w


def inclusive_transmittance(sigma, delta, color):
    """Right alpha, but T_i includes interval i itself: w_i = T_{i+1} alpha_i."""
    tau = sigma * delta
    w = jnp.exp(-jnp.cumsum(tau, -1)) * -jnp.expm1(-tau)
    return jnp.sum(w[..., None] * color, -2), w


def exclusive_transmittance(sigma, delta, color):
    """The README's kernel: the same as inclusive_transmittance but for T_0 = 1."""
    tau = sigma * delta
    before = jnp.cumsum(tau[..., :-1], -1)
    trans = jnp.exp(-jnp.concatenate([jnp.zeros_like(tau[..., :1]), before], -1))
    w = trans * -jnp.expm1(-tau)
    return jnp.sum(w[..., None] * color, -2), w


def exclusive_by_subtraction(sigma, delta, color):
    """T_i = exp(-(cumsum(tau)_i - tau_i)): right on paper, inf - inf = NaN at tau = inf."""
    tau = sigma * delta
    w = jnp.exp(-(jnp.cumsum(tau, -1) - tau)) * -jnp.expm1(-tau)
    return jnp.sum(w[..., None] * color, -2), w


def composite_pure_jax(t, sigma, color, **kw):
    """nerfvol's pure-JAX kernel (what every non-CPU platform runs)."""
    with native.disabled():
        return composite(t, sigma, color, **kw)


def _failed(report):
    return {(f.case, f.dtype) for f in report.failures}


@pytest.mark.slow
def test_jaxnerf_classic_fails_where_it_is_wrong():
    cases = ["homogeneous", "empty", "tiny_optical_depth", "one_hot", "opaque_1e4"]
    with pytest.raises(NT.CheckError) as err:
        NT.check_composite(NT.from_weights(jaxnerf_classic), cases=cases)
    report, message = err.value.report, str(err.value)
    failed = _failed(report)
    # The 1e10 last interval absorbs what the far bound should let through, in both dtypes.
    assert {("homogeneous", "float32"), ("homogeneous", "float64")} <= failed
    # alpha = 1 - exp(-1e-9) is 0 in float32: every weight is wrong; in float64 only the
    # last one (the 1e10 interval again).
    tiny = {f.dtype: f for f in report.failures if f.quantity == "weights = 1e-9"}
    assert "(64 of 64 elements" in tiny["float32"].detail, tiny["float32"]
    assert "(1 of 64 elements" in tiny["float64"].detail, tiny["float64"]
    # The + 1e-10 leaves light behind an opaque ray (T = 1 - sum(w) != 0) in float64.
    assert ("opaque_1e4", "float64") in failed and ("opaque_1e4", "float32") not in failed
    # Where it is right it passes: no medium, one opaque interval.
    assert not {c for c, _ in failed} & {"empty", "one_hot"}, message
    assert "FAILED homogeneous" in message and "1e10 last interval" in message
    assert "expm1" in message
    homogeneous = [f for f in report.failures if f.case == "homogeneous"]
    assert any(f.quantity == "transmittance" and "got 0" in f.detail for f in homogeneous)
    print(message)


@pytest.mark.slow
def test_inclusive_transmittance_fails_with_a_clear_report():
    with pytest.raises(NT.CheckError) as err:
        NT.check_composite(
            NT.from_weights(inclusive_transmittance),
            cases=["homogeneous", "one_hot", "sigma_by_delta"],
            dtypes=["float32"],
        )
    failed = {f.case for f in err.value.report.failures}
    assert {"homogeneous", "one_hot"} <= failed
    assert "T_i must be exclusive" in str(err.value)
    worst = max(err.value.report.failures, key=lambda f: f.ratio)
    assert worst.where and worst.detail  # where, and the values there


def test_an_exclusive_sum_by_subtraction_fails_at_infinite_optical_depth():
    """sigma = 1e30 times delta = 1e10 is inf in float32; cumsum - tau is then NaN. (The
    check found this in the first draft of the README's kernel.)"""
    with pytest.raises(NT.CheckError, match="sigma = 1e\\+30, delta = 1e\\+10") as err:
        NT.check_composite(
            NT.from_weights(exclusive_by_subtraction), cases=["sigma_by_delta"], dtypes=["float32"]
        )
    assert "weights finite" in str(err.value) and "inf * 0" in str(err.value)


@pytest.mark.slow
def test_a_correct_kernel_in_the_common_form_passes():
    cases = ["homogeneous", "piecewise", "empty", "opaque_far", "brute_force", "sigma_by_delta"]
    report = NT.check_composite(NT.from_weights(exclusive_transmittance), cases=cases)
    assert report.passed, report
    assert "opaque_far" not in report.cases  # the common form has no opaque far plane


@pytest.mark.slow
def test_nerfvol_pure_jax_kernel_passes_the_sweep_and_the_opaque_far_plane():
    """The fused kernel runs every case in test_extremes / test_composite; the pure-JAX one
    (every other platform) two here, both rules and dtypes: its compiles are the suite's
    slowest, and test_native holds the two kernels together, values and gradients, at every
    scale of the matrix."""
    cases = ["sigma_by_delta", "opaque_far"]
    report = NT.check_composite(composite_pure_jax, cases=cases)
    assert report.passed, report
    assert set(report.cases) == set(cases)


def test_a_raising_kernel_is_a_failure_not_a_crash():
    def broken(sigma, delta, color):
        raise TypeError("my kernel is broken")

    report = NT.check_composite(NT.from_weights(broken), cases=["empty"], raise_on_failure=False)
    assert not report.passed and "my kernel is broken" in str(report)
    with pytest.raises(ValueError, match="cases: homogeneous"):
        NT.check_composite(composite, cases=["homogenous"])


# ----------------------------------------------------------------------------- sampler


def nerfvol_sampler(key, t, weights, n):
    return hierarchical(key, t, weights, n)[0]


def sampler_ignoring_weights(key, t, weights, n):
    """A classic slip: uniform positions whatever the weights."""
    u = jnp.broadcast_to(jnp.linspace(0.0, 1.0, n + 1, dtype=t.dtype), t.shape[:-1] + (n + 1,))
    if key is not None:
        u = jnp.sort(jax.random.uniform(key, t.shape[:-1] + (n + 1,), t.dtype), -1)
    return t[..., :1] + (t[..., -1:] - t[..., :1]) * u


@pytest.mark.slow
def test_check_sampler_passes_hierarchical_and_fails_a_wrong_sampler():
    report = NT.check_sampler(nerfvol_sampler, raise_on_failure=False)
    # Every case passes, the "huge" one included (weights near finfo.max: w / max(w) once came
    # out as w * (1 / max(w)), a denormal the CPU flushes to 0, so all weights fell to 0).
    assert report.failures == [], report
    assert {"ks", "quantiles", "zero_weights", "inf_weights"} <= set(report.cases)
    with pytest.raises(NT.CheckError, match="KS test") as err:
        NT.check_sampler(sampler_ignoring_weights, dtypes=["float32"])
    failed = {f.case for f in err.value.report.failures}
    assert {"ks", "quantiles", "inf_weights"} <= failed


# ----------------------------------------------------------------------------- convergence


def _example():
    spec = importlib.util.spec_from_file_location("nerfvol_example_field", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def field_with_planted_bug(params, x, d=None):
    """The example's field reading positions as [0, 1]^3 instead of [-1, 1]^3: everything
    with a negative coordinate collapses onto the grid's faces."""
    return _EXAMPLE.grid_field(params, 2.0 * jnp.clip(x, 0.0, 1.0) - 1.0, d)


_EXAMPLE = _example()


@pytest.mark.slow
@pytest.mark.convergence
def test_readme_example_runs_under_pytest_with_the_plugin():
    """As a user runs it: pytest on the file, the fixture from the plugin (named with -p
    here: this venv's nerfvol may predate the entry point; -p and the entry point together
    load it once)."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "nerfvol.testing.plugin", str(EXAMPLE)]
    cmd += ["-p", "no:cacheprovider", "--durations=1"]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600, env=os.environ)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "1 passed" in p.stdout
    print(p.stdout[-400:])


@pytest.mark.slow
@pytest.mark.convergence
def test_readme_example_fails_on_a_planted_bug(nerfvol_scene):
    with pytest.raises(NT.ConvergenceError, match="below the target") as err:
        NT.converges(field_with_planted_bug, _EXAMPLE.init, scene=nerfvol_scene, **_EXAMPLE.BUDGET)
    curve = err.value.result.psnr
    assert len(curve) >= 3 and max(curve) < _EXAMPLE.BUDGET["target_db"] - 5, str(err.value)
    assert "box normalisation" in str(err.value)  # what to look at


def test_readme_holds_the_example_file():
    text = (ROOT / "README.md").read_text()
    m = re.search(r"<!-- example: examples/test_my_field.py -->\n```python\n(.*?)```\n", text, re.S)
    assert m and m.group(1) == EXAMPLE.read_text()


@pytest.mark.slow
def test_quadrature_order_of_midpoint_and_left_rules():
    """On the tiny blob scene (smooth, density at the box faces): midpoint ~ -2, left ~ -1."""
    for placement, expected in (("midpoint", -2.0), ("left", -1.0)):
        cfg = Q.Config("constant", placement)
        q = NT.quadrature_order(
            lambda n, c=cfg: Q.make_renderer(packed_field, n, c), "blobs", n_rays=64
        )
        assert abs(q.order - expected) < 0.2, (placement, q.order, q.curve())
        assert all(b < a for a, b in zip(q.curve(), q.curve()[1:], strict=False))


@pytest.mark.slow
def test_tiny_scene_renders_are_cached_on_disk(tmp_path, monkeypatch):
    from nerfvol.testing import scenes as S

    monkeypatch.setenv("NERFVOL_CACHE", str(tmp_path))
    scene = Scene(
        [Sphere((0.0, 0.0, 0.0), 0.5, 3.0, (0.5, 0.2, 0.1))],
        bounds=((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)),
        rig=Rig(train=1, val=0, test=1, width=8, height=8, radius=3.0),
        name="cached",
    )
    first = S._load_or_render(scene)
    files = list((tmp_path / "testing").glob("cached-*.npz"))
    assert len(files) == 1
    again = S._load_or_render(scene)
    assert all(np.array_equal(first[k], again[k]) for k in first)
    moved = Scene(
        scene.primitives,
        bounds=scene.bounds,
        rig=scene.rig,
        name="cached",
        background=(0.5, 0.5, 0.5),
    )
    S._load_or_render(moved)  # another scene: another key
    assert len(list((tmp_path / "testing").glob("cached-*.npz"))) == 2
    ts = S.as_tiny_scene(scene)  # any Scene converges() is given: its own rig's views
    assert ts.test_color.shape == (1, 8, 8, 3) and np.array_equal(
        ts.colors, np.float32(first["colors"])
    )


def test_one_sphere_is_one_object_per_rig_and_tiny_config_appends_overrides():
    assert NT.one_sphere() is NT.one_sphere() and NT.one_sphere(test=2).rig.test == 2
    (sphere,) = NT.one_sphere().primitives
    assert (sphere.radius, sphere.sigma) == (0.6, 5.0) and NT.one_sphere().rig.width == 12
    cfg = NT.tiny_config("sampling.skip=none", "field.width=32")
    assert (cfg.field.encoding, cfg.field.width, cfg.sampling.skip) == ("frequency", 32, "none")


@pytest.mark.parametrize("nerfvol_scene", ["spheres"], indirect=True)
def test_plugin_fixtures(nerfvol_scene, nerfvol_precision):
    assert nerfvol_scene.test_color.shape == (2, 32, 32, 3)
    assert nerfvol_scene.origins.shape[0] == nerfvol_scene.colors.shape[0] > 0
    assert jnp.zeros(1).dtype == nerfvol_precision
