"""What a short run pays before it trains: the kernel build and XLA's compiles, cold and warm.

Every figure comes from fresh processes, first with an empty persistent compilation cache
(cold: a first run) and then with the cache the cold process filled (warm: a second run):

- **programs**: each program of the main job (configs/default.toml) staged by hand with jax's
  AOT API, in one process: ``trace`` (Python to jaxpr), ``lower`` (jaxpr to StableHLO) and
  ``compile`` (XLA; warm: loaded from the cache) seconds of the training step, the occupancy
  grid update (part of the step's program, inside its ``lax.cond``; staged alone to show its
  share) and the evaluation render (one program for all the devices it runs on, a chunk of
  rays each), which the GIF render reuses (the ``gif_frame`` phase compiles nothing of it);
- **phases**: the job's own calls in one process, each with its wall time and what it
  compiled (programs that asked the persistent cache, its hits, and the seconds spent
  tracing, lowering and compiling or loading, from ``jax.monitoring``): set-up (data, state,
  kernel build), the first training step and a warm one, two periodic evaluations, the final
  evaluation, a GIF frame;
- **runs** (full mode): ``scripts/train.py`` end to end, wall time from the command to
  ``metrics.json`` and what metrics.json reports (``build_seconds``, ``first_step_seconds``,
  ``compile_seconds``, ``time_to_psnr`` and ``time_to_psnr_compiled``): the main job for
  ``--seconds`` of training from a fresh clone (a fresh ``NERFVOL_CACHE``: the kernel is built,
  the cache empty) and again (warm), and a 60-step run, cold and warm.

The 1/5/15-minute load average is recorded before and after (the harness's metadata block);
run it alone (``flock /work/bench.lock``): compile times scale with the load.

    python scripts/bench_compile.py              # benchmarks/compile.json, compile.md
    python scripts/bench_compile.py --quick      # configs/quick.toml, programs only (a test)
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # harness, report
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # nerfvol, from a clone

import harness

ROOT = harness.ROOT
FULL = {"config": "configs/default.toml", "set": []}
QUICK = {  # a small field and batch: the same programs, quicker to compile
    "config": "configs/quick.toml",
    "set": [
        "sampling.skip=grid",
        "sampling.num_samples=8",
        "field.width=16",
        "train.batch_rays=128",
    ],
}


# ----------------------------------------------------------------------------- child side


def _delta(before: dict, after: dict) -> dict:
    keys = ("requests", "hits", "trace_seconds", "lower_seconds", "compile_seconds")
    d = {k: after[k] - before[k] for k in keys}
    return {k: round(v, 4) if isinstance(v, float) else v for k, v in d.items()}


def _measured(fn):
    """``(result, {"wall_seconds", requests, hits, trace/lower/compile seconds})`` of fn()."""
    import jax

    from nerfvol import compile_cache

    s0, t0 = compile_cache.stats(), time.perf_counter()
    out = jax.block_until_ready(fn())
    wall = time.perf_counter() - t0
    return out, {"wall_seconds": round(wall, 4), **_delta(s0, compile_cache.stats())}


def _staged(fn, *args) -> dict:
    """trace / lower / compile seconds of the jitted ``fn`` on ``args`` (AOT stages)."""
    from nerfvol import compile_cache

    s0 = compile_cache.stats()
    t0 = time.perf_counter()
    traced = fn.trace(*args)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    lowered.compile()
    t3 = time.perf_counter()
    s = _delta(s0, compile_cache.stats())
    return {"trace": round(t1 - t0, 4), "lower": round(t2 - t1, 4), "compile": round(t3 - t2, 4),
            "cache_hit": s["hits"] == s["requests"] > 0}  # fmt: skip


def _setup(spec):
    from nerfvol import compile_cache, experiment
    from nerfvol import config as config_lib
    from nerfvol import train as T

    cfg = config_lib.load(ROOT / spec["config"], spec["set"])
    compile_cache.enable(cfg.train.compile_cache)
    scene, train_split, test_split = experiment.load_data(cfg, progress=False)
    return scene, T.setup(cfg, scene, train_split, test_split)


def child_programs(spec) -> dict:
    """The main job's programs staged one by one (see the module docstring)."""
    import jax
    import numpy as np

    from nerfvol import occupancy, render
    from nerfvol import train as T
    from nerfvol.rays import camera_rays

    _, su = _setup(spec)
    out = {"step": _staged(su.step, su.state, su.data)}
    state = su.state
    if su.grid_rule is not None:
        update = jax.jit(occupancy.update, static_argnums=(2, 5))
        key = jax.random.PRNGKey(1)
        args = (state.grid, key, su.field_fn, state.params, state.step, su.grid_rule)
        out["grid_update"] = _staged(update, *args)
    cam = su.test.camera
    chunk = T.eval_chunk(cam, su.cfg.eval.chunk)
    per, used = render.flat_layout(chunk, chunk)
    fn, rays_sharding, replicated = render._render_chunks(su.field_fn, su.renderer, used)
    rays = camera_rays(cam, jax.numpy.asarray(su.test.poses[0], jax.numpy.float32))
    o, d = (jax.device_put(np.asarray(x).reshape(-1, 3)[: per * len(used)], rays_sharding)
            for x in rays[:2])  # fmt: skip
    params, grid = jax.device_put((state.params, state.grid), replicated)
    out["evaluation_render"] = {**_staged(fn, params, o, d, grid), "devices": len(used)}
    return out


def child_phases(spec) -> dict:
    """The job's own calls, each with its wall time and compiles (module docstring)."""
    from nerfvol.experiment import write_orbit_gif

    t0 = time.perf_counter()
    (scene, su), setup = _measured(lambda: _setup(spec))
    setup["build_seconds"] = round(su.build_seconds, 3)
    phases = {"setup": setup}
    (state, _m), phases["first_step"] = _measured(lambda: su.step(su.state, su.data))
    warm = []
    for _ in range(5):
        (state, _m), w = _measured(lambda s=state: su.step(s, su.data))
        warm.append(w)
    phases["warm_step"] = min(warm, key=lambda w: w["wall_seconds"])
    cfg = su.cfg
    periodic = dict(views=cfg.eval.periodic_views, pixels=cfg.eval.periodic_pixels)
    for name in ("periodic_evaluation_1", "periodic_evaluation_2"):
        _, phases[name] = _measured(lambda: su.evaluate(state.params, grid=state.grid, **periodic))
    _, phases["final_evaluation"] = _measured(
        lambda: su.evaluate(state.params, views=cfg.eval.num_views, grid=state.grid)
    )
    one_frame = dataclasses.replace(su, cfg=_with_frames(cfg, 1))
    with tempfile.TemporaryDirectory() as tmp:
        _, phases["gif_frame"] = _measured(
            lambda: write_orbit_gif(Path(tmp), one_frame, scene, state.params, state.grid)
        )
    phases["total_wall_seconds"] = round(time.perf_counter() - t0, 3)
    phases["programs_in_all"] = sum(p["requests"] for p in phases.values() if isinstance(p, dict))
    return phases


def _with_frames(cfg, frames: int):
    return dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, gif_frames=frames))


def child(kind: str, spec: dict) -> None:
    from nerfvol import devices

    devices.configure()
    result = child_programs(spec) if kind == "programs" else child_phases(spec)
    print("RESULT " + json.dumps(result), flush=True)


# ----------------------------------------------------------------------------- parent side


def _run_child(kind: str, spec: dict, env: dict) -> dict:
    cmd = [sys.executable, __file__, "--child", kind, "--spec", json.dumps(spec)]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)
    wall = time.perf_counter() - t0
    if p.returncode:
        raise SystemExit(f"{kind} child failed ({p.returncode}):\n{p.stderr[-4000:]}")
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return {**json.loads(line[len("RESULT ") :]), "process_wall_seconds": round(wall, 3)}


def _train_run(args: list[str], env: dict, out: Path) -> dict:
    """``scripts/train.py`` end to end: wall time from the command to metrics.json."""
    cmd = [sys.executable, str(ROOT / "scripts/train.py"), "--no-progress", "--out", str(out)]
    t0 = time.time()
    p = subprocess.run(cmd + args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)
    if p.returncode:
        raise SystemExit(f"train.py {args} failed:\n{p.stderr[-4000:]}")
    m = json.loads((out / "metrics.json").read_text())
    keys = ("build_seconds", "first_step_seconds", "compile_seconds", "train_seconds", "steps",
            "time_to_psnr", "time_to_psnr_compiled", "test_psnr", "compile_cache")  # fmt: skip
    return {
        "args": args,
        "wall_seconds_to_metrics": round((out / "metrics.json").stat().st_mtime - t0, 3),
        **{k: m.get(k) for k in keys},
    }


def runs(seconds: float, env: dict, tmp: Path) -> dict:
    """The main job for ``seconds`` of training and a 60-step run, each cold then warm."""
    job = ["--set", f"train.max_seconds={seconds}"]
    sixty = ["--set", "train.steps=60"]
    out = {}
    for name, args in (("main_job", job), ("steps_60", sixty)):
        for phase in ("cold", "warm"):
            out[f"{name}_{phase}"] = _train_run(args, env, tmp / f"{name}_{phase}")
    return out


def _env(home: Path, fresh_kernel: bool) -> dict:
    env = dict(os.environ, NERFVOL_COMPILE_CACHE=str(home / "xla"))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    if fresh_kernel:
        env["NERFVOL_CACHE"] = str(home)  # a fresh clone on a fresh machine: kernel built
    return env


def main(argv=None) -> int:
    ap = harness.parser(__doc__)
    ap.add_argument("--seconds", type=float, default=20.0, help="main-job training budget")
    ap.add_argument("--child", choices=("programs", "phases"), help=argparse_hidden())
    ap.add_argument("--spec", help=argparse_hidden())
    args = ap.parse_args(argv)
    if args.child:
        child(args.child, json.loads(args.spec))
        return 0
    run = harness.begin("compile", args)
    spec = QUICK if args.quick else FULL
    result = {"config": spec, "programs": {}, "phases": {}}
    with tempfile.TemporaryDirectory(prefix="nerfvol-compile-") as tmp:
        tmp = Path(tmp)
        env = _env(tmp / "staged", fresh_kernel=False)
        for phase in ("cold", "warm"):
            result["programs"][phase] = _run_child("programs", spec, env)
        if not args.quick:
            env = _env(tmp / "phases", fresh_kernel=False)
            for phase in ("cold", "warm"):
                result["phases"][phase] = _run_child("phases", spec, env)
            result["runs"] = runs(args.seconds, _env(tmp / "home", fresh_kernel=True), tmp)
    harness.write(run, result, timing="one fresh process per figure (cold, then warm); wall clock")
    return 0


def argparse_hidden():
    import argparse

    return argparse.SUPPRESS


if __name__ == "__main__":
    sys.exit(main())
