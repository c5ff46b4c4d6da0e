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
- Reading other tools' folders (``read_split``, ``open_folder``): ``file_path`` with or
  without an extension, ``camera_angle_x`` (the only intrinsic; ``w``/``h`` optional), a
  ``transform_matrix`` whose rotation carries a per-axis scale (removed: a camera's scale does
  not change its image), ``downscale = k`` by area averaging. Without a scene file the bounds
  come from nerfvol's ``bounds`` entry, the config, or the cameras (``camera_bounds``: the
  region every training camera sees, padded).
- ``depth`` is the unnormalised expected termination depth ``int t sigma T dt`` (0 for rays
  that meet nothing); ``depth_normalized = depth / opacity`` (0 where opacity is 0).
"""

from __future__ import annotations

import dataclasses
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

from nerfvol import metrics
from nerfvol.rays import Camera, Rays, camera_rays

SPLITS = ("train", "val", "test")
RENDER_VERSION = "1"  # bump when the renderer's output changes: invalidates caches


class DatasetError(ValueError):
    """A dataset is missing files or has malformed metadata. The message names the file."""


class Split(NamedTuple):
    """One split. ``images [N, H, W, 3]`` float32 in [0, 1] (from the PNGs, composited),
    ``poses [N, 4, 4]`` float32 camera-to-world, ``camera`` intrinsics, ``file_paths``.

    ``color [N, H, W, 3]``, ``opacity``, ``depth [N, H, W]``: the exact float32 ground truth
    when the ``.npz`` files exist (our renders), else ``None``; ``depth_normalized`` is made
    from them when asked for (not held: 128 MB for 200 views of 400 x 400). ``alpha [N, H, W]``:
    the images' own alpha channel (8-bit for a PNG, not exact) where every image of the split
    has one, else ``None``: what a loss term that needs the pixels' opacity reads when there is
    no exact ``opacity`` (:func:`training_alphas`).
    """

    images: np.ndarray
    poses: np.ndarray
    camera: Camera
    file_paths: tuple[str, ...]
    color: np.ndarray | None = None
    opacity: np.ndarray | None = None
    depth: np.ndarray | None = None
    alpha: np.ndarray | None = None

    @property
    def has_exact(self) -> bool:
        return self.color is not None

    @property
    def depth_normalized(self) -> np.ndarray | None:
        """``depth / opacity [N, H, W]`` (0 where the opacity is 0), ``None`` without truth."""
        if self.depth is None or self.opacity is None:
            return None
        out = np.zeros_like(self.depth)
        np.divide(self.depth, self.opacity, out=out, where=self.opacity > 0)
        return out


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


def render_dataset(
    scene,
    out_dir,
    progress: bool = True,
    resolution: int | None = None,
    train_views: int | None = None,
) -> Path:
    """Render all splits of ``scene``'s rig with the exact solver (float64) into ``out_dir``.

    ``resolution`` overrides the rig's width and height (square), ``train_views`` its number of
    training views (the orbit's poses depend on the count, the other splits' do not). Returns
    ``out_dir``.
    """
    from tqdm import tqdm

    rig = scene.rig if train_views is None else dataclasses.replace(scene.rig, train=train_views)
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


def dataset_key(
    scene_file: str | Path, resolution: int | None = None, train_views: int | None = None
) -> str:
    """Cache key: hash of the scene file's bytes, the resolution and view-count overrides, the
    render version."""
    h = hashlib.sha256(Path(scene_file).read_bytes())
    h.update(f"|res={resolution}|v={RENDER_VERSION}".encode())
    if train_views is not None:  # absent from keys made before the override existed
        h.update(f"|train={train_views}".encode())
    return h.hexdigest()[:16]


def ensure_dataset(
    scene_file: str | Path,
    root: str | Path = Path(".cache/datasets"),
    progress: bool = True,
    resolution: int | None = None,
    train_views: int | None = None,
) -> Path:
    """Path of the rendered dataset of ``scene_file``, rendering it once per file content
    (and per ``resolution`` / ``train_views`` override, see ``render_dataset``).

    The directory is ``root / "<name>-<key>"`` with ``key = dataset_key(...)``: an unchanged
    scene file reuses the cache, any edit renders anew. Rendering goes to a temporary
    directory that is renamed when complete, so an interrupted render is never reused. Raises
    ``SceneError`` for a bad scene file.
    """
    from nerfvol.scenes.loader import load_scene

    scene = load_scene(scene_file)
    if train_views == scene.rig.train:  # the rig's own count: the rig's own dataset
        train_views = None
    out = Path(root) / f"{scene.name}-{dataset_key(scene_file, resolution, train_views)}"
    if (out / "meta.json").is_file():
        return out
    tmp = out.with_name(f"{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    render_dataset(scene, tmp, progress=progress, resolution=resolution, train_views=train_views)
    try:
        os.replace(tmp, out)
    except OSError:  # someone else finished first
        shutil.rmtree(tmp, ignore_errors=True)
        if not (out / "meta.json").is_file():
            raise
    return out


# ----------------------------------------------------------------------------- reading

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".exr")  # tried in this order when file_path has none
POSE_TOLERANCE = 1e-4  # how far a pose's rotation (column scales removed) may be from orthonormal
REQUIRED_SPLITS = ("train", "test")  # transforms_val.json is optional


def _first_line(e: Exception) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def _load_json(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: malformed JSON: {_first_line(e)}") from None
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


def image_path(root: Path, file_path: str, where: str) -> Path:
    """The image file a frame's ``file_path`` names, relative to ``root``.

    A ``file_path`` with an image extension (``"./train/r_0.png"``) is used as it is; one
    without (``"./train/r_0"``, as the NeRF synthetic scenes write it) gets the first of
    ``IMAGE_EXTENSIONS`` that exists. ``DatasetError`` (naming ``where``) if none does.
    """
    base = root / file_path
    if base.suffix.lower() in IMAGE_EXTENSIONS:
        if not base.is_file():
            raise DatasetError(f"{base}: image file not found ({where})")
        return base
    for ext in IMAGE_EXTENSIONS:
        p = base.with_name(base.name + ext)
        if p.is_file():
            return p
    tried = ", ".join(IMAGE_EXTENSIONS[1:])
    raise DatasetError(
        f"{base.with_name(base.name + '.png')}: image file not found (also tried {tried}; {where})"
    )


def _read_image(path: Path, background: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """``([H, W, 3], alpha [H, W] or None)`` float32: RGB as it is, grey repeated, RGBA /
    grey+alpha composited onto ``background`` (straight alpha; premultiplied for OpenEXR, see
    ``composite_alpha``), and the alpha channel where the image has one."""
    exr = path.suffix.lower() == ".exr"
    try:
        img = iio.imread(path)
    except FileNotFoundError:
        raise DatasetError(f"{path}: image file not found") from None
    except Exception as e:  # imageio raises various types for corrupt files
        hint = " (reading OpenEXR needs an imageio backend such as FreeImage or OpenCV)"
        raise DatasetError(
            f"{path}: cannot read image: {_first_line(e)}{hint if exr else ''}"
        ) from None
    if img.dtype == np.uint8:
        x = img.astype(np.float32) / 255.0
    elif img.dtype == np.uint16:
        x = img.astype(np.float32) / 65535.0
    elif np.issubdtype(img.dtype, np.floating):
        x = img.astype(np.float32)
    else:
        raise DatasetError(f"{path}: unsupported pixel type {img.dtype} (8/16-bit or float)")
    if x.ndim == 2:
        x = x[..., None]
    if x.ndim != 3 or x.shape[-1] not in (1, 2, 3, 4):
        raise DatasetError(f"{path}: expected a grey, RGB or RGBA image, got shape {img.shape}")
    if exr and not np.all(np.isfinite(x)):
        raise DatasetError(f"{path}: {int(np.sum(~np.isfinite(x)))} non-finite values (NaN/inf)")
    alpha = None
    if x.shape[-1] in (2, 4):  # with alpha
        alpha = np.ascontiguousarray(x[..., -1], dtype=np.float32)
        rgb = np.broadcast_to(x[..., :-1], (*x.shape[:2], 3))
        x = composite_alpha(
            np.concatenate([rgb, x[..., -1:]], axis=-1), background, premultiplied=exr
        )
    x = np.broadcast_to(x, (*x.shape[:2], 3))
    if not np.all(np.isfinite(x)):
        raise DatasetError(f"{path}: image has NaN or inf pixels")
    return np.ascontiguousarray(x, dtype=np.float32), alpha


def area_downscale(x: np.ndarray, k: int) -> np.ndarray:
    """Mean over ``k x k`` pixel blocks: ``x [H, W, ...]`` -> ``[H / k, W / k, ...]``.

    ``H`` and ``W`` must divide by ``k`` (``ValueError`` otherwise). The block mean of a
    composited image equals compositing the block means of premultiplied colour and alpha
    (compositing is affine), so downscaling after compositing loses nothing.
    """
    H, W = x.shape[:2]
    if k < 1 or H % k or W % k:
        raise ValueError(f"downscale {k} must be >= 1 and divide the image size {W} x {H}")
    if k == 1:
        return x
    blocks = np.asarray(x, np.float64).reshape(H // k, k, W // k, k, *x.shape[2:])
    return blocks.mean(axis=(1, 3)).astype(x.dtype)


def _divisors(n: int) -> list[int]:
    return [k for k in range(1, n + 1) if n % k == 0]


def normalize_pose(matrix, where: str) -> np.ndarray:
    """A frame's ``transform_matrix`` as a float64 camera-to-world ``[4, 4]`` with a rotation.

    Blender writes ``matrix_world = T R S``: a scaled camera object has rotation columns of
    lengths ``s_x, s_y, s_z``, and a camera's scale does not change its image. Dividing each
    column by its length recovers ``R`` exactly; what is left must be a rotation (orthonormal
    and ``det = +1`` within ``POSE_TOLERANCE``: no shear, no mirror) and the last row must be
    ``[0, 0, 0, 1]``. Anything else is a ``DatasetError`` naming ``where``.
    """
    try:
        m = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where} must be a finite 4x4 matrix of numbers") from None
    if m.shape != (4, 4):
        raise DatasetError(f"{where} must be a finite 4x4 matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise DatasetError(f"{where} must be a finite 4x4 matrix; it has NaN or inf entries")
    if np.max(np.abs(m[3] - [0.0, 0.0, 0.0, 1.0])) > 1e-6:
        raise DatasetError(f"{where}: last row must be [0, 0, 0, 1], got {m[3].tolist()}")
    scale = np.linalg.norm(m[:3, :3], axis=0)
    if np.min(scale) <= 1e-12 * max(np.max(scale), 1e-300):
        raise DatasetError(f"{where}: rotation has a zero column (scale {scale.tolist()})")
    r = m[:3, :3] / scale
    off = np.max(np.abs(r.T @ r - np.eye(3)))
    if off > POSE_TOLERANCE or np.linalg.det(r) < 0:
        raise DatasetError(
            f"{where}: the 3x3 part is not a rotation times per-axis scales (sheared or "
            f"mirrored: |R^T R - I| = {off:.2g}, det = {np.linalg.det(r):.3g})"
        )
    out = m.copy()
    out[:3, :3] = r
    return out


def _frames(jpath: Path, doc: dict) -> list:
    if "camera_angle_x" not in doc or "frames" not in doc:
        raise DatasetError(f"{jpath}: needs keys 'camera_angle_x' and 'frames'")
    frames = doc["frames"]
    if not isinstance(frames, list):
        raise DatasetError(f"{jpath}: 'frames' must be a list of frames")
    if not frames:
        raise DatasetError(f"{jpath}: 'frames' is empty (zero images); a split needs at least one")
    return frames


def read_split(
    root: str | Path,
    split: str,
    background=(1.0, 1.0, 1.0),
    downscale: int = 1,
    exact: bool = True,
    images: bool = True,
) -> Split:
    """Read ``transforms_<split>.json`` and its images from ``root``.

    - ``file_path`` with or without an extension (see ``image_path``);
    - RGBA images are composited onto ``background`` (linear RGB; white, the default, is what
      the NeRF synthetic scenes expect), RGB images are used as they are;
    - ``downscale = k``: every image (and exact array) is averaged over ``k x k`` blocks and
      the camera is the same field of view at ``W / k x H / k``;
    - poses lose any per-axis scale of their rotation (``normalize_pose``);
    - ``camera_angle_x`` is required; ``w`` / ``h`` (optional) must match the images;
    - ``exact``: load the exact ``.npz`` ground truth when every frame has one;
    - ``images=False``: where the exact arrays are loaded, the images are checked but not kept
      (``Split.images`` None: one float32 copy of the split in memory instead of two).

    Every array is filled in place (no per-view list stacked at the end): the split's peak
    memory is the split itself. Every problem is a one-line ``DatasetError`` naming the file.
    """
    root = Path(root)
    jpath = root / f"transforms_{split}.json"
    doc = _load_json(jpath)
    frames = _frames(jpath, doc)
    bg = np.asarray(background, dtype=np.float32).reshape(3)
    poses, paths, pngs, npzs = [], [], [], []
    for i, fr in enumerate(frames):
        where = f"{jpath}: frames[{i}]"
        if not isinstance(fr, dict) or "file_path" not in fr or "transform_matrix" not in fr:
            raise DatasetError(f"{where} needs 'file_path' and 'transform_matrix'")
        if not isinstance(fr["file_path"], str) or not fr["file_path"]:
            raise DatasetError(f"{where}.file_path must be a non-empty string")
        poses.append(normalize_pose(fr["transform_matrix"], f"{where}.transform_matrix"))
        rel = fr["file_path"]
        pngs.append(image_path(root, rel, f"file_path {rel!r} of {where}"))
        paths.append(rel)
        base = root / rel
        has_ext = base.suffix.lower() in IMAGE_EXTENSIONS
        npz = base.with_suffix(".npz") if has_ext else base.with_name(base.name + ".npz")
        npzs.append(npz if exact and npz.is_file() else None)
    with_exact = all(e is not None for e in npzs)
    imgs, size, alphas = None, None, None
    for i, png in enumerate(pngs):
        img, alpha = _read_image(png, bg)
        if size is None:
            size = img.shape[:2]
            _check_size(png, jpath, doc, size, downscale)
            shape = (len(pngs), size[0] // downscale, size[1] // downscale)
            if images or not with_exact:
                imgs = np.empty((*shape, 3), np.float32)
            if alpha is not None and not with_exact:
                alphas = np.empty(shape, np.float32)
        elif img.shape[:2] != size:
            raise DatasetError(
                f"{png}: image is {img.shape[1]} x {img.shape[0]}, the split's first image is "
                f"{size[1]} x {size[0]}; all images of a split must have one size"
            )
        if imgs is not None:
            imgs[i] = area_downscale(img, downscale)
        if alphas is not None and alpha is None:  # all or none
            alphas = None
        elif alphas is not None:
            alphas[i] = area_downscale(alpha, downscale)
    try:
        fov = float(doc["camera_angle_x"])
        camera = Camera.from_fov(size[1] // downscale, size[0] // downscale, fov)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{jpath}: bad camera_angle_x: {_first_line(e)}") from None
    gt = _read_exact(npzs, size, downscale) if with_exact else {}
    poses = np.stack(poses).astype(np.float32)
    return Split(imgs, poses, camera, tuple(paths), **gt, alpha=alphas)


def training_alphas(split) -> np.ndarray | None:
    """The training pixels' opacity of a split (anything with ``opacity`` and ``alpha``
    attributes, either may be missing): the exact ``opacity`` where there is one, else the
    images' own ``alpha`` (an RGBA folder), else ``None``."""
    exact = getattr(split, "opacity", None)
    return exact if exact is not None else getattr(split, "alpha", None)


# The pixels of a data set of opaque surfaces are covered or not: an alpha strictly between
# PART_ALPHA and 1 - PART_ALPHA is part-transparent. Within EDGE_PX pixels of both a clear
# pixel (alpha <= PART_ALPHA) and an opaque one (>= 1 - PART_ALPHA) that is an edge a pixel
# averages (an RGBA folder's anti-aliasing, a downscale's blocks: nerfvol's solid scene
# rendered 2 or 4 times finer and averaged down has 8-12 % of its covered pixels
# part-transparent, 0.04-0.09 % of them off such edges); anywhere else it is semi-transparent
# matter (the default scene: 30 % of its covered pixels, the shell, mixed and bricks scenes
# 19-69 %). Nerfvol's own renders sample each pixel at its centre: the solid scene has no
# part-transparent pixel at all.
PART_ALPHA = 0.02
PART_SHARE = 0.005  # the share of covered pixels that may be part-transparent (rounding, 8 bit)
EDGE_PX = 2


def opaque_surfaces(alphas) -> bool:
    """Whether training pixels of opacity ``alphas [..., H, W]`` (``training_alphas``: views
    of H x W pixels) show opaque surfaces only: at most ``PART_SHARE`` of the pixels with alpha
    > ``PART_ALPHA`` are below ``1 - PART_ALPHA`` off the edges (pixels within ``EDGE_PX`` of
    both a clear and an opaque pixel; an array of fewer than two axes has no edges). Then each
    ray ends at one point, the prior of the distortion loss (``[loss] distortion = "auto"``);
    semi-transparency in the data turns it off. False without alphas or without a covered
    pixel."""
    if alphas is None:
        return False
    a = np.asarray(alphas)
    covered = a > PART_ALPHA
    part = covered & (a < 1.0 - PART_ALPHA)
    part &= ~metrics.near_both(~covered, a >= 1.0 - PART_ALPHA, EDGE_PX)  # edges
    n = np.count_nonzero(covered)
    return n > 0 and np.count_nonzero(part) <= PART_SHARE * n


def _check_size(png: Path, jpath: Path, doc: dict, size, downscale: int) -> None:
    """The first image's ``size`` (height, width) against the json's ``w`` / ``h`` and the
    downscale factor."""
    for key, n in (("w", size[1]), ("h", size[0])):
        if key in doc and doc[key] != n:
            raise DatasetError(
                f"{png}: image is {size[1]} x {size[0]} but {jpath.name} says {key} = {doc[key]}"
            )
    if size[0] % downscale or size[1] % downscale:
        raise DatasetError(
            f"{png}: downscale {downscale} does not divide the image size "
            f"{size[1]} x {size[0]}; allowed: {_divisors(np.gcd(*size))}"
        )


def _read_exact(npzs: list[Path], size, downscale: int) -> dict:
    """The exact arrays of every frame, checked against the image size and downscaled like the
    images (``depth`` is unnormalised, so its block mean is the block's expected depth;
    ``Split.depth_normalized`` is made from the means), float32, filled in place."""
    keys = ("color", "opacity", "depth")
    h, w = size[0] // downscale, size[1] // downscale
    gt = {}
    for i, e in enumerate(npzs):
        with np.load(e) as z:  # closes the file (npz loads lazily)
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise DatasetError(f"{e}: missing array(s) {', '.join(missing)}")
            for k in keys:
                a = z[k]
                if a.shape[:2] != tuple(size):
                    raise DatasetError(
                        f"{e}: '{k}' is {a.shape[:2]}, its image is {tuple(size)} (height, width)"
                    )
                if k not in gt:
                    gt[k] = np.empty((len(npzs), h, w, *a.shape[2:]), np.float32)
                gt[k][i] = area_downscale(a.astype(np.float32, copy=False), downscale)
    return gt


def read_dataset(root: str | Path, background=(1.0, 1.0, 1.0), downscale: int = 1) -> Dataset:
    """Read every split present in ``root`` (see ``read_split``)."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset directory not found")
    found = {
        s: read_split(root, s, background, downscale)
        if (root / f"transforms_{s}.json").is_file()
        else None
        for s in SPLITS
    }
    if not any(found.values()):
        raise DatasetError(f"{root}: no transforms_{{train,val,test}}.json found")
    meta = _load_json(root / "meta.json") if (root / "meta.json").is_file() else {}
    first = next(s for s in SPLITS if found[s] is not None)
    bounds = _json_bounds(root / f"transforms_{first}.json")
    return Dataset(root, found["train"], found["val"], found["test"], meta, bounds)


def _json_bounds(jpath: Path):
    """``((min), (max))`` from nerfvol's own ``bounds`` entry of a transforms json, else None."""
    b = _load_json(jpath).get("bounds")
    if not (isinstance(b, dict) and "min" in b and "max" in b):
        return None
    try:
        lo, hi = (np.asarray(b[k], np.float64).reshape(3) for k in ("min", "max"))
    except (TypeError, ValueError):
        raise DatasetError(
            f"{jpath}: 'bounds' must be {{min: [x, y, z], max: [x, y, z]}}"
        ) from None
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
        raise DatasetError(f"{jpath}: 'bounds' needs finite min < max, got {b}")
    return tuple(lo.tolist()), tuple(hi.tolist())


# ----------------------------------------------------------------------------- folders


def frustum_halfspaces(camera: Camera, poses) -> tuple[np.ndarray, np.ndarray]:
    """Half-spaces ``A x <= b`` (``A [5 N, 3]`` unit rows, ``b [5 N]``) whose intersection is
    the set of points that every one of the cameras ``poses [N, 4, 4]`` sees.

    In camera coordinates ``p = R^T (x - o)`` (looking down -z) a point with ``q = -p_z >= 0``
    projects inside the image iff ``-cx / f <= p_x / q <= (W - cx) / f`` and
    ``-(H - cy) / f <= p_y / q <= cy / f`` (image rows grow downwards). Multiplied by ``q``
    each bound is ``c . p <= 0``, i.e. ``(R c) . x <= (R c) . o``: linear in ``x``.
    """
    poses = np.asarray(poses, np.float64)
    f = camera.focal
    ux = (-camera.cx / f, (camera.width - camera.cx) / f)
    uy = (-(camera.height - camera.cy) / f, camera.cy / f)
    c = np.array(
        [
            [1.0, 0.0, ux[1]],  # p_x <= q ux_hi
            [-1.0, 0.0, -ux[0]],  # p_x >= q ux_lo
            [0.0, 1.0, uy[1]],
            [0.0, -1.0, -uy[0]],
            [0.0, 0.0, 1.0],  # q >= 0: in front of the camera
        ]
    )
    rows = np.einsum("nij,kj->nki", poses[:, :3, :3], c)  # R c per camera: [N, 5, 3]
    b = np.einsum("nki,ni->nk", rows, poses[:, :3, 3])
    rows, b = rows.reshape(-1, 3), b.reshape(-1)
    norm = np.linalg.norm(rows, axis=-1)
    return rows / norm[:, None], b / norm


def camera_bounds(camera: Camera, poses, pad: float = 0.1, where: str = "cameras"):
    """Axis-aligned bounds of the region every camera sees, grown by ``pad`` times its size.

    The region is the intersection of all view frusta (``frustum_halfspaces``), a convex
    polytope; its tight bounding box is six small linear programs (min and max of x, y, z over
    the polytope; scipy's HiGHS). Each side then moves out by ``pad`` times the box's extent
    along that axis, for matter near the edge of some views. ``DatasetError`` (naming
    ``where``) when the cameras see no common region, or an unbounded one (all cameras looking
    the same way, as in a forward-facing capture): give the box explicitly then.
    """
    from scipy.optimize import linprog

    A, b = frustum_halfspaces(camera, poses)
    ends = np.zeros((2, 3))
    for axis in range(3):
        for side, sign in enumerate((1.0, -1.0)):
            cost = np.zeros(3)
            cost[axis] = sign
            res = linprog(cost, A_ub=A, b_ub=b, bounds=[(None, None)] * 3, method="highs")
            if res.status == 2:
                raise DatasetError(f"{where}: the cameras have no region in common to sample")
            if res.status == 3:
                raise DatasetError(
                    f"{where}: the region every camera sees is unbounded (cameras looking the "
                    "same way?); give the bounds box explicitly"
                )
            if res.status != 0:
                raise DatasetError(f"{where}: cannot bound the cameras' common view: {res.message}")
            ends[side, axis] = res.x[axis]
    lo, hi = ends
    size = hi - lo
    if np.any(size <= 1e-9 * max(float(np.max(np.abs(ends))), 1.0)):
        raise DatasetError(f"{where}: the region every camera sees is flat: {lo} .. {hi}")
    return tuple((lo - pad * size).tolist()), tuple((hi + pad * size).tolist())


class FolderScene(NamedTuple):
    """A dataset folder in the place of a scene file: the attributes training reads of a scene
    (``bounds``, ``background``, ``requirements.isotropic``, ``rig.radius / target /
    elevation_deg``) plus where each came from.

    ``rig`` summarises the training cameras: ``target`` the bounds' centre, ``radius`` the
    median camera distance to it, ``elevation_deg`` the mean elevation (z up) twice (global
    near/far are derived from the radius; the orbit GIF circles at that radius and elevation).
    """

    name: str
    root: Path
    bounds: tuple[tuple[float, ...], tuple[float, ...]]
    background: tuple[float, float, float]
    requirements: object
    rig: object
    sources: dict  # how bounds, background and isotropy were decided
    meta: dict  # meta.json when nerfvol wrote the folder, else {}
    views: dict  # frames per split present ("val" only counted: it is not used)


def _json_background(jpath: Path):
    bg = _load_json(jpath).get("background")
    if bg is None:
        return None
    try:
        v = np.asarray(bg, np.float64).reshape(3)
    except (TypeError, ValueError):
        raise DatasetError(f"{jpath}: 'background' must be [r, g, b], got {bg!r}") from None
    if not np.all(np.isfinite(v)):
        raise DatasetError(f"{jpath}: 'background' must be finite, got {bg!r}")
    return tuple(v.tolist())


def _check_folder(root: Path) -> None:
    """Raise :class:`DatasetError` unless ``root`` is a folder with the required splits."""
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset directory not found")
    for s in REQUIRED_SPLITS:
        if not (root / f"transforms_{s}.json").is_file():
            raise DatasetError(
                f"{root / f'transforms_{s}.json'}: file not found (a dataset folder needs "
                "transforms_train.json and transforms_test.json; transforms_val.json is optional)"
            )


def _resolve_background(background, jtrain: Path) -> tuple[tuple[float, ...], str]:
    """``open_folder``'s ``background`` as ``(r, g, b)`` and where it came from."""
    if not isinstance(background, str):
        return tuple(float(v) for v in background), "config"
    if background != "auto":
        raise ValueError(f"background must be [r, g, b] or 'auto', got {background!r}")
    found = _json_background(jtrain)
    if found is None:
        return (1.0, 1.0, 1.0), "white"
    return tuple(float(v) for v in found), "dataset (transforms_train.json 'background')"


def _resolve_bounds(bounds, jtrain: Path, train: Split, pad: float):
    """``open_folder``'s ``bounds`` as ``((min), (max))`` floats and where they came from."""
    if isinstance(bounds, str):
        if bounds not in ("auto", "cameras"):
            raise ValueError(f"bounds must be a box, 'auto' or 'cameras', got {bounds!r}")
        found = _json_bounds(jtrain) if bounds == "auto" else None
        if found is not None:
            bounds, source = found, "dataset (transforms_train.json 'bounds')"
        else:
            bounds = camera_bounds(train.camera, train.poses, pad, where=str(jtrain))
            source = (
                f"cameras: the region all {len(train.poses)} training cameras see, each side "
                f"moved out by {pad:g} x its extent"
            )
    else:
        source = "config"
    lo, hi = (tuple(float(v) for v in b) for b in bounds)
    return (lo, hi), source


def _resolve_isotropic(isotropic, meta: dict) -> tuple[bool, str]:
    """``open_folder``'s ``isotropic`` as a bool and where it came from."""
    if not isinstance(isotropic, str):
        return bool(isotropic), "config"
    req = meta.get("requirements", {}) if isinstance(meta.get("requirements"), dict) else {}
    found = req.get("isotropic")
    if isinstance(found, bool):
        return found, "dataset (meta.json)"
    return False, "default for captured data"


def _rig_from_cameras(poses, lo, hi):
    """The :class:`Rig` the training cameras describe: aimed at the box centre, at their median
    distance from it and their mean elevation."""
    from nerfvol.scenes.scene import Rig

    target = 0.5 * (np.asarray(lo) + np.asarray(hi))
    offset = np.asarray(poses[:, :3, 3], np.float64) - target
    dist = np.linalg.norm(offset, axis=-1)
    el = float(
        np.degrees(np.mean(np.arcsin(np.clip(offset[:, 2] / np.maximum(dist, 1e-12), -1, 1))))
    )
    return Rig(radius=float(np.median(dist)), elevation_deg=(el, el), target=tuple(target.tolist()))


def _view_counts(root: Path, train: Split, test: Split) -> dict:
    """Views per split; ``val`` counted from transforms_val.json where there is one."""
    views = {s: len(x.poses) for s, x in (("train", train), ("test", test))}
    jval = root / "transforms_val.json"
    if jval.is_file():
        views["val"] = len(_frames(jval, _load_json(jval)))
    return views


def open_folder(
    root: str | Path,
    *,
    background="auto",
    downscale: int = 1,
    bounds="auto",
    pad: float = 0.1,
    isotropic="auto",
):
    """Read a Blender-format folder for training: ``(FolderScene, train Split, test Split)``.

    ``transforms_train.json`` and ``transforms_test.json`` are required, ``transforms_val.json``
    optional (counted, not used). Both splits train and evaluate on their *images*
    (``Split.color = Split.images``): the test split keeps the exact ``depth`` / ``opacity``
    of nerfvol's own ``.npz`` files where every frame has one, the train split never loads them.

    - ``background``: ``[r, g, b]``, or ``"auto"``: the ``background`` entry nerfvol writes
      into its transforms files, else white (what the NeRF synthetic scenes expect);
    - ``bounds``: ``((min), (max))``, ``"auto"`` (nerfvol's ``bounds`` entry if present, else
      as ``"cameras"``) or ``"cameras"`` (``camera_bounds`` of the training cameras, ``pad``);
    - ``isotropic``: a bool, or ``"auto"``: ``meta.json``'s requirement when nerfvol wrote the
      folder, else False (captured data is view dependent: keep the view-direction branch).
    """
    from nerfvol.scenes.scene import Requirements

    root = Path(root)
    _check_folder(root)
    jtrain = root / "transforms_train.json"
    meta = _load_json(root / "meta.json") if (root / "meta.json").is_file() else {}
    sources = {}
    background, sources["background"] = _resolve_background(background, jtrain)
    train = read_split(root, "train", background, downscale, exact=False)
    test = read_split(root, "test", background, downscale)
    train, test = train._replace(color=train.images), test._replace(color=test.images)
    (lo, hi), sources["bounds"] = _resolve_bounds(bounds, jtrain, train, pad)
    isotropic, sources["isotropic"] = _resolve_isotropic(isotropic, meta)
    scene = FolderScene(
        name=root.resolve().name,
        root=root,
        bounds=(lo, hi),
        background=background,
        requirements=Requirements(isotropic=bool(isotropic)),
        rig=_rig_from_cameras(train.poses, lo, hi),
        sources=sources,
        meta=meta,
        views=_view_counts(root, train, test),
    )
    return scene, train, test


def split_rays(split: Split) -> Rays:
    """Rays of every pixel of a split: ``origins, directions [N, H, W, 3]`` (float32)."""
    o, d = zip(*(view_rays(split.camera, p) for p in split.poses), strict=True)
    return Rays(np.stack(o).astype(np.float32), np.stack(d).astype(np.float32))
