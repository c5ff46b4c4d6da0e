"""Exact ground truth of scenes with many hard primitives: the solver on culled lists.

``solver.solve`` intersects every ray with every primitive: with ``J`` intervals its cost
grows as ``J log^2 J`` (sorting network) plus ``J^2`` (membership), and its program is
unrolled over the intervals, so it compiles slowly beyond a dozen (measured on this machine
under load: 8 primitives 38 s, 12 67 s, 16 190 s; 48 held 12 GB and was stopped). A ray,
though, meets few of a detailed scene's primitives. Here each ray keeps only the primitives
whose bounding box its segment ``[near, far]`` meets (conservative: a dropped primitive has no
chord there, so its interval is empty and adds nothing; each hard family gives its items'
boxes, ``Family.boxes``, and a far-away empty item, ``Family.empty``); rays are grouped by how
many of each family they keep (rounded up to ``SLOTS``: few compiled shapes, one per group
shape), and each
group runs the solver's own interval, sorting-network and closed-form code
(``primitives.hard_intervals_soa``, ``solver._sort_columns``, ``solver._closed_form``) on
per-ray primitive parameters (a ray axis last; empty slots hold a primitive no ray reaches,
of density 0). Every segment's density is a plain sum over the intervals that contain it,
as in ``solve``'s many-interval path; the results equal ``solve``'s to float64 rounding
(``tests/test_scale.py``). Hard primitives only: a scene with Gaussian blobs goes to ``solve``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol.scenes import primitives as P
from nerfvol.scenes import solver as S

SLOTS = (1, 2, 4, 6, 8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256)
FAR_AWAY = 1e6  # where empty slots' primitives sit: outside every scene's bounds


def _slots(n: int) -> int:
    return next((s for s in SLOTS if s >= n), n)


def box_hits(lo, hi, o, d, near, far) -> np.ndarray:
    """``[R, K]`` bool: does the segment ``[near, far] [R]`` of ray ``o, d [R, 3]`` meet the box
    ``lo, hi [K, 3]`` (grown by 1e-9 of the scene's scale: conservative)?"""
    pad = 1e-9 * max(1.0, float(np.max(np.abs(np.concatenate([lo, hi])))))
    inv = 1.0 / np.where(d == 0.0, 1e-300, d)
    t0 = (lo[None] - pad - o[:, None]) * inv[:, None]
    t1 = (hi[None] + pad - o[:, None]) * inv[:, None]
    tmin = np.maximum(np.max(np.minimum(t0, t1), axis=-1), near[:, None])
    tmax = np.minimum(np.min(np.maximum(t0, t1), axis=-1), far[:, None])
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
    """``solve``'s many-interval path on per-ray primitives: 5 ``[R]`` arrays (colour x3,
    opacity, depth)."""
    intervals = P.hard_intervals_soa(p, o, d)
    zero = jnp.zeros_like(near)
    lo, hi = [], []
    for enter, exit_, hit, _, _ in intervals:
        lj, hj = jnp.clip(enter, near, far), jnp.clip(exit_, near, far)
        ok = hit & (hj > lj)
        lo.append(jnp.where(ok, lj, near))
        hi.append(jnp.where(ok, hj, near))
    ev = S._sort_columns(lo + hi)
    a, b = ev[:-1], ev[1:]
    s_seg, sc_seg = [], []
    for ai, bi in zip(a, b, strict=True):
        s, sc = zero, [zero] * 3
        for j, (_, _, _, sig, sigc) in enumerate(intervals):
            m = jnp.where((lo[j] <= ai) & (bi <= hi[j]), 1.0, 0.0)
            s = s + m * sig
            sc = [sc[c] + m * sigc[c] for c in range(3)]
        s_seg.append(s)
        sc_seg.append(sc)
    color, opacity, depth = S._fenced(
        S._closed_form, near[0] == near[0], a, b, s_seg, sc_seg, background
    )
    return (*color, opacity, depth)


def _slot(n: int) -> int:
    """Slots for ``n`` primitives of a kind: 0, or the next power of two."""
    return 0 if n == 0 else 1 << (int(n) - 1).bit_length()


def _merge_keys(keys: np.ndarray, min_rays: int, weights=None) -> np.ndarray:
    """Map each ray's slot key ``[R, F]`` (slots per hard family) to a group key: a key shared
    by fewer than ``min_rays`` rays moves to the smallest (by intervals: ``weights``, each
    family's ``intervals_per_item``) frequent key that holds it, else to the largest slots of
    all, so that few programs are compiled."""
    if weights is None:
        weights = [f.intervals_per_item for f in _hard()]
    uniq, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    cost = uniq @ np.asarray(weights)
    top = np.max(uniq, axis=0)  # holds every key: where the rest go
    big = np.flatnonzero(counts >= min_rays)
    groups = np.array(uniq)
    for i in np.flatnonzero(counts < min_rays):
        fits = [j for j in big if np.all(uniq[j] >= uniq[i])]
        groups[i] = uniq[min(fits, key=lambda j: cost[j])] if fits else top
    return groups[inverse.reshape(-1)]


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
        keys = np.stack([np.vectorize(_slot)(h.sum(axis=1)) for h in hits], axis=-1)
        keys = _merge_keys(keys, S.CHUNK)
        out = np.zeros((n, 5))
        items = []
        for key in np.unique(keys, axis=0):
            rows = np.flatnonzero(np.all(keys == key, axis=1))
            items += [(tuple(key), rows[j : j + S.CHUNK]) for j in range(0, len(rows), S.CHUNK)]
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
