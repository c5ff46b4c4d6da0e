"""Convergence checks against exact truth: does a field train, does a renderer converge.

- :func:`converges` trains ``field_fn`` from ``init`` on a tiny built-in scene
  (:mod:`nerfvol.testing.scenes`) for a fixed number of steps, through nerfvol's own
  training step (:func:`nerfvol.train.make_step`: the loop ``scripts/train.py`` runs), and
  returns the test-view PSNR curve against the exact renders. The budget is counted in
  steps, never in seconds, and every random choice comes from ``seed``: the curve is the
  same on every machine that runs the same XLA build.
- :func:`quadrature_order` renders rays of a scene with the scene's TRUE field at several
  sample counts ``n`` and fits the order ``k`` of the error ``~ n^k`` against the exact
  solver (:func:`nerfvol.scenes.solve`).

A field is ``field_fn(params, x, d) -> (sigma [...], rgb [..., 3])`` in world units (see
``nerfvol.render``); ``init(key) -> params``. ``field_fn`` is a jit static argument: pass a
module-level function (or a frozen dataclass), not a fresh lambda.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import optax

from nerfvol.render import Renderer, render_flat
from nerfvol.testing.scenes import TinyScene, as_tiny_scene, tiny_scene

__all__ = [
    "ConvergenceError",
    "ConvergenceResult",
    "QuadratureOrder",
    "converges",
    "quadrature_errors",
    "quadrature_order",
    "ray_set",
]


class ConvergenceError(AssertionError):
    """A field did not reach its target PSNR in its step budget: the message has the curve,
    ``.result`` the :class:`ConvergenceResult`."""

    def __init__(self, message: str, result: ConvergenceResult):
        super().__init__(message)
        self.result = result


@dataclass(frozen=True)
class ConvergenceResult:
    """The PSNR curve of one :func:`converges` run.

    ``steps[i]`` training steps were taken when the test views scored ``psnr[i]`` dB (mean of
    the views' PSNRs against the exact renders); ``loss`` is the training loss per step.
    """

    scene: str
    steps: tuple[int, ...]
    psnr: tuple[float, ...]
    loss: tuple[float, ...]

    @property
    def final_psnr(self) -> float:
        return self.psnr[-1]

    def steps_to(self, db: float) -> int | None:
        """The first evaluated step count at which the PSNR reached ``db`` (None: never)."""
        return next((s for s, p in zip(self.steps, self.psnr, strict=True) if p >= db), None)

    def summary(self) -> str:
        curve = ", ".join(f"{s}: {p:.2f}" for s, p in zip(self.steps, self.psnr, strict=True))
        return f"PSNR on {self.scene!r} by step (dB): {curve}"


def _renderer(ts: TinyScene, num_samples: int, rule: str) -> Renderer:
    s = ts.scene
    return Renderer(
        box_min=tuple(s.bounds[0]),
        box_max=tuple(s.bounds[1]),
        background=tuple(s.background),
        num_samples=num_samples,
        rule=rule,
        placement="jitter",
    )


def _test_psnr(field_fn, params, renderer, ts: TinyScene, rays) -> float:
    from nerfvol import metrics

    out = render_flat(field_fn, params, renderer, *rays)
    pred = np.clip(out.color, 0.0, 1.0).reshape(ts.test_color.shape)
    return float(np.mean([metrics.psnr(p, g) for p, g in zip(pred, ts.test_color, strict=True)]))


def _test_rays(ts: TinyScene):
    from nerfvol.rays import camera_rays

    cam = ts.scene.rig.camera()
    rays = [camera_rays(cam, jnp.asarray(p, jnp.float32)) for p in ts.test_poses]
    o = np.concatenate([np.asarray(r.origins).reshape(-1, 3) for r in rays])
    d = np.concatenate([np.asarray(r.directions).reshape(-1, 3) for r in rays])
    return o, d


def converges(
    field_fn,
    init,
    *,
    scene="spheres",
    steps: int = 300,
    eval_every: int = 50,
    lr: float = 1e-2,
    batch_rays: int = 512,
    num_samples: int = 32,
    rule: str = "constant",
    seed: int = 0,
    target_db: float | None = None,
) -> ConvergenceResult:
    """Train ``field_fn`` from ``init(key)`` for ``steps`` steps; the PSNR curve on exact truth.

    Adam (learning rate ``lr``, decayed exponentially to ``lr / 10`` over ``steps``), batches
    of ``batch_rays`` training rays, ``num_samples`` jittered samples per ray composited by
    ``rule``; evaluated (deterministic midpoint samples, all test pixels) before training and
    every ``eval_every`` steps and at the end. ``scene``: a built-in tiny scene's name, a
    :class:`~nerfvol.testing.scenes.TinyScene`, or a :class:`nerfvol.scenes.Scene` (its own
    rig's views, rendered exactly). ``target_db``: raise :class:`ConvergenceError`
    (with the curve and what to look at) if the final PSNR is below it.

    Example (a test)::

        result = converges(my_field, my_init, scene="spheres", steps=300, target_db=30.0)
        assert result.steps_to(25.0) <= 200
    """
    from nerfvol import train

    if not (
        isinstance(steps, int) and steps >= 1 and isinstance(eval_every, int) and eval_every >= 1
    ):
        raise ValueError(
            f"converges: steps and eval_every must be ints >= 1, got {steps}, {eval_every}"
        )
    ts = as_tiny_scene(scene)
    renderer = _renderer(ts, num_samples, rule)
    eval_renderer = dataclasses.replace(renderer, placement="midpoint")
    optimizer = optax.adam(optax.exponential_decay(lr, steps, 0.1))
    k_init, k_train = jax.random.split(jax.random.PRNGKey(seed))
    params = init(k_init)
    state = train.TrainState(params, optimizer.init(params), jnp.asarray(0, jnp.int32), k_train)
    step = train.make_step(field_fn, renderer, optimizer, batch_rays)
    data = train.RayData(*(jnp.asarray(a) for a in (ts.origins, ts.directions, ts.colors)))
    rays = _test_rays(ts)
    marks, curve, losses = [0], [_test_psnr(field_fn, state.params, eval_renderer, ts, rays)], []
    for i in range(1, steps + 1):
        state, m = step(state, data)
        losses.append(m["loss"])
        if i % eval_every == 0 or i == steps:
            marks.append(i)
            curve.append(_test_psnr(field_fn, state.params, eval_renderer, ts, rays))
    result = ConvergenceResult(ts.name, tuple(marks), tuple(curve), tuple(float(x) for x in losses))
    if target_db is not None and not result.final_psnr >= target_db:
        raise ConvergenceError(
            f"converges: {result.final_psnr:.2f} dB after {steps} steps, below the target "
            f"{target_db:.2f} dB. {result.summary()}. A curve that stays flat from step 0 "
            "points at the field's inputs (box normalisation, which coordinates it reads) or a "
            "dead density (an activation with zero slope); one that rises then stalls, at its "
            "capacity or the learning rate; NaN, at the field's numerics.",
            result,
        )
    return result


# ----------------------------------------------------------------------------- quadrature


def ray_set(scene, n_rays: int = 256, seed: int = 0):
    """``n_rays`` fixed rays of ``scene``'s test view 0 that hit its bounds box: ``(origins,
    directions, near, far)`` as float64 numpy (directions renormalised in float64)."""
    from nerfvol.rays import camera_rays

    r = camera_rays(scene.rig.camera(), scene.rig.poses("test")[0])
    o = np.array(r.origins, np.float64).reshape(-1, 3)
    d = np.array(r.directions, np.float64).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    near, far, hit = (np.asarray(a) for a in scene.ray_bounds(o, d))
    idx = np.sort(np.random.default_rng(seed).choice(np.nonzero(hit)[0], n_rays, replace=False))
    return o[idx], d[idx], near[idx], far[idx]


def quadrature_errors(render_fn, scenes, ns, *, n_rays: int = 256, n_keys: int = 1) -> dict:
    """Errors against the exact solver ``{scene.name: [errors at each n]}`` in float64.

    ``render_fn(n)`` returns ``f(key, params, origins, directions, near, far, background)``
    rendering with the scene's TRUE field whose parameters are the packed scene (e.g.
    ``lambda n: nerfvol.quadrature.make_renderer(packed_field, n, cfg)``); the scenes'
    parameters are zero-padded to one shape, so one compile per ``n`` serves every scene.
    ``n_keys > 1``: a random estimator, rendered with keys ``0 .. n_keys - 1`` and the error
    taken over keys and rays; otherwise ``key=None``. Each error is a dict of
    :func:`nerfvol.quadrature.errors` (colour, opacity, depth RMSE and max).
    """
    from nerfvol import quadrature as Q
    from nerfvol.scenes import solve

    out = {s.name: [] for s in scenes}
    params = Q.pad_leading([s.packed for s in scenes])
    with jax.enable_x64(True):
        data = []
        for s, p in zip(scenes, params, strict=True):
            o, d, near, far = ray_set(s, n_rays)
            gt = solve(s, o, d, near, far)
            args = (p, *(jnp.asarray(a) for a in (o, d, near, far)))
            data.append((s, args + (jnp.asarray(s.background, jnp.float64),), gt))
        for n in ns:
            fn = render_fn(n)
            for s, args, gt in data:
                if n_keys > 1:
                    outs = [fn(jax.random.key(k), *args) for k in range(n_keys)]
                    pred = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *outs)
                else:
                    pred = fn(None, *args)
                out[s.name].append(Q.errors(pred, gt.color, gt.opacity, gt.depth))
    return out


@dataclass(frozen=True)
class QuadratureOrder:
    """Errors of a renderer at sample counts ``ns`` and the fitted order ``error ~ n^order``."""

    ns: tuple[int, ...]
    errors: tuple[dict, ...]
    metric: str

    @property
    def order(self) -> float:
        """Least-squares slope of ``log error`` against ``log n`` (``metric``)."""
        return self.order_of(self.metric)

    def order_of(self, metric: str) -> float:
        from nerfvol.quadrature import loglog_slope

        return loglog_slope(self.ns, [e[metric] for e in self.errors])

    def curve(self, metric: str | None = None) -> list[float]:
        return [e[metric or self.metric] for e in self.errors]


def quadrature_order(
    render_fn,
    scene,
    ns=(32, 128, 512),
    *,
    n_rays: int = 256,
    n_keys: int = 1,
    metric: str = "color_rmse",
) -> QuadratureOrder:
    """Fit the order of ``render_fn``'s error against the exact solver on ``scene``.

    ``render_fn(n)`` as in :func:`quadrature_errors`; ``scene`` a
    :class:`nerfvol.scenes.Scene` or a tiny scene's name. Rendered in float64 (rounding
    ~1e-15, so the error is quadrature error) on ``n_rays`` rays of the scene's first test
    view. A first-order rule gives ``order ~ -1``, a second-order one ``~ -2`` on smooth
    media (every rule is first order across a jump that falls inside an interval).

    >>> from nerfvol import quadrature as Q
    >>> from nerfvol.scenes import packed_field
    >>> q = quadrature_order(lambda n: Q.make_renderer(packed_field, n,
    ...                      Q.Config("constant", "midpoint")), "blobs")  # doctest: +SKIP
    >>> round(q.order)  # doctest: +SKIP
    -2
    """
    s = tiny_scene(scene).scene if isinstance(scene, str) else getattr(scene, "scene", scene)
    errs = quadrature_errors(render_fn, [s], ns, n_rays=n_rays, n_keys=n_keys)[s.name]
    return QuadratureOrder(tuple(ns), tuple(errs), metric)
