"""Training trade: PSNR versus wall time per configuration, and step throughput vs the machine.

    python scripts/bench_training.py            # full run (see README for its duration)
    python scripts/bench_training.py --quick    # one config, 0.5 s budget, tiny views

Writes benchmarks/training.json, benchmarks/training.md (scripts/report.py) and
benchmarks/training_psnr_vs_time.png.

Each configuration is the default config (configs/default.toml) with a few overrides, trained
by ``harness.train_curve`` for a fixed *time budget* (the step count is set from a probe's warm
step rate so that the learning-rate schedule completes inside the budget) and evaluated on
held-out test views against the exact ground truth at regular intervals. Times count from the
first step (compilation included, reported beside them); evaluation time is not counted.

Throughput: samples/s of the jitted training step against a *baseline*, jitted dense matrix
products of the same (narrow) layer shapes, forward + backward, and against the machine's
*ceiling*, the FLOP rate of one large matmul, all timed together by ``harness.time_variants``
(interleaved rounds, minimum), plus a breakdown of where a step's time goes. Device scaling: samples/s with 1, 2 and 4 forced host
devices (subprocesses with XLA_FLAGS=--xla_force_host_platform_device_count=N); on a 2-core CPU
the devices share the cores, so this measures correctness and overhead, not speed-up.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import harness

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
from nerfvol.experiment import load_data, step_memory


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
QUICK = ["PE, no skipping (first-round default)"]  # the cheapest step to compile
THROUGHPUT_CONFIG = "PE, no skipping (first-round default)"  # the MLP-bound step
THRESHOLDS = (25.0, 30.0, 35.0)
EVAL_SECONDS = 2.5  # periodic evaluation every this many seconds of training
PSNR_AT = (30.0, 60.0, 120.0)


def _with(cfg, **train):
    return C.apply_overrides(cfg, [f"train.{k}={v}" for k, v in train.items()])


def scene_overrides(scene: str) -> list[str]:
    """Overrides that put the default config on ``synthetic_scenes/<scene>.toml``."""
    return [f"scene.file={json.dumps(str(ROOT / 'synthetic_scenes' / (scene + '.toml')))}"]


def train_curve(name, overrides, budget, splits, log, quick=False):
    """One configuration's curve (harness.train_curve, ``budget`` seconds) with its overrides
    and the memory of its step."""
    extra = harness.quick_data_overrides() if quick else []
    cfg = C.load(ROOT / "configs/default.toml", [*overrides, *extra])
    curve = harness.train_curve(
        cfg, splits, seconds=budget, eval_every_s=EVAL_SECONDS, thresholds=THRESHOLDS,
        psnr_at=PSNR_AT, probe_steps=3 if quick else 15,
    )  # fmt: skip
    # The memory analysis compiles the step again: left out of a quick run.
    out = {
        "overrides": overrides,
        **curve.record,
        "memory": {} if quick else step_memory(curve.setup),
    }
    log(
        f"{name:24s} {out['steps_done']:5d} steps {out['steps_per_s'] or float('nan'):6.2f} it/s  PSNR "
        f"{out['final_psnr']:.2f}  ttp {out['time_to_psnr']}  compile {out['compile_seconds'] or float('nan'):.1f} s"
    )
    return out


def _mlp_flops_per_sample(cfg) -> float:
    """Forward+backward FLOPs of the field's dense layers per sample (2 per MAC, x3 for bwd)."""
    f = cfg.field
    dims = [encoded_size(3, f.num_freqs)] + [f.width] * f.depth
    macs = sum(a * b for a, b in zip(dims[:-1], dims[1:], strict=True)) + f.width * 4
    return 3 * 2 * macs


def _parts(cfg, su, params, m):
    """Zero-argument calls of the step's parts on the step's shapes (fwd + bwd each): the
    field's dense layers alone (the baseline), the encoding, the field, the compositing."""
    f, key, b = cfg.field, jax.random.PRNGKey(0), cfg.train.batch_rays
    din = encoded_size(3, f.num_freqs)
    ins = [din] + [f.width] * (f.depth - 1)
    ws = [
        jax.random.normal(key, (a, c)) * 0.1 for a, c in zip(ins, [f.width] * f.depth, strict=True)
    ]
    ws.append(jax.random.normal(key, (f.width, 4)) * 0.1)
    x = jax.random.normal(key, (m, din))

    def dense_only(ws, x):  # the same matmuls, nothing else (relu is ~free)
        h = x
        for w in ws[:-1]:
            h = jax.nn.relu(h @ w)
        return jnp.sum(h @ ws[-1])

    pts = jax.random.uniform(key, (m, 3), minval=-1, maxval=1)
    n = su.renderer.samples_per_ray
    t_ = jnp.broadcast_to(jnp.linspace(0.0, 3.0, n + 1), (b, n + 1))
    sig, col = jnp.ones((b, n)), jnp.full((b, n, 3), 0.5)

    def field_loss(p, x):
        return sum(jnp.sum(o) for o in field_lib.apply(p, x))

    def comp_loss(s, c):
        return jnp.sum(composite(t_, s, c, validate=False).color)

    jit = jax.jit
    return {
        "dense_matmuls_only": functools.partial(jit(jax.grad(dense_only)), ws, x),
        "encoding_fwdbwd": functools.partial(
            jit(jax.grad(lambda p: jnp.sum(encode(p, f.num_freqs)))), pts
        ),
        "field_fwdbwd": functools.partial(jit(jax.grad(field_loss)), params, pts.reshape(b, -1, 3)),
        "composite_fwdbwd": functools.partial(jit(jax.grad(comp_loss, argnums=(0, 1))), sig, col),
    }


def throughput(splits, log, rounds=10, quick=False):
    """Training-step samples/s (PE field, one device) against a same-shape *baseline* (the
    field's dense layers alone, jitted, forward + backward) and the machine's *ceiling* (its
    large-matmul FLOP rate, XLA's threaded matmul on all cores), all timed together."""
    scene, train_split, _ = splits
    extra = harness.quick_data_overrides() if quick else []
    cfg = C.load(ROOT / "configs/default.toml", [*CONFIGS[THROUGHPUT_CONFIG], *extra])
    # One device, so that the step and its parts are timed alike (the device table measures
    # what several host devices add).
    su = T.setup(_with(cfg, steps=1000), scene, train_split, mesh=T.data_mesh(jax.devices()[:1]))
    params = jax.tree_util.tree_map(jnp.copy, su.state.params)  # the step donates its state
    m = cfg.train.batch_rays * su.renderer.samples_per_ray
    mm_flops, mm = harness.matmul_ceiling(256 if quick else 2048)
    calls = {"step": harness.stepper(su.step, su.state, su.data), **_parts(cfg, su, params, m)}
    t = harness.time_variants({**calls, "matmul": mm}, rounds)
    flops = _mlp_flops_per_sample(cfg)
    step_sps, dense_sps, ceiling = (
        m / t["step"],
        m / t["dense_matmuls_only"],
        mm_flops / t["matmul"] / 1e9,
    )
    step_gflops = step_sps * flops / 1e9
    rest = t["step"] - t["field_fwdbwd"] - t["composite_fwdbwd"]
    out = {
        "samples_per_s_step": step_sps,
        "mlp_flops_per_sample_fwdbwd": flops,
        "step_gflops": step_gflops,
        "baseline_same_shape_dense_gflops": dense_sps * flops / 1e9,
        "fraction_of_same_shape_baseline": step_sps / dense_sps,
        "ceiling_large_matmul_gflops": ceiling,
        "fraction_of_matmul_ceiling": step_gflops / ceiling,
        "breakdown_seconds": {
            **{k: t[k] for k in calls},
            "rest (sampling, gather, optimiser, dispatch)": max(rest, 0.0),
        },
    }
    log(f"throughput: step {step_gflops:.1f} GFLOP/s, dense baseline "
        f"{out['baseline_same_shape_dense_gflops']:.1f}, matmul ceiling {ceiling:.1f}")  # fmt: skip
    return out


def device_scaling(counts=(1, 2, 4, 8), quick=False):
    """Steps/s of the default config in fresh processes: pinned to one core, each forced host
    device count, and as shipped (``nerfvol.devices`` auto). Quick: the pinned run alone, of
    the PE config on tiny views."""
    runs = {"pinned to one core (taskset -c 0)": (["taskset", "-c", "0"], {ENV: "1"})}
    for n in () if quick else counts:
        runs[f"{n} device(s)"] = ([], {"XLA_FLAGS": f"--xla_force_host_platform_device_count={n}"})
    if not quick:
        runs["as shipped (auto)"] = ([], {ENV: "auto"})
    res = {}
    for name, (prefix, extra) in runs.items():
        env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", ENV)}
        env.update(extra, JAX_PLATFORMS="cpu")
        cmd = [*prefix, sys.executable, __file__, "--_devices", *(["--quick"] if quick else [])]
        p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
        line = [ln for ln in p.stdout.splitlines() if ln.startswith("DEVICES")]
        if p.returncode or not line:
            raise RuntimeError(f"device-scaling subprocess ({name}) failed:\n{p.stderr[-2000:]}")
        res[name] = json.loads(line[0][len("DEVICES") :])
    pinned = res["pinned to one core (taskset -c 0)"]["steps_per_s"]
    for r in res.values():
        r["speedup_vs_pinned"] = r["steps_per_s"] / pinned if r["steps_per_s"] and pinned else None
    return res


def _devices_child(quick: bool):
    """One row of the device table: warm steps/s of the default config in this process
    (harness.time_variants: the minimum over 30 single steps, 3 in a quick run)."""
    extra = [*harness.quick_data_overrides(), *CONFIGS[THROUGHPUT_CONFIG]] if quick else []
    cfg = C.load(ROOT / "configs/default.toml", extra)
    scene, train_split, _ = load_data(cfg, progress=False)
    su = T.setup(_with(cfg, steps=1000), scene, train_split)
    t = harness.time_variants(
        {"step": harness.stepper(su.step, su.state, su.data)}, 3 if quick else 30
    )
    rate = 1.0 / t["step"]
    rec = {
        "devices": len(jax.devices()),
        "mesh_devices": int(su.mesh.devices.size),
        "steps_per_s": rate,
        "samples_per_s": rate * cfg.train.batch_rays * su.renderer.samples_per_ray,
        "host": devices.describe(),
    }
    print("DEVICES" + json.dumps(rec))


def plot(result, out_dir: Path):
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
    ax.set_xlabel("training wall time [s] from the first step (2-core CPU)")
    ax.set_ylabel("test PSNR [dB] vs exact ground truth")
    ax.set_title("Default scene: PSNR versus training time")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / "training_psnr_vs_time.png", dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = harness.parser(__doc__)
    ap.add_argument(
        "--budget", type=float, default=120.0, help="training seconds per configuration"
    )
    ap.add_argument("--only", nargs="*", help="configuration names to run")
    ap.add_argument("--_devices", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._devices:
        return _devices_child(args.quick)
    run = harness.begin("training", args)
    q = args.quick
    rounds, args.budget = (1, 0.5) if q else (10, args.budget)
    extra = harness.quick_data_overrides() if q else []
    splits = load_data(C.load(ROOT / "configs/default.toml", extra), progress=False)
    names = args.only or (QUICK if q else list(CONFIGS))
    result = {
        "budget_s": args.budget,
        "configs": {n: train_curve(n, CONFIGS[n], args.budget, splits, print, q) for n in names},
        "scenes": {},
        "throughput": throughput(splits, print, rounds, q),
        "devices": device_scaling(quick=q),
    }
    for scene in () if q or args.only else SCENES:
        ov = scene_overrides(scene)
        splits = load_data(C.load(ROOT / "configs/default.toml", ov))
        result["scenes"][scene] = {
            n: train_curve(f"{scene}: {n}", [*ov, *CONFIGS[n]], args.budget, splits, print)
            for n in SCENE_CONFIGS
        }
    note = "throughput (devices: single steps, 30 per process); curves: train.fit's seconds"
    harness.write(run, result, timing=harness.timing_note(rounds, note))
    plot(result, run.out)


if __name__ == "__main__":
    main()
