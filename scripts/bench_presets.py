"""The shipped configs, each trained as a user runs it: ``scripts/train.py --config FILE``.

    python scripts/bench_presets.py                  # default, default without skipping,
                                                     # fast, balanced, accurate
    python scripts/bench_presets.py --only fast      # a subset

Each run is a fresh ``scripts/train.py`` process (its own host devices, dataset cache shared),
one after another; its ``metrics.json`` (test PSNR, SSIM, depth RMSE, steps, training time,
time to 25 / 30 / 35 dB, how the times were measured) is collected into
benchmarks/presets.json, with the 1-minute load average before and after each run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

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


def run_one(name: str, args: list[str], tmp: Path) -> dict:
    out = tmp / name.replace(" ", "_")
    load = os.getloadavg()[0]
    p = subprocess.run(
        [sys.executable, str(ROOT / "scripts/train.py"), *args, "--out", str(out), "--no-progress"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    if p.returncode:
        raise RuntimeError(f"{name}: train.py exited {p.returncode}:\n{p.stderr[-2000:]}")
    m = json.loads((out / "metrics.json").read_text())
    rec = {k: m[k] for k in KEYS if k in m}
    rec.update(args=args, load_average_1min_before=load, load_average_1min_after=os.getloadavg()[0])
    print(f"{name:26s} {rec['test_psnr']:.2f} dB in {rec['train_seconds']:.0f} s", flush=True)
    return rec


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", nargs="*", choices=list(RUNS), help="runs to do")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks")
    a = ap.parse_args(argv)
    names = a.only or list(RUNS)
    with tempfile.TemporaryDirectory() as d:
        runs = {n: run_one(n, RUNS[n], Path(d)) for n in names}
    result = {
        "runs": runs,
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform()},
    }
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "presets.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {a.out / 'presets.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
