"""Camera paths, frames and videos of a field (what ``scripts/render.py`` is made of).

- ``camera_path(kind, rig, frames, elevation_deg=None, radius=None, test_poses=None)``:
  camera-to-world poses ``[frames, 4, 4]`` (float64) looking at the rig's target:
  ``"orbit"`` (even azimuths at one elevation, default the rig's mean), ``"spiral"`` (one turn
  while the elevation swings once up and down across the rig's range), ``"test"`` (the test
  views' own poses, ``frames`` ignored);
- ``frame_panels(out, layers, depth_range)``: colour and optionally depth and opacity side by
  side, float ``[H, k W, 3]``;
- ``write_frames(path, frames, fps)``: ``.gif`` (imageio), ``.mp4`` (imageio's ffmpeg plugin,
  the optional ``[video]`` extra) or a folder of PNGs (a path ending in ``/`` or without a
  suffix).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nerfvol.rays import look_at

PATHS = ("orbit", "spiral", "test")
LAYERS = ("color", "depth", "opacity")


class VideoError(RuntimeError):
    """A video cannot be written as asked (unknown format, missing plugin); says what to do."""


def _eye(target, radius, az, el):
    return np.asarray(target, np.float64) + radius * np.array(
        [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
    )


def camera_path(
    kind: str,
    rig,
    frames: int,
    elevation_deg: float | None = None,
    radius: float | None = None,
    test_poses=None,
) -> np.ndarray:
    """Poses ``[n, 4, 4]`` along ``kind`` (see the module docstring)."""
    if kind not in PATHS:
        raise ValueError(f"unknown camera path {kind!r}; allowed: {', '.join(PATHS)}")
    if kind == "test":
        if test_poses is None or len(test_poses) == 0:
            raise ValueError("the test path needs the test views' poses (none given)")
        return np.asarray(test_poses, np.float64)
    if not (isinstance(frames, int) and frames >= 1):
        raise ValueError(f"frames must be an int >= 1, got {frames!r}")
    radius = float(rig.radius if radius is None else radius)
    if not radius > 0:
        raise ValueError(f"camera radius must be > 0, got {radius}")
    lo, hi = (float(e) for e in rig.elevation_deg)
    az = np.linspace(0.0, 2 * np.pi, frames, endpoint=False)
    if kind == "orbit":
        el_deg = np.full(frames, 0.5 * (lo + hi) if elevation_deg is None else elevation_deg)
    else:  # spiral: one turn, elevation from the middle up to hi, down to lo and back
        mid, amp = 0.5 * (lo + hi), 0.5 * (hi - lo)
        if elevation_deg is not None:
            mid = float(elevation_deg)
        el_deg = mid + amp * np.sin(az)
    if np.any(np.abs(el_deg) >= 90.0):
        raise ValueError(
            f"elevations must be within (-90, 90) degrees, got {el_deg.min()}..{el_deg.max()}"
        )
    return np.stack(
        [
            look_at(_eye(rig.target, radius, a, np.deg2rad(e)), rig.target)
            for a, e in zip(az, el_deg, strict=True)
        ]
    )


def to_u8(img) -> np.ndarray:
    """Float image in [0, 1] -> uint8 (rounded)."""
    return (np.clip(np.asarray(img), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def normalized_depth(out) -> np.ndarray:
    """Depth of the medium where the ray meets it (``depth / opacity``), 0 where the ray is
    nearly empty (opacity <= 0.05)."""
    op = np.asarray(out.opacity)
    return np.where(op > 0.05, np.asarray(out.depth) / np.maximum(op, 1e-6), 0.0)


def frame_panels(out, layers=("color",), depth_range=(0.0, 1.0)) -> np.ndarray:
    """``layers`` of one ``render_image`` output side by side, float ``[H, k W, 3]`` in [0, 1]:
    colour; depth as a grey ramp over ``depth_range`` (near = bright, empty = black); opacity."""
    bad = [l for l in layers if l not in LAYERS]
    if bad or not layers:
        raise ValueError(f"unknown layers {bad or layers}; allowed: {', '.join(LAYERS)}")
    panels = []
    for layer in layers:
        if layer == "color":
            panels.append(np.clip(np.asarray(out.color), 0.0, 1.0))
        elif layer == "depth":
            d = normalized_depth(out)
            lo, hi = depth_range
            x = np.clip((d - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
            panels.append(np.repeat(((1.0 - x) * (d > 0))[..., None], 3, axis=-1))
        else:
            panels.append(np.repeat(np.clip(np.asarray(out.opacity), 0, 1)[..., None], 3, axis=-1))
    return np.concatenate(panels, axis=1)


def output_kind(path: str | Path) -> str:
    """``"gif"``, ``"mp4"`` or ``"dir"`` (a path ending in ``/``, an existing folder, or no
    suffix) for an output path; anything else is a ``VideoError``."""
    s = str(path)
    p = Path(s)
    if s.endswith(("/", "\\")) or p.is_dir() or p.suffix == "":
        return "dir"
    suffix = p.suffix.lower()
    if suffix in (".gif", ".mp4"):
        return suffix[1:]
    raise VideoError(f"--out must be FILE.gif, FILE.mp4 or a folder DIR/, got {s!r}")


def check_writable(path: str | Path) -> str:
    """Fail early (before rendering) if ``path`` cannot be written; returns its kind."""
    kind = output_kind(path)
    if kind == "mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise VideoError(
                "writing .mp4 needs imageio's ffmpeg plugin, which is not installed: "
                'pip install -e ".[video]" (or write FILE.gif or a folder DIR/ of PNG frames)'
            ) from None
    return kind


def write_frames(path: str | Path, frames, fps: float = 12.0) -> Path:
    """Write ``frames`` (uint8 ``[n, H, W, 3]``) as a GIF, an MP4 or ``DIR/frame_XXXX.png``."""
    import imageio.v3 as iio

    kind = check_writable(path)
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 [n, H, W, 3], got {frames.dtype} {frames.shape}")
    path = Path(path)
    if kind == "dir":
        path.mkdir(parents=True, exist_ok=True)
        for i, f in enumerate(frames):
            iio.imwrite(path / f"frame_{i:04d}.png", f)
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    if kind == "gif":
        iio.imwrite(path, frames, duration=1000.0 / fps, loop=0)
    else:
        # H.264 with yuv420p needs even sizes: pad by one edge row / column where odd.
        h, w = frames.shape[1:3]
        frames = np.pad(frames, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)), mode="edge")
        iio.imwrite(path, frames, plugin="FFMPEG", fps=fps, codec="libx264", macro_block_size=1)
    return path
