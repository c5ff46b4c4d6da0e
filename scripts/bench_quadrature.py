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
Rendering is in float32 (``--x64`` for float64). Time per ray: warm, jitted once per
(config, n) and shared by all scenes (scenes are passed as zero-padded parameter arrays),
``block_until_ready``, median of ``--repeats`` calls (of the ``--keys`` calls for jitter),
divided by the number of rays.

Writes benchmarks/quadrature.json, benchmarks/quadrature.md, benchmarks/quadrature_error_vs_n.png
and benchmarks/quadrature_pareto.png.

    python scripts/bench_quadrature.py            # full run (a few minutes on 2 cores)
    python scripts/bench_quadrature.py --quick    # n <= 256, fewer rays and keys
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol import quadrature as Q
from nerfvol.rays import camera_rays
from nerfvol.scenes import exact_field, packed_field, solve

ROOT = Path(__file__).resolve().parents[1]
FIT_RANGE = (16, 256)  # n range of the slope fits
FIT_FLOOR = 1e-5  # points below this error are left out of fits (float32 rounding floor)
TARGETS = (1e-2, 1e-3)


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


def time_calls(fn, args_list):
    """Median wall time of ``fn(*args)`` over ``args_list`` (call it warm)."""
    times, outs = [], []
    for args in args_list:
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
        outs.append(out)
    return float(np.median(times)), outs


def stack(outs):
    return jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(v) for v in a]), *outs)


def fit(ns, errs, lo=FIT_RANGE[0], hi=FIT_RANGE[1], floor=FIT_FLOOR):
    pts = [(n, e) for n, e in zip(ns, errs, strict=True) if lo <= n <= hi and e >= floor]
    if len(pts) < 2:
        return float("nan")
    return Q.loglog_slope(*zip(*pts, strict=True))


def run(args):
    dtype = jnp.float64 if args.x64 else jnp.float32
    scenes, from_files = load_scenes(args.scenes)
    ns = [2**k for k in range(2, 11 if not args.quick else 9)]
    configs = Q.standard_configs()
    t_start = time.perf_counter()

    data, gts, rays = {}, {}, {}
    for s in scenes:
        o, d, near, far = ray_set(s, args.rays)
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

    padded = scene_params(scenes)
    if padded is None:
        params = {s.name: None for s in scenes}
        fields = {s.name: exact_field(s) for s in scenes}
    else:
        params = {s.name: p for s, p in zip(scenes, padded, strict=True)}
        fields = {s.name: packed_field for s in scenes}

    keys = [jax.random.key(1000 + k) for k in range(args.keys)]
    compile_s = 0.0
    for cfg in configs:
        for s in scenes:
            data[s.name]["configs"][cfg.name] = {
                "rule": cfg.rule,
                "placement": cfg.placement,
                "sampler": cfg.sampler,
                "classic_1e10": cfg.classic,
                "results": [],
            }
        for n in ns:
            renderers = {}
            for s in scenes:
                fld = fields[s.name]
                if id(fld) not in renderers:
                    renderers[id(fld)] = Q.make_renderer(fld, n, cfg)
            for s in scenes:
                fn = renderers[id(fields[s.name])]
                o, d, near, far = rays[s.name]
                bg = jnp.asarray(s.background, dtype)
                a = (params[s.name], o, d, near, far, bg)
                if cfg.random:
                    calls = [(k, *a) for k in keys]
                else:
                    calls = [(None, *a)] * args.repeats
                t0 = time.perf_counter()
                jax.block_until_ready(fn(*calls[0]))
                compile_s += time.perf_counter() - t0
                sec, outs = time_calls(fn, calls)
                pred = stack(outs) if cfg.random else outs[0]
                gt = gts[s.name]
                row = {"n": n, "evals_per_ray": Q.field_evaluations(cfg, n)}
                if cfg.sampler == "hierarchical":
                    row["n_c"], row["n_f"] = Q.hierarchical_split(n)
                row.update(Q.errors(pred, gt.color, gt.opacity, gt.depth))
                row["time_per_ray_s"] = sec / o.shape[0]
                data[s.name]["configs"][cfg.name]["results"].append(row)
        print(f"{cfg.name:34s} done at {time.perf_counter() - t_start:6.1f} s", flush=True)

    for s in scenes:
        for c in data[s.name]["configs"].values():
            res = c["results"]
            c["slopes"] = {
                m: fit([r["n"] for r in res], [r[m] for r in res])
                for m in ("color_rmse", "color_max", "opacity_rmse", "depth_rmse")
            }
    # Depth at n = 32 (midpoint rule, the main job's sample count): the exact in-interval
    # termination point that composite uses now, against the interval midpoints it used before.
    depth_cfg = Q.Config("constant", "midpoint")
    for s in scenes:
        fn = Q.make_renderer(fields[s.name], 32, depth_cfg)
        o, d, near, far = rays[s.name]
        out = fn(None, params[s.name], o, d, near, far, jnp.asarray(s.background, dtype))
        t, w = np.asarray(out.t, np.float64), np.asarray(out.weights, np.float64)
        midpoint_depth = np.sum(w * (0.5 * t[..., :-1] + 0.5 * t[..., 1:]), axis=-1)
        gt = np.asarray(gts[s.name].depth, np.float64)
        data[s.name]["depth_n32_midpoint_rule"] = {
            "exact_in_interval_rmse": float(np.sqrt(np.mean((np.asarray(out.depth) - gt) ** 2))),
            "interval_midpoint_rmse": float(np.sqrt(np.mean((midpoint_depth - gt) ** 2))),
        }
    total = time.perf_counter() - t_start
    meta = {
        "dtype": str(jnp.dtype(dtype)),
        "n": ns,
        "keys": args.keys,
        "repeats": args.repeats,
        "rays_requested": args.rays,
        "scenes_from": "synthetic_scenes/*.toml" if from_files else "built-in stand-ins",
        "fit_range": list(FIT_RANGE),
        "fit_floor": FIT_FLOOR,
        "hierarchical_split": "n_c = max(1, n // 4), n_f = n - 2 n_c - 1 (fine pass: n - n_c merged intervals)",
        "quick": args.quick,
        "runtime_s": total,
        "compile_and_first_call_s": compile_s,
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
    }
    return {"meta": meta, "scenes": data}


# ----------------------------------------------------------------------------- reporting


def best_for(configs, eps, metric="color_rmse"):
    """The (config, row) of smallest time per ray with ``metric <= eps``."""
    best = None
    for name, c in configs.items():
        if c["classic_1e10"]:  # biased by construction; shown as a counter-example only
            continue
        for r in c["results"]:
            if r[metric] <= eps and (
                best is None or r["time_per_ray_s"] < best[1]["time_per_ray_s"]
            ):
                best = (name, r)
    return best


def fmt(x):
    return "—" if x is None or not np.isfinite(x) else f"{x:.1e}"


def write_markdown(res, path):
    meta = res["meta"]
    n_show = [n for n in (16, 64, 256) if n in meta["n"]]
    lines = [
        "# Quadrature on the exact field",
        "",
        "Written by `scripts/bench_quadrature.py`"
        + (" `--quick`" if meta["quick"] else "")
        + f" in {meta['runtime_s']:.0f} s ({meta['compile_and_first_call_s']:.0f} s of it compiling "
        f"and first calls) on {meta['machine']} ({meta['backend']}, 2 cores shared, jax {meta['jax']}); "
        f"{meta['dtype']}; scenes from {meta['scenes_from']}.",
        "",
        "Each scene: a fixed set of rays from two test-rig views that hit the bounds box, rendered "
        "with the true field and compared with the exact solver (colour incl. background). "
        "`n` is the interval budget: field evaluations per ray are n (constant), n + 1 (linear, "
        "uniform) and n + 2 (linear, hierarchical). Hierarchical: "
        f"{meta['hierarchical_split']}. Jitter: RMSE over {meta['keys']} keys and all rays. "
        f"Slopes: least-squares log–log fit over n in [{meta['fit_range'][0]}, "
        f"{meta['fit_range'][1]}] using points with error >= {meta['fit_floor']:g} (above the "
        "float32 rounding floor). Time: warm jitted call per ray, median; at small n it is "
        "dispatch overhead, and the machine is shared, so read time ratios, not absolutes.",
        "",
        "## Fitted colour-RMSE slopes (all scenes)",
        "",
    ]
    names = list(res["scenes"])
    cnames = list(next(iter(res["scenes"].values()))["configs"])
    lines += ["| config | " + " | ".join(names) + " |", "|" + "---|" * (len(names) + 1)]
    for cname in cnames:
        sl = [res["scenes"][s]["configs"][cname]["slopes"]["color_rmse"] for s in names]
        lines.append(f"| {cname} | " + " | ".join(f"{x:+.2f}" for x in sl) + " |")
    lines += [
        "",
        "Reading the slopes: on the smooth blob scenes they are the asymptotic orders (left -1, "
        "midpoint -2, linear -2, jitter -1.5 as a random error; `tests/test_quadrature_orders.py` "
        "asserts them in float64). On scenes with hard surfaces inside intervals every rule is "
        "first order at best, and with opaque media (sigma delta >> 1 even at n = 1024) the "
        "colour error comes from a handful of silhouette/grazing rays whose chord is shorter "
        "than an interval, so the RMSE jumps with n and the fitted slope is not an order. The "
        "linear rule weights the two fencepost colours by their densities, so an interval that "
        "enters an opaque surface takes the surface's colour (with the plain mean it would take "
        "half of it, since empty space emits nothing: an O(1) error). The "
        "classic 1e10 last interval is identical to left-end where sigma(far) = 0 and has an "
        "n-independent floor where it is not (blobs, fog). Classic is excluded from the "
        "recommendations and the Pareto front.",
        "",
    ]
    for sname, sc in res["scenes"].items():
        lines += [f"## {sname}", ""]
        if sc["description"]:
            lines += [sc["description"], ""]
        gt = sc["ground_truth"]
        lines += [
            f"{sc['n_rays']} rays; ground truth colour {gt['color']}, depth {gt['depth']} "
            f"(max error bound {gt['max_error_bound']:.1e}).",
            "",
        ]
        head = ["config"] + [f"RMSE n={n}" for n in n_show]
        head += ["slope colour", "slope opacity", "slope depth", "µs/ray n=64"]
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for cname, c in sc["configs"].items():
            by_n = {r["n"]: r for r in c["results"]}
            cells = [cname] + [fmt(by_n[n]["color_rmse"]) for n in n_show]
            sl = c["slopes"]
            cells += [f"{sl[m]:+.2f}" for m in ("color_rmse", "opacity_rmse", "depth_rmse")]
            t64 = by_n.get(64, {}).get("time_per_ray_s")
            cells.append("—" if t64 is None else f"{1e6 * t64:.2f}")
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
        for eps in TARGETS:
            b = best_for(sc["configs"], eps)
            if b is None:
                lines.append(f"- colour RMSE <= {eps:g}: not reached up to n = {meta['n'][-1]}.")
            else:
                name, r = b
                lines.append(
                    f"- colour RMSE <= {eps:g}: use **{name}** with n = {r['n']} "
                    f"({r['evals_per_ray']} evaluations/ray, RMSE {r['color_rmse']:.1e}, "
                    f"{1e6 * r['time_per_ray_s']:.2f} µs/ray)."
                )
        lines.append("")
    path.write_text("\n".join(lines))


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
        fig.suptitle(f"Quadrature on the exact field: {title} ({res['meta']['dtype']})")
        fig.tight_layout()
        fig.savefig(out_dir / f"quadrature_{kind}.png", dpi=100)
        plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="n <= 256, 256 rays, 4 keys")
    ap.add_argument("--rays", type=int, default=None, help="rays per scene (default 512)")
    ap.add_argument("--keys", type=int, default=None, help="keys for jitter (default 8)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--x64", action="store_true", help="render in float64")
    ap.add_argument("--scenes", nargs="*", default=None, help="only these scene names")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks")
    ap.add_argument("--from-json", type=Path, default=None, help="only redo md/png from a json")
    args = ap.parse_args()
    if args.from_json is not None:
        res = json.loads(args.from_json.read_text())
        write_markdown(res, args.out / "quadrature.md")
        plot(res, args.out)
        return
    if args.rays is None:
        args.rays = 256 if args.quick else 512
    if args.keys is None:
        args.keys = 4 if args.quick else 8
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    res = run(args)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "quadrature.json").write_text(json.dumps(res, indent=1))
    write_markdown(res, args.out / "quadrature.md")
    plot(res, args.out)
    print(f"wrote {args.out}/quadrature.{{json,md}} and quadrature_*.png "
          f"in {res['meta']['runtime_s']:.0f} s")  # fmt: skip


if __name__ == "__main__":
    main()
