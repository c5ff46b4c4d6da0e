"""The exact solver against references that cannot share its bugs.

- float64 brute-force midpoint quadrature (>= 1e5 points per ray) on the raw field queries
  ``scene.density`` / ``scene.emission``;
- closed forms written independently here in ``decimal`` (50 digits) for slab geometries;
- ``math.erfc`` / brute force for the Gaussian optical depth.
"""

from __future__ import annotations

import math
from decimal import Decimal, getcontext

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfvol.scenes import Box, Ellipsoid, GaussianBlob, Scene, Shell, Sphere, euler_xyz, solve
from nerfvol.scenes import primitives as P
from nerfvol.scenes.solver import _batcher_layers, _sort_columns, depth_factor

getcontext().prec = 50
BOUNDS = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))


def brute_force(scene, o, d, n=200_000):
    """Midpoint rule on [near, far] with the raw queries; per-step alpha compositing (exact
    for constant steps, so the only error is O(sigma h) at the jumps)."""
    o, d = np.atleast_2d(o), np.atleast_2d(d)
    with jax.enable_x64(True):
        near, far, _ = scene.ray_bounds(o, d)
        near, far = np.asarray(near), np.asarray(far)
        u = (np.arange(n) + 0.5) / n
        t = near[:, None] + u * (far - near)[:, None]  # [R, n]
        dt = (far - near)[:, None]
        x = o[:, None, :] + t[..., None] * d[:, None, :]
        q = jax.jit(lambda x: (scene.density(x), scene.emission(x)))
        sig, col = (np.asarray(v) for v in q(jnp.asarray(x)))
    tau = sig * dt / n
    excl = np.cumsum(tau, axis=-1) - tau
    T = np.exp(-excl)
    a = -np.expm1(-tau)
    total = np.sum(tau, axis=-1)
    color = np.einsum("rn,rnc->rc", T * a, col) + np.exp(-total)[:, None] * np.asarray(
        scene.background
    )
    return color, -np.expm1(-total), np.sum(T * a * t, axis=-1)


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_sorting_network_sorts():
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        for n in range(1, 25):
            x = rng.normal(size=(n, 64))
            x[:, :8] = np.round(x[:, :8])  # ties
            out = np.stack(_sort_columns([jnp.asarray(r) for r in x])) if n else x
            np.testing.assert_array_equal(out, np.sort(x, axis=0))
        assert all(len(set(sum(layer, ()))) == 2 * len(layer) for layer in _batcher_layers(16))


def test_depth_factor_matches_decimal():
    def ref(t):
        t = Decimal(t)
        if t < Decimal("1e-3"):  # the series, exactly
            return float(
                sum((-1) ** n * (n - 1) * t ** (n - 1) / math.factorial(n) for n in range(2, 12))
            )
        return float((1 - (-t).exp() * (1 + t)) / t)

    ts = np.array([0, 1e-300, 1e-12, 1e-6, 1e-3, 0.1, 0.2499, 0.25, 0.2501, 0.5, 1, 3, 37, 40, 1e6])
    with jax.enable_x64(True):
        g = np.asarray(depth_factor(jnp.asarray(ts)))
    r = np.array([ref(t) for t in ts])
    np.testing.assert_allclose(g, r, rtol=4e-15, atol=0)


HARD = Scene(
    [
        Sphere((0.0, 0.0, 0.0), 0.6, 3.0, (1.0, 0.2, 0.1)),
        Box((0.3, 0.1, 0.0), (0.8, 0.7, 0.6), 8.0, (0.1, 0.9, 0.2)),
        Shell((-0.2, 0.3, 0.1), 0.35, 0.7, 5.0, (0.1, 0.2, 1.0)),
        Ellipsoid(
            (0.1, -0.3, 0.4),
            (0.25, 0.6, 0.3),
            12.0,
            (1.0, 1.0, 0.0),
            P.as_matrix3(euler_xyz((20, 30, 40))),
        ),
    ],
    background=(0.2, 0.3, 0.4),
    bounds=BOUNDS,
)


@pytest.mark.slow
def test_hard_scene_matches_brute_force():
    rng = np.random.default_rng(1)
    o = np.concatenate([rng.normal(size=(6, 3)) * 0.2 + [0.0, 0.0, 4.0], [[0.05, 0.3, 0.1]]])
    target = rng.normal(size=(7, 3)) * 0.4
    target[-1] = [2.0, 1.0, -3.0]  # the last ray starts inside several primitives
    d = unit(target - o)
    gt = solve(HARD, o, d)
    color, opacity, depth = brute_force(HARD, o, d, n=400_000)
    # Brute force error is O(sigma h) at each jump: h ~ 1e-5, sigma <= 12.
    np.testing.assert_allclose(gt.color, color, atol=2e-5)
    np.testing.assert_allclose(gt.opacity, opacity, atol=2e-5)
    np.testing.assert_allclose(gt.depth, depth, atol=1e-4)
    assert np.all(gt.error_bound == 0)
    assert HARD.ground_truth_kind().color == "exact"


def test_misses_and_tangents_are_exactly_background():
    bg = np.array([0.123456789, 0.3, 0.7])
    scene = Scene(
        [
            Sphere((0.0, 0.0, 0.0), 0.5, 10.0, (1.0, 0.0, 0.0)),
            Box((0, 0, 0), (0.4, 0.4, 0.4), 5.0, (0, 1, 0)),
        ],
        background=tuple(bg),
        bounds=BOUNDS,
    )
    o = np.array(
        [
            [-3.0, 0.5, 0.0],  # tangent to the sphere (zero-length chord), misses the box
            [-3.0, 0.0, 0.5],  # tangent at the pole
            [-3.0, 1.0, 1.0],  # misses everything inside the bounds
            [-3.0, 5.0, 0.0],  # misses the bounds
            [-3.0, 0.2, 0.2],  # along an edge of the box, inside the sphere -> not background
        ]
    )
    d = np.tile([1.0, 0.0, 0.0], (5, 1))
    gt = solve(scene, o, d)
    for i in range(4):
        assert np.array_equal(gt.color[i], bg), i
        assert gt.opacity[i] == 0 and gt.depth[i] == 0 and gt.depth_normalized[i] == 0
    # The edge ray sees the sphere only (the box is open: edges and faces are not inside).
    chord = 2 * np.sqrt(0.25 - 0.08)
    assert gt.opacity[4] == pytest.approx(-np.expm1(-10 * chord), rel=1e-14)


def slab_reference(edges, sigmas, colors, bg, t0=0.0):
    """Decimal closed form for consecutive slabs [edges[k], edges[k+1]] along a ray."""
    T = Decimal(1)
    col = [Decimal(0)] * 3
    depth = Decimal(0)
    for k, s in enumerate(sigmas):
        a, b, s = Decimal(edges[k]) - Decimal(t0), Decimal(edges[k + 1]) - Decimal(t0), Decimal(s)
        D = b - a
        alpha = 1 - (-(s * D)).exp()
        col = [c + T * alpha * Decimal(colors[k][i]) for i, c in enumerate(col)]
        # int_a^b t s e^{-s (t - a)} dt = a alpha + (1 - e^{-sD}(1 + sD)) / s
        depth += T * (a * alpha + (1 - (-(s * D)).exp() * (1 + s * D)) / s)
        T *= (-(s * D)).exp()
    col = [c + T * Decimal(b_) for c, b_ in zip(col, bg, strict=True)]
    return np.array([float(c) for c in col]), float(1 - T), float(depth)


@pytest.mark.slow
def test_sigma_from_1e_minus_6_to_1e6_in_one_scene():
    # Touching boxes along x (coincident faces), densities over 12 decades.
    edges = [-1.2, -0.6, -0.2, 0.1, 0.35, 0.5, 0.9]
    sigmas = [1e-6, 1e-3, 1.0, 30.0, 1e3, 1e6]
    colors = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (0, 1, 1), (1, 0, 1)]
    prims = [
        Box(
            ((edges[k] + edges[k + 1]) / 2, 0, 0),
            (edges[k + 1] - edges[k], 1, 1),
            sigmas[k],
            colors[k],
        )
        for k in range(6)
    ]
    bg = (0.1, 0.2, 0.3)
    scene = Scene(prims, background=bg, bounds=BOUNDS)
    o = np.array([[-3.0, 0.1, -0.2], [-0.4, 0.0, 0.0], [0.2, 0.0, 0.0]])  # outside, inside x2
    d = np.tile([1.0, 0.0, 0.0], (3, 1))
    gt = solve(scene, o, d)
    for r, start in enumerate((-1.2, -0.4, 0.2)):
        k0 = max(i for i in range(6) if edges[i] <= start)
        e = [start, *edges[k0 + 1 :]]
        col, op, depth = slab_reference(e, sigmas[k0:], colors[k0:], bg, t0=o[r, 0])
        np.testing.assert_allclose(gt.color[r], col, rtol=1e-13, atol=1e-16)
        assert gt.opacity[r] == pytest.approx(op, rel=1e-13)
        assert gt.depth[r] == pytest.approx(depth, rel=1e-12)
    # The faint first slab alone (a ray inside it): colour ~ 1e-6 still to ~1e-13 relative.
    gt = solve(scene, np.array([[-1.0, 0, 0]]), np.array([[0.0, 1.0, 0.0]]))
    col, op, depth = slab_reference([0.0, 0.5], [1e-6], [colors[0]], bg, t0=0.0)
    np.testing.assert_allclose(gt.color[0], col, rtol=1e-13)
    assert gt.depth[0] == pytest.approx(depth, rel=1e-12)


@pytest.mark.slow
def test_coincident_and_nested_primitives():
    # Two coincident spheres == one sphere with summed density and density-weighted colour.
    a = Sphere((0, 0, 0), 0.7, 2.0, (1.0, 0.0, 0.0))
    b = Sphere((0, 0, 0), 0.7, 6.0, (0.0, 0.0, 1.0))
    merged = Sphere((0, 0, 0), 0.7, 8.0, (0.25, 0.0, 0.75))
    rng = np.random.default_rng(2)
    o = rng.normal(size=(16, 3)) * 0.3 + [0, 0, 4]
    d = unit(rng.normal(size=(16, 3)) * 0.2 - o)
    g1 = solve(Scene([a, b], bounds=BOUNDS), o, d)
    g2 = solve(Scene([merged, Sphere((9, 9, 9), 0.1, 1.0, (0, 0, 0))], bounds=BOUNDS), o, d)
    np.testing.assert_allclose(g1.color, g2.color, rtol=1e-13, atol=1e-16)
    np.testing.assert_allclose(g1.depth, g2.depth, rtol=1e-13, atol=1e-16)
    # Nested spheres seen from their common centre: closed form along any direction.
    nested = Scene(
        [Sphere((0, 0, 0), 0.3, 10.0, (1, 0, 0)), Sphere((0, 0, 0), 1.0, 1.0, (0, 1, 0))],
        bounds=BOUNDS,
    )
    gt = solve(nested, np.zeros((4, 3)), unit(rng.normal(size=(4, 3))))
    col, op, depth = slab_reference(
        [0, 0.3, 1.0], [11.0, 1.0], [(10 / 11, 1 / 11, 0), (0, 1, 0)], (0, 0, 0)
    )
    for i in range(4):
        np.testing.assert_allclose(gt.color[i], col, rtol=1e-13)
        assert gt.depth[i] == pytest.approx(depth, rel=1e-13)


@pytest.mark.slow
def test_shell_seen_through_its_cavity():
    scene = Scene(
        [Shell((0, 0, 0), 0.5, 0.8, 4.0, (0.2, 0.9, 0.3))], background=(0, 0, 0.1), bounds=BOUNDS
    )
    o, d = np.array([[-3.0, 0.0, 0.0], [-3.0, 0.6, 0.0]]), np.array([[1.0, 0, 0], [1.0, 0, 0]])
    gt = solve(scene, o, d)
    # Through the centre: two chords of 0.3 each, nothing in between.
    T1 = math.exp(-4 * 0.3)
    assert gt.opacity[0] == pytest.approx(1 - T1 * T1, rel=1e-14)
    ref = brute_force(scene, o, d, n=300_000)
    np.testing.assert_allclose(gt.color, ref[0], atol=1e-5)
    np.testing.assert_allclose(gt.depth, ref[2], atol=3e-5)


# ----------------------------------------------------------------------------- Gaussian blobs


@pytest.mark.slow
def test_gaussian_optical_depth_closed_form_including_far_tails():
    blob = GaussianBlob(
        (0.0, 0.0, 0.0), (0.1, 0.2, 0.15), 7.0, (1, 1, 1), P.as_matrix3(euler_xyz((10, 50, -20)))
    )
    p = P.pack([blob])
    with jax.enable_x64(True):
        pc = P.cast(p, jnp.float64)
        o = np.array([[-3.0, 0.0, 0.0], [-3.0, 0.6, 0.0], [-3.0, 2.5, 0.3], [1.5, 0.0, 0.0]])
        d = unit(
            [[1.0, 0, 0], [1.0, 0.02, 0], [1.0, 0, 0.01], [1.0, 0, 0]]
        )  # last: all in the tail
        g = P.gauss_on_ray(pc, jnp.asarray(o), jnp.asarray(d))
        t1 = np.array([0.0, 1.0, 2.0, 0.0])
        t2 = np.array([6.0, 3.5, 2.9, 1.0])
        tau = np.asarray(P.gauss_optical_depth(g, jnp.asarray(t1), jnp.asarray(t2)))[:, 0]

        def midpoint(n):
            out = []
            for r in range(4):
                t = t1[r] + (np.arange(n) + 0.5) / n * (t2[r] - t1[r])
                x = o[r] + t[:, None] * d[r]
                out.append(np.sum(np.asarray(P.density(pc, jnp.asarray(x)))) * (t2[r] - t1[r]) / n)
            return np.array(out)

        # Smooth integrand: midpoint is O(h^2), so one Richardson step is still brute force.
        ref = (4 * midpoint(400_000) - midpoint(200_000)) / 3
    assert ref[2] < 1e-50 and 0 < ref[3] < 1e-30  # genuinely far out in the tails
    np.testing.assert_allclose(tau, ref, rtol=1e-11)


BLOBS = Scene(
    [
        GaussianBlob((0.0, 0.0, 0.0), (0.8, 0.6, 0.7), 1.5, (0.9, 0.6, 0.3)),
        GaussianBlob((0.5, -0.3, 0.2), (0.3, 0.3, 0.3), 4.0, (0.9, 0.6, 0.3)),
    ],
    background=(0.05, 0.05, 0.1),
    bounds=BOUNDS,
)


@pytest.mark.slow
def test_single_colour_blobs_exact_colour_numerical_depth():
    rng = np.random.default_rng(3)
    o = rng.normal(size=(6, 3)) * 0.3 + [0.0, -4.0, 0.5]
    d = unit(rng.normal(size=(6, 3)) * 0.3 - o)
    gt = solve(BLOBS, o, d)
    color, opacity, depth = brute_force(BLOBS, o, d, n=100_000)
    # Smooth integrand: the brute force is second-order accurate here.
    np.testing.assert_allclose(gt.opacity, opacity, rtol=1e-9)
    np.testing.assert_allclose(gt.color, color, rtol=1e-9)
    np.testing.assert_allclose(gt.depth, depth, rtol=1e-9)
    assert np.all(gt.error_bound < 1e-10)
    kind = BLOBS.ground_truth_kind()
    assert kind.color == "exact" and kind.depth == "numerical"
    # Density at the bounds is not ~0 (needed by the convergence tests).
    assert float(BLOBS.density(jnp.array([1.5, 0.0, 0.0]))) > 0.1


@pytest.mark.slow
def test_mixed_colours_blobs_and_hard_primitives_numerical():
    scene = Scene(
        [
            GaussianBlob((0.0, 0.0, 0.0), (0.5, 0.6, 0.4), 3.0, (1.0, 0.2, 0.1)),
            GaussianBlob((0.4, 0.2, 0.0), (0.3, 0.3, 0.3), 5.0, (0.2, 0.5, 1.0)),
            Sphere((0.0, 0.0, 0.3), 0.3, 400.0, (0.0, 1.0, 0.0)),  # stiff inside a blob
        ],
        background=(0.1, 0.1, 0.1),
        bounds=BOUNDS,
    )
    o = np.array([[-3.0, 0.0, 0.0], [-3.0, 0.1, 0.25], [-3.0, 1.2, 1.2], [0.0, 0.0, 0.3]])
    d = unit([[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [0.3, 1.0, 0.2]])
    gt = solve(scene, o, d)
    color, opacity, depth = brute_force(scene, o, d, n=1_000_000)
    np.testing.assert_allclose(gt.opacity, opacity, atol=3e-6)  # O(sigma h) at the sphere
    np.testing.assert_allclose(gt.color, color, atol=3e-6)
    np.testing.assert_allclose(gt.depth, depth, atol=1e-5)
    assert np.all(gt.error_bound < 1e-10)
    assert scene.ground_truth_kind().color == "numerical"


@pytest.mark.slow
def test_field_queries_jit_vmap_float32():
    f = jax.jit(jax.vmap(lambda x: (HARD.density(x), HARD.emission(x))))
    x = jnp.array([[0.0, 0.0, 0.0], [1.4, 1.4, 1.4], [0.3, 0.1, 0.0]], dtype=jnp.float32)
    s, c = f(x)
    assert s.dtype == jnp.float32 and c.shape == (3, 3)
    assert float(s[1]) == 0 and np.all(np.asarray(c[1]) == 0)
    # Origin: inside the sphere (3, red-ish), the box (8, green) and the ellipsoid? no.
    inside = [
        p for p in HARD.primitives if float(Scene([p], bounds=BOUNDS).density(jnp.zeros(3))) > 0
    ]
    sig = sum(p.sigma for p in inside)
    col = sum(p.sigma * np.asarray(p.color) for p in inside) / sig
    assert float(s[0]) == pytest.approx(sig, rel=1e-6)
    np.testing.assert_allclose(np.asarray(c[0]), col, rtol=1e-6)


# ------------------------------------------------------- narrow blobs: graded brute force


def along_ray(blob, o, d):
    """Closest approach ``tc`` and along-ray standard deviation of ``blob`` on ``o + t d``,
    from its covariance (independent of the solver's whitening)."""
    Ci = np.linalg.inv(blob.covariance())
    a = d @ Ci @ d
    return -(d @ Ci @ (o - np.asarray(blob.center))) / a, 1.0 / np.sqrt(a)


def graded_reference(scene, o, d, n_global=4000, n_local=4000, span=14.0):
    """Per-cell alpha compositing of the raw field queries (midpoint samples, float64) on a
    grid of ``n_global`` uniform cells over ``[near, far]`` merged with ``n_local`` cells over
    ``tc +- span std`` of every blob; three levels (each cell split 1, 2, 4 times) and
    Richardson extrapolation (second-order scheme). Returns ``(color, opacity, depth)`` of the
    finest extrapolation and their uncertainty ``|ref(2, 4) - ref(1, 2)|``, per ray."""
    q = jax.jit(lambda x: (scene.density(x), scene.emission(x)))
    out, unc = [], []
    for r in range(len(o)):
        with jax.enable_x64(True):
            near, far, _ = (float(v[0]) for v in scene.ray_bounds(o[r : r + 1], d[r : r + 1]))
        edges = [np.linspace(near, far, n_global + 1)]
        for blob in scene.primitives:
            tc, std = along_ray(blob, o[r], d[r])
            edges.append(np.clip(tc + std * np.linspace(-span, span, n_local + 1), near, far))
        base = np.unique(np.concatenate(edges))
        levels = []
        for split in (1, 2, 4):
            u = np.arange(split + 1) / split
            t = np.unique((base[:-1, None] + np.diff(base)[:, None] * u[None, :]).ravel())
            mid, h = 0.5 * (t[:-1] + t[1:]), np.diff(t)
            with jax.enable_x64(True):
                sig, col = (np.asarray(v) for v in q(jnp.asarray(o[r] + mid[:, None] * d[r])))
            # Sums in extended precision: ~1e5 cells would otherwise round at ~1e-12.
            tau = sig.astype(np.longdouble) * h
            T = np.exp(-(np.cumsum(tau) - tau))
            w = T * -np.expm1(-tau)
            total = np.sum(tau)
            color = w @ col.astype(np.longdouble) + np.exp(-total) * np.asarray(scene.background)
            levels.append(np.concatenate([color, [-np.expm1(-total), w @ mid]]))
        r1 = (4 * levels[1] - levels[0]) / 3
        r2 = (4 * levels[2] - levels[1]) / 3
        out.append(r2)
        unc.append(np.abs(r2 - r1))
    return np.array(out), np.array(unc)


def narrow_case(rel_std, tau, offset=0.0):
    """A blob of along-ray std ``rel_std`` times the 3-unit segment and optical depth ``tau``
    inside a wide blob of another colour; rays along +y at ``x = 0.123`` (+ ``offset``)."""
    std = rel_std * 3.0
    peak = tau / (np.sqrt(2 * np.pi) * std)
    scene = Scene(
        [
            GaussianBlob((0.123, 0.0, 0.0), (std, std, std), peak, (1.0, 0.1, 0.0)),
            GaussianBlob((0.0, 0.0, 0.0), (0.8, 0.8, 0.8), 0.2, (0.0, 0.2, 1.0)),
        ],
        background=(0.05, 0.05, 0.1),
        bounds=BOUNDS,
    )
    o = np.array([[0.123, -2.9, 0.0], [0.123 + offset * std, -2.9, 0.0]])
    return scene, o, np.tile([0.0, 1.0, 0.0], (2, 1))


SHEET = Scene(
    [
        GaussianBlob((0.0, 0.0, 0.0), (0.5, 0.5, 5e-4), 398.9, (1.0, 0.3, 0.1)),
        GaussianBlob((0.3, 0.0, 0.0), (0.4, 0.4, 0.4), 1.0, (0.1, 0.8, 0.3)),
    ],
    background=(0.05, 0.05, 0.1),
    bounds=BOUNDS,
)


def sheet_case(grazing: bool):
    if grazing:  # nearly in the sheet's plane: along-ray std from 0.05 to 0.5
        d = unit([[1.0, 0.0, 1e-3], [1.0, 0.3, 1e-2], [1.0, 0.0, 1e-1]])
        o = np.array([[-3.0, 0.05, -3e-3], [-3.0, -0.7, -3e-2], [-3.0, 0.1, -0.3]])
    else:  # face-on: a camera in front of the sheet
        o = np.tile([0.0, 0.0, -3.2], (3, 1))
        d = unit(np.array([[0.5, 0.5, 0.3], [0.3, 0.2, 0.0], [-0.4, 0.1, 0.05]]) - o)
    return SHEET, o, d


CASES = {
    "issue: std 1e-3 tau 0.1 in a wide blob": lambda: narrow_case(1e-3 / 3, 0.1, 2.0),
    "std 1e-2 of the segment, tau 3": lambda: narrow_case(1e-2, 3.0, 1.5),
    "std 1e-4 of the segment, tau 1": lambda: narrow_case(1e-4, 1.0, 0.7),
    "std 1e-6 of the segment, tau 0.5": lambda: narrow_case(1e-6, 0.5, 3.0),
    "std 1e-5 of the segment, tau 30 (refined)": lambda: narrow_case(1e-5, 30.0, 0.3),
    "sheet face-on (issue)": lambda: sheet_case(False),
    "sheet at grazing angles": lambda: sheet_case(True),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_narrow_blobs_within_error_bound_of_graded_brute_force(case):
    scene, o, d = CASES[case]()
    gt = solve(scene, o, d)
    ref, unc = graded_reference(scene, o, d)
    got = np.concatenate([gt.color, gt.opacity[:, None], gt.depth[:, None]], axis=-1)
    assert np.all(unc < 1e-10), unc  # the reference itself has converged
    assert np.all(gt.error_bound < 1e-10) and np.all(gt.error_bound > 0)
    # Opacity is a closed form; colour and depth are within the bound (+ the referee's own
    # uncertainty and rounding of its sums).
    np.testing.assert_allclose(got[:, 3], ref[:, 3], rtol=1e-12, atol=2 * unc[:, 3].max())
    slack = gt.error_bound[:, None] + 2 * unc + 1e-13
    assert np.all(np.abs(got - ref) <= slack), (np.abs(got - ref), slack)


def test_gauss_kronrod_rule_exactness():
    from nerfvol.scenes.solver import _WG, _WK, _XK, GK_N

    assert len(_XK) == 2 * GK_N + 1 and np.all(np.diff(_XK) > 0) and _XK[GK_N] == 0.0
    xg, wg = np.polynomial.legendre.leggauss(GK_N)
    np.testing.assert_allclose(_XK[1::2], xg, atol=1e-15)  # Gauss nodes embedded
    np.testing.assert_allclose(_WG, wg, rtol=1e-14)
    for p in range(3 * GK_N + 4):
        exact = 2.0 / (p + 1) if p % 2 == 0 else 0.0
        k, g = _WK @ _XK**p, _WG @ _XK[1::2] ** p
        if p <= 3 * GK_N + 1:
            assert k == pytest.approx(exact, abs=1e-14), p
        if p <= 2 * GK_N - 1:
            assert g == pytest.approx(exact, abs=1e-14), p
    assert _WK @ _XK ** (3 * GK_N + 3) != pytest.approx(2.0 / (3 * GK_N + 4), abs=1e-10)


def test_extreme_blob_densities_finite_and_bounded():
    # Peak densities 1e30 (opaque at ~11 std before the centre) and 1e-30, std 1e-4.
    for peak, wide in ((1e30, 0.2), (1e-30, 1e-30)):
        scene = Scene(
            [
                GaussianBlob((0.0, 0.0, 0.0), (1e-4, 1e-4, 1e-4), peak, (1.0, 0.0, 0.0)),
                GaussianBlob((0.0, 0.0, 0.0), (0.8, 0.8, 0.8), wide, (0.0, 0.0, 1.0)),
            ],
            background=(0.0, 1.0, 0.0),
            bounds=BOUNDS,
        )
        o, d = np.array([[0.0, -2.9, 0.0]]), np.array([[0.0, 1.0, 0.0]])
        gt = solve(scene, o, d)
        assert np.all(np.isfinite(gt.color)) and np.isfinite(gt.depth).all()
        assert gt.error_bound[0] < 1e-10
        if peak > 1:
            # Everything behind the opaque blob is hidden. It stops the ray where its own
            # optical depth reaches ~1 (t1, ~11 std before its centre); its colour is weighted
            # by the wide blob's transmittance there.
            tc, std = along_ray(scene.primitives[0], o[0], d[0])
            lo_, hi_ = tc - 20 * std, tc
            for _ in range(
                200
            ):  # bisection for peak std sqrt(pi/2) erfc(-(t - tc)/(std sqrt2)) = 1
                mid = 0.5 * (lo_ + hi_)
                depth_n = (
                    peak * std * np.sqrt(np.pi / 2) * math.erfc(-(mid - tc) / (std * np.sqrt(2)))
                )
                lo_, hi_ = (mid, hi_) if depth_n < 1 else (lo_, mid)
            t1 = lo_
            assert tc - 12 * std < t1 < tc - 10 * std
            s = 0.8 * np.sqrt(2.0)
            tau_w = wide * 0.8 * np.sqrt(np.pi / 2) * (math.erf((t1 - 2.9) / s) + math.erf(1.5 / s))
            assert gt.opacity[0] == 1.0 and gt.color[0, 1] == 0.0
            assert gt.color[0, 0] == pytest.approx(math.exp(-tau_w), abs=3 * std * wide)
            # depth: the wide blob's share in front (midpoint rule, smooth) + red at ~t1.
            t = 1.4 + (np.arange(100_000) + 0.5) / 100_000 * (t1 - 1.4)
            sw = wide * np.exp(-0.5 * ((t - 2.9) / 0.8) ** 2)
            Tw = np.exp(-(np.cumsum(sw) - 0.5 * sw) * (t1 - 1.4) / 100_000)
            front = np.sum(t * sw * Tw) * (t1 - 1.4) / 100_000
            assert gt.depth[0] == pytest.approx(front + gt.color[0, 0] * t1, abs=3 * std)
        else:
            np.testing.assert_allclose(gt.color[0], [0.0, 1.0, 0.0], atol=1e-28)


# ----------------------------------------------------------------------- input contract


def test_solve_rejects_non_finite_input():
    o, d = np.array([[0.0, -2.9, 0.0], [0.1, -2.9, 0.0]]), np.array([[0.0, 1.0, 0.0]] * 2)
    for field, bad in (("origins", np.nan), ("origins", np.inf), ("directions", np.nan)):
        oo, dd = o.copy(), d.copy()
        (oo if field == "origins" else dd)[1, 0] = bad
        with pytest.raises(ValueError, match=field):
            solve(BLOBS, oo, dd)
    for kw in ({"near": np.array([0.0, np.nan])}, {"far": np.array([np.inf, 4.0])}):
        with pytest.raises(ValueError, match="near" if "near" in kw else "far"):
            solve(HARD, o, d, **kw)
    with pytest.raises(ValueError, match="far < near"):
        solve(HARD, o, d, near=2.0, far=1.0)
    with pytest.raises(ValueError, match="zero length"):
        solve(HARD, o, np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0]]))


def test_solve_renormalises_directions_within_tolerance_and_rejects_beyond():
    from nerfvol.scenes.solver import DIRECTION_TOL

    rng = np.random.default_rng(5)
    o = rng.normal(size=(4, 3)) * 0.2 + [0.0, -3.5, 0.2]
    d = unit(-o + rng.normal(size=(4, 3)) * 0.2)
    for scene in (HARD, BLOBS):
        ref = solve(scene, o, d)
        # |d| = 1 + 9e-7 (the issue) and 1 - 0.9 DIRECTION_TOL: the same ray, the same answer.
        for scale in (1 + 9e-7, 1 - 0.9 * DIRECTION_TOL):
            got = solve(scene, o, d * scale)
            np.testing.assert_allclose(got.depth, ref.depth, rtol=1e-13, atol=1e-15)
            np.testing.assert_allclose(got.color, ref.color, rtol=1e-13, atol=1e-15)
        with pytest.raises(ValueError, match="not unit length"):
            solve(scene, o, d * (1 + 2 * DIRECTION_TOL))
