"""Throughput of the exact solver (float64, CPU), written to benchmarks/solver.{json,md}.

    python scripts/bench_solver.py [--quick] [--rays 1048576] [--blob-rays 262144] [--repeats 3]
                                   [--out benchmarks]

``--quick`` (~1 min on 2 cores): 2^17 rays for hard scenes, 2^15 for blob scenes, 2 repeats.

Scenes of 1, 2, 4 and 8 piecewise-constant primitives (spheres, boxes, rotated ellipsoids,
shells; overlapping, with rays from an orbit camera through the bounds) and the shipped scene
files. Warm (compiled) timings, best of ``repeats``, ``solve`` end to end (numpy in, numpy
out); for blob scenes also the largest ``error_bound`` of the timed rays. The baseline measured in the same run is the ray/bounds-box slab test alone
(``nerfvol.rays.intersect_box``, float64, jitted): ``x baseline`` says how many slab tests one
solved ray costs. The machine's load average is recorded before and after: the 2-core box is
shared, and a figure measured under load should be rerun.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np

from nerfvol.rays import intersect_box
from nerfvol.scenes import Box, Ellipsoid, Scene, Shell, Sphere, euler_xyz, solve
from nerfvol.scenes.loader import load_scene, scene_files
from nerfvol.scenes.primitives import as_matrix3


def synthetic_scene(n: int, with_shells: bool, seed: int = 0) -> Scene:
    rng = np.random.default_rng(seed)
    prims = []
    for k in range(n):
        c = tuple(rng.uniform(-0.6, 0.6, 3))
        col = tuple(rng.uniform(0.1, 1.0, 3))
        sigma = float(10 ** rng.uniform(-1, 2))
        kinds = ["sphere", "box", "ellipsoid", "shell" if with_shells else "sphere"]
        kind = kinds[k % 4]
        if kind == "sphere":
            prims.append(Sphere(c, 0.4, sigma, col))
        elif kind == "box":
            prims.append(Box(c, (0.5, 0.6, 0.4), sigma, col))
        elif kind == "ellipsoid":
            prims.append(
                Ellipsoid(
                    c, (0.3, 0.5, 0.4), sigma, col, as_matrix3(euler_xyz(rng.uniform(0, 90, 3)))
                )
            )
        else:
            prims.append(Shell(c, 0.25, 0.4, sigma, col))
    return Scene(prims, background=(0.1, 0.1, 0.1))


def orbit_rays(n: int, seed: int = 1):
    rng = np.random.default_rng(seed)
    o = np.tile([0.3, -0.4, 3.5], (n, 1))
    target = rng.uniform(-1.2, 1.2, size=(n, 3))
    d = target - o
    return o, d / np.linalg.norm(d, axis=-1, keepdims=True)


def best_time(fn, repeats: int) -> float:
    fn()  # warm: compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer rays and repeats (~1 min)")
    ap.add_argument("--rays", type=int, default=1 << 20)
    ap.add_argument("--blob-rays", type=int, default=1 << 18)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="benchmarks")
    args = ap.parse_args(argv)
    if args.quick:
        args.rays, args.blob_rays, args.repeats = 1 << 17, 1 << 15, 2
    load_before = os.getloadavg()
    o, d = orbit_rays(args.rays)

    with jax.enable_x64(True):
        box = jax.jit(lambda o, d: intersect_box(o, d, (-1.5,) * 3, (1.5,) * 3))
        oj, dj = jax.numpy.asarray(o), jax.numpy.asarray(d)
        t_base = best_time(lambda: jax.block_until_ready(box(oj, dj)), args.repeats)
    rows = []
    cases = [(f"{n} primitives", synthetic_scene(n, False), args.rays) for n in (1, 2, 4, 8)]
    cases.append(("8 primitives incl. 2 shells", synthetic_scene(8, True), args.rays))
    for f in scene_files():
        s = load_scene(f)
        n = args.rays if not s.has_blobs else min(args.rays, args.blob_rays)
        cases.append((f"scene {s.name}", s, n))
    for name, scene, n in cases:
        t = best_time(lambda scene=scene, n=n: solve(scene, o[:n], d[:n]), args.repeats)
        bound = float(np.max(solve(scene, o[:n], d[:n]).error_bound)) if scene.has_blobs else 0.0
        kind = scene.ground_truth_kind()
        rows.append(
            {
                "case": name,
                "primitives": len(scene.primitives),
                "intervals": scene.packed.n_hard_intervals,
                "ground_truth": kind.color
                if kind.color == kind.depth
                else f"{kind.color}/{kind.depth}",
                "rays": n,
                "seconds": t,
                "rays_per_s": n / t,
                "x_baseline": (t / n) / (t_base / args.rays),
                "max_error_bound": bound,
            }
        )
        print(f"{name:32s} {n / t:12.4g} rays/s", flush=True)
    doc = {
        "what": "exact solver throughput, float64, warm, best of repeats, solve() end to end",
        "baseline": {"what": "intersect_box float64 jitted", "rays_per_s": args.rays / t_base},
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "load_average_before": list(load_before),
            "load_average_after": list(os.getloadavg()),
            "jax": jax.__version__,
        },
        "quick": args.quick,
        "previous_blob_path": "adaptive Gauss-Legendre 8/16 bisection from [near, far]: 1.41e4 "
        "rays/s on blobs, 1.38e4 on blobs_mixed (commit a4a7988, load 2.2)",
        "rows": rows,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "solver.json").write_text(json.dumps(doc, indent=1))
    la, lb = doc["machine"]["load_average_before"][0], doc["machine"]["load_average_after"][0]
    lines = [
        "# Exact solver throughput",
        "",
        f"float64 on {os.cpu_count()} CPU cores (1-min load average {la:.1f} before, {lb:.1f} after",
        f"the run: the machine is shared){', quick run' if args.quick else ''}, warm, best of "
        f"{args.repeats}, `solve()` end to end. Baseline in the same run: the ray/bounds slab test",
        f"alone, {args.rays / t_base:.3g} rays/s. Blob scenes: largest `error_bound` of the timed",
        "rays (tol 1e-11). Before the panel quadrature the blob path ran 1.4e4 rays/s (load 2.2).",
        "",
        "| case | primitives | intervals | ground truth | rays | rays/s | x baseline | max bound |",
        "|---|---:|---:|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['case']} | {r['primitives']} | {r['intervals']} | {r['ground_truth']} "
            f"| {r['rays']} | {r['rays_per_s']:.3g} | {r['x_baseline']:.1f} "
            f"| {r['max_error_bound']:.1e} |"
        )
    (out / "solver.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'solver.json'} and {out / 'solver.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
