"""Rendering to a tolerance: per-ray sample counts chosen by an a-posteriori error estimate.

``render_to_tolerance(field_fn, params, renderer, origins, directions, tol)`` refines each
ray's partition of ``[near, far]`` until its estimated colour error is at most ``tol`` (an
absolute bound per colour channel), and returns the render plus, per ray, the field
evaluations it used (``samples_used``), the final ``error_estimate`` and a ``flagged`` bit
for rays that ran out of capacity (``max_samples``) or rounds before meeting ``tol``.

Notation (as in ``nerfvol.composite``): the *coarse* partition of a ray has fenceposts
``t [..., K + 1]`` (``n <= K`` live intervals, the rest zero-length at ``far``) and the
field is known at every fencepost ``t_i`` and every midpoint ``m_i = (t_i + t_{i+1}) / 2``,
so a ray with ``n`` intervals has used ``2 n + 1`` field evaluations.

Two resolutions per interval ``[t_i, t_{i+1}]`` (length ``delta``), both from those values:

- rule ``"linear"``: *coarse* = sigma and colour linear between ``t_i`` and ``t_{i+1}``;
  *fine* = linear through ``t_i, m_i, t_{i+1}`` (the two halves).
- rule ``"constant"``: *coarse* = one cell sampled at ``m_i``; *fine* = the cells
  ``[t_i, t_i + delta/4]`` at ``t_i``, ``[t_i + delta/4, t_{i+1} - delta/4]`` at ``m_i`` and
  ``[t_{i+1} - delta/4, t_{i+1}]`` at ``t_{i+1}``: every evaluated point is the centre of its
  own cell (the cells around a fencepost join across it), a constant-rule quadrature with
  the same evaluations as the linear one.

The returned colour, depth and opacity are ``nerfvol.composite`` over the *fine* cells. The
local error indicator of interval i compares its two resolutions in colour space, carrying
the change of the interval's transmittance to everything behind it:

    e_i = T_i | (L_i^fine - L_i^coarse) + (exp(-tau_i^fine) - exp(-tau_i^coarse)) R_{i+1} |

(per channel), where ``T_i`` is the fine transmittance to ``t_i``, ``L_i`` the radiance the
interval itself emits towards ``t_i``, ``tau_i`` its optical depth and ``R_{i+1}`` the fine
radiance arriving at ``t_{i+1}`` from behind (background included). ``error_estimate`` is
``max_channel sum_i e_i``: the coarse-minus-fine difference summed *without* cancellation,
which is Richardson's estimate of the fine error for a first-order rule with refinement
ratio 2 (``|F - C| / (2^p - 1)``, p = 1). On smooth media both rules are second order, so
there it overestimates the error about 3 times; across a density jump anywhere inside an
interval it bounds the first-order error of the fine result (the jump changes the
interval's optical depth by ``|d sigma| delta / 4`` between the two resolutions, and the
fine error is at most that).

Refinement: while a ray's estimate exceeds ``tol`` it bisects its intervals with
``e_i > tol / n`` (if none exceeded that the sum would be below ``tol``), the largest first,
at most ``max_splits_per_round`` per round and never beyond ``K`` intervals. A bisection
costs exactly 2 new field evaluations (the two new midpoints; the old midpoint becomes a
fencepost): everything is nested, nothing is evaluated twice. Shapes are static (capacity
``K``, masks, a fixed-size gather of the new positions per round) and the rounds run in a
``lax.while_loop`` bounded by ``max_rounds``, so the whole call is one jitted program.

What is guaranteed and what is estimated: ``samples_used``, ``flagged`` and the bound
``error_estimate <= tol`` for every unflagged ray are exact statements about what the
algorithm did. That the *true* error is at most ``error_estimate`` is an estimate: it
holds when every feature of the field is resolved by at least one evaluated point of the
first partition (``renderer.num_samples`` intervals, point spacing ``delta / 2``). A
feature thinner than that spacing that no point hits (a thin shell, the silhouette chord of
an object) is invisible to every estimate built from point values; ``num_samples`` is the
guard: choose it so that half an initial interval is thinner than the thinnest feature.

Values only: positions carry no gradient and the loop is not meant for training.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol.composite import composite
from nerfvol.numerics import exclusive_cumsum, max_optical_depth
from nerfvol.rays import Camera, camera_rays
from nerfvol.render import Field, Renderer, query, ray_bounds
from nerfvol.sampling import jitter_fenceposts, stratified

__all__ = [
    "AdaptiveOutput",
    "interval_errors",
    "render_image_to_tolerance",
    "render_to_tolerance",
]


class AdaptiveOutput(NamedTuple):
    """Output of :func:`render_to_tolerance` (``...`` are the rays' batch axes).

    ``color [..., 3]``, ``depth [...]`` (expected termination distance of the medium, 0 for
    an empty ray, as ``render_rays``), ``opacity [...]``; ``samples_used [...]`` (int32,
    field evaluations of that ray, ``2 n + 1`` for ``n`` intervals); ``error_estimate
    [...]`` (max over channels of the estimated absolute colour error); ``flagged [...]``
    (bool: the estimate still exceeds ``tol`` because the ray hit ``max_samples`` or the
    rounds ran out); ``rounds`` (scalar int32: refinement rounds run).
    """

    color: jax.Array
    depth: jax.Array
    opacity: jax.Array
    samples_used: jax.Array
    error_estimate: jax.Array
    flagged: jax.Array
    rounds: jax.Array


class _State(NamedTuple):
    t: jax.Array  # [N, K + 1] fenceposts, zero-length padding at far
    sig_t: jax.Array  # [N, K + 1] sigma at fenceposts
    rgb_t: jax.Array  # [N, K + 1, 3]
    sig_m: jax.Array  # [N, K] sigma at midpoints
    rgb_m: jax.Array  # [N, K, 3]
    n: jax.Array  # [N] live intervals
    e_max: jax.Array  # [N, K] max-channel local error indicator
    est: jax.Array  # [N] error estimate
    rounds: jax.Array  # [] int32


def _midpoints(t):
    return t[..., :-1] + 0.5 * (t[..., 1:] - t[..., :-1])


def _fine_cells(rule, t, sig_t, rgb_t, sig_m, rgb_m):
    """The fine quadrature of the whole ray as ``composite`` inputs ``(t, sigma, rgb)``."""
    lo, hi = t[..., :-1], t[..., 1:]
    q = 0.25 * (hi - lo)
    if rule == "linear":
        tt = jnp.stack([lo, _midpoints(t)], axis=-1).reshape(*lo.shape[:-1], -1)
        tt = jnp.concatenate([tt, t[..., -1:]], axis=-1)
        ss = jnp.stack([sig_t[..., :-1], sig_m], axis=-1).reshape(*lo.shape[:-1], -1)
        ss = jnp.concatenate([ss, sig_t[..., -1:]], axis=-1)
        cc = jnp.stack([rgb_t[..., :-1, :], rgb_m], axis=-2).reshape(*lo.shape[:-1], -1, 3)
        cc = jnp.concatenate([cc, rgb_t[..., -1:, :]], axis=-2)
        return tt, ss, cc
    # constant: cells [lo, lo+q] @ t_i, [lo+q, hi-q] @ m_i, [hi-q, hi] @ t_{i+1}, per interval
    tt = jnp.stack([lo, lo + q, hi - q], axis=-1).reshape(*lo.shape[:-1], -1)
    tt = jnp.concatenate([tt, t[..., -1:]], axis=-1)
    ss = jnp.stack([sig_t[..., :-1], sig_m, sig_t[..., 1:]], axis=-1)
    cc = jnp.stack([rgb_t[..., :-1, :], rgb_m, rgb_t[..., 1:, :]], axis=-2)
    return tt, ss.reshape(*lo.shape[:-1], -1), cc.reshape(*lo.shape[:-1], -1, 3)


def _pieces(rule, t, sig_t, rgb_t, sig_m, rgb_m):
    """Per interval, the coarse and fine quadrature of that interval alone, batched
    ``[..., K]``: returns ``(fine, coarse)``, each ``(t_piece, sigma_piece, rgb_piece)``."""
    lo, hi = t[..., :-1], t[..., 1:]
    mid = _midpoints(t)
    sa, sb, ca, cb = sig_t[..., :-1], sig_t[..., 1:], rgb_t[..., :-1, :], rgb_t[..., 1:, :]
    if rule == "linear":
        fine = (
            jnp.stack([lo, mid, hi], -1),
            jnp.stack([sa, sig_m, sb], -1),
            jnp.stack([ca, rgb_m, cb], -2),
        )
        coarse = (jnp.stack([lo, hi], -1), jnp.stack([sa, sb], -1), jnp.stack([ca, cb], -2))
        return fine, coarse
    q = 0.25 * (hi - lo)
    fine = (
        jnp.stack([lo, lo + q, hi - q, hi], -1),
        jnp.stack([sa, sig_m, sb], -1),
        jnp.stack([ca, rgb_m, cb], -2),
    )
    coarse = (jnp.stack([lo, hi], -1), sig_m[..., None], rgb_m[..., None, :])
    return fine, coarse


def interval_errors(rule: str, t, sig_t, rgb_t, sig_m, rgb_m, background):
    """Local colour-error indicators ``e [..., K, 3]`` of each interval (module docstring).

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
    fine, coarse = _pieces(rule, t, sig_t, rgb_t, sig_m, rgb_m)
    f = composite(*fine, rule=rule, background=0.0, depth_when_empty="zero", validate=False)
    c = composite(*coarse, rule=rule, background=0.0, depth_when_empty="zero", validate=False)
    # Fine transmittance to each t_i, from the per-interval optical depths (saturated as in
    # composite: exp(-tau) is exactly 0 past the cap, and no cumulative sum overflows).
    delta = jnp.maximum(t[..., 1:] - t[..., :-1], 0.0)
    # (the same for both rules: weights 1/4, 1/2, 1/4 of delta on t_i, m_i, t_{i+1})
    tau = 0.25 * delta * (sig_t[..., :-1] + 2.0 * sig_m + sig_t[..., 1:])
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


def _estimate(rule, s: _State, bg):
    e = interval_errors(rule, s.t, s.sig_t, s.rgb_t, s.sig_m, s.rgb_m, bg)
    return e.max(-1), e.sum(-2).max(-1)


def _split(field_fn, params, rule, origins, directions, bg, tol, max_splits, s: _State):
    """One refinement round: bisect the worst intervals of rays still above ``tol``."""
    nr, k = s.sig_m.shape
    rows = jnp.arange(nr, dtype=jnp.int32)[:, None]
    idx = jnp.arange(k, dtype=jnp.int32)[None, :]
    live = idx < s.n[:, None]
    active = (s.est > tol) & (s.n < k)
    cand = live & active[:, None] & (s.e_max > (tol / jnp.maximum(s.n, 1))[:, None])
    order = jnp.argsort(-jnp.where(cand, s.e_max, -1.0), axis=-1).astype(jnp.int32)
    rank = jnp.zeros_like(order).at[rows, order].set(jnp.broadcast_to(idx, order.shape))
    budget = jnp.minimum(jnp.int32(max_splits), k - s.n)[:, None]
    split = cand & (rank < budget)
    shift = exclusive_cumsum(split.astype(jnp.int32))
    pos = idx + shift  # new index of interval i (and of its left fencepost)
    n_new = s.n + split.sum(-1, dtype=jnp.int32)
    drop = k + 1  # out of range: scatter drops it
    # Fenceposts: old ones move to pos (the last live one, at far, to n_new); a split's
    # midpoint becomes the fencepost at pos + 1.
    far = s.t[:, -1:]
    fidx = jnp.concatenate([jnp.where(live, pos, drop), n_new[:, None]], axis=-1)
    midx = jnp.where(split, pos + 1, drop)
    t_new = jnp.broadcast_to(far, s.t.shape)
    t_new = t_new.at[rows, fidx[:, :-1]].set(s.t[:, :-1], mode="drop")
    t_new = t_new.at[rows, midx].set(_midpoints(s.t), mode="drop")
    sig_t = jnp.zeros_like(s.sig_t)
    sig_t = sig_t.at[rows, fidx].set(
        jnp.concatenate([s.sig_t[:, :-1], s.sig_t[rows[:, 0], s.n][:, None]], -1), mode="drop"
    )
    sig_t = sig_t.at[rows, midx].set(s.sig_m, mode="drop")
    last_rgb = s.rgb_t[rows[:, 0], s.n][:, None, :]
    rgb_t = jnp.zeros_like(s.rgb_t)
    rgb_t = rgb_t.at[rows, fidx].set(jnp.concatenate([s.rgb_t[:, :-1], last_rgb], -2), mode="drop")
    rgb_t = rgb_t.at[rows, midx].set(s.rgb_m, mode="drop")
    # Midpoints: kept where not split; two new ones (evaluated now) where split.
    keep = jnp.where(live & ~split, pos, drop)
    sig_m = jnp.zeros_like(s.sig_m).at[rows, keep].set(s.sig_m, mode="drop")
    rgb_m = jnp.zeros_like(s.rgb_m).at[rows, keep].set(s.rgb_m, mode="drop")
    # Fixed-size gather of the new midpoints: split number r of a ray fills slots 2r, 2r+1.
    r = jnp.where(split, jnp.cumsum(split, axis=-1, dtype=jnp.int32) - 1, max_splits)
    slot_target = jnp.full((nr, 2 * max_splits), drop, jnp.int32)
    slot_target = slot_target.at[rows, 2 * r].set(pos, mode="drop")
    slot_target = slot_target.at[rows, 2 * r + 1].set(pos + 1, mode="drop")
    m_new = _midpoints(t_new)
    u = jnp.take_along_axis(m_new, jnp.minimum(slot_target, k - 1), axis=-1)
    sig_u, rgb_u = query(field_fn, params, origins, directions, jax.lax.stop_gradient(u))
    sig_m = sig_m.at[rows, slot_target].set(sig_u, mode="drop")
    rgb_m = rgb_m.at[rows, slot_target].set(rgb_u, mode="drop")
    new = _State(t_new, sig_t, rgb_t, sig_m, rgb_m, n_new, s.e_max, s.est, s.rounds + 1)
    e_max, est = _estimate(rule, new, bg)
    return new._replace(e_max=e_max, est=est)


@functools.partial(jax.jit, static_argnames=("field_fn", "renderer", "max_samples", "max_splits"))
def _render_flat(
    field_fn,
    params,
    renderer,
    origins,
    directions,
    background,
    tol,
    key,
    max_samples,
    max_rounds,
    max_splits,
):
    rule = renderer.rule
    k = (max_samples - 1) // 2
    n0 = renderer.num_samples
    near, far = ray_bounds(renderer, origins, directions)
    bg = background
    t0, _ = stratified(None, near, far, n0, placement="left")
    if key is not None:
        t0 = jitter_fenceposts(key, t0)
    t0 = jax.lax.stop_gradient(t0)
    sig_t0, rgb_t0 = query(field_fn, params, origins, directions, t0)
    sig_m0, rgb_m0 = query(field_fn, params, origins, directions, _midpoints(t0))
    nr = origins.shape[0]
    pad_f, pad_i = k + 1 - (n0 + 1), k - n0
    state = _State(
        jnp.concatenate([t0, jnp.broadcast_to(far[:, None], (nr, pad_f))], -1),
        jnp.pad(sig_t0, ((0, 0), (0, pad_f))),
        jnp.pad(rgb_t0, ((0, 0), (0, pad_f), (0, 0))),
        jnp.pad(sig_m0, ((0, 0), (0, pad_i))),
        jnp.pad(rgb_m0, ((0, 0), (0, pad_i), (0, 0))),
        jnp.full((nr,), n0, jnp.int32),
        jnp.zeros((nr, k), origins.dtype),
        jnp.zeros((nr,), origins.dtype),
        jnp.zeros((), jnp.int32),
    )
    e_max, est = _estimate(rule, state, bg)
    state = state._replace(e_max=e_max, est=est)

    def cond(s):
        return (s.rounds < max_rounds) & jnp.any((s.est > tol) & (s.n < k))

    def body(s):
        return _split(field_fn, params, rule, origins, directions, bg, tol, max_splits, s)

    s = jax.lax.while_loop(cond, body, state)
    tt, ss, cc = _fine_cells(rule, s.t, s.sig_t, s.rgb_t, s.sig_m, s.rgb_m)
    out = composite(tt, ss, cc, rule=rule, background=bg, depth_when_empty="zero", validate=False)
    return AdaptiveOutput(
        out.color, out.depth, out.opacity, 2 * s.n + 1, s.est, s.est > tol, s.rounds
    )


def render_to_tolerance(
    field_fn: Field,
    params,
    renderer: Renderer,
    origins,
    directions,
    tol,
    *,
    max_samples: int = 1025,
    max_rounds: int = 32,
    max_splits_per_round: int = 32,
    key=None,
    background=None,
) -> AdaptiveOutput:
    """Render rays ``origins, directions [..., 3]`` (unit directions) to colour tolerance ``tol``.

    ``tol`` is an absolute bound per colour channel (linear radiance). The first partition
    has ``renderer.num_samples`` equal intervals of the ray's ``[near, far]`` (box or global
    bounds, as ``render_rays``), ``renderer.rule`` is the quadrature rule, the background
    is ``renderer.background`` unless ``background [3]`` or ``[..., 3]`` overrides it (an
    array, so one compilation serves many backgrounds); ``renderer.num_fine`` must be 0 (refinement replaces the
    hierarchical pass) and ``renderer.placement`` is not used: points are the fenceposts and
    midpoints of the partition (with ``key`` the first fenceposts are stratified as
    ``sampling.jitter_fenceposts`` does; ``key=None`` is deterministic).

    ``max_samples``: the most field evaluations a ray may use (capacity ``K = (max_samples -
    1) // 2`` intervals). ``max_rounds``, ``max_splits_per_round``: the bound on refinement
    rounds and on bisections per ray per round (each round evaluates the field at
    ``2 max_splits_per_round`` positions per ray, masked where fewer are needed).

    Guaranteed: every ray with ``flagged == False`` has ``error_estimate <= tol``;
    ``samples_used`` counts its field evaluations exactly. Estimated: the true colour error
    itself, which ``error_estimate`` bounds when every feature is hit by at least one
    evaluated point of the first partition (see the module docstring for what fools it).

    >>> out = render_to_tolerance(exact_field(scene), None, Renderer(..., num_samples=32),
    ...                           origins, directions, 1e-3)            # doctest: +SKIP
    >>> out.color, out.samples_used, out.error_estimate, out.flagged    # doctest: +SKIP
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
    if renderer.num_fine:
        raise ValueError(
            f"render_to_tolerance: renderer.num_fine must be 0 (got {renderer.num_fine}); "
            f"refinement replaces the hierarchical pass"
        )
    if not (isinstance(max_samples, int) and max_samples >= 2 * renderer.num_samples + 1):
        raise ValueError(
            f"max_samples must be an int >= 2 * num_samples + 1 = {2 * renderer.num_samples + 1} "
            f"(the first partition's evaluations), got {max_samples!r}"
        )
    for name, v in (("max_rounds", max_rounds), ("max_splits_per_round", max_splits_per_round)):
        if not (isinstance(v, int) and v >= 1):
            raise ValueError(f"{name} must be an int >= 1, got {v!r}")
    tol_c = np.asarray(tol) if not isinstance(tol, jax.core.Tracer) else None
    if tol_c is not None and (tol_c.shape != () or not np.isfinite(tol_c) or tol_c <= 0):
        raise ValueError(f"tol must be a finite scalar > 0, got {tol!r}")
    shape = origins.shape[:-1]
    o, d = origins.reshape(-1, 3), directions.reshape(-1, 3)
    bg = renderer.background if background is None else background
    bg = jnp.broadcast_to(jnp.asarray(bg, origins.dtype), origins.shape).reshape(-1, 3)
    out = _render_flat(
        field_fn,
        params,
        renderer,
        o,
        d,
        bg,
        jnp.asarray(tol, origins.dtype),
        key,
        max_samples,
        jnp.asarray(max_rounds, jnp.int32),
        max_splits_per_round,
    )
    return AdaptiveOutput(
        out.color.reshape(shape + (3,)),
        out.depth.reshape(shape),
        out.opacity.reshape(shape),
        out.samples_used.reshape(shape),
        out.error_estimate.reshape(shape),
        out.flagged.reshape(shape),
        out.rounds,
    )


def render_image_to_tolerance(
    field_fn: Field,
    params,
    renderer: Renderer,
    camera: Camera,
    c2w,
    tol,
    *,
    max_samples: int = 1025,
    max_rounds: int = 32,
    max_splits_per_round: int = 32,
    chunk: int = 1024,
    key=None,
) -> AdaptiveOutput:
    """One view rendered to ``tol``: every field of :class:`AdaptiveOutput` as a numpy array
    of the image's shape (``color [H, W, 3]``, the rest ``[H, W]``; ``rounds`` is the most
    rounds any chunk ran). Rays go in fixed ``chunk``-sized batches (one compilation; the
    last is padded), so memory is bounded by ``chunk * max_samples``."""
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

    return AdaptiveOutput(
        cat("color", (3,)),
        cat("depth"),
        cat("opacity"),
        cat("samples_used"),
        cat("error_estimate"),
        cat("flagged"),
        np.asarray(max(int(x.rounds) for x in outs)),
    )
