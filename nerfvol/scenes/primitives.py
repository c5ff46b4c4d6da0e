"""Analytic primitives of homogeneous (or Gaussian) density and isotropic emission.

Every primitive ``k`` carries a density ``sigma_k`` (1/length; for a Gaussian blob the *peak*
density) and an emitted radiance ``color_k`` (linear RGB). A scene's field is

    sigma(x) = sum_k sigma_k(x),        c(x) = sum_k sigma_k(x) c_k / sigma(x)   (0 where sigma = 0)

i.e. overlaps add densities and emission is density-weighted (``sigma c = sum sigma_k c_k``).

Kinds
-----
- ``Sphere(center, radius)``, ``Box(center, size)`` (axis-aligned), ``Ellipsoid(center, radii,
  rotation)``, ``Shell(center, inner_radius, outer_radius)`` (the region between two concentric
  spheres): piecewise constant (``hard``), solved exactly (``solver.py``).
- ``GaussianBlob(center, std, rotation)`` or with a full ``covariance``: smooth density
  ``sigma_k exp(-1/2 (x - mu)^T Sigma^-1 (x - mu))``; its optical depth along a ray is a closed
  form in ``erf`` (``gauss_optical_depth``).

Rotations are 3x3 matrices ``R`` mapping the primitive's local axes to world axes; TOML files
give them as ``rotation_deg = [rx, ry, rz]``, composed as ``R = Rz @ Ry @ Rx`` (``euler_xyz``).

Membership of hard primitives uses open sets (``|x - c| < r``): boundaries have measure zero
along a generic ray, and a tangent ray (zero-length chord) sees nothing.

One place per kind
------------------
Each kind is a frozen dataclass (a ``Primitive``) that says everything about itself: its TOML
keys and how to read them (``from_toml``, used by ``loader.py``), its box (``aabb``), whether
it is ``hard``, how it packs (``family`` and ``pack_row``) and, for a hard kind, its surface
(``inside``, ``closest``, ``area``, ``sample``: used by ``nerfvol.surface``). ``@register``
adds it to ``KINDS`` (TOML name -> class).

The array side is grouped by *family*: kinds that share one packed layout (a sphere packs as an
ellipsoid). A ``Family`` (in ``FAMILIES``, registration order = packing order) names its
arrays (a NamedTuple, leading axis = item) and the functions on them: the density at points,
the exact ray intervals of a hard family (the solver's segments), and per-item upper bounds of
the density in grid cells (``occupancy.cell_density_bound``). Adding a hard kind is one class
(and, for a new layout, one family) in this file; a soft kind also needs the solver's panel
quadrature to know its along-ray closed forms (today: Gaussian blobs only, ``GaussRay``).

The ``pack``\\ ed form (``PackedScene``: one arrays tuple per family) is a pytree; the array
functions below take it and are pure, jittable and vmappable. Their dtype follows ``x``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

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


def _lead(a: Array, ndim: int) -> Array:
    """``a`` with leading singleton axes up to ``ndim`` (explicit broadcasting: the test suite
    runs with ``jax_numpy_rank_promotion = "raise"``)."""
    return a.reshape((1,) * (ndim - a.ndim) + a.shape)


# ----------------------------------------------------------------------------- registries


class Primitive:
    """What every kind says about itself (see the module docstring, "One place per kind").

    Class attributes: ``kind`` (TOML name), ``family`` (its ``FAMILIES`` entry), ``hard``
    (piecewise-constant density with a surface, solved by intervals), ``toml_keys`` (its own
    TOML keys besides kind, name, sigma, color) and ``toml_optional`` (those it may omit).
    """

    kind: ClassVar[str]
    family: ClassVar[str]
    hard: ClassVar[bool]
    toml_keys: ClassVar[tuple[str, ...]]
    toml_optional: ClassVar[frozenset[str]] = frozenset()

    def pack_row(self) -> tuple:
        """This primitive's row of its family's arrays (float64-convertible values)."""
        raise NotImplementedError

    @classmethod
    def from_toml(cls, ctx, where: str, t: dict, center, sigma, color, rotation) -> Primitive:
        """The primitive of TOML table ``t`` (already checked: the common keys, given here
        parsed, and that only this kind's keys appear); ``ctx`` validates and fails (loader)."""
        raise NotImplementedError

    # The surface of a hard kind (float64 numpy; nerfvol.surface), points x [N, 3].
    def inside(self, x: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether points are inside by more than ``margin`` (approximately, for the
        ellipsoid: in its normalised coordinates) ``[N]``."""
        raise TypeError(f"no surface for {self!r}")

    def closest(self, x: np.ndarray) -> np.ndarray:
        """Closest points ``[N, 3]`` on the boundary."""
        raise TypeError(f"no surface for {self!r}")

    def area(self) -> float:
        """Surface area (used to split surface samples between primitives)."""
        raise TypeError(f"no surface for {self!r}")

    def sample(self, n: int, rng) -> np.ndarray:
        """``n`` points uniform by area on the boundary ``[n, 3]``."""
        raise TypeError(f"no surface for {self!r}")

    def dilated(self, margin: float) -> Primitive:
        """The same kind grown so that it holds every point within ``margin >= 0`` of this
        one (exactly that set for a sphere and a shell; a little more at a box's edges and
        corners and along an ellipsoid's longer axes). ``nerfvol.geometry``'s margin."""
        raise TypeError(f"{self!r} has no surface to grow (Scene.dilated grows hard ones only)")


KINDS: dict[str, type[Primitive]] = {}  # TOML name -> class, in registration order


def register(cls: type[Primitive]) -> type[Primitive]:
    """Class decorator: add a kind to ``KINDS`` (its family must be registered first)."""
    if cls.family not in FAMILIES:
        raise ValueError(f"{cls.__name__}: family {cls.family!r} is not registered")
    KINDS[cls.kind] = cls
    return cls


Interval = tuple  # (enter [R], exit [R], hit [R] bool, sigma (scalar), sigma * color [3])


@dataclass(frozen=True)
class Family:
    """One packed layout and the array functions on it (see the module docstring).

    - ``arrays``: a NamedTuple type, one field per array (leading axis = item, float64 numpy
      when packed); ``shapes``: each field's per-item shape; it must have ``sigma`` and
      ``color [K, 3]``.
    - ``density(a, xk) -> [..., K]``: the items' densities at points ``xk [..., 1, 3]``.
    - ``cell_terms(a, c_lo, c_hi)``: yields, per item of positive density, an upper bound
      ``[...]`` of its density in each cell ``c_lo .. c_hi [..., 3]`` (numpy, cell by cell:
      any block of cells; a hard item's is 0 outside its ``boxes``).
    - ``intervals(a, o, d)`` (hard families; None for soft ones): the exact intervals of rays
      ``o, d`` (lists of 3 ``[R]`` arrays) with every item, as a tuple of *ranks*, each a
      list of ``Interval``; the solver takes rank 0 of every family, then rank 1, ... (the
      order only affects rounding: it is fixed so results are reproducible bit for bit).
      ``intervals_per_item`` counts them.
    - ``boxes(a) -> (lo, hi) [K, 3]`` (hard families): each item's bounding box;
      ``empty(far) -> row``: an item at ``far`` (a coordinate outside every scene) of density 0,
      which no ray reaches (``culled.py`` fills its empty slots with it).
    """

    name: str
    arrays: type
    shapes: tuple
    density: Callable
    cell_terms: Callable
    intervals: Callable | None = None
    intervals_per_item: int = 0
    boxes: Callable | None = None
    empty: Callable | None = None

    @property
    def hard(self) -> bool:
        return self.intervals is not None


FAMILIES: dict[str, Family] = {}  # name -> family, in packing order


def _register_family(f: Family) -> Family:
    FAMILIES[f.name] = f
    return f


# ----------------------------------------------------------------------------- geometry helpers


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


def _dist_to_cells(c, c_lo, c_hi):
    """Smallest and largest distance from point ``c [3]`` to each cell."""
    near = np.clip(c, c_lo, c_hi) - c
    far = np.maximum(np.abs(c_lo - c), np.abs(c_hi - c))
    return np.linalg.norm(near, axis=-1), np.linalg.norm(far, axis=-1)


def _whitened_min_norm(W, c, c_lo, c_hi):
    """Lower bound of ``min |W (y - c)|`` over each cell: the distance of the cell centre's
    image minus the image's largest reach (the cell's image lies in that ball)."""
    center, half = 0.5 * (c_lo + c_hi), 0.5 * (c_hi - c_lo)
    img = (center - c) @ W.T
    reach = half @ np.abs(W).T
    return np.maximum(np.linalg.norm(img, axis=-1) - np.linalg.norm(reach, axis=-1), 0.0)


def _aabb_overlap(a_lo, a_hi, c_lo, c_hi):
    return np.all((a_lo < c_hi) & (a_hi > c_lo), axis=-1)


def _unit_vectors(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _sphere_closest(center, radius, x):
    v = x - np.asarray(center)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    u = np.where(n > 0, v / np.where(n > 0, n, 1.0), np.array([1.0, 0.0, 0.0]))
    return np.asarray(center) + radius * u


# ----------------------------------------------------------------------------- ellipsoids


class EllArrays(NamedTuple):
    """Spheres and ellipsoids: ``local = W (x - center)`` maps each onto the unit ball."""

    center: np.ndarray  # [E, 3]
    W: np.ndarray  # [E, 3, 3]
    sigma: np.ndarray  # [E]
    color: np.ndarray  # [E, 3]


def _ell_density(a: EllArrays, xk: Array) -> Array:
    n = xk.ndim
    le = jnp.einsum("eij,...ej->...ei", a.W, xk - _lead(a.center, n))
    return jnp.where(jnp.sum(le * le, axis=-1) < 1.0, _lead(a.sigma, n - 1), 0.0)


def _ell_intervals(a: EllArrays, o: list, d: list) -> tuple[list]:
    out = []
    for e in range(len(a.sigma)):
        t0, t1, hit = _ball_chord_soa(*_affine_soa(a.W[e], a.center[e], o, d))
        out.append((t0, t1, hit, a.sigma[e], a.sigma[e] * a.color[e]))
    return (out,)


def _ell_cells(a: EllArrays, c_lo, c_hi) -> Iterator[np.ndarray]:
    """Spheres exactly (distance to the cell); ellipsoids by their box and a whitened ball."""
    for c, W, s in zip(a.center, a.W, a.sigma, strict=True):
        if s <= 0:
            continue
        if np.allclose(W, W[0, 0] * np.eye(3)):  # a sphere: exact distance test
            hit = _dist_to_cells(c, c_lo, c_hi)[0] < 1.0 / W[0, 0]
        else:
            h = np.linalg.norm(np.linalg.inv(W), axis=1)  # half-extents of the ellipsoid's box
            hit = _aabb_overlap(c - h, c + h, c_lo, c_hi)
            hit &= _whitened_min_norm(W, c, c_lo, c_hi) < 1.0
        yield np.where(hit, s, 0.0)


def _ell_boxes(a: EllArrays):
    if not len(a.W):
        return np.zeros((0, 3)), np.zeros((0, 3))
    ext = np.linalg.norm(np.linalg.inv(a.W), axis=-1)  # half-extents along the world axes
    return a.center - ext, a.center + ext


_register_family(
    Family(
        "ell",
        EllArrays,
        ((3,), (3, 3), (), (3,)),
        _ell_density,
        _ell_cells,
        _ell_intervals,
        intervals_per_item=1,
        boxes=_ell_boxes,
        empty=lambda far: (np.full(3, far), np.eye(3), 0.0, np.zeros(3)),
    )
)


@register
@dataclass(frozen=True)
class Sphere(Primitive):
    center: Vec3
    radius: float
    sigma: float
    color: Vec3

    kind = "sphere"
    family = "ell"
    hard = True
    toml_keys = ("center", "radius")

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        c = np.asarray(self.center)
        return c - self.radius, c + self.radius

    def pack_row(self) -> tuple:
        return (self.center, np.eye(3) / self.radius, self.sigma, self.color)

    @classmethod
    def from_toml(cls, ctx, where, t, center, sigma, color, rotation) -> Sphere:
        return cls(center, ctx.number(where, "radius", t["radius"], positive=True), sigma, color)

    def inside(self, x, margin=0.0):
        return np.linalg.norm(np.asarray(x, np.float64) - self.center, axis=-1) < (
            self.radius - margin
        )

    def dilated(self, margin):
        return dataclasses.replace(self, radius=self.radius + margin)

    def closest(self, x):
        return _sphere_closest(self.center, self.radius, np.asarray(x, np.float64))

    def area(self) -> float:
        return 4 * np.pi * self.radius**2

    def sample(self, n, rng):
        return np.asarray(self.center) + self.radius * _unit_vectors(rng, n)


@register
@dataclass(frozen=True)
class Ellipsoid(Primitive):
    """``{x : |diag(1/radii) R^T (x - center)| < 1}``."""

    center: Vec3
    radii: Vec3
    sigma: float
    color: Vec3
    rotation: tuple[Vec3, Vec3, Vec3] = _IDENTITY

    kind = "ellipsoid"
    family = "ell"
    hard = True
    toml_keys = ("center", "radii", "rotation_deg")
    toml_optional = frozenset({"rotation_deg"})

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        # Half-extent along world axis i: |row_i(R diag(radii))|.
        M = np.asarray(self.rotation) * np.asarray(self.radii)[None, :]
        h = np.linalg.norm(M, axis=1)
        c = np.asarray(self.center)
        return c - h, c + h

    def pack_row(self) -> tuple:
        W = np.diag(1.0 / np.asarray(self.radii)) @ np.asarray(self.rotation).T
        return (self.center, W, self.sigma, self.color)

    @classmethod
    def from_toml(cls, ctx, where, t, center, sigma, color, rotation) -> Ellipsoid:
        radii = ctx.vec(where, "radii", t["radii"], positive=True, scalar=True)
        return cls(center, radii, sigma, color, rotation)

    def inside(self, x, margin=0.0):
        y = (np.asarray(x, np.float64) - self.center) @ np.asarray(self.rotation)
        q = np.linalg.norm(y / np.asarray(self.radii), axis=-1)
        return q < 1.0 - margin / min(self.radii)

    def dilated(self, margin):
        # Scaled about its centre by k = 1 + margin / r_min: k E = E + (k - 1) E holds
        # E + (k - 1) r_min B, every point within margin (and reaches margin r_max / r_min).
        k = 1.0 + margin / min(self.radii)
        return dataclasses.replace(self, radii=tuple(k * r for r in self.radii))

    def closest(self, x, iters: int = 200):
        """The one-dimensional root of ``sum_i (r_i y_i / (t + r_i^2))^2 = 1`` in local
        coordinates, by bisection to float64 precision (Eberly, "Distance from a point to an
        ellipse, an ellipsoid, or a hyperellipsoid")."""
        R = np.asarray(self.rotation)
        r = np.asarray(self.radii, np.float64)
        y = (np.asarray(x, np.float64) - np.asarray(self.center)) @ R  # local coordinates
        s = np.sign(y)
        s[s == 0] = 1.0
        a = np.abs(y)
        r2 = r * r

        def g(t):
            return np.sum(np.square(r * a / (t[:, None] + r2)), axis=-1) - 1.0

        # g is decreasing on t > -min(r^2); its root is the Lagrange parameter of the closest
        # point.
        lo = np.full(len(a), -r2.min())
        hi = np.maximum(np.linalg.norm(a, axis=-1) * r.max(), 0.0) + r2.max()
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            pos = g(mid) > 0
            lo, hi = np.where(pos, mid, lo), np.where(pos, hi, mid)
            if np.all(hi - lo <= 4 * np.finfo(np.float64).eps * np.maximum(np.abs(hi), 1.0)):
                break
        t = 0.5 * (lo + hi)
        q = s * r2 * a / (t[:, None] + r2)
        return q @ R.T + np.asarray(self.center)

    def area(self) -> float:
        """Thomsen's formula, within ~1 %."""
        p = 1.6075
        a, b, c = self.radii
        return 4 * np.pi * (((a * b) ** p + (a * c) ** p + (b * c) ** p) / 3) ** (1 / p)

    def sample(self, n, rng):
        # Map the unit sphere by diag(radii); the area element scales by
        # r1 r2 r3 |u / radii|, so accept each point with probability |u / r| / max |u / r|.
        r = np.asarray(self.radii, np.float64)
        out = []
        got = 0
        while got < n:
            u = _unit_vectors(rng, 2 * n)
            w = np.linalg.norm(u / r, axis=-1) * r.min()
            u = u[rng.random(len(u)) < w]
            out.append(u)
            got += len(u)
        u = np.concatenate(out)[:n]
        return (u * r) @ np.asarray(self.rotation).T + np.asarray(self.center)


# ----------------------------------------------------------------------------- boxes


class BoxArrays(NamedTuple):
    lo: np.ndarray  # [B, 3]
    hi: np.ndarray  # [B, 3]
    sigma: np.ndarray  # [B]
    color: np.ndarray  # [B, 3]


def _box_density(a: BoxArrays, xk: Array) -> Array:
    n = xk.ndim
    inside = jnp.all((xk > _lead(a.lo, n)) & (xk < _lead(a.hi, n)), axis=-1)
    return jnp.where(inside, _lead(a.sigma, n - 1), 0.0)


def _box_intervals(a: BoxArrays, o: list, d: list) -> tuple[list]:
    """Slab test per axis; a ray parallel to a slab is inside it everywhere or nowhere."""
    out = []
    for b in range(len(a.sigma)):
        tmin = tmax = None
        for i in range(3):
            lo, hi = a.lo[b, i], a.hi[b, i]
            par = d[i] == 0
            ds = jnp.where(par, 1.0, d[i])
            ta, tb = (lo - o[i]) / ds, (hi - o[i]) / ds
            inside = (o[i] > lo) & (o[i] < hi)
            mn = jnp.where(par, jnp.where(inside, -jnp.inf, jnp.inf), jnp.minimum(ta, tb))
            mx = jnp.where(par, jnp.where(inside, jnp.inf, -jnp.inf), jnp.maximum(ta, tb))
            tmin = mn if tmin is None else jnp.maximum(tmin, mn)
            tmax = mx if tmax is None else jnp.minimum(tmax, mx)
        out.append((tmin, tmax, tmax > tmin, a.sigma[b], a.sigma[b] * a.color[b]))
    return (out,)


def _box_cells(a: BoxArrays, c_lo, c_hi) -> Iterator[np.ndarray]:
    for b_lo, b_hi, s in zip(a.lo, a.hi, a.sigma, strict=True):
        if s > 0:
            yield np.where(_aabb_overlap(b_lo, b_hi, c_lo, c_hi), s, 0.0)


_register_family(
    Family(
        "box",
        BoxArrays,
        ((3,), (3,), (), (3,)),
        _box_density,
        _box_cells,
        _box_intervals,
        intervals_per_item=1,
        boxes=lambda a: (np.asarray(a.lo), np.asarray(a.hi)),
        empty=lambda far: (np.full(3, far), np.full(3, far), 0.0, np.zeros(3)),
    )
)


@register
@dataclass(frozen=True)
class Box(Primitive):
    """Axis-aligned box ``center +- size / 2``."""

    center: Vec3
    size: Vec3
    sigma: float
    color: Vec3

    kind = "box"
    family = "box"
    hard = True
    toml_keys = ("center", "size")

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        c, h = np.asarray(self.center), 0.5 * np.asarray(self.size)
        return c - h, c + h

    def pack_row(self) -> tuple:
        lo, hi = self.aabb()
        return (lo, hi, self.sigma, self.color)

    @classmethod
    def from_toml(cls, ctx, where, t, center, sigma, color, rotation) -> Box:
        return cls(
            center, ctx.vec(where, "size", t["size"], positive=True, scalar=True), sigma, color
        )

    def inside(self, x, margin=0.0):
        lo, hi = self.aabb()
        x = np.asarray(x, np.float64)
        return np.all((x > lo + margin) & (x < hi - margin), axis=-1)

    def dilated(self, margin):  # each face out by margin: edges and corners up to sqrt(3) x
        return dataclasses.replace(self, size=tuple(e + 2.0 * margin for e in self.size))

    def closest(self, x):
        x = np.asarray(x, np.float64)
        lo, hi = self.aabb()
        q = np.clip(x, lo, hi)
        inner = np.all((x > lo) & (x < hi), axis=-1)
        if np.any(inner):  # inside: project onto the nearest face
            xi = x[inner]
            d = np.concatenate([xi - lo, hi - xi], axis=-1)  # [M, 6]
            k = np.argmin(d, axis=-1)
            qi = xi.copy()
            rows = np.arange(len(xi))
            axis = k % 3
            qi[rows, axis] = np.where(k < 3, lo[axis], hi[axis])
            q[inner] = qi
        return q

    def area(self) -> float:
        a, b, c = self.size
        return 2 * (a * b + b * c + a * c)

    def sample(self, n, rng):
        lo, hi = self.aabb()
        size = hi - lo
        face_area = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
        axis = rng.choice(3, size=n, p=face_area / face_area.sum())
        p = lo + rng.random((n, 3)) * size
        side = rng.random(n) < 0.5
        rows = np.arange(n)
        p[rows, axis] = np.where(side, lo[axis], hi[axis])
        return p


# ----------------------------------------------------------------------------- shells


class ShellArrays(NamedTuple):
    center: np.ndarray  # [S, 3]
    r_in: np.ndarray  # [S]
    r_out: np.ndarray  # [S]
    sigma: np.ndarray  # [S]
    color: np.ndarray  # [S, 3]


def _shell_density(a: ShellArrays, xk: Array) -> Array:
    n = xk.ndim
    rs = jnp.sum(jnp.square(xk - _lead(a.center, n)), axis=-1)
    inside = (rs > _lead(a.r_in**2, n - 1)) & (rs < _lead(a.r_out**2, n - 1))
    return jnp.where(inside, _lead(a.sigma, n - 1), 0.0)


def _shell_intervals(a: ShellArrays, o: list, d: list) -> tuple[list, list]:
    """Two intervals per shell (rank 0: outer entry to inner entry, or the whole outer chord
    when the ray misses the cavity; rank 1: inner exit to outer exit, empty on a miss)."""
    first, second = [], []
    for s in range(len(a.sigma)):
        c = a.center[s]
        oc = [o[i] - c[i] for i in range(3)]
        ro, ri = a.r_out[s], a.r_in[s]
        a_in, a_out, hit_o = _ball_chord_soa([x / ro for x in oc], [x / ro for x in d])
        b_in, b_out, hit_i = _ball_chord_soa([x / ri for x in oc], [x / ri for x in d])
        hit_i = hit_i & hit_o
        sc = a.sigma[s] * a.color[s]
        first.append((a_in, jnp.where(hit_i, b_in, a_out), hit_o, a.sigma[s], sc))
        second.append((jnp.where(hit_i, b_out, a_out), a_out, hit_i, a.sigma[s], sc))
    return first, second


def _shell_cells(a: ShellArrays, c_lo, c_hi) -> Iterator[np.ndarray]:
    for c, r_in, r_out, s in zip(a.center, a.r_in, a.r_out, a.sigma, strict=True):
        if s > 0:
            d_min, d_max = _dist_to_cells(c, c_lo, c_hi)
            yield np.where((d_min < r_out) & (d_max > r_in), s, 0.0)


_register_family(
    Family(
        "shell",
        ShellArrays,
        ((3,), (), (), (), (3,)),
        _shell_density,
        _shell_cells,
        _shell_intervals,
        intervals_per_item=2,
        boxes=lambda a: (
            a.center - np.asarray(a.r_out)[:, None],
            a.center + np.asarray(a.r_out)[:, None],
        ),
        empty=lambda far: (np.full(3, far), 0.5, 1.0, 0.0, np.zeros(3)),
    )
)


@register
@dataclass(frozen=True)
class Shell(Primitive):
    """The region ``inner_radius < |x - center| < outer_radius``."""

    center: Vec3
    inner_radius: float
    outer_radius: float
    sigma: float
    color: Vec3

    kind = "shell"
    family = "shell"
    hard = True
    toml_keys = ("center", "inner_radius", "outer_radius")

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        c = np.asarray(self.center)
        return c - self.outer_radius, c + self.outer_radius

    def pack_row(self) -> tuple:
        return (self.center, self.inner_radius, self.outer_radius, self.sigma, self.color)

    @classmethod
    def from_toml(cls, ctx, where, t, center, sigma, color, rotation) -> Shell:
        r_in = ctx.number(where, "inner_radius", t["inner_radius"], positive=True)
        r_out = ctx.number(where, "outer_radius", t["outer_radius"], positive=True)
        if not r_in < r_out:
            ctx.fail(where, f"'inner_radius' ({r_in}) must be < 'outer_radius' ({r_out})")
        return cls(center, r_in, r_out, sigma, color)

    def inside(self, x, margin=0.0):
        r = np.linalg.norm(np.asarray(x, np.float64) - self.center, axis=-1)
        return (r > self.inner_radius + margin) & (r < self.outer_radius - margin)

    def dilated(self, margin):
        if margin >= self.inner_radius:  # the hole closes: a ball
            return Sphere(self.center, self.outer_radius + margin, self.sigma, self.color)
        return dataclasses.replace(
            self, inner_radius=self.inner_radius - margin, outer_radius=self.outer_radius + margin
        )

    def closest(self, x):
        x = np.asarray(x, np.float64)
        qa = _sphere_closest(self.center, self.inner_radius, x)
        qb = _sphere_closest(self.center, self.outer_radius, x)
        da, db = (np.linalg.norm(q - x, axis=-1) for q in (qa, qb))
        return np.where((da < db)[:, None], qa, qb)

    def area(self) -> float:
        return 4 * np.pi * (self.inner_radius**2 + self.outer_radius**2)

    def sample(self, n, rng):
        a_in, a_out = self.inner_radius**2, self.outer_radius**2
        rad = np.where(rng.random(n) < a_in / (a_in + a_out), self.inner_radius, self.outer_radius)
        return np.asarray(self.center) + rad[:, None] * _unit_vectors(rng, n)


# ----------------------------------------------------------------------------- Gaussian blobs


class GaussArrays(NamedTuple):
    """Blobs: ``local = W (x - center)`` maps each to a standard normal."""

    center: np.ndarray  # [G, 3]
    W: np.ndarray  # [G, 3, 3]
    sigma: np.ndarray  # [G] peak densities
    color: np.ndarray  # [G, 3]


def _gauss_density(a: GaussArrays, xk: Array) -> Array:
    n = xk.ndim
    lg = jnp.einsum("gij,...gj->...gi", a.W, xk - _lead(a.center, n))
    return _lead(a.sigma, n - 1) * jnp.exp(-0.5 * jnp.sum(lg * lg, axis=-1))


def _gauss_cells(a: GaussArrays, c_lo, c_hi) -> Iterator[np.ndarray]:
    """The peak times ``exp(-q/2)`` at a lower bound ``q`` of the cell's squared Mahalanobis
    distance."""
    for c, W, s in zip(a.center, a.W, a.sigma, strict=True):
        if s > 0:
            q = _whitened_min_norm(W, c, c_lo, c_hi) ** 2
            yield s * np.exp(-0.5 * q)


_register_family(
    Family("gauss", GaussArrays, ((3,), (3, 3), (), (3,)), _gauss_density, _gauss_cells)
)


@register
@dataclass(frozen=True)
class GaussianBlob(Primitive):
    """Density ``sigma exp(-1/2 (x - mu)^T C^-1 (x - mu))``, ``C = R diag(std^2) R^T``.

    ``sigma`` is the peak density (1/length) at ``center``; ``std`` the standard deviations
    along the local axes. A full covariance is accepted via ``from_covariance``. Soft: no
    surface, and its tails reach everywhere (below any occupancy threshold somewhere).
    """

    center: Vec3
    std: Vec3
    sigma: float
    color: Vec3
    rotation: tuple[Vec3, Vec3, Vec3] = _IDENTITY

    kind = "gaussian"
    family = "gauss"
    hard = False
    toml_keys = ("center", "std", "covariance", "rotation_deg")
    toml_optional = frozenset({"std", "covariance", "rotation_deg"})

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

    def pack_row(self) -> tuple:
        W = np.diag(1.0 / np.asarray(self.std)) @ np.asarray(self.rotation).T
        return (self.center, W, self.sigma, self.color)

    @classmethod
    def from_toml(cls, ctx, where, t, center, sigma, color, rotation) -> GaussianBlob:
        if ("std" in t) == ("covariance" in t):
            ctx.fail(where, "give exactly one of 'std' or 'covariance'")
        if "std" in t:
            std = ctx.vec(where, "std", t["std"], positive=True, scalar=True)
            return cls(center, std, sigma, color, rotation)
        if "rotation_deg" in t:
            ctx.fail(where, "'rotation_deg' goes with 'std', not with 'covariance'")
        cov = t["covariance"]
        if not isinstance(cov, list) or len(cov) != 3:
            ctx.fail(where, f"'covariance' must be a 3x3 list of lists, got {cov!r}")
        rows = [ctx.vec(where, "covariance", r) for r in cov]
        try:
            return cls.from_covariance(center, rows, sigma, color)
        except ValueError as e:
            ctx.fail(where, f"'covariance': {e}")


# ----------------------------------------------------------------------------- packing


@jax.tree_util.register_pytree_node_class
class PackedScene:
    """A scene's primitives as arrays: one ``Family.arrays`` tuple per registered family (in
    ``FAMILIES`` order, every family present, possibly with 0 items, so all scenes share one
    pytree structure), read as attributes: ``packed.ell.W``, ``packed.gauss.sigma``.

    A pytree (jit argument; ``quadrature.pad_leading`` pads its items); float64 numpy from
    ``pack``, ``jnp`` of any dtype after ``cast``.
    """

    def __init__(self, groups: dict):
        self.groups = dict(groups)

    def __getattr__(self, name):
        groups = self.__dict__.get("groups", {})
        if name in groups:
            return groups[name]
        raise AttributeError(f"PackedScene has no family {name!r} (families: {', '.join(groups)})")

    def __repr__(self) -> str:
        sizes = ", ".join(f"{k}={len(v.sigma)}" for k, v in self.groups.items())
        return f"PackedScene({sizes})"

    def tree_flatten(self):
        return tuple(self.groups.values()), tuple(self.groups)

    @classmethod
    def tree_unflatten(cls, names, children):
        return cls(dict(zip(names, children, strict=True)))

    @property
    def n_hard_intervals(self) -> int:
        """Number of ``[enter, exit]`` intervals a ray can have with the hard primitives."""
        return sum(
            f.intervals_per_item * len(self.groups[f.name].sigma)
            for f in FAMILIES.values()
            if f.hard
        )

    @property
    def n_soft(self) -> int:
        """Number of primitives of soft families (Gaussian blobs)."""
        return sum(len(self.groups[f.name].sigma) for f in FAMILIES.values() if not f.hard)

    def items(self) -> Iterator[tuple[Family, tuple]]:
        """Every primitive as ``(family, its arrays with a leading axis of 1)``, family order
        then packing order (``occupancy.cell_density_bound`` bounds them one at a time)."""
        for f in FAMILIES.values():
            a = self.groups[f.name]
            for k in range(len(a.sigma)):
                yield f, type(a)(*(np.asarray(x)[k : k + 1] for x in a))


def pack(primitives) -> PackedScene:
    """Group primitives by family into float64 arrays (see ``PackedScene``)."""
    rows = {name: [] for name in FAMILIES}
    for p in primitives:
        if not isinstance(p, Primitive) or type(p) not in KINDS.values():
            raise TypeError(f"not a primitive: {p!r}")
        rows[p.family].append(p.pack_row())

    def cols(rows, shapes):
        if not rows:
            return [np.zeros((0, *s)) for s in shapes]
        return [np.asarray([r[i] for r in rows], dtype=np.float64) for i in range(len(shapes))]

    return PackedScene(
        {name: f.arrays(*cols(rows[name], f.shapes)) for name, f in FAMILIES.items()}
    )


def cast(packed: PackedScene, dtype) -> PackedScene:
    """The packed arrays as ``jnp`` arrays of ``dtype``."""
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), packed)


# ----------------------------------------------------------------------------- field queries


def _density_terms(p: PackedScene, x: Array) -> tuple[Array, Array]:
    """Per-primitive densities ``[..., K]`` and colours ``[K, 3]`` at points ``x [..., 3]``
    (families in packing order)."""
    xk = x[..., None, :]  # [..., 1, 3]
    sig = [f.density(p.groups[f.name], xk) for f in FAMILIES.values()]
    col = [p.groups[f.name].color for f in FAMILIES.values()]
    return jnp.concatenate(sig, axis=-1), jnp.concatenate(col, axis=0)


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


def hard_intervals_soa(p: PackedScene, o: list, d: list) -> list:
    """Hard-primitive intervals for rays given as ``o, d``: lists of 3 ``[R]`` arrays.

    Returns a list of ``(enter, exit, hit, sigma, sigma * color)`` per interval (``[R]``
    arrays, then a scalar and a ``[3]`` vector): rank 0 of every hard family in packing order,
    then rank 1, ... (``Family.intervals``; today: ellipsoids, boxes, shells' first pieces,
    shells' second pieces).

    XLA on the CPU fuses long chains of elementwise ops on ``[R]`` arrays into one fast loop,
    but handles small trailing axes (``[R, K]`` with einsum, sort, cumsum) an order of
    magnitude slower: the solver therefore works on lists of ``[R]`` arrays ("structure of
    arrays").
    """
    ranks = [f.intervals(p.groups[f.name], o, d) for f in FAMILIES.values() if f.hard]
    out = []
    for r in range(max((len(g) for g in ranks), default=0)):
        for g in ranks:
            if r < len(g):
                out.extend(g[r])
    return out


def hard_intervals_stacked(p: PackedScene, o: list, d: list) -> tuple[Array, Array, Array]:
    """The intervals of :func:`hard_intervals_soa` that have positive density, stacked:
    ``(enter, exit, on)``, each ``[M, R]`` (``on``: the ray meets it and its sigma is > 0),
    in another order. Each family's ``intervals`` is vmapped over its items, so the program
    is as small for a hundred primitives as for one; for per-sample tests over all intervals
    (``nerfvol.geometry``), where the unrolled lists took seconds and 0.4 GB to compile."""
    enters, exits, ons = [], [], []
    for f in FAMILIES.values():
        g = p.groups[f.name]
        if not f.hard or not len(g.sigma):
            continue

        def one(item, f=f):
            ranks = f.intervals(jax.tree_util.tree_map(lambda x: x[None], item), o, d)
            return [(r[0][0], r[0][1], r[0][2] & (r[0][3] > 0)) for r in ranks]

        for enter, exit_, on in jax.vmap(one)(g):
            enters.append(enter)
            exits.append(exit_)
            ons.append(on)
    if not enters:
        empty = jnp.zeros((0, o[0].shape[0]), o[0].dtype)
        return empty, empty, empty.astype(bool)
    return jnp.concatenate(enters), jnp.concatenate(exits), jnp.concatenate(ons)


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
        "gij,...gj->...gi", p.gauss.W, o[..., None, :] - _lead(p.gauss.center, o.ndim + 1)
    )
    ld = jnp.einsum("gij,...j->...gi", p.gauss.W, d)
    a = jnp.sum(ld * ld, axis=-1)
    tc = -jnp.sum(lo * ld, axis=-1) / a
    perp = lo + tc[..., None] * ld
    qmin = jnp.sum(perp * perp, axis=-1)
    return GaussRay(tc, jnp.sqrt(0.5 * a), qmin, jnp.broadcast_to(p.gauss.sigma, tc.shape))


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
