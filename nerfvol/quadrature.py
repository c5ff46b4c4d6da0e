"""Quadrature studies on an exact field: which rule, placement, sampler and n, at what error.

This is the study layer shared by ``scripts/bench_quadrature.py`` and
``tests/test_quadrature_orders.py``. It renders through the one renderer,
``nerfvol.render.render_rays`` (the code that training runs), with the exact field of an
analytic scene (``nerfvol.scenes.packed_field``, whose parameters are the packed scene:
:func:`pad_leading` lets one compiled renderer serve every scene of the same shapes), and
adds only what a study needs: named configurations, the classic NeRF ``1e10`` last interval
as a named *baseline*, errors against exact references and log-log slopes.

Notation (shared with ``nerfvol.composite`` / ``nerfvol.sampling``):

- ``origins, directions [R, 3]`` rays (unit directions), ``near, far [R]`` their bounds.
- ``n``: the budget. The uniform sampler composites ``n`` intervals: ``n`` field evaluations
  per ray with the constant rule, ``n + 1`` with the linear rule (fenceposts).
- The hierarchical sampler spends the same budget (see :func:`hierarchical_split`): a coarse
  uniform pass of ``n_c = n // 4`` intervals, then ``n_f`` fenceposts drawn from its weights
  and merged with the coarse ones, so the fine pass composites ``n - n_c`` intervals and the
  constant rule evaluates the field ``n`` times in all (the linear rule ``n + 2``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol.composite import composite
from nerfvol.render import Field, Renderer, RenderOutput, query, render_rays
from nerfvol.sampling import PLACEMENTS, stratified

__all__ = [
    "CLASSIC_LAST_DELTA",
    "Config",
    "errors",
    "field_evaluations",
    "hierarchical_split",
    "loglog_slope",
    "make_renderer",
    "pad_leading",
    "render",
    "renderer_for",
    "standard_configs",
]

CLASSIC_LAST_DELTA = 1e10  # NeRF (2020) raw2outputs: the last interval is "infinitely" long
SAMPLERS = ("uniform", "hierarchical")
CONSTANT_PLACEMENTS = PLACEMENTS
LINEAR_PLACEMENTS = ("fencepost", "jitter")  # the grid itself, or stratified fenceposts


class Config(NamedTuple):
    """One quadrature: ``rule`` (``"constant"``/``"linear"``), ``placement`` (``"left"``,
    ``"midpoint"``, ``"jitter"`` for the constant rule; ``"fencepost"`` (the uniform grid) or
    ``"jitter"`` (stratified fenceposts, as training uses) for the linear rule),
    ``sampler`` (``"uniform"``/``"hierarchical"``), and ``classic`` (NeRF's ``1e10`` last
    interval: uniform sampler, constant rule only)."""

    rule: str
    placement: str
    sampler: str = "uniform"
    classic: bool = False

    @property
    def name(self) -> str:
        if self.classic:
            return f"classic1e10/{self.placement}"
        return f"{self.rule}/{self.placement}/{self.sampler}"

    @property
    def random(self) -> bool:
        """Whether the estimate depends on the key (jittered placement)."""
        return self.placement == "jitter"

    def validate(self) -> Config:
        if self.rule == "constant":
            ok = self.placement in CONSTANT_PLACEMENTS
        elif self.rule == "linear":
            ok = self.placement in LINEAR_PLACEMENTS
        else:
            raise ValueError(f"unknown rule {self.rule!r}")
        if not ok:
            raise ValueError(f"placement {self.placement!r} does not go with rule {self.rule!r}")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"unknown sampler {self.sampler!r}; allowed: {SAMPLERS}")
        if self.classic and (self.rule != "constant" or self.sampler != "uniform"):
            raise ValueError("classic (1e10 last interval) is defined for constant/uniform only")
        return self


def standard_configs() -> list[Config]:
    """All rule x placement x sampler combinations (the jittered linear rule with the uniform
    sampler only), plus the classic 1e10 formulation."""
    out = []
    for sampler in SAMPLERS:
        out += [Config("constant", p, sampler) for p in CONSTANT_PLACEMENTS]
        out.append(Config("linear", "fencepost", sampler))
    out.append(Config("linear", "jitter", "uniform"))
    out.append(Config("constant", "left", "uniform", classic=True))
    return out


def hierarchical_split(n: int) -> tuple[int, int]:
    """``(n_c, n_f)`` for a budget of ``n``: ``n_c = max(1, n // 4)`` coarse intervals and
    ``n_f = n - 2 n_c - 1`` so that the merged fine pass has ``n - n_c`` intervals."""
    n_c = max(1, n // 4)
    n_f = n - 2 * n_c - 1
    if n_f < 1:
        raise ValueError(f"hierarchical sampling needs n >= 4, got {n}")
    return n_c, n_f


def renderer_for(cfg: Config, n: int) -> Renderer:
    """The renderer that runs quadrature ``cfg`` at budget ``n`` (not for ``cfg.classic``).

    Its box is a placeholder: a study passes every ray's ``near, far`` (and the scene's
    background) to ``render_rays`` explicitly.
    """
    cfg.validate()
    if cfg.classic:
        raise ValueError("the classic 1e10 formulation is a baseline, not a renderer setting")
    if cfg.sampler == "uniform":
        n_c, n_f = n, 0
    else:
        n_c, n_f = hierarchical_split(n)
    placement = "midpoint" if cfg.placement == "fencepost" else cfg.placement
    return Renderer(
        box_min=(-1.0, -1.0, -1.0),
        box_max=(1.0, 1.0, 1.0),
        num_samples=n_c,
        num_fine=n_f,
        rule=cfg.rule,
        placement=placement,
    )


def field_evaluations(cfg: Config, n: int) -> int:
    """Field evaluations per ray of ``cfg`` at budget ``n`` (see the module docstring)."""
    if cfg.classic:
        return n
    return renderer_for(cfg, n).samples_per_ray


def render_classic(
    key, field_fn: Field, params, origins, directions, near, far, background, *, n, placement
) -> RenderOutput:
    """The classic NeRF (2020) baseline: constant rule, ``n`` uniform intervals, and the last
    interval's delta set to ``1e10`` instead of ``far - t_{n-1}``; depth uses the real
    interval midpoints (the ``1e10`` "midpoint" would be meaningless)."""
    t, s = stratified(key, near, far, n, placement=placement)
    sigma, rgb = query(field_fn, params, origins, directions, s)
    t_classic = jnp.concatenate([t[..., :-1], t[..., -2:-1] + CLASSIC_LAST_DELTA], axis=-1)
    out = composite(
        t_classic, sigma, rgb, background=background, depth_when_empty="zero", validate=False
    )
    mid = 0.5 * t[..., :-1] + 0.5 * t[..., 1:]
    depth = jnp.sum(out.weights * mid, axis=-1)
    return RenderOutput(out.color, depth, out.opacity, out.color, out.weights, t)


def render(
    key,
    field_fn: Field,
    params,
    origins,
    directions,
    near,
    far,
    background,
    *,
    n: int,
    cfg: Config,
) -> RenderOutput:
    """Render rays ``origins, directions [R, 3]`` over ``[near, far] [R]`` with
    ``field_fn(params, x, d)`` by quadrature ``cfg`` at budget ``n``; ``background [3]``.

    Everything but the classic baseline is ``render_rays(field_fn, params,
    renderer_for(cfg, n), ...)``. ``key`` is used only by jittered configs. Dtype follows
    ``origins``. Traceable: wrap it in ``jax.jit`` (see :func:`make_renderer`).
    """
    cfg.validate()
    if cfg.random and key is None:
        raise ValueError(f"{cfg.name} needs a PRNG key")
    dtype = jnp.asarray(origins).dtype
    origins, directions, near, far, background = (
        jnp.asarray(a, dtype) for a in (origins, directions, near, far, background)
    )
    if cfg.classic:
        placement = "midpoint" if cfg.placement == "jitter" and key is None else cfg.placement
        return render_classic(
            key if cfg.random else None,
            field_fn,
            params,
            origins,
            directions,
            near,
            far,
            background,
            n=n,
            placement=placement,
        )
    return render_rays(
        field_fn,
        params,
        renderer_for(cfg, n),
        origins,
        directions,
        key if cfg.random else None,
        near=near,
        far=far,
        background=background,
    )


def make_renderer(field_fn: Field, n: int, cfg: Config):
    """``jit``\\ ted ``(key, params, origins, directions, near, far, background) ->
    RenderOutput`` for one config and budget (see :func:`render`)."""
    cfg.validate()

    def fn(key, params, origins, directions, near, far, background):
        return render(
            key, field_fn, params, origins, directions, near, far, background, n=n, cfg=cfg
        )

    return jax.jit(fn)


def pad_leading(trees: list) -> list:
    """Zero-pad every array leaf of same-structured pytrees along axis 0 to a common length.

    For parameter tuples whose leading axis counts items (e.g. a scene's packed primitives),
    this gives every tree the same shapes so one compiled function serves all. Padded items are
    all zeros; the caller must make sure a zero item contributes nothing (a primitive with
    density 0 does) and should check it.
    """
    leaves = [jax.tree_util.tree_leaves(tr) for tr in trees]
    treedef = jax.tree_util.tree_structure(trees[0])
    sizes = [max(np.shape(col[i])[0] for col in leaves) for i in range(len(leaves[0]))]
    out = []
    for lv in leaves:
        padded = []
        for a, size in zip(lv, sizes, strict=True):
            a = np.asarray(a)
            padded.append(np.pad(a, [(0, size - a.shape[0])] + [(0, 0)] * (a.ndim - 1)))
        out.append(jax.tree_util.tree_unflatten(treedef, padded))
    return out


def errors(pred: RenderOutput, color, opacity, depth) -> dict[str, float]:
    """RMSE and max absolute error of colour, opacity and depth against exact references.

    ``pred`` fields may carry extra leading axes (e.g. ``[K, R, ...]`` over keys); the RMSE is
    then over keys and rays (and channels for colour). References ``color [R, 3]``,
    ``opacity [R]``, ``depth [R]``. Computed in float64 numpy.
    """
    out = {}
    for name, p, g in (
        ("color", pred.color, color),
        ("opacity", pred.opacity, opacity),
        ("depth", pred.depth, depth),
    ):
        diff = np.asarray(p, np.float64) - np.asarray(g, np.float64)
        out[f"{name}_rmse"] = float(np.sqrt(np.mean(np.square(diff))))
        out[f"{name}_max"] = float(np.max(np.abs(diff)))
    return out


def loglog_slope(n, err) -> float:
    """Least-squares slope of ``log err`` against ``log n`` (points with ``err > 0`` only)."""
    n, err = np.asarray(n, np.float64), np.asarray(err, np.float64)
    ok = err > 0
    if np.sum(ok) < 2:
        return float("nan")
    return float(np.polyfit(np.log(n[ok]), np.log(err[ok]), 1)[0])
