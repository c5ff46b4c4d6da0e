"""Where a training step's time goes: the grid-encoded field against the PE MLP (the baseline).

    python scripts/bench_hashgrid.py            # every setting below (about 3 min)
    python scripts/bench_hashgrid.py --quick    # the baseline, the preset and one more

Writes benchmarks/hashgrid.json and benchmarks/hashgrid.md. For each field setting: the warm
jitted training step (built by ``train.setup``, the main job's path; empty-space skipping off so
that every setting marches the same 32 samples per ray) and its parts on the same points: the
field's forward, forward+backward, and for grid fields the encoding's forward and its gradient
(the gather and the scatter-add into the table). Times are minima over rounds that visit every
setting in turn (a change of load hits them all alike); each step is a ratio against the PE
baseline's step in the same run. PSNR versus time of the grid field is measured with the other
training configurations by ``scripts/bench_training.py``.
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

from nerfvol import devices  # before jax starts

devices.configure()

import jax
import jax.numpy as jnp

from nerfvol import config as C
from nerfvol import field as F
from nerfvol import train as T
from nerfvol.encoding import hashgrid_encode
from nerfvol.experiment import load_data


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
    BASELINE: ["field.encoding=frequency", "field.width=64", "field.depth=4"],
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


def _loadavg():
    return list(os.getloadavg())


def _setup(overrides, splits, steps):
    scene, train_split, _ = splits
    cfg = C.load(
        ROOT / "configs/default.toml", [*overrides, "sampling.skip=none", f"train.steps={steps}"]
    )
    # One device, so that the step and its parts are timed alike.
    return T.setup(cfg, scene, train_split, mesh=T.data_mesh(jax.devices()[:1]))


def profile(names, splits, log, rounds=5):
    """Per setting: its jitted step and parts, timed round-robin across the settings (so a
    change of load hits them all alike); each figure is the minimum over ``rounds``."""
    cases = {}
    for name in names:
        su = _setup(SETTINGS[name], splits, 100)
        step, data = su.step, su.data
        state, m = step(su.state, data)  # compile; the step donates its input state
        jax.block_until_ready(m)
        n_pts = su.cfg.train.batch_rays * su.renderer.samples_per_ray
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
    (out_dir / "hashgrid.md").write_text("\n".join(lines))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="3 settings")
    ap.add_argument("--settings", nargs="*", help="names from SETTINGS (default: all)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks"))
    args = ap.parse_args()
    names = args.settings or (QUICK if args.quick else list(SETTINGS))
    names = [BASELINE, *[n for n in names if n != BASELINE]]  # the baseline first, always
    splits = load_data(C.load(ROOT / "configs/default.toml"), progress=False)
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"jax {jax.__version__} {jax.default_backend()}",
        "load_before": _loadavg(),
    }
    result["profile"] = profile(names, splits, print)
    result["load_after"] = _loadavg()
    write_outputs(result, Path(args.out))
    print(f"wrote {args.out}/hashgrid.json and .md; load {result['load_after']}")


if __name__ == "__main__":
    main()
