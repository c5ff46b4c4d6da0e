"""Test your own field: does it learn an exact scene in a fixed step budget?

Copy this file next to your field and run ``python -m pytest -q test_my_field.py``. The field
here is a dense 32^3 voxel grid with trilinear interpolation; replace ``init`` and
``grid_field`` with yours (any ``field_fn(params, x, d) -> (sigma, rgb)`` in world units).
``converges`` trains it through nerfvol's own training step on the tiny built-in scene
"spheres" (32 x 32 views, exact renders cached on disk) and compares test views with the
exact solution; ``target_db`` makes it raise, with the PSNR curve, if the field falls short.
"""

import jax
import jax.numpy as jnp
import numpy as np

from nerfvol.testing import converges

RES = 32  # grid cells per axis over the scene box [-1, 1]^3
CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
BUDGET = dict(steps=200, lr=0.05, target_db=30.0)  # deterministic: steps, not seconds


def init(key):
    return {"grid": 0.1 * jax.random.normal(key, (RES, RES, RES, 4))}


def grid_field(params, x, d=None):
    """Density and colour at world positions ``x [..., 3]``, trilinear in the grid."""
    u = (jnp.clip(x, -1.0, 1.0) + 1.0) * 0.5 * (RES - 1)  # [-1, 1] -> [0, RES - 1]
    lo = jnp.clip(jnp.floor(u), 0, RES - 2)
    f = (u - lo)[..., None, :]
    c = jnp.broadcast_to(jnp.asarray(CORNERS, x.dtype), lo.shape[:-1] + (8, 3))
    w = jnp.prod(jnp.where(c == 1, f, 1 - f), axis=-1)  # [..., 8] trilinear weights
    idx = (lo[..., None, :] + c).astype(jnp.int32) @ jnp.array([RES * RES, RES, 1], jnp.int32)
    v = jnp.sum(w[..., None] * params["grid"].reshape(-1, 4)[idx], axis=-2)
    return jax.nn.softplus(10.0 * v[..., 0]), jax.nn.sigmoid(v[..., 1:])


def test_grid_field_converges(nerfvol_scene):  # fixture from nerfvol's pytest plugin
    result = converges(grid_field, init, scene=nerfvol_scene, **BUDGET)
    assert result.steps_to(25.0) <= 100, result.summary()
