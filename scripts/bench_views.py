"""Training views against the depth error at the silhouettes: the main job with more views.

    python scripts/bench_views.py             # 32 (the main job) .. 512 views, ~20 min, alone
    python scripts/bench_views.py --quick     # seconds: 16 px, 20 steps (a test runs it)

Each row is the main job (``configs/default.toml``, the same budget of steps) with
``scene.train_views = N``: N orbit views of the default scene rendered by the exact solver,
and the same 8 test views for every N (the test split's poses do not depend on the training
count). A row reports the test PSNR, the depth RMSE over all test pixels, on the exact
silhouette and off it (``nerfvol.geometry``), the floater opacity p99, the training time and
steps/s, and how long the exact solver took to render the dataset. The last rows
(``MORE_ROWS``; ``--views-only`` leaves them out) repeat the larger counts with a finer grid
field (``field.grid_max_res = 128``; the main job sizes it by the pixel footprint, which more
views do not change), and with twice the steps. ``step_time``: one step on the fewest and on
the most views' data, timed interleaved in one process, here and at the size users train on
(``configs/bricks.toml``: 12 and 100 views of 400 x 400); ``--time-only`` reruns just that.
Writes ``benchmarks/views.json`` and ``views.md``; ``python scripts/report.py`` writes the
README's table from it.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
ROOT = Path(__file__).resolve().parents[1]

import harness

from nerfvol import devices  # before jax starts: the runs train on every core

devices.configure()

VIEWS = (32, 64, 128, 256, 512)
# (views, field.grid_max_res, train.steps); 0 = the main job's
MORE_ROWS = ((128, 128, 0), (256, 128, 0), (512, 128, 0), (32, 0, 5000), (256, 128, 5000))
QUICK = [*harness.quick_data_overrides(), "train.steps=20", "train.log_every=10"]


def _config(views: int, args, *extra: str):
    """The main job's config with ``views`` training views, ``extra`` overrides and --quick's."""
    from nerfvol import config as C

    overrides = [
        f"scene.train_views={views}",
        *extra,
        *(QUICK if args.quick else []),
        *([f"scene.cache_dir={json.dumps(args.cache_dir)}"] if args.cache_dir else []),
    ]
    return C.load(ROOT / "configs/default.toml", overrides)


def run_row(views: int, grid_max_res: int, steps: int, args, log) -> dict:
    from nerfvol.data import ensure_dataset
    from nerfvol.experiment import run

    cfg = _config(
        views,
        args,
        "eval.gif_frames=0",
        "train.eval_every_seconds=0",  # evaluation only at the end: the budget is the steps
        "train.eval_every=0",
        *([f"field.grid_max_res={grid_max_res}"] if grid_max_res else []),
        *([f"train.steps={steps}"] if steps else []),
    )
    run_dir = Path(args.runs) / f"views_{views}_grid_{grid_max_res or 'auto'}_{steps or 'steps'}"
    t0 = time.perf_counter()
    dataset = ensure_dataset(  # the path run() renders to or reuses, with its render time
        cfg.scene.file,
        cfg.scene.cache_dir,
        progress=False,
        resolution=cfg.scene.resolution or None,
        train_views=views,
    )
    meta = json.loads((dataset / "meta.json").read_text())
    m = run(cfg, run_dir=run_dir, progress=False, write_images=False, log=lambda *_: None)
    row = {
        "train_views": views,
        "test_views": len(m["per_view_psnr"]),
        "image_size": meta["resolution"],
        "grid_max_res": m["derived"]["grid_max_res"],
        "grid_sized_by_data": not grid_max_res,
        "steps": m["steps"],
        "batch_rays": cfg.train.batch_rays,
        "train_seconds": m["train_seconds"],
        "steps_per_s": m["steps"] / m["train_seconds"],
        "dataset_render_seconds": meta["render_seconds"],
        "wall_seconds": time.perf_counter() - t0,
        **harness.run_quality(m),
    }
    log(
        f"{views:4d} views grid {row['grid_max_res']:4d} {row['steps']} steps: "
        f"{row['test_psnr']:.2f} dB, depth "
        f"{row['depth_rmse']:.4f} (edge {row['depth_rmse_edge']:.4f}, off "
        f"{row['depth_rmse_off_edge']:.4f}), {row['train_seconds']:.1f} s"
    )
    return row


def _first_views(split, n: int):
    """The first ``n`` views of a data split (every per-view array cut alike)."""
    per_view = ("images", "poses", "color", "opacity", "depth", "alpha", "file_paths")
    return split._replace(
        **{k: getattr(split, k)[:n] for k in per_view if getattr(split, k) is not None}
    )


def step_times(config: Path, views, args, rounds: int, *extra: str) -> dict:
    """One training step of ``config`` on the first ``n`` of its training views for each ``n``
    in ``views``, timed interleaved in one process (``harness.time_variants``): what the
    data's size adds to a step, free of the drift between the rows' runs. The data are
    rendered once, for the most views."""
    from nerfvol import config as C
    from nerfvol import train as T
    from nerfvol.experiment import load_data

    overrides = [*extra, *(QUICK if args.quick else [])]
    if args.cache_dir:
        overrides.append(f"scene.cache_dir={json.dumps(args.cache_dir)}")
    cfg = C.load(config, overrides)
    scene, train, _ = load_data(cfg, progress=False)
    calls = {}
    for n in views:
        su = T.setup(cfg, scene, _first_views(train, n))
        calls[str(n)] = harness.stepper(su.step, su.state, su.data)
    ms = {k: 1e3 * v for k, v in harness.time_variants(calls, rounds).items()}
    size = f"{train.camera.width} x {train.camera.height}"
    return {"config": config.name, "size": size, "rounds": rounds, "step_ms": ms}


def main(argv=None) -> int:
    p = harness.parser(__doc__)
    p.add_argument("--views", type=int, nargs="*", help=f"training view counts (default {VIEWS})")
    p.add_argument(
        "--views-only",
        action="store_true",
        help=f"leave out the rows with a finer grid or more steps {MORE_ROWS}",
    )
    p.add_argument(
        "--time-only",
        action="store_true",
        help="train nothing: keep OUT/views.json's rows and time the steps again",
    )
    p.add_argument("--runs", default=str(ROOT / "runs" / "views_bench"))
    p.add_argument("--cache-dir", help="dataset cache (default: the config's)")
    args = p.parse_args(argv)
    views = args.views or ((4, 8) if args.quick else VIEWS)
    more = [] if args.views_only or args.quick else list(MORE_ROWS)
    run = harness.begin("views", args)
    rows, rows_from = [], None
    if args.time_only:  # the rows stay, and so does the record of the run that measured them
        prev = json.loads((run.out / "views.json").read_text())
        rows = prev["rows"]
        rows_from = prev.get("rows_from") or {
            k: prev["meta"][k]
            for k in ("command", "date", "git_commit", "load_average_before", "load_average_after")
        }
    else:
        for n, res, steps in [*((n, 0, 0) for n in views), *more]:
            rows.append(run_row(n, res, steps, args, print))
            harness.write(run, {"scene": "default", "rows": rows})  # after every row
    rounds = 3 if args.quick else 60
    lo, hi = min(views), max(views)
    timed = [
        step_times(ROOT / "configs/default.toml", (lo, hi), args, rounds, f"scene.train_views={hi}")
    ]
    if not args.quick:  # the size users train on: bricks, 100 views of 400 x 400, and 12 of them
        timed.append(step_times(ROOT / "configs/bricks.toml", (12, 100), args, rounds))
    timing = harness.timing_note(rounds, "step_time only; a row's training time is its own run's")
    result = {"scene": "default", "rows": rows, "step_time": timed}
    harness.write(run, {**result, **({"rows_from": rows_from} if rows_from else {})}, timing)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
