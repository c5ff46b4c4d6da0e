"""The multiresolution grid encoding against references that cannot share its bugs.

References: trilinear functions (which trilinear interpolation must reproduce exactly), a
pure-Python integer hash and corner enumeration, and a chi-square test of the hash's spread.
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from nerfvol.encoding import (
    HASH_PRIMES,
    ROW_ALIGN,
    GridSpec,
    GridTables,
    grid_corners,
    grid_spec,
    hash_vertices,
    hashgrid_encode,
    init_hashgrid,
)

DTYPES = ["float32", "float64"]
encode = jax.jit(hashgrid_encode)  # one compilation per shape instead of one per primitive


def py_hash(i, j, k, log2_t):
    """The spatial hash in Python integers (arbitrary precision, reduced mod 2^32 by hand)."""
    h = (i * HASH_PRIMES[0]) ^ (j * HASH_PRIMES[1]) ^ (k * HASH_PRIMES[2])
    return (h % 2**32) % 2**log2_t


def py_row(spec: GridSpec, level: int, i, j, k) -> int:
    """Table row of vertex (i, j, k) of ``level`` from the documented layout."""
    n = spec.resolutions[level]
    if spec.dense[level]:
        local = i + (n + 1) * (j + (n + 1) * k)
    else:
        local = py_hash(i, j, k, spec.log2_table_size)
    return spec.offsets[level] + local


def trilinear(coef, p):
    """A trilinear function of ``p [..., 3]``: sum over {1, x, y, z, xy, xz, yz, xyz}."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    terms = [1.0 + 0 * x, x, y, z, x * y, x * z, y * z, x * y * z]
    return sum(c * t for c, t in zip(coef, terms, strict=True))


def vertex_pos(ijk, n):
    return -1.0 + 2.0 * np.asarray(ijk, np.float64) / n


@pytest.mark.parametrize("dtype", DTYPES)
def test_dense_levels_interpolate_trilinear_functions_exactly(dtype):
    spec = grid_spec(3, 2, 9, 12, 2)  # resolutions 2, 4, 9: all dense ((9 + 1)^3 <= 4096)
    assert all(spec.dense)
    rng = np.random.default_rng(0)
    coefs = rng.normal(size=(len(spec.resolutions), 2, 8))
    table = np.zeros((spec.num_rows, 2))
    for lev, n in enumerate(spec.resolutions):
        for i, j, k in itertools.product(range(n + 1), repeat=3):
            p = vertex_pos((i, j, k), n)
            for f in range(2):
                table[py_row(spec, lev, i, j, k), f] = trilinear(coefs[lev, f], p)
    x = rng.uniform(-1, 1, size=(500, 3))
    x[:6] = [[-1, -1, -1], [1, 1, 1], [1, -1, 0.3], [0, 0, 0], [0.5, 0.5, 0.5], [-1, 1, -1]]
    with jax.enable_x64(dtype == "float64"):
        g = GridTables(jnp.asarray(table, dtype), spec)
        out = np.asarray(encode(g, jnp.asarray(x, dtype)))
        assert out.dtype == np.dtype(dtype)
    want = np.stack(
        [trilinear(coefs[lev, f], x) for lev in range(3) for f in range(2)], axis=-1
    )  # level-major: level 0's F features first
    tol = 1e-12 if dtype == "float64" else 2e-5
    np.testing.assert_allclose(out, want, atol=tol * np.abs(want).max())


def test_hashed_level_is_exact_where_the_hash_has_no_collision():
    spec = GridSpec((64,), log2_table_size=12, features=1)  # 65^3 vertices > 4096: hashed
    assert spec.dense == (False,)
    # A 3x3x3-cell block whose 64 vertices hash to distinct rows (found deterministically).
    block = None
    for a in itertools.product(range(0, 60, 7), repeat=3):
        verts = list(itertools.product(*[range(c, c + 4) for c in a]))
        if len({py_hash(*v, 12) for v in verts}) == len(verts):
            block = a, verts
            break
    assert block is not None
    a, verts = block
    coef = np.random.default_rng(1).normal(size=8)
    table = np.random.default_rng(2).normal(size=(spec.num_rows, 1))  # others: noise
    for v in verts:
        table[py_row(spec, 0, *v), 0] = trilinear(coef, vertex_pos(v, 64))
    lo, hi = vertex_pos(a, 64), vertex_pos(np.add(a, 3), 64)
    x = np.random.default_rng(3).uniform(lo, hi, size=(300, 3))
    with jax.enable_x64(True):
        out = np.asarray(encode(GridTables(jnp.asarray(table), spec), jnp.asarray(x)))
    np.testing.assert_allclose(out[:, 0], trilinear(coef, x), atol=1e-12)


def test_values_are_continuous_across_cell_faces():
    spec = grid_spec(4, 3, 40, 10, 2)  # dense and hashed levels
    assert True in spec.dense and False in spec.dense
    with jax.enable_x64(True):
        g = init_hashgrid(jax.random.PRNGKey(0), spec, scale=1.0, dtype=jnp.float64)
        rng = np.random.default_rng(4)
        base = rng.uniform(-0.9, 0.9, size=(200, 3))
        for lev, n in enumerate(spec.resolutions):
            # Put each point's first coordinate exactly on a face of this level's grid.
            face = base.copy()
            face[:, 0] = vertex_pos(np.round((base[:, 0] + 1) * n / 2), n)
            h = 1e-9
            left, right, on = (
                np.asarray(encode(g, jnp.asarray(face + s * np.array([h, 0, 0]))))
                for s in (-1.0, 1.0, 0.0)
            )
            # Slope of level l is at most 2 * max|table| / (2 / N_l) per unit x; a jump would
            # be O(1).
            bound = 4 * h * max(spec.resolutions)
            assert np.max(np.abs(left - right)) < bound, lev
            assert np.max(np.abs(on - left)) < bound, lev


def test_hash_matches_an_integer_reference_and_is_deterministic():
    rng = np.random.default_rng(5)
    ijk = rng.integers(0, 2**16, size=(1000, 3))
    ijk[:3] = [[0, 0, 0], [2**16 - 1] * 3, [1, 2, 3]]
    got = np.asarray(jax.jit(hash_vertices, static_argnums=1)(jnp.asarray(ijk, jnp.int32), 14))
    want = np.array([py_hash(*map(int, v), 14) for v in ijk])
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(got, np.asarray(hash_vertices(jnp.asarray(ijk, jnp.int32), 14)))
    assert got.min() >= 0 and got.max() < 2**14


def _chi2_p(rows, buckets):
    counts = np.bincount(rows, minlength=buckets)
    return stats.chisquare(counts).pvalue


def test_hash_spreads_indices_uniformly_chi_square():
    # H0: the vertices of a whole grid (and of a random sample of a fine one) fall into the
    # T buckets uniformly. Reject at p < 1e-3. The same test rejects a poor hash (the sum of
    # the coordinates), so it has the power to fail.
    log2_t = 12
    grid = np.stack(np.meshgrid(*[np.arange(96)] * 3, indexing="ij"), -1).reshape(-1, 3)
    rows = np.asarray(hash_vertices(jnp.asarray(grid, jnp.int32), log2_t))
    assert _chi2_p(rows, 2**log2_t) > 1e-3
    sample = np.random.default_rng(6).integers(0, 4096, size=(2**18, 3))
    rows = np.asarray(hash_vertices(jnp.asarray(sample, jnp.int32), log2_t))
    assert _chi2_p(rows, 2**log2_t) > 1e-3
    assert _chi2_p(grid.sum(-1) % 2**log2_t, 2**log2_t) < 1e-3


def test_gradients_reach_only_the_eight_corners_of_each_level():
    spec = grid_spec(5, 4, 64, 11, 3)
    assert True in spec.dense and False in spec.dense
    g = init_hashgrid(jax.random.PRNGKey(1), spec)
    x = np.array([0.3141, -0.2718, 0.5772])
    coef = jax.random.normal(jax.random.PRNGKey(2), (spec.output_size,))
    grad = jax.jit(jax.grad(lambda gr: jnp.sum(hashgrid_encode(gr, jnp.asarray(x)) * coef)))(
        g
    ).table
    touched = set(np.flatnonzero(np.any(np.asarray(grad) != 0, axis=-1)).tolist())
    want = set()
    for lev, n in enumerate(spec.resolutions):
        i0 = np.floor((x + 1) / 2 * n).astype(int)
        for c in itertools.product((0, 1), repeat=3):
            want.add(py_row(spec, lev, *(i0 + np.array(c))))
    assert touched == want
    # Per level the corner weights sum to 1: the level's gradient sums to its coefficients.
    per_level = [
        np.asarray(grad)[o : o + r].sum(0) for o, r in zip(spec.offsets, spec.rows, strict=True)
    ]
    np.testing.assert_allclose(np.concatenate(per_level), np.asarray(coef), rtol=1e-5, atol=1e-6)


def test_corner_rows_are_in_range_for_any_input():
    spec = grid_spec(4, 4, 100, 10, 2)
    x = jnp.array([[-1.0, 1.0, 0.0], [5.0, -7.0, 1e30], [-1e30, 0.5, 1.0], [jnp.nan, 0.0, 0.0]])
    rows, w = jax.jit(lambda xx: grid_corners(spec, xx))(x)
    assert rows.shape == (4, 4, 8) and w.shape == (4, 4, 8)
    assert int(rows.min()) >= 0 and int(rows.max()) < spec.num_rows
    np.testing.assert_allclose(np.asarray(w[:3]).sum(-1), 1.0, rtol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("dtype", DTYPES)
def test_jit_vmap_grad_and_finite_gradients_at_and_outside_the_box(dtype):
    with jax.enable_x64(dtype == "float64"):
        spec = grid_spec(4, 4, 80, 10, 2)
        g = init_hashgrid(jax.random.PRNGKey(3), spec, dtype=jnp.dtype(dtype))
        x = jnp.asarray(
            [[1.0, 1.0, 1.0], [-1.0, -1.0, -1.0], [1.0, -1.0, 0.2], [3.0, -2.0, 0.5],
             [1e6, -1e6, 1e30], [0.1, 0.2, 0.3]],
            dtype,
        )  # fmt: skip
        out = encode(g, x)
        assert out.shape == (6, spec.output_size) and out.dtype == jnp.dtype(dtype)
        if dtype == "float32":  # eager (op by op) agrees with jit
            np.testing.assert_allclose(hashgrid_encode(g, x), out, rtol=1e-6)
        np.testing.assert_allclose(
            jax.jit(jax.vmap(hashgrid_encode, (None, 0)))(g, x), out, rtol=1e-6
        )
        # Outside points are clamped to the box: (3, -2, 0.5) reads the face point (1, -1, 0.5).
        np.testing.assert_allclose(
            out[3], encode(g, jnp.asarray([[1.0, -1.0, 0.5]], dtype))[0], rtol=1e-6
        )

        def loss(gr, xx):
            return jnp.sum(hashgrid_encode(gr, xx) ** 2)

        gt, gx = jax.jit(jax.grad(loss, argnums=(0, 1)))(g, x)
        assert bool(jnp.all(jnp.isfinite(gt.table))) and bool(jnp.all(jnp.isfinite(gx)))
        # No position gradient through the clamp (the clamped coordinates of rows 3 and 4).
        assert float(jnp.abs(gx[3, :2]).max()) == 0.0 and float(jnp.abs(gx[4]).max()) == 0.0
        assert float(jnp.abs(gx[3, 2])) > 0.0
        assert float(jnp.abs(gx[5]).max()) > 0.0


def test_shapes_and_bad_inputs_are_clear_errors():
    spec = grid_spec(2, 2, 8, 8, 2)
    g = init_hashgrid(jax.random.PRNGKey(0), spec)
    with pytest.raises(ValueError, match=r"shape \[\.\.\., 3\], got \(4, 2\)"):
        jax.jit(hashgrid_encode)(g, jnp.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"table has shape \(10, 2\)"):
        hashgrid_encode(GridTables(jnp.zeros((10, 2)), spec), jnp.zeros((4, 3)))
    with pytest.raises(ValueError, match="float"):
        hashgrid_encode(g, jnp.zeros((4, 3), jnp.int32))
    with pytest.raises(ValueError, match="GridTables"):
        hashgrid_encode(g.table, jnp.zeros((4, 3)))
    with pytest.raises(ValueError, match="min_res"):
        grid_spec(4, 64, 16, 12, 2)
    with pytest.raises(ValueError, match="log2_table_size"):
        GridSpec((4,), 40, 2)
    with pytest.raises(ValueError, match="resolutions"):
        GridSpec((4, 0), 10, 2)


def test_level_layout_follows_the_spec():
    spec = grid_spec(6, 16, 512, 16, 2)
    assert spec.resolutions[0] == 16 and spec.resolutions[-1] == 512
    ratios = np.diff(np.log(spec.resolutions))
    np.testing.assert_allclose(ratios, ratios.mean(), atol=0.03)  # geometric (rounded)
    assert spec.dense == (True, True, False, False, False, False)  # 17^3, 33^3 <= 2^16 < 65^3
    assert spec.rows[:2] == (17**3, 33**3) and spec.rows[2:] == (2**16,) * 4
    assert spec.offsets[1] == 17**3
    # Padded with rows no level reads to a whole number of ROW_ALIGN rows (zeros).
    used = sum(spec.rows)
    assert spec.num_rows % ROW_ALIGN == 0 and 0 <= spec.num_rows - used < ROW_ALIGN
    # The static spec rides in the pytree: one leaf, and jit sees it as structure.
    g = init_hashgrid(jax.random.PRNGKey(0), spec)
    assert len(jax.tree_util.tree_leaves(g)) == 1
    assert float(jnp.abs(g.table).max()) <= 1e-4
    assert g.table.shape == (spec.num_rows, 2) and not np.any(np.asarray(g.table[used:]))
