"""Occupancy grid over the scene box: which cells may hold density, so the renderer can skip the rest.

State (a NamedTuple of arrays, a pytree): ``Grid(density [R, R, R], occupied [R, R, R] bool,
box_min [3], box_max [3])``. Cell ``(i, j, k)`` covers
``box_min + ([i, i + 1] x [j, j + 1] x [k, k + 1]) * (box_max - box_min) / R``.

- ``init(box_min, box_max, resolution)``: a fresh grid, every cell occupied (a fresh run never
  starts from an empty grid).
- ``update(grid, key, field_fn, params, step, rule)`` (instant-ngp style): the field's density
  at one jittered point of every cell (or of a random subset of ``rule.fraction`` of the
  cells), folded into a running maximum that decays by ``rule.decay`` per update; a cell is
  occupied when ``1 - exp(-density * rule.step_size) > rule.threshold`` (opacity of one
  marching step), i.e. ``density > sigma_th = -log(1 - threshold) / step_size``. While no
  cell exceeds ``sigma_th`` every cell counts as occupied, so the grid is never empty, and a
  field whose densities all start tiny trains as without skipping until it commits to matter
  somewhere (instant-ngp's ``min(threshold, mean density)`` instead locks in whichever cells
  happen to be above the mean: measured to stall such a run, ``tests/test_occupancy.py``).
  For the first ``rule.warmup`` steps every cell counts as occupied.
- ``occupied(grid, x)``: ``bool [...]`` for points ``x [..., 3]``; points outside the box are
  empty (the scene is the box).
- ``from_scene(scene, resolution, threshold)``: the exact grid of an analytic scene, from
  cell-primitive overlap (spheres, boxes, shells exactly; ellipsoids and Gaussian blobs by a
  conservative bound), occupied where an upper bound of the cell's largest density exceeds
  ``threshold`` (1/length). No false negatives (tested against point sampling).

What skipping can cost (the bound the tests check)
--------------------------------------------------
The skipping renderer (``nerfvol.render``, ``Renderer.skip_candidates``) evaluates the field
only at candidate samples that fall in occupied cells and gives every other candidate
interval density exactly 0. Seen as a medium, this removes density ``sigma_s <= sigma_th`` on
a set of total length ``l`` along the ray. Couple the two media as competing Poisson
processes: with probability ``exp(-int sigma_s) >= exp(-sigma_th l)`` the removed density
never stops the ray and both rays end at the same point with the same colour. So, with
radiance and background in [0, 1], each colour channel changes by at most

    |C_skip - C| <= 1 - exp(-sigma_th * l) <= sigma_th * l,    l <= the ray's length in the box,

and not at all (same candidates, same quadrature) when every skipped cell is truly empty
(``threshold = 0`` on a piecewise-constant scene). A ray with more occupied candidates than
its sample budget is not cut off: its occupied candidates are thinned evenly (each evaluated
one stands for its neighbours), which is the quadrature error of the coarser spacing over the
occupied length, not a loss of matter. A *learned* grid keeps this bound only for the densities it has
seen: a cell whose density no jittered point caught (a false negative) is outside it, which is
why the learned grid is compared with ``from_scene``'s exact grid (``false_negatives``).

>>> g = init((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), 4)
>>> bool(occupied(g, jnp.zeros(3)))
True
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array


class Grid(NamedTuple):
    """Occupancy state: ``density [R, R, R]`` (decayed running max of sampled density, or the
    exact upper bound from ``from_scene``), ``occupied [R, R, R]`` bool, ``box_min [3]``,
    ``box_max [3]``."""

    density: Array
    occupied: Array
    box_min: Array
    box_max: Array

    @property
    def resolution(self) -> int:
        return self.density.shape[0]


@dataclasses.dataclass(frozen=True)
class UpdateRule:
    """How ``update`` learns the grid (hashable: a jit static argument).

    ``threshold``: opacity of one marching step of length ``step_size`` above which a cell is
    occupied (instant-ngp and nerfacc use 0.01); ``decay``: running-max decay per update;
    ``warmup``: steps during which every cell counts as occupied; ``every``: update period in
    steps (used by the training step); ``fraction``: share of cells sampled per update
    (1 = every cell, else that many random cells, with replacement).
    """

    step_size: float
    threshold: float = 0.01
    decay: float = 0.95
    warmup: int = 64
    every: int = 16
    fraction: float = 1.0

    def __post_init__(self):
        if not self.step_size > 0:
            raise ValueError(f"UpdateRule.step_size must be > 0, got {self.step_size}")
        if not 0.0 <= self.threshold < 1.0:
            raise ValueError(f"UpdateRule.threshold must be in [0, 1), got {self.threshold}")
        if not 0.0 <= self.decay <= 1.0:
            raise ValueError(f"UpdateRule.decay must be in [0, 1], got {self.decay}")
        if not 0.0 < self.fraction <= 1.0:
            raise ValueError(f"UpdateRule.fraction must be in (0, 1], got {self.fraction}")
        if self.every < 1 or self.warmup < 0:
            raise ValueError(
                f"UpdateRule.every must be >= 1 and warmup >= 0, got {self.every}, {self.warmup}"
            )

    @property
    def density_threshold(self) -> float:
        """``sigma_th = -log(1 - threshold) / step_size`` (1/length)."""
        return -math.log1p(-self.threshold) / self.step_size


def _check_resolution(resolution) -> int:
    if not (isinstance(resolution, int | np.integer) and 1 <= resolution <= 1024):
        raise ValueError(f"grid resolution must be an int in [1, 1024], got {resolution!r}")
    return int(resolution)


def init(box_min, box_max, resolution: int, dtype=jnp.float32) -> Grid:
    """A fresh grid of ``resolution^3`` cells over ``box_min .. box_max``: all occupied,
    density 0 (nothing measured yet)."""
    r = _check_resolution(resolution)
    lo, hi = np.asarray(box_min, np.float64), np.asarray(box_max, np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
        raise ValueError(f"grid box must be two 3-vectors with max > min, got {lo} and {hi}")
    return Grid(
        jnp.zeros((r, r, r), dtype),
        jnp.ones((r, r, r), bool),
        jnp.asarray(lo, dtype),
        jnp.asarray(hi, dtype),
    )


def cell_index(grid: Grid, x: Array) -> tuple[Array, Array]:
    """Integer cell coordinates ``[..., 3]`` of points ``x [..., 3]`` (clipped into the grid)
    and whether each point is inside the box ``[...]``."""
    r = grid.resolution
    lo = jnp.broadcast_to(grid.box_min.astype(x.dtype), x.shape)
    hi = jnp.broadcast_to(grid.box_max.astype(x.dtype), x.shape)
    inside = jnp.all((x >= lo) & (x <= hi), axis=-1)
    ijk = jnp.floor((x - lo) / (hi - lo) * r).astype(jnp.int32)
    return jnp.clip(ijk, 0, r - 1), inside


@jax.jit
def occupied(grid: Grid, x: Array) -> Array:
    """``bool [...]``: whether points ``x [..., 3]`` lie in occupied cells (outside the box:
    False). Jitted: one program per shape when called eagerly."""
    x = jnp.asarray(x)
    if x.shape[-1:] != (3,):
        raise ValueError(f"occupancy.occupied: x must have shape [..., 3], got {x.shape}")
    ijk, inside = cell_index(grid, x)
    return grid.occupied[ijk[..., 0], ijk[..., 1], ijk[..., 2]] & inside


def mark(density: Array, rule: UpdateRule, step) -> Array:
    """Occupancy from cell densities: ``density > sigma_th``; every cell while no cell
    exceeds ``sigma_th`` (the field has not committed to matter anywhere yet: skipping would
    skip out of ignorance), and every cell before ``rule.warmup`` steps."""
    th = jnp.asarray(rule.density_threshold, density.dtype)
    occ = density > th
    return occ | ~jnp.any(occ) | (jnp.asarray(step) < rule.warmup)


def _cell_points(grid: Grid, key, cells: Array) -> Array:
    r = grid.resolution
    ijk = jnp.stack([cells // (r * r), (cells // r) % r, cells % r], axis=-1)
    u = jax.random.uniform(key, ijk.shape, grid.box_min.dtype)
    size = (grid.box_max - grid.box_min) / r
    return jnp.broadcast_to(grid.box_min, u.shape) + (ijk + u) * jnp.broadcast_to(size, u.shape)


def _sample_density(field_fn, params, x: Array) -> Array:
    d = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], x.dtype), x.shape)
    sigma, _ = field_fn(jax.lax.stop_gradient(params), x, d)
    sigma = jax.lax.stop_gradient(sigma).astype(x.dtype)
    # A non-finite density says nothing about emptiness: keep such a cell (inf is occupied).
    return jnp.where(jnp.isfinite(sigma), jnp.maximum(sigma, 0.0), jnp.inf)


UPDATE_BLOCK = 1 << 15  # points per field call of an update (its memory: one block's)


def _sample_blocks(field_fn, params, x: Array) -> Array:
    """``_sample_density`` of ``x [N, 3]`` in blocks of ``UPDATE_BLOCK`` points (``lax.map``;
    the last block padded with copies of the first point): the update's temporary memory is
    one block's whatever the grid's resolution or the field's encoding. (Every device of the
    data-parallel training step runs the update whole: splitting its cells over the mesh
    puts a collective inside the step's ``lax.cond``, which deadlocked XLA's CPU devices.)"""
    n = x.shape[0]
    if n <= UPDATE_BLOCK:
        return _sample_density(field_fn, params, x)
    pad = -n % UPDATE_BLOCK
    xp = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad, 3))]).reshape(-1, UPDATE_BLOCK, 3)
    sigma = jax.lax.map(lambda b: _sample_density(field_fn, params, b), xp)
    return sigma.reshape(-1)[:n]


def update(grid: Grid, key, field_fn, params, step, rule: UpdateRule) -> Grid:
    """One instant-ngp update: sample, decay, take the running max, re-mark (see module doc).

    ``field_fn(params, x, d) -> (sigma, rgb)`` is any renderer field (world units); no
    gradient flows through the update. Jittable (``field_fn`` and ``rule`` static).
    """
    r = grid.resolution
    n_cells = r**3
    n = n_cells if rule.fraction >= 1.0 else max(1, math.ceil(rule.fraction * n_cells))
    k_cells, k_jit = jax.random.split(key)
    if n == n_cells:
        cells = jnp.arange(n_cells, dtype=jnp.int32)
    else:
        cells = jax.random.randint(k_cells, (n,), 0, n_cells, dtype=jnp.int32)
    sigma = _sample_blocks(field_fn, params, _cell_points(grid, k_jit, cells))
    dens = (grid.density.reshape(-1) * rule.decay).at[cells].max(sigma).reshape(grid.density.shape)
    return grid._replace(density=dens, occupied=mark(dens, rule, step))


@functools.partial(jax.jit, static_argnames=("field_fn", "rule", "points"))
def of_field(key, field_fn, params, like: Grid, *, rule: UpdateRule, points: int = 4) -> Grid:
    """The grid of a field *now*, on the cells of ``like``: max over ``points`` jittered points
    per cell, no decay, no warm-up (e.g. to evaluate a field without its training grid)."""
    grid = like
    n_cells = grid.resolution**3
    cells = jnp.arange(n_cells, dtype=jnp.int32)
    dens = jnp.zeros((n_cells,), grid.density.dtype)
    for k in jax.random.split(key, points):
        dens = jnp.maximum(dens, _sample_density(field_fn, params, _cell_points(grid, k, cells)))
    dens = dens.reshape(grid.density.shape)
    return grid._replace(density=dens, occupied=mark(dens, rule, rule.warmup))


# ----------------------------------------------------------------------------- exact grids


def _cells(lo, size, i0, i1, margin):
    """Bounds ``[n0, n1, n2, 3]`` (float64) of the cells ``i0 <= i < i1`` (per axis) of a grid
    from ``lo`` with cell ``size``, each grown by ``margin`` cell sizes so that float32
    rounding of a sample's cell lookup cannot put it in an unchecked neighbour."""
    i = np.stack(
        np.meshgrid(*(np.arange(a, b) for a, b in zip(i0, i1, strict=True)), indexing="ij"), -1
    )
    return lo + (i - margin) * size, lo + (i + 1 + margin) * size


def _item_blocks(packed, lo, size, r, margin):
    """Per primitive of the scene (family order, then item order): its family, the one-item
    arrays and the cell index range ``(i0, i1)`` that can overlap its bounding box (the
    whole grid for a family without boxes: Gaussian blobs are positive everywhere)."""
    for f, item in packed.items():
        i0, i1 = np.zeros(3, int), np.full(3, r)
        if f.boxes is not None:
            b_lo, b_hi = (np.asarray(b, np.float64)[0] for b in f.boxes(item))
            i0 = np.clip(np.floor((b_lo - lo) / size - 1 - margin), 0, r).astype(int)
            i1 = np.clip(np.ceil((b_hi - lo) / size + margin) + 1, 0, r).astype(int)
        yield f, item, i0, i1


def cell_density_bound(scene, resolution: int, margin: float = 1e-3) -> np.ndarray:
    """Upper bound ``[R, R, R]`` (float64) of the largest density in each cell of the scene's
    bounds box: the sum over primitives of each one's own bound (``Family.cell_terms``): a
    hard primitive's density where it overlaps the cell (spheres, boxes and shells exactly,
    ellipsoids by their box and a whitened bounding ball), a Gaussian blob's peak times
    ``exp(-q/2)`` at a lower bound ``q`` of the cell's squared Mahalanobis distance. A hard
    primitive is bounded only on the cells its bounding box can reach (it is 0 elsewhere):
    the cost follows the primitives' size, not ``R^3`` per primitive."""
    r = _check_resolution(resolution)
    lo, hi = (np.asarray(b, np.float64) for b in scene.bounds)
    size = (hi - lo) / r
    bound = np.zeros((r, r, r))
    for f, item, i0, i1 in _item_blocks(scene.packed, lo, size, r, margin):
        if np.any(i1 <= i0):
            continue  # the box misses the grid
        c_lo, c_hi = _cells(lo, size, i0, i1, margin)
        block = tuple(slice(a, b) for a, b in zip(i0, i1, strict=True))
        for term in f.cell_terms(item, c_lo, c_hi):
            bound[block] += term
    return bound


def from_scene(scene, resolution: int, threshold: float = 0.0, dtype=jnp.float32) -> Grid:
    """The exact grid of an analytic scene: occupied where ``cell_density_bound`` exceeds
    ``threshold`` (1/length). With ``threshold = 0`` every cell that a primitive of positive
    density overlaps is occupied; Gaussian blobs (positive everywhere) need ``threshold > 0``
    to leave anything empty, and skipping then costs at most ``1 - exp(-threshold * l)``
    per colour channel (module docstring)."""
    if not threshold >= 0:
        raise ValueError(f"from_scene: threshold must be >= 0 (a density), got {threshold}")
    bound = cell_density_bound(scene, resolution)
    lo, hi = scene.bounds
    return Grid(
        jnp.asarray(bound, dtype),
        jnp.asarray(bound > threshold),
        jnp.asarray(lo, dtype),
        jnp.asarray(hi, dtype),
    )


def false_negatives(learned: Grid, exact: Grid) -> int:
    """Cells occupied in ``exact`` but skipped by ``learned`` (same resolution)."""
    if learned.occupied.shape != exact.occupied.shape:
        raise ValueError(
            f"false_negatives: grids differ in resolution, {learned.occupied.shape} and "
            f"{exact.occupied.shape}"
        )
    return int(jnp.sum(exact.occupied & ~learned.occupied))
