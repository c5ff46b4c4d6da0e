"""Rendering to a tolerance against uniform sampling: field evaluations for the same error.

For every scene file and tol in {1e-2, 1e-3, 1e-4}: ``render_to_tolerance`` on a fixed set of
rays through the box (exact field, float32), its true colour error against the exact solver
(float64), and the smallest *uniform* n (same rule; midpoint samples for the constant rule)
whose 99th-percentile error on the same rays is at most the adaptive one's. Cost = field
evaluations per ray (adaptive: mean of ``samples_used``; uniform: n, or n + 1 for the linear
rule). Writes benchmarks/adaptive.{json,md,png}.

    python scripts/bench_adaptive.py            # both rules, 400 rays per scene
    python scripts/bench_adaptive.py --quick    # constant rule, 128 rays per scene
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol import quadrature as Q
from nerfvol.adaptive import render_to_tolerance
from nerfvol.render import Renderer, render_rays
from nerfvol.scenes import load_scene, packed_field, scene_files, solve

TOLS = (1e-2, 1e-3, 1e-4)
BOX = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))
# The guard (first partition) from each scene's thinnest feature: half an interval of the
# longest chord (~5.2) must be thinner than it. The shell's wall is 0.02 thick (256
# intervals); every other scene's thinnest part is >= 0.15 (64 intervals).
NUM_SAMPLES = {"shell": 256}
DEFAULT_NUM_SAMPLES = 64
UNIFORM_N = sorted({int(round(b * 2**k)) for k in range(3, 16) for b in (1.0, 1.5)})

_render = jax.jit(
    functools.partial(render_rays, key=None),
    static_argnums=(0, 2),
)


def rays(n: int, seed: int = 0):
    """Fixed rays from the rig's radius towards uniform points of the inner box (all hit)."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    o = 3.2 * u / np.linalg.norm(u, axis=1, keepdims=True)
    d = rng.uniform(-1.2, 1.2, size=(n, 3)) - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def p99(color, gt) -> float:
    return float(np.quantile(np.abs(np.asarray(color, np.float64) - gt).max(-1), 0.99))


def timed(fn, repeats=3) -> float:
    jax.block_until_ready(fn())
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def uniform_curve(params, rule, o, d, bg, gt, n_max):
    out = []
    for n in UNIFORM_N:
        if n > n_max:
            break
        r = Renderer(box_min=BOX[0], box_max=BOX[1], num_samples=n, rule=rule, placement="midpoint")
        res = _render(packed_field, params, r, o, d, background=bg)
        out.append({"n": n, "evaluations": r.samples_per_ray, "p99": p99(res.color, gt)})
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="constant rule, 128 rays per scene")
    ap.add_argument("--out", default="benchmarks")
    args = ap.parse_args()
    n_rays = 128 if args.quick else 400
    rules = ("constant",) if args.quick else ("constant", "linear")
    n_max = 16384 if args.quick else 32768
    load_before = os.getloadavg()
    t_start = time.time()
    scenes = [load_scene(p) for p in scene_files()]
    params_all = Q.pad_leading([s.packed for s in scenes])  # one compilation for all scenes
    o, d = rays(n_rays)
    o32, d32 = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
    results = []
    for scene, params in zip(scenes, params_all, strict=True):
        gt = np.asarray(solve(scene, o, d).color)
        bg = jnp.asarray(scene.background, jnp.float32)
        n0 = NUM_SAMPLES.get(scene.name, DEFAULT_NUM_SAMPLES)
        for rule in rules:
            curve = uniform_curve(params, rule, o32, d32, bg, gt, n_max)
            r = Renderer(box_min=BOX[0], box_max=BOX[1], num_samples=n0, rule=rule)
            for tol in TOLS:

                def run(r=r, tol=tol, params=params, bg=bg):
                    return render_to_tolerance(
                        packed_field, params, r, o32, d32, tol, background=bg
                    )

                out = run()
                err = np.abs(np.asarray(out.color, np.float64) - gt).max(-1)
                flagged = np.asarray(out.flagged)
                used = np.asarray(out.samples_used)
                e99 = float(np.quantile(err, 0.99))
                match = next((c for c in curve if c["p99"] <= e99), None)
                for_tol = next((c for c in curve if c["p99"] <= tol), None)
                row = {
                    "scene": scene.name,
                    "rule": rule,
                    "tol": tol,
                    "num_samples": n0,
                    "adaptive_evaluations": float(used.mean()),
                    "adaptive_max_evaluations": int(used.max()),
                    "adaptive_p99": e99,
                    "within_tol": float(np.mean(err <= tol)),
                    "flagged": int(flagged.sum()),
                    "unflagged_over_10tol": int(np.sum((err > 10 * tol) & ~flagged)),
                    "rounds": int(out.rounds),
                    "uniform_n": match["n"] if match else None,
                    "uniform_evaluations": match["evaluations"] if match else None,
                    "uniform_p99": match["p99"] if match else None,
                    "ratio": (match["evaluations"] / float(used.mean())) if match else None,
                    "uniform_n_for_tol": for_tol["n"] if for_tol else None,
                    "uniform_evaluations_for_tol": for_tol["evaluations"] if for_tol else None,
                    "ratio_lower_bound": None
                    if match
                    else curve[-1]["evaluations"] / float(used.mean()),
                }
                if match:  # wall time at equal error, warm, same process: a ratio, not a claim
                    ru = dataclasses.replace(r, num_samples=match["n"], placement="midpoint")
                    t_u = timed(
                        lambda ru=ru, params=params, bg=bg: _render(
                            packed_field, params, ru, o32, d32, background=bg
                        )
                    )
                    row["time_ratio_uniform_over_adaptive"] = t_u / timed(run)
                results.append(row)
                print(
                    f"{scene.name:12s} {rule:8s} tol={tol:.0e} adaptive {used.mean():7.1f} evals "
                    f"p99 {e99:.2e} within {row['within_tol']:.3f} | uniform n={row['uniform_n']} "
                    f"ratio {row['ratio'] or row['ratio_lower_bound']:.1f}"
                    f"{'' if match else ' (lower bound)'}",
                    flush=True,
                )
            results.append({"scene": scene.name, "rule": rule, "uniform_curve": curve})
    meta = {
        "machine": f"{platform.machine()} ({jax.default_backend()}, {os.cpu_count()} cores)",
        "jax": jax.__version__,
        "dtype": "float32 renders, float64 exact solver",
        "rays_per_scene": n_rays,
        "rules": list(rules),
        "quick": args.quick,
        "uniform_n_grid": [n for n in UNIFORM_N if n <= n_max],
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "seconds": time.time() - t_start,
    }
    out_dir = Path(args.out)
    out_dir.mkdir(exist_ok=True)
    (out_dir / "adaptive.json").write_text(json.dumps({"meta": meta, "results": results}, indent=1))
    (out_dir / "adaptive.md").write_text(markdown(meta, results))
    plot(results, out_dir / "adaptive.png")
    print(f"wrote {out_dir}/adaptive.{{json,md,png}} in {meta['seconds']:.0f} s")


def table(results, rule: str) -> str:
    """The README table for ``rule``, generated from the json rows."""
    lines = [
        "| scene | tol | guard n | adaptive evals/ray (max) | adaptive p99 error | within tol | "
        "flagged | uniform n for that p99 | evaluations saved | uniform n for p99 <= tol |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        if "tol" not in r or r["rule"] != rule:
            continue
        if r["ratio"] is not None:
            uni, ratio = str(r["uniform_n"]), f"{r['ratio']:.1f}x"
        else:
            uni, ratio = "not reached", f"> {r['ratio_lower_bound']:.1f}x"
        lines.append(
            f"| {r['scene']} | {r['tol']:.0e} | {r['num_samples']} | "
            f"{r['adaptive_evaluations']:.0f} ({r['adaptive_max_evaluations']}) | "
            f"{r['adaptive_p99']:.1e} | {100 * r['within_tol']:.1f} % | {r['flagged']} | "
            f"{uni} | {ratio} | {r['uniform_n_for_tol'] or 'not reached'} |"
        )
    return "\n".join(lines) + "\n"


def markdown(meta, results) -> str:
    head = (
        "# Rendering to a tolerance\n\n"
        f"Written by `scripts/bench_adaptive.py{' --quick' if meta['quick'] else ''}` in "
        f"{meta['seconds']:.0f} s on {meta['machine']}, jax {meta['jax']}; "
        f"{meta['dtype']}; {meta['rays_per_scene']} fixed rays per scene through the box; "
        f"load average {meta['load_average_before'][0]:.1f} before, "
        f"{meta['load_average_after'][0]:.1f} after.\n\n"
        "Adaptive: `render_to_tolerance(exact field, renderer(num_samples = guard n), tol)`; "
        "its cost is the mean field evaluations per ray. Baseline: uniform sampling with the "
        "same rule (midpoint samples for the constant rule), the smallest n on the grid "
        f"{meta['uniform_n_grid'][0]}..{meta['uniform_n_grid'][-1]} (powers of 2 and 1.5 x "
        "powers of 2) whose 99th-percentile colour error on the same rays is at most the "
        "adaptive one's (the adaptive renderer often overshoots tol, so the last column "
        "gives the uniform n a user would need for p99 <= tol itself). Errors are max over "
        "channels against the exact solver. *guard n* is `num_samples`, the first partition "
        "(2 n + 1 evaluations), chosen from the scene's thinnest feature; it is the floor of "
        "the adaptive cost, which is why smooth or opaque scenes that a coarse uniform grid "
        "already renders to tol cost more adaptively.\n\n"
    )
    body = ""
    for rule in meta["rules"]:
        body += f"## Rule `{rule}`\n\n" + table(results, rule) + "\n"
    times = [r for r in results if r.get("time_ratio_uniform_over_adaptive")]
    if times:
        body += (
            "Wall time of the matched uniform render divided by the adaptive one's (warm, jitted, "
            "same process; > 1: adaptive faster). Each refinement round does O(rays x capacity) "
            "work in masks and sorting whatever the live count, so on a CPU with a cheap field "
            "the adaptive render is faster only where it saves ~30x evaluations: "
            + ", ".join(
                f"{r['scene']}/{r['rule']}/{r['tol']:.0e}: "
                f"{r['time_ratio_uniform_over_adaptive']:.2f}"
                for r in times
            )
            + ".\n"
        )
    return head + body


def plot(results, path):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no plot")
        return
    curves = [r for r in results if "uniform_curve" in r]
    scenes = sorted({r["scene"] for r in curves})
    fig, axes = plt.subplots(2, (len(scenes) + 1) // 2, figsize=(16, 7), squeeze=False)
    for ax, name in zip(axes.flat, scenes, strict=False):
        for r, c in zip(("constant", "linear"), ("C0", "C1"), strict=True):
            cur = [x for x in curves if x["scene"] == name and x["rule"] == r]
            if not cur:
                continue
            ev = [p["evaluations"] for p in cur[0]["uniform_curve"]]
            ax.loglog(ev, [max(p["p99"], 1e-9) for p in cur[0]["uniform_curve"]], c + "-",
                      label=f"uniform ({r})")  # fmt: skip
            pts = [x for x in results if x.get("tol") and x["scene"] == name and x["rule"] == r]
            ax.loglog([p["adaptive_evaluations"] for p in pts],
                      [max(p["adaptive_p99"], 1e-9) for p in pts], c + "o",
                      label=f"adaptive ({r}), tol 1e-2..1e-4")  # fmt: skip
        ax.set_title(name)
        ax.set_xlabel("field evaluations per ray")
        ax.set_ylabel("99th-percentile colour error")
        ax.grid(True, which="both", alpha=0.3)
    for ax in list(axes.flat)[len(scenes) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
