"""Pinhole cameras, ray generation and ray–bounds intersection.

Conventions (Blender / OpenGL, as in the NeRF synthetic datasets):

- World up is +z. A camera-to-world matrix ``c2w [4, 4]`` (or ``[3, 4]``) maps camera
  coordinates to world coordinates; in camera coordinates the camera looks down **-z**,
  **+y** is up in the image and **+x** is right.
- Pixel ``(row j, col i)`` has its centre at image coordinates ``(i + 0.5, j + 0.5)``; rows grow
  downwards, so image ``v`` maps to camera ``-y``.
- A ray is ``x(t) = o + t d`` with ``|d| = 1``: ``t`` is a world-space distance.

Shapes: ``origins, directions [..., 3]``; ``near, far, hit [...]``.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol.numerics import is_concrete, safe_normalize

Array = jax.Array


class Camera(NamedTuple):
    """Pinhole intrinsics in pixels.

    ``focal`` is the focal length in pixels (square pixels); ``(cx, cy)`` is the principal point
    in image coordinates (``(width / 2, height / 2)`` for a centred sensor).
    """

    width: int
    height: int
    focal: float
    cx: float
    cy: float

    @staticmethod
    def from_fov(width: int, height: int, fov_x: float) -> Camera:
        """Camera with horizontal field of view ``fov_x`` in radians (Blender's ``camera_angle_x``)."""
        if not (0.0 < fov_x < np.pi):
            raise ValueError(f"fov_x must be in (0, pi) radians, got {fov_x}")
        if width < 1 or height < 1:
            raise ValueError(f"width and height must be >= 1, got {width} x {height}")
        focal = 0.5 * width / np.tan(0.5 * fov_x)
        return Camera(int(width), int(height), float(focal), width / 2.0, height / 2.0)

    @property
    def fov_x(self) -> float:
        """Horizontal field of view in radians (for a centred principal point)."""
        return float(2.0 * np.arctan(0.5 * self.width / self.focal))

    def scaled(self, factor: float) -> Camera:
        """The same camera at ``factor`` times the resolution (e.g. 0.5 for half size)."""
        w, h = max(1, round(self.width * factor)), max(1, round(self.height * factor))
        sx, sy = w / self.width, h / self.height
        return Camera(w, h, self.focal * sx, self.cx * sx, self.cy * sy)


class Rays(NamedTuple):
    """A batch of rays: ``origins [..., 3]`` and unit ``directions [..., 3]``."""

    origins: Array
    directions: Array

    def reshape(self, *shape: int) -> Rays:
        return Rays(self.origins.reshape(*shape, 3), self.directions.reshape(*shape, 3))


def _check_pose(c2w: Array) -> Array:
    """Shape check (always) and finiteness check (for concrete arrays; skipped under jit)."""
    if is_concrete(c2w):
        arr = np.asarray(c2w)
        if arr.shape[-2:] in ((4, 4), (3, 4)) and not np.all(np.isfinite(arr)):
            raise ValueError(
                f"camera-to-world matrix has non-finite entries (NaN or inf): {arr.tolist()}"
            )
    c2w = jnp.asarray(c2w)
    if c2w.shape[-2:] not in ((4, 4), (3, 4)):
        raise ValueError(
            f"camera-to-world matrix must have shape [..., 4, 4] or [..., 3, 4], got {c2w.shape}"
        )
    return c2w[..., :3, :4]


def check_directions(directions: Array) -> None:
    """Raise ``ValueError`` if concrete ``directions [..., 3]`` hold a zero-length or non-finite
    vector (no-op under jit, where values are unknown)."""
    if not is_concrete(directions):
        return
    d = np.asarray(directions)
    if d.shape[-1:] != (3,):
        raise ValueError(f"directions must have shape [..., 3], got {d.shape}")
    norm = np.linalg.norm(d, axis=-1)
    if not np.all(np.isfinite(d)):
        raise ValueError(f"{int(np.sum(~np.isfinite(norm)))} ray direction(s) are NaN or inf")
    if np.any(norm == 0):
        raise ValueError(f"{int(np.sum(norm == 0))} ray direction(s) have zero length")


def pixel_directions(camera: Camera, pixels: Array) -> Array:
    """Camera-space (unnormalised, z = -1) directions through image points ``pixels [..., 2]``.

    ``pixels[..., 0]`` is the column coordinate u, ``pixels[..., 1]`` the row coordinate v, both
    continuous (the centre of pixel (j, i) is (i + 0.5, j + 0.5)).
    """
    pixels = jnp.asarray(pixels)
    if pixels.shape[-1:] != (2,):
        raise ValueError(f"pixels must have shape [..., 2] (u, v), got {pixels.shape}")
    x = (pixels[..., 0] - camera.cx) / camera.focal
    y = -(pixels[..., 1] - camera.cy) / camera.focal
    return jnp.stack([x, y, -jnp.ones_like(x)], axis=-1)


def pixel_centers(camera: Camera, dtype=jnp.float32) -> Array:
    """Image coordinates of all pixel centres, ``[H, W, 2]`` as (u, v)."""
    u = jnp.arange(camera.width, dtype=dtype) + 0.5
    v = jnp.arange(camera.height, dtype=dtype) + 0.5
    uu, vv = jnp.meshgrid(u, v, indexing="xy")
    return jnp.stack([uu, vv], axis=-1)


def rays_through(camera: Camera, c2w: Array, pixels: Array) -> Rays:
    """World-space rays through image points ``pixels [..., 2]`` of one camera ``c2w [4, 4]``.

    Differentiable with respect to ``c2w``.
    """
    c2w = _check_pose(c2w)
    if c2w.ndim != 2:
        raise ValueError(f"rays_through takes one pose [4, 4]; got {c2w.shape} (vmap over poses)")
    d_cam = pixel_directions(camera, pixels).astype(c2w.dtype)
    d = jnp.einsum("ij,...j->...i", c2w[:3, :3], d_cam)
    d = safe_normalize(d)
    o = jnp.broadcast_to(c2w[:3, 3], d.shape)
    return Rays(o, d)


def camera_rays(camera: Camera, c2w: Array) -> Rays:
    """Rays through every pixel centre: ``origins, directions [H, W, 3]``.

    One compiled program per camera (the pose is checked here, eagerly, first)."""
    return _camera_rays(camera, _check_pose(c2w))


@functools.partial(jax.jit, static_argnums=0)
def _camera_rays(camera: Camera, c2w: Array) -> Rays:
    return rays_through(camera, c2w, pixel_centers(camera, c2w.dtype))


def project(camera: Camera, c2w: Array, points: Array) -> Array:
    """Image coordinates ``[..., 2]`` (u, v) of world points ``points [..., 3]``."""
    c2w = _check_pose(c2w)
    R, o = c2w[:3, :3], c2w[:3, 3]
    points = jnp.asarray(points)
    p_cam = jnp.einsum("ji,...j->...i", R, points - jnp.broadcast_to(o, points.shape))  # R^T(p-o)
    depth = -p_cam[..., 2]
    u = camera.cx + camera.focal * p_cam[..., 0] / depth
    v = camera.cy - camera.focal * p_cam[..., 1] / depth
    return jnp.stack([u, v], axis=-1)


def in_image(camera: Camera, c2w: Array, points: Array) -> Array:
    """Boolean ``[...]``: whether each world point ``points [..., 3]`` lies in front of the
    camera at ``c2w`` and projects inside its image (``0 <= u <= width``, ``0 <= v <=
    height``, the border included)."""
    c2w = _check_pose(c2w)
    points = jnp.asarray(points)
    ahead = (points - jnp.broadcast_to(c2w[:3, 3], points.shape)) @ -c2w[:3, 2] > 0
    uv = project(camera, c2w, points)
    u, v = uv[..., 0], uv[..., 1]
    return ahead & (u >= 0) & (u <= camera.width) & (v >= 0) & (v <= camera.height)


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world ``[4, 4]`` (float64 numpy) for a camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    forward = target - eye
    if not np.all(np.isfinite(forward)) or np.linalg.norm(forward) == 0:
        raise ValueError(f"look_at: eye {eye} and target {target} must be finite and distinct")
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:  # looking along `up`: pick any perpendicular
        right = np.cross(forward, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, true_up, -forward, eye
    return c2w


def orbit_poses(
    n: int,
    radius: float,
    elevation_range_deg: tuple[float, float] = (15.0, 45.0),
    target=(0.0, 0.0, 0.0),
    azimuth_offset_deg: float = 0.0,
) -> np.ndarray:
    """``n`` deterministic camera poses ``[n, 4, 4]`` on a sphere of ``radius`` around ``target``.

    Azimuths follow the golden angle (even coverage for any ``n``); elevations sweep the range.
    """
    if n < 1 or radius <= 0:
        raise ValueError(f"orbit_poses needs n >= 1 and radius > 0, got n={n}, radius={radius}")
    lo, hi = elevation_range_deg
    k = np.arange(n)
    golden = np.pi * (3.0 - np.sqrt(5.0))
    az = k * golden + np.deg2rad(azimuth_offset_deg)
    el = np.deg2rad(lo + (hi - lo) * (k + 0.5) / n)  # one pose sits mid-range
    target = np.asarray(target, dtype=np.float64)
    eyes = target + radius * np.stack(
        [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1
    )
    return np.stack([look_at(e, target) for e in eyes])


@jax.jit
def intersect_box(
    origins: Array, directions: Array, box_min, box_max
) -> tuple[Array, Array, Array]:
    """Slab intersection of rays with an axis-aligned box.

    Returns ``(near, far, hit)``, each ``[...]``. ``near`` is clamped to 0 (rays starting inside
    the box start at their origin); ``hit`` is ``far > near`` (a ray touching the box in one
    point is a miss; a ray running inside a face plane or along an edge counts as inside, the
    box being closed). A zero direction is a miss. Where ``hit`` is False, ``near = far = 0``.
    Direction components equal to 0 are handled exactly: such a ray is inside that slab for
    all ``t`` iff its origin is.
    Jitted: called eagerly (set-up, evaluation) it is one program per shape, not twenty.
    """
    o, d = jnp.asarray(origins), jnp.asarray(directions)
    lo = jnp.broadcast_to(jnp.asarray(box_min, o.dtype), o.shape)
    hi = jnp.broadcast_to(jnp.asarray(box_max, o.dtype), o.shape)
    parallel = d == 0
    d_safe = jnp.where(parallel, 1.0, d)
    t0, t1 = (lo - o) / d_safe, (hi - o) / d_safe
    inside_slab = (o >= lo) & (o <= hi)
    big = jnp.asarray(jnp.inf, o.dtype)
    tmin = jnp.where(parallel, jnp.where(inside_slab, -big, big), jnp.minimum(t0, t1))
    tmax = jnp.where(parallel, jnp.where(inside_slab, big, -big), jnp.maximum(t0, t1))
    near = jnp.maximum(jnp.max(tmin, axis=-1), 0.0)
    far = jnp.min(tmax, axis=-1)
    hit = (far > near) & jnp.isfinite(far)  # a zero direction "stays inside" forever: a miss
    zero = jnp.zeros_like(near)
    return jnp.where(hit, near, zero), jnp.where(hit, far, zero), hit


def intersect_sphere(
    origins: Array, directions: Array, center, radius
) -> tuple[Array, Array, Array]:
    """Intersection of rays (unit directions) with a sphere; same contract as ``intersect_box``.

    Uses the numerically stable form of the quadratic (no cancellation for distant spheres);
    tangent rays have an empty interval and are misses.
    """
    o, d = jnp.asarray(origins), jnp.asarray(directions)
    oc = o - jnp.broadcast_to(jnp.asarray(center, o.dtype), o.shape)
    b = jnp.sum(oc * d, axis=-1)  # half the linear coefficient, |d| = 1
    # Discriminant as r^2 - |oc - b d|^2: no cancellation between b^2 and |oc|^2.
    perp = oc - b[..., None] * d
    disc = radius**2 - jnp.sum(perp * perp, axis=-1)
    hit0 = disc > 0
    sq = jnp.sqrt(jnp.where(hit0, disc, 0.0))
    t0, t1 = -b - sq, -b + sq
    near = jnp.maximum(t0, 0.0)
    far = t1
    hit = hit0 & (far > near)
    zero = jnp.zeros_like(near)
    return jnp.where(hit, near, zero), jnp.where(hit, far, zero), hit
