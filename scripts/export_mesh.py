"""Export a mesh of a trained run's density (or of a scene's exact field) as PLY or OBJ.

    python scripts/export_mesh.py runs/default --out mesh.ply
    python scripts/export_mesh.py runs/solid --resolution 192 --out solid.obj
    python scripts/export_mesh.py --exact synthetic_scenes/solid.toml --out solid_exact.ply

Density on a ``R^3`` grid over the scene box (``--resolution``, default 128) -> marching cubes
at a density ``--level``. The default level is the density at which one cell absorbs a tenth of
the light crossing it, ``-log(0.9) / l`` (``--surface-opacity`` changes the tenth), ``l`` the
grid spacing or, for a trained run, the spacing of its training samples where that is coarser
(box edge / samples per ray): the scale at which the model's surfaces are defined (see
``nerfvol.export``). Matter more transparent than that needs an explicit ``--level``. Vertex colours are what a short ray along the inward normal sees through each
vertex. A run trained with empty-space skipping is meshed through its occupancy grid
(density in the cells it skips, which no render shows, is culled; ``--no-cull`` keeps it).
A trained run's dense solids come out hollow (no view sees their inside): their hollows are
filled first (``nerfvol.export.seal_cavities``; a cavity that holds matter of its own is
kept; ``--keep-cavities`` keeps them all), and the faces that none of the run's training views
sees with at least half of its light are removed (``nerfvol.export.hide_unseen``, each vertex
marched to each training camera: the walls of hollows that open to the outside, which sealing
cannot fill, and the undersides no camera looks at; ``--keep-hidden`` keeps them).
``--accuracy`` also prints the distances from the mesh to the scene's true surfaces.
Bad input is one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a clone without install


def build_parser() -> argparse.ArgumentParser:
    from nerfvol.cli import ArgumentParser

    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", nargs="?", help="run folder (config.toml, checkpoints/)")
    p.add_argument("--exact", metavar="SCENE.toml", help="mesh the scene's exact field instead")
    p.add_argument("--step", type=int, help="checkpoint step (default: the newest)")
    p.add_argument("--out", required=True, help="mesh.ply or mesh.obj")
    p.add_argument("--resolution", type=int, default=128, help="grid points per axis")
    p.add_argument("--level", type=float, help="density level (default: see above)")
    p.add_argument(
        "--surface-opacity",
        type=float,
        default=0.1,
        help="opacity one cell must reach to count as surface (sets the default level)",
    )
    p.add_argument("--no-colors", action="store_true", help="skip the vertex colours")
    p.add_argument(
        "--no-cull",
        action="store_true",
        help="keep density in cells the run's occupancy grid skips (a skipping run's renderer "
        "never draws it; by default it is culled, so the mesh is what the renders show)",
    )
    p.add_argument(
        "--keep-cavities",
        action="store_true",
        help="keep the hollows a trained field leaves inside its dense solids (by default "
        "they are filled, nerfvol.export.seal_cavities: their walls are not surfaces)",
    )
    p.add_argument(
        "--keep-hidden",
        action="store_true",
        help="keep the faces no training view sees with half its light (by default they are "
        "removed, nerfvol.export.hide_unseen: walls inside the matter and undersides that "
        "the data never placed)",
    )
    p.add_argument(
        "--accuracy",
        action="store_true",
        help="print mean / 95th percentile distances to the scene's true surface (hard "
        "primitives only)",
    )
    return p


def export(args) -> dict:
    from nerfvol import export as E

    if (args.run_dir is None) == (args.exact is None):
        raise ValueError("give either RUN_DIR or --exact SCENE.toml (one of them)")
    if args.resolution < 2 or args.resolution > 1024:
        raise ValueError(f"--resolution must be in 2..1024, got {args.resolution}")
    if Path(args.out).suffix.lower() not in (".ply", ".obj"):
        raise ValueError(f"--out must end in .ply or .obj, got {args.out!r}")
    if args.level is not None and not (math.isfinite(args.level) and args.level > 0):
        raise ValueError(f"--level must be a finite density > 0, got {args.level}")
    if not 0.0 < args.surface_opacity < 1.0:
        raise ValueError(f"--surface-opacity must be in (0, 1), got {args.surface_opacity}")
    common = dict(level=args.level, opacity=args.surface_opacity, colors=not args.no_colors)
    if args.exact:
        from nerfvol.scenes import exact_field, load_scene

        scene = load_scene(args.exact)
        source = "exact"  # its cavities are the scene's own, every face of it is the truth
        mesh, info = E.field_mesh(
            exact_field(scene), None, *scene.bounds, args.resolution, **common
        )
    else:
        from nerfvol.experiment import load_run

        loaded = load_run(args.run_dir, args.step)
        scene, source = loaded.scene, f"{loaded.checkpoint}"
        mesh, info = E.run_mesh(
            loaded,
            args.resolution,
            cull=not args.no_cull,
            seal=not args.keep_cavities,
            hide=not args.keep_hidden,
            **common,
        )
    E.write_mesh(args.out, mesh)
    info.update(
        source=source,
        scene=scene.name,
        out=str(args.out),
        num_vertices=len(mesh.vertices),
        num_faces=len(mesh.faces),
    )
    if args.accuracy:
        from nerfvol.surface import mesh_accuracy

        info["accuracy"] = mesh_accuracy(scene, mesh.vertices, mesh.faces)
    return info


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from nerfvol import cli

    try:
        cli.prepare()  # before jax starts
        cli.start_jax()
    except cli.StartError as e:
        return cli.fail(e)
    from nerfvol.experiment import INPUT_ERRORS

    try:
        info = export(args)
    except (ValueError, *INPUT_ERRORS) as e:
        return cli.fail(e)
    print(
        f"{info['num_vertices']} vertices, {info['num_faces']} faces at density level "
        f"{info['level']:.4g} (grid {info['resolution']}^3, spacing {info['spacing']:.4g}) "
        f"-> {info['out']}"
    )
    if "accuracy" in info:
        print(json.dumps(info["accuracy"], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
