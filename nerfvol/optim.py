"""The field's optimiser: Adam with global-norm clipping, the grid tables on their own settings
and, on the CPU, updated by a one-pass kernel.

``nerfvol.train.make_optimizer`` builds it for a field whose encoding trains tables
(``Encoding.table_optim``). It is optax's ``chain(clip_by_global_norm, multi_transform(
{grid: adam, mlp: adam}))`` written out, for one reason: a training step can then update the
parameters itself (:meth:`FieldAdam.apply`) instead of optax's ``update`` returning a full
``updates`` tree that ``apply_updates`` adds back. For the tables that is one pass of
``nerfvol.native.fused_adam`` over the table, in place (read the gradient, the parameter and
both moments once, write the three once), where XLA's CPU backend runs several fused loops
that read the moments and the gradient back (``benchmarks/hashgrid.json``: the optimiser
update of 16-level 2^19-row tables). The arithmetic is optax's, operation for operation
(:func:`_adam`), the state is one count and the two moments (``FieldAdamState``), and
``update`` keeps optax's interface (``optax.chain`` and friends accept it).

Lazy (row-sparse) Adam was measured and not taken: a table row is 2 features (8 bytes) and a
hashed level's touched rows are spread uniformly, so one training batch touches 40 % of a
16-level 2^19 table's rows but 87 % of its 64-byte cache lines (``benchmarks/hashgrid.json``); skipping
the untouched rows saves arithmetic, not the memory traffic that sets the update's cost, and
it would change the optimiser (untouched rows' momentum stops moving them).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax.sharding import PartitionSpec

from nerfvol import native


def clip_factor(grads, max_norm: float) -> jax.Array:
    """``min(1, max_norm / global_norm(grads))`` (1 where the norm is 0): the factor that
    global-norm clipping multiplies every gradient by."""
    norm = optax.tree.norm(grads)
    return jnp.minimum(1.0, max_norm / jnp.maximum(norm, jnp.finfo(norm.dtype).tiny))


def clip_by_global_norm(max_norm: float) -> optax.GradientTransformation:
    """``optax.clip_by_global_norm`` as one scalar factor: every gradient times
    :func:`clip_factor`. optax selects between ``g`` and ``(g / norm) * max_norm``; that
    division has two consumers in Adam (both moments), so XLA's CPU backend writes the
    clipped gradient out as a whole array before Adam reads it back: at 16 levels of 2^19
    rows one more 42 MB round trip a step. The same result where clipping does not trigger
    (times exactly 1); where it does, within a rounding of optax's."""

    def update(updates, state, params=None):
        del params
        factor = clip_factor(updates, max_norm)
        return jax.tree_util.tree_map(lambda g: g * factor.astype(g.dtype), updates), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


class FieldAdamState(NamedTuple):
    count: jax.Array  # int32 []: steps taken
    mu: Any  # first moments, shaped like the parameters
    nu: Any  # second moments


class Group(NamedTuple):
    """Adam settings of a group of leaves: learning-rate schedule (of the step count) and
    epsilon."""

    schedule: Callable[[jax.Array], jax.Array]
    eps: float


class FieldAdam(NamedTuple):
    """``init(params)``, ``update(grads, state, params) -> (updates, state)`` (optax's
    interface) and ``apply(grads, state, params) -> (params, state)``: the same step with
    the parameters updated in it (the tables by the one-pass kernel where it is built).
    ``from_optax(opt_state, params)``: the state of optax's ``chain(..., multi_transform(
    {group: adam}))`` over the same groups (what ``optim.update = "optax"`` trains, and what
    nerfvol's checkpoints held before) as this optimiser's, the same moments and count."""

    init: Callable
    update: Callable
    apply: Callable
    from_optax: Callable
    apply_split: Callable  # (grads, state, params, mesh, axis): apply, moments split (below)


# Moments of fewer entries than this (a width-64 MLP's) stay whole on each device. Splitting
# costs no step time that shows (interleaved, one process, 2026-12-24: default config on 2
# devices 7.8-8.1 ms split, 8.1 ms whole; bricks on 4, 36.7 ms split, 36.3 ms whole).
SPLIT_MIN_SIZE = 1 << 13


def moment_specs(params, size: int, axis: str):
    """Per leaf of ``params``: ``PartitionSpec(axis)`` where its moments are split over the
    ``size`` devices of a mesh axis (at least ``SPLIT_MIN_SIZE`` entries and a first dimension
    that divides by ``size``: the grid tables), else ``PartitionSpec()`` (whole on each)."""

    def spec(p):
        split = size > 1 and p.ndim >= 1 and p.size >= SPLIT_MIN_SIZE and p.shape[0] % size == 0
        return PartitionSpec(axis) if split else PartitionSpec()

    return jax.tree_util.tree_map(spec, params)


def field_adam(
    groups: dict[str, Group],
    label: Callable[[Any], str],
    *,
    b1: float,
    b2: float,
    grad_clip: float,
    fused: frozenset[str] = frozenset(),
) -> FieldAdam:
    """Adam over a parameter tree whose leaves fall into ``groups`` (``label(path)`` names a
    leaf's group, from its ``jax.tree_util`` key path), with global-norm clipping at
    ``grad_clip`` over all of them (0: none). Leaves of the groups named in ``fused`` are
    updated by ``nerfvol.native.fused_adam`` in ``apply`` when the kernel is in use (float32
    and float64 leaves; the pure-JAX update elsewhere, with the same results)."""
    unknown = set(fused) - set(groups)
    if unknown:
        raise ValueError(f"field_adam: fused names unknown groups {sorted(unknown)}")

    def init(params):
        def zeros():  # a tree of its own for each moment: the step donates both
            return jax.tree_util.tree_map(jnp.zeros_like, params)

        return FieldAdamState(jnp.zeros([], jnp.int32), zeros(), zeros())

    def scalars(grads, state):
        """Per group: (clip factor, step = -learning rate, 1 - b1^t, 1 - b2^t)."""
        clip = clip_factor(grads, grad_clip) if grad_clip > 0 else jnp.asarray(1.0)
        t = optax.safe_increment(state.count)
        bc1, bc2 = 1 - b1**t, 1 - b2**t  # as optax computes them (float32)
        return {name: (clip, -1 * g.schedule(state.count), bc1, bc2) for name, g in groups.items()}

    def leaves(tree, state):
        flat, treedef = jax.tree_util.tree_flatten_with_path(tree)
        labels = [label(path) for path, _ in flat]
        unknown = sorted(set(labels) - set(groups))
        if unknown:
            raise ValueError(f"field_adam: leaves labelled {unknown}; groups are {sorted(groups)}")
        mus, nus = (treedef.flatten_up_to(t) for t in (state.mu, state.nu))
        return treedef, labels, [x for _, x in flat], mus, nus

    def step(grads, state, params, in_place: bool, sc=None):
        sc = scalars(grads, state) if sc is None else sc
        treedef, labels, gs, mus, nus = leaves(grads, state)
        ps = treedef.flatten_up_to(params) if params is not None else [None] * len(gs)
        new_p, new_m, new_v = [], [], []
        kernel = in_place and bool(fused) and native.enabled()
        for name, g, p, m, v in zip(labels, gs, ps, mus, nus, strict=True):
            clip, lr_step, bc1, bc2 = sc[name]
            eps = groups[name].eps
            if kernel and name in fused and g.dtype in (jnp.float32, jnp.float64):
                s = jnp.stack([clip, lr_step, bc1, bc2]).astype(g.dtype)
                p, m, v = native.fused_adam(p, m, v, g, s, b1=b1, b2=b2, eps=eps)
            else:
                u, m, v = _adam(g, m, v, clip, lr_step, bc1, bc2, b1=b1, b2=b2, eps=eps)
                p = optax.apply_updates(p, u) if in_place else u
            new_p.append(p)
            new_m.append(m)
            new_v.append(v)
        new_p, new_m, new_v = (
            jax.tree_util.tree_unflatten(treedef, x) for x in (new_p, new_m, new_v)
        )
        return new_p, FieldAdamState(optax.safe_increment(state.count), new_m, new_v)

    def update(grads, state, params=None):
        return step(grads, state, params, in_place=False)

    def apply(grads, state, params):
        return step(grads, state, params, in_place=True)

    def apply_split(grads, state, params, mesh, axis: str):
        return _apply_split(step, scalars(grads, state), grads, state, params, mesh, axis)

    return FieldAdam(init, update, apply, functools.partial(_from_optax, label), apply_split)


def _apply_split(step, sc, grads, state, params, mesh, axis: str):
    """:attr:`FieldAdam.apply_split`: ``apply`` with the moments split over ``axis`` of
    ``mesh`` (ZeRO's first stage). Each device updates its own rows of the tables' moments and
    parameters (``shard_map``: the kernel on its share), the parameters then gathered whole;
    the clipping factor and the schedule (``sc``) come from the whole gradient. The same
    arithmetic row for row, so the same results as ``apply``; each device holds 1/size of
    the tables' moments."""
    specs = moment_specs(params, mesh.shape[axis], axis)

    def local(g, m, v, p, sc):
        return step(g, FieldAdamState(state.count, m, v), p, True, sc)

    return jax.shard_map(
        local, mesh=mesh, in_specs=(specs, specs, specs, specs, PartitionSpec()),
        out_specs=(specs, FieldAdamState(PartitionSpec(), specs, specs)), check_vma=False,
    )(grads, state.mu, state.nu, params, sc)  # fmt: skip


def _from_optax(label, opt_state, params) -> FieldAdamState:
    """:attr:`FieldAdam.from_optax`: ``label`` the optimiser's leaf labelling."""
    # The chain's last state is multi_transform's; each group's Adam state holds its own
    # leaves only (the others are empty MaskedNodes), in the parameters' order.
    adams = {k: s.inner_state[0] for k, s in opt_state[-1].inner_states.items()}
    own = {k: [iter(jax.tree_util.tree_leaves(a.mu)), iter(jax.tree_util.tree_leaves(a.nu))]
           for k, a in adams.items()}  # fmt: skip
    flat, treedef = jax.tree_util.tree_flatten_with_path(params)
    mus = [next(own[label(path)][0]) for path, _ in flat]
    nus = [next(own[label(path)][1]) for path, _ in flat]
    counts = {int(a.count) for a in adams.values()}
    if len(counts) != 1:
        raise ValueError(f"from_optax: the groups' Adam counts differ: {sorted(counts)}")
    unflat = functools.partial(jax.tree_util.tree_unflatten, treedef)
    return FieldAdamState(next(iter(adams.values())).count, unflat(mus), unflat(nus))


def _adam(g, m, v, clip, step, bc1, bc2, *, b1, b2, eps):
    """One leaf's Adam step in optax's order of operations: ``(update, m, v)``."""
    g = g * clip.astype(g.dtype)
    m = (1 - b1) * g + b1 * m
    v = (1 - b2) * (g**2) + b2 * v
    u = (m / bc1.astype(m.dtype)) / (jnp.sqrt(v / bc2.astype(v.dtype)) + eps)
    return jnp.asarray(step, dtype=g.dtype) * u, m, v
