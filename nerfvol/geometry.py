"""Geometry of a trained field against the scene's exact empty space: floaters, depth splits.

An analytic scene knows where its density is exactly zero: outside every hard primitive
(spheres, ellipsoids, boxes, shells; ``nerfvol.scenes.primitives.hard_intervals_soa`` gives
each ray's exact ``[enter, exit]`` interval of each one). Density a trained field puts there
is a *floater*. Two measures, both 0 for the exact field and both defined only for scenes
without Gaussian blobs (a blob is positive everywhere, so such a scene has no exact empty
space: the functions return ``None``):

- ``floater_opacity`` (per ray): ``1 - exp(-tau_empty)``, ``tau_empty = int sigma_hat dt``
  over the parts of ``[near, far]`` farther than ``margin`` from every primitive (in space,
  not along the ray: a ray that grazes a surface runs through its soft edge for far longer
  than ``margin``, and that edge is not a floater). It is the opacity of the floaters alone
  (what they would hide if nothing stood in front of them), integrated by the midpoint rule
  on ``samples`` uniform intervals of ``[near, far]``, a sample counted where it lies outside
  the ray's exact intervals of every primitive grown by ``margin`` (``Scene.dilated``).
  ``floater_margin`` is the soft edge a trained field cannot avoid: the larger of one sample
  spacing and the field's finest feature (``NeuralField.finest_scale``; a grid's finest cell,
  across which trilinear interpolation spreads a surface).
- ``empty_space_mass`` (per field): the share of ``sum sigma_hat`` over the centres of a
  ``resolution^3`` grid over the bounds that falls in cells the exact occupancy
  (``occupancy.from_scene``, threshold 0, dilated by one cell) calls empty.

With a skipping renderer's occupancy ``grid`` both measure the field the renderer draws:
``sigma_hat`` is 0 in cells the grid skips.

``depth_split`` splits the depth RMSE into pixels whose exact opacity is above and at most
0.5 (surfaces vs. the clear and faint parts of the image, where floaters show).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol import metrics, occupancy
from nerfvol.scenes import primitives as P

__all__ = [
    "depth_split",
    "depth_split_rmse",
    "depth_split_sums",
    "empty_space_mass",
    "empty_samples",
    "floater_opacity",
    "floater_summary",
    "has_exact_empty_space",
]


def has_exact_empty_space(scene) -> bool:
    """Whether ``scene`` has exactly empty space to measure floaters in (no Gaussian blob)."""
    return getattr(scene, "packed", None) is not None and not scene.has_blobs


@functools.lru_cache(maxsize=16)
def _grown(scene, margin: float):
    """``scene.dilated(margin)``, one object per (scene, margin): a jit static argument."""
    return scene.dilated(margin)


def empty_samples(scene, origins, directions, s, margin: float) -> jax.Array:
    """``bool [R, N]``: which distances ``s [R, N]`` along rays ``origins, directions [R, 3]``
    lie outside every hard primitive (of positive density) grown by ``margin`` (a Python
    float: ``Scene.dilated``), i.e. in the scene's exact empty space at least ``margin`` from
    every surface."""
    p = P.cast(_grown(scene, float(margin)).packed, s.dtype)
    o = [origins[:, i] for i in range(3)]
    d = [directions[:, i] for i in range(3)]
    lo, hi, on = P.hard_intervals_stacked(p, o, d)  # [M, R]

    def drop(k, empty):  # one interval at a time on [R, N]: [R, N, M] reductions are slow
        return empty & ~((s > lo[k][:, None]) & (s < hi[k][:, None]) & on[k][:, None])

    return jax.lax.fori_loop(0, lo.shape[0], drop, jnp.ones(s.shape, bool))


@functools.partial(jax.jit, static_argnums=(0, 1, 6, 7))
def _floater_depth(scene, field_fn, params, grid, origins, directions, margin, samples):
    """Optical depth ``[R]`` of ``field_fn`` over the rays' exact empty space."""
    near, far, _ = scene.ray_bounds(origins, directions)
    h = (far - near) / samples
    s = near[:, None] + h[:, None] * (jnp.arange(samples, dtype=origins.dtype) + 0.5)[None, :]
    x = origins[:, None, :] + s[..., None] * directions[:, None, :]
    d = jnp.broadcast_to(directions[:, None, :], x.shape)
    # One flat batch of points: the default field on [2048, 256, 3] took 1.6x as long.
    sigma = field_fn(params, x.reshape(-1, 3), d.reshape(-1, 3))[0].reshape(s.shape)
    if grid is not None:
        sigma = jnp.where(occupancy.occupied(grid, x), sigma, 0.0)
    empty = empty_samples(scene, origins, directions, s, margin)
    return jnp.sum(jnp.where(empty, sigma, 0.0), axis=-1) * h


def floater_opacity(
    scene,
    field_fn,
    params,
    origins,
    directions,
    *,
    margin: float,
    samples: int = 256,
    grid: occupancy.Grid | None = None,
    chunk: int = 2048,
) -> np.ndarray | None:
    """Per-ray floater opacity ``1 - exp(-tau_empty)`` ``[R]`` (float64 numpy) of a field
    along rays ``origins, directions [R, 3]`` (unit directions); ``None`` for a scene with
    Gaussian blobs. See the module docstring; ``margin >= 0`` in world units, ``samples``
    midpoint intervals per ray, ``grid`` a skipping renderer's occupancy grid."""
    if not has_exact_empty_space(scene):
        return None
    if not (margin >= 0 and np.isfinite(margin)):
        raise ValueError(f"floater_opacity: margin must be a finite length >= 0, got {margin}")
    if not (isinstance(samples, int) and samples >= 1):
        raise ValueError(f"floater_opacity: samples must be an int >= 1, got {samples!r}")
    o = np.asarray(origins, np.float32).reshape(-1, 3)
    d = np.asarray(directions, np.float32).reshape(-1, 3)
    n = o.shape[0]
    chunk = max(1, min(chunk, n))
    pad = (-n) % chunk
    o, d = (np.concatenate([a, np.repeat(a[:1], pad, 0)]) for a in (o, d))
    taus = [
        np.asarray(
            _floater_depth(
                scene,
                field_fn,
                params,
                grid,
                o[i : i + chunk],
                d[i : i + chunk],
                float(margin),
                samples,
            )
        )  # fmt: skip
        for i in range(0, n + pad, chunk)
    ]
    tau = np.concatenate(taus)[:n].astype(np.float64)
    return -np.expm1(-np.maximum(tau, 0.0))


def _dilate(occ: np.ndarray) -> np.ndarray:
    """Boolean ``occ [R, R, R]`` dilated by one cell (26-neighbourhood)."""
    out = occ.copy()
    padded = np.pad(occ, 1)
    r = occ.shape
    for dx in range(3):
        for dy in range(3):
            for dz in range(3):
                out |= padded[dx : dx + r[0], dy : dy + r[1], dz : dz + r[2]]
    return out


@functools.partial(jax.jit, static_argnums=(0,))
def _grid_density(field_fn, params, x, grid):
    d = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], x.dtype), x.shape)
    sigma, _ = field_fn(params, x, d)
    if grid is not None:
        sigma = jnp.where(occupancy.occupied(grid, x), sigma, 0.0)
    return sigma


def empty_space_mass(
    scene,
    field_fn,
    params,
    *,
    resolution: int = 128,
    grid: occupancy.Grid | None = None,
) -> float | None:
    """Share in ``[0, 1]`` of the field's density, summed over the centres of a
    ``resolution^3`` grid over ``scene.bounds``, in cells that the exact occupancy
    (``occupancy.from_scene`` at threshold 0, dilated by one cell) calls empty; 0 for a field
    with no density at all, ``None`` for a scene with Gaussian blobs."""
    if not has_exact_empty_space(scene):
        return None
    exact = np.asarray(occupancy.from_scene(scene, resolution, 0.0).occupied)
    empty = ~_dilate(exact)
    lo, hi = (np.asarray(b, np.float64) for b in scene.bounds)
    axes = [lo[i] + (np.arange(resolution) + 0.5) * (hi[i] - lo[i]) / resolution for i in range(3)]
    xs, ys = np.meshgrid(axes[0], axes[1], indexing="ij")
    per = max(1, min(resolution, 2**18 // resolution**2))  # z-slices per call: 2^18 points
    total = inside = 0.0
    for k0 in range(0, resolution, per):
        ks = np.minimum(np.arange(k0, k0 + per), resolution - 1)  # the last call padded: one shape
        z = np.broadcast_to(axes[2][ks], (*xs.shape, per))
        x = np.stack(np.broadcast_arrays(xs[..., None], ys[..., None], z), axis=-1)
        x = jnp.asarray(x.reshape(-1, 3), jnp.float32)
        sigma = np.asarray(_grid_density(field_fn, params, x, grid), np.float64)
        sigma = np.maximum(sigma.reshape(*xs.shape, per), 0.0)[..., : resolution - k0]
        total += float(np.sum(sigma))
        inside += float(np.sum(sigma[empty[:, :, k0 : k0 + per]]))
    return inside / total if total > 0 else 0.0


def silhouette(true_opacity, split: float = 0.5) -> np.ndarray:
    """Boolean mask of the pixels within one pixel of the exact silhouette: those whose 3 x 3
    neighbourhood (over the last two axes, an image's rows and columns; clipped at its border)
    holds exact opacities both ``> split`` and ``<= split`` (``metrics.near_both``). Arrays of
    fewer than two axes have no neighbourhood: all False."""
    inside = np.asarray(true_opacity) > split
    return metrics.near_both(inside, ~inside)


def depth_split_sums(depth, true_depth, true_opacity, split: float = 0.5) -> np.ndarray:
    """``[8]`` float64: the squared depth error summed, and the pixels counted, over four
    parts: exact opacity ``> split``, ``<= split``, on the exact :func:`silhouette` and off it
    (sums of views add up, so that evaluation keeps no view's depth). Any shape; the
    silhouette is taken over the last two axes (an image's, or each view's of a stack)."""
    err = (np.asarray(depth, np.float64) - np.asarray(true_depth, np.float64)) ** 2
    opaque = np.asarray(true_opacity) > split
    if err.shape != opaque.shape:
        raise ValueError(
            f"depth_split: depth {err.shape} and true_opacity {opaque.shape} differ in shape"
        )
    out = []
    for part in (opaque, silhouette(true_opacity, split)):
        n = int(np.count_nonzero(part))
        out += [err[part].sum(), n, err[~part].sum(), err.size - n]
    return np.array(out, np.float64)


DEPTH_SPLIT_KEYS = (
    "depth_rmse_opaque",
    "depth_rmse_clear",
    "depth_rmse_edge",
    "depth_rmse_off_edge",
)


def depth_split_rmse(sums) -> dict:
    """``{key: RMSE}`` for :data:`DEPTH_SPLIT_KEYS` of :func:`depth_split_sums` (summed over
    views); ``None`` where a part has no pixel."""
    s = np.asarray(sums, np.float64)

    def rmse(total, count):
        return float(np.sqrt(total / count)) if count > 0 else None

    return {k: rmse(s[2 * i], s[2 * i + 1]) for i, k in enumerate(DEPTH_SPLIT_KEYS)}


def depth_split(depth, true_depth, true_opacity, split: float = 0.5) -> dict:
    """Depth RMSE over pixels whose exact opacity is ``> split`` (``"depth_rmse_opaque"``) and
    ``<= split`` (``"depth_rmse_clear"``), on the exact :func:`silhouette`
    (``"depth_rmse_edge"``) and off it (``"depth_rmse_off_edge"``); ``None`` where a part has
    no pixel. Any shape."""
    return depth_split_rmse(depth_split_sums(depth, true_depth, true_opacity, split))


def floater_summary(values: np.ndarray | None) -> dict | None:
    """``{"mean", "p99", "max"}`` of per-pixel floater opacities (``None`` passes through)."""
    if values is None:
        return None
    v = np.asarray(values, np.float64)
    return {"mean": float(np.mean(v)), "p99": float(np.quantile(v, 0.99)), "max": float(v.max())}


def sample_spacing(renderer) -> float:
    """One sample spacing of ``renderer`` (a ``nerfvol.render.Renderer``) on its longest ray:
    the box diagonal over the intervals of its first pass (``skip_candidates`` or
    ``num_samples``), one part of :func:`floater_margin`."""
    diag = float(np.linalg.norm(np.subtract(renderer.box_max, renderer.box_min)))
    return diag / (renderer.skip_candidates or renderer.num_samples)


def floater_margin(renderer, field_fn, params) -> float:
    """The soft edge ``floater_opacity`` leaves around each surface: the larger of one sample
    spacing of ``renderer`` and the finest feature of the field (``field_fn.finest_scale``,
    where the field has one: a grid's finest cell, across which interpolation spreads a
    surface whatever the training; the exact field has none)."""
    finest = getattr(field_fn, "finest_scale", None)
    scale = float(finest(params)) if finest is not None else 0.0
    return max(sample_spacing(renderer), scale)


FLOATER_PIXELS = 2**14  # at most this many test pixels for floater_opacity (a fixed subset)


def run_metrics(
    scene,
    field_fn,
    params,
    renderer,
    camera,
    poses,
    *,
    grid=None,
    resolution: int = 128,
    max_pixels: int = FLOATER_PIXELS,
) -> dict:
    """The floater metrics of a trained field on the test views ``poses [N, 4, 4]``:
    ``{"floater_opacity": {"mean", "p99", "max", "pixels", "of"}, "empty_space_mass",
    "floater_margin"}`` (``None`` values for a scene without exact empty space); ``grid``: a
    skipping renderer's occupancy grid, so that the field measured is the one the renderer
    draws. Views with more than ``max_pixels`` pixels in all are measured on that many of
    them, drawn uniformly without replacement (seed 0: the same pixels every run); 256
    samples a ray against every primitive, all 200 test views of 400 x 400 would be 8e9
    field evaluations."""
    from nerfvol.rays import camera_rays
    from nerfvol.render import local_copy

    # On one device: parameters replicated over several (training's) would make every jitted
    # call below run on each of them, the same work 4 times on 4 host devices.
    params, grid = local_copy((params, grid), jax.local_devices()[0])
    margin = floater_margin(renderer, field_fn, params)
    poses = np.asarray(poses)
    per_view = camera.height * camera.width
    total = len(poses) * per_view
    pick = np.arange(total)
    if total > max_pixels:
        pick = np.sort(np.random.default_rng(0).choice(total, max_pixels, replace=False))
    # The picked pixels' rays, one view at a time (all 200 views of 400 x 400 at once would
    # hold 32 M rays, 1.5 GB, only to keep 16384 of them).
    o, d = [], []
    for v in np.unique(pick // per_view):
        rays = camera_rays(camera, jnp.asarray(poses[v], jnp.float32))
        idx = pick[pick // per_view == v] - v * per_view
        o.append(np.asarray(rays.origins).reshape(-1, 3)[idx])
        d.append(np.asarray(rays.directions).reshape(-1, 3)[idx])
    o, d = np.concatenate(o), np.concatenate(d)
    per_pixel = floater_opacity(scene, field_fn, params, o, d, margin=margin, grid=grid)
    summary = floater_summary(per_pixel)
    if summary is not None:
        summary.update(pixels=int(o.shape[0]), of=int(total))
    return {
        "floater_opacity": summary,
        "empty_space_mass": empty_space_mass(
            scene, field_fn, params, resolution=resolution, grid=grid
        ),
        "floater_margin": margin,
    }


GEOMETRY_DOC = {
    "floater_opacity": "per test pixel, 1 - exp(-int sigma dt) of the trained field over the "
    "parts of the ray farther than floater_margin (the larger of one sample spacing and the "
    "field's finest cell) from every exact primitive, in space; mean, p99, max over the pixels "
    "(pixels of all: a fixed random subset where the test views hold more than 16384; "
    "nerfvol.geometry)",
    "empty_space_mass": "share of the trained field's density, summed at the centres of a "
    "128^3 grid, in cells the exact occupancy (threshold 0, dilated by one cell) calls empty",
    "depth_rmse_opaque": "depth RMSE over pixels of exact opacity > 0.5 (_clear: <= 0.5)",
    "depth_rmse_edge": "depth RMSE over pixels within one pixel of the exact silhouette (their "
    "3 x 3 neighbourhood holds exact opacities on both sides of 0.5; _off_edge: the others)",
}
