"""Rendering to a tolerance on random rays, against the exact solver and uniform sampling.

For every scene file and tol in {1e-2, 1e-3, 1e-4}: ``render_to_tolerance`` of the scene's
exact field with its exact start (``Start(breakpoints=scenes.packed_breakpoints)``, floor
``--floor`` intervals) on random rays (origins uniform on the sphere of radius 3.2 around the
box, aimed at the centre with a Gaussian spread of std 0.8 per axis, so many graze), float32,
against ``scenes.solve`` (float64): the share of rays within tol, the share wrong *and not
flagged*, and the field evaluations per ray against the cheapest uniform n (constant rule,
midpoint samples) whose 99th-percentile error on the same rays is at most the adaptive one's,
and at most tol itself. At tol 1e-3 the floor is also swept (1, 8, 32, 64: the guarantee must
not rest on it). With ``--run RUN_DIR`` (a trained run): ``scripts/render.py --tol``'s own
render (``render_view_to_tolerance``: the field's start, no max-samples) of test views against
the same field's 4096-sample uniform render. Writes benchmarks/adaptive.{json,md,png}.

    python scripts/bench_adaptive.py --run /tmp/adaptive_run   # 2048 rays per scene
    python scripts/bench_adaptive.py --quick                    # shell, 48 rays, seconds (a test)
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a clone without install
sys.path.insert(0, str(ROOT / "scripts"))

TOLS = (1e-2, 1e-3, 1e-4)
FLOORS = (1, 8, 32, 64)
BOX = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))
UNIFORM_N = sorted({int(round(b * 2**k)) for k in range(3, 16) for b in (1.0, 1.5)})
CELLS = 1 << 22  # rays x samples per uniform render call


def random_rays(n: int, seed: int = 0):
    """Origins uniform on the sphere of radius 3.2, aimed at ``0.8 N(0, I)`` (many graze)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    o = 3.2 * u / np.linalg.norm(u, axis=1, keepdims=True)
    d = 0.8 * rng.normal(size=(n, 3)) - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def max_err(color, gt):
    import numpy as np

    return np.abs(np.asarray(color, np.float64) - gt).max(-1)


def uniform_p99(params, n, o, d, bg, gt) -> float:
    """p99 colour error of the uniform n-sample render (constant rule, midpoints), chunked."""
    import jax.numpy as jnp
    import numpy as np

    from nerfvol.render import Renderer, render_flat
    from nerfvol.scenes import packed_field

    # Black background (one compilation for every scene), the scene's added exactly after:
    # color = sum w c + (1 - opacity) bg.
    r = Renderer(box_min=BOX[0], box_max=BOX[1], num_samples=n, placement="midpoint")
    chunk = max(16, min(len(o), CELLS // n))
    out = render_flat(packed_field, params, r, jnp.asarray(o, jnp.float32),
                      jnp.asarray(d, jnp.float32), chunk=chunk)  # fmt: skip
    bg = np.asarray(bg, np.float64)
    color = (
        np.asarray(out.color, np.float64)
        + (1.0 - np.asarray(out.opacity, np.float64))[:, None] * bg
    )
    return float(np.quantile(max_err(color, gt), 0.99))


def adaptive_row(scene, params, floor, tol, o, d, gt) -> dict:
    import jax.numpy as jnp
    import numpy as np

    from nerfvol.adaptive import Start, render_to_tolerance
    from nerfvol.render import Renderer
    from nerfvol.scenes import packed_breakpoints, packed_field

    r = Renderer(box_min=BOX[0], box_max=BOX[1], num_samples=floor)
    out = render_to_tolerance(packed_field, params, r, jnp.asarray(o, jnp.float32),
                              jnp.asarray(d, jnp.float32), tol,
                              start=Start(breakpoints=packed_breakpoints),
                              background=jnp.asarray(scene.background, jnp.float32))  # fmt: skip
    err, flagged = max_err(out.color, gt), np.asarray(out.flagged)
    used = np.asarray(out.samples_used)
    return {
        "scene": scene.name,
        "tol": tol,
        "floor": floor,
        "within_tol": float(np.mean(err <= tol)),
        "wrong_unflagged": float(np.mean((err > tol) & ~flagged)),
        "flagged": float(np.mean(flagged)),
        "adaptive_evaluations": float(used.mean()),
        "adaptive_max_evaluations": int(used.max()),
        "adaptive_p99": float(np.quantile(err, 0.99)),
        "rounds": int(out.rounds),
    }


def match_uniform(row: dict, curve: list) -> None:
    """Add the cheapest uniform n reaching the adaptive p99 (and tol) to ``row``."""
    for key, target in (("", row["adaptive_p99"]), ("_for_tol", row["tol"])):
        hit = next((c for c in curve if c["p99"] <= target), None)
        ev = row["adaptive_evaluations"]
        row["uniform_n" + key] = hit["n"] if hit else None
        row["ratio" + key] = hit["evaluations"] / ev if hit else None
        row["ratio" + key + "_lower_bound"] = None if hit else curve[-1]["evaluations"] / ev


def scene_rows(scene, params, args, o, d) -> list:
    from nerfvol.scenes import solve

    gt = solve(scene, o, d).color
    rows = [adaptive_row(scene, params, args.floor, tol, o, d, gt) for tol in args.tols]
    same = {r["tol"]: r for r in rows}.get(1e-3)  # the table's own floor: no second render
    floors = [
        dict(same) if same and f == args.floor else adaptive_row(scene, params, f, 1e-3, o, d, gt)
        for f in args.floors
    ]
    target = min([r["adaptive_p99"] for r in rows] + list(args.tols))
    bg = scene.background
    curve = []
    for n in args.uniform_n:
        curve.append({"n": n, "evaluations": n, "p99": uniform_p99(params, n, o, d, bg, gt)})
        if curve[-1]["p99"] <= target:
            break
    for r in rows:
        match_uniform(r, curve)
        print(
            f"{scene.name:12s} tol={r['tol']:.0e} adaptive {r['adaptive_evaluations']:6.1f} "
            f"evals p99 {r['adaptive_p99']:.1e} within {r['within_tol']:.4f} wrong-unflagged "
            f"{r['wrong_unflagged']:.4f} | uniform n {r['uniform_n']} (tol: "
            f"{r['uniform_n_for_tol']})",
            flush=True,
        )
    return (
        rows
        + [dict(f, sweep="floor") for f in floors]
        + [{"scene": scene.name, "uniform_curve": curve}]
    )


def trained_rows(run_dir: str, views: int, tol: float) -> dict:
    """``render.py --tol``'s render of ``views`` test views against the 4096-sample one."""
    import numpy as np
    from render import render_view_to_tolerance

    from nerfvol.experiment import load_run
    from nerfvol.render import render_image

    loaded = load_run(run_dir)
    su = loaded.setup
    cam = su.test.camera
    fine = dataclasses.replace(
        su.renderer, num_samples=4096, num_fine=0, placement="midpoint", skip_candidates=0
    )
    errs, flags, used = [], [], []
    for pose in su.test.poses[:views]:
        ref = np.asarray(render_image(su.field_fn, loaded.params, fine, cam, pose, 256).color)
        out = render_view_to_tolerance(loaded, cam, pose, tol)
        errs.append(max_err(out.color, ref).ravel())
        flags.append(out.flagged.ravel())
        used.append(out.samples_used.ravel())
    err, fl, used = np.concatenate(errs), np.concatenate(flags), np.concatenate(used)
    return {
        "run": str(run_dir),
        "step": loaded.step,
        "views": views,
        "resolution": [cam.width, cam.height],
        "tol": tol,
        "finest_scale": su.field_fn.finest_scale(loaded.params),
        "occupancy_grid": loaded.grid is not None,
        "floor": su.renderer.num_samples,
        "within_tol": float(np.mean(err <= tol)),
        "within_tol_or_flagged": float(np.mean((err <= tol) | fl)),
        "flagged": float(np.mean(fl)),
        "evaluations": float(used.mean()),
        "max_evaluations": int(used.max()),
        "p99": float(np.quantile(err, 0.99)),
        "max_error": float(err.max()),
    }


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shell scene, 48 rays, tol 1e-3, floor 1")
    ap.add_argument("--rays", type=int, default=2048, help="random rays per scene")
    ap.add_argument("--floor", type=int, default=8, help="renderer.num_samples of the table")
    ap.add_argument("--run", help="a trained run folder: also check render.py --tol on it")
    ap.add_argument("--views", type=int, default=2, help="with --run: test views")
    ap.add_argument("--max-n", type=int, default=16384, help="largest uniform n tried")
    ap.add_argument("--out", help="output folder (default: benchmarks/; --quick: a temporary one)")
    args = ap.parse_args(argv)
    args.tols, args.floors = TOLS, FLOORS
    args.uniform_n = [n for n in UNIFORM_N if n <= args.max_n]
    if args.quick:  # one compilation of each kernel, on one device
        args.rays, args.tols, args.floors, args.floor = 48, (1e-3,), (1,), 1
        args.uniform_n = [8, 32]
    return args


def main(argv=None):
    args = parse(argv)
    from nerfvol import devices

    devices.configure(1 if args.quick else None)

    import harness

    from nerfvol import quadrature as Q
    from nerfvol.scenes import load_scene, scene_files

    run = harness.begin("adaptive", args)
    files = [p for p in scene_files() if not args.quick or p.stem == "shell"]
    scenes = [load_scene(p) for p in files]
    params_all = Q.pad_leading([s.packed for s in scenes])  # one compilation for all scenes
    o, d = random_rays(args.rays, seed=0)
    results = []
    for scene, params in zip(scenes, params_all, strict=True):
        results += scene_rows(scene, params, args, o, d)
    trained = trained_rows(args.run, args.views, 1e-3) if args.run else None
    settings = {
        "dtype": "float32 renders, float64 exact solver",
        "rays_per_scene": args.rays,
        "rays": "origins uniform on the sphere r = 3.2, aimed at 0.8 N(0, I), seed 0",
        "floor": args.floor,
        "uniform_n_grid": list(args.uniform_n),
    }
    run.out.mkdir(parents=True, exist_ok=True)
    path = harness.write(run, {"settings": settings, "results": results, "trained": trained})
    plot(results, run.out / "adaptive.png")
    print(f"wrote {path} (and .md, .png)")


def plot(results, path):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no plot")
        return
    curves = {r["scene"]: r["uniform_curve"] for r in results if "uniform_curve" in r}
    cols = (len(curves) + 1) // 2
    fig, axes = plt.subplots(2, cols, figsize=(4 * cols, 7), squeeze=False)
    for ax, (name, cur) in zip(axes.flat, sorted(curves.items()), strict=False):
        ax.loglog([p["evaluations"] for p in cur], [max(p["p99"], 1e-9) for p in cur], "C0-",
                  label="uniform (constant rule)")  # fmt: skip
        pts = [r for r in results if r.get("tol") and r["scene"] == name and "sweep" not in r]
        ax.loglog([p["adaptive_evaluations"] for p in pts],
                  [max(p["adaptive_p99"], 1e-9) for p in pts], "C3o",
                  label="adaptive, exact start, tol 1e-2..1e-4")  # fmt: skip
        for p in pts:
            ax.axhline(p["tol"], color="0.8", lw=0.6)
        ax.set_title(name)
        ax.set_xlabel("field evaluations per ray")
        ax.set_ylabel("99th-percentile colour error")
        ax.grid(True, which="both", alpha=0.3)
    for ax in list(axes.flat)[len(curves) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
