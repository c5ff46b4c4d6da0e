"""Analytic primitives of homogeneous (or Gaussian) density and isotropic emission.

Every primitive ``k`` carries a density ``sigma_k`` (1/length; for a Gaussian blob the *peak*
density) and an emitted radiance ``color_k`` (linear RGB). A scene's field is

    sigma(x) = sum_k sigma_k(x),        c(x) = sum_k sigma_k(x) c_k / sigma(x)   (0 where sigma = 0)

i.e. overlaps add densities and emission is density-weighted (``sigma c = sum sigma_k c_k``).

Kinds
-----
- ``Sphere(center, radius)``, ``Box(center, size)`` (axis-aligned), ``Ellipsoid(center, radii,
  rotation)``, ``Shell(center, inner_radius, outer_radius)`` (the region between two concentric
  spheres): piecewise constant, solved exactly (``solver.py``).
- ``GaussianBlob(center, std, rotation)`` or with a full ``covariance``: smooth density
  ``sigma_k exp(-1/2 (x - mu)^T Sigma^-1 (x - mu))``; its optical depth along a ray is a closed
  form in ``erf`` (``gauss_optical_depth``).

Rotations are 3x3 matrices ``R`` mapping the primitive's local axes to world axes; TOML files
give them as ``rotation_deg = [rx, ry, rz]``, composed as ``R = Rz @ Ry @ Rx`` (``euler_xyz``).

Membership of hard primitives uses open sets (``|x - c| < r``): boundaries have measure zero
along a generic ray, and a tangent ray (zero-length chord) sees nothing.

The ``pack``\\ ed form (``PackedScene``) is a NamedTuple of arrays grouped by kind; the array
functions below take it and are pure, jittable and vmappable. Their dtype follows ``x``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import erfc, erfcx

# The exact solver's default absolute error target per ray for its numerical parts (blob
# colour and depth); one definition, used by ``solve`` and ``Scene.ground_truth_kind``.
SOLVER_TOL = 1e-11

Array = jax.Array
Vec3 = tuple[float, float, float]


def euler_xyz(degrees) -> np.ndarray:
    """Rotation matrix ``Rz @ Ry @ Rx`` from angles ``[rx, ry, rz]`` in degrees (float64)."""
    rx, ry, rz = np.deg2rad(np.asarray(degrees, dtype=np.float64))
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _t3(v) -> Vec3:
    a = np.broadcast_to(np.asarray(v, dtype=np.float64), (3,))
    return (float(a[0]), float(a[1]), float(a[2]))


def as_matrix3(m) -> tuple[Vec3, Vec3, Vec3]:
    a = np.asarray(m, dtype=np.float64).reshape(3, 3)
    return (_t3(a[0]), _t3(a[1]), _t3(a[2]))


_IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


@dataclass(frozen=True)
class Sphere:
    center: Vec3
    radius: float
    sigma: float
    color: Vec3

    hard = True

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        c = np.asarray(self.center)
        return c - self.radius, c + self.radius


@dataclass(frozen=True)
class Box:
    """Axis-aligned box ``center +- size / 2``."""

    center: Vec3
    size: Vec3
    sigma: float
    color: Vec3

    hard = True

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        c, h = np.asarray(self.center), 0.5 * np.asarray(self.size)
        return c - h, c + h


@dataclass(frozen=True)
class Ellipsoid:
    """``{x : |diag(1/radii) R^T (x - center)| < 1}``."""

    center: Vec3
    radii: Vec3
    sigma: float
    color: Vec3
    rotation: tuple[Vec3, Vec3, Vec3] = _IDENTITY

    hard = True

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        # Half-extent along world axis i: |row_i(R diag(radii))|.
        M = np.asarray(self.rotation) * np.asarray(self.radii)[None, :]
        h = np.linalg.norm(M, axis=1)
        c = np.asarray(self.center)
        return c - h, c + h


@dataclass(frozen=True)
class Shell:
    """The region ``inner_radius < |x - center| < outer_radius``."""

    center: Vec3
    inner_radius: float
    outer_radius: float
    sigma: float
    color: Vec3

    hard = True

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        c = np.asarray(self.center)
        return c - self.outer_radius, c + self.outer_radius


@dataclass(frozen=True)
class GaussianBlob:
    """Density ``sigma exp(-1/2 (x - mu)^T C^-1 (x - mu))``, ``C = R diag(std^2) R^T``.

    ``sigma`` is the peak density (1/length) at ``center``; ``std`` the standard deviations
    along the local axes. A full covariance is accepted via ``from_covariance``.
    """

    center: Vec3
    std: Vec3
    sigma: float
    color: Vec3
    rotation: tuple[Vec3, Vec3, Vec3] = _IDENTITY

    hard = False

    @staticmethod
    def from_covariance(center, covariance, sigma, color) -> GaussianBlob:
        C = np.asarray(covariance, dtype=np.float64).reshape(3, 3)
        evals, evecs = np.linalg.eigh(0.5 * (C + C.T))
        if np.any(evals <= 0):
            raise ValueError(f"covariance must be symmetric positive definite, eigenvalues {evals}")
        if np.linalg.det(evecs) < 0:
            evecs[:, 0] *= -1
        return GaussianBlob(
            _t3(center), _t3(np.sqrt(evals)), float(sigma), _t3(color), as_matrix3(evecs)
        )

    def covariance(self) -> np.ndarray:
        R = np.asarray(self.rotation)
        return R @ np.diag(np.square(self.std)) @ R.T


Primitive = Sphere | Box | Ellipsoid | Shell | GaussianBlob


class PackedScene(NamedTuple):
    """Primitive parameters grouped by kind (leading axis = primitive index), float64 numpy.

    ``*_W`` are whitening matrices: local = W (x - center) maps the primitive to the unit ball
    (ellipsoids, spheres) or to a standard normal (blobs).
    """

    ell_center: np.ndarray  # [E, 3]   spheres and ellipsoids
    ell_W: np.ndarray  # [E, 3, 3]
    ell_sigma: np.ndarray  # [E]
    ell_color: np.ndarray  # [E, 3]
    box_lo: np.ndarray  # [B, 3]
    box_hi: np.ndarray  # [B, 3]
    box_sigma: np.ndarray  # [B]
    box_color: np.ndarray  # [B, 3]
    shell_center: np.ndarray  # [S, 3]
    shell_r_in: np.ndarray  # [S]
    shell_r_out: np.ndarray  # [S]
    shell_sigma: np.ndarray  # [S]
    shell_color: np.ndarray  # [S, 3]
    gauss_center: np.ndarray  # [G, 3]
    gauss_W: np.ndarray  # [G, 3, 3]
    gauss_sigma: np.ndarray  # [G]
    gauss_color: np.ndarray  # [G, 3]

    @property
    def n_hard_intervals(self) -> int:
        """Number of ``[enter, exit]`` intervals a ray can have with the hard primitives."""
        return len(self.ell_sigma) + len(self.box_sigma) + 2 * len(self.shell_sigma)

    @property
    def n_gauss(self) -> int:
        return len(self.gauss_sigma)


def pack(primitives) -> PackedScene:
    """Group primitives by kind into float64 arrays (see ``PackedScene``)."""
    ell, box, shell, gauss = [], [], [], []
    for p in primitives:
        if isinstance(p, Sphere):
            ell.append((p.center, np.eye(3) / p.radius, p.sigma, p.color))
        elif isinstance(p, Ellipsoid):
            W = np.diag(1.0 / np.asarray(p.radii)) @ np.asarray(p.rotation).T
            ell.append((p.center, W, p.sigma, p.color))
        elif isinstance(p, Box):
            lo, hi = p.aabb()
            box.append((lo, hi, p.sigma, p.color))
        elif isinstance(p, Shell):
            shell.append((p.center, p.inner_radius, p.outer_radius, p.sigma, p.color))
        elif isinstance(p, GaussianBlob):
            W = np.diag(1.0 / np.asarray(p.std)) @ np.asarray(p.rotation).T
            gauss.append((p.center, W, p.sigma, p.color))
        else:
            raise TypeError(f"not a primitive: {p!r}")

    def cols(rows, shapes):
        if not rows:
            return [np.zeros((0, *s)) for s in shapes]
        return [np.asarray([r[i] for r in rows], dtype=np.float64) for i in range(len(shapes))]

    e = cols(ell, [(3,), (3, 3), (), (3,)])
    b = cols(box, [(3,), (3,), (), (3,)])
    s = cols(shell, [(3,), (), (), (), (3,)])
    g = cols(gauss, [(3,), (3, 3), (), (3,)])
    return PackedScene(*e, *b, *s, *g)


def cast(packed: PackedScene, dtype) -> PackedScene:
    """The packed arrays as ``jnp`` arrays of ``dtype``."""
    return PackedScene(*(jnp.asarray(a, dtype) for a in packed))


# ----------------------------------------------------------------------------- field queries


def _lead(a: Array, ndim: int) -> Array:
    """``a`` with leading singleton axes up to ``ndim`` (explicit broadcasting: the test suite
    runs with ``jax_numpy_rank_promotion = "raise"``)."""
    return a.reshape((1,) * (ndim - a.ndim) + a.shape)


def _density_terms(p: PackedScene, x: Array) -> tuple[Array, Array]:
    """Per-primitive densities ``[..., K]`` and colours ``[K, 3]`` at points ``x [..., 3]``."""
    xk = x[..., None, :]  # [..., 1, 3]
    n = xk.ndim
    le = jnp.einsum("eij,...ej->...ei", p.ell_W, xk - _lead(p.ell_center, n))
    s_ell = jnp.where(jnp.sum(le * le, axis=-1) < 1.0, _lead(p.ell_sigma, n - 1), 0.0)
    inside_b = jnp.all((xk > _lead(p.box_lo, n)) & (xk < _lead(p.box_hi, n)), axis=-1)
    s_box = jnp.where(inside_b, _lead(p.box_sigma, n - 1), 0.0)
    rs = jnp.sum(jnp.square(xk - _lead(p.shell_center, n)), axis=-1)
    inside_s = (rs > _lead(p.shell_r_in**2, n - 1)) & (rs < _lead(p.shell_r_out**2, n - 1))
    s_shell = jnp.where(inside_s, _lead(p.shell_sigma, n - 1), 0.0)
    lg = jnp.einsum("gij,...gj->...gi", p.gauss_W, xk - _lead(p.gauss_center, n))
    s_g = _lead(p.gauss_sigma, n - 1) * jnp.exp(-0.5 * jnp.sum(lg * lg, axis=-1))
    sig = jnp.concatenate([s_ell, s_box, s_shell, s_g], axis=-1)
    col = jnp.concatenate([p.ell_color, p.box_color, p.shell_color, p.gauss_color], axis=0)
    return sig, col


def density(p: PackedScene, x: Array) -> Array:
    """Total density ``sigma(x) [...]`` at ``x [..., 3]`` (dtype of ``x``)."""
    p = cast(p, x.dtype)
    sig, _ = _density_terms(p, x)
    return jnp.sum(sig, axis=-1)


def emission(p: PackedScene, x: Array) -> Array:
    """Emitted radiance ``c(x) [..., 3]`` = sum sigma_k c_k / sum sigma_k (0 where sigma = 0)."""
    p = cast(p, x.dtype)
    sig, col = _density_terms(p, x)
    total = jnp.sum(sig, axis=-1, keepdims=True)
    num = jnp.einsum("...k,kc->...c", sig, col)
    ok = total > 0
    return jnp.where(ok, num / jnp.where(ok, total, 1.0), 0.0)


def density_and_emission(p: PackedScene, x: Array) -> tuple[Array, Array]:
    """``(density(p, x), emission(p, x))`` from one evaluation of the primitives."""
    p = cast(p, x.dtype)
    sig, col = _density_terms(p, x)
    total = jnp.sum(sig, axis=-1)
    num = jnp.einsum("...k,kc->...c", sig, col)
    ok = total[..., None] > 0
    return total, jnp.where(ok, num / jnp.where(ok, total[..., None], 1.0), 0.0)


# ----------------------------------------------------------------------------- ray queries


class GaussRay(NamedTuple):
    """A Gaussian blob restricted to a ray: ``sigma(t) = peak exp(-1/2 qmin - k^2 (t - tc)^2)``.

    All ``[..., G]``. ``k = sqrt(a / 2)`` with ``a = |W d|^2``; ``qmin`` is the squared
    Mahalanobis distance of the closest approach at ``tc``.
    """

    tc: Array
    k: Array
    qmin: Array
    peak: Array


def gauss_on_ray(p: PackedScene, o: Array, d: Array) -> GaussRay:
    """Restrict every blob to the rays ``o, d [..., 3]`` (see ``GaussRay``)."""
    lo = jnp.einsum(
        "gij,...gj->...gi", p.gauss_W, o[..., None, :] - _lead(p.gauss_center, o.ndim + 1)
    )
    ld = jnp.einsum("gij,...j->...gi", p.gauss_W, d)
    a = jnp.sum(ld * ld, axis=-1)
    tc = -jnp.sum(lo * ld, axis=-1) / a
    perp = lo + tc[..., None] * ld
    qmin = jnp.sum(perp * perp, axis=-1)
    return GaussRay(tc, jnp.sqrt(0.5 * a), qmin, jnp.broadcast_to(p.gauss_sigma, tc.shape))


def gauss_sigma_at(g: GaussRay, t: Array) -> Array:
    """Blob densities ``[..., G]`` at ray distance ``t [...]``."""
    u = g.k * (t[..., None] - g.tc)
    return g.peak * jnp.exp(-0.5 * g.qmin - u * u)


def _erf_diff_scaled(u1: Array, u2: Array, qmin: Array) -> Array:
    """``exp(-qmin / 2) (erf(u2) - erf(u1))`` for ``u1 <= u2`` without cancellation.

    Both ends on one side of 0 (a tail): ``erf(u2) - erf(u1) = erfc(u1) - erfc(u2)`` is written
    with the scaled ``erfcx(u) = exp(u^2) erfc(u)`` and the Gaussian factor folded in,
    ``exp(-qmin/2 - u1^2) (erfcx(u1) - erfcx(u2) exp(-(u2 - u1)(u2 + u1)))``, which neither
    underflows far out in the tails nor cancels. Straddling 0 the difference is >= erf-sized and
    ``2 - erfc(u2) - erfc(-u1)`` is accurate.
    """
    right = u1 >= 0  # both >= 0
    left = u2 <= 0  # both <= 0
    # Tail on the right (use u1 >= 0): guard arguments so the unused branches stay finite.
    a1, a2 = jnp.where(right, u1, 0.0), jnp.where(right, u2, 0.0)
    tail_r = jnp.exp(-0.5 * qmin - a1 * a1) * (
        erfcx(a1) - erfcx(a2) * jnp.exp(-(a2 - a1) * (a2 + a1))
    )
    b1, b2 = jnp.where(left, -u2, 0.0), jnp.where(left, -u1, 0.0)  # 0 <= b1 <= b2
    tail_l = jnp.exp(-0.5 * qmin - b1 * b1) * (
        erfcx(b1) - erfcx(b2) * jnp.exp(-(b2 - b1) * (b2 + b1))
    )
    c1, c2 = jnp.where(right | left, -1.0, u1), jnp.where(right | left, 1.0, u2)
    mid = jnp.exp(-0.5 * qmin) * (2.0 - erfc(c2) - erfc(-c1))
    return jnp.where(right, tail_r, jnp.where(left, tail_l, mid))


def gauss_optical_depth(g: GaussRay, t1: Array, t2: Array) -> Array:
    """Per-blob optical depth ``int_{t1}^{t2} sigma_g(t) dt [..., G]`` for ``t1 <= t2 [...]``.

    Closed form: ``peak sqrt(pi) / (2 k) exp(-qmin/2) (erf(k (t2 - tc)) - erf(k (t1 - tc)))``,
    evaluated by ``_erf_diff_scaled``. Exact to float rounding (relative), also in the far tails.
    """
    u1 = g.k * (t1[..., None] - g.tc)
    u2 = g.k * (t2[..., None] - g.tc)
    return g.peak * (0.5 * np.sqrt(np.pi)) / g.k * _erf_diff_scaled(u1, u2, g.qmin)


# ------------------------------------------- the same ray queries, one [R] array per quantity
#
# XLA on the CPU fuses long chains of elementwise ops on [R] arrays into one fast loop, but
# handles small trailing axes ([R, K] with einsum, sort, cumsum) an order of magnitude slower.
# The solver therefore works on lists of [R] arrays ("structure of arrays").


def _ball_chord_soa(lo, ld):
    """Chord of rays (lists of 3 ``[R]`` arrays) with the unit ball."""
    a = ld[0] * ld[0] + ld[1] * ld[1] + ld[2] * ld[2]
    tc = -(lo[0] * ld[0] + lo[1] * ld[1] + lo[2] * ld[2]) / a
    perp = [lo[i] + tc * ld[i] for i in range(3)]
    disc = 1.0 - (perp[0] * perp[0] + perp[1] * perp[1] + perp[2] * perp[2])
    hit = disc > 0
    half = jnp.sqrt(jnp.where(hit, disc, 0.0) / a)
    return tc - half, tc + half, hit


def _affine_soa(W, c, o, d):
    lo = [sum(W[i, j] * (o[j] - c[j]) for j in range(3)) for i in range(3)]
    ld = [sum(W[i, j] * d[j] for j in range(3)) for i in range(3)]
    return lo, ld


def hard_intervals_soa(p: PackedScene, o: list, d: list) -> list:
    """Hard-primitive intervals for rays given as ``o, d``: lists of 3 ``[R]`` arrays.

    Returns a list of ``(enter, exit, hit, sigma, sigma * color)`` per interval (``[R]``
    arrays, then a scalar and a ``[3]`` vector), one entry per hard primitive in packing order
    (ellipsoids, boxes, shells; a shell gives its outer and inner spheres).
    """
    out = []
    for e in range(len(p.ell_sigma)):
        t0, t1, hit = _ball_chord_soa(*_affine_soa(p.ell_W[e], p.ell_center[e], o, d))
        out.append((t0, t1, hit, p.ell_sigma[e], p.ell_sigma[e] * p.ell_color[e]))
    for b in range(len(p.box_sigma)):
        tmin = tmax = None
        for i in range(3):
            lo, hi = p.box_lo[b, i], p.box_hi[b, i]
            par = d[i] == 0
            ds = jnp.where(par, 1.0, d[i])
            ta, tb = (lo - o[i]) / ds, (hi - o[i]) / ds
            inside = (o[i] > lo) & (o[i] < hi)
            mn = jnp.where(par, jnp.where(inside, -jnp.inf, jnp.inf), jnp.minimum(ta, tb))
            mx = jnp.where(par, jnp.where(inside, jnp.inf, -jnp.inf), jnp.maximum(ta, tb))
            tmin = mn if tmin is None else jnp.maximum(tmin, mn)
            tmax = mx if tmax is None else jnp.minimum(tmax, mx)
        out.append((tmin, tmax, tmax > tmin, p.box_sigma[b], p.box_sigma[b] * p.box_color[b]))
    shell_second = []
    for s in range(len(p.shell_sigma)):
        c = p.shell_center[s]
        oc = [o[i] - c[i] for i in range(3)]
        ro, ri = p.shell_r_out[s], p.shell_r_in[s]
        a_in, a_out, hit_o = _ball_chord_soa([x / ro for x in oc], [x / ro for x in d])
        b_in, b_out, hit_i = _ball_chord_soa([x / ri for x in oc], [x / ri for x in d])
        hit_i = hit_i & hit_o
        sc = p.shell_sigma[s] * p.shell_color[s]
        out.append((a_in, jnp.where(hit_i, b_in, a_out), hit_o, p.shell_sigma[s], sc))
        shell_second.append((jnp.where(hit_i, b_out, a_out), a_out, hit_i, p.shell_sigma[s], sc))
    return out + shell_second
