"""Scene files: every shipped scene loads, and mistakes give one clear SceneError."""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol.scenes.loader import SceneError, load_scene, parse_scene, scene_files

ROOT = Path(__file__).resolve().parents[1] / "synthetic_scenes"

MINIMAL = """
[bounds]
min = [-1, -1, -1]
max = [1, 1, 1]

[[primitive]]
kind = "sphere"
center = [0, 0, 0]
radius = 0.5
sigma = 3.0
color = [1, 0, 0]
"""


def write(tmp_path, text, name="x.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_shipped_scenes_load_and_cover_the_required_kinds():
    scenes = {s.name: s for s in map(load_scene, scene_files(ROOT))}
    assert {"default", "solid", "shell", "fog", "blobs", "mixed"} <= set(scenes)
    d = scenes["default"]
    assert 3 <= len(d.primitives) <= 5 and 2 <= d.sigma_range[0] and d.sigma_range[1] <= 30
    assert d.rig.train >= 20 and d.rig.val >= 4 and d.rig.test >= 8
    assert (d.rig.width, d.rig.height) == (64, 64)
    assert scenes["solid"].sigma_range[0] >= 1e4
    assert any(type(p).__name__ == "Shell" for p in scenes["shell"].primitives)
    assert scenes["fog"].sigma_range[0] <= 1e-2
    lo, hi = scenes["mixed"].sigma_range
    assert lo <= 1e-3 and hi >= 1e4
    blobs = scenes["blobs"]
    assert blobs.ground_truth_kind().color == "exact"
    faces = jnp.asarray(np.diag(blobs.bounds[1]))  # centres of three faces of the bounds
    assert float(jnp.min(blobs.density(faces))) > 0.05  # wide blobs: density at the bounds
    for s in scenes.values():
        assert s.requirements.isotropic
        assert s.content_hash and len(s.content_hash) == 64


def test_minimal_scene_defaults(tmp_path):
    s = load_scene(write(tmp_path, MINIMAL))
    assert s.name == "x" and s.background == (0.0, 0.0, 0.0)
    assert s.rig.camera().width == 64
    assert load_scene(write(tmp_path, MINIMAL + "[rig]\nval = 0\n")).rig.val == 0  # val may be 0
    poses = {k: s.rig.poses(k) for k in ("train", "val", "test")}
    assert poses["train"].shape == (s.rig.train, 4, 4)
    # Splits never share a camera position.
    eyes = np.concatenate([p[:, :3, 3] for p in poses.values()])
    dist = np.linalg.norm(eyes[:, None] - eyes[None], axis=-1) + np.eye(len(eyes))
    assert dist.min() > 1e-3


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            ("radius = 0.5", "radus = 0.5"),
            "primitive[0] (sphere): unknown key 'radus' (did you mean 'radius'?)",
        ),
        (('kind = "sphere"', 'kind = "sphre"'), "did you mean 'sphere'"),
        (("sigma = 3.0", "sigma = -1.0"), "'sigma' must be > 0"),
        (("color = [1, 0, 0]", "color = [1, 0]"), "'color' must be a list of 3 numbers"),
        (("color = [1, 0, 0]", 'color = "red"'), "'color' must be a list of 3 numbers"),
        (("radius = 0.5", "radius = 5.0"), "extends outside the bounds"),
        (("[bounds]", "[bounds]\nmx = 1"), "bounds: unknown key 'mx' (did you mean 'max'?)"),
        (("[bounds]", "colour = 1\n[bounds]"), "unknown key 'colour'"),
        (("[[primitive]]", "[rig]\nradius = 1.0\n[[primitive]]"), "cameras inside the bounds"),
        (("[[primitive]]", "[rig]\ntrain = 2.5\n[[primitive]]"), "'train' must be an integer"),
        (
            ("[[primitive]]", "[requirements]\nisotropic = 1\n[[primitive]]"),
            "'isotropic' must be true or false",
        ),
        (("radius = 0.5", "radius = 0.5 ="), "invalid TOML"),
        (
            ("color = [1, 0, 0]", "color = [1.5, 0, 0]"),
            "primitive[0] (sphere): 'color' must be in [0, 1] (linear radiance; the field's "
            "sigmoid colour cannot learn values above 1), got 1.5",
        ),
        (("[bounds]", "background = [0, 0, 3]\n[bounds]"), "background: 'background' must be in"),
        (("color = [1, 0, 0]", "color = [1, -0.1, 0]"), "'color' must be in [0, 1]"),
        (
            ("[[primitive]]", "[rig]\ntest = 0\n[[primitive]]"),
            "rig: 'test' must be an integer >= 1 (the main job evaluates on the test views), got 0",
        ),
        (
            ("[[primitive]]", "[rig]\ntrain = 0\n[[primitive]]"),
            "rig: 'train' must be an integer >= 1",
        ),
        (('kind = "sphere"', "kind = []"), "primitive[0]: 'kind' must be one of"),
        (("sigma = 3.0", "sigma = 1" + "0" * 400), "'sigma' must be a finite number, got 1000"),
    ],
)
def test_bad_values_raise_one_clear_scene_error(tmp_path, edit, message):
    path = write(tmp_path, MINIMAL.replace(*edit))
    with pytest.raises(SceneError) as e:
        load_scene(path)
    assert str(path) in str(e.value) and message in str(e.value)


def test_missing_file_and_other_kinds(tmp_path):
    with pytest.raises(SceneError, match="scene file not found"):
        load_scene(tmp_path / "nope.toml")
    shell = MINIMAL.replace('kind = "sphere"', 'kind = "shell"').replace(
        "radius = 0.5", "inner_radius = 0.6\nouter_radius = 0.5"
    )
    with pytest.raises(SceneError, match="'inner_radius' .* must be < 'outer_radius'"):
        load_scene(write(tmp_path, shell))
    gauss = MINIMAL.replace('kind = "sphere"', 'kind = "gaussian"').replace(
        "radius = 0.5", "covariance = [[1, 0, 0], [0, -1, 0], [0, 0, 1]]"
    )
    with pytest.raises(SceneError, match="positive definite"):
        load_scene(write(tmp_path, gauss))
    with pytest.raises(SceneError, match="exactly one of 'std' or 'covariance'"):
        parse_scene(
            {
                "bounds": {"min": [-1, -1, -1], "max": [1, 1, 1]},
                "primitive": [
                    {"kind": "gaussian", "center": [0, 0, 0], "sigma": 1.0, "color": [1, 1, 1]}
                ],
            }
        )


def test_content_hash_tracks_file_content(tmp_path):
    a = load_scene(write(tmp_path, MINIMAL))
    b = load_scene(write(tmp_path, MINIMAL + "\n# comment\n"))
    assert a.content_hash != b.content_hash


def test_the_format_example_in_the_loader_docstring_is_a_valid_scene(tmp_path):
    """The documented example is real TOML that loads (docs that match the code)."""
    import nerfvol.scenes.loader as L

    example = L.__doc__.split("::\n", 1)[1].split("\nPer kind")[0]
    text = "\n".join(line[4:] for line in example.splitlines())
    path = tmp_path / "example.toml"
    path.write_text(text)
    scene = L.load_scene(path)
    assert scene.name == "default" and scene.rig.train == 24 and len(scene.primitives) == 1
