"""Training: state, one jitted step, evaluation against exact ground truth, checkpoints.

The pieces are small and pure where they can be:

- ``resolve(cfg, scene)`` turns a config plus the scene's declared requirements into the static
  ``Renderer`` and ``FieldConfig`` (the "auto" values are decided here, and only here);
- ``init_state`` / ``make_step`` are an init/update pair over a ``TrainState`` NamedTuple; the
  step draws its ray batch and sample jitter from ``fold_in(key, step)``, so a resumed run
  replays exactly the batches an uninterrupted run would have drawn (bit-for-bit equal
  parameters);
- checkpoints (atomic save, load, rotation) live in ``nerfvol.checkpoint``;
- ``fit`` is the loop (progress, periodic evaluation, checkpoints, non-finite-loss stop).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
import warnings
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.experimental.multihost_utils
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from nerfvol import compile_cache, metrics, native, occupancy
from nerfvol import field as field_lib
from nerfvol.config import Config, ConfigError
from nerfvol.field import FieldConfig
from nerfvol.rays import camera_rays, intersect_box
from nerfvol.render import Field, Renderer, render_image, render_rays
from nerfvol.scenes.primitives import GaussianBlob


class TrainingError(RuntimeError):
    """Training cannot go on (non-finite loss, unusable data); the message says why."""


class TrainState(NamedTuple):
    params: dict
    opt_state: optax.OptState
    step: jax.Array  # int32 scalar
    key: jax.Array  # PRNG key the step keys are folded from
    grid: occupancy.Grid | None = None  # occupancy grid of a skipping renderer


class RayData(NamedTuple):
    """Training rays, flattened across all training views: ``[N, 3]`` each."""

    origins: jax.Array
    directions: jax.Array
    colors: jax.Array


# ----------------------------------------------------------------------------- resolution


def resolve(cfg: Config, scene) -> tuple[Renderer, FieldConfig]:
    """Static renderer and field shape for ``cfg`` on ``scene`` ("auto" values decided here).

    - ``field.viewdirs = "auto"``: a view-direction branch only if the scene is not isotropic.
    - ``sampling.bounds = "auto"`` or ``"box"``: sample per ray inside the scene's bounds box;
      ``sampling.near/far`` must then be left at 0 (they would be ignored: an error says so).
      ``"global"`` uses one near/far for every ray: each of ``sampling.near`` and
      ``sampling.far`` that is set (> 0) is used as given, the other is derived from the
      camera rig's distance to the box (radius -/+ half the box diagonal).
    - ``sampling.skip = "auto"``: empty-space skipping where it applies (box bounds, rule
      "constant", no fine pass) and the scene holds no faint matter that it would drop (see
      :func:`_has_faint_matter`: the fog and blob scenes), none otherwise. Measured
      (``benchmarks/skipping.json``, ``training.json``, same budget): ``num_samples``
      evaluations chosen among ``4 num_samples`` candidates in occupied cells end higher than
      the same budget spread uniformly (at a lower step rate): for the grid field on the
      default, shell and mixed scenes, for the PE field on the default scene; and much lower
      on the fog scene, whose 1e-2 fog is below the grid's density threshold (~0.4), and on
      the blob scene, whose Gaussian tails are. ``"grid"`` turns it on for any scene (an
      error says why where it cannot apply), ``"none"`` marches ``num_samples`` uniform
      samples.
    """
    s, f = cfg.sampling, cfg.field
    viewdirs = (not scene.requirements.isotropic) if f.viewdirs == "auto" else bool(f.viewdirs)
    box_min, box_max = (tuple(float(v) for v in b) for b in scene.bounds)
    use_box = s.bounds in ("auto", "box")
    near, far = s.near, s.far
    if use_box and (near > 0 or far > 0):
        raise ConfigError(
            f"sampling.near = {near} / sampling.far = {far} are only used with "
            f'sampling.bounds = "global"; with bounds = "{s.bounds}" every ray is sampled on '
            'its segment inside the scene box. Set bounds = "global" or remove near/far.'
        )
    if not use_box:
        half_diag = 0.5 * _diagonal(box_min, box_max)
        if near <= 0:
            near = max(scene.rig.radius - half_diag, 0.0)
        if far <= 0:
            far = scene.rig.radius + half_diag
        if not near < far:
            raise ConfigError(
                f"sampling.near ({near}) must be < sampling.far ({far}) for global bounds"
            )
    can_skip = use_box and s.rule == "constant" and s.num_fine == 0
    if s.skip == "grid" and not can_skip:
        raise ConfigError(
            'sampling.skip = "grid" needs box bounds, rule = "constant" and num_fine = 0; got '
            f"bounds = {s.bounds!r}, rule = {s.rule!r}, num_fine = {s.num_fine}"
        )
    auto_candidates = s.skip_candidates or 4 * s.num_samples
    skip = s.skip == "grid" or (
        s.skip == "auto"
        and can_skip
        and not _has_faint_matter(scene, box_min, box_max, auto_candidates, s.grid_threshold)
    )
    candidates = auto_candidates if skip else 0
    if skip and candidates < s.num_samples:
        raise ConfigError(
            f"sampling.skip_candidates ({candidates}) must be >= sampling.num_samples "
            f"({s.num_samples}): the evaluated samples are chosen among the candidates"
        )
    renderer = Renderer(
        box_min=box_min,
        box_max=box_max,
        background=tuple(float(v) for v in scene.background),
        num_samples=s.num_samples,
        num_fine=s.num_fine,
        rule=s.rule,
        placement=s.placement,
        use_box_bounds=use_box,
        near=float(near),
        far=float(far),
        skip_candidates=candidates,
        skip_packing=s.skip_packing,
    )
    field_cfg = dataclasses.replace(f, viewdirs=viewdirs)
    return renderer, field_cfg


FAINT_MATTER_TOLERANCE = 1e-2  # colour change auto skipping accepts from skipped faint matter


def _has_faint_matter(scene, box_min, box_max, candidates: int, threshold: float) -> bool:
    """Whether skipping could drop visible matter of ``scene``: density below the threshold
    ``sigma_th`` of the grid ``grid_rule`` would learn is skipped. A hard primitive whose
    density is below it is skipped whole; a Gaussian blob's tails are below it wherever they
    reach. Along a chord of length ``d_k`` through primitive k that removes an optical depth
    of at most ``min(sigma_k, sigma_th) d_k`` (``d_k`` bounded by the primitive's box diagonal
    and the scene's; the scene's for a blob), so a colour channel changes by at most
    ``1 - exp(-sum_k ...)``; ``sigma_th`` is :func:`grid_rule`'s, for the same marching step
    (box diagonal over the candidate count). True when that bound exceeds ``FAINT_MATTER_TOLERANCE`` (a 40 dB PSNR ceiling): the fog
    scene's 1e-2 box (bound ~0.05) and the blob scenes (measured: skipping cost them ~19 dB),
    not the mixed scene's 1e-3 haze (~0.005). A dataset folder has no primitives: False."""
    prims = getattr(scene, "primitives", ())
    if not prims or threshold <= 0:
        return False
    diag = _diagonal(box_min, box_max)
    rule = occupancy.UpdateRule(step_size=diag / candidates, threshold=threshold)
    sigma_th = rule.density_threshold
    tau = 0.0
    for p in prims:
        blob = isinstance(p, GaussianBlob)
        if 0 < float(p.sigma) and (blob or float(p.sigma) < sigma_th):
            # A blob's tails reach across the box; a hard primitive's chord is in its box.
            chord = diag if blob else min(_diagonal(*p.aabb()), diag)
            tau += min(float(p.sigma), sigma_th) * chord
    return -np.expm1(-tau) > FAINT_MATTER_TOLERANCE


def _diagonal(lo, hi) -> float:
    return float(np.linalg.norm(np.subtract(hi, lo)))


def grid_rule(cfg: Config, renderer: Renderer) -> occupancy.UpdateRule | None:
    """How the training step learns the occupancy grid (None without skipping). The marching
    step the opacity threshold refers to is the box diagonal over the candidate count: the
    longest candidate interval any ray can have (so the density threshold is the lowest)."""
    if not renderer.skip:
        return None
    s = cfg.sampling
    return occupancy.UpdateRule(
        step_size=_diagonal(renderer.box_min, renderer.box_max) / renderer.skip_candidates,
        threshold=s.grid_threshold,
        decay=s.grid_decay,
        warmup=s.grid_warmup,
        every=s.grid_update_every,
    )


# ----------------------------------------------------------------------------- data


def rays_from_views(camera, poses, images, renderer: Renderer | None = None) -> RayData:
    """Flatten views into training rays. With box bounds, rays that miss the box are dropped:
    they render the background exactly whatever the parameters, so they carry no gradient."""
    bad = ~np.all(np.isfinite(np.asarray(poses)), axis=(-2, -1))
    if np.any(bad):
        raise TrainingError(f"camera pose(s) {np.flatnonzero(bad).tolist()} contain NaN or inf")
    rays = jax.vmap(lambda p: camera_rays(camera, p))(jnp.asarray(poses, jnp.float32))
    o = rays.origins.reshape(-1, 3)
    d = rays.directions.reshape(-1, 3)
    c = jnp.asarray(images, jnp.float32).reshape(-1, 3)
    if renderer is not None and renderer.use_box_bounds:
        _, _, hit = intersect_box(o, d, renderer.box_min, renderer.box_max)
        keep = np.asarray(hit)
        o, d, c = o[keep], d[keep], c[keep]
    if o.shape[0] == 0:
        raise TrainingError(
            "no training ray hits the scene bounds: check the scene's rig and bounds"
        )
    return RayData(o, d, c)


# ----------------------------------------------------------------------------- optimisation


def make_optimizer(
    cfg, steps: int, field: FieldConfig | None = None
) -> optax.GradientTransformation:
    """Adam with linear warm-up then log-linear (exponential) decay to ``lr_final``.

    With a grid field (``field.encoding == "hashgrid"``) the tables get their own Adam
    (``optax.multi_transform``): learning rate ``lr * field.grid_lr_scale`` on the same
    schedule and epsilon ``field.grid_eps``. A table row receives gradient only from the
    points in the 8 cells around it, so its gradients are small and sparse and Adam's
    ``sqrt(v)`` for it is tiny (~1e-6..1e-9 here); optax's default ``eps = 1e-8`` would then
    dominate the denominator and shrink the table's steps by orders of magnitude, so tables
    use ``eps ~ 1e-15`` (instant-ngp's choice). Global-norm clipping stays over everything.
    """
    warm = min(cfg.warmup_steps, max(steps - 1, 0))
    decay_steps = max(steps - warm, 1)

    def schedule_for(lr):
        return optax.join_schedules(
            [
                optax.linear_schedule(lr * 1e-2, lr, max(warm, 1)),
                optax.exponential_decay(
                    lr, decay_steps, max(cfg.lr_final, 1e-12) / cfg.lr if cfg.lr > 0 else 1.0
                ),
            ],
            [warm],
        )

    parts = [optax.clip_by_global_norm(cfg.grad_clip)] if cfg.grad_clip > 0 else []
    adam = optax.adam(schedule_for(cfg.lr), b1=cfg.b1, b2=cfg.b2)
    if field is not None and field.encoding == "hashgrid":
        tables = optax.adam(
            schedule_for(cfg.lr * field.grid_lr_scale), b1=cfg.b1, b2=cfg.b2, eps=field.grid_eps
        )

        def labels(params):
            return jax.tree_util.tree_map_with_path(
                lambda path, _: "grid" if field_lib.is_grid_table(path) else "mlp", params
            )

        adam = optax.multi_transform({"grid": tables, "mlp": adam}, labels)
    elif field is None:
        adam = _warn_if_grid(adam)
    parts.append(adam)
    return optax.chain(*parts)


def _warn_if_grid(opt: optax.GradientTransformation) -> optax.GradientTransformation:
    """``opt``, warning at ``init`` if the parameters hold grid tables: without the field's
    config ``make_optimizer`` cannot apply ``field.grid_lr_scale`` / ``field.grid_eps``."""

    def init(params):
        paths = jax.tree_util.tree_flatten_with_path(params)[0]
        if any(field_lib.is_grid_table(path) for path, _ in paths):
            warnings.warn(
                "make_optimizer(cfg, steps) without field=: the grid tables are trained with "
                "the MLP's Adam (field.grid_lr_scale and field.grid_eps are not applied); "
                "pass make_optimizer(cfg.optim, steps, cfg.field)",
                stacklevel=2,
            )
        return opt.init(params)

    return optax.GradientTransformation(init, opt.update)


def init_state(seed: int, field_cfg: FieldConfig, optimizer) -> TrainState:
    key = jax.random.PRNGKey(seed)
    k_init, k_train = jax.random.split(key)
    params = field_lib.init(k_init, field_cfg)
    return TrainState(params, optimizer.init(params), jnp.asarray(0, jnp.int32), k_train)


def loss_fn(
    field_fn: Field, params, renderer: Renderer, origins, directions, colors, key, grid=None
):
    """Mean squared colour error (fine + coarse when hierarchical). Returns (loss, fine mse)."""
    out = render_rays(field_fn, params, renderer, origins, directions, key, grid=grid)
    fine = jnp.mean((out.color - colors) ** 2)
    loss = fine + jnp.mean((out.coarse_color - colors) ** 2) if renderer.num_fine else fine
    return loss, fine


def data_mesh(devices=None) -> Mesh:
    """A 1-D mesh (axis ``"data"``) over ``devices`` (default: every visible device)."""
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), ("data",))


def make_step(
    field_fn: Field,
    renderer: Renderer,
    optimizer,
    batch_rays: int,
    mesh: Mesh | None = None,
    *,
    sharded_data: bool = False,
    grid_rule: occupancy.UpdateRule | None = None,
) -> Callable:
    """A jitted ``step(state, data) -> (state, {"loss", "mse"})``, data-parallel over ``mesh``.

    The batch (uniform over all training rays, with replacement) and the sample jitter come
    from ``fold_in(state.key, state.step)``: the step is a pure function of its inputs, and the
    batch does not depend on the number of devices. Parameters, optimiser state and the
    training rays are replicated; the ray batch is split across the mesh's ``"data"`` axis and
    XLA inserts the gradient all-reduce. One device is the same program on a mesh of one.

    ``sharded_data=True`` (multi-host, see ``shard_training_rays``): the training rays are a
    global array split across the mesh, each host holding only its share; the same global
    indices are drawn and XLA gathers the selected rows across hosts.

    A skipping renderer needs ``grid_rule`` and a state with a ``grid``: every
    ``grid_rule.every`` steps (``lax.cond``: one program, no recompilation) the grid is updated
    from the current parameters before the batch is rendered through it.
    """
    if renderer.skip and grid_rule is None:
        raise ValueError("make_step: a skipping renderer needs grid_rule (occupancy.UpdateRule)")
    mesh = mesh if mesh is not None else data_mesh()
    n_dev = mesh.devices.size
    if batch_rays % n_dev:
        raise ConfigError(
            f"train.batch_rays = {batch_rays} does not divide by the {n_dev} devices of the mesh; "
            f"use a multiple of {n_dev} (e.g. {batch_rays + (-batch_rays) % n_dev})"
        )
    replicated = NamedSharding(mesh, PartitionSpec())
    split = NamedSharding(mesh, PartitionSpec("data"))

    def step(state: TrainState, data: RayData):
        key = jax.random.fold_in(state.key, state.step)
        k_batch, k_render = jax.random.split(key)
        idx = jax.random.randint(k_batch, (batch_rays,), 0, data.origins.shape[0])
        o, d, c = (jax.lax.with_sharding_constraint(x[idx], split) for x in data)
        grid = state.grid
        if renderer.skip:
            k_grid = jax.random.fold_in(key, 0x6F63)  # leaves the batch/render keys unchanged

            def refresh(g):
                return occupancy.update(g, k_grid, field_fn, state.params, state.step, grid_rule)

            grid = jax.lax.cond(state.step % grid_rule.every == 0, refresh, lambda g: g, grid)
        grad_fn = jax.value_and_grad(loss_fn, argnums=1, has_aux=True)
        (loss, mse), grads = grad_fn(field_fn, state.params, renderer, o, d, c, k_render, grid)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        # A finite loss with non-finite gradients would poison the parameters (and the next
        # checkpoint) one step before the loss shows it: report both.
        metrics = {"loss": loss, "mse": mse, "grad_norm": optax.tree.norm(grads)}
        return TrainState(params, opt_state, state.step + 1, state.key, grid), metrics

    @functools.wraps(step)
    def step_on_mesh(state: TrainState, data: RayData):
        # The fused kernel on each device's rays by shard_map, not custom_partitioning: the
        # program's persistent compilation cache key is then the same in every process.
        with native.shard_rays(mesh, "data"):
            return step(state, data)

    data_sharding = split if sharded_data else replicated
    jitted = jax.jit(
        step_on_mesh,
        in_shardings=(replicated, data_sharding),
        out_shardings=(replicated, replicated),
        donate_argnums=(0,),
    )

    def placed_step(state: TrainState, data: RayData):
        # A fresh (or restored) state is not yet laid out on the mesh; placing it here keeps
        # the jitted step's input types identical from the first step on (no recompile).
        return jitted(jax.device_put(state, replicated), data)

    placed_step.lower = jitted.lower  # for memory and cost analysis of the compiled step
    return placed_step


def shard_training_rays(local: RayData, mesh: Mesh) -> RayData:
    """Global training rays from each host's share (multi-host data parallelism).

    Every process passes its own rays; shares are padded (by repeating the host's last ray)
    to a common length divisible by the local device count, so a few rays are drawn slightly
    more often than others. With one process this is the identity up to that padding.
    """
    n_local = np.asarray(local.origins).shape[0]
    gathered = jax.experimental.multihost_utils.process_allgather(np.int64(n_local))
    per_host = int(np.max(np.asarray(gathered)))
    n_dev = len(mesh.local_devices)
    per_host += (-per_host) % n_dev
    split = NamedSharding(mesh, PartitionSpec("data"))

    def pad(x):
        x = np.asarray(x)
        return np.concatenate([x, np.repeat(x[-1:], per_host - x.shape[0], axis=0)])

    return RayData(*(jax.make_array_from_process_local_data(split, pad(x)) for x in local))


# ----------------------------------------------------------------------------- evaluation


def evaluate(
    field_fn: Field,
    params,
    renderer: Renderer,
    camera,
    poses,
    truth,
    chunk: int = 4096,
    keep_images: bool = False,
    grid: occupancy.Grid | None = None,
) -> dict:
    """Render ``poses`` and compare with exact ground truth (``grid``: a skipping renderer's
    occupancy grid).

    ``truth`` is a dict of float arrays: ``color [N, H, W, 3]`` and, where known,
    ``depth [N, H, W]`` (unnormalised expected termination distance) and ``opacity``.
    Returns mean PSNR (of per-view PSNRs), SSIM, depth and opacity RMSE over all pixels.
    """
    psnrs, ssims, d_err, a_err, images = [], [], [], [], []
    for i, pose in enumerate(poses):
        out = render_image(field_fn, params, renderer, camera, pose, chunk, grid)
        gt = np.asarray(truth["color"][i])
        psnrs.append(metrics.psnr(np.clip(out.color, 0, 1), gt))
        ssims.append(metrics.ssim(np.clip(out.color, 0, 1), np.clip(gt, 0, 1)))
        if truth.get("depth") is not None:
            d_err.append(metrics.mse(out.depth, truth["depth"][i]))
        if truth.get("opacity") is not None:
            a_err.append(metrics.mse(out.opacity, truth["opacity"][i]))
        if keep_images:
            images.append(out)
    result = {
        "test_psnr": float(np.mean(psnrs)),
        "test_ssim": float(np.mean(ssims)),
        "per_view_psnr": psnrs,
    }
    result["depth_rmse"] = float(np.sqrt(np.mean(d_err))) if d_err else None
    result["opacity_rmse"] = float(np.sqrt(np.mean(a_err))) if a_err else None
    if keep_images:
        result["images"] = images
    return result


# ----------------------------------------------------------------------------- loop


class Tick(NamedTuple):
    """What a callback of :func:`fit` sees after each step."""

    state: TrainState
    step: int
    train_seconds: float  # training time so far (callbacks' own time excluded)
    loss: float
    mse: float  # colour MSE of the final pass on this step's batch
    last: bool  # the loop ends after this step


@dataclasses.dataclass
class FitResult:
    """The final state and the training time; ``first_step_seconds`` is the first step's
    wall time (it compiles the step, or loads it from the persistent cache) and
    ``step_seconds`` the median of the next (up to 10) steps' (None: no such step), so
    ``compile_seconds`` is their difference."""

    state: TrainState
    train_seconds: float
    first_step_seconds: float | None = None
    step_seconds: float | None = None

    @property
    def compile_seconds(self) -> float | None:
        if self.first_step_seconds is None or self.step_seconds is None:
            return None
        return max(self.first_step_seconds - self.step_seconds, 0.0)


def fit(
    state: TrainState,
    step_fn,
    data: RayData,
    steps: int,
    *,
    callbacks=(),
    progress: bool = True,
    max_seconds: float = 0.0,
) -> FitResult:
    """Run ``step_fn`` until ``state.step == steps`` (or ``max_seconds`` of training, if > 0).

    After every step each callback is called with a :class:`Tick` (see :class:`Logger`,
    :class:`EvalSchedule`, :class:`Every`); the wall time spent in callbacks is excluded from
    ``train_seconds``, so time-to-PSNR is the time of training. A non-finite loss, or a
    non-finite gradient norm, raises ``TrainingError`` naming the step before any callback
    sees the poisoned state: the last checkpoint written stays as it was.
    """
    from tqdm.auto import tqdm

    start = int(state.step)
    train_time = 0.0
    times = []  # the first steps' wall times (compile_seconds)
    bar = tqdm(total=steps, initial=start, disable=not progress, dynamic_ncols=True, desc="train")
    while int(state.step) < steps and not (max_seconds > 0 and train_time >= max_seconds):
        t0 = time.perf_counter()
        state, m = step_fn(state, data)
        loss = float(m["loss"])  # one sync per step: cheap next to the step, and exact
        if "grad_norm" in m and not np.isfinite(float(m["grad_norm"])):
            loss = float("nan")  # the update just applied is not finite: stop before saving it
        dt = time.perf_counter() - t0
        train_time += dt
        if len(times) < 11:
            times.append(dt)
        step = int(state.step)
        if not np.isfinite(loss):
            bar.close()
            raise TrainingError(
                f"non-finite loss ({loss}) at step {step}; the last checkpoint is kept"
            )
        bar.update(1)
        last = step == steps or (max_seconds > 0 and train_time >= max_seconds)
        tick = Tick(state, step, train_time, loss, float(m["mse"]), last)
        for cb in callbacks:
            cb(tick)
            if (
                progress
                and isinstance(cb, Logger)
                and cb.history
                and cb.history[-1]["step"] == step
            ):
                rec = cb.history[-1]
                bar.set_postfix(
                    loss=f"{loss:.2e}", psnr=f"{rec['psnr']:.2f}", it_s=f"{rec['steps_per_s']:.1f}"
                )
    bar.close()
    later = float(np.median(times[1:])) if len(times) > 1 else None
    return FitResult(state, train_time, times[0] if times else None, later)


class Logger:
    """Every ``every`` steps (and at the last): a record ``{step, loss, psnr, steps_per_s,
    train_seconds}`` appended to ``history`` and passed to ``sink`` (if given)."""

    def __init__(self, every: int, sink: Callable | None = None):
        self.every, self.sink, self.history = every, sink, []
        self._t, self._step = None, None

    def __call__(self, tick: Tick) -> None:
        if self._t is None:
            self._t, self._step = 0.0, tick.step - 1
        if tick.step % self.every and not tick.last:
            return
        dt, dn = tick.train_seconds - self._t, tick.step - self._step
        rec = {
            "step": tick.step,
            "loss": tick.loss,
            "psnr": metrics.psnr_from_mse(tick.mse),
            "steps_per_s": dn / dt if dt > 0 else float("nan"),
            "train_seconds": tick.train_seconds,
        }
        self._t, self._step = tick.train_seconds, tick.step
        self.history.append(rec)
        if self.sink:
            self.sink(rec)


class EvalSchedule:
    """Periodic held-out evaluation, every ``every_steps`` steps and/or every
    ``every_seconds`` of training time (whichever comes first; 0 turns a trigger off), never
    at the last step (the final evaluation is the caller's). Each result of
    ``eval_fn(state) -> dict`` (the :class:`TrainState`: parameters, and the occupancy grid
    a skipping renderer renders through) gets ``step`` and ``train_seconds`` added, is
    appended to ``evals`` and passed to ``sink``."""

    def __init__(
        self,
        eval_fn: Callable,
        every_steps: int = 0,
        every_seconds: float = 0.0,
        sink: Callable | None = None,
    ):
        self.eval_fn, self.every_steps, self.every_seconds = eval_fn, every_steps, every_seconds
        self.sink, self.evals = sink, []
        self.seconds = []  # wall time of each evaluation (the first one compiles)
        self._next_time = every_seconds

    def __call__(self, tick: Tick) -> None:
        if tick.last:
            return
        due = bool(self.every_steps) and tick.step % self.every_steps == 0
        if self.every_seconds > 0 and tick.train_seconds >= self._next_time:
            due = True
        if not due:
            return
        if self.every_seconds > 0:
            while self._next_time <= tick.train_seconds:
                self._next_time += self.every_seconds
        t0 = time.perf_counter()
        ev = dict(self.eval_fn(tick.state), step=tick.step, train_seconds=tick.train_seconds)
        self.seconds.append(time.perf_counter() - t0)
        self.evals.append(ev)
        if self.sink:
            self.sink({"eval": ev})


class Every:
    """Call ``fn(state)`` every ``every`` steps (0: never); e.g. a checkpoint rotation."""

    def __init__(self, every: int, fn: Callable):
        self.every, self.fn = every, fn

    def __call__(self, tick: Tick) -> None:
        if self.every and tick.step % self.every == 0:
            self.fn(tick.state)


# ----------------------------------------------------------------------------- setup


@dataclasses.dataclass
class Setup:
    """Everything a training run needs, built once by :func:`setup`.

    ``step(state, data) -> (state, metrics)`` is the jitted data-parallel step;
    ``evaluate(params, views=0, keep_images=False, grid=None)`` renders the first ``views``
    test views (0: all) and compares them with the test split; a skipping renderer renders
    through ``grid``: pass the training state's (``state.grid``, the grid the field was
    trained through, also in every checkpoint). Without one it falls back to
    ``eval_grid(params)``, an occupancy re-derived from the parameters alone, which can miss
    thin matter that the training grid's running maximum kept (measured several dB lower on
    the default scene).
    """

    cfg: Config
    renderer: Renderer
    field_cfg: FieldConfig
    field_fn: Field
    optimizer: optax.GradientTransformation
    state: TrainState
    step: Callable
    data: RayData
    mesh: Mesh
    test: object | None = None
    grid_rule: occupancy.UpdateRule | None = None
    build_seconds: float = 0.0  # building the fused kernel (first use on this machine)

    def eval_grid(self, params) -> occupancy.Grid | None:
        """The occupancy grid of ``params`` now (4 jittered points per cell, max; None without
        skipping): what evaluation renders through when it is not given the training grid."""
        if not self.renderer.skip:
            return None
        r = self.renderer
        cells = occupancy.init(r.box_min, r.box_max, self.cfg.sampling.grid_resolution)
        return occupancy.of_field(
            jax.random.PRNGKey(0), self.field_fn, params, cells, rule=self.grid_rule
        )

    def evaluate(self, params, views: int = 0, keep_images: bool = False, grid=None) -> dict:
        if grid is None:
            grid = self.eval_grid(params)
        if self.test is None:
            raise ValueError("this setup has no test split to evaluate on")
        t = self.test
        n = views or len(t.poses)
        truth = {
            "color": t.color[:n],
            "depth": t.depth[:n] if t.depth is not None else None,
            "opacity": t.opacity[:n] if t.opacity is not None else None,
        }
        return evaluate(
            self.field_fn,
            params,
            self.renderer,
            t.camera,
            t.poses[:n],
            truth,
            self.cfg.eval.chunk,
            keep_images=keep_images,
            grid=grid,
        )


def setup(cfg: Config, scene, train_split, test_split=None, *, mesh: Mesh | None = None) -> Setup:
    """Resolve ``cfg`` on ``scene`` and build the renderer, field, optimiser, initial state,
    step and training rays from ``train_split`` (``camera``, ``poses``, ``color``).

    Before anything is traced it turns the persistent compilation cache on
    (``cfg.train.compile_cache``, see ``nerfvol.compile_cache``) and builds the fused
    compositing kernel if this machine has no build yet (``build_seconds``), so neither is
    counted as training time.

    With several processes (``jax.process_count() > 1``) each keeps only its share of the
    training views and the rays become one global array (see ``shard_training_rays``).
    """
    compile_cache.enable(cfg.train.compile_cache)
    build_seconds = native.prepare()
    renderer, field_cfg = resolve(cfg, scene)
    field_fn = field_lib.NeuralField(renderer.box_min, renderer.box_max)
    n_proc, proc = jax.process_count(), jax.process_index()
    if mesh is None:
        # One process: as many of the host's devices as divide the batch (the step's result
        # does not depend on the count); several processes: all of them (make_step checks).
        devs = jax.devices()
        mesh = data_mesh(devs if n_proc > 1 else devs[: math.gcd(cfg.train.batch_rays, len(devs))])
    if n_proc > 1:
        share = slice(proc, None, n_proc)
        local = rays_from_views(
            train_split.camera, train_split.poses[share], train_split.color[share], renderer
        )
        data = shard_training_rays(local, mesh)
    else:
        data = rays_from_views(train_split.camera, train_split.poses, train_split.color, renderer)
    optimizer = make_optimizer(cfg.optim, cfg.train.steps, field_cfg)
    state = init_state(cfg.train.seed, field_cfg, optimizer)
    rule = grid_rule(cfg, renderer)
    if rule is not None:  # a fresh grid: every cell occupied
        state = state._replace(
            grid=occupancy.init(renderer.box_min, renderer.box_max, cfg.sampling.grid_resolution)
        )
    step = make_step(
        field_fn,
        renderer,
        optimizer,
        cfg.train.batch_rays,
        mesh,
        sharded_data=n_proc > 1,
        grid_rule=rule,
    )
    return Setup(
        cfg, renderer, field_cfg, field_fn, optimizer, state, step, data, mesh, test_split, rule,
        build_seconds,
    )  # fmt: skip
