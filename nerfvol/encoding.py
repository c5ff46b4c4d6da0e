"""Positional encoding (NeRF, Mildenhall et al. 2020, eq. 4).

``encode(x, num_freqs)`` maps ``x [..., D]`` to ``[..., D * (1 + 2 * num_freqs)]``:
``[x, sin(2^0 pi x), cos(2^0 pi x), ..., sin(2^(L-1) pi x), cos(2^(L-1) pi x)]``
(the identity first, then the sines and cosines grouped by frequency). Inputs are expected in
roughly [-1, 1] (the renderer maps the scene box there), so the lowest frequency has one
period across the box.

>>> encode(jnp.zeros(3), 2).shape
(15,)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def encoded_size(dim: int, num_freqs: int) -> int:
    """Width of ``encode``'s output for ``dim``-dimensional inputs."""
    return dim * (1 + 2 * num_freqs)


def encode(x: jax.Array, num_freqs: int) -> jax.Array:
    """Positional encoding of ``x [..., D]``; ``num_freqs = 0`` returns ``x`` unchanged."""
    if num_freqs < 0:
        raise ValueError(f"num_freqs must be >= 0, got {num_freqs}")
    if num_freqs == 0:
        return x
    scales = (2.0 ** jnp.arange(num_freqs, dtype=x.dtype)) * jnp.pi
    xb = x[..., None, :] * jnp.broadcast_to(
        scales[:, None], x.shape[:-1] + (num_freqs, x.shape[-1])
    )
    # sin and cos through one sin call: cos(a) = sin(a + pi/2).
    both = jnp.sin(jnp.concatenate([xb, xb + 0.5 * jnp.pi], axis=-1))
    return jnp.concatenate([x, both.reshape(*x.shape[:-1], -1)], axis=-1)
