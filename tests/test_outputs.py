"""What a user takes away from a run: re-evaluation, renders along camera paths, meshes.

One tiny run (16 x 16 views of the default scene, 60 steps) is trained once for the module;
the scripts are called in-process through their ``main``. Mesh geometry is checked against
references that cannot share the code's bugs: brute-force distances to densely parametrised
surfaces and triangles, closed-form radii, and a file read back byte for byte.
"""

import json
import sys
from argparse import Namespace
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
from scipy.spatial import cKDTree

from nerfvol import config as C
from nerfvol import export as E
from nerfvol import geometry
from nerfvol import surface as S
from nerfvol import video as V
from nerfvol.experiment import CAPTION_PX, load_run, run
from nerfvol.rays import Camera, look_at
from nerfvol.render import Renderer, render_image
from nerfvol.scenes import Box, Ellipsoid, Scene, Sphere, euler_xyz, exact_field

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import eval as eval_script  # noqa: E402
import export_mesh as mesh_script  # noqa: E402
import render as render_script  # noqa: E402


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, dataset_cache):
    tmp = tmp_path_factory.mktemp("outputs")
    cfg = C.load(
        ROOT / "configs/quick.toml",
        [
            f"scene.cache_dir={json.dumps(dataset_cache)}",
            f"scene.file={json.dumps(str(ROOT / 'synthetic_scenes/default.toml'))}",
            "scene.resolution=16",
            "train.steps=60",
            "train.batch_rays=256",
            "train.checkpoint_every=20",
            "eval.num_views=3",
            "eval.gif_frames=0",
            # Skipping on: every output below must render through the run's training grid.
            "sampling.skip=grid",
            "sampling.num_samples=16",
            "sampling.skip_candidates=64",
            "sampling.grid_resolution=16",
            "sampling.grid_warmup=20",
            "sampling.grid_update_every=10",
        ],
    )
    run(cfg, run_dir=tmp / "run", progress=False, log=lambda *_: None)
    return tmp / "run"


@pytest.fixture(scope="module")
def loaded(run_dir):
    return load_run(run_dir)


# ----------------------------------------------------------------------------- eval


@pytest.mark.slow
def test_eval_reproduces_the_training_runs_metrics(run_dir, tmp_path, capsys):
    assert eval_script.main([str(run_dir), "--images-dir", str(tmp_path / "img")]) == 0
    trained = json.loads((run_dir / "metrics.json").read_text())
    again = json.loads((run_dir / "eval.json").read_text())
    for key in ("test_psnr", "test_ssim", "depth_rmse", "opacity_rmse", "per_view_psnr"):
        assert again[key] == trained[key], key
    for key in (*geometry.DEPTH_SPLIT_KEYS, "floater_opacity", "empty_space_mass"):
        assert again[key] == trained[key] and trained[key] is not None, (
            key
        )  # same checkpoint, same renderer: same numbers
    assert again["step"] == trained["steps"] == 60
    # The run skipped empty space: its checkpoint holds the training grid both rendered through.
    assert load_run(run_dir).grid.occupied.shape == (16, 16, 16)
    assert len(again["per_view_psnr"]) == len(again["per_view_ssim"]) == 3
    assert np.mean(again["per_view_ssim"]) == pytest.approx(again["test_ssim"], rel=1e-12)
    names = {p.name for p in (tmp_path / "img").iterdir()}
    assert {"summary.png", "test_000.png", "depth_002.png"} <= names
    assert "step 60" in capsys.readouterr().out


def test_load_run_names_what_is_missing(run_dir, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"step 7 .*steps there: 40, 60"):
        load_run(run_dir, step=7)
    with pytest.raises(FileNotFoundError, match="not a run folder"):
        load_run(tmp_path)
    assert eval_script.main([str(tmp_path)]) == 2


def test_run_images_are_enlarged_blocks_under_a_caption(run_dir, loaded):
    """test_000.png: caption row + three 16 px panels enlarged 16x (>= 256 px) with nearest
    neighbour: every block is one rendered pixel, and the prediction's blocks are exactly the
    model's render of test view 0."""
    img = iio.imread(run_dir / "test_000.png")
    f = 16
    assert img.shape == (CAPTION_PX + 16 * f, 3 * 16 * f, 3)
    caption, body = img[:CAPTION_PX], img[CAPTION_PX:]
    assert caption.max() > 200 and np.median(caption) < 60  # light text on a dark strip
    blocks = body.reshape(16, f, 3 * 16, f, 3)
    assert np.all(blocks == blocks[:, :1, :, :1])  # constant within every block
    su = loaded.setup
    out = render_image(
        su.field_fn, loaded.params, su.renderer, su.test.camera, su.test.poses[0], grid=loaded.grid
    )
    np.testing.assert_array_equal(blocks[:, 0, :16, 0], V.to_u8(out.color))
    summary = iio.imread(run_dir / "summary.png")
    assert summary.shape == (3 * (CAPTION_PX + 256), 5 * 256, 3)


# ----------------------------------------------------------------------------- render


@pytest.mark.slow
def test_render_test_path_panels_are_the_renderers_output(run_dir, loaded, tmp_path):
    out_dir = tmp_path / "frames"
    argv = [str(run_dir), "--path", "test", "--resolution", "24x20", "--depth", "--opacity"]
    assert render_script.main([*argv, "--out", f"{out_dir}/", "--no-progress"]) == 0
    frames = sorted(out_dir.glob("frame_*.png"))
    assert len(frames) == len(loaded.setup.test.poses)
    f0 = iio.imread(frames[0])
    assert f0.shape == (20, 3 * 24, 3)  # colour | depth | opacity at the asked resolution
    su = loaded.setup
    cam = Camera.from_fov(24, 20, su.test.camera.fov_x)
    ref = render_image(
        su.field_fn, loaded.params, su.renderer, cam, su.test.poses[0], grid=loaded.grid
    )
    np.testing.assert_array_equal(f0[:, :24], V.to_u8(ref.color))
    np.testing.assert_array_equal(f0[:, 48:, 0], V.to_u8(ref.opacity))
    empty = ref.opacity <= 0.05
    assert np.all(f0[:, 24:48][empty] == 0)  # no medium: black depth


@pytest.mark.slow
def test_render_to_a_tolerance_matches_the_fields_converged_integral(loaded, capsys):
    """--tol renders the trained field to a quadrature tolerance: against the same field
    marched with 4096 uniform midpoint samples (its converged integral), every pixel is within
    tol up to 8-bit rounding, while the training sample count is visibly further off."""
    import dataclasses

    tol = 1e-2
    args = render_script.build_parser().parse_args(
        ["x", "--path", "test", "--resolution", "12", "--tol", str(tol)]
    )
    frames = render_script.render_path(loaded, args, progress=False)
    assert "field evaluations per ray" in capsys.readouterr().out
    su = loaded.setup
    cam = Camera.from_fov(12, 12, su.test.camera.fov_x)
    fine = dataclasses.replace(
        su.renderer, num_samples=4096, num_fine=0, placement="midpoint", skip_candidates=0
    )
    for frame, pose in zip(frames[:2], su.test.poses[:2]):
        ref = render_image(su.field_fn, loaded.params, fine, cam, pose).color
        err = np.abs(frame.astype(np.float64) / 255.0 - np.clip(ref, 0, 1))
        assert err.max() <= tol + 1 / 255, err.max()


@pytest.mark.slow
def test_orbit_above_training_resolution_to_gif(loaded, tmp_path):
    args = render_script.build_parser().parse_args(
        ["x", "--frames", "3", "--resolution", "40", "--fov", "50"]
    )
    frames = render_script.render_path(loaded, args, progress=False)
    assert frames.shape == (3, 40, 40, 3) and frames.dtype == np.uint8
    assert not np.array_equal(frames[0], frames[1])  # the camera moved
    V.write_frames(tmp_path / "o.gif", frames)
    back = iio.imread(tmp_path / "o.gif")
    assert back.shape[:3] == (3, 40, 40)


def test_mp4_without_the_plugin_is_a_clear_error(run_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import fails as if absent
    assert render_script.main([str(run_dir), "--out", str(tmp_path / "v.mp4")]) == 2
    err = capsys.readouterr().err
    assert 'pip install -e ".[video]"' in err and ".gif" in err
    assert not (tmp_path / "v.mp4").exists()
    assert render_script.main([str(run_dir), "--out", str(tmp_path / "v.avi")]) == 2
    with pytest.raises(SystemExit):
        render_script.main([str(run_dir), "--resolution", "0x5"])


def test_camera_paths_look_at_the_target_on_the_rig():
    rig = Namespace(radius=3.0, elevation_deg=(10.0, 50.0), target=(0.2, -0.1, 0.3))
    for kind in ("orbit", "spiral"):
        poses = V.camera_path(kind, rig, 12)
        eye = poses[:, :3, 3] - np.asarray(rig.target)
        np.testing.assert_allclose(np.linalg.norm(eye, axis=-1), 3.0, rtol=1e-12)
        forward = -poses[:, :3, 2]  # OpenGL: the camera looks down its -z axis
        np.testing.assert_allclose(forward, -eye / 3.0, atol=1e-12)
        el = np.rad2deg(np.arcsin(eye[:, 2] / 3.0))
        if kind == "orbit":
            np.testing.assert_allclose(el, 30.0, atol=1e-9)
        else:
            assert el.min() == pytest.approx(10.0, abs=0.5) and el.max() == pytest.approx(
                50.0, abs=0.5
            )
    with pytest.raises(ValueError, match="allowed: orbit, spiral, test"):
        V.camera_path("circle", rig, 4)
    with pytest.raises(ValueError, match=r"\(-90, 90\)"):
        V.camera_path("orbit", rig, 4, elevation_deg=95.0)


# ----------------------------------------------------------------------------- meshes


def test_default_level_is_where_one_cell_absorbs_the_asked_opacity():
    lo, hi, res = (-1.0, -1.0, -1.0), (2.0, 1.0, 1.0), 31  # largest spacing 0.1
    assert E.surface_level(lo, hi, res) == pytest.approx(-np.log(0.9) / 0.1, rel=1e-12)
    assert E.surface_level(lo, hi, res, opacity=0.5) == pytest.approx(np.log(2) / 0.1, rel=1e-12)
    assert E.surface_level(lo, hi, res, opacity=1 - np.exp(-1)) == pytest.approx(10.0, rel=1e-12)
    # a trained model's own (coarser) sample spacing sets the scale; a finer one does not
    assert E.surface_level(lo, hi, res, 0.5, sample_spacing=0.25) == pytest.approx(np.log(2) / 0.25)
    assert E.surface_level(lo, hi, res, 0.5, sample_spacing=0.01) == pytest.approx(np.log(2) / 0.1)
    r = Renderer((-1.5,) * 3, (1.5,) * 3, num_samples=24, num_fine=8)
    assert E.sample_spacing(r) == pytest.approx(3.0 / 32)
    # A slab of density just above / below the level: a surface / none.
    for factor, has_surface in ((1.01, True), (0.99, False)):
        sigma_box = factor * -np.log(0.9) / 0.1
        sc = Scene([Box((0.5, 0.0, 0.0), (1.0, 1.0, 1.0), sigma_box, (1, 1, 1))])
        sigma, h = E.density_grid(exact_field(sc), None, lo, hi, res)
        level = E.surface_level(lo, hi, res)
        if has_surface:
            assert len(E.extract_mesh(sigma, level, lo, h).faces) > 0
        else:
            with pytest.raises(ValueError, match="never exceeds the level"):
                E.extract_mesh(sigma, level, lo, h)


def test_exact_sphere_mesh_lies_within_a_cell_of_the_sphere():
    c, r, col = np.array([0.1, -0.2, 0.05]), 0.6, (0.9, 0.4, 0.2)
    sc = Scene([Sphere(tuple(c), r, 1e4, col)], bounds=((-1, -1, -1), (1, 1, 1)))
    mesh, info = E.field_mesh(exact_field(sc), None, *sc.bounds, resolution=41)
    h = info["spacing"]
    rad = np.linalg.norm(mesh.vertices - c, axis=-1)
    assert np.all(np.abs(rad - r) <= h) and np.mean(np.abs(rad - r)) < 0.6 * h
    outward = np.sum(mesh.normals * (mesh.vertices - c), axis=-1) / rad
    assert np.all(outward > 0.5)
    a, b, cc = (mesh.vertices[mesh.faces[:, i]] for i in range(3))
    assert np.all(np.sum(np.cross(b - a, cc - a) * (a - c), axis=-1) > 0)  # CCW from outside
    np.testing.assert_allclose(mesh.colors, np.broadcast_to(col, mesh.colors.shape), atol=1e-5)
    acc = S.mesh_accuracy(sc, mesh.vertices, mesh.faces, num_samples=5000)
    # closed form for the vertices; the sampled sphere to the mesh is bounded by a cell too
    assert acc["vertex_to_surface"]["mean"] == pytest.approx(np.mean(np.abs(rad - r)), rel=1e-6)
    assert acc["surface_to_mesh"]["p95"] < h


def _radius_grid(n=41):
    """Grid points over [-1, 1]^3 (``export.grid_points``) and their distance to the origin."""
    pts, h = E.grid_points((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), n)
    return pts, np.linalg.norm(pts, axis=-1), h


def test_seal_cavities_fills_a_hollow_solid_and_keeps_a_cavity_that_holds_matter():
    """A thick hollow ball (density 10 for 0.3 < r < 0.6, as a trained solid comes out): its
    hollow is filled, even through a hole one grid point wide in its wall, so the mesh is the
    outer sphere alone; a cup (a wide opening) stays open; the same shell around a core
    (the shell scene) keeps its cavity, the views see into it; a slit in the outer wall that
    the closing spans is a crease of the outside, not filled."""
    pts, r, h = _radius_grid()
    shell = np.where((r > 0.3) & (r < 0.6), 10.0, 0.0)
    hollow = r <= 0.3
    sealed, info = E.seal_cavities(shell, 1.0)
    assert info == {"sealed_points": int(hollow.sum()), "kept_cavities": 0}
    assert np.all(sealed[hollow] == 2.0) and np.array_equal(sealed[~hollow], shell[~hollow])
    mesh = E.extract_mesh(sealed, 1.0, (-1.0, -1.0, -1.0), h)
    assert np.all(np.linalg.norm(mesh.vertices, axis=-1) > 0.55)  # no wall inside
    pierced = shell.copy()
    pierced[20, 20, 26:] = 0.0  # one grid point wide, from the hollow through the wall
    sealed, info = E.seal_cavities(pierced, 1.0)
    assert info["sealed_points"] >= hollow.sum() and np.all(sealed[hollow] > 1.0)
    groove = shell.copy()
    groove[20, :, 31:] = 0.0  # a slit one point wide in the outer wall, not through it
    sealed, _ = E.seal_cavities(groove, 1.0)
    assert np.all(sealed[20, :, 31:] == 0.0)  # a crease of the outer surface stays open
    cup = np.where(np.abs(pts[..., 0]) < 0.25, 0.0, shell)  # a slot 11 points wide: a cup
    cup = np.where(pts[..., 2] > 0, cup, shell)
    _, info = E.seal_cavities(cup, 1.0)
    assert info["sealed_points"] < 0.05 * hollow.sum()
    core = np.where(r < 0.15, 10.0, shell)
    same, info = E.seal_cavities(core, 1.0)
    assert info == {"sealed_points": 0, "kept_cavities": 1} and np.array_equal(same, core)


def test_vertex_transmittance_is_the_closed_form_through_a_slab():
    """One camera on the +x axis looking at a slab of density 2 (0.4 thick, |x| < 0.2): the
    light of a point behind it arrives with exp(-2 * 0.4) = 0.449 (to within a grid step of
    the slab's thickness: the grid read trilinearly), of a point in front of it with 1; two
    opposite cameras see both sides with 1; a point outside the camera's image, or behind
    it, is seen by no view (0)."""
    pts, _, h = _radius_grid()
    slab = np.where(np.abs(pts[..., 0]) < 0.2, 2.0, 0.0)
    cam = Camera.from_fov(32, 32, np.deg2rad(40.0))
    right = look_at((3.0, 0.0, 0.0))
    rng = np.random.default_rng(0)
    yz = rng.uniform(-0.3, 0.3, (200, 2))
    behind = np.column_stack([rng.uniform(-0.9, -0.35, 200), yz])
    front = np.column_stack([rng.uniform(0.35, 0.9, 200), yz])
    lo = (-1.0, -1.0, -1.0)
    seen = E.vertex_transmittance(slab, lo, h, np.vstack([behind, front]), cam, right[None])
    assert seen.shape == (400,) and seen.dtype == np.float32
    low, high = np.exp(-2.0 * (0.4 + 2 * h[0])), np.exp(-2.0 * (0.4 - 2 * h[0]))
    assert np.all((seen[:200] >= low) & (seen[:200] <= high)), (seen[:200].min(), low, high)
    assert np.allclose(seen[200:], 1.0)
    both = E.vertex_transmittance(
        slab, lo, h, np.vstack([behind, front]), cam, np.stack([right, look_at((-3.0, 0.0, 0.0))])
    )
    assert np.allclose(both, 1.0)
    narrow = Camera.from_fov(32, 32, np.deg2rad(10.0))
    away = np.array([[0.5, 0.9, 0.9], [3.5, 0.0, 0.0]])  # outside the image; behind the camera
    assert np.all(E.vertex_transmittance(slab, lo, h, away, narrow, right[None]) == 0.0)
    with pytest.raises(ValueError, match=r"poses must be \[N, 4, 4\]"):
        E.vertex_transmittance(slab, lo, h, behind, cam, right)


def test_hide_unseen_removes_a_solid_underside_that_low_cameras_see_past():
    """An opaque cube (density 20, |x|, |y|, |z| < 0.3) seen by cameras above it, some at an
    elevation of 3 degrees: they see the empty space just under the cube past its edges, but
    no light of its underside reaches them (it goes up into the cube). The underside is
    removed (all of it more than two cells from its edges; the rim within about a cell, whose
    light crosses a sliver of the grid's ramp, may stay), its top and sides stay whole. (A
    rule that let a face borrow the light of grid points two cells away kept all of the
    underside: the solid scene's box bottom, in benchmarks/mesh.json before.)"""
    pts, _, h = _radius_grid()
    lo = (-1.0, -1.0, -1.0)
    cube = np.where(np.all(np.abs(pts) < 0.3, axis=-1), 20.0, 0.0)
    mesh = E.extract_mesh(cube, 10.0, lo, h)
    el, az = np.meshgrid(np.deg2rad([3.0, 30.0]), np.deg2rad(np.arange(8) * 45.0 + 10.0))
    eyes = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    poses = np.stack([look_at(3.0 * e) for e in eyes.reshape(-1, 3)])
    cam = Camera.from_fov(32, 32, np.deg2rad(40.0))
    seen = E.vertex_transmittance(cube, lo, h, mesh.vertices, cam, poses)
    out, removed = E.hide_unseen(mesh, seen, 0.5)
    fv = mesh.vertices[mesh.faces]
    bottom, top = np.all(fv[..., 2] < -0.25, axis=1), np.all(fv[..., 2] > 0.25, axis=1)
    inner = bottom & np.all(np.abs(fv[..., :2]) < 0.3 - 2 * h[0], axis=(1, 2))
    kept = np.all(seen[mesh.faces] >= 0.5, axis=1)
    assert inner.sum() > 50 and not kept[inner].any()
    assert kept[~bottom].all() and top.sum() > 100
    assert removed == np.count_nonzero(~kept) and len(out.faces) == kept.sum()


def test_hide_unseen_removes_the_walls_behind_opaque_matter_and_keeps_those_seen_through():
    """A hollow ball (walls 0.3 < r < 0.6) with a wide opening, so that sealing cannot fill
    it, seen by six cameras around it: with opaque walls (density 20: the light of the inner
    wall leaves with exp(-6) through the wall) the inner wall is removed and every face of
    the outer one stays; with faint walls (density 1: exp(-0.3) = 0.74 > 0.5) nothing is
    removed; a threshold of 0 keeps every face, even one no light reaches (the test is
    ``>=``), and one outside [0, 1] is refused."""
    pts, r, h = _radius_grid()
    lo = (-1.0, -1.0, -1.0)
    poses = np.stack([look_at(3.0 * e) for e in np.vstack([np.eye(3), -np.eye(3)])])
    cam = Camera.from_fov(32, 32, np.deg2rad(40.0))
    walls = (
        (r > 0.3) & (r < 0.6) & ~((pts[..., 2] > 0.4) & (np.hypot(pts[..., 0], pts[..., 1]) < 0.15))
    )
    for sigma, inner_kept in ((20.0, False), (1.0, True)):
        ball = np.where(walls, sigma, 0.0)
        level = 0.5 * sigma
        mesh = E.extract_mesh(ball, level, lo, h)
        rad = np.linalg.norm(mesh.vertices, axis=-1)
        inner = rad < 0.45
        assert inner.sum() > 100 and (~inner).sum() > 100
        seen = E.vertex_transmittance(ball, lo, h, mesh.vertices, cam, poses)
        out, removed = E.hide_unseen(mesh, seen)
        kept_r = np.linalg.norm(out.vertices, axis=-1)
        # near the opening the inner wall is seen through it: judge the rest of the ball
        low, kept_low = mesh.vertices[:, 2] < 0.2, out.vertices[:, 2] < 0.2
        if inner_kept:
            assert removed == 0 and len(out.vertices) == len(mesh.vertices)
        else:
            assert removed > 0 and not np.any((kept_r < 0.45) & kept_low)
            assert np.sum((kept_r >= 0.45) & kept_low) == np.sum(~inner & low)  # outer intact
        assert len(out.faces) == len(mesh.faces) - removed and out.faces.max() < len(out.vertices)
        everything, n = E.hide_unseen(mesh, seen, min_transmittance=0.0)
        assert n == 0 and len(everything.faces) == len(mesh.faces)
    with pytest.raises(ValueError, match="min_transmittance"):
        E.hide_unseen(mesh, seen, min_transmittance=1.5)
    with pytest.raises(ValueError, match="one value per vertex"):
        E.hide_unseen(mesh, seen[:-1])


def test_ellipsoid_and_box_distances_match_brute_force():
    rng = np.random.default_rng(3)
    e = Ellipsoid((0.1, 0.2, 0.3), (0.55, 0.2, 0.3), 1.0, (1, 1, 1), euler_xyz([10, 25, 40]))
    th, ph = np.meshgrid(np.linspace(0, np.pi, 700), np.linspace(0, 2 * np.pi, 1400), indexing="ij")
    u = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    dense = (u * np.asarray(e.radii)) @ np.asarray(e.rotation).T + np.asarray(e.center)
    x = np.asarray(e.center) + rng.normal(size=(300, 3)) * 0.4
    d = np.linalg.norm(S.primitive_closest(e, x) - x, axis=-1)
    ref, _ = cKDTree(dense).query(x)
    assert np.all(d <= ref + 1e-12) and np.max(ref - d) < 3e-3  # the grid spacing
    box = Box((0.0, 0.1, -0.2), (0.8, 0.5, 0.3), 1.0, (1, 1, 1))
    g = np.linspace(0, 1, 301)
    lo, hi = box.aabb()
    faces = []
    for ax in range(3):
        o = [i for i in range(3) if i != ax]
        A, B = np.meshgrid(g, g, indexing="ij")
        for side in (lo[ax], hi[ax]):
            p = np.empty((A.size, 3))
            p[:, ax] = side
            p[:, o[0]] = lo[o[0]] + A.ravel() * (hi - lo)[o[0]]
            p[:, o[1]] = lo[o[1]] + B.ravel() * (hi - lo)[o[1]]
            faces.append(p)
    x = np.asarray(box.center) + rng.normal(size=(300, 3)) * 0.3
    d = np.linalg.norm(S.primitive_closest(box, x) - x, axis=-1)
    ref, _ = cKDTree(np.concatenate(faces)).query(x)
    assert np.all(d <= ref + 1e-12) and np.max(ref - d) < 3e-3


def test_union_surface_excludes_the_parts_inside_other_primitives():
    a = Sphere((0.0, 0.0, 0.0), 0.5, 1.0, (1, 0, 0))
    b = Sphere((0.6, 0.0, 0.0), 0.5, 1.0, (0, 1, 0))
    sc = Scene([a, b])
    pts = S.sample_surface(sc, 20000, np.random.default_rng(0))
    ra, rb = (np.linalg.norm(pts - p.center, axis=-1) for p in (a, b))
    assert np.all((ra >= 0.5 - 1e-12) & (rb >= 0.5 - 1e-12))  # nothing inside the other one
    # area of two spheres minus two caps of height 0.2 each: 2 (4 pi r^2 - 2 pi r 0.2)
    frac = np.mean(pts[:, 0] < 0.3)
    assert frac == pytest.approx(0.5, abs=0.02)
    # x = 0.3 on the axis sits inside both spheres; the surface nearest to it is the crease
    # circle x = 0.3, radius sqrt(0.25 - 0.09) = 0.4 (the spheres' own closest points are
    # inside the other sphere).
    d = S.surface_distance(sc, np.array([[0.3, 0.0, 0.0], [-0.9, 0.0, 0.0]]))
    np.testing.assert_allclose(d, [0.4, 0.4], atol=2e-3)


def test_seen_points_are_the_closed_form_cap_of_a_sphere():
    """A camera at distance D = 3 on the +x axis sees of an opaque ball of radius 0.5 the cap
    x > r^2 / D, a share (1 - r / D) / 2 = 0.417 of its area; through a faint ball
    (sigma 0.5, exp(-0.5 chord) > 0.5 for chords < 1.386: the whole ball) it sees all of it,
    through a denser one (sigma 2) only the points whose chord is below log(2) / 2; a camera
    looking away sees nothing. ``mesh_accuracy`` reports the share and the seen distances."""
    rng = np.random.default_rng(0)
    r, dist = 0.5, 3.0
    cam = Camera.from_fov(64, 64, np.deg2rad(40.0))
    pose = look_at((dist, 0.0, 0.0))[None]
    opaque = Scene([Sphere((0.0, 0.0, 0.0), r, 1e4, (1, 1, 1))])
    x = S.sample_surface(opaque, 20_000, rng)
    seen = S.seen_points(opaque, x, cam, pose)
    assert np.array_equal(
        seen[np.abs(x[:, 0] - r * r / dist) > 1e-3],
        (x[:, 0] > r * r / dist)[np.abs(x[:, 0] - r * r / dist) > 1e-3],
    )
    assert np.mean(seen) == pytest.approx((1 - r / dist) / 2, abs=0.01)
    faint = Scene([Sphere((0.0, 0.0, 0.0), r, 0.5, (1, 1, 1))])
    assert np.all(S.seen_points(faint, x, cam, pose))
    dense = Scene([Sphere((0.0, 0.0, 0.0), r, 2.0, (1, 1, 1))])
    c = np.asarray(pose[0, :3, 3])
    v = x - c
    u = v / np.linalg.norm(v, axis=-1, keepdims=True)
    b = np.sum(u * c, axis=-1)  # |c + t u|^2 = r^2: chord = the distance between the roots
    chord = 2 * np.sqrt(np.maximum(b * b - (dist * dist - r * r), 0.0))
    behind = np.einsum("ij,ij->i", x, c[None] / dist) < r * r / dist  # the far side: chord in
    clear = np.exp(-2.0 * chord) >= 0.5
    sure = np.abs(np.exp(-2.0 * chord) - 0.5) > 1e-3
    got = S.seen_points(dense, x, cam, pose)
    assert np.array_equal(got[behind & sure], clear[behind & sure]) and np.all(got[~behind])
    away = look_at((dist, 0.0, 0.0), target=(2 * dist, 0.0, 0.0))[None]
    assert not np.any(S.seen_points(opaque, x, cam, away))
    mesh, _ = E.field_mesh(exact_field(opaque), None, (-1, -1, -1), (1, 1, 1), 41, colors=False)
    acc = S.mesh_accuracy(opaque, mesh.vertices, mesh.faces, 5000, views=(cam, pose))
    assert acc["seen_share"] == pytest.approx((1 - r / dist) / 2, abs=0.02)
    assert acc["seen_vertex_to_surface"]["max"] <= acc["vertex_to_surface"]["max"]


def test_point_to_mesh_distance_matches_brute_force():
    rng = np.random.default_rng(1)
    a, b, c = rng.normal(size=(3, 3))
    p = rng.normal(size=(200, 3)) * 1.5
    d = S.point_triangle_distance(p, a[None], b[None], c[None])
    u, v = np.meshgrid(np.linspace(0, 1, 801), np.linspace(0, 1, 801))
    keep = (u + v) <= 1
    tri = a + u[keep][:, None] * (b - a) + v[keep][:, None] * (c - a)
    ref, _ = cKDTree(tri).query(p)
    assert np.all(d <= ref + 1e-12) and np.max(ref - d) < 5e-3
    sc = Scene([Sphere((0.0, 0.0, 0.0), 0.5, 1e3, (1, 1, 1))], bounds=((-1,) * 3, (1,) * 3))
    mesh, _ = E.field_mesh(exact_field(sc), None, *sc.bounds, resolution=17, colors=False)
    q = rng.normal(size=(100, 3)) * 0.5
    fv = mesh.vertices[mesh.faces]
    brute = np.min(
        S.point_triangle_distance(q[:, None], fv[None, :, 0], fv[None, :, 1], fv[None, :, 2]),
        axis=1,
    )
    np.testing.assert_allclose(S.mesh_distance(mesh.vertices, mesh.faces, q), brute, rtol=1e-12)


def test_ply_and_obj_files(tmp_path):
    rng = np.random.default_rng(0)
    mesh = E.Mesh(
        rng.normal(size=(5, 3)),
        np.array([[0, 1, 2], [2, 3, 4]]),
        np.eye(3)[[0, 1, 2, 0, 1]],
        rng.random((5, 3)),
    )
    back = E.read_ply(E.write_mesh(tmp_path / "m.ply", mesh))
    np.testing.assert_allclose(back.vertices, mesh.vertices, rtol=1e-7)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_array_equal(np.round(back.colors * 255), E._u8(mesh.colors))
    raw = (tmp_path / "m.ply").read_bytes()
    end = raw.index(b"end_header\n") + 11
    assert len(raw) - end == 5 * (6 * 4 + 3) + 2 * (1 + 3 * 4)  # the declared binary layout
    lines = E.write_mesh(tmp_path / "m.obj", mesh).read_text().splitlines()
    v = np.array([[float(t) for t in l.split()[1:]] for l in lines if l.startswith("v ")])
    np.testing.assert_allclose(v[:, :3], mesh.vertices, rtol=1e-6)
    np.testing.assert_allclose(v[:, 3:], mesh.colors, atol=1e-4)
    assert [l for l in lines if l.startswith("f ")] == ["f 1//1 2//2 3//3", "f 3//3 4//4 5//5"]
    assert sum(l.startswith("vn ") for l in lines) == 5
    with pytest.raises(ValueError, match=r"\.ply or \.obj"):
        E.write_mesh(tmp_path / "m.stl", mesh)


@pytest.mark.slow
def test_export_mesh_exact_scene_and_trained_run(run_dir, loaded, tmp_path, capsys):
    out = tmp_path / "solid.ply"
    argv = ["--exact", str(ROOT / "synthetic_scenes/solid.toml"), "--out", str(out)]
    assert mesh_script.main([*argv, "--resolution", "40", "--accuracy"]) == 0
    text = capsys.readouterr().out
    acc = json.loads(text[text.index("{") :])
    h = 3.0 / 39
    assert acc["vertex_to_surface"]["p95"] < h and acc["surface_to_mesh"]["p95"] < 1.5 * h
    mesh = E.read_ply(out)
    assert len(mesh.faces) > 100 and set(np.unique(mesh.faces)) == set(range(len(mesh.vertices)))
    # The trained field: a level at half its grid maximum always has a surface.
    su = loaded.setup
    sigma, h = E.density_grid(
        su.field_fn, loaded.params, su.renderer.box_min, su.renderer.box_max, 20
    )
    level = 0.5 * float(sigma.max())
    argv = [str(run_dir), "--out", str(tmp_path / "run.obj"), "--resolution", "20"]
    assert mesh_script.main([*argv, "--level", str(level)]) == 0
    lines = (tmp_path / "run.obj").read_text().splitlines()
    v = np.array([[float(t) for t in l.split()[1:]] for l in lines if l.startswith("v ")])
    assert len(v) > 0 and np.all(np.isfinite(v)) and np.all((v[:, 3:] >= 0) & (v[:, 3:] <= 1))
    assert mesh_script.main(["--out", str(tmp_path / "x.ply")]) == 2  # neither source
    assert mesh_script.main([str(run_dir), "--out", str(tmp_path / "x.stl")]) == 2
    err = capsys.readouterr().err
    assert "RUN_DIR or --exact" in err and ".ply or .obj" in err
