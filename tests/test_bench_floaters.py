"""scripts/bench_floaters.py --quick: the whole path (train, metrics, mesh, json, md, png)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_bench_floaters_quick_writes_every_metric(tmp_path):
    out = tmp_path / "bench"
    cmd = [
        sys.executable,
        str(ROOT / "scripts/bench_floaters.py"),
        "--quick",
        "--variants", "baseline", "combined",
        "--out", str(out),
        "--runs", str(tmp_path / "runs"),
        "--cache-dir", str(tmp_path / "cache"),
    ]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, cwd=ROOT, timeout=1800)
    result = json.loads((out / "floaters.json").read_text())
    sys.path.insert(0, str(ROOT / "scripts"))
    import harness

    assert harness.check_meta(result["meta"], fresh=True) == []
    assert result["meta"]["benchmark"] == "floaters" and result["meta"]["quick"] is True
    rows = {r["variant"]: r for r in result["rows"]}
    assert set(rows) == {"baseline", "combined"}
    for r in rows.values():
        assert r["steps"] == 20
        fl = r["floater_opacity"]
        assert 0.0 <= fl["mean"] <= fl["p99"] <= fl["max"] <= 1.0
        assert 0.0 <= r["empty_space_mass"] <= 1.0
        assert r["depth_rmse_opaque"] is not None and r["depth_rmse_clear"] is not None
    assert (out / "floaters.md").is_file() and (out / "floaters.png").is_file()
