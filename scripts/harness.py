"""One harness for every benchmark: metadata, timing, training curves, writing.

A benchmark script is a measurement between ``begin`` and ``write``::

    import harness  # scripts/ is on sys.path when a script runs

    def main(argv=None):
        ap = harness.parser(__doc__)            # --quick and --out, nothing else
        ap.add_argument("--rays", type=int, default=2**16)
        args = ap.parse_args(argv)
        run = harness.begin("composite", args)  # load average before, start time, command
        times = harness.time_variants({"ours": partial(f, x), "baseline": partial(g, x)}, 7)
        harness.write(run, {"per_n": ...}, timing=harness.timing_note(7))

``write`` puts ``{"meta": <the metadata block>, **result}`` in ``<out>/<name>.json`` and, where
``scripts/report.py`` has a ``MARKDOWN[name]`` function, ``<out>/<name>.md`` from that json:
report.py is the only formatter (README tables and benchmarks/*.md alike). Plots stay with
their script. ``--quick`` is a smoke run of seconds that writes to a fresh temporary folder
(or ``--out``), never to benchmarks/; tests/test_benchmarks.py runs every script's quick mode.

**Metadata** (``META_FIELDS``, one schema for every json, checked by ``check_meta``): CPU model
and core count, platform, python / jax / jaxlib versions, devices, the compositing kernel in
use (``nerfvol.native``), the persistent compilation cache's hits, the 1/5/15-minute load
average before and after, git commit, date, wall seconds, the command and how times were taken. A field a run did not record is null and
named in ``not_recorded`` (only files migrated from before this schema have any).

**Timing** (``time_variants``): every variant is warmed up (compiled) first, then timed in
interleaved rounds, each round calling every variant once (in an order rotated each round),
each call synchronised with ``jax.block_until_ready``. The statistic is the **minimum over
rounds**: on a shared machine other work only ever adds time, so the minimum is the estimate
least moved by load (the median still moves with it), and interleaving makes a change of load
during the run hit every variant alike, so ratios between variants measured in the same call
are what to quote. Variants are zero-argument callables; jit them yourself
(``functools.partial(jax.jit(f), *args)``); a training step that donates its state is wrapped
by ``stepper(step, state, data)``, which carries the state on from call to call.

**Training curves** (``train_curve``): one configuration trained through ``train.setup`` (the
main job's path) for a budget in steps or in seconds, evaluated every ``eval_every_s`` seconds
of training on the config's periodic views and finally on ``eval.num_views`` (0: all); a
quick run adds ``quick_data_overrides()`` (16 x 16 views). Times (time to a PSNR, PSNR at a time) are training seconds counted from the first step, compilation included
(what a user waits); ``compile_seconds`` beside them is ``train.fit``'s (the first step's time
less a warm step's), evaluation time is excluded. ``train.setup`` turns the persistent
compilation cache on (``nerfvol.compile_cache``; off with ``NERFVOL_COMPILE_CACHE=0``), so a
rerun's "compile" is mostly a cache load: the block's ``compile_cache`` says what it served.

**Adding a benchmark** takes two files: ``scripts/bench_<name>.py`` (the shape above, with a
``--quick`` mode of seconds) and one ``MARKDOWN`` function in ``scripts/report.py`` (plus a
``TABLES`` function if the README shows a table of it). tests/test_benchmarks.py finds the
script by its name and runs its quick mode.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, NamedTuple

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
SCHEMA = 1

META_FIELDS = {  # field -> what it holds; every json's "meta" has exactly these keys
    "schema": "version of this block",
    "benchmark": "the name: the file is benchmarks/<benchmark>.json",
    "command": "the command line that wrote the file",
    "quick": "true for a --quick smoke run",
    "date": "UTC time of the start, ISO 8601",
    "git_commit": "HEAD at the start, '-dirty' appended if tracked files had changes",
    "wall_seconds": "the whole run, start to write",
    "load_average_before": "[1, 5, 15]-minute load average at the start",
    "load_average_after": "[1, 5, 15]-minute load average at the end",
    "cpu_model": "/proc/cpuinfo's model name (else platform.processor())",
    "cpu_count": "os.cpu_count()",
    "platform": "platform.platform()",
    "python": "python version",
    "jax": "jax version",
    "jaxlib": "jaxlib version",
    "devices": "jax backend, device count and kind, nerfvol.devices.describe() as host",
    "composite_kernel": "nerfvol.native.status() less its path: mode, in_use, error if any",
    "compile_cache": "nerfvol.compile_cache.describe() at the end: folder, hits and misses",
    "timing": "how times were taken (statistic, rounds); null where the harness took none",
    "not_recorded": "fields left null because the run did not record them (else [])",
}
NULLABLE_IN_FRESH_RUNS = {"git_commit", "timing"}  # no git checkout; nothing timed


# ----------------------------------------------------------------------------- metadata


def _git_commit() -> str | None:
    try:
        git = ["git", "-C", str(ROOT)]
        head = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True)
        dirty = subprocess.run([*git, "status", "--porcelain", "-uno"], capture_output=True)
    except OSError:
        return None
    if head.returncode:
        return None
    return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def _load_average() -> list[float] | None:
    try:
        return [round(x, 3) for x in os.getloadavg()]
    except OSError:
        return None


def machine() -> dict:
    """What the machine and software are now: the static part of the metadata block."""
    import jax
    import jaxlib

    from nerfvol import compile_cache, devices, native

    devs = jax.devices()
    return {
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "devices": {
            "backend": jax.default_backend(),
            "count": len(devs),
            "kind": devs[0].device_kind,
            "host": devices.describe(),
        },
        "composite_kernel": {k: v for k, v in native.status().items() if k != "path"},
        "compile_cache": compile_cache.describe(),
    }


def check_meta(meta, fresh: bool = False) -> list[str]:
    """What is wrong with a metadata block (empty: nothing). ``fresh``: a run of this harness,
    where only ``NULLABLE_IN_FRESH_RUNS`` may be null and nothing may be ``not_recorded``."""
    if not isinstance(meta, dict):
        return [f"meta is {type(meta).__name__}, not a dict"]
    bad = [f"missing {k}" for k in META_FIELDS if k not in meta]
    bad += [f"unknown field {k}" for k in meta if k not in META_FIELDS]
    if bad:
        return bad
    if meta["schema"] != SCHEMA:
        bad.append(f"schema {meta['schema']} is not {SCHEMA}")
    nulls = {k for k, v in meta.items() if v is None}
    named = set(meta["not_recorded"] or ())
    if not (nulls - NULLABLE_IN_FRESH_RUNS <= named <= nulls):
        bad.append(f"not_recorded {meta['not_recorded']} does not name the nulls {sorted(nulls)}")
    if fresh and nulls - NULLABLE_IN_FRESH_RUNS:
        bad.append(f"a fresh run left {sorted(nulls - NULLABLE_IN_FRESH_RUNS)} null")
    for k in ("load_average_before", "load_average_after"):
        v = meta[k]
        if v is not None and not (isinstance(v, list) and len(v) == 3):
            bad.append(f"{k} is {v!r}, not [1, 5, 15]-minute averages")
    for k in ("cpu_count", "wall_seconds"):
        if meta[k] is not None and not isinstance(meta[k], int | float):
            bad.append(f"{k} is {meta[k]!r}, not a number")
    for k in ("devices", "composite_kernel"):
        if meta[k] is not None and not isinstance(meta[k], dict):
            bad.append(f"{k} is {meta[k]!r}, not a dict")
    return bad


# ----------------------------------------------------------------------------- begin / write


def parser(doc: str) -> argparse.ArgumentParser:
    """An argument parser with the two options every benchmark has: ``--quick`` and ``--out``."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--quick", action="store_true", help="a smoke run of seconds (written to a temp folder)"
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output folder (default benchmarks/; with --quick a new temporary folder)",
    )
    return ap


@dataclasses.dataclass
class Run:
    """A benchmark between ``begin`` and ``write``: its name, folder and the metadata so far."""

    name: str
    out: Path
    quick: bool
    meta: dict
    t0: float


def begin(name: str, args: argparse.Namespace) -> Run:
    """Start a benchmark: choose its folder, take the load average and the start time.

    ``args`` has ``quick`` and ``out`` (from :func:`parser`). A quick run never writes to
    benchmarks/: without ``--out`` it gets a new temporary folder.
    """
    quick = bool(getattr(args, "quick", False))
    out = getattr(args, "out", None)
    if out is None:
        out = Path(tempfile.mkdtemp(prefix=f"nerfvol-bench-{name}-")) if quick else BENCH
    out = Path(out)
    if quick and out.resolve() == BENCH.resolve():
        raise SystemExit("--quick never writes to benchmarks/: give another --out (or none)")
    meta = {
        "schema": SCHEMA,
        "benchmark": name,
        "command": shlex.join(["python", *sys.argv]),
        "quick": quick,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "git_commit": _git_commit(),
        "load_average_before": _load_average(),
    }
    return Run(name, out, quick, meta, time.perf_counter())


def timing_note(rounds: int, what: str = "") -> str:
    """The ``timing`` field for times taken by :func:`time_variants`."""
    extra = f"; {what}" if what else ""
    return (
        f"harness.time_variants: minimum over {rounds} interleaved rounds, warm, jitted, "
        f"block_until_ready{extra}"
    )


def finish(run: Run, timing: str | None = None) -> dict:
    """The complete metadata block of ``run`` (load average after and wall time taken now)."""
    meta = dict(run.meta)
    meta.update(machine())
    meta.update(
        load_average_after=_load_average(),
        wall_seconds=round(time.perf_counter() - run.t0, 3),
        timing=timing,
    )
    meta["not_recorded"] = [
        k
        for k in META_FIELDS
        if meta.get(k) is None and k not in NULLABLE_IN_FRESH_RUNS and k != "not_recorded"
    ]
    return {k: meta.get(k) for k in META_FIELDS}


def write(run: Run, result: dict, timing: str | None = None) -> Path:
    """Write ``<out>/<name>.json`` (the metadata block under "meta", then ``result``) and the
    markdown report.py makes of it; returns the json's path."""
    if "meta" in result:
        raise ValueError("result has a 'meta' key: the harness writes that block")
    data = {"meta": finish(run, timing), **result}
    run.out.mkdir(parents=True, exist_ok=True)
    path = run.out / f"{run.name}.json"
    path.write_text(json.dumps(data, indent=1) + "\n")
    import report

    md = report.write_markdown(run.name, data, run.out)
    print(f"wrote {path}" + (f" and {md.name}" if md else ""), flush=True)
    return path


# ----------------------------------------------------------------------------- timing


def time_rounds(variants: dict, rounds: int, warmup: int = 2) -> dict[str, list[float]]:
    """Seconds of every call of each zero-argument callable in ``variants``: ``rounds``
    interleaved rounds, after ``warmup`` calls of each (the first compiles); every call is
    synchronised with ``jax.block_until_ready``."""
    import jax

    if rounds < 1 or warmup < 1:
        raise ValueError(f"rounds and warmup must be >= 1, got {rounds} and {warmup}")
    names = list(variants)
    for name in names:
        for _ in range(warmup):
            jax.block_until_ready(variants[name]())
    times = {name: [] for name in names}
    for r in range(rounds):
        k = r % len(names)
        for name in names[k:] + names[:k]:  # rotated: no variant always runs first
            t0 = time.perf_counter()
            jax.block_until_ready(variants[name]())
            times[name].append(time.perf_counter() - t0)
    return times


def time_variants(variants: dict, rounds: int, warmup: int = 2) -> dict[str, float]:
    """Seconds per call of each callable: the minimum over :func:`time_rounds`' rounds. See
    the module docstring for why the minimum."""
    return {k: min(v) for k, v in time_rounds(variants, rounds, warmup).items()}


def matmul_ceiling(size: int = 2048):
    """The machine's compute ceiling: one jitted float32 ``size^3`` matrix product, as
    ``(flops, call)`` for :func:`time_variants`."""
    import functools

    import jax

    key = jax.random.PRNGKey(0)
    a = jax.random.normal(key, (size, size))
    b = jax.random.normal(jax.random.fold_in(key, 1), (size, size))
    return 2 * size**3, functools.partial(jax.jit(lambda a, b: a @ b), a, b)


def stepper(step, state, data):
    """A zero-argument callable for :func:`time_variants` that runs one training step and
    carries the (donated) state on from call to call."""
    box = [state]

    def call():
        box[0], m = step(box[0], data)
        return m

    return call


# ----------------------------------------------------------------------------- training


class Curve(NamedTuple):
    record: dict  # what goes in the json: budget, rates, compile, curve, final metrics
    setup: Any  # the train.Setup that ran (its renderer, config, evaluate)
    state: Any  # the final TrainState


def _planned_steps(cfg, data, seconds, probe_steps, min_steps):
    """Steps that fill ``seconds`` of training (the schedule completes inside the budget):
    a probe setup's warm rate times the budget less the probe's first (compiling) step."""
    import jax

    from nerfvol import config as C
    from nerfvol import train as T
    from nerfvol.experiment import step_rate

    probe = T.setup(C.apply_overrides(cfg, ["train.steps=1000"]), data[0], data[1])
    t0 = time.perf_counter()
    state, m = probe.step(probe.state, probe.data)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    rate, _ = step_rate(probe.step, state, probe.data, probe_steps, warmup=1)
    return max(int(rate * max(seconds - compile_s, 0.0)), min_steps), rate


def train_curve(
    cfg,
    data,
    *,
    steps: int | None = None,
    seconds: float | None = None,
    eval_every_s: float = 2.5,
    thresholds=(25.0, 30.0, 35.0),
    psnr_at=(30.0, 60.0, 120.0),
    probe_steps: int = 15,
    min_steps: int = 20,
) -> Curve:
    """Train ``cfg`` on ``data = (scene, train_split, test_split)`` for ``steps`` steps or
    ``seconds`` of training (exactly one), evaluating on a time schedule (module docstring).

    With ``seconds`` the step count comes from a probe's warm step rate (so the learning-rate
    schedule completes inside the budget) and training stops at ``seconds`` whatever the rate
    does under load.
    """
    from nerfvol import config as C
    from nerfvol import field as field_lib
    from nerfvol import train as T
    from nerfvol.experiment import psnr_at as _psnr_at
    from nerfvol.experiment import time_to_psnr

    if (steps is None) == (seconds is None):
        raise ValueError(f"give steps or seconds, exactly one (got {steps} and {seconds})")
    probe_rate = None
    if seconds is not None:
        steps, probe_rate = _planned_steps(cfg, data, seconds, probe_steps, min_steps)
    su = T.setup(C.apply_overrides(cfg, [f"train.steps={steps}"]), *data)
    views = cfg.eval.periodic_views
    evals = T.EvalSchedule(
        lambda s: {"test_psnr": su.evaluate(s.params, views=views, grid=s.grid)["test_psnr"]},
        every_seconds=eval_every_s,
    )
    res = T.fit(
        su.state, su.step, su.data, steps, callbacks=[evals], progress=False,
        max_seconds=seconds or 0.0,
    )  # fmt: skip
    final = su.evaluate(res.state.params, views=cfg.eval.num_views, grid=res.state.grid)
    done = int(res.state.step)
    first = res.first_step_seconds
    # None (json null) when only the compiling step ran: no warm step was timed.
    warm = (done - 1) / (res.train_seconds - first) if done > 1 else None
    points = [*evals.evals, {"train_seconds": res.train_seconds, "test_psnr": final["test_psnr"]}]
    curve = [(e["train_seconds"], e["test_psnr"]) for e in points]
    r = su.renderer
    horizon = seconds if seconds is not None else res.train_seconds
    record = {
        "budget": {"steps": steps if seconds is None else None, "seconds": seconds},
        "steps": steps,
        "steps_done": done,
        "steps_per_s": warm,
        "probe_steps_per_s": probe_rate,
        "samples_per_ray": r.samples_per_ray,
        "samples_per_s": warm and warm * cfg.train.batch_rays * r.samples_per_ray,
        "num_params": field_lib.num_params(res.state.params),
        "train_seconds": res.train_seconds,
        "first_step_seconds": first,
        "compile_seconds": res.compile_seconds,
        "final_psnr": final["test_psnr"],
        "final_ssim": final["test_ssim"],
        "depth_rmse": final["depth_rmse"],
        "time_to_psnr": time_to_psnr(points, thresholds),
        "psnr_at_s": {f"{t:g}": _psnr_at(curve, t) for t in psnr_at if t <= horizon + 1e-9},
        "curve": curve,
    }
    return Curve(record, su, res.state)


def quick_data_overrides() -> list[str]:
    """Overrides that make a training benchmark's --quick run small: 16 x 16 views, 64 rays
    a batch, two test views."""
    return ["scene.resolution=16", "train.batch_rays=64", "eval.num_views=2"]


def run_quality(metrics: dict, *extra: str) -> dict:
    """A finished run's quality figures from its ``metrics.json`` dict (``experiment.run``'s
    return): test PSNR and SSIM, depth RMSE and its splits, opacity RMSE, floater opacity, then
    the ``extra`` keys; None for a figure the run did not measure."""
    from nerfvol import geometry  # here, not at import: the scripts configure devices first

    keys = ("test_psnr", "test_ssim", "depth_rmse", *geometry.DEPTH_SPLIT_KEYS, "opacity_rmse")
    return {k: metrics.get(k) for k in (*keys, "floater_opacity", *extra)}
