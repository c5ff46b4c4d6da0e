"""Re-evaluate a trained run's checkpoint on the test views against the exact ground truth.

    python scripts/eval.py runs/default                 # newest checkpoint
    python scripts/eval.py runs/default --step 1000     # a named one

Writes ``RUN_DIR/eval.json`` with the keys of the run's ``metrics.json`` (``test_psnr``,
``test_ssim``, ``depth_rmse`` and its split at exact opacity 0.5, ``opacity_rmse``, for a scene
file ``floater_opacity`` and ``empty_space_mass`` (``nerfvol.geometry``), ``per_view_psnr``)
plus ``per_view_ssim``,
``step``, ``checkpoint`` and ``num_views``, and the comparison images (``test_XXX.png``,
``depth_XXX.png``, ``summary.png``) in ``RUN_DIR/eval/`` (``--images-dir``). For the
checkpoint the training run ended on, the numbers equal those of ``metrics.json``. Bad input is
one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a clone without install


def build_parser() -> argparse.ArgumentParser:
    from nerfvol.cli import ArgumentParser

    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", help="run folder (config.toml, checkpoints/)")
    p.add_argument("--step", type=int, help="checkpoint step (default: the newest)")
    p.add_argument(
        "--views", type=int, help="test views to evaluate (default: the run's eval.num_views)"
    )
    p.add_argument("--images-dir", help="where the comparison images go (default RUN_DIR/eval)")
    p.add_argument("--no-images", action="store_true", help="write eval.json only")
    return p


def evaluate_run(loaded, views: int | None = None, images_dir: Path | None = None) -> dict:
    """The ``metrics.json`` numbers of ``loaded``'s checkpoint (+ per-view SSIM), rendering
    the comparison images into ``images_dir`` if given."""
    import numpy as np

    from nerfvol import metrics
    from nerfvol.experiment import geometry_metrics, write_test_images

    su = loaded.setup
    n_test = len(su.test.poses)
    views = su.cfg.eval.num_views if views is None else views
    if not 0 <= views <= n_test:
        raise ValueError(f"--views must be in 0..{n_test} (0: all test views), got {views}")
    ev = su.evaluate(loaded.params, views=views, keep_images=True, grid=loaded.grid)
    images = ev.pop("images")
    ssims = [
        metrics.ssim(np.clip(out.color, 0, 1), np.clip(su.test.color[i], 0, 1))
        for i, out in enumerate(images)
    ]
    result = {
        "test_psnr": ev["test_psnr"],
        "test_ssim": ev["test_ssim"],
        "depth_rmse": ev["depth_rmse"],
        "opacity_rmse": ev["opacity_rmse"],
        **geometry_metrics(su, loaded.scene, loaded.params, ev, loaded.grid),
        "per_view_psnr": ev["per_view_psnr"],
        "per_view_ssim": ssims,
        "step": loaded.step,
        "checkpoint": str(loaded.checkpoint),
        "num_views": len(images),
        "scene": loaded.scene.name,
    }
    if images_dir is not None:
        images_dir.mkdir(parents=True, exist_ok=True)
        write_test_images(
            su,
            loaded.scene,
            images,
            images_dir,
            loaded.params,
            ev["per_view_psnr"],
            gif=False,
            grid=loaded.grid,
        )
    return result


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from nerfvol import cli

    try:
        cli.prepare()  # before jax starts
        cli.start_jax()
    except cli.StartError as e:
        return cli.fail(e)
    from nerfvol.experiment import INPUT_ERRORS, load_run

    run_dir = Path(args.run_dir)
    images_dir = None if args.no_images else Path(args.images_dir or run_dir / "eval")
    try:
        if images_dir is not None and images_dir.exists() and not images_dir.is_dir():
            raise ValueError(f"--images-dir {images_dir}: exists and is not a folder")
        loaded = load_run(run_dir, args.step)
        result = evaluate_run(loaded, args.views, images_dir)
        (run_dir / "eval.json").write_text(json.dumps(result, indent=2))
    except (ValueError, *INPUT_ERRORS) as e:
        return cli.fail(e)
    print(
        f"step {result['step']}: test PSNR {result['test_psnr']:.2f} dB, SSIM "
        f"{result['test_ssim']:.4f}, depth RMSE {result['depth_rmse']}, opacity RMSE "
        f"{result['opacity_rmse']} on {result['num_views']} views -> {run_dir / 'eval.json'}"
        + (f", images in {images_dir}" if images_dir else "")
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
