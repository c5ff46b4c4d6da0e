"""Throughput of nerfvol.composite against a baseline and two measured ceilings, one process.

Samples/s (rays * n / time) of the jitted kernel, forward and forward+backward (grad of
sum(color) w.r.t. sigma and color), for n = 64 and 256 samples on 2^16 float32 rays, both
rules (the fused CPU kernel, nerfvol.native) and the pure-JAX kernel (rule "constant"),
against, on the same inputs:

- **baseline**: jaxnerf's classic formulation (``alpha = 1 - exp(-sigma delta)`` with a 1e10
  last delta, ``T = exclusive cumprod(1 - alpha + 1e-10)``), what a user would otherwise run;
- **ceiling (a), memory read bandwidth**: a plain reduction over the same bytes (t, sigma,
  colour each summed), the time any kernel needs just to read its inputs;
- **ceiling (b), irreducible compute**: the kernel's cumulative sum and its two
  exponentials alone, on the same arrays (``exp(-cumsum(tau))``, ``expm1(-tau)``, reduced per
  ray so that nothing else is written), with the faster of XLA's ``cumsum`` and
  nerfvol's blocked prefix sum.  fwd+bwd: the gradient of that function.

plus a breakdown of where the kernel's time goes (each stage alone, same arrays).
Every function is jitted and timed by ``harness.time_variants`` (warm, ``block_until_ready``,
rounds interleaved so load drift hits every variant alike, the minimum over rounds); the
metadata block records the load average before and after.  Writes benchmarks/composite.json,
benchmarks/composite.md (scripts/report.py) and benchmarks/composite.png.

    python scripts/bench_composite.py            # 2^16 rays, n = 64 and 256, 7 rounds
    python scripts/bench_composite.py --quick    # 2^10 rays, n = 16, 1 round, no profile
"""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path

import harness
import jax
import jax.numpy as jnp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nerfvol import native  # noqa: E402
from nerfvol.composite import composite  # noqa: E402
from nerfvol.numerics import cumsum, depth_factor, fold_reduce, weighted_sum  # noqa: E402


def classic_nerf(t, sigma, color):
    """jaxnerf / NeRF 2020 raw2outputs: cumprod with an epsilon and a 1e10 last interval."""
    z = t[..., :-1]
    delta = jnp.concatenate(
        [z[..., 1:] - z[..., :-1], jnp.full(z.shape[:-1] + (1,), 1e10, z.dtype)], -1
    )
    alpha = 1.0 - jnp.exp(-sigma * delta)
    trans = jnp.cumprod(1.0 - alpha + 1e-10, axis=-1)
    trans = jnp.concatenate([jnp.ones(trans.shape[:-1] + (1,), trans.dtype), trans[..., :-1]], -1)
    w = alpha * trans
    rgb = jnp.sum(w[..., None] * color, -2)
    depth = jnp.sum(w * z, -1)
    acc = jnp.sum(w, -1)
    return rgb, depth, acc


def ours(t, sigma, color):
    """What the renderer and training call."""
    out = composite(t, sigma, color, depth_when_empty="zero", validate=False)
    return out.color, out.depth, out.opacity


def ours_pure_jax(t, sigma, color):
    """The same call traced with the pure-JAX kernel (what non-CPU platforms run, and the
    fallback where the fused kernel cannot be built)."""
    with native.disabled():
        return ours(t, sigma, color)


def ours_linear(t, sigma, color):
    """Rule "linear" on per-fencepost inputs (``sigma [..., n + 1]``, ``color [..., n + 1, C]``,
    built before timing by :func:`fencepost_inputs`)."""
    out = composite(t, sigma, color, rule="linear", depth_when_empty="zero", validate=False)
    return out.color, out.depth, out.opacity


def fencepost_inputs(t, sigma, color):
    """Per-fencepost inputs for rule "linear": the last sample repeated at the far fencepost."""
    sigma = jnp.concatenate([sigma, sigma[..., -1:]], -1)
    color = jnp.concatenate([color, color[..., -1:, :]], -2)
    return t, sigma, color


def ceiling_memory_read(t, sigma, color):
    """Ceiling (a): one plain reduction over each input array (reads every byte once)."""
    return jnp.sum(t, -1), jnp.sum(sigma, -1), jnp.sum(color.reshape(color.shape[0], -1), -1)


def _irreducible(method):
    def fn(t, sigma, color):
        del t, color
        trans = jnp.exp(-cumsum(sigma, axis=-1, method=method, exclusive=True))
        alpha = -jnp.expm1(-sigma)
        return (fold_reduce(trans * alpha),)

    fn.__name__ = f"irreducible_{method}"
    return fn


# --- stages of the kernel alone (the breakdown) ------------------------------------------


def stage_intervals(t, sigma, color):
    """delta, tau, alpha and the depth moment (elementwise), reduced per ray."""
    delta = t[..., 1:] - t[..., :-1]
    delta = jnp.where(delta >= 0, delta, 0)
    tau = sigma * delta
    alpha = -jnp.expm1(-jnp.minimum(tau, 104.0))
    q = t[..., :-1] * alpha + delta * depth_factor(tau, alpha)
    return (fold_reduce(q + alpha),)


def stage_prefix_xla(t, sigma, color):
    return (fold_reduce(jnp.exp(-cumsum(sigma, method="xla", exclusive=True))),)


def stage_prefix_blocked(t, sigma, color):
    return (fold_reduce(jnp.exp(-cumsum(sigma, method="blocked", exclusive=True))),)


def stage_color_sum_axis(t, sigma, color):
    """sum_i w_i c_i as a reduction over the sample axis (what the baseline does)."""
    return (jnp.sum(sigma[..., None] * color, -2),)


def stage_color_sum_einsum(t, sigma, color):
    """sum_i w_i c_i as one contraction (a batched matrix-vector product)."""
    hi = jax.lax.Precision.HIGHEST
    return (jnp.einsum("...n,...nc->...c", sigma, color, precision=hi),)


def stage_color_sum_fold(t, sigma, color):
    """sum_i w_i c_i as a pairwise fold over the flat products (what the kernel does)."""
    return (weighted_sum(sigma, color),)


FORWARD = {
    "ours": ours,
    "ours_linear": ours_linear,
    "ours_pure_jax": ours_pure_jax,
    "baseline_classic": classic_nerf,
    "ceiling_memory_read": ceiling_memory_read,
    "ceiling_compute_xla_cumsum": _irreducible("xla"),
    "ceiling_compute_blocked_cumsum": _irreducible("blocked"),
}
STAGES = {
    "intervals_alpha_depth_moment": stage_intervals,
    "prefix_sum_and_exp_xla": stage_prefix_xla,
    "prefix_sum_and_exp_blocked": stage_prefix_blocked,
    "color_sum_over_axis": stage_color_sum_axis,
    "color_sum_einsum": stage_color_sum_einsum,
    "color_sum_fold": stage_color_sum_fold,
}
BACKWARD = [
    "ours",
    "ours_linear",
    "ours_pure_jax",
    "baseline_classic",
    "ceiling_compute_blocked_cumsum",
]


def fwdbwd(fn):
    def loss(sigma, color, t):
        return jnp.sum(fn(t, sigma, color)[0])

    return jax.grad(loss, argnums=(0, 1))


def timed(fns, args, repeats):
    """Seconds per call of each jitted fn on its args (harness.time_variants)."""
    calls = {k: functools.partial(fn, *a) for k, (fn, a) in enumerate(zip(fns, args, strict=True))}
    times = harness.time_variants(calls, repeats)
    return [times[k] for k in range(len(fns))]


def make_inputs(rays, n, key=0):
    k1, k2, k3 = jax.random.split(jax.random.key(key), 3)
    gaps = jax.random.uniform(k1, (rays, n), jnp.float32, 0.5, 1.5) * (4.0 / n)
    t = jnp.concatenate([jnp.full((rays, 1), 2.0), 2.0 + jnp.cumsum(gaps, -1)], -1)
    sigma = jax.nn.softplus(jax.random.normal(k2, (rays, n)) * 2.0)
    color = jax.random.uniform(k3, (rays, n, 3))
    return t, sigma, color


def bench(rays, n, repeats, profile=True):
    args = make_inputs(rays, n)
    samples = rays * n
    names = list(FORWARD) + list(STAGES)
    fns = [jax.jit(f) for f in list(FORWARD.values()) + list(STAGES.values())]
    linear_args = jax.block_until_ready(fencepost_inputs(*args))
    fargs = [linear_args if k == "ours_linear" else args for k in names]
    fwd = dict(zip(names, timed(fns, fargs, repeats), strict=True))
    bfns = [jax.jit(fwdbwd(FORWARD[k])) for k in BACKWARD]
    bargs = [
        (a[1], a[2], a[0]) for a in (linear_args if k == "ours_linear" else args for k in BACKWARD)
    ]
    bwd = dict(zip(BACKWARD, timed(bfns, bargs, repeats), strict=True))
    nbytes = sum(a.size * a.dtype.itemsize for a in args)
    compute_fwd = min(fwd["ceiling_compute_xla_cumsum"], fwd["ceiling_compute_blocked_cumsum"])
    base = fwd["baseline_classic"]
    row = {
        "n": n,
        "rays": rays,
        "samples_per_s_fwd": samples / fwd["ours"],
        "samples_per_s_fwdbwd": samples / bwd["ours"],
        "linear_samples_per_s_fwd": samples / fwd["ours_linear"],
        "linear_samples_per_s_fwdbwd": samples / bwd["ours_linear"],
        "baseline_classic_samples_per_s_fwd": samples / base,
        "baseline_classic_samples_per_s_fwdbwd": samples / bwd["baseline_classic"],
        "speedup_vs_baseline_classic_fwd": base / fwd["ours"],
        "speedup_vs_baseline_classic_fwdbwd": bwd["baseline_classic"] / bwd["ours"],
        "linear_speedup_vs_baseline_classic_fwd": base / fwd["ours_linear"],
        "linear_speedup_vs_baseline_classic_fwdbwd": bwd["baseline_classic"] / bwd["ours_linear"],
        "pure_jax_speedup_vs_baseline_classic_fwd": base / fwd["ours_pure_jax"],
        "pure_jax_speedup_vs_baseline_classic_fwdbwd": bwd["baseline_classic"]
        / bwd["ours_pure_jax"],
        "fraction_of_ceiling_compute_fwd": compute_fwd / fwd["ours"],
        "fraction_of_ceiling_compute_fwdbwd": bwd["ceiling_compute_blocked_cumsum"] / bwd["ours"],
        "fraction_of_ceiling_memory_read_fwd": fwd["ceiling_memory_read"] / fwd["ours"],
        "ceiling_memory_read_GB_per_s": nbytes / fwd["ceiling_memory_read"] / 1e9,
        "ours_GB_per_s_fwd": nbytes / fwd["ours"] / 1e9,
        "times_fwd_s": fwd,
        "times_fwdbwd_s": bwd,
    }
    if profile:
        row["profile_fwd_ms"] = xla_profile(jax.jit(ours), args)
        row["profile_fwd_pure_jax_ms"] = xla_profile(jax.jit(ours_pure_jax), args)
        row["profile_fwdbwd_ms"] = xla_profile(jax.jit(fwdbwd(ours)), (args[1], args[2], args[0]))
    return row


def xla_profile(fn, args, calls=3, top=8):
    """Where a jitted function's time goes: ms per call of its costliest XLA operations
    (fusions), from a profiler trace; each name is annotated with the operations it fuses.
    Empty if the profiler is unavailable."""
    import collections
    import gzip
    import re
    import tempfile

    try:
        jax.block_until_ready(fn(*args))
        with tempfile.TemporaryDirectory() as d:
            with jax.profiler.trace(d, create_perfetto_trace=True):
                for _ in range(calls):
                    jax.block_until_ready(fn(*args))
            trace = json.load(gzip.open(next(Path(d).rglob("*.json.gz"))))
        hlo = fn.lower(*args).compile().as_text()
    except Exception as e:  # the profile is a breakdown, not a result: never fail the run
        return {"unavailable": repr(e)}
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    total = collections.Counter()
    for e in events:
        if e.get("ph") == "X" and not re.match(r"[$A-Z]", e["name"]) and "::" not in e["name"]:
            total[e["name"]] += e["dur"] / 1e3 / calls
    out = {}
    for name, ms in total.most_common(top):
        m = re.search(rf"%{re.escape(name)} = [^\n]*?calls=%([\w.\-]+)", hlo)
        ops = ""
        if m:
            body = hlo[hlo.index(f"%{m.group(1)} ") :].split("\n}\n", 1)[0]
            kinds = re.findall(r"= \S+ ([a-z][\w\-]*)\(", body)
            skip = {"parameter", "constant", "broadcast", "bitcast"}
            ops = " (" + ", ".join(sorted({k for k in kinds if k not in skip})) + ")"
        out[name + ops] = round(ms, 2)
    return out


def write_png(per_n, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [
        ("ours", "ours (constant)"),
        ("ours_linear", "ours (linear)"),
        ("ours_pure_jax", "ours, pure JAX (constant)"),
        ("baseline_classic", "baseline: classic"),
        ("ceiling_compute_blocked_cumsum", "ceiling: cumsum + exps"),
        ("ceiling_memory_read", "ceiling: memory read"),
    ]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, which in zip(axes, ("times_fwd_s", "times_fwdbwd_s"), strict=True):
        width = 0.8 / len(keys)
        for j, (k, label) in enumerate(keys):
            xs, ys = [], []
            for i, r in enumerate(per_n.values()):
                if k in r[which]:
                    xs.append(i + j * width)
                    ys.append(r["n"] * r["rays"] / r[which][k] / 1e6)
            ax.bar(xs, ys, width, label=label)
        ax.set_xticks([i + 0.4 - width / 2 for i in range(len(per_n))])
        ax.set_xticklabels([f"n = {r['n']}" for r in per_n.values()])
        ax.set_ylabel("Msamples/s")
        ax.set_title("forward" if which == "times_fwd_s" else "forward + backward")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = harness.parser(__doc__)
    ap.add_argument("--rays", type=int, default=2**16)
    ap.add_argument("--ns", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--repeats", type=int, default=7, help="interleaved timing rounds")
    a = ap.parse_args(argv)
    if a.quick:
        a.rays, a.ns, a.repeats = 2**10, [16], 1
    run = harness.begin("composite", a)
    per_n = {str(n): bench(a.rays, n, a.repeats, profile=not a.quick) for n in a.ns}
    head = per_n[str(a.ns[0])]
    keys = [
        "samples_per_s_fwd",
        "samples_per_s_fwdbwd",
        "speedup_vs_baseline_classic_fwd",
        "speedup_vs_baseline_classic_fwdbwd",
        "fraction_of_ceiling_compute_fwd",
        "fraction_of_ceiling_memory_read_fwd",
    ]
    result = {
        "settings": {"dtype": "float32", "repeats": a.repeats, "rays": a.rays, "ns": a.ns},
        **{k: head[k] for k in keys},
        "headline_n": a.ns[0],
        "per_n": per_n,
    }
    harness.write(run, result, timing=harness.timing_note(a.repeats))
    write_png(per_n, run.out / "composite.png")
    return result


if __name__ == "__main__":
    main()
