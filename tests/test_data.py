"""Blender-format datasets: write/read round trip, RGBA compositing, cache, clear errors;
other tools' folders (extensions, grey/16-bit, downscale, scaled poses) and camera bounds."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from nerfvol import data
from nerfvol.data import DatasetError, ensure_dataset, read_dataset, read_split, split_rays
from nerfvol.rays import Camera, look_at, project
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


@pytest.mark.slow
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


def test_train_views_override_keeps_the_test_set(tiny):
    """``train_views`` renders more training views into their own cache folder; the test split
    is the same, pixel for pixel, and the override left out keeps the original key."""
    scene_file, path = tiny
    more = ensure_dataset(scene_file, path.parent, progress=False, train_views=5)
    assert more != path
    assert data.dataset_key(scene_file) == path.name.split("-")[-1]
    assert ensure_dataset(scene_file, path.parent, progress=False, train_views=2) == path
    a, b = read_dataset(path), read_dataset(more)
    assert b.train.poses.shape == (5, 4, 4) and a.train.poses.shape == (2, 4, 4)
    assert b.meta["views"]["train"] == 5
    np.testing.assert_array_equal(a.test.poses, b.test.poses)
    np.testing.assert_array_equal(a.test.color, b.test.color)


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


def _exr_frame_split(root, file_path):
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
    _exr_frame_split(tmp_path, "./train/r_0.exr")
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
    _exr_frame_split(tmp_path, "./train/r_0")
    img_png = read_split(tmp_path, "train", background=bg).images[0]
    np.testing.assert_allclose(img_png[1:], expected[1:], atol=3 / 255)
    # A non-finite EXR pixel is an error naming the file.
    premult[1, 1, 1] = np.nan
    _exr_frame_split(tmp_path, "./train/r_0.exr")
    with pytest.raises(DatasetError, match=r"r_0.exr: 1 non-finite values"):
        read_split(tmp_path, "train", background=bg)


def test_unreadable_exr_names_the_file_and_the_missing_backend(tmp_path):
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "r_0.exr").write_bytes(b"\x76\x2f\x31\x01 not really an EXR")
    _exr_frame_split(tmp_path, "./train/r_0.exr")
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


# ----------------------------------------------------------------------------- other tools' folders


def _one_frame_split(root, name, img, file_path, pose=None, **extra):
    path = root / (file_path if "." in Path(file_path).name else file_path + ".png")
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, img)
    pose = np.eye(4) if pose is None else pose
    doc = {"camera_angle_x": 0.7, **extra}
    doc["frames"] = [{"file_path": file_path, "transform_matrix": np.asarray(pose).tolist()}]
    (root / f"transforms_{name}.json").write_text(json.dumps(doc))


def test_extension_search_grey_alpha_and_sixteen_bit(tmp_path):
    rng = np.random.default_rng(0)
    jpg = rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)
    _one_frame_split(tmp_path, "train", jpg, "imgs/a.jpg")  # found by its own extension
    s = read_split(tmp_path, "train")
    np.testing.assert_allclose(s.images[0], iio.imread(tmp_path / "imgs/a.jpg") / 255, atol=1e-6)
    iio.imwrite(tmp_path / "imgs/b.jpg", jpg)  # no extension in file_path: .png, .jpg, .jpeg
    doc = json.loads((tmp_path / "transforms_train.json").read_text())
    doc["frames"][0]["file_path"] = "imgs/b"
    (tmp_path / "transforms_train.json").write_text(json.dumps(doc))
    assert read_split(tmp_path, "train").images.shape == (1, 8, 8, 3)
    la = np.stack([np.full((4, 4), 200, np.uint8), np.full((4, 4), 51, np.uint8)], -1)  # grey+alpha
    _one_frame_split(tmp_path, "test", la, "./t/la")
    s = read_split(tmp_path, "test", background=(0.0, 1.0, 0.0))
    expect = np.array([200 / 255 * 0.2, 200 / 255 * 0.2 + 0.8, 200 / 255 * 0.2])
    np.testing.assert_allclose(s.images[0, 0, 0], expect, atol=1e-6)
    wide = np.arange(16, dtype=np.uint16).reshape(4, 4) * 4369  # 16-bit grey, 0..65535
    _one_frame_split(tmp_path, "val", wide, "./v/w")
    got = read_split(tmp_path, "val").images[0]
    np.testing.assert_allclose(got, np.repeat(wide[..., None] / 65535, 3, -1), atol=1e-6)


def test_area_downscale_and_exact_arrays(tiny, tmp_path):
    x = np.arange(4 * 6 * 2, dtype=np.float32).reshape(4, 6, 2)
    y = data.area_downscale(x, 2)
    assert y.shape == (2, 3, 2)
    np.testing.assert_allclose(y[1, 2], x[2:4, 4:6].mean(axis=(0, 1)))
    with pytest.raises(ValueError, match="downscale 4 must be >= 1 and divide"):
        data.area_downscale(x, 4)
    _, path = tiny  # 8 x 6 render with exact .npz files
    full, half = read_split(path, "train"), read_split(path, "train", downscale=2)
    assert half.images.shape == (2, 3, 4, 3) and half.has_exact
    np.testing.assert_allclose(half.color[1, 2, 3], full.color[1, 4:6, 6:8].mean((0, 1)), atol=1e-6)
    op = half.opacity
    np.testing.assert_allclose(
        half.depth_normalized * op, np.where(op > 0, half.depth, 0), atol=1e-5
    )
    assert read_split(path, "train", exact=False).color is None


def test_normalize_pose_removes_scales_and_rejects_the_rest():
    rng = np.random.default_rng(1)
    for _ in range(20):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        rot = q * np.sign(np.diag(r))
        rot *= np.linalg.det(rot)  # a proper rotation
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = rot, rng.normal(size=3)
        scaled = m.copy()
        scaled[:3, :3] = rot * np.exp(rng.uniform(-3, 3, size=3))  # Blender's T R S
        np.testing.assert_allclose(data.normalize_pose(scaled, "m"), m, atol=1e-12)
    mirrored = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(DatasetError, match="m: the 3x3 part is not a rotation.*det = -1"):
        data.normalize_pose(mirrored, "m")
    with pytest.raises(DatasetError, match="last row must be"):
        data.normalize_pose(np.ones((4, 4)), "m")
    with pytest.raises(DatasetError, match="zero column"):
        data.normalize_pose(np.diag([1.0, 0.0, 1.0, 1.0]), "m")
    with pytest.raises(DatasetError, match="finite 4x4 matrix of numbers"):
        data.normalize_pose([[1, 2], [3]], "m")


def _axis_cameras(r):
    eyes = [s * r * np.eye(3)[a] for a in range(3) for s in (1, -1)]
    return np.stack([look_at(e, (0.0, 0.0, 0.0)) for e in eyes])


def test_camera_bounds_closed_form():
    """Six cameras on the axes at distance r, square images with tan(fov/2) = a (<= 1): each
    sees |u|, |v| <= a (r - w) in its own axes, so the common region is bounded by
    |x| <= a (r - |y|) etc. and its box is [-a r, a r]^3 exactly."""
    r, a = 3.0, 0.5
    cam = Camera.from_fov(10, 10, 2 * np.arctan(a))
    lo, hi = data.camera_bounds(cam, _axis_cameras(r), pad=0.0)
    np.testing.assert_allclose(lo, [-a * r] * 3, atol=1e-7)
    np.testing.assert_allclose(hi, [a * r] * 3, atol=1e-7)
    lo, hi = data.camera_bounds(cam, _axis_cameras(r), pad=0.1)  # each side out by 0.1 x 3
    np.testing.assert_allclose(hi, [a * r + 0.3] * 3, atol=1e-7)
    np.testing.assert_allclose(lo, [-a * r - 0.3] * 3, atol=1e-7)


@pytest.mark.slow
def test_camera_bounds_against_brute_force_projection():
    """The default scene's 32 orbit cameras: points sampled in a big box and kept when every
    camera projects them inside its image (``rays.project``, not the half-spaces) all lie in the
    box, and reach its faces (the box is tight)."""
    scene = load_scene(Path(__file__).resolve().parents[1] / "synthetic_scenes/default.toml")
    rig = dataclasses.replace(scene.rig, train=32)  # 32 of its orbit's views (it has 256)
    cam, poses = rig.camera(), rig.poses("train")
    lo, hi = map(np.asarray, data.camera_bounds(cam, poses, pad=0.0))
    pts = np.random.default_rng(2).uniform(-2.0, 2.0, size=(400_000, 3))
    inside = np.ones(len(pts), bool)
    for pose in poses:
        uv = np.asarray(project(cam, pose, pts))
        in_front = (pts - pose[:3, 3]) @ pose[:3, 2] < 0  # camera looks down -z
        inside &= in_front & np.all((uv >= 0) & (uv <= [cam.width, cam.height]), axis=-1)
    seen = pts[inside]
    assert len(seen) > 1000
    assert np.all(seen >= lo - 1e-6) and np.all(seen <= hi + 1e-6)
    np.testing.assert_allclose(seen.min(0), lo, atol=0.06)
    np.testing.assert_allclose(seen.max(0), hi, atol=0.06)


def test_camera_bounds_refuses_unbounded_and_empty():
    same_way = np.stack([look_at((x, 0.0, 3.0), (x, 0.0, 0.0), up=(0, 1, 0)) for x in (-1, 0, 1)])
    cam = Camera.from_fov(8, 8, 0.7)
    with pytest.raises(DatasetError, match="unbounded"):
        data.camera_bounds(cam, same_way, where="x.json")
    away = np.stack(
        [
            look_at((0, 0, 1.0), (0, 0, 5.0), up=(0, 1, 0)),
            look_at((0, 0, -1.0), (0, 0, -5.0), up=(0, 1, 0)),
        ]
    )
    with pytest.raises(DatasetError, match="x.json: the cameras have no region in common"):
        data.camera_bounds(cam, away, where="x.json")
