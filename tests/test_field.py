"""Field, encoding and renderer: shapes, the isotropic default, exact background for misses."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol import field
from nerfvol.encoding import encode, encoded_size
from nerfvol.render import Renderer, render_flat, render_rays, render_rays_jit


def test_encoding_layout_and_size():
    x = jnp.array([[0.25, -0.5, 1.0]])
    e = encode(x, 3)
    assert e.shape == (1, encoded_size(3, 3)) == (1, 21)
    np.testing.assert_allclose(e[0, :3], x[0])
    np.testing.assert_allclose(e[0, 3:6], np.sin(np.pi * np.asarray(x[0])), atol=1e-6)
    np.testing.assert_allclose(e[0, 6:9], np.cos(np.pi * np.asarray(x[0])), atol=1e-6)
    np.testing.assert_allclose(e[0, 9:12], np.sin(2 * np.pi * np.asarray(x[0])), atol=1e-6)
    assert encode(x, 0) is x


@pytest.mark.slow
@pytest.mark.parametrize("viewdirs", [False, True])
def test_field_shapes_ranges_and_structure(viewdirs):
    cfg = field.FieldConfig(width=32, depth=3, num_freqs=4, viewdirs=viewdirs, num_dir_freqs=2)
    params = field.init(jax.random.PRNGKey(0), cfg)
    assert ("view" in params) == viewdirs
    x = jax.random.uniform(jax.random.PRNGKey(1), (5, 7, 3), minval=-1, maxval=1)
    d = x / jnp.linalg.norm(x, axis=-1, keepdims=True)
    sigma, rgb = field.apply(params, x, d if viewdirs else None)
    assert sigma.shape == (5, 7) and rgb.shape == (5, 7, 3)
    assert bool(jnp.all(sigma >= 0)) and bool(jnp.all((rgb >= 0) & (rgb <= 1)))
    if viewdirs:
        _, rgb2 = field.apply(params, x, -d)
        assert not bool(jnp.allclose(rgb, rgb2))  # the branch is really used
        with pytest.raises(ValueError, match="view-direction"):
            field.apply(params, x)


@pytest.mark.parametrize("viewdirs", [False, True])
def test_decoder_is_the_written_out_mlp(viewdirs):
    """``decode`` against the architecture written out in float64 numpy, one product a layer:
    the trunk (ReLU), the density head, then the colour head, or the bottleneck, the view
    layer (ReLU) and the colour head; the same activations."""
    cfg = field.FieldConfig(width=16, depth=2, num_freqs=2, viewdirs=viewdirs, num_dir_freqs=2)
    with jax.enable_x64(True):
        params = field.init(jax.random.PRNGKey(3), cfg, jnp.float64)
        x = jax.random.uniform(jax.random.PRNGKey(4), (9, 3), jnp.float64, -1, 1)
        d = x / jnp.linalg.norm(x, axis=-1, keepdims=True)
        sigma, rgb = field.decode(params, encode(x, 2), d if viewdirs else None)
        np_p = jax.tree_util.tree_map(
            np.asarray, {k: v for k, v in params.items() if k != "encoding"}
        )

        def dense(layer, h):
            return h @ layer["w"] + layer["b"]

        h = np.asarray(encode(x, 2))
        for layer in np_p["trunk"]:
            h = np.maximum(dense(layer, h), 0.0)
        want_sigma = field.density_activation(jnp.asarray(dense(np_p["sigma"], h)[:, 0]), bias=0.0)
        if viewdirs:
            b = dense(np_p["bottleneck"], h)
            h = np.maximum(
                dense(np_p["view"], np.concatenate([b, np.asarray(encode(d, 2))], -1)), 0
            )
        want_rgb = field.color_activation(jnp.asarray(dense(np_p["rgb"], h)))
        np.testing.assert_allclose(sigma, want_sigma, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(rgb, want_rgb, rtol=1e-12, atol=1e-15)


def test_isotropic_field_is_smaller():
    iso = field.num_params(field.init(jax.random.PRNGKey(0), field.FieldConfig()))
    view = field.num_params(field.init(jax.random.PRNGKey(0), field.FieldConfig(viewdirs=True)))
    assert iso < view


@pytest.mark.slow
def test_field_gradients_finite_at_extreme_inputs():
    params = field.init(jax.random.PRNGKey(0), field.FieldConfig(width=16, depth=2))
    x = jnp.array([[0.0, 0.0, 0.0], [1e6, -1e6, 3.0]])
    g = jax.grad(lambda p: jnp.sum(field.apply(p, x)[0]) + jnp.sum(field.apply(p, x)[1]))(params)
    assert all(bool(jnp.all(jnp.isfinite(v))) for v in jax.tree_util.tree_leaves(g))


def _renderer(**kw):
    return Renderer(
        box_min=(-1.0, -1.0, -1.0), box_max=(1.0, 1.0, 1.0), background=(0.2, 0.4, 0.6), **kw
    )


BOX_FIELD = field.NeuralField((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))


@pytest.mark.slow
def test_rays_missing_the_box_return_background_exactly():
    params = field.init(
        jax.random.PRNGKey(0), field.FieldConfig(width=16, depth=2, density_bias=5.0)
    )
    o = jnp.array([[-3.0, 2.0, 0.0], [-3.0, 0.0, 0.0]])
    d = jnp.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    for r in (_renderer(num_samples=8), _renderer(num_samples=8, num_fine=8, rule="linear")):
        out = render_rays_jit(BOX_FIELD, params, r, o, d, jax.random.PRNGKey(1))
        np.testing.assert_array_equal(out.color[0], np.float32([0.2, 0.4, 0.6]))
        assert float(out.opacity[0]) == 0.0
        assert float(out.opacity[1]) > 0.5  # the dense field is seen by the hitting ray


def test_samples_stay_inside_the_box():
    # A field that is infinitely dense outside the box would show through if sampled there.
    r = _renderer(num_samples=16)
    seen = []

    def spy(params, x, d=None):
        seen.append(x)
        return jnp.zeros(x.shape[:-1]), jnp.zeros(x.shape)

    o = jax.random.normal(jax.random.PRNGKey(0), (64, 3)) * 3
    d = -o / jnp.linalg.norm(o, axis=-1, keepdims=True)
    render_rays(spy, None, r, o, d, jax.random.PRNGKey(2))
    assert float(jnp.max(jnp.abs(seen[0]))) <= 1.0 + 1e-5


@pytest.mark.slow
def test_render_flat_chunking_matches_direct():
    params = field.init(jax.random.PRNGKey(0), field.FieldConfig(width=16, depth=2))
    r = _renderer(num_samples=8, num_fine=4)
    o = jnp.broadcast_to(jnp.array([0.0, 0.0, 3.0]), (37, 3))
    d = jnp.stack([jnp.linspace(-0.2, 0.2, 37), jnp.zeros(37), -jnp.ones(37)], -1)
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    a = render_flat(BOX_FIELD, params, r, o, d, chunk=8)
    b = render_rays_jit(BOX_FIELD, params, r, o, d)
    np.testing.assert_allclose(a.color, b.color, atol=1e-6)
    assert a.color.shape == (37, 3)


def test_global_bounds_need_valid_range():
    with pytest.raises(ValueError, match="near"):
        _renderer(use_box_bounds=False, near=2.0, far=1.0)


# ----------------------------------------------------------------------------- grid field

GRID = dict(encoding="hashgrid", grid_levels=4, grid_min_res=4, grid_max_res=32, grid_log2_size=10)


@pytest.mark.slow
@pytest.mark.parametrize("viewdirs", [False, True])
def test_hashgrid_field_shapes_ranges_and_view_branch(viewdirs):
    cfg = field.FieldConfig(width=16, viewdirs=viewdirs, num_dir_freqs=2, **GRID)
    params = field.init(jax.random.PRNGKey(0), cfg)
    assert "grid" in params and len(params["trunk"]) == cfg.grid_depth == 1
    assert ("view" in params) == viewdirs
    assert params["trunk"][0]["w"].shape == (4 * cfg.grid_features, 16)
    x = jax.random.uniform(jax.random.PRNGKey(1), (5, 7, 3), minval=-1, maxval=1)
    d = x / jnp.linalg.norm(x, axis=-1, keepdims=True)
    apply = jax.jit(field.apply)  # needs no config: the grid's layout is in the pytree
    sigma, rgb = apply(params, x, d if viewdirs else None)
    assert sigma.shape == (5, 7) and rgb.shape == (5, 7, 3)
    assert bool(jnp.all(sigma >= 0)) and bool(jnp.all((rgb >= 0) & (rgb <= 1)))
    if viewdirs:
        assert not bool(jnp.allclose(rgb, apply(params, x, -d)[1]))


def test_hashgrid_field_gradients_finite_at_faces_and_outside():
    params = field.init(jax.random.PRNGKey(0), field.FieldConfig(width=16, **GRID))
    x = jnp.array([[1.0, 1.0, 1.0], [-1.0, -1.0, -1.0], [1e6, -1e6, 3.0], [0.0, 0.0, 0.0]])

    def loss(p):
        s, c = field.apply(p, x)
        return jnp.sum(s) + jnp.sum(c)

    g = jax.jit(jax.grad(loss))(params)
    assert all(bool(jnp.all(jnp.isfinite(v))) for v in jax.tree_util.tree_leaves(g))
    assert float(jnp.abs(g["grid"].table).max()) > 0


@pytest.mark.slow
def test_grid_tables_get_their_own_adam_epsilon():
    # A table row's gradient is small and sparse; with eps = 1e-8 Adam's step for a gradient of
    # 1e-12 is ~1e-4 of the learning rate, with the tables' eps = 1e-15 it is the full rate.
    from nerfvol.config import OptimConfig
    from nerfvol.train import make_optimizer

    fcfg = field.FieldConfig(width=8, grid_lr_scale=1.0, **GRID)
    params = field.init(jax.random.PRNGKey(0), fcfg)
    grads = jax.tree_util.tree_map(lambda p: jnp.full_like(p, 1e-12), params)
    ocfg = OptimConfig(lr=1e-2, warmup_steps=0, grad_clip=0.0)

    def first_step(opt):
        upd, _ = opt.update(grads, opt.init(params), params)
        return float(jnp.abs(upd["grid"].table).max()), float(jnp.abs(upd["sigma"]["w"]).max())

    table_sep, mlp_sep = first_step(make_optimizer(ocfg, 10, fcfg))
    with pytest.warns(UserWarning, match="grid_lr_scale"):  # the tables' settings need field=
        table_one, mlp_one = first_step(make_optimizer(ocfg, 10))
    np.testing.assert_allclose(table_sep, 1e-2, rtol=1e-3)  # |m / sqrt(v)| = 1 at step 1
    assert table_one < 1e-5 and mlp_sep == pytest.approx(mlp_one)
    scaled = make_optimizer(ocfg, 10, dataclasses.replace(fcfg, grid_lr_scale=3.0))
    assert first_step(scaled)[0] == pytest.approx(3e-2, rel=1e-3)


def test_hashgrid_config_keys_and_checkpoint_round_trip(tmp_path):
    from nerfvol import checkpoint
    from nerfvol.config import Config as TrainingConfig
    from nerfvol.config import ConfigError, apply_overrides

    cfg = apply_overrides(TrainingConfig(), ["field.encoding=hashgrid", "field.grid_levels=4"])
    assert cfg.field.encoding == "hashgrid" and cfg.field.grid_levels == 4
    with pytest.raises(ConfigError, match="frequency"):
        apply_overrides(TrainingConfig(), ["field.encoding=grid"])
    with pytest.raises(ValueError, match="min_res"):
        field.init(jax.random.PRNGKey(0), field.FieldConfig(**{**GRID, "grid_min_res": 64}))
    params = field.init(jax.random.PRNGKey(0), field.FieldConfig(width=8, **GRID))
    path = checkpoint.save(tmp_path / "c.npz", params, {})
    template = field.init(jax.random.PRNGKey(1), field.FieldConfig(width=8, **GRID))
    restored, _ = checkpoint.load(path, template)
    np.testing.assert_array_equal(restored["grid"].table, params["grid"].table)
    assert restored["grid"].spec == params["grid"].spec


# ----------------------------------------------------------------------------- encoding registry

SHARED_KEYS = {"width", "viewdirs", "num_dir_freqs", "density_bias", "encoding"}


def test_every_config_key_is_shared_or_read_by_a_registered_encoding():
    from nerfvol.encoding import ENCODINGS

    keys = {f.name for f in dataclasses.fields(field.FieldConfig)}
    read = {k for enc in ENCODINGS.values() for k in enc.keys}
    assert keys == SHARED_KEYS | read and not SHARED_KEYS & read
    choices = field.FieldConfig.__dataclass_fields__["encoding"].metadata["choices"]
    assert choices == tuple(ENCODINGS)


@pytest.mark.parametrize("name", ["frequency", "hashgrid"])
def test_apply_dispatches_on_the_encoding_tag(name):
    from nerfvol.encoding import EncodingTag

    cfg = field.FieldConfig(width=8, encoding=name, **({} if name == "frequency" else GRID_SMALL))
    params = field.init(jax.random.PRNGKey(0), cfg)
    assert isinstance(params["encoding"], EncodingTag) and params["encoding"].name == name
    # The tag is static structure: no leaf, so jit, optax and checkpoints never see it.
    untagged = {k: v for k, v in params.items() if k != "encoding"}
    assert jax.tree_util.tree_leaves(params) == jax.tree_util.tree_leaves(untagged)
    x = jax.random.uniform(jax.random.PRNGKey(1), (6, 3), minval=-1, maxval=1)
    sigma, rgb = jax.jit(field.apply)(params, x)
    assert sigma.shape == (6,) and rgb.shape == (6, 3)
    with pytest.raises(ValueError, match="params\\['encoding'\\]"):
        field.apply(untagged, x)


GRID_SMALL = dict(grid_levels=2, grid_min_res=2, grid_max_res=4, grid_log2_size=6)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["frequency", "hashgrid"])
def test_checkpoint_from_before_the_tag_loads_and_gives_the_same_field(tmp_path, name):
    from nerfvol import checkpoint

    cfg = field.FieldConfig(width=8, encoding=name, **({} if name == "frequency" else GRID_SMALL))
    params = field.init(jax.random.PRNGKey(0), cfg)
    old = {k: v for k, v in params.items() if k != "encoding"}  # the parameters of before
    path = checkpoint.save(tmp_path / "c.npz", old, {})
    restored, _ = checkpoint.load(path, field.init(jax.random.PRNGKey(1), cfg))
    x = jax.random.uniform(jax.random.PRNGKey(2), (9, 3), minval=-1, maxval=1)
    for a, b in zip(field.apply(restored, x), field.apply(params, x), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_a_new_encoding_is_one_registry_entry(monkeypatch):
    # An encoding registered only in nerfvol.encoding.ENCODINGS (here: x squared, with a
    # trainable per-axis scale that asks for the tables' own Adam) is built, applied and
    # optimised without any other change.
    from nerfvol.config import OptimConfig
    from nerfvol.encoding import ENCODINGS, Encoding
    from nerfvol.train import make_optimizer

    def init(key, cfg, dtype):
        return 2, jnp.ones((3,), dtype), 3

    def apply(power, scale, x):
        return jnp.broadcast_to(scale, x.shape) * x**power

    enc = Encoding((), "depth", init, apply, "scale", ("grid_lr_scale", "grid_eps"))
    monkeypatch.setitem(ENCODINGS, "square", enc)
    cfg = field.FieldConfig(width=8, depth=2, encoding="square", grid_lr_scale=3.0)
    params = field.init(jax.random.PRNGKey(0), cfg)
    assert params["trunk"][0]["w"].shape == (3, 8) and params["scale"].shape == (3,)
    x = jnp.array([[0.5, -0.25, 1.0]])
    from nerfvol.numerics import density_activation

    h = jax.nn.relu(field._dense(params["trunk"][0], x**2))
    h = jax.nn.relu(field._dense(params["trunk"][1], h))
    want = density_activation(field._dense(params["sigma"], h)[..., 0], bias=0.0)
    sigma, _ = field.apply(params, x)
    np.testing.assert_allclose(sigma, want, rtol=1e-6)
    grads = jax.tree_util.tree_map(jnp.ones_like, params)
    opt = make_optimizer(OptimConfig(lr=1e-2, warmup_steps=0, grad_clip=0.0), 10, cfg)
    upd, _ = opt.update(grads, opt.init(params), params)
    # First Adam step moves every entry by the learning rate: 3x for the "table".
    np.testing.assert_allclose(jnp.abs(upd["scale"]), 3e-2, rtol=1e-4)
    np.testing.assert_allclose(jnp.abs(upd["sigma"]["b"]), 1e-2, rtol=1e-4)


def test_unused_field_keys_name_the_encoding_that_reads_them():
    cfg = field.FieldConfig(encoding="hashgrid", depth=6, grid_levels=3)
    (line,) = cfg.unused_keys()
    assert line.startswith("field.depth = 6 has no effect") and "'frequency'" in line
    assert (
        field.FieldConfig(encoding="frequency", grid_eps=1e-8)
        .unused_keys()[0]
        .startswith("field.grid_eps = 1e-08")
    )
    assert field.FieldConfig(viewdirs=True, num_dir_freqs=2).unused_keys() == []
    assert field.FieldConfig().unused_keys() == []
