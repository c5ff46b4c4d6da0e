"""Rendering to a tolerance, checked against references that cannot share its bugs.

References: ``nerfvol.scenes.solve`` (float64 closed form / certified quadrature) on every
shipped scene, float64 brute-force sampling of the scenes' density (the breakpoints), the
closed form of a homogeneous slab (the estimator's bound), and a 4096-sample uniform render
of a grid field with features at its finest scale (the learned start).
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol import occupancy
from nerfvol import quadrature as Q
from nerfvol.adaptive import (
    AdaptiveOutput,
    Start,
    field_start,
    interval_errors,
    render_image_to_tolerance,
    render_to_tolerance,
)
from nerfvol.field import FieldConfig, NeuralField, init
from nerfvol.rays import Camera, look_at
from nerfvol.render import Renderer, ray_bounds, render_rays
from nerfvol.scenes import (
    exact_field,
    load_scene,
    packed_breakpoints,
    packed_field,
    scene_files,
    solve,
)

BOX = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))
EXACT = Start(breakpoints=packed_breakpoints)
DECLARED = Start()  # the caller's word that the floor resolves the field (the slab tests)
# The detailed scene (bricks, ~100 primitives) evaluates every primitive at each of up to 1025
# samples a ray: 700 rays of it would hold several GB. It has its own test, on fewer rays.
NAMES = sorted(p.stem for p in scene_files() if p.stem != "bricks")


@functools.cache
def _scenes():
    """Every shipped scene with its packed parameters; the small scenes are padded to one
    shape (one compilation for all), the detailed one keeps its own (padding the others to its
    ~100 primitives would make each of them cost as much)."""
    small = [load_scene(p) for p in scene_files() if p.stem in NAMES]
    out = {s.name: (s, p) for s, p in zip(small, Q.pad_leading([s.packed for s in small]))}
    bricks = load_scene(next(p for p in scene_files() if p.stem == "bricks"))
    return {**out, "bricks": (bricks, bricks.packed)}


def _random_rays(n, seed=0):
    """Origins uniform on the sphere of radius 3.2 around the box, aimed at the centre with a
    Gaussian spread (std 0.8 per axis): many rays graze a primitive, some miss everything."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    o = 3.2 * u / np.linalg.norm(u, axis=1, keepdims=True)
    d = 0.8 * rng.normal(size=(n, 3)) - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


@functools.cache
def _truth(name, n, seed):
    o, d = _random_rays(n, seed)
    return o, d, np.asarray(solve(_scenes()[name][0], o, d).color)


def _exact_render(name, n0, tol, n, seed):
    scene, params = _scenes()[name]
    o, d, gt = _truth(name, n, seed)
    r = Renderer(box_min=BOX[0], box_max=BOX[1], num_samples=n0)
    o32, d32 = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
    out = render_to_tolerance(
        packed_field, params, r, o32, d32, tol, start=EXACT, background=scene.background
    )
    return out, np.abs(np.asarray(out.color, np.float64) - gt).max(-1)


@pytest.mark.slow
@pytest.mark.parametrize("n0", [1, 13, 64])
def test_exact_start_meets_tol_on_random_rays_whatever_the_floor(n0):
    """The acceptance criterion: every shipped scene's exact field, random (grazing) rays,
    tol 1e-3, num_samples anywhere in 1..64: >= 99.9 % of rays within tol or flagged, >= 99 %
    within tol; unflagged rays have estimate <= tol."""
    n_rays, tol = 700, 1e-3
    for name in NAMES:
        out, err = _exact_render(name, n0, tol, n_rays, 1)
        flagged, used = np.asarray(out.flagged), np.asarray(out.samples_used)
        assert np.mean(err <= tol) >= 0.99, (name, n0, np.sort(err)[-5:])
        bad = (err > tol) & ~flagged
        assert bad.sum() <= 0.001 * n_rays, (name, n0, err[bad])
        assert np.all(np.asarray(out.error_estimate)[~flagged] <= tol)
        assert used.min() >= 3 and used.max() <= 1025, (name, used.min(), used.max())


@pytest.mark.slow
def test_exact_start_meets_tol_on_the_detailed_scene():
    """The detailed scene (thin rods, studs, a pane: many jumps a ray) at tol 1e-3 from one
    sample: as for the small scenes, >= 99 % within tol and no wrong ray unflagged."""
    out, err = _exact_render("bricks", 1, 1e-3, 96, 5)
    bad = (err > 1e-3) & ~np.asarray(out.flagged)
    assert np.mean(err <= 1e-3) >= 0.99, np.sort(err)[-5:]
    assert bad.sum() == 0, err[bad]
    assert np.all(np.asarray(out.error_estimate)[~np.asarray(out.flagged)] <= 1e-3)


@pytest.mark.slow
@pytest.mark.parametrize("tol", [1e-2, 1e-4])
def test_exact_start_other_tolerances(tol):
    """At 1e-4 float32 rays reach their limit on grazing chords: the float32 ray is not the
    float64 one, and a chord's ends move by ~ulp x radius / half-chord (measured: a 0.024
    chord, ends 6e-6 off, error 1.02e-4). Such rays are few and within 2 tol."""
    for name in NAMES:
        out, err = _exact_render(name, 8, tol, 300, 2)
        bad = (err > tol) & ~np.asarray(out.flagged)
        assert np.mean(err <= tol) >= 0.99, (name, tol, np.sort(err)[-5:])
        assert bad.sum() <= (0 if tol > 1e-3 else 0.01 * 300), (name, tol, err[bad])
        assert np.all(err[bad] <= 2 * tol), (name, tol, err[bad])


def test_exact_start_costs_little_where_the_medium_is_piecewise_constant():
    """Between breakpoints a hard-primitive medium is constant: no refinement at all, and a
    ray costs its start (2 n + 1 plus one per interior jump), a few dozen evaluations."""
    for name in ("default", "shell", "mixed", "solid"):
        out, err = _exact_render(name, 1, 1e-3, 700, 1)
        assert int(out.rounds) == 0 and float(np.max(out.error_estimate)) < 1e-4, name
        assert float(np.mean(out.samples_used)) < 20, name


def _density_jumps(scene, o, d, near, far, m=400_001):
    """Float64 brute force: positions where the scene's density changes along the ray."""
    with jax.enable_x64(True):
        ts = np.linspace(near, far, m)
        sig = np.asarray(scene.density(jnp.asarray(o[None] + ts[:, None] * d[None])))
    jump = np.abs(np.diff(sig)) > 0
    return 0.5 * (ts[1:] + ts[:-1])[jump], (far - near) / (m - 1)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["default", "shell", "mixed"])
def test_breakpoints_are_every_jump_and_nothing_else(name):
    """``packed_breakpoints`` against float64 brute-force sampling of the density: every
    jump lies at a breakpoint (within the sampling step) and the density is constant
    between consecutive breakpoints (checked at random points of each segment)."""
    scene, _ = _scenes()[name]
    o, d = _random_rays(40, seed=3)
    near, far, _ = (np.asarray(v) for v in scene.ray_bounds(o, d))
    with jax.enable_x64(True):
        t, jump = (np.asarray(v) for v in packed_breakpoints(scene.packed, o, d))
    assert t.dtype == np.float64 and np.all(jump)
    rng = np.random.default_rng(0)
    for i in np.flatnonzero(far > near):
        found, step = _density_jumps(scene, o[i], d[i], near[i], far[i])
        b = np.sort(t[i][(t[i] > near[i]) & (t[i] < far[i])])
        for x in found:
            assert np.min(np.abs(b - x)) <= step, (i, x, b)
        edges = np.concatenate([[near[i]], b, [far[i]]])
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            if hi - lo < 1e-9:
                continue
            u = lo + (hi - lo) * np.concatenate([[0.5], rng.uniform(0.01, 0.99, 8)])
            with jax.enable_x64(True):
                sig = np.asarray(scene.density(jnp.asarray(o[i][None] + u[:, None] * d[i][None])))
            np.testing.assert_array_equal(sig, sig[0])


def test_blob_breakpoints_bracket_each_blob():
    scene, _ = _scenes()["blobs"]
    o, d = _random_rays(16, seed=4)
    t, jump = (np.asarray(v) for v in exact_field(scene).breakpoints(None, o, d))
    assert t.shape == (16, 5 * 3) and not np.any(jump)
    tc = t.reshape(16, 5, 3)[:, 2]  # u = 0: the closest approach, where the density peaks
    for i in range(16):
        for g, p in enumerate(scene.primitives):
            x = o[i] + tc[i, g] * d[i]
            np.testing.assert_allclose(np.dot(np.linalg.solve(p.covariance(), x - p.center), d[i]), 0.0, atol=1e-5)  # fmt: skip


@pytest.mark.slow
def test_without_a_start_every_ray_that_meets_the_box_is_flagged():
    scene, params = _scenes()["default"]
    o, d = _random_rays(64, seed=5)
    o = np.concatenate([o, [[0.0, 0.0, 5.0]]])  # a ray that misses the box
    d = np.concatenate([d, [[1.0, 0.0, 0.0]]])
    r = Renderer(box_min=BOX[0], box_max=BOX[1], num_samples=8)
    out = render_to_tolerance(packed_field, params, r, o, d, 1e-3)
    near, far, _ = scene.ray_bounds(o, d)
    meets = np.asarray(far > near)
    assert not meets[-1] and meets.mean() > 0.9
    np.testing.assert_array_equal(out.unresolved, meets)
    np.testing.assert_array_equal(out.flagged, meets)
    np.testing.assert_array_equal(out.color[-1], np.zeros(3, np.float32))


@pytest.mark.slow
def test_occupied_cells_restrict_the_spacing_start():
    """``Start(spacing=h, skip_empty=True)`` with the scene's exact occupancy grid (no
    breakpoints): against the solver, within tol as the full spacing start, for fewer
    evaluations (empty runs are one interval each)."""
    scene, params = _scenes()["default"]
    o, d, gt = _truth("default", 300, 6)
    r = Renderer(box_min=BOX[0], box_max=BOX[1], num_samples=4)
    grid = occupancy.from_scene(scene, 24)
    outs = {}
    for skip in (False, True):
        start = Start(spacing=0.05, skip_empty=skip)
        out = render_to_tolerance(
            packed_field, params, r, o, d, 1e-2, start=start, grid=grid if skip else None,
            background=scene.background,
        )  # fmt: skip
        err = np.abs(np.asarray(out.color, np.float64) - gt).max(-1)
        assert np.mean((err <= 1e-2) | np.asarray(out.flagged)) >= 0.99, skip
        assert not np.any(out.unresolved)
        outs[skip] = float(np.mean(out.samples_used))
    assert outs[True] < 0.8 * outs[False], outs


def _rough_grid_field(seed=0):
    """A grid field whose tables are random at scale 1 and whose density head is 10x its
    initial scale (features at the finest cell, 3/32, everywhere; opacity ~0.4): a hard
    learned field of its resolution, with no training."""
    cfg = FieldConfig(encoding="hashgrid", grid_levels=2, grid_min_res=8, grid_max_res=32,
                      grid_log2_size=14, width=32, grid_init_scale=1.0, density_bias=0.0)  # fmt: skip
    params = init(jax.random.PRNGKey(seed), cfg)
    params["sigma"] = {"w": 10.0 * params["sigma"]["w"], "b": params["sigma"]["b"] - 1.0}
    return NeuralField(BOX[0], BOX[1]), params


@pytest.mark.slow
def test_learned_start_resolves_a_field_at_its_finest_scale():
    """``field_start`` (spacing = the finest grid cell) against the same field's 4096-sample
    uniform render: >= 99 % of rays within tol or flagged, with num_samples = 1; and the
    first partition itself (no refinement at tol 1e3) has an interval per finest cell."""
    field_fn, params = _rough_grid_field()
    h = field_fn.finest_scale(params)
    assert h == pytest.approx(3 / 32)
    o, d = _random_rays(128, seed=7)
    o, d = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
    ref = render_rays(field_fn, params, Renderer(BOX[0], BOX[1], num_samples=4096,
                      placement="midpoint"), o, d).color  # fmt: skip
    tol, r, start = 1e-3, Renderer(BOX[0], BOX[1], num_samples=1), field_start(field_fn, params)
    out = render_to_tolerance(field_fn, params, r, o, d, tol, start=start)
    err = np.abs(np.asarray(out.color) - np.asarray(ref)).max(-1)
    assert np.mean((err <= tol) | np.asarray(out.flagged)) >= 0.99, np.sort(err)[-5:]
    assert np.mean(err <= tol) >= 0.99 and not np.any(out.unresolved)
    first = render_to_tolerance(field_fn, params, r, o, d, 1e3, start=start)
    near, far = (np.asarray(v) for v in ray_bounds(r, o, d))
    assert int(first.rounds) == 0
    assert np.all(np.asarray(first.samples_used) >= 2 * np.ceil((far - near) / h) + 1)


@pytest.mark.slow
def test_finest_scale_of_the_encodings():
    f = NeuralField((-1.0, -2.0, -1.0), (1.0, 2.0, 3.0))  # shortest axis: 2
    pe = init(jax.random.PRNGKey(0), FieldConfig(num_freqs=6))
    assert f.finest_scale(pe) == pytest.approx(2 / 64)
    assert f.finest_scale(init(jax.random.PRNGKey(0), FieldConfig(num_freqs=0))) == 2.0
    grid = init(jax.random.PRNGKey(0), FieldConfig(encoding="hashgrid", grid_max_res=48))
    assert f.finest_scale(grid) == pytest.approx(2 / 48)
    with pytest.raises(ValueError, match="finest_scale"):
        field_start(packed_field, None)


@pytest.mark.slow
def test_a_start_larger_than_the_capacity_is_thinned_and_flagged():
    r, o, d = _slab_setup()
    p = slab(0.2, 0.7, 5.0)
    start = Start(spacing=0.01)  # ~110 intervals on the 1-long ray
    out = render_to_tolerance(slab_field, p, r, o, d, 1e-3, start=start, max_samples=41)
    assert bool(out.unresolved[0]) and bool(out.flagged[0])
    assert int(out.samples_used[0]) == 41
    roomy = render_to_tolerance(slab_field, p, r, o, d, 1e-3, start=start)
    assert not np.any(roomy.unresolved) and int(roomy.samples_used[0]) > 200


def slab_breakpoints(params, origins, directions):
    """The slab's faces along each ray (jumps), for ``Start(breakpoints=...)``."""
    dz = directions[..., 2]
    ok = jnp.abs(dz) > 0
    t = jnp.stack([(params[0] - origins[..., 2]) / jnp.where(ok, dz, 1.0),
                   (params[1] - origins[..., 2]) / jnp.where(ok, dz, 1.0)], -1)  # fmt: skip
    t = jnp.where(ok[..., None] & (t > 0), t, jnp.inf)
    return t, jnp.ones(t.shape, bool)


@pytest.mark.slow
def test_one_sided_values_at_breakpoints_make_a_slab_exact():
    """Breakpoints at the faces: each fencepost at a jump carries both one-sided values, so
    the piecewise-constant slab is rendered exactly (float64) without refinement, for 2 n + 1
    evaluations plus one per face."""
    with jax.enable_x64(True):
        r, o, d = _slab_setup("constant", jnp.float64)
        start = Start(breakpoints=slab_breakpoints)
        for rule in ("constant", "linear"):
            rr = dataclasses.replace(r, rule=rule)
            for lo in (0.3, 0.55, 0.81):
                p = slab(lo, lo + 0.0001, 30.0, jnp.float64)  # far thinner than an interval
                out = render_to_tolerance(slab_field, p, rr, o, d, 1e-9, start=start,
                                          background=BG)  # fmt: skip
                err = np.abs(np.asarray(out.color[0]) - slab_exact(p, BG)).max()
                assert err <= 1e-12 and int(out.rounds) == 0, (rule, lo, err)
                assert int(out.samples_used[0]) == 2 * 10 + 1 + 2
                assert not np.any(out.flagged)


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


@pytest.mark.slow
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
            out = render_to_tolerance(slab_field, p, r, o, d, 1e3, start=DECLARED, background=BG)
            err = np.abs(np.asarray(out.color[0]) - slab_exact(p, BG)).max()
            assert out.color.dtype == jnp.float64 and int(out.rounds) == 0
            ratios.append(err / float(out.error_estimate[0]))
        assert max(ratios) <= 1.0 and min(ratios) > 0.02, (min(ratios), max(ratios))
        for tol in (1e-3, 1e-6):
            p = slab(0.123, 0.456, 3.0, jnp.float64)
            out = render_to_tolerance(slab_field, p, r, o, d, tol, start=DECLARED, background=BG)
            err = np.abs(np.asarray(out.color[0]) - slab_exact(p, BG)).max()
            assert not bool(out.flagged[0]) and err <= tol, (tol, err)
            assert int(out.samples_used[0]) < 200  # only the two faces are refined
            assert int(out.samples_used[1]) == 3 and float(out.error_estimate[1]) == 0.0


@pytest.mark.slow
def test_linear_rule_without_refinement_is_the_uniform_grid():
    """With nothing to refine, the linear rule's answer is ``render_rays`` with 2 n intervals
    (the fenceposts and midpoints are that grid). Float64, sharing the bound test's program."""
    with jax.enable_x64(True):
        r, o, d = _slab_setup("linear", jnp.float64)
        p = slab(0.123, 0.456, 3.0, jnp.float64)
        out = render_to_tolerance(slab_field, p, r, o, d, 1e3, start=DECLARED, background=BG)
        ref = render_rays(
            slab_field, p, dataclasses.replace(r, num_samples=16), o, d, background=BG
        )
        assert int(out.rounds) == 0 and np.asarray(out.samples_used).tolist() == [17, 3]
        np.testing.assert_allclose(out.color, ref.color, atol=1e-12)
        np.testing.assert_allclose(out.opacity, ref.opacity, atol=1e-12)


@pytest.mark.slow
def test_homogeneous_and_empty_rays_need_no_refinement():
    r, o, d = _slab_setup()
    p = slab(-10.0, 10.0, 0.7)  # fills the box: exact for both rules
    out = render_to_tolerance(slab_field, p, r, o, d, 1e-6, start=DECLARED, background=BG)
    a = np.exp(-0.7)
    np.testing.assert_allclose(out.color[0], np.asarray(RGB) * (1 - a) + np.asarray(BG) * a, atol=1e-6)  # fmt: skip
    np.testing.assert_array_equal(out.color[1], np.asarray(BG, np.float32))  # missed: exactly
    assert int(out.rounds) == 0 and np.asarray(out.samples_used).tolist() == [17, 3]
    assert np.all(np.asarray(out.error_estimate) <= 1e-6) and not np.any(out.flagged)


@pytest.mark.slow
def test_flags_rays_that_hit_max_samples_or_run_out_of_rounds():
    r, o, d = _slab_setup()
    p = slab(0.1234, 0.4567, 3.0)  # semi-transparent: the faces move the colour
    out = render_to_tolerance(
        slab_field, p, r, o, d, 1e-5, start=DECLARED, max_samples=25, background=BG
    )
    assert bool(out.flagged[0]) and float(out.error_estimate[0]) > 1e-5
    assert int(out.samples_used[0]) == 25
    assert not bool(out.flagged[1]) and int(out.samples_used[1]) == 3
    few = render_to_tolerance(
        slab_field, p, r, o, d, 1e-5, start=DECLARED, max_rounds=2, background=BG
    )
    assert bool(few.flagged[0]) and int(few.rounds) == 2
    enough = render_to_tolerance(slab_field, p, r, o, d, 1e-5, start=DECLARED, background=BG)
    assert not np.any(enough.flagged) and int(enough.rounds) > 2
    err = np.abs(np.asarray(enough.color[0]) - slab_exact(p, BG)).max()
    assert err <= 1e-5


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_extreme_densities_finite(dtype):
    with jax.enable_x64(dtype == jnp.float64):
        r, o, d = _slab_setup("constant", dtype)
        for sigma in (0.0, 1e-30, 1.0, 1e10, 1e30):
            p = slab(0.3, 0.6, sigma, dtype)
            out = render_to_tolerance(slab_field, p, r, o, d, 1e-3, start=DECLARED, background=BG)
            for leaf in (out.color, out.depth, out.opacity, out.error_estimate):
                assert leaf.dtype == dtype and np.all(np.isfinite(np.asarray(leaf))), sigma
            assert float(out.opacity[0]) <= 1.0 + 1e-6
            if sigma >= 1e10:  # opaque: the face's position does not change the colour
                np.testing.assert_allclose(out.color[0], RGB, atol=1e-5)
            elif sigma > 0:
                err = np.abs(np.asarray(out.color[0]) - slab_exact(p, BG)).max()
                assert err <= 1e-3, (sigma, err)


@pytest.mark.slow
def test_render_image_to_tolerance_shapes():
    r, _, _ = _slab_setup()
    cam = Camera.from_fov(5, 3, 0.6)
    c2w = look_at((0.3, -3.0, 0.5), (0.0, 0.0, 0.5))
    p = slab(0.2, 0.7, 5.0)
    out = render_image_to_tolerance(slab_field, p, r, cam, c2w, 1e-3, start=DECLARED, chunk=2)
    assert isinstance(out, AdaptiveOutput)
    assert out.color.shape == (3, 5, 3) and out.samples_used.shape == (3, 5)
    assert out.flagged.dtype == bool and np.all(out.samples_used >= 3)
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
    with pytest.raises(ValueError, match="adaptive.Start"):
        render_to_tolerance(f, p, r, o, d, 1e-3, start=0.1)
    with pytest.raises(ValueError, match="skip_empty"):
        render_to_tolerance(f, p, r, o, d, 1e-3, start=Start(), grid=occupancy.init(*BOX, 4))
    with pytest.raises(ValueError, match="skip_empty"):
        render_to_tolerance(f, p, r, o, d, 1e-3, start=Start(spacing=0.1, skip_empty=True))
    for bad in (0.0, -1.0, "1"):
        with pytest.raises(ValueError, match="spacing"):
            Start(spacing=bad)
    with pytest.raises(ValueError, match="finite spacing"):
        Start(skip_empty=True)
    with pytest.raises(ValueError, match="breakpoints"):
        Start(breakpoints=3)
    with pytest.raises(ValueError, match=r"expected both \[2, B\]"):
        render_to_tolerance(f, p, r, o, d, 1e-3, start=Start(breakpoints=_bad_breakpoints))
    z = jnp.zeros((4, 3))
    with pytest.raises(ValueError, match="sig_m"):
        interval_errors("constant", jnp.zeros((4,)), jnp.zeros((4,)), z, jnp.zeros((4,)), z,
                        jnp.zeros(3))  # fmt: skip


def _bad_breakpoints(params, origins, directions):
    return jnp.zeros((3,)), jnp.zeros((3,), bool)
