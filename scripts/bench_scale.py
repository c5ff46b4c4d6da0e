"""Real-size scenes (issue 24): memory, dataset, step rate, time to PSNR and evaluation by size.

    python scripts/bench_scale.py                      # default and bricks at 64/128/256/400 px
    python scripts/bench_scale.py --sizes 64 256 --scenes default --budget 60
    python scripts/bench_scale.py --quick              # a 32 px smoke run (seconds; a test runs it)
    python scripts/bench_scale.py --devices-only       # 256 px: 1 against 4 host devices

Writes benchmarks/scale.json (``--out``: the folder) through scripts/harness.py. Every row runs
in its own process (peak resident memory is that process's; the device count is fixed when XLA
starts; ``--quick`` runs them in this one): a scene rig of
``--train`` / ``--test`` views at the size (the scene file with its rig's counts replaced,
cached like the main job's datasets), the scene's config (configs/default.toml,
configs/bricks.toml) trained for ``--budget`` seconds of training with its periodic
evaluation, then the final evaluation over every test view. Recorded per row: dataset
seconds (render or cached read) and peak resident MB, warm steps/s, time to 25 / 30 dB
(training seconds at the first periodic evaluation at or above), final PSNR, final and
periodic evaluation seconds, the grid's derived size, the load average before and after.
``steps``: per scene, its config set up at every size (``--step-sizes``, default ``--sizes``)
in one process, the steps timed interleaved, so that sizes compare within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import harness  # scripts/ is on sys.path when a script runs

TIMING = (
    "steps_per_s: nerfvol.experiment.step_rate, 20 warm steps after 2; other seconds: wall "
    "clock of one call each, in the row's own process"
)
CONFIGS = {"default": "configs/default.toml", "bricks": "configs/bricks.toml"}


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def scene_variant(scene_file: str, train: int, test: int, cache: Path) -> Path:
    """A copy of ``scene_file`` whose rig has ``train`` / ``test`` views (val 0), in ``cache``
    (named by its content: the dataset cache keys on the bytes)."""
    text = Path(scene_file).read_text()
    head, sep, rest = text.partition("[rig]")
    rig, nxt, tail = rest.partition("\n[[")
    for key, n in (("train", train), ("val", 0), ("test", test)):
        line = f"{key} = {n}"
        rig, k = re.subn(rf"(?m)^{key}\s*=.*$", line, rig)
        rig = rig if k else f"\n{line}{rig}"
    out = cache / f"{Path(scene_file).stem}-{train}-{test}.toml"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(head + sep + rig + nxt + tail)
    return out


def row_config(args, scene: str, size: int):
    """The scene's config at ``size`` px on its ``--train`` / ``--test`` rig, ``--set``
    applied, trained for ``--budget`` seconds."""
    from nerfvol import config as C

    cache = Path(args.cache)
    scene_file = scene_variant(f"synthetic_scenes/{scene}.toml", args.train, args.test, cache)
    cfg = C.load(ROOT / CONFIGS[scene], list(args.set))
    over = [f"scene.file={json.dumps(str(scene_file))}", f"scene.resolution={size}"]
    over += [f"scene.cache_dir={json.dumps(str(cache))}", f"train.max_seconds={args.budget}"]
    return C.apply_overrides(cfg, over)


def step_probe(args) -> dict:
    """The scene config's training step at each of ``--step-sizes``, set up in this one
    process and timed interleaved (``harness.time_rounds``: 40 rounds after 3 warm-up calls, 5
    in a quick run):
    median and minimum ms a step, and each size's median over the smallest size's."""
    from nerfvol import devices

    devices.configure()
    from nerfvol import train as T
    from nerfvol.experiment import derived_choices, load_data

    steps, grids = {}, {}
    for size in args.step_sizes:
        cfg = row_config(args, args.scene, size)
        scene, train, _ = load_data(cfg, progress=False)
        su = T.setup(cfg, scene, train)
        steps[str(size)] = harness.stepper(su.step, su.state, su.data)
        derived = derived_choices(su)
        grids[str(size)] = {k: derived.get(k) for k in ("grid_levels", "grid_max_res")}
        del train, su
    times = harness.time_rounds(steps, 5 if args.quick else 40, 3)  # quick: a smoke run
    base = float(np.median(times[str(args.step_sizes[0])]))
    return {
        size: {
            "median_ms": 1e3 * float(np.median(t)),
            "min_ms": 1e3 * min(t),
            "ratio_to_smallest": float(np.median(t)) / base,
            "grid": grids[size],
        }
        for size, t in times.items()
    }


def probe(args) -> dict:
    """One row, in this process (see the module docstring)."""
    from nerfvol import devices

    devices.configure()
    import jax

    from nerfvol import train as T
    from nerfvol.experiment import derived_choices, load_data, step_rate, time_to_psnr

    load0 = os.getloadavg()
    cfg = row_config(args, args.scene, args.size)
    t0 = time.perf_counter()
    scene, train, test = load_data(cfg, progress=False)
    dataset_s = time.perf_counter() - t0
    rss_data = _rss_mb()
    su = T.setup(cfg, scene, train, test)
    n = 5 if args.quick else 20
    rate, _ = step_rate(su.step, T.setup(cfg, scene, train, test).state, su.data, n=n, warmup=2)
    res, final, final_s, periodic, curve = train_and_evaluate(su, rate, args.budget)
    derived = derived_choices(su)
    return {
        "scene": args.scene,
        "size": args.size,
        "views": {"train": len(train.poses), "test": len(test.poses)},
        "training_rays": su.data.num_rays,
        "mesh_devices": int(su.mesh.devices.size),
        "dataset_seconds": dataset_s,
        "render_seconds": json.loads((Path(data_dir(cfg)) / "meta.json").read_text()).get(
            "render_seconds"
        ),
        "peak_rss_MB": _rss_mb(),
        "rss_after_data_MB": rss_data,
        "steps_per_s": rate,
        "budget_s": args.budget,
        "steps": int(res.state.step),
        "train_seconds": res.train_seconds,
        "time_to_psnr": time_to_psnr(curve, (25.0, 30.0)),
        "final_psnr": final["test_psnr"],
        "final_eval_seconds": final_s,
        "periodic_eval_seconds": sum(periodic) / len(periodic) if periodic else None,
        "grid": {k: derived.get(k) for k in ("grid_levels", "grid_max_res")},
        "load_before": load0,
        "load_after": os.getloadavg(),
        "jax_devices": len(jax.devices()),
    }


def train_and_evaluate(su, rate: float, budget: float):
    """Train ``su`` for ``budget`` seconds with its config's periodic evaluation, then the
    final one on every test view: ``(fit result, final, its seconds, periodic seconds each,
    the (train_seconds, PSNR) curve)``."""
    from nerfvol import train as T

    cfg = su.cfg
    px, k = cfg.eval.periodic_pixels, cfg.eval.periodic_views
    periodic = []

    def eval_fn(state):
        t = time.perf_counter()
        ev = su.evaluate(state.params, views=k, grid=state.grid, pixels=px)
        periodic.append(time.perf_counter() - t)
        return {"test_psnr": ev["test_psnr"]}

    sched = T.EvalSchedule(eval_fn, cfg.train.eval_every, cfg.train.eval_every_seconds)
    steps = max(cfg.train.steps, int(rate * budget * 2))
    res = T.fit(
        su.state, su.step, su.data, steps, callbacks=[sched], progress=False, max_seconds=budget
    )
    t = time.perf_counter()
    final = su.evaluate(res.state.params, grid=res.state.grid)
    final_s = time.perf_counter() - t
    curve = [*sched.evals, {"test_psnr": final["test_psnr"], "train_seconds": res.train_seconds}]
    return res, final, final_s, periodic, curve


def data_dir(cfg) -> Path:
    from nerfvol.data import dataset_key
    from nerfvol.scenes.loader import load_scene

    name = load_scene(cfg.scene.file).name
    key = dataset_key(cfg.scene.file, cfg.scene.resolution or None)
    return Path(cfg.scene.cache_dir) / f"{name}-{key}"


def run_row(scene, size, args, devices=None) -> dict:
    """One row in its own process: ``probe`` at ``size``, or ``step_probe`` (``size`` None).
    ``--quick`` (a smoke run of the code paths, not a measurement) runs them in this process:
    they share its compiled programs, and its peak memory is theirs together."""
    if args.quick and devices is None:
        here = argparse.Namespace(**{**vars(args), "scene": scene, "size": size})
        return probe(here) if size is not None else step_probe(here)
    probe_args = ["--probe", scene, str(size)] if size is not None else ["--step-probe", scene]
    cmd = [
        sys.executable,
        __file__,
        *probe_args,
        "--step-sizes",
        *map(str, args.step_sizes),
        "--budget",
        str(args.budget),
        "--train",
        str(args.train),
        "--test",
        str(args.test),
        "--cache",
        args.cache,
    ]
    for s in args.set:
        cmd += ["--set", s]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    if devices is not None:
        env["NERFVOL_HOST_DEVICES"] = str(devices)
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    if proc.returncode or not line:
        what = f"{size} px" if size is not None else "step probe"
        raise RuntimeError(f"{scene} {what} failed:\n{proc.stderr[-3000:]}")
    return json.loads(line[-1][len("RESULT ") :])


def main(argv=None) -> int:
    ap = harness.parser(__doc__)  # --quick: 32 px, few views, 1 s budget
    ap.add_argument("--scenes", nargs="+", default=["default", "bricks"], choices=list(CONFIGS))
    ap.add_argument("--sizes", nargs="+", type=int, default=[64, 128, 256, 400])
    ap.add_argument("--budget", type=float, default=120.0, help="training seconds per row")
    ap.add_argument("--train", type=int, default=100)
    ap.add_argument("--test", type=int, default=200)
    ap.add_argument("--devices-only", action="store_true", help="256 px, 1 and 4 devices")
    ap.add_argument("--set", action="append", default=[], help="config override for every row")
    ap.add_argument("--cache", default=str(ROOT / ".cache" / "datasets"))
    ap.add_argument(
        "--step-sizes", nargs="*", type=int, help="sizes of the step table (default: --sizes)"
    )
    ap.add_argument("--probe", nargs=2, metavar=("SCENE", "SIZE"), help=argparse.SUPPRESS)
    ap.add_argument("--step-probe", metavar="SCENE", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.probe:
        args.scene, args.size = args.probe[0], int(args.probe[1])
        print("RESULT " + json.dumps(probe(args)))
        return 0
    if args.step_probe:
        args.scene = args.step_probe
        print("RESULT " + json.dumps(step_probe(args)))
        return 0
    if args.quick:
        args.scenes, args.sizes, args.budget, args.train, args.test = ["default"], [32], 1.0, 4, 2
        args.set = [*args.set, "train.eval_every_seconds=0.4", "eval.periodic_views=1"]
        args.step_sizes = [16, 32]
    args.step_sizes = sorted(args.step_sizes or args.sizes)
    run = harness.begin("scale", args)
    rows, dev_rows = [], []
    if not args.devices_only:
        for scene in args.scenes:
            for size in args.sizes:
                rows.append(run_row(scene, size, args))
                print(
                    json.dumps(
                        {
                            k: rows[-1][k]
                            for k in ("scene", "size", "steps_per_s", "peak_rss_MB", "final_psnr")
                        }
                    ),
                    flush=True,
                )
    steps = {} if args.devices_only else {s: run_row(s, None, args) for s in args.scenes}
    if args.devices_only or not args.quick:
        size = 256 if not args.quick else args.sizes[0]
        for n in (1, 4):
            dev_rows.append(run_row(args.scenes[0], size, args, devices=n))
    result = {
        "budget_s": args.budget,
        "views": {"train": args.train, "test": args.test},
        "overrides": args.set,
        "rows": rows,
        "steps": steps,
        "devices": dev_rows,
    }
    out = run.out / "scale.json"
    if args.devices_only and out.is_file():  # keep the size rows of an earlier run
        earlier = {k: v for k, v in json.loads(out.read_text()).items() if k != "meta"}
        result = {**earlier, "devices": dev_rows}
    harness.write(run, result, timing=TIMING)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
