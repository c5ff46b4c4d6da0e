"""Training views and learning rate against the depth error at the silhouettes.

    python scripts/bench_views.py             # 32 .. 512 views, the rates, ~20 min, alone
    python scripts/bench_views.py --quick     # seconds: 16 px, 20 steps (a test runs it)

Each row is the main job (``configs/default.toml``, the same budget of steps) with
``scene.train_views = N``: N orbit views of the default scene rendered by the exact solver,
and the same 8 test views for every N (the test split's poses do not depend on the training
count). A row reports the test PSNR, the depth RMSE over all test pixels, on the exact
silhouette and off it (``nerfvol.geometry``), the floater opacity p99, the training time and
steps/s, and how long the exact solver took to render the dataset. The rows after the view
counts (``MORE_ROWS``; ``--views-only`` leaves them out) change one more setting each: the
learning rate that chose the grid field's own (``optim.lr``; the main job's 0 is 4e-2), the
seed (how far the figures move with it), a finer grid field (``field.grid_max_res = 128``; the
main job sizes it by the pixel footprint, which more views do not change) and twice the
steps. ``step_time``: one step on each count's data (and the main job's step as issue 26
found it), timed interleaved in one process, here and at the size users train on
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
# (views, overrides of the main job): the learning rates around the grid field's own 4e-2 (and
# 32 views at the 1e-2 the main job had before), other seeds, a finer grid, twice the steps
MORE_ROWS = (
    (32, ("optim.lr=1e-2",)),
    *((256, (f"optim.lr={lr}",)) for lr in ("1e-2", "2e-2", "3e-2", "6e-2")),
    *((256, (f"train.seed={seed}",)) for seed in (1, 2)),
    (256, ("field.grid_max_res=128",)),
    (256, ("train.steps=5000",)),
)
QUICK = [*harness.quick_data_overrides(), "train.steps=20", "train.log_every=10"]
# The main job's step as issue 26 found it: 32 views, the colour loss alone, lr 1e-2
AS_FOUND = (32, ("loss.color=1", "loss.random_background=0", "optim.lr=1e-2"))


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


def run_row(views: int, overrides: tuple[str, ...], args, log) -> dict:
    from nerfvol.data import ensure_dataset
    from nerfvol.experiment import run

    cfg = _config(
        views,
        args,
        "eval.gif_frames=0",
        "train.eval_every_seconds=0",  # evaluation only at the end: the budget is the steps
        "train.eval_every=0",
        *overrides,
    )
    slug = "_".join(o.replace("=", "-") for o in overrides) or "main"
    run_dir = Path(args.runs) / f"views_{views}_{slug}"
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
        "overrides": list(overrides),
        "test_views": len(m["per_view_psnr"]),
        "image_size": meta["resolution"],
        "lr": m["derived"]["lr"],
        "seed": cfg.train.seed,
        "grid_max_res": m["derived"]["grid_max_res"],
        "grid_sized_by_data": cfg.field.grid_max_res == 0,
        "steps": m["steps"],
        "batch_rays": cfg.train.batch_rays,
        "train_seconds": m["train_seconds"],
        "steps_per_s": m["steps"] / m["train_seconds"],
        "dataset_render_seconds": meta["render_seconds"],
        "wall_seconds": time.perf_counter() - t0,
        **harness.run_quality(m),
    }
    log(
        f"{views:4d} views {' '.join(overrides) or 'main job':22s}: "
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


def step_times(config: Path, steps: dict, args, rounds: int, *common: str) -> dict:
    """One training step for each entry ``label: (n, extra)`` of ``steps``: ``config`` with the
    ``common`` and ``extra`` overrides, on the first ``n`` of its training views, all timed
    interleaved in one process (``harness.time_variants``): what the data's size (and an
    entry's other settings) add to a step, free of the drift between the rows' runs. The data
    are rendered once, with ``common``."""
    from nerfvol import config as C
    from nerfvol import train as T
    from nerfvol.experiment import load_data

    quick = list(QUICK) if args.quick else []
    if args.cache_dir:
        quick.append(f"scene.cache_dir={json.dumps(args.cache_dir)}")
    scene, train, _ = load_data(C.load(config, [*common, *quick]), progress=False)
    calls = {}
    for label, (n, extra) in steps.items():
        su = T.setup(C.load(config, [*common, *extra, *quick]), scene, _first_views(train, n))
        calls[label] = harness.stepper(su.step, su.state, su.data)
    ms = {k: 1e3 * v for k, v in harness.time_variants(calls, rounds).items()}
    size = f"{train.camera.width} x {train.camera.height}"
    return {"config": config.name, "size": size, "rounds": rounds, "step_ms": ms}


def main(argv=None) -> int:
    p = harness.parser(__doc__)
    p.add_argument("--views", type=int, nargs="*", help=f"training view counts (default {VIEWS})")
    p.add_argument(
        "--views-only",
        action="store_true",
        help="only the view counts: leave out the rows that change one more setting "
        "(MORE_ROWS: the learning rates, seeds, a finer grid, twice the steps)",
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
        for n, overrides in [*((n, ()) for n in views), *more]:
            rows.append(run_row(n, overrides, args, print))
            harness.write(run, {"scene": "default", "rows": rows})  # after every row
    rounds = 3 if args.quick else 60
    hi = max(views)
    default = {f"{n} views": (n, ()) for n in sorted(views)}
    if not args.quick:  # and the main job as issue 26 found it: the colour loss, lr 1e-2
        default[f"{AS_FOUND[0]} views, as found"] = AS_FOUND
    timed = [
        step_times(ROOT / "configs/default.toml", default, args, rounds, f"scene.train_views={hi}")
    ]
    if not args.quick:  # the size users train on: bricks, 100 views of 400 x 400, and 12 of them
        bricks = {"12 views": (12, ()), "100 views": (100, ())}
        timed.append(step_times(ROOT / "configs/bricks.toml", bricks, args, rounds))
    timing = harness.timing_note(rounds, "step_time only; a row's training time is its own run's")
    result = {"scene": "default", "rows": rows, "step_time": timed}
    harness.write(run, {**result, **({"rows_from": rows_from} if rows_from else {})}, timing)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
