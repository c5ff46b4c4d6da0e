"""Grid-encoded field versus the PE MLP (the baseline) on the default scene: profile and training.

    python scripts/bench_hashgrid.py            # profile + training curves (about 10 min)
    python scripts/bench_hashgrid.py --quick    # profile + 3 configs at 20 s (about 2 min)
    python scripts/bench_hashgrid.py --only profile   # or: --only train

Writes benchmarks/hashgrid.json, benchmarks/hashgrid.md and benchmarks/hashgrid_psnr_vs_time.png.

Profile: for each field setting, the warm jitted training step (batch_rays x samples points)
and its parts measured on the same points: the field's forward, forward+backward, and for grid
fields the encoding's forward and its gradient (the gather and the scatter-add into the table).
Times are minima over rounds that visit every setting in turn (a change of load hits them
all alike); every setting's step is a ratio against the PE baseline's step in the same run.

Training: each setting trains the default config (configs/default.toml) plus its overrides
for a fixed time budget (the step count is set from the measured warm step rate so the
learning-rate schedule completes inside the budget), evaluated on the periodic test views
every ``--eval-every`` steps (evaluation and compilation time not counted) and on all test
views at the end.
The grid's tables get their own Adam (``make_optimizer(..., field)``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol import config as C
from nerfvol import field as F
from nerfvol import train as T
from nerfvol.encoding import hashgrid_encode
from nerfvol.experiment import load_data, time_to_psnr


def _grid(levels, max_res, features=2, log2=15, lr_scale=10.0, eps=1e-15):
    return [
        "field.encoding=hashgrid",
        f"field.grid_levels={levels}",
        "field.grid_min_res=8",
        f"field.grid_max_res={max_res}",
        f"field.grid_features={features}",
        f"field.grid_log2_size={log2}",
        f"field.grid_lr_scale={lr_scale}",
        f"field.grid_eps={eps}",
    ]


BASELINE = "PE MLP 4x64 (baseline)"
SETTINGS = {  # every grid key explicit, so a table row does not change with the defaults
    BASELINE: [],
    "grid L4 F2 T2^15 8..64 lr x10 (preset)": _grid(4, 64),
    "grid L4 F2 T2^15 8..64 lr x10 eps 1e-8": _grid(4, 64, eps=1e-8),
    "grid L4 F2 T2^15 8..64 lr x3": _grid(4, 64, lr_scale=3.0),
    "grid L4 F2 T2^15 8..64 lr x1": _grid(4, 64, lr_scale=1.0),
    "grid L4 F4 T2^15 8..64 lr x10": _grid(4, 64, features=4),
    "grid L8 F2 T2^15 8..128 lr x10": _grid(8, 128),
    "grid L8 F2 T2^15 8..128 lr x1": _grid(8, 128, lr_scale=1.0),
    "grid L16 F2 T2^15 8..256 lr x10": _grid(16, 256),
    "grid L8 F2 T2^12 8..128 lr x10": _grid(8, 128, log2=12),
    "grid L8 F2 T2^18 8..128 lr x10 (dense to 63)": _grid(8, 128, log2=18),
}
QUICK = [BASELINE, "grid L4 F2 T2^15 8..64 lr x10 (preset)", "grid L8 F2 T2^15 8..128 lr x10"]
THRESHOLDS = (25.0, 30.0, 35.0)


def _loadavg():
    return list(os.getloadavg())


def _setup(overrides, splits, steps):
    scene, train_split, _ = splits
    cfg = C.load(ROOT / "configs/default.toml", overrides)
    renderer, fcfg = T.resolve(cfg, scene)
    data = T.rays_from_views(train_split.camera, train_split.poses, train_split.color, renderer)
    opt = T.make_optimizer(cfg.optim, steps, fcfg)
    return cfg, renderer, fcfg, data, opt


def _step_time(step, state, data, n=7):
    state, m = step(state, data)  # compile
    jax.block_until_ready(m)
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        state, m = step(state, data)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), state


def profile(names, splits, log, rounds=5):
    """Per setting: its jitted step and parts, timed round-robin across the settings (so a
    change of load hits them all alike); each figure is the minimum over ``rounds``."""
    cases = {}
    for name in names:
        cfg, renderer, fcfg, data, opt = _setup(SETTINGS[name], splits, 100)
        step = T.make_step(renderer, opt, cfg.train.batch_rays)
        state = T.init_state(0, fcfg, opt)
        state, m = step(state, data)  # compile; the step donates its input state
        jax.block_until_ready(m)
        n_pts = cfg.train.batch_rays * renderer.samples_per_ray
        x = jax.random.uniform(jax.random.PRNGKey(0), (n_pts, 3), minval=-1, maxval=1)
        p = jax.tree_util.tree_map(jnp.copy, state.params)  # the step donates its state
        parts = {
            "field_fwd_ms": (jax.jit(lambda p, x: F.apply(p, x)), p),
            "field_fwd_bwd_ms": (
                jax.jit(jax.grad(lambda p, x: sum(jnp.sum(o) for o in F.apply(p, x)))),
                p,
            ),
        }
        if "grid" in p:
            parts["encode_fwd_ms"] = (jax.jit(hashgrid_encode), p["grid"])
            parts["encode_grad_ms"] = (
                jax.jit(jax.grad(lambda g, x: jnp.sum(hashgrid_encode(g, x) ** 2))),
                p["grid"],
            )
        for fn, arg in parts.values():
            jax.block_until_ready(fn(arg, x))
        row = {"overrides": SETTINGS[name], "num_params": F.num_params(p), "points_per_step": n_pts}
        if "grid" in p:
            row["grid_resolutions"] = list(p["grid"].spec.resolutions)
            row["grid_dense_levels"] = int(sum(p["grid"].spec.dense))
        cases[name] = dict(row=row, step=step, state=[state], data=data, x=x, parts=parts)
    times = {n: {} for n in names}
    for _ in range(rounds):
        for name, c in cases.items():
            t0 = time.perf_counter()
            st, m = c["step"](c["state"][0], c["data"])
            jax.block_until_ready(m)
            c["state"][0] = st
            times[name].setdefault("step_ms", []).append(time.perf_counter() - t0)
            for key, (fn, arg) in c["parts"].items():
                t0 = time.perf_counter()
                jax.block_until_ready(fn(arg, c["x"]))
                times[name].setdefault(key, []).append(time.perf_counter() - t0)
    rows = {}
    for name, c in cases.items():
        row = c["row"]
        row.update({k: 1e3 * min(v) for k, v in times[name].items()})
        rows[name] = row
        log(f"{name:42s} " + " ".join(f"{k} {v:.1f}" for k, v in row.items() if k.endswith("_ms")))
    base = rows[names[0]]["step_ms"]
    for r in rows.values():
        r["step_time_vs_baseline"] = r["step_ms"] / base
    return rows


def train_curve(name, budget, eval_every, splits, log):
    scene, train_split, test_split = splits
    cfg, renderer, fcfg, data, probe_opt = _setup(SETTINGS[name], splits, 100)
    probe = T.make_step(renderer, probe_opt, cfg.train.batch_rays)
    step_s, _ = _step_time(probe, T.init_state(0, fcfg, probe_opt), data, n=5)
    steps = max(int(budget / step_s), 20)
    opt = T.make_optimizer(cfg.optim, steps, fcfg)
    step = T.make_step(renderer, opt, cfg.train.batch_rays)
    # Compile on a throwaway state so that compilation is not counted as training time.
    jax.block_until_ready(step(T.init_state(cfg.train.seed, fcfg, opt), data)[1])
    state = T.init_state(cfg.train.seed, fcfg, opt)
    k = cfg.eval.periodic_views
    truth = {key: getattr(test_split, key) for key in ("color", "depth", "opacity")}
    part = {key: (v[:k] if v is not None else None) for key, v in truth.items()}

    def eval_fn(params):
        ev = T.evaluate(
            params, renderer, test_split.camera, test_split.poses[:k], part, cfg.eval.chunk
        )
        return {"test_psnr": ev["test_psnr"]}

    res = T.fit(
        state,
        step,
        data,
        steps,
        eval_every=eval_every,
        eval_fn=eval_fn,
        progress=False,
        max_seconds=budget,  # the load can change after the probe: the budget is the budget
    )
    final = T.evaluate(
        res.state.params, renderer, test_split.camera, test_split.poses, truth, cfg.eval.chunk
    )
    evals = [
        *res.evals,
        {"train_seconds": res.train_seconds, "test_psnr": final["test_psnr"], "step": steps},
    ]
    ttp = time_to_psnr(evals, THRESHOLDS)
    out = {
        "overrides": SETTINGS[name],
        "steps": steps,
        "steps_per_s": steps / res.train_seconds,
        "train_seconds": res.train_seconds,
        "num_params": F.num_params(res.state.params),
        "final_psnr": final["test_psnr"],
        "time_to_psnr": ttp,
        "steps_to_psnr": {
            f"{th:g}": next((e["step"] for e in evals if e["test_psnr"] >= th), None)
            for th in THRESHOLDS
        },
        "curve": [(e["train_seconds"], e["test_psnr"], e["step"]) for e in evals],
    }
    log(
        f"{name:42s} {steps:5d} steps {out['steps_per_s']:6.2f} it/s "
        f"PSNR {final['test_psnr']:.2f}  time to PSNR {ttp}"
    )
    return out


def write_outputs(result, out_dir: Path):
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "hashgrid.json").write_text(json.dumps(result, indent=1))
    lines = [
        "# Grid-encoded field vs the PE MLP (baseline), default scene",
        "",
        f"Machine: {result['machine']}; load average before {result['load_before']}, "
        f"after {result['load_after']} (1, 5, 15 min).",
        "",
    ]
    if result.get("profile"):
        lines += [
            "## Where a training step's time goes (ms, min over round-robin rounds, warm, jitted)",
            "",
            "| setting | params | step | vs baseline | field fwd | field fwd+bwd "
            "| encode fwd | encode grad |",
            "|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for name, r in result["profile"].items():
            lines.append(
                f"| {name} | {r['num_params']} | {r['step_ms']:.0f} "
                f"| {r['step_time_vs_baseline']:.2f} | {r['field_fwd_ms']:.0f} "
                f"| {r['field_fwd_bwd_ms']:.0f} | {r.get('encode_fwd_ms', float('nan')):.0f} "
                f"| {r.get('encode_grad_ms', float('nan')):.0f} |"
            )
        lines.append("")
    if result.get("train"):

        def fmt(t):
            return "-" if t is None else f"{t:.1f}"

        lines += [
            f"## Training for {result['budget_s']:g} s (time to PSNR in training seconds)",
            "",
            "| setting | steps/s | steps | final PSNR | to 25 dB | to 30 dB | to 35 dB "
            "| steps to 25 / 30 dB |",
            "|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for name, r in result["train"].items():
            tt = r["time_to_psnr"]
            lines.append(
                f"| {name} | {r['steps_per_s']:.2f} | {r['steps']} | {r['final_psnr']:.2f} "
                f"| {fmt(tt['25'])} | {fmt(tt['30'])} | {fmt(tt['35'])} "
                f"| {r['steps_to_psnr']['25'] or '-'} / {r['steps_to_psnr']['30'] or '-'} |"
            )
        lines.append("")
    (out_dir / "hashgrid.md").write_text("\n".join(lines))
    if result.get("train"):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4.5))
        for name, r in result["train"].items():
            t, p, _ = zip(*r["curve"], strict=True)
            ax.plot(t, p, marker=".", label=name, lw=2.5 if "baseline" in name else 1.2)
        ax.set_xlabel("training seconds")
        ax.set_ylabel("test PSNR (dB)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out_dir / "hashgrid_psnr_vs_time.png", dpi=120)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="3 settings, 20 s budgets")
    ap.add_argument("--only", choices=("profile", "train"))
    ap.add_argument("--budget", type=float, default=None, help="training seconds per setting")
    ap.add_argument("--eval-every", type=int, default=100)
    ap.add_argument("--settings", nargs="*", help="names from SETTINGS (default: all)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks"))
    args = ap.parse_args()
    names = args.settings or (QUICK if args.quick else list(SETTINGS))
    names = [BASELINE, *[n for n in names if n != BASELINE]]  # the baseline first, always
    budget = args.budget or (20.0 if args.quick else 60.0)
    splits = load_data(C.load(ROOT / "configs/default.toml"), progress=False)
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"jax {jax.__version__} {jax.default_backend()}",
        "load_before": _loadavg(),
        "budget_s": budget,
        "eval_every": args.eval_every,
    }
    if args.only != "train":
        result["profile"] = profile(names, splits, print)
    if args.only != "profile":
        result["train"] = {n: train_curve(n, budget, args.eval_every, splits, print) for n in names}
    result["load_after"] = _loadavg()
    write_outputs(result, Path(args.out))
    print(f"wrote {args.out}/hashgrid.json and .md; load {result['load_after']}")


if __name__ == "__main__":
    main()
