"""Occupancy grid and empty-space skipping, checked against the exact scenes.

References that cannot share the grid's bugs: membership of points drawn inside each
primitive with numpy formulas of its own (not ``PackedScene``), cell indices computed in
numpy, and the renderer without skipping at the same candidate spacing in float64.
"""

import dataclasses
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol import config as C
from nerfvol import occupancy as O
from nerfvol import testing as NT
from nerfvol import train as T
from nerfvol.rays import camera_rays
from nerfvol.render import Renderer, render_rays, render_rays_jit
from nerfvol.resolve import resolve
from nerfvol.sampling import thin_occupied
from nerfvol.scenes import (
    Box,
    Ellipsoid,
    GaussianBlob,
    Rig,
    Scene,
    Shell,
    Sphere,
    euler_xyz,
    exact_field,
    load_scene,
    scene_files,
    solve,
)
from nerfvol.scenes.primitives import FAMILIES

ROOT = Path(__file__).resolve().parents[1]
SCENE_FILES = scene_files(ROOT / "synthetic_scenes")
BLOB_THRESHOLD = 0.02  # density threshold of the blob scenes' exact grids (1/length)


# ----------------------------------------------------------------------------- the state


@pytest.mark.slow
def test_fresh_grid_is_full_and_outside_is_empty():
    g = O.init((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), 8)
    assert g.occupied.shape == (8, 8, 8) and bool(jnp.all(g.occupied))
    x = jnp.array([[0.0, 0.0, 0.0], [0.999, -0.999, 0.5], [1.2, 0.0, 0.0], [0.0, 0.0, -1.01]])
    assert np.asarray(O.occupied(g, x)).tolist() == [True, True, False, False]


@pytest.mark.parametrize("bad", [0, 2000, 3.5])
def test_bad_resolution_is_a_clear_error(bad):
    with pytest.raises(ValueError, match="resolution"):
        O.init((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), bad)


def test_bad_inputs_are_clear_errors():
    with pytest.raises(ValueError, match="max > min"):
        O.init((0.0, 0.0, 0.0), (1.0, 0.0, 1.0), 4)
    g = O.init((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), 4)
    with pytest.raises(ValueError, match=r"\[\.\.\., 3\]"):
        O.occupied(g, jnp.zeros((5, 2)))
    with pytest.raises(ValueError, match="threshold"):
        O.UpdateRule(step_size=0.1, threshold=1.0)
    with pytest.raises(ValueError, match="step_size"):
        O.UpdateRule(step_size=0.0)


def _ball_field(center, radius, inside, outside=0.0):
    """A field (hashable, module-level shape) whose density is ``inside`` in a ball."""

    @dataclasses.dataclass(frozen=True)
    class Ball:
        def __call__(self, params, x, d):
            r2 = jnp.sum(
                jnp.square(x - jnp.broadcast_to(jnp.asarray(center, x.dtype), x.shape)), axis=-1
            )
            sigma = jnp.where(r2 < radius**2, inside, outside).astype(x.dtype)
            return sigma, jnp.zeros(x.shape, x.dtype)

    return Ball()


@pytest.mark.slow
def test_update_learns_the_ball_after_warmup_and_not_before():
    field = _ball_field((0.2, -0.1, 0.0), 0.5, 50.0)
    rule = O.UpdateRule(step_size=0.05, threshold=0.01, warmup=10)
    g = O.init((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), 16)
    g = O.update(g, jax.random.key(0), field, None, 0, rule)
    assert bool(jnp.all(g.occupied))  # warm-up: every cell counts
    key = jax.random.key(1)
    for i in range(8):  # jittered points: the running max finds the ball's boundary cells
        g = O.update(g, jax.random.fold_in(key, i), field, None, 10 + i, rule)
    centers = (np.stack(np.meshgrid(*(np.arange(16),) * 3, indexing="ij"), -1) + 0.5) / 8 - 1
    dist = np.linalg.norm(centers - np.array([0.2, -0.1, 0.0]), axis=-1)
    occ = np.asarray(g.occupied)
    half_diag = math.sqrt(3) / 16
    assert occ[dist < 0.5 - half_diag].all()  # cells wholly inside the ball
    assert not occ[dist > 0.5 + half_diag].any()  # cells wholly outside
    assert 0.02 < occ.mean() < 0.2


@pytest.mark.slow
def test_update_decays_and_samples_a_subset():
    field = _ball_field((0.0, 0.0, 0.0), 10.0, 4.0)  # density 4 everywhere
    g = O.init((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), 8)
    g = g._replace(density=jnp.full((8, 8, 8), 100.0))
    rule = O.UpdateRule(step_size=0.1, decay=0.5, fraction=0.1, warmup=0)
    g2 = O.update(g, jax.random.key(3), field, None, 5, rule)
    d = np.asarray(g2.density)
    assert set(np.unique(d).tolist()) == {50.0}  # decayed max(100 * 0.5, 4) everywhere
    g = g._replace(density=jnp.zeros((8, 8, 8)))
    d = np.asarray(O.update(g, jax.random.key(3), field, None, 5, rule).density)
    n_hit = int(np.sum(d == 4.0))
    assert np.all((d == 0.0) | (d == 4.0)) and 0 < n_hit <= math.ceil(0.1 * 512)


@pytest.mark.slow
def test_grid_is_never_empty_even_for_tiny_densities():
    """While no cell exceeds sigma_th the field has not committed anywhere: every cell counts."""
    rule = O.UpdateRule(step_size=0.05, warmup=0)
    g = O.init((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), 8)
    tiny = _ball_field((0.3, 0.3, 0.3), 0.4, 2e-7, 1e-7)  # far below sigma_th = 0.2
    assert bool(jnp.all(O.update(g, jax.random.key(0), tiny, None, 100, rule).occupied))
    zero = _ball_field((0.0, 0.0, 0.0), 0.1, 0.0)
    assert bool(jnp.all(O.update(g, jax.random.key(0), zero, None, 100, rule).occupied))
    some = _ball_field((0.3, 0.3, 0.3), 0.4, 1.0, 1e-7)  # above sigma_th in the ball only
    g1 = O.update(g, jax.random.key(0), some, None, 100, rule)
    assert 0 < int(jnp.sum(g1.occupied)) < 100
    assert bool(O.occupied(g1, jnp.array([0.3, 0.3, 0.3])))


def test_non_finite_density_keeps_the_cell():
    field = _ball_field((0.0, 0.0, 0.0), 0.8, jnp.nan)
    g = O.update(
        O.init((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), 4),
        jax.random.key(0),
        field,
        None,
        99,
        O.UpdateRule(step_size=0.1, warmup=0),
    )
    assert bool(O.occupied(g, jnp.zeros(3)))
    assert not bool(O.occupied(g, jnp.full(3, 0.9)))  # density 0 there


# ----------------------------------------------------------------------------- the exact grid


def _inside(p, x):
    """Membership of points x [N, 3] in a primitive, from its own fields (numpy)."""
    c = np.asarray(p.center)
    if isinstance(p, Sphere):
        return np.linalg.norm(x - c, axis=-1) < p.radius
    if isinstance(p, Box):
        return np.all(np.abs(x - c) < 0.5 * np.asarray(p.size), axis=-1)
    if isinstance(p, Ellipsoid):
        loc = (x - c) @ np.asarray(p.rotation)  # R^T (x - c), row form
        return np.sum(np.square(loc / np.asarray(p.radii)), axis=-1) < 1.0
    if isinstance(p, Shell):
        r = np.linalg.norm(x - c, axis=-1)
        return (r > p.inner_radius) & (r < p.outer_radius)
    raise TypeError(p)


def _points_in(p, rng, n=20000, threshold=0.0):
    """Points where primitive p alone has density > threshold: uniform in its box plus
    points just inside its surface (where a cell test is most likely to be wrong)."""
    if isinstance(p, GaussianBlob):
        q_max = -2.0 * math.log(threshold / p.sigma)  # sigma exp(-q / 2) > threshold
        z = rng.normal(size=(n, 3))
        z *= (math.sqrt(q_max) * rng.uniform(0.0, 1.0, (n, 1)) ** (1 / 3)) / np.linalg.norm(
            z, axis=-1, keepdims=True
        )
        R = np.asarray(p.rotation)
        return np.asarray(p.center) + (z * np.asarray(p.std)) @ R.T
    lo, hi = p.aabb() if not isinstance(p, Ellipsoid) else p.aabb()
    x = rng.uniform(lo, hi, (n, 3))
    if isinstance(p, Sphere | Shell):
        r_out = p.radius if isinstance(p, Sphere) else p.outer_radius
        u = rng.normal(size=(n, 3))
        u /= np.linalg.norm(u, axis=-1, keepdims=True)
        x = np.concatenate([x, np.asarray(p.center) + u * r_out * (1 - 1e-9)])
        if isinstance(p, Shell):
            x = np.concatenate([x, np.asarray(p.center) + u * p.inner_radius * (1 + 1e-9)])
    return x[_inside(p, x)]


def _cell_of(scene, r, x):
    lo, hi = (np.asarray(b, np.float64) for b in scene.bounds)
    return np.clip(np.floor((x - lo) / (hi - lo) * r).astype(int), 0, r - 1)


TRICKY = Scene(
    primitives=[
        Sphere((0.25, 0.25, 0.25), 0.01, 5.0, (1, 0, 0)),  # much smaller than a cell, on a corner
        Shell((-0.3, 0.2, -0.1), 0.5, 0.505, 9.0, (0, 1, 0)),  # far thinner than a cell
        Ellipsoid(
            (0.1, -0.4, 0.3),
            (0.6, 0.03, 0.2),
            1.0,
            (0, 0, 1),
            tuple(map(tuple, euler_xyz((30, 50, -20)))),
        ),
        Box((0.75, 0.75, -0.75), (0.02, 0.3, 0.02), 3.0, (1, 1, 0)),
        Sphere((0.0, 0.0, 0.0), 0.2, 0.0, (1, 1, 1)),  # sigma 0: never occupies anything
    ],
    bounds=((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)),
)


@pytest.mark.slow
@pytest.mark.parametrize("resolution", [8, 64])
def test_exact_grid_has_no_false_negatives_on_tricky_primitives(resolution):
    scene = TRICKY
    g = O.from_scene(scene, resolution)
    occ = np.asarray(g.occupied)
    rng = np.random.default_rng(resolution)
    for p in scene.primitives:
        x = _points_in(p, rng)
        assert len(x) > 100
        ijk = _cell_of(scene, resolution, x)
        if p.sigma > 0:
            assert occ[ijk[:, 0], ijk[:, 1], ijk[:, 2]].all(), p
            assert bool(jnp.all(O.occupied(g, jnp.asarray(x, jnp.float32)))), p
    # ... and it is not the trivial all-occupied answer.
    assert occ.mean() < (0.2 if resolution == 64 else 0.7)


@pytest.mark.slow
@pytest.mark.parametrize("path", SCENE_FILES, ids=lambda p: p.stem)
def test_exact_grid_of_every_shipped_scene_has_no_false_negatives(path):
    scene = load_scene(path)
    th = BLOB_THRESHOLD if scene.has_blobs else 0.0
    r = 64
    g = O.from_scene(scene, r, th)
    occ = np.asarray(g.occupied)
    rng = np.random.default_rng(0)
    for p in scene.primitives:
        if p.sigma <= th:
            continue
        x = _points_in(p, rng, threshold=th)
        lo, hi = (np.asarray(b) for b in scene.bounds)
        x = x[np.all((x >= lo) & (x <= hi), axis=-1)]
        ijk = _cell_of(scene, r, x)
        assert occ[ijk[:, 0], ijk[:, 1], ijk[:, 2]].all(), p
    if scene.has_blobs:  # the summed density of all blobs, at random points of the box
        lo, hi = (np.asarray(b) for b in scene.bounds)
        x = rng.uniform(lo, hi, (200_000, 3))
        sig = np.asarray(scene.density(jnp.asarray(x, jnp.float32)))
        ijk = _cell_of(scene, r, x[sig > th])
        assert occ[ijk[:, 0], ijk[:, 1], ijk[:, 2]].all()


@pytest.mark.parametrize("path", SCENE_FILES, ids=lambda p: p.stem)
def test_exact_bound_on_each_primitives_cells_equals_the_whole_grid_bound(path):
    """cell_density_bound bounds each primitive on the cells its box reaches only: bit for bit
    the sum of every family's terms over the whole grid (the unblocked computation)."""
    scene = load_scene(path)
    r = 48
    lo, hi = (np.asarray(b, np.float64) for b in scene.bounds)
    size = (hi - lo) / r
    i = np.stack(np.meshgrid(*(np.arange(r),) * 3, indexing="ij"), axis=-1)
    c_lo, c_hi = lo + (i - 1e-3) * size, lo + (i + 1 + 1e-3) * size
    whole = np.zeros((r, r, r))
    for f in FAMILIES.values():
        for term in f.cell_terms(scene.packed.groups[f.name], c_lo, c_hi):
            whole += term
    np.testing.assert_array_equal(O.cell_density_bound(scene, r), whole)
    assert whole.max() > 0


def _rays(scene, n, seed=0):
    cam = scene.rig.camera()
    r = camera_rays(cam, scene.rig.poses("test")[seed % len(scene.rig.poses("test"))])
    o = np.array(r.origins, np.float64).reshape(-1, 3)
    d = np.array(r.directions, np.float64).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    near, far, hit = (np.asarray(a) for a in scene.ray_bounds(o, d))
    idx = np.random.default_rng(seed).choice(np.nonzero(hit)[0], n, replace=False)
    return o[idx], d[idx], far[idx] - near[idx]


@pytest.mark.slow
@pytest.mark.parametrize("path", SCENE_FILES, ids=lambda p: p.stem)
def test_exact_grid_renders_the_same_colour_with_fewer_evaluations(path):
    """Same candidates (M = 256), float64: piecewise-constant scenes to 1e-6, blob scenes
    within 1 - exp(-threshold * ray length) per channel; the fraction evaluated is measured."""
    scene = load_scene(path)
    th = BLOB_THRESHOLD if scene.has_blobs else 0.0
    m = 256
    with jax.enable_x64(True):
        g = O.from_scene(scene, 64, th, jnp.float64)
        o, d, length = _rays(scene, 256)
        o, d = jnp.asarray(o), jnp.asarray(d)
        base = dict(
            box_min=tuple(scene.bounds[0]),
            box_max=tuple(scene.bounds[1]),
            background=tuple(scene.background),
        )
        field = exact_field(scene)
        full = render_rays_jit(field, None, Renderer(**base, num_samples=m), o, d)
        skip = Renderer(**base, num_samples=m, skip_candidates=m)
        out = render_rays_jit(field, None, skip, o, d, grid=g)
        t, _ = out.t, None
        s = 0.5 * (t[..., 1:] + t[..., :-1])
        occ = O.occupied(g, o[:, None, :] + s[..., None] * d[:, None, :])
        fraction = float(jnp.mean(occ))
        err = np.abs(np.asarray(out.color - full.color))
        if scene.has_blobs:
            bound = -np.expm1(-th * length)
            assert np.all(err <= bound[:, None] + 1e-12), (err.max(), bound.max())
            assert bound.max() < 0.1  # a bound that says something
        else:
            assert err.max() <= 1e-6, err.max()
        # The packed budget (half the candidates per ray on average) gives the same answer
        # wherever the occupied candidates fit in it.
        if fraction < 0.5:
            packed = Renderer(**base, num_samples=m // 2, skip_candidates=m, skip_packing="batch")
            out_p = render_rays_jit(field, None, packed, o, d, grid=g)
            assert float(jnp.max(jnp.abs(out_p.color - out.color))) <= 1e-12
    print(
        f"{scene.name}: {fraction:.3f} of the candidates evaluated, max colour error {err.max():.2e}"
    )
    expected_small = {"default": 0.5, "shell": 0.5, "solid": 0.5}
    if scene.name in expected_small:
        assert fraction < expected_small[scene.name]


@pytest.mark.slow
def test_exact_grid_with_true_field_matches_the_exact_solver_on_grazing_rays():
    """Rays tangent to the tiny sphere and along the thin shell: skipping loses nothing
    (the skipped render equals the unskipped one to 1e-12), and both are near the solver."""
    scene = TRICKY
    with jax.enable_x64(True):
        g = O.from_scene(scene, 32, 0.0, jnp.float64)
        y = np.linspace(0.25 - 0.0101, 0.25 + 0.0101, 33)
        o = np.stack([np.full_like(y, -3.0), y, np.full_like(y, 0.25)], -1)
        d = np.broadcast_to(np.array([1.0, 0.0, 0.0]), o.shape)
        base = dict(box_min=(-1.0,) * 3, box_max=(1.0,) * 3)
        field = exact_field(scene)
        m = 1024
        full = render_rays_jit(field, None, Renderer(**base, num_samples=m), o, d)
        skip = Renderer(**base, num_samples=m, skip_candidates=m)
        out = render_rays_jit(field, None, skip, o, d, grid=g)
        assert float(jnp.max(jnp.abs(out.color - full.color))) <= 1e-12
        exact = solve(scene, o, d)
        assert np.sum(exact.opacity > 1e-3) >= 10  # the rays do graze the tiny sphere
        assert np.max(np.abs(np.asarray(out.color) - exact.color)) < 2e-2  # quadrature error


# ----------------------------------------------------------------------------- thinning


@pytest.mark.slow
def test_thinning_covers_every_occupied_candidate_with_the_budget():
    mask = jax.random.uniform(jax.random.key(0), (64, 200)) < jnp.linspace(0.0, 1.0, 64)[:, None]
    for k in (1, 7, 50, 200):
        for key in (None, jax.random.key(1)):
            slot, rep, kept = (np.asarray(a) for a in thin_occupied(key, mask, k))
            m = np.asarray(mask)
            c = m.sum(-1)
            assert np.array_equal(kept, np.minimum(c, k))
            assert np.array_equal(rep.sum(-1), kept) and not (rep & ~m).any()
            for i in range(64):
                s = slot[i][m[i]]
                assert np.all(np.diff(s) >= 0) and (
                    s.size == 0 or (s.min() == 0 and s.max() == kept[i] - 1)
                )
                # exactly one representative per slot, and the slot of a representative is its own
                assert np.array_equal(np.sort(slot[i][rep[i]]), np.arange(kept[i]))
                if c[i] <= k:
                    assert np.array_equal(s, np.arange(c[i]))  # everything evaluated
                else:  # evenly spread: a slot stands for about c / k candidates (the end
                    # slots also for those beyond the first / last representative)
                    n = np.bincount(s)
                    assert n[1:-1].max(initial=0) <= math.ceil(c[i] / k) + 1
                    assert n.max() <= math.ceil(1.5 * c[i] / k) + 1


@pytest.mark.slow
def test_thinned_budget_converges_to_the_denserender_rays_jit():
    """More occupied candidates than the budget: the colour approaches the unthinned one as
    the budget grows (it never drops matter), per ray and with the batch budget."""
    scene = load_scene(ROOT / "synthetic_scenes/default.toml")
    g = O.from_scene(scene, 32)
    o, d, _ = _rays(scene, 128, seed=1)
    o, d = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
    base = dict(box_min=tuple(scene.bounds[0]), box_max=tuple(scene.bounds[1]))
    field = exact_field(scene)
    m = 128
    ref = render_rays_jit(
        field, None, Renderer(**base, num_samples=m, skip_candidates=m), o, d, grid=g
    )

    def rmse(k, packing="ray"):
        r = Renderer(**base, num_samples=k, skip_candidates=m, skip_packing=packing)
        out = render_rays_jit(field, None, r, o, d, grid=g)
        return float(jnp.sqrt(jnp.mean(jnp.square(out.color - ref.color))))

    errs = [rmse(k) for k in (4, 16, 64)]
    assert errs[0] > errs[1] > errs[2] and errs[2] < 0.01, errs
    assert rmse(16, "batch") < errs[0]


# ----------------------------------------------------------------------------- rendering API


def test_renderer_checks_the_grid_and_the_options():
    box = dict(box_min=(-1.0,) * 3, box_max=(1.0,) * 3)
    o, d = jnp.array([[0.0, 0.0, -3.0]]), jnp.array([[0.0, 0.0, 1.0]])
    field = exact_field(TRICKY)
    with pytest.raises(ValueError, match="needs grid"):
        render_rays(field, None, Renderer(**box, num_samples=8, skip_candidates=32), o, d)
    with pytest.raises(ValueError, match="grid"):
        render_rays(field, None, Renderer(**box), o, d, grid=O.init((-1.0,) * 3, (1.0,) * 3, 4))
    with pytest.raises(ValueError, match="skip_candidates"):
        Renderer(**box, num_samples=64, skip_candidates=32)
    with pytest.raises(ValueError, match="rule 'constant'"):
        Renderer(**box, num_samples=8, skip_candidates=32, rule="linear")
    with pytest.raises(ValueError, match="skip_packing"):
        Renderer(**box, num_samples=8, skip_candidates=32, skip_packing="segments")


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_skipping_gradients_are_finite_at_extreme_densities(dtype):
    """Densities 0 .. 1e30 in occupied cells, a skipped neighbourhood, empty rays."""
    with jax.enable_x64(dtype == jnp.float64):
        g = O.init((-1.0,) * 3, (1.0,) * 3, 4)
        g = g._replace(occupied=g.occupied.at[:2].set(False))  # half the box skipped
        o = jnp.asarray([[-3.0, 0.1, 0.2], [0.3, -3.0, 0.1], [5.0, 5.0, 5.0]], dtype)
        d = jnp.asarray([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], dtype)
        r = Renderer(box_min=(-1.0,) * 3, box_max=(1.0,) * 3, num_samples=8, skip_candidates=64)

        @dataclasses.dataclass(frozen=True)
        class Scaled:
            def __call__(self, params, x, d):
                sig = params * jnp.ones(x.shape[:-1], x.dtype)
                return sig, jnp.full(x.shape, 0.5, x.dtype)

        @jax.jit
        def value_and_grad(p):
            def loss(p):
                out = render_rays(Scaled(), p, r, o, d, jax.random.key(0), grid=g)
                return jnp.sum(out.color) + jnp.sum(out.depth)

            return jax.value_and_grad(loss)(p)

        for sigma in (0.0, 1e-30, 1.0, 1e10, 1e30):
            v, gr = value_and_grad(jnp.asarray(sigma, dtype))
            assert np.isfinite(float(v)) and np.isfinite(float(gr)), sigma


# ----------------------------------------------------------------------------- training

TRAIN_SCENE = Scene(
    primitives=[Sphere((0.0, 0.0, 0.0), 0.5, 8.0, (0.8, 0.3, 0.2))],
    background=(0.1, 0.1, 0.1),
    bounds=((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)),
    rig=Rig(train=4, val=0, test=1, width=16, height=16, fov_x_deg=40.0, radius=3.0),
)
TINY = C.apply_overrides(
    C.Config(),
    [
        "field.encoding=frequency",
        "field.width=32",
        "field.depth=2",
        "field.num_freqs=3",
        "sampling.num_samples=8",
        "sampling.skip=grid",
        "sampling.skip_candidates=32",
        "sampling.grid_resolution=16",
        "sampling.grid_update_every=4",
        "sampling.grid_warmup=20",
        "train.batch_rays=128",
        "optim.warmup_steps=5",
        "optim.lr=2e-2",
    ],
)


def _split(scene, which="train"):
    """The exact views of one split (``nerfvol.testing.exact_views``, memoised)."""
    return NT.exact_views(scene, which)


def test_skip_config_resolves_and_refuses_what_it_cannot_do():
    r, _ = resolve(C.Config(), TRAIN_SCENE)  # auto: skipping, by measurement
    assert r.skip and r.skip_candidates == 4 * r.num_samples
    r, _ = resolve(C.apply_overrides(C.Config(), ["sampling.skip=grid"]), TRAIN_SCENE)
    assert r.skip and r.skip_candidates == 4 * r.num_samples
    assert not resolve(C.apply_overrides(C.Config(), ["sampling.skip=none"]), TRAIN_SCENE)[0].skip
    assert not resolve(C.apply_overrides(C.Config(), ["sampling.rule=linear"]), TRAIN_SCENE)[0].skip
    with pytest.raises(C.ConfigError, match="skip"):
        resolve(
            C.apply_overrides(C.Config(), ["sampling.skip=grid", "sampling.num_fine=8"]),
            TRAIN_SCENE,
        )
    with pytest.raises(C.ConfigError, match="skip_candidates"):
        resolve(
            C.apply_overrides(C.Config(), ["sampling.skip=grid", "sampling.skip_candidates=8"]),
            TRAIN_SCENE,
        )
    with pytest.raises(C.ConfigError, match="allowed"):
        C.apply_overrides(C.Config(), ["sampling.skip=maybe"])


def test_auto_skipping_follows_the_scenes_faint_matter():
    """auto: skipping, except on a scene whose faint matter (density below the grid's
    threshold: a faint primitive, a Gaussian blob's tails) could change a colour by more than
    the tolerance: the fog scene's 1e-2 box and the blob scenes, not the mixed scene's 1e-3
    haze. skip = "grid" overrides."""
    cfg = C.load(ROOT / "configs/default.toml")
    assert cfg.sampling.skip == "auto"
    skips = {
        name: resolve(cfg, load_scene(ROOT / f"synthetic_scenes/{name}.toml"))[0].skip
        for name in ("default", "fog", "mixed", "shell", "blobs", "solid")
    }
    expected = {"default": True, "fog": False, "mixed": True, "shell": True, "blobs": False}
    assert skips == {**expected, "solid": True}
    fog = load_scene(ROOT / "synthetic_scenes/fog.toml")
    assert resolve(C.apply_overrides(cfg, ["sampling.skip=grid"]), fog)[0].skip
    # A tighter grid threshold (lower sigma_th) keeps the fog: skipping is safe again.
    assert resolve(C.apply_overrides(cfg, ["sampling.grid_threshold=1e-4"]), fog)[0].skip


def _train(cfg, steps, test_split=None):
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, steps=steps))
    su = T.setup(cfg, TRAIN_SCENE, _split(TRAIN_SCENE), test_split)
    first = su.state.grid is not None and bool(jnp.all(su.state.grid.occupied))  # (donated)
    state, losses = su.state, []
    for _ in range(steps):
        state, m = su.step(state, su.data)
        losses.append(float(m["mse"]))
    assert np.isfinite(losses).all()
    return su, first, state, -10 * np.log10(np.mean(losses[-20:])), -10 * np.log10(losses[0])


@pytest.mark.slow
def test_training_with_a_learned_grid_converges_and_never_starts_empty():
    """A fresh run starts from a full grid and learns the sphere; the learned grid then skips
    most of the box, its false negatives (cells the sphere barely touches, where a jittered
    point rarely lands) are few and cost the exact field little colour."""
    su, first, state, psnr, _ = _train(TINY, 200, _split(TRAIN_SCENE, "test"))
    assert su.renderer.skip and first  # a fresh grid: every cell occupied
    assert psnr > 24.0, psnr
    occ = np.asarray(state.grid.occupied)
    assert occ.mean() < 0.5  # it learned to skip
    exact = O.from_scene(TRAIN_SCENE, 16, 0.0)
    fn = O.false_negatives(state.grid, exact)
    print(f"\ntrain PSNR {psnr:.1f}, occupied {occ.mean():.3f}, false negatives {fn}")
    assert fn <= 0.1 * int(jnp.sum(exact.occupied)), fn
    o, d, _ = _rays(TRAIN_SCENE, 200)
    o, d = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
    field = exact_field(TRAIN_SCENE)
    dense = dataclasses.replace(su.renderer, num_samples=su.renderer.skip_candidates)
    ref = render_rays_jit(field, None, dense, o, d, grid=exact)
    lrn = render_rays_jit(field, None, dense, o, d, grid=state.grid)
    assert float(jnp.sqrt(jnp.mean(jnp.square(lrn.color - ref.color)))) < 0.02
    # Evaluation renders through the training grid it is given, and the run's own evaluation
    # (experiment.report) gives it state.grid.
    assert su.evaluate(state.params, grid=state.grid)["test_psnr"] > 24.0


def _without_skipping(cfg):
    """``cfg`` with ``skip = "none"`` and its skipping keys back at their defaults (set, they
    would have no effect: a ConfigError)."""
    base = C.Config().sampling
    keys = {k: getattr(base, k) for k in C.SamplingConfig.SKIP_KEYS}
    return dataclasses.replace(cfg, sampling=dataclasses.replace(cfg.sampling, skip="none", **keys))


@pytest.mark.slow
def test_tiny_initial_densities_still_converge_with_skipping():
    """density_bias -12 (initial sigma ~ 6e-6): the run with the grid keeps learning, close
    to the same run without skipping (the grid counts every cell until the field commits)."""
    tiny = C.apply_overrides(TINY, ["field.density_bias=-12.0"])
    _, _, state, psnr_skip, psnr0 = _train(tiny, 300)
    _, _, _, psnr_none, _ = _train(_without_skipping(tiny), 300)
    print(f"\ntiny init: {psnr0:.1f} -> {psnr_skip:.1f} dB with the grid, {psnr_none:.1f} without")
    assert psnr_skip > psnr0 + 3.0
    assert psnr_skip > psnr_none - 2.0
    assert 0 < int(jnp.sum(state.grid.occupied)) < state.grid.occupied.size


@pytest.mark.slow
def test_skipping_step_does_not_recompile():
    cfg = dataclasses.replace(TINY, train=dataclasses.replace(TINY.train, steps=40))
    su = T.setup(cfg, TRAIN_SCENE, _split(TRAIN_SCENE))
    state = su.state
    state, _ = su.step(state, su.data)
    with jax.log_compiles(True):
        import logging

        records = []
        handler = logging.Handler()
        handler.emit = records.append
        logging.getLogger("jax").addHandler(handler)
        try:
            for _ in range(30):  # across warm-up's end and several grid updates
                state, m = su.step(state, su.data)
            jax.block_until_ready(m)
        finally:
            logging.getLogger("jax").removeHandler(handler)
    compiles = [r for r in records if "Compiling" in r.getMessage() and "step" in r.getMessage()]
    assert compiles == []
    assert int(state.step) == 31
