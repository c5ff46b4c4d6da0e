"""The main job, end to end: scene -> cached exact dataset -> training -> evaluation -> run folder.

With ``[data] path = "DIR"`` the data is a Blender-format folder instead (``load_folder``):
no scene file, no exact colour; bounds, background and isotropy come from the folder, the
config or the cameras (``nerfvol.data.open_folder``).

``run(cfg)`` is what ``scripts/train.py`` calls. A run folder holds

- ``config.toml``: the resolved config (every key, "auto" values decided),
- ``metrics.jsonl``: one line per log step and per periodic evaluation,
- ``metrics.json``: final ``test_psnr``, ``test_ssim``, ``depth_rmse`` (and its splits at
  exact opacity 0.5, ``depth_rmse_opaque`` / ``_clear``, and at the exact silhouette,
  ``depth_rmse_edge`` / ``_off_edge``), ``opacity_rmse``, for a scene file
  ``floater_opacity`` (mean, p99, max) and ``empty_space_mass`` (``nerfvol.geometry``),
  ``train_seconds``, ``steps`` (+ the derived model choices and time-to-PSNR);
  ``ground_truth`` says what each metric is measured against (``exact``: true / false /
  null = not measured) and, for a folder, ``data`` records its path, views, bounds and how
  bounds, background and isotropy were decided,
- ``test_XXX.png`` (prediction | ground truth | error x4) and ``depth_XXX.png``
  (prediction | ground truth) per test view, ``summary.png`` (the first three of both side by
  side), every panel enlarged with nearest neighbour to at least 256 px under a caption row
  (view, PSNR), ``orbit.gif``,
- ``checkpoints/step_XXXXXXXXX.npz`` (atomic; the newest two are kept; a fresh run in a used
  folder starts with an empty ``checkpoints/``).
- ``.lock``: held (``flock``) by the one process writing the folder, which it names
  (``nerfvol.runlock``); a second writer is refused before anything in the folder changes.

``load_run(run_dir, step=None)`` rebuilds a finished run (its ``Setup`` and a checkpoint's
parameters) for ``scripts/render.py``, ``eval.py`` and ``export_mesh.py``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import shutil
import time
from pathlib import Path
from typing import NamedTuple

import imageio.v3 as iio
import jax
import numpy as np

from nerfvol import checkpoint as ckpt
from nerfvol import compile_cache, devices, geometry, native, runlock
from nerfvol import config as config_lib
from nerfvol import data as data_lib
from nerfvol import field as field_lib
from nerfvol import train as T
from nerfvol.rays import look_at
from nerfvol.render import render_views
from nerfvol.scenes.loader import SceneError, load_scene

# What a user's input can raise (a config, a scene or data folder, a checkpoint, a path): the
# scripts turn these into one line on stderr and exit status 2.
INPUT_ERRORS = (
    config_lib.ConfigError,
    SceneError,
    data_lib.DatasetError,
    ckpt.CheckpointError,
    runlock.RunFolderBusy,  # a second writer on one run folder
    OSError,  # a missing file, a folder that cannot be created, a full disk
)


def _to_u8(img):
    return (np.clip(np.asarray(img), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _depth_to_rgb(depth, lo, hi):
    """Depth as a grey ramp (near = bright); pixels with no density are black."""
    x = np.clip((np.asarray(depth) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    return np.repeat((1.0 - x)[..., None], 3, axis=-1) * (np.asarray(depth)[..., None] > 0)


# Pictures people can read: every panel is enlarged by an integer factor (nearest neighbour,
# so each rendered pixel stays one visible block) to at least PANEL_MIN_PX, with a caption row.
PANEL_MIN_PX = 256
CAPTION_PX = 24


def upscale_factor(height: int, width: int, min_px: int = PANEL_MIN_PX) -> int:
    """Smallest integer factor that makes the shorter side of an image at least ``min_px``."""
    return max(1, -(-min_px // max(1, min(height, width))))


def upscale(img, factor: int) -> np.ndarray:
    """Nearest-neighbour enlargement ``[H, W, C] -> [factor H, factor W, C]``."""
    return np.repeat(np.repeat(np.asarray(img), factor, axis=0), factor, axis=1)


def caption_row(width: int, text: str, height: int = CAPTION_PX) -> np.ndarray:
    """A ``[height, width, 3]`` uint8 strip with ``text`` in light grey on dark grey."""
    from PIL import Image, ImageDraw, ImageFont

    img = Image.new("RGB", (int(width), int(height)), (32, 32, 36))
    try:
        font = ImageFont.load_default(size=int(height * 0.62))
    except TypeError:  # Pillow without FreeType: the fixed bitmap font
        font = ImageFont.load_default()
    ImageDraw.Draw(img).text((6, height // 2), text, fill=(235, 235, 235), font=font, anchor="lm")
    return np.asarray(img)


def captioned(panels: list, caption: str, min_px: int = PANEL_MIN_PX) -> np.ndarray:
    """Panels (float in [0, 1] or uint8, one height) side by side, each enlarged to at least
    ``min_px`` with nearest neighbour, under a one-line caption row: uint8 ``[H', W', 3]``."""
    u8 = [p if np.asarray(p).dtype == np.uint8 else _to_u8(p) for p in panels]
    f = upscale_factor(*u8[0].shape[:2], min_px)
    row = np.concatenate([upscale(p, f) for p in u8], axis=1)
    return np.concatenate([caption_row(row.shape[1], caption), row], axis=0)


def view_caption(index: int, psnr: float | None, names: str) -> str:
    head = f"view {index}" + (f"   PSNR {psnr:.2f} dB" if psnr is not None else "")
    return f"{head}   |   {names}"


def write_view_images(
    run_dir: Path, index: int, out, gt_color, gt_depth, depth_range, psnr: float | None = None
) -> np.ndarray:
    """``test_XXX.png`` (prediction | truth | 4x error) and ``depth_XXX.png`` (prediction |
    truth), panels enlarged to at least ``PANEL_MIN_PX`` under a caption row (view, PSNR);
    returns the captioned row of all five panels (for ``summary.png``)."""
    err = np.clip(4.0 * np.abs(np.asarray(out.color) - gt_color), 0, 1)
    colour = [out.color, gt_color, err]
    names = "prediction | ground truth | 4x error"
    iio.imwrite(
        run_dir / f"test_{index:03d}.png", captioned(colour, view_caption(index, psnr, names))
    )
    if gt_depth is None:
        return captioned(colour, view_caption(index, psnr, names))
    op = np.maximum(out.opacity, 1e-6)
    pred_d = np.where(out.opacity > 0.05, out.depth / op, 0.0)  # skip near-empty rays
    depth = [_depth_to_rgb(pred_d, *depth_range), _depth_to_rgb(gt_depth, *depth_range)]
    d_names = "predicted depth | true depth"
    iio.imwrite(
        run_dir / f"depth_{index:03d}.png", captioned(depth, view_caption(index, psnr, d_names))
    )
    return captioned(colour + depth, view_caption(index, psnr, f"{names} | {d_names}"))


def write_orbit_gif(run_dir: Path, su: T.Setup, scene, params, grid=None):
    """A turntable around the rig's target at its mean elevation, evenly spaced azimuths."""
    frames, chunk = su.cfg.eval.gif_frames, su.cfg.eval.chunk
    rig = scene.rig
    el = np.deg2rad(float(np.mean(rig.elevation_deg)))
    target = np.asarray(rig.target, np.float64)
    a = np.linspace(0.0, 2 * np.pi, frames, endpoint=False)
    eyes = target + rig.radius * np.stack(
        [np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.full_like(a, np.sin(el))], axis=-1
    )
    poses = np.stack([look_at(eye, target) for eye in eyes])
    grid = grid if grid is not None else su.eval_grid(params)  # once, not per frame
    out = render_views(su.field_fn, params, su.renderer, su.test.camera, poses, chunk, grid)
    iio.imwrite(run_dir / "orbit.gif", _to_u8(out.color), duration=80, loop=0)


def step_rate(step, state, data, n: int = 10, warmup: int = 1):
    """Warm steps per second of a jitted ``step(state, data)`` (``warmup`` calls first, one
    of them compiles) and the state after them (the step donates its input state)."""
    for _ in range(warmup):
        state, m = step(state, data)
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for _ in range(n):
        state, m = step(state, data)
    jax.block_until_ready(m)
    return n / (time.perf_counter() - t0), state


def step_memory(su: T.Setup) -> dict:
    """Memory of a setup's training step in MB: the state (parameters, optimiser moments,
    occupancy grid) and XLA's temporary buffers of the compiled step (activations, per
    device), from ``memory_analysis`` of the compiled program; None where XLA gives none."""
    state_mb = sum(x.nbytes for x in jax.tree_util.tree_leaves(su.state)) / 1e6
    try:
        ma = su.step.lower(su.state, su.data).compile().memory_analysis()
        temp_mb = ma.temp_size_in_bytes / 1e6
    except Exception:  # a backend without memory analysis: report the state alone
        temp_mb = None
    return {"state_MB": state_mb, "step_temp_MB": temp_mb}


def psnr_at(curve, seconds):
    """PSNR of the last ``(train_seconds, psnr)`` point at or before ``seconds`` (None: none)."""
    hit = [p for t, p in curve if t <= seconds]
    return hit[-1] if hit else None


def time_to_psnr(evals: list, thresholds=(25.0, 30.0, 35.0)) -> dict:
    """First training time at which the periodic evaluation reached each PSNR (None: never)."""
    out = {}
    for th in thresholds:
        hit = [e["train_seconds"] for e in evals if e["test_psnr"] >= th]
        out[f"{th:g}"] = hit[0] if hit else None
    return out


def load_data(cfg: config_lib.Config, progress: bool = True):
    """``(scene, train, test)``: with ``[data] path`` the folder's splits and a
    ``data.FolderScene`` built from it and the ``[data]`` section (see ``load_folder``);
    otherwise the scene file and its cached exact splits (rendered on first use)."""
    if cfg.data.path:
        return load_folder(cfg)
    scene = load_scene(cfg.scene.file)
    dataset_dir = data_lib.ensure_dataset(
        cfg.scene.file,
        cfg.scene.cache_dir,
        resolution=cfg.scene.resolution or None,
        train_views=cfg.scene.train_views or None,
        progress=progress,
    )
    # Train and evaluate on the exact float radiance where it exists, else on the images: one
    # float32 copy a split instead of two (the PNGs are checked, not kept; 192 MB less for 100
    # views of 400 x 400; the training pixels are gathered from it once).
    splits = [
        data_lib.read_split(dataset_dir, name, scene.background, images=False)
        for name in ("train", "test")
    ]
    splits = [s if s.color is not None else s._replace(color=s.images) for s in splits]
    return scene, *splits


def load_folder(cfg: config_lib.Config):
    """The ``[data]`` section's folder as ``(FolderScene, train, test)`` (``data.open_folder``);
    ``ConfigError`` for keys that contradict each other."""
    d = cfg.data
    if cfg.scene.resolution:
        raise config_lib.ConfigError(
            f"scene.resolution = {cfg.scene.resolution} renders a scene file; with data.path "
            "use data.downscale = k instead (or remove data.path)"
        )
    if cfg.scene.train_views:
        raise config_lib.ConfigError(
            f"scene.train_views = {cfg.scene.train_views} renders a scene file; a data.path "
            "folder trains on the views it holds (remove one of the two)"
        )
    given = d.box_min != (0.0, 0.0, 0.0) or d.box_max != (0.0, 0.0, 0.0)
    if d.bounds == "box":
        if not all(a < b for a, b in zip(d.box_min, d.box_max, strict=True)):
            raise config_lib.ConfigError(
                f'data.bounds = "box" needs data.box_min < data.box_max in every axis, got '
                f"{list(d.box_min)} and {list(d.box_max)}"
            )
        bounds = (d.box_min, d.box_max)
    elif given:
        raise config_lib.ConfigError(
            f'data.box_min / data.box_max are only used with data.bounds = "box" (now '
            f'"{d.bounds}"): set bounds = "box" or remove them'
        )
    else:
        bounds = d.bounds
    return data_lib.open_folder(
        d.path,
        background=d.background,
        downscale=d.downscale,
        bounds=bounds,
        pad=d.pad,
        isotropic=d.isotropic,
    )


# What must not change on --resume: the model, what it is trained on, how it renders, what it
# minimises and how (the optimiser and loss sections, the batch and the seed the batches are
# drawn from). The loop's length and its logging, evaluation and checkpoint periods may.
_FIXED_ON_RESUME = ("scene", "data", "sampling", "field", "optim", "loss")
_FIXED_TRAIN_KEYS = ("batch_rays", "seed")


def check_resumable(run_dir: Path, cfg: config_lib.Config, train_split=None) -> Path:
    """The newest intact checkpoint in ``run_dir``, to resume from; ``ConfigError`` if ``cfg``
    changes what it was trained as (``train.steps`` and the other loop/evaluation settings may
    change). Looked up once per run, so that a damaged newer one is reported once. With the
    training split, ``[loss] distortion = "auto"`` compares as the weight it decides on that
    data (a run trained before "auto" was the default, with 0, resumes where "auto" decides 0)."""
    latest = ckpt.latest(run_dir)
    if latest is None:
        raise FileNotFoundError(f"--resume: no checkpoint in {run_dir / 'checkpoints'}")
    saved = ckpt.meta(latest)["config"]
    now = config_lib.to_dict(cfg)
    fixed = [(sec, k) for sec in _FIXED_ON_RESUME for k in now[sec]]
    fixed += [("train", k) for k in _FIXED_TRAIN_KEYS]
    default = config_lib.to_dict(config_lib.Config())  # a key older checkpoints did not have

    @functools.cache
    def auto():  # decided once: it reads every training pixel
        return T.auto_distortion(train_split)

    def decided(sec, k, value):
        if (sec, k) == ("loss", "distortion") and value == "auto" and train_split is not None:
            return auto()
        return value

    def was(sec, k):
        return decided(sec, k, saved.get(sec, {}).get(k, default[sec][k]))

    changed = [f"{sec}.{k}" for sec, k in fixed if was(sec, k) != decided(sec, k, now[sec][k])]
    if changed:
        raise config_lib.ConfigError(
            f"--resume: {latest} was trained with different {', '.join(changed)}; start a new run (--out) instead"
        )
    return latest


def prepare_run_dir(
    cfg: config_lib.Config, run_dir: Path, resume: bool, train_split=None
) -> Path | None:
    """Create ``run_dir`` for a fresh run (old checkpoints and metrics cleared; returns None) or
    check that ``cfg`` may resume the run in it (returns :func:`check_resumable`'s checkpoint)."""
    start = None
    if resume:
        start = check_resumable(run_dir, cfg, train_split)
    else:
        # A fresh run in a used folder: the old run's checkpoints must not mix with this one's.
        if (run_dir / "checkpoints").exists():
            shutil.rmtree(run_dir / "checkpoints")
        if (run_dir / "metrics.jsonl").exists():
            (run_dir / "metrics.jsonl").unlink()
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.toml").write_text(config_lib.to_toml(cfg))
    return start


def fit_run(
    su: T.Setup, run_dir: Path, *, resume_from: Path | None, progress: bool, writer: bool, log
):
    """Train ``su`` (from the checkpoint ``resume_from``, :func:`check_resumable`'s, if given),
    logging to ``run_dir/metrics.jsonl`` and checkpointing; returns ``(FitResult, Logger,
    EvalSchedule)``."""
    cfg = su.cfg
    state = su.state
    n_dev = int(su.mesh.devices.size)
    if resume_from is not None:
        trained_on = ckpt.meta(resume_from).get("mesh_devices")
        if trained_on is not None and trained_on != n_dev:
            raise config_lib.ConfigError(
                f"--resume: {resume_from} was trained on a mesh of {trained_on} device(s), this "
                f"process has {n_dev}; the result would not be bit-exact (the gradient "
                f"reduction order changes). Resume with --host-devices {trained_on} (or "
                f"NERFVOL_HOST_DEVICES={trained_on}), or start a new run"
            )
        state, _ = T.restore(resume_from, su)
        log(f"resumed from {resume_from} at step {int(state.step)}")
    metrics_log = run_dir / "metrics.jsonl"

    def sink(rec):
        with open(metrics_log, "a") as fh:
            fh.write(json.dumps(rec) + "\n")

    sink = sink if writer else None
    k, px = cfg.eval.periodic_views, cfg.eval.periodic_pixels
    keys = ("test_psnr", "test_ssim", "depth_rmse", "opacity_rmse")

    def eval_fn(state):
        t0 = time.perf_counter()
        ev = su.evaluate(state.params, views=k, grid=state.grid, pixels=px)
        return {**{key: ev[key] for key in keys}, "eval_seconds": time.perf_counter() - t0}

    logger = T.Logger(cfg.train.log_every, sink)
    evals = T.EvalSchedule(eval_fn, cfg.train.eval_every, cfg.train.eval_every_seconds, sink)
    callbacks = [logger]
    if writer:
        rotation = ckpt.Rotation(run_dir, config_lib.to_dict(cfg), extra={"mesh_devices": n_dev})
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
    su: T.Setup,
    scene,
    result: T.FitResult,
    evals: list,
    run_dir: Path,
    write_images: bool,
) -> dict:
    """Final evaluation on the test views, images, and the ``metrics.json`` summary."""
    cfg = su.cfg
    grid = result.state.grid
    t0 = time.perf_counter()
    keep = cfg.eval.keep_views if write_images else 0
    final = su.evaluate(result.state.params, views=cfg.eval.num_views, keep_images=keep, grid=grid)
    final_seconds = time.perf_counter() - t0
    images = final.pop("images", [])
    curve = [*evals, {"test_psnr": final["test_psnr"], "train_seconds": result.train_seconds}]
    summary = {
        "test_psnr": final["test_psnr"],
        "test_ssim": final["test_ssim"],
        "depth_rmse": final["depth_rmse"],
        "opacity_rmse": final["opacity_rmse"],
        **geometry_metrics(su, scene, result.state.params, final, grid),
        "train_seconds": result.train_seconds,
        "steps": int(result.state.step),
        "per_view_psnr": final["per_view_psnr"],
        "time_to_psnr": time_to_psnr(curve),
        **fixed_costs(su, result, curve),
        "timing": timing_docs(cfg),
        "evaluation": evaluation_record(cfg, final, final_seconds, evals),
        "depth": "expected termination distance of the medium, int t sigma T dt, with the "
        "exact in-interval termination point (composite's closed form)",
        "samples_per_ray": su.renderer.samples_per_ray,
        "num_params": field_lib.num_params(result.state.params),
        "derived": derived_choices(su),
        "devices": {**devices.describe(), "mesh_devices": int(su.mesh.devices.size)},
        "composite_kernel": {k: v for k, v in native.status().items() if k != "path"},
        "scene": scene.name,
        "ground_truth": metric_sources(scene, su.test),
    }
    if isinstance(scene, data_lib.FolderScene):
        summary["data"] = {
            "path": str(scene.root),
            "downscale": cfg.data.downscale,
            "resolution": [su.test.camera.width, su.test.camera.height],
            "views": scene.views,
            "bounds": {"min": list(scene.bounds[0]), "max": list(scene.bounds[1])},
            "decided_by": scene.sources,
        }
    if write_images:
        write_test_images(
            su, scene, images, run_dir, result.state.params, final["per_view_psnr"], grid=grid
        )
    return summary


def timing_docs(cfg: config_lib.Config) -> dict:
    """What each time in ``metrics.json`` measures, in words."""
    return {
        "train_seconds": "wall time of the training steps only (evaluation, logging and "
        "checkpoints excluded; the first step's compile included, the kernel build not)",
        "time_to_psnr": "train_seconds at the first periodic evaluation (on "
        f"{periodic_what(cfg)}, every {cfg.train.eval_every} steps and "
        f"every {cfg.train.eval_every_seconds} s of training) at or above each PSNR",
        **FIXED_COST_DOCS,
    }


def geometry_metrics(su: T.Setup, scene, params, final: dict, grid=None) -> dict:
    """The depth RMSE splits at exact opacity 0.5 and at the exact silhouette (from ``final``,
    an evaluation) and, for a scene file, the floater metrics of ``nerfvol.geometry`` on the
    evaluated test views (a folder has no exact empty space to measure against)."""
    out = {k: final.get(k) for k in geometry.DEPTH_SPLIT_KEYS}
    if isinstance(scene, data_lib.FolderScene):
        return out
    n = len(final["per_view_psnr"])
    devices.release_free_heap()  # what the final evaluation freed
    fl = geometry.run_metrics(
        scene, su.field_fn, params, su.renderer, su.test.camera, su.test.poses[:n], grid=grid
    )
    return {**out, **fl, "geometry": geometry.GEOMETRY_DOC}


def evaluation_record(cfg, final: dict, final_seconds: float, evals: list) -> dict:
    """What evaluation cost: the final one's seconds and views, the periodic ones' count and
    total seconds (excluded from ``train_seconds``), and what they measured."""
    return {
        "final_seconds": final_seconds,
        "final_views": len(final["per_view_psnr"]),
        "periodic": periodic_what(cfg),
        "periodic_count": len(evals),
        "periodic_seconds": sum(e.get("eval_seconds", 0.0) for e in evals),
    }


def periodic_what(cfg: config_lib.Config) -> str:
    """What periodic evaluation measures, in words (for ``metrics.json``)."""
    if cfg.eval.periodic_pixels:
        return (
            f"{cfg.eval.periodic_pixels} fixed random pixels of all test views (PSNR of their "
            "pooled MSE)"
        )
    return f"the first {cfg.eval.periodic_views} test views (mean of per-view PSNRs)"


FIXED_COST_DOCS = {
    "build_seconds": "building the fused CPU kernels (once per machine; at set-up, "
    "before training starts; 0 when a build was loaded)",
    "compile_seconds": "per compiled program, its first call's wall time minus a later "
    "call's (step: the first training step minus the median of the next ten; evaluation: "
    "the first periodic evaluation minus the fastest later one): compiling it, or loading "
    "it from the persistent compilation cache",
    "time_to_psnr_compiled": "time_to_psnr counted from the end of the first training step",
    "compile_cache": "the persistent compilation cache (nerfvol.compile_cache): its folder, "
    "and over the whole process the programs that asked it, its hits and misses, and the "
    "seconds spent tracing, lowering and compiling (or loading) every program",
}


def fixed_costs(su: T.Setup, result: T.FitResult, curve: list) -> dict:
    """What a run pays once, beside ``train_seconds`` (see ``FIXED_COST_DOCS``; ``curve``:
    the periodic evaluations, each with its ``eval_seconds``, then the final one)."""
    first = result.first_step_seconds or 0.0
    ev = [e["eval_seconds"] for e in curve if "eval_seconds" in e]
    compiled = [{**e, "train_seconds": e["train_seconds"] - first} for e in curve]
    return {
        "build_seconds": su.build_seconds,
        "first_step_seconds": result.first_step_seconds,
        "compile_seconds": {
            "step": result.compile_seconds,
            "evaluation": max(ev[0] - min(ev[1:]), 0.0) if len(ev) > 1 else None,
        },
        "time_to_psnr_compiled": time_to_psnr(compiled),
        "compile_cache": compile_cache.describe(),
    }


def metric_sources(scene, test) -> dict:
    """What each final metric is measured against: ``{metric: {"exact": bool | None,
    "against": str}}`` (``exact`` None: not measured, and why)."""
    if not isinstance(scene, data_lib.FolderScene):
        kind = scene.ground_truth_kind()
        solver = "the scene's analytic solver (float64)"

        def entry(k):
            if k == "exact":
                return {"exact": True, "against": f"exact: {solver}"}
            return {"exact": False, "against": f"{k}: {solver}, |error| <= {kind.bound:g} per ray"}

        color, depth = entry(kind.color), entry(kind.depth)
        return {
            "test_psnr": color,
            "test_ssim": color,
            "depth_rmse": depth,
            "opacity_rmse": entry("exact"),
        }
    images = {
        "exact": False,
        "against": f"the dataset's test images ({scene.root}/transforms_test.json; 8-bit, "
        "RGBA composited onto the background)",
    }
    out = {"test_psnr": images, "test_ssim": images}
    gt = scene.meta.get("ground_truth", {}) if isinstance(scene.meta, dict) else {}
    for key, field in (("depth_rmse", "depth"), ("opacity_rmse", "opacity")):
        if getattr(test, field) is None:
            out[key] = {
                "exact": None,
                "against": f"not measured: the dataset carries no {field} (.npz files)",
            }
        else:
            kind = "exact" if field == "opacity" else gt.get(field, "unknown")
            out[key] = {
                "exact": kind == "exact",
                "against": f"{kind}: the dataset's .npz ground truth (written by nerfvol)",
            }
    return out


def derived_choices(su: T.Setup) -> dict:
    r = su.renderer
    return {
        "viewdirs": su.field_cfg.viewdirs,
        "use_box_bounds": r.use_box_bounds,
        "near": r.near,
        "far": r.far,
        "background": r.background,
        "skip": bool(r.skip_candidates),
        "skip_candidates": r.skip_candidates,
        "field_evaluations_per_ray": r.samples_per_ray,
        "lr": T.learning_rate(su.cfg.optim, su.field_cfg),
        **_grid_shape(su),
        **({"loss_distortion": su.loss_cfg.distortion} if su.loss_cfg is not None else {}),
    }


def _grid_shape(su: T.Setup) -> dict:
    """The grid field's levels and finest resolution, and how the data sized them."""
    f = su.field_cfg
    if f.encoding != "hashgrid":
        return {}
    out = {"grid_levels": f.grid_levels, "grid_max_res": f.grid_max_res}
    if su.field_sizing:
        out["grid_sized_by_data"] = su.field_sizing
    return out


def write_test_images(
    su: T.Setup,
    scene,
    images: list,
    run_dir: Path,
    params,
    per_view_psnr: list | None = None,
    gif: bool = True,
    grid=None,
) -> None:
    """Per-view PNGs and ``summary.png`` (first three views) of ``images`` (``render_image``
    outputs of the first test views) in ``run_dir``; ``orbit.gif`` too if ``gif`` and the
    config asks for frames."""
    test = su.test
    n = len(images)
    gt_depth = [None] * n
    lo_hi = (0.0, 1.0)
    if test.depth is not None:
        op = test.opacity[:n]
        gt_depth = np.where(op > 1e-3, test.depth[:n] / np.maximum(op, 1e-6), 0.0)
        valid = gt_depth[gt_depth > 0]
        lo_hi = (float(valid.min()), float(valid.max())) if valid.size else lo_hi
    psnrs = list(per_view_psnr) if per_view_psnr is not None else [None] * n
    rows = [
        write_view_images(run_dir, i, out, test.color[i], gt_depth[i], lo_hi, psnrs[i])
        for i, out in enumerate(images)
    ]
    iio.imwrite(run_dir / "summary.png", np.concatenate(rows[:3], axis=0))
    if gif and su.cfg.eval.gif_frames:
        write_orbit_gif(run_dir, su, scene, params, grid)


class LoadedRun(NamedTuple):
    """A trained run rebuilt from its folder: the ``Setup`` (renderer, field, test split), the
    scene, the checkpoint's parameters, its step and path, the occupancy grid it was
    trained through (None without skipping) and its training ``views``: ``(camera, poses
    [N, 4, 4])``, what the data saw of the scene."""

    setup: T.Setup
    scene: object
    params: dict
    step: int
    checkpoint: Path
    grid: object = None
    views: tuple | None = None


def load_run(run_dir: str | Path, step: int | None = None) -> LoadedRun:
    """Rebuild the ``Setup`` of the run in ``run_dir`` from its ``config.toml`` and restore the
    newest checkpoint (or the one of ``step``). Raises ``FileNotFoundError`` naming what is
    missing (the folder, its config, the checkpoint, with the steps that exist)."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.toml").is_file():
        raise FileNotFoundError(f"{run_dir} is not a run folder (no config.toml in it)")
    if step is None:
        path = ckpt.latest(run_dir)
        if path is None:
            raise FileNotFoundError(f"no checkpoint in {run_dir / 'checkpoints'}")
    else:
        path = run_dir / "checkpoints" / f"step_{int(step):09d}.npz"
        if not path.is_file():
            have = sorted(ckpt.step_of(p) for p in (run_dir / "checkpoints").glob("step_*.npz"))
            raise FileNotFoundError(
                f"no checkpoint for step {step} in {run_dir / 'checkpoints'}; steps there: "
                f"{', '.join(map(str, have)) or 'none'}"
            )
    cfg = config_lib.load(run_dir / "config.toml")
    compile_cache.enable(cfg.train.compile_cache)  # before loading the data compiles
    scene, train_split, test_split = load_data(cfg, progress=False)
    su = T.setup(cfg, scene, train_split, test_split)
    state, _ = T.restore(path, su)
    views = (train_split.camera, np.asarray(train_split.poses))
    return LoadedRun(su, scene, state.params, int(state.step), path, state.grid, views)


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
    compile_cache.enable(cfg.train.compile_cache)  # before loading the data compiles
    data = list(load_data(cfg, progress))  # [scene, train, test]: _run_in empties it
    scene = data[0]
    run_dir = (
        Path(run_dir)
        if run_dir is not None
        else Path(cfg.train.out_dir) / (cfg.train.name or scene.name)
    )
    writer = jax.process_index() == 0  # one process writes the run folder
    # ... and one writer at a time (nerfvol.runlock): a second is refused before any change.
    with runlock.hold(run_dir) if writer else contextlib.nullcontext():
        return _run_in(
            cfg,
            data,
            run_dir,
            resume,
            progress,
            write_images,
            log,
            writer,
            wall0,
        )


def _run_in(cfg, data, run_dir, resume, progress, write_images, log, writer, wall0) -> dict:
    """``run``'s work in ``run_dir`` (owned by this process if ``writer``). ``data``: the list
    ``[scene, train_split, test_split]``, emptied here so that the training split's host
    arrays (colour, opacity, depth: 320 MB at 100 views of 400 x 400) are freed once ``setup``
    has made the training pixels from them."""
    scene, train_split, test_split = data
    data.clear()
    start = None
    if writer:
        start = prepare_run_dir(cfg, run_dir, resume, train_split)
    elif resume:
        start = check_resumable(run_dir, cfg, train_split)
    su = T.setup(cfg, scene, train_split, test_split)
    log(
        f"scene {scene.name}: {len(train_split.poses)} train / {len(test_split.poses)} test views "
        f"at {train_split.camera.width}x{train_split.camera.height}; derived {derived_choices(su)}"
    )
    del train_split, test_split  # su.test holds what evaluation needs
    devices.release_free_heap()  # the training split's host arrays, freed above
    log(
        f"field: {field_lib.num_params(su.state.params)} parameters, "
        f"{su.renderer.samples_per_ray} samples/ray, {su.data.num_rays} training rays, "
        f"{su.mesh.devices.size} device(s) in {jax.process_count()} process(es)"
    )
    result, _, evals = fit_run(
        su, run_dir, resume_from=start, progress=progress, writer=writer, log=log
    )
    if not writer:
        return {"steps": int(result.state.step), "train_seconds": result.train_seconds}
    # The last checkpoint is written: evaluate from one copy of the parameters.
    result = dataclasses.replace(result, state=T.evaluation_state(result.state))
    devices.release_free_heap()
    summary = report(su, scene, result, evals.evals, run_dir, write_images)
    summary["wall_seconds"] = time.perf_counter() - wall0
    (run_dir / "metrics.json").write_text(json.dumps(summary, indent=2))
    log(
        f"test PSNR {summary['test_psnr']:.2f} dB, SSIM {summary['test_ssim']:.4f}, depth RMSE "
        f"{summary['depth_rmse']}, opacity RMSE {summary['opacity_rmse']}, {summary['steps']} "
        f"steps in {summary['train_seconds']:.1f} s of training -> {run_dir}"
    )
    return summary
