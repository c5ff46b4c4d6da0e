"""Render a scene file into a Blender-format dataset (exact float64 ground truth) in a folder.

    python scripts/make_dataset.py synthetic_scenes/default.toml --out data/default
                                   [--resolution 64] [--force] [--quiet]

The dataset is written into ``OUT`` itself (``OUT/transforms_train.json``, ``OUT/train/r_0.png``,
...). ``OUT`` must be absent or empty unless ``--force`` replaces it. The render goes to a
temporary sibling folder first and is renamed to ``OUT`` when complete, so an interrupted run
never leaves a half dataset under that name. (The content-hash cache of rendered scenes,
``.cache/datasets/<name>-<hash>``, is the main job's business: ``nerfvol.data.ensure_dataset``.)
Prints the dataset path on the last line. Exit code 2 (one line on stderr) for a bad scene file
or an output folder that cannot be used.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a clone without install


def write_dataset(scene_file, out, *, resolution=None, force=False, progress=True) -> Path:
    """Render ``scene_file`` into the folder ``out`` (see the module docstring)."""
    from nerfvol.data import DatasetError, render_dataset
    from nerfvol.scenes.loader import load_scene

    scene = load_scene(scene_file)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise DatasetError(f"{out}: folder is not empty; use --force to replace it")
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        render_dataset(scene, tmp, progress=progress, resolution=resolution)
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        if out.is_dir():
            os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise DatasetError(f"{out}: cannot write the dataset: {e.strerror or e}") from None
    return out


def main(argv=None) -> int:
    from nerfvol import cli

    ap = cli.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", help="scene TOML file")
    ap.add_argument("--out", required=True, help="folder to write the dataset into")
    ap.add_argument("--resolution", type=int, default=None, help="override width = height")
    ap.add_argument("--force", action="store_true", help="replace a non-empty --out folder")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if args.resolution is not None and not 1 <= args.resolution <= 8192:
        ap.error(f"--resolution must be in 1..8192, got {args.resolution}")
    from nerfvol import compile_cache

    compile_cache.enable()  # the renders' programs, for the next dataset
    try:
        cli.start_jax()  # a bad JAX_* setting: one line
    except cli.StartError as e:
        return cli.fail(e)
    from nerfvol.data import DatasetError
    from nerfvol.scenes.loader import SceneError

    try:
        path = write_dataset(
            args.scene,
            args.out,
            resolution=args.resolution,
            force=args.force,
            progress=not args.quiet,
        )
    except (SceneError, DatasetError) as e:
        return cli.fail(e)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
