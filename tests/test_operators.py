"""MFPM operators: patch tests, convergence rates, gradients, transforms, bad input."""

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mfpm_jax as mf
from mfpm_jax._operators import build_weights

AX = "xyz"


def grid(n, dim, jitter=0.0, seed=0):
    """A regular grid on [0, 1]^dim; interior points jittered by jitter * h."""
    h = 1.0 / (n - 1)
    g = np.stack(np.meshgrid(*[np.linspace(0, 1, n)] * dim, indexing="ij"), -1).reshape(-1, dim)
    if jitter:
        inner = np.all((g > h / 2) & (g < 1 - h / 2), axis=1)
        rng = np.random.default_rng(seed)
        g[inner] += jitter * h * rng.uniform(-1, 1, (inner.sum(), dim))
    return g, h


def exact_derivatives(f, x):
    return _exact_derivatives(f, jnp.asarray(x))


@functools.partial(jax.jit, static_argnums=0)
def _exact_derivatives(f, x):
    val = f(x)
    jac = jax.vmap(jax.grad(lambda p: f(p[None])[0]))(x)
    hes = jax.vmap(jax.hessian(lambda p: f(p[None])[0]))(x)
    out = {"value": val}
    dim = x.shape[1]
    for a in range(dim):
        out[AX[a]] = jac[:, a]
    for a, b in itertools.combinations_with_replacement(range(dim), 2):
        name = AX[a] + AX[b] if a == b else {(0, 1): "xy", (1, 2): "yz", (0, 2): "xz"}[(a, b)]
        out[name] = hes[:, a, b]
    return out


def quadratic(dim, seed=1):
    c = np.random.default_rng(seed).normal(size=(1 + dim + dim * (dim + 1) // 2,))

    def f(x):
        terms = [jnp.ones_like(x[:, 0])] + [x[:, a] for a in range(dim)]
        terms += [
            x[:, a] * x[:, b] for a, b in itertools.combinations_with_replacement(range(dim), 2)
        ]
        return sum(ci * t for ci, t in zip(c, terms))

    return f


def weights_for(points, kind):
    if kind == "voronoi":
        return mf.voronoi_volumes(points), False
    if kind == "unit":
        return None, False
    return None, True


@pytest.mark.parametrize("dim,n", [(1, 25), (2, 12), (3, 6)])
@pytest.mark.parametrize("jitter", [0.0, 0.3])
@pytest.mark.parametrize("kind", ["voronoi", "unit", "kernel"])
@pytest.mark.parametrize("variant", ["mfpm", "msph"])
def test_quadratic_fields_reproduced(dim, n, jitter, kind, variant):
    p, _ = grid(n, dim, jitter)
    idx, mask = mf.neighbours(p, mf.DEFAULT_K[dim])
    vol, kern = weights_for(p, kind)
    ops = mf.operators(p, idx, vol, mask, variant=variant, kernel=kern)
    f = quadratic(dim)
    got = ops.apply(f(jnp.asarray(p)))
    ex = exact_derivatives(f, p)
    expected_names = set(mf.derivative_names(dim, variant))
    assert set(got) == expected_names
    for name, v in got.items():
        scale = float(jnp.max(jnp.abs(ex[name]))) or 1.0
        assert float(jnp.max(jnp.abs(v - ex[name]))) / scale <= 1e-9, name


def test_rows_sum_to_zero_and_vector_apply():
    p, _ = grid(10, 2, 0.3)
    idx, mask = mf.neighbours(p, 9)
    ops = mf.operators(p, idx, None, mask)
    for w in ops.weights.values():
        np.testing.assert_allclose(np.sum(w, axis=1), 0.0, atol=1e-8)
    u = np.random.default_rng(0).normal(size=(len(p), 2))
    both = ops.apply(u)
    np.testing.assert_allclose(both["xy"][:, 1], ops.apply(u[:, 1])["xy"], rtol=1e-12)


def fitted_order(hs, errs):
    return np.polyfit(np.log(hs), np.log(errs), 1)[0]


@pytest.mark.parametrize("jitter,k", [(0.0, 9), (0.3, 13)])
def test_convergence_2d(jitter, k):
    # RMS over all particles, boundary included. (On jittered clouds the max norm picks the
    # worst of ever more random stencils as N grows, which hides the rate.)
    f = lambda x: jnp.sin(2.0 * x[:, 0] + 1.0) * jnp.cos(1.5 * x[:, 1]) + jnp.exp(x[:, 0] * x[:, 1])
    hs, errs = [], {}
    for n in (11, 17, 25, 37, 55):
        p, h = grid(n, 2, jitter, seed=n)
        idx, mask = mf.neighbours(p, k)
        ops = mf.operators(p, idx, mf.voronoi_volumes(p), mask)
        got, ex = ops.apply(f(jnp.asarray(p))), exact_derivatives(f, p)
        hs.append(h)
        for r in ops.names:
            errs.setdefault(r, []).append(float(jnp.sqrt(jnp.mean((got[r] - ex[r]) ** 2))))
    for r in ("x", "y"):
        assert fitted_order(hs, errs[r]) >= 1.8, (r, errs[r])
    for r in ("xx", "yy", "xy"):
        # boundary particles have one-sided stencils: their second derivatives are O(h)
        assert fitted_order(hs, errs[r]) >= 0.9, (r, errs[r])


def test_interior_second_derivatives_second_order_on_regular_grid():
    f = lambda x: jnp.sin(2.0 * x[:, 0] + 1.0) * jnp.cos(1.5 * x[:, 1])
    hs, errs = [], []
    for n in (11, 17, 25, 37):
        p, h = grid(n, 2)
        idx, mask = mf.neighbours(p, 9)
        ops = mf.operators(p, idx, None, mask)
        inner = np.all((p > 0.2) & (p < 0.8), axis=1)
        got, ex = ops.apply(f(jnp.asarray(p))), exact_derivatives(f, p)
        hs.append(h)
        errs.append(max(float(jnp.max(jnp.abs(got[r] - ex[r])[inner])) for r in ("xx", "xy")))
    assert fitted_order(hs, errs) >= 1.8, errs


@pytest.mark.parametrize(
    "dim,ns",
    [(1, (21, 41, 81, 161)), pytest.param(3, (5, 7, 9, 11, 13), marks=pytest.mark.slow)],
)
def test_convergence_1d_3d(dim, ns):
    f = lambda x: jnp.sin(1.3 * jnp.sum(x, axis=1) + 0.2)
    hs, e1, e2 = [], [], []
    for n in ns:
        p, h = grid(n, dim, 0.2, seed=n)
        idx, mask = mf.neighbours(p, mf.DEFAULT_K[dim])
        ops = mf.operators(p, idx, None, mask)
        got, ex = ops.apply(f(jnp.asarray(p))), exact_derivatives(f, p)
        hs.append(h)
        e1.append(float(jnp.max(jnp.abs(got["x"] - ex["x"]))))
        e2.append(float(jnp.sqrt(jnp.mean((got["xx"] - ex["xx"]) ** 2))))
    assert fitted_order(hs, e1) >= 1.7, e1
    assert fitted_order(hs, e2) >= 0.9, e2


def test_subset_of_derivatives_matches_full_build():
    p, _ = grid(9, 3, 0.2)
    idx, mask = mf.neighbours(p, 19)
    full = mf.operators(p, idx, None, mask)
    part = mf.operators(p, idx, None, mask, derivatives=("x", "yz"))
    assert part.names == ("x", "yz")
    for r in part.names:
        np.testing.assert_allclose(part.weights[r], full.weights[r], rtol=1e-9, atol=1e-9)


def test_scaling_keeps_conditioning_bounded():
    conds = []
    for n in (11, 41, 161):
        p, _ = grid(n, 2, 0.2)
        idx, mask = mf.neighbours(p, 9)
        ops = mf.operators(p, idx, None, mask)
        conds.append(np.median(mf.condition_numbers(ops, p)))
    # Without scaling the condition number grows like 1/h^2 (16x per level here).
    assert conds[-1] / conds[0] < 2.0, conds


def test_grad_wrt_points_matches_finite_differences():
    p, _ = grid(7, 2, 0.3)
    idx, mask = mf.neighbours(p, 9)
    u = jnp.asarray(np.sin(3 * p[:, 0]) * np.cos(2 * p[:, 1]))
    vol = mf.voronoi_volumes(p)

    def loss(q):
        ops = mf.operators(q, idx, vol, mask)
        out = ops.apply(u)
        return jnp.sum(out["xx"] ** 2) + jnp.sum(out["x"] * out["y"])

    q = jnp.asarray(p)
    g = jax.grad(loss)(q)
    rng = np.random.default_rng(3)
    for i in rng.choice(len(p), 4, replace=False):
        for c in range(2):
            e = jnp.zeros_like(q).at[i, c].set(1e-6)
            fd = (loss(q + e) - loss(q - e)) / 2e-6
            assert abs(float(g[i, c]) - float(fd)) <= 1e-5 * max(1.0, abs(float(fd))), (i, c)


def test_no_recompilation_on_same_shapes():
    p, _ = grid(8, 2, 0.2)
    idx, mask = mf.neighbours(p, 9)
    mf.operators(p, idx, None, mask)
    before = build_weights._cache_size()
    mf.operators(p + 1e-3, idx, None, mask)
    ops = mf.operators(p * 1.01, idx, None, mask)
    assert build_weights._cache_size() == before
    ops.apply(np.ones(len(p)))
    from mfpm_jax._operators import _apply

    n_apply = _apply._cache_size()
    ops.apply(np.zeros(len(p)))
    assert _apply._cache_size() == n_apply


def test_tie_complete_neighbourhoods_on_grid():
    p, _ = grid(9, 2)
    idx_k = mf.knn(p, 6)
    assert idx_k.shape == (len(p), 6) and np.array_equal(idx_k[:, 0], np.arange(len(p)))
    idx, mask = mf.neighbours(p, 6)
    centre = 4 * 9 + 4
    # 6 nearest = self + 4 edge neighbours + 1 diagonal; the tie completes the 4 diagonals.
    assert mask[centre].sum() == 9
    d = p[idx[centre][mask[centre]]] - p[centre]
    np.testing.assert_allclose(d.sum(axis=0), 0.0, atol=1e-12)  # point-symmetric
    assert np.array_equal(idx[:, 0], np.arange(len(p)))
    assert np.all(idx[~mask] == np.broadcast_to(np.arange(len(p))[:, None], idx.shape)[~mask])


def test_tied_shells_wider_than_the_first_query_are_complete():
    # 3D grid, k = 8: self + 6 faces + 1 of the 12 edge neighbours at sqrt(2) h, so the tie
    # completes to 19, wider than the first query holds: the query must grow, and every row
    # must keep exactly the points within its k-th distance (brute force).
    p, _ = grid(7, 3)
    idx, mask = mf.neighbours(p, 8)
    centre = (3 * 7 + 3) * 7 + 3
    assert mask[centre].sum() == 19
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    ds = np.sort(d, axis=1)
    cut = ds[:, 7] * (1 + 1e-6) + 1e-12 * ds[:, 1]  # neighbours' default tie_rtol
    for i in range(len(p)):
        assert set(idx[i][mask[i]]) == set(np.flatnonzero(d[i] <= cut[i])), i


def test_morton_order_is_a_permutation_that_localises():
    rng = np.random.default_rng(0)
    p = rng.uniform(size=(4000, 2))
    perm = mf.morton_order(p)
    assert np.array_equal(np.sort(perm), np.arange(len(p)))
    step = lambda q: np.median(np.linalg.norm(np.diff(q, axis=0), axis=1))
    assert step(p[perm]) < 0.2 * step(p)


@pytest.mark.parametrize(
    "points,k,match",
    [
        (np.array([[0.0, 0.0], [np.nan, 1.0], [1.0, 1.0]]), 2, "NaN"),
        (np.zeros((5,)), 2, "shape"),
        (np.zeros((5, 4)), 2, "dim"),
        (np.array([[0.0, 0.0], [1.0, 1.0], [1.0, 1.0]]), 2, "duplicate"),
        (np.random.default_rng(0).uniform(size=(5, 2)), 9, "exceeds"),
        (np.random.default_rng(0).uniform(size=(5, 2)), 1, "k >= 2"),
    ],
)
def test_bad_input_to_neighbours(points, k, match):
    with pytest.raises(ValueError, match=match):
        mf.neighbours(points, k)
    with pytest.raises(ValueError, match=match):
        mf.knn(points, k)


def test_too_few_neighbours_raises():
    p, _ = grid(6, 2, 0.2)
    idx, mask = mf.neighbours(p, 5)
    with pytest.raises(ValueError, match="increase k"):
        mf.operators(p, idx, None, mask)


def test_collinear_neighbours_raise_and_name_particle():
    x = np.linspace(0, 1, 12)
    p = np.stack([x, 2 * x], axis=1)  # all on one line
    idx, mask = mf.neighbours(p, 7)
    with pytest.raises(ValueError, match="collinear"):
        mf.operators(p, idx, None, mask)


def test_tracer_refused_by_host_only_functions():
    p, _ = grid(5, 2)
    with pytest.raises(ValueError, match="host-only"):
        jax.jit(lambda q: mf.neighbours(q, 9)[0])(p)


def test_operator_argument_checks():
    p, _ = grid(6, 2)
    idx, mask = mf.neighbours(p, 9)
    with pytest.raises(ValueError, match="derivatives"):
        mf.operators(p, idx, None, mask, derivatives=("zz",))
    with pytest.raises(ValueError, match="variant"):
        mf.operators(p, idx, None, mask, variant="sph")
    with pytest.raises(ValueError, match="self first"):
        mf.operators(p, idx[:, ::-1], None, mask[:, ::-1])
    with pytest.raises(ValueError, match="volumes"):
        mf.operators(p, idx, -np.ones(len(p)), mask)


def test_build_kernel_is_batched_over_subsets():
    p, _ = grid(8, 2, 0.2)
    idx, mask = mf.neighbours(p, 9)
    x = jnp.asarray(p)
    w = jnp.where(jnp.asarray(mask), 1.0, 0.0).at[:, 0].set(0.0)
    full, _, _ = build_weights(x, x[idx], w, names=("x",))
    rows = np.arange(10, 20)
    part, _, _ = build_weights(x[rows], x[idx[rows]], w[rows], names=("x",))
    np.testing.assert_allclose(part["x"], full["x"][rows], rtol=1e-12)
