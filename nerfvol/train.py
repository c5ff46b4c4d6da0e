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

from nerfvol import field as field_lib
from nerfvol import metrics
from nerfvol.config import Config, ConfigError
from nerfvol.field import FieldConfig
from nerfvol.rays import camera_rays, intersect_box
from nerfvol.render import Renderer, render_image, render_rays


class TrainingError(RuntimeError):
    """Training cannot go on (non-finite loss, unusable data); the message says why."""


class TrainState(NamedTuple):
    params: dict
    opt_state: optax.OptState
    step: jax.Array  # int32 scalar
    key: jax.Array  # PRNG key the step keys are folded from


class RayData(NamedTuple):
    """Training rays, flattened across all training views: ``[N, 3]`` each."""

    origins: jax.Array
    directions: jax.Array
    colors: jax.Array


# ----------------------------------------------------------------------------- resolution


def resolve(cfg: Config, scene) -> tuple[Renderer, FieldConfig]:
    """Static renderer and field shape for ``cfg`` on ``scene`` ("auto" values decided here).

    - ``field.viewdirs = "auto"``: a view-direction branch only if the scene is not isotropic.
    - ``sampling.bounds = "auto"``: sample per ray inside the scene's bounds box.
      ``"global"`` uses one near/far for every ray: ``sampling.near/far`` if set, else the
      camera rig's distance to the box (radius -/+ half the box diagonal).
    """
    s, f = cfg.sampling, cfg.field
    viewdirs = (not scene.requirements.isotropic) if f.viewdirs == "auto" else bool(f.viewdirs)
    box_min, box_max = (tuple(float(v) for v in b) for b in scene.bounds)
    use_box = s.bounds in ("auto", "box")
    near, far = s.near, s.far
    if not use_box and far <= 0:
        half_diag = 0.5 * float(np.linalg.norm(np.subtract(box_max, box_min)))
        near, far = max(scene.rig.radius - half_diag, 0.0), scene.rig.radius + half_diag
    if not use_box and not near < far:
        raise ConfigError(
            f"sampling.near ({near}) must be < sampling.far ({far}) for global bounds"
        )
    renderer = Renderer(
        box_min=box_min,
        box_max=box_max,
        background=tuple(float(v) for v in scene.background),
        num_samples=s.num_samples,
        num_fine=s.num_fine,
        rule=s.rule,
        use_box_bounds=use_box,
        near=float(near),
        far=float(far),
        train_placement=s.placement,
    )
    field_cfg = dataclasses.replace(f, viewdirs=viewdirs)
    return renderer, field_cfg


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


def loss_fn(params, renderer: Renderer, origins, directions, colors, key):
    """Mean squared colour error (fine + coarse when hierarchical). Returns (loss, fine mse)."""
    out = render_rays(params, renderer, origins, directions, key)
    fine = jnp.mean((out.color - colors) ** 2)
    loss = fine + jnp.mean((out.coarse_color - colors) ** 2) if renderer.num_fine else fine
    return loss, fine


def data_mesh(devices=None) -> Mesh:
    """A 1-D mesh (axis ``"data"``) over ``devices`` (default: every visible device)."""
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), ("data",))


def make_step(
    renderer: Renderer,
    optimizer,
    batch_rays: int,
    mesh: Mesh | None = None,
    *,
    sharded_data: bool = False,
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
    """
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
        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
        (loss, mse), grads = grad_fn(state.params, renderer, o, d, c, k_render)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        # A finite loss with non-finite gradients would poison the parameters (and the next
        # checkpoint) one step before the loss shows it: report both.
        metrics = {"loss": loss, "mse": mse, "grad_norm": optax.tree.norm(grads)}
        return TrainState(params, opt_state, state.step + 1, state.key), metrics

    data_sharding = split if sharded_data else replicated
    jitted = jax.jit(
        step,
        in_shardings=(replicated, data_sharding),
        out_shardings=(replicated, replicated),
        donate_argnums=(0,),
    )

    def placed_step(state: TrainState, data: RayData):
        # A fresh (or restored) state is not yet laid out on the mesh; placing it here keeps
        # the jitted step's input types identical from the first step on (no recompile).
        return jitted(jax.device_put(state, replicated), data)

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
    params, renderer: Renderer, camera, poses, truth, chunk: int = 4096, keep_images: bool = False
) -> dict:
    """Render ``poses`` and compare with exact ground truth.

    ``truth`` is a dict of float arrays: ``color [N, H, W, 3]`` and, where known,
    ``depth [N, H, W]`` (unnormalised expected termination distance) and ``opacity``.
    Returns mean PSNR (of per-view PSNRs), SSIM, depth and opacity RMSE over all pixels.
    """
    psnrs, ssims, d_err, a_err, images = [], [], [], [], []
    for i, pose in enumerate(poses):
        out = render_image(params, renderer, camera, pose, chunk)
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


@dataclasses.dataclass
class FitResult:
    state: TrainState
    train_seconds: float
    history: list  # per-log-step dicts
    evals: list  # periodic evaluation dicts (step, seconds, psnr)


def fit(
    state: TrainState,
    step_fn,
    data: RayData,
    steps: int,
    *,
    log_every: int = 50,
    eval_every: int = 0,
    eval_fn: Callable | None = None,
    checkpoint_every: int = 0,
    checkpoint_fn: Callable | None = None,
    on_log: Callable | None = None,
    progress: bool = True,
    max_seconds: float = 0.0,
) -> FitResult:
    """Run ``step_fn`` until ``state.step == steps`` (or ``max_seconds`` of training, if > 0).

    Wall time spent in evaluation and checkpointing is excluded from ``train_seconds`` (and
    from the times recorded with each evaluation), so time-to-PSNR is the time of training.
    A non-finite loss raises ``TrainingError`` naming the step; the last checkpoint written
    stays as it was.
    """
    from tqdm.auto import tqdm

    start = int(state.step)
    history, evals = [], []
    train_time = 0.0
    bar = tqdm(total=steps, initial=start, disable=not progress, dynamic_ncols=True, desc="train")
    window_t, window_steps = 0.0, 0
    while int(state.step) < steps and not (max_seconds > 0 and train_time >= max_seconds):
        t0 = time.perf_counter()
        state, m = step_fn(state, data)
        loss = float(m["loss"])  # one sync per step: cheap next to the step, and exact
        if "grad_norm" in m and not np.isfinite(float(m["grad_norm"])):
            loss = float("nan")  # the update just applied is not finite: stop before saving it
        dt = time.perf_counter() - t0
        train_time += dt
        window_t += dt
        window_steps += 1
        step = int(state.step)
        if not np.isfinite(loss):
            bar.close()
            raise TrainingError(
                f"non-finite loss ({loss}) at step {step}; the last checkpoint is kept"
            )
        bar.update(1)
        last = step == steps or (max_seconds > 0 and train_time >= max_seconds)
        if step % log_every == 0 or last:
            mse = float(m["mse"])
            rec = {
                "step": step,
                "loss": loss,
                "psnr": metrics.psnr_from_mse(mse),
                "steps_per_s": window_steps / window_t,
                "train_seconds": train_time,
            }
            history.append(rec)
            bar.set_postfix(
                loss=f"{loss:.2e}", psnr=f"{rec['psnr']:.2f}", it_s=f"{rec['steps_per_s']:.1f}"
            )
            window_t, window_steps = 0.0, 0
            if on_log:
                on_log(rec)
        if eval_fn and eval_every and step % eval_every == 0 and step != steps:
            ev = dict(eval_fn(state.params), step=step, train_seconds=train_time)
            evals.append(ev)
            if on_log:
                on_log({"eval": ev})
        if checkpoint_fn and checkpoint_every and step % checkpoint_every == 0:
            checkpoint_fn(state)
    bar.close()
    return FitResult(state, train_time, history, evals)
