"""Training on a Blender-format folder (``[data] path`` / ``--data DIR``), not a scene file.

- a tiny hand-made fixture (``tests/fixtures/blender_quirks``) with the public format's quirks:
  no extension in ``file_path``, RGBA images, ``camera_angle_x`` as the only intrinsic, 4 x 4
  ``transform_matrix`` whose rotation carries a scale; its pixels and poses are defined here
  (``pattern``, ``EYES``, ``SCALES``) and the reader is checked against those definitions;
- parity: one rendered dataset trained as the scene-driven run and as an external folder with
  every nerfvol extra removed (no meta.json, no .npz, no bounds/background entries): the
  same config gives the same test PSNR (within 0.3 dB);
- bad folders give one-line errors (and ``scripts/train.py`` exits 2 with one line).

Rewrite the fixture (only if its definition here changes): ``python tests/test_blender.py``.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import shutil
import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from nerfvol import config as C
from nerfvol import data, native
from nerfvol.data import DatasetError, open_folder, read_split
from nerfvol.experiment import check_resumable, load_folder, run
from nerfvol.rays import camera_rays, look_at, rays_through

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests/fixtures/blender_quirks"

# ----------------------------------------------------------------------------- the fixture

SIZE = 8  # every image is SIZE x SIZE
FOV_X = 0.6911112070083618  # the NeRF synthetic scenes' camera_angle_x
EYES = {"train": [(3.0, 0.5, 1.0), (-0.5, 3.0, 1.5)], "test": [(2.0, -2.0, 1.0)]}
SCALES = {"train": [(2.0, 2.0, 2.0), (1.0, 0.5, 3.0)], "test": [(1.0, 1.0, 1.0)]}
FILE_PATHS = {"train": ["./train/r_0", "train/r_1"], "test": ["./test/r_0.png"]}


def pattern(split: str, k: int) -> np.ndarray:
    """uint8 pixels of image ``k`` of ``split``: RGBA (alpha ramp 3..255) for train, RGB for test."""
    j, i = np.mgrid[0:SIZE, 0:SIZE]
    if k == 1:
        j, i = i, j
    r, g = 30 * i + 5, 30 * j + 10
    if split == "test":
        return np.stack([r, g, np.full_like(r, 99)], -1).astype(np.uint8)
    return np.stack([r, g, np.full_like(r, 200), 36 * i + 3], -1).astype(np.uint8)


def true_pose(split: str, k: int) -> np.ndarray:
    return look_at(EYES[split][k], (0.0, 0.0, 0.0))


def write_fixture(root: Path) -> None:
    for split in ("train", "test"):
        frames = []
        for k, rel in enumerate(FILE_PATHS[split]):
            m = true_pose(split, k)
            m[:3, :3] *= np.asarray(SCALES[split][k])  # Blender's T R S: scaled columns
            path = root / (rel if rel.endswith(".png") else rel + ".png")
            path.parent.mkdir(parents=True, exist_ok=True)
            iio.imwrite(path, pattern(split, k))
            frames.append({"file_path": rel, "transform_matrix": m.tolist()})
        doc = {"camera_angle_x": FOV_X, "frames": frames}
        (root / f"transforms_{split}.json").write_text(json.dumps(doc, indent=1))


def composited(split: str, k: int, background=(1.0, 1.0, 1.0)) -> np.ndarray:
    """The expected float image: ``rgb a + background (1 - a)`` from the definition."""
    p = pattern(split, k).astype(np.float64) / 255.0
    if p.shape[-1] == 3:
        return p
    a = p[..., 3:]
    return p[..., :3] * a + np.asarray(background) * (1.0 - a)


def test_committed_fixture_is_the_documented_one():
    """The files under tests/fixtures are what ``write_fixture`` writes (pixels exactly)."""
    for split in ("train", "test"):
        doc = json.loads((FIXTURE / f"transforms_{split}.json").read_text())
        assert set(doc) == {"camera_angle_x", "frames"}  # camera_angle_x is the only intrinsic
        assert [f["file_path"] for f in doc["frames"]] == FILE_PATHS[split]
        for k, rel in enumerate(FILE_PATHS[split]):
            img = iio.imread(FIXTURE / (rel if rel.endswith(".png") else rel + ".png"))
            np.testing.assert_array_equal(img, pattern(split, k))
            m = np.asarray(doc["frames"][k]["transform_matrix"])
            np.testing.assert_allclose(np.linalg.norm(m[:3, :3], axis=0), SCALES[split][k])
    assert not (FIXTURE / "transforms_val.json").exists()  # a missing val split is fine
    assert sum(p.stat().st_size for p in FIXTURE.rglob("*") if p.is_file()) < 8000


def test_fixture_reads_with_every_quirk():
    train = read_split(FIXTURE, "train")  # default background: white
    assert train.images.shape == (2, SIZE, SIZE, 3) and train.color is None
    for k in range(2):
        np.testing.assert_allclose(train.images[k], composited("train", k), atol=1e-6)
        # The scale is removed from the pose: exactly the unscaled camera's rays.
        np.testing.assert_allclose(train.poses[k], true_pose("train", k), atol=1e-6)
        r = train.poses[k, :3, :3].astype(np.float64)
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-6)
    assert train.camera.fov_x == pytest.approx(FOV_X) and train.camera.width == SIZE
    blue = read_split(FIXTURE, "train", background=(0.0, 0.0, 1.0))
    np.testing.assert_allclose(blue.images[1], composited("train", 1, (0, 0, 1)), atol=1e-6)
    test = read_split(FIXTURE, "test", background=(0.0, 0.0, 1.0))  # RGB: used as it is
    np.testing.assert_allclose(test.images[0], composited("test", 0), atol=1e-6)
    # RGBA keeps its alpha channel (what random backgrounds recomposite with); RGB has none.
    for k in range(2):
        np.testing.assert_allclose(train.alpha[k], pattern("train", k)[..., 3] / 255.0, atol=1e-7)
    assert data.training_alphas(train) is train.alpha
    assert test.alpha is None and data.training_alphas(test) is None
    rays = camera_rays(test.camera, test.poses[0])
    ref = camera_rays(test.camera, true_pose("test", 0).astype(np.float32))
    np.testing.assert_allclose(rays.directions, ref.directions, atol=1e-6)


def test_fixture_downscale_is_the_block_mean():
    k = 2
    half = read_split(FIXTURE, "train", downscale=k)
    full = composited("train", 0)
    expect = full.reshape(SIZE // k, k, SIZE // k, k, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(half.images[0], expect, atol=1e-6)
    alpha = pattern("train", 0)[..., 3] / 255.0
    np.testing.assert_allclose(
        half.alpha[0], alpha.reshape(SIZE // k, k, SIZE // k, k).mean(axis=(1, 3)), atol=1e-6
    )
    assert (half.camera.width, half.camera.height) == (SIZE // k, SIZE // k)
    assert half.camera.fov_x == pytest.approx(FOV_X)  # same view, fewer pixels
    # Pixel (j, i) of the small image is the block whose centre is (k (i + 1/2), k (j + 1/2))
    # in the full image: the same ray.
    full_cam = read_split(FIXTURE, "train").camera
    small = camera_rays(half.camera, half.poses[0]).directions
    uv = (np.stack(np.meshgrid(np.arange(SIZE // k), np.arange(SIZE // k)), -1) + 0.5) * k
    big = rays_through(full_cam, half.poses[0], uv.astype(np.float32)).directions
    np.testing.assert_allclose(small, big, atol=1e-6)


def test_fixture_as_a_folder_uses_camera_bounds_and_config_defaults():
    scene, train, test = open_folder(FIXTURE)
    assert scene.sources["bounds"].startswith("cameras")
    assert scene.sources["background"] == "white" and scene.background == (1.0, 1.0, 1.0)
    assert scene.requirements.isotropic is False  # captured data: keep the view branch
    assert scene.views == {"train": 2, "test": 1}
    lo, hi = map(np.asarray, scene.bounds)
    assert np.all(lo < 0) and np.all(hi > 0)  # both cameras look at the origin
    np.testing.assert_array_equal(train.color, train.images)
    assert test.depth is None and test.opacity is None


def test_rgba_folder_trains_random_backgrounds_from_its_alpha():
    """The default loss on the RGBA fixture: random backgrounds recomposited with the images'
    own alpha (no warning, the term is there, the training rays carry the alpha)."""
    import warnings

    from nerfvol import losses
    from nerfvol import train as T
    from nerfvol.resolve import resolve

    scene, train, _ = open_folder(FIXTURE)
    cfg = C.apply_overrides(C.Config(), [f"data.path={json.dumps(str(FIXTURE))}"])
    renderer, _ = resolve(cfg, scene)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "the training data has no alpha"
        loss = losses.from_config(T.training_loss_config(cfg, train), renderer.num_fine > 0)
    assert [(n, w) for n, w, _ in loss.terms] == [("mse", 0.0), ("random_background", 1.0)]
    assert data.training_alphas(train) is train.alpha and train.alpha.shape == (2, SIZE, SIZE)


# ----------------------------------------------------------------------------- bad folders


def _broken(tmp_path, how: str) -> Path:
    root = tmp_path / how
    shutil.copytree(FIXTURE, root)
    jtrain = root / "transforms_train.json"
    doc = json.loads(jtrain.read_text())
    if how == "missing_train":
        jtrain.unlink()
    elif how == "missing_test":
        (root / "transforms_test.json").unlink()
    elif how == "wrong_size":
        iio.imwrite(root / "train/r_1.png", pattern("train", 1)[:6])
    elif how == "nan_pose":
        doc["frames"][1]["transform_matrix"][0][3] = float("nan")
        jtrain.write_text(json.dumps(doc))  # json writes NaN, as some exporters do
    elif how == "zero_images":
        doc["frames"] = []
        jtrain.write_text(json.dumps(doc))
    elif how == "sheared_pose":
        doc["frames"][0]["transform_matrix"][0][1] += 0.5
        jtrain.write_text(json.dumps(doc))
    elif how == "missing_image":
        (root / "train/r_1.png").unlink()
    return root


BAD = {
    "missing_train": r"transforms_train\.json: file not found",
    "missing_test": r"transforms_test\.json: file not found",
    "wrong_size": r"r_1\.png: image is 8 x 6, the split's first image is 8 x 8",
    "nan_pose": r"transforms_train\.json: frames\[1\]\.transform_matrix .*NaN or inf",
    "zero_images": r"transforms_train\.json: 'frames' is empty \(zero images\)",
    "sheared_pose": r"frames\[0\]\.transform_matrix: .*not a rotation times per-axis scales",
    "missing_image": r"r_1\.png: image file not found \(also tried \.jpg, \.jpeg",
}


def _train_script():
    spec = importlib.util.spec_from_file_location("train_script", ROOT / "scripts/train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("how", sorted(BAD))
def test_bad_folder_is_a_one_line_error(tmp_path, how):
    root = _broken(tmp_path, how)
    with pytest.raises(DatasetError, match=BAD[how]) as e:
        open_folder(root)
    assert "\n" not in str(e.value)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = _train_script().main(["--data", str(root), "--no-progress", "--out", str(tmp_path)])
    assert code == 2
    lines = err.getvalue().strip().splitlines()  # after the kernel build's notice, if it ran
    line = "\n".join(lines[1:] if lines[0].startswith(native.BUILD_NOTICE) else lines)
    assert line.count("\n") == 0 and line.startswith("error: "), line
    assert not (tmp_path / "config.toml").exists()  # nothing written for a bad folder


def test_more_bad_inputs(tmp_path):
    with pytest.raises(
        DatasetError, match="downscale 3 does not divide .* allowed: \\[1, 2, 4, 8\\]"
    ):
        read_split(FIXTURE, "train", downscale=3)
    root = _broken(tmp_path, "w")
    doc = json.loads((root / "transforms_test.json").read_text())
    doc["w"] = 16
    (root / "transforms_test.json").write_text(json.dumps(doc))
    with pytest.raises(DatasetError, match="image is 8 x 8 but transforms_test.json says w = 16"):
        read_split(root, "test")
    with pytest.raises(DatasetError, match="dataset directory not found"):
        open_folder(tmp_path / "nope")


@pytest.mark.slow
def test_cli_exit_status_for_a_bad_folder(tmp_path):
    p = subprocess.run(
        [sys.executable, str(ROOT / "scripts/train.py"), "--no-progress", "--data", str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "transforms_train.json: file not found" in p.stderr


# ----------------------------------------------------------------------------- config


def test_data_section_validates_and_round_trips(tmp_path):
    cfg = C.apply_overrides(
        C.Config(),
        [
            'data.path="somewhere"',
            "data.background=[0, 0.5, 1]",
            "data.downscale=4",
            'data.bounds="box"',
            "data.box_min=[-1, -2, -3]",
            "data.box_max=[1, 2, 3]",
        ],
    )
    assert cfg.data.background == (0.0, 0.5, 1.0) and cfg.data.box_min == (-1.0, -2.0, -3.0)
    (tmp_path / "c.toml").write_text(C.to_toml(cfg))
    assert C.load(tmp_path / "c.toml") == cfg
    assert C.Config().data.background == "auto" and C.Config().data.path == ""
    for bad, msg in [
        ("data.background=[1, 1]", "expected a list of 3 numbers"),
        ("data.background=[2, 0, 0]", "out of range"),
        ('data.background="black"', 'allowed: \\[3 numbers\\] or "auto"'),
        ("data.downscale=0", "out of range"),
        ('data.bounds="sphere"', "not allowed"),
        ("data.isotropc=true", "did you mean 'isotropic'"),
    ]:
        with pytest.raises(C.ConfigError, match=msg):
            C.apply_overrides(C.Config(), [bad])
    path = f"data.path={json.dumps(str(FIXTURE))}"
    for extra, msg in [
        (["scene.resolution=16"], "use data.downscale"),
        (["scene.train_views=64"], "trains on the views it holds"),
        (["data.box_max=[1, 1, 1]"], 'only used with data.bounds = "box"'),
        (['data.bounds="box"', "data.box_min=[1, 0, 0]", "data.box_max=[1, 1, 1]"], "box_min < "),
    ]:
        with pytest.raises(C.ConfigError, match=msg):
            load_folder(C.apply_overrides(C.Config(), [path, *extra]))
    scene, _, _ = load_folder(
        C.apply_overrides(
            C.Config(),
            [path, 'data.bounds="box"', "data.box_min=[-1, -1, -1]", "data.box_max=[1, 1, 2]"],
        )
    )
    assert (
        scene.bounds == ((-1.0, -1.0, -1.0), (1.0, 1.0, 2.0))
        and scene.sources["bounds"] == "config"
    )


# ----------------------------------------------------------------------------- training


TINY = [
    "train.steps=300",
    "field.encoding=frequency",
    "field.width=16",
    "field.depth=2",
    "field.num_freqs=4",
    "sampling.num_samples=16",
    "train.batch_rays=256",
    "train.eval_every=0",
    "train.eval_every_seconds=0",
    "train.checkpoint_every=0",
    "eval.gif_frames=0",
    "optim.warmup_steps=20",
    "optim.lr_final=1e-3",
]
QUIET = {"progress": False, "write_images": False, "log": lambda *_: None}


def _strip_to_external(src: Path, dst: Path) -> None:
    """A copy of a nerfvol dataset with everything only nerfvol writes removed."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("*.npz", "meta.json", "scene.toml"))
    for split in ("train", "val", "test"):
        j = dst / f"transforms_{split}.json"
        doc = json.loads(j.read_text())
        doc = {"camera_angle_x": doc["camera_angle_x"], "frames": doc["frames"]}
        j.write_text(json.dumps(doc))


@pytest.mark.slow
@pytest.mark.convergence
def test_external_folder_trains_like_the_scene_file(tmp_path):
    """One render of synthetic_scenes/default.toml at 16 x 16 (32 of its orbit's training
    views, ``scene.train_views = 32``, and its 8 test views),
    trained for 300 steps at width 16 (a) from the scene file and (b) as an external folder
    stripped of every nerfvol extra, with the scene's box, background and isotropy given in
    [data]. Measured: 19.53 vs 19.58 dB (b trains on 8-bit PNGs and is scored against them, a
    on the exact floats). Asserted: within 0.3 dB. (Camera-derived bounds are another box,
    another parametrisation of the field: their PSNR differs from the scene box's by seed
    noise, measured -0.7 .. +0.65 dB over 4 seeds at 600 steps, so this test gives the box.)"""
    scene_file = ROOT / "synthetic_scenes/default.toml"
    cache = tmp_path / "cache"
    rendered = data.ensure_dataset(scene_file, cache, progress=False, resolution=16, train_views=32)
    external = tmp_path / "external"
    _strip_to_external(rendered, external)
    # The stripped folder's PNGs carry no alpha, so it trains the colour loss on its fixed
    # background; the scene file is given the same loss (its default is random backgrounds).
    base = C.apply_overrides(C.Config(), [*TINY, "loss.color=1", "loss.random_background=0"])
    scene_cfg = C.apply_overrides(
        base,
        [
            f"scene.file={json.dumps(str(scene_file))}",
            f"scene.cache_dir={json.dumps(str(cache))}",
            "scene.resolution=16",
            "scene.train_views=32",
        ],
    )
    a = run(scene_cfg, run_dir=tmp_path / "a", **QUIET)  # reuses the render above
    folder = [
        f"data.path={json.dumps(str(external))}",
        "data.background=[0.04, 0.04, 0.07]",  # the scene file's
        "data.isotropic=true",
    ]
    box = ['data.bounds="box"', "data.box_min=[-1.5, -1.5, -1.5]", "data.box_max=[1.5, 1.5, 1.5]"]
    b = run(C.apply_overrides(base, folder + box), run_dir=tmp_path / "b", **QUIET)
    assert abs(b["test_psnr"] - a["test_psnr"]) < 0.3, (a["test_psnr"], b["test_psnr"])
    assert a["test_psnr"] > 17.0
    assert a["derived"] == b["derived"]  # same box, background, no view branch
    saved = json.loads((tmp_path / "b" / "metrics.json").read_text())
    gt = saved["ground_truth"]
    assert gt["test_psnr"]["exact"] is False and "test images" in gt["test_psnr"]["against"]
    assert gt["depth_rmse"]["exact"] is None and saved["depth_rmse"] is None
    assert saved["data"]["decided_by"] == {
        "background": "config",
        "bounds": "config",
        "isotropic": "config",
    }
    assert saved["data"]["views"] == {"train": 32, "test": 8, "val": 4}
    assert a["ground_truth"]["test_psnr"]["exact"] is True
    assert a["ground_truth"]["depth_rmse"]["exact"] is True and a["depth_rmse"] is not None


@pytest.mark.slow
def test_cli_data_flag_trains_the_fixture(tmp_path):
    """``--data DIR`` end to end on the 8 x 8 fixture (a few steps): the run is named after the
    folder, every choice is derived from the folder and the config defaults, metrics.json
    says colour metrics are against the images and depth/opacity are not measured, and a
    resume must read the folder the same way."""
    code = _train_script().main(
        [
            "--data",
            str(FIXTURE),
            "--no-progress",
            "--config",
            str(ROOT / "configs/quick.toml"),
            "--set",
            "train.steps=3",
            "--set",
            "scene.resolution=0",
            "--set",
            "field.width=8",
            "--set",
            "field.depth=1",
            "--set",
            "sampling.num_samples=8",
            "--set",
            "eval.gif_frames=2",
            "--set",
            f"train.out_dir={json.dumps(str(tmp_path))}",
        ]
    )
    assert code == 0
    run_dir = tmp_path / "blender_quirks"
    saved = json.loads((run_dir / "metrics.json").read_text())
    assert saved["steps"] == 3 and saved["scene"] == "blender_quirks"
    assert saved["derived"]["viewdirs"] is True and saved["derived"]["background"] == [1, 1, 1]
    assert saved["ground_truth"]["opacity_rmse"]["exact"] is None
    assert saved["ground_truth"]["test_ssim"]["exact"] is False
    assert saved["data"]["resolution"] == [SIZE, SIZE]
    assert {"test_000.png", "summary.png", "orbit.gif", "config.toml"} <= {
        p.name for p in run_dir.iterdir()
    }
    assert not (run_dir / "depth_000.png").exists()  # no depth truth: no depth panel
    saved_cfg = C.load(run_dir / "config.toml")
    assert saved_cfg.data.path == str(FIXTURE)
    check_resumable(run_dir, saved_cfg)  # the same folder may resume ...
    with pytest.raises(C.ConfigError, match="data.downscale"):  # ... another reading of it not
        check_resumable(run_dir, C.apply_overrides(saved_cfg, ["data.downscale=2"]))


if __name__ == "__main__":
    shutil.rmtree(FIXTURE, ignore_errors=True)
    write_fixture(FIXTURE)
    print(f"wrote {FIXTURE}")
