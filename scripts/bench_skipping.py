"""Empty-space skipping: PSNR versus training time with and without a learned occupancy grid.

    python scripts/bench_skipping.py                 # full run: 4 scenes, 120 s budget each
    python scripts/bench_skipping.py --quick         # default scene, the grid variant, 0.5 s
    python scripts/bench_skipping.py --budget 60     # any budget (seconds of training per run)

Writes benchmarks/skipping.json, benchmarks/skipping.md (scripts/report.py) and
benchmarks/skipping.png.

Every run is configs/default.toml on a scene with a few overrides, trained by
``harness.train_curve`` (through ``train.setup``, the main job's path). The baseline is the same
job without skipping (``sampling.skip=none``: 32 uniform samples per ray inside the box). The
step count is set from a probe's warm step rate so that the learning-rate schedule completes
inside the budget (and training stops at the budget whatever the rate does under load); test
PSNR (2 views) is evaluated every 2.5 s of training, times count from the first step
(compilation included, reported beside them), evaluation time excluded. Per run: field evaluations per
ray, steps/s, time to 25 / 30 / 35 dB, PSNR after 60 and 120 s, and for the learned grid at
the end: occupied fraction, *false-negative cells* (occupied in the exact grid of the scene at
the learned grid's own density threshold, skipped by the learned one), and the colour error
those cells cost the *exact* field (rendered through the learned grid versus through the exact
grid, same candidates, 2048 test rays). The metadata block records the load average.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import harness

from nerfvol import devices  # before jax starts: the training runs use every core

devices.configure()

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol import config as C
from nerfvol import occupancy as O
from nerfvol.experiment import load_data
from nerfvol.rays import camera_rays
from nerfvol.render import render_rays
from nerfvol.scenes import exact_field

SCENES = ("default", "fog", "shell", "mixed")
BASELINE = "no skipping (32 uniform)"
VARIANTS = {
    BASELINE: ["sampling.skip=none"],
    "grid, 32 of 128 (default)": ["sampling.skip=grid", "sampling.skip_candidates=128"],
    "grid, 32 of 128, batch budget": [
        "sampling.skip=grid",
        "sampling.skip_candidates=128",
        "sampling.skip_packing=batch",
    ],
}
# Every variant on the default scene; the baseline and the recommended variant elsewhere.
RECOMMENDED = "grid, 32 of 128 (default)"
THRESHOLDS = (25.0, 30.0, 35.0)
EVAL_SECONDS = 2.5
PSNR_AT = (20.0, 60.0, 120.0)


def grid_report(su, state, scene, test_split) -> dict:
    """The learned grid against the exact grid of the scene at the same density threshold."""
    rule = su.grid_rule
    res = su.cfg.sampling.grid_resolution
    exact = O.from_scene(scene, res, rule.density_threshold)
    learned = state.grid
    fn = O.false_negatives(learned, exact)
    cam = test_split.camera
    rays = [camera_rays(cam, jnp.asarray(p, jnp.float32)) for p in test_split.poses[:2]]
    o = jnp.concatenate([r.origins.reshape(-1, 3) for r in rays])
    d = jnp.concatenate([r.directions.reshape(-1, 3) for r in rays])
    _, _, hit = scene.ray_bounds(o, d)
    keep = np.flatnonzero(np.asarray(hit))[:2048]
    o, d = o[keep], d[keep]
    dense = dataclasses.replace(su.renderer, num_samples=su.renderer.skip_candidates)
    field = exact_field(scene)
    render = jax.jit(lambda grid: render_rays(field, None, dense, o, d, grid=grid))
    ref, lrn = render(exact), render(learned)  # one program (grids of one shape)
    err = jnp.abs(lrn.color - ref.color)
    return {
        "resolution": res,
        "density_threshold": rule.density_threshold,
        "occupied_fraction": float(jnp.mean(learned.occupied)),
        "exact_occupied_fraction": float(jnp.mean(exact.occupied)),
        "false_negative_cells": fn,
        "false_negative_fraction": fn / max(int(jnp.sum(exact.occupied)), 1),
        "fn_colour_rmse": float(jnp.sqrt(jnp.mean(jnp.square(err)))),
        "fn_colour_max": float(jnp.max(err)),
    }


def evaluated_fraction(su, state) -> float:
    """Share of the candidate steps of a training batch that fall in occupied cells."""
    r = su.renderer
    o, d = su.data.rays(np.arange(2048))
    from nerfvol.render import ray_bounds
    from nerfvol.sampling import stratified

    near, far = ray_bounds(r, o, d)
    _, s = stratified(None, near, far, r.skip_candidates)
    x = o[:, None, :] + s[..., None] * d[:, None, :]
    return float(jnp.mean(O.occupied(state.grid, x)))


def run_one(name, overrides, scene_file, budget, data, log, quick=False) -> dict:
    """One variant's curve (harness.train_curve: ``budget`` seconds, 0.5 in a quick run) and,
    with skipping, its learned grid against the scene's exact grid."""
    scene, _, test_split = data
    extra = harness.quick_data_overrides() if quick else []
    cfg = C.load(
        ROOT / "configs/default.toml",
        [f"scene.file={json.dumps(scene_file)}", *overrides, *extra],
    )
    # Quick: the full run's path (a probe, then a time budget) on a half-second budget.
    curve = harness.train_curve(
        cfg, data, seconds=0.5 if quick else budget, eval_every_s=EVAL_SECONDS,
        thresholds=THRESHOLDS, psnr_at=PSNR_AT, probe_steps=3 if quick else 15,
    )  # fmt: skip
    su, state, r = curve.setup, curve.state, curve.setup.renderer
    out = {
        "overrides": overrides,
        "skip": r.skip,
        "candidates": r.skip_candidates or r.num_samples,
        "field_evals_per_ray": r.samples_per_ray,
        **curve.record,
    }
    if r.skip:
        out["grid"] = grid_report(su, state, scene, test_split)
        out["evaluated_candidate_fraction"] = evaluated_fraction(su, state)
    g = out.get("grid", {})
    log(
        f"{scene.name:8s} {name:30s} {out['steps_done']:5d} steps {out['steps_per_s'] or float('nan'):6.2f} it/s "
        f"PSNR {out['final_psnr']:.2f}  ttp {out['time_to_psnr']}  FN {g.get('false_negative_cells')}"
    )
    return out


def plot(result, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(result["scenes"])
    fig, axes = plt.subplots(1, len(scenes), figsize=(4.5 * len(scenes), 3.6), squeeze=False)
    for ax, scene in zip(axes[0], scenes, strict=True):
        for name, r in result["scenes"][scene].items():
            t, p = zip(*r["curve"], strict=True)
            ax.plot(t, p, label=name, lw=1.5 if name != BASELINE else 2.5)
        ax.set_title(scene)
        ax.set_xlabel("training time (s)")
        ax.set_ylabel("test PSNR (dB)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    ap = harness.parser(__doc__)
    ap.add_argument("--budget", type=float, default=120.0, help="seconds of training per run")
    args = ap.parse_args(argv)
    if not args.budget > 0:
        ap.error(f"--budget must be > 0 seconds, got {args.budget}")
    run = harness.begin("skipping", args)
    scenes = ("default",) if args.quick else SCENES
    extra = harness.quick_data_overrides() if args.quick else []
    result = {"budget_s": args.budget, "scenes": {}}
    for name in scenes:
        scene_file = f"synthetic_scenes/{name}.toml"
        cfg = C.load(
            ROOT / "configs/default.toml", [f"scene.file={json.dumps(scene_file)}", *extra]
        )
        data = load_data(cfg, progress=False)
        keep = (RECOMMENDED,) if args.quick else (BASELINE, RECOMMENDED)  # quick: the grid path
        variants = (
            VARIANTS if name == "default" and not args.quick else {k: VARIANTS[k] for k in keep}
        )
        result["scenes"][name] = {
            v: run_one(v, ov, scene_file, args.budget, data, print, args.quick)
            for v, ov in variants.items()
        }
    harness.write(run, result, timing="curves: train.fit's training seconds from the first step")
    plot(result, run.out / "skipping.png")


if __name__ == "__main__":
    main()
