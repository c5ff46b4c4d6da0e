"""Two real processes: the main job's multi-host path against the single-process run.

Starts ``scripts/train.py`` twice on localhost with ``--coordinator 127.0.0.1:PORT
--num-processes 2 --process-id {0,1}`` (what the README tells a user to run on each host):
``jax.distributed.initialize``, the CPU backend with its gloo collectives, one CPU device per
process, and compares the loss curve and the final parameters with ``scripts/train.py`` run
once, alone, on the same config.

Why this config can match to rounding: each process loads the training views ``I, I + N, ...``
and the global ray array is the processes' shares one after the other. With 2 training views
and global near/far (no ray is dropped, so no share is padded) that array is the single
process's ray array in the same order, so both runs draw the same batches and differ only in
the order of the gradient reduction. (With more views, or box bounds dropping a different
number of rays per view, the global array is a permutation of the single-process one, padded:
the same distribution of batches, not the same sequence.)
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

SCENE = """
name = "two_views"
background = [0.1, 0.1, 0.1]
[bounds]
min = [-1.0, -1.0, -1.0]
max = [1.0, 1.0, 1.0]
[rig]
train = 2
val = 0
test = 1
width = 16
height = 16
fov_x_deg = 45.0
radius = 3.0
[[primitive]]
kind = "box"
center = [0.1, 0.0, 0.0]
size = [0.8, 0.6, 0.7]
sigma = 4.0
color = [0.2, 0.5, 0.9]
[[primitive]]
kind = "sphere"
center = [-0.3, 0.2, 0.1]
radius = 0.5
sigma = 8.0
color = [0.9, 0.4, 0.2]
"""

CONFIG = """
[scene]
file = "{scene}"
cache_dir = "{cache}"
[sampling]
num_samples = 8
bounds = "global"
[field]
encoding = "frequency"
width = 16
depth = 2
num_freqs = 2
[optim]
warmup_steps = 2
[train]
steps = 12
batch_rays = 64
eval_every = 0
eval_every_seconds = 0.0
checkpoint_every = 0
log_every = 1
[eval]
gif_frames = 0
num_views = 1
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(cwd: Path, args: list[str]) -> subprocess.Popen:
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_CPU_COLLECTIVES_IMPLEMENTATION="gloo")
    env["NERFVOL_HOST_DEVICES"] = "1"
    # nerfvol's compilation cache (on by default, shared by the suite): the single run fills it
    # and the pair reuses what they share (init, rays, rendering): the same programs.
    for k in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        env.pop(k, None)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    cmd = [sys.executable, str(ROOT / "scripts" / "train.py"), *args, "--no-progress"]
    return subprocess.Popen(
        cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def _finish(procs, timeout=240) -> list[str]:
    outs = []
    try:
        for p in procs:
            outs.append(p.communicate(timeout=timeout)[0])
    finally:
        for p in procs:  # one process dying leaves the other waiting in a collective
            if p.poll() is None:
                p.kill()
                p.communicate()
    for p, out in zip(procs, outs, strict=True):
        assert p.returncode == 0, out[-3000:]
    return outs


def _losses(run: Path) -> list[float]:
    recs = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [r["loss"] for r in recs if "loss" in r]


def _final(run: Path) -> dict:
    (path,) = sorted((run / "checkpoints").glob("step_*.npz"))[-1:]
    with np.load(path) as z:
        return {k: z[k] for k in z.files if k != "meta"}


@pytest.mark.slow
def test_two_processes_match_one_process(tmp_path):
    (tmp_path / "scene.toml").write_text(SCENE)
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(CONFIG.format(scene=tmp_path / "scene.toml", cache=tmp_path / "cache"))
    single, multi = tmp_path / "single", tmp_path / "multi"

    (out1,) = _finish([_start(tmp_path, ["--config", str(cfg), "--out", str(single)])])
    assert "1 device(s) in 1 process(es)" in out1

    coordinator = f"127.0.0.1:{_free_port()}"
    outs = _finish(
        [
            _start(
                tmp_path,
                [
                    "--config",
                    str(cfg),
                    "--out",
                    str(multi),
                    "--coordinator",
                    coordinator,
                    "--num-processes",
                    "2",
                    "--process-id",
                    str(i),
                ],
            )  # fmt: skip
            for i in range(2)
        ]
    )
    for out in outs:
        assert "512 training rays, 2 device(s) in 2 process(es)" in out, out[-3000:]
    assert "test PSNR" in outs[0] and "test PSNR" not in outs[1]  # process 0 writes

    one, two = _losses(single), _losses(multi)
    assert len(one) == len(two) == 12  # process 0 alone wrote the log: no duplicate lines
    assert len(set(one)) == 12  # the curve moves: a run that did nothing would not match
    # Same batches; only the gradient all-reduce order differs (across processes, via gloo):
    # measured 1.4e-7 relative on the losses, 1.2e-7 on the parameters.
    np.testing.assert_allclose(two, one, rtol=1e-5)
    a, b = _final(single), _final(multi)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-6, err_msg=k)
    # The runs trained: the parameters moved away from their initial values by far more
    # than the tolerance above.
    params = [k for k in a if a[k].dtype.kind == "f" and a[k].size > 1]
    assert params and max(float(np.max(np.abs(a[k]))) for k in params) > 1e-2


@pytest.mark.parametrize("missing", ["--process-id", "--num-processes"])
def test_incomplete_multihost_flags_are_one_clear_error(tmp_path, missing):
    args = {"--coordinator": "127.0.0.1:1", "--num-processes": "2", "--process-id": "0"}
    del args[missing]
    p = _start(tmp_path, [x for kv in args.items() for x in kv])
    out = p.communicate(timeout=120)[0]
    assert p.returncode == 2 and "multi-host needs --coordinator, --num-processes and" in out
