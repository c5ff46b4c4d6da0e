"""Rays: pinhole geometry against closed forms, and ray-bounds intersection edge cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol.rays import (
    Camera,
    camera_rays,
    check_directions,
    in_image,
    intersect_box,
    intersect_sphere,
    look_at,
    orbit_poses,
    project,
    rays_through,
)

CAM = Camera.from_fov(8, 6, np.deg2rad(60.0))


def test_from_fov_focal():
    assert CAM.focal == pytest.approx(4.0 / np.tan(np.deg2rad(30.0)))
    assert CAM.fov_x == pytest.approx(np.deg2rad(60.0))
    with pytest.raises(ValueError, match="fov_x"):
        Camera.from_fov(8, 6, 4.0)


def test_centre_ray_is_minus_z_of_camera():
    cam = Camera.from_fov(5, 5, 0.8)  # odd size: the middle pixel's centre is the principal point
    c2w = look_at([3.0, -2.0, 1.5], [0.0, 0.0, 0.0])
    rays = camera_rays(cam, jnp.asarray(c2w, jnp.float32))
    assert rays.directions.shape == (5, 5, 3)
    np.testing.assert_allclose(rays.directions[2, 2], -c2w[:3, 2], atol=1e-6)
    np.testing.assert_allclose(rays.origins[2, 2], c2w[:3, 3], atol=1e-6)


@pytest.mark.slow
def test_identity_pose_convention():
    rays = camera_rays(CAM, jnp.eye(4))
    d = rays.directions
    np.testing.assert_allclose(jnp.linalg.norm(d, axis=-1), 1.0, atol=1e-6)
    assert jnp.all(d[..., 2] < 0)  # looks down -z
    assert d[0, 0, 1] > 0 and d[-1, 0, 1] < 0  # top row points up (+y)
    assert d[0, 0, 0] < 0 and d[0, -1, 0] > 0  # left column points left (-x)


def test_corner_rays_match_field_of_view():
    cam = Camera.from_fov(64, 48, np.deg2rad(50.0))
    d = np.asarray(rays_through(cam, jnp.eye(4), jnp.array([[0.0, 24.0], [64.0, 24.0]])).directions)
    angle = np.arccos(np.clip(np.dot(d[0], d[1]), -1, 1))
    assert angle == pytest.approx(np.deg2rad(50.0), rel=1e-5)
    # Vertical extent follows from the same focal length.
    d = np.asarray(rays_through(cam, jnp.eye(4), jnp.array([[32.0, 0.0], [32.0, 48.0]])).directions)
    angle = np.arccos(np.dot(d[0], d[1]))
    assert angle == pytest.approx(2 * np.arctan(24.0 / cam.focal), rel=1e-5)


@pytest.mark.slow
def test_projection_roundtrip_lands_on_pixel_centre():
    cam = Camera.from_fov(16, 12, 0.9)
    with jax.enable_x64(True):
        c2w64 = jnp.asarray(look_at([2.0, 3.0, 1.0], [0.1, -0.2, 0.3]), jnp.float64)
        rays = camera_rays(cam, c2w64)
        pts = rays.origins + 2.7 * rays.directions
        uv = project(cam, c2w64, pts)
        j, i = np.meshgrid(np.arange(12), np.arange(16), indexing="ij")
        np.testing.assert_allclose(uv[..., 0], i + 0.5, atol=1e-9)
        np.testing.assert_allclose(uv[..., 1], j + 0.5, atol=1e-9)


def test_in_image_is_in_front_and_inside_the_frame():
    """Points along every pixel's ray are in the image; the same points mirrored behind the
    camera, and points just past the frame's edge, are not."""
    cam = Camera.from_fov(16, 12, 0.9)
    c2w = jnp.asarray(look_at([2.0, 3.0, 1.0], [0.1, -0.2, 0.3]), jnp.float32)
    rays = camera_rays(cam, c2w)
    assert bool(jnp.all(in_image(cam, c2w, rays.origins + 2.7 * rays.directions)))
    assert not bool(jnp.any(in_image(cam, c2w, rays.origins - 2.7 * rays.directions)))
    beyond = rays_through(cam, c2w, jnp.array([[-0.5, 6.0], [16.5, 6.0], [8.0, -0.5], [8.0, 12.5]]))
    inside = rays_through(
        cam, c2w, jnp.array([[0.01, 6.0], [15.99, 6.0], [8.0, 0.01], [8.0, 11.99]])
    )
    for r, want in ((beyond, False), (inside, True)):
        got = in_image(cam, c2w, r.origins + 3.0 * r.directions)
        np.testing.assert_array_equal(np.asarray(got), want)


@pytest.mark.slow
def test_rays_differentiable_wrt_pose_and_jittable():
    c2w = jnp.asarray(look_at([2.0, 0.0, 1.0]), jnp.float32)

    def f(pose):
        r = camera_rays(CAM, pose)
        return jnp.sum(r.directions @ jnp.array([1.0, 2.0, 3.0])) + jnp.sum(r.origins)

    g = jax.jit(jax.grad(f))(c2w)
    assert g.shape == (4, 4) and bool(jnp.all(jnp.isfinite(g)))
    assert float(jnp.abs(g[:3, 3]).sum()) > 0
    batched = jax.vmap(lambda p: camera_rays(CAM, p).directions)(jnp.stack([c2w, c2w]))
    assert batched.shape == (2, 6, 8, 3)


def test_bad_poses_and_directions_raise():
    with pytest.raises(ValueError, match="shape"):
        camera_rays(CAM, jnp.eye(3))
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        camera_rays(CAM, bad)
    with pytest.raises(ValueError, match="zero length"):
        check_directions(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="NaN"):
        check_directions(np.array([[np.nan, 0.0, 0.0]]))


def test_orbit_poses_look_at_target():
    poses = orbit_poses(7, 4.0, (10.0, 40.0))
    assert poses.shape == (7, 4, 4)
    np.testing.assert_allclose(np.linalg.norm(poses[:, :3, 3], axis=-1), 4.0)
    fwd = -poses[:, :3, 2]
    np.testing.assert_allclose(fwd, -poses[:, :3, 3] / 4.0, atol=1e-12)
    el = np.rad2deg(np.arcsin(poses[:, 2, 3] / 4.0))
    assert el.min() >= 10.0 and el.max() <= 40.0
    for p in poses:
        np.testing.assert_allclose(p[:3, :3].T @ p[:3, :3], np.eye(3), atol=1e-12)


BOX = (np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0]))


@pytest.mark.parametrize(
    "o, d, expect",
    [
        ([-3.0, 0.0, 0.0], [1.0, 0.0, 0.0], (2.0, 4.0, True)),  # axis-aligned, zero components
        ([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], (0.0, 1.0, True)),  # starts inside
        ([-3.0, 2.0, 0.0], [1.0, 0.0, 0.0], (0.0, 0.0, False)),  # parallel, outside the slab
        ([-3.0, 1.0, 1.0], [1.0, 0.0, 0.0], (2.0, 4.0, True)),  # along an edge: on the boundary
        ([3.0, 0.0, 0.0], [1.0, 0.0, 0.0], (0.0, 0.0, False)),  # box behind the ray
        ([1.0, -3.0, 0.0], [0.0, 1.0, 0.0], (2.0, 4.0, True)),  # in a face plane
    ],
)
def test_intersect_box_cases(o, d, expect):
    near, far, hit = intersect_box(jnp.array(o), jnp.array(d), *BOX)
    assert bool(hit) == expect[2]
    np.testing.assert_allclose([near, far], expect[:2], atol=1e-6)


@pytest.mark.slow
def test_intersect_box_random_against_sampling():
    rng = np.random.default_rng(0)
    o = rng.uniform(-3, 3, (500, 3))
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    with jax.enable_x64(True):
        near, far, hit = (np.asarray(a) for a in intersect_box(o, d, *BOX))
    ts = np.linspace(0, 12, 24001)
    pts = o[:, None] + ts[None, :, None] * d[:, None]
    inside = np.all(np.abs(pts) <= 1.0, axis=-1)
    first = np.where(inside.any(1), ts[np.argmax(inside, 1)], 0.0)
    last = np.where(inside.any(1), ts[inside.shape[1] - 1 - np.argmax(inside[:, ::-1], 1)], 0.0)
    assert np.array_equal(hit, inside.sum(1) > 1) or np.sum(hit != (inside.sum(1) > 1)) <= 2
    m = hit & (inside.sum(1) > 1)
    np.testing.assert_allclose(near[m], first[m], atol=1e-3)
    np.testing.assert_allclose(far[m], last[m], atol=1e-3)


def test_intersect_sphere_cases():
    o = jnp.array([[-5.0, 0.0, 0.0], [0.0, 0.0, 0.0], [-5.0, 1.0, 0.0], [5.0, 0.0, 0.0]])
    d = jnp.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    near, far, hit = intersect_sphere(o, d, [0.0, 0.0, 0.0], 1.0)
    np.testing.assert_array_equal(hit, [True, True, False, False])  # tangent ray is a miss
    np.testing.assert_allclose(near, [4.0, 0.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(far, [6.0, 1.0, 0.0, 0.0], atol=1e-6)


def test_intersect_sphere_far_away_is_stable():
    # A unit sphere 1e4 away: the naive b^2 - c discriminant loses everything in float32.
    o = jnp.array([-1e4, 0.5, 0.0], jnp.float32)
    near, far, hit = intersect_sphere(o, jnp.array([1.0, 0.0, 0.0]), [0.0, 0.0, 0.0], 1.0)
    assert bool(hit)
    np.testing.assert_allclose(far - near, 2 * np.sqrt(0.75), rtol=2e-3)


@pytest.mark.slow
def test_intersections_gradient_finite():
    def f(o):
        n1, f1, _ = intersect_box(o, jnp.array([1.0, 0.0, 0.0]), *BOX)
        n2, f2, _ = intersect_sphere(o, jnp.array([1.0, 0.0, 0.0]), jnp.zeros(3), 1.0)
        return n1 + f1 + n2 + f2

    g = jax.grad(f)(jnp.array([-3.0, 0.2, 0.1]))
    assert bool(jnp.all(jnp.isfinite(g)))


def test_orbit_single_pose():
    p = orbit_poses(1, 2.0, (10.0, 30.0))
    assert p.shape == (1, 4, 4)
    np.testing.assert_allclose(np.rad2deg(np.arcsin(p[0, 2, 3] / 2.0)), 20.0)
