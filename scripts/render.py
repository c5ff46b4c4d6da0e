"""Render a trained run along a camera path to a GIF, an MP4 or a folder of PNG frames.

    python scripts/render.py runs/default                          # orbit -> runs/default/orbit_render.gif
    python scripts/render.py runs/default --path spiral --frames 60 --resolution 256 --out spiral.mp4
    python scripts/render.py runs/default --path test --depth --opacity --out frames/

``--resolution W`` or ``WxH`` may exceed the training resolution (the field is continuous);
``--fov`` is the horizontal field of view in degrees (default: the scene's rig). Colour comes
first; ``--depth`` and ``--opacity`` add panels side by side. MP4 needs imageio's ffmpeg plugin
(``pip install -e ".[video]"``). Bad input is one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a clone without install


def parse_resolution(text: str) -> tuple[int, int]:
    try:
        parts = [int(p) for p in text.lower().split("x")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or min(parts) < 1 or max(parts) > 8192:
        raise argparse.ArgumentTypeError(
            f"resolution must be W or WxH with 1 <= W, H <= 8192, got {text!r}"
        )
    return parts[0], parts[1]


def build_parser() -> argparse.ArgumentParser:
    from nerfvol.cli import ArgumentParser

    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", help="run folder (config.toml, checkpoints/)")
    p.add_argument("--step", type=int, help="checkpoint step (default: the newest)")
    p.add_argument("--path", default="orbit", choices=("orbit", "spiral", "test"))
    p.add_argument("--frames", type=int, default=48, help="frames (orbit, spiral)")
    p.add_argument("--resolution", type=parse_resolution, help="W or WxH (default: training)")
    p.add_argument("--fov", type=float, help="horizontal field of view, degrees")
    p.add_argument("--elevation", type=float, help="elevation, degrees (spiral: its middle)")
    p.add_argument("--radius", type=float, help="camera distance from the target")
    p.add_argument("--depth", action="store_true", help="add a depth panel")
    p.add_argument("--opacity", action="store_true", help="add an opacity panel")
    p.add_argument("--fps", type=float, default=12.0)
    p.add_argument("--chunk", type=int, default=4096, help="rays per rendering chunk")
    p.add_argument("--out", help="FILE.gif, FILE.mp4 or DIR/ (default RUN_DIR/<path>_render.gif)")
    p.add_argument(
        "--tol",
        type=float,
        help="render every pixel to this quadrature tolerance (absolute, per colour channel; "
        "nerfvol.adaptive) instead of the training sample count; the reference is the trained "
        "field's own converged integral. The first partition follows the field's finest scale "
        "(grid cell or encoding half-period), restricted to the run's occupied cells",
    )
    p.add_argument(
        "--max-samples",
        type=int,
        help="with --tol: field evaluations per ray cap (default: 1025, or more where the "
        "field's own start needs it)",
    )
    p.add_argument("--no-progress", action="store_true")
    return p


def check_arguments(args) -> None:
    """``ValueError`` (one line) for a number no rendering can use; before any work."""
    import math

    if args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    if args.chunk < 1:
        raise ValueError(f"--chunk must be >= 1 rays, got {args.chunk}")
    if not (math.isfinite(args.fps) and args.fps > 0):
        raise ValueError(f"--fps must be a finite number > 0, got {args.fps}")
    if args.tol is not None and not (math.isfinite(args.tol) and args.tol > 0):
        raise ValueError(f"--tol must be a finite number > 0, got {args.tol}")
    for name in ("fov", "elevation", "radius"):
        value = getattr(args, name)
        if value is not None and not math.isfinite(value):
            raise ValueError(f"--{name} must be a finite number, got {value}")


def render_view_to_tolerance(loaded, camera, pose, tol, max_samples=None, chunk=1024):
    """One view of a loaded run rendered to ``tol`` (what ``--tol`` does): the first partition
    is the field's own (``adaptive.field_start``: its finest scale, restricted to the run's
    occupied cells when it has an occupancy grid), ``renderer.num_samples`` the floor."""
    from nerfvol.adaptive import field_start, render_image_to_tolerance

    su = loaded.setup
    start = field_start(su.field_fn, loaded.params, loaded.grid)
    return render_image_to_tolerance(
        su.field_fn,
        loaded.params,
        su.renderer,
        camera,
        pose,
        tol,
        start=start,
        grid=loaded.grid,
        max_samples=max_samples,
        chunk=chunk,
    )


def render_path(loaded, args, progress: bool = True):
    """Frames (uint8 ``[n, H, W', 3]``) of ``loaded`` along ``args.path``."""
    import numpy as np
    from tqdm.auto import tqdm

    from nerfvol.rays import Camera
    from nerfvol.render import render_image
    from nerfvol.video import camera_path, frame_panels, normalized_depth, to_u8

    su, scene = loaded.setup, loaded.scene
    cam0 = su.test.camera
    w, h = args.resolution or (cam0.width, cam0.height)
    fov = np.deg2rad(args.fov) if args.fov is not None else cam0.fov_x
    if not 0 < fov < np.pi:
        raise ValueError(f"--fov must be in (0, 180) degrees, got {args.fov}")
    camera = Camera.from_fov(w, h, float(fov))
    poses = camera_path(
        args.path, scene.rig, args.frames, args.elevation, args.radius, su.test.poses
    )
    need = 2 * su.renderer.num_samples + 1
    if args.tol is not None and args.max_samples is not None and args.max_samples < need:
        raise ValueError(
            f"--max-samples must be >= {need} (2 x the run's {su.renderer.num_samples} samples "
            f"per ray + 1: the first partition's evaluations), got {args.max_samples}"
        )
    layers = ("color",) + ("depth",) * args.depth + ("opacity",) * args.opacity
    outs, stats = [], []
    for pose in tqdm(poses, desc="render", unit="frame", disable=not progress, dynamic_ncols=True):
        if args.tol is None:
            out = render_image(
                su.field_fn, loaded.params, su.renderer, camera, pose, args.chunk, loaded.grid
            )
        else:
            out = render_view_to_tolerance(
                loaded, camera, pose, args.tol, args.max_samples, min(args.chunk, 1024)
            )
            stats.append((float(np.mean(out.samples_used)), float(np.mean(out.flagged))))
        outs.append(out)
    if stats:
        mean_samples, flagged = np.mean(stats, axis=0)
        print(
            f"--tol {args.tol:g}: {mean_samples:.0f} field evaluations per ray on average, "
            f"{100 * flagged:.2f} % of pixels flagged (not promised: the capacity or the "
            f"rounds ran out first, or the field's own start did not fit)"
        )
    depth_range = (0.0, 1.0)
    if args.depth:  # one range for the whole path, so the grey levels do not flicker
        d = np.concatenate([normalized_depth(o).ravel() for o in outs])
        d = d[d > 0]
        depth_range = (float(d.min()), float(d.max())) if d.size else depth_range
    return np.stack([to_u8(frame_panels(o, layers, depth_range)) for o in outs])


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from nerfvol import cli

    try:
        cli.prepare()  # before jax starts
        cli.start_jax()
    except cli.StartError as e:
        return cli.fail(e)
    from nerfvol.experiment import INPUT_ERRORS, load_run
    from nerfvol.video import VideoError, check_writable, write_frames

    out = args.out or str(Path(args.run_dir) / f"{args.path}_render.gif")
    try:
        check_arguments(args)
        check_writable(out)  # before any rendering: a missing plugin is found in a second
        loaded = load_run(args.run_dir, args.step)
        frames = render_path(loaded, args, progress=not args.no_progress)
        path = write_frames(out, frames, args.fps)
    except (ValueError, VideoError, *INPUT_ERRORS) as e:
        return cli.fail(e)
    print(
        f"{len(frames)} frames {frames.shape[2]}x{frames.shape[1]} of step {loaded.step} "
        f"({args.path}) -> {path}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
