"""The persistent compilation cache (nerfvol.compile_cache) and the fixed costs in metrics.json.

The main test trains a small config twice, each run a fresh ``scripts/train.py`` process on
two host devices (a multi-device mesh: where ``custom_partitioning`` used to give the training
step a new cache key in every process), and asserts that the second run compiles nothing:
every program it asked the cache for was served from it (jax.monitoring's counts, written
to metrics.json), and the cache folder holds exactly the entries the first run wrote, the
training step's among them.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from nerfvol import compile_cache

ROOT = Path(__file__).resolve().parents[1]
SMALL = [
    "train.steps=4",
    "train.log_every=1",
    "train.eval_every=1",  # periodic evaluations (their programs) before the final one
    "train.checkpoint_every=0",
    "sampling.skip=grid",  # the occupancy grid update inside the step
    "eval.gif_frames=2",
]


def _train(tmp_path, name, env, extra=()):
    out = tmp_path / name
    cmd = [sys.executable, "scripts/train.py", "--config", "configs/quick.toml", "--out", str(out),
           "--no-progress", *(a for s in [*SMALL, *extra] for a in ("--set", s))]  # fmt: skip
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-4000:]
    return json.loads((out / "metrics.json").read_text())


def _entries(folder: Path) -> set[str]:
    return {p.name for p in folder.iterdir() if p.name.endswith("-cache")}


@pytest.mark.slow
def test_second_run_compiles_nothing(tmp_path):
    folder = tmp_path / "xla"
    env = dict(os.environ, NERFVOL_COMPILE_CACHE=str(folder), NERFVOL_HOST_DEVICES="2")
    first = _train(tmp_path, "first", env)
    cold = first["compile_cache"]
    assert cold["dir"] == str(folder)
    assert cold["requests"] > 10 and cold["misses"] == cold["requests"], cold
    written = _entries(folder)
    assert any(n.startswith("jit_step-") for n in written), sorted(written)
    assert any(n.startswith("jit_render_chunks-") for n in written), sorted(written)

    second = _train(tmp_path, "second", env)
    warm = second["compile_cache"]
    assert warm["requests"] == cold["requests"], (cold, warm)  # the same programs
    assert warm["misses"] == 0 and warm["hits"] == warm["requests"], warm
    assert _entries(folder) == written  # nothing compiled and written again
    assert second["test_psnr"] == first["test_psnr"]  # the cached programs compute the same

    # The fixed costs beside train_seconds (item 1 of issue 28): the kernel was built before
    # (build_seconds 0), the first step's compile is its time less a warm step's, and
    # time_to_psnr_compiled counts from the end of the first step.
    for m in (first, second):
        assert m["build_seconds"] == 0.0 and m["composite_kernel"]["in_use"]
        assert 0 <= m["compile_seconds"]["step"] < m["first_step_seconds"] <= m["train_seconds"]
        assert m["compile_seconds"]["evaluation"] is not None
        assert set(m["time_to_psnr_compiled"]) == set(m["time_to_psnr"])
        for k, t in m["time_to_psnr"].items():
            c = m["time_to_psnr_compiled"][k]
            assert (t is None) == (c is None)
            if t is not None:
                assert abs((t - c) - m["first_step_seconds"]) < 1e-9


@pytest.mark.slow
def test_opt_out_by_config_wins_over_a_folder(tmp_path):
    """``train.compile_cache = false`` turns the cache off for the run even where the
    environment names a folder: nothing is asked of it, nothing written. (The environment's
    own off values are :func:`test_folder_choice`'s: the same ``_choose`` this run goes
    through.)"""
    folder = tmp_path / "xla"
    env = dict(os.environ, NERFVOL_COMPILE_CACHE=str(folder))
    extra = [
        "train.steps=1",
        "train.eval_every=0",
        "eval.gif_frames=0",
        "train.compile_cache=false",
    ]
    m = _train(tmp_path, "run", env, extra)
    assert m["compile_cache"]["dir"] is None and m["compile_cache"]["requests"] == 0
    assert m["compile_cache"]["source"] == "off: train.compile_cache = false"
    assert not folder.exists() or not _entries(folder)


def test_folder_choice(monkeypatch, tmp_path):
    """``NERFVOL_COMPILE_CACHE``: off values, on values (nerfvol's per-CPU folder next to the
    kernel), or a folder; the config flag turns it off too."""
    monkeypatch.setenv("NERFVOL_CACHE", str(tmp_path))
    for raw in ("0", "off", "False", "no"):
        monkeypatch.setenv(compile_cache.ENV, raw)
        assert compile_cache._choose(True)[0] is None
    for raw in ("", "1", "on", "auto"):
        monkeypatch.setenv(compile_cache.ENV, raw)
        path = compile_cache._choose(True)[0]
        assert path == str(compile_cache.directory())
        assert Path(path).parent == tmp_path and Path(path).name.startswith("xla-")
        assert compile_cache._choose(False)[0] is None
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "mine"))
    assert compile_cache._choose(True) == (str(tmp_path / "mine"), f"{compile_cache.ENV}={tmp_path / 'mine'}")  # fmt: skip


@pytest.mark.parametrize(
    "setting",
    [{"JAX_COMPILATION_CACHE_DIR": "{tmp}/jax"}, {"JAX_ENABLE_COMPILATION_CACHE": "false"}],
)
@pytest.mark.slow
def test_enable_defers_to_the_users_own_cache_setting(tmp_path, setting):
    """A cache folder (or off) chosen in the user's environment wins over nerfvol's, and
    ``enable`` returns at once (it once waited on its own lock here, forever)."""
    env = {**os.environ, **{k: v.format(tmp=tmp_path) for k, v in setting.items()}}
    code = "from nerfvol import compile_cache as c; import json; print(json.dumps(c.enable()))"
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=120)  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    got = json.loads(p.stdout)
    if "JAX_COMPILATION_CACHE_DIR" in setting:
        assert got["dir"] == f"{tmp_path}/jax" and got["source"].startswith("the user's")
    else:
        assert got["dir"] is None and "jax_enable_compilation_cache" in got["source"]
