"""Throughput of nerfvol.composite against baselines measured in the same run.

Measures samples/s (rays * n / time) of the jitted kernel, forward and forward+backward
(grad of sum(color) w.r.t. sigma and color), for n = 64 and 256 samples on 2^16 float32
rays, against, on the same inputs:

(a) the classic NeRF formulation (alpha = 1 - exp(-sigma delta) with a 1e10 last delta,
    T = exclusive cumprod(1 - alpha + 1e-10)), and
(b) a memory-bound "roofline" operation reading the same arrays (t, sigma, color) once and
    writing a [rays, 3] result: a single fused reduction, the speed of light for any kernel
    that must read its inputs.

Every function is jitted, warmed up, timed with block_until_ready, median of repeats.
Writes benchmarks/composite.json and benchmarks/composite.md.

    python scripts/bench_composite.py [--rays 65536] [--repeats 7]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol.composite import composite

ROOT = Path(__file__).resolve().parents[1]


def classic_nerf(t, sigma, color):
    """NeRF's raw2outputs (2020): cumprod with an epsilon and a 1e10 last interval."""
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
    out = composite(t, sigma, color)
    return out.color, out.depth, out.opacity


def roofline(t, sigma, color):
    """Reads t, sigma and color once, writes [rays, 3] and two [rays]: memory-bound."""
    rgb = jnp.sum(sigma[..., None] * color, -2)
    return rgb, jnp.sum(t, -1), jnp.sum(sigma, -1)


def fwdbwd(fn):
    def loss(sigma, color, t):
        return jnp.sum(fn(t, sigma, color)[0])

    return jax.grad(loss, argnums=(0, 1))


def timeit_interleaved(fns, args, repeats):
    """Median seconds per call of each jitted fn, timed round-robin so load drift hits all."""
    for fn, a in zip(fns, args, strict=True):
        jax.block_until_ready(fn(*a))  # compile + warm up
        jax.block_until_ready(fn(*a))
    times = [[] for _ in fns]
    for _ in range(repeats):
        for k, (fn, a) in enumerate(zip(fns, args, strict=True)):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*a))
            times[k].append(time.perf_counter() - t0)
    return [float(np.median(t)) for t in times]


def make_inputs(rays, n, key=0):
    k1, k2, k3 = jax.random.split(jax.random.key(key), 3)
    gaps = jax.random.uniform(k1, (rays, n), jnp.float32, 0.5, 1.5) * (4.0 / n)
    t = jnp.concatenate([jnp.full((rays, 1), 2.0), 2.0 + jnp.cumsum(gaps, -1)], -1)
    sigma = jax.nn.softplus(jax.random.normal(k2, (rays, n)) * 2.0)
    color = jax.random.uniform(k3, (rays, n, 3))
    return t, sigma, color


def bench(rays, n, repeats):
    args = make_inputs(rays, n)
    samples = rays * n
    names = ["ours", "classic", "roofline"]
    impls = [ours, classic_nerf, roofline]
    fwd = timeit_interleaved([jax.jit(f) for f in impls], [args] * 3, repeats)
    grad_args = (args[1], args[2], args[0])
    bwd = timeit_interleaved([jax.jit(fwdbwd(f)) for f in impls], [grad_args] * 3, repeats)
    res = {f"{k}_fwd_s": v for k, v in zip(names, fwd, strict=True)}
    res |= {f"{k}_fwdbwd_s": v for k, v in zip(names, bwd, strict=True)}
    nbytes = sum(a.size * a.dtype.itemsize for a in args) + rays * 5 * 4
    return {
        "n": n,
        "rays": rays,
        "samples_per_s_fwd": samples / res["ours_fwd_s"],
        "samples_per_s_fwdbwd": samples / res["ours_fwdbwd_s"],
        "classic_samples_per_s_fwd": samples / res["classic_fwd_s"],
        "classic_samples_per_s_fwdbwd": samples / res["classic_fwdbwd_s"],
        "ratio_vs_classic_fwd": res["classic_fwd_s"] / res["ours_fwd_s"],
        "ratio_vs_classic_fwdbwd": res["classic_fwdbwd_s"] / res["ours_fwdbwd_s"],
        "fraction_of_copy_bandwidth": res["roofline_fwd_s"] / res["ours_fwd_s"],
        "fraction_of_copy_bandwidth_fwdbwd": res["roofline_fwdbwd_s"] / res["ours_fwdbwd_s"],
        "roofline_GB_per_s_fwd": nbytes / res["roofline_fwd_s"] / 1e9,
        "times_s": res,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rays", type=int, default=2**16)
    ap.add_argument("--ns", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks")
    a = ap.parse_args()
    per_n = {str(n): bench(a.rays, n, a.repeats) for n in a.ns}
    head = per_n[str(a.ns[0])]
    keys = [
        "samples_per_s_fwd",
        "samples_per_s_fwdbwd",
        "ratio_vs_classic_fwd",
        "ratio_vs_classic_fwdbwd",
        "fraction_of_copy_bandwidth",
    ]
    result = {
        **{k: head[k] for k in keys},
        "headline_n": a.ns[0],
        "per_n": per_n,
        "machine": {
            "device": str(jax.devices()[0]),
            "cpu_count": __import__("os").cpu_count(),
            "platform": platform.platform(),
            "jax": jax.__version__,
            "dtype": "float32",
            "load_average_1min_at_end": __import__("os").getloadavg()[0],
        },
    }
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "composite.json").write_text(json.dumps(result, indent=2) + "\n")
    rows = [
        "| n | rays | ours fwd (Msamples/s) | ours fwd+bwd | classic fwd | classic fwd+bwd "
        "| ratio fwd | ratio fwd+bwd | fraction of roofline fwd | fwd+bwd |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in per_n.values():
        rows.append(
            f"| {r['n']} | {r['rays']} | {r['samples_per_s_fwd'] / 1e6:.1f} "
            f"| {r['samples_per_s_fwdbwd'] / 1e6:.1f} | {r['classic_samples_per_s_fwd'] / 1e6:.1f} "
            f"| {r['classic_samples_per_s_fwdbwd'] / 1e6:.1f} | {r['ratio_vs_classic_fwd']:.2f} "
            f"| {r['ratio_vs_classic_fwdbwd']:.2f} | {r['fraction_of_copy_bandwidth']:.2f} "
            f"| {r['fraction_of_copy_bandwidth_fwdbwd']:.2f} |"
        )
    load = result["machine"]["load_average_1min_at_end"]
    notes = [
        "# composite benchmark",
        "",
        f"`python scripts/bench_composite.py` on {result['machine']['device']}, "
        f"{result['machine']['cpu_count']} cores, jax {jax.__version__}, float32, "
        f"{a.rays} rays; median of {a.repeats} interleaved repeats, jitted, warm, "
        f"`block_until_ready`. 1-min load average at the end: {load:.1f}.",
        "",
        "- *classic*: NeRF 2020 `raw2outputs` (1e10 last delta, exclusive "
        "`cumprod(1 - alpha + 1e-10)`), same inputs, same outputs (colour, depth, opacity).",
        "- *roofline*: one fused reduction reading t, sigma, colour once (memory-bound); "
        "*fraction* = roofline time / our time. fwd+bwd: grad of sum(colour) w.r.t. sigma, "
        "colour for every column.",
        "",
        *rows,
        "",
        "What limits it: per sample the kernel evaluates two transcendentals (exp of the "
        "cumulative optical depth and expm1 of the interval's), where the classic one has "
        "one, and a log-depth cumulative sum that XLA on the CPU runs as several passes "
        "over the data, so it is compute/pass-bound rather than at the single-pass "
        "roofline; its backward is a second scan plus re-reads, hence the lower fwd+bwd "
        "fraction. The tree-shaped cumulative sum is kept on purpose (accuracy, see "
        "nerfvol/numerics.py). Ratios near 1 are within the noise of a shared 2-core "
        "machine: rerun on an idle machine before reading more than +-15% into them.",
    ]
    (a.out / "composite.md").write_text("\n".join(notes) + "\n")
    print("\n".join(rows))
    return result, rows


if __name__ == "__main__":
    main()
