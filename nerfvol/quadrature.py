"""Quadrature studies on an exact field: render rays with a true ``sigma, c`` and measure errors.

This is measuring code shared by ``scripts/bench_quadrature.py`` and
``tests/test_quadrature_orders.py``; it is not on the training path. A *field* is any pure
function ``field(params, x [..., 3]) -> (sigma [...], color [..., 3])`` of a pytree of
parameters (for an analytic scene, ``lambda p, x: (primitives.density(p, x),
primitives.emission(p, x))`` with ``p = scene.packed``, or ``lambda _, x: (scene.density(x),
scene.emission(x))`` with ``params=None``), so this module never imports scenes. Passing the
scene as ``params`` (not as a closure constant) lets one compiled renderer serve every scene of
the same parameter shapes (see :func:`pad_leading`).

Notation (shared with ``nerfvol.composite`` / ``nerfvol.sampling``):

- ``origins, directions [R, 3]`` rays (unit directions), ``near, far [R]`` their bounds.
- ``n``: the number of intervals of the uniform sampler, which is also its number of field
  evaluations per ray with the constant rule (``n + 1`` with the linear rule: fenceposts).
- ``t [R, n + 1]`` fenceposts, ``s [R, n]`` sample positions (the constant rule evaluates the
  field at ``s``, placed by ``placement``; the linear rule evaluates it at ``t``).

A :class:`Config` is one quadrature: ``rule`` x ``placement`` x ``sampler`` (+ the classic NeRF
``1e10`` last interval). The hierarchical sampler spends the same budget as the uniform one
(see :func:`hierarchical_split`): a coarse uniform pass of ``n_c = n // 4`` intervals on the
true field, then ``n_f`` fenceposts drawn from its weights and merged with the coarse ones,
so that the fine pass composites ``n - n_c`` intervals and the constant rule evaluates the
field ``n_c + (n - n_c) = n`` times in all (the linear rule ``(n_c + 1) + (n - n_c + 1) =
n + 2``, since each pass evaluates its own fenceposts).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol.composite import composite
from nerfvol.sampling import hierarchical, place_samples, stratified

__all__ = [
    "CLASSIC_LAST_DELTA",
    "Config",
    "Rendered",
    "errors",
    "field_evaluations",
    "hierarchical_split",
    "loglog_slope",
    "make_renderer",
    "pad_leading",
    "render",
    "standard_configs",
]

Field = Callable[[object, jax.Array], tuple[jax.Array, jax.Array]]

CLASSIC_LAST_DELTA = 1e10  # NeRF (2020) raw2outputs: the last interval is "infinitely" long
SAMPLERS = ("uniform", "hierarchical")
CONSTANT_PLACEMENTS = ("left", "midpoint", "jitter")


class Config(NamedTuple):
    """One quadrature: ``rule`` (``"constant"``/``"linear"``), ``placement`` (``"left"``,
    ``"midpoint"``, ``"jitter"`` for the constant rule; ``"fencepost"`` for the linear rule),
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
            ok = self.placement == "fencepost"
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
    """All rule x placement x sampler combinations, plus the classic 1e10 formulation."""
    out = []
    for sampler in SAMPLERS:
        out += [Config("constant", p, sampler) for p in CONSTANT_PLACEMENTS]
        out.append(Config("linear", "fencepost", sampler))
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


def field_evaluations(cfg: Config, n: int) -> int:
    """Field evaluations per ray of ``cfg`` at budget ``n`` (see the module docstring)."""
    linear = cfg.rule == "linear"
    if cfg.sampler == "uniform":
        return n + 1 if linear else n
    return n + 2 if linear else n


class Rendered(NamedTuple):
    """``color [..., 3]`` (background included), ``opacity [...]``, ``depth [...]``
    (unnormalised, ``sum_i w_i m_i``, nothing for the transmitted part: the same definition as
    the exact solver's ``int t sigma T dt``), ``weights [..., m]`` and fenceposts ``t [..., m+1]``
    of the (last) pass."""

    color: jax.Array
    opacity: jax.Array
    depth: jax.Array
    weights: jax.Array
    t: jax.Array


def _eval_field(field: Field, params, origins, directions, u):
    """The field at ``origins + u directions`` for distances ``u [R, m]``."""
    x = origins[..., None, :] + u[..., None] * directions[..., None, :]
    return field(params, x)


def _one_pass(field, params, key, t, cfg: Config, origins, directions, background) -> Rendered:
    """Evaluate the true field on fenceposts ``t [R, m + 1]`` and composite the intervals."""
    if cfg.rule == "linear":
        sigma, color = _eval_field(field, params, origins, directions, t)
        out = composite(
            t,
            sigma,
            color,
            rule="linear",
            background=background,
            depth_when_empty="zero",
            validate=False,
        )
        return Rendered(out.color, out.opacity, out.depth, out.weights, t)
    s = place_samples(key if cfg.random else None, t, cfg.placement)
    sigma, color = _eval_field(field, params, origins, directions, s)
    if not cfg.classic:
        out = composite(
            t, sigma, color, background=background, depth_when_empty="zero", validate=False
        )
        return Rendered(out.color, out.opacity, out.depth, out.weights, t)
    # NeRF (2020): the last interval's delta is 1e10 instead of far - t_{n-1}; depth uses the
    # real interval midpoints (the 1e10 "midpoint" would be meaningless).
    t_classic = jnp.concatenate([t[..., :-1], t[..., -2:-1] + CLASSIC_LAST_DELTA], axis=-1)
    out = composite(
        t_classic, sigma, color, background=background, depth_when_empty="zero", validate=False
    )
    mid = 0.5 * t[..., :-1] + 0.5 * t[..., 1:]
    depth = jnp.sum(out.weights * mid, axis=-1)
    return Rendered(out.color, out.opacity, depth, out.weights, t)


def render(
    key, field: Field, params, origins, directions, near, far, background, *, n: int, cfg: Config
) -> Rendered:
    """Render rays ``origins, directions [R, 3]`` over ``[near, far] [R]`` with the true
    ``field(params, x)`` by quadrature ``cfg`` at budget ``n``; ``background [3]``.

    ``key`` is used only by jittered configs (``None`` is fine otherwise). Dtype follows
    ``origins``. Traceable: wrap it in ``jax.jit`` (see :func:`make_renderer`).
    """
    cfg.validate()
    dtype = jnp.asarray(origins).dtype
    origins, directions, near, far = (
        jnp.asarray(a, dtype) for a in (origins, directions, near, far)
    )
    background = jnp.asarray(background, dtype)
    if cfg.random and key is None:
        raise ValueError(f"{cfg.name} needs a PRNG key")
    keys = jax.random.split(key, 3) if cfg.random else (None, None, None)
    if cfg.sampler == "uniform":
        t, _ = stratified(None, near, far, n)
        return _one_pass(field, params, keys[0], t, cfg, origins, directions, background)
    n_c, n_f = hierarchical_split(n)
    t_c, _ = stratified(None, near, far, n_c)
    coarse = _one_pass(field, params, keys[0], t_c, cfg, origins, directions, background)
    t_f, _ = hierarchical(keys[1], t_c, coarse.weights, n_f, merge=True, placement="left")
    return _one_pass(field, params, keys[2], t_f, cfg, origins, directions, background)


def make_renderer(field: Field, n: int, cfg: Config):
    """``jit``\\ ted ``(key, params, origins, directions, near, far, background) -> Rendered``
    for one config and budget (see :func:`render`)."""
    cfg.validate()

    def fn(key, params, origins, directions, near, far, background):
        return render(key, field, params, origins, directions, near, far, background, n=n, cfg=cfg)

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


def errors(pred: Rendered, color, opacity, depth) -> dict[str, float]:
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
