"""Every benchmark script runs: its --quick mode (a subprocess, a temporary folder) writes json
that carries the one metadata block of scripts/harness.py and the markdown report.py makes of
it; every committed benchmarks/*.json carries the same block."""

import argparse
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"
# Run elsewhere or not yet on the harness (bench_adaptive: its quick mode runs in
# test_adaptive.py; bench_floaters: on the harness, its quick mode runs in
# test_bench_floaters.py, which checks its metrics; bench_mesh; bench_scale): each leaves
# this set when its quick mode runs here.
PENDING = {"adaptive", "floaters", "mesh", "scale"}
BENCHES = sorted(p.stem.removeprefix("bench_") for p in SCRIPTS.glob("bench_*.py"))


def _module(name):
    if str(SCRIPTS) not in sys.path:
        sys.path.insert(0, str(SCRIPTS))  # harness imports report as a sibling, as scripts do
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # harness's dataclass looks its module up there
    spec.loader.exec_module(mod)
    return mod


harness = _module("harness")
report = _module("report")


@pytest.mark.slow
@pytest.mark.parametrize("name", [b for b in BENCHES if b not in PENDING])
def test_quick_mode_writes_the_metadata_block_and_its_markdown(name, tmp_path):
    p = subprocess.run(
        [sys.executable, str(SCRIPTS / f"bench_{name}.py"), "--quick", "--out", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-4000:]
    data = json.loads((tmp_path / f"{name}.json").read_text())
    meta = data["meta"]
    assert harness.check_meta(meta, fresh=True) == []
    assert meta["benchmark"] == name and meta["quick"] is True
    assert meta["load_average_before"] and meta["load_average_after"] and meta["wall_seconds"] > 0
    assert "--quick" in meta["command"]
    assert name in report.MARKDOWN, f"report.py has no MARKDOWN function for {name}"
    assert (tmp_path / f"{name}.md").read_text() == report.MARKDOWN[name](data)


def test_pending_benchmarks_still_exist():
    # When a pending script adopts the harness, drop it from PENDING (its quick mode is then
    # run above).
    assert PENDING <= set(BENCHES)


@pytest.mark.parametrize("path", sorted((ROOT / "benchmarks").glob("*.json")), ids=lambda p: p.name)
def test_every_committed_json_carries_the_metadata_block(path):
    meta = json.loads(path.read_text()).get("meta")
    assert harness.check_meta(meta) == [], path.name
    assert meta["benchmark"] == path.stem
    assert meta["quick"] is not True, "a --quick smoke run is not a measurement to commit"


def test_a_quick_run_never_writes_to_benchmarks(tmp_path):
    with pytest.raises(SystemExit, match="--quick never writes to benchmarks/"):
        harness.begin("x", argparse.Namespace(quick=True, out=ROOT / "benchmarks"))
    run = harness.begin("x", argparse.Namespace(quick=True, out=None))
    assert run.out.is_dir() and run.out.resolve() != (ROOT / "benchmarks").resolve()
    run.out.rmdir()
    assert harness.begin("x", argparse.Namespace(quick=False, out=None)).out == ROOT / "benchmarks"


def test_check_meta_names_what_is_wrong():
    meta = dict.fromkeys(harness.META_FIELDS)
    meta.update(schema=harness.SCHEMA, benchmark="x", quick=False, not_recorded=["date"])
    problems = harness.check_meta(meta)
    assert any("not_recorded" in p for p in problems)  # other nulls are not named
    meta["not_recorded"] = [k for k, v in meta.items() if v is None]
    assert harness.check_meta(meta) == []
    assert any("fresh run" in p for p in harness.check_meta(meta, fresh=True))
    assert harness.check_meta({**meta, "load": 1}) == ["unknown field load"]
    del meta["date"]
    assert harness.check_meta(meta) == ["missing date"]
    assert harness.check_meta("x86_64, 2 cores") == ["meta is str, not a dict"]


def test_time_variants_warms_up_then_interleaves_rotated_rounds():
    calls = []
    variants = {k: (lambda k=k: calls.append(k)) for k in "abc"}
    times = harness.time_variants(variants, rounds=3, warmup=2)
    assert calls[:6] == list("aabbcc")  # warm-up (compiles) first, each variant in turn
    assert calls[6:] == list("abcbcacab")  # one call each per round, order rotated
    assert set(times) == set("abc") and all(t >= 0 for t in times.values())
    with pytest.raises(ValueError, match="rounds and warmup"):
        harness.time_variants(variants, rounds=0)


def test_stepper_carries_the_donated_state_on():
    def step(state, data):
        return state + data, {"state": state}

    call = harness.stepper(step, 0, 2)
    assert [call()["state"] for _ in range(3)] == [0, 2, 4]


def test_train_curve_takes_steps_or_seconds_exactly_one():
    with pytest.raises(ValueError, match="exactly one"):
        harness.train_curve(None, None)
    with pytest.raises(ValueError, match="exactly one"):
        harness.train_curve(None, None, steps=5, seconds=1.0)
