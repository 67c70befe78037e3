"""Elastostatics: patch tests, convergence rates on the scenes, gradients, bad input, CLI."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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
    bcs = {1: mf.Traction(lambda x, t: -unit(x) @ sig.T), 2: mf.Symmetry(), 3: mf.Symmetry(),
           4: mf.Traction(sig[:, 0]), 5: mf.Traction(sig[:, 1])}  # fmt: skip
    sol = mf.solve_static(mf.Problem(mf.Cloud(p, tags=tags, normals=nrm), mat, bcs))
    assert float(jnp.max(jnp.abs(sol.displacement - u0(jnp.asarray(p))))) <= 1e-13


def test_patch_3d_every_condition_kind():
    p, tags, nrm = _layouts.lame_sphere_layout(1500, layout="graded")
    mat = mf.Material(E=1.0, nu=0.3)
    G = np.diag([1e-3, 2e-3, -1e-3])
    _, sig = linear_field(G, mat, 3)
    u0 = lambda x, t=0.0: x @ jnp.asarray(G).T
    bcs = {1: mf.Traction(lambda x, t: -unit(x) @ sig.T), 2: mf.Traction(lambda x, t: unit(x) @ sig.T),
           3: mf.Symmetry(), 4: mf.Displacement(u0),
           5: mf.Mixed(displacement={2: 0.0}, traction={0: 0.0, 1: 0.0})}  # fmt: skip
    sol = mf.solve_static(mf.Problem(mf.Cloud(p, tags=tags, normals=nrm), mat, bcs))
    assert float(jnp.max(jnp.abs(sol.displacement - u0(jnp.asarray(p))))) <= 1e-13


def test_kirsch_second_order_in_sif_and_displacement():
    ns, sif, disp = [], [], []
    for n in (1000, 2000, 4000, 8000):
        rep = mf.scenes.kirsch(n=n).run(order=2, timing=False)
        ns.append(rep["n_particles"])
        sif.append(rep["errors"]["sif_error"])
        disp.append(rep["errors"]["displacement_l2"])
    assert fitted_order(ns, sif, 2) >= 1.8, sif
    assert fitted_order(ns, disp, 2) >= 1.8, disp


def test_kirsch_sif_error_at_16k_particles():
    rep = mf.scenes.kirsch(n=16000).run(order=2, timing=False)
    assert 14000 <= rep["n_particles"] <= 18000
    assert rep["errors"]["sif_error"] <= 1e-3, rep["errors"]


@pytest.mark.parametrize("seed", range(5))
def test_kirsch_jittered_still_converges(seed):
    errs = [mf.scenes.kirsch(n=n, jitter=0.2, seed=seed).run(order=2, timing=False)["errors"]
            for n in (1000, 4000)]  # fmt: skip
    assert errs[1]["displacement_l2"] < 0.6 * errs[0]["displacement_l2"], errs
    assert errs[1]["stress_l2"] < 0.6 * errs[0]["stress_l2"], errs


def test_rod_statics_second_order():
    ns = (50, 100, 200, 400)
    errs = [mf.scenes.rod_1d(n=n).run()["errors"]["displacement_l2"] for n in ns]
    assert fitted_order(ns, errs, 1) >= 1.9, errs


def test_lame_sphere_converges_at_order_1_5():
    # Scene defaults (cube-sphere layout, k = 60, kernel weights). Measured on this machine:
    # displacement_l2 0.157, 0.092, 0.030, 0.020 and stress_l2 0.159, 0.092, 0.037, 0.026 at
    # 1183, 1736, 3310, 5628 particles (fitted orders 4.1 and 3.5); the old default (graded
    # ring layout, k = 27, Voronoi weights) gave 0.41, 0.23, 0.24, 0.15 (order ~1.2).
    # M = 7..10 cube-sphere patches: 1183, 1736, 2439, 3310 particles; at 2439: 0.048 / 0.052,
    # so the fitted orders over these four are 4.9 (displacement) and 4.3 (stress).
    # The scene's report errors, computed without run()'s second (timing) solve.
    from mfpm_jax.scenes._scene import rel_l2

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
    assert fitted_order(ns, disp, 3) >= 1.5, disp
    assert fitted_order(ns, strs, 3) >= 1.5, strs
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
    for key in ("scene", "dim", "n_particles", "k", "weights", "errors", "quantities",
                "timings", "dt", "n_steps", "stable", "growth_rate"):  # fmt: skip
        assert key in rep
    assert set(rep["timings"]) >= {"neighbours", "operators", "assemble", "solve", "compile",
                                   "total"}  # fmt: skip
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


def test_iterative_solver_matches_direct_and_gradients_agree():
    prob = mf.scenes.kirsch(n=900).problem
    direct = mf.discretize(prob, k=21, weights="kernel", solver="direct")
    iterative = mf.discretize(prob, k=21, weights="kernel", solver="iterative")
    assert iterative.structure.solver.method == "iterative"
    u_d = mf.solve_static(direct).displacement
    u_i = mf.solve_static(iterative).displacement
    assert float(jnp.max(jnp.abs(u_i - u_d))) <= 1e-8 * float(jnp.max(jnp.abs(u_d)))

    def loss(disc, E):
        mat = mf.Material(E=E, nu=0.33, plane="stress")
        return jnp.sum(mf.solve_static(disc, material=mat).displacement ** 2)

    g_d = jax.grad(lambda E: loss(direct, E))(1e5)
    g_i = jax.grad(lambda E: loss(iterative, E))(1e5)
    np.testing.assert_allclose(g_i, g_d, rtol=1e-6)


def test_block_jacobi_solver_matches_direct_and_gradients_agree(monkeypatch):
    # The 3D automatic choice beyond DIRECT_MAX_DOFS_3D, here lowered so that the Lame octant
    # at 1183 particles (k = 60) takes it, cut into groups of at most 300 particles.
    from mfpm_jax import _linsolve

    monkeypatch.setattr(_linsolve, "DIRECT_MAX_DOFS_3D", 1000)
    monkeypatch.setattr(_linsolve, "BLOCK_PARTICLES", 300)
    scene = mf.scenes.lame_sphere(n=1183)
    opts = {"k": scene.defaults["k"], "weights": scene.defaults["weights"]}
    direct = mf.discretize(scene.problem, solver="direct", **opts)
    blocks = mf.discretize(scene.problem, **opts)
    host = blocks.structure.solver
    assert host.method == "block_jacobi" and len(host.groups) == 4, host.method
    # The groups partition the dofs, keep each particle's dofs together and are compact.
    dofs = np.concatenate(host.groups)
    assert np.array_equal(np.sort(dofs), np.arange(3 * blocks.n))
    x = np.asarray(blocks.points)
    for g in host.groups:
        assert np.array_equal(g[::3] // 3, g[1::3] // 3) and len(g) <= 3 * 300
        span = np.prod(np.ptp(x[g[::3] // 3], axis=0))
        assert span <= 0.5 * np.prod(np.ptp(x, axis=0)), span
    u_d = mf.solve_static(direct).displacement
    u_b = mf.solve_static(blocks).displacement
    assert float(jnp.max(jnp.abs(u_b - u_d))) <= 1e-8 * float(jnp.max(jnp.abs(u_d)))

    def loss(disc, E):  # the gradient runs the transposed (adjoint) block-Jacobi solve
        return jnp.sum(mf.solve_static(disc, material=mf.Material(E=E, nu=0.3)).displacement ** 2)

    g_d = jax.grad(lambda E: loss(direct, E))(1.0)
    g_b = jax.grad(lambda E: loss(blocks, E))(1.0)
    np.testing.assert_allclose(g_b, g_d, rtol=1e-6)
    # A GMRES that cannot converge says so, and names the way out (jax re-raises the
    # callback's RuntimeError as its runtime error, a ValueError, with the message kept).
    host.rtol, host.maxiter = 1e-30, 1
    with pytest.raises((RuntimeError, ValueError), match="did not converge.*solver='direct'"):
        jax.block_until_ready(mf.solve_static(blocks, material=mf.Material(E=2.0, nu=0.3)))


def test_factor_cache_is_bounded_by_bytes(monkeypatch):
    from mfpm_jax import _linsolve
    from mfpm_jax._assembly import matrix_values

    disc = mf.discretize(mf.scenes.kirsch(n=300).problem, k=13)
    host = _linsolve.HostSolver(disc.structure.pattern, "direct", 2)
    lam, mu = disc.problem.material.lame(2)
    data = np.asarray(matrix_values(disc.structure.pattern, disc.plan, disc.d2, disc.d1,
                                    lam, mu, 2))  # fmt: skip
    monkeypatch.setattr(_linsolve, "CACHE_BYTES", 0)  # keep only the newest factor
    held = []  # factors alive while each new one is computed: the peak memory
    splu = _linsolve.spla.splu
    monkeypatch.setattr(_linsolve.spla, "splu",
                        lambda *a, **k: held.append(len(host._cache)) or splu(*a, **k))  # fmt: skip
    for s in (1.0, 1.1, 1.2):
        host.factor(data * s)
    assert len(host._cache) == 1 and host.n_factorisations == 3
    assert held == [0, 0, 0]  # the old factor is dropped before the next one is made
    monkeypatch.setattr(_linsolve, "CACHE_BYTES", 1 << 40)
    for s in (1.3, 1.4, 1.5, 1.6, 1.7):
        host.factor(data * s)
    assert len(host._cache) == 4  # then the count bound (cache_size = 4) applies


def _equilibrated_kirsch_values(n, k):
    # Row-equilibrated values, as solve_static passes them (raw rows span ~1 to ~E/h^2, and
    # two pivot orders then agree only to ~cond * eps, 1e-8 here).
    from mfpm_jax._assembly import matrix_values

    disc = mf.discretize(mf.scenes.kirsch(n=n).problem, k=k)
    lam, mu = disc.problem.material.lame(2)
    p = disc.structure.pattern
    data = np.asarray(matrix_values(p, disc.plan, disc.d2, disc.d1, lam, mu, 2))
    row_max = np.zeros(p.shape[0])
    np.maximum.at(row_max, p.row_ids, np.abs(data))
    return disc, data / row_max[p.row_ids]


def test_repeated_values_skip_the_hash_but_not_a_change(monkeypatch):
    # The per-step fast path compares with the last values exactly: a repeat reuses the factor
    # without hashing, and a one-entry change (same shape) must not be mistaken for a repeat.
    import scipy.sparse.linalg as spla

    from mfpm_jax import _linsolve

    disc, data = _equilibrated_kirsch_values(300, 13)
    host = _linsolve.HostSolver(disc.structure.pattern, "direct", 2)
    b = np.linspace(1.0, 2.0, host.pattern.shape[0])
    host.solve(data, b)
    hashed = []
    blake = _linsolve.hashlib.blake2b
    monkeypatch.setattr(_linsolve.hashlib, "blake2b",
                        lambda *a, **k: hashed.append(1) or blake(*a, **k))  # fmt: skip
    x_repeat = host.solve(data.copy(), b)
    changed = data.copy()
    changed[7] *= 1.5
    x_changed = host.solve(changed, b)
    assert len(hashed) == 1 and host.n_factorisations == 2
    np.testing.assert_allclose(x_repeat, spla.spsolve(host.matrix(data).tocsc(), b), rtol=1e-10)
    np.testing.assert_allclose(x_changed, spla.spsolve(host.matrix(changed).tocsc(), b),
                               rtol=1e-10)  # fmt: skip


def test_superlu_falls_back_to_colamd_when_the_check_fails(monkeypatch):
    # The default factor (minimum degree on A + A^T, diagonal pivoting) is checked on a random
    # right-hand side; a residual above SPLU_CHECK_RTOL redoes it with COLAMD and partial
    # pivoting. Forcing the check to fail must still give the right solution, via COLAMD.
    import scipy.sparse.linalg as spla

    from mfpm_jax import _linsolve

    disc, data = _equilibrated_kirsch_values(300, 13)
    specs = []
    splu = _linsolve.spla.splu
    monkeypatch.setattr(_linsolve.spla, "splu",
                        lambda A, **k: specs.append(k["permc_spec"]) or splu(A, **k))  # fmt: skip
    b = np.linspace(1.0, 2.0, disc.structure.pattern.shape[0])
    for rtol, expect in ((1e-10, ["MMD_AT_PLUS_A"]), (0.0, ["MMD_AT_PLUS_A", "COLAMD"])):
        specs.clear()
        monkeypatch.setattr(_linsolve, "SPLU_CHECK_RTOL", rtol)
        host = _linsolve.HostSolver(disc.structure.pattern, "direct", 2)
        x = host.solve(data, b)
        assert specs == expect
        np.testing.assert_allclose(x, spla.spsolve(host.matrix(data).tocsc(), b), rtol=1e-10)
    # Rows of very different size (the raw values: value rows ~1, Navier rows ~E/h^2) make
    # diagonal pivoting fill badly, so they go straight to COLAMD.
    specs.clear()
    host = _linsolve.HostSolver(disc.structure.pattern, "direct", 2)
    host.factor(data * np.where(np.arange(data.size) % 2, 1.0, 1e4))
    assert specs == ["COLAMD"]


def test_factor_byte_bound_spans_all_solvers(monkeypatch):
    # A sweep over sizes keeps each discretisation's solver alive, so the byte bound is global:
    # a new factor in one solver evicts the least recently used factors of the others.
    from mfpm_jax import _linsolve

    disc, data = _equilibrated_kirsch_values(300, 13)
    a = _linsolve.HostSolver(disc.structure.pattern, "direct", 2)
    b = _linsolve.HostSolver(disc.structure.pattern, "direct", 2)
    a.factor(data)
    a.factor(data * 1.1)
    size = a._bytes() / 2
    monkeypatch.setattr(_linsolve, "CACHE_BYTES", int(1.5 * size))  # room for one old factor
    b.factor(data * 1.2)  # a's older factor goes first, then the bound holds
    assert len(a._cache) == 1 and len(b._cache) == 1
    assert a._bytes() + b._bytes() <= 2 * size * 1.01
    a.factor(data * 1.1)  # a cache hit makes a's factor the most recent one
    b.factor(data * 1.3)  # so b's own older factor is dropped, not a's
    assert len(a._cache) == 1 and len(b._cache) == 1
    assert b._last is not None and a._last is not None
    a.clear()  # frees a's factors now (a script moving on to another problem); b keeps its own
    assert a._bytes() == 0 and a._last is None and len(b._cache) == 1
    count = a.n_factorisations
    a.factor(data * 1.1)
    assert a.n_factorisations == count + 1


def _rss_bytes():
    with open("/proc/self/status") as fh:
        return int(fh.read().split("VmRSS:")[1].split()[0]) * 1024


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="needs Linux /proc")
def test_factors_are_freed_across_threads(monkeypatch):
    # scipy's SuperLU leaks a factor freed on another thread than the one that made it (scipy
    # issue 15921); under jit the solves run on XLA's threads. HostSolver factorises and evicts
    # on one thread of its own, so six factorisations called from six fresh threads, with only
    # the newest kept, must not hold six factors' memory. Without that thread: +5 factors.
    import threading

    from mfpm_jax import _linsolve
    from mfpm_jax._assembly import matrix_values

    disc = mf.discretize(mf.scenes.kirsch(n=4000).problem, k=21, weights="kernel")
    host = _linsolve.HostSolver(disc.structure.pattern, "direct", 2)
    lam, mu = disc.problem.material.lame(2)
    data = np.asarray(matrix_values(disc.structure.pattern, disc.plan, disc.d2, disc.d1,
                                    lam, mu, 2))  # fmt: skip
    monkeypatch.setattr(_linsolve, "CACHE_BYTES", 0)  # keep only the newest factor

    def call(s):
        t = threading.Thread(target=lambda: host.solve(data * s, np.ones(data.size and
                                                                          host.pattern.shape[0])))
        t.start()
        t.join()

    call(1.0)
    size = host._bytes()
    before = _rss_bytes()
    for s in (1.1, 1.2, 1.3, 1.4, 1.5):
        call(s)
    assert host.n_factorisations == 6 and len(host._cache) == 1
    assert _rss_bytes() - before < 2 * size, (_rss_bytes() - before, size)
