"""Training machinery: derived defaults, determinism, resume, atomic checkpoints, NaN stop."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol import checkpoint as ckpt
from nerfvol import config as C
from nerfvol import testing as NT
from nerfvol import train as T
from nerfvol.resolve import resolve
from nerfvol.scenes import Requirements

SCENE = NT.one_sphere()
TINY = NT.tiny_config()


def _data(scene=SCENE, renderer=None):
    v = _split(scene)
    return T.rays_from_views(v.camera, v.poses, v.color, renderer)


def _setup(cfg=TINY, steps=20):
    """The one setup path (``train.setup``) on SCENE's training views."""
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, steps=steps))
    su = T.setup(cfg, SCENE, _split())
    return su.renderer, su.optimizer, su.state, su.step, su.data


def _split(scene=SCENE):
    """The exact training views of ``scene`` (``nerfvol.testing.exact_views``, memoised)."""
    return NT.exact_views(scene, "train")


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(
        np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb)
    )


def test_derived_defaults_follow_the_scene():
    renderer, fcfg = resolve(C.Config(), SCENE)
    assert fcfg.viewdirs is False  # isotropic scene: no view branch
    assert renderer.use_box_bounds and renderer.box_min == (-1.0, -1.0, -1.0)
    assert renderer.background == (0.1, 0.1, 0.1)
    aniso = dataclasses.replace(SCENE, requirements=Requirements(isotropic=False))
    assert resolve(C.Config(), aniso)[1].viewdirs is True
    forced = C.apply_overrides(C.Config(), ["field.viewdirs=true", "sampling.bounds=global"])
    r2, f2 = resolve(forced, SCENE)
    assert f2.viewdirs is True and not r2.use_box_bounds
    half_diag = np.sqrt(3.0)
    assert r2.near == pytest.approx(3.0 - half_diag) and r2.far == pytest.approx(3.0 + half_diag)


@pytest.mark.slow
def test_missed_rays_are_dropped_from_training_data():
    renderer, _ = resolve(C.Config(), SCENE)
    all_rays = _data()
    kept = _data(renderer=renderer)
    assert kept.origins.shape[0] < all_rays.origins.shape[0]
    global_r, _ = resolve(C.apply_overrides(C.Config(), ["sampling.bounds=global"]), SCENE)
    assert _data(renderer=global_r).origins.shape[0] == all_rays.origins.shape[0]


@pytest.mark.slow
def test_loss_falls_and_same_seed_same_result():
    _, _, state, step, data = _setup()
    log = T.Logger(5)
    res = T.fit(state, step, data, 20, callbacks=[log], progress=False)
    losses = [h["loss"] for h in log.history]
    assert losses[-1] < losses[0]
    _, _, state2, step2, _ = _setup()
    log2 = T.Logger(5)
    res2 = T.fit(state2, step2, data, 20, callbacks=[log2], progress=False)
    assert _leaves_equal(res.state.params, res2.state.params)
    assert [h["loss"] for h in log2.history] == losses


@pytest.mark.slow
def test_resume_is_bit_for_bit(tmp_path):
    _, _, state, step, data = _setup()
    straight = T.fit(state, step, data, 20, progress=False).state
    _, _, state, step, _ = _setup()
    half = T.fit(state, step, data, 10, progress=False).state
    path = ckpt.save(tmp_path / "step_0000010.npz", half, C.to_dict(TINY))
    _, _, template, step, _ = _setup()
    restored, meta = ckpt.load(path, template)
    assert int(restored.step) == 10 and meta["config"]["train"]["batch_rays"] == 64
    resumed = T.fit(restored, step, data, 20, progress=False).state
    assert _leaves_equal(straight.params, resumed.params)
    assert _leaves_equal(straight.opt_state, resumed.opt_state)


def test_crash_during_save_keeps_previous_checkpoint(tmp_path, monkeypatch):
    _, _, state, step, data = _setup()
    state = T.fit(state, step, data, 3, progress=False).state
    good = ckpt.save(tmp_path / "checkpoints" / "step_0000003.npz", state, {})
    state = T.fit(state, step, data, 6, progress=False).state

    real_savez = np.savez

    def dying_savez(fh, **arrays):
        real_savez(fh, **dict(list(arrays.items())[:2]))  # part of the file is written...
        raise KeyboardInterrupt("killed mid-save")  # ...then the process dies

    monkeypatch.setattr(np, "savez", dying_savez)
    with pytest.raises(KeyboardInterrupt):
        ckpt.save(tmp_path / "checkpoints" / "step_0000006.npz", state, {})
    monkeypatch.undo()
    assert ckpt.latest(tmp_path) == good
    _, _, template, _, _ = _setup()
    restored, _ = ckpt.load(good, template)
    assert int(restored.step) == 3


def test_non_finite_loss_stops_with_step_and_keeps_checkpoint(tmp_path):
    _, _, state, step, data = _setup()
    saved = []

    def poisoned(state, data):
        new, m = step(state, data)
        if int(new.step) == 4:
            m = dict(m, loss=jnp.float32(np.nan))
        return new, m

    with pytest.raises(T.TrainingError, match="at step 4"):
        T.fit(
            state,
            poisoned,
            data,
            10,
            callbacks=[
                T.Every(
                    2,
                    lambda s: saved.append(
                        ckpt.save(tmp_path / f"step_{int(s.step):07d}.npz", s, {})
                    ),
                )
            ],
            progress=False,
        )
    assert [p.name for p in saved] == ["step_0000002.npz"]


def test_checkpoint_shape_mismatch_is_clear(tmp_path):
    _, _, state, _, _ = _setup()
    path = ckpt.save(tmp_path / "c.npz", state, {})
    bigger = C.apply_overrides(TINY, ["field.width=32"])
    _, opt, template, _, _ = _setup(bigger)
    with pytest.raises(ckpt.CheckpointError, match="does not match"):
        ckpt.load(path, template)
    with pytest.raises(FileNotFoundError):
        ckpt.load(tmp_path / "missing.npz", template)


def test_nan_camera_pose_is_a_clear_error():
    cam = SCENE.rig.camera()
    poses = SCENE.rig.poses("train").copy()
    poses[1, 0, 3] = np.nan
    with pytest.raises(T.TrainingError, match=r"pose\(s\) \[1\] contain NaN"):
        T.rays_from_views(cam, poses, np.zeros((3, cam.height, cam.width, 3)))


def test_set_up_is_one_program_each_with_the_eager_values():
    """init_state and camera_rays are one compiled program each (a set-up of a dozen eager
    programs per layer was most of a short run's compile), with the values of their eager
    form (the same code run eagerly, or with jax.disable_jit). Bitwise for the rays and the
    box test; to rounding for the state under the suite's fast compile (bitwise under XLA's
    default optimisation, where the main job's state was compared by hand)."""
    from nerfvol.field import FieldConfig
    from nerfvol.rays import camera_rays, intersect_box

    fc = FieldConfig(width=8, viewdirs=False, grid_levels=2, grid_max_res=16, grid_log2_size=8)
    opt = T.make_optimizer(C.Config().optim, 10, fc)
    compiled = []  # XLA compiles from here on (a listener stays registered: harmless)
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, seconds, **_: (
            compiled.append(event)
            if event == "/jax/core/compile/backend_compile_duration"
            else None
        )
    )
    state = T.init_state(12345, fc, opt)  # a seed no other test uses: a new program
    assert len(compiled) == 1
    eager = T._init_state.__wrapped__(12345, fc, opt)  # the same code, run eagerly
    a, b = jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(eager)
    assert len(a) == len(b) > 4
    for x, y in zip(a, b, strict=True):  # a multiply-add fused or not: an ulp of the range
        x, y = np.asarray(x), np.asarray(y)
        ulp = np.finfo(np.float32).eps * np.max(np.abs(y)) if y.dtype.kind == "f" else 0
        np.testing.assert_allclose(x, y, rtol=0, atol=2 * ulp)

    cam, pose = SCENE.rig.camera(), jnp.asarray(SCENE.rig.poses("test")[0], jnp.float32)
    rays = camera_rays(cam, pose)
    with jax.disable_jit():
        ref = camera_rays(cam, pose)
        ref_box = intersect_box(ref.origins, ref.directions, *SCENE.bounds)
    for x, y in zip((*rays, *intersect_box(rays.origins, rays.directions, *SCENE.bounds)),
                    (*ref, *ref_box), strict=True):  # fmt: skip
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # Random rays too: origins inside and outside the box, a tenth of the components 0.
    rng = np.random.default_rng(0)
    o = (3 * rng.normal(size=(4096, 3))).astype(np.float32)
    d = np.where(rng.uniform(size=(4096, 3)) < 0.1, 0, rng.normal(size=(4096, 3)))
    d = d.astype(np.float32)
    with jax.disable_jit():
        ref_box = intersect_box(o, d, *SCENE.bounds)
    for x, y in zip(intersect_box(o, d, *SCENE.bounds), ref_box, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
