"""Quadrature on the exact field: error and time of every rule/placement/sampler against n.

For every scene in synthetic_scenes/*.toml (or built-in stand-ins while those are missing), a
fixed set of rays (``--rays`` pixels, fixed seed, from the first two test-rig views, only rays
that hit the bounds box) is rendered with the TRUE field (``scene.density``/``scene.emission``
at the sample positions) and compared with the exact solver ``nerfvol.scenes.solve``, over

- rule: ``constant`` (field at the sample positions s) and ``linear`` (field at the fenceposts);
- placement (constant rule): ``left`` end (classic NeRF), ``midpoint``, uniform ``jitter``
  inside each interval (errors are RMSE / max over ``--keys`` keys and all rays);
- sampler: ``uniform`` (n equal intervals over each ray's near/far from the bounds box) and
  ``hierarchical`` (a coarse uniform pass of n_c = n/4 intervals on the true field, then
  n_f = n - 2 n_c - 1 fenceposts from its weights, merged: the fine pass composites n - n_c
  intervals, n evaluations in all; see ``nerfvol.quadrature.hierarchical_split``);
- ``classic1e10/left``: NeRF (2020) with the last interval's delta replaced by 1e10;
- n = 4, 8, ..., 1024.

Colour error is against the exact colour including the background; depth is the composite's
``depth_when_empty="zero"`` (sum_i w_i m_i), the same definition as the solver's unnormalised
``int t sigma T dt`` (its error converges at the rule's order, which checks the definition).
Rendering is in float32 (``--x64`` for float64). Time per ray: jitted once per (config, n)
and shared by all scenes (scenes are passed as zero-padded parameter arrays), the scenes'
calls timed by ``harness.time_variants`` (interleaved rounds, warm, the minimum; the first key
for jitter), divided by the number of rays.

Writes benchmarks/quadrature.json, benchmarks/quadrature.md (scripts/report.py),
benchmarks/quadrature_error_vs_n.png and benchmarks/quadrature_pareto.png.

    python scripts/bench_quadrature.py            # full run (a few minutes on 2 cores)
    python scripts/bench_quadrature.py --quick    # one scene, two configs, n = 16 and 32
"""

from __future__ import annotations

import functools
import time
from pathlib import Path

import harness
import jax
import jax.numpy as jnp
import numpy as np

from nerfvol import quadrature as Q
from nerfvol.rays import camera_rays
from nerfvol.scenes import exact_field, packed_field, solve

ROOT = Path(__file__).resolve().parents[1]
FIT_RANGE = (16, 256)  # n range of the slope fits
FIT_FLOOR = 1e-5  # points below this error are left out of fits (float32 rounding floor)
TARGETS = (1e-2, 1e-3)  # colour-RMSE lines on the plots


# ----------------------------------------------------------------------------- scenes


def builtin_scenes():
    """Stand-ins used only while synthetic_scenes/*.toml is missing."""
    from nerfvol.scenes import Box, GaussianBlob, Scene, Shell, Sphere

    return [
        Scene([Sphere((0.0, 0.0, 0.0), 0.8, 8.0, (0.9, 0.4, 0.2))], name="solid"),
        Scene([Shell((0.0, 0.0, 0.0), 0.6, 1.0, 4.0, (0.2, 0.7, 0.9))], name="shell"),
        Scene(
            [GaussianBlob((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), 0.5, (0.8, 0.8, 0.9))],
            background=(0.1, 0.1, 0.1),
            name="fog",
        ),
        Scene(
            [
                GaussianBlob((0.2, 0.0, 0.0), (0.8, 0.7, 0.9), 2.0, (1.0, 0.5, 0.2)),
                GaussianBlob((-0.4, 0.3, 0.2), (0.5, 0.6, 0.4), 3.0, (0.1, 0.3, 1.0)),
            ],
            background=(0.2, 0.2, 0.2),
            name="blobs",
        ),
        Scene(
            [
                Sphere((0.4, 0.0, 0.0), 0.5, 6.0, (0.9, 0.2, 0.2)),
                Box((-0.5, 0.2, 0.0), (0.6, 0.6, 0.6), 3.0, (0.2, 0.9, 0.2)),
                GaussianBlob((0.0, -0.4, 0.3), (0.4, 0.4, 0.4), 2.0, (0.2, 0.2, 0.9)),
            ],
            name="mixed",
        ),
    ]


def load_scenes(only=None):
    files = sorted((ROOT / "synthetic_scenes").glob("*.toml"))
    scenes = []
    if files:
        from nerfvol.scenes.loader import load_scene

        scenes = [load_scene(f) for f in files]
    else:
        print("synthetic_scenes/*.toml not found: using built-in stand-in scenes")
        scenes = builtin_scenes()
    if only:
        scenes = [s for s in scenes if s.name in only]
    return scenes, bool(files)


def ray_set(scene, n_rays: int, seed: int = 0):
    """``n_rays`` rays (half from each of the first two test views) that hit the bounds."""
    rig = scene.rig
    poses = rig.poses("test")[:2]
    cam = rig.camera()
    rng = np.random.default_rng(seed)
    out = []
    for k, pose in enumerate(poses):
        r = camera_rays(cam, pose.astype(np.float32))
        o = np.asarray(r.origins, np.float64).reshape(-1, 3)
        d = np.asarray(r.directions, np.float64).reshape(-1, 3)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        near, far, hit = (np.asarray(a) for a in scene.ray_bounds(o, d))
        m = n_rays // len(poses) + (k < n_rays % len(poses))
        idx = np.sort(rng.choice(np.nonzero(hit)[0], m, replace=False))
        out.append((o[idx], d[idx], near[idx], far[idx]))
    return [np.concatenate(c) for c in zip(*out, strict=True)]


def scene_params(scenes):
    """Zero-padded packed scenes (one compiled renderer for all), checked against the scenes'
    own fields; falls back to closures (one compile per scene) if the check fails."""
    padded = Q.pad_leading([s.packed for s in scenes])
    x = jnp.asarray(np.random.default_rng(1).uniform(-1.6, 1.6, (4096, 3)), jnp.float32)
    for s, p in zip(scenes, padded, strict=True):
        a, b = packed_field(p, x), (s.density(x), s.emission(x))
        if not all(np.allclose(u, v, rtol=1e-6, atol=1e-7) for u, v in zip(a, b, strict=True)):
            print(f"padded parameters disagree with {s.name}'s field: one compile per scene")
            return None
    return padded


# ----------------------------------------------------------------------------- measuring


def stack(outs):
    return jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(v) for v in a]), *outs)


def fit(ns, errs, lo=FIT_RANGE[0], hi=FIT_RANGE[1], floor=FIT_FLOOR):
    pts = [(n, e) for n, e in zip(ns, errs, strict=True) if lo <= n <= hi and e >= floor]
    if len(pts) < 2:
        return float("nan")
    return Q.loglog_slope(*zip(*pts, strict=True))


def ground_truths(scenes, n_rays, dtype):
    """Per scene: the solver's answer on its ray set, the rays (as ``dtype``) and its json."""
    data, gts, rays = {}, {}, {}
    for s in scenes:
        o, d, near, far = ray_set(s, n_rays)
        t0 = time.perf_counter()
        gt = solve(s, o, d, near, far)
        kind = s.ground_truth_kind()
        print(
            f"{s.name}: {len(o)} rays, exact solve {time.perf_counter() - t0:.1f} s ({kind.color})"
        )
        gts[s.name] = gt
        rays[s.name] = tuple(jnp.asarray(a, dtype) for a in (o, d, near, far))
        data[s.name] = {
            "description": s.description,
            "n_rays": len(o),
            "background": list(s.background),
            "ground_truth": {
                "color": kind.color,
                "depth": kind.depth,
                "max_error_bound": float(np.max(gt.error_bound)),
            },
            "configs": {},
        }
    return data, gts, rays


def measure(cfg, n, scenes, fields, params, rays, gts, keys, repeats, dtype):
    """Rows (errors, time per ray) of one (config, n) for every scene, and the seconds spent
    on first calls (compiling). The scenes' calls are timed in interleaved rounds."""
    renderers = {}
    for s in scenes:
        if id(fields[s.name]) not in renderers:
            renderers[id(fields[s.name])] = Q.make_renderer(fields[s.name], n, cfg)
    rows, calls, compile_s = {}, {}, 0.0
    for s in scenes:
        fn = renderers[id(fields[s.name])]
        a = (params[s.name], *rays[s.name], jnp.asarray(s.background, dtype))
        t0 = time.perf_counter()
        outs = [jax.block_until_ready(fn(k, *a)) for k in (keys if cfg.random else [None])]
        compile_s += time.perf_counter() - t0
        pred = stack(outs) if cfg.random else outs[0]
        gt = gts[s.name]
        row = {"n": n, "evals_per_ray": Q.field_evaluations(cfg, n)}
        if cfg.sampler == "hierarchical":
            row["n_c"], row["n_f"] = Q.hierarchical_split(n)
        row.update(Q.errors(pred, gt.color, gt.opacity, gt.depth))
        rows[s.name] = row
        calls[s.name] = functools.partial(fn, keys[0] if cfg.random else None, *a)
    times = harness.time_variants(calls, repeats, warmup=1)
    for s in scenes:
        rows[s.name]["time_per_ray_s"] = times[s.name] / rays[s.name][0].shape[0]
    return rows, compile_s


def depth_study(s, field, params, rays, gt, dtype) -> dict:
    """Depth at n = 32 (midpoint rule, the main job's sample count): the exact in-interval
    termination point that composite uses now, against the interval midpoints it used before."""
    fn = Q.make_renderer(field, 32, Q.Config("constant", "midpoint"))
    out = fn(None, params, *rays, jnp.asarray(s.background, dtype))
    t, w = np.asarray(out.t, np.float64), np.asarray(out.weights, np.float64)
    midpoint_depth = np.sum(w * (0.5 * t[..., :-1] + 0.5 * t[..., 1:]), axis=-1)
    gt = np.asarray(gt.depth, np.float64)
    return {
        "exact_in_interval_rmse": float(np.sqrt(np.mean((np.asarray(out.depth) - gt) ** 2))),
        "interval_midpoint_rmse": float(np.sqrt(np.mean((midpoint_depth - gt) ** 2))),
    }


def fields_and_params(scenes):
    padded = scene_params(scenes)
    if padded is None:
        return {s.name: exact_field(s) for s in scenes}, {s.name: None for s in scenes}
    return {s.name: packed_field for s in scenes}, dict(
        zip([s.name for s in scenes], padded, strict=True)
    )


def run(args):
    dtype = jnp.float64 if args.x64 else jnp.float32
    scenes, from_files = load_scenes(args.scenes)
    ns = args.ns or [2**k for k in range(2, 11)]
    configs = [c for c in Q.standard_configs() if not args.configs or c.name in args.configs]
    data, gts, rays = ground_truths(scenes, args.rays, dtype)
    fields, params = fields_and_params(scenes)
    keys = [jax.random.key(1000 + k) for k in range(args.keys)]
    compile_s, t_start = 0.0, time.perf_counter()
    for cfg in configs:
        results = {s.name: [] for s in scenes}
        for n in ns:
            rows, c_s = measure(
                cfg, n, scenes, fields, params, rays, gts, keys, args.repeats, dtype
            )
            compile_s += c_s
            for name, row in rows.items():
                results[name].append(row)
        for s in scenes:
            res = results[s.name]
            data[s.name]["configs"][cfg.name] = {
                "rule": cfg.rule,
                "placement": cfg.placement,
                "sampler": cfg.sampler,
                "classic_1e10": cfg.classic,
                "results": res,
                "slopes": {
                    m: fit([r["n"] for r in res], [r[m] for r in res])
                    for m in ("color_rmse", "color_max", "opacity_rmse", "depth_rmse")
                },
            }
        print(f"{cfg.name:34s} done at {time.perf_counter() - t_start:6.1f} s", flush=True)
    for s in scenes:
        data[s.name]["depth_n32_midpoint_rule"] = depth_study(
            s, fields[s.name], params[s.name], rays[s.name], gts[s.name], dtype
        )
    settings = {
        "dtype": str(jnp.dtype(dtype)),
        "n": ns,
        "keys": args.keys,
        "repeats": args.repeats,
        "rays_requested": args.rays,
        "scenes_from": "synthetic_scenes/*.toml" if from_files else "built-in stand-ins",
        "fit_range": list(FIT_RANGE),
        "fit_floor": FIT_FLOOR,
        "hierarchical_split": "n_c = max(1, n // 4), n_f = n - 2 n_c - 1 (fine pass: n - n_c merged intervals)",
        "compile_and_first_call_s": compile_s,
    }
    return {"settings": settings, "scenes": data}


STYLE = {
    "left": ("tab:red", "o"),
    "midpoint": ("tab:blue", "s"),
    "jitter": ("tab:green", "^"),
    "fencepost": ("tab:purple", "D"),
}


def style(c):
    if c["classic_1e10"]:
        return "black", "x", ":"
    col, mk = STYLE[c["placement"]]
    return col, mk, "-" if c["sampler"] == "uniform" else "--"


def plot(res, out_dir):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(res["scenes"])
    cols = min(3, len(names))
    rows = (len(names) + cols - 1) // cols
    for kind in ("error_vs_n", "pareto"):
        fig, axes = plt.subplots(rows, cols, figsize=(6.2 * cols, 4.8 * rows), squeeze=False)
        for ax, sname in zip(axes.flat, names, strict=False):
            sc = res["scenes"][sname]
            pts = []
            for cname, c in sc["configs"].items():
                col, mk, ls = style(c)
                ns = np.array([r["n"] for r in c["results"]])
                err = np.array([r["color_rmse"] for r in c["results"]])
                tm = np.array([1e6 * r["time_per_ray_s"] for r in c["results"]])
                label = cname.replace("/uniform", "/unif").replace("/hierarchical", "/hier")
                if kind == "error_vs_n":
                    label += f" ({c['slopes']['color_rmse']:+.2f})"
                    ax.loglog(ns, err, ls=ls, marker=mk, color=col, ms=4, lw=1.3, label=label)
                else:
                    ax.loglog(tm, err, ls=ls, marker=mk, color=col, ms=4, lw=0.8, alpha=0.6,
                              label=label)  # fmt: skip
                    if not c["classic_1e10"]:
                        pts += [(t, e, cname, n) for t, e, n in zip(tm, err, ns, strict=True)]
            if kind == "pareto":
                pts.sort()
                front, best = [], np.inf
                for t, e, _, _ in pts:
                    if e < best:
                        front.append((t, e))
                        best = e
                ft, fe = zip(*front, strict=True)
                ax.step(ft, fe, where="post", color="gold", lw=3, alpha=0.7, zorder=0,
                        label="Pareto front")  # fmt: skip
                ax.set_xlabel("time per ray (µs, warm, jitted)")
            else:
                ax.set_xlabel("n (interval budget)")
            for eps in TARGETS:
                ax.axhline(eps, color="gray", lw=0.6, ls="-.")
            ax.set_ylabel("colour RMSE vs exact")
            ax.set_title(sname)
            ax.grid(True, which="major", alpha=0.3)
            ax.legend(fontsize=7, ncol=2, loc="lower left", framealpha=0.85)
        for ax in list(axes.flat)[len(names) :]:
            ax.axis("off")
        title = (
            "colour RMSE vs n (slope fitted in legend)"
            if kind == "error_vs_n"
            else "colour RMSE vs time per ray, Pareto front (classic excluded) in gold"
        )
        fig.suptitle(f"Quadrature on the exact field: {title} ({res['settings']['dtype']})")
        fig.tight_layout()
        fig.savefig(out_dir / f"quadrature_{kind}.png", dpi=100)
        plt.close(fig)


def main(argv=None):
    ap = harness.parser(__doc__)
    ap.add_argument("--rays", type=int, default=512, help="rays per scene")
    ap.add_argument("--keys", type=int, default=8, help="keys for jitter")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved timing rounds")
    ap.add_argument("--ns", type=int, nargs="*", default=None, help="budgets (default 4..1024)")
    ap.add_argument("--configs", nargs="*", default=None, help="only these config names")
    ap.add_argument("--x64", action="store_true", help="render in float64")
    ap.add_argument("--scenes", nargs="*", default=None, help="only these scene names")
    args = ap.parse_args(argv)
    if args.quick:
        args.rays, args.keys, args.repeats, args.ns = 16, 2, 1, [16, 32]
        args.scenes = args.scenes or ["default"]
        args.configs = args.configs or ["constant/midpoint/uniform", "linear/fencepost/uniform"]
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    run_ = harness.begin("quadrature", args)
    res = run(args)
    harness.write(run_, res, timing=harness.timing_note(args.repeats, "scenes interleaved"))
    plot(res, run_.out)


if __name__ == "__main__":
    main()
