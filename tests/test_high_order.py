"""Taylor order 3 and 4 operators: exactness, convergence rates, stencils, Kirsch, gradients."""

import functools
import hashlib
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import AX, polynomial, polynomial_derivatives

import mfpm_jax as mf
from mfpm_jax._operators import unknowns
from mfpm_jax._stencils import COND_MAX, STENCIL_K

NAMES = {
    1: ("x", "xx"),
    2: ("x", "y", "xx", "yy", "xy"),
    3: ("x", "y", "z", "xx", "yy", "zz", "xy", "yz", "xz"),
}


def cloud(n, dim, jitter, seed=0):
    """A grid on [0, 1]^dim with n points a side, interior points jittered by jitter * h."""
    h = 1.0 / (n - 1)
    g = np.stack(np.meshgrid(*[np.linspace(0, 1, n)] * dim, indexing="ij"), -1).reshape(-1, dim)
    inner = np.all((g > h / 2) & (g < 1 - h / 2), axis=1)
    rng = np.random.default_rng(seed)
    g[inner] += jitter * h * rng.uniform(-1, 1, (inner.sum(), dim))
    return g, h, ~inner


def table(points, boundary, dim, order):
    k, kb = STENCIL_K[dim, order]
    k_rows = np.where(boundary, kb, k)
    return mf.neighbours(points, k_rows)


def derivatives(f, x):
    """The field's values (``"value"``) and exact first and second derivatives, by autodiff,
    as numpy arrays: one jitted program per field and cloud, where eager autodiff would
    compile every primitive on its own."""
    return jax.tree.map(np.asarray, _derivatives(f, jnp.asarray(x)))


@functools.partial(jax.jit, static_argnums=0)
def _derivatives(f, x):
    jac = jax.vmap(jax.grad(lambda p: f(p[None])[0]))(x)
    hes = jax.vmap(jax.hessian(lambda p: f(p[None])[0]))(x)
    out = {"value": f(x)} | {AX[a]: jac[:, a] for a in range(x.shape[1])}
    for a, b in itertools.combinations_with_replacement(range(x.shape[1]), 2):
        out["".join(sorted(AX[a] + AX[b]))] = hes[:, a, b]
    return out


def test_unknowns_count_every_monomial():
    counts = {(d, p): len(unknowns(d, "mfpm", p)) for d in (1, 2, 3) for p in (2, 3, 4)}
    assert counts == {
        (1, 2): 2,
        (1, 3): 3,
        (1, 4): 4,
        (2, 2): 5,
        (2, 3): 9,
        (2, 4): 14,
        (3, 2): 9,
        (3, 3): 19,
        (3, 4): 34,
    }
    assert unknowns(2, "mfpm", 4)[:5] == mf.derivative_names(2)


@pytest.mark.parametrize(
    ("dim", "order", "n"), [(1, 3, 25), (1, 4, 25), (2, 3, 11), (2, 4, 11), (3, 3, 7), (3, 4, 8)]
)
def test_polynomial_exactness(dim, order, n):
    """At order p every derivative is exact for polynomials of degree p, at every particle:
    interior and one-sided boundary stencils, on a cloud jittered by 0.3 h."""
    p, h, boundary = cloud(n, dim, 0.3)
    nbr, mask = table(p, boundary, dim, order)
    ops = mf.operators(p, nbr, mf.voronoi_volumes(p), mask, order=order)
    assert ops.order == order and set(ops.weights) == set(NAMES[dim])
    f = polynomial(dim, order)
    want = polynomial_derivatives(f, p, dim)
    got = ops.apply(want["value"])
    for name in NAMES[dim]:
        scale = np.max(np.abs(want[name]))
        err = np.max(np.abs(np.asarray(got[name]) - want[name])) / scale
        assert err < 1e-8, (name, err)
    # One degree more is not reproduced: the test can tell the orders apart.
    g = polynomial(dim, order + 1, seed=5)
    exact = polynomial_derivatives(g, p, dim)
    miss = np.asarray(ops.apply(exact["value"])["x"]) - exact["x"]
    assert np.max(np.abs(miss)) > 1e-6


def _rates(dim, order, sizes, jitter):
    f = lambda x: jnp.sin(2 * x[:, 0] + 0.5) * jnp.cos(1.5 * x[:, -1] - 0.3) + x[:, 0] ** 2
    hs, e1, e2 = [], [], []
    for n in sizes:
        p, h, boundary = cloud(n, dim, jitter)
        nbr, mask = table(p, boundary, dim, order)
        ops = mf.operators(p, nbr, None, mask, order=order, kernel=True)
        want = derivatives(f, p)
        got = jax.tree.map(np.asarray, ops.apply(want["value"]))
        first = [r for r in NAMES[dim] if len(r) == 1]
        second = [r for r in NAMES[dim] if len(r) == 2]
        if jitter:  # random stencils scatter the max norm; the RMS keeps the rate visible
            err = lambda names: max(np.sqrt(np.mean((got[r] - want[r]) ** 2)) for r in names)
        else:
            err = lambda names: max(np.max(np.abs(got[r] - want[r])) for r in names)
        hs.append(h), e1.append(err(first)), e2.append(err(second))
    slope = lambda e: np.polyfit(np.log(hs), np.log(e), 1)[0]
    return slope(e1), slope(e2)


@pytest.mark.parametrize(
    ("dim", "order", "sizes"),
    [
        (1, 3, (21, 41, 81, 161)),
        (1, 4, (21, 41, 81, 161)),
        (2, 3, (9, 17, 33)),
        (2, 4, (9, 17, 33)),
    ],
)
@pytest.mark.parametrize("jitter", [0.0, 0.2])
def test_convergence_rates(dim, order, sizes, jitter):
    """Errors over every particle, boundaries included (max norm on grids, RMS on clouds
    jittered by 0.2 h): first derivatives converge like h^p and second like h^(p-1)."""
    s1, s2 = _rates(dim, order, sizes, jitter)
    assert order - 0.15 <= s1 <= order + 1.5, s1
    assert order - 1.15 <= s2 <= order + 1.5, s2


def test_order_two_is_the_default_and_order_validated():
    sc = mf.scenes.rod_1d(n=40)
    a = mf.discretize(sc.problem)
    b = mf.discretize(sc.problem, order=2)
    assert a.order == b.order == 2
    for r in a.d2:
        np.testing.assert_array_equal(np.asarray(a.d2[r]), np.asarray(b.d2[r]))
    with pytest.raises(ValueError, match="`order` = 5; use 2"):
        mf.discretize(sc.problem, order=5)
    with pytest.raises(ValueError, match="`order` = 2.5"):
        mf.operators(
            np.linspace(0, 1, 10)[:, None], mf.knn(np.linspace(0, 1, 10)[:, None], 5), order=2.5
        )
    with pytest.raises(ValueError, match="k_boundary` applies at orders 3 and 4"):
        mf.discretize(sc.problem, k_boundary=9)
    with pytest.raises(ValueError, match=r"`k` = 4 is below the 5 neighbours"):
        mf.discretize(sc.problem, order=4, k=4)


def test_stencils_larger_near_the_boundary_and_visible():
    sc = mf.scenes.kirsch(n=600)
    disc = mf.discretize(sc.problem, weights="kernel", order=3)
    k, kb = STENCIL_K[2, 3]
    boundary = np.any(np.asarray(disc.tags) > 0, axis=1)
    assert np.all(disc.k_rows[boundary] >= kb)
    inner = disc.plan.interior
    # Interior particles whose k-stencil reaches no boundary particle keep k.
    assert np.sum(disc.k_rows[inner] == k) > 0.5 * len(inner)
    q = disc.stencil_quality()
    assert q["order"] == 3 and q["k_min"] == k and q["k_max"] >= kb
    assert sum(q["k_counts"].values()) == disc.n
    # One table: padding last, and each row holds at least its own count.
    assert np.all(disc.mask.sum(axis=1) >= disc.k_rows)
    assert not np.any(np.diff(disc.mask.astype(int), axis=1) > 0)


@pytest.mark.parametrize("dim", [2, 3])
def test_stencil_asymmetry_is_the_mean_offset_over_the_mean_distance(dim):
    """``stencil_quality``'s asymmetry, ``|mean_j d_ij| / h_i`` over a particle's neighbours
    (padding excluded), against the formula computed directly here on a jittered cloud."""
    sc = mf.scenes.kirsch(n=600, jitter=0.2) if dim == 2 else mf.scenes.lame_sphere(n=700)
    disc = mf.discretize(sc.problem, weights="kernel", order=3 if dim == 2 else 2)
    p, nbr, mask = np.asarray(disc.points), disc.neighbours, disc.mask
    d = np.where(mask[..., None], p[nbr] - p[:, None], 0.0)
    cnt = np.maximum(mask.sum(1) - 1, 1)
    h = np.linalg.norm(d, axis=-1).sum(1) / cnt
    asym = np.linalg.norm(d.sum(1) / cnt[:, None], axis=-1) / h
    inner = disc.plan.interior
    q = disc.stencil_quality()
    assert np.isclose(q["asymmetry_interior_median"], np.median(asym[inner]), rtol=1e-12)
    assert np.isclose(q["asymmetry_interior_max"], np.max(asym[inner]), rtol=1e-12)
    assert 0 < q["asymmetry_interior_median"] < q["asymmetry_interior_max"]


def test_ill_conditioned_stencils_grow_or_fail_clearly():
    """A particle whose neighbours lie close to a line cannot carry a quartic fit: its stencil
    grows until the condition number passes COND_MAX, and if the cloud offers nothing better,
    discretize names the particle and the condition number."""
    sc = mf.scenes.kirsch(n=600)
    grown = mf.discretize(sc.problem, weights="kernel", order=4, k=30, k_boundary=30)
    assert len(grown.structure.grown) > 0
    g = grown.structure.grown
    assert np.all(grown.k_rows[g] > 30)
    from mfpm_jax._stencils import moment_conditions

    s = grown.structure
    cond = moment_conditions(
        np.asarray(grown.points),
        s.neighbours[g],
        s.mask[g],
        s.proj_weights[g],
        variant="mfpm",
        order=4,
        kernel=True,
    )
    assert np.all(cond <= COND_MAX)
    # Only the grown rows are rebuilt; the result is one build on the final table.
    ops = grown.ops
    inner, tp = grown.plan.interior, grown.plan.traction_particles
    for r, v in grown.d2.items():
        np.testing.assert_allclose(v, ops.weights[r][inner], rtol=1e-9, atol=1e-9)
    for r, v in grown.d1.items():
        np.testing.assert_allclose(v, ops.weights[r][tp], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(grown.pivot, ops.pivot, rtol=1e-9)
    moved = grown.with_points(grown.points)
    np.testing.assert_allclose(moved.d1["x"], grown.d1["x"], rtol=1e-12, atol=1e-12)
    # A thin strip two particles wide: no stencil in it can fit y^3 and y^4.
    x = np.linspace(0, 1, 60)
    pts = np.concatenate([np.stack([x, 0 * x], 1), np.stack([x + 0.004, 0.01 + 0 * x], 1)])
    tags = np.zeros(len(pts), int)
    tags[[0, 60]] = 1
    normals = np.zeros((len(pts), 2))
    normals[[0, 60], 0] = -1.0
    cl = mf.Cloud(pts, tags=tags, normals=normals)
    pr = mf.Problem(cl, mf.Material(E=1.0, nu=0.3), {1: mf.Displacement([0.0, 0.0])})
    with pytest.raises(ValueError, match=r"stays ill-conditioned \(condition number"):
        mf.discretize(pr, weights="unit", order=4)


def test_the_grown_stencil_table_does_not_depend_on_x64():
    # The growth screen reads the kernel's pivots, which a float32 kernel (x64 off) estimates
    # loosely near the bound; the exact host check decides, so both give one table.
    import os
    import subprocess
    import sys

    code = (
        "import hashlib, jax, mfpm_jax as mf; "
        "d = mf.discretize(mf.scenes.kirsch(n=2000).problem, order=4); "
        "print(len(d.structure.grown), hashlib.sha256(d.neighbours.tobytes() + "
        "d.mask.tobytes()).hexdigest())"
    )
    env = {**os.environ, "JAX_ENABLE_X64": "0"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    d = mf.discretize(mf.scenes.kirsch(n=2000).problem, order=4)  # this process: x64 on
    digest = hashlib.sha256(d.neighbours.tobytes() + d.mask.tobytes()).hexdigest()
    assert out.stdout.split() == [str(len(d.structure.grown)), digest]


def kirsch_errors(disc, sol, scene):
    x = np.asarray(disc.points)
    u, s = np.asarray(sol.displacement), np.asarray(sol.stress)
    ue = np.asarray(scene.exact_displacement(x))
    hole = np.any(np.asarray(disc.tags) == 1, axis=1)
    th = np.arctan2(x[hole, 1], x[hole, 0])
    c, sn = np.cos(th), np.sin(th)
    stt = s[hole, 0, 0] * sn**2 + s[hole, 1, 1] * c**2 - 2 * s[hole, 0, 1] * sn * c
    exact = np.asarray(scene.exact_stress(x[hole]))
    ett = exact[:, 0, 0] * sn**2 + exact[:, 1, 1] * c**2 - 2 * exact[:, 0, 1] * sn * c
    return np.linalg.norm(u - ue) / np.linalg.norm(ue), np.max(np.abs(stt - ett)) / 100.0


def test_kirsch_order_four_converges_fast():
    """Order 4 on the default layout: hole-edge stress error below 1e-3 with fewer than 1e4
    unknowns, and third order or better in it and in the displacement (4 resolutions)."""
    hs, eu, es = [], [], []
    for n in (500, 1000, 2000, 4000):
        sc = mf.scenes.kirsch(n=n)
        disc = mf.discretize(sc.problem, weights="kernel", order=4)
        e_u, e_s = kirsch_errors(disc, mf.solve_static(disc), sc)
        hs.append(len(disc.points) ** -0.5), eu.append(e_u), es.append(e_s)
    slope = lambda e: np.polyfit(np.log(hs), np.log(e), 1)[0]
    assert 2 * len(disc.points) <= 1e4 and es[-1] <= 1e-3, es
    assert 3.0 <= slope(eu) <= 6.0, (eu, slope(eu))
    assert 3.0 <= slope(es) <= 6.0, (es, slope(es))


def test_kirsch_order_four_jittered_still_converges():
    eu = []
    for n in (1000, 4000):
        sc = mf.scenes.kirsch(n=n, jitter=0.2, seed=1)
        disc = mf.discretize(sc.problem, weights="kernel", order=4)
        eu.append(kirsch_errors(disc, mf.solve_static(disc), sc)[0])
    # 4x the particles, h halved: at least second order on the jittered cloud.
    assert eu[1] < eu[0] / 4, eu


def test_position_gradients_at_order_four():
    """jax.grad through with_points at order 4 matches central differences of with_points."""
    sc = mf.scenes.kirsch(n=300)
    disc = mf.discretize(sc.problem, weights="kernel", order=4)
    x0 = jnp.asarray(disc.points)
    i = int(disc.plan.interior[len(disc.plan.interior) // 2])
    direction = jnp.zeros_like(x0).at[i].set(jnp.array([0.6, -0.8]))

    def loss(t):
        sol = mf.solve_static(disc.with_points(x0 + t * direction))
        return jnp.sum(sol.displacement[:, 0] ** 2)

    g = jax.grad(loss)(0.0)
    eps = 1e-6
    fd = (loss(eps) - loss(-eps)) / (2 * eps)
    assert abs(float(g) - float(fd)) <= 1e-5 * abs(float(fd)), (g, fd)


@pytest.mark.parametrize(
    ("dim", "order", "variant"), [(2, 3, "mfpm"), (2, 4, "msph"), (3, 4, "mfpm")]
)
def test_dense_kernel_matches_a_direct_solve(dim, order, variant):
    """The order-3/4 row kernel (batched products, blockwise triangular inverse) against a
    plain numpy solve of the same moment systems: weights to rounding, and the pivot equal to
    1 / trace(S^-1) of the Jacobi-scaled moment matrix, so at most its smallest eigenvalue
    (the exact screen cond(S) > c => pivot < m / c that the stencil growth relies on)."""
    from mfpm_jax._operators import _alpha, _factorial, build_weights

    rng = np.random.default_rng(7)
    terms = unknowns(dim, variant, order)
    k, rows = len(terms) + 12, 70
    centres = rng.uniform(size=(rows, dim))
    nbr_points = centres[:, None, :] + 0.1 * rng.uniform(-1, 1, (rows, k, dim))
    nbr_points[:, 0] = centres
    w = rng.uniform(0.5, 1.5, (rows, k))
    if variant == "mfpm":
        w[:, 0] = 0.0
    names = tuple(r for r in terms if len(r) <= 2)
    got, h, pivot = build_weights(
        jnp.asarray(centres),
        jnp.asarray(nbr_points),
        jnp.asarray(w),
        names=names,
        variant=variant,
        kernel=False,
        order=order,
    )
    d = (nbr_points - centres[:, None, :]) / np.asarray(h)[:, None, None]
    alphas = [_alpha(u, dim) for u in terms]
    W = np.stack([np.prod(d ** np.array(a), axis=-1) for a in alphas], axis=1)  # [R, m, K]
    B = (w / w.max(axis=1, keepdims=True))[:, None, :] * W
    M = np.einsum("rak,rbk->rab", B, W)
    G = np.linalg.solve(M, B)  # [R, m, K]
    dg = 1 / np.sqrt(np.diagonal(M, axis1=1, axis2=2))
    S = M * dg[:, :, None] * dg[:, None, :]
    for u in names:
        a = terms.index(u)
        want = G[:, a] * _factorial(alphas[a]) / np.asarray(h)[:, None] ** sum(alphas[a])
        if variant == "mfpm":
            want[:, 0] -= want.sum(axis=1)
        np.testing.assert_allclose(np.asarray(got[u]), want, rtol=0, atol=1e-9 * np.abs(want).max())
    np.testing.assert_allclose(
        np.asarray(pivot), 1 / np.trace(np.linalg.inv(S), axis1=1, axis2=2), rtol=1e-9
    )
    assert np.all(np.asarray(pivot) <= np.linalg.eigvalsh(S)[:, 0] * (1 + 1e-9))
