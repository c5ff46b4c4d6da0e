"""One-off: put the metadata each committed benchmarks/*.json recorded before scripts/harness.py
existed into the harness's one metadata block (``"meta"``), leaving every measured number as it
was. What a run did not record is null and listed in ``not_recorded``. Run once; removed after.
"""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness

B = harness.BENCH
CPU = {"backend": "cpu", "count": None, "kind": "cpu", "host": None}


def one_min(x):
    return None if x is None else [x, None, None]


def block(name, **known):
    meta = dict.fromkeys(harness.META_FIELDS)
    meta.update(schema=harness.SCHEMA, benchmark=name, **known)
    meta["not_recorded"] = [
        k for k in harness.META_FIELDS if meta[k] is None and k != "not_recorded"
    ]
    return meta


def adaptive(d):
    old = d.pop("meta")
    d["settings"] = {k: old[k] for k in ("dtype", "rays_per_scene", "rules", "uniform_n_grid")}
    rest = {"quick", "machine", "jax", "load_average_before", "load_average_after", "seconds"}
    assert set(old) - set(d["settings"]) == rest, set(old)
    return block(
        "adaptive", quick=old["quick"], jax=old["jax"], cpu_count=2, devices=CPU,
        load_average_before=old["load_average_before"],
        load_average_after=old["load_average_after"], wall_seconds=old["seconds"],
    )  # fmt: skip


def composite(d):
    m, k = d.pop("machine"), d.pop("fused_kernel")
    d["settings"] = {"dtype": m["dtype"], "repeats": m["repeats"]}
    return block(
        "composite", cpu_count=m["cpu_count"], platform=m["platform"], jax=m["jax"],
        devices={**CPU, "count": None}, composite_kernel=k,
        load_average_before=one_min(m["load_average_1min_before"]),
        load_average_after=one_min(m["load_average_1min_after"]),
        timing=f"median of {m['repeats']} interleaved repeats, warm, jitted, block_until_ready "
        "(before the harness, whose statistic is the minimum)",
    )  # fmt: skip


def hashgrid(d):
    assert d.pop("machine") == "x86_64, 2 cores, jax 0.10.2 cpu"
    return block(
        "hashgrid", cpu_count=2, jax="0.10.2", devices=CPU,
        load_average_before=d.pop("load_before"), load_average_after=d.pop("load_after"),
        timing="minimum over 5 round-robin rounds, warm, jitted, block_until_ready",
    )  # fmt: skip


def main_job(d):  # metrics.json of `python scripts/train.py`: its own keys stay as they are
    dv = d["devices"]
    return block(
        "main_job", command="python scripts/train.py", cpu_count=dv["usable_cores"],
        devices={"backend": dv["platform"], "count": dv["jax_devices"], "kind": "cpu", "host": dv},
        composite_kernel=d["composite_kernel"], wall_seconds=d["wall_seconds"],
    )  # fmt: skip


def mesh(d):
    m = d.pop("machine")
    return block(
        "mesh", quick=d.pop("quick"), cpu_count=m["cpus"], platform=m["platform"], devices=CPU,
        load_average_before=d.pop("load_average_before"),
        load_average_after=d.pop("load_average_after"),
    )  # fmt: skip


def presets(d):
    m, runs = d.pop("machine"), list(d["runs"].values())
    return block(
        "presets", cpu_count=m["cpu_count"], platform=m["platform"], quick=False,
        load_average_before=one_min(runs[0]["load_average_1min_before"]),
        load_average_after=one_min(runs[-1]["load_average_1min_after"]),
    )  # fmt: skip


def quadrature(d):
    old = d.pop("meta")
    drop = {"quick", "runtime_s", "jax", "backend", "machine", "processor"}
    d["settings"] = {k: v for k, v in old.items() if k not in drop}
    return block(
        "quadrature", quick=old["quick"], wall_seconds=old["runtime_s"], jax=old["jax"],
        devices={**CPU, "backend": old["backend"]},
        timing=f"median of {old['repeats']} calls (of the {old['keys']} keys for jitter), warm, "
        "jitted, block_until_ready (before the harness)",
    )  # fmt: skip


def skipping(d):
    assert d.pop("machine") == "x86_64, 2 CPUs, jax 0.10.2 on cpu"
    return block(
        "skipping", quick=d.pop("quick"), cpu_count=2, jax="0.10.2", devices=CPU,
        load_average_before=d.pop("loadavg_before"), load_average_after=d.pop("loadavg_after"),
    )  # fmt: skip


def solver(d):
    m = d.pop("machine")
    return block(
        "solver", quick=d.pop("quick"), cpu_count=m["cpus"], platform=m["platform"],
        jax=m["jax"], devices=CPU, load_average_before=m["load_average_before"],
        load_average_after=m["load_average_after"],
        timing=d.pop("what") + " (before the harness: best of 3 after one warm call)",
    )  # fmt: skip


def training(d):
    assert d.pop("machine") == "x86_64 CPU, 2 cores, jax 0.10.2, cpu"
    host = d.pop("host_devices")
    return block(
        "training", quick=d.pop("quick"), cpu_count=d.pop("cores"), jax="0.10.2",
        devices={"backend": "cpu", "count": host["jax_devices"], "kind": "cpu", "host": host},
        wall_seconds=d.pop("wall_seconds"),
        timing="curves: training seconds of train.fit; throughput: mean of 10 calls without "
        "per-call sync (before the harness)",
    )  # fmt: skip


def main():
    for name, fn in [(f.__name__, f) for f in (adaptive, composite, hashgrid, main_job, mesh,
                     presets, quadrature, skipping, solver, training)]:  # fmt: skip
        path = B / f"{name}.json"
        d = json.loads(path.read_text())
        if isinstance(d.get("meta"), dict) and d["meta"].get("schema") == harness.SCHEMA:
            old = d.pop("meta")  # migrated before a field was added: add it as not recorded
            meta = {k: old.get(k) for k in harness.META_FIELDS}
            meta["not_recorded"] = [
                k for k in harness.META_FIELDS if meta[k] is None and k != "not_recorded"
            ]
            text = path.read_text()
            indent = len(text.splitlines()[1]) - len(text.splitlines()[1].lstrip())
            path.write_text(json.dumps({"meta": meta, **d}, indent=indent) + "\n")
            continue
        meta = fn(d)
        assert harness.check_meta(meta) == [], (name, harness.check_meta(meta))
        text = path.read_text()
        indent = len(text.splitlines()[1]) - len(text.splitlines()[1].lstrip())  # keep the file's
        path.write_text(json.dumps({"meta": meta, **d}, indent=indent) + "\n")
        print(f"{name}: not recorded {meta['not_recorded']}")


if __name__ == "__main__":
    main()
