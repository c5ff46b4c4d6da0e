"""The main job, end to end: scene -> cached exact dataset -> training -> evaluation -> run folder.

``run(cfg)`` is what ``scripts/train.py`` calls. A run folder holds

- ``config.toml``: the resolved config (every key, "auto" values decided),
- ``metrics.jsonl``: one line per log step and per periodic evaluation,
- ``metrics.json``: final ``test_psnr``, ``test_ssim``, ``depth_rmse``, ``opacity_rmse``,
  ``train_seconds``, ``steps`` (+ the derived model choices and time-to-PSNR),
- ``test_XXX.png`` (prediction | ground truth | error x4) and ``depth_XXX.png``
  (prediction | ground truth) per test view, ``summary.png`` (the first three of both side by
  side), ``orbit.gif``,
- ``checkpoints/step_XXXXXXXXX.npz`` (atomic; the newest two are kept; a fresh run in a used
  folder starts with an empty ``checkpoints/``).
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import imageio.v3 as iio
import jax
import numpy as np

from nerfvol import checkpoint as ckpt
from nerfvol import config as config_lib
from nerfvol import data as data_lib
from nerfvol import field as field_lib
from nerfvol import train as T
from nerfvol.rays import look_at
from nerfvol.render import render_image
from nerfvol.scenes.loader import load_scene


def _to_u8(img):
    return (np.clip(np.asarray(img), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _depth_to_rgb(depth, lo, hi):
    """Depth as a grey ramp (near = bright); pixels with no density are black."""
    x = np.clip((np.asarray(depth) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    return np.repeat((1.0 - x)[..., None], 3, axis=-1) * (np.asarray(depth)[..., None] > 0)


def write_view_images(
    run_dir: Path, index: int, out, gt_color, gt_depth, depth_range
) -> np.ndarray:
    """``test_XXX.png`` (prediction | truth | 4x error) and ``depth_XXX.png`` (prediction |
    truth); returns the row of all five panels (for ``summary.png``)."""
    err = np.clip(4.0 * np.abs(np.asarray(out.color) - gt_color), 0, 1)
    colour = np.concatenate([out.color, gt_color, err], axis=1)
    iio.imwrite(run_dir / f"test_{index:03d}.png", _to_u8(colour))
    if gt_depth is None:
        return colour
    op = np.maximum(out.opacity, 1e-6)
    pred_d = np.where(out.opacity > 0.05, out.depth / op, 0.0)  # skip near-empty rays
    depth = np.concatenate(
        [_depth_to_rgb(pred_d, *depth_range), _depth_to_rgb(gt_depth, *depth_range)], axis=1
    )
    iio.imwrite(run_dir / f"depth_{index:03d}.png", _to_u8(depth))
    return np.concatenate([colour, depth], axis=1)


def write_orbit_gif(run_dir: Path, su: T.Setup, scene, params):
    """A turntable around the rig's target at its mean elevation, evenly spaced azimuths."""
    frames, chunk = su.cfg.eval.gif_frames, su.cfg.eval.chunk
    rig = scene.rig
    el = np.deg2rad(float(np.mean(rig.elevation_deg)))
    target = np.asarray(rig.target, np.float64)
    imgs = []
    for a in np.linspace(0.0, 2 * np.pi, frames, endpoint=False):
        eye = target + rig.radius * np.array(
            [np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)]
        )
        imgs.append(
            _to_u8(
                render_image(
                    su.field_fn,
                    params,
                    su.renderer,
                    su.test.camera,
                    look_at(eye, target),
                    chunk,
                    su.eval_grid(params),
                ).color
            )
        )
    iio.imwrite(run_dir / "orbit.gif", np.stack(imgs), duration=80, loop=0)


def time_to_psnr(evals: list, thresholds=(25.0, 30.0, 35.0)) -> dict:
    """First training time at which the periodic evaluation reached each PSNR (None: never)."""
    out = {}
    for th in thresholds:
        hit = [e["train_seconds"] for e in evals if e["test_psnr"] >= th]
        out[f"{th:g}"] = hit[0] if hit else None
    return out


def load_data(cfg: config_lib.Config, progress: bool = True):
    """The scene and its cached exact train/test splits (rendered on first use)."""
    scene = load_scene(cfg.scene.file)
    dataset_dir = data_lib.ensure_dataset(
        cfg.scene.file,
        cfg.scene.cache_dir,
        resolution=cfg.scene.resolution or None,
        progress=progress,
    )
    splits = [
        data_lib.read_split(dataset_dir, name, scene.background) for name in ("train", "test")
    ]
    # Train and evaluate on the exact float radiance where it exists, else on the images.
    splits = [s if s.color is not None else s._replace(color=s.images) for s in splits]
    return scene, *splits


# Sections that must not change on --resume (the model, what it is trained on, how it renders).
_FIXED_ON_RESUME = ("scene", "sampling", "field")


def check_resumable(run_dir: Path, cfg: config_lib.Config) -> None:
    """Raise ``ConfigError`` if ``cfg`` changes what the newest checkpoint in ``run_dir`` was
    trained as (``train.steps`` and the other loop/evaluation settings may change)."""
    latest = ckpt.latest(run_dir)
    if latest is None:
        raise FileNotFoundError(f"--resume: no checkpoint in {run_dir / 'checkpoints'}")
    saved = ckpt.meta(latest)["config"]
    now = config_lib.to_dict(cfg)
    changed = [
        f"{sec}.{k}"
        for sec in _FIXED_ON_RESUME
        for k in now[sec]
        if saved.get(sec, {}).get(k) != now[sec][k]
    ]
    if changed:
        raise config_lib.ConfigError(
            f"--resume: {latest} was trained with different {', '.join(changed)}; start a new run (--out) instead"
        )


def prepare_run_dir(cfg: config_lib.Config, run_dir: Path, resume: bool) -> None:
    """Create ``run_dir`` for a fresh run (old checkpoints and metrics cleared) or check that
    ``cfg`` may resume the run in it."""
    if resume:
        check_resumable(run_dir, cfg)
    else:
        # A fresh run in a used folder: the old run's checkpoints must not mix with this one's.
        if (run_dir / "checkpoints").exists():
            shutil.rmtree(run_dir / "checkpoints")
        if (run_dir / "metrics.jsonl").exists():
            (run_dir / "metrics.jsonl").unlink()
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.toml").write_text(config_lib.to_toml(cfg))


def fit_run(su: T.Setup, run_dir: Path, *, resume: bool, progress: bool, writer: bool, log):
    """Train ``su`` (resuming from the newest checkpoint if asked), logging to
    ``run_dir/metrics.jsonl`` and checkpointing; returns ``(FitResult, Logger, EvalSchedule)``."""
    cfg = su.cfg
    state = su.state
    if resume:
        latest = ckpt.latest(run_dir)
        state, _ = ckpt.load(latest, state)
        log(f"resumed from {latest} at step {int(state.step)}")
    metrics_log = run_dir / "metrics.jsonl"

    def sink(rec):
        with open(metrics_log, "a") as fh:
            fh.write(json.dumps(rec) + "\n")

    sink = sink if writer else None
    k = cfg.eval.periodic_views
    keys = ("test_psnr", "test_ssim", "depth_rmse", "opacity_rmse")

    def eval_fn(params):
        ev = su.evaluate(params, views=k)
        return {key: ev[key] for key in keys}

    logger = T.Logger(cfg.train.log_every, sink)
    evals = T.EvalSchedule(eval_fn, cfg.train.eval_every, cfg.train.eval_every_seconds, sink)
    callbacks = [logger]
    if writer:
        rotation = ckpt.Rotation(run_dir, config_lib.to_dict(cfg))
        callbacks += [evals, T.Every(cfg.train.checkpoint_every, rotation)]
    result = T.fit(
        state,
        su.step,
        su.data,
        cfg.train.steps,
        callbacks=callbacks,
        progress=progress,
        max_seconds=cfg.train.max_seconds,
    )
    if writer:
        rotation(result.state)
    return result, logger, evals


def report(
    su: T.Setup, scene, result: T.FitResult, evals: list, run_dir: Path, write_images: bool
) -> dict:
    """Final evaluation on the test views, images, and the ``metrics.json`` summary."""
    cfg = su.cfg
    final = su.evaluate(result.state.params, views=cfg.eval.num_views, keep_images=write_images)
    images = final.pop("images", [])
    curve = [*evals, {"test_psnr": final["test_psnr"], "train_seconds": result.train_seconds}]
    summary = {
        "test_psnr": final["test_psnr"],
        "test_ssim": final["test_ssim"],
        "depth_rmse": final["depth_rmse"],
        "opacity_rmse": final["opacity_rmse"],
        "train_seconds": result.train_seconds,
        "steps": int(result.state.step),
        "per_view_psnr": final["per_view_psnr"],
        "time_to_psnr": time_to_psnr(curve),
        "timing": {
            "train_seconds": "wall time of the training steps only (evaluation, logging and "
            "checkpoints excluded)",
            "time_to_psnr": "train_seconds at the first periodic evaluation (on "
            f"{cfg.eval.periodic_views} test views, every {cfg.train.eval_every} steps and "
            f"every {cfg.train.eval_every_seconds} s of training) at or above each PSNR",
        },
        "depth": "expected termination distance of the medium, int t sigma T dt, with the "
        "exact in-interval termination point (composite's closed form)",
        "samples_per_ray": su.renderer.samples_per_ray,
        "num_params": field_lib.num_params(result.state.params),
        "derived": derived_choices(su),
        "scene": scene.name,
    }
    if write_images:
        write_test_images(su, scene, images, run_dir, result.state.params)
    return summary


def derived_choices(su: T.Setup) -> dict:
    r = su.renderer
    return {
        "viewdirs": su.field_cfg.viewdirs,
        "use_box_bounds": r.use_box_bounds,
        "near": r.near,
        "far": r.far,
        "background": r.background,
    }


def write_test_images(su: T.Setup, scene, images: list, run_dir: Path, params) -> None:
    test = su.test
    n = len(images)
    gt_depth = [None] * n
    lo_hi = (0.0, 1.0)
    if test.depth is not None:
        op = test.opacity[:n]
        gt_depth = np.where(op > 1e-3, test.depth[:n] / np.maximum(op, 1e-6), 0.0)
        valid = gt_depth[gt_depth > 0]
        lo_hi = (float(valid.min()), float(valid.max())) if valid.size else lo_hi
    rows = [
        write_view_images(run_dir, i, out, test.color[i], gt_depth[i], lo_hi)
        for i, out in enumerate(images)
    ]
    iio.imwrite(run_dir / "summary.png", _to_u8(np.concatenate(rows[:3], axis=0)))
    if su.cfg.eval.gif_frames:
        write_orbit_gif(run_dir, su, scene, params)


def run(
    cfg: config_lib.Config,
    *,
    run_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    write_images: bool = True,
    log=print,
) -> dict:
    """Train ``cfg`` and write its run folder; returns the final metrics dict.

    ``run_dir`` defaults to ``train.out_dir / train.name`` (``scripts/train.py`` fills an empty
    name with the config file's name), else ``train.out_dir / <scene name>``.
    """
    wall0 = time.perf_counter()
    scene, train_split, test_split = load_data(cfg, progress)
    run_dir = (
        Path(run_dir)
        if run_dir is not None
        else Path(cfg.train.out_dir) / (cfg.train.name or scene.name)
    )
    writer = jax.process_index() == 0  # one process writes the run folder
    if writer or resume:
        prepare_run_dir(cfg, run_dir, resume) if writer else check_resumable(run_dir, cfg)
    su = T.setup(cfg, scene, train_split, test_split)
    log(
        f"scene {scene.name}: {len(train_split.poses)} train / {len(test_split.poses)} test views "
        f"at {train_split.camera.width}x{train_split.camera.height}; derived {derived_choices(su)}"
    )
    log(
        f"field: {field_lib.num_params(su.state.params)} parameters, "
        f"{su.renderer.samples_per_ray} samples/ray, {su.data.origins.shape[0]} training rays, "
        f"{su.mesh.devices.size} device(s) in {jax.process_count()} process(es)"
    )
    result, _, evals = fit_run(
        su, run_dir, resume=resume, progress=progress, writer=writer, log=log
    )
    if not writer:
        return {"steps": int(result.state.step), "train_seconds": result.train_seconds}
    summary = report(su, scene, result, evals.evals, run_dir, write_images)
    summary["wall_seconds"] = time.perf_counter() - wall0
    (run_dir / "metrics.json").write_text(json.dumps(summary, indent=2))
    log(
        f"test PSNR {summary['test_psnr']:.2f} dB, SSIM {summary['test_ssim']:.4f}, depth RMSE "
        f"{summary['depth_rmse']}, opacity RMSE {summary['opacity_rmse']}, {summary['steps']} "
        f"steps in {summary['train_seconds']:.1f} s of training -> {run_dir}"
    )
    return summary
