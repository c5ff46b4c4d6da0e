"""Faults, for real: fuzzed input files, a full disk, and the main job killed mid-run.

- The TOML loaders (``nerfvol.config.load``, ``nerfvol.scenes.loader.load_scene``) are fed
  random documents and mutations of the shipped files by hypothesis: the only exception allowed
  is ``ConfigError`` / ``SceneError``, and its message names the file.
- A full disk (``ENOSPC``, simulated by patching the write in-process: the tests run as root,
  so permissions cannot stop a write) gives a ``CheckpointError`` naming the checkpoint, leaves
  the previous checkpoint bitwise intact and no temporary file behind; through the main job it
  is one line on stderr and exit status 2.
- ``scripts/train.py`` is started on a tiny config in a subprocess and SIGKILLed at several
  points (at a step seen from outside, and in the middle of a checkpoint write, deterministically,
  by the test's own driver script ``tests/fault_driver.py``), resumed with ``--resume``: the
  final parameters equal an uninterrupted run's bit for bit, and every checkpoint file ever
  seen under its name loads.
"""

from __future__ import annotations

import errno
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nerfvol import checkpoint as ckpt
from nerfvol import config as config_lib
from nerfvol.scenes.loader import SceneError, load_scene

ROOT = Path(__file__).resolve().parents[1]
FUZZ = settings(
    max_examples=150,
    deadline=None,
    derandomize=True,  # CI sees the same examples every run; explore with more locally
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

# A tiny scene (16 x 16 views) shared by the fuzz examples and the main-job runs below.
TINY_SCENE = """
name = "tiny"
background = [0.1, 0.1, 0.1]
[bounds]
min = [-1.0, -1.0, -1.0]
max = [1.0, 1.0, 1.0]
[rig]
train = 4
val = 0
test = 1
width = 16
height = 16
fov_x_deg = 45.0
radius = 3.0
[[primitive]]
kind = "sphere"
center = [0.0, 0.0, 0.0]
radius = 0.6
sigma = 5.0
color = [0.8, 0.3, 0.2]
"""

# ----------------------------------------------------------------------------- fuzzing

# Values that break naive loaders: huge ints (no float), inf/nan, wrong types, nesting.
NASTY = st.one_of(
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.sampled_from([0, -1, 1, 2**63 - 1, -(2**63), 10**400, -(10**400)]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-320, 1e308, -1e308, 0.5, 2.0]),
    st.booleans(),
    st.text(max_size=8),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=4),
    st.lists(st.integers(-3, 3), max_size=4),
    st.lists(st.lists(st.integers(-2, 2), max_size=3), max_size=3),
    st.dictionaries(st.sampled_from(["min", "max", "x"]), st.integers(-2, 2), max_size=2),
)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def _mutate(text: str, data) -> str:
    """One random edit of a TOML file: a value replaced, a line dropped/duplicated, bytes."""
    lines = text.splitlines()
    kind = data.draw(st.sampled_from(["value", "value", "value", "drop", "dup", "chars"]))
    i = data.draw(st.integers(0, len(lines) - 1))
    if kind == "value":
        assignments = [
            j for j, line in enumerate(lines) if "=" in line and not line.startswith("#")
        ]
        j = data.draw(st.sampled_from(assignments))
        key = lines[j].split("=", 1)[0]
        lines[j] = f"{key}= {_toml_value(data.draw(NASTY))}"
    elif kind == "drop":
        del lines[i]
    elif kind == "dup":
        lines.insert(i, lines[i])
    else:
        pos = data.draw(st.integers(0, len(lines[i])))
        junk = data.draw(st.text(alphabet="[]{}=\"'.,#x0-9 ", min_size=1, max_size=4))
        lines[i] = lines[i][:pos] + junk + lines[i][pos:]
    return "\n".join(lines) + "\n"


def _random_document(data, sections, keys) -> str:
    out = []
    for _ in range(data.draw(st.integers(0, 4))):
        out.append(f"{data.draw(st.sampled_from(keys))} = {_toml_value(data.draw(NASTY))}")
    for _ in range(data.draw(st.integers(0, 4))):
        sec = data.draw(sections)
        out.append(f"[{sec}]" if not sec.startswith("[") else sec)
        for _ in range(data.draw(st.integers(0, 4))):
            out.append(f"{data.draw(st.sampled_from(keys))} = {_toml_value(data.draw(NASTY))}")
    return "\n".join(out) + "\n"


SCENE_FILES = sorted((ROOT / "synthetic_scenes").glob("*.toml"))
CONFIG_FILES = sorted((ROOT / "configs").glob("*.toml"))
SCENE_KEYS = [
    "name", "background", "min", "max", "isotropic", "train", "val", "test", "width", "height",
    "fov_x_deg", "radius", "elevation_deg", "target", "kind", "center", "size", "radii",
    "rotation_deg", "inner_radius", "outer_radius", "std", "covariance", "sigma", "color", "zz",
]  # fmt: skip
SCENE_SECTIONS = st.sampled_from(["bounds", "rig", "requirements", "[[primitive]]", "other"])


def _check_scene_error(path: Path, text: str | bytes):
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    try:
        load_scene(path)
    except SceneError as e:
        assert str(e).startswith(str(path)), e
        return str(e)
    return None


@FUZZ
@given(data=st.data())
def test_fuzzed_scene_files_give_scene_errors_naming_the_file(tmp_path, data):
    base = data.draw(st.sampled_from(SCENE_FILES)).read_text()
    how = data.draw(st.sampled_from(["mutate", "mutate", "mutate2", "random", "bytes"]))
    if how == "mutate":
        text = _mutate(base, data)
    elif how == "mutate2":
        text = _mutate(_mutate(base, data), data)
    elif how == "random":
        text = _random_document(data, SCENE_SECTIONS, SCENE_KEYS)
    else:
        raw = base.encode()
        pos = data.draw(st.integers(0, len(raw)))
        text = raw[:pos] + data.draw(st.binary(min_size=1, max_size=8)) + raw[pos:]
    _check_scene_error(tmp_path / "fuzz.toml", text)


@pytest.mark.parametrize(
    "edit, key",
    [
        (("radius = 0.6", "radius = 1e400"), "'radius' must be a finite number"),
        (("radius = 0.6", f"radius = {2**63 - 1}"), "primitive[0]: extends outside the bounds"),
        (("sigma = 5.0", "sigma = nan"), "'sigma' must be a finite number"),
        (("color = [0.8, 0.3, 0.2]", "color = [1.5, 0.3, 0.2]"), "'color' must be in [0, 1]"),
        (("background = [0.1, 0.1, 0.1]", "background = [2, 0, 0]"), "'background' must be in"),
        (("test = 1", "test = 0"), "rig: 'test' must be an integer >= 1"),
        (("width = 16", f"width = {2**62}"), "rig: 'width' must be an integer <= 8192"),
        (("min = [-1.0, -1.0, -1.0]", "min = [-1.0, -1.0]"), "bounds: 'min' must be a list"),
    ],
)
def test_scene_mutations_found_by_fuzzing_name_file_and_key(tmp_path, edit, key):
    msg = _check_scene_error(tmp_path / "s.toml", TINY_SCENE.replace(*edit))
    assert msg is not None and key in msg, msg


CONFIG_SECTIONS = st.sampled_from(
    ["scene", "sampling", "field", "optim", "train", "eval", "other", "train.sub"]
)
CONFIG_KEYS = sorted(
    {k for sec in config_lib.to_dict(config_lib.Config()).values() for k in sec} | {"zz"}
)


@FUZZ
@given(data=st.data())
def test_fuzzed_configs_give_config_errors_naming_the_file(tmp_path, data):
    base = data.draw(st.sampled_from(CONFIG_FILES)).read_text()
    how = data.draw(st.sampled_from(["mutate", "mutate", "random", "bytes", "override"]))
    path = tmp_path / "fuzz.toml"
    overrides = []
    if how == "mutate":
        path.write_text(_mutate(base, data))
    elif how == "random":
        path.write_text(_random_document(data, CONFIG_SECTIONS, CONFIG_KEYS))
    elif how == "bytes":
        raw = base.encode()
        pos = data.draw(st.integers(0, len(raw)))
        path.write_bytes(raw[:pos] + data.draw(st.binary(min_size=1, max_size=8)) + raw[pos:])
    else:
        path.write_text(base)
        key = data.draw(st.sampled_from(["sampling.num_samples", "optim.lr", "field.width", "x"]))
        overrides = [f"{key}={_toml_value(data.draw(NASTY))}", data.draw(st.text(max_size=12))]
    try:
        config_lib.load(path, overrides)
    except config_lib.ConfigError as e:
        assert str(path) in str(e) or "--set" in str(e) or "override" in str(e), e


@pytest.mark.parametrize(
    "text, message",
    [
        (b"[optim]\nlr = 1e-3\n\xff\xfe", "not a UTF-8 text file"),
        (
            f"[optim]\nlr = {2**63 - 1}\n".encode(),
            "optim.lr: 9.223372036854776e+18 is out of range",
        ),
        (b"[train]\nsteps = 1e400\n", "train.steps: expected an integer"),
        (b"[field]\nwidth = inf\n", "field.width: expected an integer"),
        (b"[optim]\nlr = 1" + b"0" * 400 + b"\n", "optim.lr: 1000000000000000000000000000000"),
        (b"[train]\nsteps = 1" + b"0" * 400 + b"\n", "train.steps: 100000000"),
    ],
)
def test_config_inputs_found_by_fuzzing(tmp_path, text, message):
    path = tmp_path / "c.toml"
    path.write_bytes(text)
    with pytest.raises(config_lib.ConfigError) as e:
        config_lib.load(path)
    assert str(path) in str(e.value) and message in str(e.value), e.value


# ----------------------------------------------------------------------------- disk full


def _state(value: float):
    import jax.numpy as jnp

    from nerfvol.train import TrainState

    params = {"w": jnp.full((3, 4), value, jnp.float32)}
    return TrainState(params, (), jnp.asarray(int(value), jnp.int32), jnp.zeros(2, jnp.uint32))


def _leaves(path: Path) -> dict:
    """Every array of a checkpoint file (this is also the "can be read" check)."""
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def test_disk_full_is_a_clear_error_and_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    rot = ckpt.Rotation(tmp_path, {"x": 1})
    first = rot(_state(1.0))
    before = first.read_bytes()

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(ckpt.np, "savez", full)
    with pytest.raises(ckpt.CheckpointError) as e:
        rot(_state(2.0))
    msg = str(e.value)
    assert "step_000000002.npz" in msg and "No space left on device (ENOSPC)" in msg
    assert f"the previous checkpoint {first} is intact" in msg
    assert first.read_bytes() == before  # bitwise
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == [first.name]
    assert ckpt.latest(tmp_path) == first and _leaves(first)["leaf_0000"].tolist()[0][0] == 1.0


def test_unwritable_run_folder_is_a_clear_error(tmp_path, monkeypatch):
    # The run folder is a file: mkdir fails (permissions cannot be used: tests run as root).
    blocker = tmp_path / "run"
    blocker.write_text("not a folder")
    with pytest.raises(ckpt.CheckpointError, match=r"cannot write checkpoint .*run/checkpoints"):
        ckpt.Rotation(blocker, {})(_state(1.0))
    # A read-only file system (EROFS) at open time: clear error, nothing left behind.
    real_open = open

    def ro_open(file, mode="r", *args, **kwargs):
        if "w" in mode and ".tmp-" in str(file):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(file))
        return real_open(file, mode, *args, **kwargs)

    monkeypatch.setattr("builtins.open", ro_open)
    with pytest.raises(ckpt.CheckpointError, match=r"Read-only file system \(EROFS\)"):
        ckpt.save(tmp_path / "ok" / "step_000000001.npz", _state(1.0), {})
    assert list((tmp_path / "ok").iterdir()) == []


# ----------------------------------------------------------------------------- killed mid-run

TINY_CONFIG = """
[scene]
file = "{scene}"
cache_dir = "{cache}"
[sampling]
num_samples = 8
[field]
encoding = "frequency"
width = 16
depth = 2
num_freqs = 2
[optim]
warmup_steps = 5
[train]
steps = 200
batch_rays = 64
eval_every = 0
eval_every_seconds = 0.0
checkpoint_every = 20
log_every = 1
[eval]
gif_frames = 0
num_views = 1
"""


def _start(cwd: Path, args: list[str], fault: str = "") -> subprocess.Popen:
    """Start the main job through the fault driver (``fault`` as in tests/fault_driver.py)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", NERFVOL_TEST_FAULT=fault)
    # A compilation cache shared by the jobs of one test halves each later job's start-up
    # (XLA compiles deterministically, so cached and fresh executables are the same program).
    env["JAX_COMPILATION_CACHE_DIR"] = str(cwd / "jax-cache")
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    cmd = [sys.executable, str(ROOT / "tests" / "fault_driver.py"), *args, "--no-progress"]
    return subprocess.Popen(
        cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )


def _wait(*procs: subprocess.Popen, watch=None) -> list[tuple[int, str]]:
    """Wait for every job; ``watch(procs)`` is called every 5 ms meanwhile (it may kill one).

    Returns ``(returncode, stderr)`` per job."""
    if watch is not None:
        while any(p.poll() is None for p in procs):
            watch(procs)
            time.sleep(0.005)
    return [(p.returncode, p.communicate(timeout=300)[1]) for p in procs]


class _Readers:
    """Opens every checkpoint file that appears under a checkpoint's name while the jobs run
    (each version once: a renamed file never changes): each must load completely."""

    def __init__(self, run_dir: Path):
        self.dir = run_dir / "checkpoints"
        self.seen: set[tuple] = set()

    def check(self):
        for p in self.dir.glob("step_*.npz") if self.dir.is_dir() else ():
            try:
                st = p.stat()
                version = (p.name, st.st_ino, st.st_mtime_ns)
                if version not in self.seen:
                    _leaves(p)
                    self.seen.add(version)
            except FileNotFoundError:
                continue  # rotated away between the listing and the open


def _metric_lines(run_dir: Path) -> int:
    try:
        return len((run_dir / "metrics.jsonl").read_text().splitlines())
    except FileNotFoundError:
        return 0


def test_killed_mid_run_resumes_bit_for_bit(tmp_path):
    (tmp_path / "scene.toml").write_text(TINY_SCENE)
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_CONFIG.format(scene=tmp_path / "scene.toml", cache=tmp_path / "cache"))
    ref, run, full = tmp_path / "ref", tmp_path / "run", tmp_path / "full"
    readers = _Readers(run)

    # Phase 1, two jobs at once: the uninterrupted reference, and a run SIGKILLed in the middle
    # of its 3rd checkpoint write (step 60), which leaves half a temporary file.
    (rc_ref, err_ref), (rc, err) = _wait(
        _start(tmp_path, ["--config", str(cfg), "--out", str(ref)]),
        _start(tmp_path, ["--config", str(cfg), "--out", str(run)], "kill_in_write:3"),
        watch=lambda procs: readers.check(),
    )
    assert rc_ref == 0, err_ref[-2000:]
    assert rc == -signal.SIGKILL, err[-2000:]
    assert ckpt.step_of(ckpt.latest(ref)) == 200
    reference = _leaves(ckpt.latest(ref))
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert names[1:] == ["step_000000020.npz", "step_000000040.npz"], names
    assert names[0].startswith(".step_000000060.npz.tmp-"), names  # never opened by a reader
    assert ckpt.latest(run).name == "step_000000040.npz"

    # Phase 2, two jobs at once, both resuming from step 40:
    # - `run` SIGKILLed from outside at a point of its training loop (the first poll that sees
    #   30 more log lines: random, not chosen), while the readers open every checkpoint;
    # - a copy of it, `full`, on a full disk: its first checkpoint write fails with ENOSPC.
    #   One clear line on stderr, exit status 2, the previous checkpoint bitwise intact.
    shutil.copytree(run, full)
    prev = ckpt.latest(full)
    prev_bytes = prev.read_bytes()
    start = _metric_lines(run)
    killed = []

    def kill_after_30_steps(procs):
        readers.check()
        if not killed and _metric_lines(run) >= start + 30:
            procs[0].send_signal(signal.SIGKILL)
            killed.append(_metric_lines(run) - start)

    (rc, err), (rc_full, err_full) = _wait(
        _start(tmp_path, ["--resume", str(run)]),
        _start(tmp_path, ["--resume", str(full)], "enospc:1"),
        watch=kill_after_30_steps,
    )
    assert rc == -signal.SIGKILL and killed, (rc, err[-2000:])
    assert rc_full == 2, err_full[-2000:]
    line = err_full.strip().splitlines()[-1]
    assert line.startswith("error: cannot write checkpoint") and "Traceback" not in err_full
    assert "No space left on device" in line and f"the previous checkpoint {prev} is intact" in line
    assert ckpt.latest(full) == prev and prev.read_bytes() == prev_bytes

    # Phase 3: resumed to the end, bit for bit the uninterrupted run (parameters, Adam state,
    # step, key), with the readers still opening every checkpoint they see.
    ((rc, err),) = _wait(_start(tmp_path, ["--resume", str(run)]), watch=lambda p: readers.check())
    assert rc == 0, err[-2000:]
    assert ckpt.step_of(ckpt.latest(run)) == 200
    final = _leaves(ckpt.latest(run))
    assert final.keys() == reference.keys()
    for k in reference:
        np.testing.assert_array_equal(final[k], reference[k], err_msg=k)
    assert len(readers.seen) >= 3, readers.seen  # the readers did open checkpoints
