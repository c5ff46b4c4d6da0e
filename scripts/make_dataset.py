"""Render a scene file into a Blender-format dataset (exact float64 ground truth), cached.

    python scripts/make_dataset.py synthetic_scenes/default.toml [--out .cache/datasets]
                                   [--resolution 64] [--quiet]

The dataset goes to ``OUT/<name>-<key>`` where the key hashes the scene file's content: an
unchanged scene reuses the cached render. Prints the dataset path on the last line.
Exit code 2 (one line on stderr) for a bad scene file.
"""

from __future__ import annotations

import argparse
import sys

from nerfvol.data import DatasetError, ensure_dataset
from nerfvol.scenes.loader import SceneError


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", help="scene TOML file")
    ap.add_argument("--out", default=".cache/datasets", help="cache root (default .cache/datasets)")
    ap.add_argument("--resolution", type=int, default=None, help="override width = height")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    try:
        path = ensure_dataset(
            args.scene, args.out, progress=not args.quiet, resolution=args.resolution
        )
    except (SceneError, DatasetError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
