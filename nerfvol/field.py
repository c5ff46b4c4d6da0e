"""A small MLP radiance field: ``init(key, cfg) -> params`` and ``apply(params, x, d=None)``.

``x [..., 3]`` are positions in the *normalised* scene box, [-1, 1]^3 (``NeuralField`` is the
same field in world units: it maps the scene's bounding box there), ``d [..., 3]`` unit view
directions. ``apply`` returns ``(sigma [...], rgb [..., 3])``: density in 1/world-length
(``>= 0``) and linear radiance in [0, 1].

Architecture: an encoding of x -> a trunk of dense layers of ``width`` (ReLU) -> a linear
density head and either

- a colour head straight from the trunk (isotropic emission: no view input at all), or, when
  ``cfg.viewdirs`` is on, a bottleneck concatenated with the encoded direction and one more
  hidden layer of ``width // 2`` (NeRF's view-dependent branch).

The encoding is ``cfg.encoding``, one of ``nerfvol.encoding.ENCODINGS`` (registered there,
once; this module only asks the registry):

- ``"frequency"``: positional encoding with ``num_freqs`` frequencies and a trunk of ``depth``
  layers (the NeRF MLP);
- ``"hashgrid"`` (the main job's): the multiresolution grid of ``nerfvol.encoding``
  (``grid_levels`` levels of ``grid_features`` features from ``grid_min_res`` to
  ``grid_max_res`` cells per axis, hashed levels of ``2^grid_log2_size`` rows) decoded by a
  tiny trunk of ``grid_depth`` layers. Most of the scene lives in the tables; the decoder only
  maps features to density/colour.

Everything the ``apply`` function needs is in the parameter pytree: ``params["encoding"]`` is
an ``EncodingTag`` (a leafless node: the encoding's name and static part), an encoding's own
parameters sit under its ``state_key`` (the grid's ``GridTables`` under ``"grid"``, its level
layout static), and the view branch exists iff its weights do. So ``apply`` takes no config
and cannot disagree with ``init``. (The tag lives in the pytree rather than in ``NeuralField``
so that ``apply(params, x, d)`` works for every caller; having no leaves, it changes no
checkpoint, which stores leaves.)

Density activation: ``numerics.density_activation`` (a shifted softplus: never flat, so no
"dead density" collapse where ReLU outputs 0 everywhere and gradients vanish); the density
head's bias is initialised to ``cfg.density_bias`` (default -1, softplus(-1) ~ 0.31: the one
place the shift lives; the activation is called without its own) so the initial field is a
faint fog through which every sample receives gradient.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from nerfvol.encoding import ENCODINGS, Encoding, EncodingTag, encode, encoded_size
from nerfvol.numerics import color_activation, density_activation


def spec(default, *, range=None, choices=None, doc=""):
    """A config field with its allowed ``range`` or ``choices`` and a one-line ``doc``.

    The metadata is read by ``nerfvol.config`` to validate TOML values; it lives with the
    dataclass it describes so that a field's shape and its config keys are one definition.
    """
    return dataclasses.field(
        default=default, metadata={"range": range, "choices": choices, "doc": doc}
    )


@dataclasses.dataclass(frozen=True)
class FieldConfig:
    """Shape of the field, and the ``[field]`` section of a training config.

    ``viewdirs = "auto"`` (the training config's default) is decided from the scene by
    ``nerfvol.resolve`` (no view branch for an isotropic scene); ``init`` needs a bool.
    """

    width: int = spec(64, range=(1, 4096), doc="hidden width of the MLP")
    depth: int = spec(4, range=(1, 32), doc="hidden layers of the MLP")
    num_freqs: int = spec(6, range=(0, 24), doc="positional-encoding frequencies for positions")
    viewdirs: bool | str = spec(
        False,
        choices=("auto", True, False),
        doc="view-direction branch; auto = off for isotropic scenes",
    )
    num_dir_freqs: int = spec(
        4, range=(0, 16), doc="positional-encoding frequencies for directions"
    )
    density_bias: float = spec(
        -1.0, range=(-20.0, 20.0), doc="initial density-head bias (softplus(-1) ~ 0.31)"
    )
    encoding: str = spec(
        "frequency",
        choices=tuple(ENCODINGS),
        doc="position encoding: frequency (NeRF PE + depth-layer MLP) or hashgrid (tables + tiny MLP)",
    )
    grid_levels: int = spec(
        4, range=(0, 32), doc="hashgrid: resolution levels; 0 = sized by the data (footprint)"
    )
    grid_features: int = spec(2, range=(1, 16), doc="hashgrid: features per level")
    grid_min_res: int = spec(8, range=(1, 2**16), doc="hashgrid: cells per axis, coarsest level")
    grid_max_res: int = spec(
        64,
        range=(0, 2**16),
        doc="hashgrid: cells per axis, finest level; 0 = one cell per pixel footprint (footprint)",
    )
    grid_log2_size: int = spec(
        15, range=(4, 24), doc="hashgrid: log2 of a hashed level's rows (denser levels fit)"
    )
    grid_depth: int = spec(1, range=(1, 32), doc="hashgrid: hidden layers of the decoder MLP")
    grid_init_scale: float = spec(
        1e-4, range=(0.0, 1.0), doc="hashgrid: tables start uniform in +-this"
    )
    grid_lr_scale: float = spec(
        10.0, range=(0.0, 1e4), doc="hashgrid: tables' learning rate = optim.lr * this"
    )
    grid_eps: float = spec(
        1e-15, range=(0.0, 1.0), doc="hashgrid: Adam epsilon of the tables (sparse gradients)"
    )

    def unused_keys(self, *defaults: FieldConfig) -> list[str]:
        """One line for each key set away from its defaults (``FieldConfig()``'s and those of
        ``defaults``: a value equal to any of them is never reported) that has no effect on
        this field: another encoding's keys (``Encoding.keys``), ``num_dir_freqs`` without a
        view branch."""
        if self.encoding not in ENCODINGS:
            return []
        refs = [dataclasses.asdict(d) for d in (FieldConfig(), *defaults)]
        mine = set(ENCODINGS[self.encoding].keys)
        readers = {}  # key -> the encodings that read it
        for name, enc in ENCODINGS.items():
            for k in enc.keys:
                readers.setdefault(k, []).append(repr(name))

        def changed(k):
            return all(getattr(self, k) != ref[k] for ref in refs)

        out = [
            f"field.{k} = {getattr(self, k)!r} has no effect with field.encoding = "
            f"{self.encoding!r} (only {' and '.join(readers[k])} reads it); remove it"
            for k in refs[0]  # in the dataclass's order
            if k in readers and k not in mine and changed(k)
        ]
        if self.viewdirs is False and changed("num_dir_freqs"):
            out.append(
                f"field.num_dir_freqs = {self.num_dir_freqs} has no effect: the field has no "
                "view-direction branch (viewdirs = false, or auto on an isotropic scene); "
                "remove it"
            )
        return out


def encoding_of(cfg: FieldConfig) -> Encoding:
    """The registered encoding ``cfg.encoding`` names (a ``ValueError`` listing them if none)."""
    if cfg.encoding not in ENCODINGS:
        raise ValueError(
            f"field.init: unknown encoding {cfg.encoding!r}; allowed: {', '.join(ENCODINGS)}"
        )
    return ENCODINGS[cfg.encoding]


def _dense_init(key, fan_in: int, fan_out: int, dtype) -> dict:
    # He-uniform for ReLU layers; biases 0.
    lim = jnp.sqrt(6.0 / fan_in).astype(dtype)
    w = jax.random.uniform(key, (fan_in, fan_out), dtype, -lim, lim)
    return {"w": w, "b": jnp.zeros((fan_out,), dtype)}


def init(key, cfg: FieldConfig, dtype=jnp.float32) -> dict:
    """Parameters of a fresh field (a pytree of arrays, plus the leafless ``EncodingTag``)."""
    if not isinstance(cfg.viewdirs, bool):
        raise ValueError(
            f"field.init: viewdirs must be True or False, got {cfg.viewdirs!r} "
            '("auto" is decided from the scene by nerfvol.resolve)'
        )
    enc = encoding_of(cfg)
    depth = getattr(cfg, enc.depth_key)
    if cfg.width < 1 or depth < 1:
        raise ValueError(f"field width and depth must be >= 1, got {cfg.width} x {depth}")
    keys = jax.random.split(key, depth + 4)  # the MLP's keys, the same for every encoding
    static, state, fan_in = enc.init(jax.random.fold_in(key, depth + 4), cfg, dtype)
    params = {"encoding": EncodingTag(cfg.encoding, static)}
    if enc.state_key is not None:
        params[enc.state_key] = state
    trunk = []
    for i in range(depth):
        trunk.append(_dense_init(keys[i], fan_in, cfg.width, dtype))
        fan_in = cfg.width
    sigma = _dense_init(keys[depth], cfg.width, 1, dtype)
    sigma["w"] = sigma["w"] * 0.1
    sigma["b"] = jnp.full((1,), cfg.density_bias, dtype)
    params.update(trunk=trunk, sigma=sigma)
    if cfg.viewdirs:
        half = max(1, cfg.width // 2)
        params["bottleneck"] = _dense_init(keys[depth + 1], cfg.width, cfg.width, dtype)
        params["view"] = _dense_init(
            keys[depth + 2], cfg.width + encoded_size(3, cfg.num_dir_freqs), half, dtype
        )
        params["rgb"] = _dense_init(keys[depth + 3], half, 3, dtype)
    else:
        params["rgb"] = _dense_init(keys[depth + 3], cfg.width, 3, dtype)
    return params


def _freqs_from_fan_in(fan_in: int) -> int:
    return (fan_in // 3 - 1) // 2


def _dense(p: dict, h: jax.Array) -> jax.Array:
    y = h @ p["w"]
    return y + jnp.broadcast_to(p["b"], y.shape)


def apply(params: dict, x: jax.Array, d: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Density ``[...]`` and radiance ``[..., 3]`` at normalised positions ``x [..., 3]``."""
    if x.shape[-1:] != (3,):
        raise ValueError(f"field.apply: x must have shape [..., 3], got {x.shape}")
    has_view = "view" in params
    if has_view and d is None:
        raise ValueError("field.apply: this field has a view-direction branch; pass d [..., 3]")
    if has_view and d.shape != x.shape:
        raise ValueError(f"field.apply: d must have the shape of x {x.shape}, got {d.shape}")
    tag = params.get("encoding")
    if not isinstance(tag, EncodingTag) or tag.name not in ENCODINGS:
        raise ValueError(
            f"field.apply: params['encoding'] must name a registered encoding "
            f"({', '.join(ENCODINGS)}), got {tag!r}; make the parameters with field.init"
        )
    enc = ENCODINGS[tag.name]
    h = enc.apply(tag.static, None if enc.state_key is None else params[enc.state_key], x)
    return decode(params, h, d)


def decode(params: dict, h: jax.Array, d: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """The MLP part of :func:`apply`: density and radiance from encoded positions ``h [..., E]``
    (and directions ``d [..., 3]`` for a view branch); ``apply`` checks the shapes."""
    for layer in params["trunk"]:
        h = jax.nn.relu(_dense(layer, h))
    if "view" not in params:
        # Both heads read the same features: one [width, 4] product instead of [width, 1]
        # and [width, 3] (one pass over h forward and backward; benchmarks/hashgrid.json's
        # decoder columns time both forms).
        heads = {k: jnp.concatenate([params["sigma"][k], params["rgb"][k]], -1) for k in "wb"}
        out = _dense(heads, h)
        return density_activation(out[..., 0], bias=0.0), color_activation(out[..., 1:])
    sigma = density_activation(_dense(params["sigma"], h)[..., 0], bias=0.0)  # shift: head bias
    b = _dense(params["bottleneck"], h)
    n_dir = _freqs_from_fan_in(params["view"]["w"].shape[0] - b.shape[-1])
    h = jax.nn.relu(_dense(params["view"], jnp.concatenate([b, encode(d, n_dir)], axis=-1)))
    rgb = color_activation(_dense(params["rgb"], h))
    return sigma, rgb


def is_grid_table(path) -> bool:
    """Whether a leaf's key path (``jax.tree_util`` path) is in an encoding's tables: the
    parameters an ``Encoding`` with ``table_optim`` trains with their own Adam."""
    tables = {e.state_key for e in ENCODINGS.values() if e.table_optim}
    return any(getattr(k, "key", None) in tables for k in path)


def table_optim(cfg: FieldConfig) -> tuple[float, float] | None:
    """``(lr_scale, eps)`` of the tables' own Adam for this field, or None when its encoding
    trains no tables separately (``Encoding.table_optim``)."""
    keys = encoding_of(cfg).table_optim
    return None if keys is None else (getattr(cfg, keys[0]), getattr(cfg, keys[1]))


def num_params(params) -> int:
    """Total number of scalars in a parameter pytree."""
    return sum(int(p.size) for p in jax.tree_util.tree_leaves(params))


@dataclasses.dataclass(frozen=True)
class NeuralField:
    """This module's field in world units: ``NeuralField(box_min, box_max)(params, x, d)``.

    Maps world positions ``x [..., 3]`` affinely onto the normalised box ``[-1, 1]^3`` (the
    scene box ``box_min .. box_max``) and calls :func:`apply`; ``d`` reaches the field only if
    its parameters have a view branch. Hashable (a jit static argument of the renderer).
    """

    box_min: tuple[float, float, float]
    box_max: tuple[float, float, float]

    def __call__(self, params: dict, x: jax.Array, d: jax.Array | None = None):
        lo = jnp.asarray(self.box_min, x.dtype)
        hi = jnp.asarray(self.box_max, x.dtype)
        center, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        xn = (x - jnp.broadcast_to(center, x.shape)) / jnp.broadcast_to(half, x.shape)
        return apply(params, xn, d if "view" in params else None)

    def finest_scale(self, params: dict) -> float:
        """The length (world units) of the field's finest feature, read from ``params``'
        static structure (``Encoding.finest``): the finest grid level's cell (hashgrid: box
        extent / max resolution) or half the period of the highest positional-encoding
        frequency (box extent / 2^num_freqs; the box extent for an encoding without a finest
        scale), on the box's shortest axis."""
        extent = min(hi - lo for lo, hi in zip(self.box_min, self.box_max, strict=True))
        tag = params["encoding"]
        enc = ENCODINGS[tag.name]
        if enc.finest is None:
            return float(extent)
        state = None if enc.state_key is None else params[enc.state_key]
        return float(extent / enc.finest(tag.static, state))
