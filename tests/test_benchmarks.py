"""Every benchmark script runs: its --quick mode (a subprocess, a temporary folder) writes json
that carries the one metadata block of scripts/harness.py and the markdown report.py makes of
it; every committed benchmarks/*.json carries the same block."""

import argparse
import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"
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


def _numbers(x):
    """Every number in a json value (bools excluded)."""
    if isinstance(x, dict):
        x = list(x.values())
    if isinstance(x, list):
        return [n for v in x for n in _numbers(v)]
    return [x] if isinstance(x, int | float) and not isinstance(x, bool) else []


def _adaptive(data, out):
    rows = [r for r in data["results"] if "tol" in r]
    assert rows and all(r["scene"] == "shell" for r in rows)
    assert all(0.0 <= r["within_tol"] <= 1.0 for r in rows)
    assert all(r["wrong_unflagged"] == 0.0 for r in rows)
    assert data["settings"]["rays_per_scene"] == 48 and data["trained"] is None
    assert (out / "adaptive.png").is_file()


def _floaters(data, out):
    rows = {r["variant"]: r for r in data["rows"]}
    assert set(rows) == {"color", "random_background"}
    for r in rows.values():
        extra = {"sealed_points", "kept_cavities", "hidden_faces"}
        assert r["mesh_as_is"].keys() - extra == r["mesh"].keys() - extra  # both, or neither
        if "error" not in r["mesh"]:  # as exported: sealed, the unseen faces counted
            assert r["mesh"]["hidden_faces"] >= 0 and "hidden_faces" not in r["mesh_as_is"]
        assert r["scene"] == "default" and r["steps"] == 20
        fl = r["floater_opacity"]
        assert 0.0 <= fl["mean"] <= fl["p99"] <= fl["max"] <= 1.0
        assert 0.0 <= r["empty_space_mass"] <= 1.0
        splits = ("depth_rmse_opaque", "depth_rmse_clear", "depth_rmse_edge", "depth_rmse_off_edge")
        assert all(r[k] is not None for k in splits), r
    (t,) = data["step_time"]  # the variants' steps timed side by side, against the colour loss
    assert t["scene"] == "default" and t["rounds"] == 3  # --quick's rounds, on default only
    assert t["size"] == "16 x 16" and t["views"] > 0
    assert t["step_ms"].keys() == t["vs_color"].keys() == {"color", "random_background"}
    assert all(math.isfinite(v) and v > 0 for v in t["step_ms"].values())
    ratio = t["step_ms"]["random_background"] / t["step_ms"]["color"]
    assert t["vs_color"]["random_background"] == pytest.approx(ratio)
    assert data["meta"]["timing"].startswith("harness.time_variants")
    assert (out / "floaters.png").is_file()


def _mesh(data, out):
    assert (data["resolution"], data["num_surface_samples"]) == (32, 2000)
    assert 0 < data["spacing"] < 0.2
    levels = ("default", "opacity_0.5", "half_min_sigma")
    keys = [(r["scene"], r["field"], r["level_name"]) for r in data["rows"]]
    want = [("default", f, lv) for f in ("exact", "trained") for lv in levels]
    kept = [("default", f"trained_keep_{k}", "default") for k in ("hidden", "cavities")]
    assert keys == [*want, *kept]
    trained = {r["field"]: r for r in data["rows"] if r["level_name"] == "default"}
    if "error" not in trained["trained"]:  # export_mesh.py's mesh: culled, sealed, hidden
        assert {"sealed_points", "culled_points", "hidden_faces"} <= trained["trained"].keys()
        assert "hidden_faces" not in trained["trained_keep_hidden"]
        assert trained["trained"]["num_faces"] <= trained["trained_keep_hidden"]["num_faces"]
    for r in data["rows"]:
        assert r["level"] > 0
        if r["field"] == "exact" or "error" not in r:  # the exact field reaches every level
            assert r["num_vertices"] > 0 and r["num_faces"] > 0
            for k in ("vertex_to_surface", "surface_to_mesh"):
                assert 0 <= r[k]["mean"] < 1 and r[k]["mean_cells"] * r["spacing"] == (
                    pytest.approx(r[k]["mean"])
                )
            # the training views see most of the default scene's surface, not all of it
            assert 0.5 < r["seen_share"] < 1 and "p95_cells" in r["seen_vertex_to_surface"]
    for f in ("exact", "trained"):  # log(2) / l above -log(0.9) / l, reached or not
        lv = {r["level_name"]: r["level"] for r in data["rows"] if r["field"] == f}
        assert lv["opacity_0.5"] == pytest.approx(lv["default"] * math.log(2) / -math.log(0.9))
    (trained,) = data["trained"].values()
    assert trained["steps"] == 20 and 5 < trained["test_psnr"] < 60
    assert (out / "mesh.png").is_file()


def _scale(data, out):
    assert data["budget_s"] == 1.0 and data["views"] == {"train": 4, "test": 2}
    assert data["devices"] == [] and len(data["rows"]) == 1
    r = data["rows"][0]
    assert (r["scene"], r["size"], r["views"]) == ("default", 32, {"train": 4, "test": 2})
    assert r["training_rays"] == 4 * 32 * 32 and r["steps"] > 0 and r["steps_per_s"] > 0
    assert 0 < r["rss_after_data_MB"] <= r["peak_rss_MB"] and r["dataset_seconds"] > 0
    assert set(r["time_to_psnr"]) == {"25", "30"} and 5 < r["final_psnr"] < 60
    assert r["final_eval_seconds"] > 0 and r["periodic_eval_seconds"] > 0
    assert r["grid"]["grid_levels"] >= 1 and len(r["load_before"]) == 3
    steps = data["steps"]["default"]  # the step at each size, one process
    assert set(steps) == {"16", "32"} and steps["16"]["ratio_to_smallest"] == 1.0
    assert all(0 < s["min_ms"] <= s["median_ms"] for s in steps.values())
    assert steps["32"]["ratio_to_smallest"] == pytest.approx(
        steps["32"]["median_ms"] / steps["16"]["median_ms"]
    )


def _views(data, out):
    rows = data["rows"]
    assert data["scene"] == "default" and [r["train_views"] for r in rows] == [4, 8]
    assert all(r["steps"] == 20 and r["grid_sized_by_data"] for r in rows)
    assert all(r["overrides"] == [] and r["lr"] == 4e-2 and r["seed"] == 0 for r in rows)
    assert rows[0]["test_views"] == rows[1]["test_views"] == 2  # one test set for every count
    assert all(r["image_size"] == [16, 16] and r["dataset_render_seconds"] > 0 for r in rows)
    for r in rows:
        assert r["depth_rmse_edge"] is not None and r["depth_rmse_off_edge"] is not None
        assert 0 < r["depth_rmse"] and 5 < r["test_psnr"] < 60 and r["steps_per_s"] > 0
    (t,) = data["step_time"]  # the smallest and the largest data, timed side by side
    assert (t["config"], t["size"], t["rounds"]) == ("default.toml", "16 x 16", 3)
    assert t["step_ms"].keys() == {"4 views", "8 views"}
    assert all(math.isfinite(v) and v > 0 for v in t["step_ms"].values())
    assert (out / "views.md").is_file()


# What a quick run needs besides --quick --out (its runs and datasets kept in tmp_path), and
# what its json must hold. Each script runs in its own process: each configures its devices
# before jax starts (bench_adaptive one device, the others all), and the metadata block
# records the script's own command line.
EXTRA_ARGS = {
    "floaters": ["--runs", "{tmp}/runs", "--cache-dir", "{tmp}/cache"],
    "mesh": ["--runs", "{tmp}/runs", "--cache-dir", "{tmp}/cache"],
    "scale": ["--cache", "{tmp}/cache"],
    "views": ["--runs", "{tmp}/runs", "--cache-dir", "{tmp}/cache"],
}
CONTENT = {
    "adaptive": _adaptive,
    "floaters": _floaters,
    "mesh": _mesh,
    "scale": _scale,
    "views": _views,
}


@pytest.mark.slow
@pytest.mark.parametrize("name", BENCHES)
def test_quick_mode_writes_the_metadata_block_and_its_markdown(name, tmp_path):
    out = tmp_path / "out"
    extra = [a.format(tmp=tmp_path) for a in EXTRA_ARGS.get(name, [])]
    p = subprocess.run(
        [sys.executable, str(SCRIPTS / f"bench_{name}.py"), "--quick", "--out", str(out), *extra],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-4000:]
    data = json.loads((out / f"{name}.json").read_text())
    meta = data["meta"]
    assert harness.check_meta(meta, fresh=True) == []
    assert meta["benchmark"] == name and meta["quick"] is True
    assert meta["load_average_before"] and meta["load_average_after"] and meta["wall_seconds"] > 0
    assert "--quick" in meta["command"]
    assert name in report.MARKDOWN, f"report.py has no MARKDOWN function for {name}"
    assert (out / f"{name}.md").read_text() == report.MARKDOWN[name](data)
    body = {k: v for k, v in data.items() if k != "meta"}
    assert all(math.isfinite(x) for x in _numbers(body)), f"{name}.json has a non-finite number"
    if name in CONTENT:
        CONTENT[name](data, out)


def test_content_checks_name_existing_benchmarks():
    # A benchmark added without one still runs above (metadata, markdown, finite numbers).
    assert set(CONTENT) <= set(BENCHES) and set(EXTRA_ARGS) <= set(BENCHES)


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
