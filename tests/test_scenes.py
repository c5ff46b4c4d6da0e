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


# ----------------------------------------------------------------------------- kinds registry


def test_every_kind_is_registered_with_its_family_and_toml_keys():
    from nerfvol.scenes import primitives as P

    assert set(P.KINDS) == {"sphere", "box", "ellipsoid", "shell", "gaussian"}
    for name, cls in P.KINDS.items():
        assert cls.kind == name and cls.family in P.FAMILIES and "center" in cls.toml_keys
        assert cls.toml_optional <= set(cls.toml_keys)
        assert cls.hard == P.FAMILIES[cls.family].hard
    packed = P.pack([])
    assert list(packed.groups) == list(P.FAMILIES) and packed.n_hard_intervals == 0


def test_a_new_kind_is_one_registered_class(tmp_path, monkeypatch):
    # A kind defined and registered in one place (here: a cube of side `side`, packed as a box)
    # is read from TOML, solved, bounded in occupancy cells and given a surface by the same
    # code as the shipped kinds: the same results as the equivalent Box, bit for bit.
    from dataclasses import dataclass

    from nerfvol import occupancy, surface
    from nerfvol.scenes import Box, Scene, solve
    from nerfvol.scenes import primitives as P

    @dataclass(frozen=True)
    class Cube(P.Primitive):
        center: tuple
        side: float
        sigma: float
        color: tuple

        kind = "cube"
        family = "box"
        hard = True
        toml_keys = ("center", "side")

        def as_box(self):
            return Box(self.center, (self.side,) * 3, self.sigma, self.color)

        def aabb(self):
            return self.as_box().aabb()

        def pack_row(self):
            return self.as_box().pack_row()

        @classmethod
        def from_toml(cls, ctx, where, t, center, sigma, color, rotation):
            return cls(center, ctx.number(where, "side", t["side"], positive=True), sigma, color)

        def inside(self, x, margin=0.0):
            return self.as_box().inside(x, margin)

        def closest(self, x):
            return self.as_box().closest(x)

        def area(self):
            return 6 * self.side**2

        def sample(self, n, rng):
            return self.as_box().sample(n, rng)

    monkeypatch.setitem(P.KINDS, "cube", Cube)
    text = MINIMAL + '\n[[primitive]]\nkind = "cube"\ncenter = [0.2, 0, 0]\nside = 0.6\n'
    text += "sigma = 2.0\ncolor = [0, 1, 0]\n"
    scene = load_scene(write(tmp_path, text))
    cube = scene.primitives[1]
    assert isinstance(cube, Cube) and cube.side == 0.6
    twin = Scene((scene.primitives[0], cube.as_box()), bounds=scene.bounds)
    rng = np.random.default_rng(0)
    o = np.tile([0.0, 0.0, 3.0], (50, 1)) + rng.normal(0, 0.2, (50, 3))
    d = np.tile([0.0, 0.0, -1.0], (50, 1))
    for a, b in zip(solve(scene, o, d), solve(twin, o, d), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(
        occupancy.cell_density_bound(scene, 8), occupancy.cell_density_bound(twin, 8)
    )
    x = rng.uniform(-1, 1, (20, 3))
    np.testing.assert_array_equal(surface.primitive_closest(cube, x), cube.as_box().closest(x))
    with pytest.raises(SceneError, match="missing key 'side'"):
        load_scene(write(tmp_path, text.replace("side = 0.6\n", "")))
