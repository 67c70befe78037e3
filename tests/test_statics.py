"""Elastostatics: patch tests, convergence rates on the scenes, gradients, bad input, CLI."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp
from helpers import API_KEYS, backend_compiles

import mfpm_jax as mf
from mfpm_jax.scenes import _layouts


def fitted_order(ns, errs, dim):
    h = np.asarray(ns, float) ** (-1.0 / dim)
    return np.polyfit(np.log(h), np.log(errs), 1)[0]


def linear_field(G, mat, dim):
    G = jnp.asarray(G)
    lam, mu = mat.lame(dim)
    eps = 0.5 * (G + G.T)
    sig = lam * jnp.trace(eps) * jnp.eye(dim) + 2 * mu * eps
    return (lambda x, t=0.0: x @ G.T + 0.01), sig


def unit(x):
    return x / jnp.linalg.norm(x, axis=1, keepdims=True)


def test_patch_2d_every_condition_kind():
    p, tags, nrm = _layouts.kirsch_layout(700, jitter=0.2, seed=3)
    mat = mf.Material(E=1e5, nu=0.33, plane="stress")
    u, sig = linear_field([[1e-3, 2e-3], [-5e-4, 3e-3]], mat, 2)
    bcs = {
        1: mf.Traction(lambda x, t: -unit(x) @ sig.T),  # hole: function traction
        2: mf.Displacement(u),
        3: mf.Mixed(displacement={1: lambda x, t: u(x)[:, 1]}, traction={0: -sig[0, 1]}),
        4: mf.Traction(sig @ jnp.array([1.0, 0.0])),  # constant traction
        5: mf.Traction(lambda x, t: jnp.broadcast_to(sig @ jnp.array([0.0, 1.0]), x.shape)),
    }
    disc = mf.discretize(mf.Problem(mf.Cloud(p, tags=tags, normals=nrm), mat, bcs))
    sol = mf.solve_static(disc)
    x = jnp.asarray(p)
    assert float(jnp.max(jnp.abs(sol.displacement - u(x)))) <= 1e-12 * 1e3
    assert float(jnp.max(jnp.abs(sol.stress - sig))) <= 1e-9 * float(jnp.max(jnp.abs(sig)))


def test_patch_2d_symmetry_rows():
    p, tags, nrm = _layouts.kirsch_layout(700)
    mat = mf.Material(E=2.0, nu=0.25)
    G = np.diag([1e-2, -3e-3])  # u.n = 0 and no shear on both symmetry edges
    u, sig = linear_field(G, mat, 2)
    u0 = lambda x, t=0.0: x @ jnp.asarray(G).T
    bcs = {
        1: mf.Traction(lambda x, t: -unit(x) @ sig.T),
        2: mf.Symmetry(),
        3: mf.Symmetry(),
        4: mf.Traction(sig[:, 0]),
        5: mf.Traction(sig[:, 1]),
    }
    sol = mf.solve_static(mf.Problem(mf.Cloud(p, tags=tags, normals=nrm), mat, bcs))
    assert float(jnp.max(jnp.abs(sol.displacement - u0(jnp.asarray(p))))) <= 1e-13


def test_patch_3d_every_condition_kind():
    p, tags, nrm = _layouts.lame_sphere_layout(1500, layout="graded")
    mat = mf.Material(E=1.0, nu=0.3)
    G = np.diag([1e-3, 2e-3, -1e-3])
    _, sig = linear_field(G, mat, 3)
    u0 = lambda x, t=0.0: x @ jnp.asarray(G).T
    bcs = {
        1: mf.Traction(lambda x, t: -unit(x) @ sig.T),
        2: mf.Traction(lambda x, t: unit(x) @ sig.T),
        3: mf.Symmetry(),
        4: mf.Displacement(u0),
        5: mf.Mixed(displacement={2: 0.0}, traction={0: 0.0, 1: 0.0}),
    }
    sol = mf.solve_static(mf.Problem(mf.Cloud(p, tags=tags, normals=nrm), mat, bcs))
    assert float(jnp.max(jnp.abs(sol.displacement - u0(jnp.asarray(p))))) <= 1e-13


@pytest.mark.slow
def test_kirsch_second_order_in_sif_and_displacement():
    ns, sif, disp = [], [], []
    for n in (1000, 2000, 4000, 8000):
        rep = mf.scenes.kirsch(n=n).run(order=2, timing=False)
        ns.append(rep["n_particles"])
        sif.append(rep["errors"]["sif_error"])
        disp.append(rep["errors"]["displacement_l2"])
    assert fitted_order(ns, sif, 2) >= 1.8, sif
    assert fitted_order(ns, disp, 2) >= 1.8, disp


@pytest.mark.slow
def test_kirsch_sif_error_at_16k_particles():
    rep = mf.scenes.kirsch(n=16000).run(order=2, timing=False)
    assert 14000 <= rep["n_particles"] <= 18000
    assert rep["errors"]["sif_error"] <= 1e-3, rep["errors"]


@pytest.mark.parametrize(
    "seed", [0, 1] + [pytest.param(s, marks=pytest.mark.slow) for s in (2, 3, 4)]
)
def test_kirsch_jittered_still_converges(seed):
    # Measured over seeds 0-4 (1000 -> 4000 particles, order 2, jitter 0.2 h): rates in
    # h ~ N^(-1/2) of 1.90-2.80 (displacement) and 1.85-2.62 (stress), displacement_l2 at 4k
    # 2.3e-3 to 3.6e-3. The band allows for the seeds' scatter around second order.
    reps = [
        mf.scenes.kirsch(n=n, jitter=0.2, seed=seed).run(order=2, timing=False)
        for n in (1000, 4000)
    ]
    h = [rep.n_particles**-0.5 for rep in reps]
    for key in ("displacement_l2", "stress_l2"):
        e = [rep.errors[key] for rep in reps]
        rate = np.log(e[0] / e[1]) / np.log(h[0] / h[1])
        assert 1.6 <= rate <= 3.2, (key, rate, e)
    assert reps[1].errors["displacement_l2"] < 5e-3, reps[1].errors


def test_rod_statics_second_order():
    ns = (50, 100, 200, 400)
    errs = [mf.scenes.rod_1d(n=n).run()["errors"]["displacement_l2"] for n in ns]
    assert fitted_order(ns, errs, 1) >= 1.9, errs


@pytest.mark.slow
def test_lame_sphere_converges_over_the_cube_sphere_patches():
    # Scene defaults (cube-sphere layout, k = 60, kernel weights). Measured on this machine:
    # displacement_l2 0.157, 0.092, 0.030, 0.020 and stress_l2 0.159, 0.092, 0.037, 0.026 at
    # 1183, 1736, 3310, 5628 particles (fitted orders 4.1 and 3.5); the old default (graded
    # ring layout, k = 27, Voronoi weights) gave 0.41, 0.23, 0.24, 0.15 (order ~1.2).
    # M = 7..10 cube-sphere patches: 1183, 1736, 2439, 3310 particles; at 2439: 0.048 / 0.052,
    # so the fitted orders over these four are 4.9 (displacement) and 4.3 (stress).
    # The scene's report errors, computed without run()'s second (timing) solve.
    from mfpm_jax.scenes.exact import rel_l2

    ns, disp, strs = [], [], []
    for n in (1183, 1736, 2439, 3310):
        scene = mf.scenes.lame_sphere(n=n)
        disc = scene.discretize()
        sol = mf.solve_static(disc)
        x = np.asarray(disc.points)
        ns.append(disc.n)
        disp.append(rel_l2(sol.displacement, scene.exact_displacement(x)))
        strs.append(rel_l2(sol.stress, scene.exact_stress(x)))
    assert ns == [1183, 1736, 2439, 3310], ns
    # two-sided bands around the measured 4.9 / 4.3 (re-measured: 4.95 / 4.33): faster than
    # the asymptotic second order over these sizes, as the two error sources cancel in part
    assert 4.0 <= fitted_order(ns, disp, 3) <= 5.9, disp
    assert 3.5 <= fitted_order(ns, strs, 3) <= 5.2, strs
    assert disp[-1] <= 0.05 and strs[-1] <= 0.05, (disp, strs)


def _rod_problem():
    return mf.scenes.rod_1d(n=40).problem


def test_gradient_wrt_E_and_traction_matches_finite_differences():
    prob = _rod_problem()
    disc = mf.discretize(prob)

    def loss(E, tr):
        bcs = {**prob.bcs, 2: mf.Traction(jnp.array([tr]))}
        sol = mf.solve_static(disc, material=mf.Material(E=E, nu=0.0), bcs=bcs)
        return jnp.sum(sol.displacement**2) + jnp.sum(sol.stress[:, 0, 0])

    E, tr = 2.0, 0.7
    gE, gt = jax.grad(loss, argnums=(0, 1))(E, tr)
    eps = 1e-6
    fdE = (loss(E + eps, tr) - loss(E - eps, tr)) / (2 * eps)
    fdt = (loss(E, tr + eps) - loss(E, tr - eps)) / (2 * eps)
    np.testing.assert_allclose(gE, fdE, rtol=1e-5)
    np.testing.assert_allclose(gt, fdt, rtol=1e-5)
    # forward mode through the same solve
    _, tE = jax.jvp(lambda e: loss(e, tr), (E,), (1.0,))
    np.testing.assert_allclose(tE, fdE, rtol=1e-5)


def test_vmap_over_E_matches_loop_and_no_recompile():
    disc = mf.discretize(_rod_problem())
    f = jax.jit(lambda E: mf.solve_static(disc, material=mf.Material(E=E, nu=0.0)).displacement)
    Es = jnp.array([0.5, 1.0, 2.0])
    batched = jax.vmap(f)(Es)
    for i, E in enumerate(Es):
        np.testing.assert_allclose(batched[i], f(E), rtol=1e-12)
    n = f._cache_size()
    f(Es[0] * 3.0)  # same shape, dtype and placement as the calls above
    assert f._cache_size() == n


def test_with_points_gradient_matches_finite_differences():
    disc = mf.discretize(_rod_problem())
    p0 = jnp.asarray(disc.points)

    def loss(q):
        return jnp.sum(mf.solve_static(disc.with_points(q)).displacement ** 2)

    g = jax.grad(loss)(p0)
    for i in (5, 17):
        e = jnp.zeros_like(p0).at[i, 0].set(1e-6)
        fd = (loss(p0 + e) - loss(p0 - e)) / 2e-6
        np.testing.assert_allclose(g[i, 0], fd, rtol=1e-5, atol=1e-9)


def test_bad_problem_definitions_raise():
    p, tags, nrm = _layouts.rod_layout(20)
    cloud = mf.Cloud(p, tags=tags, normals=nrm)
    mat = mf.Material(E=1.0, nu=0.0)
    with pytest.raises(ValueError, match="tag"):
        mf.Problem(cloud, mat, {1: mf.Displacement(0.0)})  # tag 2 missing
    with pytest.raises(ValueError, match="7"):
        mf.Problem(cloud, mat, {1: mf.Displacement(0.0), 2: mf.Traction(0.0), 7: mf.Symmetry()})
    with pytest.raises(ValueError, match="nu"):
        mf.Material(E=1.0, nu=0.5)
    with pytest.raises(ValueError, match="E"):
        mf.Material(E=-1.0)
    with pytest.raises(ValueError, match="plane"):
        mf.Material(plane="membrane")
    with pytest.raises(ValueError, match="normals"):
        mf.Cloud(p, tags=tags)
    prob = mf.Problem(cloud, mat, {1: mf.Displacement(0.0), 2: mf.Traction(0.0)})
    disc = mf.discretize(prob)
    with pytest.raises(ValueError, match="Traction"):
        mf.solve_static(disc, bcs={1: mf.Traction(0.0), 2: mf.Traction(0.0)})
    with pytest.raises(ValueError, match="k"):
        mf.discretize(prob, k=2)


def test_cli_json_reports_one_object(capsys):
    from mfpm_jax._cli import main

    assert main(["rod_1d", "--n", "60", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    for key in API_KEYS:
        assert key in rep
    assert set(rep["timings"]) >= {
        "neighbours",
        "operators",
        "assemble",
        "solve",
        "compile",
        "total",
    }
    assert rep["errors"]["displacement_l2"] < 1e-3


def test_cli_kirsch_summary_plot_and_vtk(tmp_path, capsys):
    from mfpm_jax._cli import main

    png, vtu = tmp_path / "k.png", tmp_path / "k.vtu"
    assert main(["kirsch", "--n", "600", "--plot", str(png), "--vtk", str(vtu)]) == 0
    out = capsys.readouterr().out
    assert "sif" in out and "timings" in out
    assert png.stat().st_size > 1000 and vtu.stat().st_size > 1000
    import meshio

    m = meshio.read(vtu)
    assert m.point_data["displacement"].shape == (m.points.shape[0], 3)


@pytest.mark.parametrize("repeats", [False, True])
def test_csr_pattern_maps_every_coo_entry(repeats):
    """The COO -> CSR map that assembly sums through, with and without repeated pairs."""
    from mfpm_jax._assembly import _coo_to_csr

    rng = np.random.default_rng(3)
    ndof = 40
    pairs = rng.choice(ndof * ndof, size=300, replace=repeats)
    rows, cols = pairs // ndof, pairs % ndof
    r_u, c_u, to_csr = _coo_to_csr(rows, cols, ndof)
    key = r_u * ndof + c_u
    assert np.all(np.diff(key) > 0)  # unique pairs in CSR (row-major, sorted) order
    np.testing.assert_array_equal(key[to_csr], pairs)  # every entry lands on its own pair
    assert (len(key) < len(pairs)) == repeats


@pytest.mark.parametrize(
    "scene",
    [
        lambda: mf.scenes.rod_1d(n=60).discretize(),
        lambda: mf.scenes.kirsch(n=300).discretize(),  # traction and value rows on one particle
        lambda: mf.scenes.kirsch(n=300).discretize(order=2, k=13),
        lambda: mf.scenes.lame_sphere(n=400).discretize(),
    ],
    ids=["rod", "kirsch-o4", "kirsch-o2", "lame"],
)
def test_direct_pattern_is_the_sorted_coo_pattern(scene):
    """build_pattern places each entry from its stencil's sorted order; the general path sorts
    the COO entries. Both give the same CSR structure, the direct path's one gather from the
    blocks is the general path's kept entries permuted into CSR order, and both give the same
    matrix values; a stencil that lists a neighbour twice takes the general path, which sums
    the repeated pair."""
    from mfpm_jax import _assembly

    disc = scene()
    st = disc.structure
    nbr = st.neighbours.astype(np.int64)
    idx = st.pattern.indices.dtype
    general = _assembly._general_pattern(nbr, st.mask, st.plan, st.dim, idx)
    for a in ("indptr", "indices", "row_ids", "t_unique"):
        x, y = getattr(st.pattern, a), getattr(general, a)
        assert x.dtype == y.dtype == idx, a
        np.testing.assert_array_equal(x, y, err_msg=a)
    assert general.from_blocks is None and st.pattern.from_blocks.dtype == idx
    n_nav = len(st.plan.interior) * st.dim * st.neighbours.shape[1] * st.dim
    n_tr = len(st.plan.t_particle) * st.neighbours.shape[1] * st.dim
    flat = np.concatenate(
        [
            general.n_keep,
            general.t_keep + n_nav,
            np.arange(len(st.plan.v_particle) * st.dim) + n_nav + n_tr,
        ]
    )
    want = np.empty(general.nnz, np.int64)
    want[general.to_csr] = flat  # a permutation: every CSR entry has one source
    np.testing.assert_array_equal(st.pattern.from_blocks, want)
    values = [
        np.asarray(_assembly.matrix_values(p, st.plan, disc.d2, disc.d1, 2.0, 0.7, st.dim))
        for p in (st.pattern, general)
    ]
    np.testing.assert_array_equal(values[0], values[1])
    # the row scaling: from the blocks on the direct path, from the CSR rows on the general
    # one, both the reciprocal of each row's largest magnitude
    eq = [
        [
            np.asarray(a)
            for a in _assembly.equilibrated_values(p, st.plan, disc.d2, disc.d1, 2.0, 0.7, st.dim)
        ]
        for p in (st.pattern, general)
    ]
    A = sp.csr_matrix((values[0], st.pattern.indices, st.pattern.indptr), shape=st.pattern.shape)
    scale = 1.0 / abs(A).max(axis=1).toarray().ravel()
    for data, row_scale in eq:
        np.testing.assert_array_equal(row_scale, scale)
        np.testing.assert_array_equal(data, values[0] * scale[st.pattern.row_ids])

    i = int(st.plan.interior[0])
    last = int(np.flatnonzero(st.mask[i])[-1])
    nbr[i, last] = nbr[i, 1]  # one interior stencil lists its neighbour 1 twice
    repeated = _assembly.build_pattern(nbr, st.mask, st.plan, st.dim)
    rows = slice(*repeated.indptr[i * st.dim : i * st.dim + 2])
    assert repeated.nnz == st.pattern.nnz - st.dim * st.dim  # the pair is summed, once per row
    assert len(np.unique(repeated.indices[rows])) == rows.stop - rows.start


def test_static_solve_lowers_one_program_per_stage(caplog):
    # The host path of a solve (load check, rigid-motion check, Lame parameters, right-hand
    # side, system, stress) runs as six jitted programs; op by op it lowered over a hundred,
    # each also a persistent-cache lookup of a repeated CLI run. A size no other test uses
    # gives fresh shapes, so every program lowers here once.
    import logging

    disc = mf.scenes.kirsch(n=230).discretize(order=2, k=13)
    with jax.log_compiles(True), caplog.at_level(logging.WARNING, logger="jax"):
        mf.solve_static(disc)
    lowered = [r.getMessage() for r in caplog.records if r.getMessage().startswith("Compiling ")]
    assert 1 <= len(lowered) <= 6, lowered


def test_rediscretising_the_same_cloud_compiles_nothing_again():
    # A notebook that runs a cell again builds a new discretisation of the same cloud: its
    # structure equals the first one's, so the static programs are reused, not compiled again.
    scene = mf.scenes.kirsch(n=260)

    def run():
        disc = scene.discretize(order=2, k=13)
        return disc, mf.solve_static(disc)

    (d1, s1), first = backend_compiles(run)
    (d2, s2), second = backend_compiles(run)
    assert first > 0 and second == 0, (first, second)
    assert d2.structure is not d1.structure and d2.structure == d1.structure
    assert hash(d2.structure) == hash(d1.structure)
    np.testing.assert_array_equal(np.asarray(s2.displacement), np.asarray(s1.displacement))
    # anything that changes the tables or the rows changes the structure
    assert scene.discretize(order=2, k=15).structure != d1.structure
    fixed = {**scene.problem.bcs, 1: mf.Displacement(0.0)}
    other = mf.Problem(scene.problem.cloud, scene.problem.material, fixed)
    assert mf.discretize(other, order=2, k=13, weights="kernel").structure != d1.structure


def test_equal_structures_solve_with_their_own_solvers():
    # Structures compare by content, not by solver: a discretisation's differentiable solve
    # must still factor with its own solver (its method, its factor cache).
    prob = _rod_problem()
    discs = [mf.discretize(prob, solver=s) for s in ("superlu", "ilu_gmres")]
    assert discs[0].structure == discs[1].structure

    def loss(disc, E):
        return jnp.sum(mf.solve_static(disc, material=mf.Material(E=E, nu=0.0)).displacement ** 2)

    grads = []
    for disc in discs:
        before = [d.structure.solver.n_factorisations for d in discs]
        grads.append(float(jax.grad(lambda E, d=disc: loss(d, E))(2.0)))
        after = [d.structure.solver.n_factorisations for d in discs]
        made = [a - b for a, b in zip(after, before)]
        assert made == [int(d is disc) for d in discs], made
    assert grads[1] == pytest.approx(grads[0], rel=1e-8)


def test_numpy_boundary_function_solves_as_its_jax_twin():
    # a function that needs concrete values (np.asarray(x)) cannot be jitted: it is evaluated
    # eagerly, and the solve agrees with the traceable version of the same traction
    p, tags, nrm = _layouts.kirsch_layout(300)
    mat = mf.Material(E=2.0, nu=0.25)
    cloud = mf.Cloud(p, tags=tags, normals=nrm)
    sym = {1: mf.Traction(0.0), 2: mf.Symmetry(), 3: mf.Symmetry(), 5: mf.Traction(0.0)}
    t_np = lambda x, t: np.stack([1.0 + 0.1 * np.asarray(x)[:, 1], 0.0 * np.asarray(x)[:, 0]], 1)
    t_jnp = lambda x, t: jnp.stack([1.0 + 0.1 * x[:, 1], 0.0 * x[:, 0]], 1)
    u = [
        mf.solve_static(
            mf.discretize(mf.Problem(cloud, mat, {**sym, 4: mf.Traction(f)}))
        ).displacement
        for f in (t_np, t_jnp)
    ]
    assert float(jnp.max(jnp.abs(u[1]))) > 1e-2
    np.testing.assert_allclose(u[0], u[1], rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(u[1]))))


def test_pattern_indices_are_int32_where_they_fit_and_int64_beyond(monkeypatch):
    """The index arrays halve in int32; past the int32 range (forced here by lowering the
    limit) they are int64, and both give the same matrix and solution."""
    from mfpm_jax import _assembly

    problem = mf.scenes.kirsch(n=300).problem
    names = ("indptr", "indices", "row_ids", "n_keep", "t_keep", "to_csr", "t_unique")
    names += ("from_blocks", "row_source")
    out = {}
    for limit, dtype in ((2**31, np.int32), (100, np.int64)):
        monkeypatch.setattr(_assembly, "INDEX_INT32_LIMIT", limit)
        disc = mf.discretize(problem)
        p = disc.structure.pattern
        assert all(getattr(p, a).dtype == dtype for a in names), [
            getattr(p, a).dtype for a in names
        ]
        out[dtype] = (p, np.asarray(mf.solve_static(disc).displacement))
    (p32, u32), (p64, u64) = out[np.int32], out[np.int64]
    for a in names:
        np.testing.assert_array_equal(getattr(p32, a), getattr(p64, a))
    np.testing.assert_allclose(u32, u64, rtol=0, atol=1e-12 * np.abs(u64).max())
