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

report.py is the only formatter: it also writes benchmarks/<name>.md from <name>.json (the
benchmark scripts call ``write_markdown`` through ``scripts/harness.py``; ``python
scripts/report.py`` rewrites the committed ones, ``--check`` checks them too). The file is two
lists of one function per table: ``TABLES`` (README blocks, each reading the committed json)
and ``MARKDOWN`` (one per benchmarks/*.md, each given its json as a dict). A new benchmark
adds one function to each list it needs.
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
        _f(r["steps_per_s"], "{:.1f}"),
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
        f"{t['meta']['cpu_count']} cores, {t['meta']['devices']['host']['host_devices']} host "
        "devices; "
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
    series = {("default, in this series" if n == "default" else n): r for n, r in p["runs"].items()}
    runs = {"default (the main job, above)": m, **series}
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
            _f(v["steps_per_s"]),
            _f(v["speedup_vs_pinned"], "{:.2f}x"),
        ]
        for k, v in t["devices"].items()
    ]
    head = ["how it ran (the default config)", "devices", "steps/s", "vs pinned to one core"]
    cores = t["meta"]["cpu_count"]
    return "\n".join(_table(head, rows) + ["", f"{cores} cores. " + _src("training.json")])


def scale(t: dict | None = None) -> str:
    """Real-size scenes (benchmarks/scale.json, scripts/bench_scale.py)."""
    t = t if t is not None else _load("scale.json")

    def ttp(r, th):
        v = r["time_to_psnr"].get(th)
        return "—" if v is None else f"{v:.0f} s"

    def row(r):
        return [
            f"{r['scene']} {r['size']} px",
            f"{r['training_rays'] / 1e6:.2f} M",
            f"{r['grid']['grid_max_res']} / {r['grid']['grid_levels']}",
            f"{r['peak_rss_MB'] / 1024:.2f} GB",
            f"{r['dataset_seconds']:.0f} s",
            _f(r["steps_per_s"], "{:.1f}"),
            ttp(r, "25"),
            ttp(r, "30"),
            f"{r['final_psnr']:.2f} dB",
            f"{r['final_eval_seconds']:.0f} s / {r['views']['test']} views",
            _s(r["periodic_eval_seconds"], "{:.2f} s"),
        ]

    head = [
        "scene, images",
        "training rays",
        "grid finest / levels",
        "peak memory",
        "dataset",
        "steps/s",
        "to 25 dB",
        "to 30 dB",
        f"PSNR at {t['budget_s']:g} s",
        "final evaluation",
        "periodic evaluation",
    ]
    rows = [row(r) for r in t["rows"]]
    dev = [
        row(dict(r, scene=f"{r['scene']} ({r['mesh_devices']} device(s))")) for r in t["devices"]
    ]
    v = t["views"]
    lb, la = t["meta"]["load_average_before"][0], t["meta"]["load_average_after"][0]
    note = (
        f"{v['train']} training / {v['test']} test views per row; load average {lb:.1f} before, "
        f"{la:.1f} after ({t['meta']['cpu_count']} cores). "
    )
    return "\n".join(_table(head, rows + dev) + ["", note + _src("scale.json")] + _steps(t))


def _steps(t: dict) -> list[str]:
    """The step-by-size table of scale.json (one process a scene, interleaved rounds)."""
    steps = t.get("steps") or {}
    sizes = sorted({int(k) for v in steps.values() for k in v})
    if not sizes:
        return []
    head = ["training step (median; / smallest size)", *(f"{n} px" for n in sizes)]

    def cell(r):
        return "—" if r is None else f"{r['median_ms']:.1f} ms ({r['ratio_to_smallest']:.2f}x)"

    rows = [[scene, *(cell(v.get(str(n))) for n in sizes)] for scene, v in steps.items()]
    note = (
        "Each scene's config set up at every size in one process, the steps timed interleaved "
        "(40 rounds after 3 warm-up calls); the grid's derived finest / levels: "
        + "; ".join(
            f"{scene} "
            + ", ".join(
                f"{n} px {r['grid']['grid_max_res']} / {r['grid']['grid_levels']}"
                for n, r in ((int(k), r) for k, r in v.items())
            )  # fmt: skip
            for scene, v in steps.items()
        )
        + "."
    )
    return ["", *_table(head, rows), "", note]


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
        seen = r.get("seen_vertex_to_surface")
        rows.append(
            [
                f"{r['scene']} / {r['field']}",
                f"{r['level']:.2f} ({r['level_name']})",
                f"{v['mean_cells']:.2f} / {v['p95_cells']:.2f}",
                f"{s['mean_cells']:.2f} / {s['p95_cells']:.2f}",
                f"{seen['mean_cells']:.2f} / {seen['p95_cells']:.2f}" if seen else "—",
                _f(r.get("seen_share"), "{:.0%}"),
            ]
        )
    head = [
        "scene / field",
        "density level",
        "vertex → surface mean / p95",
        "surface → mesh",
        "seen surface: vertex → surface",
        "surface seen",
    ]
    note = (
        f"Distances in grid cells ({m['resolution']}^3 grid, cell {m['spacing']:.3f}); "
        '"seen": over the part of the true surface the training views saw.'
    )
    return "\n".join(_table(head, rows) + ["", note + " " + _src("mesh.json")])


def floaters() -> str:
    return floaters_table(_load("floaters.json"))


def floaters_md(m: dict) -> str:
    return "# Floater remedies against the exact empty space\n\n" + floaters_table(m) + "\n"


def floaters_table(m: dict) -> str:

    def f(x, fmt="{:.3f}"):
        return "—" if x is None else fmt.format(x)

    rows = []
    for r in m["rows"]:
        fl = r["floater_opacity"] or {}
        v = r["mesh"].get("vertex_to_surface")
        kept = r.get("mesh_as_is", {}).get("vertex_to_surface")
        rows.append(
            [
                f"{r['scene']} / {r['variant']}",
                r["steps"],
                f"{r['test_psnr']:.2f} dB",
                f"{f(r['depth_rmse'])} ({f(r['depth_rmse_opaque'])} / {f(r['depth_rmse_clear'])})",
                f"{f(r.get('depth_rmse_edge'))} / {f(r.get('depth_rmse_off_edge'))}",
                f"{f(fl.get('p99'), '{:.1e}')} / {f(fl.get('mean'), '{:.1e}')}",
                f(r["empty_space_mass"], "{:.1e}"),
                f"{v['mean']:.2f} / {v['p95']:.2f}" if v else "no surface",
                f"{kept['mean']:.2f} / {kept['p95']:.2f}" if kept else "—",
                _f(r["steps_per_s"], "{:.1f}"),
            ]
        )
    head = [
        "scene / variant",
        "steps",
        "test PSNR",
        "depth RMSE (opaque / clear)",
        "depth RMSE on / off the silhouette",
        "floater opacity p99 / mean",
        "empty-space mass",
        "mesh vertex → surface mean / p95 (cells)",
        "level set as is",
        "steps/s",
    ]
    lo, hi = m["meta"]["load_average_before"][0], m["meta"]["load_average_after"][0]
    note = f"Load average {lo:.1f} before, {hi:.1f} after."
    for t in m.get("step_time") or []:  # the rows' steps/s come from runs minutes apart
        parts = [
            f"{k} {ms:.1f} ms" + (f" ({t['vs_color'][k]:.2f}x)" if t["vs_color"] else "")
            for k, ms in t["step_ms"].items()
        ]
        size = f", {t['views']} views of {t['size']}" if t.get("size") else ""
        note += (
            f" One training step on the {t['scene']} scene{size}, timed interleaved in one "
            f"process (minimum of {t['rounds']} rounds; x the colour loss's): "
            + ", ".join(parts)
            + "."
        )
    return "\n".join(_table(head, rows) + ["", note + " " + _src("floaters.json")])


def views() -> str:
    return views_table(_load("views.json"))


def views_md(v: dict) -> str:
    title = "Training views against the depth error at the silhouettes"
    f = v.get("rows_from")
    rows_from = [] if not f else [
        f"The rows were measured by `{f['command']}`, {f['date']}, commit {f['git_commit'][:12]}, "
        f"load average before {_la(f['load_average_before'])}, after "
        f"{_la(f['load_average_after'])}; the run above timed the steps again."
    ]  # fmt: skip
    return _doc(title, v["meta"], rows_from, [views_table(v)])


def views_table(v: dict) -> str:
    rows = []
    for r in v["rows"]:
        fl = r["floater_opacity"] or {}
        grid = f"{r['grid_max_res']}" + (
            " (sized by the pixels)" if r["grid_sized_by_data"] else ""
        )
        rows.append(
            [
                r["train_views"],
                ", ".join(f"`{o}`" for o in r["overrides"]) or "—",
                f"{r['lr']:g}",
                r["seed"],
                grid,
                r["steps"],
                f"{r['test_psnr']:.2f} dB",
                f"{r['depth_rmse']:.4f}",
                f"{r['depth_rmse_edge']:.3f} / {r['depth_rmse_off_edge']:.4f}",
                _f(fl.get("p99"), "{:.1e}"),
                f"{r['train_seconds']:.0f} s",
                f"{r['dataset_render_seconds']:.1f} s",
            ]
        )
    head = [
        "training views",
        "also set",
        "lr",
        "seed",
        "finest grid resolution",
        "steps",
        "test PSNR",
        "depth RMSE",
        "on / off the silhouette",
        "floater p99",
        "training time",
        "dataset render",
    ]
    r0 = v["rows"][0]
    note = (
        f"The main job ({r0['image_size'][0]} x {r0['image_size'][1]} px, "
        f"{r0['batch_rays']} rays a step) with `scene.train_views` set; the same {r0['test_views']} test views in every row. "
        "A row's training time is its own run's."
    )
    for t in v.get("step_time") or []:
        ms = ", ".join(f"{k} {x:.1f} ms" for k, x in t["step_ms"].items())
        note += (
            f" One training step of `configs/{t['config']}` at {t['size']} px on its first N "
            f"views, timed interleaved in one process (minimum of {t['rounds']} rounds): {ms}."
        )
        if any(k.endswith("as found") for k in t["step_ms"]):
            note += (
                ' "As found": the main job\'s step as the floaters issue found it (32 views, the '
                "colour loss alone, lr 1e-2)."
            )
    return "\n".join(_table(head, rows) + ["", note + " " + _src("views.json")])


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
            _f(r.get("step_pure_jax_ms"), "{:.0f}"),
            _f(r.get("step_optax_adam_ms"), "{:.0f}"),
            f"{r['step_time_vs_baseline']:.2f}",
            f"{r['field_fwd_bwd_ms']:.0f}",
            _s(r.get("encode_grad_ms"), "{:.0f}"),
            _s(r.get("decoder_fwd_bwd_ms"), "{:.1f}"),
            _s(r.get("decoder_two_products_ms"), "{:.1f}"),
            _s(r.get("decoder_fraction_of_matmul_ceiling"), "{:.0%}"),
        ]
        for name, r in h["profile"].items()
    ]
    head = [
        "field",
        "parameters",
        "step ms",
        "kernels off",
        "optax Adam",
        "x baseline step",
        "field fwd+bwd ms",
        "encoding grad ms",
        "decoder fwd+bwd ms",
        "heads in two products",
        "decoder / matmul ceiling",
    ]
    return "\n".join(_table(head, rows) + ["", _src("hashgrid.json")])


def hashgrid_kernel() -> str:
    """The encoding alone, fused vs XLA, and the main job with and without the kernels."""
    h = _load("hashgrid.json")
    rows = [
        [name, _f(r["fused_fwd_ms"]), _f(r["xla_fwd_ms"]), _f(r["fwd_speedup"], "{:.1f}x"),
         _f(r["fused_fwd_bwd_ms"]), _f(r["xla_fwd_bwd_ms"]), _f(r["fwd_bwd_speedup"], "{:.1f}x")]
        for name, r in h["encoding"].items()
    ]  # fmt: skip
    head = ["grid (2^15 points)", "fused fwd ms", "XLA fwd ms", "x", "fused fwd+bwd ms",
            "XLA fwd+bwd ms", "x"]  # fmt: skip
    out = _table(head, rows)
    job = h.get("main_job")
    if job:
        jrows = [
            [name, _f(r["test_psnr"]), _f(r["train_seconds"], "{:.0f} s"),
             *(_f(r["time_to_psnr"].get(k), "{:.1f} s") for k in ("25", "30", "35"))]
            for name, r in job["runs"].items()
        ]  # fmt: skip
        out += ["", *_table(["main job", "test PSNR", "training", "to 25 dB", "to 30 dB",
                             "to 35 dB"], jrows)]  # fmt: skip
        out += ["", f"Time to 35 dB, kernels off / as shipped: "
                    f"{_f(job['time_to_35_db_ratio'], '{:.2f}x')}."]  # fmt: skip
    if job and job.get("seeds"):
        off, on = "NERFVOL_NATIVE=0", "as shipped"
        srows = [
            [s["seed"], _f(s["runs"][on]["test_psnr"]), _f(s["runs"][off]["test_psnr"]),
             _f(s["runs"][on]["test_psnr"] - s["runs"][off]["test_psnr"], "{:+.2f}"),
             _f(s["time_to_35_db_ratio"], "{:.2f}x")]
            for s in job["seeds"]
        ]  # fmt: skip
        m = job["mean_test_psnr"]
        srows.append(["mean", _f(m[on]), _f(m[off]), _f(m[on] - m[off], "{:+.2f}"),
                      _f(job["mean_time_to_35_db_ratio"], "{:.2f}x")])  # fmt: skip
        out += ["", *_table(["train.seed", "test PSNR as shipped", "kernels off", "difference",
                             "time to 35 dB, off / shipped"], srows)]  # fmt: skip
    return "\n".join(out + ["", _src("hashgrid.json")])


def _quadrature_best(configs, eps, metric="color_rmse"):
    """The (config, row) of least time per ray with ``metric <= eps`` (classic excluded)."""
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


def quadrature_picks() -> str:
    """Per scene and colour-RMSE target: the measured configuration of least time per ray
    that meets it (classic 1e10 excluded: biased by construction)."""
    q = _load("quadrature.json")
    rows = []
    for name, sc in q["scenes"].items():
        row = [name]
        for eps in (1e-2, 1e-3):
            best = _quadrature_best(sc["configs"], eps)
            row.append("not reached" if best is None else f"{best[0]}, n = {best[1]['n']}")
        rows.append(row)
    head = ["scene", "colour RMSE <= 1e-2", "colour RMSE <= 1e-3"]
    return "\n".join(_table(head, rows) + ["", _src("quadrature.json")])


def _stages(p: dict | None) -> str:
    """``trace / lower / compile`` seconds of one staged program ("—" if absent)."""
    if not p:
        return "—"
    return " / ".join(_f(p[k], "{:.2f}") for k in ("trace", "lower", "compile"))


def _run_cell(r: dict | None, key: str, fmt="{:.1f} s") -> str:
    if not r:
        return "—"
    v = r.get(key)
    if isinstance(v, dict):  # time_to_psnr
        v = v.get("30")
    return _f(v, fmt)


def _compile_rows(c: dict) -> list:
    runs, prog = c.get("runs", {}), c["programs"]
    job = [runs.get("main_job_cold"), runs.get("main_job_warm")]
    sixty = [runs.get("steps_60_cold"), runs.get("steps_60_warm")]
    rows = [
        ["main job: kernel build (`build_seconds`, not training time)",
         *(_run_cell(r, "build_seconds") for r in job)],
        ["main job: first training step", *(_run_cell(r, "first_step_seconds") for r in job)],
        ["main job: `time_to_psnr[\"30\"]` (from the first step)",
         *(_run_cell(r, "time_to_psnr") for r in job)],
        ["main job: `time_to_psnr_compiled[\"30\"]` (from the end of the first step)",
         *(_run_cell(r, "time_to_psnr_compiled") for r in job)],
        ["60-step run: wall time, command to metrics.json",
         *(_run_cell(r, "wall_seconds_to_metrics") for r in sixty)],
        ["60-step run: programs compiled (cache misses of requests)",
         *("—" if not r else f"{r['compile_cache']['misses']} of {r['compile_cache']['requests']}"
           for r in sixty)],
    ]  # fmt: skip
    names = {"step": "training step", "grid_update": "grid update (inside the step)",
             "evaluation_render": "evaluation / GIF render"}  # fmt: skip
    for k, label in names.items():
        cold, warm = prog["cold"].get(k), prog["warm"].get(k)
        if cold:
            dev = f" (one program, {cold['devices']} devices)" if cold.get("devices") else ""
            rows.append([f"{label}{dev}: trace / lower / compile s", _stages(cold), _stages(warm)])
    return rows


def compile_costs() -> str:
    c = _load("compile.json")
    head = ["what (configs/default.toml)", "cold: first run", "warm: second run"]
    lines = _table(head, _compile_rows(c))
    m = c["meta"]
    lines += ["", f"Load average (1/5/15 min) before {_la(m['load_average_before'])}, after "
              f"{_la(m['load_average_after'])}. " + _src("compile.json", "compile.md")]  # fmt: skip
    return "\n".join(lines)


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
    "hashgrid-kernel": hashgrid_kernel,
    "composite": composite_speed,
    "solver": solver_speed,
    "adaptive": adaptive,
    "mesh": mesh,
    "compile": compile_costs,
    "floaters": floaters,
    "views": views,
    "scale": scale,
}


# ----------------------------------------------------------------------------- benchmarks/*.md
# One function per file: given the benchmark's json as a dict, the whole markdown.


def _f(x, fmt="{:.2f}"):
    """A number cell; "—" for a missing or non-finite value."""
    return "—" if x is None or x != x or x in (float("inf"), float("-inf")) else fmt.format(x)


def _la(v) -> str:
    return "not recorded" if v is None else " / ".join(_f(x, "{:.2f}") for x in v)


def _run_line(meta) -> str:
    """One paragraph saying how, where and when a json was measured (its metadata block)."""
    m, d = meta, meta.get("devices") or {}
    kernel = m.get("composite_kernel") or {}
    parts = [
        f"`{m['command']}`" if m.get("command") else "command not recorded",
        f"{m.get('date') or 'date not recorded'}, commit {(m.get('git_commit') or 'not recorded')[:12]}",
        f"{m.get('cpu_model') or 'CPU not recorded'}, {m.get('cpu_count')} cores, "
        f"{d.get('count') or '?'} {d.get('backend') or '?'} device(s), jax {m.get('jax') or '?'}",
        "fused compositing kernel "
        + ("not recorded" if not kernel else ("in use" if kernel.get("in_use") else "not in use")),
        f"load average (1/5/15 min) before {_la(m.get('load_average_before'))}, "
        f"after {_la(m.get('load_average_after'))}",
        f"wall {_f(m.get('wall_seconds'), '{:.0f} s')}",
    ]
    if m.get("timing"):
        parts.append(f"timing: {m['timing']}")
    if m.get("quick"):
        parts.append("**a --quick smoke run: not a measurement**")
    text = "; ".join(parts) + "."
    if m.get("not_recorded"):
        text += f" Not recorded by this run (it predates the metadata block): {', '.join(m['not_recorded'])}."
    return text


def _doc(title: str, meta: dict, *sections) -> str:
    lines = [f"# {title}", "", _run_line(meta), ""]
    for sec in sections:
        lines += [*sec, ""]
    return "\n".join(lines).rstrip("\n") + "\n"


def composite_md(c: dict) -> str:
    rows, stages = [], []
    kernels = [
        ("ours", "constant"),
        ("ours_linear", "linear"),
        ("ours_pure_jax", "constant, pure JAX"),
    ]
    for r in c["per_n"].values():
        fwd, bwd, samples = r["times_fwd_s"], r["times_fwdbwd_s"], r["n"] * r["rays"]
        ceiling = min(fwd["ceiling_compute_xla_cumsum"], fwd["ceiling_compute_blocked_cumsum"])
        for key, rule in kernels:
            first = key == "ours"
            rows.append([
                r["n"], r["rays"], rule, _f(samples / fwd[key] / 1e6, "{:.1f}"),
                _f(samples / bwd[key] / 1e6, "{:.1f}"),
                _f(samples / fwd["baseline_classic"] / 1e6, "{:.1f}"),
                _f(samples / bwd["baseline_classic"] / 1e6, "{:.1f}"),
                _f(fwd["baseline_classic"] / fwd[key]), _f(bwd["baseline_classic"] / bwd[key]),
                _f(ceiling / fwd[key]) if first else "-",
                _f(bwd["ceiling_compute_blocked_cumsum"] / bwd[key]) if first else "-",
                _f(fwd["ceiling_memory_read"] / fwd[key]) if first else "-",
            ])  # fmt: skip
        names = [k for k in fwd if k.startswith(("intervals", "prefix", "color_sum"))]
        stages.append([r["n"], *(_f(fwd[k] * 1e3, "{:.1f}") for k in names),
                       _f(fwd["ours_pure_jax"] * 1e3, "{:.1f}")])  # fmt: skip
    head = ["n", "rays", "rule", "fwd (Msamples/s)", "fwd+bwd", "baseline classic fwd", "fwd+bwd",
            "speedup fwd", "speedup fwd+bwd", "fraction of compute ceiling fwd", "fwd+bwd",
            "fraction of memory-read ceiling fwd"]  # fmt: skip
    head_n = c["per_n"][str(c["headline_n"])]
    notes = [
        "- *baseline classic*: jaxnerf's `raw2outputs` (1e10 last delta, exclusive "
        "`cumprod(1 - alpha + 1e-10)`), same inputs, same outputs (colour, depth, opacity).",
        "- *compute ceiling*: the kernel's irreducible compute, `exp(-exclusive cumsum(tau))` "
        "and `expm1(-tau)` alone on the same arrays (faster of XLA's cumsum and the blocked "
        "one); *fraction* = ceiling time / kernel time.",
        "- *memory-read ceiling*: a plain reduction over the same input bytes "
        f"({head_n['ceiling_memory_read_GB_per_s']:.1f} GB/s at n = {head_n['n']}).",
        "- fwd+bwd: grad of sum(colour) w.r.t. sigma and colour.",
        "- *constant*, *linear*: the fused CPU kernel (nerfvol/_native/composite.cc), in use: "
        f"{(c['meta']['composite_kernel'] or {}).get('in_use')}; *pure JAX*: the same call traced with "
        "`nerfvol.native.disabled()` (what other platforms run).",
    ]
    stage_head = ["n", *names, "pure-JAX kernel fwd (whole)"]
    return _doc(
        "composite benchmark", c["meta"], notes, _table(head, rows),
        ["Where the pure-JAX kernel's forward time goes (ms, each stage alone on the same arrays):",
         "", *_table(stage_head, stages)],
    )  # fmt: skip


def hashgrid_md(h: dict) -> str:
    rows = [
        [name, r["num_params"], _f(r["step_ms"], "{:.0f}"), _f(r.get("step_pure_jax_ms"), "{:.0f}"),
         _f(r.get("step_optax_adam_ms"), "{:.0f}"), _f(r["step_time_vs_baseline"]),
         _f(r["field_fwd_ms"], "{:.0f}"), _f(r["field_fwd_bwd_ms"], "{:.0f}"), _f(r.get("encode_fwd_ms"), "{:.0f}"),
         _f(r.get("encode_grad_ms"), "{:.0f}")]
        for name, r in h.get("profile", {}).items()
    ]  # fmt: skip
    head = ["setting", "params", "step", "step, kernels off", "step, optax Adam", "vs baseline",
            "field fwd", "field fwd+bwd", "encode fwd", "encode grad"]  # fmt: skip
    enc = [
        [name, r["points"], len(r["resolutions"]), f"2^{r['log2_table_size']}",
         _f(r["fused_fwd_ms"]), _f(r["xla_fwd_ms"]), _f(r["fwd_speedup"], "{:.1f}"),
         _f(r["fused_fwd_bwd_ms"]), _f(r["fused_levels_fwd_bwd_ms"]),
         _f(r["fused_partial_tables_fwd_bwd_ms"]), _f(r["xla_fwd_bwd_ms"]),
         _f(r["fwd_bwd_speedup"], "{:.1f}")]
        for name, r in h.get("encoding", {}).items()
    ]  # fmt: skip
    enc_head = ["grid", "points", "levels", "T", "fused fwd", "XLA fwd", "x", "fused fwd+bwd",
                "by levels", "partial tables", "XLA fwd+bwd", "x"]  # fmt: skip
    sections = []
    if rows:
        sections.append(["## Where a training step's time goes (ms, warm, jitted, one device)",
                         "", *_table(head, rows)])  # fmt: skip
    if enc:
        sections.append(["## The encoding alone: fused kernel vs XLA (ms; F = 2, levels 16..512 "
                         "cells; fwd+bwd: the table gradient, as shipped (reverse strategy auto) "
                         "and by each strategy)", "", *_table(enc_head, enc)])  # fmt: skip
    return _doc("Grid-encoded field vs the PE MLP (baseline), default scene", h["meta"], *sections)


def presets_md(p: dict) -> str:
    rows = [
        [name, " ".join(r["args"]), r["samples_per_ray"], r["steps"], _f(r["test_psnr"]),
         _f(r.get("test_ssim"), "{:.4f}"), _f(r["depth_rmse"], "{:.4f}"), _s(r["train_seconds"]),
         *_ttp(r["time_to_psnr"]), _f(r.get("load_average_1min_before")),
         _f(r.get("load_average_1min_after"))]
        for name, r in p["runs"].items()
    ]  # fmt: skip
    head = ["run", "train.py arguments", "samples/ray", "steps", "test PSNR", "SSIM",
            "depth RMSE", "training time", "to 25 dB", "to 30 dB", "to 35 dB",
            "1-min load before", "after"]  # fmt: skip
    note = ["Each run a fresh `python scripts/train.py` process, one after another; figures from "
            "its metrics.json. Times count training steps only, from the first (compile included)."]  # fmt: skip
    return _doc(
        "The shipped configs, trained as a user runs them", p["meta"], note, _table(head, rows)
    )


def solver_md(s: dict) -> str:
    base = s["baseline"]["rays_per_s"]
    rows = [
        [r["case"], r["primitives"], r["intervals"], r["ground_truth"], r["rays"],
         _f(r["rays_per_s"], "{:.3g}"), _f(r["x_baseline"], "{:.1f}"),
         _f(r["max_error_bound"], "{:.1e}")]
        for r in s["rows"]
    ]  # fmt: skip
    head = ["case", "primitives", "intervals", "ground truth", "rays", "rays/s", "x baseline",
            "max bound"]  # fmt: skip
    note = [
        f"float64, `solve()` end to end (numpy in, numpy out). Baseline in the same run: the "
        f"ray/bounds slab test alone, {base:.3g} rays/s; *x baseline* = slab tests per solved "
        "ray. Blob scenes: largest `error_bound` of the timed rays (tol 1e-11)."
        + (f" Earlier: {s['previous_blob_path']}." if s.get("previous_blob_path") else "")
    ]
    return _doc("Exact solver throughput", s["meta"], note, _table(head, rows))


def _curve_rows(runs: dict, prefix=()) -> list:
    return [
        [*prefix, name, r["samples_per_ray"], _f(r["steps_per_s"], "{:.1f}"),
         _f(r["samples_per_s"] / 1e6 if r.get("samples_per_s") else None), *_ttp(r["time_to_psnr"]), _f(r["final_psnr"]),
         _f(r.get("final_ssim"), "{:.4f}"), _f(r.get("depth_rmse"), "{:.4f}"),
         _f(r.get("compile_seconds"), "{:.1f} s")]
        for name, r in runs.items()
    ]  # fmt: skip


_CURVE_HEAD = ["samples/ray", "steps/s", "Msamples/s", "to 25 dB", "to 30 dB", "to 35 dB",
               "final PSNR", "SSIM", "depth RMSE", "compile"]  # fmt: skip


def _throughput_md(tp: dict) -> list[str]:
    text = (
        f"Training step: {tp['samples_per_s_step'] / 1e6:.2f} Msamples/s "
        f"({tp['step_gflops']:.1f} GFLOP/s of MLP work). Baseline, the same narrow dense layers "
        f"alone (jitted matmuls, forward + backward): {tp['baseline_same_shape_dense_gflops']:.1f}"
        f" GFLOP/s, so the step is {tp['fraction_of_same_shape_baseline']:.2f} of its own "
        "matmuls. Ceiling, the machine's large-matmul rate (one 2048^3 product): "
        f"{tp['ceiling_large_matmul_gflops']:.1f} GFLOP/s: **the step reaches "
        f"{tp['fraction_of_matmul_ceiling']:.2f} of the machine.**"
    )
    rows = [[k, _f(v * 1e3, "{:.1f}")] for k, v in tp["breakdown_seconds"].items()]
    return ["## Throughput against the machine", "", text, "",
            *_table(["part of one step (fwd+bwd, same shapes)", "ms"], rows)]  # fmt: skip


def training_md(t: dict) -> str:
    secs = [
        [f"{t['budget_s']:g} s training budget per configuration (steps fitted to it from a "
         "probe's warm rate), test PSNR against the exact ground truth every few seconds of "
         "training on 2 views, finally on all; times count from the first step, evaluation "
         "excluded."],
        _table(["configuration", *_CURVE_HEAD], _curve_rows(t["configs"])),
    ]  # fmt: skip
    if t.get("scenes"):
        rows = [row for sc, runs in t["scenes"].items() for row in _curve_rows(runs, (sc,))]
        secs += [["## Other scenes"], _table(["scene", "configuration", *_CURVE_HEAD], rows)]
    if t.get("throughput"):
        secs.append(_throughput_md(t["throughput"]))
    if t.get("devices"):
        rows = [[k, v["mesh_devices"], _f(v["steps_per_s"]), _f(v["samples_per_s"] / 1e6),
                 _f(v["speedup_vs_pinned"])] for k, v in t["devices"].items()]  # fmt: skip
        secs.append(["## Devices and cores", "", "Default config, one fresh process per row.", "",
                     *_table(["how it ran", "devices", "steps/s", "Msamples/s", "x pinned"], rows)])  # fmt: skip
    return _doc("Training trade (default scene)", t["meta"], *secs)


def skipping_md(k: dict) -> str:
    rows = []
    for scene, runs in k["scenes"].items():
        for name, r in runs.items():
            pa, g = r["psnr_at_s"], r.get("grid") or {}
            rows.append([
                scene, name, r["field_evals_per_ray"], _f(r.get("evaluated_candidate_fraction")),
                _f(r["steps_per_s"], "{:.1f}"), *_ttp(r["time_to_psnr"]),
                *(_f(pa.get(t)) for t in ("20", "60", "120")), _f(r["final_psnr"]),
                g.get("false_negative_cells", "—"), _f(g.get("fn_colour_rmse"), "{:.1e}"),
            ])  # fmt: skip
    head = ["scene", "configuration", "field evals/ray", "evaluated share of candidates",
            "steps/s", "to 25 dB", "to 30 dB", "to 35 dB", "PSNR @20 s", "@60 s", "@120 s",
            "final PSNR", "FN cells", "FN colour RMSE"]  # fmt: skip
    note = [
        f"{k['budget_s']:g} s of training per run. Baseline: the same job without skipping. FN "
        "cells: occupied in the scene's exact grid at the learned grid's density threshold, "
        "skipped by the learned grid; FN colour: RMSE those cells cost the exact field. "
        "Periodic evaluations use 2 test views, the final PSNR all of them."
    ]
    return _doc(
        "Empty-space skipping: PSNR versus training time", k["meta"], note, _table(head, rows)
    )


def _quadrature_scene_md(sname: str, sc: dict, n_show, n_max) -> list[str]:
    gt = sc["ground_truth"]
    lines = [f"## {sname}", "", *([sc["description"], ""] if sc["description"] else [])]
    lines += [f"{sc['n_rays']} rays; ground truth colour {gt['color']}, depth {gt['depth']} "
              f"(max error bound {gt['max_error_bound']:.1e}).", ""]  # fmt: skip
    head = ["config", *(f"RMSE n={n}" for n in n_show), "slope colour", "slope opacity",
            "slope depth", "µs/ray n=64"]  # fmt: skip
    rows = []
    for cname, c in sc["configs"].items():
        by_n, sl = {r["n"]: r for r in c["results"]}, c["slopes"]
        t64 = by_n.get(64, {}).get("time_per_ray_s")
        rows.append([cname, *(_f(by_n[n]["color_rmse"], "{:.1e}") for n in n_show),
                     *(_f(sl[m], "{:+.2f}") for m in ("color_rmse", "opacity_rmse", "depth_rmse")),
                     _f(None if t64 is None else 1e6 * t64)])  # fmt: skip
    lines += [*_table(head, rows), ""]
    for eps in (1e-2, 1e-3):
        b = _quadrature_best(sc["configs"], eps)
        if b is None:
            lines.append(f"- colour RMSE <= {eps:g}: not reached up to n = {n_max}.")
        else:
            name, r = b
            lines.append(
                f"- colour RMSE <= {eps:g}: use **{name}** with n = {r['n']} "
                f"({r['evals_per_ray']} evaluations/ray, RMSE {r['color_rmse']:.1e}, "
                f"{1e6 * r['time_per_ray_s']:.2f} µs/ray)."
            )
    return lines


_QUADRATURE_READING = (
    "Reading the slopes: on the smooth blob scenes they are the asymptotic orders (left -1, "
    "midpoint -2, linear -2, jitter -1.5 as a random error; `tests/test_quadrature_orders.py` "
    "asserts them in float64). On scenes with hard surfaces inside intervals every rule is "
    "first order at best, and with opaque media (sigma delta >> 1 even at n = 1024) the "
    "colour error comes from a handful of silhouette/grazing rays whose chord is shorter "
    "than an interval, so the RMSE jumps with n and the fitted slope is not an order. The "
    "linear rule weights the two fencepost colours by their densities, so an interval that "
    "enters an opaque surface takes the surface's colour (with the plain mean it would take "
    "half of it, since empty space emits nothing: an O(1) error). The classic 1e10 last "
    "interval is identical to left-end where sigma(far) = 0 and has an n-independent floor "
    "where it is not (blobs, fog). Classic is excluded from the recommendations and the "
    "Pareto front."
)


def quadrature_md(q: dict) -> str:
    st = q["settings"]
    intro = (
        "Each scene: a fixed set of rays from two test-rig views that hit the bounds box, "
        "rendered with the true field and compared with the exact solver (colour incl. "
        "background). `n` is the interval budget: field evaluations per ray are n (constant), "
        "n + 1 (linear, uniform) and n + 2 (linear, hierarchical). Hierarchical: "
        f"{st['hierarchical_split']}. Jitter: RMSE over {st['keys']} keys and all rays. Slopes: "
        f"least-squares log–log fit over n in [{st['fit_range'][0]}, {st['fit_range'][1]}] "
        f"using points with error >= {st['fit_floor']:g} (above the float32 rounding floor). "
        f"{st['dtype']}; scenes from {st['scenes_from']}; "
        f"{_f(st.get('compile_and_first_call_s'), '{:.0f} s')} of the run compiling and first "
        "calls. Time: warm jitted call per ray; at small n it is dispatch overhead, and the "
        "machine is shared, so read time ratios, not absolutes."
    )
    names = list(q["scenes"])
    cnames = list(q["scenes"][names[0]]["configs"])
    slopes = [
        [c, *(_f(q["scenes"][s]["configs"][c]["slopes"]["color_rmse"], "{:+.2f}") for s in names)]
        for c in cnames
    ]
    n_show = [n for n in (16, 64, 256) if n in st["n"]]
    scenes = [_quadrature_scene_md(s, q["scenes"][s], n_show, st["n"][-1]) for s in names]
    return _doc(
        "Quadrature on the exact field", q["meta"], [intro],
        ["## Fitted colour-RMSE slopes (all scenes)", "", *_table(["config", *names], slopes)],
        [_QUADRATURE_READING], *scenes,
    )  # fmt: skip


def compile_md(c: dict) -> str:
    phases = []
    for name in (c.get("phases") or {}).get("cold", {}):
        cold, warm = c["phases"]["cold"][name], c["phases"]["warm"].get(name)
        if not isinstance(cold, dict):
            continue
        cell = lambda p: (
            "—"
            if not p
            # noqa: E731
            else (
                f"{_f(p['wall_seconds'])} s; {p['requests'] - p['hits']} of {p['requests']} "
                f"compiled; {_f(p['trace_seconds'])} / {_f(p['lower_seconds'])} / "
                f"{_f(p['compile_seconds'])} s"
            )
        )
        phases.append([name.replace("_", " "), cell(cold), cell(warm)])
    intro = (
        f"Config `{c['config']['config']}` {' '.join(c['config']['set'])}. Cold: a fresh "
        "process with an empty persistent compilation cache; warm: a fresh process with the "
        "cache the cold one filled (see scripts/bench_compile.py)."
    )
    secs = [[intro], ["## Summary", "", *_table(["what", "cold", "warm"], _compile_rows(c))]]
    if phases:
        head = ["phase", "cold: wall; compiled; trace / lower / compile", "warm: the same"]
        secs.append(["## The job's calls, one process", "", *_table(head, phases)])
    for name, r in (c.get("runs") or {}).items():
        cc = r.get("compile_cache") or {}
        secs.append([f"- `{name}` ({' '.join(r['args'])}): wall to metrics.json "
                     f"{_f(r['wall_seconds_to_metrics'])} s, build {_f(r['build_seconds'])} s, "
                     f"first step {_f(r['first_step_seconds'])} s, compile {r['compile_seconds']}, "
                     f"train {_f(r['train_seconds'])} s for {r['steps']} steps, time_to_psnr "
                     f"{r['time_to_psnr']}, compiled {r['time_to_psnr_compiled']}, PSNR "
                     f"{_f(r['test_psnr'])} dB, cache {cc.get('misses')} misses of "
                     f"{cc.get('requests')}"])  # fmt: skip
    return _doc("Compile and build costs, cold and warm", c["meta"], *secs)


def adaptive_md(data: dict) -> str:
    meta, st = data["meta"], data["settings"]
    return (
        "# Rendering to a tolerance\n\n"
        f"Written by `scripts/bench_adaptive.py{' --quick' if meta['quick'] else ''}` in "
        f"{meta['wall_seconds']:.0f} s on {meta['cpu_count']} cores, jax {meta['jax']}; {st['dtype']}; "
        f"{st['rays_per_scene']} random rays per scene ({st['rays']}); load average "
        f"{meta['load_average_before'][0]:.1f} before, {meta['load_average_after'][0]:.1f} "
        "after.\n\n"
        "Adaptive: `render_to_tolerance(exact field, Renderer(num_samples=floor), tol, "
        "start=Start(breakpoints=scenes.packed_breakpoints))`, floor "
        f"{st['floor']} in the first table; its cost is the mean field evaluations per ray "
        "(max in brackets). *Wrong, not flagged*: error > tol and `flagged` False. Uniform: "
        "the constant rule with midpoint samples, the smallest n on the grid "
        f"{st['uniform_n_grid'][0]}..{st['uniform_n_grid'][-1]} whose 99th-percentile "
        "error on the same rays is at most the adaptive one's (or tol); *not reached*: the "
        "saving is a lower bound against the largest n. The second table sweeps the floor "
        "at tol 1e-3; the last is `scripts/render.py --tol 1e-3` on a trained run against "
        "the same field's 4096-sample uniform render.\n\n" + adaptive_tables(data) + "\n"
    )


def mesh_md(m: dict) -> str:
    """benchmarks/mesh.md: every scene / field / level row, then the trained models."""
    rows = []
    for r in m["rows"]:
        head = [r["scene"], r["field"], r["level_name"], f"{r['level']:.4g}"]
        if "error" in r:
            rows.append([*head, 0, "no surface: the field never reaches the level", "", "", ""])
            continue
        v, s = r["vertex_to_surface"], r["surface_to_mesh"]
        rows.append([*head, r["num_vertices"], *(
            f"{_f(d[k], '{:.4f}')} ({d[k + '_cells']:.2f} h)" for d in (v, s) for k in ("mean", "p95")
        )])  # fmt: skip
    head = ["scene", "field", "level", "density level", "vertices", "vertex → surface mean",
            "p95", "surface → mesh mean", "p95"]  # fmt: skip
    intro = (
        f"Grid {m['resolution']}^3 over the scene box (spacing h = {m['spacing']:.4f}); "
        f"{m['num_surface_samples']} area-uniform samples of the true surface; distances in "
        "world units (the scenes are 3 units across), in grid cells h in brackets."
    )
    trained = [
        [name, f"`{t['run_dir']}`", t["steps"], f"{t['test_psnr']:.2f} dB"]
        for name, t in m["trained"].items()
    ]
    return _doc(
        "Mesh accuracy against the analytic surfaces", m["meta"], [intro], _table(head, rows),
        ["Trained models:", "", *_table(["scene", "run", "steps", "test PSNR"], trained)],
    )  # fmt: skip


def scale_md(t: dict) -> str:
    return _doc(
        "Real-size scenes: memory, step rate and time to PSNR by size", t["meta"], [scale(t)]
    )


MARKDOWN = {  # benchmarks/<name>.md from <name>.json, one function each
    "adaptive": adaptive_md,
    "compile": compile_md,
    "composite": composite_md,
    "floaters": floaters_md,
    "hashgrid": hashgrid_md,
    "mesh": mesh_md,
    "presets": presets_md,
    "quadrature": quadrature_md,
    "scale": scale_md,
    "skipping": skipping_md,
    "solver": solver_md,
    "training": training_md,
    "views": views_md,
}


def write_markdown(name: str, data: dict, out_dir: Path) -> Path | None:
    """``out_dir/<name>.md`` from ``data`` (the json) if ``MARKDOWN`` has ``name``; its path."""
    if name not in MARKDOWN:
        return None
    path = Path(out_dir) / f"{name}.md"
    path.write_text(MARKDOWN[name](data))
    return path


def measured() -> list[str]:
    """The ``MARKDOWN`` names whose json is committed (a new benchmark's waits for its run)."""
    return [n for n in MARKDOWN if (BENCH / f"{n}.json").is_file()]


def stale_markdown() -> list[str]:
    """The committed benchmarks/*.md that differ from what their json makes."""
    return [
        n for n in measured()
        if not (BENCH / f"{n}.md").is_file()
        or (BENCH / f"{n}.md").read_text() != MARKDOWN[n](_load(f"{n}.json"))
    ]  # fmt: skip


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
        stale = stale_markdown()
        if changed or stale:
            print(
                f"out of date with their json: README blocks {changed}, md {stale}", file=sys.stderr
            )
            return 1
        return 0
    README.write_text(new)
    for name in measured():
        write_markdown(name, _load(f"{name}.json"), BENCH)
    print(f"rewrote {len(changed)} block(s): {changed}; benchmarks/{{{','.join(MARKDOWN)}}}.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
