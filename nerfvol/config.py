"""Training configuration: one small frozen dataclass per concern, read from TOML.

``Config()`` *is* the main job's configuration (``python scripts/train.py``: the grid-encoded
field sized by the data, 32 samples per ray with "auto" empty-space skipping, 2500 steps);
``configs/default.toml`` states nothing else, and every preset in ``configs/`` says only how it
differs.

A config file has one table per concern (``[scene]`` or ``[data]``, ``[sampling]``,
``[field]``, ``[optim]``, ``[loss]``, ``[train]``, ``[eval]``); every key is optional and
defaults to the dataclass field. Command-line overrides use dotted keys: ``--set
sampling.num_fine=64``. An unknown key fails with the key's name and the closest valid keys;
an out-of-range value fails with the allowed range; a key set away from its default that has
no effect under the chosen field or sampler (``unused_keys``: another encoding's keys, the
skipping keys without skipping, ``num_dir_freqs`` without a view branch) fails when the run
is resolved (``nerfvol.resolve``), saying why.

Values spelled ``"auto"`` are derived from the scene file's declared requirements when the
run starts (see ``nerfvol.resolve``): a scene that declares ``isotropic = true`` gets no
view-direction branch, a scene with bounds is sampled only inside them. ``[data] path = "DIR"``
trains on a Blender-format folder instead of ``[scene] file`` (see ``DataConfig``).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import tomllib
from pathlib import Path
from typing import Any

from nerfvol.composite import RULES
from nerfvol.field import FieldConfig, spec
from nerfvol.sampling import PLACEMENTS


class ConfigError(ValueError):
    """A bad config file, key or value; the message says what is allowed."""


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    file: str = spec("synthetic_scenes/default.toml", doc="scene TOML file")
    resolution: int = spec(0, range=(0, 4096), doc="image width/height; 0 = the scene rig's")
    train_views: int = spec(
        0,
        range=(0, 100_000),
        doc="training views to render; 0 = the scene rig's (its val and test views stay as "
        "they are: the same test set for any count)",
    )
    cache_dir: str = spec(".cache/datasets", doc="where rendered ground-truth datasets are cached")


def _vector(default, *, n: int = 3, range=None, choices=None, doc=""):
    """A config field holding ``n`` numbers (a TOML array; stored as a tuple of floats) or,
    if ``choices`` are given, one of those strings."""
    return dataclasses.field(
        default=default, metadata={"range": range, "choices": choices, "doc": doc, "vector": n}
    )


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """``[data]``: train on a Blender-format folder (``path``) instead of ``[scene] file``."""

    path: str = spec(
        "",
        doc="Blender-format dataset folder (transforms_{train,val,test}.json + images); "
        "empty = render [scene] file",
    )
    downscale: int = spec(
        1, range=(1, 64), doc="average k x k pixel blocks (k must divide the image size)"
    )
    background: str | tuple = _vector(
        "auto",
        range=(0.0, 1.0),
        choices=("auto",),
        doc="[r, g, b] (linear) that RGBA images are composited onto and empty rays render; "
        "auto = the dataset's own entry (nerfvol's), else white",
    )
    isotropic: bool | str = spec(
        "auto",
        choices=("auto", True, False),
        doc="no view-dependent radiance; auto = the dataset's meta.json (nerfvol's), else false",
    )
    bounds: str = spec(
        "auto",
        choices=("auto", "cameras", "box"),
        doc="the box sampled: auto = the dataset's own entry (nerfvol's), else cameras; cameras "
        "= the region every training camera sees, padded; box = box_min .. box_max",
    )
    box_min: tuple = _vector((0.0, 0.0, 0.0), range=(-1e6, 1e6), doc="bounds = box: min corner")
    box_max: tuple = _vector((0.0, 0.0, 0.0), range=(-1e6, 1e6), doc="bounds = box: max corner")
    pad: float = spec(
        0.1, range=(0.0, 10.0), doc="bounds = cameras: move each side out by pad x the extent"
    )


@dataclasses.dataclass(frozen=True)
class SamplingConfig:
    num_samples: int = spec(32, range=(1, 4096), doc="samples per ray (coarse pass)")
    num_fine: int = spec(0, range=(0, 4096), doc="hierarchical fine samples; 0 = single pass")
    rule: str = spec("constant", choices=RULES, doc="quadrature rule")
    placement: str = spec(
        "jitter",
        choices=PLACEMENTS,
        doc="sample placement in each interval; jitter at training time, midpoint at evaluation",
    )
    bounds: str = spec(
        "auto",
        choices=("auto", "box", "global"),
        doc="per-ray near/far from the scene box, or one global near/far",
    )
    near: float = spec(0.0, range=(0.0, 1e6), doc="global near (bounds = global); 0 = derived")
    far: float = spec(0.0, range=(0.0, 1e6), doc="global far (bounds = global); 0 = derived")
    skip: str = spec(
        "auto",
        choices=("auto", "grid", "none"),
        doc="empty-space skipping with a learned occupancy grid (box bounds, constant rule, "
        "single pass); auto = on where it applies and the scene has no faint matter it would "
        "drop (on for the default scene; off for fog and blobs): see nerfvol.resolve",
    )
    skip_candidates: int = spec(
        0,
        range=(0, 8192),
        doc="with skipping: fine candidate steps per ray, of which num_samples are evaluated; "
        "0 = 4 x num_samples",
    )
    skip_packing: str = spec(
        "ray",
        choices=("ray", "batch"),
        doc="with skipping: num_samples per ray (first occupied candidates), or one packed "
        "budget of num_samples x batch_rays for the batch",
    )
    grid_resolution: int = spec(32, range=(1, 512), doc="occupancy grid cells per axis")
    grid_threshold: float = spec(
        0.01, range=(0.0, 0.999), doc="occupied when one candidate step's opacity exceeds this"
    )
    grid_update_every: int = spec(16, range=(1, 10**6), doc="grid update period in steps")
    grid_warmup: int = spec(
        64, range=(0, 10**8), doc="steps during which every grid cell counts as occupied"
    )
    grid_decay: float = spec(0.95, range=(0.0, 1.0), doc="running-max decay per grid update")

    # The keys that only act when the run skips empty space.
    SKIP_KEYS = (
        "skip_candidates",
        "skip_packing",
        "grid_resolution",
        "grid_threshold",
        "grid_update_every",
        "grid_warmup",
        "grid_decay",
    )

    def unused_keys(self, skipping_possible: bool, defaults=None) -> list[str]:
        """One line for each skipping key set away from its default (``defaults``, a
        ``SamplingConfig``; the class's own by default) when the run cannot skip (``skip =
        "none"``, or a sampler skipping does not apply to: ``skipping_possible``)."""
        if skipping_possible:
            return []
        why = (
            'sampling.skip = "none"'
            if self.skip == "none"
            else 'skipping needs box bounds, rule = "constant" and num_fine = 0'
        )
        defaults = defaults or SamplingConfig()
        return [
            f"sampling.{k} = {getattr(self, k)!r} has no effect: no empty-space skipping "
            f"({why}); remove it"
            for k in self.SKIP_KEYS
            if getattr(self, k) != getattr(defaults, k)
        ]


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: float = spec(
        0.0,
        range=(0.0, 1.0),
        doc="peak Adam learning rate; 0 = the field's own (4e-2 for the grid field, whose "
        "tables train at grid_lr_scale times it; 1e-2 for the frequency MLP)",
    )
    lr_final: float = spec(5e-4, range=(0.0, 1.0), doc="learning rate at the last step")
    warmup_steps: int = spec(100, range=(0, 10**7))
    grad_clip: float = spec(1.0, range=(0.0, 1e6), doc="global-norm clip; 0 = off")
    b1: float = spec(0.9, range=(0.0, 1.0))
    b2: float = spec(0.99, range=(0.0, 1.0))
    update: str = spec(
        "fused",
        choices=("fused", "optax"),
        doc="grid fields: fused = the step updates the parameters itself, the tables in one "
        "pass of the CPU kernel (nerfvol.optim); optax = optax.chain(clip, multi_transform of "
        "two adam), the same arithmetic",
    )


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """``[loss]``: the weight of each training-loss term (``nerfvol.losses``); 0 = off."""

    color: float = spec(
        0.0,
        range=(0.0, 1e6),
        doc="squared colour error on the fixed background (both passes when hierarchical)",
    )
    random_background: float = spec(
        1.0,
        range=(0.0, 1e6),
        doc="squared colour error on a random background per ray (needs the pixels' alpha; "
        "data without alpha trains this weight on the fixed background instead)",
    )
    opacity: float = spec(
        0.0, range=(0.0, 1e6), doc="squared error of the opacity against the pixels' alpha"
    )
    distortion: float | str = spec(
        "auto",
        range=(0.0, 1e6),
        choices=("auto",),
        doc="mip-NeRF 360 distortion of each ray's weights (per length); auto = "
        "SURFACE_DISTORTION (0.01) where the training data shows opaque surfaces only "
        "(nerfvol.data.opaque_surfaces: no pixel part-transparent off the edges), else 0",
    )


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    steps: int = spec(2500, range=(1, 10**8))
    max_seconds: float = spec(
        0.0, range=(0.0, 1e9), doc="stop after this much training time; 0 = no limit"
    )
    batch_rays: int = spec(1024, range=(1, 2**22))
    seed: int = spec(0, range=(0, 2**31 - 1))
    log_every: int = spec(50, range=(1, 10**8))
    eval_every: int = spec(
        500, range=(0, 10**8), doc="held-out evaluation period; 0 = only at the end"
    )
    eval_every_seconds: float = spec(
        2.5,
        range=(0.0, 1e9),
        doc="also evaluate every this many seconds of training (time-to-PSNR); 0 = off",
    )
    checkpoint_every: int = spec(500, range=(0, 10**8), doc="0 = only at the end")
    out_dir: str = spec("runs")
    compile_cache: bool = spec(
        True,
        doc="keep compiled programs on disk for the next run (nerfvol.compile_cache; "
        "NERFVOL_COMPILE_CACHE=0 also turns it off)",
    )
    name: str = spec(
        "",
        doc="run folder name under out_dir; empty = the config file's name (scripts/train.py), else the scene's name",
    )


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    chunk: int = spec(
        4096, range=(1, 2**22), doc="rays per rendering call (split over the devices)"
    )
    num_views: int = spec(0, range=(0, 10**6), doc="test views to evaluate; 0 = all")
    periodic_views: int = spec(2, range=(1, 10**6), doc="test views used by periodic evaluation")
    periodic_pixels: int = spec(
        0,
        range=(0, 2**26),
        doc="periodic evaluation on this many fixed random pixels of all test views instead "
        "of periodic_views whole views (pooled PSNR, no SSIM); 0 = whole views",
    )
    keep_views: int = spec(
        8, range=(0, 10**6), doc="test views whose renders are written as images at the end"
    )
    gif_frames: int = spec(24, range=(0, 720), doc="frames of the orbit GIF; 0 = none")


@dataclasses.dataclass(frozen=True)
class Config:
    """The main job (see the module docstring). ``field`` is the grid-encoded field with
    ``viewdirs = "auto"`` and its levels sized by the data; ``FieldConfig()`` alone is the NeRF
    MLP (positional encoding), a concrete field that ``field.init`` can build directly."""

    scene: SceneConfig = SceneConfig()
    data: DataConfig = DataConfig()
    sampling: SamplingConfig = SamplingConfig()
    field: FieldConfig = FieldConfig(
        viewdirs="auto", encoding="hashgrid", grid_levels=0, grid_max_res=0
    )  # the grid sized by the data (nerfvol.footprint)
    optim: OptimConfig = OptimConfig()
    loss: LossConfig = LossConfig()
    train: TrainConfig = TrainConfig()
    eval: EvalConfig = EvalConfig()


def unused_keys(cfg: Config, skipping_possible: bool) -> list[str]:
    """Every key of ``cfg`` set away from its default that has no effect on this run, one line
    each saying why (``FieldConfig.unused_keys``, ``SamplingConfig.unused_keys``). A value
    equal to a default (``Config()``'s, or the section dataclass's own: ``field.grid_levels``
    is 0 in the main job, 4 in ``FieldConfig()``) is never reported, so a config read back
    from a run folder (every key written out, by this version or an earlier one) passes.
    ``nerfvol.resolve`` raises a ``ConfigError`` on any (with the field's resolved
    ``viewdirs``). No key acts only with ``num_fine > 0`` today."""
    defaults = Config()
    return cfg.field.unused_keys(defaults.field) + cfg.sampling.unused_keys(
        skipping_possible, defaults.sampling
    )


_SECTION_TYPES = {f.name: type(getattr(Config(), f.name)) for f in dataclasses.fields(Config)}


def _closest(name: str, options) -> str:
    close = difflib.get_close_matches(name, list(options), n=3, cutoff=0.5)
    return f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""


def _short(value) -> str:
    """``repr(value)`` cut to a readable length (a bad value can be huge)."""
    r = repr(value)
    return r if len(r) <= 80 else r[:77] + "..."


def _check_value(where: str, f: dataclasses.Field, value):
    default = f.default
    choices, rng = f.metadata.get("choices"), f.metadata.get("range")
    if f.metadata.get("vector"):
        return _check_vector(where, f.metadata["vector"], choices, rng, value)
    if choices is not None:
        if any(value == c and type(value) is type(c) for c in choices):
            return value
        allowed = ", ".join(json.dumps(c) for c in choices)
        if rng is None:
            raise ConfigError(f"{where}: {value!r} is not allowed; allowed: {allowed}")
        if not isinstance(value, int | float) or isinstance(value, bool):  # a choice or a number
            raise ConfigError(
                f"{where}: {_short(value)} is not allowed; allowed: {allowed} or a number "
                f"{rng[0]} <= value <= {rng[1]}"
            )
        default = 0.0
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if not isinstance(value, int) or isinstance(value, bool):
            raise ConfigError(f"{where}: expected an integer, got {_short(value)}")
    elif isinstance(default, float):
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise ConfigError(f"{where}: expected a number, got {_short(value)}")
        if isinstance(value, int) and abs(value) >= 2**1000:  # TOML ints are unbounded here
            raise ConfigError(f"{where}: {_short(value)} is too large for a float")
        value = float(value)
        if value != value:
            raise ConfigError(f"{where}: NaN is not allowed")
    elif isinstance(default, str) and not isinstance(value, str):
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    if rng is not None and not (rng[0] <= value <= rng[1]):
        raise ConfigError(
            f"{where}: {_short(value)} is out of range; allowed: {rng[0]} <= value <= {rng[1]}"
        )
    return value


def _check_vector(where: str, n: int, choices, rng, value):
    if isinstance(value, str):
        if choices and value in choices:
            return value
        allowed = " or ".join([f"[{n} numbers]", *(json.dumps(c) for c in choices or ())])
        raise ConfigError(f"{where}: {value!r} is not allowed; allowed: {allowed}")
    ok = isinstance(value, list | tuple) and len(value) == n
    ok = ok and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    if not ok:
        raise ConfigError(f"{where}: expected a list of {n} numbers, got {value!r}")
    value = tuple(float(v) for v in value)
    if any(v != v for v in value):
        raise ConfigError(f"{where}: NaN is not allowed")
    if rng is not None and not all(rng[0] <= v <= rng[1] for v in value):
        raise ConfigError(
            f"{where}: {list(value)} is out of range; allowed: {rng[0]} <= each value <= {rng[1]}"
        )
    return value


def _update_section(section: str, obj, updates: dict, origin: str):
    fields = {f.name: f for f in dataclasses.fields(obj)}
    changes = {}
    for key, value in updates.items():
        if key not in fields:
            raise ConfigError(
                f"{origin}: unknown key '{section}.{key}'{_closest(key, fields)} (valid: {', '.join(fields)})"
            )
        changes[key] = _check_value(f"{origin}: {section}.{key}", fields[key], value)
    return dataclasses.replace(obj, **changes)


def from_dict(data: dict, base: Config | None = None, origin: str = "config") -> Config:
    """A ``Config`` from nested ``{section: {key: value}}``, validated, on top of ``base``."""
    cfg = base or Config()
    for section, values in data.items():
        if section not in _SECTION_TYPES:
            raise ConfigError(
                f"{origin}: unknown section [{section}]{_closest(section, _SECTION_TYPES)} (valid: {', '.join(_SECTION_TYPES)})"
            )
        if not isinstance(values, dict):
            raise ConfigError(f"{origin}: [{section}] must be a table of keys, got {values!r}")
        cfg = dataclasses.replace(
            cfg, **{section: _update_section(section, getattr(cfg, section), values, origin)}
        )
    return cfg


def load(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Read a TOML config file and apply ``section.key=value`` overrides."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except OSError as e:
        raise ConfigError(f"{path}: cannot read config file: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    return apply_overrides(from_dict(data, origin=str(path)), overrides)


def parse_override(text: str) -> tuple[str, str, Any]:
    """``"sampling.num_fine=64"`` -> ``("sampling", "num_fine", 64)`` (value parsed as TOML)."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError(
            f"override {text!r} must look like section.key=value, e.g. sampling.num_fine=64"
        )
    lhs, rhs = text.split("=", 1)
    section, key = lhs.strip().split(".", 1)
    try:
        value = tomllib.loads(f"v = {rhs.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = rhs.strip()  # a bare word: treat as a string
    return section, key, value


def apply_overrides(cfg: Config, overrides) -> Config:
    for text in overrides:
        section, key, value = parse_override(text)
        cfg = from_dict({section: {key: value}}, cfg, origin=f"--set {text}")
    return cfg


def to_dict(cfg: Config) -> dict:
    """Nested plain data, as JSON would give it back (tuples as lists), so that a config read
    back from a checkpoint's metadata compares equal to the live one."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def to_toml(cfg: Config) -> str:
    """The resolved config as TOML (every key written out), for the run folder."""
    lines = []
    for section, values in to_dict(cfg).items():
        lines.append(f"[{section}]")
        for key, value in values.items():
            lines.append(f"{key} = {json.dumps(value)}")
        lines.append("")
    return "\n".join(lines)
