"""Training: state, one jitted step, evaluation against exact ground truth, checkpoints.

The pieces are small and pure where they can be:

- ``nerfvol.resolve`` turns a config plus the scene's declared requirements into the static
  ``Renderer`` and ``FieldConfig`` (the "auto" values are decided there, and only there);
- the loss is a value (``nerfvol.losses.Loss``, from the ``[loss]`` section) passed to
  ``make_step``;
- ``init_state`` / ``make_step`` are an init/update pair over a ``TrainState`` NamedTuple; the
  step draws its ray batch and sample jitter from ``fold_in(key, step)``, so a resumed run
  replays exactly the batches an uninterrupted run would have drawn (bit-for-bit equal
  parameters);
- checkpoints (atomic save, load, rotation) live in ``nerfvol.checkpoint``;
- ``fit`` is the loop (progress, periodic evaluation, checkpoints, non-finite-loss stop).
"""

from __future__ import annotations

import collections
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

from nerfvol import checkpoint as ckpt
from nerfvol import compile_cache, footprint, geometry, losses, metrics, native, occupancy, optim
from nerfvol import data as data_lib
from nerfvol import field as field_lib
from nerfvol import render as render_lib
from nerfvol.config import Config, ConfigError, LossConfig
from nerfvol.field import FieldConfig
from nerfvol.numerics import safe_normalize
from nerfvol.rays import Camera, camera_rays, intersect_box, pixel_directions
from nerfvol.render import Field, Renderer, RenderOutput, render_flat, render_rays
from nerfvol.resolve import grid_rule, resolve


class TrainingError(RuntimeError):
    """Training cannot go on (non-finite loss, unusable data); the message says why."""


class TrainState(NamedTuple):
    params: dict
    opt_state: optax.OptState
    step: jax.Array  # int32 scalar
    key: jax.Array  # PRNG key the step keys are folded from
    grid: occupancy.Grid | None = None  # occupancy grid of a skipping renderer


class RayData(NamedTuple):
    """Explicit training rays, flattened: ``[N, 3]`` each (any rays, e.g. not from a camera).
    The step draws from all ``N``; placed on a mesh they are split across its devices."""

    origins: jax.Array
    directions: jax.Array
    colors: jax.Array
    alphas: jax.Array | None = None  # [N]: the pixels' exact opacity, where a loss term reads it

    @property
    def num_rays(self) -> int:
        return int(self.origins.shape[0])

    def rays(self, index) -> tuple[jax.Array, jax.Array]:
        """``origins, directions`` of the entries ``index``."""
        return self.origins[index], self.directions[index]


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class PixelData:
    """Training pixels of camera views, stored once: no per-ray origin or direction.

    ``pixels [N]`` int32: flat index ``view * H * W + row * W + col`` of each training pixel;
    ``colors [N, 3]`` float32: its target radiance (the exact float colour, not quantised);
    ``poses [V, 4, 4]`` float32 camera-to-world; ``count`` int32 scalar: the step draws from the
    first ``count`` entries (the rest pads ``N`` to a multiple of the device count);
    ``camera``: the intrinsics (static). 16 bytes a pixel, against 36 for explicit rays; placed
    on a mesh (:func:`place_data`) ``pixels`` and ``colors`` are split across its devices, so
    the memory does not grow with the device count. The step makes each drawn pixel's ray
    from its pose and the camera (:func:`pixel_rays`), the same ray as ``camera_rays``.
    """

    pixels: jax.Array
    colors: jax.Array
    poses: jax.Array
    count: jax.Array
    camera: Camera
    alphas: jax.Array | None = None  # [N]: the pixels' exact opacity, where a loss term reads it

    def tree_flatten(self):
        return (self.pixels, self.colors, self.poses, self.count, self.alphas), self.camera

    @classmethod
    def tree_unflatten(cls, camera, leaves):
        pixels, colors, poses, count, alphas = leaves
        return cls(pixels, colors, poses, count, camera, alphas)

    @property
    def num_rays(self) -> int:
        return int(self.count)

    def rays(self, index) -> tuple[jax.Array, jax.Array]:
        """``origins, directions`` of the entries ``index`` (:func:`pixel_rays`)."""
        return pixel_rays(self.camera, self.poses, jnp.asarray(self.pixels)[index])


def pixel_rays(camera: Camera, poses, pixels) -> tuple[jax.Array, jax.Array]:
    """Rays ``origins, directions [B, 3]`` through flat pixel indices ``pixels [B]`` (``view *
    H * W + row * W + col``) of the views ``poses [V, 4, 4]``: ``camera_rays``'s formula
    (pixel centres, ``rays_through``), per pixel."""
    w, hw = camera.width, camera.width * camera.height
    view = pixels // hw
    rest = pixels - view * hw
    row = rest // w
    col = rest - row * w
    c2w = jnp.asarray(poses)[view]
    uv = jnp.stack([col, row], axis=-1).astype(c2w.dtype) + 0.5
    d_cam = pixel_directions(camera, uv).astype(c2w.dtype)
    d = safe_normalize(jnp.einsum("bij,bj->bi", c2w[:, :3, :3], d_cam))
    return c2w[:, :3, 3], d


def _check_poses(poses) -> np.ndarray:
    poses = np.asarray(poses, np.float32)
    bad = ~np.all(np.isfinite(poses), axis=(-2, -1))
    if np.any(bad):
        raise TrainingError(f"camera pose(s) {np.flatnonzero(bad).tolist()} contain NaN or inf")
    return poses


def pixels_from_views(
    camera, poses, images, renderer: Renderer | None = None, alphas=None
) -> PixelData:
    """Training pixels of views ``images [V, H, W, 3]`` seen from ``poses [V, 4, 4]`` (host
    numpy, one copy; ``alphas [V, H, W]``: the pixels' exact opacity, optional). With box bounds, pixels whose rays miss the box are dropped: they render
    the background exactly whatever the parameters, so they carry no gradient. The box test
    runs one view at a time (memory of one view's rays)."""
    poses = _check_poses(poses)
    images = np.asarray(images)
    v, h, w = len(poses), camera.height, camera.width
    if images.shape != (v, h, w, 3):
        raise TrainingError(f"images {images.shape} do not match {v} views of {h} x {w} x 3")
    flat = images.reshape(v * h * w, 3)
    if renderer is None or not renderer.use_box_bounds:
        pixels = np.arange(v * h * w, dtype=np.int64)
    else:
        keep = []
        for i, pose in enumerate(poses):
            r = camera_rays(camera, pose)  # both jitted: two programs for every view
            o, d = r.origins.reshape(-1, 3), r.directions.reshape(-1, 3)
            _, _, hit = intersect_box(o, d, renderer.box_min, renderer.box_max)
            keep.append(np.flatnonzero(np.asarray(hit)) + i * h * w)
        pixels = np.concatenate(keep) if keep else np.zeros(0, np.int64)
    if pixels.size == 0:
        raise TrainingError(
            "no training ray hits the scene bounds: check the scene's rig and bounds"
        )
    if v * h * w >= 2**31:
        raise TrainingError(f"{v} views of {w} x {h} pixels exceed int32 pixel indices")
    colors = np.ascontiguousarray(flat[pixels], dtype=np.float32)
    a = None if alphas is None else np.asarray(alphas, np.float32).reshape(-1)[pixels]
    return PixelData(pixels.astype(np.int32), colors, poses, np.int32(pixels.size), camera, a)


def rays_from_views(
    camera, poses, images, renderer: Renderer | None = None, alphas=None
) -> RayData:
    """Explicit rays of every kept pixel (see :func:`pixels_from_views`): ``[N, 3]`` each."""
    px = pixels_from_views(camera, poses, images, renderer, alphas)
    o, d = pixel_rays(camera, jnp.asarray(px.poses), jnp.asarray(px.pixels))
    a = None if px.alphas is None else jnp.asarray(px.alphas)
    return RayData(o, d, jnp.asarray(px.colors), a)


def place_data(data, mesh: Mesh):
    """``data`` laid out on ``mesh`` once, for the step: per-pixel (per-ray) arrays split
    across the devices (``PixelData`` padded by repeating its last pixel to a multiple of the
    device count; the step never draws the padding), poses and count replicated. A
    ``RayData`` whose length the device count does not divide stays replicated. Arrays that
    already have that layout (a multi-host global array) are not copied."""
    n_dev = mesh.devices.size
    split = NamedSharding(mesh, PartitionSpec("data"))
    replicated = NamedSharding(mesh, PartitionSpec())
    if isinstance(data, RayData):
        n = data.origins.shape[0]
        return jax.device_put(data, split if n % n_dev == 0 else replicated)
    n = data.pixels.shape[0]
    pad = (-n) % n_dev
    if pad and not isinstance(data.pixels, jax.Array):

        def grow(x):
            return np.concatenate([x, np.repeat(x[-1:], pad, axis=0)])

        alphas = None if data.alphas is None else grow(data.alphas)
        data = dataclasses.replace(
            data, pixels=grow(data.pixels), colors=grow(data.colors), alphas=alphas
        )
    elif pad:
        raise ValueError(f"place_data: {n} placed pixels do not split over {n_dev} devices")
    lay = PixelData(
        split, split, replicated, replicated, data.camera, None if data.alphas is None else split
    )
    return jax.device_put(data, lay)


def _placer(mesh: Mesh) -> Callable:
    """``place(data)``: ``place_data(data, mesh)`` once per data object (a placed one passes
    through unchanged), so the step never copies its training data. (Before, the rays sat on
    device 0 and the step's replicated ``in_shardings`` made jit copy them to every device on
    every call: 6x slower on 4 devices than on 1 at 256 x 256, issue 24.)"""
    placed = {"in": None, "out": None}

    def place(data):
        if data is not placed["in"] and data is not placed["out"]:
            placed["in"], placed["out"] = data, place_data(data, mesh)
        return placed["out"]

    return place


def _draw(data, idx):
    """``origins, directions, colors [B, 3]`` of the training entries ``idx [B]``."""
    if isinstance(data, RayData):
        return data.origins[idx], data.directions[idx], data.colors[idx]
    o, d = pixel_rays(data.camera, data.poses, data.pixels[idx])
    return o, d, data.colors[idx]


# ----------------------------------------------------------------------------- optimisation


def learning_rate(cfg, field: FieldConfig | None = None) -> float:
    """The peak learning rate of ``cfg`` (an ``OptimConfig``): ``cfg.lr``, or where that is 0
    the field's own (``Encoding.lr`` of ``field``'s encoding; the frequency MLP's without a
    field)."""
    if cfg.lr > 0:
        return float(cfg.lr)
    return field_lib.encoding_of(field).lr if field else field_lib.ENCODINGS["frequency"].lr


def make_optimizer(cfg, steps: int, field: FieldConfig | None = None):
    """Adam with linear warm-up to the peak :func:`learning_rate` then log-linear
    (exponential) decay to ``lr_final``, and global-norm clipping at ``grad_clip`` (0: off)
    over every parameter.

    When the field's encoding has tables (``Encoding.table_optim``: the grid's) they get
    their own Adam settings: learning rate ``lr * field.grid_lr_scale`` on the same schedule
    and epsilon ``field.grid_eps``. A table row receives gradient only from the points in the
    8 cells around it, so its gradients are small and sparse and Adam's ``sqrt(v)`` for it is
    tiny (~1e-6..1e-9 here); optax's default ``eps = 1e-8`` would then dominate the
    denominator and shrink the table's steps by orders of magnitude, so tables use
    ``eps ~ 1e-15`` (instant-ngp's choice). That optimiser is :func:`nerfvol.optim.field_adam`
    (optax's arithmetic; the step updates the tables in place with one pass of the fused
    kernel), or with ``update = "optax"`` optax's ``chain(clip, multi_transform({grid: adam,
    mlp: adam}))``; any other field gets ``optax.chain(clip, optax.adam)``.
    """
    warm = min(cfg.warmup_steps, max(steps - 1, 0))
    decay_steps = max(steps - warm, 1)
    peak = learning_rate(cfg, field)

    def schedule_for(lr):
        return optax.join_schedules(
            [
                optax.linear_schedule(lr * 1e-2, lr, max(warm, 1)),
                optax.exponential_decay(lr, decay_steps, max(cfg.lr_final, 1e-12) / peak),
            ],
            [warm],
        )

    tables_optim = None if field is None else field_lib.table_optim(field)
    parts = [optim.clip_by_global_norm(cfg.grad_clip)] if cfg.grad_clip > 0 else []
    adam = optax.adam(schedule_for(peak), b1=cfg.b1, b2=cfg.b2)
    if tables_optim is None:
        return optax.chain(*parts, _warn_if_grid(adam) if field is None else adam)
    lr_scale, eps = tables_optim
    label = lambda path: "grid" if field_lib.is_grid_table(path) else "mlp"  # noqa: E731
    if cfg.update == "optax":
        tables = optax.adam(schedule_for(peak * lr_scale), b1=cfg.b1, b2=cfg.b2, eps=eps)
        labels = lambda params: jax.tree_util.tree_map_with_path(lambda p, _: label(p), params)  # noqa: E731
        return optax.chain(*parts, optax.multi_transform({"grid": tables, "mlp": adam}, labels))
    groups = {
        "grid": optim.Group(schedule_for(peak * lr_scale), eps),
        "mlp": optim.Group(schedule_for(peak), 1e-8),  # optax.adam's eps
    }
    return optim.field_adam(groups, label, b1=cfg.b1, b2=cfg.b2, grad_clip=cfg.grad_clip,
                            fused=frozenset({"grid"}))  # fmt: skip


def restore(path, su: Setup) -> tuple[TrainState, dict]:
    """``checkpoint.load(path, su.state)``, also from a checkpoint whose optimiser state is
    optax's chain (what nerfvol saved before ``optim.field_adam``, and what ``optim.update =
    "optax"`` trains) into a run whose optimiser is ``field_adam``: the Adam moments and count
    carried over (``FieldAdam.from_optax``), so such a run resumes and is evaluated."""
    try:
        return ckpt.load(path, su.state)
    except ckpt.CheckpointError as err:
        if not isinstance(su.optimizer, optim.FieldAdam):
            raise
        old = make_optimizer(dataclasses.replace(su.cfg.optim, update="optax"),
                             su.cfg.train.steps, su.field_cfg)  # fmt: skip
        try:
            state, meta = ckpt.load(path, su.state._replace(opt_state=old.init(su.state.params)))
        except ckpt.CheckpointError:
            raise err from None
        opt_state = su.optimizer.from_optax(state.opt_state, state.params)
        return state._replace(opt_state=opt_state), meta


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
    """A fresh training state: the field's parameters and their optimiser state from ``seed``,
    step 0 and the training key. One compiled program (not a dozen small eager ones per
    layer: their compiles were most of a short run's set-up); the values are those of the
    eager computation, bit for bit, as users compile it (XLA's default optimisation)."""
    return _init_state(int(seed), field_cfg, optimizer)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _init_state(seed: int, field_cfg: FieldConfig, optimizer) -> TrainState:
    key = jax.random.PRNGKey(seed)
    k_init, k_train = jax.random.split(key)
    params = field_lib.init(k_init, field_cfg)
    return TrainState(params, optimizer.init(params), jnp.asarray(0, jnp.int32), k_train)


MAX_QUEUED_STEPS = 8  # training steps a loop may queue on a multi-device mesh (make_step)


def evaluation_state(state: TrainState) -> TrainState:
    """What evaluation reads of a trained ``state``, on one local device: the parameters and
    the grid, with the optimiser state dropped (``opt_state=None``). A state replicated over
    a mesh of N devices holds N copies of the parameters and of both Adam moments; once the
    last checkpoint is written, evaluating from this one copy keeps the memory of the final
    evaluation that of one device."""
    params, grid = render_lib.local_copy((state.params, state.grid), jax.local_devices()[0])
    return state._replace(params=params, opt_state=None, grid=grid)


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
    loss: losses.Loss | None = None,
) -> Callable:
    """A jitted ``step(state, data) -> (state, metrics)``, data-parallel over ``mesh``.

    ``loss`` (a :class:`nerfvol.losses.Loss`; default: colour MSE, plus the coarse pass's for
    a hierarchical renderer) is what the step minimises; ``metrics`` holds ``"loss"`` (its
    total), ``"grad_norm"`` and every active term by name (``"mse"`` always).

    The batch (uniform over all training entries, with replacement) and the sample jitter come
    from ``fold_in(state.key, state.step)``: the step is a pure function of its inputs, and the
    batch does not depend on the number of devices. ``data`` is a :class:`PixelData` (views
    stored once; each drawn pixel's ray is made in the step from its pose and the camera) or
    a :class:`RayData` (explicit rays). Parameters are replicated, and so is the optimiser
    state but for a FieldAdam's table moments on several devices, split across them (each
    device updates its own rows: ``optim.FieldAdam.apply_split``, the same results); the
    training data is split across the mesh's ``"data"`` axis (:func:`place_data`, done once
    per data object here, never per step), the gather of the drawn rows is partitioned by XLA
    (each device picks the rows it holds, one small all-reduce of the ``[B, 3]`` batch), and
    the batch is split across the devices, XLA inserting the gradient all-reduce. One device
    is the same program on a mesh of one. A multi-host global array (``shard_training_rays``)
    already has this layout; ``sharded_data`` is accepted for compatibility and not needed.

    A skipping renderer needs ``grid_rule`` and a state with a ``grid``: every
    ``grid_rule.every`` steps (``lax.cond``: one program, no recompilation) the grid is updated
    from the current parameters before the batch is rendered through it.
    """
    if renderer.skip and grid_rule is None:
        raise ValueError("make_step: a skipping renderer needs grid_rule (occupancy.UpdateRule)")
    if loss is None:
        colour = LossConfig(color=1.0, random_background=0.0, distortion=0.0)  # colours only
        loss = losses.from_config(colour, hierarchical=renderer.num_fine > 0)
    mesh = mesh if mesh is not None else data_mesh()
    n_dev = mesh.devices.size
    if batch_rays % n_dev:
        raise ConfigError(
            f"train.batch_rays = {batch_rays} does not divide by the {n_dev} devices of the mesh; "
            f"use a multiple of {n_dev} (e.g. {batch_rays + (-batch_rays) % n_dev})"
        )
    replicated = NamedSharding(mesh, PartitionSpec())
    split = NamedSharding(mesh, PartitionSpec("data"))
    split_moments = n_dev > 1 and hasattr(optimizer, "apply_split")
    layout = _state_layout(mesh, split_moments)

    def step(state: TrainState, data):
        key = jax.random.fold_in(state.key, state.step)
        k_batch, k_render = jax.random.split(key)
        count = data.origins.shape[0] if isinstance(data, RayData) else data.count
        idx = jax.random.randint(k_batch, (batch_rays,), 0, count)
        o, d, c = (jax.lax.with_sharding_constraint(x, split) for x in _draw(data, idx))
        target = _target(loss, renderer, data, idx, key, split, c)
        grid = state.grid
        if renderer.skip:
            k_grid = jax.random.fold_in(key, 0x6F63)  # leaves the batch/render keys unchanged

            def refresh(g):
                return occupancy.update(g, k_grid, field_fn, state.params, state.step, grid_rule)

            grid = jax.lax.cond(state.step % grid_rule.every == 0, refresh, lambda g: g, grid)

        def objective(params):
            out = render_rays(field_fn, params, renderer, o, d, k_render, grid=grid)
            return loss(out, target)

        (total, terms), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
        mesh_if_split = mesh if split_moments else None
        params, opt_state = _optimise(
            optimizer, grads, state.opt_state, state.params, mesh_if_split
        )
        # A finite loss with non-finite gradients would poison the parameters (and the next
        # checkpoint) one step before the loss shows it: report both.
        metrics = {**terms, "loss": total, "grad_norm": optax.tree.norm(grads)}
        new = TrainState(params, opt_state, state.step + 1, state.key, grid)
        constrain = jax.lax.with_sharding_constraint
        return constrain(new, layout(new)), constrain(metrics, replicated)

    del sharded_data  # the data is always split across the mesh now (place_data)
    # The fused kernel on each device's rays by shard_map, not custom_partitioning: the
    # program's persistent compilation cache key is then the same in every process.
    step_on_mesh = native.sharding_rays(step, mesh, "data")
    jitted = jax.jit(step_on_mesh, donate_argnums=(0,))  # out: the constraints' layout
    return _placed(jitted, mesh, layout)


def _placed(jitted, mesh: Mesh, layout: Callable) -> Callable:
    """``make_step``'s step: ``jitted`` on the state and the data laid out on ``mesh`` (a
    fresh or restored state is not yet; placing it here keeps the jitted step's input types
    identical from the first step on: no recompile), with at most ``MAX_QUEUED_STEPS`` calls
    queued on several devices. ``.lower`` / ``.trace`` (AOT: memory and cost analysis),
    ``.place`` (the data) and ``.place_state``."""
    place = _placer(mesh)

    def place_state(state: TrainState) -> TrainState:
        return jax.device_put(state, layout(state))

    run = _bounded_queue(jitted) if mesh.devices.size > 1 else jitted

    def placed_step(state: TrainState, data):
        return run(place_state(state), place(data))

    placed_step.lower = lambda s, d: jitted.lower(place_state(s), place(d))
    placed_step.trace = lambda s, d: jitted.trace(place_state(s), place(d))
    placed_step.place = place
    placed_step.place_state = place_state
    return placed_step


def _optimise(optimizer, grads, opt_state, params, split_over: Mesh | None):
    """One optimiser step: ``(params, opt_state)``. A FieldAdam updates the parameters itself,
    over ``split_over``'s devices each its own rows of the tables (``apply_split``) when given;
    an optax optimiser returns updates that are added."""
    if split_over is not None:
        return optimizer.apply_split(grads, opt_state, params, split_over, "data")
    if hasattr(optimizer, "apply"):
        return optimizer.apply(grads, opt_state, params)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def _state_layout(mesh: Mesh, split_moments: bool) -> Callable:
    """``layout(state)``: the training state's shardings on ``mesh``, all replicated but, with
    ``split_moments``, a FieldAdam's table moments, split across the devices
    (``optim.moment_specs``)."""
    replicated = NamedSharding(mesh, PartitionSpec())

    def layout(state: TrainState) -> TrainState:
        whole = jax.tree_util.tree_map(lambda _: replicated, state)
        if not split_moments:
            return whole
        specs = optim.moment_specs(state.params, mesh.devices.size, "data")
        moments = jax.tree_util.tree_map(lambda p: NamedSharding(mesh, p), specs)
        return whole._replace(opt_state=whole.opt_state._replace(mu=moments, nu=moments))

    return layout


def _bounded_queue(step: Callable) -> Callable:
    """``step`` that first waits for the oldest of the calls not yet waited for once
    ``MAX_QUEUED_STEPS`` are queued. XLA's CPU client deadlocks a multi-device program once a
    loop queues about a hundred calls without waiting (each device's queue is bounded: the
    dispatching thread blocks on one device's while another device's share of the same step
    waits in the collective's rendezvous)."""
    queued = collections.deque()  # the losses of the steps not yet waited for

    def bounded(state, data):
        if len(queued) >= MAX_QUEUED_STEPS:
            jax.block_until_ready(queued.popleft())
        out = step(state, data)
        queued.append(out[1]["loss"])
        return out

    return bounded


def _target(loss: losses.Loss, renderer: Renderer, data, idx, key, split, c):
    """The batch's ``losses.Target``: colours, plus the alphas and a random background per
    ray only where an active term reads them (``loss.needs``: nothing else is drawn)."""
    alpha = bg = None
    if "alpha" in loss.needs:
        if data.alphas is None:
            raise ValueError(
                f"the loss {sorted(loss.needs)} needs the pixels' alphas; the data has none"
            )
        alpha = jax.lax.with_sharding_constraint(data.alphas[idx], split)
    if "random_background" in loss.needs:
        k_bg = jax.random.fold_in(key, 0x6267)  # leaves the batch/render keys unchanged
        bg = jax.lax.with_sharding_constraint(jax.random.uniform(k_bg, c.shape, c.dtype), split)
    return losses.Target(c, alpha, bg, jnp.asarray(renderer.background, c.dtype))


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

    return RayData(
        *(
            None if x is None else jax.make_array_from_process_local_data(split, pad(x))
            for x in local
        )
    )


# ----------------------------------------------------------------------------- evaluation


def eval_chunk(camera, chunk: int) -> int:
    """Rays per rendering call of evaluation: ``chunk``, or one view's ``H W`` when that is
    smaller. Periodic and final evaluation render in blocks of this many rays (the last one
    padded, split over the local devices by ``render_flat``), so they share one compiled shape
    and memory stays that of one block and one view, with 1 device or 4."""
    return int(max(1, min(chunk, camera.width * camera.height)))


def render_blocks(field_fn, params, renderer, origins, directions, chunk: int, grid=None):
    """``render_flat`` of rays ``[N, 3]`` padded to a whole number of ``chunk``-ray calls, so
    that every call has the same shape whatever ``N``. Numpy outputs."""
    n = origins.shape[0]
    pad = (-n) % chunk
    o, d = (np.asarray(x) for x in (origins, directions))
    if pad:
        o, d = (np.concatenate([x, np.broadcast_to(x[:1], (pad, 3))]) for x in (o, d))
    out = render_flat(field_fn, params, renderer, o, d, chunk, grid)
    return jax.tree_util.tree_map(lambda x: x[:n], out)


def evaluate(
    field_fn: Field,
    params,
    renderer: Renderer,
    camera,
    poses,
    truth,
    chunk: int = 4096,
    keep_images: bool | int = False,
    grid: occupancy.Grid | None = None,
) -> dict:
    """Render ``poses`` and compare with exact ground truth (``grid``: a skipping renderer's
    occupancy grid), one view at a time in blocks of :func:`eval_chunk` rays.

    ``truth`` is a dict of float arrays: ``color [N, H, W, 3]`` and, where known,
    ``depth [N, H, W]`` (unnormalised expected termination distance) and ``opacity``.
    Returns mean PSNR (of per-view PSNRs), SSIM, depth and opacity RMSE over all pixels;
    ``images``: the renders of the first ``keep_images`` views (``True``: all).
    """
    chunk = eval_chunk(camera, chunk)
    keep = len(poses) if keep_images is True else int(keep_images)
    h, w = camera.height, camera.width
    psnrs, ssims, d_err, a_err, images = [], [], [], [], []
    split = np.zeros(2 * len(geometry.DEPTH_SPLIT_KEYS))  # sums of depth_split_sums (no view kept)
    for i, pose in enumerate(poses):
        rays = camera_rays(camera, jnp.asarray(pose, jnp.float32))
        o, d = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
        flat = render_blocks(field_fn, params, renderer, o, d, chunk, grid)
        out = RenderOutput(
            flat.color.reshape(h, w, 3),
            flat.depth.reshape(h, w),
            flat.opacity.reshape(h, w),
            flat.coarse_color.reshape(h, w, 3),
        )
        gt = np.asarray(truth["color"][i])
        psnrs.append(metrics.psnr(np.clip(out.color, 0, 1), gt))
        ssims.append(metrics.ssim(np.clip(out.color, 0, 1), np.clip(gt, 0, 1)))
        if truth.get("depth") is not None:
            d_err.append(metrics.mse(out.depth, truth["depth"][i]))
        if truth.get("opacity") is not None:
            a_err.append(metrics.mse(out.opacity, truth["opacity"][i]))
            if truth.get("depth") is not None:
                split += geometry.depth_split_sums(
                    out.depth, truth["depth"][i], truth["opacity"][i]
                )
        if i < keep:
            images.append(out)
    result = {
        "test_psnr": float(np.mean(psnrs)),
        "test_ssim": float(np.mean(ssims)),
        "per_view_psnr": psnrs,
    }
    result["depth_rmse"] = float(np.sqrt(np.mean(d_err))) if d_err else None
    result["opacity_rmse"] = float(np.sqrt(np.mean(a_err))) if a_err else None
    if d_err and a_err:  # depth RMSE split at exact opacity 0.5 and at the silhouette
        result.update(geometry.depth_split_rmse(split))
    if keep:
        result["images"] = images
    return result


def eval_pixels(test, count: int, seed: int = 0) -> np.ndarray:
    """A fixed subset of ``count`` distinct flat pixel indices (``view * H * W + row * W +
    col``, sorted) drawn uniformly from all views of the split ``test``: what periodic
    evaluation with ``eval.periodic_pixels`` measures."""
    total = len(test.poses) * test.camera.width * test.camera.height
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(total, size=min(count, total), replace=False)).astype(np.int32)


def evaluate_pixels(
    field_fn, params, renderer: Renderer, camera, poses, truth, pixels, chunk=4096, grid=None
) -> dict:
    """Render the pixels ``pixels [P]`` (flat indices, see :func:`eval_pixels`) of the views
    ``poses`` and compare with ``truth`` (as in :func:`evaluate`): ``test_psnr`` is the PSNR
    of the pooled MSE over the pixels (an estimate of the all-pixel MSE; by Jensen's
    inequality at most the mean of per-view PSNRs), ``test_ssim`` None (no images), depth and
    opacity RMSE over the pixels. Same block shape as :func:`evaluate` (no recompilation)."""
    pix = np.asarray(pixels)
    o, d = pixel_rays(camera, jnp.asarray(poses, jnp.float32), jnp.asarray(pix))
    out = render_blocks(field_fn, params, renderer, o, d, eval_chunk(camera, chunk), grid)

    def at(a):  # truth at the pixels: [V, H, W, ...] -> [P, ...]
        a = np.asarray(a)
        return a.reshape(-1, *a.shape[3:])[pix]

    def rmse(pred, key):
        return None if truth.get(key) is None else metrics.rmse(pred, at(truth[key]))

    return {
        "test_psnr": metrics.psnr(np.clip(out.color, 0, 1), at(truth["color"])),
        "test_ssim": None,
        "depth_rmse": rmse(out.depth, "depth"),
        "opacity_rmse": rmse(out.opacity, "opacity"),
        "pixels": int(pix.size),
    }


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
        ev = dict(self.eval_fn(tick.state), step=tick.step, train_seconds=tick.train_seconds)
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
    ``evaluate(params, views=0, keep_images=False, grid=None, pixels=0)`` renders the first
    ``views`` test views (0: all), or a fixed subset of ``pixels`` test pixels, and compares
    them with the test split; a skipping renderer renders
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
    field_sizing: dict = dataclasses.field(default_factory=dict)  # footprint.size_field's
    build_seconds: float = 0.0  # building the fused kernel (first use on this machine)
    loss_cfg: LossConfig | None = None  # the [loss] trained (training_loss_config)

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

    def evaluate(
        self, params, views: int = 0, keep_images: bool | int = False, grid=None, pixels: int = 0
    ) -> dict:
        """The first ``views`` test views (0: all), or with ``pixels > 0`` a fixed subset of
        that many pixels of all test views (:func:`eval_pixels`, seed 0; pooled PSNR, no
        SSIM): see :func:`evaluate` and :func:`evaluate_pixels`."""
        if grid is None:
            grid = self.eval_grid(params)
        if self.test is None:
            raise ValueError("this setup has no test split to evaluate on")
        t = self.test
        n = len(t.poses) if pixels else (views or len(t.poses))
        truth = {
            "color": t.color[:n],
            "depth": t.depth[:n] if t.depth is not None else None,
            "opacity": t.opacity[:n] if t.opacity is not None else None,
        }
        args = (self.field_fn, params, self.renderer, t.camera, t.poses[:n], truth)
        if pixels:
            subset = eval_pixels(t, pixels)
            return evaluate_pixels(*args, subset, self.cfg.eval.chunk, grid=grid)
        return evaluate(*args, self.cfg.eval.chunk, keep_images=keep_images, grid=grid)


SURFACE_DISTORTION = 0.01  # [loss] distortion = "auto" on opaque surfaces (bench_floaters)


def auto_distortion(train_split) -> float:
    """What ``[loss] distortion = "auto"`` trains on ``train_split``: ``SURFACE_DISTORTION``
    where its pixels show opaque surfaces only (``data.opaque_surfaces``;
    benchmarks/floaters.json: with random backgrounds on the solid scene it gains 1.2 dB, cuts
    the floater p99 from 0.33 to 0.058 and gives the best mesh), else 0 (on semi-transparent
    matter it pulls the weights of each ray into one cluster, which is wrong: -1.0 dB on the
    default scene); 0 for data without alpha."""
    opaque = data_lib.opaque_surfaces(data_lib.training_alphas(train_split))
    return SURFACE_DISTORTION if opaque else 0.0


def training_loss_config(cfg: Config, train_split) -> LossConfig:
    """The ``[loss]`` that ``cfg`` trains on ``train_split``: ``distortion = "auto"`` decided
    by :func:`auto_distortion`; on data without alpha the terms that need it are left out with
    a warning: such data keeps its fixed background (``random_background``'s weight goes to
    ``color``, the same colour error on that background)."""
    loss_cfg = cfg.loss
    if loss_cfg.distortion == "auto":
        loss_cfg = dataclasses.replace(loss_cfg, distortion=auto_distortion(train_split))
    if data_lib.training_alphas(train_split) is None:
        off = {k: 0.0 for k in ("random_background", "opacity") if getattr(loss_cfg, k)}
        if off:
            warnings.warn(
                f"[loss] {', '.join(off)}: the training data has no alpha (exact opacity or "
                "an alpha channel in its images); "
                "these terms are off and the colour error on the fixed background is kept",
                stacklevel=3,
            )
            color = loss_cfg.color + loss_cfg.random_background
            loss_cfg = dataclasses.replace(loss_cfg, **off, color=color)
    return loss_cfg


def setup(cfg: Config, scene, train_split, test_split=None, *, mesh: Mesh | None = None) -> Setup:
    """Resolve ``cfg`` on ``scene`` and build the renderer, field, optimiser, initial state,
    step and training rays from ``train_split`` (``camera``, ``poses``, ``color``).

    Before anything is traced it turns the persistent compilation cache on
    (``cfg.train.compile_cache``, see ``nerfvol.compile_cache``) and builds the fused
    CPU kernels if this machine has no build yet (``build_seconds``), so neither is
    counted as training time.

    With several processes (``jax.process_count() > 1``) each keeps only its share of the
    training views and the rays become one global array (see ``shard_training_rays``).
    """
    compile_cache.enable(cfg.train.compile_cache)
    build_seconds = native.prepare()
    renderer, field_cfg = resolve(cfg, scene)
    field_cfg, sizing = footprint.size_field(
        field_cfg, train_split.camera, train_split.poses, renderer.box_min, renderer.box_max
    )
    field_fn = field_lib.NeuralField(renderer.box_min, renderer.box_max)
    loss_cfg = training_loss_config(cfg, train_split)
    loss = losses.from_config(loss_cfg, hierarchical=renderer.num_fine > 0)
    alphas = data_lib.training_alphas(train_split) if "alpha" in loss.needs else None
    n_proc, proc = jax.process_count(), jax.process_index()
    if mesh is None:
        # One process: as many of the host's devices as divide the batch (the step's result
        # does not depend on the count); several processes: all of them (make_step checks).
        devs = jax.devices()
        mesh = data_mesh(devs if n_proc > 1 else devs[: math.gcd(cfg.train.batch_rays, len(devs))])
    if n_proc > 1:
        share = slice(proc, None, n_proc)
        local = rays_from_views(
            train_split.camera,
            train_split.poses[share],
            train_split.color[share],
            renderer,
            None if alphas is None else alphas[share],
        )
        data = shard_training_rays(local, mesh)
    else:
        data = pixels_from_views(
            train_split.camera, train_split.poses, train_split.color, renderer, alphas
        )
    optimizer = make_optimizer(cfg.optim, cfg.train.steps, field_cfg)
    state = init_state(cfg.train.seed, field_cfg, optimizer)
    rule = grid_rule(cfg, renderer)
    if rule is not None:  # a fresh grid: every cell occupied
        state = state._replace(
            grid=occupancy.init(renderer.box_min, renderer.box_max, cfg.sampling.grid_resolution)
        )
    step = make_step(
        field_fn, renderer, optimizer, cfg.train.batch_rays, mesh, grid_rule=rule, loss=loss
    )
    data = step.place(data)  # on the mesh once: split across its devices
    state = step.place_state(state)  # as the step takes it: its first call donates it
    return Setup(
        cfg,
        renderer,
        field_cfg,
        field_fn,
        optimizer,
        state,
        step,
        data,
        mesh,
        test_split,
        rule,
        sizing,
        build_seconds,
        loss_cfg,
    )
