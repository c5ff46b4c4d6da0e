"""Rendering to a tolerance, checked against the exact solver (never against its own estimate).

References: ``nerfvol.scenes.solve`` (float64 closed form / certified quadrature) on every
shipped scene, and the closed form of a homogeneous slab for the estimator's bound.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol import quadrature as Q
from nerfvol.adaptive import (
    AdaptiveOutput,
    interval_errors,
    render_image_to_tolerance,
    render_to_tolerance,
)
from nerfvol.rays import Camera, look_at
from nerfvol.render import Renderer, render_rays
from nerfvol.scenes import load_scene, packed_field, scene_files, solve

TOLS = (1e-2, 1e-3, 1e-4)
N0 = 256  # first partition: half an interval (~0.006) is thinner than the 0.02 shell
N_RAYS = 200
BOX = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))


@functools.cache
def _scenes():
    scenes = [load_scene(p) for p in scene_files()]
    return {s.name: (s, p) for s, p in zip(scenes, Q.pad_leading([s.packed for s in scenes]))}


def _rays(n=N_RAYS, seed=0):
    """Fixed rays from the rig's radius towards uniform points of the inner box (all hit)."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    o = 3.2 * u / np.linalg.norm(u, axis=1, keepdims=True)
    d = rng.uniform(-1.2, 1.2, size=(n, 3)) - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def _thin_feature(scene, o, d, near, far, spacing, m=200_001):
    """True where the ray crosses a run of constant density (between two jumps) shorter than
    ``spacing``: brute-force float64 sampling of the scene's density, independent of the
    renderer. Such rays are the documented blind spot of any point-sampled estimate."""
    with jax.enable_x64(True):
        ts = np.linspace(near, far, m)
        sig = np.asarray(scene.density(jnp.asarray(o[None] + ts[:, None] * d[None])))
    jumps = ts[1:][np.abs(np.diff(sig)) > 1e-9 * np.maximum(sig[1:], 1.0)]
    return bool(np.any(np.diff(jumps) < spacing)) if jumps.size > 1 else False


@pytest.mark.parametrize("name", sorted(p.stem for p in scene_files()))
def test_every_scene_meets_tolerance_against_solve(name):
    scene, params = _scenes()[name]
    o, d = _rays()
    gt = np.asarray(solve(scene, o, d).color)
    near, far, _ = scene.ray_bounds(o, d)
    near, far = np.asarray(near), np.asarray(far)
    renderer = Renderer(box_min=BOX[0], box_max=BOX[1], num_samples=N0, placement="midpoint")
    o32, d32 = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
    for tol in TOLS:
        out = render_to_tolerance(
            packed_field, params, renderer, o32, d32, tol, background=scene.background
        )
        err = np.abs(np.asarray(out.color, np.float64) - gt).max(-1)
        flagged = np.asarray(out.flagged)
        used = np.asarray(out.samples_used)
        assert np.mean(err <= tol) >= 0.99, (name, tol, np.sort(err)[-5:])
        assert np.all(used >= 2 * N0 + 1) and np.all(used <= 1025)
        assert np.all(np.asarray(out.error_estimate)[~flagged] <= tol)
        # Every ray not within tol is flagged or within 10 tol, except a ray whose feature is
        # thinner than the first partition's point spacing (found by brute force, not by the
        # renderer); those may be at most 1 % of the rays.
        bad = np.where((err > tol) & ~flagged & (err > 10 * tol))[0]
        spacing = (far - near) / (2 * N0)
        thin = [i for i in bad if _thin_feature(scene, o[i], d[i], near[i], far[i], spacing[i])]
        assert list(bad) == thin, (name, tol, bad, err[bad])
        assert len(thin) <= 0.01 * N_RAYS


RGB = (0.9, 0.3, 0.1)


def slab_field(params, x, d):
    """Density ``sigma`` for ``z`` in ``[lo, hi]`` (``params = [lo, hi, sigma]``), colour RGB.
    The slab is a parameter, not a closure, so one compilation serves every slab."""
    lo, hi, sigma = params[0], params[1], params[2]
    z = x[..., 2]
    sig = jnp.where((z >= lo) & (z <= hi), sigma, jnp.zeros_like(z))
    return sig, jnp.broadcast_to(jnp.asarray(RGB, x.dtype), x.shape)


def slab(lo, hi, sigma, dtype=jnp.float32):
    return jnp.asarray([lo, hi, sigma], dtype)


def slab_exact(params, bg):
    lo, hi, sigma = (float(v) for v in params)
    a = np.exp(-sigma * (hi - lo))
    return np.asarray(RGB) * (1 - a) + np.asarray(bg) * a


BG = (0.1, 0.2, 0.9)


def _slab_setup(rule="constant", dtype=jnp.float32):
    """One renderer and one ray batch (a ray along +z through the box z in [0, 1], and one
    that misses it) shared by the slab tests, so they share compilations."""
    r = Renderer(box_min=(-1.0, -1.0, 0.0), box_max=(1.0, 1.0, 1.0), num_samples=8, rule=rule)
    o = jnp.array([[0.0, 0.0, -1.0], [3.0, 0.0, -1.0]], dtype)
    return r, o, jnp.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], dtype)


@pytest.mark.parametrize("rule", ["constant", "linear"])
def test_estimate_bounds_slab_error_float64(rule):
    """A slab whose faces fall anywhere inside intervals: before any refinement the estimate
    bounds the true error (closed form) of the colour returned, for 40 face positions, and is
    not more than 50x loose; refinement then meets tol by refining only near the faces."""
    with jax.enable_x64(True):
        r, o, d = _slab_setup(rule, jnp.float64)
        ratios = []
        for lo in np.linspace(0.05, 0.55, 40):
            p = slab(lo, lo + 0.31, 3.0, jnp.float64)
            out = render_to_tolerance(slab_field, p, r, o, d, 1e3, background=BG)
            err = np.abs(np.asarray(out.color[0]) - slab_exact(p, BG)).max()
            assert out.color.dtype == jnp.float64 and int(out.rounds) == 0
            ratios.append(err / float(out.error_estimate[0]))
        assert max(ratios) <= 1.0 and min(ratios) > 0.02, (min(ratios), max(ratios))
        for tol in (1e-3, 1e-6):
            p = slab(0.123, 0.456, 3.0, jnp.float64)
            out = render_to_tolerance(slab_field, p, r, o, d, tol, background=BG)
            err = np.abs(np.asarray(out.color[0]) - slab_exact(p, BG)).max()
            assert not bool(out.flagged[0]) and err <= tol, (tol, err)
            assert int(out.samples_used[0]) < 200  # only the two faces are refined
            assert int(out.samples_used[1]) == 17 and float(out.error_estimate[1]) == 0.0


def test_linear_rule_without_refinement_is_the_uniform_grid():
    """With nothing to refine, the linear rule's answer is ``render_rays`` with 2 n intervals
    (the fenceposts and midpoints are that grid). Float64, sharing the bound test's program."""
    with jax.enable_x64(True):
        r, o, d = _slab_setup("linear", jnp.float64)
        p = slab(0.123, 0.456, 3.0, jnp.float64)
        out = render_to_tolerance(slab_field, p, r, o, d, 1e3, background=BG)
        ref = render_rays(
            slab_field, p, dataclasses.replace(r, num_samples=16), o, d, background=BG
        )
        assert int(out.rounds) == 0 and np.all(np.asarray(out.samples_used) == 17)
        np.testing.assert_allclose(out.color, ref.color, atol=1e-12)
        np.testing.assert_allclose(out.opacity, ref.opacity, atol=1e-12)


def test_homogeneous_and_empty_rays_need_no_refinement():
    r, o, d = _slab_setup()
    p = slab(-10.0, 10.0, 0.7)  # fills the box: exact for both rules
    out = render_to_tolerance(slab_field, p, r, o, d, 1e-6, background=BG)
    a = np.exp(-0.7)
    np.testing.assert_allclose(out.color[0], np.asarray(RGB) * (1 - a) + np.asarray(BG) * a, atol=1e-6)  # fmt: skip
    np.testing.assert_array_equal(out.color[1], np.asarray(BG, np.float32))  # missed: exactly
    assert int(out.rounds) == 0 and np.all(np.asarray(out.samples_used) == 17)
    assert np.all(np.asarray(out.error_estimate) <= 1e-6) and not np.any(out.flagged)


def test_flags_rays_that_hit_max_samples_or_run_out_of_rounds():
    r, o, d = _slab_setup()
    p = slab(0.1234, 0.4567, 3.0)  # semi-transparent: the faces move the colour
    out = render_to_tolerance(slab_field, p, r, o, d, 1e-5, max_samples=25, background=BG)
    assert bool(out.flagged[0]) and float(out.error_estimate[0]) > 1e-5
    assert int(out.samples_used[0]) == 25
    assert not bool(out.flagged[1]) and int(out.samples_used[1]) == 17
    few = render_to_tolerance(slab_field, p, r, o, d, 1e-5, max_rounds=2, background=BG)
    assert bool(few.flagged[0]) and int(few.rounds) == 2
    enough = render_to_tolerance(slab_field, p, r, o, d, 1e-5, background=BG)
    assert not np.any(enough.flagged) and int(enough.rounds) > 2
    err = np.abs(np.asarray(enough.color[0]) - slab_exact(p, BG)).max()
    assert err <= 1e-5


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_extreme_densities_finite(dtype):
    with jax.enable_x64(dtype == jnp.float64):
        r, o, d = _slab_setup("constant", dtype)
        for sigma in (0.0, 1e-30, 1.0, 1e10, 1e30):
            p = slab(0.3, 0.6, sigma, dtype)
            out = render_to_tolerance(slab_field, p, r, o, d, 1e-3, background=BG)
            for leaf in (out.color, out.depth, out.opacity, out.error_estimate):
                assert leaf.dtype == dtype and np.all(np.isfinite(np.asarray(leaf))), sigma
            assert float(out.opacity[0]) <= 1.0 + 1e-6
            if sigma >= 1e10:  # opaque: the face's position does not change the colour
                np.testing.assert_allclose(out.color[0], RGB, atol=1e-5)
            elif sigma > 0:
                err = np.abs(np.asarray(out.color[0]) - slab_exact(p, BG)).max()
                assert err <= 1e-3, (sigma, err)


def test_render_image_to_tolerance_shapes():
    r, _, _ = _slab_setup()
    cam = Camera.from_fov(5, 3, 0.6)
    c2w = look_at((0.3, -3.0, 0.5), (0.0, 0.0, 0.5))
    p = slab(0.2, 0.7, 5.0)
    out = render_image_to_tolerance(slab_field, p, r, cam, c2w, 1e-3, chunk=2)
    assert isinstance(out, AdaptiveOutput)
    assert out.color.shape == (3, 5, 3) and out.samples_used.shape == (3, 5)
    assert out.flagged.dtype == bool and np.all(out.samples_used >= 17)
    assert np.all(out.error_estimate[~out.flagged] <= 1e-3)


def test_bad_inputs_are_clear_errors():
    f, p = slab_field, slab(0.0, 0.5, 1.0)
    r = Renderer(box_min=(-1.0, -1.0, -1.0), box_max=(1.0, 1.0, 1.0), num_samples=8)
    o, d = jnp.zeros((2, 3)), jnp.array([[0.0, 0.0, 1.0]] * 2)
    with pytest.raises(ValueError, match="num_fine"):
        render_to_tolerance(f, p, dataclasses.replace(r, num_fine=4), o, d, 1e-3)
    for tol in (0.0, -1.0, float("nan"), [1e-3, 1e-3]):
        with pytest.raises(ValueError, match="tol"):
            render_to_tolerance(f, p, r, o, d, tol)
    with pytest.raises(ValueError, match="max_samples"):
        render_to_tolerance(f, p, r, o, d, 1e-3, max_samples=16)
    with pytest.raises(ValueError, match="max_rounds"):
        render_to_tolerance(f, p, r, o, d, 1e-3, max_rounds=0)
    with pytest.raises(ValueError, match=r"\(2, 3\) and \(3,\)"):
        render_to_tolerance(f, p, r, o, d[0], 1e-3)
    z = jnp.zeros((4, 3))
    with pytest.raises(ValueError, match="sig_m"):
        interval_errors("constant", jnp.zeros((4,)), jnp.zeros((4,)), z, jnp.zeros((4,)), z,
                        jnp.zeros(3))  # fmt: skip
