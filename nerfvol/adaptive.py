"""Rendering to a tolerance: per-ray sample counts chosen by an a-posteriori error estimate.

``render_to_tolerance(field_fn, params, renderer, origins, directions, tol, start=...)``
refines each ray's partition of ``[near, far]`` until its estimated colour error is at most
``tol`` (an absolute bound per colour channel), and returns the render plus, per ray, the
field evaluations it used (``samples_used``), the final ``error_estimate`` and a ``flagged``
bit for every ray on which the result is not promised (below).

The first partition (``Start``: what is known about the field)
---------------------------------------------------------------
An estimate built from point values cannot see a feature that no evaluated point hits (a
thin shell, the silhouette chord of an object). So the first partition is made from what is
known about the field, never from a count the caller has to guess:

- ``Start(breakpoints=fn)``: ``fn(params, origins, directions) -> (t, jump)`` gives every
  ray's feature positions (``inf``: absent), e.g. ``nerfvol.scenes.exact_field(scene)
  .breakpoints`` or ``scenes.packed_breakpoints`` (every primitive's exact entry and exit, and
  each Gaussian blob's centre +- 2, 4 along-ray std). Each breakpoint inside ``(near, far)``
  is a fencepost. At a *jump* (``jump`` True; also ``near`` and ``far``) the field has two
  values, so the fencepost carries both one-sided values, evaluated at ``2^-8`` of the
  adjacent interval inside it (one evaluation more per interior jump): a piecewise-constant
  medium is then sampled exactly, however thin its pieces.
- ``Start(spacing=h)``: no interval of the first partition is longer than ``h`` (world
  units): for a learned field ``field_start`` takes ``h`` from the field's own resolution
  (``NeuralField.finest_scale``: the finest grid level's cell, or half the period of the
  highest encoding frequency), so every point spacing is ``h / 2``. With ``skip_empty=True``
  and an occupancy ``grid=`` (dilated by one cell) the spacing is applied only on candidate
  intervals that touch an occupied cell; each run of empty candidates is one interval (still
  evaluated and refined like any other, not zeroed).
- ``renderer.num_samples`` equal intervals are always part of it: a floor, not a premise.

Fenceposts closer than ``1/64`` of the finest start spacing to a kept one merge (never a
jump, never ``near``/``far``), so coinciding grids cost nothing twice.

Notation (as in ``nerfvol.composite``): fenceposts ``t [..., K + 1]`` (``n <= K`` live
intervals, the rest zero-length at ``far``). Interval ``i`` carries the field at its
midpoint ``m_i`` and at its two ends *as seen from inside it*, ``a_i`` at ``t_i`` and
``b_i`` at ``t_{i+1}`` (equal to the neighbour's value except at a jump). ``samples_used``
counts distinct evaluations: ``2 n + 1`` plus one per interior jump.

Two resolutions per interval ``[t_i, t_{i+1}]`` (length ``delta``), both from those values:

- rule ``"linear"``: *coarse* = sigma and colour linear from ``a_i`` to ``b_i``; *fine* =
  linear through ``a_i, m_i, b_i`` (the two halves).
- rule ``"constant"``: *coarse* = one cell sampled at ``m_i``; *fine* = the cells
  ``[t_i, t_i + delta/4]`` at ``a_i``, ``[t_i + delta/4, t_{i+1} - delta/4]`` at ``m_i`` and
  ``[t_{i+1} - delta/4, t_{i+1}]`` at ``b_i``.

The returned colour, depth and opacity are ``nerfvol.composite`` over the *fine* cells. The
local error indicator of interval i compares its two resolutions in colour space, carrying
the change of the interval's transmittance to everything behind it:

    e_i = T_i | (L_i^fine - L_i^coarse) + (exp(-tau_i^fine) - exp(-tau_i^coarse)) R_{i+1} |

(per channel), where ``T_i`` is the fine transmittance to ``t_i``, ``L_i`` the radiance the
interval itself emits towards ``t_i``, ``tau_i`` its optical depth and ``R_{i+1}`` the fine
radiance arriving at ``t_{i+1}`` from behind (background included). ``error_estimate`` is
``max_channel sum_i e_i``: the coarse-minus-fine difference summed *without* cancellation,
which is Richardson's estimate of the fine error for a first-order rule with refinement
ratio 2. On smooth media both rules are second order, so there it overestimates the error
about 3 times; across a density jump inside an interval it bounds the first-order error of
the fine result; on an interval whose medium is constant it is 0 (and so is the error).

Refinement: while a ray's estimate exceeds ``tol`` it bisects its intervals with
``e_i > tol / n``, the largest first, at most ``max_splits_per_round`` per round and never
beyond ``K`` intervals. A bisection costs exactly 2 new field evaluations (the two new
midpoints; the old midpoint becomes a fencepost, both halves' inner end): everything is
nested, nothing is evaluated twice. Shapes are static (capacity ``K``, masks, a fixed-size
gather of the new positions per round) and the rounds run in a ``lax.while_loop`` bounded
by ``max_rounds``, so the whole call is one jitted program.

The guarantee
-------------
*Promised* (exact statements about what ran): ``samples_used`` counts the ray's field
evaluations; every ray with ``flagged == False`` has ``error_estimate <= tol`` **and** its
first partition was the one its ``start`` asks for (``unresolved == False``). A ray is
flagged when it ran out of capacity (``max_samples``) or rounds, or when its start could not
be honoured (more start intervals than capacity: the start is thinned evenly), or when
nothing is known about the field (``start=None``: every ray that meets the box).

*Estimated*: that the true colour error is at most ``error_estimate``. It rests on the
start's statement about the field, not on a count: for an exact scene field (breakpoints)
the medium is constant between consecutive breakpoints of hard primitives and smooth on
the breakpoints' scale for blobs, so the premise holds for every ray up to float32
rounding: a float32 ray is ~1 ulp off the caller's float64 one, which moves a chord's ends
by ~ulp x radius / half-chord (on grazing chords ~1e-5: above tol 1e-4 on about 0.3 % of
random rays, measured in ``benchmarks/adaptive.json``); for a learned field it holds when the field has no feature
thinner than its finest grid cell (or encoding half-period) that the points miss, and, with
``skip_empty``, no density the occupancy grid missed (``nerfvol.occupancy`` bounds what
its skipped cells may hold).

Values only: positions carry no gradient and the loop is not meant for training.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol import occupancy
from nerfvol.composite import composite
from nerfvol.numerics import exclusive_cumsum, max_optical_depth
from nerfvol.rays import Camera, camera_rays
from nerfvol.render import Field, Renderer, query, ray_bounds
from nerfvol.sampling import jitter_fenceposts, stratified

__all__ = [
    "AdaptiveOutput",
    "Start",
    "field_start",
    "interval_errors",
    "render_image_to_tolerance",
    "render_to_tolerance",
]

ONE_SIDED = 2.0**-8  # a jump's one-sided values: this fraction of the interval inside it
MERGE = 1.0 / 64  # fenceposts this close (fraction of the finest start spacing) merge
SLACK = 1.05  # spacing candidates are laid out 5 % finer than asked (room for merging)
DEFAULT_CAPACITY = 512  # intervals per ray when max_samples is not given (1025 evaluations)


@dataclasses.dataclass(frozen=True)
class Start:
    """What is known about the field, from which each ray's first partition is made (module
    docstring). Static and hashable (a jit static argument).

    ``breakpoints``: ``None`` or ``fn(params, origins [N, 3], directions [N, 3]) -> (t [N, B],
    jump [N, B] bool)``, every feature's distance along each ray (``inf``: absent); a
    module-level function or a bound method of a frozen dataclass (hashable).
    ``spacing``: the longest interval of the first partition in world units (``inf``: no
    bound; ``num_samples`` is the floor either way). ``skip_empty``: apply ``spacing`` only
    near occupied cells of the occupancy ``grid=`` passed to ``render_to_tolerance``.

    ``Start()`` (no breakpoints, no spacing) is the caller's statement that the
    ``num_samples`` floor already resolves the field.
    """

    breakpoints: Callable | None = None
    spacing: float = math.inf
    skip_empty: bool = False

    def __post_init__(self):
        if not (isinstance(self.spacing, (int, float)) and self.spacing > 0):
            raise ValueError(f"Start.spacing must be a length > 0 (or inf), got {self.spacing!r}")
        if self.breakpoints is not None and not callable(self.breakpoints):
            raise ValueError(
                f"Start.breakpoints must be None or a function (params, origins, directions) "
                f"-> (t, jump), got {self.breakpoints!r}"
            )
        if self.skip_empty and not math.isfinite(self.spacing):
            raise ValueError("Start.skip_empty needs a finite spacing (what to skip around)")


def field_start(field_fn, params, grid=None) -> Start:
    """The start of a learned field: its own finest scale (``field_fn.finest_scale(params)``,
    e.g. ``nerfvol.field.NeuralField``) as the spacing, restricted to occupied cells when the
    run has an occupancy ``grid`` (pass the same ``grid=`` to ``render_to_tolerance``)."""
    scale = getattr(field_fn, "finest_scale", None)
    if scale is None:
        raise ValueError(
            f"field_start: {field_fn!r} has no finest_scale(params); pass "
            f"Start(spacing=<its finest feature length>) or Start(breakpoints=...) instead"
        )
    return Start(spacing=float(scale(params)), skip_empty=grid is not None)


class AdaptiveOutput(NamedTuple):
    """Output of :func:`render_to_tolerance` (``...`` are the rays' batch axes).

    ``color [..., 3]``, ``depth [...]`` (expected termination distance of the medium, 0 for
    an empty ray, as ``render_rays``), ``opacity [...]``; ``samples_used [...]`` (int32,
    field evaluations of that ray); ``error_estimate [...]`` (max over channels of the
    estimated absolute colour error); ``flagged [...]`` (bool: not promised, i.e. the
    estimate still exceeds ``tol`` or ``unresolved``); ``rounds`` (scalar int32: refinement
    rounds run); ``unresolved [...]`` (bool: the ray's first partition is not what its start
    asks for: thinned to fit the capacity, or ``start=None``).
    """

    color: jax.Array
    depth: jax.Array
    opacity: jax.Array
    samples_used: jax.Array
    error_estimate: jax.Array
    flagged: jax.Array
    rounds: jax.Array
    unresolved: jax.Array | None = None


class _State(NamedTuple):
    t: jax.Array  # [N, K + 1] fenceposts, zero-length padding at far
    sa: jax.Array  # [N, K] sigma at each interval's left end, seen from inside it
    sb: jax.Array  # [N, K] ... at its right end
    sm: jax.Array  # [N, K] ... at its midpoint
    ca: jax.Array  # [N, K, 3] colours, likewise
    cb: jax.Array
    cm: jax.Array
    n: jax.Array  # [N] live intervals
    extra: jax.Array  # [N] evaluations beyond 2 n + 1 (one per interior jump)
    e_max: jax.Array  # [N, K] max-channel local error indicator
    est: jax.Array  # [N] error estimate
    rounds: jax.Array  # [] int32


def _midpoints(t):
    return t[..., :-1] + 0.5 * (t[..., 1:] - t[..., :-1])


def _fine_cells(rule, t, sa, ca, sb, cb, sm, cm):
    """The fine quadrature of the whole ray as ``composite`` inputs ``(t, sigma, rgb)``."""
    lo, hi = t[..., :-1], t[..., 1:]
    k = lo.shape[-1]
    if rule == "linear":  # per interval lo, mid, hi; the joins hi_i = lo_{i+1} have length 0
        tt = jnp.stack([lo, _midpoints(t), hi], -1).reshape(*lo.shape[:-1], 3 * k)
        ss = jnp.stack([sa, sm, sb], -1).reshape(*lo.shape[:-1], 3 * k)
        cc = jnp.stack([ca, cm, cb], -2).reshape(*lo.shape[:-1], 3 * k, 3)
        return tt, ss, cc
    # constant: cells [lo, lo+q] @ a_i, [lo+q, hi-q] @ m_i, [hi-q, hi] @ b_i, per interval
    q = 0.25 * (hi - lo)
    tt = jnp.stack([lo, lo + q, hi - q], -1).reshape(*lo.shape[:-1], 3 * k)
    tt = jnp.concatenate([tt, t[..., -1:]], axis=-1)
    ss = jnp.stack([sa, sm, sb], -1).reshape(*lo.shape[:-1], 3 * k)
    cc = jnp.stack([ca, cm, cb], -2).reshape(*lo.shape[:-1], 3 * k, 3)
    return tt, ss, cc


def _pieces(rule, t, sa, ca, sb, cb, sm, cm):
    """Per interval, the coarse and fine quadrature of that interval alone, batched
    ``[..., K]``: returns ``(fine, coarse)``, each ``(t_piece, sigma_piece, rgb_piece)``."""
    lo, hi = t[..., :-1], t[..., 1:]
    if rule == "linear":
        fine = (
            jnp.stack([lo, _midpoints(t), hi], -1),
            jnp.stack([sa, sm, sb], -1),
            jnp.stack([ca, cm, cb], -2),
        )
        coarse = (jnp.stack([lo, hi], -1), jnp.stack([sa, sb], -1), jnp.stack([ca, cb], -2))
        return fine, coarse
    q = 0.25 * (hi - lo)
    fine = (
        jnp.stack([lo, lo + q, hi - q, hi], -1),
        jnp.stack([sa, sm, sb], -1),
        jnp.stack([ca, cm, cb], -2),
    )
    coarse = (jnp.stack([lo, hi], -1), sm[..., None], cm[..., None, :])
    return fine, coarse


def _errors(rule, t, sa, ca, sb, cb, sm, cm, background):
    """``interval_errors`` on per-interval end values (``sa, sb [..., K]``)."""
    fine, coarse = _pieces(rule, t, sa, ca, sb, cb, sm, cm)
    f = composite(*fine, rule=rule, background=0.0, depth_when_empty="zero", validate=False)
    c = composite(*coarse, rule=rule, background=0.0, depth_when_empty="zero", validate=False)
    # Fine transmittance to each t_i, from the per-interval optical depths (saturated as in
    # composite: exp(-tau) is exactly 0 past the cap, and no cumulative sum overflows).
    delta = jnp.maximum(t[..., 1:] - t[..., :-1], 0.0)
    # (the same for both rules: weights 1/4, 1/2, 1/4 of delta on a_i, m_i, b_i)
    tau = 0.25 * delta * (sa + 2.0 * sm + sb)
    tau = jnp.minimum(tau, max_optical_depth(t.dtype))
    big_t = jnp.exp(-exclusive_cumsum(tau))  # [..., K]
    # R_{i+1}: fine radiance arriving at t_{i+1} from behind, R_i = L_i + exp(-tau_i) R_{i+1},
    # R_K = background: a reverse scan of the affine maps x -> L_i + b_i x.
    a, b = f.color, f.transmittance[..., None]  # [..., K, 3], [..., K, 1]

    def compose(later, earlier):  # earlier∘later: x -> a_e + b_e (a_l + b_l x)
        (al, bl), (ae, be) = later, earlier
        return ae + be * al, be * bl

    acc_a, acc_b = jax.lax.associative_scan(compose, (a, b), reverse=True, axis=a.ndim - 2)
    r = acc_a + acc_b * background[..., None, :]  # R_i, [..., K, 3]
    r_next = jnp.concatenate([r[..., 1:, :], background[..., None, :]], axis=-2)
    d_trans = (f.transmittance - c.transmittance)[..., None]
    return big_t[..., None] * jnp.abs(f.color - c.color + d_trans * r_next)


def interval_errors(rule: str, t, sig_t, rgb_t, sig_m, rgb_m, background):
    """Local colour-error indicators ``e [..., K, 3]`` of each interval (module docstring),
    for a field known at fenceposts (one value each: no jumps) and midpoints.

    Args:
      rule: ``"constant"`` or ``"linear"``.
      t: ``[..., K + 1]`` sorted fenceposts; ``sig_t [..., K + 1]``, ``rgb_t [..., K + 1, 3]``
        the field there; ``sig_m [..., K]``, ``rgb_m [..., K, 3]`` the field at midpoints.
      background: ``[..., 3]`` radiance behind ``t[..., -1]``.

    Returns ``e [..., K, 3]`` (>= 0); the ray's error estimate is ``e.sum(-2).max(-1)``.
    """
    k = t.shape[-1] - 1
    if (
        sig_t.shape != t.shape
        or rgb_t.shape != t.shape + (3,)
        or sig_m.shape != t.shape[:-1] + (k,)
        or rgb_m.shape != sig_m.shape + (3,)
        or background.shape != t.shape[:-1] + (3,)
    ):
        raise ValueError(
            f"interval_errors: t {t.shape}, sig_t {sig_t.shape}, rgb_t {rgb_t.shape}, sig_m "
            f"{sig_m.shape}, rgb_m {rgb_m.shape}, background {background.shape}: expected "
            f"t [..., K + 1], sig_t [..., K + 1], rgb_t [..., K + 1, 3], sig_m [..., K], "
            f"rgb_m [..., K, 3], background [..., 3]"
        )
    sa, sb, ca, cb = sig_t[..., :-1], sig_t[..., 1:], rgb_t[..., :-1, :], rgb_t[..., 1:, :]
    return _errors(rule, t, sa, ca, sb, cb, sig_m, rgb_m, background)


def _estimate(rule, s: _State, bg):
    e = _errors(rule, s.t, s.sa, s.ca, s.sb, s.cb, s.sm, s.cm, bg)
    return e.max(-1), e.sum(-2).max(-1)


def _scatter(shape_like, pairs):
    """Zeros like ``shape_like`` with ``(index [N, K], values [N, K(, 3)])`` pairs scattered
    along axis 1 in order (out-of-range indices dropped)."""
    out = jnp.zeros_like(shape_like)
    rows = jnp.arange(out.shape[0], dtype=jnp.int32)[:, None]
    for index, values in pairs:
        out = out.at[rows, index].set(values, mode="drop")
    return out


def _split(field_fn, params, rule, origins, directions, bg, tol, max_splits, s: _State):
    """One refinement round: bisect the worst intervals of rays still above ``tol``."""
    nr, k = s.sm.shape
    rows = jnp.arange(nr, dtype=jnp.int32)[:, None]
    idx = jnp.arange(k, dtype=jnp.int32)[None, :]
    live = idx < s.n[:, None]
    active = (s.est > tol) & (s.n < k)
    cand = live & active[:, None] & (s.e_max > (tol / jnp.maximum(s.n, 1))[:, None])
    order = jnp.argsort(-jnp.where(cand, s.e_max, -1.0), axis=-1).astype(jnp.int32)
    rank = jnp.zeros_like(order).at[rows, order].set(jnp.broadcast_to(idx, order.shape))
    budget = jnp.minimum(jnp.int32(max_splits), k - s.n)[:, None]
    split = cand & (rank < budget)
    pos = idx + exclusive_cumsum(split.astype(jnp.int32))  # new index of interval i
    n_new = s.n + split.sum(-1, dtype=jnp.int32)
    drop = k + 1  # out of range: scatter drops it
    # Fenceposts: old ones move to pos (far stays the fill value); a split's midpoint becomes
    # the fencepost at pos + 1.
    left = jnp.where(live, pos, drop)  # interval i (or its left half)
    right = jnp.where(live, pos + split, drop)  # interval i (or its right half)
    inner_r, inner_l = jnp.where(split, pos + 1, drop), jnp.where(split, pos, drop)
    t_new = jnp.broadcast_to(s.t[:, -1:], s.t.shape)
    t_new = t_new.at[rows, left].set(s.t[:, :-1], mode="drop")
    t_new = t_new.at[rows, inner_r].set(_midpoints(s.t), mode="drop")
    # Ends seen from inside: the outer ends keep their values; the old midpoint is the inner
    # end of both halves.
    sa = _scatter(s.sa, [(left, s.sa), (inner_r, s.sm)])
    sb = _scatter(s.sb, [(right, s.sb), (inner_l, s.sm)])
    ca = _scatter(s.ca, [(left, s.ca), (inner_r, s.cm)])
    cb = _scatter(s.cb, [(right, s.cb), (inner_l, s.cm)])
    keep = jnp.where(live & ~split, pos, drop)
    sm, cm = _scatter(s.sm, [(keep, s.sm)]), _scatter(s.cm, [(keep, s.cm)])
    # Fixed-size gather of the new midpoints: split number r of a ray fills slots 2r, 2r+1.
    r = jnp.where(split, jnp.cumsum(split, axis=-1, dtype=jnp.int32) - 1, max_splits)
    slot_target = jnp.full((nr, 2 * max_splits), drop, jnp.int32)
    slot_target = slot_target.at[rows, 2 * r].set(pos, mode="drop")
    slot_target = slot_target.at[rows, 2 * r + 1].set(pos + 1, mode="drop")
    u = jnp.take_along_axis(_midpoints(t_new), jnp.minimum(slot_target, k - 1), axis=-1)
    sig_u, rgb_u = query(field_fn, params, origins, directions, jax.lax.stop_gradient(u))
    sm = sm.at[rows, slot_target].set(sig_u, mode="drop")
    cm = cm.at[rows, slot_target].set(rgb_u, mode="drop")
    new = s._replace(t=t_new, sa=sa, sb=sb, sm=sm, ca=ca, cb=cb, cm=cm, n=n_new)
    e_max, est = _estimate(rule, new, bg)
    return new._replace(e_max=e_max, est=est, rounds=s.rounds + 1)


# ----------------------------------------------------------------------------- the start


def _num_candidates(start: Start, renderer: Renderer) -> int:
    """Static count of spacing candidates: the longest ray segment over ``spacing / SLACK``."""
    if not math.isfinite(start.spacing):
        return 0
    if renderer.use_box_bounds:
        length = float(np.linalg.norm(np.subtract(renderer.box_max, renderer.box_min)))
    else:
        length = renderer.far - renderer.near
    return max(1, math.ceil(SLACK * length / start.spacing))


def _dilated(grid: occupancy.Grid, renderer: Renderer, spacing: float) -> occupancy.Grid:
    """``grid`` with every cell within ``spacing`` (per axis) of an occupied cell occupied: a
    candidate interval no longer than ``spacing`` that crosses an occupied cell then has an
    occupied end."""
    res = grid.occupied.shape[0]
    cell = min(hi - lo for lo, hi in zip(renderer.box_min, renderer.box_max, strict=True)) / res
    w = 2 * math.ceil(spacing / cell) + 1
    occ = jax.lax.reduce_window(
        grid.occupied.astype(jnp.float32), 0.0, jax.lax.max, (w, w, w), (1, 1, 1), "SAME"
    )
    return grid._replace(occupied=occ > 0)


def _candidates(start, renderer, grid, origins, directions, near, far):
    """Fenceposts ``[N, M + 1]`` at most ``spacing / SLACK`` apart on ``[near, far]`` and
    which of them to keep (with ``skip_empty``: the ends of candidates near occupied cells)."""
    c, mid = stratified(None, near, far, _num_candidates(start, renderer), placement="midpoint")
    if not start.skip_empty:
        return c, jnp.ones(c.shape, bool)
    g = _dilated(grid, renderer, start.spacing / SLACK)

    def occ(u):
        return occupancy.occupied(g, origins[:, None, :] + u[..., None] * directions[:, None, :])

    at_c = occ(c)
    cell = at_c[:, :-1] | at_c[:, 1:] | occ(mid)  # [N, M]
    keep = jnp.concatenate([cell[:, :1], cell[:, 1:] | cell[:, :-1], cell[:, -1:]], axis=-1)
    return c, keep


def _merge(parts, far, eps):
    """Sorted fenceposts from ``parts`` (``(t [N, p], kind [N, p])``; ``t = inf`` absent; kind
    2: near/far, 1: a jump, 0: plain). A plain fencepost within ``eps [N]`` of the one before
    it, or of a jump or end after it, is dropped. Returns ``t [N, P]`` (padded with ``far``),
    ``kind [N, P]`` and the live interval count ``n [N]``."""
    t = jnp.concatenate([x for x, _ in parts], axis=-1)
    kind = jnp.concatenate([k for _, k in parts], axis=-1)
    order = jnp.argsort(t, axis=-1, stable=True)
    t, kind = jnp.take_along_axis(t, order, -1), jnp.take_along_axis(kind, order, -1)
    inf = jnp.full_like(t[:, :1], jnp.inf)
    gap_prev = t - jnp.concatenate([-inf, t[:, :-1]], axis=-1)
    gap_next = jnp.concatenate([t[:, 1:], inf], axis=-1) - t
    next_kind = jnp.concatenate([kind[:, 1:], jnp.zeros_like(kind[:, :1])], axis=-1)
    e = eps[:, None]
    drop = (kind == 0) & ((gap_prev <= e) | ((next_kind > 0) & (gap_next <= e)))
    t = jnp.where(drop, jnp.inf, t)
    order = jnp.argsort(t, axis=-1, stable=True)
    t, kind = jnp.take_along_axis(t, order, -1), jnp.take_along_axis(kind, order, -1)
    finite = jnp.isfinite(t)
    n = finite.sum(-1, dtype=jnp.int32) - 1
    return jnp.where(finite, t, far[:, None]), jnp.where(finite, kind, 0), n


def _start_partition(params, renderer, start, origins, directions, near, far, key, grid):
    """Each ray's first partition (module docstring): ``(t [N, P], kind [N, P], n [N])``."""
    n0 = renderer.num_samples
    t0, _ = stratified(None, near, far, n0, placement="left")
    if key is not None:
        t0 = jitter_fenceposts(key, t0)
    kind0 = jnp.zeros(t0.shape, jnp.int32).at[:, 0].set(2).at[:, -1].set(2)
    parts = [(t0, kind0)]
    if start.breakpoints is not None:
        b, jump = start.breakpoints(params, origins, directions)
        b = jnp.asarray(b, origins.dtype)
        if b.ndim != 2 or b.shape[0] != origins.shape[0] or jnp.shape(jump) != b.shape:
            raise ValueError(
                f"Start.breakpoints returned t {b.shape} and jump {jnp.shape(jump)} for "
                f"{origins.shape[0]} rays; expected both [{origins.shape[0]}, B]"
            )
        inside = (b > near[:, None]) & (b < far[:, None])
        parts.append((jnp.where(inside, b, jnp.inf), jnp.where(jump, 1, 0).astype(jnp.int32)))
    m = _num_candidates(start, renderer)
    if m:
        c, keep = _candidates(start, renderer, grid, origins, directions, near, far)
        parts.append((jnp.where(keep, c, jnp.inf), jnp.zeros(c.shape, jnp.int32)))
    eps = (far - near) * (MERGE / max(n0, m))
    t, kind, n = _merge(parts, far, eps)
    return jax.lax.stop_gradient(t), kind, n


def _fit(t, kind, n, k):
    """At most ``k + 1`` fenceposts: a ray with more live ones keeps ``k + 1`` of them evenly
    (its ends included) and is returned as ``over``."""
    if t.shape[-1] <= k + 1:
        return t, kind, n, jnp.zeros(n.shape, bool)
    over = n > k
    even = jnp.round(jnp.arange(k + 1)[None, :] / k * n[:, None]).astype(jnp.int32)
    idx = jnp.where(over[:, None], even, jnp.arange(k + 1, dtype=jnp.int32)[None, :])
    t, kind = jnp.take_along_axis(t, idx, -1), jnp.take_along_axis(kind, idx, -1)
    return t, kind, jnp.minimum(n, k), over


def _first_values(field_fn, params, origins, directions, t, jump):
    """The field on the first partition: per interval ``(sa, sb, sm)`` and ``(ca, cb, cm)``;
    at a jump the ends are evaluated ``ONE_SIDED`` of the interval inside it."""
    q = t.shape[-1] - 1
    m = _midpoints(t)
    if jump is None:  # one value per fencepost
        sig, rgb = query(field_fn, params, origins, directions, jnp.concatenate([t, m], -1))
        sig_t, rgb_t = sig[:, : q + 1], rgb[:, : q + 1]
        return (sig_t[:, :-1], sig_t[:, 1:], sig[:, q + 1 :]), (
            rgb_t[:, :-1],
            rgb_t[:, 1:],
            rgb[:, q + 1 :],
        )
    h = ONE_SIDED * (t[:, 1:] - t[:, :-1])
    a = t[:, :-1] + jnp.where(jump[:, :-1], h, 0.0)
    b = t[:, 1:] - jnp.where(jump[:, 1:], h, 0.0)
    sig, rgb = query(field_fn, params, origins, directions, jnp.concatenate([a, b, m], -1))
    return (sig[:, :q], sig[:, q : 2 * q], sig[:, 2 * q :]), (
        rgb[:, :q],
        rgb[:, q : 2 * q],
        rgb[:, 2 * q :],
    )


def _first_state(field_fn, params, origins, directions, t, kind, n, k, one_sided):
    """The refinement state of the first partition, padded to capacity ``k``."""
    nr, q = t.shape[0], t.shape[-1] - 1
    jump = (kind > 0) if one_sided else None
    sig, rgb = _first_values(field_fn, params, origins, directions, t, jump)
    live = jnp.arange(q)[None, :] < n[:, None]
    sig = [jnp.pad(jnp.where(live, x, 0.0), ((0, 0), (0, k - q))) for x in sig]
    rgb = [jnp.pad(jnp.where(live[..., None], x, 0.0), ((0, 0), (0, k - q), (0, 0))) for x in rgb]
    extra = jnp.zeros_like(n)
    if one_sided:  # interior jumps: two evaluations each
        interior = (jnp.arange(1, q)[None, :] < n[:, None]) & jump[:, 1:-1]
        extra = interior.sum(-1, dtype=jnp.int32)
    t = jnp.concatenate([t, jnp.broadcast_to(t[:, -1:], (nr, k - q))], -1)
    zeros = jnp.zeros((nr, k), t.dtype)
    return _State(t, sig[0], sig[1], sig[2], *rgb, n, extra, zeros, zeros[:, 0], jnp.int32(0))


# ----------------------------------------------------------------------------- entry points


@functools.partial(
    jax.jit, static_argnames=("field_fn", "renderer", "start", "max_samples", "max_splits")
)
def _render_flat(
    field_fn,
    params,
    renderer,
    start,
    origins,
    directions,
    background,
    tol,
    key,
    grid,
    max_samples,
    max_rounds,
    max_splits,
):
    rule = renderer.rule
    near, far = ray_bounds(renderer, origins, directions)
    known = start is not None
    start = start if known else Start()
    t, kind, n = _start_partition(
        params, renderer, start, origins, directions, near, far, key, grid
    )
    q = t.shape[-1] - 1
    k = (max_samples - 1) // 2 if max_samples else max(DEFAULT_CAPACITY, 2 * q)
    t, kind, n, over = _fit(t, kind, n, k)
    one_sided = start.breakpoints is not None
    state = _first_state(field_fn, params, origins, directions, t, kind, n, k, one_sided)
    e_max, est = _estimate(rule, state, background)
    state = state._replace(e_max=e_max, est=est)

    def cond(s):
        return (s.rounds < max_rounds) & jnp.any((s.est > tol) & (s.n < k))

    def body(s):
        return _split(field_fn, params, rule, origins, directions, background, tol, max_splits, s)

    s = jax.lax.while_loop(cond, body, state)
    tt, ss, cc = _fine_cells(rule, s.t, s.sa, s.ca, s.sb, s.cb, s.sm, s.cm)
    out = composite(
        tt, ss, cc, rule=rule, background=background, depth_when_empty="zero", validate=False
    )
    unresolved = over if known else far > near
    return AdaptiveOutput(
        out.color,
        out.depth,
        out.opacity,
        2 * s.n + 1 + s.extra,
        s.est,
        (s.est > tol) | unresolved,
        s.rounds,
        unresolved,
    )


def _check_args(renderer, start, grid, tol, max_samples, max_rounds, max_splits_per_round):
    if renderer.num_fine:
        raise ValueError(
            f"render_to_tolerance: renderer.num_fine must be 0 (got {renderer.num_fine}); "
            f"refinement replaces the hierarchical pass"
        )
    if start is not None and not isinstance(start, Start):
        raise ValueError(f"start must be None or an adaptive.Start, got {start!r}")
    skip = start is not None and start.skip_empty
    if skip != (grid is not None):
        raise ValueError(
            "grid= (an occupancy grid) goes with start=Start(..., skip_empty=True) and only "
            f"with it; got skip_empty={skip} and grid {'given' if grid is not None else 'None'}"
        )
    low = 2 * renderer.num_samples + 1
    if max_samples is not None and not (isinstance(max_samples, int) and max_samples >= low):
        raise ValueError(
            f"max_samples must be None or an int >= 2 * num_samples + 1 = {low} (the first "
            f"partition's floor), got {max_samples!r}"
        )
    for name, v in (("max_rounds", max_rounds), ("max_splits_per_round", max_splits_per_round)):
        if not (isinstance(v, int) and v >= 1):
            raise ValueError(f"{name} must be an int >= 1, got {v!r}")
    tol_c = np.asarray(tol) if not isinstance(tol, jax.core.Tracer) else None
    if tol_c is not None and (tol_c.shape != () or not np.isfinite(tol_c) or tol_c <= 0):
        raise ValueError(f"tol must be a finite scalar > 0, got {tol!r}")


def render_to_tolerance(
    field_fn: Field,
    params,
    renderer: Renderer,
    origins,
    directions,
    tol,
    *,
    start: Start | None = None,
    grid: occupancy.Grid | None = None,
    max_samples: int | None = None,
    max_rounds: int = 32,
    max_splits_per_round: int = 32,
    key=None,
    background=None,
) -> AdaptiveOutput:
    """Render rays ``origins, directions [..., 3]`` (unit directions) to colour tolerance ``tol``.

    ``tol`` is an absolute bound per colour channel (linear radiance). ``start`` says what is
    known about the field (:class:`Start`, module docstring): ``Start(breakpoints=
    exact_field(scene).breakpoints)`` for an exact scene field, ``field_start(field_fn,
    params, grid)`` for a learned one (with ``grid=`` its occupancy grid, if the run has
    one); ``None`` (nothing known) renders from the ``renderer.num_samples`` floor and flags
    every ray that meets the box. ``renderer.rule`` is the quadrature rule, the background
    is ``renderer.background`` unless ``background [3]`` or ``[..., 3]`` overrides it (an
    array, so one compilation serves many backgrounds); ``renderer.num_fine`` must be 0
    (refinement replaces the hierarchical pass) and ``renderer.placement`` is not used (with
    ``key`` the floor's fenceposts are stratified as ``sampling.jitter_fenceposts`` does).

    ``max_samples``: the most field evaluations a ray may use (capacity ``K = (max_samples -
    1) // 2`` intervals; ``None``: ``max(512, 2 x`` the start's intervals ``)``).
    ``max_rounds``, ``max_splits_per_round``: the bound on refinement rounds and on
    bisections per ray per round.

    Promised: every ray with ``flagged == False`` has ``error_estimate <= tol`` and the
    first partition its start asks for; ``samples_used`` counts its field evaluations
    exactly. Estimated: the true colour error itself, which ``error_estimate`` bounds when
    the start's statement about the field is true (module docstring).

    >>> f = exact_field(scene)
    >>> out = render_to_tolerance(f, None, Renderer(...), origins, directions, 1e-3,
    ...                           start=Start(breakpoints=f.breakpoints))   # doctest: +SKIP
    >>> out.color, out.samples_used, out.error_estimate, out.flagged        # doctest: +SKIP
    """
    origins = jnp.asarray(origins)
    if not jnp.issubdtype(origins.dtype, jnp.floating):
        origins = origins.astype(jnp.float32)
    directions = jnp.asarray(directions, origins.dtype)
    if origins.shape[-1:] != (3,) or directions.shape != origins.shape:
        raise ValueError(
            f"render_to_tolerance: origins and directions must both be [..., 3] of one shape, "
            f"got {origins.shape} and {directions.shape}"
        )
    _check_args(renderer, start, grid, tol, max_samples, max_rounds, max_splits_per_round)
    shape = origins.shape[:-1]
    o, d = origins.reshape(-1, 3), directions.reshape(-1, 3)
    bg = renderer.background if background is None else background
    bg = jnp.broadcast_to(jnp.asarray(bg, origins.dtype), origins.shape).reshape(-1, 3)
    out = _render_flat(
        field_fn,
        params,
        renderer,
        start,
        o,
        d,
        bg,
        jnp.asarray(tol, origins.dtype),
        key,
        grid,
        max_samples,
        jnp.asarray(max_rounds, jnp.int32),
        max_splits_per_round,
    )
    return AdaptiveOutput(
        *(x.reshape(shape + x.shape[1:]) for x in out[:6]),
        out.rounds,
        out.unresolved.reshape(shape),
    )


def render_image_to_tolerance(
    field_fn: Field,
    params,
    renderer: Renderer,
    camera: Camera,
    c2w,
    tol,
    *,
    start: Start | None = None,
    grid: occupancy.Grid | None = None,
    max_samples: int | None = None,
    max_rounds: int = 32,
    max_splits_per_round: int = 32,
    chunk: int = 1024,
    key=None,
) -> AdaptiveOutput:
    """One view rendered to ``tol``: every field of :class:`AdaptiveOutput` as a numpy array
    of the image's shape (``color [H, W, 3]``, the rest ``[H, W]``; ``rounds`` is the most
    rounds any chunk ran). Rays go in fixed ``chunk``-sized batches (one compilation; the
    last is padded), so memory is bounded by ``chunk`` times the capacity."""
    rays = camera_rays(camera, jnp.asarray(c2w, jnp.float32))
    o, d = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    n = o.shape[0]
    chunk = int(min(chunk, n))
    pad = (-n) % chunk
    if pad:
        o = jnp.concatenate([o, jnp.broadcast_to(o[:1], (pad, 3))])
        d = jnp.concatenate([d, jnp.broadcast_to(d[:1], (pad, 3))])
    keys = [None] * ((n + pad) // chunk)
    if key is not None:
        keys = list(jax.random.split(key, len(keys)))
    outs = [
        render_to_tolerance(
            field_fn,
            params,
            renderer,
            o[i * chunk : (i + 1) * chunk],
            d[i * chunk : (i + 1) * chunk],
            tol,
            start=start,
            grid=grid,
            max_samples=max_samples,
            max_rounds=max_rounds,
            max_splits_per_round=max_splits_per_round,
            key=kk,
        )
        for i, kk in enumerate(keys)
    ]
    h, w = camera.height, camera.width

    def cat(name, tail=()):
        return np.concatenate([np.asarray(getattr(x, name)) for x in outs])[:n].reshape(
            (h, w) + tail
        )

    rounds = np.asarray(max(int(x.rounds) for x in outs))
    names = ("color", "depth", "opacity", "samples_used", "error_estimate", "flagged")
    main = [cat(nm, (3,) if nm == "color" else ()) for nm in names]
    return AdaptiveOutput(*main, rounds, cat("unresolved"))
