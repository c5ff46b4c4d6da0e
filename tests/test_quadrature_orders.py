"""Convergence orders of the quadrature rules on exact fields (``nerfvol.quadrature``).

Rays from a test-rig view are rendered with the TRUE field at n = 32, 128, 512 uniform
intervals (float64, so that rounding is ~1e-15 and every error below is quadrature error) and
compared with the exact solver (``nerfvol.testing.quadrature_errors``: the check users run on
their own renderers, with ``quadrature_order``); the order is the least-squares slope of log(colour RMSE) against
log(n) over those 16x in n.

Expected orders and the bands asserted (why):

- Smooth Gaussian blobs whose density is non-zero at near and far (the box cuts their tails):
  left-end constant -1 (a one-sided rectangle rule), midpoint constant -2, linear -2 (both
  second order for smooth sigma, c), jittered constant -1.5. The jittered RMSE over rays AND
  keys is a random error: each interval contributes an independent zero-mean error of size
  O(delta^2) (a uniform sample of a smooth function errs by O(delta) times delta), so the
  standard deviation of the sum of n of them is O(sqrt(n) delta^2) = O(n^-1.5); its bias is
  O(n^-2) and does not show. Bands: +-0.15 for the deterministic rules (measured -0.99,
  -2.00 on synthetic_scenes/blobs.toml: already asymptotic at n = 32); +-0.2 for jitter (measured
  -1.51), since 8 keys x 256 rays estimate an RMSE to ~3%, which moves a 16x-range slope by
  ~0.02, plus a little pre-asymptotic bias.
- Hard primitives (a sphere and a box of moderate density, sigma delta <= 0.2 at n = 32) whose
  surfaces fall inside intervals, not on fenceposts: every rule is -1, because the interval that
  holds a jump is integrated with O(1) relative error, an O(delta) error per jump. Band +-0.25:
  the per-ray error is delta times a function of the jump's fractional position in its interval,
  which changes pseudo-randomly with n, so the RMSE over 256 rays fluctuates by ~5-10% from one
  n to the next (measured -1.03, -1.14, -1.00, -1.02 for left, midpoint, linear, jitter; with
  64 rays and n from 16 the spread was -0.9 to -1.4).

The depth (composite ``depth_when_empty="zero"``: sum_i w_i m_i) must converge to the solver's
unnormalised ``int t sigma T dt`` at the midpoint rule's order, which checks that the two are
the same definition (a ``T_final * far`` term would leave an O(1) offset).

The classic NeRF formulation (last interval's delta = 1e10, left placement) must show an error
floor on the blob scene, whose density at the far bound is not ~0: the remaining transmittance
T(far) is absorbed in the last interval with that sample's colour instead of showing the
background, an O(T(far)) bias that does not depend on n; the proper left-end rule keeps
decreasing as 1/n on the same rays.
"""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol import quadrature as Q
from nerfvol import testing as NT
from nerfvol.scenes import Box, GaussianBlob, Scene, Sphere, packed_field

ROOT = Path(__file__).resolve().parents[1]
NS = (32, 128, 512)
N_RAYS = 256
N_KEYS = 8
ORDER_CONFIGS = {
    "left": (Q.Config("constant", "left"), -1.0),
    "midpoint": (Q.Config("constant", "midpoint"), -2.0),
    "linear": (Q.Config("linear", "fencepost"), -2.0),
    "jitter": (Q.Config("constant", "jitter"), -1.5),
}
BAND = {"left": 0.15, "midpoint": 0.15, "linear": 0.15, "jitter": 0.2}
JUMP_BAND = 0.25
CLASSIC = Q.Config("constant", "left", classic=True)


def smooth_scene():
    """The ``blobs`` scene file if present, else an equivalent two-blob scene."""
    path = ROOT / "synthetic_scenes" / "blobs.toml"
    if path.exists():
        from nerfvol.scenes.loader import load_scene

        return load_scene(path)
    return Scene(
        [
            GaussianBlob((0.2, 0.0, 0.0), (0.8, 0.7, 0.9), 2.0, (1.0, 0.5, 0.2)),
            GaussianBlob((-0.4, 0.3, 0.2), (0.5, 0.6, 0.4), 3.0, (0.1, 0.3, 1.0)),
        ],
        background=(0.2, 0.2, 0.2),
        name="blobs (built-in)",
    )


def jump_scene():
    """Moderate densities (sigma <= 2), surfaces at generic positions along the rays."""
    return Scene(
        [
            Sphere((0.2, 0.1, 0.0), 0.7, 2.0, (0.9, 0.3, 0.2)),
            Box((-0.5, -0.3, 0.2), (0.8, 0.9, 0.7), 1.0, (0.2, 0.8, 0.4)),
        ],
        background=(0.1, 0.1, 0.3),
        name="jumps",
    )


field = packed_field  # the exact field, parameters = the packed scene


ray_set = NT.ray_set  # n fixed rays of test view 0 that hit the bounds box (float64)


def measure(scenes, configs, ns):
    """Colour/opacity/depth errors ``{scene: {config: [errors at each n]}}`` in float64:
    ``nerfvol.testing.quadrature_errors`` (one compile per n serves both scenes)."""
    out = {s.name: {} for s in scenes}
    for name, cfg in configs.items():
        errs = NT.quadrature_errors(
            lambda n, cfg=cfg: Q.make_renderer(field, n, cfg),
            scenes,
            ns,
            n_rays=N_RAYS,
            n_keys=N_KEYS if cfg.random else 1,
        )
        for s in scenes:
            out[s.name][name] = errs[s.name]
    return out


@pytest.fixture(scope="module")
def scenes():
    return smooth_scene(), jump_scene()


@pytest.fixture(scope="module")
def results(scenes):
    configs = {k: v[0] for k, v in ORDER_CONFIGS.items()}
    out = measure(scenes, configs, NS)
    classic = measure(scenes[:1], {"classic": CLASSIC}, NS)
    out[scenes[0].name].update(classic[scenes[0].name])
    return out


def slope(errs, metric="color_rmse"):
    return Q.loglog_slope(NS, [e[metric] for e in errs])


@pytest.mark.slow
@pytest.mark.parametrize("name", list(ORDER_CONFIGS))
def test_smooth_orders(results, scenes, name):
    errs = results[scenes[0].name][name]
    expected = ORDER_CONFIGS[name][1]
    k = slope(errs)
    assert abs(k - expected) <= BAND[name], (name, k, [e["color_rmse"] for e in errs])
    # Real convergence, not a flat line that happens to fit: the error falls at every step.
    c = [e["color_rmse"] for e in errs]
    assert all(b < a for a, b in zip(c, c[1:], strict=False)), c
    # Opacity (transmittance) converges at the same order.
    assert abs(slope(errs, "opacity_rmse") - expected) <= BAND[name] + 0.05


@pytest.mark.parametrize("name", list(ORDER_CONFIGS))
def test_jump_orders_are_first(results, scenes, name):
    errs = results[scenes[1].name][name]
    k = slope(errs)
    assert abs(k - (-1.0)) <= JUMP_BAND, (name, k, [e["color_rmse"] for e in errs])
    # And the second-order rules lose their advantage: midpoint/linear at n=512 are within a
    # factor 10 of left-end (on the smooth scene they are > 100x better there).
    if name in ("midpoint", "linear"):
        left = results[scenes[1].name]["left"][-1]["color_rmse"]
        assert errs[-1]["color_rmse"] > left / 10
        smooth_left = results[scenes[0].name]["left"][-1]["color_rmse"]
        assert results[scenes[0].name][name][-1]["color_rmse"] < smooth_left / 100


def test_depth_matches_solver_definition(results, scenes):
    """Composite depth (zero for the transmitted part) converges to int t sigma T dt."""
    errs = results[scenes[0].name]["midpoint"]
    assert abs(slope(errs, "depth_rmse") + 2.0) <= 0.15
    assert errs[-1]["depth_rmse"] < 1e-5  # depths are ~4 units: 3e-6 relative


def test_smooth_scene_has_density_at_the_bounds(scenes):
    """Precondition of the orders and the classic-floor test: sigma(near), sigma(far) > 0."""
    s = scenes[0]
    o, d, near, far = ray_set(s)
    with jax.enable_x64(True):
        x_near = jnp.asarray(o + near[:, None] * d)
        x_far = jnp.asarray(o + far[:, None] * d)
        s_near, s_far = (np.asarray(field(s.packed, x)[0]) for x in (x_near, x_far))
    assert np.median(s_near) > 1e-2 and np.median(s_far) > 1e-2, (
        np.median(s_near),
        np.median(s_far),
    )


def test_classic_1e10_has_an_error_floor(results, scenes):
    res = results[scenes[0].name]
    classic = [e["color_rmse"] for e in res["classic"]]
    proper = [e["color_rmse"] for e in res["left"]]
    # The classic error does not decrease with n (within 10% over 16x in n) ...
    assert classic[-1] > 0.9 * classic[0], classic
    assert abs(slope(res["classic"])) < 0.05
    # ... and sits far above the proper left-end rule, which keeps decreasing like 1/n.
    assert proper[-1] < proper[0] / 8, proper
    assert classic[-1] > 20 * proper[-1], (classic, proper)
    # Opacity shows the same floor: the 1e10 interval absorbs the transmitted light.
    assert res["classic"][-1]["opacity_rmse"] > 20 * res["left"][-1]["opacity_rmse"]
