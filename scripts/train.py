"""Train a field on a synthetic scene (the main job), or on a Blender-format dataset folder.

    python scripts/train.py                                  # configs/default.toml
    python scripts/train.py --data path/to/lego --set data.downscale=8   # your own data
    python scripts/train.py --config configs/quick.toml --set sampling.num_fine=32
    python scripts/train.py --resume runs/default            # continue from the last checkpoint

Bad input (a config key, a value out of range, a missing scene file, a bad NERFVOL_NATIVE or
--host-devices, a run folder another process is writing) is one line on stderr and exit
status 2; a non-finite loss stops with status 3 and keeps the last checkpoint. A run folder
has one writer at a time (its ``.lock``; a killed run leaves no lock behind). ``--resume``
whose newest checkpoint is damaged warns, names it, moves it to ``checkpoints/damaged/`` and
resumes from the newest intact one (nothing is deleted; the result is the same, bit for bit).
With ``--data`` (or ``--set data.path=DIR``) the config file's ``scene.resolution`` (a scene
file's render size, e.g. configs/quick.toml's 32) is not used: ``data.downscale`` sizes a folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a clone without install


def build_parser():
    from nerfvol.cli import ArgumentParser

    parser = ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--config", default="configs/default.toml", help="TOML config file")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a config value (repeatable)",
    )
    parser.add_argument(
        "--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR from its newest checkpoint"
    )
    parser.add_argument(
        "--out",
        metavar="RUN_DIR",
        help="run folder (default: train.out_dir / train.name, or the config file's name)",
    )
    parser.add_argument(
        "--data",
        metavar="DIR",
        help="train on the Blender-format folder DIR (transforms_{train,val,test}.json + "
        "images) instead of the config's scene file; same as --set data.path=DIR",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument(
        "--host-devices",
        default=None,
        metavar="N|auto",
        help="XLA host devices to split the CPU into (default: $NERFVOL_HOST_DEVICES or auto, "
        "2 per usable core; 1 turns it off); a device count in XLA_FLAGS is used, and a "
        "different explicit N is an error",
    )
    dist = parser.add_argument_group(
        "multi-host (all three, or the JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID environment variables)"
    )
    dist.add_argument(
        "--coordinator", default=os.environ.get("JAX_COORDINATOR_ADDRESS"), metavar="HOST:PORT"
    )
    dist.add_argument("--num-processes", type=int, default=os.environ.get("JAX_NUM_PROCESSES"))
    dist.add_argument("--process-id", type=int, default=os.environ.get("JAX_PROCESS_ID"))
    return parser


def load_config(args):
    """The config of this run: the run folder's on ``--resume``, else ``--config`` with the
    overrides, ``--data`` and a default name."""
    from nerfvol import config as config_lib

    if args.resume:
        cfg = config_lib.load(Path(args.resume) / "config.toml", args.set)
        if args.data:  # must name the folder the run was trained on (checked on resume)
            cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, path=str(args.data)))
        return cfg
    cfg = config_lib.load(args.config, args.set)
    if args.data:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, path=str(args.data)))
    keys = {s.split("=", 1)[0].strip() for s in args.set}
    if (
        (args.data or "data.path" in keys)
        and cfg.scene.resolution
        and "scene.resolution" not in keys
    ):
        # The config file's render size of a scene file; a folder is sized by data.downscale.
        print(
            f"note: {args.config}'s scene.resolution = {cfg.scene.resolution} is for scene files; not used with a data folder"
        )
        cfg = dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, resolution=0))
    if not cfg.train.name:  # named after the data folder or config file: runs/quick
        name = Path(cfg.data.path).resolve().name if cfg.data.path else None
        cfg = dataclasses.replace(
            cfg, train=dataclasses.replace(cfg.train, name=name or Path(args.config).stem)
        )
    return cfg


def start(parser, args) -> None:
    """Devices, the kernel switch, multi-host and jax, in that order (``StartError``)."""
    from nerfvol import cli

    cli.prepare(args.host_devices, what="--host-devices")  # before jax starts
    if args.coordinator or args.num_processes or args.process_id is not None:
        if not (args.coordinator and args.num_processes and args.process_id is not None):
            parser.error(
                "multi-host needs --coordinator, --num-processes and --process-id together"
            )
        import jax

        try:
            jax.distributed.initialize(
                args.coordinator, int(args.num_processes), int(args.process_id)
            )
        except (ValueError, RuntimeError) as e:
            raise cli.StartError(f"jax.distributed.initialize: {str(e).splitlines()[0]}") from None
    cli.start_jax()


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from nerfvol import cli

    try:
        start(parser, args)
    except cli.StartError as e:
        return cli.fail(e)
    from nerfvol.experiment import INPUT_ERRORS, run
    from nerfvol.train import TrainingError

    try:
        cfg = load_config(args)
        if args.resume:
            run(cfg, run_dir=args.resume, resume=True, progress=not args.no_progress)
        else:
            run(cfg, run_dir=args.out, progress=not args.no_progress)
    except INPUT_ERRORS as e:
        return cli.fail(e)
    except TrainingError as e:
        print(f"training stopped: {e}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
