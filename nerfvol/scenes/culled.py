"""Exact ground truth of scenes with many hard primitives: the solver on culled lists.

``solver.solve`` intersects every ray with every primitive: with ``J`` intervals its cost
grows as ``J log^2 J`` (sorting network) plus ``J^2`` (membership), and its program is
unrolled over the intervals, so it compiles slowly beyond a dozen (measured on this machine
under load: 8 primitives 38 s, 12 67 s, 16 190 s; 48 held 12 GB and was stopped). A ray,
though, meets few of a detailed scene's primitives. Here each ray keeps only the primitives
whose bounding box its segment ``[near, far]`` meets (conservative: a dropped primitive has no
chord there, so its interval is empty and adds nothing; each hard family gives its items'
boxes, ``Family.boxes``, and a far-away empty item, ``Family.empty``). Rays are sorted by how
many of each family they keep (rounded up to a power of two) and solved in chunks of
``solver.CHUNK``, each with the slots its rays need (a few compiled shapes; in three of the
bricks scene's 400 px views a ray kept at most 9 boxes, 3 ellipsoids, 1 shell). Each chunk runs
the solver's own interval code (``primitives.hard_intervals_soa``) on per-ray primitive
parameters (a ray axis last; empty slots hold a primitive no ray reaches, of density 0), then
sorts the events along an interval axis (a program not unrolled over the intervals, unlike
``solve``'s). Every segment's density is a plain sum over the intervals that contain it and the
optical depth before it a sum of non-negative terms, as in ``solve``; the results equal
``solve``'s to float64 rounding (``tests/test_scale.py``). Hard primitives only: a scene with
Gaussian blobs goes to ``solve``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol.numerics import depth_factor, exclusive_cumsum
from nerfvol.scenes import primitives as P
from nerfvol.scenes import solver as S

FAR_AWAY = 1e6  # where empty slots' primitives sit: outside every scene's bounds


def box_hits(lo, hi, o, d, near, far) -> np.ndarray:
    """``[R, K]`` bool: does the segment ``[near, far] [R]`` of ray ``o, d [R, 3]`` meet the box
    ``lo, hi [K, 3]`` (grown by 1e-9 of the scene's scale: conservative)?"""
    pad = 1e-9 * max(1.0, float(np.max(np.abs(np.concatenate([lo, hi])))))
    with jax.enable_x64(True):
        f64 = [np.asarray(x, np.float64) for x in (lo, hi, o, d, near, far)]
        return np.asarray(_box_hits(*f64, pad))


@jax.jit
def _box_hits(lo, hi, o, d, near, far, pad):
    inv = 1.0 / jnp.where(d == 0.0, 1e-300, d)
    t0 = (lo[None] - pad - o[:, None]) * inv[:, None]
    t1 = (hi[None] + pad - o[:, None]) * inv[:, None]
    tmin = jnp.maximum(jnp.max(jnp.minimum(t0, t1), axis=-1), near[:, None])
    tmax = jnp.minimum(jnp.min(jnp.maximum(t0, t1), axis=-1), far[:, None])
    return tmin <= tmax


def _hard() -> list[P.Family]:
    """The hard families, in packing order (the solver's interval order)."""
    return [f for f in P.FAMILIES.values() if f.hard]


def _padded(p: P.PackedScene) -> P.PackedScene:
    """``p`` with one more primitive of each hard family, far away, of density 0 (empty slots:
    ``Family.empty``)."""
    groups = dict(p.groups)
    for f in _hard():
        row = f.empty(FAR_AWAY)
        cols = groups[f.name]
        groups[f.name] = f.arrays(
            *(
                np.concatenate([np.asarray(c), np.asarray(r, np.float64)[None]])
                for c, r in zip(cols, row, strict=True)
            )
        )
    return P.PackedScene(groups)


def _first(hits: np.ndarray, slots: int, empty: int) -> np.ndarray:
    """``[R, slots]`` indices of each row's first ``slots`` True columns in column order,
    ``empty`` where a row has fewer."""
    order = np.argsort(~hits, axis=1, kind="stable")[:, :slots]
    have = np.take_along_axis(hits, order, axis=1)
    return np.where(have, order, empty)


def _per_ray(p: P.PackedScene, idx) -> P.PackedScene:
    """Per-ray parameters (ray axis last) of the primitives ``idx`` (one ``[R, slots]`` per
    hard family)."""

    def last(a, i):  # a[i] : [R, S, ...] -> [S, ..., R]
        return np.moveaxis(np.asarray(a)[i], 0, -1)

    groups = dict(p.groups)
    for f, i in zip(_hard(), idx, strict=True):
        groups[f.name] = f.arrays(*(last(c, i) for c in groups[f.name]))
    return P.PackedScene(groups)


@jax.jit
def _solve_rays(p, o, d, near, far, background):
    """``solve``'s many-interval path on per-ray primitives, on arrays with an interval axis
    (not unrolled over the intervals: one small program per slot shape, compiled in 1.5-4 s
    here): 5 ``[R]`` arrays (colour x3, opacity, depth).

    The events are sorted along their axis; a segment's density is the plain sum of the
    intervals that contain it (a masked reduction, no running sum of signed deltas), and the
    optical depth before it a sum of non-negative terms."""
    intervals = P.hard_intervals_soa(p, o, d)
    lo, hi, sig, sigc = [], [], [], []
    for enter, exit_, hit, s, sc in intervals:
        lj, hj = jnp.clip(enter, near, far), jnp.clip(exit_, near, far)
        ok = hit & (hj > lj)
        lo.append(jnp.where(ok, lj, near))
        hi.append(jnp.where(ok, hj, near))
        sig.append(jnp.broadcast_to(s, near.shape))
        sigc.append(jnp.broadcast_to(jnp.asarray(sc).reshape(3, -1), (3, *near.shape)))
    lo, hi, sig, sigc = jnp.stack(lo), jnp.stack(hi), jnp.stack(sig), jnp.stack(sigc)  # [J, ..]
    ev = jnp.sort(jnp.concatenate([lo, hi]), axis=0)  # [2J, R]
    a, b = ev[:-1], ev[1:]  # [S, R]
    inside = (lo[None] <= a[:, None]) & (b[:, None] <= hi[None])  # [S, J, R]
    s_seg = jnp.sum(jnp.where(inside, sig[None], 0.0), axis=1)
    sc_seg = jnp.sum(jnp.where(inside[:, :, None], sigc[None], 0.0), axis=1)  # [S, 3, R]
    D = b - a
    tau = s_seg * D
    T = jnp.exp(-exclusive_cumsum(tau, axis=0))
    alpha = -jnp.expm1(-tau)
    w = T * alpha / jnp.where(s_seg > 0, s_seg, 1.0)  # T alpha c = (T alpha / sigma) sigma c
    cum = jnp.sum(tau, axis=0)
    color = jnp.sum(w[:, None] * sc_seg, axis=0) + jnp.exp(-cum) * background[:, None]
    depth = jnp.sum(T * (a * alpha + D * depth_factor(tau, alpha)), axis=0)
    return (*color, -jnp.expm1(-cum), depth)


def _slot(n: np.ndarray) -> np.ndarray:
    """Slots for ``n`` primitives of a kind (elementwise): 0, or the next power of two."""
    n = np.asarray(n, np.int64)
    return np.where(n > 0, 1 << np.ceil(np.log2(np.maximum(n, 1))).astype(np.int64), 0)


def _chunk_keys(keys: np.ndarray, size: int) -> list[tuple[tuple, np.ndarray]]:
    """Rays grouped for the compiled calls: ``(slots, rows)`` pairs, ``rows`` at most ``size``
    rays, ``slots`` per hard family at least every one of its rays' ``keys [R, F]``. Rays are
    sorted by key first, so that a chunk's rays need about the same slots (few distinct
    shapes, little padding)."""
    order = np.lexsort(keys.T[::-1])
    out = []
    for i in range(0, len(order), size):
        rows = order[i : i + size]
        out.append((tuple(int(k) for k in keys[rows].max(axis=0)), rows))
    return out


def solve_culled(scene, origins, directions, progress=None) -> S.GroundTruth:
    """``solver.solve(scene, origins, directions)`` (the box's segment of each ray) by per-ray
    culling (module docstring): the same ground truth, for scenes of many hard primitives.
    ``progress``: optional callable ``(rays_done)``. A scene with blobs goes to ``solve``."""
    if scene.has_blobs:
        return S.solve(scene, origins, directions)
    with jax.enable_x64(True):
        o = np.asarray(origins, np.float64).reshape(-1, 3)
        d = np.asarray(directions, np.float64).reshape(-1, 3)
        shape = np.shape(origins)[:-1]
        n = o.shape[0]
        d = S._validate(o, d, np.zeros(n), np.zeros(n))
        near, far, _ = (np.asarray(x) for x in scene.ray_bounds(o, d))
        p = scene.packed
        pp = _padded(p)
        hard = _hard()
        empty = [len(p.groups[f.name].sigma) for f in hard]  # the padded slot's index
        hits = [np.zeros((n, k), bool) for k in empty]
        for i in range(0, n, S.CHUNK):  # bounded memory: [CHUNK, K, 3] temporaries
            sl = slice(i, i + S.CHUNK)
            for h, f in zip(hits, hard, strict=True):
                if h.shape[1]:
                    lo, hi = f.boxes(p.groups[f.name])
                    h[sl] = box_hits(lo, hi, o[sl], d[sl], near[sl], far[sl])
        keys = np.stack([_slot(h.sum(axis=1)) for h in hits], axis=-1)
        out = np.zeros((n, 5))
        items = _chunk_keys(keys, S.CHUNK)
        bg = jnp.asarray(scene.background, jnp.float64)

        def work(item):
            slots, rows = item
            m = len(rows)
            rows_p = (
                np.concatenate([rows, np.repeat(rows[:1], S.CHUNK - m)]) if m < S.CHUNK else rows
            )
            if sum(slots) == 0:
                out[rows] = [*scene.background, 0.0, 0.0]
            else:
                idx = [_first(h[rows_p], k, e) for h, k, e in zip(hits, slots, empty, strict=True)]
                # Per-ray sigma [R] times colour [3, R] inside hard_intervals_soa: a rank
                # promotion by design here (tests raise on implicit ones elsewhere).
                with jax.enable_x64(True), jax.numpy_rank_promotion("allow"):
                    pr = P.cast(_per_ray(pp, idx), jnp.float64)
                    res = _solve_rays(
                        pr, list(o[rows_p].T), list(d[rows_p].T), near[rows_p], far[rows_p], bg
                    )
                    out[rows] = np.stack([np.asarray(r)[:m] for r in res], axis=-1)
            if progress is not None:
                progress(m)

        S._run_parallel(work, items)
        color, opacity, depth = out[:, :3], out[:, 3], out[:, 4]
        ok = opacity > 0
        depth_n = np.where(ok, depth / np.where(ok, opacity, 1.0), 0.0)
        return S.GroundTruth(
            color.reshape(*shape, 3),
            opacity.reshape(shape),
            depth.reshape(shape),
            depth_n.reshape(shape),
            np.zeros(shape),
        )
