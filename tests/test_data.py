"""Blender-format datasets: write/read round trip, RGBA compositing, cache, clear errors."""

from __future__ import annotations

import json
import os

import imageio.v3 as iio
import numpy as np
import pytest

from nerfvol import data
from nerfvol.data import DatasetError, ensure_dataset, read_dataset, read_split, split_rays
from nerfvol.scenes import solve
from nerfvol.scenes.loader import load_scene

TINY = """
name = "tiny"
background = [0.1, 0.2, 0.3]

[bounds]
min = [-1, -1, -1]
max = [1, 1, 1]

[rig]
train = 2
val = 1
test = 1
width = 8
height = 6
fov_x_deg = 50.0
radius = 3.0

[[primitive]]
kind = "sphere"
center = [0, 0, 0]
radius = 0.6
sigma = 5.0
color = [1.0, 0.5, 0.2]
"""


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    scene_file = root / "tiny.toml"
    scene_file.write_text(TINY)
    path = ensure_dataset(scene_file, root / "cache", progress=False)
    return scene_file, path


def test_round_trip_blender_layout(tiny):
    scene_file, path = tiny
    ds = read_dataset(path)
    assert ds.meta["scene"] == "tiny" and ds.meta["ground_truth"]["color"] == "exact"
    assert ds.bounds == ((-1, -1, -1), (1, 1, 1))
    doc = json.loads((path / "transforms_train.json").read_text())
    assert doc["frames"][0]["file_path"] == "./train/r_0"
    assert doc["camera_angle_x"] == pytest.approx(np.deg2rad(50.0))
    tr = ds.split("train")
    assert tr.images.shape == (2, 6, 8, 3) and tr.images.dtype == np.float32
    assert tr.poses.shape == (2, 4, 4) and tr.has_exact
    assert (tr.camera.width, tr.camera.height) == (8, 6)
    # PNG = round(255 clip(exact)) of the same linear radiance.
    np.testing.assert_array_equal(
        np.round(tr.images * 255), data.to_png(tr.color).astype(np.float32)
    )
    # The stored poses and camera regenerate the stored ground truth.
    rays = split_rays(tr)
    gt = solve(load_scene(scene_file), rays.origins, rays.directions)
    np.testing.assert_allclose(gt.color, tr.color, atol=2e-6)
    np.testing.assert_allclose(gt.depth, tr.depth, atol=2e-5)
    assert np.all(tr.depth_normalized[tr.opacity == 0] == 0)
    assert ds.val.images.shape[0] == 1 and ds.test.images.shape[0] == 1


def test_cache_reuses_unchanged_and_rerenders_changed(tiny, monkeypatch):
    scene_file, path = tiny
    root = path.parent

    def boom(*a, **k):
        raise AssertionError("should not re-render")

    monkeypatch.setattr(data, "render_dataset", boom)
    assert ensure_dataset(scene_file, root, progress=False) == path
    monkeypatch.undo()
    changed = scene_file.with_name("tiny2.toml")
    changed.write_text(TINY.replace("sigma = 5.0", "sigma = 6.0"))
    other = ensure_dataset(changed, root, progress=False)
    assert other != path and (other / "meta.json").is_file()
    assert not [p for p in os.listdir(root) if ".tmp-" in p]


def test_rgba_pngs_are_composited_onto_the_background(tmp_path):
    rgba = np.zeros((4, 5, 4), dtype=np.uint8)
    rgba[..., 0] = 255  # red
    rgba[..., 3] = np.arange(5, dtype=np.uint8)[None, :] * 63  # alpha ramp 0..252
    (tmp_path / "train").mkdir()
    iio.imwrite(tmp_path / "train" / "r_0.png", rgba)
    iio.imwrite(tmp_path / "train" / "r_1.png", rgba[::-1])
    frames = [
        {"file_path": f"./train/r_{i}", "transform_matrix": np.eye(4).tolist()} for i in range(2)
    ]
    (tmp_path / "transforms_train.json").write_text(
        json.dumps({"camera_angle_x": 0.69, "frames": frames})
    )
    s = read_split(tmp_path, "train", background=(0.0, 0.0, 1.0))
    a = rgba[..., 3].astype(np.float32) / 255
    np.testing.assert_allclose(s.images[0, ..., 0], a, atol=1e-6)
    np.testing.assert_allclose(s.images[0, ..., 2], 1 - a, atol=1e-6)
    assert s.color is None and not s.has_exact
    white = read_dataset(tmp_path).train  # default background: white
    np.testing.assert_allclose(white.images[0, ..., 0], 1.0, atol=1e-6)
    assert white.camera.fov_x == pytest.approx(0.69)


def test_clear_errors(tmp_path):
    with pytest.raises(DatasetError, match="dataset directory not found"):
        read_dataset(tmp_path / "nope")
    with pytest.raises(DatasetError, match="transforms_train.json: file not found"):
        read_split(tmp_path, "train")
    (tmp_path / "transforms_train.json").write_text("{not json")
    with pytest.raises(DatasetError, match="malformed JSON"):
        read_split(tmp_path, "train")
    (tmp_path / "transforms_train.json").write_text(json.dumps({"frames": []}))
    with pytest.raises(DatasetError, match="'camera_angle_x' and 'frames'"):
        read_split(tmp_path, "train")
    doc = {
        "camera_angle_x": 0.7,
        "frames": [{"file_path": "./train/r_0", "transform_matrix": np.eye(4).tolist()}],
    }
    (tmp_path / "transforms_train.json").write_text(json.dumps(doc))
    with pytest.raises(DatasetError, match="r_0.png: image file not found"):
        read_split(tmp_path, "train")
    doc["frames"][0]["transform_matrix"] = [[1, 0], [0, 1]]
    (tmp_path / "transforms_train.json").write_text(json.dumps(doc))
    with pytest.raises(DatasetError, match=r"frames\[0\].transform_matrix must be a finite 4x4"):
        read_split(tmp_path, "train")


def _one_frame_split(root, file_path):
    frames = [{"file_path": file_path, "transform_matrix": np.eye(4).tolist()}]
    (root / "transforms_train.json").write_text(
        json.dumps({"camera_angle_x": 0.69, "frames": frames})
    )


def test_exr_is_read_as_premultiplied_alpha(tmp_path, monkeypatch):
    """EXR stores associated (premultiplied) alpha: rgb + bg (1 - a), not rgb a + bg (1 - a).

    No imageio backend here can write or decode OpenEXR, so a synthetic float32 RGBA array is
    fed through the same code path (``read_split`` -> ``_read_image``) in place of the decoder.
    """
    bg = np.array([0.0, 0.25, 1.0], np.float32)
    a = np.linspace(0.0, 1.0, 5, dtype=np.float32)[None, :].repeat(3, axis=0)
    straight = np.stack([np.full_like(a, 0.8), np.full_like(a, 0.4), np.zeros_like(a)], -1)
    premult = np.concatenate([straight * a[..., None], a[..., None]], -1)  # what an EXR holds
    premult[0, 2, 0] = 1.7  # HDR: EXR values are linear floats and are not clipped
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "r_0.exr").write_bytes(b"placeholder: the decoder is replaced")
    _one_frame_split(tmp_path, "./train/r_0.exr")
    fake = lambda path: premult.copy() if str(path).endswith(".exr") else iio.imread(path)  # noqa: E731
    monkeypatch.setattr(data, "iio", type("iio", (), {"imread": staticmethod(fake)}))
    img = read_split(tmp_path, "train", background=bg).images[0]
    expected = straight * a[..., None] + bg * (1.0 - a[..., None])
    expected[0, 2, 0] = 1.7 + bg[0] * (1.0 - a[0, 2])
    np.testing.assert_allclose(img, expected, atol=1e-6)
    # The straight-alpha formula on the same file would be wrong by rgb a (1 - a).
    wrong = premult[..., :3] * a[..., None] + bg * (1.0 - a[..., None])
    assert np.max(np.abs(wrong - img)) > 0.15
    # The same pixels stored straight in a PNG give the same colour (up to 8 bits).
    png = np.concatenate([straight, a[..., None]], -1)
    iio.imwrite(tmp_path / "train" / "r_0.png", np.round(png * 255).astype(np.uint8))
    _one_frame_split(tmp_path, "./train/r_0")
    img_png = read_split(tmp_path, "train", background=bg).images[0]
    np.testing.assert_allclose(img_png[1:], expected[1:], atol=3 / 255)
    # A non-finite EXR pixel is an error naming the file.
    premult[1, 1, 1] = np.nan
    _one_frame_split(tmp_path, "./train/r_0.exr")
    with pytest.raises(DatasetError, match=r"r_0.exr: 1 non-finite values"):
        read_split(tmp_path, "train", background=bg)


def test_unreadable_exr_names_the_file_and_the_missing_backend(tmp_path):
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "r_0.exr").write_bytes(b"\x76\x2f\x31\x01 not really an EXR")
    _one_frame_split(tmp_path, "./train/r_0.exr")
    with pytest.raises(DatasetError, match=r"r_0.exr: cannot read image: .*OpenEXR"):
        read_split(tmp_path, "train")


def _make_dataset_main():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "make_dataset.py"
    spec = importlib.util.spec_from_file_location("make_dataset", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def test_make_dataset_writes_into_out_itself(tiny, tmp_path, capsys):
    scene_file, cached = tiny
    main = _make_dataset_main()
    out = tmp_path / "my_dataset"
    assert main([str(scene_file), "--out", str(out), "--quiet"]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == str(out)
    assert (out / "transforms_train.json").is_file() and (out / "train" / "r_0.png").is_file()
    assert (out / "meta.json").is_file() and (out / "scene.toml").is_file()
    assert sorted(os.listdir(tmp_path)) == ["my_dataset"]  # no temp folder, no <name>-<hash>
    # Same render as the main job's cache.
    np.testing.assert_array_equal(read_split(out, "train").color, read_split(cached, "train").color)
    # A non-empty folder is refused (one line, exit 2) unless --force.
    assert main([str(scene_file), "--out", str(out), "--quiet"]) == 2
    assert "folder is not empty; use --force" in capsys.readouterr().err
    (out / "stale.txt").write_text("old")
    assert main([str(scene_file), "--out", str(out), "--quiet", "--force"]) == 0
    assert not (out / "stale.txt").exists() and (out / "meta.json").is_file()
    # An empty existing folder is fine; a bad scene file is one line and exit 2.
    (tmp_path / "empty").mkdir()
    assert main([str(scene_file), "--out", str(tmp_path / "empty"), "--quiet"]) == 0
    bad = tmp_path / "bad.toml"
    bad.write_text("[bounds]\n")
    assert main([str(bad), "--out", str(tmp_path / "x"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {bad}") and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()
