"""Render one view of every scene in synthetic_scenes/ into one labelled PNG.

    python scripts/contact_sheet.py [--scenes synthetic_scenes] [--size 128]
                                    [--out benchmarks/contact_sheet.png]
    python scripts/contact_sheet.py --scenes synthetic_scenes/bricks.toml --views 4 \
                                    --size 400 --out benchmarks/bricks.png

Each tile is the exact (solver) radiance of the scene's second test view (with ``--views N``:
of N test views spread over the split, one row per scene), at ``size`` x ``size`` pixels, stored like the datasets (linear radiance clipped to [0, 1], no sRGB curve).
Labels need matplotlib; without it the tiles are written unlabelled in one row.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from nerfvol.data import render_views, to_png
from nerfvol.rays import Camera
from nerfvol.scenes.loader import SceneError, load_scene, scene_files


def render_tile(scene, size: int, views: int = 1) -> np.ndarray:
    rig = scene.rig
    camera = Camera.from_fov(size, size, float(np.deg2rad(rig.fov_x_deg)))
    if views > 1:
        poses = rig.poses("test")
        pose = poses[np.linspace(0, len(poses) - 1, views).round().astype(int)]
        return np.concatenate(list(render_views(scene, camera, pose).color), axis=1)
    pose = rig.poses("test")[1:2] if rig.test > 1 else rig.poses("train")[:1]
    return render_views(scene, camera, pose).color[0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="synthetic_scenes")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--out", default="benchmarks/contact_sheet.png")
    ap.add_argument("--views", type=int, default=1, help="test views per scene (one row each)")
    args = ap.parse_args(argv)
    files = [Path(args.scenes)] if Path(args.scenes).is_file() else scene_files(args.scenes)
    try:
        scenes = [load_scene(f) for f in files]
    except SceneError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not scenes:
        print(f"error: no *.toml scene files in {args.scenes}", file=sys.stderr)
        return 2
    tiles = []
    for s in scenes:
        print(f"rendering {s.name} ...", flush=True)
        tiles.append(to_png(render_tile(s, args.size, args.views)))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        import imageio.v3 as iio

        iio.imwrite(out, np.concatenate(tiles, axis=1))
        print(f"wrote {out} (unlabelled: matplotlib not installed)")
        return 0
    cols = 1 if args.views > 1 else min(4, len(tiles))
    rows = -(-len(tiles) // cols)
    wide = 2.0 * args.views if args.views > 1 else 2.0 * cols
    fig, axes = plt.subplots(rows, cols, figsize=(wide, 2.4 * rows), dpi=100, squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, s, t in zip(axes.ravel(), scenes, tiles, strict=False):
        ax.imshow(t, interpolation="nearest")
        lo, hi = s.sigma_range
        kind = s.ground_truth_kind()
        n = len(s.primitives)
        ax.set_title(
            f"{s.name} ({n} primitives)\nsigma {lo:.0e}..{hi:.0e}, {kind.color}", fontsize=7
        )
    fig.tight_layout(pad=0.3)
    fig.savefig(out, facecolor="white")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
