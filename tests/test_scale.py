"""Data at the size users train on (issue 24): pixels stored once and made into rays in the
step, evaluation in blocks of one shape, a field sized by the pixel footprint, the exact
solver on culled primitive lists for detailed scenes."""

import dataclasses
import json
import re
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol import config as C
from nerfvol import footprint, render
from nerfvol import testing as NT
from nerfvol import train as T
from nerfvol.rays import Camera, camera_rays, orbit_poses
from nerfvol.scenes import Box, Ellipsoid, Scene, Shell, Sphere, culled, exact_field, solve
from nerfvol.scenes.primitives import as_matrix3, euler_xyz

SCENE = NT.one_sphere(test=2)
TINY = NT.tiny_config()


def _split(scene=SCENE, split="train"):
    cam, poses = scene.rig.camera(), scene.rig.poses(split)
    rays = [camera_rays(cam, jnp.asarray(p)) for p in poses]
    o = np.stack([np.asarray(r.origins) for r in rays])
    d = np.stack([np.asarray(r.directions) for r in rays])
    gt = solve(scene, o, d)
    return types.SimpleNamespace(
        camera=cam, poses=poses, color=gt.color.astype(np.float32), depth=None, opacity=None
    )


@pytest.mark.slow
def test_pixel_rays_are_the_camera_rays():
    cam = Camera.from_fov(7, 5, 0.9)
    poses = orbit_poses(3, 3.0, (10.0, 50.0), (0.1, -0.2, 0.3))
    index = np.arange(3 * 5 * 7)
    o, d = T.pixel_rays(cam, jnp.asarray(poses, jnp.float32), jnp.asarray(index))
    want = [camera_rays(cam, jnp.asarray(p, jnp.float32)) for p in poses]
    o_ref = np.stack([np.asarray(r.origins) for r in want]).reshape(-1, 3)
    d_ref = np.stack([np.asarray(r.directions) for r in want]).reshape(-1, 3)
    np.testing.assert_allclose(np.asarray(o), o_ref, atol=1e-6)
    np.testing.assert_allclose(np.asarray(d), d_ref, atol=2e-7)


@pytest.mark.slow
def test_pixel_data_drops_missed_rays_and_trains_like_explicit_rays():
    split = _split()
    renderer, _ = T.resolve(TINY, SCENE)
    px = T.pixels_from_views(split.camera, split.poses, split.color, renderer)
    rays = T.rays_from_views(split.camera, split.poses, split.color, renderer)
    n_all = len(split.poses) * split.camera.width * split.camera.height
    assert 0 < px.num_rays == rays.num_rays < n_all  # the corners miss the box
    assert px.pixels.nbytes + px.colors.nbytes == 16 * px.num_rays  # no per-ray o, d
    cfg = dataclasses.replace(TINY, train=dataclasses.replace(TINY.train, steps=8))
    losses = {}
    for name in ("pixels", "rays"):
        su = T.setup(cfg, SCENE, split)  # a fresh state each time (the step donates it)
        log = T.Logger(1)
        data = su.data if name == "pixels" else rays
        T.fit(su.state, su.step, data, 8, callbacks=[log], progress=False)
        losses[name] = [h["loss"] for h in log.history]
    # Same entries in the same order, same draws: the same batches and losses.
    assert losses["pixels"] == pytest.approx(losses["rays"], rel=1e-5)


@pytest.mark.slow
def test_data_is_placed_once_not_per_step(monkeypatch):
    split = _split()
    cfg = dataclasses.replace(TINY, train=dataclasses.replace(TINY.train, steps=4))
    su = T.setup(cfg, SCENE, split)
    calls = []
    real = T.place_data
    monkeypatch.setattr(T, "place_data", lambda d, m: calls.append(1) or real(d, m))
    host = T.pixels_from_views(split.camera, split.poses, split.color, su.renderer)
    state = su.state
    for _ in range(3):
        state, _ = su.step(state, host)  # host numpy data: laid out on the first call only
    assert len(calls) == 1
    for _ in range(3):
        state, _ = su.step(state, su.data)  # another data object: laid out once more
    assert len(calls) == 2
    placed = su.step.place(su.data)
    assert placed.pixels.sharding == su.data.pixels.sharding  # setup's was on the mesh


@pytest.mark.slow
def test_evaluation_renders_blocks_of_one_shape(monkeypatch):
    test = _split(split="test")
    renderer, _ = T.resolve(C.apply_overrides(TINY, ["sampling.skip=none"]), SCENE)
    field = exact_field(SCENE)
    shapes = []  # the rays of every call of the compiled rendering program
    real = render._render_chunks

    def spy(*args):
        fn, rays, replicated = real(*args)

        def call(p, o, d, g):
            shapes.append(o.shape)
            return fn(p, o, d, g)

        return call, rays, replicated

    monkeypatch.setattr(render, "_render_chunks", spy)
    truth = {"color": test.color, "depth": None, "opacity": None}
    args = (field, None, renderer, test.camera, test.poses, truth)
    full = T.evaluate(*args, chunk=50, keep_images=1)
    pix = T.eval_pixels(test, 97)
    part = T.evaluate_pixels(*args, pix, chunk=50)
    assert len(set(shapes)) == 1 and len(shapes) >= 4  # periodic and final: one shape
    assert len(full["images"]) == 1 and len(full["per_view_psnr"]) == 2
    # The exact field through the renderer: high PSNR on both, pooled below the per-view mean.
    assert part["pixels"] == 97 and len(np.unique(pix)) == 97
    assert part["test_psnr"] > 25 and full["test_psnr"] > 25


def test_footprint_rule_closed_form():
    # Cameras on a sphere of radius r around the box centre: footprint = r / focal.
    cam = Camera.from_fov(400, 400, np.deg2rad(40.0))
    poses = orbit_poses(10, 4.0, (8.0, 65.0), (0.0, 0.0, 0.0))
    box = ((-1.5,) * 3, (1.5,) * 3)
    fp = footprint.pixel_footprint(cam, poses, *box)
    assert fp == pytest.approx(4.0 / cam.focal, rel=1e-9)
    levels, finest, rec = footprint.grid_levels_for(cam, poses, *box, min_res=8)
    assert (levels, finest) == (7, 512) and rec["cells_per_footprint"] == pytest.approx(3 / fp)
    small = Camera.from_fov(64, 64, np.deg2rad(45.0))
    poses = orbit_poses(10, 3.2, (5.0, 65.0), (0.0, 0.0, 0.0))
    assert footprint.grid_levels_for(small, poses, *box, min_res=8)[:2] == (4, 64)
    f = C.load("configs/default.toml").field
    sized, rec = footprint.size_field(f, small, poses, *box)
    assert (sized.grid_levels, sized.grid_max_res) == (4, 64) and rec["grid_max_res"] == 64
    given = dataclasses.replace(f, grid_levels=3, grid_max_res=32)
    assert footprint.size_field(given, cam, poses, *box) == (given, {})


def _many_primitive_scene():
    rng = np.random.default_rng(3)
    prims = []
    for i in range(9):
        c = tuple(rng.uniform(-0.8, 0.8, 3))
        col = tuple(rng.uniform(0, 1, 3))
        sigma = float(rng.uniform(0.5, 40.0))
        kind = i % 4
        if kind == 0:
            prims.append(Box(c, tuple(rng.uniform(0.1, 0.6, 3)), sigma, col))
        elif kind == 1:
            prims.append(Sphere(c, float(rng.uniform(0.1, 0.4)), sigma, col))
        elif kind == 2:
            rot = as_matrix3(euler_xyz(rng.uniform(0, 90, 3)))
            prims.append(Ellipsoid(c, tuple(rng.uniform(0.1, 0.5, 3)), sigma, col, rot))
        else:
            prims.append(Shell(c, 0.12, 0.3, sigma, col))
    return Scene(prims, background=(0.1, 0.2, 0.3), bounds=((-1.2,) * 3, (1.2,) * 3))


@pytest.mark.slow
def test_culled_solver_equals_the_solver():
    scene = _many_primitive_scene()  # 11 intervals: solve's own subset-table path
    rng = np.random.default_rng(4)
    n = 3000
    o = np.tile([[0.2, -3.5, 0.1]], (n, 1)) + rng.normal(size=(n, 3)) * 0.3
    d = rng.normal(size=(n, 3)) * [0.3, 0.0, 0.3] + [0.0, 1.0, 0.0]
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    want, got = solve(scene, o, d), culled.solve_culled(scene, o, d)
    assert np.mean(want.opacity > 0) > 0.1  # many rays meet matter
    for f in ("color", "opacity", "depth", "depth_normalized"):
        np.testing.assert_allclose(getattr(got, f), getattr(want, f), rtol=1e-13, atol=1e-15)


def test_culling_is_conservative():
    lo, hi = np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, 1.0, 1.0]])
    o = np.array([[-1.0, 0.5, 0.5], [-1.0, 2.0, 0.5], [-1.0, 0.5, 0.5], [0.5, 0.5, 0.5]])
    d = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    near, far = np.array([0.0, 0.0, 0.0, 0.0]), np.array([5.0, 5.0, 0.9, 5.0])
    # through, beside, stopping short of the box, starting inside it parallel to two axes
    assert culled.box_hits(lo, hi, o, d, near, far)[:, 0].tolist() == [True, False, False, True]


def test_chunks_hold_their_rays():
    rng = np.random.default_rng(0)
    keys = culled._slot(rng.poisson([0.3, 1.0, 0.2], size=(1000, 3)))  # mostly 0 or 1
    chunks = culled._chunk_keys(keys, 64)
    rows = np.concatenate([r for _, r in chunks])
    assert sorted(rows.tolist()) == list(range(1000))  # every ray once
    for slots, r in chunks:
        assert len(r) <= 64 and np.all(keys[r] <= np.asarray(slots))  # room for all its primitives
    # sorted by key first: far fewer slots than the worst ray's in every chunk
    assert np.mean([sum(s) for s, _ in chunks]) < 0.5 * keys.max(axis=0).sum()


SHARDED = textwrap.dedent(
    """
    import json, types
    import jax, numpy as np
    from nerfvol import config as C, train as T
    from nerfvol.rays import Camera, orbit_poses
    from nerfvol.scenes import Rig, Scene, Sphere
    scene = Scene([Sphere((0.0, 0.0, 0.0), 0.6, 5.0, (0.8, 0.3, 0.2))],
                  bounds=((-1.0,) * 3, (1.0,) * 3), rig=Rig(radius=3.0))
    cam = Camera.from_fov(16, 16, 0.7)
    poses = orbit_poses(6, 3.0, (10.0, 50.0), (0.0, 0.0, 0.0))
    color = np.random.default_rng(0).uniform(0, 1, (6, 16, 16, 3)).astype(np.float32)
    split = types.SimpleNamespace(camera=cam, poses=poses, color=color)
    cfg = C.apply_overrides(C.Config(), ["field.encoding=frequency", "field.width=16", "field.depth=2",
        "field.num_freqs=2", "sampling.num_samples=8", "train.batch_rays=64"])
    out = {}
    for n in (1, 4):
        su = T.setup(cfg, scene, split, mesh=T.data_mesh(jax.devices()[:n]))
        px = su.data.pixels
        out[n] = {
            "per_device": [int(s.data.nbytes) for s in px.addressable_shards],
            "total": int(px.nbytes), "rays": su.data.num_rays,
            "hlo": su.step.lower(su.state, su.data).compile().as_text(),
        }
        log = T.Logger(1)
        res = T.fit(su.state, su.step, su.data, 5, callbacks=[log], progress=False)
        out[n]["loss"] = [h["loss"] for h in log.history]
        # No transfer on a step: the data stays where setup put it (before issue 24 the
        # rays sat on device 0 and jit copied them to every device on every call).
        with jax.transfer_guard_device_to_device("disallow"):
            with jax.transfer_guard_host_to_device("disallow"):
                state, m = su.step(res.state, su.data)
                jax.block_until_ready(m)
    # A loop that never waits (XLA's CPU client deadlocked ~150 queued 4-device steps).
    for _ in range(400):
        state, m = su.step(state, su.data)
    out["unwaited"] = int(jax.block_until_ready(state.step))
    # The grid field's Adam moments: each device holds its quarter of the table's rows.
    gcfg = C.apply_overrides(C.Config(), ["field.width=16", "sampling.num_samples=8",
        "train.batch_rays=64"])
    out["grid"] = {}
    for n in (1, 4):
        su = T.setup(gcfg, scene, split, mesh=T.data_mesh(jax.devices()[:n]))
        log = T.Logger(1)
        res = T.fit(su.state, su.step, su.data, 5, callbacks=[log], progress=False)
        rows = lambda tree: [int(s.data.shape[0]) for s in jax.tree.leaves(tree)[0].addressable_shards]
        out["grid"][n] = {"loss": [h["loss"] for h in log.history],
            "mu": rows(res.state.opt_state.mu), "nu": rows(res.state.opt_state.nu),
            "params": rows(res.state.params)}
    ev = T.evaluation_state(res.state)  # what the final evaluation reads: one copy
    out["grid"]["evaluation"] = [sorted({len(x.devices()) for x in jax.tree.leaves(ev.params)}),
        ev.opt_state is None, int(ev.step)]
    # Evaluation: a call renders at most its chunk of rays, split over the 4 devices.
    from nerfvol.render import flat_layout
    out["layout"] = [[per, len(used)] for per, used in
                     (flat_layout(n, c) for n, c in ((1000, 64), (30, 64), (1000, 62), (3, 64)))]
    print("RESULT" + json.dumps(out))
    """
)


@pytest.mark.slow
def test_training_pixels_are_split_not_replicated_across_devices(host_devices_env):
    env = host_devices_env(4)
    proc = subprocess.run(
        [sys.executable, "-c", SHARDED], capture_output=True, text=True, env=env, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT"))
    out = json.loads(line[len("RESULT") :])
    one, four = out["1"], out["4"]
    assert one["rays"] == four["rays"]
    # Each device holds a quarter (the padding is under one entry a device): memory does not
    # grow with the device count.
    assert len(four["per_device"]) == 4 and sum(four["per_device"]) == four["total"]
    assert four["total"] - one["total"] < 4 * 4
    # The gather of the drawn rows is partitioned (masked local gather + all-reduce of the
    # batch): no collective moves the training pixels.
    n = four["total"] // 4
    big = [
        ln
        for ln in four["hlo"].splitlines()
        if "all-gather(" in ln and (f"s32[{n}]" in ln or f"s32[{4 * n}]" in ln)
    ]
    assert not big, big[:2]
    # Nor one the batch (64 rays): the skipping sampler's per-ray scatters are split across
    # the devices (before, XLA gathered every device's [rays, candidates] indices to scatter
    # them all on each: evaluation twice as slow on 2 devices).
    batch = [ln for ln in four["hlo"].splitlines()
             if "all-gather(" in ln and re.search(r"\[64,[0-9]{2,}", ln)]  # fmt: skip
    assert not batch, batch[:2]
    assert one["loss"] == pytest.approx(four["loss"], rel=1e-4)  # same batches
    # An evaluation call holds the same rays with 4 devices as with 1 (before: a chunk on
    # each device, 4x the memory): 64 = 4 x 16; 30 rays, 8 a device; 62 padded to 4 x 16.
    assert out["layout"] == [[16, 4], [8, 4], [16, 4], [1, 3]]
    assert out["unwaited"] == 5 + 1 + 400  # finished, not hung in a collective
    g1, g4 = out["grid"]["1"], out["grid"]["4"]
    (rows,) = g1["params"]
    assert g4["params"] == [rows] * 4  # the parameters whole on every device
    assert g4["mu"] == g4["nu"] == [rows // 4] * 4  # the table's moments split
    assert g1["loss"] == pytest.approx(g4["loss"], rel=1e-4)  # the same updates
    assert out["grid"]["evaluation"] == [[1], True, 5]  # one device, no optimiser state


def test_bench_scale_scene_variant(tmp_path):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    import bench_scale

    from nerfvol.scenes.loader import load_scene

    for name in ("default", "bricks"):
        path = bench_scale.scene_variant(f"synthetic_scenes/{name}.toml", 7, 3, tmp_path)
        s, ref = load_scene(path), load_scene(f"synthetic_scenes/{name}.toml")
        assert (s.rig.train, s.rig.val, s.rig.test) == (7, 0, 3)
        assert s.primitives == ref.primitives and s.rig.width == ref.rig.width
