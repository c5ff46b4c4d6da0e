"""Floater metrics against the exact empty space: 0 for the exact field, a planted floater's
closed-form opacity and mass share, finite for a field that is all floaters."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol import geometry, metrics
from nerfvol.rays import camera_rays
from nerfvol.scenes import Box, GaussianBlob, Scene, Sphere, exact_field, load_scene
from nerfvol.scenes import primitives as P

BOUNDS = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
SPHERE = Sphere((0.0, 0.0, 0.0), 0.5, 5.0, (0.9, 0.3, 0.2))
SCENE = Scene(primitives=[SPHERE], bounds=BOUNDS)


def _axis_rays(offsets):
    """Rays along +z from z = -3 at transverse offsets ``(x, y)``."""
    xy = np.asarray(offsets, np.float32)
    o = np.concatenate([xy, np.full((len(xy), 1), -3.0, np.float32)], axis=1)
    d = np.tile(np.array([[0.0, 0.0, 1.0]], np.float32), (len(xy), 1))
    return o, d


@pytest.mark.slow
def test_exact_field_scores_zero():
    scene = load_scene("synthetic_scenes/default.toml")
    cam = scene.rig.camera()
    rays = camera_rays(cam, jnp.asarray(scene.rig.poses("test")[0]))
    o, d = (np.asarray(a).reshape(-1, 3) for a in rays)
    f = geometry.floater_opacity(scene, exact_field(scene), None, o, d, margin=1e-3)
    assert f.shape == (o.shape[0],) and np.all(f == 0.0)
    assert geometry.empty_space_mass(scene, exact_field(scene), None, resolution=48) == 0.0


def test_planted_floater_scores_its_closed_form_opacity():
    """A Gaussian floater (peak s0, std s) far from the sphere: a ray at transverse distance r
    from its centre sees tau = s0 s sqrt(2 pi) exp(-r^2 / (2 s^2)); the sphere's own density
    is not counted (it is matter), rays through the sphere included."""
    s0, std, centre = 16.0, 0.04, (0.0, 0.0, -0.76)  # 6 std from the box and the sphere
    floater = GaussianBlob(centre, (std, std, std), s0, (0.04, 0.04, 0.07))
    field = exact_field(Scene(primitives=[SPHERE, floater], bounds=BOUNDS))
    offsets = [(0.0, 0.0), (0.03, 0.0), (0.0, -0.05), (0.035, 0.035), (0.9, 0.9), (2.0, 0.0)]
    o, d = _axis_rays(offsets)
    got = geometry.floater_opacity(SCENE, field, None, o, d, margin=0.02, samples=512)
    r2 = np.sum(np.square(offsets), axis=1)
    tau = s0 * std * math.sqrt(2 * math.pi) * np.exp(-r2 / (2 * std**2))
    np.testing.assert_allclose(got, -np.expm1(-tau), rtol=2e-4, atol=1e-7)
    assert got[-1] == 0.0  # misses the box


def test_floater_inside_the_margin_is_not_counted():
    """Density in a thin skin around the surface (a larger sphere of radius 0.5 + margin / 2)
    is a soft edge, not a floater; beyond the margin it counts."""
    skin = Sphere((0.0, 0.0, 0.0), 0.51, 3.0, (0.9, 0.3, 0.2))
    field = exact_field(Scene(primitives=[SPHERE, skin], bounds=BOUNDS))
    o, d = _axis_rays([(0.0, 0.0), (0.2, 0.1)])
    inside = geometry.floater_opacity(SCENE, field, None, o, d, margin=0.02, samples=1024)
    assert np.all(inside == 0.0)
    outside = geometry.floater_opacity(SCENE, field, None, o, d, margin=0.002, samples=4096)
    assert np.all(outside > 1 - np.exp(-3.0 * 2 * 0.007))


def test_grazing_ray_through_a_soft_edge_is_not_a_floater():
    """A ray that passes the sphere at 0.505 (missing it by 0.005) runs through the skin of
    radius 0.51 for a chord of 2 sqrt(0.51^2 - 0.505^2) = 0.143, far longer than the margin:
    the margin is in space, so the skin is a soft edge (0) with margin 0.02, and a floater of
    its closed-form opacity 1 - exp(-3 x 0.143) with margin 0.002, less than its distance."""
    skin = Sphere((0.0, 0.0, 0.0), 0.51, 3.0, (0.9, 0.3, 0.2))
    field = exact_field(Scene(primitives=[SPHERE, skin], bounds=BOUNDS))
    o, d = _axis_rays([(0.505, 0.0), (0.0, -0.505)])
    edge = geometry.floater_opacity(SCENE, field, None, o, d, margin=0.02, samples=4096)
    assert np.all(edge == 0.0)
    chord = 2 * math.sqrt(0.51**2 - 0.505**2)
    far = geometry.floater_opacity(SCENE, field, None, o, d, margin=0.002, samples=8192)
    np.testing.assert_allclose(far, -np.expm1(-3.0 * chord), rtol=2e-3)


TILT = P.as_matrix3(P.euler_xyz((30.0, 20.0, 10.0)))


def _distance(prim, x):
    """Distance of points ``x [N, 3]`` to the region of ``prim`` (0 inside): float64."""
    return np.where(prim.inside(x), 0.0, np.linalg.norm(prim.closest(x) - x, axis=-1))


@pytest.mark.parametrize(
    "prim, reach",
    [
        (Sphere((0.1, -0.2, 0.0), 0.4, 5.0, (0.5,) * 3), 1.0),
        (Box((0.0, 0.1, -0.1), (0.6, 0.3, 0.8), 5.0, (0.5,) * 3), math.sqrt(3)),
        (P.Ellipsoid((0.0, 0.0, 0.1), (0.5, 0.2, 0.3), 5.0, (0.5,) * 3, TILT), 0.5 / 0.2),
        (P.Shell((0.0, 0.0, 0.0), 0.3, 0.5, 5.0, (0.5,) * 3), 1.0),
        (P.Shell((0.0, 0.0, 0.0), 0.05, 0.5, 5.0, (0.5,) * 3), 1.0),  # the hole closes
    ],
)
def test_dilated_primitive_holds_every_point_within_the_margin(prim, reach):
    """``Primitive.dilated(m)`` holds every point within ``m`` of the primitive (checked
    against the float64 closest-point distance) and nothing farther than ``reach * m``
    (1 for a sphere and a shell, sqrt(3) at a box's corners, r_max / r_min for an ellipsoid)."""
    m = 0.07
    x = np.random.default_rng(3).uniform(-1.0, 1.0, (40000, 3))
    dist = _distance(prim, x)
    grown = prim.dilated(m)
    inside = grown.inside(x)
    near = dist <= m * (1 - 1e-9)
    assert near.sum() > 500 and np.all(inside[near])
    assert not np.any(inside[dist > reach * m * (1 + 1e-9)])
    assert np.any(inside & (dist > 0.5 * m))  # it did grow


def test_floater_margin_is_the_coarser_of_the_samples_and_the_field():
    """The margin a trained grid field gets: its finest cell where that is wider than a
    sample spacing (trilinear interpolation spreads a surface across it), else the spacing."""
    from nerfvol.field import FieldConfig, NeuralField, init
    from nerfvol.render import Renderer

    r = Renderer(box_min=BOUNDS[0], box_max=BOUNDS[1], num_samples=64, num_fine=0)
    spacing = geometry.sample_spacing(r)
    assert spacing == pytest.approx(2 * math.sqrt(3) / 64)
    assert geometry.floater_margin(r, exact_field(SCENE), None) == spacing
    fn = NeuralField(*BOUNDS)
    for res, want in ((16, 2.0 / 16), (128, spacing)):
        cfg = FieldConfig(encoding="hashgrid", grid_levels=2, grid_max_res=res, grid_log2_size=12)
        params = init(jax.random.PRNGKey(0), cfg)
        assert geometry.floater_margin(r, fn, params) == pytest.approx(want)


def test_planted_floater_scores_its_mass_share():
    """Boxes on cell boundaries (resolution 16 over [-1, 1]: cells of 0.125), so the sum over
    cell centres is exact: the floater's share is s_f V_f / (s_f V_f + s V)."""
    matter = Box((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5), 2.0, (0.5, 0.5, 0.5))  # 4^3 cells
    floater = Box((0.375, 0.375, 0.375), (0.25, 0.25, 0.25), 3.0, (0.5, 0.5, 0.5))  # 2^3
    truth = Scene(primitives=[matter], bounds=BOUNDS)
    field = exact_field(Scene(primitives=[matter, floater], bounds=BOUNDS))
    share = geometry.empty_space_mass(truth, field, None, resolution=16)
    assert share == pytest.approx(3.0 * 8 / (3.0 * 8 + 2.0 * 64), rel=1e-6)
    # The dilated occupancy: a floater one cell from the matter's occupied cells is not empty.
    near = Box((-0.0625, -0.5, -0.5), (0.125, 0.5, 0.5), 3.0, (0.5, 0.5, 0.5))
    field = exact_field(Scene(primitives=[matter, near], bounds=BOUNDS))
    assert geometry.empty_space_mass(truth, field, None, resolution=16) == 0.0


def test_all_floaters_field_is_finite():
    """A field dense everywhere (sigma 1e3 over the whole box, and 1e30): floater opacity 1 on
    rays that cross empty space, finite; the mass share is the empty cells' share."""
    for sigma in (1e3, 1e30):
        fog = Box((0.0, 0.0, 0.0), (2.0, 2.0, 2.0), sigma, (0.5, 0.5, 0.5))
        field = exact_field(Scene(primitives=[fog], bounds=BOUNDS))
        o, d = _axis_rays([(0.0, 0.0), (0.3, 0.0), (0.9, 0.9)])
        f = geometry.floater_opacity(SCENE, field, None, o, d, margin=0.02)
        assert np.all(np.isfinite(f)) and np.all(f == 1.0)
        share = geometry.empty_space_mass(SCENE, field, None, resolution=16)
        assert np.isfinite(share) and 0.5 < share < 1.0


def test_scenes_with_blobs_have_no_exact_empty_space():
    blob = GaussianBlob((0.0, 0.0, 0.0), (0.3, 0.3, 0.3), 1.0, (0.5, 0.5, 0.5))
    scene = Scene(primitives=[blob], bounds=BOUNDS)
    o, d = _axis_rays([(0.0, 0.0)])
    assert geometry.floater_opacity(scene, exact_field(scene), None, o, d, margin=0.01) is None
    assert geometry.empty_space_mass(scene, exact_field(scene), None) is None


def test_depth_split():
    depth = np.array([[1.0, 2.0], [3.0, 0.5]])
    true = np.array([[1.5, 2.0], [0.0, 0.0]])
    opacity = np.array([[0.9, 0.6], [0.1, 0.5]])
    out = geometry.depth_split(depth, true, opacity)
    assert out["depth_rmse_opaque"] == pytest.approx(math.sqrt(0.25 / 2))
    assert out["depth_rmse_clear"] == pytest.approx(math.sqrt((9 + 0.25) / 2))
    assert geometry.depth_split(depth, true, np.zeros((2, 2)))["depth_rmse_opaque"] is None
    with pytest.raises(ValueError, match="shape"):
        geometry.depth_split(depth, true, np.zeros(3))
    # Views' sums add up to the split of all views at once (what evaluation accumulates).
    rng = np.random.default_rng(0)
    d, t, a = rng.uniform(0, 3, (3, 5, 6, 7))
    whole = geometry.depth_split(d, t, a, split=1.5)
    summed = geometry.depth_split_rmse(
        sum(geometry.depth_split_sums(d[i], t[i], a[i], split=1.5) for i in range(5))
    )
    assert summed.keys() == whole.keys() == set(geometry.DEPTH_SPLIT_KEYS)
    for k in whole:
        assert summed[k] == pytest.approx(whole[k], rel=1e-12)


def test_silhouette_split_is_the_band_one_pixel_either_side_of_the_exact_edge():
    # A disc of exact opacity 1 on a clear image: the silhouette is the pixels whose 3 x 3
    # neighbourhood straddles the disc's boundary, checked against a brute-force loop.
    yy, xx = np.mgrid[:20, :24]
    opacity = ((yy - 9.3) ** 2 + (xx - 11.6) ** 2 < 6.2**2).astype(float)
    edge = geometry.silhouette(opacity)
    inside = opacity > 0.5
    brute = np.zeros_like(edge)
    for i in range(20):
        for j in range(24):
            nb = inside[max(i - 1, 0) : i + 2, max(j - 1, 0) : j + 2]
            brute[i, j] = nb.any() and not nb.all()
    assert np.array_equal(edge, brute) and 0 < edge.sum() < 0.4 * edge.size
    # Each view of a stack has its own silhouette (no neighbourhood across views).
    stack = np.stack([opacity, np.ones_like(opacity)])
    assert np.array_equal(geometry.silhouette(stack), np.stack([edge, np.zeros_like(edge)]))
    assert not geometry.silhouette(np.array([0.0, 1.0])).any()  # no image: no silhouette
    # metrics.near_both's reach: two pixels 4 apart; only the one midway is within 2 of both,
    # none is within 1 of both.
    a, b = np.zeros((1, 7)), np.zeros((1, 7))
    a[0, 1], b[0, 5] = 1, 1
    assert np.flatnonzero(metrics.near_both(a, b, 1)[0]).tolist() == []
    assert np.flatnonzero(metrics.near_both(a, b, 2)[0]).tolist() == [3]
    with pytest.raises(ValueError, match="shape"):
        metrics.near_both(np.zeros((2, 2)), np.zeros((2, 3)))
    # Depth wrong by 2 on the silhouette and by 0.1 elsewhere: each part gets its own error.
    true = np.full(opacity.shape, 3.0)
    depth = true + np.where(edge, 2.0, 0.1)
    out = geometry.depth_split(depth, true, opacity)
    assert out["depth_rmse_edge"] == pytest.approx(2.0)
    assert out["depth_rmse_off_edge"] == pytest.approx(0.1)
    assert geometry.depth_split(depth, true, np.ones_like(opacity))["depth_rmse_edge"] is None


@pytest.mark.slow
def test_mesh_culling_by_an_occupancy_grid_removes_a_floater():
    """A sphere plus a floater box: culled by the scene's exact occupancy grid (the floater's
    cells are empty there) only the sphere is meshed, each vertex within a cell of it; without
    culling the floater's vertices are there too."""
    from nerfvol import export as E
    from nerfvol import occupancy

    floater = Box((0.7, 0.7, 0.7), (0.2, 0.2, 0.2), 1e4, (0.5, 0.5, 0.5))
    field = exact_field(Scene(primitives=[SPHERE, floater], bounds=BOUNDS))
    grid = occupancy.from_scene(SCENE, 16)
    plain, _ = E.field_mesh(field, None, *BOUNDS, resolution=41, colors=False)
    culled, info = E.field_mesh(field, None, *BOUNDS, resolution=41, colors=False, cull=grid)
    h = info["spacing"]
    rad = np.linalg.norm(culled.vertices, axis=-1)
    assert np.all(np.abs(rad - 0.5) <= h) and info["culled_points"] > 0
    assert np.max(np.linalg.norm(plain.vertices, axis=-1)) > 0.9  # the floater's corner


def test_run_metrics_measures_many_pixels_on_a_fixed_subset():
    """Test views with more pixels than ``max_pixels``: that many, the same ones every call,
    and their floater opacities are the full set's at those pixels; fewer: all of them."""
    from nerfvol.rays import Camera, orbit_poses
    from nerfvol.render import Renderer

    floater = GaussianBlob((0.0, 0.0, -0.76), (0.1, 0.1, 0.1), 8.0, (0.2, 0.2, 0.2))
    field = exact_field(Scene(primitives=[SPHERE, floater], bounds=BOUNDS))
    cam, poses = Camera.from_fov(12, 12, 0.8), orbit_poses(3, 3.0, (10.0, 40.0), (0.0,) * 3)
    renderer = Renderer(box_min=BOUNDS[0], box_max=BOUNDS[1], num_samples=16, num_fine=0)

    def run(max_pixels):
        return geometry.run_metrics(SCENE, field, None, renderer, cam, poses, resolution=16,
                                    max_pixels=max_pixels)["floater_opacity"]  # fmt: skip

    full, sub, again = run(10**6), run(100), run(100)
    assert (full["pixels"], full["of"]) == (432, 432) and (sub["pixels"], sub["of"]) == (100, 432)
    assert sub == again and 0 < sub["mean"] and sub["max"] <= full["max"]
    # the subset is drawn from the same pixels: its mean within the full set's range
    assert 0 < full["mean"] and abs(sub["mean"] - full["mean"]) < 4 * full["max"] / 10


@pytest.mark.parametrize("name", ["bricks", "default", "mixed", "shell"])
def test_empty_samples_equal_the_unrolled_intervals(name):
    """``empty_samples`` loops over the stacked intervals (each family vmapped over its
    items, a small program for the detailed scene's ~100): the same samples as the
    intervals of ``hard_intervals_soa`` of the grown scene tested one after another, on
    random grazing rays."""
    scene = load_scene(f"synthetic_scenes/{name}.toml")
    rng = np.random.default_rng(1)
    u = rng.normal(size=(300, 3))
    o = 3.2 * u / np.linalg.norm(u, axis=1, keepdims=True)
    d = 0.8 * rng.normal(size=(300, 3)) - o
    o, d = (
        jnp.asarray(o, jnp.float32),
        jnp.asarray(d / np.linalg.norm(d, axis=1, keepdims=True), jnp.float32),
    )
    s = jnp.asarray(np.sort(rng.uniform(0.0, 7.0, (300, 64)), axis=1), jnp.float32)
    p = P.cast(scene.dilated(0.03).packed, jnp.float32)
    lists = P.hard_intervals_soa(p, [o[:, i] for i in range(3)], [d[:, i] for i in range(3)])
    want = np.ones(s.shape, bool)
    for enter, exit_, hit, sigma, _ in lists:
        inside = (s > enter[:, None]) & (s < exit_[:, None])
        want &= ~np.asarray(inside & (hit & (sigma > 0))[:, None])
    got = np.asarray(geometry.empty_samples(scene, o, d, s, 0.03))
    assert 0.05 < want.mean() < 0.99  # both kinds of sample present
    np.testing.assert_array_equal(got, want)
    lo, _, _ = P.hard_intervals_stacked(p, [o[:, i] for i in range(3)], [d[:, i] for i in range(3)])
    assert lo.shape == (scene.packed.n_hard_intervals, 300)
