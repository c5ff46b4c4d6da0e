"""Tiny built-in scenes with cached exact renders, for convergence tests on a CPU.

Each scene is a few primitives in the box ``[-1, 1]^3`` seen by a 32 x 32 orbit rig. Its
training and test views are rendered once by the exact solver (:func:`nerfvol.scenes.solve`,
float64) and cached twice: in memory (per process) and on disk under
``$NERFVOL_CACHE/testing`` (default ``~/.cache/nerfvol/testing``), keyed by the scene's
parameters, its rig and the solver's source, so a changed solver never serves a stale image.

- ``"spheres"``: three overlapping spheres of moderate density (sigma 4..8), three colours.
- ``"blobs"``: two Gaussian blobs (smooth density, non-zero at the box faces).
- ``"mixed"``: a box, a sphere and a blob.

On each, the example field of ``examples/test_my_field.py`` (a 32^3 trilinear voxel grid,
Adam 0.05 -> 0.005, 512 rays x 32 samples a step) trains past 30 dB in a few hundred steps
(measured, test-view PSNR after 200 / 300 steps: spheres 32.2 / 33.2 dB, blobs 30.3 / 31.3,
mixed 33.0 / 34.1); its first 50 steps already reach 26-29 dB.

``TinyScene`` holds the scene, the training rays (``origins, directions, colors [N, 3]``,
rays that miss the box dropped) and the test views (``color [V, H, W, 3]``, ``opacity``,
``depth [V, H, W]``, their ``poses``) as float32 / float64 numpy arrays.
"""

from __future__ import annotations

import functools
import hashlib
import os
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nerfvol.scenes import Box, GaussianBlob, Rig, Scene, Sphere

__all__ = [
    "SCENES",
    "TinyScene",
    "as_tiny_scene",
    "cache_dir",
    "exact_views",
    "one_sphere",
    "scene_names",
    "tiny_config",
    "tiny_scene",
]

_RIG = Rig(train=8, val=0, test=2, width=32, height=32, fov_x_deg=45.0, radius=3.2)
_BOUNDS = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))


def _spheres() -> Scene:
    return Scene(
        [
            Sphere((0.25, 0.0, 0.0), 0.5, 8.0, (0.9, 0.3, 0.2)),
            Sphere((-0.35, 0.2, 0.1), 0.4, 6.0, (0.2, 0.7, 0.3)),
            Sphere((0.0, -0.35, -0.2), 0.35, 4.0, (0.2, 0.3, 0.9)),
        ],
        background=(0.1, 0.1, 0.1),
        bounds=_BOUNDS,
        rig=_RIG,
        name="spheres",
    )


def _blobs() -> Scene:
    return Scene(
        [
            GaussianBlob((0.2, 0.0, 0.0), (0.45, 0.4, 0.5), 6.0, (1.0, 0.5, 0.2)),
            GaussianBlob((-0.35, 0.25, 0.15), (0.3, 0.35, 0.25), 8.0, (0.1, 0.3, 1.0)),
        ],
        background=(0.2, 0.2, 0.2),
        bounds=_BOUNDS,
        rig=_RIG,
        name="blobs",
    )


def _mixed() -> Scene:
    return Scene(
        [
            Box((-0.3, -0.3, -0.3), (0.35, 0.3, 0.4), 5.0, (0.8, 0.8, 0.2)),
            Sphere((0.35, 0.2, 0.1), 0.35, 7.0, (0.9, 0.2, 0.5)),
            GaussianBlob((-0.2, 0.4, -0.2), (0.3, 0.3, 0.3), 6.0, (0.2, 0.6, 0.9)),
        ],
        background=(0.05, 0.05, 0.15),
        bounds=_BOUNDS,
        rig=_RIG,
        name="mixed",
    )


SCENES = {"spheres": _spheres, "blobs": _blobs, "mixed": _mixed}


@functools.cache
def one_sphere(test: int = 1) -> Scene:
    """The smallest training scene of nerfvol's own tests: one sphere (radius 0.6, sigma 5) in
    ``[-1, 1]^3`` on a dark background, a 12 x 12 rig of 3 training and ``test`` test views.
    The same object on every call (so :func:`exact_views` renders it once)."""
    return Scene(
        primitives=[Sphere((0.0, 0.0, 0.0), 0.6, 5.0, (0.8, 0.3, 0.2))],
        background=(0.1, 0.1, 0.1),
        bounds=_BOUNDS,
        rig=Rig(train=3, val=0, test=test, width=12, height=12, fov_x_deg=40.0, radius=3.0),
    )


TINY_OVERRIDES = (  # a field and step small enough to train :func:`one_sphere` in seconds
    "field.encoding=frequency",
    "field.width=16",
    "field.depth=2",
    "field.num_freqs=2",
    "sampling.num_samples=8",
    "train.batch_rays=64",
    "optim.warmup_steps=2",
)


def tiny_config(*overrides: str):
    """``Config()`` with :data:`TINY_OVERRIDES`, then ``overrides``."""
    from nerfvol import config as C

    return C.apply_overrides(C.Config(), [*TINY_OVERRIDES, *overrides])


def scene_names() -> tuple[str, ...]:
    """The names :func:`tiny_scene` accepts."""
    return tuple(SCENES)


@dataclass(frozen=True, eq=False)
class TinyScene:
    """A scene with its exact renders (see the module docstring). Hashable by identity."""

    scene: Scene
    origins: np.ndarray  # [N, 3] float32, training rays that hit the box
    directions: np.ndarray  # [N, 3] float32
    colors: np.ndarray  # [N, 3] float32, exact
    test_poses: np.ndarray  # [V, 4, 4]
    test_color: np.ndarray  # [V, H, W, 3] float64, exact
    test_opacity: np.ndarray  # [V, H, W]
    test_depth: np.ndarray  # [V, H, W], unnormalised expected termination distance

    @property
    def name(self) -> str:
        return self.scene.name


def cache_dir() -> Path:
    """Where exact renders are cached: ``$NERFVOL_CACHE/testing``."""
    root = Path(os.environ.get("NERFVOL_CACHE") or Path.home() / ".cache" / "nerfvol")
    return root / "testing"


def _key(scene: Scene) -> str:
    """Scene parameters, rig and the solver's source: a changed solver is a new key."""
    from nerfvol.scenes import primitives, solver

    h = hashlib.sha256(repr((scene.primitives, scene.background, scene.bounds, scene.rig)).encode())
    for mod in (solver, primitives):
        h.update(Path(mod.__file__).read_bytes())
    return f"{scene.name}-{h.hexdigest()[:16]}"


@functools.cache
def exact_views(scene: Scene, split: str = "train") -> types.SimpleNamespace:
    """The exact renders of one split of ``scene``'s rig (memoised per scene object).

    A namespace with ``camera``, ``poses [V, 4, 4]``, ``origins, directions [V, H * W, 3]``
    (float32, as the renderer makes them) and ``color [V, H, W, 3]``, ``opacity``, ``depth
    [V, H, W]`` (float64, :func:`nerfvol.scenes.solve`): what ``nerfvol.train.setup`` takes
    as a split.
    """
    import jax.numpy as jnp

    from nerfvol.rays import camera_rays
    from nerfvol.scenes import solve

    cam = scene.rig.camera()
    poses = scene.rig.poses(split)
    rays = [camera_rays(cam, jnp.asarray(p, jnp.float32)) for p in poses]
    o = np.stack([np.asarray(r.origins).reshape(-1, 3) for r in rays])
    d = np.stack([np.asarray(r.directions).reshape(-1, 3) for r in rays])
    gt = solve(scene, o, d)
    shape = (len(poses), cam.height, cam.width)
    return types.SimpleNamespace(
        camera=cam,
        poses=poses,
        origins=o,
        directions=d,
        color=np.asarray(gt.color).reshape(shape + (3,)),
        opacity=np.asarray(gt.opacity).reshape(shape),
        depth=np.asarray(gt.depth).reshape(shape),
    )


def _render(scene: Scene) -> dict:
    from nerfvol.rays import intersect_box

    train, test = exact_views(scene, "train"), exact_views(scene, "test")
    o, d = train.origins.reshape(-1, 3), train.directions.reshape(-1, 3)
    hit = np.asarray(intersect_box(o, d, *scene.bounds)[2])
    return dict(
        origins=o[hit],
        directions=d[hit],
        colors=train.color.reshape(-1, 3)[hit],
        test_poses=test.poses,
        test_color=test.color,
        test_opacity=test.opacity,
        test_depth=test.depth,
    )


def _load_or_render(scene: Scene) -> dict:
    path = cache_dir() / f"{_key(scene)}.npz"
    if path.exists():
        with np.load(path) as f:
            return dict(f)
    arrays = _render(scene)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)  # atomic: a concurrent reader sees the whole file or none
    return arrays


def as_tiny_scene(scene) -> TinyScene:
    """``scene`` as a :class:`TinyScene`: a built-in name, a TinyScene, or any
    :class:`nerfvol.scenes.Scene` (rendered exactly from its own rig, memoised, not cached on
    disk; keep its rig small)."""
    if isinstance(scene, TinyScene):
        return scene
    if isinstance(scene, str):
        return tiny_scene(scene)
    if isinstance(scene, Scene):
        return _tiny(scene, _render(scene))
    raise TypeError(f"expected a tiny scene's name, a TinyScene or a Scene, got {type(scene)}")


@functools.cache
def tiny_scene(name: str = "spheres") -> TinyScene:
    """The built-in scene ``name`` (see :func:`scene_names`) with its exact renders."""
    if name not in SCENES:
        raise ValueError(f"unknown tiny scene {name!r}; allowed: {', '.join(SCENES)}")
    scene = SCENES[name]()
    return _tiny(scene, _load_or_render(scene))


def _tiny(scene: Scene, a: dict) -> TinyScene:
    f32 = {k: np.asarray(a[k], np.float32) for k in ("origins", "directions", "colors")}
    return TinyScene(
        scene,
        **f32,
        test_poses=a["test_poses"],
        test_color=a["test_color"],
        test_opacity=a["test_opacity"],
        test_depth=a["test_depth"],
    )
