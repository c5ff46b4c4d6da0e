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
from nerfvol import native, runlock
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
    assignments = [j for j, line in enumerate(lines) if "=" in line and not line.startswith("#")]
    if kind == "value" and not assignments:  # a file of comments (configs/default.toml)
        lines.append(f"{data.draw(st.sampled_from(CONFIG_KEYS))} = {_toml_value(data.draw(NASTY))}")
    elif kind == "value":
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


@pytest.mark.slow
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


def test_damaged_checkpoints_are_passed_over_and_kept(tmp_path):
    rot = ckpt.Rotation(tmp_path, {"x": 1}, keep=3)
    one, two, three = (rot(_state(v)) for v in (1.0, 2.0, 3.0))
    (tmp_path / "checkpoints" / "step_abc.npz").write_text("not ours")  # ignored: not a name
    flipped = bytearray(two.read_bytes())
    flipped[len(flipped) // 3] ^= 0xFF  # one byte: only the CRC check finds it
    two.write_bytes(bytes(flipped))
    three.write_bytes(three.read_bytes()[:50])  # truncated
    for path, why in ((two, "Bad CRC-32"), (three, "BadZipFile")):
        with pytest.raises(ckpt.CheckpointError, match=f"checkpoint {path} is damaged .*{why}"):
            ckpt.load(path, _state(0.0))
        with pytest.raises(ckpt.CheckpointError, match="is damaged"):
            ckpt.meta(path)
    with pytest.warns(ckpt.DamagedCheckpoint) as warned:
        assert ckpt.latest(tmp_path) == one
    assert [str(w.message).split(" is damaged")[0] for w in warned] == [
        f"checkpoint {three}",
        f"checkpoint {two}",
    ]
    assert all(str(w.message).endswith(f"using the newest intact one, {one}") for w in warned)
    # The run's writer moves them aside (kept, byte for byte) before it saves again, so a
    # new step_3 does not overwrite the damaged one and the rotation keeps only intact files.
    before = {p: p.read_bytes() for p in (two, three)}
    with pytest.warns(ckpt.DamagedCheckpoint, match="moved the damaged checkpoint"):
        rot = ckpt.Rotation(tmp_path, {"x": 1}, keep=2)
    aside = tmp_path / "checkpoints" / "damaged"
    assert {aside / p.name: b for p, b in before.items()} == {
        p: p.read_bytes() for p in aside.iterdir()
    }
    rot(_state(3.0))
    assert [p.name for p in ckpt.checkpoints(tmp_path)] == [one.name, three.name]
    # Nothing intact at all: a clear error naming each damaged file.
    for path in ckpt.checkpoints(tmp_path):
        path.write_bytes(b"")
    with pytest.raises(ckpt.CheckpointError, match=r"no intact checkpoint in .*EOFError"):
        ckpt.latest(tmp_path)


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
    # nerfvol's compilation cache (on by default, one folder for the whole suite) serves each
    # later job's programs (XLA compiles deterministically: cached or fresh, the same program).
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    cmd = [sys.executable, str(ROOT / "tests" / "fault_driver.py"), *args, "--no-progress"]
    return subprocess.Popen(
        cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )


JOB_TIMEOUT = 300


def _wait(*procs: subprocess.Popen, watch=None) -> list[tuple[int, str]]:
    """Wait for every job; ``watch(procs)`` is called every 5 ms meanwhile (it may kill one).

    Returns ``(returncode, stderr)`` per job; a job still running after ``JOB_TIMEOUT``
    seconds is killed and fails the test (a hang must not hold the suite)."""
    t0 = time.monotonic()
    while watch is not None and any(p.poll() is None for p in procs):
        watch(procs)
        time.sleep(0.005)
        if time.monotonic() - t0 > JOB_TIMEOUT:
            for p in procs:
                p.kill()
            pytest.fail(f"a job ran past {JOB_TIMEOUT} s: {[p.args for p in procs]}")
    return [(p.returncode, p.communicate(timeout=JOB_TIMEOUT)[1]) for p in procs]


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


@pytest.mark.slow
def test_killed_mid_run_resumes_bit_for_bit(tmp_path):
    (tmp_path / "scene.toml").write_text(TINY_SCENE)
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_CONFIG.format(scene=tmp_path / "scene.toml", cache=tmp_path / "cache"))
    ref, run, full = tmp_path / "ref", tmp_path / "run", tmp_path / "full"
    readers = _Readers(run)

    # Phase 1, two jobs at once: the uninterrupted reference, and a run SIGKILLed in the middle
    # of its 3rd checkpoint write (step 60), which leaves half a temporary file.
    killed_job = _start(tmp_path, ["--config", str(cfg), "--out", str(run)], "kill_in_write:3")
    (rc_ref, err_ref), (rc, err) = _wait(
        _start(tmp_path, ["--config", str(cfg), "--out", str(ref)]),
        killed_job,
        watch=lambda procs: readers.check(),
    )
    assert rc_ref == 0, err_ref[-2000:]
    assert rc == -signal.SIGKILL, err[-2000:]
    # Its lock file stays, naming it; its lock does not (phase 2 resumes in that folder).
    assert runlock.owner(run)["pid"] == killed_job.pid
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


# ----------------------------------------------------------------------------- round three
# Every failure one line on stderr and exit status 2, through the real command line; a run
# folder has one writer; a damaged checkpoint is passed over and kept.


def _cli(script: str, args: list[str], cwd: Path, **env_extra) -> subprocess.CompletedProcess:
    """``scripts/<script> args`` in ``cwd`` (with nerfvol's compilation cache, as ``_start``)."""
    env = dict(os.environ, **env_extra)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    cmd = [sys.executable, str(ROOT / "scripts" / script), *args]
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


def _one_line(p: subprocess.CompletedProcess, message: str) -> str:
    """The process failed as bad input: status 2, one line on stderr containing ``message``
    (after the kernel build's one-line notice, where the command started a build)."""
    lines = p.stderr.strip().splitlines()
    if lines and lines[0].startswith(native.BUILD_NOTICE):
        lines = lines[1:]
    err = "\n".join(lines)
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert "\n" not in err and "Traceback" not in err, err[-2000:]
    assert err.startswith("error: ") and message in err, err
    return err


FLAG4 = "--xla_force_host_platform_device_count=4"


@pytest.mark.parametrize(
    "script, args, env, message",
    [
        ("train.py", [], {"NERFVOL_NATIVE": "banana"}, "NERFVOL_NATIVE='banana': allowed values"),
        ("render.py", ["RUN"], {"NERFVOL_NATIVE": "banana"}, "NERFVOL_NATIVE='banana'"),
        ("eval.py", ["RUN"], {"NERFVOL_HOST_DEVICES": "many"}, "NERFVOL_HOST_DEVICES must be"),
        ("train.py", ["--host-devices", "many"], {"XLA_FLAGS": FLAG4},
         "--host-devices must be 'auto' or a positive integer, got 'many'"),
        ("train.py", ["--host-devices", "0"], {"XLA_FLAGS": FLAG4}, "got '0'"),
        ("train.py", ["--host-devices", "2"], {"XLA_FLAGS": FLAG4},
         f"--host-devices=2 contradicts XLA_FLAGS, which sets {FLAG4}"),
        ("train.py", [], {"XLA_FLAGS": FLAG4[:-1] + "x"}, "the device count must be a positive"),
        ("train.py", [], {"JAX_PLATFORMS": "banana"}, "jax cannot start: Unable to initialize"),
        ("export_mesh.py", ["--exact", "s.toml", "--out", "m.ply"], {"JAX_ENABLE_X64": "maybe"},
         "jax cannot start: invalid truth value 'maybe'"),
        ("train.py", [], {"JAX_NUM_PROCESSES": "2"}, "multi-host needs --coordinator"),
        ("eval.py", ["RUN"], {"CXX": "false", "NERFVOL_NATIVE": "1", "NERFVOL_CACHE": "TMP"},
         "NERFVOL_NATIVE=1 but the fused kernel is unavailable: compiling the fused kernels"),
        ("train.py", ["--frobnicate"], {}, "unrecognized arguments: --frobnicate (see train.py"),
    ],
)  # fmt: skip
@pytest.mark.slow
def test_bad_environment_and_arguments_are_one_line(tmp_path, script, args, env, message):
    out = tmp_path / "run"
    extra = ["--out", str(out), "--no-progress"] if script == "train.py" else []
    env = {k: v.replace("TMP", str(tmp_path)) for k, v in env.items()}
    p = _cli(script, [a.replace("RUN", str(out)) for a in args] + extra, tmp_path, **env)
    _one_line(p, message)
    assert not out.exists()  # nothing written that could be mistaken for a result


def _script_main(name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main


@pytest.mark.parametrize(
    "script, args, message",
    [
        ("render", ["R", "--chunk", "0"], "--chunk must be >= 1 rays, got 0"),
        ("render", ["R", "--fps", "nan"], "--fps must be a finite number > 0, got nan"),
        ("render", ["R", "--tol", "-1"], "--tol must be a finite number > 0, got -1.0"),
        ("render", ["R", "--elevation", "inf"], "--elevation must be a finite number"),
        ("render", ["R", "--frames", "x"], "argument --frames: invalid int value: 'x'"),
        ("render", ["R", "--out", "x.avi"], "--out must be FILE.gif, FILE.mp4 or a folder"),
        ("eval", ["R", "--images-dir", "FILE"], "--images-dir FILE: exists and is not a folder"),
        ("export_mesh", ["R", "--out", "m.ply", "--level", "-1"], "--level must be a finite"),
        ("export_mesh", ["R", "--out", "m.ply", "--surface-opacity", "1"], "must be in (0, 1)"),
        ("export_mesh", ["--out", "m.stl", "R"], "--out must end in .ply or .obj"),
        ("make_dataset", ["s.toml", "--out", "d", "--resolution", "0"], "must be in 1..8192"),
    ],
)
def test_script_arguments_are_one_line(tmp_path, monkeypatch, capsys, script, args, message):
    """Numbers no rendering can use are refused before any work (the scripts' own main, as
    the command line calls it; the run folder need not exist: nothing is loaded)."""
    import warnings

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(warnings, "formatwarning", warnings.formatwarning)  # restored after
    (tmp_path / "FILE").write_text("a file")
    try:
        status = _script_main(script)([a.replace("R", "run") if a == "R" else a for a in args])
    except SystemExit as e:  # argparse
        status = e.code
    err = capsys.readouterr().err.strip()
    assert status == 2 and "\n" not in err and err.startswith("error: ") and message in err, err


def test_run_folder_lock_is_released_by_the_kernel(tmp_path):
    with runlock.hold(tmp_path) as me:
        assert runlock.owner(tmp_path)["pid"] == os.getpid() == me["pid"]
        with pytest.raises(runlock.RunFolderBusy, match=f"in use by pid {os.getpid()} on "):
            with runlock.hold(tmp_path):
                pass
    with runlock.hold(tmp_path):  # released at the end of the block
        pass
    # A holder killed with SIGKILL leaves its lock file (naming it) but not its lock.
    code = "import sys, time; from nerfvol import runlock\nwith runlock.hold(sys.argv[1]):\n"
    code += "    print('held', flush=True); time.sleep(600)"
    holder = subprocess.Popen(
        [sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True
    )
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(runlock.RunFolderBusy, match=f"pid {holder.pid} "):
        with runlock.hold(tmp_path):
            pass
    holder.kill()
    holder.wait()
    assert runlock.owner(tmp_path)["pid"] == holder.pid
    with runlock.hold(tmp_path) as me:
        assert runlock.owner(tmp_path)["pid"] == me["pid"] == os.getpid()


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 600) -> None:
    t0 = time.monotonic()
    while not path.exists():
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() - t0 < timeout, f"{path} never appeared"
        time.sleep(0.02)


@pytest.mark.slow
def test_two_writers_one_run_folder_and_a_damaged_checkpoint(tmp_path):
    """A first run held mid-run (its 2nd checkpoint write) owns its folder: a second
    ``--out`` and a ``--resume`` on it are refused with one line naming the first, which then
    finishes. Its newest checkpoint truncated in a copy, ``--resume`` warns, keeps the damaged
    file (moved to checkpoints/damaged/) and ends bit for bit where the first run ended."""
    (tmp_path / "scene.toml").write_text(TINY_SCENE)
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_CONFIG.format(scene=tmp_path / "scene.toml", cache=tmp_path / "cache"))
    short = ["--set", "train.steps=6", "--set", "train.checkpoint_every=2"]
    run = tmp_path / "run"
    first = _start(tmp_path, ["--config", str(cfg), "--out", str(run), *short], "pause_in_write:2")
    _wait_for(tmp_path / "paused", first)
    assert runlock.owner(run)["pid"] == first.pid
    held = {p.name: p.read_bytes() for p in ckpt.checkpoints(run)}
    assert list(held) == ["step_000000002.npz"]
    owner = f"is in use by pid {first.pid} on "
    for args in (["--config", str(cfg), "--out", str(run), *short], ["--resume", str(run)]):
        _one_line(_cli("train.py", [*args, "--no-progress"], tmp_path), owner)
    assert {p.name: p.read_bytes() for p in ckpt.checkpoints(run)} == held
    (tmp_path / "paused").unlink()
    ((rc, err),) = _wait(first, watch=lambda procs: None)
    assert rc == 0, err[-2000:]
    final = _leaves(run / "checkpoints" / "step_000000006.npz")

    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    newest = copy / "checkpoints" / "step_000000006.npz"
    damaged = newest.read_bytes()[: newest.stat().st_size // 2]
    newest.write_bytes(damaged)
    p = _cli("train.py", ["--resume", str(copy), "--no-progress"], tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    warned = [line for line in p.stderr.splitlines() if line.startswith("warning: ")]
    assert len(warned) == 2 and "Traceback" not in p.stderr, p.stderr[-2000:]
    assert warned[0].startswith(f"warning: checkpoint {newest} is damaged (")
    assert warned[0].endswith(
        f"using the newest intact one, {newest.with_name('step_000000004.npz')}"
    )
    aside = copy / "checkpoints" / "damaged" / newest.name
    assert (
        warned[1] == f"warning: moved the damaged checkpoint {newest} to {aside} (kept, never used)"
    )
    assert aside.read_bytes() == damaged  # kept as it was
    assert (copy / "checkpoints" / "step_000000004.npz").is_file()  # every intact one kept
    resumed = _leaves(newest)
    assert resumed.keys() == final.keys()
    for k in final:
        np.testing.assert_array_equal(resumed[k], final[k], err_msg=k)

    # Every checkpoint damaged: nothing to resume from, one line; a damaged --step: one line.
    for path in (copy / "checkpoints").glob("step_*.npz"):
        path.write_bytes(path.read_bytes()[:100])
    _one_line(
        _cli("train.py", ["--resume", str(copy), "--no-progress"], tmp_path),
        f"no intact checkpoint in {copy / 'checkpoints'}: checkpoint",
    )
    _one_line(
        _cli("eval.py", [str(copy), "--step", "4", "--no-images"], tmp_path),
        f"checkpoint {copy / 'checkpoints' / 'step_000000004.npz'} is damaged",
    )
    assert not (copy / "eval.json").exists()


@pytest.mark.slow
def test_quick_config_trains_on_a_data_folder(tmp_path):
    """configs/quick.toml with --data: its scene.resolution (a scene file's render size) is
    not used; an explicit --set scene.resolution with a data folder is still refused."""
    from nerfvol import data as data_lib
    from nerfvol.config import load as load_config

    (tmp_path / "scene.toml").write_text(TINY_SCENE)
    data_lib.render_dataset(load_scene(tmp_path / "scene.toml"), tmp_path / "data", progress=False)
    quick = ["--config", str(ROOT / "configs" / "quick.toml"), "--data", str(tmp_path / "data")]
    few = ["--set", "train.steps=2", "--set", "eval.num_views=1", "--no-progress"]
    p = _cli("train.py", [*quick, *few, "--out", str(tmp_path / "run")], tmp_path)
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr[-2000:]
    saved = load_config(tmp_path / "run" / "config.toml")
    assert saved.scene.resolution == 0 and saved.data.path == str(tmp_path / "data")
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["steps"] == 2
    p = _cli("train.py", [*quick, *few, "--set", "scene.resolution=16"], tmp_path)
    _one_line(p, "scene.resolution = 16 renders a scene file; with data.path use data.downscale")


@pytest.mark.slow
def test_damaged_kernel_cache_is_rebuilt(tmp_path, stand_in_cxx, monkeypatch):
    """A truncated build in the kernel cache (dlopen would die on it with SIGBUS): the
    command warns in one line, removes it and rebuilds it (with a stand-in compiler that
    links a copy of the real build: the bookkeeping is tested, not the 12 s compile)."""
    good = Path(native.status()["path"])
    cache = tmp_path / "cache"
    cache.mkdir()
    monkeypatch.setenv("CXX", str(stand_in_cxx))  # the build's cache key names the compiler
    monkeypatch.setenv("NERFVOL_CACHE", str(cache))
    damaged = native.library_path()
    damaged.write_bytes(good.read_bytes()[:4096])
    assert "truncated" in native.elf_damage(damaged)
    (tmp_path / "scene.toml").write_text(TINY_SCENE)
    args = ["--exact", "scene.toml", "--resolution", "8", "--no-colors", "--out", "m.ply"]
    p = _cli("export_mesh.py", args, tmp_path, NERFVOL_NATIVE="1")
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr[-2000:]
    assert (
        f"warning: the cached fused kernel {damaged} is damaged (truncated: 4096 "
        f"bytes of {good.stat().st_size}); rebuilding it"
    ) in p.stderr.splitlines(), p.stderr[-2000:]
    assert native.elf_damage(damaged) is None
    assert damaged.read_bytes() == good.read_bytes()  # rebuilt (by the stand-in: a copy)


# The settings a user's shell may hold that used to change what the suite tests.
HOSTILE = {
    "XLA_FLAGS": FLAG4,
    "NERFVOL_NATIVE": "0",
    "NERFVOL_HOST_DEVICES": "many",
    "CXX": "false",
    "JAX_PLATFORMS": "banana",
    "JAX_ENABLE_X64": "1",
    "JAX_DISABLE_JIT": "1",
    "JAX_NUM_PROCESSES": "2",
    "JAX_COORDINATOR_ADDRESS": "127.0.0.1:1",
    "JAX_PROCESS_ID": "0",
}


@pytest.mark.slow
def test_suite_runs_the_same_under_a_hostile_environment(tmp_path):
    """A few representative tests (devices, the fused kernel, the command line, the run lock)
    in a subprocess whose environment holds every setting above: tests/conftest.py scrubs them."""
    tests = [
        "tests/test_devices.py::test_bad_request_is_a_clear_error",
        "tests/test_native.py::test_transmittance_never_rises_and_weights_sum_to_opacity",
        "tests/test_experiment.py::test_cli_bad_key_is_one_line_error",
        "tests/test_faults.py::test_run_folder_lock_is_released_by_the_kernel",
    ]
    env = dict(os.environ, **HOSTILE)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *tests]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0 and f"{len(tests)} passed" in p.stdout, p.stdout[-3000:]
