"""The ``Scene``: primitives, background, bounds, camera rig and model requirements.

A scene is an immutable Python object (hashable by identity) holding float64 numpy parameters.
``scene.density(x)`` and ``scene.emission(x)`` are pure jittable functions of ``x [..., 3]``
(dtype follows ``x``); close over the scene to use them inside ``jit``/``vmap``::

    f = jax.jit(lambda x: (scene.density(x), scene.emission(x)))

All density lives inside ``bounds`` by contract: the rendered radiance is the integral over the
part of each ray inside the bounds box (``scene.ray_bounds``), and a Gaussian blob's tails
outside the box are not part of the image.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol.scenes import primitives as P

Array = jax.Array


@dataclass(frozen=True)
class Requirements:
    """What a model must be able to represent. ``isotropic``: no view-dependent radiance."""

    isotropic: bool = True


@dataclass(frozen=True)
class Rig:
    """Camera rig: orbit views on a sphere of ``radius`` around ``target``, looking at it."""

    train: int = 24
    val: int = 4
    test: int = 8
    width: int = 64
    height: int = 64
    fov_x_deg: float = 40.0
    radius: float = 4.0
    elevation_deg: tuple[float, float] = (10.0, 60.0)
    target: P.Vec3 = (0.0, 0.0, 0.0)

    # Azimuth offsets (degrees) per split, so the splits never share a view.
    SPLIT_OFFSETS = {"train": 0.0, "val": 47.0, "test": 113.0}

    def count(self, split: str) -> int:
        return {"train": self.train, "val": self.val, "test": self.test}[split]

    def camera(self):
        from nerfvol.rays import Camera

        return Camera.from_fov(self.width, self.height, float(np.deg2rad(self.fov_x_deg)))

    def poses(self, split: str) -> np.ndarray:
        """Camera-to-world matrices ``[n, 4, 4]`` (float64) of one split."""
        from nerfvol.rays import orbit_poses

        n = self.count(split)
        if n == 0:
            return np.zeros((0, 4, 4))
        return orbit_poses(
            n,
            self.radius,
            tuple(self.elevation_deg),
            self.target,
            azimuth_offset_deg=self.SPLIT_OFFSETS[split],
        )


class GroundTruthKind(NamedTuple):
    """How a scene's ground truth is computed: ``"exact"`` (closed form, float64 rounding) or
    ``"numerical"`` (adaptive Gauss-Kronrod panels, absolute error below ``bound`` per ray)."""

    color: str
    depth: str
    bound: float


@dataclass(frozen=True, eq=False)
class Scene:
    primitives: tuple
    background: P.Vec3 = (0.0, 0.0, 0.0)
    bounds: tuple[P.Vec3, P.Vec3] = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))
    requirements: Requirements = Requirements()
    rig: Rig = Rig()
    name: str = "scene"
    description: str = ""
    source: str | None = None
    content_hash: str | None = None
    packed: P.PackedScene = field(init=False, repr=False)

    def __post_init__(self):
        object.__setattr__(self, "primitives", tuple(self.primitives))
        object.__setattr__(self, "packed", P.pack(self.primitives))

    # ------------------------------------------------------------------ field
    def density(self, x: Array) -> Array:
        """True density ``sigma(x) [...]`` at ``x [..., 3]`` (1/length; dtype of ``x``)."""
        return P.density(self.packed, jnp.asarray(x))

    def emission(self, x: Array) -> Array:
        """True emitted radiance ``c(x) [..., 3]`` (linear RGB; 0 where density is 0)."""
        return P.emission(self.packed, jnp.asarray(x))

    def dilated(self, margin: float) -> Scene:
        """This scene with every hard primitive grown by ``margin >= 0`` (``Primitive.dilated``:
        it holds every point within ``margin`` of the primitive); soft ones as they are."""
        if not (np.isfinite(margin) and margin >= 0):
            raise ValueError(f"dilated: margin must be a finite length >= 0, got {margin}")
        prims = tuple(p.dilated(margin) if p.hard else p for p in self.primitives)
        return replace(self, primitives=prims)

    def ray_bounds(self, origins: Array, directions: Array):
        """``(near, far, hit) [...]``: the part of each ray inside the bounds box (near >= 0).

        Misses have ``near = far = 0``. Dtype follows ``origins``.
        """
        from nerfvol.rays import intersect_box

        return intersect_box(origins, directions, self.bounds[0], self.bounds[1])

    # ------------------------------------------------------------------ properties
    @property
    def has_blobs(self) -> bool:
        """Whether any primitive is soft (a Gaussian blob): the solver's numerical path."""
        return self.packed.n_soft > 0

    @property
    def single_color(self) -> bool:
        """Whether all emitting matter (sigma > 0) shares one colour."""
        cols = {tuple(p.color) for p in self.primitives if p.sigma > 0}
        return len(cols) <= 1

    def ground_truth_kind(self, tol: float = P.SOLVER_TOL) -> GroundTruthKind:
        if not self.has_blobs:
            return GroundTruthKind("exact", "exact", 0.0)
        color = "exact" if self.single_color else "numerical"
        return GroundTruthKind(color, "numerical", tol)

    @property
    def sigma_range(self) -> tuple[float, float]:
        """Smallest and largest (peak) primitive density."""
        s = [p.sigma for p in self.primitives if p.sigma > 0]
        return (min(s), max(s)) if s else (0.0, 0.0)


# ----------------------------------------------------------------------------- as a field


def packed_field(params: P.PackedScene, x: Array, d: Array | None = None):
    """The exact field as a renderer field whose parameters are a packed scene.

    ``packed_field(scene.packed, x, d) -> (sigma [...], rgb [...,  3])``; the emission is
    isotropic, so ``d`` is ignored. Passing the packed arrays as *parameters* (not closure
    constants) lets one compiled renderer serve every scene of the same packed shapes (see
    ``nerfvol.quadrature.pad_leading``).
    """
    return P.density_and_emission(params, jnp.asarray(x))


BLOB_BREAKS = (-4.0, -2.0, 0.0, 2.0, 4.0)  # a blob's breakpoints: tc + u s (s: along-ray std)


def packed_breakpoints(params: P.PackedScene, origins: Array, directions: Array):
    """Where along each ray the exact field ``packed_field(params, ...)`` has a feature.

    For rays ``origins, directions [..., 3]`` (unit directions) returns ``(t, jump)``, both
    ``[..., B]``: ``t`` the distances of every hard primitive's entry and exit (the solver's
    exact ray intervals, ``primitives.hard_intervals_soa``: density and colour jump there and
    are constant between consecutive ones) and of each Gaussian blob's closest approach ``tc``
    and ``tc + u s`` for ``u`` in ``BLOB_BREAKS`` (``s`` its along-ray standard deviation: the
    blob is smooth on that scale); ``jump`` is True for the former. Missed primitives,
    primitives of density 0 (padding) and non-finite values give ``t = inf``. Unsorted;
    ``B = 2 * n_hard_intervals + len(BLOB_BREAKS) * G`` (``G`` blobs). Dtype follows ``origins``.

    >>> t, jump = packed_breakpoints(scene.packed, o, d)       # doctest: +SKIP
    """
    o = jnp.asarray(origins)
    d = jnp.asarray(directions, o.dtype)
    p = P.cast(params, o.dtype)
    shape = o.shape[:-1]
    of, df = o.reshape(-1, 3), d.reshape(-1, 3)
    ts, jumps = [], []
    for enter, exit_, hit, sigma, _ in P.hard_intervals_soa(p, list(of.T), list(df.T)):
        ok = hit & (sigma > 0)
        ts += [jnp.where(ok, enter, jnp.inf), jnp.where(ok, exit_, jnp.inf)]
        jumps += [True, True]
    n_gauss = len(p.gauss.sigma)
    if n_gauss:
        g = P.gauss_on_ray(p, of, df)  # [R, G]
        s, live = 1.0 / (np.sqrt(2.0) * g.k), g.peak > 0
        for u in BLOB_BREAKS:
            ts += list(jnp.where(live, g.tc + u * s, jnp.inf).T)
            jumps += [False] * n_gauss
    if not ts:
        return jnp.zeros(shape + (0,), o.dtype), jnp.zeros(shape + (0,), bool)
    t = jnp.stack(ts, axis=-1)
    t = jnp.where(jnp.isfinite(t), t, jnp.inf).reshape(shape + (len(ts),))
    return t, jnp.broadcast_to(jnp.asarray(jumps), t.shape)


@dataclass(frozen=True)
class ExactField:
    """The exact field of ``scene`` as a renderer field (``params`` is unused: pass None).

    Hashable by the scene's identity, so it is a jit static argument that compiles once per
    scene: ``render_rays(exact_field(scene), None, renderer, origins, directions)``.
    """

    scene: Scene

    def __call__(self, params, x: Array, d: Array | None = None):
        return packed_field(self.scene.packed, x, d)

    def breakpoints(self, params, origins: Array, directions: Array):
        """``packed_breakpoints`` of this scene (``params`` unused, as for the field)."""
        return packed_breakpoints(self.scene.packed, origins, directions)


def exact_field(scene: Scene) -> ExactField:
    """The scene's own density and emission as a field ``(params, x, d) -> (sigma, rgb)``."""
    return ExactField(scene)
