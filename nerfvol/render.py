"""Render rays and images with a field: bounds -> samples -> field -> composite (coarse + fine).

``Renderer`` holds the static choices (sample counts, quadrature rule, bounds, background);
``render_rays(params, renderer, origins, directions, key)`` is a pure function of arrays and
jit/vmap/grad friendly. ``render_image`` renders a full camera view in fixed-size chunks, so
memory is bounded by ``chunk * samples`` whatever the resolution.

Model only what the scene requires:

- with ``use_box_bounds`` (the default for a scene with bounds) each ray is sampled only on its
  segment inside the scene box; rays that miss the box get ``near = far = 0``, so every
  interval has zero length and they return the background *exactly* (no field evaluation can
  change them);
- the field sees positions normalised to the box, ``[-1, 1]^3``, and view directions only if
  it has a view branch.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol import field as field_lib
from nerfvol.composite import composite
from nerfvol.rays import Camera, camera_rays, intersect_box
from nerfvol.sampling import hierarchical, stratified


@dataclasses.dataclass(frozen=True)
class Renderer:
    """Static rendering choices (hashable: a jit static argument)."""

    box_min: tuple[float, float, float]
    box_max: tuple[float, float, float]
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    num_samples: int = 64
    num_fine: int = 0
    rule: str = "constant"
    use_box_bounds: bool = True
    near: float = 0.0
    far: float = 0.0
    train_placement: str = "jitter"

    def __post_init__(self):
        if not self.use_box_bounds and not (0.0 <= self.near < self.far):
            raise ValueError(
                f"global bounds need 0 <= near < far, got near={self.near}, far={self.far}"
            )
        if self.rule not in ("constant", "linear"):
            raise ValueError(f"unknown rule {self.rule!r}; allowed: constant, linear")

    @property
    def samples_per_ray(self) -> int:
        """Field evaluations per ray."""
        extra = 1 if self.rule == "linear" else 0
        fine = self.num_fine + self.num_samples + 1 + extra if self.num_fine else 0
        return self.num_samples + extra + fine


class RenderOutput(NamedTuple):
    color: jax.Array  # [..., 3] final (fine when hierarchical)
    depth: jax.Array  # [...] unnormalised expected termination distance, sum_i w_i m_i
    opacity: jax.Array  # [...]
    coarse_color: jax.Array  # [..., 3] coarse pass (equals color for a single pass)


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


def _query(params, renderer: Renderer, origins, directions, positions):
    """Field at distances ``positions [..., m]`` along the rays: sigma [..., m], rgb [..., m, 3]."""
    lo = jnp.asarray(renderer.box_min, origins.dtype)
    hi = jnp.asarray(renderer.box_max, origins.dtype)
    center, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    x = origins[..., None, :] + positions[..., None] * directions[..., None, :]
    xn = (x - jnp.broadcast_to(center, x.shape)) / jnp.broadcast_to(half, x.shape)
    d = jnp.broadcast_to(directions[..., None, :], x.shape) if "view" in params else None
    return field_lib.apply(params, xn, d)


def _pass(params, renderer, origins, directions, t, s, background):
    pos = t if renderer.rule == "linear" else s
    sigma, rgb = _query(params, renderer, origins, directions, pos)
    return composite(
        t,
        sigma,
        rgb,
        rule=renderer.rule,
        background=background,
        depth_when_empty="zero",
        validate=False,
    )


def render_rays(params, renderer: Renderer, origins, directions, key=None) -> RenderOutput:
    """Render rays ``origins, directions [..., 3]`` (unit directions) with field ``params``.

    ``key`` jitters sample placement (training); ``key=None`` renders deterministically with
    midpoint placement (evaluation).
    """
    near, far = ray_bounds(renderer, origins, directions)
    background = jnp.broadcast_to(jnp.asarray(renderer.background, origins.dtype), origins.shape)
    k_coarse = k_fine = None
    placement = None
    if key is not None:
        k_coarse, k_fine = jax.random.split(key)
        placement = renderer.train_placement
    t, s = stratified(k_coarse, near, far, renderer.num_samples, placement=placement)
    coarse = _pass(params, renderer, origins, directions, t, s, background)
    if not renderer.num_fine:
        return RenderOutput(coarse.color, coarse.depth, coarse.opacity, coarse.color)
    t_f, s_f = hierarchical(
        k_fine, t, coarse.weights, renderer.num_fine, merge=True, placement=placement
    )
    fine = _pass(params, renderer, origins, directions, t_f, s_f, background)
    return RenderOutput(fine.color, fine.depth, fine.opacity, coarse.color)


@functools.partial(jax.jit, static_argnums=(1,))
def _render_chunk(params, renderer, origins, directions):
    return render_rays(params, renderer, origins, directions, None)


def render_flat(params, renderer: Renderer, origins, directions, chunk: int = 4096) -> RenderOutput:
    """Deterministic render of many rays ``[N, 3]`` in fixed chunks (one compilation)."""
    n = origins.shape[0]
    chunk = int(min(chunk, max(n, 1)))
    pad = (-n) % chunk
    o = jnp.concatenate([origins, jnp.broadcast_to(origins[:1], (pad, 3))]) if pad else origins
    d = (
        jnp.concatenate([directions, jnp.broadcast_to(directions[:1], (pad, 3))])
        if pad
        else directions
    )
    outs = [
        _render_chunk(params, renderer, o[i : i + chunk], d[i : i + chunk])
        for i in range(0, n + pad, chunk)
    ]
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs)[:n], *outs)


def render_image(
    params, renderer: Renderer, camera: Camera, c2w, chunk: int = 4096
) -> RenderOutput:
    """Render one view: colour ``[H, W, 3]``, depth and opacity ``[H, W]`` (numpy)."""
    rays = camera_rays(camera, jnp.asarray(c2w, jnp.float32))
    out = render_flat(
        params, renderer, rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3), chunk
    )
    h, w = camera.height, camera.width
    return RenderOutput(
        np.asarray(out.color).reshape(h, w, 3),
        np.asarray(out.depth).reshape(h, w),
        np.asarray(out.opacity).reshape(h, w),
        np.asarray(out.coarse_color).reshape(h, w, 3),
    )
