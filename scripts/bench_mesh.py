"""Mesh accuracy against the analytic surfaces: exact field and trained model, two scenes.

    python scripts/bench_mesh.py            # 128^3 grids, models trained with configs/default.toml
    python scripts/bench_mesh.py --quick    # seconds: 32^3 grids, 20-step models (a test runs it)

For the ``solid`` scene (sigma 1e4 .. 5e4, sharp surfaces) and the ``default`` scene (sigma 2 ..
30, semi-transparent), meshes of (a) the scene's exact field and (b) a model trained on it
(``--run-solid`` / ``--run-default`` reuse finished run folders; otherwise the script trains
them under ``--runs``, default ``runs/mesh_bench/``) are extracted with ``nerfvol.export.field_mesh`` at two
density levels:

- ``default``: ``-log(0.9) / l``, where one cell absorbs a tenth of the light crossing it
  (``l``: the grid spacing ``h``; for a trained model its training sample spacing where that is
  coarser);
- ``opacity_0.5``: ``log(2) / l``, where one cell absorbs half (``--surface-opacity 0.5``);
- ``half_min_sigma``: half the scene's smallest primitive density (below every primitive, so
  the true surface is the boundary of the union of all primitives for the exact field).

The trained model is meshed as ``scripts/export_mesh.py`` meshes a run: through its occupancy
grid, with its hollows sealed (``nerfvol.export.seal_cavities``) and the faces that none of its
training views sees with half its light removed (``nerfvol.export.hide_unseen``);
``trained_keep_hidden`` is the same at the default level with those faces kept
(``--keep-hidden``), ``trained_keep_cavities`` with the hollows kept too (``--keep-cavities
--keep-hidden``: the field's level set as it is).

The true surface is the boundary of the union of the primitives (``nerfvol.surface``: closed
forms for spheres and boxes, a float64 root for ellipsoids); distances from every vertex to it
and from 100 k area-uniform surface samples to the mesh: mean and 95th percentile, in world
units and in grid cells ``h``. Writes ``benchmarks/mesh.json`` (``scripts/harness.py``),
``benchmarks/mesh.md`` (``scripts/report.py``) and ``benchmarks/mesh.png`` (the meshes, shaded
with their vertex colours). ``--quick``: the default scene alone, configs/quick.toml at 16 x 16
px on 8 training views for 20 steps, 32^3 grids, 2000 surface samples, written to a temporary
folder (runs under it).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
ROOT = Path(__file__).resolve().parents[1]

import harness

from nerfvol import devices  # before jax starts: the training runs use every core

devices.configure()


SCENES = ("solid", "default")
SEEN = ("seen_vertex_to_surface", "seen_surface_to_mesh")
QUICK = [  # 8 training views: the smoke run's mesh marches to every one
    *harness.quick_data_overrides(),
    "scene.train_views=8",
    "train.steps=20",
    "train.log_every=10",
]


def train_run(scene_file: Path, quick: bool, run_dir: Path, cache_dir: str | None = None) -> Path:
    from nerfvol import config as C
    from nerfvol.experiment import run

    if quick:
        cfg = C.load(ROOT / "configs/quick.toml", QUICK)
    else:
        cfg = C.load(ROOT / "configs/default.toml")
    over = [f"scene.file={json.dumps(str(scene_file))}", "eval.gif_frames=0"]
    over += [f"scene.cache_dir={json.dumps(cache_dir)}"] if cache_dir else []
    cfg = C.apply_overrides(cfg, over)
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, eval_every=0))
    print(f"training {scene_file.name} -> {run_dir}", flush=True)
    run(cfg, run_dir=run_dir, progress=False, write_images=False, log=lambda *_: None)
    return run_dir


def measure(scene, mesher, fallback, levels: dict, num_samples: int, seen_by):
    """``mesher(level=, opacity=)``: the field's mesh and its info (``export.field_mesh`` or,
    for a trained run, ``export.run_mesh``, as export_mesh.py calls it); ``fallback(opacity)``:
    the density level of a None level, for the row of a field that never reaches it;
    ``levels``: name -> (density level or None, surface opacity for a None level);
    ``seen_by``: the training views ``(camera, poses)``, for the distances over the surface
    they saw (``mesh_accuracy``'s ``seen_*``)."""
    import numpy as np

    from nerfvol.surface import mesh_accuracy

    rows, meshes = [], {}
    for name, (level, opacity) in levels.items():
        t0 = time.perf_counter()
        try:
            mesh, info = mesher(level=level, opacity=opacity)
        except ValueError as e:  # the field never reaches the level
            lv = fallback(opacity) if level is None else level
            rows.append({"level_name": name, "level": lv, "error": str(e)})
            continue
        t1 = time.perf_counter()
        acc = mesh_accuracy(
            scene, mesh.vertices, mesh.faces, num_samples=num_samples, views=seen_by
        )
        h = info["spacing"]
        for key in ("vertex_to_surface", "surface_to_mesh", *(k for k in SEEN if k in acc)):
            acc[key].update({f"{k}_cells": acc[key][k] / h for k in ("mean", "p95")})
        rows.append(
            {
                "level_name": name,
                **info,
                **acc,
                "mesh_seconds": t1 - t0,
                "mean_color": np.mean(mesh.colors, axis=0).tolist(),
            }
        )
        meshes[name] = mesh
    return rows, meshes


def shade(mesh, light=(0.4, -0.5, 0.75)):
    """Face colours: mean vertex colour x (0.35 + 0.65 max(0, n . light))."""
    import numpy as np

    fv = mesh.vertices[mesh.faces]
    n = np.cross(fv[:, 1] - fv[:, 0], fv[:, 2] - fv[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    lam = np.clip(n @ (np.asarray(light) / np.linalg.norm(light)), 0.0, 1.0)
    c = np.mean(mesh.colors[mesh.faces], axis=1)
    return np.clip(c * (0.35 + 0.65 * lam)[:, None], 0, 1)


def plot(panels, path: Path, box):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = plt.figure(figsize=(9.0, 9.0))
    for i, (title, mesh) in enumerate(panels):
        ax = fig.add_subplot(2, 2, i + 1, projection="3d")
        if mesh is not None:
            pc = Poly3DCollection(mesh.vertices[mesh.faces], facecolors=shade(mesh), linewidths=0)
            ax.add_collection3d(pc)
        lo, hi = box
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=28, azim=-60)
        ax.set_axis_off()
        ax.set_title(title, fontsize=11, y=0.95)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.97, wspace=0, hspace=0.02)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = harness.parser(__doc__)
    p.add_argument("--scenes", nargs="+", choices=SCENES, help="default both (quick: default)")
    p.add_argument("--resolution", type=int, help="grid points per axis (default 128, quick 32)")
    p.add_argument("--run-solid", help="a finished run folder trained on the solid scene")
    p.add_argument("--run-default", help="a finished run folder trained on the default scene")
    p.add_argument("--samples", type=int, help="true-surface samples (default 100 000, quick 2000)")
    p.add_argument("--runs", help="where to train (default runs/mesh_bench; quick: OUT/runs)")
    p.add_argument("--cache-dir", help="dataset cache (default: the config's)")
    args = p.parse_args(argv)

    import numpy as np

    from nerfvol import export as E
    from nerfvol.experiment import load_run
    from nerfvol.scenes import exact_field, load_scene

    run = harness.begin("mesh", args)
    res = args.resolution or (32 if args.quick else 128)
    samples = args.samples or (2000 if args.quick else 100_000)
    out = run.out
    runs = (
        Path(args.runs) if args.runs else (out / "runs" if args.quick else ROOT / "runs/mesh_bench")
    )
    rows, trained, pictures = [], {}, {}
    given = {"solid": args.run_solid, "default": args.run_default}
    for name in args.scenes or (("default",) if args.quick else SCENES):
        scene_file = ROOT / "synthetic_scenes" / f"{name}.toml"
        scene = load_scene(scene_file)
        box = scene.bounds
        levels = {
            "default": (None, 0.1),
            "opacity_0.5": (None, 0.5),
            "half_min_sigma": (0.5 * scene.sigma_range[0], None),
        }
        run_dir = Path(given[name]) if given[name] else None
        if run_dir is None:
            tag = "quick" if args.quick else "default"
            run_dir = train_run(scene_file, args.quick, runs / f"{name}_{tag}", args.cache_dir)
        loaded = load_run(run_dir)
        metrics = json.loads((run_dir / "metrics.json").read_text())
        trained[name] = {
            "run_dir": str(run_dir.relative_to(ROOT) if run_dir.is_relative_to(ROOT) else run_dir),
            "steps": loaded.step,
            "test_psnr": metrics["test_psnr"],
            "config": str(run_dir / "config.toml"),
        }
        exact = functools.partial(E.field_mesh, exact_field(scene), None, *box, res, seal=False)
        trained_at = functools.partial(E.run_mesh, loaded, res)  # culled, sealed, hidden
        spacing = E.sample_spacing(loaded.setup.renderer)
        at_spacing = functools.partial(E.surface_level, *box, res, sample_spacing=spacing)
        default = {"default": levels["default"]}
        fields = {  # name: (mesher, level of a None level, levels)
            "exact": (exact, functools.partial(E.surface_level, *box, res), levels),
            "trained": (trained_at, at_spacing, levels),
            "trained_keep_hidden": (functools.partial(trained_at, hide=False), at_spacing, default),
            "trained_keep_cavities": (
                functools.partial(trained_at, seal=False, hide=False),
                at_spacing,
                default,
            ),
        }
        for field_name, (mesher, fallback, lv) in fields.items():
            print(f"{name} / {field_name}", flush=True)
            r, meshes = measure(scene, mesher, fallback, lv, samples, loaded.views)
            rows += [{"scene": name, "field": field_name, **x} for x in r]
            pictures[(name, field_name)] = meshes
    _, h = E.grid_points(*load_scene(ROOT / "synthetic_scenes/solid.toml").bounds, res)
    result = {
        "resolution": res,
        "spacing": float(np.max(h)),
        "num_surface_samples": samples,
        "rows": rows,
        "trained": trained,
        "definitions": {
            "true surface": "boundary of the union of the scene's primitives (nerfvol.surface)",
            "vertex_to_surface": "distance from every mesh vertex to the true surface",
            "surface_to_mesh": "distance from area-uniform samples of the true surface to the mesh (point to triangle)",
            "default level": "-log(0.9) / l: one cell absorbs a tenth of the light crossing it; l = grid spacing h, or a trained model's sample spacing (box edge / samples per ray) where coarser",
            "opacity_0.5": "log(2) / l: one cell absorbs half the light crossing it",
            "half_min_sigma": "half the scene's smallest primitive density",
            "seen_*": "the same over the part of the true surface the training views saw "
            "(nerfvol.surface.seen_points: in a view's image, at least half its light reaching "
            "the camera through the exact scene); seen_vertex_to_surface over the vertices whose "
            "nearest surface sample was seen; seen_share: the share of the surface's area seen",
        },
    }
    harness.write(run, result, timing="mesh_seconds: wall clock of one field_mesh call each")
    panels = []
    for name, level in (("solid", "default"), ("default", "half_min_sigma")):
        if name not in trained:
            continue
        for field_name in ("exact", "trained"):
            r = next(
                x
                for x in rows
                if (x["scene"], x["field"], x["level_name"]) == (name, field_name, level)
            )
            panels.append(
                (
                    f"{name} scene, {field_name} field, density level {r['level']:.3g}",
                    pictures[(name, field_name)].get(level),
                )
            )
    plot(panels, out / "mesh.png", ((-1.05,) * 3, (1.05,) * 3))
    print((out / "mesh.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
