"""The one renderer: bounds -> samples -> field -> composite, for any field.

A **field** is a function ``field_fn(params, x, d) -> (sigma, rgb)``: positions ``x [..., 3]``
in world units, unit view directions ``d [..., 3]`` (the renderer always passes them; a field
without a view branch ignores them), density ``sigma [...]`` in 1/world-length (``>= 0``) and
linear radiance ``rgb [..., 3]``. The trained field (``nerfvol.field.NeuralField``: the MLP or
the grid-encoded field) and the exact field of an analytic scene (``nerfvol.scenes.exact_field``)
are both fields; the renderer never knows which one it marches. Normalising positions to a box is the field's business.
``field_fn`` is a jit static argument: use a module-level function or a frozen dataclass
(hashable by value), not a fresh lambda per call, or every call recompiles.

``Renderer`` holds the static choices (sample counts, quadrature rule, placement, bounds,
background); ``render_rays(field_fn, params, renderer, origins, directions, key)`` is a pure
function of arrays and jit/vmap/grad friendly. ``render_image`` renders a camera view in
fixed-size chunks, so memory is bounded by ``chunk * samples`` whatever the resolution.

Sampling (notation of ``nerfvol.sampling``: fenceposts ``t [..., n + 1]``, samples ``s [..., n]``):

- rule ``"constant"`` evaluates the field at ``s`` inside each interval, placed by
  ``placement``: ``"jitter"`` (uniform in the interval; with ``key=None`` it falls back to
  ``"midpoint"``, so evaluation is deterministic), ``"midpoint"`` or ``"left"`` (always);
- rule ``"linear"`` evaluates the field at the fenceposts ``t``. With ``placement = "jitter"``
  and a key the *fenceposts themselves* are stratified (each interior fencepost uniform in its
  own stratum, the ends pinned to near/far: PL-NeRF's jitter), so training queries different
  depths at every step; with ``key=None`` they are the uniform grid;
- ``num_fine > 0`` adds a hierarchical pass: ``num_fine`` fenceposts drawn from the coarse
  weights (inverse CDF), merged with the coarse ones, composited with the same rule.

Empty-space skipping (``skip_candidates = M > 0``, with a ``grid=`` from ``nerfvol.occupancy``):
each ray is marched in ``M`` fine candidate intervals (stratified, placed as above); only
candidates whose sample lies in an occupied cell reach the field, and every other candidate
interval has density exactly 0. The budget is static: ``num_samples`` evaluations per ray
(``skip_packing = "ray"``), or ``num_samples x rays`` for the whole batch (``"batch"``: a ray
with more occupied candidates may use what a ray with fewer leaves). When a ray has more
occupied candidates than its budget they are thinned evenly (``sampling.thin_occupied``):
each evaluated candidate also stands for the occupied candidates after it up to the next one,
so the occupied length is covered by coarser intervals, never cut off. The ``M`` intervals go
through the one ``composite``. So where the budget suffices and the grid skips only empty
cells, the colour equals the ``num_samples = M`` render without skipping (same candidates,
same quadrature); what skipping costs otherwise is bounded in ``nerfvol.occupancy``'s
docstring. Constant rule, single pass.

Model only what the scene requires: with ``use_box_bounds`` (the default for a scene with
bounds) each ray is sampled only on its segment inside the box; rays that miss the box get
``near = far = 0``, every interval has zero length and they return the background *exactly*.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from nerfvol import native, occupancy
from nerfvol.composite import RULES, composite
from nerfvol.rays import Camera, camera_rays, intersect_box
from nerfvol.sampling import (
    PLACEMENTS,
    hierarchical,
    jitter_fenceposts,
    stratified,
    thin_occupied,
)

SKIP_PACKINGS = ("ray", "batch")

Field = Callable[[object, jax.Array, jax.Array | None], tuple[jax.Array, jax.Array]]


@dataclasses.dataclass(frozen=True)
class Renderer:
    """Static rendering choices (hashable: a jit static argument).

    ``num_samples`` intervals in the first pass (the constant rule evaluates the field
    ``num_samples`` times, the linear rule ``num_samples + 1``); ``num_fine`` extra fenceposts
    for a hierarchical second pass (0: single pass). ``use_box_bounds``: per-ray segment inside
    ``box_min .. box_max``; otherwise one global ``near .. far`` for every ray.
    ``skip_candidates > 0``: empty-space skipping over that many candidate intervals per ray,
    ``num_samples`` of them evaluated per ray (``skip_packing``: per ray or per batch; see the
    module docstring); ``render_rays`` then needs the occupancy ``grid``.
    """

    box_min: tuple[float, float, float]
    box_max: tuple[float, float, float]
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    num_samples: int = 64
    num_fine: int = 0
    rule: str = "constant"
    placement: str = "jitter"
    use_box_bounds: bool = True
    near: float = 0.0
    far: float = 0.0
    skip_candidates: int = 0
    skip_packing: str = "ray"

    def __post_init__(self):
        self._check_skip()
        if not self.use_box_bounds and not (0.0 <= self.near < self.far):
            raise ValueError(
                f"global bounds need 0 <= near < far, got near={self.near}, far={self.far}"
            )
        if self.rule not in RULES:
            raise ValueError(f"unknown rule {self.rule!r}; allowed: {', '.join(RULES)}")
        if self.placement not in PLACEMENTS:
            raise ValueError(
                f"unknown placement {self.placement!r}; allowed: {', '.join(PLACEMENTS)}"
            )
        if not (isinstance(self.num_samples, int) and self.num_samples >= 1):
            raise ValueError(f"num_samples must be an int >= 1, got {self.num_samples!r}")
        if not (isinstance(self.num_fine, int) and self.num_fine >= 0):
            raise ValueError(f"num_fine must be an int >= 0, got {self.num_fine!r}")

    def _check_skip(self):
        if not (isinstance(self.skip_candidates, int) and self.skip_candidates >= 0):
            raise ValueError(f"skip_candidates must be an int >= 0, got {self.skip_candidates!r}")
        if self.skip_packing not in SKIP_PACKINGS:
            raise ValueError(
                f"unknown skip_packing {self.skip_packing!r}; allowed: {', '.join(SKIP_PACKINGS)}"
            )
        if self.skip_candidates and (
            self.rule != "constant" or self.num_fine or self.num_samples > self.skip_candidates
        ):
            raise ValueError(
                "empty-space skipping (skip_candidates > 0) needs rule 'constant', num_fine = 0 "
                f"and num_samples <= skip_candidates; got rule {self.rule!r}, num_fine "
                f"{self.num_fine}, num_samples {self.num_samples}, skip_candidates "
                f"{self.skip_candidates}"
            )

    @property
    def skip(self) -> bool:
        """Whether this renderer skips empty space (and so needs an occupancy grid)."""
        return self.skip_candidates > 0

    @property
    def samples_per_ray(self) -> int:
        """Field evaluations per ray (both passes)."""
        extra = 1 if self.rule == "linear" else 0
        fine = self.num_fine + self.num_samples + 1 + extra if self.num_fine else 0
        return self.num_samples + extra + fine


class RenderOutput(NamedTuple):
    """``color [..., 3]`` (fine pass when hierarchical, background included), ``depth [...]``
    (expected termination distance ``int t sigma T dt`` of the medium, nothing for the
    transmitted part: the exact solver's definition), ``opacity [...]``, ``coarse_color
    [..., 3]`` (equals ``color`` for a single pass), and the last pass's ``weights [..., m]``
    and fenceposts ``t [..., m + 1]`` (``None`` from ``render_flat`` / ``render_image``)."""

    color: jax.Array
    depth: jax.Array
    opacity: jax.Array
    coarse_color: jax.Array
    weights: jax.Array | None = None
    t: jax.Array | None = None


def ray_bounds(renderer: Renderer, origins, directions):
    """Per-ray ``(near, far)`` ``[...]``: the box segment, or the global bounds."""
    if renderer.use_box_bounds:
        near, far, _ = intersect_box(origins, directions, renderer.box_min, renderer.box_max)
        return near, far
    shape = origins.shape[:-1]
    return (
        jnp.full(shape, renderer.near, origins.dtype),
        jnp.full(shape, renderer.far, origins.dtype),
    )


def query(field_fn: Field, params, origins, directions, u):
    """The field at distances ``u [..., m]`` along rays ``origins, directions [..., 3]``:
    ``sigma [..., m]``, ``rgb [..., m, 3]``."""
    x = origins[..., None, :] + u[..., None] * directions[..., None, :]
    d = jnp.broadcast_to(directions[..., None, :], x.shape)
    sigma, rgb = field_fn(params, x, d)
    if sigma.shape != u.shape or rgb.shape != u.shape + (3,):
        raise ValueError(
            f"field_fn returned sigma {sigma.shape} and rgb {rgb.shape} for positions "
            f"{x.shape}; expected sigma {u.shape} and rgb {u.shape + (3,)}"
        )
    return sigma, rgb


def _pass(field_fn, params, renderer, origins, directions, t, s, background):
    sigma, rgb = query(field_fn, params, origins, directions, t if renderer.rule == "linear" else s)
    return composite(
        t,
        sigma,
        rgb,
        rule=renderer.rule,
        background=background,
        depth_when_empty="zero",
        validate=False,
    )


def _skip_pass(field_fn, params, renderer, origins, directions, t, s, background, grid, key):
    """Composite ``M`` candidate intervals ``t [..., M + 1]``, ``s [..., M]``, evaluating the
    field only at (thinned) candidates in occupied cells; see the module docstring."""
    batch, m = s.shape[:-1], s.shape[-1]
    k = renderer.num_samples
    o, d, s2 = origins.reshape(-1, 3), directions.reshape(-1, 3), s.reshape(-1, m)
    r = o.shape[0]
    x = o[:, None, :] + s2[..., None] * d[:, None, :]
    occ = occupancy.occupied(grid, jax.lax.stop_gradient(x))  # [r, m]
    cols = jnp.broadcast_to(jnp.arange(m, dtype=jnp.int32)[None, :], (r, m))
    if renderer.skip_packing == "ray":
        slot, rep, _ = thin_occupied(key, occ, k)
        # Representative candidate of each of the k slots per ray (m: unused slot).
        # A scatter per ray (see sampling.thin_occupied: split across devices by XLA).
        idx = jax.vmap(lambda i, c: jnp.full((k,), m, jnp.int32).at[i].set(c, mode="drop"))(
            jnp.where(rep, slot, k), cols
        )
        s_k = jnp.take_along_axis(s2, jnp.minimum(idx, m - 1), axis=-1)
        sig_k, rgb_k = query(field_fn, params, o, d, s_k)  # [r, k], [r, k, 3]
        sig = jnp.take_along_axis(sig_k, slot, axis=-1)
        col = jnp.take_along_axis(rgb_k, slot[..., None], axis=-2)
    else:
        budget = k * r
        count = jnp.sum(occ, axis=-1, dtype=jnp.int32)
        total = jnp.sum(count)
        # Everything fits: every occupied candidate. Else every ray thinned by the same
        # factor, at least one sample per ray with any occupied candidate (sum <= budget).
        share = (count.astype(jnp.float32) * (budget - r) / jnp.maximum(total, 1)).astype(jnp.int32)
        k_r = jnp.where(total <= budget, count, jnp.maximum(share, 1))
        slot, rep, kept = thin_occupied(key, occ, k_r)
        offset = jnp.cumsum(kept) - kept  # exclusive: first global slot of each ray
        g = jnp.broadcast_to(offset[:, None], (r, m)) + slot
        g_rep = jnp.where(rep, g, budget)  # budget: out of range, dropped
        rows = jnp.broadcast_to(jnp.arange(r, dtype=jnp.int32)[:, None], (r, m))
        ray = jnp.full((budget,), r, jnp.int32).at[g_rep].set(rows, mode="drop")
        cand = jnp.zeros((budget,), jnp.int32).at[g_rep].set(cols, mode="drop")
        rc = jnp.minimum(ray, r - 1)
        d_p = d[rc]
        x_p = o[rc] + s2[rc, cand][:, None] * d_p
        sig_p, rgb_p = field_fn(params, x_p, d_p)
        if sig_p.shape != (budget,) or rgb_p.shape != (budget, 3):
            raise ValueError(
                f"field_fn returned sigma {sig_p.shape} and rgb {rgb_p.shape} for positions "
                f"{x_p.shape}; expected sigma {(budget,)} and rgb {(budget, 3)}"
            )
        gi = jnp.minimum(g, budget - 1)
        sig, col = sig_p[gi], rgb_p[gi]
    sigma = jnp.where(occ, sig, 0.0)
    rgb = jnp.where(occ[..., None], col, 0.0)
    return composite(
        t,
        sigma.reshape(batch + (m,)),
        rgb.reshape(batch + (m, 3)),
        rule="constant",
        background=background,
        depth_when_empty="zero",
        validate=False,
    )


def _placement(renderer: Renderer, key) -> str:
    return "midpoint" if key is None and renderer.placement == "jitter" else renderer.placement


def _rays_in(renderer: Renderer, origins, directions, near, far, background, grid):
    """``render_rays``' inputs checked (a ValueError naming the shapes) and completed: arrays
    of the origins' dtype, per-ray ``near, far`` (the renderer's bounds unless given) and the
    background broadcast to ``[..., 3]``."""
    origins = jnp.asarray(origins)
    directions = jnp.asarray(directions, origins.dtype)
    if origins.shape[-1:] != (3,) or directions.shape != origins.shape:
        raise ValueError(
            f"render_rays: origins and directions must both be [..., 3] of one shape, got "
            f"{origins.shape} and {directions.shape}"
        )
    if (near is None) != (far is None):
        raise ValueError("render_rays: pass both near and far, or neither")
    if renderer.skip != (grid is not None):
        raise ValueError(
            "render_rays: a renderer with skip_candidates > 0 needs grid= (an occupancy.Grid); "
            "one without skipping takes no grid"
            f" (skip_candidates = {renderer.skip_candidates}, grid given: {grid is not None})"
        )
    if near is None:
        near, far = ray_bounds(renderer, origins, directions)
    else:
        near, far = jnp.asarray(near, origins.dtype), jnp.asarray(far, origins.dtype)
        if near.shape != origins.shape[:-1] or far.shape != near.shape:
            raise ValueError(
                f"render_rays: near {near.shape} and far {far.shape} must be the rays' batch "
                f"shape {origins.shape[:-1]}"
            )
    bg = renderer.background if background is None else background
    bg = jnp.broadcast_to(jnp.asarray(bg, origins.dtype), origins.shape)
    return origins, directions, near, far, bg


def render_rays(
    field_fn: Field,
    params,
    renderer: Renderer,
    origins,
    directions,
    key=None,
    *,
    near=None,
    far=None,
    background=None,
    grid: occupancy.Grid | None = None,
) -> RenderOutput:
    """Render rays ``origins, directions [..., 3]`` (unit directions) through ``field_fn``.

    ``key`` jitters the samples (training; see the module docstring); ``key=None`` renders
    deterministically. ``near, far [...]`` override the renderer's bounds per ray (e.g. a
    caller that knows each ray's segment); ``background [3]`` or ``[..., 3]`` overrides the
    renderer's background. Dtype follows ``origins``. ``grid`` (an ``occupancy.Grid``) is
    required by, and only accepted by, a renderer with ``skip_candidates > 0``.

    A kernel, meant to run under ``jax.jit``: :data:`render_rays_jit` is it compiled (field and
    renderer static), and :func:`render_flat` and :func:`render_image` compile it for you.
    Called eagerly, every operation of the field and the sampler dispatches on its own,
    several times slower.
    """
    origins, directions, near, far, bg = _rays_in(
        renderer, origins, directions, near, far, background, grid
    )
    placement = _placement(renderer, key)
    k_coarse = k_fine = None
    if key is not None and placement == "jitter":
        k_coarse, k_fine = jax.random.split(key)
    if renderer.skip:
        t, s = stratified(k_coarse, near, far, renderer.skip_candidates, placement=placement)
        out = _skip_pass(field_fn, params, renderer, origins, directions, t, s, bg, grid, k_fine)
        return RenderOutput(out.color, out.depth, out.opacity, out.color, out.weights, t)
    if renderer.rule == "linear":
        t, _ = stratified(None, near, far, renderer.num_samples, placement="left")
        t = jitter_fenceposts(k_coarse, t) if k_coarse is not None else t
        s = None
    else:
        t, s = stratified(k_coarse, near, far, renderer.num_samples, placement=placement)
    coarse = _pass(field_fn, params, renderer, origins, directions, t, s, bg)
    if not renderer.num_fine:
        return RenderOutput(
            coarse.color, coarse.depth, coarse.opacity, coarse.color, coarse.weights, t
        )
    t_f, s_f = hierarchical(
        k_fine, t, coarse.weights, renderer.num_fine, merge=True, placement=placement
    )
    fine = _pass(field_fn, params, renderer, origins, directions, t_f, s_f, bg)
    return RenderOutput(fine.color, fine.depth, fine.opacity, coarse.color, fine.weights, t_f)


render_rays_jit = jax.jit(render_rays, static_argnums=(0, 2))
"""``render_rays`` compiled, ``field_fn`` and ``renderer`` static (hashable): one compile per
field function, renderer and input shapes."""


@functools.partial(jax.jit, static_argnums=(0, 2))
def _render_chunk(field_fn, params, renderer, origins, directions, grid=None):
    out = render_rays(field_fn, params, renderer, origins, directions, None, grid=grid)
    return out._replace(weights=None, t=None)


def local_copy(tree, device):
    """``tree`` on ``device``; a replicated array that spans several processes (multi-host
    training) is taken from this process's own copy."""

    def one(a):
        if isinstance(a, jax.Array) and not a.is_fully_addressable:
            a = a.addressable_data(0)
        return jax.device_put(a, device)

    return jax.tree_util.tree_map(one, tree)


@functools.cache
def _render_chunks(field_fn, renderer, devices: tuple):
    """:func:`_render_chunk` as one program over ``devices`` (compiled once, not once per
    device): the rays split across them, parameters and grid replicated; the
    fused compositing kernel runs on each device's rays (``native.shard_rays``).  Returns
    the jitted function and the rays' and the replicated shardings."""
    mesh = Mesh(np.asarray(devices), ("rays",))
    rays, replicated = (
        NamedSharding(mesh, PartitionSpec("rays")),
        NamedSharding(mesh, PartitionSpec()),
    )

    def render_chunks(params, origins, directions, grid):
        with native.shard_rays(mesh, "rays"):
            out = render_rays(field_fn, params, renderer, origins, directions, None, grid=grid)
        return out._replace(weights=None, t=None)

    return jax.jit(render_chunks, out_shardings=rays), rays, replicated


def flat_layout(n: int, chunk: int) -> tuple[int, tuple]:
    """How :func:`render_flat` lays ``n`` rays out in calls of at most ``chunk``: the rays per
    device and call, and the local devices a call uses."""
    devs = jax.local_devices()
    per = max(1, -(-min(int(chunk), n) // len(devs)))
    return per, tuple(devs[: min(len(devs), -(-n // per))])


def render_flat(
    field_fn: Field,
    params,
    renderer: Renderer,
    origins,
    directions,
    chunk: int = 4096,
    grid: occupancy.Grid | None = None,
) -> RenderOutput:
    """Deterministic render of many rays ``[N, 3]`` in fixed chunks; ``grid``: the occupancy
    grid of a skipping renderer.

    Each call renders at most ``chunk`` rays, whatever the number of devices: with several
    local devices (see ``nerfvol.devices``) they are split across them, ``ceil(chunk /
    devices)`` each, so that every core renders, in one program compiled once for them all,
    and the memory in flight is that of one chunk with 1 device or 4. The last call is
    padded to a whole group (by repeating the first ray). Each ray's result does not depend
    on the call it lands in. Returns numpy arrays."""
    n = origins.shape[0]
    per, used = flat_layout(n, chunk)
    group = per * len(used)
    pad = (-n) % group

    def padded(a):
        a = np.asarray(a)
        return np.concatenate([a, np.broadcast_to(a[:1], (pad, 3))]) if pad else a

    o, d = padded(origins), padded(directions)
    fn, rays, replicated = _render_chunks(field_fn, renderer, used)
    p, g = jax.device_put(local_copy((params, grid), used[0]), replicated)
    outs = []
    for i in range(0, n + pad, group):
        oi, di = (jax.device_put(a[i : i + group], rays) for a in (o, d))
        outs.append(fn(p, oi, di, g))
    return jax.tree_util.tree_map(
        lambda *xs: np.concatenate([np.asarray(x) for x in xs])[:n], *outs
    )


@functools.partial(jax.jit, static_argnums=0)
def _views_rays(camera: Camera, c2w):
    """Origins and directions ``[V * H * W, 3]`` of the views ``c2w [V, 4, 4]``, in one call."""
    rays = jax.vmap(camera_rays, in_axes=(None, 0))(camera, c2w)
    return rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)


def render_views(
    field_fn: Field,
    params,
    renderer: Renderer,
    camera: Camera,
    c2w,
    chunk: int = 4096,
    grid: occupancy.Grid | None = None,
    max_rays: int = 2**20,
) -> RenderOutput:
    """Render the views ``c2w [V, 4, 4]``: colour ``[V, H, W, 3]``, depth and opacity
    ``[V, H, W]`` (numpy); as few ``render_flat`` calls as keep at most ``max_rays`` rays
    (and at least one view) in flight, the rays of each made in one jitted call."""
    c2w = np.asarray(c2w, np.float32)
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4) or not len(c2w):
        raise ValueError(f"render_views: c2w must be [V, 4, 4] with V >= 1, got {c2w.shape}")
    h, w = camera.height, camera.width
    per = max(1, max_rays // (h * w))
    outs = []
    for i in range(0, len(c2w), per):
        o, d = _views_rays(camera, jnp.asarray(c2w[i : i + per]))
        out = render_flat(field_fn, params, renderer, o, d, chunk, grid)
        outs.append(jax.tree_util.tree_map(lambda v: v.reshape(-1, h, w, *v.shape[1:]), out))
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *outs)


def render_image(
    field_fn: Field,
    params,
    renderer: Renderer,
    camera: Camera,
    c2w,
    chunk: int = 4096,
    grid: occupancy.Grid | None = None,
) -> RenderOutput:
    """Render one view: colour ``[H, W, 3]``, depth and opacity ``[H, W]`` (numpy)."""
    out = render_views(field_fn, params, renderer, camera, np.asarray(c2w)[None], chunk, grid)
    return jax.tree_util.tree_map(lambda a: a[0], out)
