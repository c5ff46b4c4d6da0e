"""Datasets in the Blender / NeRF-synthetic convention: render, write, read, cache.

Layout of a dataset directory::

    transforms_{train,val,test}.json   camera_angle_x, frames[{file_path, transform_matrix}]
    train/r_0.png ...                  8-bit images (file_path + ".png")
    train/r_0.npz ...                  exact float32 color [H,W,3], opacity, depth,
                                       depth_normalized [H,W] (only in our own renders)
    meta.json, scene.toml              provenance (scene hash, ground-truth kind, error bound)

Conventions:

- Poses are camera-to-world ``[4, 4]`` in the Blender/OpenGL convention (camera looks down -z,
  +y up), exactly as in the NeRF synthetic scenes; ``file_path`` is relative, without
  extension (``"./train/r_0"``).
- Colour space: the renderer and the solver work in *linear* radiance. Our PNGs store
  ``round(255 * clip(color, 0, 1))`` of that same linear radiance: **no sRGB transfer curve**,
  so a PNG read back is in the space the renderer works in (up to 8-bit quantisation). Metrics
  should use the exact floats from the ``.npz`` files (``Split.color``).
- Our images are opaque RGB (the scene background is part of the radiance). RGBA images are
  composited onto the background on read (``composite_alpha``): PNG/JPEG store *straight*
  alpha (the NeRF synthetic scenes), ``rgb * a + background * (1 - a)``; OpenEXR stores
  *premultiplied* (associated) alpha by definition of the format, ``rgb + background * (1 - a)``.
  EXR values are linear floats and are not clipped; a non-finite EXR pixel is an error.
  (Reading ``.exr`` needs an imageio backend that decodes OpenEXR, e.g. FreeImage or
  OpenCV; without one it is a ``DatasetError`` saying so.)
- ``depth`` is the unnormalised expected termination depth ``int t sigma T dt`` (0 for rays
  that meet nothing); ``depth_normalized = depth / opacity`` (0 where opacity is 0).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from pathlib import Path
from typing import NamedTuple

import imageio.v3 as iio
import jax
import numpy as np

from nerfvol.rays import Camera, Rays, camera_rays

SPLITS = ("train", "val", "test")
RENDER_VERSION = "1"  # bump when the renderer's output changes: invalidates caches


class DatasetError(ValueError):
    """A dataset is missing files or has malformed metadata. The message names the file."""


class Split(NamedTuple):
    """One split. ``images [N, H, W, 3]`` float32 in [0, 1] (from the PNGs, composited),
    ``poses [N, 4, 4]`` float32 camera-to-world, ``camera`` intrinsics, ``file_paths``.

    ``color [N, H, W, 3]``, ``opacity``, ``depth``, ``depth_normalized [N, H, W]``: the exact
    float32 ground truth when the ``.npz`` files exist (our renders), else ``None``.
    """

    images: np.ndarray
    poses: np.ndarray
    camera: Camera
    file_paths: tuple[str, ...]
    color: np.ndarray | None = None
    opacity: np.ndarray | None = None
    depth: np.ndarray | None = None
    depth_normalized: np.ndarray | None = None

    @property
    def has_exact(self) -> bool:
        return self.color is not None


class Dataset(NamedTuple):
    """All splits found in ``root`` (a split whose json is absent is ``None``), plus ``meta``
    (``meta.json`` when present, else ``{}``) and ``bounds`` (``(min, max)`` or ``None``)."""

    root: Path
    train: Split | None
    val: Split | None
    test: Split | None
    meta: dict
    bounds: tuple[tuple[float, ...], tuple[float, ...]] | None = None

    def split(self, name: str) -> Split:
        s = getattr(self, name)
        if s is None:
            raise DatasetError(f"{self.root}: no '{name}' split (transforms_{name}.json)")
        return s


# ----------------------------------------------------------------------------- rendering


def view_rays(camera: Camera, c2w) -> tuple[np.ndarray, np.ndarray]:
    """float64 ``origins, directions [H, W, 3]`` of one view (``nerfvol.rays.camera_rays``)."""
    with jax.enable_x64(True):
        rays = camera_rays(camera, np.asarray(c2w, dtype=np.float64))
        return np.asarray(rays.origins), np.asarray(rays.directions)


def render_views(scene, camera: Camera, poses, progress=None):
    """Exact ground truth of views ``poses [N, 4, 4]``: a ``GroundTruth`` with ``[N, H, W]``
    leading shape (float64). ``progress``: optional callable ``(n_views_done)``."""
    from nerfvol.scenes import solve
    from nerfvol.scenes.solver import CHUNK, solver_threads

    poses = np.asarray(poses, dtype=np.float64)
    # The solver runs one chunk per core in parallel: hand it enough rays for all of them.
    per_batch = max(1, CHUNK * solver_threads() // (camera.width * camera.height))
    parts = []
    for start in range(0, len(poses), per_batch):
        batch = poses[start : start + per_batch]
        o, d = zip(*(view_rays(camera, p) for p in batch), strict=True)
        parts.append(solve(scene, np.stack(o), np.stack(d)))
        if progress is not None:
            progress(len(batch))
    return type(parts[0])(*(np.concatenate(f, axis=0) for f in zip(*parts, strict=True)))


def to_png(color: np.ndarray) -> np.ndarray:
    """Linear radiance ``[..., 3]`` -> uint8 (clip to [0, 1], round; no sRGB curve)."""
    return np.round(np.clip(color, 0.0, 1.0) * 255.0).astype(np.uint8)


def write_split(out_dir: Path, split: str, camera: Camera, poses, gt, extra: dict | None = None):
    """Write ``transforms_<split>.json``, PNGs and exact ``.npz`` files of one split."""
    out_dir = Path(out_dir)
    (out_dir / split).mkdir(parents=True, exist_ok=True)
    frames = []
    for i, pose in enumerate(np.asarray(poses, dtype=np.float64)):
        rel = f"./{split}/r_{i}"
        iio.imwrite(out_dir / f"{rel}.png", to_png(gt.color[i]))
        np.savez_compressed(
            out_dir / f"{rel}.npz",
            color=gt.color[i].astype(np.float32),
            opacity=gt.opacity[i].astype(np.float32),
            depth=gt.depth[i].astype(np.float32),
            depth_normalized=gt.depth_normalized[i].astype(np.float32),
        )
        frames.append({"file_path": rel, "transform_matrix": pose.tolist()})
    doc = {"camera_angle_x": camera.fov_x, "w": camera.width, "h": camera.height}
    doc.update(extra or {})
    doc["frames"] = frames
    (out_dir / f"transforms_{split}.json").write_text(json.dumps(doc, indent=1))


def render_dataset(scene, out_dir, progress: bool = True, resolution: int | None = None) -> Path:
    """Render all splits of ``scene``'s rig with the exact solver (float64) into ``out_dir``.

    ``resolution`` overrides the rig's width and height (square). Returns ``out_dir``.
    """
    from tqdm import tqdm

    rig = scene.rig
    camera = rig.camera()
    if resolution is not None:
        camera = Camera.from_fov(resolution, resolution, camera.fov_x)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    total = sum(rig.count(s) for s in SPLITS)
    extra = {
        "bounds": {"min": list(scene.bounds[0]), "max": list(scene.bounds[1])},
        "background": list(scene.background),
    }
    max_bound = 0.0
    t0 = time.perf_counter()
    with tqdm(total=total, desc=f"render {scene.name}", unit="view", disable=not progress) as bar:
        for split in SPLITS:
            poses = rig.poses(split)
            if len(poses) == 0:
                continue
            gt = render_views(scene, camera, poses, progress=bar.update)
            max_bound = max(max_bound, float(np.max(gt.error_bound)))
            write_split(out_dir, split, camera, poses, gt, extra)
    kind = scene.ground_truth_kind()
    meta = {
        "scene": scene.name,
        "description": scene.description,
        "source": scene.source,
        "content_hash": scene.content_hash,
        "render_version": RENDER_VERSION,
        "ground_truth": {"color": kind.color, "depth": kind.depth, "max_error_bound": max_bound},
        "sigma_range": list(scene.sigma_range),
        "requirements": {"isotropic": scene.requirements.isotropic},
        "resolution": [camera.width, camera.height],
        "views": {s: rig.count(s) for s in SPLITS},
        "color_space": "linear radiance; PNG = round(255 clip(color, 0, 1)), no sRGB curve",
        "render_seconds": round(time.perf_counter() - t0, 3),
    }
    (out_dir / "meta.json").write_text(json.dumps(meta, indent=1))
    if scene.source and Path(scene.source).is_file():
        shutil.copyfile(scene.source, out_dir / "scene.toml")
    return out_dir


def dataset_key(scene_file: str | Path, resolution: int | None = None) -> str:
    """Cache key: hash of the scene file's bytes, the resolution override, the render version."""
    h = hashlib.sha256(Path(scene_file).read_bytes())
    h.update(f"|res={resolution}|v={RENDER_VERSION}".encode())
    return h.hexdigest()[:16]


def ensure_dataset(
    scene_file: str | Path,
    root: str | Path = Path(".cache/datasets"),
    progress: bool = True,
    resolution: int | None = None,
) -> Path:
    """Path of the rendered dataset of ``scene_file``, rendering it once per file content.

    The directory is ``root / "<name>-<key>"`` with ``key = dataset_key(...)``: an unchanged
    scene file reuses the cache, any edit renders anew. Rendering goes to a temporary
    directory that is renamed when complete, so an interrupted render is never reused. Raises
    ``SceneError`` for a bad scene file.
    """
    from nerfvol.scenes.loader import load_scene

    scene = load_scene(scene_file)
    out = Path(root) / f"{scene.name}-{dataset_key(scene_file, resolution)}"
    if (out / "meta.json").is_file():
        return out
    tmp = out.with_name(f"{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    render_dataset(scene, tmp, progress=progress, resolution=resolution)
    try:
        os.replace(tmp, out)
    except OSError:  # someone else finished first
        shutil.rmtree(tmp, ignore_errors=True)
        if not (out / "meta.json").is_file():
            raise
    return out


# ----------------------------------------------------------------------------- reading


def _load_json(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: malformed JSON: {e}") from None
    if not isinstance(doc, dict):
        raise DatasetError(f"{path}: expected a JSON object at the top level")
    return doc


def composite_alpha(x: np.ndarray, background: np.ndarray, *, premultiplied: bool) -> np.ndarray:
    """RGB ``[..., 3]`` of an image ``x [..., 3 or 4]`` seen over ``background [3]``.

    ``premultiplied=False`` (straight alpha, PNG): ``rgb * a + bg * (1 - a)``;
    ``premultiplied=True`` (associated alpha, OpenEXR): ``rgb + bg * (1 - a)``. RGB is returned
    unchanged. Example: a half-transparent red pixel stored as PNG ``(1, 0, 0, 0.5)`` and as
    EXR ``(0.5, 0, 0, 0.5)`` both give ``(0.5 + bg_r / 2, bg_g / 2, bg_b / 2)``.
    """
    if x.shape[-1] == 3:
        return x
    rgb, a = x[..., :3], x[..., 3:]
    return (rgb if premultiplied else rgb * a) + background * (1.0 - a)


def _read_image(path: Path, background: np.ndarray) -> np.ndarray:
    exr = path.suffix.lower() == ".exr"
    try:
        img = iio.imread(path)
    except FileNotFoundError:
        raise DatasetError(f"{path}: image file not found") from None
    except Exception as e:  # imageio raises various types for corrupt files
        hint = " (reading OpenEXR needs an imageio backend such as FreeImage or OpenCV)"
        why = " ".join(str(e).split())  # one line (imageio's messages span several)
        raise DatasetError(f"{path}: cannot read image: {why}{hint if exr else ''}") from None
    if img.dtype == np.uint8:
        x = img.astype(np.float32) / 255.0
    elif img.dtype == np.uint16:
        x = img.astype(np.float32) / 65535.0
    else:
        x = img.astype(np.float32)
    if x.ndim == 2:
        x = np.repeat(x[..., None], 3, axis=-1)
    if x.ndim != 3 or x.shape[-1] not in (3, 4):
        raise DatasetError(f"{path}: expected an RGB or RGBA image, got shape {img.shape}")
    if exr and not np.all(np.isfinite(x)):
        raise DatasetError(f"{path}: {int(np.sum(~np.isfinite(x)))} non-finite values (NaN/inf)")
    return composite_alpha(x, background, premultiplied=exr).astype(np.float32)


def read_split(root: str | Path, split: str, background=(1.0, 1.0, 1.0)) -> Split:
    """Read ``transforms_<split>.json`` and its images from ``root``.

    RGBA images are composited onto ``background`` (linear RGB, default white as usual for
    the NeRF synthetic scenes). Exact ``.npz`` ground truth is loaded when present for every
    frame.
    """
    root = Path(root)
    jpath = root / f"transforms_{split}.json"
    doc = _load_json(jpath)
    if "camera_angle_x" not in doc or "frames" not in doc:
        raise DatasetError(f"{jpath}: needs keys 'camera_angle_x' and 'frames'")
    frames = doc["frames"]
    if not isinstance(frames, list) or not frames:
        raise DatasetError(f"{jpath}: 'frames' must be a non-empty list")
    bg = np.asarray(background, dtype=np.float32).reshape(3)
    images, poses, paths, exact = [], [], [], []
    for i, fr in enumerate(frames):
        if not isinstance(fr, dict) or "file_path" not in fr or "transform_matrix" not in fr:
            raise DatasetError(f"{jpath}: frames[{i}] needs 'file_path' and 'transform_matrix'")
        m = np.asarray(fr["transform_matrix"], dtype=np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise DatasetError(f"{jpath}: frames[{i}].transform_matrix must be a finite 4x4")
        rel = str(fr["file_path"])
        base = root / rel
        png = (
            base
            if base.suffix.lower() in (".png", ".jpg", ".jpeg", ".exr")
            else base.with_name(base.name + ".png")
        )
        img = _read_image(png, bg)
        if images and img.shape != images[0].shape:
            raise DatasetError(f"{png}: size {img.shape[:2]} differs from {images[0].shape[:2]}")
        images.append(img)
        poses.append(m)
        paths.append(rel)
        npz = (
            base.with_name(Path(rel).stem + ".npz")
            if base.suffix
            else base.with_name(base.name + ".npz")
        )
        exact.append(npz if npz.is_file() else None)
    H, W = images[0].shape[:2]
    try:
        camera = Camera.from_fov(W, H, float(doc["camera_angle_x"]))
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{jpath}: bad camera_angle_x: {e}") from None
    gt = {}
    if all(e is not None for e in exact):
        keys = ("color", "opacity", "depth", "depth_normalized")
        loaded = {k: [] for k in keys}
        for e in exact:
            with np.load(e) as z:  # closes the file (npz loads lazily)
                missing = [k for k in keys if k not in z.files]
                if missing:
                    raise DatasetError(f"{e}: missing array(s) {', '.join(missing)}")
                for k in keys:
                    loaded[k].append(z[k])
        gt = {k: np.stack(v).astype(np.float32) for k, v in loaded.items()}
    return Split(np.stack(images), np.stack(poses).astype(np.float32), camera, tuple(paths), **gt)


def read_dataset(root: str | Path, background=(1.0, 1.0, 1.0)) -> Dataset:
    """Read every split present in ``root`` (see ``read_split``)."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset directory not found")
    found = {
        s: read_split(root, s, background) if (root / f"transforms_{s}.json").is_file() else None
        for s in SPLITS
    }
    if not any(found.values()):
        raise DatasetError(f"{root}: no transforms_{{train,val,test}}.json found")
    meta = _load_json(root / "meta.json") if (root / "meta.json").is_file() else {}
    bounds = None
    for s in SPLITS:
        jp = root / f"transforms_{s}.json"
        if found[s] is not None:
            b = _load_json(jp).get("bounds")
            if isinstance(b, dict) and "min" in b and "max" in b:
                bounds = (tuple(b["min"]), tuple(b["max"]))
            break
    return Dataset(root, found["train"], found["val"], found["test"], meta, bounds)


def split_rays(split: Split) -> Rays:
    """Rays of every pixel of a split: ``origins, directions [N, H, W, 3]`` (float32)."""
    o, d = zip(*(view_rays(split.camera, p) for p in split.poses), strict=True)
    return Rays(np.stack(o).astype(np.float32), np.stack(d).astype(np.float32))
