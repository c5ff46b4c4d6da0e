"""Loss terms: each a small pure function of one render and its targets, combined by a ``Loss``.

A term is ``term(out, target) -> scalar`` where ``out`` is the renderer's ``RenderOutput``
for a batch of rays (``color [B, 3]``, ``coarse_color [B, 3]``, ``weights [B, m]``, fenceposts
``t [B, m + 1]``, ``opacity [B]``) and ``target`` the batch's ``Target`` (``color [B, 3]``,
and where the data has them the pixels' exact ``alpha [B]`` and the per-ray random
``background [B, 3]`` the step draws for a term that asks for it, see ``Loss.needs``).

Terms (weights in ``[loss]``; 0 = off, and an off term is not even built, so a config with
every weight but ``color`` at 0 trains exactly as the colour loss alone):

- ``color``: squared colour error on the renderer's fixed background (default weight 0);
- ``random_background``: squared colour error with target and prediction both composited
  onto a random colour per ray, ``c = c_premultiplied + (1 - alpha) b``: density whose colour
  resembles the fixed background is no longer free (needs the pixels' exact ``alpha``; the
  default, weight 1: ``benchmarks/floaters.json``);
- ``opacity``: squared error of the ray's opacity against the pixel's exact ``alpha``;
- ``distortion``: mip-NeRF 360's distortion loss (Barron et al. 2022, eq. 15) in its O(n)
  prefix-sum form on the last pass's ``(t, w)``: pulls each ray's weights into one compact
  cluster, which removes the faint spread-out density floaters are made of.
A :class:`Loss` is a static, hashable value (a jit static argument of the training step):
a tuple of ``(name, weight, term)``; its value is the weighted sum of the terms whose weight
is not 0, and it reports every active term by name beside the total.

``from_config(loss_cfg, hierarchical)`` builds the training loss from a ``[loss]`` section
whose "auto" values are decided (``nerfvol.train.training_loss_config(cfg, train_split)``
decides them from the training data); a new term is one function here plus one key there.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp


class Target(NamedTuple):
    """What a training batch is compared with: ``color [B, 3]`` (linear, composited onto the
    renderer's fixed ``background``), the pixels' exact opacity ``alpha [B]`` (None where the
    data has none), a random ``random_background [B, 3]`` per ray (None unless a term needs
    it) and the fixed ``background [3]`` that ``color`` (and the render) were composited onto."""

    color: jax.Array
    alpha: jax.Array | None = None
    random_background: jax.Array | None = None
    background: jax.Array | None = None


def color_mse(out, target: Target) -> jax.Array:
    """Mean squared colour error of the final pass, ``mean((c - c_gt)^2)`` over rays and channels."""
    return jnp.mean((out.color - target.color) ** 2)


def coarse_color_mse(out, target: Target) -> jax.Array:
    """The same for the coarse pass of a hierarchical renderer (NeRF trains both)."""
    return jnp.mean((out.coarse_color - target.color) ** 2)


def _recomposite(color, opacity, background, new_background):
    """``color [B, 3]`` composited onto ``background`` with ``opacity [B]``, moved onto
    ``new_background [B, 3]``: ``c + (1 - opacity) (b_new - b)``, exact (no division)."""
    background = jnp.broadcast_to(background, new_background.shape)
    return color + (1.0 - opacity)[..., None] * (new_background - background)


def random_background_mse(out, target: Target) -> jax.Array:
    """``mean((c_hat(b) - c(b))^2)`` with both colours recomposited onto the ray's random
    background ``b`` (``Target.random_background``): ``c(b) = c_premult + (1 - alpha) b`` from
    the pixel's exact ``alpha``, ``c_hat(b)`` from the render's ``opacity`` (the final pass).
    """
    if target.alpha is None or target.random_background is None:
        raise ValueError(
            "loss term random_background needs Target.alpha (the pixels' exact opacity) and "
            "Target.random_background; this data has no alpha: set [loss] random_background = 0"
        )
    bg = jnp.broadcast_to(jnp.asarray(target.background, out.color.dtype), (3,))
    pred = _recomposite(out.color, out.opacity, bg, target.random_background)
    true = _recomposite(target.color, target.alpha, bg, target.random_background)
    return jnp.mean((pred - true) ** 2)


def opacity_mse(out, target: Target) -> jax.Array:
    """``mean((opacity - alpha)^2)``: the render's opacity against the pixel's exact alpha."""
    if target.alpha is None:
        raise ValueError(
            "loss term opacity needs Target.alpha (the pixels' exact opacity); this data has "
            "no alpha: set [loss] opacity = 0"
        )
    return jnp.mean((out.opacity - target.alpha) ** 2)


def distortion(t: jax.Array, w: jax.Array) -> jax.Array:
    """mip-NeRF 360's distortion ``[...]`` of weights ``w [..., n]`` on fenceposts ``t [..., n+1]``
    (both rules: ``w_i`` is the termination probability of interval ``[t_i, t_{i+1}]``),
    in units of the ray's length ``L = t_n - t_0`` (``u = (t - t_0) / L``, so the value is
    scale free, in ``[0, 1]``; 0 for ``L = 0``)::

        sum_{i,j} w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 (u_{i+1} - u_i),   m_i = (u_i + u_{i+1}) / 2

    computed in O(n): with sorted midpoints the double sum is
    ``2 sum_i w_i (m_i W_i - S_i)``, ``W_i = sum_{j<i} w_j``, ``S_i = sum_{j<i} w_j m_j``
    (exclusive prefix sums), each bracket being ``sum_{j<i} w_j (m_i - m_j) >= 0``.

    >>> float(distortion(jnp.array([0.0, 1.0, 2.0]), jnp.array([0.5, 0.5])))  # doctest: +ELLIPSIS
    0.33333...
    """
    if t.shape[:-1] != w.shape[:-1] or t.shape[-1] != w.shape[-1] + 1:
        raise ValueError(f"distortion: t {t.shape} must be [..., n + 1] for w {w.shape} [..., n]")
    t = jax.lax.stop_gradient(t)
    length = t[..., -1:] - t[..., :1]
    ok = length > 0
    u = jnp.where(ok, (t - t[..., :1]) / jnp.where(ok, length, 1.0), 0.0)
    u = jnp.clip(u, 0.0, 1.0)  # rounding of t - t_0 near a huge t_0
    mid = 0.5 * (u[..., 1:] + u[..., :-1])
    du = jnp.maximum(u[..., 1:] - u[..., :-1], 0.0)
    w_before = jnp.cumsum(w, axis=-1) - w
    wm = w * mid
    s_before = jnp.cumsum(wm, axis=-1) - wm
    inter = 2.0 * jnp.sum(w * (mid * w_before - s_before), axis=-1)
    intra = jnp.sum(w * w * du, axis=-1) / 3.0
    return inter + intra


def distortion_loss(out, target: Target) -> jax.Array:
    """Mean over rays of :func:`distortion` of the last pass's ``(out.t, out.weights)``."""
    del target
    return jnp.mean(distortion(out.t, out.weights))


@dataclasses.dataclass(frozen=True)
class Loss:
    """``Loss(terms=(("color", 1.0, color_mse), ...))(out, target) -> (total, {name: value})``.

    Terms with weight 0 are not evaluated (their render outputs are then dropped by XLA). The
    returned dict always holds ``"mse"``: the final pass's colour MSE, what PSNR is logged from.
    """

    terms: tuple[tuple[str, float, Callable], ...]

    @property
    def needs(self) -> frozenset:
        """The optional ``Target`` fields the active terms read (``"alpha"``,
        ``"random_background"``): the step fills only these."""
        fields = {random_background_mse: {"alpha", "random_background"}, opacity_mse: {"alpha"}}
        return frozenset().union(*(fields.get(fn, set()) for _, w, fn in self.terms if w))

    def __post_init__(self):
        names = [n for n, _, _ in self.terms]
        if len(set(names)) != len(names):
            raise ValueError(f"Loss: duplicate term names {names}")
        if not any(w for _, w, _ in self.terms):
            raise ValueError(f"Loss: every term has weight 0 ({names}); nothing would train")

    def __call__(self, out, target: Target) -> tuple[jax.Array, dict]:
        values = {name: fn(out, target) for name, w, fn in self.terms if w}
        total = sum(w * values[name] for name, w, _ in self.terms if w)
        values.setdefault("mse", color_mse(out, target))
        return total, values


def from_config(cfg, hierarchical: bool = False) -> Loss:
    """The training loss of a ``[loss]`` section (``LossConfig``): colour MSE with weight
    ``cfg.color`` (plus the coarse pass's, weight ``cfg.color + cfg.random_background``, when
    ``hierarchical``) and each further term whose weight is not 0 (terms at weight 0 are left
    out altogether)."""
    if cfg.distortion == "auto":
        raise ValueError(
            'losses.from_config: distortion = "auto" is decided from the training data '
            "(nerfvol.train.training_loss_config); pass a number"
        )
    terms = [("mse", cfg.color, color_mse)]
    if hierarchical:  # the coarse pass has no opacity of its own to recomposite with: it
        # learns the colour on the fixed background, with random_background's weight too
        terms.append(("coarse_mse", cfg.color + cfg.random_background, coarse_color_mse))
    extra = (
        ("random_background", random_background_mse),
        ("opacity", opacity_mse),
        ("distortion", distortion_loss),
    )
    terms += [(name, getattr(cfg, name), fn) for name, fn in extra if getattr(cfg, name, 0.0)]
    return Loss(tuple(terms))
