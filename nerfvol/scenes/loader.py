"""Scene files (TOML) -> ``Scene``. Every mistake is a ``SceneError`` naming file and key.

Format (all lengths in world units, densities in 1/length, colours linear RGB in [0, 1]:
the trained field's colour output is a sigmoid, so radiance above 1 could never be learned,
and the 8-bit images store ``clip(color, 0, 1)``)::

    name = "default"                      # optional, defaults to the file stem
    description = "..."                   # optional
    background = [0.02, 0.02, 0.03]       # radiance behind the bounds

    [bounds]                              # axis-aligned box holding all the density
    min = [-1.5, -1.5, -1.5]
    max = [1.5, 1.5, 1.5]

    [requirements]
    isotropic = true                      # no view-dependent radiance

    [rig]                                 # orbit cameras looking at `target`
    train = 24                            # views per split (train and test >= 1, val >= 0)
    val = 4
    test = 8
    width = 64
    height = 64
    fov_x_deg = 40.0
    radius = 4.0
    elevation_deg = [10.0, 60.0]
    target = [0, 0, 0]

    [[primitive]]
    kind = "sphere"                       # sphere | box | ellipsoid | shell | gaussian
    center = [0, 0, 0]
    radius = 0.5
    sigma = 10.0
    color = [1.0, 0.3, 0.2]

Per kind: ``sphere`` (center, radius), ``box`` (center, size), ``ellipsoid`` (center, radii,
rotation_deg), ``shell`` (center, inner_radius, outer_radius), ``gaussian`` (center, std or
covariance, rotation_deg; ``sigma`` is the peak density). All take sigma, color and an
optional label ``name``. ``rotation_deg = [rx, ry, rz]`` means ``Rz @ Ry @ Rx``. The keys of
each kind, and how they are read, belong to the kind (``primitives.KINDS``, ``from_toml``).
"""

from __future__ import annotations

import difflib
import hashlib
import math
import tomllib
from pathlib import Path

from nerfvol.scenes import primitives as P
from nerfvol.scenes.scene import Requirements, Rig, Scene


class SceneError(ValueError):
    """A scene file is missing, unreadable or invalid. The message names file and key."""


_TOP = ("name", "description", "background", "bounds", "requirements", "rig", "primitive")
_COMMON = ("kind", "name", "sigma", "color")
_OPTIONAL = {"name"}  # each kind's own keys, and which it may omit, come from the kind
_RIG_INT = ("train", "val", "test", "width", "height")
_RIG_FLOAT = ("fov_x_deg", "radius")
_RIG_MAX = {"train": 10_000, "val": 10_000, "test": 10_000, "width": 8192, "height": 8192}
_RIG = (*_RIG_INT, *_RIG_FLOAT, "elevation_deg", "target")


class _Ctx:
    def __init__(self, path: str):
        self.path = path

    def fail(self, where: str, msg: str):
        raise SceneError(f"{self.path}: {where}: {msg}" if where else f"{self.path}: {msg}")

    def keys(self, where: str, table: dict, allowed, required=()):
        for k in table:
            if k not in allowed:
                hint = difflib.get_close_matches(k, allowed, n=1)
                extra = f" (did you mean '{hint[0]}'?)" if hint else ""
                self.fail(where, f"unknown key '{k}'{extra}; allowed: {', '.join(allowed)}")
        for k in required:
            if k not in table:
                self.fail(where, f"missing key '{k}'")

    def number(self, where: str, key: str, v, *, positive=False, nonneg=False, unit=False) -> float:
        # An int too large for a float (TOML allows 64-bit integers; Python any size) is not
        # a finite number either: float() would raise OverflowError, not say which key.
        finite = isinstance(v, float) and math.isfinite(v)
        finite = finite or (isinstance(v, int) and not isinstance(v, bool) and abs(v) < 2**1000)
        if not finite:
            self.fail(where, f"'{key}' must be a finite number, got {_short(v)}")
        if positive and not v > 0:
            self.fail(where, f"'{key}' must be > 0, got {v!r}")
        if nonneg and not v >= 0:
            self.fail(where, f"'{key}' must be >= 0, got {v!r}")
        if unit and not 0 <= v <= 1:
            self.fail(
                where,
                f"'{key}' must be in [0, 1] (linear radiance; the field's sigmoid colour cannot "
                f"learn values above 1), got {v!r}",
            )
        return float(v)

    def integer(self, where: str, key: str, v, *, minimum=0, maximum=None, why="") -> int:
        if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
            self.fail(where, f"'{key}' must be an integer >= {minimum}{why}, got {_short(v)}")
        if maximum is not None and v > maximum:
            self.fail(where, f"'{key}' must be an integer <= {maximum}, got {_short(v)}")
        return int(v)

    def vec(self, where: str, key: str, v, n=3, *, scalar=False, **checks):
        if scalar and isinstance(v, int | float) and not isinstance(v, bool):
            v = [v] * n
        if not isinstance(v, list) or len(v) != n:
            shape = f"a number or a list of {n} numbers" if scalar else f"a list of {n} numbers"
            self.fail(where, f"'{key}' must be {shape}, got {_short(v)}")
        return tuple(self.number(where, key, x, **checks) for x in v)


def _short(v) -> str:
    """``repr(v)``, cut to a readable length (a fuzzed value can be huge)."""
    r = repr(v)
    return r if len(r) <= 80 else r[:77] + "..."


def _primitive(ctx: _Ctx, i: int, t) -> P.Primitive:
    where = f"primitive[{i}]"
    if not isinstance(t, dict):
        ctx.fail(where, "must be a table ([[primitive]])")
    kind = t.get("kind")
    if not isinstance(kind, str) or kind not in P.KINDS:
        hint = difflib.get_close_matches(str(kind), list(P.KINDS), n=1)
        extra = f" (did you mean '{hint[0]}'?)" if hint else ""
        ctx.fail(where, f"'kind' must be one of {', '.join(P.KINDS)}; got {kind!r}{extra}")
    where = f"primitive[{i}] ({kind})"
    cls = P.KINDS[kind]
    allowed = (*_COMMON[:1], *cls.toml_keys, *_COMMON[1:])
    required = [k for k in allowed if k not in _OPTIONAL and k not in cls.toml_optional]
    ctx.keys(where, t, allowed, required)
    sigma = ctx.number(where, "sigma", t["sigma"], positive=True)
    color = ctx.vec(where, "color", t["color"], unit=True)
    center = ctx.vec(where, "center", t["center"])
    rot = P._IDENTITY
    if "rotation_deg" in t:
        rot = P.as_matrix3(P.euler_xyz(ctx.vec(where, "rotation_deg", t["rotation_deg"])))
    return cls.from_toml(ctx, where, t, center, sigma, color, rot)


def _bounds(ctx: _Ctx, data: dict):
    b = data["bounds"]
    if not isinstance(b, dict):
        ctx.fail("bounds", "must be a table with 'min' and 'max'")
    ctx.keys("bounds", b, ("min", "max"), ("min", "max"))
    lo, hi = ctx.vec("bounds", "min", b["min"]), ctx.vec("bounds", "max", b["max"])
    if not all(x < y for x, y in zip(lo, hi, strict=True)):
        ctx.fail("bounds", f"'min' {lo} must be < 'max' {hi} in every coordinate")
    return lo, hi


def _requirements(ctx: _Ctx, data: dict) -> Requirements:
    r = data.get("requirements", {})
    if not isinstance(r, dict):
        ctx.fail("requirements", "must be a table")
    ctx.keys("requirements", r, ("isotropic",))
    iso = r.get("isotropic", True)
    if not isinstance(iso, bool):
        ctx.fail("requirements", f"'isotropic' must be true or false, got {iso!r}")
    return Requirements(isotropic=iso)


def _rig(ctx: _Ctx, data: dict) -> Rig:
    rig_t = data.get("rig", {})
    if not isinstance(rig_t, dict):
        ctx.fail("rig", "must be a table")
    ctx.keys("rig", rig_t, _RIG)
    kw = {}
    for k in _RIG_INT:
        if k in rig_t:
            kw[k] = ctx.integer(
                "rig",
                k,
                rig_t[k],
                minimum=0 if k == "val" else 1,
                maximum=_RIG_MAX[k],
                why=" (the main job evaluates on the test views)" if k == "test" else "",
            )
    for k in _RIG_FLOAT:
        if k in rig_t:
            kw[k] = ctx.number("rig", k, rig_t[k], positive=True)
    if "fov_x_deg" in kw and not kw["fov_x_deg"] < 180:
        ctx.fail("rig", f"'fov_x_deg' must be in (0, 180), got {kw['fov_x_deg']}")
    if "elevation_deg" in rig_t:
        el = ctx.vec("rig", "elevation_deg", rig_t["elevation_deg"], n=2)
        if not -90 <= el[0] <= el[1] <= 90:
            ctx.fail(
                "rig",
                f"'elevation_deg' must be [lo, hi] with -90 <= lo <= hi <= 90, got {list(el)}",
            )
        kw["elevation_deg"] = el
    if "target" in rig_t:
        kw["target"] = ctx.vec("rig", "target", rig_t["target"])
    return Rig(**kw)


def _check_inside(ctx: _Ctx, prims, lo, hi) -> None:
    """All density inside the bounds: a hard primitive's box, a soft one's centre."""
    for i, p in enumerate(prims):
        if p.hard:
            a, z = p.aabb()
            if any(a[k] < lo[k] - 1e-12 or z[k] > hi[k] + 1e-12 for k in range(3)):
                ctx.fail(
                    f"primitive[{i}]",
                    f"extends outside the bounds ({[round(float(x), 4) for x in a]} .. "
                    f"{[round(float(x), 4) for x in z]} vs {list(lo)} .. {list(hi)}); "
                    "all density must lie inside the bounds",
                )
        elif not all(lo[k] <= p.center[k] <= hi[k] for k in range(3)):
            ctx.fail(f"primitive[{i}]", f"{p.kind} center {p.center} is outside the bounds")


def parse_scene(data: dict, path: str = "<scene>", content_hash: str | None = None) -> Scene:
    """Build a ``Scene`` from parsed TOML ``data``; ``path`` is used in error messages."""
    ctx = _Ctx(path)
    ctx.keys("", data, _TOP, ("bounds", "primitive"))
    name = data.get("name", Path(path).stem)
    if not isinstance(name, str) or not name:
        ctx.fail("name", f"must be a non-empty string, got {name!r}")
    description = data.get("description", "")
    if not isinstance(description, str):
        ctx.fail("description", "must be a string")
    background = ctx.vec(
        "background", "background", data.get("background", [0.0, 0.0, 0.0]), unit=True
    )
    lo, hi = _bounds(ctx, data)
    requirements = _requirements(ctx, data)
    rig = _rig(ctx, data)
    prims_t = data["primitive"]
    if not isinstance(prims_t, list) or not prims_t:
        ctx.fail("primitive", "must be a non-empty array of tables ([[primitive]])")
    prims = [_primitive(ctx, i, t) for i, t in enumerate(prims_t)]
    _check_inside(ctx, prims, lo, hi)
    # The cameras must see the bounds from outside.
    corners = [abs(c - t) for c, t in zip(hi, rig.target, strict=True)]
    corners = [max(x, abs(m - t)) for x, m, t in zip(corners, lo, rig.target, strict=True)]
    if rig.radius <= math.sqrt(sum(c * c for c in corners)):
        ctx.fail("rig", f"'radius' {rig.radius} puts cameras inside the bounds box")
    return Scene(
        tuple(prims),
        background=background,
        bounds=(lo, hi),
        requirements=requirements,
        rig=rig,
        name=name,
        description=description,
        source=str(path),
        content_hash=content_hash,
    )


def load_scene(path: str | Path) -> Scene:
    """Read and validate a TOML scene file. Raises ``SceneError`` (only) on any problem."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise SceneError(f"{path}: scene file not found") from None
    except OSError as e:
        raise SceneError(f"{path}: cannot read scene file: {e.strerror or e}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise SceneError(f"{path}: not a UTF-8 text file") from None
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{path}: invalid TOML: {e}") from None
    return parse_scene(data, str(path), hashlib.sha256(raw).hexdigest())


def scene_files(directory: str | Path = "synthetic_scenes") -> list[Path]:
    """The ``*.toml`` scene files of a directory, sorted by name."""
    return sorted(Path(directory).glob("*.toml"))
