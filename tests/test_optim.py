"""The training optimiser (nerfvol/optim.py) against optax's, and its one-pass table kernel
(nerfvol/_native/adam.cc) against the same update in pure JAX.

The references cannot share its bug: optax's own ``chain(clip_by_global_norm,
multi_transform({grid: adam, mlp: adam}))`` (what ``optim.update = "optax"`` builds) and
optax's ``clip_by_global_norm``. The kernel comparisons are skipped where it is not built (CI
sets NERFVOL_NATIVE=1: there a kernel that fails to build fails instead).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from nerfvol import native, optim
from nerfvol import train as T
from nerfvol.config import OptimConfig
from nerfvol.encoding import GridSpec, GridTables
from nerfvol.field import FieldConfig

FCFG = FieldConfig(encoding="hashgrid", grid_lr_scale=10.0, grid_eps=1e-15)
SPEC = GridSpec((3, 9, 40), 8, 2)  # dense and hashed levels: 64 + 1000 + 256 rows


@pytest.fixture
def kernel():
    if not native.enabled():
        pytest.skip(f"fused kernel not built: {native.status().get('error', 'disabled')}")


def _params(dtype=jnp.float32, seed=0):
    k = jax.random.split(jax.random.PRNGKey(seed), 3)
    table = 1e-4 * jax.random.uniform(k[0], (SPEC.num_rows, 2), dtype, -1, 1)
    return {
        "grid": GridTables(table, SPEC),
        "sigma": {"w": jax.random.normal(k[1], (8, 1), dtype), "b": jnp.zeros((1,), dtype)},
        "rgb": {"w": jax.random.normal(k[2], (8, 3), dtype), "b": jnp.zeros((3,), dtype)},
    }


def _grads(params, step, scale):
    """Gradients of ``scale`` with about 60 % of the table's rows exactly zero (untouched)."""
    key = jax.random.PRNGKey(100 + step)
    g = jax.tree_util.tree_map(
        lambda p: scale * jax.random.normal(jax.random.fold_in(key, p.size), p.shape, p.dtype),
        params,
    )
    rows = jax.random.uniform(jax.random.fold_in(key, 1), (SPEC.num_rows, 1)) < 0.4
    return {**g, "grid": GridTables(g["grid"].table * rows, SPEC)}


# Scales from tiny (a table's typical gradient) to huge (clipping at 1 triggers).
SCALES = (1e-3, 1e-12, 5.0, 1e-6, 1e3, 0.0, 1e-2)


def _run(opt, params, update_only):
    state = opt.init(params)
    out = []
    for i, scale in enumerate(SCALES):
        g = _grads(params, i, scale)
        if update_only:
            u, state = opt.update(g, state, params)
            params = optax.apply_updates(params, u)
        else:
            params, state = jax.jit(opt.apply)(g, state, params)
        out.append(params)
    return out, state


def _close(a, b, rtol, atol):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(x, y, rtol=rtol, atol=atol)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_field_adam_is_optax_s_chain(dtype):
    """Seven steps (warm-up, clipping on and off, all-zero gradients): parameters and both
    moments as optax's chain computes them, through ``update`` and through ``apply`` (pure
    JAX here: the kernel's own test is below), float32 and float64."""
    with jax.enable_x64(dtype == jnp.float64), native.disabled():
        params = _params(dtype)
        ocfg = OptimConfig(lr=1e-2, warmup_steps=3, grad_clip=1.0)
        ours = T.make_optimizer(ocfg, 20, FCFG)
        ref = T.make_optimizer(dataclasses.replace(ocfg, update="optax"), 20, FCFG)
        assert isinstance(ours, optim.FieldAdam) and not hasattr(ref, "apply")
        want, ref_state = _run(ref, params, update_only=True)
        adam_state = ref_state[1].inner_states["grid"].inner_state[0]  # optax's for the tables
        # Clipping rounds differently (g * (1 / norm) vs g / norm: an ulp) and Adam's first
        # moment can cancel (b1 m = -(1 - b1) g), so the tolerance is absolute, a millionth
        # of the summed steps of the tables' learning rate (0.1 here). In float64 too the
        # learning rate is float32 (optax casts its schedules), and two compilations of the
        # warm-up's a + (b - a) t may round it apart by an ulp (with and without a fused
        # multiply-add: 0.034000009 against 0.034000006 at step 1): 2^-23 of the summed steps.
        rtol, atol = (2e-6, 1e-6) if dtype == jnp.float32 else (1e-13, 2.0**-23 * 0.7)
        for update_only in (True, False):
            got, state = _run(ours, params, update_only)
            for a, b in zip(got, want, strict=True):
                _close(a, b, rtol, atol)
            assert int(state.count) == len(SCALES)
            for ours_m, ref_m in ((state.mu, adam_state.mu), (state.nu, adam_state.nu)):
                ref_t = np.asarray(ref_m["grid"].table)  # to a rounding of the moment's scale
                scale = np.abs(ref_t).max()  # (the first moment cancels: see above)
                np.testing.assert_allclose(ours_m["grid"].table, ref_t, rtol, rtol * scale)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_table_kernel_is_the_pure_jax_update(kernel, dtype):
    """``apply`` with the one-pass kernel against ``apply`` in pure JAX: same parameters and
    moments (to a rounding: the compiler may fuse a multiply-add), the kernel in the program,
    and non-finite gradients giving NaN in the same places."""
    with jax.enable_x64(dtype == jnp.float64):
        params = _params(dtype)
        opt = T.make_optimizer(OptimConfig(warmup_steps=2), 20, FCFG)
        hlo = jax.jit(opt.apply).lower(_grads(params, 0, 1.0), opt.init(params), params)
        assert native.TARGETS[("adam", "update")] in hlo.as_text()
        got, s_got = _run(opt, params, update_only=False)
        with native.disabled():
            want, s_want = _run(opt, params, update_only=False)
        rtol, atol = (1e-6, 1e-12) if dtype == jnp.float32 else (1e-14, 1e-24)
        for a, b in zip(got, want, strict=True):
            _close(a, b, rtol, atol)
        _close((s_got.mu, s_got.nu), (s_want.mu, s_want.nu), rtol, atol**2)

        g = _grads(params, 0, 1e-3)
        bad = g["grid"].table.at[5, 1].set(jnp.nan).at[70, 0].set(jnp.inf)
        g = {**g, "grid": GridTables(bad, SPEC)}
        fused = jax.jit(opt.apply)(g, opt.init(params), params)[0]["grid"].table
        with native.disabled():
            plain = jax.jit(opt.apply)(g, opt.init(params), params)[0]["grid"].table
        np.testing.assert_array_equal(np.isnan(fused), np.isnan(plain))
        assert np.isnan(fused).all()  # a non-finite gradient norm poisons every clipped entry


def test_training_step_updates_the_table_in_place(kernel):
    """In the jitted training step (state donated) the kernel's results alias its inputs and
    no table-sized copy is made around it: the point of the kernel."""
    from nerfvol.field import NeuralField
    from nerfvol.render import Renderer

    fcfg = FieldConfig(encoding="hashgrid", grid_levels=2, grid_min_res=4, grid_max_res=16,
                       grid_log2_size=10, width=8, grid_depth=1)  # fmt: skip
    renderer = Renderer(box_min=(-1.0,) * 3, box_max=(1.0,) * 3, num_samples=8, num_fine=0)
    opt = T.make_optimizer(OptimConfig(), 8, fcfg)
    state = T.init_state(0, fcfg, opt)
    o = jnp.broadcast_to(jnp.array([0.0, 0.0, 3.0]), (64, 3))
    d = jnp.broadcast_to(jnp.array([0.0, 0.0, -1.0]), (64, 3))
    step = T.make_step(NeuralField(renderer.box_min, renderer.box_max), renderer, opt, 16,
                       T.data_mesh(jax.devices()[:1]))  # fmt: skip
    data = T.RayData(o, d, jnp.full((64, 3), 0.5))
    text = step.lower(state, data).compile().as_text()
    rows = state.params["grid"].table.shape[0]
    call = [ln for ln in text.splitlines() if "NerfvolAdam" in ln]
    assert len(call) == 1 and "output_to_operand_aliasing" in call[0]
    assert not [ln for ln in text.splitlines() if f"[{rows},2]" in ln and " copy(" in ln]
    state, m = step(state, data)
    assert np.isfinite(m["loss"]) and int(state.opt_state.count) == 1


def test_clip_by_global_norm_is_optax_s_as_one_factor():
    """optim.clip_by_global_norm (one scalar factor, fusable into Adam) against optax's:
    bit for bit where clipping does not trigger, to rounding where it does, and the same
    non-finite results (a NaN or inf norm gives NaN / 0 as optax's does)."""
    ours, ref = optim.clip_by_global_norm(1.0), optax.clip_by_global_norm(1.0)
    assert ours.init({"a": jnp.zeros(3)}) == ref.init({"a": jnp.zeros(3)})  # same state tree
    key = jax.random.PRNGKey(3)
    for scale in (1e-3, 0.5, 2.0, 1e6, 0.0):
        g = {
            "w": scale * jax.random.normal(key, (7, 5)),
            "t": scale * jax.random.normal(jax.random.fold_in(key, 1), (11,)),
        }
        a, _ = ours.update(g, ours.init(g))
        b, _ = ref.update(g, ref.init(g))
        norm = float(optax.tree.norm(g))
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
            if norm < 1.0:
                np.testing.assert_array_equal(x, y)
            else:
                np.testing.assert_allclose(x, y, rtol=3e-7, atol=0)
        if norm >= 1.0:
            assert float(optax.tree.norm(a)) == pytest.approx(1.0, rel=1e-6)
    for bad in (jnp.nan, jnp.inf):
        g = {"w": jnp.array([1.0, bad, 2.0])}
        a, _ = ours.update(g, ours.init(g))
        b, _ = ref.update(g, ref.init(g))
        np.testing.assert_array_equal(np.isnan(a["w"]), np.isnan(b["w"]))
        np.testing.assert_array_equal(a["w"][~np.isnan(a["w"])], b["w"][~np.isnan(b["w"])])


def test_field_adam_names_what_is_wrong():
    group = optim.Group(lambda count: 1e-2, 1e-8)
    with pytest.raises(ValueError, match=r"fused names unknown groups \['tables'\]"):
        optim.field_adam({"mlp": group}, lambda p: "mlp", b1=0.9, b2=0.99, grad_clip=0.0,
                         fused=frozenset({"tables"}))  # fmt: skip
    opt = optim.field_adam({"mlp": group}, lambda p: "other", b1=0.9, b2=0.99, grad_clip=0.0)
    params = {"w": jnp.zeros(3)}
    with pytest.raises(ValueError, match=r"leaves labelled \['other'\]; groups are \['mlp'\]"):
        opt.update(params, opt.init(params), params)


def test_a_checkpoint_with_optax_s_state_resumes_with_the_same_moments(tmp_path):
    """A run saved with optax's chain (``optim.update = "optax"``, the layout of nerfvol's
    checkpoints before ``field_adam``) restored into the default optimiser (``train.restore``,
    what resume and ``load_run`` use): same parameters, count and moments, and the next step
    then matches the optax run's next step."""
    from nerfvol import checkpoint as ckpt
    from nerfvol import testing as NT

    scene = NT.one_sphere()
    split = NT.exact_views(scene, "train")
    from nerfvol import config as C

    small = ["field.encoding=hashgrid", "field.grid_levels=2", "field.grid_max_res=16",
             "field.grid_log2_size=10", "field.width=16", "sampling.skip=none",
             "sampling.num_samples=8", "train.batch_rays=64", "train.steps=6"]  # fmt: skip
    cfg_optax = C.apply_overrides(C.Config(), [*small, "optim.update=optax"])
    cfg = C.apply_overrides(C.Config(), small)
    old = T.setup(cfg_optax, scene, split)
    state = old.state
    for _ in range(3):
        state, _ = old.step(state, old.data)
    path = ckpt.save(tmp_path / "step_3.npz", state, {})
    new = T.setup(cfg, scene, split)
    with pytest.raises(ckpt.CheckpointError, match="does not match"):
        ckpt.load(path, new.state)  # the layouts differ: a plain load refuses it
    restored, _ = T.restore(path, new)
    assert isinstance(restored.opt_state, optim.FieldAdamState)
    assert int(restored.opt_state.count) == 3 and int(restored.step) == 3
    tables = state.opt_state[-1].inner_states["grid"].inner_state[0]
    np.testing.assert_array_equal(restored.opt_state.mu["grid"].table, tables.mu["grid"].table)
    np.testing.assert_array_equal(restored.opt_state.nu["grid"].table, tables.nu["grid"].table)
    mlp = state.opt_state[-1].inner_states["mlp"].inner_state[0]
    np.testing.assert_array_equal(restored.opt_state.mu["sigma"]["w"], mlp.mu["sigma"]["w"])
    after_old, _ = old.step(state, old.data)
    after_new, _ = new.step(restored, new.data)
    _close(after_new.params, after_old.params, rtol=1e-5, atol=1e-7)


def test_learning_rate_zero_is_the_field_s_own():
    """``optim.lr = 0`` (the default) trains each field at its encoding's rate: the grid
    field at 4e-2 (its tables at ``grid_lr_scale`` times that), the frequency MLP at 1e-2; an
    explicit rate wins. The optimiser built at 0 moves the parameters exactly as one built
    with the field's rate written out."""
    mlp = FieldConfig(encoding="frequency")
    assert T.learning_rate(OptimConfig(), FCFG) == 4e-2
    assert T.learning_rate(OptimConfig(), mlp) == T.learning_rate(OptimConfig()) == 1e-2
    assert T.learning_rate(OptimConfig(lr=3e-3), FCFG) == 3e-3
    with native.disabled():
        params = _params()
        auto = T.make_optimizer(OptimConfig(warmup_steps=3), 20, FCFG)
        spelled = T.make_optimizer(OptimConfig(lr=4e-2, warmup_steps=3), 20, FCFG)
        slow = T.make_optimizer(OptimConfig(lr=1e-2, warmup_steps=3), 20, FCFG)
        got, want, other = (_run(o, params, True)[0][-1] for o in (auto, spelled, slow))
    _close(got, want, 0, 0)
    moved = lambda p: np.abs(np.asarray(p["grid"].table) - np.asarray(params["grid"].table))  # noqa: E731
    assert moved(got).max() > 2 * moved(other).max()  # the rate is not the old 1e-2
