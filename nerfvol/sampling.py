"""Samplers along rays: stratified (uniform in depth or disparity) and hierarchical (inverse CDF).

Notation (shared with ``nerfvol.composite``):

- ``t``: fencepost distances ``[..., n + 1]``, sorted, in world units; interval i is
  ``[t_i, t_{i+1}]`` with length ``delta_i = t_{i+1} - t_i >= 0``.
- ``s``: sample positions ``[..., n]`` where the field is evaluated, ``t_i <= s_i <= t_{i+1}``.
- ``near, far``: per-ray bounds ``[...]``.
- Random keys are explicit first arguments; ``key=None`` means deterministic.

Where the field is evaluated inside an interval is a *placement* choice, independent of how the
intervals are composited:

- ``"midpoint"``: ``s_i = (t_i + t_{i+1}) / 2`` (the default without a key),
- ``"left"``: ``s_i = t_i`` (classic NeRF evaluates at jittered fenceposts, i.e. left ends),
- ``"jitter"``: ``s_i ~ U[t_i, t_{i+1}]``, independently per interval (needs a key).

Fenceposts are computed as ``near + (far - near) * u`` with ``u`` increasing in [0, 1]: every
rounding step of that expression is monotone, so ``delta >= 0`` holds in float32 even when
``near`` is 1e4 and the intervals are below the float spacing there.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol.numerics import is_concrete

Array = jax.Array

PLACEMENTS = ("midpoint", "left", "jitter")
SPACINGS = ("depth", "disparity")


def _resolve_placement(key, placement: str | None) -> str:
    if placement is None:
        return "midpoint" if key is None else "jitter"
    if placement not in PLACEMENTS:
        raise ValueError(f"unknown placement {placement!r}; allowed: {', '.join(PLACEMENTS)}")
    if placement == "jitter" and key is None:
        raise ValueError("placement='jitter' needs a PRNG key (got key=None)")
    return placement


def place_samples(key, t: Array, placement: str | None = None) -> Array:
    """Sample positions ``s [..., n]`` inside the intervals of fenceposts ``t [..., n + 1]``.

    ``placement`` is one of ``"midpoint"``, ``"left"``, ``"jitter"``; ``None`` picks
    ``"jitter"`` when a key is given and ``"midpoint"`` otherwise.

    >>> place_samples(None, jnp.array([0.0, 1.0, 3.0]))
    Array([0.5, 2. ], dtype=float32)
    """
    t = jnp.asarray(t)
    if t.ndim < 1 or t.shape[-1] < 2:
        raise ValueError(f"t must have shape [..., n + 1] with n >= 1, got {t.shape}")
    placement = _resolve_placement(key, placement)
    lo, hi = t[..., :-1], t[..., 1:]
    if placement == "left":
        return lo
    if placement == "midpoint":
        return lo + 0.5 * (hi - lo)
    u = jax.random.uniform(key, lo.shape, dtype=t.dtype)
    return jnp.clip(lo + (hi - lo) * u, lo, hi)


DISPARITY_NEAR_FRACTION = 1e-3
"""Under ``jit``, disparity spacing uses ``max(near, DISPARITY_NEAR_FRACTION * far)`` as the
near end of its fencepost grid (see ``stratified``)."""


def stratified(
    key,
    near: Array,
    far: Array,
    n: int,
    *,
    spacing: str = "depth",
    placement: str | None = None,
) -> tuple[Array, Array]:
    """``n`` equal intervals between per-ray ``near`` and ``far`` (both ``[...]``).

    Returns ``(t [..., n + 1], s [..., n])``. With ``spacing="disparity"`` the fenceposts are
    uniform in ``1 / t``, which spends samples near the camera. No gradient flows through the
    returned positions.

    Disparity spacing needs ``0 < near <= far``: called with concrete arrays, ``near <= 0`` (what
    ``intersect_box`` returns for a camera inside the box) or ``far <= 0`` is a ``ValueError``.
    Under ``jit`` the values are unknown, so the meaning is defined instead, never NaN: the
    disparity grid runs from ``near' = max(near, DISPARITY_NEAR_FRACTION * far)`` (1e-3 of far)
    to ``far``, and the first fencepost stays pinned at ``near`` (so ``[near, far]`` is still
    covered; for ``near = 0`` the first interval is ``[0, near']``). A ray whose ``far`` is not
    positive (or not finite) gets depth spacing.

    >>> t, s = stratified(None, jnp.array(2.0), jnp.array(6.0), 2)
    >>> t, s
    (Array([2., 4., 6.], dtype=float32), Array([3., 5.], dtype=float32))
    """
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    if spacing not in SPACINGS:
        raise ValueError(f"unknown spacing {spacing!r}; allowed: {', '.join(SPACINGS)}")
    if spacing == "disparity" and is_concrete(near) and is_concrete(far):
        bad_near = ~(np.asarray(near) > 0)
        bad_far = ~(np.asarray(far) > 0)
        if np.any(bad_near) or np.any(bad_far):
            which, bad = ("near", bad_near) if np.any(bad_near) else ("far", bad_far)
            vals = np.broadcast_to(np.asarray(near if which == "near" else far), bad.shape)
            first = float(vals[bad].reshape(-1)[0])
            raise ValueError(
                f"stratified(spacing='disparity') needs near > 0 and far > 0 (fenceposts are "
                f"uniform in 1/t); got {which} = {first!r}. Use spacing='depth' for rays "
                "that start at 0 (e.g. a camera inside the box), or a positive near"
            )
    return _stratified(key, near, far, n, spacing=spacing, placement=placement)


@functools.partial(jax.jit, static_argnames=("n", "spacing", "placement"))
def _stratified(key, near, far, n, *, spacing, placement):
    near = jax.lax.stop_gradient(jnp.asarray(near))
    far = jax.lax.stop_gradient(jnp.asarray(far, dtype=near.dtype))
    if near.shape != far.shape:
        raise ValueError(f"near and far must have the same shape, got {near.shape} and {far.shape}")
    if not jnp.issubdtype(near.dtype, jnp.floating):
        near, far = near.astype(jnp.float32), far.astype(jnp.float32)
    u = jnp.broadcast_to(jnp.linspace(0.0, 1.0, n + 1, dtype=near.dtype), near.shape + (n + 1,))
    t = near[..., None] + (far - near)[..., None] * u
    if spacing == "disparity":
        ok = (far > 0) & jnp.isfinite(far)
        # Guard the arguments, not only the result: 1 / 0 must not be evaluated on any path.
        far_d = jnp.where(ok, far, 1.0)
        near_d = jnp.where(ok, jnp.maximum(near, DISPARITY_NEAR_FRACTION * far_d), 0.5)
        inv_near, inv_far = 1.0 / near_d, 1.0 / far_d
        t_d = 1.0 / (inv_near[..., None] + (inv_far - inv_near)[..., None] * u)
        t = jnp.where(ok[..., None], t_d, t)
        t = jax.lax.cummax(t, axis=t.ndim - 1)  # rounding can break monotonicity of 1/x
    # Pin the ends exactly so that consecutive passes share bounds.
    t = t.at[..., 0].set(near).at[..., -1].set(far)
    s = place_samples(key, t, placement)
    return t, s


def _bin_probabilities(t: Array, weights: Array) -> Array:
    """Unnormalised bin probabilities with the degenerate cases made explicit.

    - Bins of zero width get probability 0 (a sample there would add nothing).
    - Negative and NaN weights count as 0.
    - ``+inf`` weights: if any bin of positive width on a ray has weight ``+inf``, those bins
      share the whole mass equally and every finite bin gets 0 (the limit of one weight
      growing without bound; equal shares because inf / inf has no better answer).
    - Finite weights are divided by their maximum first (twice by its square root, see
      below), so that a sum of huge weights (e.g. 3 x 3e38 in float32) cannot overflow.
    - If no weight is left, fall back to a PDF uniform in length; if the ray has zero
      length, uniform over bins.
    """
    delta = t[..., 1:] - t[..., :-1]
    wide = delta > 0
    is_inf = wide & jnp.isposinf(weights)
    w = jnp.where(wide & jnp.isfinite(weights), jnp.maximum(weights, 0.0), 0.0)
    # w / max(w) in two halves: XLA may compute a division as a multiply by the reciprocal,
    # and 1 / max(w) is subnormal (flushed to 0 on the CPU) once max(w) > 1 / finfo.tiny;
    # 1 / sqrt(max(w)) never is, and (w / r) / r <= 1 cannot overflow.
    w_max = jnp.max(w, axis=-1, keepdims=True)
    r = jnp.sqrt(jnp.where(w_max > 0, w_max, 1.0))
    w = (w / r) / r
    w = jnp.where(jnp.any(is_inf, axis=-1, keepdims=True), is_inf.astype(w.dtype), w)
    total_w = jnp.sum(w, axis=-1, keepdims=True)
    uniform_len = jnp.maximum(delta, 0.0)
    total_len = jnp.sum(uniform_len, axis=-1, keepdims=True)
    p = jnp.where(total_w > 0, w, uniform_len)
    return jnp.where((total_w > 0) | (total_len > 0), p, jnp.ones_like(p))


def weights_to_cdf(t: Array, weights: Array) -> Array:
    """CDF at the fenceposts ``[..., n + 1]`` of the piecewise-constant PDF given by ``weights``.

    Starts at exactly 0 and ends at exactly 1; bins after the last positive one sit at exactly 1.
    """
    p = _bin_probabilities(t, weights)
    c = jnp.cumsum(p, axis=-1)
    total = c[..., -1:]
    # Every prefix from the last positive bin on equals the total bitwise, so this comparison
    # is exact; ``c / total`` alone is not (XLA may divide as a multiply by the reciprocal and
    # end at 1 - ulp, which would let u land in an empty bin and invert to 0/0).
    c = jnp.where(c >= jnp.broadcast_to(total, c.shape), 1.0, jnp.minimum(c / total, 1.0))
    return jnp.concatenate([jnp.zeros_like(c[..., :1]), c], axis=-1)


def invert_cdf(u: Array, t: Array, cdf: Array) -> Array:
    """Positions ``[..., m]`` whose CDF value is ``u [..., m]`` (inverse transform sampling).

    A bin of zero probability is never selected: ``u`` always lands in a bin with
    ``cdf[i] <= u < cdf[i + 1]``.
    """
    eps = jnp.finfo(u.dtype).epsneg
    u = jnp.clip(u, 0.0, 1.0 - eps)
    n = t.shape[-1] - 1
    # Number of interior CDF values <= u: the bin index, in [0, n - 1].
    idx = jnp.sum(cdf[..., None, 1:n] <= u[..., :, None], axis=-1)
    lo = jnp.take_along_axis(cdf, idx, axis=-1)
    hi = jnp.take_along_axis(cdf, idx + 1, axis=-1)
    t_lo = jnp.take_along_axis(t, idx, axis=-1)
    t_hi = jnp.take_along_axis(t, idx + 1, axis=-1)
    frac = jnp.clip((u - lo) / (hi - lo), 0.0, 1.0)  # hi > u >= lo, so hi - lo > 0
    x = t_lo + (t_hi - t_lo) * frac
    return jnp.clip(x, t_lo, t_hi)


@functools.partial(jax.jit, static_argnames=("n", "merge", "placement"))
def hierarchical(
    key,
    t: Array,
    weights: Array,
    n: int,
    *,
    merge: bool = False,
    placement: str | None = None,
) -> tuple[Array, Array]:
    """Fine intervals drawn from the piecewise-constant PDF of coarse ``weights [..., n_c]``.

    ``t [..., n_c + 1]`` are the coarse fenceposts. The ``n + 1`` fine fenceposts are the inverse
    CDF of ``u`` evenly spaced over [0, 1] (``key=None``) or of ``u`` jittered within ``n + 1``
    strata (with a key), so their density follows the PDF. With ``merge=True`` the coarse and
    fine fenceposts are merged and sorted into ``t [..., n_c + n + 2]``.

    Returns ``(t_fine, s_fine)``; ``s`` is placed inside the returned intervals by
    ``placement`` (see ``place_samples``). Degenerate PDFs are handled explicitly: all-zero
    weights give intervals uniform in length; zero-width bins are never chosen; ``+inf`` weights
    share the mass equally (see ``_bin_probabilities``). No gradient
    flows through the returned positions (nor into ``weights``).
    """
    t = jax.lax.stop_gradient(jnp.asarray(t))
    weights = jax.lax.stop_gradient(jnp.asarray(weights, dtype=t.dtype))
    if t.ndim < 1 or weights.shape != t.shape[:-1] + (t.shape[-1] - 1,):
        raise ValueError(
            f"hierarchical: weights must have shape [..., n_c] = {t.shape[:-1] + (t.shape[-1] - 1,)}"
            f" for t of shape {t.shape}, got {weights.shape}"
        )
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    if key is None:
        u = jnp.linspace(0.0, 1.0, n + 1, dtype=t.dtype)
        u = jnp.broadcast_to(u, t.shape[:-1] + (n + 1,))
        key_u = key_s = None
    else:
        key_u, key_s = jax.random.split(key)
        jit = jax.random.uniform(key_u, t.shape[:-1] + (n + 1,), dtype=t.dtype)
        u = (jnp.broadcast_to(jnp.arange(n + 1, dtype=t.dtype), jit.shape) + jit) / (n + 1)
    cdf = weights_to_cdf(t, weights)
    t_fine = invert_cdf(u, t, cdf)
    t_fine = jax.lax.cummax(t_fine, axis=t_fine.ndim - 1)
    if merge:
        t_fine = jnp.sort(jnp.concatenate([t, t_fine], axis=-1), axis=-1)
    s = place_samples(key_s, t_fine, placement)
    return t_fine, s


def jitter_fenceposts(key, t: Array) -> Array:
    """Stratified fenceposts: each interior fencepost of ``t [..., n + 1]`` uniform in its stratum.

    The stratum of fencepost ``i`` (``0 < i < n``) runs between the midpoints of its two
    intervals, ``[(t_{i-1} + t_i) / 2, (t_i + t_{i+1}) / 2]``; the ends ``t_0, t_n`` (near and
    far) are kept exactly. Neighbouring strata share one computed boundary, so the result is
    sorted, and for evenly spaced ``t`` each fencepost's mean over keys is its grid position
    (PL-NeRF's jitter for the linear rule, which evaluates the field at the fenceposts).
    No gradient flows through the result.

    >>> jitter_fenceposts(jax.random.key(0), jnp.array([0.0, 1.0, 2.0])).shape
    (3,)
    """
    t = jax.lax.stop_gradient(jnp.asarray(t))
    if t.ndim < 1 or t.shape[-1] < 2:
        raise ValueError(f"t must have shape [..., n + 1] with n >= 1, got {t.shape}")
    if t.shape[-1] == 2:
        return t
    mid = t[..., :-1] + 0.5 * (t[..., 1:] - t[..., :-1])  # [..., n] stratum boundaries
    lo, hi = mid[..., :-1], mid[..., 1:]
    u = jax.random.uniform(key, lo.shape, dtype=t.dtype)
    inner = jnp.clip(lo + (hi - lo) * u, lo, hi)
    return jnp.concatenate([t[..., :1], inner, t[..., -1:]], axis=-1)


# ----------------------------------------------------------------------------- empty-space skipping


def thin_occupied(key, mask: Array, k: Array) -> tuple[Array, Array, Array]:
    """Choose at most ``k`` representatives among the True candidates of each row of
    ``mask [r, m]`` (``k [r]`` ints >= 1, or a scalar), evenly spread along the row.

    A row with ``c <= k`` True entries keeps them all. A row with more keeps the ranks
    ``floor((j + u) c / k)``, ``j < k`` (systematic sampling: ``u`` uniform per row with a
    key, 1/2 without), and every True candidate is assigned to the nearest representative
    by rank (ties: the earlier): each representative stands for a run of about ``c / k``
    consecutive occupied candidates, so the occupied part of the ray is covered by ``k``
    samples instead of being cut off.

    Returns ``(slot [r, m], rep [r, m], kept [r])``: ``slot`` in ``[0, k)`` is the
    representative each candidate uses (meaningful where ``mask``), ``rep`` marks the
    representatives themselves (a subset of ``mask``), ``kept = min(c, k)`` of them.

    >>> slot, rep, kept = thin_occupied(None, jnp.ones((1, 8), bool), 2)
    >>> slot, rep, kept
    (Array([[0, 0, 0, 0, 0, 1, 1, 1]], dtype=int32), Array([[False, False,  True, False, False, False,  True, False]], dtype=bool), Array([2], dtype=int32))
    """
    mask = jnp.asarray(mask, bool)
    if mask.ndim != 2:
        raise ValueError(f"thin_occupied: mask must be [r, m], got {mask.shape}")
    r, m = mask.shape
    k = jnp.broadcast_to(jnp.asarray(k, jnp.int32), (r,))
    count = jnp.sum(mask, axis=-1, dtype=jnp.int32)
    rank = jnp.cumsum(mask, axis=-1, dtype=jnp.int32) - 1  # rank of each True candidate
    if key is None:
        u = jnp.full((r, 1), 0.5, jnp.float32)
    else:
        u = jax.random.uniform(key, (r, 1), jnp.float32)
    j = jnp.broadcast_to(jnp.arange(m, dtype=jnp.int32)[None, :], (r, m))
    kk = jnp.maximum(k, 1)[:, None]
    stride = jnp.maximum(count[:, None], kk).astype(jnp.float32) / kk.astype(jnp.float32)
    rep_rank = jnp.floor((j.astype(jnp.float32) + u) * stride).astype(jnp.int32)
    rep_rank = jnp.where(stride > 1.0, rep_rank, j)  # c <= k: every rank (exact integers)
    use = (j < kk) & (rep_rank < count[:, None])
    # A scatter per ray (vmap: the ray axis a batch axis of the scatter, which XLA's SPMD
    # partitioner splits across devices; with explicit row indices it gathers every device's
    # rays and scatters them all on each).
    is_rep_rank = jax.vmap(lambda i: jnp.zeros((m,), bool).at[i].set(True, mode="drop"))(
        jnp.where(use, rep_rank, m)
    )
    kept = jnp.minimum(count, k)
    q = jnp.clip(rank, 0, m - 1)
    prev = jnp.take_along_axis(
        jnp.maximum(jnp.cumsum(is_rep_rank, axis=-1, dtype=jnp.int32) - 1, 0), q, axis=-1
    )
    nxt = jnp.minimum(prev + 1, jnp.maximum(kept[:, None] - 1, 0))
    r_prev = jnp.take_along_axis(rep_rank, prev, axis=-1)
    r_next = jnp.take_along_axis(rep_rank, nxt, axis=-1)
    # The nearest representative (ties: the one before); ranks before the first use the first.
    slot = jnp.where((q > r_prev) & (r_next - q < q - r_prev), nxt, prev)
    rep = mask & jnp.take_along_axis(is_rep_rank, q, axis=-1)
    return slot, rep, kept
