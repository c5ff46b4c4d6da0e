"""nerfvol.devices: the CPU split into host devices before jax starts, and what it refuses."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nerfvol import checkpoint as ckpt
from nerfvol import config as C
from nerfvol import devices
from nerfvol.experiment import run

ROOT = Path(__file__).resolve().parents[1]
PROBE = (
    "import json, nerfvol.devices as d; r = d.configure(); import jax; "
    "print('R' + json.dumps([len(jax.devices()), r['source']]))"
)


def _probe(env_extra, prefix=()):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", devices.ENV)}
    env.update(env_extra, JAX_PLATFORMS="cpu")
    p = subprocess.run(
        [*prefix, sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, timeout=120
    )
    assert p.returncode == 0, p.stderr[-2000:]
    line = next(l for l in p.stdout.splitlines() if l.startswith("R"))
    return json.loads(line[1:])


def test_choose_follows_the_cores():
    assert devices.choose(1) == 1
    assert devices.choose(2) == 2 * devices.DEVICES_PER_CORE
    assert devices.choose(16) == 16 * devices.DEVICES_PER_CORE


@pytest.mark.slow
def test_auto_user_flag_and_off_switch():
    cores = devices.usable_cores()
    n, source = _probe({})
    assert n == devices.choose(cores) and source.startswith("auto")
    # The user's own XLA_FLAGS device count wins; NERFVOL_HOST_DEVICES=1 turns it off.
    n, source = _probe({"XLA_FLAGS": "--xla_force_host_platform_device_count=3"})
    assert n == 3 and "XLA_FLAGS" in source
    assert _probe({devices.ENV: "1"})[0] == 1
    assert _probe({devices.ENV: "5"})[0] == 5
    # Pinned to one core: one device (several would only add overhead).
    assert _probe({}, prefix=("taskset", "-c", "0"))[0] == 1


def test_bad_request_is_a_clear_error(monkeypatch):
    with pytest.raises(ValueError, match="'auto' or a positive integer"):
        devices.configure("many")
    with pytest.raises(ValueError, match="positive integer"):
        devices.configure(0)
    # The same with the user's own device count in XLA_FLAGS (which used to skip the check).
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
    with pytest.raises(ValueError, match="--host-devices must be 'auto' or a positive integer"):
        devices.configure("many", what="--host-devices")
    with pytest.raises(ValueError, match=f"{devices.ENV} must be .* got '-2'"):
        monkeypatch.setenv(devices.ENV, "-2")
        devices.configure()
    # An explicit count that XLA_FLAGS contradicts: one of them would be ignored silently.
    with pytest.raises(ValueError, match="--host-devices=2 contradicts XLA_FLAGS, which sets"):
        devices.configure(2, what="--host-devices")
    # A device count XLA itself would abort on.
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=two")
    with pytest.raises(ValueError, match="XLA_FLAGS sets .*=two: the device count must be"):
        devices.configure("auto")


@pytest.mark.slow
def test_resume_on_another_device_count_is_refused(tmp_path, dataset_cache):
    cfg = C.load(
        ROOT / "configs/quick.toml",
        [
            f"scene.cache_dir={json.dumps(dataset_cache)}",
            "train.steps=4",
            "eval.gif_frames=0",
            "field.width=8",
        ],
    )
    quiet = {"progress": False, "write_images": False, "log": lambda *_: None}
    run_dir = tmp_path / "run"
    run(cfg, run_dir=run_dir, **quiet)
    latest = ckpt.latest(run_dir)
    assert ckpt.meta(latest)["mesh_devices"] >= 1
    # Pretend the checkpoint came from a mesh of 3 devices.
    state, meta = ckpt.load(latest, _template(cfg))
    ckpt.save(latest, state, meta["config"], extra={"mesh_devices": 3})
    with pytest.raises(C.ConfigError, match="mesh of 3 device"):
        run(C.apply_overrides(cfg, ["train.steps=6"]), run_dir=run_dir, resume=True, **quiet)


def _template(cfg):
    from nerfvol import train as T
    from nerfvol.experiment import load_data

    scene, train_split, _ = load_data(cfg, progress=False)
    return T.setup(cfg, scene, train_split).state


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_trim")
def test_release_free_heap_returns_freed_blocks_to_the_os():
    def rss():
        return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE")

    # 100 kB blocks come from the heap (under glibc's mmap threshold); the last one kept
    # pins the heap's top, so only a trim can give the freed ones back.
    blocks = [np.ones(12_500) for _ in range(2000)]  # 200 MB
    keep = blocks.pop()
    del blocks
    before = rss()
    assert devices.release_free_heap() is True
    assert before - rss() > 100e6, (before, rss())
    del keep
