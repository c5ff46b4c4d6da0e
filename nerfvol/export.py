"""Meshes from a field: density grid -> marching cubes -> vertex colours -> PLY / OBJ.

Any field ``field_fn(params, x, d) -> (sigma, rgb)`` (a trained ``NeuralField`` or the exact
field of a scene, ``nerfvol.scenes.exact_field(scene)``) is exported the same way:

1. ``density_grid``: sigma on ``R^3`` grid points spanning the box (ends included), spacing
   ``h = (box_max - box_min) / (R - 1)`` per axis, evaluated in fixed-size jitted chunks;
2. ``extract_mesh``: ``skimage.measure.marching_cubes`` at a density ``level`` on the grid padded
   with one layer of zeros (so a surface that touches the box still closes), vertices in world
   units, triangles counter-clockwise seen from outside (lower density), outward unit normals
   (area-weighted face normals);
3. ``vertex_colors``: the colour a short ray sees when it looks at the vertex from outside,
   along the inward normal: ``render_rays`` over ``[-2h, +2h]`` around the vertex with a black
   background, divided by its opacity (the field's own compositing, not a point sample: at a
   hard surface the point *at* the vertex is often outside the matter, where the emission is 0);
4. ``write_ply`` (binary little endian, float32 positions and normals, uint8 colours) and
   ``write_obj`` (``v x y z r g b``, ``vn``, ``f a//a b//b c//c``): small writers of our own.

**Default level** (``surface_level``): a cell counts as inside a surface when light that crosses
it is absorbed with probability at least ``opacity``: ``1 - exp(-sigma l) >= opacity``, i.e.
``sigma >= -log(1 - opacity) / l``. ``l`` is the grid spacing ``h``, or, for a trained model,
the spacing of the samples it was trained with (``sample_spacing``) where that is coarser: a
model that marches 32 intervals across a 3-unit box only ever needed ``sigma * 0.094 >> 1`` to
be opaque, and never learns the 1e4 of a solid. ``opacity`` defaults to 0.1, not 0.5: a trained
model spreads a surface over a few samples that each absorb part of the light, and at 0.5 its
meshes of the solid and default scenes fall apart into fragments, while at 0.1 they lie within
about one grid cell of the true surfaces (``benchmarks/mesh.md``). For the exact field of a hard
solid any level below its density gives the same mesh. Matter that is semi-transparent at the
scale ``l`` (the default scene's sigma 2 on a 64^3 grid: ``-log(0.9) / 0.048 = 2.2``) is not a
surface there: export it with an explicit ``level``.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol.rays import in_image
from nerfvol.render import Renderer, render_rays


class Mesh(NamedTuple):
    """``vertices [V, 3]`` (world units, float64), ``faces [F, 3]`` (int, counter-clockwise seen
    from outside), ``normals [V, 3]`` (outward, unit), ``colors [V, 3]`` in [0, 1] or None."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colors: np.ndarray | None = None


def grid_points(box_min, box_max, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Grid ``[R, R, R, 3]`` (float64, ``[ix, iy, iz]``) spanning the box, and spacing ``h [3]``."""
    if not (isinstance(resolution, int | np.integer) and resolution >= 2):
        raise ValueError(f"grid resolution must be an int >= 2, got {resolution!r}")
    lo, hi = np.asarray(box_min, np.float64), np.asarray(box_max, np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
        raise ValueError(f"box needs box_min < box_max, both [3], got {box_min} and {box_max}")
    axes = [np.linspace(lo[i], hi[i], resolution) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    return grid, (hi - lo) / (resolution - 1)


def surface_level(
    box_min, box_max, resolution: int, opacity: float = 0.1, sample_spacing: float | None = None
) -> float:
    """Density at which one cell absorbs ``opacity`` of the light crossing it:
    ``-log(1 - opacity) / l`` with ``l`` the grid's (largest) spacing, or the field's own
    ``sample_spacing`` where that is coarser (see the module docstring)."""
    if not (0.0 < opacity < 1.0):
        raise ValueError(f"surface opacity must be in (0, 1), got {opacity}")
    _, h = grid_points(box_min, box_max, resolution)
    length = float(np.max(h))
    if sample_spacing is not None:
        if not (np.isfinite(sample_spacing) and sample_spacing > 0):
            raise ValueError(f"sample spacing must be a finite length > 0, got {sample_spacing}")
        length = max(length, float(sample_spacing))
    return float(-np.log1p(-opacity) / length)


def sample_spacing(renderer: Renderer) -> float:
    """The interval length a renderer marches a ray through the middle of its box with: the
    box's longest edge over its fenceposts per ray (both passes). A field trained with it needs
    ``sigma * spacing >> 1``, not ``sigma * h >> 1``, to look opaque: that is the scale at which
    its surfaces are defined."""
    edge = float(np.max(np.asarray(renderer.box_max) - np.asarray(renderer.box_min)))
    if not renderer.use_box_bounds:
        edge = renderer.far - renderer.near
    return edge / (renderer.num_samples + renderer.num_fine)


@functools.partial(jax.jit, static_argnums=(0,))
def _density_chunk(field_fn, params, x):
    d = jnp.broadcast_to(jnp.asarray([0.0, 0.0, -1.0], x.dtype), x.shape)
    sigma, _ = field_fn(params, x, d)
    return sigma


def _chunked(fn, x: np.ndarray, chunk: int, *args):
    """``fn(*args, x_chunk)`` over ``x [N, 3]`` in fixed-size chunks (the last one padded)."""
    n = x.shape[0]
    chunk = int(min(chunk, max(n, 1)))
    pad = (-n) % chunk
    xp = np.concatenate([x, np.broadcast_to(x[:1], (pad, 3))]) if pad else x
    outs = [np.asarray(fn(*args, jnp.asarray(xp[i : i + chunk]))) for i in range(0, n + pad, chunk)]
    return np.concatenate(outs)[:n]


def density_grid(
    field_fn, params, box_min, box_max, resolution: int, chunk: int = 1 << 16
) -> tuple[np.ndarray, np.ndarray]:
    """``sigma [R, R, R]`` (float32, ``[ix, iy, iz]``) at ``grid_points`` and the spacing ``h``."""
    grid, h = grid_points(box_min, box_max, resolution)
    flat = grid.reshape(-1, 3).astype(np.float32)
    sigma = _chunked(lambda p, x: _density_chunk(field_fn, p, x), flat, chunk, params)
    sigma = sigma.reshape(grid.shape[:3])
    if not np.all(np.isfinite(sigma)):
        raise ValueError("the field returned non-finite densities on the grid")
    return sigma, h


def extract_mesh(sigma: np.ndarray, level: float, box_min, spacing) -> Mesh:
    """Marching cubes of ``sigma [R, R, R]`` at ``level`` (see the module docstring)."""
    from skimage.measure import marching_cubes

    sigma = np.asarray(sigma)
    if sigma.ndim != 3:
        raise ValueError(f"density grid must be [R, R, R], got {sigma.shape}")
    if not (np.isfinite(level) and level > 0):
        raise ValueError(f"surface level must be a finite density > 0, got {level}")
    if not (sigma.max() > level):
        raise ValueError(
            f"no surface: the density never exceeds the level {level:.4g} (grid max "
            f"{float(sigma.max()):.4g}); pass a lower level (or a lower surface opacity)"
        )
    padded = np.pad(sigma, 1, constant_values=0.0)
    spacing = tuple(float(s) for s in np.broadcast_to(spacing, (3,)))
    verts, faces, _, _ = marching_cubes(padded, level=level, spacing=spacing)
    verts = verts.astype(np.float64) + np.asarray(box_min, np.float64) - np.asarray(spacing)
    # scikit-image's triangles wind clockwise seen from the low side: reverse them so that
    # they are counter-clockwise seen from outside (lower density).
    faces = faces[:, ::-1].astype(np.int64)
    return Mesh(verts, faces, vertex_normals(verts, faces))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted mean of the incident faces' normals, unit length ``[V, 3]``. (The grid
    gradient scikit-image offers is poor at hard surfaces, where sigma is a step.)"""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    fn = np.cross(b - a, c - a)  # length = twice the area
    vn = np.zeros_like(vertices)
    for i in range(3):
        np.add.at(vn, faces[:, i], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=-1, keepdims=True), 1e-300)


@functools.partial(jax.jit, static_argnums=(0, 2))
def _colour_chunk(field_fn, params, renderer, o, d, near, far):
    out = render_rays(
        field_fn, params, renderer, o, d, None, near=near, far=far, background=jnp.zeros(3)
    )
    return jnp.concatenate([out.color, out.opacity[:, None]], axis=-1)


def vertex_colors(
    field_fn, params, mesh: Mesh, spacing, num_samples: int = 32, chunk: int = 1 << 14
) -> np.ndarray:
    """Colours ``[V, 3]`` in [0, 1]: what a ray along the inward normal sees through each vertex
    (from ``2h`` outside to ``2h`` inside, midpoint rule, black background, divided by its
    opacity; 0 where it sees nothing)."""
    h = float(np.max(spacing))
    v, n = mesh.vertices, mesh.normals
    renderer = Renderer(
        box_min=(-1.0, -1.0, -1.0),
        box_max=(1.0, 1.0, 1.0),
        num_samples=num_samples,
        placement="midpoint",
    )
    o = (v + 2.0 * h * n).astype(np.float32)
    d = (-n).astype(np.float32)
    m = len(v)
    if m == 0:
        return np.zeros((0, 3))
    chunk = int(min(chunk, m))
    pad = (-m) % chunk
    o = np.concatenate([o, np.broadcast_to(o[:1], (pad, 3))]) if pad else o
    d = np.concatenate([d, np.broadcast_to(d[:1], (pad, 3))]) if pad else d
    near = jnp.zeros(chunk, jnp.float32)
    far = jnp.full(chunk, 4.0 * h, jnp.float32)
    outs = [
        np.asarray(
            _colour_chunk(
                field_fn,
                params,
                renderer,
                jnp.asarray(o[i : i + chunk]),
                jnp.asarray(d[i : i + chunk]),
                near,
                far,
            )
        )
        for i in range(0, m + pad, chunk)
    ]
    out = np.concatenate(outs)[:m].astype(np.float64)
    op = out[:, 3:]
    rgb = np.where(op > 1e-6, out[:, :3] / np.maximum(op, 1e-6), 0.0)
    return np.clip(rgb, 0.0, 1.0)


def field_mesh(
    field_fn,
    params,
    box_min,
    box_max,
    resolution: int = 128,
    level: float | None = None,
    opacity: float = 0.1,
    colors: bool = True,
    spacing: float | None = None,
    cull=None,
    seal: bool = False,
    views=None,
    min_transmittance: float = 0.5,
) -> tuple[Mesh, dict]:
    """Grid -> marching cubes -> colours; returns the mesh and ``{level, spacing, resolution,
    culled}``. ``level=None``: ``surface_level(..., opacity, spacing)`` (``spacing``: the
    field's own sample spacing, e.g. ``sample_spacing(renderer)`` for a trained model; None: the
    grid's). ``cull``: an occupancy grid (``nerfvol.occupancy.Grid``, e.g. the one a skipping
    run was trained and is rendered through): density in its empty cells is set to 0 first
    (``cull_density``), so the mesh holds only what the renderer draws. ``seal``: fill the
    hollows of the solids first (``seal_cavities``; for a trained field, whose dense solids
    come out hollow). ``views``: ``(camera, poses)``, the views the field was trained on: the
    faces none of them sees with at least ``min_transmittance`` of the light are removed
    (``vertex_transmittance``, ``hide_unseen``)."""
    if level is None:
        level = surface_level(box_min, box_max, resolution, opacity, spacing)
    sigma, h = density_grid(field_fn, params, box_min, box_max, resolution)
    culled = 0
    if cull is not None:
        sigma, culled = cull_density(sigma, cull, box_min, box_max)
    sealed = {}
    if seal:
        sigma, sealed = seal_cavities(sigma, level)
    mesh = extract_mesh(sigma, level, box_min, h)
    hidden = {}
    if views is not None:
        seen = vertex_transmittance(sigma, box_min, h, mesh.vertices, *views)
        mesh, n = hide_unseen(mesh, seen, min_transmittance)
        hidden = {"hidden_faces": n, "min_transmittance": float(min_transmittance)}
    if colors:
        mesh = mesh._replace(colors=vertex_colors(field_fn, params, mesh, h))
    info = {"level": float(level), "spacing": float(np.max(h)), "resolution": int(resolution)}
    info["culled_points"] = int(culled)
    info.update(sealed)
    info.update(hidden)
    return mesh, info


def run_mesh(
    loaded,
    resolution: int = 128,
    level: float | None = None,
    opacity: float = 0.1,
    colors: bool = True,
    cull: bool = True,
    seal: bool = True,
    hide: bool = True,
) -> tuple[Mesh, dict]:
    """The mesh of a trained run (``nerfvol.experiment.load_run``'s ``LoadedRun``), as
    ``scripts/export_mesh.py`` exports it: at the level of its training sample spacing, through
    its occupancy grid (``cull``), hollows filled (``seal``), the faces its training views do
    not see removed (``hide``). ``field_mesh``'s other arguments as there."""
    su = loaded.setup
    return field_mesh(
        su.field_fn,
        loaded.params,
        su.renderer.box_min,
        su.renderer.box_max,
        resolution,
        level=level,
        opacity=opacity,
        colors=colors,
        spacing=sample_spacing(su.renderer),
        cull=loaded.grid if cull else None,
        seal=seal,
        views=loaded.views if hide else None,
    )


def seal_cavities(sigma: np.ndarray, level: float) -> tuple[np.ndarray, dict]:
    """``sigma [R, R, R]`` with the hollows of its solids filled (to ``2 level``), and what
    was filled. A trained field leaves the inside of a dense solid hollow: no view sees there
    (the first cells it crosses already absorb the light), so nothing makes the density
    high, and marching cubes draws the hollow's walls as surfaces deep inside the matter
    (nearly all of the default scene's trained mesh vertices farther than 1.5 cells from the
    true surface lie inside a primitive). A hollow is a region below ``level`` that the outside
    (through the grid's edges) cannot reach once openings one or two grid points wide in its
    walls are closed (a morphological closing of the ``sigma > level`` points by one step;
    what the closing adds is filled only where it does not touch the outside, so the outer
    surface's creases stay). A hollow that holds matter of its own (a part of the solid
    surrounded by it, as the shell scene's core is by its shell) is kept: that is a cavity the
    views see into. Returns ``(sigma, {"sealed_points", "kept_cavities"})``."""
    from scipy import ndimage

    inside = np.asarray(sigma) > level
    closed = ndimage.binary_closing(np.pad(inside, 2), iterations=1)[2:-2, 2:-2, 2:-2] | inside
    filled = ndimage.binary_fill_holes(closed)
    added, n = ndimage.label(closed & ~inside)  # what the closing added: openings, slits ...
    outer = np.zeros(n + 1, bool)
    outer[np.unique(added[ndimage.binary_dilation(~filled)])] = True
    outer[0] = True  # ... but not the creases of the outer surface
    hollow = (filled & ~closed) | ~outer[added]
    kept = 0
    if hollow.any():
        cavities, n = ndimage.label(hollow)
        parts, _ = ndimage.label(inside)
        keep = np.zeros(n + 1, bool)
        for k, box in enumerate(ndimage.find_objects(parts), start=1):
            box = tuple(slice(max(b.start - 1, 0), b.stop + 1) for b in box)
            border = ndimage.binary_dilation(parts[box] == k) & ~inside[box]
            if border.any() and np.all(hollow[box][border]):  # this part floats in a cavity
                keep[np.unique(cavities[box][border])] = True
        keep[0] = False
        kept = int(np.count_nonzero(keep))
        hollow &= ~keep[cavities]
    out = np.where(hollow, np.maximum(sigma, 2.0 * level), sigma).astype(np.asarray(sigma).dtype)
    return out, {"sealed_points": int(np.count_nonzero(hollow)), "kept_cavities": kept}


def _trilinear(sigma, g):
    """``sigma [R, R, R]`` read at grid coordinates ``g [..., 3]`` (in ``[0, R - 1]``)."""
    r = sigma.shape[0]
    i0 = jnp.clip(jnp.floor(g).astype(jnp.int32), 0, r - 2)
    f = g - i0
    out = jnp.zeros(g.shape[:-1], sigma.dtype)
    for corner in np.ndindex(2, 2, 2):
        w = functools.reduce(
            jnp.multiply, [f[..., k] if c else 1 - f[..., k] for k, c in enumerate(corner)]
        )
        i = [i0[..., k] + c for k, c in enumerate(corner)]
        out = out + w * sigma[i[0], i[1], i[2]]
    return out


@functools.partial(jax.jit, static_argnames="steps")
def _towards(sigma, box_min, spacing, x, centre, steps: int):
    """``[P]``: the transmittance from each point ``x [P, 3]`` to the camera centre
    ``centre [3]`` through the grid ``sigma`` (trilinear reads at ``(k + 1/2) dt``, ``k <
    steps``, ``dt`` the smallest spacing, inside the grid and short of the centre)."""
    r = sigma.shape[0]
    v = centre[None, :] - x
    length = jnp.linalg.norm(v, axis=-1)
    d = v / jnp.maximum(length, 1e-12)[:, None]
    dt = jnp.min(spacing)
    t = dt * (jnp.arange(steps, dtype=x.dtype) + 0.5)
    g = (x[:, None, :] + t[None, :, None] * d[:, None, :] - box_min[None, None]) / spacing[
        None, None
    ]
    inside = jnp.all((g >= 0) & (g <= r - 1), axis=-1) & (t[None, :] < length[:, None])
    s = jnp.where(inside, _trilinear(sigma, jnp.clip(g, 0, r - 1)), 0.0)
    return jnp.exp(-jnp.sum(s, axis=-1) * dt)


def vertex_transmittance(
    sigma, box_min, spacing, points, camera, poses, chunk: int = 1 << 12
) -> np.ndarray:
    """``[P]`` float32: for each point ``points [P, 3]`` (a mesh's vertices) the largest share
    of the light leaving it that reaches one of the cameras ``camera`` at ``poses [N, 4, 4]``
    (the training views: what the data saw) through the density grid ``sigma [R, R, R]`` (at
    ``grid_points``), among the views in whose image it lies, in front of the camera; 0 where
    no view looks. The march starts at the point itself and goes straight to each camera
    centre in steps of the spacing, the grid read trilinearly: a face on a solid's underside
    is judged by the light it sends up into the solid, not by the empty space below it that
    low cameras see past it (``nerfvol.surface.seen_points`` asks the same of the exact
    scene)."""
    sigma = np.asarray(sigma, np.float32)
    r = sigma.shape[0]
    if sigma.shape != (r, r, r):
        raise ValueError(f"density grid must be [R, R, R], got {sigma.shape}")
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise ValueError(f"poses must be [N, 4, 4] with N >= 1, got {poses.shape}")
    x = np.asarray(points, np.float64).reshape(-1, 3)
    h = np.broadcast_to(np.asarray(spacing, np.float64), (3,))
    steps = int(np.ceil(np.linalg.norm(h * (r - 1)) / np.min(h))) + 1  # the grid's diagonal
    grid, lo32, h32 = (jnp.asarray(a, jnp.float32) for a in (sigma, box_min, h))
    best = np.zeros(len(x), np.float32)
    pad = (-len(x)) % chunk  # fixed-size chunks: one compilation
    xs = np.concatenate([x, np.broadcast_to(x[:1], (pad, 3))]) if len(x) else x
    for pose in poses:
        frame = np.asarray(in_image(camera, jnp.asarray(pose), jnp.asarray(x)))
        if not frame.any():
            continue
        centre = jnp.asarray(pose[:3, 3], jnp.float32)
        seen = np.zeros(len(xs), np.float32)
        for i in range(0, len(xs), chunk):
            part = jnp.asarray(xs[i : i + chunk], jnp.float32)
            seen[i : i + chunk] = np.asarray(_towards(grid, lo32, h32, part, centre, steps))
        seen = seen[: len(x)]
        best = np.maximum(best, np.where(frame, seen, 0.0))
    return best


def hide_unseen(mesh: Mesh, seen: np.ndarray, min_transmittance: float = 0.5) -> tuple[Mesh, int]:
    """``mesh`` without the faces no view sees: a face stays when each of its vertices has a
    ``seen [V]`` (``vertex_transmittance``) of at least ``min_transmittance``. Returns the mesh
    (unused vertices dropped) and the number of faces removed. A trained field's dense solids
    come out with walls inside them that no training view sees through the matter in front
    (hollows open to the outside, which ``seal_cavities`` cannot fill), and with faces where
    no view looks (a solid's underside, for cameras above it): the data never placed those."""
    if not 0.0 <= min_transmittance <= 1.0:
        raise ValueError(f"min_transmittance must be in [0, 1], got {min_transmittance}")
    seen = np.asarray(seen)
    if seen.shape != (len(mesh.vertices),):
        raise ValueError(
            f"seen must hold one value per vertex, [{len(mesh.vertices)}], got {seen.shape}"
        )
    keep = np.all(seen[mesh.faces] >= min_transmittance, axis=1)
    used, faces = np.unique(mesh.faces[keep], return_inverse=True)
    out = Mesh(
        mesh.vertices[used],
        faces.reshape(-1, 3),
        mesh.normals[used],
        None if mesh.colors is None else mesh.colors[used],
    )
    return out, int(np.count_nonzero(~keep))


def cull_density(sigma: np.ndarray, grid, box_min, box_max) -> tuple[np.ndarray, int]:
    """``sigma [R, R, R]`` at ``grid_points(box_min, box_max, R)`` with 0 wherever the
    occupancy ``grid`` says the point's cell is empty (points outside its box too), and the
    number of points that had density > 0 there."""
    from nerfvol import occupancy

    pts, _ = grid_points(box_min, box_max, sigma.shape[0])
    occ = np.asarray(occupancy.occupied(grid, jnp.asarray(pts, jnp.float32)))
    dropped = int(np.sum((sigma > 0) & ~occ))
    return np.where(occ, sigma, 0.0).astype(sigma.dtype), dropped


# ----------------------------------------------------------------------------- writers


def _u8(colors) -> np.ndarray:
    return (np.clip(np.asarray(colors, np.float64), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def write_ply(path: str | Path, mesh: Mesh) -> Path:
    """Binary little-endian PLY: ``x y z nx ny nz`` float32 (+ ``red green blue`` uchar),
    faces as ``uchar`` count 3 + three ``int`` indices."""
    path = Path(path)
    nv, nf = len(mesh.vertices), len(mesh.faces)
    fields = [(k, "<f4") for k in ("x", "y", "z", "nx", "ny", "nz")]
    has_c = mesh.colors is not None
    if has_c:
        fields += [(k, "u1") for k in ("red", "green", "blue")]
    vert = np.empty(nv, dtype=fields)
    for i, k in enumerate("xyz"):
        vert[k] = mesh.vertices[:, i]
        vert["n" + k] = mesh.normals[:, i]
    if has_c:
        c = _u8(mesh.colors)
        for i, k in enumerate(("red", "green", "blue")):
            vert[k] = c[:, i]
    face = np.empty(nf, dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = mesh.faces
    header = ["ply", "format binary_little_endian 1.0", "comment nerfvol export_mesh"]
    header += [f"element vertex {nv}"]
    header += [f"property float {k}" for k in ("x", "y", "z", "nx", "ny", "nz")]
    if has_c:
        header += [f"property uchar {k}" for k in ("red", "green", "blue")]
    header += [f"element face {nf}", "property list uchar int vertex_indices", "end_header"]
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())
    return path


def write_obj(path: str | Path, mesh: Mesh) -> Path:
    """Wavefront OBJ: ``v x y z [r g b]`` (colours in [0, 1], the common extension), ``vn`` per
    vertex, faces ``f a//a b//b c//c`` (1-based)."""
    path = Path(path)
    v = np.asarray(mesh.vertices, np.float64)
    cols = [v] if mesh.colors is None else [v, np.clip(mesh.colors, 0.0, 1.0)]
    vfmt = "v %.7g %.7g %.7g" + (" %.4f %.4f %.4f" if mesh.colors is not None else "")
    f = np.asarray(mesh.faces, np.int64) + 1
    with open(path, "w") as fh:
        fh.write("# nerfvol export_mesh\n")
        np.savetxt(fh, np.concatenate(cols, axis=1), fmt=vfmt)
        np.savetxt(fh, mesh.normals, fmt="vn %.6f %.6f %.6f")
        np.savetxt(fh, np.repeat(f, 2, axis=1), fmt="f %d//%d %d//%d %d//%d")
    return path


def write_mesh(path: str | Path, mesh: Mesh) -> Path:
    """``write_ply`` or ``write_obj`` by the file's suffix (``.ply`` / ``.obj``)."""
    suffix = Path(path).suffix.lower()
    if suffix == ".ply":
        return write_ply(path, mesh)
    if suffix == ".obj":
        return write_obj(path, mesh)
    raise ValueError(f"mesh file must end in .ply or .obj, got {str(path)!r}")


def read_ply(path: str | Path) -> Mesh:
    """Read a PLY written by ``write_ply`` (this module's layout only)."""
    raw = Path(path).read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    lines = raw[:end].decode("ascii").splitlines()
    if lines[:2] != ["ply", "format binary_little_endian 1.0"]:
        raise ValueError(f"{path}: not a binary little-endian PLY")
    nv = int(next(l for l in lines if l.startswith("element vertex")).split()[-1])
    nf = int(next(l for l in lines if l.startswith("element face")).split()[-1])
    has_c = "property uchar red" in lines
    fields = [(k, "<f4") for k in ("x", "y", "z", "nx", "ny", "nz")]
    fields += [(k, "u1") for k in ("red", "green", "blue")] if has_c else []
    vert = np.frombuffer(raw, dtype=fields, count=nv, offset=end)
    face = np.frombuffer(
        raw, dtype=[("n", "u1"), ("i", "<i4", (3,))], count=nf, offset=end + vert.nbytes
    )
    xyz = np.stack([vert[k] for k in "xyz"], -1).astype(np.float64)
    nrm = np.stack([vert["n" + k] for k in "xyz"], -1).astype(np.float64)
    col = np.stack([vert[k] for k in ("red", "green", "blue")], -1) / 255.0 if has_c else None
    return Mesh(xyz, face["i"].astype(np.int64), nrm, col)
