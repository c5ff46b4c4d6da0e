"""Floater remedies, measured against the exact empty space of the analytic scenes.

    python scripts/bench_floaters.py                      # every remedy, four scenes
    python scripts/bench_floaters.py --scenes default --variants color combined
    python scripts/bench_floaters.py --quick              # seconds: a smoke run (tests)

Each variant is ``configs/default.toml`` with ``[loss]`` overrides, trained with the same
budget (``--steps``; default the config's) through the main job (``nerfvol.experiment.run``),
so every row reports what a user's run would: test PSNR, depth RMSE and its split at exact
opacity 0.5, ``floater_opacity`` (mean / p99 over the test pixels) and ``empty_space_mass``
(``nerfvol.geometry``), steps/s, and the mesh at ``scripts/export_mesh.py``'s default level
(128^3; 32^3 with ``--quick``): vertex -> true surface and true surface -> mesh distances in
grid cells (``nerfvol.surface.mesh_accuracy``). Writes ``benchmarks/floaters.json``, ``.md``
and ``floaters.png`` (the trained default scene's mesh before, the colour loss with its hollows
kept, and after, the main job's loss as export_mesh.py exports it). The mesh columns are
export_mesh.py's default (hollows sealed, ``nerfvol.export.seal_cavities``; faces no training
view sees removed, ``nerfvol.export.hide_unseen``) and the field's level set as it is
(``--keep-cavities --keep-hidden``). Run it
alone (``flock /work/bench.lock``): the json records the load average.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
ROOT = Path(__file__).resolve().parents[1]

import harness

from nerfvol import devices  # before jax starts

devices.configure()

# Each variant names every [loss] weight it relies on, so that a row means the same whatever
# the default config's loss is.
_COLOR = ["loss.color=1", "loss.random_background=0", "loss.opacity=0", "loss.distortion=0"]
_RANDOM = ["loss.color=0", "loss.random_background=1", "loss.opacity=0", "loss.distortion=0"]
DEFAULT_VARIANT = "random_background"  # the main job's [loss] (nerfvol.config.LossConfig)
VARIANTS = {
    "color": _COLOR,
    "random_background": _RANDOM,
    "distortion": [*_COLOR, "loss.distortion=0.01"],
    "opacity": [*_COLOR, "loss.opacity=0.1"],
    "combined": [*_RANDOM, "loss.distortion=0.01"],
}
SCENES = ("default", "solid", "shell", "mixed")
# The step timing: the main job's scene (256 views of 64 x 64) and the size users train on
# (bricks: 100 views of 400 x 400, a finer field for the finer pixels).
TIME_SCENES = ("default", "bricks")
QUICK = [
    "scene.resolution=16",
    "scene.train_views=8",  # the rigs' 32 to 256 views would make the smoke run's mesh slow
    "train.steps=20",
    "train.log_every=10",
    "train.eval_every=0",
    "train.eval_every_seconds=0",
    "train.checkpoint_every=0",
    "sampling.num_samples=8",
    "sampling.skip=none",
    "field.grid_max_res=16",
    "field.grid_log2_size=10",
]


def mesh_row(loaded, resolution: int, exported: bool) -> dict:
    """Distances of the mesh at export_mesh.py's default level, through the run's grid;
    ``exported``: as export_mesh.py exports it (hollows sealed, faces the training views do
    not see removed), else the field's level set as it is (``--keep-cavities --keep-hidden``)."""
    from nerfvol import export as E
    from nerfvol.surface import mesh_accuracy

    try:
        mesh, info = E.run_mesh(loaded, resolution, colors=False, seal=exported, hide=exported)
    except ValueError as e:
        return {"error": str(e)}
    acc = mesh_accuracy(loaded.scene, mesh.vertices, mesh.faces, num_samples=20_000)
    h = info["spacing"]
    out = {"level": info["level"], "num_vertices": len(mesh.vertices), "mesh": mesh}
    out.update(
        {k: info[k] for k in ("sealed_points", "kept_cavities", "hidden_faces") if k in info}
    )
    for key in ("vertex_to_surface", "surface_to_mesh"):
        out[key] = {k: acc[key][k] / h for k in ("mean", "p95")}
    return out


def step_times(scene: str, variants, args, rounds: int) -> dict:
    """Each variant's training step on ``scene``, timed interleaved in one process
    (``harness.time_variants``: the minimum over ``rounds`` rotated rounds), and its ratio to
    the colour loss's: what each loss adds to a step, free of the drift between the rows'
    runs (a row's steps/s is its own run's, minutes apart from the next)."""
    from nerfvol import config as C
    from nerfvol import train as T
    from nerfvol.experiment import load_data

    cfgs = {v: C.load(ROOT / "configs/default.toml", _overrides(scene, v, args)) for v in variants}
    sc, train, _ = load_data(cfgs[variants[0]], progress=False)  # the losses share the data
    calls = {}
    for variant, cfg in cfgs.items():
        su = T.setup(cfg, sc, train)  # the devices the rows' runs train on
        calls[variant] = harness.stepper(su.step, su.state, su.data)
    ms = {k: 1e3 * v for k, v in harness.time_variants(calls, rounds).items()}
    base = ms.get("color")
    return {
        "scene": scene,
        "size": f"{train.camera.width} x {train.camera.height}",
        "views": len(train.poses),
        "samples_per_ray": su.renderer.samples_per_ray,
        "rounds": rounds,
        "step_ms": ms,
        "vs_color": {k: v / base for k, v in ms.items()} if base else None,
    }


def _overrides(scene: str, variant: str, args) -> list[str]:
    return [
        f"scene.file={json.dumps(str(ROOT / 'synthetic_scenes' / (scene + '.toml')))}",
        "eval.gif_frames=0",
        "train.eval_every_seconds=0",  # no time-to-PSNR curve: evaluation only at the end
        "train.eval_every=0",
        *VARIANTS[variant],
        *(QUICK if args.quick else []),
        *([f"train.steps={args.steps}"] if args.steps else []),
        *([f"scene.cache_dir={json.dumps(args.cache_dir)}"] if args.cache_dir else []),
    ]


def run_variant(scene: str, variant: str, args, log) -> tuple[dict, object]:
    from nerfvol import config as C
    from nerfvol.experiment import load_run, run

    cfg = C.load(ROOT / "configs/default.toml", _overrides(scene, variant, args))
    run_dir = Path(args.runs) / f"{scene}_{variant}"
    t0 = time.perf_counter()
    m = run(cfg, run_dir=run_dir, progress=False, write_images=False, log=lambda *_: None)
    loaded = load_run(run_dir)  # the final checkpoint
    mesh = mesh_row(loaded, 32 if args.quick else 128, exported=True)
    raw = mesh_row(loaded, 32 if args.quick else 128, exported=False)
    row = {
        "scene": scene,
        "variant": variant,
        "overrides": VARIANTS[variant],
        "steps": m["steps"],
        "train_seconds": m["train_seconds"],
        "steps_per_s": m["steps"] / m["train_seconds"],
        # the steps after the first (which compiles): the run's warm rate
        "warm_steps_per_s": (m["steps"] - 1) / (m["train_seconds"] - m["first_step_seconds"]),
        "wall_seconds": time.perf_counter() - t0,
        **harness.run_quality(m, "empty_space_mass", "floater_margin"),
        "mesh": {k: v for k, v in mesh.items() if k != "mesh"},
        "mesh_as_is": {k: v for k, v in raw.items() if k != "mesh"},
    }
    fl = row["floater_opacity"] or {}
    log(
        f"{scene:8s} {variant:18s} {row['test_psnr']:.2f} dB depth {row['depth_rmse']:.4f} "
        f"floater p99 {fl.get('p99')} mass {row['empty_space_mass']} "
        f"{row['steps_per_s'] or float('nan'):.2f} it/s"
    )
    return row, (raw.get("mesh"), mesh.get("mesh"))


def plot(meshes: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = plt.figure(figsize=(4.5 * len(meshes), 4.8))
    for i, (title, mesh) in enumerate(meshes):
        ax = fig.add_subplot(1, len(meshes), i + 1, projection="3d")
        if mesh is not None and len(mesh.faces):
            import numpy as np

            fv = mesh.vertices[mesh.faces]
            n = np.cross(fv[:, 1] - fv[:, 0], fv[:, 2] - fv[:, 0])
            n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
            lam = np.clip(n @ np.array([0.4, -0.5, 0.75]) / 1.0247, 0, 1)
            c = np.clip((0.35 + 0.65 * lam)[:, None] * np.array([0.85, 0.55, 0.4]), 0, 1)
            ax.add_collection3d(Poly3DCollection(fv, facecolors=c, linewidths=0))
        for set_lim in (ax.set_xlim, ax.set_ylim, ax.set_zlim):
            set_lim(-1.5, 1.5)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=28, azim=-60)
        ax.set_axis_off()
        ax.set_title(title, fontsize=10)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.92, wspace=0)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_outputs(run, rows, variants, earlier=(), timed=()) -> None:
    result = {
        "rows": rows,
        "step_time": list(timed),
        "variants": {v: VARIANTS[v] for v in variants},
        "earlier": list(earlier),
        "mesh": "export_mesh.py's default level, culled by the run's occupancy grid, as "
        "export_mesh.py exports it: hollows sealed (nerfvol.export.seal_cavities), faces no "
        "training view sees with half its light removed (nerfvol.export.hide_unseen); "
        "mesh_as_is: neither (--keep-cavities --keep-hidden); distances in grid cells of the "
        "mesh grid (nerfvol.surface.mesh_accuracy, 20 000 surface samples)",
    }
    what = "step_time: one training step on " + ", ".join(t["scene"] for t in timed)
    note = harness.timing_note(timed[0]["rounds"], what) if timed else None
    harness.write(run, result, timing=note)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--quick", action="store_true", help="16 px, 20 steps, 32^3 meshes")
    p.add_argument("--scenes", nargs="*", choices=SCENES, help="default: all (quick: default)")
    p.add_argument("--variants", nargs="*", choices=list(VARIANTS), help="default: all")
    p.add_argument("--steps", type=int, help="training steps (default: the config's)")
    p.add_argument("--out", help="output folder (default: benchmarks/; --quick: a temporary one)")
    p.add_argument("--runs", default=str(ROOT / "runs" / "floaters_bench"))
    p.add_argument("--cache-dir", help="dataset cache (default: the config's)")
    p.add_argument(
        "--append",
        action="store_true",
        help="add the rows to OUT/floaters.json's (a later run of more variants; its command "
        "and load averages are kept beside)",
    )
    p.add_argument(
        "--time-only",
        action="store_true",
        help="train nothing: keep OUT/floaters.json's rows and time the steps again",
    )
    p.add_argument(
        "--time-rounds",
        type=int,
        help="rounds of the interleaved step timing on "
        f"{' and '.join(TIME_SCENES)} (--quick: 3 on default; default 100; 0: none; --append "
        "keeps the earlier run's)",
    )
    args = p.parse_args(argv)
    if args.time_rounds is None:
        args.time_rounds = 3 if args.quick else 100
    scenes = args.scenes or (["default"] if args.quick else list(SCENES))
    variants = args.variants or (["color", DEFAULT_VARIANT] if args.quick else list(VARIANTS))
    run = harness.begin("floaters", args)
    out = run.out
    out.mkdir(parents=True, exist_ok=True)
    rows, pictures, earlier, timed = [], [], [], []
    if args.time_only and not (out / "floaters.json").is_file():
        raise SystemExit(f"--time-only: no {out / 'floaters.json'} to keep the rows of")
    if (args.append or args.time_only) and (out / "floaters.json").is_file():
        prev = json.loads((out / "floaters.json").read_text())
        rows, timed = prev["rows"], prev.get("step_time") or []  # kept unless timed again
        earlier = [
            *prev.get("earlier", []),
            {k: prev["meta"][k] for k in ("command", "load_average_before", "load_average_after")},
        ]
        variants = [*prev["variants"], *(v for v in variants if v not in prev["variants"])]
    for scene in [] if args.time_only else scenes:
        for variant in variants:
            row, (raw, sealed) = run_variant(scene, variant, args, print)
            rows.append(row)
            if scene == "default" and variant == "color":  # before: the old main job
                pictures.insert(0, ("before: colour loss, mesh as it was", raw))
            if scene == "default" and variant == DEFAULT_VARIANT:  # after: the main job now
                pictures.append((f"after: {variant}, as exported", sealed))
            write_outputs(run, rows, variants, earlier, timed)  # after every row
    if args.time_rounds and not args.append:
        on = ["default"] if args.quick else TIME_SCENES
        timed = [step_times(scene, variants, args, args.time_rounds) for scene in on]
        write_outputs(run, rows, variants, earlier, timed)
    if pictures:
        plot(pictures, out / "floaters.png")
    print((out / "floaters.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
