"""Loss terms: distortion against the O(n^2) double sum and at the extremes, random
backgrounds recomposited exactly, the opacity term, and weight 0 = today's training bitwise."""

import dataclasses
import types
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol import config as C
from nerfvol import losses
from nerfvol import testing as NT
from nerfvol import train as T
from nerfvol.composite import composite
from nerfvol.rays import camera_rays
from nerfvol.render import Renderer, render_rays_jit
from nerfvol.scenes import Box, Rig, Scene, Sphere, exact_field, solve

_distortion = jax.jit(losses.distortion)


def _distortion_f64(t, w):
    """The definition: sum_ij w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 d_i, float64, per ray."""
    t, w = np.asarray(t, np.float64), np.asarray(w, np.float64)
    length = t[..., -1:] - t[..., :1]
    u = np.where(length > 0, (t - t[..., :1]) / np.where(length > 0, length, 1), 0)
    m = 0.5 * (u[..., 1:] + u[..., :-1])
    inter = np.sum(w[..., :, None] * w[..., None, :] * np.abs(m[..., :, None] - m[..., None, :]))
    return inter + np.sum(w * w * np.diff(u, axis=-1)) / 3.0


def _random_ray(rng, n, t0=0.0, scale=1.0):
    t = t0 + scale * np.sort(np.concatenate([[0.0, 1.0], rng.uniform(0, 1, n - 1)]))
    return t


@pytest.mark.slow
@pytest.mark.parametrize("rule", ["constant", "linear"])
def test_distortion_equals_double_sum_on_composited_weights(rule):
    """The O(n) prefix-sum form against the float64 double sum, on the weights ``composite``
    gives for random media of both rules (uneven intervals, offsets up to 1e3)."""
    rng = np.random.default_rng(0)
    for n, t0, scale in [(1, 0.0, 1.0), (2, 0.3, 2.0), (17, 5.0, 0.1), (64, 1e3, 7.0)]:
        t = np.stack([_random_ray(rng, n, t0, scale) for _ in range(5)]).astype(np.float32)
        m = n + 1 if rule == "linear" else n
        sigma = rng.uniform(0, 10.0 / scale, (5, m)) * (rng.uniform(0, 1, (5, m)) < 0.5)
        col = np.zeros((5, m, 3), np.float32)
        w = composite(jnp.asarray(t), jnp.asarray(sigma, jnp.float32), col, rule=rule).weights
        got = np.asarray(_distortion(jnp.asarray(t), w))
        want = [_distortion_f64(t[i], w[i]) for i in range(5)]
        np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-7)


def test_distortion_closed_forms():
    """Uniform weights summing to 1 give exactly 1/3 for every n ((n^2 - 1) / (3 n^2) between
    intervals + 1 / (3 n^2) inside); all the mass in one interval gives w^2 / 3 of its share;
    a ray of length 0 gives 0."""
    for n in (1, 2, 5, 64):
        t = jnp.linspace(2.0, 5.0, n + 1)
        assert float(_distortion(t, jnp.full(n, 1.0 / n))) == pytest.approx(1 / 3, 1e-6)
    t = jnp.array([0.0, 1.0, 3.0, 4.0])
    w = jnp.array([0.0, 0.8, 0.0])
    assert float(_distortion(t, w)) == pytest.approx(0.64 * 0.5 / 3, 1e-6)
    assert float(_distortion(jnp.zeros(4), jnp.array([0.2, 0.3, 0.1]))) == 0.0


@pytest.mark.slow
def test_distortion_gradient_equals_double_sum_gradient():
    rng = np.random.default_rng(1)
    t = _random_ray(rng, 24, 1.0, 3.0)
    w = rng.uniform(0, 1, 24) * (rng.uniform(0, 1, 24) < 0.6)
    w = w / w.sum() * 0.9
    got = jax.grad(lambda w: losses.distortion(jnp.asarray(t, jnp.float32), w))(
        jnp.asarray(w, jnp.float32)
    )
    with jax.enable_x64(True):

        def brute(w):
            u = (t - t[0]) / (t[-1] - t[0])
            m = jnp.asarray(0.5 * (u[1:] + u[:-1]))
            inter = jnp.sum(w[:, None] * w[None, :] * jnp.abs(m[:, None] - m[None, :]))
            return inter + jnp.sum(w * w * jnp.diff(jnp.asarray(u))) / 3.0

        want = np.asarray(jax.grad(brute)(jnp.asarray(w, jnp.float64)))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("rule", ["constant", "linear"])
def test_distortion_finite_value_and_gradient_at_the_extremes(rule):
    """sigma from 0 to 1e30 and interval lengths from 0 to 1e30 (offsets up to 1e4): finite
    value in [0, 1] and finite gradient with respect to sigma, through ``composite``."""
    sigmas = [0.0, 1e-30, 1e-10, 1.0, 1e10, 1e30]
    m = 9 if rule == "linear" else 8
    sigma = jnp.broadcast_to(jnp.asarray(sigmas, jnp.float32)[:, None], (len(sigmas), m))

    @jax.jit
    def value_and_grad(sigma, t):
        def f(sigma):
            w = composite(t, sigma, jnp.zeros((len(sigmas), m, 3)), rule=rule).weights
            return jnp.sum(losses.distortion(t, w))

        return jax.value_and_grad(f)(sigma)

    for length in [0.0, 1e-30, 1e-6, 1.0, 1e6, 1e30]:
        for t0 in [0.0, 1e4]:
            t = jnp.asarray(t0 + length * np.linspace(0, 1, 9), jnp.float32)[None, :]
            value, grad = value_and_grad(sigma, jnp.broadcast_to(t, (len(sigmas), 9)))
            assert np.isfinite(float(value)) and 0.0 <= float(value) <= len(sigmas)
            assert np.all(np.isfinite(np.asarray(grad))), (length, t0)


SCENE = Scene(
    primitives=[
        Sphere((0.0, 0.0, 0.0), 0.5, 4.0, (0.9, 0.3, 0.2)),
        Box((0.3, 0.3, 0.0), (0.4, 0.4, 0.4), 30.0, (0.2, 0.8, 0.3)),
    ],
    background=(0.1, 0.1, 0.2),
    bounds=((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)),
    rig=Rig(train=3, val=0, test=1, width=12, height=12, fov_x_deg=40.0, radius=3.0),
)


def _view_rays(scene=SCENE):
    cam = scene.rig.camera()
    r = camera_rays(cam, jnp.asarray(scene.rig.poses("train")[0]))
    return np.asarray(r.origins).reshape(-1, 3), np.asarray(r.directions).reshape(-1, 3)


@pytest.mark.slow
def test_random_background_recomposites_exactly():
    """The exact target on the fixed background, moved onto per-ray backgrounds b, equals the
    solver's colour rendered on b (float64); and the exact field rendered through the
    renderer and recomposited equals the same render made on b directly."""
    o, d = _view_rays()
    gt = solve(SCENE, o, d)
    rng = np.random.default_rng(2)
    for b in rng.uniform(0, 1, (3, 3)):
        on_b = solve(dataclasses.replace(SCENE, background=tuple(b)), o, d)
        moved = losses._recomposite(gt.color, gt.opacity, np.asarray(SCENE.background), b[None])
        np.testing.assert_allclose(moved, on_b.color, atol=1e-12)
    r = Renderer((-1.0,) * 3, (1.0,) * 3, SCENE.background, num_samples=64)
    b = jnp.asarray(rng.uniform(0, 1, o.shape), jnp.float32)
    field = exact_field(SCENE)
    fixed = render_rays_jit(field, None, r, jnp.asarray(o), jnp.asarray(d))
    direct = render_rays_jit(field, None, r, jnp.asarray(o), jnp.asarray(d), background=b)
    moved = losses._recomposite(fixed.color, fixed.opacity, jnp.asarray(SCENE.background), b)
    np.testing.assert_allclose(np.asarray(moved), np.asarray(direct.color), atol=2e-6)
    target = losses.Target(jnp.asarray(fixed.color), fixed.opacity, b, SCENE.background)
    assert float(losses.random_background_mse(fixed, target)) < 1e-12


@pytest.mark.slow
def test_random_background_and_opacity_terms_against_brute_force():
    """Both terms equal a per-pixel numpy evaluation, alpha and opacity at 0 and 1 included,
    with finite gradients; a batch whose colour matches on the fixed background but whose
    opacity is wrong scores 0 on the colour term and > 0 on both new terms."""
    rng = np.random.default_rng(3)
    n = 64
    bg0 = np.array([0.04, 0.04, 0.07])
    prem = rng.uniform(0, 1, (n, 3))
    alpha = np.concatenate([[0.0, 1.0, 0.0, 1.0], rng.uniform(0, 1, n - 4)])
    op = np.concatenate([[0.0, 1.0, 1.0, 0.0], rng.uniform(0, 1, n - 4)])
    b = rng.uniform(0, 1, (n, 3))
    c_true = prem * alpha[:, None] + (1 - alpha[:, None]) * bg0
    c_pred = c_true + rng.normal(0, 0.05, (n, 3))
    out = types.SimpleNamespace(color=jnp.asarray(c_pred, jnp.float32), opacity=jnp.asarray(op))
    tgt = losses.Target(jnp.asarray(c_true, jnp.float32), jnp.asarray(alpha), jnp.asarray(b), bg0)
    pred_b = c_pred + (1 - op[:, None]) * (b - bg0)
    true_b = prem * alpha[:, None] + (1 - alpha[:, None]) * b
    want = np.mean((pred_b - true_b) ** 2)
    assert float(losses.random_background_mse(out, tgt)) == pytest.approx(want, rel=1e-5)
    assert float(losses.opacity_mse(out, tgt)) == pytest.approx(np.mean((op - alpha) ** 2), 1e-5)

    def total(color, opacity):
        o = types.SimpleNamespace(color=color, opacity=opacity)
        return losses.random_background_mse(o, tgt) + losses.opacity_mse(o, tgt)

    grads = jax.grad(total, argnums=(0, 1))(out.color, out.opacity)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)
    fooled = types.SimpleNamespace(color=tgt.color, opacity=jnp.asarray(1.0 - alpha))
    assert float(losses.color_mse(fooled, tgt)) == 0.0
    assert float(losses.random_background_mse(fooled, tgt)) > 1e-3
    assert float(losses.opacity_mse(fooled, tgt)) > 1e-2


def test_terms_needing_alpha_say_so():
    out = types.SimpleNamespace(color=jnp.zeros((2, 3)), opacity=jnp.zeros(2))
    with pytest.raises(ValueError, match="alpha"):
        losses.opacity_mse(out, losses.Target(jnp.zeros((2, 3))))
    with pytest.raises(ValueError, match="random_background = 0"):
        losses.random_background_mse(out, losses.Target(jnp.zeros((2, 3))))


def test_zero_weight_terms_are_not_built():
    base = losses.from_config(C.LossConfig(color=1.0, random_background=0.0, distortion=0.0))
    assert [n for n, _, _ in base.terms] == ["mse"] and base.needs == frozenset()
    default = losses.from_config(C.LossConfig(distortion=0.0))  # random backgrounds alone
    assert [(n, w) for n, w, _ in default.terms] == [("mse", 0.0), ("random_background", 1.0)]
    assert default.needs == {"alpha", "random_background"}
    coarse = losses.from_config(
        C.LossConfig(distortion=0.0), hierarchical=True
    )  # the coarse pass still learns
    assert ("coarse_mse", 1.0) in [(n, w) for n, w, _ in coarse.terms]
    full = losses.from_config(C.LossConfig(random_background=1.0, opacity=0.1, distortion=0.01))
    assert [n for n, _, _ in full.terms] == ["mse", "random_background", "opacity", "distortion"]
    assert full.needs == {"alpha", "random_background"}


TINY = NT.tiny_config("sampling.skip=none")
COLOUR_ONLY = C.apply_overrides(
    TINY, ["loss.color=1", "loss.random_background=0", "loss.distortion=0"]
)


def _split(scene=SCENE, with_alpha=True):
    cam = scene.rig.camera()
    poses = scene.rig.poses("train")
    gts = [
        solve(scene, *(np.asarray(a).reshape(-1, 3) for a in camera_rays(cam, jnp.asarray(p))))
        for p in poses
    ]
    shape = (len(poses), cam.height, cam.width)
    color = np.stack([g.color for g in gts]).reshape(*shape, 3).astype(np.float32)
    alpha = np.stack([g.opacity for g in gts]).reshape(shape).astype(np.float32)
    return types.SimpleNamespace(
        camera=cam, poses=poses, color=color, opacity=alpha if with_alpha else None
    )


def _train(cfg, split, steps=4):
    su = T.setup(cfg, SCENE, split)
    state, ms = su.state, []
    for _ in range(steps):
        state, m = su.step(state, su.data)
        ms.append(m)
    return su, state, ms


@pytest.mark.slow
def test_every_new_weight_at_zero_trains_bit_for_bit_as_the_colour_loss():
    """Setup with every new [loss] weight at 0 (colour 1, data with alpha) gives bitwise the
    parameters of the hard-wired colour MSE the step had before."""
    split = _split()
    su, state, _ = _train(COLOUR_ONLY, split)
    assert su.data.alphas is None
    r = su.renderer
    old = T.make_step(
        su.field_fn, r, su.optimizer, TINY.train.batch_rays, su.mesh, grid_rule=su.grid_rule,
        loss=losses.Loss((("mse", 1.0, losses.color_mse),)),
    )  # fmt: skip
    ref = T.setup(COLOUR_ONLY, SCENE, split).state
    for _ in range(4):
        ref, _ = old(ref, su.data)
    la, lb = jax.tree_util.tree_leaves(state.params), jax.tree_util.tree_leaves(ref.params)
    assert all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True))


@pytest.mark.slow
def test_new_terms_train_and_report_by_name():
    cfg = C.apply_overrides(
        TINY, ["loss.random_background=1.0", "loss.opacity=0.5", "loss.distortion=0.01"]
    )
    su, state, ms = _train(cfg, _split(), steps=3)
    assert su.data.alphas is not None and su.data.alphas.shape == su.data.colors.shape[:1]
    for m in ms:
        assert {"mse", "random_background", "opacity", "distortion", "loss"} <= set(m)
        assert all(np.isfinite(float(v)) for v in m.values())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        su2 = T.setup(cfg, SCENE, _split(with_alpha=False))
    assert any("no alpha" in str(w.message) for w in caught)
    assert su2.data.alphas is None
    # The setup's loss_cfg is the loss it trains: random_background's weight goes to the
    # colour error on the fixed background (the default loss, colour 0 and random
    # backgrounds 1, still trains on such data), the opacity term is off.
    trained = su2.loss_cfg
    assert (trained.random_background, trained.opacity) == (0.0, 0.0)
    assert trained.color == cfg.loss.color + cfg.loss.random_background
    loss = losses.from_config(trained, hierarchical=su2.renderer.num_fine > 0)
    assert [n for n, _, _ in loss.terms] == ["mse", "distortion"]


OPAQUE = dataclasses.replace(  # SCENE's shapes as opaque surfaces
    SCENE, primitives=[dataclasses.replace(p, sigma=1e4) for p in SCENE.primitives]
)


def test_auto_distortion_is_on_for_opaque_surfaces_only():
    """``[loss] distortion = "auto"`` (the default) trains the distortion loss, at
    ``SURFACE_DISTORTION``, exactly where the training pixels show opaque surfaces only: the
    exact renders of SCENE's ball and box at sigma 1e4 have no part-transparent pixel, those
    of SCENE (a sigma-4 ball) many; data without alpha, or a number given, decide it too.
    ``data.opaque_surfaces`` tolerates one part-transparent pixel in 200 covered ones, not two."""
    from nerfvol import data as D

    assert TINY.loss.distortion == "auto" == C.Config().loss.distortion
    opaque, soft = _split(OPAQUE), _split()
    assert D.opaque_surfaces(opaque.opacity) and not D.opaque_surfaces(soft.opacity)
    assert T.training_loss_config(TINY, opaque).distortion == T.SURFACE_DISTORTION == 0.01
    assert T.training_loss_config(TINY, soft).distortion == 0.0
    assert T.training_loss_config(TINY, _split(OPAQUE, with_alpha=False)).distortion == 0.0
    given = C.apply_overrides(TINY, ["loss.distortion=0.5"])
    assert T.training_loss_config(given, opaque).distortion == 0.5
    assert (
        T.training_loss_config(C.apply_overrides(TINY, ["loss.distortion=0"]), opaque).distortion
        == 0.0
    )
    a = np.zeros(400)
    a[:200], a[0] = 1.0, 0.5
    assert D.opaque_surfaces(a)
    a[1] = 0.97  # part-transparent too: above 1 - PART_ALPHA only counts as covered
    assert not D.opaque_surfaces(a)
    assert not D.opaque_surfaces(None) and not D.opaque_surfaces(np.zeros(10))
    # An anti-aliased image (a disc sampled 4 x 4 per pixel and averaged, as an RGBA folder
    # or a downscale gives it): its part-transparent pixels are the edge, not matter.
    yy, xx = (np.mgrid[: 4 * 48, : 4 * 48] + 0.5) / 4.0
    disc = ((yy - 23.7) ** 2 + (xx - 25.2) ** 2 < 15.3**2).astype(float)
    aa = disc.reshape(48, 4, 48, 4).mean(axis=(1, 3))
    views = np.stack([aa, aa.T])
    part = (aa > D.PART_ALPHA) & (aa < 1 - D.PART_ALPHA)
    assert part.sum() > 10 * D.PART_SHARE * (aa > D.PART_ALPHA).sum()  # many edge pixels
    assert D.opaque_surfaces(views)
    assert not D.opaque_surfaces(0.6 * views)  # the same disc semi-transparent
    inner = views.copy()
    inner[:, 20:26, 20:26] = 0.5  # a semi-transparent patch inside, away from every edge
    assert not D.opaque_surfaces(inner)
    su = T.setup(TINY, OPAQUE, opaque)
    assert su.loss_cfg.distortion == 0.01 and T.setup(TINY, SCENE, soft).loss_cfg.distortion == 0.0
    with pytest.raises(ValueError, match="auto"):
        losses.from_config(C.LossConfig())
    for bad, msg in (("fast", r'allowed: "auto" or a number'), ("-1", "out of range")):
        with pytest.raises(C.ConfigError, match=msg):
            C.apply_overrides(TINY, [f"loss.distortion={bad}"])
