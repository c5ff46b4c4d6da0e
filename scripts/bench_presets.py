"""The shipped configs, each trained as a user runs it: ``scripts/train.py --config FILE``.

    python scripts/bench_presets.py                  # default, default without skipping,
                                                     # fast, balanced, accurate
    python scripts/bench_presets.py --only fast      # a subset
    python scripts/bench_presets.py --quick          # configs/quick.toml, 5 steps (seconds)

Each run is a fresh ``scripts/train.py`` process (its own host devices, dataset cache shared),
one after another; its ``metrics.json`` (test PSNR, SSIM, depth RMSE, steps, training time,
time to 25 / 30 / 35 dB, how the times were measured) is collected into
benchmarks/presets.json (and benchmarks/presets.md, scripts/report.py), with the 1-minute load
average before and after each run beside the metadata block's.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import harness

from nerfvol import devices

devices.configure()  # the metadata block then sees the host devices train.py will use

RUNS = {  # name -> train.py arguments
    "default": ["--config", "configs/default.toml"],
    "default without skipping": [
        "--config",
        "configs/default.toml",
        "--set",
        "sampling.skip=none",
    ],
    "fast": ["--config", "configs/fast.toml"],
    "balanced": ["--config", "configs/balanced.toml"],
    "accurate": ["--config", "configs/accurate.toml"],
}
QUICK = {  # the smoke run: the quick config, 5 steps on 16 x 16 views
    "quick (smoke run)": [
        "--config",
        "configs/quick.toml",
        *("--set", "train.steps=5", "--set", "eval.gif_frames=0"),
        *(a for o in harness.quick_data_overrides() for a in ("--set", o)),
    ]
}
KEYS = (
    "test_psnr",
    "test_ssim",
    "depth_rmse",
    "steps",
    "train_seconds",
    "wall_seconds",
    "time_to_psnr",
    "samples_per_ray",
    "num_params",
    "derived",
    "timing",
)


def run_one(name: str, args: list[str], tmp: Path, env: dict | None = None) -> dict:
    """One fresh ``scripts/train.py`` run (``env``: variables set for it) and its metrics."""
    out = tmp / name.replace(" ", "_")
    load = os.getloadavg()[0]
    p = subprocess.run(
        [sys.executable, str(ROOT / "scripts/train.py"), *args, "--out", str(out), "--no-progress"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=None if env is None else {**os.environ, **env},
    )
    if p.returncode:
        raise RuntimeError(f"{name}: train.py exited {p.returncode}:\n{p.stderr[-2000:]}")
    m = json.loads((out / "metrics.json").read_text())
    rec = {k: m[k] for k in KEYS if k in m}
    rec.update(args=args, load_average_1min_before=load, load_average_1min_after=os.getloadavg()[0])
    print(f"{name:26s} {rec['test_psnr']:.2f} dB in {rec['train_seconds']:.0f} s", flush=True)
    return rec


def main(argv=None) -> int:
    ap = harness.parser(__doc__)
    ap.add_argument("--only", nargs="*", choices=list(RUNS), help="runs to do")
    a = ap.parse_args(argv)
    runs = QUICK if a.quick else {n: RUNS[n] for n in a.only or RUNS}
    run = harness.begin("presets", a)
    with tempfile.TemporaryDirectory() as d:
        result = {"runs": {n: run_one(n, args, Path(d)) for n, args in runs.items()}}
    harness.write(run, result, timing="each run's metrics.json (train.fit's training seconds)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
