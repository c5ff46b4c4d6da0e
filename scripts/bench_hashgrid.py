"""Where a training step's time goes: the grid-encoded field against the PE MLP (the baseline),
and the fused hash-grid kernel against XLA's encoding.

    python scripts/bench_hashgrid.py            # every setting below (about 5 min)
    python scripts/bench_hashgrid.py --quick    # the baseline and the preset, tiny (seconds)

Writes benchmarks/hashgrid.json and benchmarks/hashgrid.md (scripts/report.py). For each field setting: the warm
jitted training step (built by ``train.setup``, the main job's path; empty-space skipping off so
that every setting marches the same 32 samples per ray) and its parts on the same points: the
field's forward, forward+backward, and for grid fields the encoding's forward and its gradient
(the gather and the scatter-add into the table). Times are ``harness.time_variants``'s minima
over rounds that visit every setting in turn (a change of load hits them all alike); each step is a ratio against the PE
baseline's step in the same run; the grid settings in ``BOTH_KERNELS`` are stepped twice, as
shipped (the fused kernels where they are built), with both fused kernels off
(``step_pure_jax_ms``: what ``NERFVOL_NATIVE=0`` runs) and with optax's Adam instead of
``nerfvol.optim``'s one-pass table update (``step_optax_adam_ms``: ``optim.update = "optax"``,
the encoding kernel on).

``encoding``: the encoding alone, 2^15 points (a step's), F = 2, levels geometric from 16 to 512
cells, L = 4, 8, 16 and T = 2^15, 2^19: forward and forward+backward (the table gradient, what
training needs) of the fused kernel (as shipped, reverse strategy ``auto``, and each strategy:
tasks owning levels, or partial tables per task) against XLA's (``native.disabled``), timed together. PSNR versus time of the grid field is measured with the other
training configurations by ``scripts/bench_training.py``.

``main_job`` (not with ``--quick``): the main job (``scripts/train.py``, the default config) as
shipped and with ``NERFVOL_NATIVE=0``, fresh processes one after the other, for ``train.seed``
0 (the main job itself) to ``--seeds`` - 1: test PSNR, training seconds and time to 25 / 30 /
35 dB of each, the ratio of their times to 35 dB, and the means over the seeds.
``--main-job-only`` reruns that section alone into an existing hashgrid.json.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import bench_presets
import harness

from nerfvol import devices  # before jax starts

devices.configure()

import jax
import jax.numpy as jnp

from nerfvol import config as C
from nerfvol import field as F
from nerfvol import native
from nerfvol import train as T
from nerfvol.encoding import _hashgrid_xla, grid_spec, hashgrid_encode, init_hashgrid
from nerfvol.experiment import load_data
from nerfvol.render import render_rays


def _grid(levels, max_res, features=2, log2=15, lr_scale=10.0, eps=1e-15, min_res=8):
    return [
        "field.encoding=hashgrid",
        f"field.grid_levels={levels}",
        f"field.grid_min_res={min_res}",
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
    "grid L16 F2 T2^19 16..512 lr x10": _grid(16, 512, log2=19, min_res=16),
}
PRESET = "grid L4 F2 T2^15 8..64 lr x10 (preset)"
QUICK = [BASELINE, PRESET]
BOTH_KERNELS = [PRESET, "grid L16 F2 T2^19 16..512 lr x10"]  # also stepped with kernels off
ENCODING_LEVELS, ENCODING_LOG2 = (4, 8, 16), (15, 19)


def _setup(overrides, splits, steps):
    scene, train_split, _ = splits
    cfg = C.load(
        ROOT / "configs/default.toml", [*overrides, "sampling.skip=none", f"train.steps={steps}"]
    )
    # One device, so that the step and its parts are timed alike.
    return T.setup(cfg, scene, train_split, mesh=T.data_mesh(jax.devices()[:1]))


def case(name, overrides, splits) -> tuple[dict, dict]:
    """One setting's record and its timed calls: the jitted step (carrying its donated
    state) and the field's and encoding's parts on the step's points."""
    su = _setup(overrides, splits, 100)
    n_pts = su.cfg.train.batch_rays * su.renderer.samples_per_ray
    x = jax.random.uniform(jax.random.PRNGKey(0), (n_pts, 3), minval=-1, maxval=1)
    p = jax.tree_util.tree_map(jnp.copy, su.state.params)  # the step donates its state
    fwd = jax.jit(lambda p, x: F.apply(p, x))
    fwd_bwd = jax.jit(jax.grad(lambda p, x: sum(jnp.sum(o) for o in F.apply(p, x))))
    calls = {
        "step_ms": harness.stepper(su.step, su.state, su.data),
        "field_fwd_ms": functools.partial(fwd, p, x),
        "field_fwd_bwd_ms": functools.partial(fwd_bwd, p, x),
    }
    row = {"overrides": SETTINGS[name], "num_params": F.num_params(p), "points_per_step": n_pts}
    if name in BOTH_KERNELS:  # the same setting traced with both fused kernels off
        with native.disabled():
            off = _setup(overrides, splits, 100)
        calls["step_pure_jax_ms"] = _disabled(harness.stepper(off.step, off.state, off.data))
        # and with optax's Adam (chain of clip and multi_transform) instead of nerfvol.optim's
        ref = _setup([*overrides, "optim.update=optax"], splits, 100)
        calls["step_optax_adam_ms"] = harness.stepper(ref.step, ref.state, ref.data)
    if "grid" in p:
        enc_grad = jax.jit(jax.grad(lambda g, x: jnp.sum(hashgrid_encode(g, x) ** 2)))
        calls["encode_fwd_ms"] = functools.partial(jax.jit(hashgrid_encode), p["grid"], x)
        calls["encode_grad_ms"] = functools.partial(enc_grad, p["grid"], x)
        row.update(_touched(_batch_table_grad(su, p)))
        # The decoder alone (the MLP after the encoding) on the step's encoded points.
        mlp = {k: v for k, v in p.items() if k != "grid"}
        h = jax.jit(hashgrid_encode)(p["grid"], x)
        # Both gradients, the parameters' and the encoded points' (training needs both).
        for key, decode in (
            ("decoder_fwd_bwd_ms", F.decode),
            ("decoder_two_products_ms", _two_products),
        ):
            loss = lambda m, h, f=decode: sum(jnp.sum(o) for o in f(m, h))  # noqa: E731
            calls[key] = functools.partial(jax.jit(jax.grad(loss, (0, 1))), mlp, h)
        macs = sum(w.size for w in jax.tree_util.tree_leaves(mlp) if w.ndim == 2)
        row["decoder_flops"] = 3 * 2 * macs * n_pts  # fwd, and bwd's two products
        row["grid_resolutions"] = list(p["grid"].spec.resolutions)
        row["grid_dense_levels"] = int(sum(p["grid"].spec.dense))
    return row, calls


def _two_products(params, h):
    """The decoder of a field without a view branch with its density and colour heads in two
    products ([width, 1] and [width, 3]), the form ``field.decode`` had before it joined them
    into one [width, 4] product: the same function, timed as ``decoder_two_products_ms``."""
    for layer in params["trunk"]:
        h = jax.nn.relu(h @ layer["w"] + layer["b"])
    sigma = h @ params["sigma"]["w"] + params["sigma"]["b"]
    rgb = h @ params["rgb"]["w"] + params["rgb"]["b"]
    return F.density_activation(sigma[..., 0], 0.0), F.color_activation(rgb)


def _batch_table_grad(su, params):
    """The table gradient of one training batch: ``batch_rays`` training rays drawn as the
    step draws them, rendered by the setting's renderer (its samples, not uniform points)."""
    key = jax.random.PRNGKey(1)
    idx = jax.random.randint(key, (su.cfg.train.batch_rays,), 0, su.data.num_rays)
    o, d = su.data.rays(idx)

    def colour(p):
        return jnp.sum(render_rays(su.field_fn, p, su.renderer, o, d, key).color)

    return jax.jit(jax.grad(colour))(params)["grid"].table


def _touched(d_table) -> dict:
    """Of the table, the fraction of rows a training batch touches (a non-zero gradient) and
    of 64-byte cache lines holding one: what a row-sparse optimiser could skip."""
    import numpy as np

    rows = np.any(np.asarray(d_table) != 0, axis=1)
    per_line = max(1, 64 // d_table[0].nbytes)
    lines = np.pad(rows, (0, -len(rows) % per_line)).reshape(-1, per_line).any(axis=1)
    return {"table_rows_touched": float(rows.mean()), "table_lines_touched": float(lines.mean())}


def _disabled(fn):
    """``fn`` run (so traced, on its first call) with the fused kernels off."""

    def call():
        with native.disabled():
            return fn()

    return call


def encoding_cases(levels, log2s, n_pts):
    """The encoding alone: fused (both reverse strategies) against XLA's, forward and
    forward+backward (the table gradient of a loss that needs the features: a random
    projection of their squares)."""
    if not native.enabled():
        raise SystemExit(f"bench_hashgrid: the fused kernels are not built: {native.status()}")
    key = jax.random.PRNGKey(0)
    x = jax.random.uniform(key, (n_pts, 3), minval=-1, maxval=1)
    r = jax.random.normal(jax.random.fold_in(key, 1), (n_pts, 1))
    rows, calls = {}, {}
    for n_lev in levels:
        for log2 in log2s:
            spec = grid_spec(n_lev, 16, 512, log2, 2)
            name = f"L{n_lev} T2^{log2}"
            grid = init_hashgrid(jax.random.fold_in(key, 2), spec)

            def fused(table, x, strategy, spec=spec):
                return native.fused_hashgrid(table, x, spec, _hashgrid_xla, strategy=strategy)

            def xla(table, x, strategy, spec=spec):
                return _hashgrid_xla(table, x, spec)

            variants = {"fused": (fused, "auto"), "fused_levels": (fused, "levels"),
                        "fused_partial_tables": (fused, "partial_tables"), "xla": (xla, None)}  # fmt: skip
            for kind, (enc, strat) in variants.items():
                fwd = jax.jit(functools.partial(enc, strategy=strat))
                grad = jax.jit(jax.grad(lambda t, x, e=enc, s=strat: jnp.sum(e(t, x, s) ** 2 * r)))
                if kind in ("fused", "xla"):  # one fused forward whatever the strategy
                    calls[(name, f"{kind}_fwd_ms")] = functools.partial(fwd, grid.table, x)
                calls[(name, f"{kind}_fwd_bwd_ms")] = functools.partial(grad, grid.table, x)
            rows[name] = {"levels": n_lev, "log2_table_size": log2, "points": n_pts,
                          "features": 2, "resolutions": list(spec.resolutions),
                          "dense_levels": int(sum(spec.dense)), "table_rows": spec.num_rows}  # fmt: skip
    return rows, calls


def encoding(levels, log2s, n_pts, log, rounds):
    rows, calls = encoding_cases(levels, log2s, n_pts)
    for (name, key), sec in harness.time_variants(calls, rounds).items():
        rows[name][key] = 1e3 * sec
    for name, r in rows.items():
        r["fwd_speedup"] = r["xla_fwd_ms"] / r["fused_fwd_ms"]
        r["fwd_bwd_speedup"] = r["xla_fwd_bwd_ms"] / r["fused_fwd_bwd_ms"]
        r["fwd_bwd_speedup_partial_tables"] = (
            r["xla_fwd_bwd_ms"] / r["fused_partial_tables_fwd_bwd_ms"]
        )
        log(
            f"{name:12s} "
            + " ".join(f"{k} {v:.2f}" for k, v in r.items() if k.endswith(("_ms", "speedup")))
        )
    return rows


def profile(names, splits, log, rounds=5, extra=()):
    """Per setting: its jitted step and parts, all timed together by harness.time_variants
    (interleaved rounds across the settings, so a change of load hits them all alike)."""
    rows, calls = {}, {}
    for name in names:
        rows[name], parts = case(name, [*SETTINGS[name], *extra], splits)
        calls.update({(name, k): fn for k, fn in parts.items()})
    flops, calls[("ceiling", "matmul")] = harness.matmul_ceiling()
    times = harness.time_variants(calls, rounds)
    ceiling = flops / times.pop(("ceiling", "matmul")) / 1e9
    for (name, key), sec in times.items():
        rows[name][key] = 1e3 * sec
    for r in rows.values():
        if "decoder_fwd_bwd_ms" in r:
            r["decoder_gflops"] = r["decoder_flops"] / r["decoder_fwd_bwd_ms"] / 1e6
            r["decoder_fraction_of_matmul_ceiling"] = r["decoder_gflops"] / ceiling
            r["ceiling_large_matmul_gflops"] = ceiling
    base = rows[names[0]]["step_ms"]
    for name, r in rows.items():
        r["step_time_vs_baseline"] = r["step_ms"] / base
        log(f"{name:42s} " + " ".join(f"{k} {v:.1f}" for k, v in r.items() if k.endswith("_ms")))
    return rows


def main_job(log, seeds: int = 3) -> dict:
    """The main job as shipped and with the fused kernels off (``NERFVOL_NATIVE=0``), for
    ``train.seed`` = 0 (the main job itself: ``runs``) to ``seeds - 1``, the two variants of
    a seed one after the other. Training at the main job's level is chaotic: the two kernels
    round differently, and their final PSNRs differ by a few hundredths of a dB either way,
    so "ends no lower" is also compared as the mean over the seeds."""
    import tempfile

    names = ("as shipped", "NERFVOL_NATIVE=0")
    per_seed = []
    with tempfile.TemporaryDirectory() as d:
        for seed in range(seeds):
            args = [] if seed == 0 else ["--set", f"train.seed={seed}"]
            runs = {}
            for name, env in zip(names, (None, {native.ENV: "0"}), strict=True):
                runs[name] = bench_presets.run_one(f"{name} seed {seed}", args, Path(d), env)
            t = {k: r.get("time_to_psnr", {}).get("35") for k, r in runs.items()}
            ratio = t[names[1]] / t[names[0]] if all(t.values()) else None
            per_seed.append({"seed": seed, "runs": runs, "time_to_35_db_ratio": ratio})
            log(f"seed {seed}: time to 35 dB {t}; kernels off / as shipped {ratio}")

    def mean(values):
        values = [v for v in values if v is not None]
        return sum(values) / len(values) if values else None

    return {
        "runs": per_seed[0]["runs"],  # the main job (seed 0)
        "time_to_35_db_ratio": per_seed[0]["time_to_35_db_ratio"],
        "seeds": per_seed,
        "mean_test_psnr": {n: mean([s["runs"][n]["test_psnr"] for s in per_seed]) for n in names},
        "mean_time_to_35_db_ratio": mean([s["time_to_35_db_ratio"] for s in per_seed]),
    }


def main(argv=None):
    ap = harness.parser(__doc__)
    ap.add_argument("--settings", nargs="*", help="names from SETTINGS (default: all)")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved timing rounds")
    ap.add_argument("--no-profile", action="store_true", help="the encoding section only")
    ap.add_argument("--no-main-job", action="store_true", help="skip the main job's runs")
    ap.add_argument("--seeds", type=int, default=3, help="main-job seeds, each run twice")
    ap.add_argument(
        "--main-job-only",
        action="store_true",
        help="only the main job's runs; the other sections are kept from the json in --out",
    )
    args = ap.parse_args(argv)
    if args.main_job_only:
        return main_job_only(args)
    names = args.settings or (QUICK if args.quick else list(SETTINGS))
    names = [BASELINE, *[n for n in names if n != BASELINE]]  # the baseline first, always
    extra = harness.quick_data_overrides() if args.quick else []
    rounds = 1 if args.quick else args.rounds
    run = harness.begin("hashgrid", args)
    splits = load_data(C.load(ROOT / "configs/default.toml", extra), progress=False)
    result = {"settings": {"rounds": rounds, "overrides": extra}}
    if not args.no_profile:
        result["profile"] = profile(names, splits, print, rounds, extra)
    quick = args.quick
    result["encoding"] = encoding(
        (4,) if quick else ENCODING_LEVELS, (15,) if quick else ENCODING_LOG2,
        2**10 if quick else 2**15, print, rounds,
    )  # fmt: skip
    if not (quick or args.no_main_job):
        result["main_job"] = main_job(print, args.seeds)
    harness.write(run, result, timing=harness.timing_note(rounds, "one device"))


def main_job_only(args):
    """``--main-job-only``: a new ``main_job`` section in an existing hashgrid.json (its other
    sections, and their run's metadata under ``earlier_run``, kept)."""
    import json

    run = harness.begin("hashgrid", args)
    path = run.out / "hashgrid.json"
    if not path.is_file():
        raise SystemExit(f"--main-job-only needs an earlier {path}")
    earlier = json.loads(path.read_text())
    result = {k: v for k, v in earlier.items() if k not in ("meta", "earlier_run")}
    result["earlier_run"] = earlier.get("earlier_run") or earlier["meta"]
    result["main_job"] = main_job(print, args.seeds)
    harness.write(run, result, timing=earlier["meta"].get("timing"))


if __name__ == "__main__":
    main()
