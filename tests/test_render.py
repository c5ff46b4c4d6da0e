"""The one renderer: any field, the study layer renders through it, jittered linear fenceposts."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol import field
from nerfvol import quadrature as Q
from nerfvol import testing as NT
from nerfvol.render import Renderer, render_image, render_rays, render_rays_jit, render_views
from nerfvol.sampling import jitter_fenceposts
from nerfvol.scenes import exact_field, load_scene, packed_field, solve

ROOT = Path(__file__).resolve().parents[1]


_rays = NT.ray_set  # n fixed rays of test view 0 that hit the bounds box (float64)


@pytest.fixture(scope="module")
def default_scene():
    return load_scene(ROOT / "synthetic_scenes/default.toml")


@pytest.mark.parametrize(
    "cfg",
    [
        Q.Config("constant", "midpoint"),
        Q.Config("constant", "jitter"),
        Q.Config("linear", "fencepost"),
        Q.Config("linear", "jitter"),
        Q.Config("constant", "left", "hierarchical"),
    ],
    ids=lambda c: c.name,
)
@pytest.mark.slow
def test_study_is_render_rays_bit_for_bit(default_scene, cfg):
    """The quadrature study measures the code training runs: same colour, bit for bit."""
    s = default_scene
    o, d, near, far = (jnp.asarray(a, jnp.float32) for a in _rays(s, 64))
    n = 16
    key = jax.random.key(3) if cfg.random else None
    study = Q.make_renderer(packed_field, n, cfg)(
        key, s.packed, o, d, near, far, jnp.asarray(s.background, jnp.float32)
    )
    renderer = Renderer(
        box_min=tuple(s.bounds[0]),
        box_max=tuple(s.bounds[1]),
        background=tuple(s.background),
        num_samples=Q.renderer_for(cfg, n).num_samples,
        num_fine=Q.renderer_for(cfg, n).num_fine,
        rule=cfg.rule,
        placement=Q.renderer_for(cfg, n).placement,
    )
    direct = jax.jit(render_rays, static_argnums=(0, 2))(exact_field(s), None, renderer, o, d, key)
    np.testing.assert_array_equal(np.asarray(study.color), np.asarray(direct.color))
    np.testing.assert_array_equal(np.asarray(study.opacity), np.asarray(direct.opacity))


def _spy_positions(renderer, key):
    seen = []

    def spy(params, x, d):
        seen.append(x)
        return jnp.zeros(x.shape[:-1]), jnp.zeros(x.shape)

    o = jnp.array([[0.0, -3.0, 0.1], [0.2, -3.0, -0.1]])
    d = jnp.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    render_rays(spy, None, renderer, o, d, key)
    return np.asarray(seen[0])


@pytest.mark.slow
def test_linear_rule_queries_new_depths_with_each_key():
    r = Renderer((-1.0,) * 3, (1.0,) * 3, num_samples=8, rule="linear", placement="jitter")
    a = _spy_positions(r, jax.random.key(0))
    b = _spy_positions(r, jax.random.key(1))
    assert not np.allclose(a, b), "the linear rule must query different depths per key"
    # Ends stay pinned at the box; evaluation (key=None) is the uniform grid, every time.
    np.testing.assert_allclose(a[:, [0, -1], 1], [[-1.0, 1.0]] * 2, atol=1e-6)
    g1, g2 = _spy_positions(r, None), _spy_positions(r, None)
    np.testing.assert_array_equal(g1, g2)
    np.testing.assert_allclose(g1[0, :, 1], np.linspace(-1, 1, 9), atol=1e-6)


def test_jittered_fenceposts_are_sorted_and_unbiased():
    n, k = 8, 4000
    t = jnp.broadcast_to(jnp.linspace(2.0, 6.0, n + 1), (k, n + 1))
    tj = np.asarray(jitter_fenceposts(jax.random.key(7), t), np.float64)
    assert np.all(np.diff(tj, axis=-1) >= 0)
    np.testing.assert_array_equal(tj[:, 0], 2.0)
    np.testing.assert_array_equal(tj[:, -1], 6.0)
    delta = 4.0 / n
    # Each interior fencepost is uniform on a stratum of width delta around its grid point:
    # the mean over k keys has standard error delta / sqrt(12 k); allow 5 of them.
    mean = tj.mean(axis=0)
    se = delta / np.sqrt(12 * k)
    np.testing.assert_allclose(mean, np.linspace(2.0, 6.0, n + 1), atol=5 * se)
    lo = np.linspace(2.0, 6.0, n + 1)[1:-1] - delta / 2
    assert np.all(tj[:, 1:-1] >= lo - 1e-6) and np.all(tj[:, 1:-1] <= lo + delta + 1e-6)
    # ... and fills its stratum (not a constant offset): spread close to delta / sqrt(12).
    np.testing.assert_allclose(tj[:, 1:-1].std(axis=0), delta / np.sqrt(12), rtol=0.08)


@pytest.mark.slow
def test_exact_field_through_the_renderer_converges_to_solve(default_scene):
    """render_rays on the exact field approaches the exact solver as n grows (first order at
    the scene's jumps), in float64."""
    s = default_scene
    with jax.enable_x64(True):
        o, d, _, _ = _rays(s, 128)
        gt = solve(s, o, d)
        errs = []
        for n in (32, 128, 512):
            r = Renderer(
                tuple(s.bounds[0]),
                tuple(s.bounds[1]),
                tuple(s.background),
                num_samples=n,
                placement="midpoint",
            )
            out = render_rays_jit(exact_field(s), None, r, jnp.asarray(o), jnp.asarray(d))
            errs.append(float(np.sqrt(np.mean((np.asarray(out.color) - gt.color) ** 2))))
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 0.25 * errs[0], errs


@pytest.mark.slow
def test_neural_field_maps_the_box_onto_the_unit_cube():
    seen = {}
    orig = field.apply

    def spy(params, x, d=None):
        seen["x"] = x
        return orig(params, x, d)

    f = field.NeuralField((0.0, -2.0, 1.0), (2.0, 2.0, 3.0))
    params = field.init(jax.random.key(0), field.FieldConfig(width=8, depth=1, num_freqs=1))
    field.apply = spy
    try:
        f(params, jnp.array([[0.0, -2.0, 1.0], [2.0, 2.0, 3.0], [1.0, 0.0, 2.0]]))
    finally:
        field.apply = orig
    np.testing.assert_allclose(seen["x"], [[-1, -1, -1], [1, 1, 1], [0, 0, 0]], atol=1e-6)


def test_field_shape_errors_name_the_shapes():
    r = Renderer((-1.0,) * 3, (1.0,) * 3, num_samples=4)

    def bad(params, x, d):
        return jnp.zeros(x.shape[:-2]), jnp.zeros(x.shape)

    with pytest.raises(ValueError, match=r"field_fn returned sigma \(2,\)"):
        render_rays(bad, None, r, jnp.zeros((2, 3)), jnp.ones((2, 3)) / np.sqrt(3))
    with pytest.raises(ValueError, match=r"origins and directions"):
        render_rays(bad, None, r, jnp.zeros((2, 3)), jnp.ones((3, 3)))


def test_render_views_equals_one_view_at_a_time(default_scene):
    """Several views rendered together (and split over calls by max_rays) give each view's
    own render_image, bit for bit; a c2w that is not [V, 4, 4] is a clear error."""
    s = default_scene
    cam = s.rig.camera()._replace(width=12, height=10, cx=6.0, cy=5.0)
    poses = np.asarray(s.rig.poses("test")[:3])
    r = Renderer(tuple(s.bounds[0]), tuple(s.bounds[1]), tuple(s.background), num_samples=16)
    f = exact_field(s)
    one = [render_image(f, None, r, cam, p, chunk=37) for p in poses]
    for max_rays in (2**20, 120, 1):  # all views in one call, one view a call
        many = render_views(f, None, r, cam, poses, chunk=37, max_rays=max_rays)
        assert many.color.shape == (3, 10, 12, 3) and many.depth.shape == (3, 10, 12)
        for k in ("color", "depth", "opacity"):
            np.testing.assert_array_equal(getattr(many, k), np.stack([getattr(o, k) for o in one]))
    assert float(np.ptp(many.color)) > 0  # the views show something
    for bad in (poses[0], np.zeros((0, 4, 4)), np.zeros((2, 3, 4))):
        with pytest.raises(ValueError, match=r"c2w must be \[V, 4, 4\]"):
            render_views(f, None, r, cam, bad)
