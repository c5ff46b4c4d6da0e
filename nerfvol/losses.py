"""Loss terms: each a small pure function of one render and its targets, combined by a ``Loss``.

A term is ``term(out, target) -> scalar`` where ``out`` is the renderer's ``RenderOutput``
for a batch of rays (``color [B, 3]``, ``coarse_color [B, 3]``, ``weights [B, m]``, fenceposts
``t [B, m + 1]``, ``opacity [B]``) and ``target`` the batch's ``Target`` (``color [B, 3]``).
A :class:`Loss` is a static, hashable value (a jit static argument of the training step):
a tuple of ``(name, weight, term)``; its value is the weighted sum of the terms whose weight
is not 0, and it reports every active term by name beside the total.

``from_config(cfg.loss, renderer)`` builds the training loss from the ``[loss]`` section;
a new term is one function here plus one key there.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp


class Target(NamedTuple):
    """What a training batch is compared with: ``color [B, 3]`` (linear, background included)."""

    color: jax.Array


def color_mse(out, target: Target) -> jax.Array:
    """Mean squared colour error of the final pass, ``mean((c - c_gt)^2)`` over rays and channels."""
    return jnp.mean((out.color - target.color) ** 2)


def coarse_color_mse(out, target: Target) -> jax.Array:
    """The same for the coarse pass of a hierarchical renderer (NeRF trains both)."""
    return jnp.mean((out.coarse_color - target.color) ** 2)


@dataclasses.dataclass(frozen=True)
class Loss:
    """``Loss(terms=(("color", 1.0, color_mse), ...))(out, target) -> (total, {name: value})``.

    Terms with weight 0 are not evaluated (their render outputs are then dropped by XLA). The
    returned dict always holds ``"mse"``: the final pass's colour MSE, what PSNR is logged from.
    """

    terms: tuple[tuple[str, float, Callable], ...]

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
    ``cfg.color`` (plus the coarse pass's, same weight, when ``hierarchical``)."""
    terms = [("mse", cfg.color, color_mse)]
    if hierarchical:
        terms.append(("coarse_mse", cfg.color, coarse_color_mse))
    return Loss(tuple(terms))
