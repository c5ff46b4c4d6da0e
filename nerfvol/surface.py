"""The true surfaces of an analytic scene, and how far a mesh is from them (float64 numpy).

A scene of hard primitives (spheres, boxes, ellipsoids, shells) has density > 0 exactly on the
union ``U`` of their open sets; its surface is the boundary ``dU``: the parts of every
primitive's boundary that lie inside no other primitive. That is the surface a density level
below the smallest primitive density sees, for every level (the density is a step function).

- ``primitive_closest(prim, x)``: closest point on one primitive's boundary, which each hard
  kind computes itself (``prim.closest``: closed forms for the sphere, the box and the shell;
  for the ellipsoid the one-dimensional root of ``sum_i (r_i y_i / (t + r_i^2))^2 = 1`` in
  local coordinates, found by bisection to float64 precision: Eberly, "Distance from a point
  to an ellipse, an ellipsoid, or a hyperellipsoid");
- ``surface_distance(scene, x)``: distance from points ``x [N, 3]`` to ``dU``;
- ``sample_surface(scene, n, rng)``: points distributed uniformly by area on ``dU``;
- ``mesh_distance(mesh_vertices, faces, x)``: exact distance from points to a triangle mesh
  (candidate triangles around the nearest vertices, point-to-triangle closed form);
- ``mesh_accuracy(scene, vertices, faces)``: both directions, mean and 95th percentile.
"""

from __future__ import annotations

import numpy as np


def hard_primitives(scene) -> list:
    """The scene's primitives of positive density; a ``ValueError`` if any is soft (no
    surface) or none is left."""
    prims = [p for p in scene.primitives if p.sigma > 0]
    soft = [type(p).__name__ for p in prims if not p.hard]
    if soft:
        raise ValueError(
            f"scene {scene.name!r} has primitives without a hard surface ({', '.join(soft)}); "
            "surface distances need hard primitives (spheres, boxes, ellipsoids, shells)"
        )
    if not prims:
        raise ValueError(f"scene {scene.name!r} has no primitive with density > 0")
    return prims


# ----------------------------------------------------------------------------- one primitive
#
# Each hard kind carries its own surface (``nerfvol.scenes.primitives``: ``inside``,
# ``closest``, ``area``, ``sample``); these are the same calls as functions.


def inside(prim, x: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Whether points ``x [N, 3]`` are inside ``prim`` by more than ``margin`` (approximately,
    for the ellipsoid: in its normalised coordinates) ``[N]``."""
    return prim.inside(np.asarray(x, np.float64), margin)


def primitive_closest(prim, x: np.ndarray) -> np.ndarray:
    """Closest points ``[N, 3]`` on the boundary of ``prim`` to ``x [N, 3]``."""
    return prim.closest(np.asarray(x, np.float64))


def area(prim) -> float:
    """Surface area (the ellipsoid's by Thomsen's formula, within ~1 %; used only to split
    samples between primitives)."""
    return prim.area()


def sample_primitive(prim, n: int, rng) -> np.ndarray:
    """``n`` points uniform by area on the boundary of ``prim``."""
    return prim.sample(n, rng)


# ----------------------------------------------------------------------------- the scene


def _in_others(prims, x, skip: int, margin: float) -> np.ndarray:
    hit = np.zeros(len(x), bool)
    for j, q in enumerate(prims):
        if j != skip:
            hit |= inside(q, x, margin)
    return hit


def sample_surface(scene, n: int, rng) -> np.ndarray:
    """About ``n`` points uniform by area on the scene's surface ``dU`` ``[M, 3]`` (each
    primitive gets ``n * its area / total``; the parts inside other primitives are dropped)."""
    prims = hard_primitives(scene)
    areas = np.array([area(p) for p in prims])
    pts = []
    for i, p in enumerate(prims):
        k = max(int(round(n * areas[i] / areas.sum())), 1)
        x = sample_primitive(p, k, rng)
        pts.append(x[~_in_others(prims, x, i, 0.0)])
    return np.concatenate(pts)


def surface_distance(scene, x: np.ndarray, dense: np.ndarray | None = None) -> np.ndarray:
    """Distance ``[N]`` from points ``x [N, 3]`` to the scene's surface ``dU``.

    For each primitive the closest point of its boundary counts if it lies inside no other
    primitive; near a crease where two primitives meet that may hold for none of them, and the
    distance to ``dense`` (a dense ``sample_surface``, 400 k points by default) is used there."""
    from scipy.spatial import cKDTree

    prims = hard_primitives(scene)
    x = np.asarray(x, np.float64)
    best = np.full(len(x), np.inf)
    for i, p in enumerate(prims):
        q = primitive_closest(p, x)
        ok = ~_in_others(prims, q, i, 1e-9)
        d = np.linalg.norm(q - x, axis=-1)
        best = np.where(ok, np.minimum(best, d), best)
    if dense is None:
        dense = sample_surface(scene, 400_000, np.random.default_rng(0))
    d_dense, _ = cKDTree(dense).query(x)
    return np.minimum(best, d_dense)


def point_triangle_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Distance ``[...]`` from points ``p [..., 3]`` to triangles ``a, b, c [..., 3]``: to the
    plane where the projection falls inside, else to the nearest of the three edges."""
    ab, ac = b - a, c - a
    n = np.cross(ab, ac)
    nn = np.sum(n * n, axis=-1)
    ok = nn > 0
    nn_safe = np.where(ok, nn, 1.0)
    ap = p - a
    # barycentric coordinates of the projection (Cramer's rule on the triangle's plane)
    v = np.sum(np.cross(ap, ac) * n, axis=-1) / nn_safe
    w = np.sum(np.cross(ab, ap) * n, axis=-1) / nn_safe
    inside_t = ok & (v >= 0) & (w >= 0) & (v + w <= 1)
    plane = np.abs(np.sum(ap * n, axis=-1)) / np.sqrt(nn_safe)

    def seg(p, s0, s1):
        e = s1 - s0
        ee = np.sum(e * e, axis=-1)
        t = np.clip(np.sum((p - s0) * e, axis=-1) / np.where(ee > 0, ee, 1.0), 0.0, 1.0)
        return np.linalg.norm(p - (s0 + t[..., None] * e), axis=-1)

    edges = np.minimum(np.minimum(seg(p, a, b), seg(p, b, c)), seg(p, c, a))
    return np.where(inside_t, plane, edges)


def mesh_distance(vertices, faces, x, k: int = 8, chunk: int = 4096) -> np.ndarray:
    """Distance ``[N]`` from points ``x [N, 3]`` to the triangle mesh: the minimum over the
    triangles incident to the ``k`` nearest vertices (exact for meshes whose triangles are no
    larger than the spacing of the vertices, as marching cubes' are)."""
    from scipy.spatial import cKDTree

    vertices, faces, x = np.asarray(vertices, np.float64), np.asarray(faces), np.asarray(x)
    nv = len(vertices)
    inc_v = faces.reshape(-1)
    inc_f = np.repeat(np.arange(len(faces)), 3)
    order = np.argsort(inc_v, kind="stable")
    inc_v, inc_f = inc_v[order], inc_f[order]
    deg = np.bincount(inc_v, minlength=nv)
    start = np.concatenate([[0], np.cumsum(deg)[:-1]])
    dmax = int(deg.max())
    table = np.full((nv, dmax), -1, np.int64)  # incident faces per vertex, -1 padded
    slot = np.arange(len(inc_v)) - start[inc_v]
    table[inc_v, slot] = inc_f
    tree = cKDTree(vertices)
    k = min(k, nv)
    out = np.empty(len(x))
    for i in range(0, len(x), chunk):
        p = x[i : i + chunk]
        _, nb = tree.query(p, k=k)
        nb = nb.reshape(len(p), k)
        cand = table[nb].reshape(len(p), -1)  # [M, k * dmax]
        valid = cand >= 0
        f = faces[np.where(valid, cand, 0)]
        a, b, c = (vertices[f[..., j]] for j in range(3))
        d = point_triangle_distance(p[:, None, :], a, b, c)
        out[i : i + chunk] = np.min(np.where(valid, d, np.inf), axis=-1)
    return out


def _stats(d: np.ndarray) -> dict:
    return {"mean": float(np.mean(d)), "p95": float(np.percentile(d, 95)), "max": float(d.max())}


def seen_points(scene, points, camera, poses, min_transmittance: float = 0.5) -> np.ndarray:
    """Whether each point ``points [N, 3]`` (on the scene's surface) is seen by one of the
    cameras ``camera`` at ``poses [C, 4, 4]`` ``[N]``: it projects inside that camera's image,
    in front of it, and at least ``min_transmittance`` of its light reaches the camera (the
    scene's exact transmittance from the camera centre to the point, stopped 1e-9 of the way
    short, so that the point's own primitive does not count). The surface a set of training
    views saw: what their data can place (DTU's evaluation masks out unobserved parts the
    same way, with an observation mask)."""
    import jax

    from nerfvol.rays import in_image
    from nerfvol.scenes import solve

    x = np.asarray(points, np.float64)
    poses = np.asarray(poses, np.float64)
    seen = np.zeros(len(x), bool)
    if len(x) == 0:
        return seen
    for pose in poses:
        centre = pose[:3, 3]
        with jax.enable_x64(True):
            frame = np.asarray(in_image(camera, pose, x))
        todo = frame & ~seen
        if not todo.any():
            continue
        v = x[todo] - centre
        length = np.linalg.norm(v, axis=-1)
        o = np.broadcast_to(centre, v.shape).copy()
        gt = solve(scene, o, v / length[:, None], np.zeros(len(v)), length * (1 - 1e-9))
        seen[np.flatnonzero(todo)] = 1.0 - np.asarray(gt.opacity) >= min_transmittance
    return seen


def mesh_accuracy(
    scene, vertices, faces, num_samples: int = 100_000, seed: int = 0, views=None
) -> dict:
    """Mesh against the scene's true surface: ``vertex_to_surface`` (every mesh vertex to
    ``dU``) and ``surface_to_mesh`` (``num_samples`` area-uniform points of ``dU`` to the mesh),
    each with ``mean``, ``p95`` and ``max`` in world units. ``views``: ``(camera, poses)``, a
    model's training views; adds the same two over the surface they saw (``seen_points``):
    ``seen_vertex_to_surface`` over the vertices whose nearest surface sample was seen,
    ``seen_surface_to_mesh`` over the seen samples, and ``seen_share``, the share of the
    surface's area that was seen."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    dense = sample_surface(scene, 400_000, rng)
    truth = sample_surface(scene, num_samples, rng)
    to_surface = surface_distance(scene, vertices, dense)
    to_mesh = mesh_distance(vertices, faces, truth)
    out = {
        "vertex_to_surface": _stats(to_surface),
        "surface_to_mesh": _stats(to_mesh),
        "num_vertices": int(len(vertices)),
        "num_faces": int(len(faces)),
        "num_surface_samples": int(len(truth)),
    }
    if views is not None:
        seen = seen_points(scene, truth, *views)
        _, nearest = cKDTree(truth).query(np.asarray(vertices, np.float64))
        near_seen = seen[nearest]
        if near_seen.any():
            out["seen_vertex_to_surface"] = _stats(to_surface[near_seen])
        if seen.any():
            out["seen_surface_to_mesh"] = _stats(to_mesh[seen])
        out["seen_share"] = float(np.mean(seen))
    return out
