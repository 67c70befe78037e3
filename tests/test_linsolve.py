"""The solver layer: every solver against SuperLU, gradients, the automatic choice, GMRES
failures, PARDISO's transposed solves and fallback, and the factor cache through its own API.

CI runs this file twice: as is, and with ``MFPM_JAX_SOLVER=superlu`` (PARDISO hidden), which
``test_the_file_passes_with_the_superlu_fallback`` does in a subprocess.
"""

import os
import subprocess
import sys
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

import mfpm_jax as mf
from mfpm_jax import _linsolve
from mfpm_jax._linsolve import FactorCache, HostSolver, _host, _krylov, _pardiso, _superlu
from mfpm_jax.scenes import _layouts

HAVE_PARDISO = _linsolve.available("pardiso")
needs_pardiso = pytest.mark.skipif(not HAVE_PARDISO, reason="PARDISO (mkl) not loadable here")
SOLVERS = [s for s in _linsolve.SOLVERS if _linsolve.available(s)]


def cantilever_problem(nx=41, ny=11):
    """Beam [0, 4] x [0, 1]: clamped at x = 0, shear load at x = 4, free top and bottom."""
    xs, ys = np.linspace(0, 4, nx), np.linspace(0, 1, ny)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    p = np.stack([X.ravel(), Y.ravel()], 1)
    tags = np.zeros(len(p), int)
    nrm = np.zeros_like(p)
    for t, sel, n in (
        (3, p[:, 1] == 1, (0, 1)),
        (4, p[:, 1] == 0, (0, -1)),
        (1, p[:, 0] == 0, (-1, 0)),
        (2, p[:, 0] == 4, (1, 0)),
    ):
        tags[sel], nrm[sel] = t, n
    bcs = {
        1: mf.Displacement([0.0, 0.0]),
        2: mf.Traction([0.0, -1.0]),
        3: mf.Traction([0.0, 0.0]),
        4: mf.Traction([0.0, 0.0]),
    }
    return mf.Problem(mf.Cloud(p, tags=tags, normals=nrm), mf.Material(E=100.0, nu=0.3), bcs)


def _system(name):
    """Row-equilibrated CSR values (as solve_static passes them), the pattern and the points."""
    from mfpm_jax._assembly import matrix_values

    if name == "kirsch":
        disc = mf.discretize(mf.scenes.kirsch(n=900).problem, k=21, weights="kernel")
    elif name == "lame":
        disc = mf.discretize(mf.scenes.lame_sphere(n=700).problem, k=60, weights="kernel")
    else:
        disc = mf.discretize(cantilever_problem())
    st = disc.structure
    lam, mu = disc.problem.material.lame(disc.dim)
    data = np.asarray(matrix_values(st.pattern, st.plan, disc.d2, disc.d1, lam, mu, disc.dim))
    row = np.zeros(st.pattern.shape[0])
    np.maximum.at(row, st.pattern.row_ids, np.abs(data))
    return disc, data / row[st.pattern.row_ids]


@pytest.fixture(scope="module", params=["kirsch", "lame", "cantilever"])
def system(request):
    return _system(request.param)


def test_every_solver_agrees_with_superlu_plain_and_transposed(system):
    disc, data = system
    cache = FactorCache()
    pts = np.asarray(disc.points)
    ref = HostSolver(disc.structure.pattern, "superlu", disc.dim, cache=cache)
    b = np.random.default_rng(1).standard_normal((ref.pattern.shape[0], 2))
    x_ref, xt_ref = ref.solve(data, b), ref.solve(data, b, trans=True)
    A = ref.matrix(data)
    assert np.abs(A @ x_ref - b).max() < 1e-10 and np.abs(A.T @ xt_ref - b).max() < 1e-10
    variants = [(name, None) for name in SOLVERS]
    if HAVE_PARDISO:  # both PARDISO precisions, whatever the size picks
        variants += [("pardiso", True), ("pardiso", False)]
    for name, mixed in variants:
        host = HostSolver(disc.structure.pattern, name, disc.dim, points=pts, cache=cache)
        assert host.method == name
        host.mixed = mixed
        for trans, want in ((False, x_ref), (True, xt_ref)):
            x = host.solve(data, b, trans=trans)
            err = np.abs(x - want).max() / np.abs(want).max()
            assert err <= 1e-10, (name, mixed, trans, err)
        if mixed is not None:
            assert host.factor(data).precision == ("mixed" if mixed else "double")
    cache.close()


def test_persistent_values_are_kept_as_a_read_only_view_not_a_copy(system):
    # solve_static's host path passes a concrete JAX array's view, which keeps its buffer:
    # the factor keeps that read-only view (no second copy of K's values) and every solver
    # still works on it; without `persistent` (a callback's buffers) it keeps a copy.
    disc, data = system
    cache = FactorCache()
    pts = np.asarray(disc.points)
    view = data.copy()
    view.flags.writeable = False  # as np.asarray of a JAX array is
    b = np.random.default_rng(2).standard_normal(disc.structure.pattern.shape[0])
    ref = HostSolver(disc.structure.pattern, "superlu", disc.dim, cache=cache)
    want = {t: ref.solve(data, b, trans=t) for t in (False, True)}
    for name in SOLVERS:
        for persistent in (True, False):
            host = HostSolver(disc.structure.pattern, name, disc.dim, points=pts, cache=cache)
            for t in (False, True):
                x = host.solve(view, b, trans=t, persistent=persistent)
                err = np.abs(x - want[t]).max() / np.abs(want[t]).max()
                assert err <= 1e-10, (name, persistent, t, err)
            kept = getattr(host.factor(view), "A", None)
            if kept is not None:  # the Krylov factors keep K for their products
                shared = np.shares_memory(kept.data, view)
                assert shared == (persistent and name != "amg"), (name, persistent)
                pattern = disc.structure.pattern
                assert np.shares_memory(kept.indices, pattern.indices) == shared
            host.clear()
    if HAVE_PARDISO:  # a mixed factor refines with the view itself (PARDISO gets copies)
        for persistent in (True, False):
            host = HostSolver(disc.structure.pattern, "pardiso", disc.dim, cache=cache)
            host.mixed = True
            x = host.solve(view, b, persistent=persistent)
            assert np.abs(x - want[False]).max() <= 1e-10 * np.abs(want[False]).max()
            fac = host.factor(view)
            assert fac.precision == "mixed"
            assert np.shares_memory(fac._A.data, view) == persistent
            assert not np.shares_memory(fac._a, view)
            host.clear()
    cache.close()


def test_solve_static_lends_its_values_only_outside_a_trace(monkeypatch):
    # The concrete path's values are a concrete JAX array's host view (it keeps its buffer);
    # under a trace the host solve runs in a callback, whose buffers do not outlive it.
    disc = mf.discretize(cantilever_problem(), solver="superlu")
    seen = []
    make = HostSolver._make

    def spy(self, data, persistent=False, **kw):
        seen.append(persistent)
        return make(self, data, persistent, **kw)

    monkeypatch.setattr(HostSolver, "_make", spy)
    mf.solve_static(disc)
    loss = lambda E: mf.solve_static(disc, material=mf.Material(E=E, nu=0.3)).displacement.sum()  # noqa: E731
    jax.grad(loss)(90.0)
    assert seen == [True, False], seen


def test_only_a_canonical_pattern_lends_its_index_arrays():
    from types import SimpleNamespace

    def pattern(indptr, indices):
        indptr, indices = np.array(indptr, np.int32), np.array(indices, np.int32)
        n = len(indptr) - 1
        return SimpleNamespace(shape=(n, n), indptr=indptr, indices=indices)

    data = np.arange(1.0, 6.0)
    for ptr, idx, canonical in (
        ([0, 2, 3, 5], [0, 2, 1, 0, 2], True),
        ([0, 0, 2, 5], [0, 1, 0, 1, 2], True),  # an empty first row
        ([0, 2, 3, 5], [2, 0, 1, 0, 2], False),  # unsorted
        ([0, 2, 3, 5], [0, 2, 1, 2, 2], False),  # a duplicate
    ):
        host = HostSolver(pattern(ptr, idx), "superlu", 1, cache=FactorCache())
        assert host._canonical == canonical, (ptr, idx)
        A = host.matrix(data, share=True)
        assert np.shares_memory(A.indices, host.pattern.indices) == canonical
        A.sum_duplicates()  # what scipy does in place to a non-canonical matrix
        np.testing.assert_array_equal(host.pattern.indices, idx)  # the pattern is intact


@pytest.mark.parametrize(
    "solver",
    SOLVERS + ["block_jacobi, several groups"] + (["pardiso, mixed"] if HAVE_PARDISO else []),
)
def test_gradients_through_solve_static_match_central_differences(solver, monkeypatch):
    # The scene's k = 21: on k = 13 at N = 300, pyamg's nonsymmetric smoothed aggregation
    # stalls (GMRES at relative residual 2 after 154 iterations).
    grouped = solver.endswith("groups")  # several blocks: with PARDISO, side by side on the pool
    if grouped:
        monkeypatch.setattr(_host, "BLOCK_PARTICLES", 150)
        solver = "block_jacobi"
    if solver.endswith("mixed"):  # 1 800 unknowns: below the size that picks it
        monkeypatch.setattr(_host, "MIXED_MIN_DOFS", 0)
        solver = "pardiso"
    disc = mf.discretize(mf.scenes.kirsch(n=900).problem, k=21, weights="kernel", solver=solver)
    assert disc.structure.solver.method == solver
    if grouped:
        assert len(disc.structure.solver.groups) >= 4

    def loss(nu):  # nu changes the matrix non-uniformly: the adjoint solve carries it
        mat = mf.Material(E=1e5, nu=nu, plane="stress")
        u = mf.solve_static(disc, material=mat).displacement
        return jnp.sum(u[:, 0] ** 2 - 0.5 * u[:, 1] ** 3)

    nu, h = 0.33, 1e-4
    g = float(jax.grad(loss)(nu))
    fd = (float(loss(nu + h)) - float(loss(nu - h))) / (2 * h)
    assert abs(g - fd) <= 1e-5 * abs(fd), (g, fd)
    t = float(jax.jvp(loss, (nu,), (1.0,))[1])  # forward mode: the plain solve again
    assert abs(t - fd) <= 1e-5 * abs(fd), (t, fd)


def test_auto_picks_the_documented_solver(monkeypatch):
    direct = "pardiso" if HAVE_PARDISO else "superlu"
    L = _host
    limit = L.PARDISO_MAX_DOFS_2D if HAVE_PARDISO else L.DIRECT_MAX_DOFS
    assert L.choose("auto", 2, limit) == direct
    assert L.choose("auto", 2, limit + 1) == "ilu_gmres"
    limit = L.PARDISO_MAX_DOFS_3D if HAVE_PARDISO else L.DIRECT_MAX_DOFS_3D
    assert L.choose("auto", 3, limit) == direct
    assert L.choose("auto", 3, limit + 1) == "block_jacobi"
    assert L.choose("direct", 3, 10**7) == direct and L.choose("iterative", 2, 10) == "ilu_gmres"
    monkeypatch.setenv(L.ENV, "superlu")  # the forced fallback
    assert L.choose("auto", 2, 1000) == "superlu" and not L.available("pardiso")
    assert L.choose("auto", 3, L.DIRECT_MAX_DOFS_3D + 1) == "block_jacobi"
    assert L.choose("auto", 2, L.DIRECT_MAX_DOFS + 1) == "ilu_gmres"
    with pytest.raises(ValueError, match="'pardiso' is not available"):
        L.choose("pardiso", 2, 1000)
    with pytest.raises(ValueError, match="'lu' is not a solver.*superlu"):
        L.choose("lu", 2, 1000)
    # discretize resolves its solver= through the same choice
    disc = mf.discretize(mf.scenes.kirsch(n=300).problem, k=13)
    assert disc.structure.solver.method == "superlu"


ITERATIVE = [s for s in SOLVERS if s in ("ilu_gmres", "block_jacobi", "amg")]


@pytest.mark.parametrize("solver", ITERATIVE)
def test_non_converging_iterative_solve_names_solver_iterations_and_residual(solver):
    disc, data = _system("kirsch")
    host = HostSolver(
        disc.structure.pattern, solver, 2, points=np.asarray(disc.points), cache=FactorCache()
    )
    host.rtol, host.maxiter, host.restart = 1e-30, 1, 3
    b = np.ones(host.pattern.shape[0])
    with pytest.raises(
        _linsolve.ConvergenceError,
        match=rf"GMRES \({solver}\) did not converge: 3 iterations .*relative "
        r"residual [0-9.e+-]+ > rtol 1e-30",
    ):
        host.solve(data, b)
    with pytest.raises(_linsolve.ConvergenceError, match=rf"\({solver}, transposed\)"):
        host.solve(data, b, trans=True)
    host.cache.close()


def test_block_jacobi_groups_partition_compact_particle_blocks(monkeypatch):
    monkeypatch.setattr(_host, "BLOCK_PARTICLES", 300)
    disc = mf.discretize(
        mf.scenes.lame_sphere(n=1183).problem, k=60, weights="kernel", solver="block_jacobi"
    )
    host = disc.structure.solver
    assert host.method == "block_jacobi" and len(host.groups) == 4
    dofs = np.concatenate(host.groups)
    assert np.array_equal(np.sort(dofs), np.arange(3 * disc.n))
    x = np.asarray(disc.points)
    for g in host.groups:  # a particle's dofs stay together, and the groups are compact
        assert np.array_equal(g[::3] // 3, g[1::3] // 3) and len(g) <= 3 * 300
        assert np.prod(np.ptp(x[g[::3] // 3], axis=0)) <= 0.5 * np.prod(np.ptp(x, axis=0))


def test_block_jacobi_coarse_correction_balances_every_group_and_component(monkeypatch):
    from mfpm_jax._linsolve._block_jacobi import coarse_space

    monkeypatch.setattr(_host, "BLOCK_PARTICLES", 300)
    disc, data = _system("lame")
    host = HostSolver(
        disc.structure.pattern,
        "block_jacobi",
        3,
        points=np.asarray(disc.points),
        cache=FactorCache(),
        factor_precision="float64",  # exact blocks, to check the formula to round-off
    )
    fac = host.factor(data)
    A, ndof = fac.A, fac.A.shape[0]
    assert len(host.groups) == 3 and fac.Z is not None and fac.Z.shape == (ndof, 9)
    # Z: one unit entry per dof, in the column of its group and component.
    Z = coarse_space(host.groups, ndof, 3).toarray()
    assert np.array_equal(Z.sum(1), np.ones(ndof))
    for i, g in enumerate(host.groups):
        assert np.array_equal(np.flatnonzero(Z[:, 3 * i + 1]), np.sort(g[g % 3 == 1]))
    v = np.random.default_rng(3).standard_normal(ndof)
    for op, tr in ((A, False), (A.T, True)):
        xc = fac.coarse_correction(v, tr)
        assert np.abs(Z.T @ (v - op @ xc)).max() <= 1e-10 * np.abs(Z.T @ v).max()
        # M^-1 v = x_c + B^-1 (v - A x_c), B the block diagonal, with A^T throughout for tr.
        r = v - op @ xc
        want = xc.copy()
        for g in host.groups:
            want[g] += np.linalg.solve(op[g][:, g].toarray(), r[g])
        np.testing.assert_allclose(fac.precondition(v, tr), want, rtol=0, atol=1e-9)
    ref = _superlu.SuperLUFactor(A)
    for tr in (False, True):
        np.testing.assert_allclose(fac.solve(v, tr), ref.solve(v, tr), rtol=0, atol=1e-8)
    host.cache.close()


def test_block_jacobi_drops_a_singular_coarse_matrix_and_says_so():
    from mfpm_jax._linsolve._block_jacobi import BlockJacobiFactor

    n = 20  # a path graph's Laplacian: nonsingular blocks, but Z^T A Z = [[1, -1], [-1, 1]]
    L = sp.diags([-np.ones(n - 1), np.r_[1, 2 * np.ones(n - 2), 1], -np.ones(n - 1)], [-1, 0, 1])
    L = L.tocsr()
    fac = BlockJacobiFactor(L, [np.arange(10), np.arange(10, 20)], _superlu.SuperLUFactor)
    assert fac.Z is None and "numerically singular" in fac.coarse_dropped
    v = np.arange(n, dtype=float)
    np.testing.assert_allclose(L[:10, :10] @ fac.precondition(v, False)[:10], v[:10], atol=1e-12)


class _DenseLU:
    """A thread-safe block factor for the pool test (scipy's dense LU)."""

    def __init__(self, Ab):
        import scipy.linalg as sla

        self._lu, self.nbytes, self.fill = sla.lu_factor(Ab.toarray()), 8 * Ab.shape[0] ** 2, 1.0

    def solve(self, b, transpose=False):
        import scipy.linalg as sla

        return sla.lu_solve(self._lu, b, trans=int(transpose))

    def close(self):
        pass


def test_block_jacobi_pool_factors_side_by_side_and_leaves_failed_blocks_to_the_caller():
    import concurrent.futures

    from mfpm_jax._linsolve._block_jacobi import BlockJacobiFactor, groups_of

    disc, data = _system("lame")
    st = disc.structure
    A = sp.csr_matrix((data, st.pattern.indices, st.pattern.indptr), shape=st.pattern.shape)
    groups = groups_of(np.asarray(disc.points), len(disc.points), 3, 150)
    assert len(groups) >= 4
    here, on = threading.get_ident(), {"try": set(), "block": []}

    def try_factor(i, Ab):  # odd blocks "fail their checks"
        on["try"].add(threading.get_ident())
        return None if i % 2 else _DenseLU(Ab)

    def block_factor(Ab):
        on["block"].append(threading.get_ident())
        return _superlu.SuperLUFactor(Ab)

    ref = BlockJacobiFactor(A, groups, _superlu.SuperLUFactor, 3)
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        fac = BlockJacobiFactor(A, groups, block_factor, 3, try_factor=try_factor, pool=pool)
        assert here not in on["try"]
        assert on["block"] == [here] * (len(groups) // 2)  # SuperLU: on the calling thread
        kinds = [type(f).__name__ for _, f in fac.blocks]
        assert kinds == ["SuperLUFactor" if i % 2 else "_DenseLU" for i in range(len(groups))]
        v = np.random.default_rng(5).standard_normal(A.shape[0])
        for tr in (False, True):
            np.testing.assert_allclose(
                fac.precondition(v, tr), ref.precondition(v, tr), rtol=0, atol=1e-9
            )
            np.testing.assert_allclose(fac.solve(v, tr), ref.solve(v, tr), rtol=0, atol=1e-8)
    fac.close(), ref.close()


@needs_pardiso
def test_block_jacobi_pardiso_blocks_side_by_side_match_one_after_another(monkeypatch):
    monkeypatch.setattr(_host, "BLOCK_PARTICLES", 150)
    disc, data = _system("lame")
    pts = np.asarray(disc.points)
    v = np.random.default_rng(6).standard_normal(disc.structure.pattern.shape[0])
    out = {}
    for workers in (1, 2):
        host = HostSolver(
            disc.structure.pattern, "block_jacobi", 3, points=pts, cache=FactorCache()
        )
        host.block_workers = workers
        fac = host.factor(data)
        assert (fac.pool is None) == (workers == 1) and len(fac.blocks) >= 4
        assert all(type(f).__name__ == "PardisoFactor" for _, f in fac.blocks)
        out[workers] = [host.solve(data, v, tr) for tr in (False, True)]
        host.cache.close()
    for a, b in zip(out[1], out[2]):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)


@needs_pardiso
def test_block_jacobi_float32_blocks_solve_in_as_many_flexible_gmres_iterations(monkeypatch):
    """Float32 PARDISO blocks by default, float64 with ``factor_precision="float64"``: the
    same solutions to 1e-10. The float32 blocks' flexible solve takes no more iterations than
    GMRES with the float64 ones (plain GMRES with float32 blocks restarts: 3x), and where its
    vectors would outgrow ``KRYLOV_BYTES`` it keeps 20 + 10 of them (GCROT) at no more than
    twice those iterations (1.5-1.7x measured here)."""
    monkeypatch.setattr(_host, "BLOCK_PARTICLES", 150)
    disc, data = _system("lame")
    pts = np.asarray(disc.points)
    v = np.random.default_rng(6).standard_normal(disc.structure.pattern.shape[0])
    ref = _superlu.SuperLUFactor(sp.csr_matrix(HostSolver(disc.structure.pattern).matrix(data)))
    iterations = {}
    for precision, blocks, budget in (
        ("auto", "single", _krylov.KRYLOV_BYTES),
        ("auto", "single", 1),
        ("float64", "double", _krylov.KRYLOV_BYTES),
    ):
        monkeypatch.setattr(_krylov, "KRYLOV_BYTES", budget)
        host = HostSolver(
            disc.structure.pattern,
            "block_jacobi",
            3,
            points=pts,
            cache=FactorCache(),
            factor_precision=precision,
        )
        fac = host.factor(data)
        assert {f.precision for _, f in fac.blocks} == {blocks} and len(fac.blocks) >= 4
        assert fac.flexible == (blocks == "single")
        for tr in (False, True):
            x = host.solve(data, v, tr)
            np.testing.assert_allclose(x, ref.solve(v, tr), rtol=0, atol=1e-10 * abs(x).max())
            iterations[fac.krylov, tr] = fac.iterations
        host.cache.close()
    assert {m for m, _ in iterations} == {"GCROT(200, 0)", "GCROT(20, 10)", "GMRES(200)"}
    for tr in (False, True):
        assert iterations["GCROT(200, 0)", tr] <= iterations["GMRES(200)", tr], iterations
        assert iterations["GCROT(20, 10)", tr] <= 2 * iterations["GMRES(200)", tr], iterations


# -- PARDISO ---------------------------------------------------------------------------------


def _nonsymmetric(n=300, seed=0):
    rng = np.random.default_rng(seed)
    A = sp.random(n, n, density=0.02, random_state=seed, data_rvs=rng.standard_normal)
    return (A + sp.diags(3 + rng.random(n))).tocsr()


@needs_pardiso
def test_pardiso_solves_a_nonsymmetric_system_and_its_transpose():
    A = _nonsymmetric()
    assert abs(A - A.T).max() > 0.5  # far from symmetric: a transposed solve would show
    b = np.random.default_rng(2).standard_normal((A.shape[0], 3))
    order = _pardiso.Ordering()
    f = _pardiso.PardisoFactor(A, order)
    x, xt = f.solve(b), f.solve(b, transpose=True)
    np.testing.assert_allclose(A @ x, b, atol=1e-12)
    np.testing.assert_allclose(A.T @ xt, b, atol=1e-12)
    assert np.abs(A @ xt - b).max() > 1e-3  # and the two differ
    np.testing.assert_allclose(f.solve(b[:, 0]), x[:, 0], atol=1e-14)  # one column alike
    assert order.perm is not None and f.nbytes > 0 and f.fill >= 1
    # A second factor of the same pattern reuses the ordering, and is right for its values.
    B = A.copy()
    B.data *= np.linspace(0.5, 2.0, B.nnz)
    g = _pardiso.PardisoFactor(B, order)
    assert g.reused_ordering and not f.reused_ordering
    np.testing.assert_allclose(B @ g.solve(b), b, atol=1e-11)
    np.testing.assert_allclose(B.T @ g.solve(b, True), b, atol=1e-11)
    natural = _pardiso.Ordering()  # a kept ordering is the one used: the natural one fills more
    natural.perm = np.arange(A.shape[0], dtype=np.int32)
    h = _pardiso.PardisoFactor(A, natural)
    assert h.fill > 1.2 * f.fill, (h.fill, f.fill)
    np.testing.assert_allclose(A @ h.solve(b), b, atol=1e-11)
    f.close(), g.close(), h.close()
    with pytest.raises(_pardiso.PardisoError, match="after close"):
        f.solve(b)


@needs_pardiso
def test_pardiso_factors_of_one_pattern_share_its_analysis(monkeypatch):
    # New values of a kept pattern run only the numeric factorisation, in a slot of the first
    # factor's handle; every factor stays right while the others are made, used and closed.
    import concurrent.futures

    A = _nonsymmetric()
    rng = np.random.default_rng(3)
    b = rng.standard_normal(A.shape[0])
    order = _pardiso.Ordering()
    mats, facs = [], []
    for i in range(_pardiso.MAXFCT + 2):
        B = A.copy()
        B.data *= 1 + 0.5 * rng.random(B.nnz)
        mats.append(B), facs.append(_pardiso.PardisoFactor(B, order))
    reused = [f.reused_analysis for f in facs]
    # slots 1..MAXFCT on the first handle, then a fresh analysis that the next one joins
    assert reused == [False] + [True] * (_pardiso.MAXFCT - 1) + [False, True], reused
    assert all(f.reused_ordering for f in facs[1:])
    facs[0].close()  # the handle stays for the others
    with concurrent.futures.ThreadPoolExecutor(4) as ex:  # solves on one handle take turns
        xs = list(ex.map(lambda i: facs[i].solve(b, i % 2 == 1), range(1, len(facs))))
    for i, x in enumerate(xs, 1):
        M = mats[i].T if i % 2 else mats[i]
        np.testing.assert_allclose(M @ x, b, atol=1e-11)
    # Lifetime: a closed factor frees its own slot (phase 0); a handle goes (phase -1) with
    # its last factor once no ordering offers it (RSS does not show it: MKL keeps freed memory
    # for reuse). facs[1 : MAXFCT] are left on the first handle, which the ordering withdrew
    # when facs[MAXFCT] needed a new one.
    calls = []
    real = _pardiso._Handle.call

    def spy(h, phase, mnum, *a, **k):
        calls.append((h, phase, mnum))
        return real(h, phase, mnum, *a, **k)

    monkeypatch.setattr(_pardiso._Handle, "call", spy)
    first, second = facs[1]._handle, order.handle
    assert first is not second and not first.offered and second.offered
    for f in facs[1 : _pardiso.MAXFCT - 1]:
        f.close()
    assert [(h, p) for h, p, _ in calls] == [(first, 0)] * (_pardiso.MAXFCT - 2) and first.alive
    calls.clear()
    facs[_pardiso.MAXFCT - 1].close()  # its last factor: the slot, then the handle
    assert [(h, p) for h, p, _ in calls] == [(first, 0), (first, -1)] and not first.alive
    calls.clear()
    for f in facs[_pardiso.MAXFCT :]:
        f.close()
    assert [(h, p) for h, p, _ in calls] == [(second, 0)] * 2 and second.alive  # kept, offered
    order.drop_analysis()
    assert calls[-1][:2] == (second, -1) and not second.alive and order.handle is None
    monkeypatch.undo()
    # Values whose pivots the first values' matching cannot take: analysed afresh, right.
    n = 200
    perm = np.random.default_rng(4).permutation(n)
    P = sp.csr_matrix((np.ones(n), (np.arange(n), perm)), shape=(n, n))
    pattern = (sp.eye(n) + P + _nonsymmetric(n, 5)).tocsr()
    pattern.sum_duplicates()
    rows = np.repeat(np.arange(n), np.diff(pattern.indptr))
    on_diag, on_perm = pattern.indices == rows, pattern.indices == perm[rows]
    strong_diag, strong_perm = pattern.copy(), pattern.copy()  # one pattern, two value sets
    strong_diag.data = np.where(on_diag, 10.0, 1e-3)
    strong_perm.data = np.where(on_perm, 10.0, np.where(on_diag, 0.0, 1e-3))
    order = _pardiso.Ordering()
    f = _pardiso.PardisoFactor(strong_diag, order)
    assert _pardiso.PardisoFactor(strong_diag * 2, order).reused_analysis  # same pattern
    g = _pardiso.PardisoFactor(strong_perm, order)
    assert not g.reused_analysis and g.perturbed == 0
    np.testing.assert_allclose(strong_perm @ g.solve(b[:n]), b[:n], atol=1e-10)
    f.close(), g.close()


_FEWER_THREADS = """
import numpy as np, scipy.sparse as sp
from mfpm_jax._linsolve import _pardiso
T = sp.diags([-1.0, 2.5, -1.3], [-1, 0, 1], shape=(120, 120))
A = (sp.kron(T, sp.eye(120)) + sp.kron(sp.eye(120), T)).tocsr()
A.sort_indices()
b = np.random.default_rng(0).standard_normal(A.shape[0])
order = _pardiso.Ordering()
_pardiso.set_threads(2)
print("threads", _pardiso.max_threads())
f0 = _pardiso.PardisoFactor(A, order)
f1 = _pardiso.PardisoFactor(A * 1.5, order)  # same threads: joins the analysis
_pardiso.set_threads(1)
f2 = _pardiso.PardisoFactor(A * 2.0, order)  # fewer: analyses afresh
res = np.linalg.norm(A @ (2.0 * f2.solve(b)) - b) / np.linalg.norm(b)
print("reused", f1.reused_analysis, f2.reused_analysis, f2.reused_ordering, "residual", res)
"""


@needs_pardiso
def test_fewer_mkl_threads_than_the_shared_analysis_analyse_afresh():
    # PARDISO's numeric phase on an analysis made with more MKL threads than it now has
    # (a caller's threadpool limit between two solves) crashes the process, so such a factor
    # analyses afresh on the kept permutation. In a subprocess, which a crash would end.
    run = subprocess.run(
        [sys.executable, "-c", _FEWER_THREADS], capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, (run.returncode, run.stderr[-2000:])
    if "threads 1" in run.stdout:
        pytest.skip("MKL runs on one thread here: nothing to lower")
    words = run.stdout.split()
    assert words[words.index("reused") + 1 : words.index("reused") + 4] == ["True", "False", "True"]
    assert float(words[-1]) < 1e-12, run.stdout


@needs_pardiso
def test_local_mkl_threads_are_restored_for_the_calling_thread():
    # the dynamics' K_BB solves run PARDISO on one MKL thread from the callback thread; the
    # caller's own setting (e.g. a static solve on the main thread) must come back after
    before = _pardiso.max_threads()
    _pardiso.set_threads(2)
    try:
        assert _pardiso.max_threads() == 2
        with _pardiso.local_threads(1):
            assert _pardiso.max_threads() == 1
        assert _pardiso.max_threads() == 2
    finally:
        _pardiso.set_threads(before)


@needs_pardiso
def test_pardiso_falls_back_to_superlu_when_the_checks_fail(monkeypatch):
    A = _nonsymmetric()
    f = _pardiso.checked_factor(A, _pardiso.Ordering())
    assert isinstance(f, _pardiso.PardisoFactor)
    monkeypatch.setattr(_pardiso, "PARDISO_CHECK_RTOL", 0.0)  # no factor passes the check
    g = _pardiso.checked_factor(A)
    assert isinstance(g, _superlu.SuperLUFactor) and "backward error" in g.fallback_reason
    b = np.ones(A.shape[0])
    np.testing.assert_allclose(A.T @ g.solve(b, True), b, atol=1e-12)
    # A matrix PARDISO factors only by perturbing a pivot (a structurally zero leading pivot
    # that matching cannot fix: singular) is rejected, not solved silently.
    S = sp.csr_matrix(np.array([[1.0, 2.0], [2.0, 4.0]]))
    monkeypatch.setattr(_pardiso, "PARDISO_CHECK_RTOL", 1e-10)
    with pytest.raises(np.linalg.LinAlgError):
        _pardiso.checked_factor(S)


def _ill_conditioned(n=60, cond=1e12, seed=0):
    """A dense nonsymmetric matrix of condition number ``cond`` that no scaling repairs."""
    rng = np.random.default_rng(seed)
    q1, _ = np.linalg.qr(rng.standard_normal((n, n)))
    q2, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return sp.csr_matrix(q1 @ np.diag(np.logspace(0, -np.log10(cond), n)) @ q2.T)


def _eta(A, x, b):
    """Normwise backward error per column (the refinement's own measure)."""
    scale = abs(A).sum(axis=1).max() * np.abs(x).max(axis=0) + np.abs(b).max(axis=0)
    return np.abs(A @ x - b).max(axis=0) / scale


@needs_pardiso
def test_pardiso_mixed_precision_solves_refine_to_a_float64_backward_error(monkeypatch):
    A = _nonsymmetric()
    b = np.random.default_rng(3).standard_normal((A.shape[0], 3))
    f, d = _pardiso.PardisoFactor(A, single=True), _pardiso.PardisoFactor(A)
    assert (f.precision, d.precision) == ("mixed", "double")
    for trans, M in ((False, A), (True, A.T)):
        assert _eta(M, f._solve(b, trans), b).max() > 1e-10  # the float32 factor alone
        x = f.solve(b, trans)
        assert f.refinements >= 1 and f.precision == "mixed"
        assert _eta(M, x, b).max() <= _pardiso.REFINE_ETA, _eta(M, x, b)
        np.testing.assert_allclose(x, d.solve(b, trans), rtol=0, atol=1e-13 * np.abs(x).max())
    np.testing.assert_allclose(f.solve(b[:, 1]), f.solve(b)[:, 1], atol=1e-14)
    bad = b.copy()
    bad[0, 0] = np.nan  # a NaN load gives NaNs, and keeps the float32 factor
    assert np.isnan(f.solve(bad)).any() and f.precision == "mixed"
    # A float64 factor of the pattern does not join the float32 analysis (nor the reverse).
    order = _pardiso.Ordering()
    g = _pardiso.PardisoFactor(A, order, single=True)
    B = A.copy()
    B.data *= np.linspace(0.5, 2.0, B.nnz)
    calls, real = [], _pardiso._Handle.call
    monkeypatch.setattr(
        _pardiso._Handle,
        "call",
        lambda hd, ph, *a, **k: calls.append((hd, ph)) or real(hd, ph, *a, **k),
    )
    h = _pardiso.PardisoFactor(B, order)
    assert (g._handle, 22) not in calls  # not even tried on the float32 analysis
    assert h.reused_ordering and not h.reused_analysis and h.precision == "double"
    np.testing.assert_allclose(B @ h.solve(b), b, atol=1e-11)
    k = _pardiso.PardisoFactor(A, order, single=True)
    assert not k.reused_analysis
    np.testing.assert_allclose(A @ k.solve(b), b, atol=1e-11)
    for fac in (f, d, g, h, k):
        fac.close()


@needs_pardiso
def test_pardiso_cholesky_solves_spd_systems_in_both_precisions():
    """``spd=True`` (the FEM baseline's Cholesky): the float64 and the mixed-precision factor
    of a symmetric positive definite matrix solve it to a float64 backward error."""
    n = 40  # 5-point Laplacian with varying coefficients, plus a small shift: SPD, cond ~1e4
    c = 1.0 + np.random.default_rng(4).random(n * n)
    L1 = sp.diags([-np.ones(n - 1), 2 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1])
    lap = sp.kronsum(L1, L1)
    A = (sp.diags(np.sqrt(c)) @ lap @ sp.diags(np.sqrt(c)) + 1e-3 * sp.eye(n * n)).tocsr()
    b = np.random.default_rng(5).standard_normal((n * n, 2))
    d = _pardiso.PardisoFactor(A, spd=True)
    f = _pardiso.PardisoFactor(A, spd=True, single=True)
    assert (d.precision, f.precision) == ("double", "mixed")
    assert _eta(A, f._solve(b, False), b).max() > 1e-10  # the float32 Cholesky alone
    for fac in (d, f):
        x = fac.solve(b)
        assert _eta(A, x, b).max() <= _pardiso.REFINE_ETA, (fac.precision, _eta(A, x, b))
        np.testing.assert_allclose(x, spla.spsolve(A.tocsc(), b), rtol=0, atol=1e-11 * abs(x).max())
    assert f.refinements >= 1 and f.precision == "mixed"
    for fac in (d, f):
        fac.close()


@needs_pardiso
def test_pardiso_mixed_precision_redoes_an_ill_conditioned_factor_in_float64():
    # cond 1e12: a float32 LU's correction is no correction (cond * 2^-24 >> 1).
    A = _ill_conditioned()
    b = np.random.default_rng(4).standard_normal((A.shape[0], 2))
    f = _pardiso.PardisoFactor(A, single=True)
    assert f.precision == "mixed"
    x = f.solve(b)
    assert f.precision == "double" and f.refinements == 0
    assert _eta(A, x, b).max() <= 1e-15
    assert _eta(A.T, f.solve(b, True), b).max() <= 1e-15  # and it stays so
    f.close()
    g = _pardiso.checked_factor(A, single=True)  # the check's solve makes the switch
    assert isinstance(g, _pardiso.PardisoFactor) and g.precision == "double"
    well = _pardiso.checked_factor(_nonsymmetric(), single=True)
    assert well.precision == "mixed"
    g.close(), well.close()


@needs_pardiso
def test_host_solver_goes_float64_for_a_pattern_too_ill_conditioned_for_float32(monkeypatch):
    A = _ill_conditioned()

    class P:
        shape, indptr, indices = A.shape, A.indptr, A.indices

    cache = FactorCache()
    host = HostSolver(P, "pardiso", 2, cache=cache)
    host.mixed = True
    f = host.factor(A.data)  # its check's solve stalls: float64, and so the pattern
    assert f.refine_failed and f.precision == "double" and host.mixed is False
    g = host.factor(A.data * 1.5)  # new values go straight to float64
    assert g.precision == "double" and not g.refine_failed
    b = np.random.default_rng(5).standard_normal(A.shape[0])
    assert _eta(1.5 * A, host.solve(A.data * 1.5, b), b) <= 1e-15
    # A stall in a later solve (not the check's) turns the pattern to float64 as well.
    well = _nonsymmetric()

    class Q:
        shape, indptr, indices = well.shape, well.indptr, well.indices

    other = HostSolver(Q, "pardiso", 2, cache=cache)
    other.mixed = True
    assert other.factor(well.data).precision == "mixed"
    monkeypatch.setattr(_pardiso, "REFINE_GAIN", 0.0)  # every refinement step now "stalls"
    x = other.solve(well.data, np.ones(well.shape[0]))
    assert other.mixed is False and other.factor(well.data).precision == "double"
    np.testing.assert_allclose(well @ x, np.ones(well.shape[0]), atol=1e-12)
    cache.close()


@needs_pardiso
def test_a_mixed_factor_made_for_a_solve_checks_itself_on_its_right_hand_side(monkeypatch):
    """The check's solve of a factor made inside ``HostSolver.solve`` is that call's answer
    (one refined solve, not a random check's plus the caller's); a zero or non-finite ``b``
    falls back to the random check instead of rejecting PARDISO."""
    A = _nonsymmetric()

    class P:
        shape, indptr, indices = A.shape, A.indptr, A.indices

    solves, real = [], _pardiso.PardisoFactor.solve
    monkeypatch.setattr(
        _pardiso.PardisoFactor, "solve", lambda f, b, t=False: solves.append(t) or real(f, b, t)
    )
    b = np.random.default_rng(6).standard_normal((A.shape[0], 2))
    cache = FactorCache()
    host = HostSolver(P, "pardiso", 2, cache=cache)
    host.mixed = True
    for trans, M, scale in ((False, A, 1.0), (True, A.T, 2.0)):
        solves.clear()
        x = host.solve(A.data * scale, b, trans)
        assert solves == [trans], solves  # the check's solve, and only that
        assert _eta(scale * M, x, b).max() <= _pardiso.REFINE_ETA
        solves.clear()
        host.solve(A.data * scale, b, trans)  # the kept factor: one plain solve again
        assert solves == [trans], solves
    for odd in (np.zeros(A.shape[0]), np.full(A.shape[0], np.nan)):
        got = []
        f = _pardiso.checked_factor(A, single=True, b=odd, solution=got)
        assert isinstance(f, _pardiso.PardisoFactor) and got == []  # checked on the random b
        f.close()
    got = []
    f = _pardiso.checked_factor(A, b=b, solution=got)  # float64: the random b as well
    assert f.precision == "double" and got == []
    f.close()
    cache.close()


@needs_pardiso
def test_host_solver_factors_in_mixed_precision_from_the_documented_size(monkeypatch):
    from mfpm_jax import _condense

    disc, data = _system("kirsch")
    pattern = disc.structure.pattern
    n = pattern.shape[0]
    cache = FactorCache()
    for limit, want in ((n, "mixed"), (n + 1, "double")):
        monkeypatch.setattr(_host, "MIXED_MIN_DOFS", limit)
        host = HostSolver(pattern, "pardiso", disc.dim, cache=cache)
        assert host.factor(data).precision == want, limit
    host.mixed = True  # asked for explicitly, whatever the size
    assert host.factor(data * 1.5).precision == "mixed"
    # The dynamics' K_BB solver solves once per step on one factor: float64.
    assert _condense.bb_host_solver(mf.discretize(cantilever_problem()).structure).mixed is False
    cache.close()


@needs_pardiso
def test_discretize_factor_precision_picks_the_factor(monkeypatch):
    """``discretize(factor_precision=)``: float64 above the mixed size, float32 below it, and
    the same solution to 1e-10 either way."""
    made = []
    checked = _pardiso.checked_factor
    monkeypatch.setattr(
        _pardiso, "checked_factor", lambda *a, **k: made.append(checked(*a, **k)) or made[-1]
    )
    p = mf.scenes.kirsch(n=2000).problem  # 4 144 unknowns: "auto" factors in float32
    want = {"auto": "mixed", "float64": "double", "mixed": "mixed"}
    u = {}
    for precision in want:
        made.clear()
        disc = mf.discretize(p, order=4, factor_precision=precision)
        u[precision] = np.asarray(mf.solve_static(disc).displacement)
        assert [f.precision for f in made] == [want[precision]], precision
    for precision in ("float64", "mixed"):
        scale = abs(u["auto"]).max()
        np.testing.assert_allclose(u[precision], u["auto"], rtol=0, atol=1e-10 * scale)
    made.clear()
    small = mf.scenes.kirsch(n=300).discretize(factor_precision="mixed")  # scenes pass it on
    assert small.structure.pattern.shape[0] < 2000  # below the size "auto" would pick it
    mf.solve_static(small)
    assert [f.precision for f in made] == ["mixed"]


# -- SuperLU ---------------------------------------------------------------------------------


def test_superlu_falls_back_to_colamd_when_the_check_fails(monkeypatch):
    # The fast ordering (minimum degree on A + A^T, diagonal pivoting) is checked on a random
    # right-hand side; a backward error above SPLU_CHECK_RTOL redoes it with COLAMD.
    disc, data = _system("kirsch")
    A = sp.csr_matrix(
        (data, disc.structure.pattern.indices, disc.structure.pattern.indptr),
        shape=disc.structure.pattern.shape,
    )
    specs = []
    splu = _superlu.spla.splu
    monkeypatch.setattr(
        _superlu.spla, "splu", lambda M, **k: specs.append(k["permc_spec"]) or splu(M, **k)
    )
    b = np.linspace(1.0, 2.0, A.shape[0])
    for rtol, expect in ((1e-10, ["MMD_AT_PLUS_A"]), (0.0, ["MMD_AT_PLUS_A", "COLAMD"])):
        specs.clear()
        monkeypatch.setattr(_superlu, "SPLU_CHECK_RTOL", rtol)
        x = _superlu.SuperLUFactor(A).solve(b)
        assert specs == expect
        assert np.abs(A @ x - b).max() <= 1e-12
    specs.clear()  # rows of very different size go straight to COLAMD
    _superlu.SuperLUFactor(sp.diags(np.where(np.arange(A.shape[0]) % 2, 1.0, 1e4)) @ A)
    assert specs == ["COLAMD"]


# -- FactorCache -----------------------------------------------------------------------------


class Fake:
    """A factor of known size that records the thread that made and closed it."""

    def __init__(self, data, nbytes=100, log=None):
        self.nbytes, self.data = nbytes, data
        self.made_on, self.closed_on = threading.get_ident(), None
        if log is not None:
            log.append(self)

    def close(self):
        self.closed_on = threading.get_ident()


class Owner:
    pass


def test_cache_keeps_factors_under_one_byte_bound_least_recently_used_first():
    made = []
    with FactorCache(max_bytes=250) as cache:  # room for two old 100-byte factors
        a, b = Owner(), Owner()
        cache.register(a, count_limit=10)
        cache.register(b, count_limit=10)
        v = [np.full(4, float(i)) for i in range(6)]
        mk = lambda d: Fake(d, 100, made)  # noqa: E731
        for i in (0, 1):
            cache.get(a, v[i], mk)
        cache.get(b, v[2], mk)
        assert cache.nbytes() == 300 and len(cache.keys(a)) == 2
        cache.get(a, v[0], mk)  # a hit: v[0] becomes a's newest
        cache.get(b, v[3], mk)  # 400 > 250 + 100: the least recently used (a's v[1]) goes
        assert [f.data[0] for f in made if f.closed_on is not None] == [1.0]
        assert cache.nbytes() == 300 and cache.made(a) == 2 and cache.made(b) == 2
        k0, k3 = cache.keys(a)[0], cache.keys(b)[-1]
        assert cache.keys(a) == [k0] and cache.keys(b)[-1] == k3
        # the newest factor is kept whatever its size; the others stay within the bound
        cache.get(a, v[4], lambda d: Fake(d, 1000, made))
        assert cache.nbytes() == 1200 and len(cache.keys(a)) == 2 and len(cache.keys(b)) == 1
        kept = []  # bytes alive while the next factor is built: the peak is them + it
        cache.get(b, v[5], lambda d: kept.append(cache.nbytes()) or Fake(d, 1000, made))
        assert kept[0] <= 250 and cache.nbytes() == 1000 and cache.keys(a) == []
        # the count bound of an owner: its oldest goes before its next factor is made
        c = Owner()
        cache.register(c, count_limit=2)
        held = []
        for i in range(4):
            cache.get(c, v[i], lambda d: held.append(len(cache.keys(c))) or Fake(d, 1))
        assert held == [0, 1, 1, 1] and len(cache.keys(c)) == 2
        ident = cache.thread_ident
    # every factor was made and closed on the cache's thread (close() closes the rest)
    assert all(f.made_on == ident and f.closed_on == ident for f in made)
    assert ident != threading.get_ident()


def test_cache_fast_path_on_equal_values_and_not_on_a_change():
    cache, o = FactorCache(), Owner()
    cache.register(o)
    data = np.linspace(0.0, 1.0, 1000)
    f = cache.get(o, data, Fake)
    assert cache.hashed(o) == 1  # the first lookup hashes
    assert cache.get(o, data.copy(), Fake) is f and cache.hashed(o) == 1  # equal values: no hash
    changed = data.copy()
    changed[7] *= 1.5
    g = cache.get(o, changed, Fake)
    assert g is not f and cache.hashed(o) == 2 and cache.made(o) == 2
    assert cache.get(o, data, Fake) is f and cache.made(o) == 2  # a hash hit
    assert cache.has_fast_path(o)
    cache.clear(o)
    assert cache.keys(o) == [] and not cache.has_fast_path(o) and f.closed_on == cache.thread_ident
    cache.close()
    with pytest.raises(RuntimeError, match="after close"):
        cache.get(o, data * 2, Fake)


def test_cache_keeps_no_copy_of_values_above_the_fast_path_size(monkeypatch):
    """Values larger than ``FAST_PATH_MAX_BYTES`` are found again by their hash alone: no
    copy of them is kept, and equal values still reuse the factor."""
    from mfpm_jax._linsolve import _cache

    cache, o = FactorCache(), Owner()
    cache.register(o)
    data = np.linspace(0.0, 1.0, 1000)
    monkeypatch.setattr(_cache, "FAST_PATH_MAX_BYTES", data.nbytes - 1)
    f = cache.get(o, data, Fake)
    assert not cache.has_fast_path(o)
    assert cache.get(o, data.copy(), Fake) is f and cache.hashed(o) == 2 and cache.made(o) == 1
    monkeypatch.setattr(_cache, "FAST_PATH_MAX_BYTES", data.nbytes)  # at the size: kept
    cache.get(o, data * 2, Fake)
    assert cache.has_fast_path(o)
    cache.close()


def test_cache_releases_an_owners_newest_factor_only_when_it_alone_is_over_the_bound():
    with FactorCache(max_bytes=250) as cache:
        o = Owner()
        cache.register(o, count_limit=10)
        small = cache.get(o, np.zeros(3), lambda d: Fake(d, 100))
        cache.release_oversize(o)  # 100 <= 250: kept
        assert cache.keys(o) != [] and small.closed_on is None
        big = cache.get(o, np.ones(3), lambda d: Fake(d, 1000))
        cache.release_oversize(o)  # the newest, 1000 > 250: dropped; the older one stays
        assert big.closed_on == cache.thread_ident and small.closed_on is None
        assert cache.nbytes(o) == 100


def test_a_new_material_frees_an_oversize_factor_before_its_values_are_computed(monkeypatch):
    """solve_static with other Lame parameters drops a factor over the cache's byte bound
    before computing the new values (it could not serve them), so the two are never alive
    together; the same material again reuses the factor."""
    from mfpm_jax import _solve
    from mfpm_jax._linsolve import CACHE

    disc = mf.discretize(cantilever_problem())
    host = disc.structure.solver
    kernel = _solve._system_kernel
    held = []

    def system_kernel(structure):
        run = kernel(structure)
        return lambda *a: held.append(CACHE.nbytes(host)) or run(*a)

    monkeypatch.setattr(_solve, "_system_kernel", system_kernel)
    mf.solve_static(disc)
    monkeypatch.setattr(CACHE, "max_bytes", 1)  # every factor is over the bound now
    mf.solve_static(disc)  # the same inputs: the factor is reused
    assert host.n_factorisations == 1 and held[-1] > 0
    other = mf.Material(E=200.0, nu=0.3)
    mf.solve_static(disc, material=other)
    assert held[-1] == 0 and host.n_factorisations == 2
    mf.solve_static(disc, material=other)  # and this one again is kept
    assert held[-1] > 0 and host.n_factorisations == 2


def test_cache_frees_an_owners_factors_when_the_owner_goes():
    import gc

    log = []
    cache, o = FactorCache(), Owner()
    cache.register(o)
    cache.get(o, np.ones(3), lambda d: Fake(d, 10, log))
    del o
    gc.collect()
    cache.evict(cache.max_bytes)  # runs on the cache's thread, after the owner's release
    assert log[0].closed_on == cache.thread_ident and cache.nbytes() == 0
    cache.close()


def _rss_bytes():
    with open("/proc/self/status") as fh:
        return int(fh.read().split("VmRSS:")[1].split()[0]) * 1024


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="needs Linux /proc")
@pytest.mark.parametrize("solver", ["superlu", "pardiso"])
def test_factors_are_freed_across_threads(solver):
    # scipy's SuperLU leaks a factor freed on another thread than the one that made it (scipy
    # issue 15921), and under jit the solves run on XLA's threads. Six factorisations asked
    # for from six fresh threads, only the newest kept, must not hold six factors' memory.
    # PARDISO's factors of one pattern share a handle: an evicted one frees its slot alone.
    if solver == "pardiso" and not _host.available("pardiso"):
        pytest.skip("PARDISO is not available here")
    disc = mf.discretize(mf.scenes.kirsch(n=4000).problem, k=21, weights="kernel")
    from mfpm_jax._assembly import matrix_values

    lam, mu = disc.problem.material.lame(2)
    st = disc.structure
    data = np.asarray(matrix_values(st.pattern, st.plan, disc.d2, disc.d1, lam, mu, 2))
    cache = FactorCache(max_bytes=0)  # keep only the newest factor
    host = HostSolver(st.pattern, solver, 2, cache=cache)
    b = np.ones(host.pattern.shape[0])

    def call(s):
        t = threading.Thread(target=lambda: host.solve(data * s, b))
        t.start()
        t.join()

    call(1.0)
    size = cache.nbytes()
    before = _rss_bytes()
    for s in (1.1, 1.2, 1.3, 1.4, 1.5):
        call(s)
    assert host.n_factorisations == 6 and len(cache.keys(host)) == 1
    assert _rss_bytes() - before < 2 * size, (_rss_bytes() - before, size)
    cache.close()


# -- under-constrained problems --------------------------------------------------------------


def test_under_constrained_statics_raise_naming_the_free_motions():
    p, tags, nrm = _layouts.kirsch_layout(400)
    mat = mf.Material(E=2.0, nu=0.25)
    free = {t: mf.Traction([0.0, 0.0]) for t in (1, 2, 3)}
    loads = {4: mf.Traction([1.0, 0.0]), 5: mf.Traction([0.0, 1.0])}
    cloud = mf.Cloud(p, tags=tags, normals=nrm)
    with pytest.raises(
        ValueError,
        match=r"3 rigid-body motion\(s\) free \(translation along x, "
        r"translation along y, rotation about z\)",
    ):
        mf.solve_static(mf.Problem(cloud, mat, {**free, **loads}))
    one = {**free, 2: mf.Symmetry(), **loads}  # x = 0 rolls: u_x and the rotation pinned
    with pytest.raises(ValueError, match=r"1 rigid-body motion\(s\) free \(translation along y\)"):
        mf.solve_static(mf.Problem(cloud, mat, one))
    ok = mf.solve_static(mf.Problem(cloud, mat, {**one, 3: mf.Symmetry()}))
    assert float(jnp.abs(ok.displacement).max()) < 10.0


def test_under_constrained_3d_names_the_rotations():
    p, tags, nrm = _layouts.lame_sphere_layout(700)
    mat = mf.Material(E=1.0, nu=0.3)
    tr = {t: mf.Traction([0.0, 0.0, 0.0]) for t in range(1, 6)}
    cloud = mf.Cloud(p, tags=tags, normals=nrm)
    with pytest.raises(ValueError, match=r"6 rigid-body motion\(s\) free .*rotation about x"):
        mf.solve_static(mf.Problem(cloud, mat, tr))


# -- both ways in CI -------------------------------------------------------------------------


@pytest.mark.skipif(
    os.environ.get(_linsolve.ENV) == "superlu" or not HAVE_PARDISO,
    reason="already the fallback run",
)
@pytest.mark.slow  # .ci/run runs this file with MFPM_JAX_SOLVER=superlu instead
def test_the_file_passes_with_the_superlu_fallback():
    env = dict(os.environ, **{_linsolve.ENV: "superlu"})
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            __file__,
            "-n",
            "0",
            "-q",
            "-x",
            "-k",
            "agrees or gradients or auto or non_converging or under",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert " passed" in run.stdout and "failed" not in run.stdout
