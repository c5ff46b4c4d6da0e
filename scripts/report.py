"""Write the README's tables from the committed benchmark json (every figure has a source).

    python scripts/report.py           # rewrite the generated blocks of README.md in place
    python scripts/report.py --check   # exit 1 if a block disagrees with its json (CI runs it
                                       # through tests/test_readme.py)

A generated block in README.md looks like::

    <!-- table: training -->
    ...markdown written by TABLES["training"]...
    <!-- /table -->

and names the json it came from in its last line. Text outside the blocks is hand-written;
figures inside them are not.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
README = ROOT / "README.md"
BLOCK = re.compile(r"(<!-- table: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /table -->)", re.S)


def _load(name: str) -> dict:
    return json.loads((BENCH / name).read_text())


def _s(x, fmt="{:.0f} s"):
    return "—" if x is None else fmt.format(x)


def _src(*files) -> str:
    return "Source: " + ", ".join(f"[`benchmarks/{f}`](benchmarks/{f})" for f in files) + "."


def _table(header, rows) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return out


# ----------------------------------------------------------------------------- tables


def main_job() -> str:
    m = _load("main_job.json")
    ttp = m["time_to_psnr"]
    rows = [
        [
            f"{m['test_psnr']:.2f} dB",
            f"{m['test_ssim']:.3f}",
            f"{m['depth_rmse']:.3f}",
            f"{m['opacity_rmse']:.3f}",
            m["steps"],
            _s(m["train_seconds"]),
            _s(ttp.get("30")),
            _s(m["wall_seconds"]),
            f"{m['devices']['mesh_devices']} on {m['devices']['usable_cores']} cores",
        ]
    ]
    head = [
        "test PSNR",
        "SSIM",
        "depth RMSE",
        "opacity RMSE",
        "steps",
        "training time",
        "time to 30 dB",
        "wall time (dataset render included)",
        "host devices",
    ]
    return "\n".join(_table(head, rows) + ["", _src("main_job.json")])


def _ttp(tt) -> list:
    """Time-to-PSNR cells: 25, 30 and 35 dB."""
    return [_s(tt.get(k)) for k in ("25", "30", "35")]


def _memory(mem) -> str:
    if not mem:
        return "—"
    temp = mem.get("step_temp_MB")
    return f"{mem['state_MB']:.1f}" + (f" + {temp:.0f}" if temp else "")


def _training_row(name, r) -> list:
    at = r.get("psnr_at_s", {})
    return [
        name,
        r["samples_per_ray"],
        f"{r['steps_per_s']:.1f}",
        *_ttp(r["time_to_psnr"]),
        *(_s(at.get(k), "{:.2f}") for k in ("30", "60", "120")),
        f"{r['final_psnr']:.2f}",
        f"{r['num_params']:,}",
        _memory(r.get("memory", {})),
    ]


def _training_head(budget) -> list:
    return [
        "samples/ray",
        "steps/s",
        "to 25 dB",
        "to 30 dB",
        "to 35 dB",
        "PSNR at 30 s",
        "60 s",
        "120 s",
        f"final PSNR (steps fitted to {budget:.0f} s)",
        "parameters",
        "memory MB (state + step buffers)",
    ]


def training() -> str:
    t = _load("training.json")
    rows = [_training_row(name, r) for name, r in t["configs"].items()]
    head = ["configuration (default scene)", *_training_head(t["budget_s"])]
    note = (
        f"{t['cores']} cores, {t['host_devices']['host_devices']} host devices; "
        f"{t['budget_s']:.0f} s budget per configuration. Periodic evaluations (every few "
        "seconds of training) use 2 test views, the final one all 8; time to a PSNR is the "
        "first evaluation at or above it. Memory: parameters, optimiser moments and occupancy "
        "grid, plus XLA's temporary buffers of the compiled step."
    )
    return "\n".join(_table(head, rows) + ["", note + " " + _src("training.json")])


def training_scenes() -> str:
    t = _load("training.json")
    rows = [
        [scene, *_training_row(name.replace(" (default)", ""), r)]
        for scene, runs in t.get("scenes", {}).items()
        for name, r in runs.items()
    ]
    head = ["scene", "configuration", *_training_head(t["budget_s"])]
    note = (
        "Same run, machine and budget as the table above. The default config skips on the "
        'shell scene; on fog and blobs "auto" keeps uniform sampling (faint matter). '
        + _src("training.json")
    )
    return "\n".join(_table(head, rows) + ["", note])


def presets() -> str:
    m = _load("main_job.json")
    p = _load("presets.json")
    runs = {"default (the main job, above)": m, **p["runs"]}
    rows = []
    for name, r in runs.items():
        rows.append(
            [
                name,
                r["samples_per_ray"],
                r["steps"],
                f"{r['test_psnr']:.2f}",
                f"{r['depth_rmse']:.3f}",
                _s(r["train_seconds"]),
                *_ttp(r["time_to_psnr"])[1:],  # 30 and 35 dB
            ]
        )
    head = [
        "config",
        "samples/ray",
        "steps",
        "test PSNR",
        "depth RMSE",
        "training time",
        "time to 30 dB",
        "to 35 dB",
    ]
    note = "Each a fresh `python scripts/train.py --config ...`, one after another."
    return "\n".join(_table(head, rows) + ["", note + " " + _src("main_job.json", "presets.json")])


def devices() -> str:
    t = _load("training.json")
    rows = [
        [
            k,
            v["mesh_devices"],
            f"{v['steps_per_s']:.2f}",
            f"{v['speedup_vs_pinned']:.2f}x",
        ]
        for k, v in t["devices"].items()
    ]
    head = ["how it ran (the default config)", "devices", "steps/s", "vs pinned to one core"]
    return "\n".join(_table(head, rows) + ["", f"{t['cores']} cores. " + _src("training.json")])


def throughput() -> str:
    tp = _load("training.json")["throughput"]
    rows = [
        ["training step (MLP work)", f"{tp['step_gflops']:.1f}", "1.00"],
        [
            "baseline: the same narrow dense layers alone",
            f"{tp['baseline_same_shape_dense_gflops']:.1f}",
            f"{tp['fraction_of_same_shape_baseline']:.2f}",
        ],
        [
            "ceiling: one large matmul (the machine's FLOP rate)",
            f"{tp['ceiling_large_matmul_gflops']:.1f}",
            f"{tp['fraction_of_matmul_ceiling']:.2f}",
        ],
    ]
    head = ["what", "GFLOP/s", "step as a fraction of it"]
    return "\n".join(_table(head, rows) + ["", _src("training.json")])


def quadrature_slopes() -> str:
    q = _load("quadrature.json")
    scenes = list(q["scenes"])
    cnames = list(q["scenes"][scenes[0]]["configs"])
    rows = []
    for c in cnames:
        sl = [q["scenes"][s]["configs"][c]["slopes"]["color_rmse"] for s in scenes]
        rows.append([c] + [f"{x:+.2f}" for x in sl])
    return "\n".join(_table(["config"] + scenes, rows) + ["", _src("quadrature.json")])


def composite_speed() -> str:
    c = _load("composite.json")
    rows = []
    kernels = [
        ("ours", "fused CPU kernel, constant"),
        ("ours_linear", "fused CPU kernel, linear"),
        ("ours_pure_jax", "pure JAX, constant"),
    ]
    for n, r in c["per_n"].items():
        fwd, bwd = r["times_fwd_s"], r["times_fwdbwd_s"]
        samples = r["n"] * r["rays"]
        ceiling = min(fwd["ceiling_compute_xla_cumsum"], fwd["ceiling_compute_blocked_cumsum"])
        for key, label in kernels:
            rows.append(
                [
                    n,
                    label,
                    f"{samples / fwd[key] / 1e6:.1f}",
                    f"{samples / bwd[key] / 1e6:.1f}",
                    f"{fwd['baseline_classic'] / fwd[key]:.2f}",
                    f"{bwd['baseline_classic'] / bwd[key]:.2f}",
                    f"{ceiling / fwd[key]:.2f}",
                    f"{fwd['ceiling_memory_read'] / fwd[key]:.2f}",
                ]
            )
    head = [
        "n",
        "kernel",
        "Msamples/s fwd",
        "fwd+bwd",
        "x classic fwd",
        "x classic fwd+bwd",
        "of compute ceiling (fwd)",
        "of memory-read ceiling (fwd)",
    ]
    return "\n".join(_table(head, rows) + ["", _src("composite.json")])


def solver_speed() -> str:
    s = _load("solver.json")
    rows = [
        [
            r["case"],
            r["ground_truth"],
            f"{r['rays_per_s']:.2e}",
            _s(r.get("max_error_bound"), "{:.1e}"),
        ]
        for r in s["rows"]
    ]
    head = ["case (float64, solve() end to end)", "ground truth", "rays/s", "max error bound"]
    return "\n".join(_table(head, rows) + ["", _src("solver.json")])


def _saving(ratio, lower) -> str:
    return f"{ratio:.1f}x" if ratio is not None else (f"> {lower:.1f}x" if lower else "—")


def _uniform(r, key) -> str:
    n = r.get("uniform_n" + key)
    return str(n) if n is not None else "not reached"


def adaptive_tables(a: dict) -> str:
    """The adaptive benchmark's tables (README block and benchmarks/adaptive.md)."""
    rows, sweep = [], {}
    for r in a["results"]:
        if "tol" not in r:
            continue
        if r.get("sweep") == "floor":
            sweep.setdefault(r["scene"], {})[r["floor"]] = r
            continue
        rows.append(
            [
                r["scene"],
                f"{r['tol']:.0e}",
                f"{100 * r['within_tol']:.2f} %",
                f"{100 * r['wrong_unflagged']:.2f} %",
                f"{r['adaptive_evaluations']:.1f} ({r['adaptive_max_evaluations']})",
                f"{r['adaptive_p99']:.1e}",
                _uniform(r, ""),
                _saving(r["ratio"], r["ratio_lower_bound"]),
                _uniform(r, "_for_tol"),
                _saving(r["ratio_for_tol"], r["ratio_for_tol_lower_bound"]),
            ]
        )
    head = [
        "scene",
        "tol",
        "rays within tol",
        "wrong, not flagged",
        "evals/ray (max)",
        "p99 error",
        "uniform n, same p99",
        "saving",
        "uniform n, p99 <= tol",
        "saving",
    ]
    floors = sorted({f for v in sweep.values() for f in v})
    head2 = ["scene (tol 1e-3)"] + [
        f"floor {f}: within / wrong, not flagged / evals" for f in floors
    ]
    rows2 = [
        [name]
        + [
            f"{100 * v[f]['within_tol']:.2f} % / {100 * v[f]['wrong_unflagged']:.2f} % / "
            f"{v[f]['adaptive_evaluations']:.0f}"
            for f in floors
        ]
        for name, v in sorted(sweep.items())
    ]
    out = _table(head, rows) + [""] + _table(head2, rows2)
    t = a.get("trained")
    if t:
        head3 = ["trained run (render.py --tol)", "pixels within tol", "within tol or flagged",
                 "flagged", "evals/ray (max)", "p99 error", "start spacing"]  # fmt: skip
        out += [""] + _table(
            head3,
            [
                [
                    f"step {t['step']}, {t['views']} test views {t['resolution'][0]}x"
                    f"{t['resolution'][1]}, tol {t['tol']:.0e}",
                    f"{100 * t['within_tol']:.2f} %",
                    f"{100 * t['within_tol_or_flagged']:.2f} %",
                    f"{100 * t['flagged']:.2f} %",
                    f"{t['evaluations']:.0f} ({t['max_evaluations']})",
                    f"{t['p99']:.1e}",
                    f"{t['finest_scale']:.4f}"
                    + (" (occupied cells)" if t["occupancy_grid"] else ""),
                ]
            ],
        )
    return "\n".join(out) + "\n"


def adaptive() -> str:
    a = _load("adaptive.json")
    return adaptive_tables(a) + "\n" + _src("adaptive.json")


def mesh() -> str:
    m = _load("mesh.json")
    rows = []
    for r in m["rows"]:
        if r["level_name"] not in ("default", "half_min_sigma") or "error" in r:
            continue
        v, s = r["vertex_to_surface"], r["surface_to_mesh"]
        rows.append(
            [
                f"{r['scene']} / {r['field']}",
                f"{r['level']:.2f} ({r['level_name']})",
                f"{v['mean_cells']:.2f} / {v['p95_cells']:.2f}",
                f"{s['mean_cells']:.2f} / {s['p95_cells']:.2f}",
            ]
        )
    head = ["scene / field", "density level", "vertex → surface mean / p95", "surface → mesh"]
    note = f"Distances in grid cells ({m['resolution']}^3 grid, cell {m['spacing']:.3f})."
    return "\n".join(_table(head, rows) + ["", note + " " + _src("mesh.json")])


def depth() -> str:
    q = _load("quadrature.json")
    rows = []
    for name, sc in q["scenes"].items():
        d = sc["depth_n32_midpoint_rule"]
        rows.append(
            [name, f"{d['interval_midpoint_rmse']:.4f}", f"{d['exact_in_interval_rmse']:.4f}"]
        )
    head = [
        "scene (true field, n = 32, midpoint rule)",
        "depth RMSE, interval midpoints (before)",
        "exact in-interval depth (now)",
    ]
    return "\n".join(_table(head, rows) + ["", _src("quadrature.json")])


def skipping() -> str:
    k = _load("skipping.json")
    rows = []
    for scene, runs in k["scenes"].items():
        for name, r in runs.items():
            at, g = r["psnr_at_s"], r.get("grid")
            rows.append(
                [
                    scene,
                    name,
                    r["field_evals_per_ray"],
                    f"{r['steps_per_s']:.1f}",
                    *_ttp(r["time_to_psnr"]),
                    _s(at.get("60"), "{:.2f}"),
                    _s(at.get("120"), "{:.2f}"),
                    f"{r['final_psnr']:.2f}",
                    "—" if not g else f"{g['false_negative_cells']} ({g['fn_colour_rmse']:.1e})",
                ]
            )
    head = [
        "scene",
        "run",
        "field evals/ray",
        "steps/s",
        "to 25 dB",
        "to 30 dB",
        "to 35 dB",
        "PSNR at 60 s",
        "120 s",
        f"final PSNR after {k['budget_s']:.0f} s",
        "false-negative cells (their colour RMSE)",
    ]
    note = (
        f"{k['budget_s']:.0f} s of training per run, the shipped field. Periodic evaluations "
        "use 2 test views, the final one all of them."
    )
    return "\n".join(_table(head, rows) + ["", note + " " + _src("skipping.json")])


def hashgrid_profile() -> str:
    h = _load("hashgrid.json")
    rows = [
        [
            name,
            r["num_params"],
            f"{r['step_ms']:.0f}",
            f"{r['step_time_vs_baseline']:.2f}",
            f"{r['field_fwd_bwd_ms']:.0f}",
            _s(r.get("encode_grad_ms"), "{:.0f}"),
        ]
        for name, r in h["profile"].items()
    ]
    head = [
        "field",
        "parameters",
        "step ms",
        "x baseline step",
        "field fwd+bwd ms",
        "encoding grad ms",
    ]
    return "\n".join(_table(head, rows) + ["", _src("hashgrid.json")])


def quadrature_picks() -> str:
    """Per scene and colour-RMSE target: the measured configuration of least time per ray
    that meets it (classic 1e10 excluded: biased by construction)."""
    q = _load("quadrature.json")
    eps_list = (1e-2, 1e-3)
    rows = []
    for name, sc in q["scenes"].items():
        row = [name]
        for eps in eps_list:
            best = None
            for cname, c in sc["configs"].items():
                if c["classic_1e10"]:
                    continue
                for r in c["results"]:
                    if r["color_rmse"] <= eps and (
                        best is None or r["time_per_ray_s"] < best[1]["time_per_ray_s"]
                    ):
                        best = (cname, r)
            row.append("not reached" if best is None else f"{best[0]}, n = {best[1]['n']}")
        rows.append(row)
    head = ["scene", "colour RMSE <= 1e-2", "colour RMSE <= 1e-3"]
    return "\n".join(_table(head, rows) + ["", _src("quadrature.json")])


TABLES = {
    "main-job": main_job,
    "training": training,
    "training-scenes": training_scenes,
    "presets": presets,
    "devices": devices,
    "throughput": throughput,
    "quadrature-slopes": quadrature_slopes,
    "depth": depth,
    "quadrature-picks": quadrature_picks,
    "skipping": skipping,
    "hashgrid-profile": hashgrid_profile,
    "composite": composite_speed,
    "solver": solver_speed,
    "adaptive": adaptive,
    "mesh": mesh,
}


def render(text: str) -> tuple[str, list[str]]:
    """``text`` with every generated block rewritten; also the names of blocks that changed."""
    changed = []

    def sub(m):
        name = m.group("name")
        if name not in TABLES:
            raise KeyError(f"README block 'table: {name}' has no generator (known: {list(TABLES)})")
        body = TABLES[name]().rstrip("\n") + "\n"
        if body != m.group("body"):
            changed.append(name)
        return m.group(1) + body + m.group(4)

    return BLOCK.sub(sub, text), changed


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--check", action="store_true", help="only check; exit 1 on a difference")
    args = ap.parse_args(argv)
    text = README.read_text()
    new, changed = render(text)
    if args.check:
        if changed:
            print(f"README blocks out of date with their json: {changed}", file=sys.stderr)
            return 1
        return 0
    README.write_text(new)
    print(f"rewrote {len(changed)} block(s): {changed}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
