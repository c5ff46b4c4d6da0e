"""Data-parallel training on a jax.sharding Mesh: 4 forced host devices against 1.

Runs in a subprocess because the device count is fixed when XLA starts
(``XLA_FLAGS=--xla_force_host_platform_device_count=4``).
"""

import json
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent(
    """
    import json
    import jax, jax.numpy as jnp, numpy as np
    from nerfvol import config as C, train as T
    from nerfvol.render import Renderer
    from nerfvol.field import FieldConfig, NeuralField

    assert len(jax.devices()) == 4, jax.devices()
    cfg = C.apply_overrides(C.Config(), ["optim.warmup_steps=2", "optim.lr=5e-3"])
    renderer = Renderer(box_min=(-1.0,) * 3, box_max=(1.0,) * 3, background=(0.1, 0.2, 0.3), num_samples=8, num_fine=4)
    fcfg = FieldConfig(width=16, depth=2, num_freqs=2)
    ff = NeuralField(renderer.box_min, renderer.box_max)
    key = jax.random.PRNGKey(0)
    o = jnp.broadcast_to(jnp.array([0.0, 0.0, 3.0]), (500, 3))
    d = jax.random.normal(key, (500, 3)) * 0.2 + jnp.array([0.0, 0.0, -1.0])
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    c = 0.5 + 0.5 * d
    data = T.RayData(o, d, c)
    out = {}
    for n in (1, 4):
        mesh = T.data_mesh(jax.devices()[:n])
        opt = T.make_optimizer(cfg.optim, 15)
        state = T.init_state(0, fcfg, opt)
        step = T.make_step(ff, renderer, opt, 64, mesh)
        log = T.Logger(1)
        res = T.fit(state, step, data, 15, callbacks=[log], progress=False)
        out[n] = {"loss": [h["loss"] for h in log.history],
                  "params": [np.asarray(x).ravel().tolist() for x in jax.tree_util.tree_leaves(res.state.params)]}
    # Multi-host layout (each host's share as one global array split over the mesh), run here
    # with one process: 500 rays divide by 4 devices, so no padding and the same batches.
    mesh = T.data_mesh()
    sharded = T.shard_training_rays(data, mesh)
    assert len(sharded.origins.sharding.device_set) == 4
    state = T.init_state(0, fcfg, opt)
    step = T.make_step(ff, renderer, opt, 64, mesh, sharded_data=True)
    log = T.Logger(1)
    res = T.fit(state, step, sharded, 15, callbacks=[log], progress=False)
    out["sharded"] = {"loss": [h["loss"] for h in log.history]}
    try:
        T.make_step(ff, renderer, opt, 62, T.data_mesh())
        out["error"] = None
    except C.ConfigError as e:
        out["error"] = str(e)
    print("RESULT" + json.dumps(out))
    """
)


@pytest.mark.slow
def test_four_devices_match_one_device(host_devices_env):
    env = host_devices_env(4)
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(l for l in proc.stdout.splitlines() if l.startswith("RESULT"))
    out = json.loads(line[len("RESULT") :])
    one, four = out["1"], out["4"]
    assert len(one["loss"]) == 15
    # Same global batch and seed: the only difference is the order of the gradient reduction.
    assert one["loss"] == pytest.approx(four["loss"], rel=1e-4)
    for a, b in zip(one["params"], four["params"]):
        assert a == pytest.approx(b, rel=1e-3, abs=1e-5)
    assert one["loss"] == pytest.approx(out["sharded"]["loss"], rel=1e-4)
    assert out["error"] and "does not divide by the 4 devices" in out["error"]
