"""Empty-space skipping: PSNR versus training time with and without a learned occupancy grid.

    python scripts/bench_skipping.py                 # full run: 4 scenes, 120 s budget each
    python scripts/bench_skipping.py --quick         # default scene, 2 configurations, 20 s
    python scripts/bench_skipping.py --budget 60     # any budget (seconds of training per run)

Writes benchmarks/skipping.json, benchmarks/skipping.md and benchmarks/skipping.png.

Every run is configs/default.toml on a scene with a few overrides, through ``train.setup``
(the main job's path). The baseline is the same job without skipping (``sampling.skip=none``:
32 uniform samples per ray inside the box). The step count is set from a measured warm step
rate so that the learning-rate schedule completes inside the budget (and training stops at the
budget whatever the rate does under load); test PSNR (2 views) is
evaluated every 2.5 s of training, evaluation time excluded. Per run: field evaluations per
ray, steps/s, time to 25 / 30 / 35 dB, PSNR after 60 and 120 s, and for the learned grid at
the end: occupied fraction, *false-negative cells* (occupied in the exact grid of the scene at
the learned grid's own density threshold, skipped by the learned one), and the colour error
those cells cost the *exact* field (rendered through the learned grid versus through the exact
grid, same candidates, 2048 test rays). Load average before and after is recorded.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nerfvol import devices  # before jax starts: the training runs use every core

devices.configure()

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol import config as C
from nerfvol import occupancy as O
from nerfvol import train as T
from nerfvol.experiment import load_data, psnr_at, step_rate, time_to_psnr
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


def _with(cfg, **train):
    return C.apply_overrides(cfg, [f"train.{k}={v}" for k, v in train.items()])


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
    ref = render_rays(field, None, dense, o, d, grid=exact)
    lrn = render_rays(field, None, dense, o, d, grid=learned)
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


def run_one(name, overrides, scene_file, budget, data, log) -> dict:
    scene, train_split, test_split = data
    cfg = C.load(
        ROOT / "configs/default.toml", [f"scene.file={json.dumps(scene_file)}", *overrides]
    )
    probe = T.setup(_with(cfg, steps=1000), scene, train_split)
    rate, _ = step_rate(probe.step, probe.state, probe.data, 15, warmup=4)
    steps = max(int(rate * budget), 50)
    su = T.setup(_with(cfg, steps=steps), scene, train_split, test_split)
    k = cfg.eval.periodic_views
    evals = T.EvalSchedule(
        lambda s: {"test_psnr": su.evaluate(s.params, views=k, grid=s.grid)["test_psnr"]},
        every_seconds=EVAL_SECONDS,
    )
    res = T.fit(
        su.state, su.step, su.data, steps, callbacks=[evals], progress=False, max_seconds=budget
    )
    final = su.evaluate(res.state.params, grid=res.state.grid)
    curve_evals = [
        *evals.evals,
        {"train_seconds": res.train_seconds, "test_psnr": final["test_psnr"]},
    ]
    curve = [(e["train_seconds"], e["test_psnr"]) for e in curve_evals]
    r = su.renderer
    out = {
        "overrides": overrides,
        "skip": r.skip,
        "candidates": r.skip_candidates or r.num_samples,
        "field_evals_per_ray": r.samples_per_ray,
        "steps": steps,
        "steps_per_s": rate,
        "train_seconds": res.train_seconds,
        "final_psnr": final["test_psnr"],
        "time_to_psnr": time_to_psnr(curve_evals, THRESHOLDS),
        "psnr_at_s": {f"{t:g}": psnr_at(curve, t) for t in PSNR_AT if t <= budget + 1e-9},
        "curve": curve,
    }
    if r.skip:
        out["grid"] = grid_report(su, res.state, scene, test_split)
        out["evaluated_candidate_fraction"] = evaluated_fraction(su, res.state)
    g = out.get("grid", {})
    log(
        f"{scene.name:8s} {name:30s} {steps:5d} steps {rate:6.2f} it/s  PSNR "
        f"{final['test_psnr']:.2f}  ttp {out['time_to_psnr']}  FN {g.get('false_negative_cells')}"
    )
    return out


def _fmt(v, spec="{:.0f} s"):
    return "—" if v is None else spec.format(v)


def write_markdown(result, path):
    lines = [
        "# Empty-space skipping: PSNR versus training time",
        "",
        f"`python scripts/bench_skipping.py{' --quick' if result['quick'] else ''} --budget "
        f"{result['budget_s']:g}`; {result['machine']}, load average before "
        f"{result['loadavg_before'][0]:.2f}, after {result['loadavg_after'][0]:.2f}. Baseline: "
        "the same job without skipping. FN cells: occupied in the scene's exact grid at the "
        "learned grid's density threshold, skipped by the learned grid; FN colour: RMSE those "
        "cells cost the exact field. Periodic evaluations use 2 test views, the final PSNR all "
        "of them.",
        "",
        "| scene | configuration | field evals/ray | evaluated share of candidates | steps/s "
        "| to 25 dB | to 30 dB | to 35 dB | PSNR @20 s | @60 s | @120 s | final PSNR "
        "| FN cells | FN colour RMSE |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for scene, runs in result["scenes"].items():
        for name, r in runs.items():
            ttp, pa, g = r["time_to_psnr"], r["psnr_at_s"], r.get("grid", {})
            frac = r.get("evaluated_candidate_fraction")
            lines.append(
                f"| {scene} | {name} | {r['field_evals_per_ray']} | "
                f"{_fmt(frac, '{:.2f}')} | {r['steps_per_s']:.1f} | "
                f"{_fmt(ttp['25'])} | {_fmt(ttp['30'])} | {_fmt(ttp['35'])} | "
                f"{_fmt(pa.get('20'), '{:.2f}')} | {_fmt(pa.get('60'), '{:.2f}')} | "
                f"{_fmt(pa.get('120'), '{:.2f}')} | {r['final_psnr']:.2f} | "
                f"{g.get('false_negative_cells', '—')} | "
                f"{_fmt(g.get('fn_colour_rmse'), '{:.1e}')} |"
            )
    Path(path).write_text("\n".join(lines) + "\n")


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
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--quick",
        action="store_true",
        help="default scene, baseline and recommended grid, 20 s budget",
    )
    ap.add_argument("--budget", type=float, default=None, help="seconds of training per run")
    ap.add_argument("--out", default=str(ROOT / "benchmarks"))
    args = ap.parse_args(argv)
    budget = args.budget if args.budget is not None else (20.0 if args.quick else 120.0)
    if not budget > 0:
        ap.error(f"--budget must be > 0 seconds, got {budget}")
    scenes = ("default",) if args.quick else SCENES
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()
    result = {
        "quick": args.quick,
        "budget_s": budget,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"jax {jax.__version__} on {jax.default_backend()}",
        "loadavg_before": load_before,
        "scenes": {},
    }
    for name in scenes:
        scene_file = f"synthetic_scenes/{name}.toml"
        cfg = C.load(ROOT / "configs/default.toml", [f"scene.file={json.dumps(scene_file)}"])
        data = load_data(cfg, progress=False)
        variants = (
            VARIANTS
            if name == "default" and not args.quick
            else {k: VARIANTS[k] for k in (BASELINE, RECOMMENDED)}
        )
        result["scenes"][name] = {
            v: run_one(v, ov, scene_file, budget, data, print) for v, ov in variants.items()
        }
    result["loadavg_after"] = os.getloadavg()
    (out_dir / "skipping.json").write_text(json.dumps(result, indent=2))
    write_markdown(result, out_dir / "skipping.md")
    plot(result, out_dir / "skipping.png")
    print(f"wrote {out_dir / 'skipping.json'}, skipping.md, skipping.png")


if __name__ == "__main__":
    main()
