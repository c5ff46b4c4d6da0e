"""A user's compositing function as one shape: outputs plus gradients, jitted once per shape.

Two forms are accepted:

- nerfvol's: ``fn(t, sigma, color, *, rule, background, opaque_far, **options)`` returning
  an object with ``color [..., C]``, ``weights [..., n]``, ``transmittance [...]`` and
  optionally ``opacity``, ``depth``, ``fencepost_transmittance`` (``nerfvol.composite``
  is one); wrap it with :func:`as_kernel` (or pass it straight to ``check_composite``).
- the common one, ``fn(sigma [..., n], delta [..., n], color [..., n, C]) -> (rgb [..., C],
  weights [..., n])`` (jaxnerf / nerfstudio style, constant rule, no background): wrap it
  with :func:`from_weights`. Its transmittance is taken as ``1 - sum(w)`` (so
  ``sum(w) + T = 1`` holds by construction and the closed forms check the weights and the
  colour instead; that subtraction is checked to its own accuracy, ``4 n eps`` absolute),
  and the background is added as ``rgb + (1 - sum(w)) background``.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["Kernel", "Outputs", "as_kernel", "evaluate", "from_weights", "precision"]

OPTIONAL = ("opacity", "depth", "fencepost_transmittance")


class Outputs(NamedTuple):
    """What a kernel returned, in ``nerfvol.composite.Composited``'s order (``None`` where
    its form does not give it)."""

    color: jax.Array
    depth: jax.Array | None
    opacity: jax.Array | None
    weights: jax.Array
    transmittance: jax.Array
    fencepost_transmittance: jax.Array | None


@dataclass(frozen=True)
class Kernel:
    """A compositing function in one of the two forms (hashable: a jit static argument).

    ``form``: ``"composite"`` or ``"weights"``; ``options``: extra keyword arguments passed
    to a ``"composite"`` function (e.g. ``(("depth_when_empty", "zero"),)``);
    ``rules``: the rules it implements; ``opaque_far``: whether it accepts ``opaque_far``.
    """

    fn: object
    form: str = "composite"
    options: tuple = ()
    rules: tuple[str, ...] = ("constant", "linear")
    opaque_far: bool = True

    @property
    def name(self) -> str:
        return getattr(self.fn, "__qualname__", repr(self.fn))

    def __call__(self, t, sigma, color, background, rule="constant", opaque_far=False):
        if self.form == "weights":
            delta = t[..., 1:] - t[..., :-1]
            rgb, w = self.fn(sigma, delta, color)
            trans = 1 - jnp.sum(w, axis=-1)
            bg = jnp.broadcast_to(background, rgb.shape)
            return Outputs(rgb + trans[..., None] * bg, None, None, w, trans, None)
        kw = dict(self.options)
        if opaque_far:
            kw["opaque_far"] = True
        out = self.fn(t, sigma, color, rule=rule, background=background, **kw)
        extra = {k: getattr(out, k, None) for k in OPTIONAL}
        return Outputs(
            color=out.color, weights=out.weights, transmittance=out.transmittance, **extra
        )


def as_kernel(fn, *, rules=("constant", "linear"), opaque_far=True, **options) -> Kernel:
    """``fn`` in nerfvol's form (see the module docstring); ``options`` are passed to it."""
    if isinstance(fn, Kernel):
        return fn
    return Kernel(fn, "composite", tuple(sorted(options.items())), tuple(rules), opaque_far)


def from_weights(fn) -> Kernel:
    """``fn(sigma, delta, color) -> (rgb, weights)`` (constant rule) as a :class:`Kernel`."""
    return Kernel(fn, "weights", (), ("constant",), False)


@contextlib.contextmanager
def precision(dtype):
    """``with precision("float64") as dt:`` enables x64 inside (jax.enable_x64), yields the
    dtype. The suite's float64 tests run inside it; float32 leaves x64 off."""
    with jax.enable_x64(jnp.dtype(dtype) == jnp.float64):
        yield jnp.dtype(dtype)


def _scalar(out: Outputs):
    """A scalar that touches every output (weights through a ramp, so each weight counts)."""
    n = out.weights.shape[-1]
    ramp = jnp.broadcast_to(jnp.linspace(0.0, 1.0, n, dtype=out.weights.dtype), out.weights.shape)
    total = jnp.sum(out.color) + jnp.sum(out.weights * ramp) + jnp.sum(out.transmittance)
    for x in (out.depth, out.opacity, out.fencepost_transmittance):
        if x is not None:
            total = total + jnp.sum(x)
    return total


@jax.jit(static_argnames=("kernel", "rule", "opaque_far"))
def evaluate(kernel: Kernel, t, sigma, color, background, rule="constant", opaque_far=False):
    """``(Outputs, grads)``: the outputs, and the gradients w.r.t. ``(t, sigma, color,
    background)`` of a scalar that uses every output. One compile per kernel, shapes, dtype
    and options."""

    def loss(t, sigma, color, background):
        out = kernel(t, sigma, color, background, rule, opaque_far)
        return _scalar(out), out

    grad_fn = jax.value_and_grad(loss, argnums=(0, 1, 2, 3), has_aux=True)
    (_, out), grads = grad_fn(t, sigma, color, background)
    return out, grads
