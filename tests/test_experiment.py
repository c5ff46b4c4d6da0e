"""The main job end to end: quick convergence on the default scene, run folder, CLI errors."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from nerfvol import config as C
from nerfvol import native
from nerfvol.experiment import run

ROOT = Path(__file__).resolve().parents[1]


def _quick(cache, *overrides):
    """configs/quick.toml on the default scene, its dataset in the shared ``cache``."""
    cfg = C.load(ROOT / "configs/quick.toml", [f"scene.cache_dir={json.dumps(cache)}", *overrides])
    scene = json.dumps(str(ROOT / "synthetic_scenes/default.toml"))
    return C.apply_overrides(cfg, [f"scene.file={scene}"])


@pytest.mark.slow
@pytest.mark.convergence
def test_quick_config_converges_on_default_scene(tmp_path, dataset_cache):
    """configs/quick.toml: 32 x 32 render of the default scene, fixed seed, 400 steps.

    Measured here: ~27 dB test PSNR, depth RMSE ~0.2 (world units; the scene is ~2.5 across).
    Asserted with margin: >= 25 dB, depth RMSE < 0.35, opacity RMSE < 0.12, loss falls 5x.
    """
    cfg = _quick(dataset_cache, "train.steps=400", "eval.gif_frames=4")
    out = run(cfg, run_dir=tmp_path / "run", progress=False, log=lambda *_: None)
    assert out["steps"] == 400
    assert out["test_psnr"] >= 25.0, out
    assert out["depth_rmse"] < 0.35 and out["opacity_rmse"] < 0.12, out
    lines = [json.loads(l) for l in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    losses = [l["loss"] for l in lines if "loss" in l]
    assert losses[-1] < losses[0] / 5
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    for key in ("test_psnr", "test_ssim", "depth_rmse", "opacity_rmse", "train_seconds", "steps"):
        assert key in saved
    assert saved["derived"]["viewdirs"] is False and saved["derived"]["use_box_bounds"] is True
    assert saved["composite_kernel"]["in_use"] is native.enabled()  # what was decided, recorded
    names = {p.name for p in (tmp_path / "run").iterdir()}
    assert {
        "config.toml",
        "summary.png",
        "test_000.png",
        "depth_000.png",
        "orbit.gif",
        "checkpoints",
    } <= names
    assert C.load(tmp_path / "run" / "config.toml") == cfg  # the resolved config round-trips


@pytest.mark.slow
def test_reusing_a_run_folder_and_resume_checks(tmp_path, dataset_cache):
    base = _quick(dataset_cache, "train.steps=12", "train.checkpoint_every=4", "eval.gif_frames=0")
    quiet = {"progress": False, "write_images": False, "log": lambda *_: None}
    run_dir = tmp_path / "run"
    run(base, run_dir=run_dir, **quiet)
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == [
        "step_000000008.npz",
        "step_000000012.npz",
    ]
    # A fresh, shorter run in the same folder starts from an empty checkpoints/ folder.
    run(C.apply_overrides(base, ["train.steps=5"]), run_dir=run_dir, **quiet)
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == [
        "step_000000004.npz",
        "step_000000005.npz",
    ]
    # Resuming with another model is refused before anything in the folder changes.
    before = (run_dir / "config.toml").read_text()
    with pytest.raises(C.ConfigError, match="field.width"):
        run(
            C.apply_overrides(base, ["train.steps=8", "field.width=16"]),
            run_dir=run_dir,
            resume=True,
            **quiet,
        )
    assert (run_dir / "config.toml").read_text() == before
    # [loss] distortion = "auto" compares as what it decides on the data (0: the default
    # scene has part-transparent pixels), so a run trained with 0 (before "auto" was the
    # default) resumes under "auto", and a run trained under "auto" resumes with 0 but not
    # with another weight.
    assert base.loss.distortion == "auto"
    with pytest.raises(C.ConfigError, match="loss.distortion"):
        run(C.apply_overrides(base, ["train.steps=8", "loss.distortion=0.01"]), run_dir=run_dir,
            resume=True, **quiet)  # fmt: skip
    zero = C.apply_overrides(base, ["loss.distortion=0"])
    out = run(C.apply_overrides(zero, ["train.steps=8"]), run_dir=run_dir, resume=True, **quiet)
    assert out["steps"] == 8 and out["derived"]["loss_distortion"] == 0.0
    out = run(C.apply_overrides(base, ["train.steps=10"]), run_dir=run_dir, resume=True, **quiet)
    assert out["steps"] == 10


def _cli(*args):
    return subprocess.run(
        [sys.executable, str(ROOT / "scripts/train.py"), "--no-progress", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )


@pytest.mark.slow
def test_cli_bad_key_is_one_line_error():
    p = _cli("--set", "sampling.num_fien=3")
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "did you mean 'num_fine'" in p.stderr


@pytest.mark.slow
def test_cli_missing_scene_and_config(tmp_path):
    p = _cli("--set", 'scene.file="nope/missing.toml"')
    assert p.returncode == 2 and "missing.toml" in p.stderr and p.stderr.strip().count("\n") == 0
    p = _cli("--config", str(tmp_path / "none.toml"))
    assert p.returncode == 2 and "not found" in p.stderr
    p = _cli("--resume", str(tmp_path))
    assert p.returncode == 2 and "config.toml" in p.stderr
