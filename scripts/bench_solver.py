"""Throughput of the exact solver (float64, CPU), written to benchmarks/solver.{json,md}.

    python scripts/bench_solver.py [--quick] [--rays 1048576] [--blob-rays 262144] [--repeats 3]
                                   [--out DIR]

``--quick`` (seconds; a temporary folder unless ``--out``): two cases (1 primitive, the blob
scene), 2^10 rays, 2^8 for the blobs, one round.

Scenes of 1, 2, 4 and 8 piecewise-constant primitives (spheres, boxes, rotated ellipsoids,
shells; overlapping, with rays from an orbit camera through the bounds) and the shipped scene
files. Timed by ``harness.time_variants`` (minimum over ``repeats`` interleaved rounds, warm),
``solve`` end to end (numpy in, numpy
out); for blob scenes also the largest ``error_bound`` of the timed rays. The baseline measured in the same run is the ray/bounds-box slab test alone
(``nerfvol.rays.intersect_box``, float64, jitted): ``x baseline`` says how many slab tests one
solved ray costs. The metadata block (harness) records the load average before and after: a
figure measured under load should be rerun.
"""

from __future__ import annotations

import functools

import harness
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


def cases(rays: int, blob_rays: int) -> list:
    """(name, scene, rays) of every timed case: synthetic scenes, then the shipped files."""
    out = [(f"{n} primitives", synthetic_scene(n, False), rays) for n in (1, 2, 4, 8)]
    out.append(("8 primitives incl. 2 shells", synthetic_scene(8, True), rays))
    for f in scene_files():
        s = load_scene(f)
        out.append((f"scene {s.name}", s, rays if not s.has_blobs else min(rays, blob_rays)))
    return out


def row(name, scene, n, seconds, base_per_ray, o, d) -> dict:
    bound = float(np.max(solve(scene, o[:n], d[:n]).error_bound)) if scene.has_blobs else 0.0
    kind = scene.ground_truth_kind()
    truth = kind.color if kind.color == kind.depth else f"{kind.color}/{kind.depth}"
    return {
        "case": name,
        "primitives": len(scene.primitives),
        "intervals": scene.packed.n_hard_intervals,
        "ground_truth": truth,
        "rays": n,
        "seconds": seconds,
        "rays_per_s": n / seconds,
        "x_baseline": (seconds / n) / base_per_ray,
        "max_error_bound": bound,
    }


def main(argv=None) -> int:
    ap = harness.parser(__doc__)
    ap.add_argument("--rays", type=int, default=1 << 20)
    ap.add_argument("--blob-rays", type=int, default=1 << 18)
    ap.add_argument("--repeats", type=int, default=3, help="interleaved timing rounds")
    args = ap.parse_args(argv)
    if args.quick:
        args.rays, args.blob_rays, args.repeats = 1 << 10, 1 << 8, 1
    run = harness.begin("solver", args)
    o, d = orbit_rays(args.rays)
    with jax.enable_x64(True):
        box = jax.jit(lambda o, d: intersect_box(o, d, (-1.5,) * 3, (1.5,) * 3))
        oj, dj = jax.numpy.asarray(o), jax.numpy.asarray(d)
        todo = cases(args.rays, args.blob_rays)
        if args.quick:  # one hard and one blob scene: each case compiles its own solver
            todo = [c for c in todo if c[0] in ("1 primitives", "scene blobs")]
        variants = {"baseline": functools.partial(box, oj, dj)}
        for name, scene, n in todo:
            variants[name] = functools.partial(solve, scene, o[:n], d[:n])
        times = harness.time_variants(variants, args.repeats, warmup=1)
    base = times["baseline"] / args.rays
    rows = [row(name, scene, n, times[name], base, o, d) for name, scene, n in todo]
    for r in rows:
        print(f"{r['case']:32s} {r['rays_per_s']:12.4g} rays/s", flush=True)
    result = {
        "settings": {"rays": args.rays, "blob_rays": args.blob_rays, "repeats": args.repeats},
        "baseline": {"what": "intersect_box float64 jitted", "rays_per_s": 1 / base},
        "previous_blob_path": "adaptive Gauss-Legendre 8/16 bisection from [near, far]: 1.41e4 "
        "rays/s on blobs, 1.38e4 on blobs_mixed (commit a4a7988, load 2.2)",
        "rows": rows,
    }
    harness.write(run, result, timing=harness.timing_note(args.repeats, "solve() end to end"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
