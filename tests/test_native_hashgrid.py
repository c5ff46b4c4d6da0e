"""The fused CPU hash-grid kernel (nerfvol/_native/hashgrid.cc) against the pure-JAX encoding.

The pure-JAX ``hashgrid_encode`` (``encoding._hashgrid_xla``) is the reference: it runs on
every other platform and has its own tests (tests/test_encoding.py). Features and gradients
(table and positions) must agree, float32 and float64, on dense levels, hashed levels whose
table is smaller than the level's grid (collisions), level counts from 1 to 16, points on cell
faces and corners, on the box's faces and outside it; under jit, grad, vmap, forward mode,
second order, both reverse strategies, and sharded over host devices (a subprocess).

Every comparison is skipped (not run against itself) where the kernel is not built; CI sets
NERFVOL_NATIVE=1, where a kernel that fails to build fails here instead.
"""

import json
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from nerfvol import native
from nerfvol.encoding import GridSpec, GridTables, _hashgrid_xla, hashgrid_encode

SPECS = {
    # every level dense (tables hold the whole grid)
    "dense L2": GridSpec((2, 5), 12, 2),
    # hashed levels with tables far smaller than the grid: collisions everywhere
    "hashed small table L3": GridSpec((3, 9, 40), 6, 2),
    # the config's extremes: one level; 16 levels; F = 1 and F = 3 (the generic width)
    "one level F4": GridSpec((7,), 9, 4),
    "L16 F1": GridSpec(tuple(range(2, 34, 2)), 10, 1),
    "L4 F3": GridSpec((1, 4, 16, 33), 8, 3),
}


@pytest.fixture
def kernel():
    """Skip where the kernel is not built (``enabled`` raises under NERFVOL_NATIVE=1)."""
    if not native.enabled():
        pytest.skip(f"fused kernel not built: {native.status().get('error', 'disabled')}")


def _points(spec, n, dtype, seed=0):
    """Random points in and around the box, plus points on cell faces and corners of every
    level and on the box's faces and corners."""
    rng = np.random.default_rng(seed)
    x = [rng.uniform(-1.3, 1.3, (n, 3))]
    for r in spec.resolutions:
        k = rng.integers(0, r + 1, (4, 3))
        corner = -1.0 + 2.0 * k / r  # a vertex of this level
        face = corner.copy()
        face[:, 1:] = rng.uniform(-1, 1, (4, 2))  # on a cell face (x fixed to a vertex plane)
        x += [corner, face]
    x.append(np.array([[-1, -1, -1], [1, 1, 1], [1, -1, 0.3], [-1, 0.2, 1], [2, -3, 0.5]]))
    return jnp.asarray(np.concatenate(x), dtype)


def _grid(spec, dtype, seed=1):
    table = jax.random.uniform(jax.random.key(seed), (spec.num_rows, spec.features), dtype, -1, 1)
    return GridTables(table, spec)


def _values_and_grads(grid, x):
    def loss(table, x):
        out = hashgrid_encode(GridTables(table, grid.spec), x)
        r = jax.random.normal(jax.random.key(7), out.shape, out.dtype)
        return jnp.sum(out * r), out

    (_, out), grads = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))(grid.table, x)
    return out, grads


def _close(a, b, tol, what):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and np.all(np.isfinite(a)), what
    scale = np.max(np.abs(b)) + 1e-30
    np.testing.assert_allclose(a / scale, b / scale, rtol=0, atol=tol, err_msg=what)


def test_kernel_is_used(kernel):
    spec = SPECS["hashed small table L3"]
    grid, x = _grid(spec, jnp.float32), _points(spec, 16, jnp.float32)
    fwd = jax.jit(hashgrid_encode).lower(grid, x).as_text()
    rev = jax.jit(jax.grad(lambda g: jnp.sum(hashgrid_encode(g, x)))).lower(grid).as_text()
    assert native.TARGETS[("hashgrid", "forward")] in fwd
    assert native.TARGETS[("hashgrid", "backward")] in rev
    with native.disabled():
        assert "Nerfvol" not in jax.jit(lambda g, x: hashgrid_encode(g, x)).lower(grid, x).as_text()


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("name", list(SPECS))
def test_matches_pure_jax(kernel, name, dtype):
    spec = SPECS[name]
    tol = 2e-6 if dtype == "float32" else 1e-13
    with jax.enable_x64(dtype == "float64"):
        grid, x = _grid(spec, jnp.dtype(dtype)), _points(spec, 200, jnp.dtype(dtype))
        out, (d_table, dx) = _values_and_grads(grid, x)
        with native.disabled():
            ref, (ref_table, ref_dx) = _values_and_grads(grid, x)
    _close(out, ref, tol, "features")
    _close(d_table, ref_table, tol, "d table")
    _close(dx, ref_dx, tol, "d x")
    assert np.any(np.asarray(ref_dx) == 0) and np.any(np.asarray(ref_dx) != 0)  # outside: 0


@pytest.mark.slow
@pytest.mark.parametrize("strategy", list(native.HASHGRID_STRATEGIES))
def test_reverse_strategies_agree(kernel, strategy):
    """Both ways of accumulating the table gradient (by level, by partial tables) give the
    reference's gradients, with and without the position gradient."""
    spec = SPECS["L4 F3"]
    grid, x = _grid(spec, jnp.float32), _points(spec, 3000, jnp.float32)
    g = jax.random.normal(jax.random.key(3), x.shape[:-1] + (spec.output_size,))

    def enc(table, x):
        return native.fused_hashgrid(table, x, spec, _hashgrid_xla, strategy=strategy)

    ref_t, ref_x = jax.vjp(lambda t, x: _hashgrid_xla(t, x, spec), grid.table, x)[1](g)
    both = jax.jit(lambda t, x: jax.vjp(enc, t, x)[1](g))(grid.table, x)
    only_t = jax.jit(jax.grad(lambda t: jnp.sum(enc(t, x) * g)))(grid.table)
    _close(both[0], ref_t, 2e-6, "d table")
    _close(both[1], ref_x, 2e-6, "d x")
    _close(only_t, ref_t, 2e-6, "d table alone")


@pytest.mark.slow
def test_check_grads_and_transforms(kernel):
    """check_grads (forward and reverse, second order) in float64; vmap over positions,
    over tables and of per-example gradients; forward mode against the reference."""
    spec = SPECS["hashed small table L3"]
    with jax.enable_x64(True):
        grid = _grid(spec, jnp.float64)
        x = jnp.asarray(np.random.default_rng(0).uniform(-0.9, 0.9, (6, 3)))  # off the faces
        f = lambda t, x: hashgrid_encode(GridTables(t, spec), x)  # noqa: E731
        check_grads(jax.jit(f), (grid.table, x), order=1, modes=("fwd", "rev"), eps=1e-6)
        xs = jnp.stack([x, -x])
        tables = jnp.stack([grid.table, 2 * grid.table])
        ref = lambda t, x: _hashgrid_xla(t, x, spec)  # noqa: E731
        per_ex = jax.grad(lambda t, x: jnp.sum(f(t, x) ** 2))
        per_ex_ref = jax.grad(lambda t, x: jnp.sum(ref(t, x) ** 2))
        pairs = [
            (jax.vmap(f, (None, 0))(grid.table, xs), jax.vmap(ref, (None, 0))(grid.table, xs)),
            (jax.vmap(f)(tables, xs), jax.vmap(ref)(tables, xs)),
            (jax.vmap(per_ex, (None, 0))(grid.table, xs), jax.vmap(per_ex_ref, (None, 0))(grid.table, xs)),
            (jax.jit(jax.vmap(per_ex))(tables, xs), jax.vmap(per_ex_ref)(tables, xs)),
            (jax.jacfwd(f, 1)(grid.table, x), jax.jacfwd(ref, 1)(grid.table, x)),
            (jax.hessian(lambda x: jnp.sum(f(grid.table, x) ** 2))(x),
             jax.hessian(lambda x: jnp.sum(ref(grid.table, x) ** 2))(x)),
        ]  # fmt: skip
        for k, (a, b) in enumerate(pairs):
            _close(a, b, 1e-12, f"transform {k}")


def test_other_platforms_lower_the_pure_jax_encoding(kernel):
    spec = SPECS["dense L2"]
    grid, x = _grid(spec, jnp.float32), _points(spec, 8, jnp.float32)
    f = jax.jit(jax.grad(lambda g: jnp.sum(hashgrid_encode(g, x))))
    gpu = f.trace(grid).lower(lowering_platforms=("cuda",)).as_text()
    both = f.trace(grid).lower(lowering_platforms=("cpu", "cuda")).as_text()
    assert "Nerfvol" not in gpu
    assert native.TARGETS[("hashgrid", "backward")] in both


SHARDED = textwrap.dedent(
    """
    import contextlib, json
    import jax, jax.numpy as jnp, numpy as np
    from jax.sharding import NamedSharding, PartitionSpec as P
    from nerfvol import native
    from nerfvol import config as C, train as T
    from nerfvol.encoding import GridSpec, GridTables, hashgrid_encode
    from nerfvol.field import FieldConfig, NeuralField
    from nerfvol.render import Renderer

    assert len(jax.devices()) == 2 and native.enabled()
    spec = GridSpec((3, 9, 40), 6, 2)
    table = jax.random.uniform(jax.random.key(0), (spec.num_rows, 2), jnp.float32, -1, 1)
    x = jax.random.uniform(jax.random.key(1), (64, 3), jnp.float32, -1.1, 1.1)
    loss = lambda t, x: jnp.sum(jnp.sin(hashgrid_encode(GridTables(t, spec), x)))
    grad = jax.jit(jax.grad(loss, argnums=(0, 1)))
    mesh = T.data_mesh()  # the training step's mesh (automatic axes)
    xs = jax.device_put(x, NamedSharding(mesh, P("data")))
    out = {"one": grad(table, x), "sharded_jit": grad(table, xs)}
    with native.shard_rays(mesh, "data"):
        out["shard_map"] = jax.jit(jax.grad(loss, argnums=(0, 1)))(table, xs)
    with native.disabled():
        out["ref"] = jax.jit(jax.grad(loss, argnums=(0, 1)))(table, x)
    res = {k: [np.asarray(a).ravel().tolist() for a in v] for k, v in out.items()}

    # the training step (rays sharded over both devices) against one device and pure JAX
    cfg = C.apply_overrides(C.Config(), ["optim.warmup_steps=2", "optim.lr=5e-3"])
    renderer = Renderer(box_min=(-1.0,) * 3, box_max=(1.0,) * 3, background=(0.1, 0.2, 0.3),
                        num_samples=8, num_fine=0)
    fcfg = FieldConfig(encoding="hashgrid", grid_levels=4, grid_min_res=4, grid_max_res=32,
                       grid_log2_size=10, grid_features=2, grid_depth=1, width=16)
    ff = NeuralField(renderer.box_min, renderer.box_max)
    o = jnp.broadcast_to(jnp.array([0.0, 0.0, 3.0]), (256, 3))
    d = jax.random.normal(jax.random.key(2), (256, 3)) * 0.2 + jnp.array([0.0, 0.0, -1.0])
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    data = T.RayData(o, d, 0.5 + 0.5 * d)
    for name, n, off in (("step1", 1, False), ("step2", 2, False), ("step_ref", 2, True)):
        with native.disabled() if off else contextlib.nullcontext():
            opt = T.make_optimizer(cfg.optim, 8, fcfg)
            state = T.init_state(0, fcfg, opt)
            step = T.make_step(ff, renderer, opt, 64, T.data_mesh(jax.devices()[:n]))
            hlo = step.lower(state, data).as_text()
            res[name + "_kernel"] = native.TARGETS[("hashgrid", "backward")] in hlo
            log = T.Logger(1)
            T.fit(state, step, data, 8, callbacks=[log], progress=False)
            res[name] = [h["loss"] for h in log.history]
    print("RESULT" + json.dumps(res))
    """
)


@pytest.mark.slow
def test_sharded_and_training_step(kernel, host_devices_env):
    """Points split over 2 host devices: under ``shard_rays`` (shard_map, the table gradient
    summed over the devices) and in a plain sharded jit (the kernel on whole arrays); a
    hash-grid training step on 1 and 2 devices (the kernel in it) against pure JAX."""
    env = host_devices_env(2)
    proc = subprocess.run([sys.executable, "-c", SHARDED], capture_output=True, text=True,
                          env=env, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT"))
    res = json.loads(line[len("RESULT") :])
    for k in ("one", "sharded_jit", "shard_map"):
        for a, b, what in zip(res[k], res["ref"], ("d table", "d x"), strict=True):
            _close(a, b, 2e-6, f"{k} {what}")
    assert len(res["step1"]) == 8
    assert res["step1_kernel"] and res["step2_kernel"] and not res["step_ref_kernel"]
    np.testing.assert_allclose(res["step1"], res["step_ref"], rtol=1e-4)
    np.testing.assert_allclose(res["step2"], res["step_ref"], rtol=1e-4)
