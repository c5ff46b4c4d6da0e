"""Encodings of positions for a field: positional encoding and a multiresolution grid.

Positional encoding (NeRF, Mildenhall et al. 2020, eq. 4).

``encode(x, num_freqs)`` maps ``x [..., D]`` to ``[..., D * (1 + 2 * num_freqs)]``:
``[x, sin(2^0 pi x), cos(2^0 pi x), ..., sin(2^(L-1) pi x), cos(2^(L-1) pi x)]``
(the identity first, then the sines and cosines grouped by frequency). Inputs are expected in
roughly [-1, 1] (the field maps the scene box there: ``field.NeuralField``), so the lowest
frequency has one period across the box.

>>> encode(jnp.zeros(3), 2).shape
(15,)

Grid encoding (instant-ngp, Mueller et al. 2022): ``init_hashgrid(key, spec) -> GridTables``
and ``hashgrid_encode(grid, x) -> [..., L * F]``; the notation is at the grid section below.

``ENCODINGS`` (at the end) registers both, once: name -> ``Encoding`` (its config keys, init,
apply, where its parameters live and whether they need their own optimiser settings).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Hashable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol import native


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


# ----------------------------------------------------------------------------- grid encoding
#
# Multiresolution grid encoding (Mueller et al. 2022, "Instant neural graphics primitives with
# a multiresolution hash encoding", sec. 3). Level l has ``N_l`` cells per axis (``N_l + 1``
# vertices), the ``N_l`` geometric between ``min_res`` and ``max_res``. Each vertex owns an
# ``F``-vector in a table; a point's feature at level l is the trilinear interpolation of the
# 8 vertices of its cell. Coarse levels whose ``(N_l + 1)^3`` vertices fit in ``T = 2^log2_T``
# rows are stored densely (index ``i + (N+1) (j + (N+1) k)``, no collisions); finer levels
# index their ``T`` rows by the spatial hash ``(i * 1) ^ (j * 2654435761) ^ (k * 805459861)
# mod T`` (eq. 4 of the paper; uint32 arithmetic wraps mod 2^32 and T is a power of two, so
# ``mod T`` is a mask). All levels live in ONE table ``[sum_l rows_l, F]`` (level l's rows
# start at ``offsets[l]``; zero rows pad it to a multiple of ``ROW_ALIGN``): one gather
# forward and one scatter-add backward for all levels.
#
# Positions ``x [..., 3]`` are normalised to the box, [-1, 1]^3. Points outside are CLAMPED
# to the box (the feature of the nearest box point; zero gradient with respect to x across
# the clamp, finite everywhere). Output ``[..., L * F]``, level-major (level 0's F features
# first).

HASH_PRIMES = (1, 2654435761, 805459861)


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """Static description of a grid encoding (hashable: it rides in the parameter pytree's
    structure, so ``hashgrid_encode`` needs nothing but the parameters).

    ``resolutions``: cells per axis of each level, coarse to fine; ``log2_table_size``: a
    level with more than ``2^log2_table_size`` vertices is hashed into that many rows;
    ``features``: F, features per vertex.
    """

    resolutions: tuple[int, ...]
    log2_table_size: int
    features: int

    def __post_init__(self):
        if not self.resolutions or any(int(r) < 1 for r in self.resolutions):
            raise ValueError(f"grid resolutions must be >= 1 cell each, got {self.resolutions}")
        if not 1 <= self.log2_table_size <= 24:
            raise ValueError(f"log2_table_size must be in 1..24, got {self.log2_table_size}")
        if self.features < 1:
            raise ValueError(f"grid features must be >= 1, got {self.features}")
        if max(self.resolutions) > 2**16:
            raise ValueError(
                f"grid resolution above 2^16 cells is not supported: {self.resolutions}"
            )

    @property
    def table_size(self) -> int:
        return 2**self.log2_table_size

    @property
    def dense(self) -> tuple[bool, ...]:
        """Per level: stored densely (all ``(N + 1)^3`` vertices fit in ``table_size`` rows)."""
        return tuple((r + 1) ** 3 <= self.table_size for r in self.resolutions)

    @property
    def rows(self) -> tuple[int, ...]:
        """Table rows of each level."""
        return tuple(
            (r + 1) ** 3 if d else self.table_size
            for r, d in zip(self.resolutions, self.dense, strict=True)
        )

    @property
    def offsets(self) -> tuple[int, ...]:
        """First row of each level in the one table."""
        out, acc = [], 0
        for n in self.rows:
            out.append(acc)
            acc += n
        return tuple(out)

    @property
    def num_rows(self) -> int:
        """The table's rows: the levels' (``sum(rows)``), then zero rows that no level reads up
        to a multiple of ``ROW_ALIGN``, so that the table (and its Adam moments) splits evenly
        over 1, 2, 4, ... 64 devices (``optim.moment_specs``)."""
        return -(-sum(self.rows) // ROW_ALIGN) * ROW_ALIGN

    @property
    def output_size(self) -> int:
        return len(self.resolutions) * self.features


def grid_spec(
    num_levels: int, min_res: int, max_res: int, log2_table_size: int, features: int
) -> GridSpec:
    """Levels geometric between ``min_res`` and ``max_res`` cells per axis (eq. 2-3 of the
    paper: ``N_l = round(min_res * b^l)``, ``b = (max_res / min_res)^(1 / (L - 1))``).

    >>> grid_spec(3, 4, 16, 10, 2).resolutions
    (4, 8, 16)
    """
    if num_levels < 1:
        raise ValueError(f"num_levels must be >= 1, got {num_levels}")
    if not 1 <= min_res <= max_res:
        raise ValueError(f"need 1 <= min_res <= max_res, got min_res={min_res}, max_res={max_res}")
    if num_levels == 1:
        res = (int(max_res),)
    else:
        b = (max_res / min_res) ** (1.0 / (num_levels - 1))
        res = tuple(int(round(min_res * b**i)) for i in range(num_levels))
    return GridSpec(res, int(log2_table_size), int(features))


ROW_ALIGN = 64  # the table's row count is a multiple of this (GridSpec.num_rows)


@dataclasses.dataclass(frozen=True)
class GridTables:
    """The trainable table ``[spec.num_rows, spec.features]`` and its static ``spec``.

    A pytree whose only leaf is ``table`` (``spec`` is static structure): optax, jit and the
    checkpoints see an ordinary array, and ``hashgrid_encode`` cannot disagree with ``init``.
    """

    table: jax.Array
    spec: GridSpec


jax.tree_util.register_dataclass(GridTables, data_fields=["table"], meta_fields=["spec"])


def init_hashgrid(key, spec: GridSpec, scale: float = 1e-4, dtype=jnp.float32) -> GridTables:
    """Tables uniform in ``[-scale, scale]`` (the paper's 1e-4: features start near zero so the
    decoder starts as a function of its biases, and every vertex receives gradient)."""
    if not scale >= 0:
        raise ValueError(f"grid init scale must be >= 0, got {scale}")
    used = sum(spec.rows)  # the padding rows are zeros (the levels' draw whatever the padding)
    table = jax.random.uniform(key, (used, spec.features), dtype, -scale, scale)
    table = jnp.concatenate([table, jnp.zeros((spec.num_rows - used, spec.features), dtype)])
    return GridTables(table, spec)


def hash_vertices(ijk: jax.Array, log2_table_size: int) -> jax.Array:
    """Spatial hash of integer vertex coordinates ``ijk [..., 3]`` to rows in
    ``[0, 2^log2_table_size)``: ``(i * p0) ^ (j * p1) ^ (k * p2) mod 2^log2_table_size``
    with ``HASH_PRIMES`` (uint32 arithmetic; returns int32)."""
    if ijk.shape[-1:] != (3,):
        raise ValueError(f"hash_vertices: ijk must have shape [..., 3], got {ijk.shape}")
    u = ijk.astype(jnp.uint32)
    h = u[..., 0] * jnp.uint32(HASH_PRIMES[0])
    h = h ^ (u[..., 1] * jnp.uint32(HASH_PRIMES[1]))
    h = h ^ (u[..., 2] * jnp.uint32(HASH_PRIMES[2]))
    return (h & jnp.uint32(2**log2_table_size - 1)).astype(jnp.int32)


_CORNERS = np.array([[(c >> a) & 1 for a in range(3)] for c in range(8)], np.int32)  # [8, 3]


def grid_corners(spec: GridSpec, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Rows of the 8 cell corners of ``x [..., 3]`` at every level and their trilinear weights:
    ``(rows [..., L, 8] int32, weights [..., L, 8])``; weights sum to 1 per level."""
    if x.shape[-1:] != (3,):
        raise ValueError(f"hashgrid: x must have shape [..., 3], got {x.shape}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"hashgrid: x must be a float array, got {x.dtype}")
    n_lev = len(spec.resolutions)
    batch = x.shape[:-1]
    res_f = jnp.asarray(spec.resolutions, x.dtype)
    res_i = jnp.asarray(spec.resolutions, jnp.int32)
    u = jnp.clip((x + 1) * 0.5, 0.0, 1.0)  # the clamp: outside points take the face's value
    p = u[..., None, :] * jnp.broadcast_to(res_f[:, None], batch + (n_lev, 3))  # [..., L, 3]
    res_b = jnp.broadcast_to(res_i[:, None], batch + (n_lev, 3))
    # floor, kept inside the last cell so that p = N (x = +1) has frac exactly 1.
    i0 = jnp.clip(jnp.floor(p).astype(jnp.int32), 0, res_b - 1)
    frac = p - i0.astype(x.dtype)  # [..., L, 3] in [0, 1]
    corners = jnp.asarray(_CORNERS)
    ijk = i0[..., None, :] + jnp.broadcast_to(corners, batch + (n_lev, 8, 3))  # [..., L, 8, 3]
    fb = jnp.broadcast_to(frac[..., None, :], ijk.shape)
    w = jnp.prod(
        jnp.where(jnp.broadcast_to(corners == 1, fb.shape), fb, 1 - fb), axis=-1
    )  # [..., L, 8]
    side = jnp.broadcast_to((res_i + 1)[:, None], batch + (n_lev, 8))
    dense_row = ijk[..., 0] + side * (ijk[..., 1] + side * ijk[..., 2])
    hashed_row = hash_vertices(ijk, spec.log2_table_size)
    is_dense = jnp.broadcast_to(jnp.asarray(spec.dense)[:, None], dense_row.shape)
    offsets = jnp.broadcast_to(jnp.asarray(spec.offsets, jnp.int32)[:, None], dense_row.shape)
    rows = jnp.where(is_dense, dense_row, hashed_row) + offsets
    return rows, w


def hashgrid_encode(grid: GridTables, x: jax.Array) -> jax.Array:
    """Grid features ``[..., L * F]`` of positions ``x [..., 3]`` in [-1, 1]^3 (clamped).

    On the CPU with x and the table of one dtype (float32 or float64), a fused C++ kernel
    computes it (all levels in one pass over the points, the reverse pass without atomics:
    :func:`nerfvol.native.fused_hashgrid`); elsewhere, with ``NERFVOL_NATIVE=0`` or inside
    :func:`nerfvol.native.disabled`, pure JAX (``_hashgrid_xla``), with the same results.

    >>> spec = grid_spec(2, 2, 4, 8, 1)
    >>> g = GridTables(jnp.ones((spec.num_rows, 1)), spec)
    >>> hashgrid_encode(g, jnp.zeros((5, 3))).shape
    (5, 2)
    """
    if not isinstance(grid, GridTables):
        raise ValueError(f"hashgrid_encode: grid must be GridTables, got {type(grid).__name__}")
    spec, table = grid.spec, grid.table
    want = (spec.num_rows, spec.features)
    if table.shape != want:
        raise ValueError(
            f"hashgrid_encode: table has shape {table.shape}, its spec needs {want} "
            f"(levels {spec.resolutions}, 2^{spec.log2_table_size} rows per hashed level)"
        )
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"hashgrid_encode: x must be a float array, got {x.dtype}")
    if x.dtype == table.dtype and x.dtype in (jnp.float32, jnp.float64) and native.enabled():
        # The fused CPU kernel (nerfvol/_native/hashgrid.cc; same function, see
        # nerfvol.native.fused_hashgrid); the platform is chosen when the program is lowered.
        fused = functools.partial(native.fused_hashgrid, spec=spec, reference=_hashgrid_xla)
        return jax.lax.platform_dependent(
            table, x, cpu=fused, default=functools.partial(_hashgrid_xla, spec=spec)
        )
    return _hashgrid_xla(table, x, spec)


def _hashgrid_xla(table: jax.Array, x: jax.Array, spec: GridSpec) -> jax.Array:
    """``hashgrid_encode`` in pure JAX (every platform; the fused kernel's reference)."""
    rows, w = grid_corners(spec, x.astype(jnp.result_type(x.dtype, table.dtype)))
    # rows are in range by construction (clipped cells, masked hash); "clip" costs nothing.
    feats = table.at[rows].get(mode="clip")  # [..., L, 8, F]
    # The corner sum as an einsum (a batched dot): on XLA's CPU backend ~10x faster than
    # ``sum(feats * w[..., None], -2)``, whose reduction over a middle axis of 8 is slow.
    out = jnp.einsum("...lcf,...lc->...lf", feats, w.astype(table.dtype))  # [..., L, F]
    return out.reshape(x.shape[:-1] + (spec.output_size,))


# ----------------------------------------------------------------------------- the registry
#
# An encoding is registered once, here; ``nerfvol.field`` builds and applies whichever the
# field config names, and ``nerfvol.train.make_optimizer`` gives its tables their own Adam.
# Adding one: its functions and an ``Encoding`` entry in this file, its config keys in
# ``field.FieldConfig`` (two files, plus its test and README line).


class Encoding(NamedTuple):
    """One position encoding, as the field uses it.

    - ``keys``: the ``FieldConfig`` keys only this encoding reads (under another encoding they
      have no effect, and ``FieldConfig.unused_keys`` reports them); ``depth_key``: the key
      giving the hidden layers of the MLP after it.
    - ``init(key, cfg, dtype) -> (static, state, size)``: ``static`` (hashable: it rides in
      the parameter pytree's structure, see ``EncodingTag``), the trainable ``state`` (a
      pytree, None without parameters) and the output width.
    - ``apply(static, state, x) -> [..., size]`` for positions ``x [..., 3]`` in [-1, 1]^3.
    - ``state_key``: the field parameters' key holding ``state`` (None: no parameters);
      ``table_optim``: the ``FieldConfig`` keys ``(lr_scale, eps)`` of the state's own Adam
      (None: trained with the MLP's).
    - ``finest(static, state) -> float``: how many of its finest features span the box
      [-1, 1] (the grid's finest resolution, ``2^num_freqs`` for the PE; ``NeuralField.
      finest_scale``); None: one.
    - ``lr``: the peak Adam learning rate a field with this encoding trains at when
      ``optim.lr = 0`` (the default; ``nerfvol.train.learning_rate``).
    """

    keys: tuple[str, ...]
    depth_key: str
    init: Callable
    apply: Callable
    state_key: str | None = None
    table_optim: tuple[str, str] | None = None
    finest: Callable | None = None
    lr: float = 1e-2


def _frequency_init(key, cfg, dtype):
    return cfg.num_freqs, None, encoded_size(3, cfg.num_freqs)


def _frequency_apply(num_freqs, state, x):
    return encode(x, num_freqs)


def _frequency_finest(num_freqs, state):
    return 2**num_freqs


def _hashgrid_init(key, cfg, dtype):
    if cfg.grid_levels < 1 or cfg.grid_max_res < 1:
        raise ValueError(
            "field.init: grid_levels / grid_max_res = 0 means sized by the data; decide them "
            "first with nerfvol.footprint.size_field (train.setup does)"
        )
    spec = grid_spec(
        cfg.grid_levels, cfg.grid_min_res, cfg.grid_max_res, cfg.grid_log2_size, cfg.grid_features
    )
    return None, init_hashgrid(key, spec, cfg.grid_init_scale, dtype), spec.output_size


def _hashgrid_apply(static, grid, x):
    return hashgrid_encode(grid, x)


def _hashgrid_finest(static, grid):
    return max(grid.spec.resolutions)


ENCODINGS: dict[str, Encoding] = {
    # NeRF's positional encoding and a trunk of ``depth`` layers: no parameters of its own.
    # Learning rate 1e-2 (the presets in configs/ set their own).
    "frequency": Encoding(
        ("num_freqs", "depth"),
        "depth",
        _frequency_init,
        _frequency_apply,
        finest=_frequency_finest,
    ),
    # The multiresolution grid and a tiny decoder of ``grid_depth`` layers. Learning rate 4e-2
    # for the decoder (the tables: x grid_lr_scale): on the main job it ends at a lower depth
    # error than 1e-2, 2e-2, 3e-2 or 6e-2 in the same steps (benchmarks/views.json, "lr").
    "hashgrid": Encoding(
        (
            "grid_levels",
            "grid_features",
            "grid_min_res",
            "grid_max_res",
            "grid_log2_size",
            "grid_depth",
            "grid_init_scale",
            "grid_lr_scale",
            "grid_eps",
        ),
        "grid_depth",
        _hashgrid_init,
        _hashgrid_apply,
        state_key="grid",
        table_optim=("grid_lr_scale", "grid_eps"),
        finest=_hashgrid_finest,
        lr=4e-2,
    ),
}


@dataclasses.dataclass(frozen=True)
class EncodingTag:
    """Which encoding a field's parameters were made with, and its static part (``Encoding``'s
    ``static``: the PE's frequency count; None for the grid, whose ``GridTables`` carry their
    layout). A pytree node with no leaves: jit, optax and checkpoints (which store leaves) see
    nothing, and ``field.apply`` needs no config."""

    name: str
    static: Hashable = None


jax.tree_util.register_dataclass(EncodingTag, data_fields=[], meta_fields=["name", "static"])
