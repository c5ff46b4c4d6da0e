"""Training trade: PSNR versus wall time per configuration, and step throughput vs the machine.

    python scripts/bench_training.py            # full run (see README for its duration)
    python scripts/bench_training.py --quick    # a few configs, short budgets (smoke run)

Writes benchmarks/training.json, benchmarks/training.md and benchmarks/training_psnr_vs_time.png.

Each configuration is the default config (configs/default.toml) with a few overrides; it trains
for a fixed *time budget* (the step count is set from a measured warm step rate so that the
learning-rate schedule completes inside the budget) and is evaluated on held-out test views
against the exact ground truth at regular intervals. Evaluation time is not counted.

Throughput: samples/s of the jitted training step against a *baseline*, jitted dense matrix
products of the same (narrow) layer shapes, forward + backward, and against the machine's
*ceiling*, the FLOP rate of one large matmul, both measured in the same run, plus a breakdown
of where a step's time goes. Device scaling: samples/s with 1, 2 and 4 forced host
devices (subprocesses with XLA_FLAGS=--xla_force_host_platform_device_count=N); on a 2-core CPU
the devices share the cores, so this measures correctness and overhead, not speed-up.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nerfvol import devices  # before jax: it fixes the number of host devices

devices.configure()
ENV = devices.ENV

import jax
import jax.numpy as jnp

from nerfvol import config as C
from nerfvol import field as field_lib
from nerfvol import train as T
from nerfvol.composite import composite
from nerfvol.encoding import encode, encoded_size
from nerfvol.experiment import load_data, psnr_at, step_memory, step_rate, time_to_psnr


def _preset(name: str) -> list[str]:
    """A preset config file's [field] section as overrides of the default config."""
    field = tomllib.loads((ROOT / "configs" / name).read_text())["field"]
    return [f"field.{k}={json.dumps(v)}" for k, v in field.items()]


GRID = _preset("hashgrid.toml")
PE = ["field.encoding=frequency", "field.width=64", "field.depth=4"]
SKIP = ["sampling.skip=grid", "sampling.skip_candidates=128"]  # 32 of 128 candidates
CONFIGS = {  # overrides of configs/default.toml; the first row is the baseline
    "PE, no skipping (first-round default)": [*PE, "sampling.skip=none"],
    "PE + skipping, 32 of 128": [*PE, *SKIP],
    "linear rule (jittered fenceposts)": [*PE, "sampling.rule=linear", "sampling.skip=none"],
    "view-direction branch": [*PE, "field.viewdirs=true", "sampling.skip=none"],
    "global near/far": [*PE, "sampling.bounds=global", "sampling.skip=none"],
    "hashgrid, no skipping": [*GRID, "sampling.skip=none"],
    "hashgrid + skipping, 32 of 128 (default)": [*GRID, *SKIP],
}
# The field and skipping on the other scenes: the PE baseline, the grid field without and with
# skipping (same budget, same machine, one run).
SCENES = ("fog", "shell", "blobs")
SCENE_CONFIGS = (
    "PE, no skipping (first-round default)",
    "hashgrid, no skipping",
    "hashgrid + skipping, 32 of 128 (default)",
)
QUICK = ["PE, no skipping (first-round default)", "hashgrid + skipping, 32 of 128 (default)"]
THRESHOLDS = (25.0, 30.0, 35.0)
EVAL_SECONDS = 2.5  # periodic evaluation every this many seconds of training
PSNR_AT = (30.0, 60.0, 120.0)


def _with(cfg, **train):
    return C.apply_overrides(cfg, [f"train.{k}={v}" for k, v in train.items()])


def scene_overrides(scene: str) -> list[str]:
    """Overrides that put the default config on ``synthetic_scenes/<scene>.toml``."""
    return [f"scene.file={json.dumps(str(ROOT / 'synthetic_scenes' / (scene + '.toml')))}"]


def train_curve(name, overrides, budget, splits, log):
    """Train one configuration for ``budget`` seconds (through ``train.setup``, the path
    the main job runs) and evaluate it on a time schedule."""
    scene, train_split, test_split = splits
    cfg = C.load(ROOT / "configs/default.toml", overrides)
    # Measure the warm step rate once, then fit the schedule into the budget.
    probe = T.setup(_with(cfg, steps=100), scene, train_split)
    rate, _ = step_rate(probe.step, probe.state, probe.data)
    steps = max(int(rate * budget), 20)
    su = T.setup(_with(cfg, steps=steps), scene, train_split, test_split)
    k = cfg.eval.periodic_views
    evals = T.EvalSchedule(
        lambda s: {"test_psnr": su.evaluate(s.params, views=k, grid=s.grid)["test_psnr"]},
        every_seconds=EVAL_SECONDS,
    )
    res = T.fit(su.state, su.step, su.data, steps, callbacks=[evals], progress=False)
    final = su.evaluate(res.state.params, grid=res.state.grid)
    curve_evals = [
        *evals.evals,
        {"train_seconds": res.train_seconds, "test_psnr": final["test_psnr"]},
    ]
    curve = [(e["train_seconds"], e["test_psnr"]) for e in curve_evals]
    ttp = time_to_psnr(curve_evals, THRESHOLDS)
    r = su.renderer
    out = {
        "overrides": overrides,
        "steps": steps,
        "steps_per_s": rate,
        "samples_per_s": rate * cfg.train.batch_rays * r.samples_per_ray,
        "samples_per_ray": r.samples_per_ray,
        "num_params": field_lib.num_params(res.state.params),
        "memory": step_memory(su),
        "train_seconds": res.train_seconds,
        "final_psnr": final["test_psnr"],
        "final_ssim": final["test_ssim"],
        "depth_rmse": final["depth_rmse"],
        "time_to_psnr": ttp,
        "psnr_at_s": {f"{t:g}": psnr_at(curve, t) for t in PSNR_AT if t <= budget},
        "curve": curve,
    }
    log(f"{name:24s} {steps:5d} steps {rate:6.2f} it/s  PSNR {final['test_psnr']:.2f}  ttp {ttp}")
    return out


def _mlp_flops_per_sample(cfg) -> float:
    """Forward+backward FLOPs of the field's dense layers per sample (2 per MAC, x3 for bwd)."""
    f = cfg.field
    dims = [encoded_size(3, f.num_freqs)] + [f.width] * f.depth
    macs = sum(a * b for a, b in zip(dims[:-1], dims[1:], strict=True)) + f.width * 4
    return 3 * 2 * macs


def _timed(fn, *args, n=10):
    fn = jax.jit(fn)
    jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    for _ in range(n):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / n


def matmul_ceiling(size=2048, dtype=jnp.float32) -> float:
    """The machine's large-matmul FLOP rate (GFLOP/s): one jitted ``size^3`` product."""
    key = jax.random.PRNGKey(0)
    a = jax.random.normal(key, (size, size), dtype)
    b = jax.random.normal(jax.random.fold_in(key, 1), (size, size), dtype)
    return 2 * size**3 / _timed(lambda a, b: a @ b, a, b, n=5) / 1e9


def throughput(splits, log):
    """Training-step samples/s (PE field, one device) against a same-shape *baseline* (the
    field's dense layers alone, jitted, forward + backward) and the machine's *ceiling* (its
    large-matmul FLOP rate, XLA's threaded matmul on all cores)."""
    scene, train_split, _ = splits
    cfg = C.load(ROOT / "configs/default.toml", CONFIGS["PE, no skipping (first-round default)"])
    # One device, so that the step and its parts below are timed alike (the device table
    # measures what several host devices add).
    su = T.setup(_with(cfg, steps=1000), scene, train_split, mesh=T.data_mesh(jax.devices()[:1]))
    params = jax.tree_util.tree_map(jnp.copy, su.state.params)  # the step donates its state
    rate, _ = step_rate(su.step, su.state, su.data, 20)
    m = cfg.train.batch_rays * su.renderer.samples_per_ray
    step_sps = rate * m
    flops = _mlp_flops_per_sample(cfg)

    f = cfg.field
    key = jax.random.PRNGKey(0)
    din = encoded_size(3, f.num_freqs)
    ws = [
        jax.random.normal(key, (a, b)) * 0.1
        for a, b in zip([din] + [f.width] * (f.depth - 1), [f.width] * f.depth, strict=True)
    ]
    ws.append(jax.random.normal(key, (f.width, 4)) * 0.1)
    x = jax.random.normal(key, (m, din))

    def dense_only(ws, x):  # the same matmuls, nothing else (relu is ~free)
        h = x
        for w in ws[:-1]:
            h = jax.nn.relu(h @ w)
        return jnp.sum(h @ ws[-1])

    t_dense = _timed(jax.grad(dense_only), ws, x)
    dense_sps = m / t_dense
    ceiling = matmul_ceiling()
    # Breakdown: positional encoding, MLP (incl. encoding), composite, the full step.
    pts = jax.random.uniform(key, (m, 3), minval=-1, maxval=1)
    t_enc = _timed(jax.grad(lambda p: jnp.sum(encode(p, f.num_freqs))), pts)
    t_field = _timed(
        jax.grad(lambda p, x: sum(jnp.sum(o) for o in field_lib.apply(p, x))),
        params,
        pts.reshape(cfg.train.batch_rays, -1, 3),
    )
    n = su.renderer.samples_per_ray
    t_ = jnp.broadcast_to(jnp.linspace(0.0, 3.0, n + 1), (cfg.train.batch_rays, n + 1))
    sig = jnp.ones((cfg.train.batch_rays, n))
    col = jnp.full((cfg.train.batch_rays, n, 3), 0.5)
    t_comp = _timed(
        jax.grad(lambda s, c: jnp.sum(composite(t_, s, c, validate=False).color), argnums=(0, 1)),
        sig,
        col,
    )
    t_step = 1.0 / rate
    step_gflops = step_sps * flops / 1e9
    out = {
        "samples_per_s_step": step_sps,
        "mlp_flops_per_sample_fwdbwd": flops,
        "step_gflops": step_gflops,
        "baseline_same_shape_dense_gflops": dense_sps * flops / 1e9,
        "fraction_of_same_shape_baseline": step_sps / dense_sps,
        "ceiling_large_matmul_gflops": ceiling,
        "fraction_of_matmul_ceiling": step_gflops / ceiling,
        "breakdown_seconds": {
            "step": t_step,
            "dense_matmuls_only": t_dense,
            "encoding_fwdbwd": t_enc,
            "field_fwdbwd": t_field,
            "composite_fwdbwd": t_comp,
            "rest (sampling, gather, optimiser, dispatch)": max(t_step - t_field - t_comp, 0.0),
        },
    }
    log(
        f"throughput: step {step_gflops:.1f} GFLOP/s, same-shape dense baseline "
        f"{out['baseline_same_shape_dense_gflops']:.1f}, large-matmul ceiling {ceiling:.1f}"
    )
    return out


def device_scaling(counts=(1, 2, 4, 8)):
    """Steps/s of the default config in fresh processes: pinned to one core, each forced host
    device count, and as shipped (``nerfvol.devices`` auto)."""
    runs = {"pinned to one core (taskset -c 0)": (["taskset", "-c", "0"], {ENV: "1"})}
    for n in counts:
        runs[f"{n} device(s)"] = ([], {"XLA_FLAGS": f"--xla_force_host_platform_device_count={n}"})
    runs["as shipped (auto)"] = ([], {ENV: "auto"})
    res = {}
    for name, (prefix, extra) in runs.items():
        env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", ENV)}
        env.update(extra, JAX_PLATFORMS="cpu")
        p = subprocess.run(
            [*prefix, sys.executable, __file__, "--_devices"],
            capture_output=True,
            text=True,
            env=env,
            timeout=900,
        )
        line = [ln for ln in p.stdout.splitlines() if ln.startswith("DEVICES")]
        if p.returncode or not line:
            raise RuntimeError(f"device-scaling subprocess ({name}) failed:\n{p.stderr[-2000:]}")
        res[name] = json.loads(line[0][len("DEVICES") :])
    pinned = res["pinned to one core (taskset -c 0)"]["steps_per_s"]
    for r in res.values():
        r["speedup_vs_pinned"] = r["steps_per_s"] / pinned
    return res


def _devices_child():
    cfg = C.load(ROOT / "configs/default.toml")
    scene, train_split, _ = load_data(cfg, progress=False)
    su = T.setup(_with(cfg, steps=1000), scene, train_split)
    rates, state = [], su.state
    for _ in range(3):  # best of 3 (the step donates its state: carry it on)
        rate, state = step_rate(su.step, state, su.data, 30)
        rates.append(rate)
    rate = max(rates)
    sps = rate * cfg.train.batch_rays * su.renderer.samples_per_ray
    rec = {
        "devices": len(jax.devices()),
        "mesh_devices": int(su.mesh.devices.size),
        "steps_per_s": rate,
        "samples_per_s": sps,
        "host": devices.describe(),
    }
    print("DEVICES" + json.dumps(rec))


def write_outputs(result, out_dir: Path):
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "training.json").write_text(json.dumps(result, indent=2))
    lines = [
        "# Training trade (default scene)",
        "",
        f"`python scripts/bench_training.py{' --quick' if result['quick'] else ''} --budget {result['budget_s']:g}` on {result['machine']}; "
        f"{result['budget_s']:.0f} s training budget per configuration, evaluation on held-out test views "
        f"against the exact ground truth (evaluation time excluded). Whole run: {result['wall_seconds'] / 60:.1f} min.",
        "",
        "| configuration | samples/ray | steps/s | Msamples/s | time to 25 dB | to 30 dB | to 35 dB | final PSNR | SSIM | depth RMSE |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def fmt(t):
        return "—" if t is None else f"{t:.0f} s"

    for name, r in result["configs"].items():
        tt = r["time_to_psnr"]
        lines.append(
            f"| {name} | {r['samples_per_ray']} | {r['steps_per_s']:.1f} | {r['samples_per_s'] / 1e6:.2f} | {fmt(tt['25'])} | "
            f"{fmt(tt['30'])} | {fmt(tt['35'])} | {r['final_psnr']:.2f} | {r['final_ssim']:.4f} | {r['depth_rmse']:.4f} |"
        )
    tp = result.get("throughput")
    if tp:
        b = tp["breakdown_seconds"]
        lines += [
            "",
            "## Throughput against the machine",
            "",
            f"Training step: {tp['samples_per_s_step'] / 1e6:.2f} Msamples/s ({tp['step_gflops']:.1f} GFLOP/s of MLP work). "
            f"Baseline, the same narrow dense layers alone (jitted matmuls, forward + backward): "
            f"{tp['baseline_same_shape_dense_gflops']:.1f} GFLOP/s, so the step is "
            f"{tp['fraction_of_same_shape_baseline']:.2f} of its own matmuls. Ceiling, the machine's "
            f"large-matmul rate (one 2048^3 product): {tp['ceiling_large_matmul_gflops']:.1f} GFLOP/s: "
            f"**the step reaches {tp['fraction_of_matmul_ceiling']:.2f} of the machine.**",
            "",
            "| part of one step (fwd+bwd, same shapes) | ms |",
            "|---|---|",
        ]
        lines += [f"| {k} | {v * 1e3:.1f} |" for k, v in b.items()]
    ds = result.get("devices")
    if ds:
        lines += [
            "",
            "## Devices and cores",
            "",
            "Default config, one fresh process per row (best of 3 x 30 warm steps). XLA's CPU "
            "backend runs each fused loop on one thread, so one device keeps about one core "
            "busy; several host devices split the data-parallel step across the cores.",
            "",
            "| how it ran | devices | steps/s | Msamples/s | x pinned |",
            "|---|---|---|---|---|",
        ]
        lines += [
            f"| {k} | {v['mesh_devices']} | {v['steps_per_s']:.2f} | "
            f"{v['samples_per_s'] / 1e6:.2f} | {v['speedup_vs_pinned']:.2f} |"
            for k, v in ds.items()
        ]
    (out_dir / "training.md").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name, r in result["configs"].items():
        t, p = zip(*r["curve"], strict=True)
        ax.plot(t, p, marker=".", label=name)
    for th in THRESHOLDS:
        ax.axhline(th, color="grey", lw=0.5, ls=":")
    ax.set_xlabel("training wall time [s] (2-core CPU)")
    ax.set_ylabel("test PSNR [dB] vs exact ground truth")
    ax.set_title("Default scene: PSNR versus training time")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / "training_psnr_vs_time.png", dpi=110)


def main():
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--budget", type=float, default=None, help="training seconds per configuration")
    ap.add_argument("--out", default=str(ROOT / "benchmarks"))
    ap.add_argument("--only", nargs="*", help="configuration names to run")
    ap.add_argument("--_devices", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._devices:
        return _devices_child()
    wall0 = time.perf_counter()
    budget = args.budget or (20.0 if args.quick else 120.0)
    splits = load_data(C.load(ROOT / "configs/default.toml"))
    names = args.only or (QUICK if args.quick else list(CONFIGS))
    result = {
        "machine": f"{platform.machine()} CPU, {os.cpu_count()} cores, jax {jax.__version__}, {jax.devices()[0].platform}",
        "cores": os.cpu_count(),
        "host_devices": devices.describe(),
        "quick": args.quick,
        "budget_s": budget,
        "configs": {n: train_curve(n, CONFIGS[n], budget, splits, print) for n in names},
        "scenes": {},
        "throughput": throughput(splits, print),
        "devices": device_scaling(),
    }
    for scene in () if args.quick or args.only else SCENES:
        extra = scene_overrides(scene)
        splits = load_data(C.load(ROOT / "configs/default.toml", extra))
        result["scenes"][scene] = {
            n: train_curve(f"{scene}: {n}", [*extra, *CONFIGS[n]], budget, splits, print)
            for n in SCENE_CONFIGS
        }
    result["wall_seconds"] = time.perf_counter() - wall0
    write_outputs(result, Path(args.out))
    print(f"wrote {args.out}/training.{{json,md}} in {result['wall_seconds']:.0f} s")


if __name__ == "__main__":
    main()
