"""Elastodynamics: exact condensation, leapfrog, critical step, scenes."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import backend_compiles, fitted_order, reference_trajectory, stop_after

import mfpm_jax as mf
from mfpm_jax._condense import blocks


@pytest.mark.parametrize("stabilization", [None, "caughey"])
@pytest.mark.parametrize("scene,n", [(mf.scenes.impulse_bar, 120), (mf.scenes.impulse_bar_3d, 250)])
def test_condensed_stepping_matches_full_system(scene, n, stabilization):
    from mfpm_jax._stabilize import resolve_stabilization

    sc = scene(n=n)
    # voronoi weights: the algebra under test does not depend on them, and 3D kernel stencils
    # of k = 19 have a growing mode (benchmarks/README.md, Stable defaults)
    disc = mf.discretize(sc.problem, k=9 if "3d" not in sc.name else 19, weights="voronoi")
    assert not blocks(disc.structure).block_local  # traction rows couple boundary particles
    dt = 0.5 * mf.critical_dt(disc, stabilization=stabilization)
    traj = mf.simulate(disc, 40 * dt, dt=dt, stabilization=stabilization)
    beta = resolve_stabilization(disc, disc.problem.material, stabilization).beta
    assert (beta > 0) == (stabilization is not None)
    ref = reference_trajectory(disc, traj.dt, traj.n_steps, beta)
    got = np.asarray(traj.displacement[1:])
    assert np.max(np.abs(got - ref)) <= 1e-10 * np.max(np.abs(ref))


def test_pure_displacement_boundaries_skip_the_boundary_solve():
    from mfpm_jax._stabilize import resolve_stabilization

    p = mf.scenes.impulse_bar(n=150).problem
    shake = lambda x, t: jnp.zeros_like(x).at[:, 0].set(0.01 * jnp.sin(5.0 * t))
    bcs = {1: mf.Displacement(0.0), 2: mf.Displacement(0.0), 3: mf.Displacement(shake)}
    disc = mf.discretize(mf.Problem(p.cloud, p.material, bcs), k=9)
    assert blocks(disc.structure).block_local  # every boundary row is its own particle's
    dt = 0.5 * mf.critical_dt(disc)
    traj = mf.simulate(disc, 40 * dt, dt=dt)  # the default (Caughey) scheme
    beta = resolve_stabilization(disc, disc.problem.material, "caughey").beta
    ref = reference_trajectory(disc, traj.dt, traj.n_steps, beta)
    got = np.asarray(traj.displacement[1:])
    assert int(traj.result) == 0 and np.abs(ref).max() > 1e-4  # the shaken end moves the bar
    assert np.max(np.abs(got - ref)) <= 1e-10 * np.max(np.abs(ref))


def test_dt_above_critical_raises_and_dt_none_uses_safety_factor():
    disc = mf.discretize(mf.scenes.impulse_bar(n=150).problem, k=9)
    crit = mf.critical_dt(disc)  # of the default (damped) scheme, which simulate runs
    assert crit < mf.critical_dt(disc, stabilization=None)
    with pytest.raises(ValueError, match="critical step"):
        mf.simulate(disc, 1.0, dt=1.5 * crit)
    with pytest.raises(ValueError, match="stabilization=None"):  # names the way out
        mf.simulate(disc, 1.0, dt=1.01 * crit)
    assert mf.simulate(disc, 0.2, dt=crit).dt <= crit  # the limit itself is accepted
    traj = mf.simulate(disc, 0.5)
    assert traj.dt <= 0.9 * crit * (1 + 1e-9)
    assert traj.n_steps == int(np.ceil(0.5 / (0.9 * crit) - 1e-9))


def test_critical_dt_matches_dense_spectrum():
    disc = mf.discretize(mf.scenes.impulse_bar(n=150).problem, k=9)
    from mfpm_jax._dynamics import dense_condensed

    lam = np.linalg.eigvals(dense_condensed(disc))
    np.testing.assert_allclose(
        mf.critical_dt(disc, stabilization=None), 2 / np.sqrt(np.max(np.abs(lam))), rtol=1e-6
    )


@pytest.mark.slow
def test_impulse_bar_before_reflection_converges_and_stays_bounded_after():
    errs, ns = [], []
    for n in (400, 800, 1600):
        sc = mf.scenes.impulse_bar(n=n)
        rep = sc.run(t_end=1.0)
        ns.append(rep["n_particles"])
        errs.append(rep["errors"]["stress_max"])
        assert rep["stable"]
    assert fitted_order(ns, errs, 2) >= 1.0, errs
    # t_end = 3: both reflections. Bounded and still converging (default Caughey damping:
    # stress_max 0.22 / 0.10 / 0.054 at 460 / 1065 / 1920 particles, order 2.0; the damping
    # costs this sharp pulse 2.7x against the undamped k = 9 scheme, benchmarks/README.md)
    full = [mf.scenes.impulse_bar(n=n).run() for n in (800, 1600)]
    e_full = [r["errors"]["stress_max"] for r in full]
    assert all(r["stable"] for r in full) and max(e_full) < 0.2, e_full
    assert fitted_order([r["n_particles"] for r in full], e_full, 2) >= 1.5, e_full


@pytest.mark.parametrize(("order", "band"), [(4, (2.5, 3.4)), (2, (1.9, 2.6))])
def test_annulus_converges(order, band):
    ns, errs = [], []
    for n in (250, 500, 1000):
        rep = mf.scenes.annulus(n=n).run(order=order)
        assert rep["stable"]
        ns.append(rep["n_particles"])
        errs.append(rep["errors"]["displacement_l2"])
    # Measured at 270 / 510 / 1 011 particles: order 4 (the scene's default) 2.1e-2, 8.2e-3,
    # 3.0e-3, rate 2.94; order 2 (k = 13, kernel) 2.5e-2, 1.2e-2, 5.6e-3, rate 2.25.
    assert band[0] <= fitted_order(ns, errs, 2) <= band[1], errs
    assert all(b < a for a, b in zip(errs, errs[1:])), errs


def test_rod_frequencies_second_order():
    ns = (20, 40, 80, 160)
    errs = [mf.scenes.rod_frequencies(n)[1] for n in ns]
    assert fitted_order(ns, errs, 1) >= 1.9, errs


def test_blow_up_is_reported_with_frames_so_far():
    sc = mf.scenes.impulse_bar(n=300)
    # voronoi weights with k = 13 on the bar have fast-growing modes even damped (the default
    # kernel weights have none: tests/test_default_stability.py)
    disc = mf.discretize(sc.problem, k=13, weights="voronoi")
    # simulate says so before running (its growth estimate: 0.76 per unit time x t_end 30)
    with pytest.warns(RuntimeWarning, match="growing"):
        with pytest.raises(RuntimeError, match="critical step") as info:
            mf.simulate(disc, 30.0, save_every=20, chunk=5)
    traj = info.value.trajectory
    assert int(traj.result) in (1, 2) and int(traj.failed_step) > 0
    assert len(traj.times) > 1 and float(traj.times[-1]) < int(traj.failed_step) * traj.dt
    assert np.all(np.isfinite(np.asarray(traj.displacement)))  # frames so far, all usable
    assert len(traj.displacement) == len(traj.times)
    quiet = mf.simulate(disc, 30.0, save_every=20, chunk=5, throw=False, check_stability="off")
    assert int(quiet.result) in (1, 2)


def test_blow_up_in_the_last_steps_after_the_saved_groups_is_reported():
    """A blow-up in the steps after the last full saved group (here every step: one group
    would be longer than the run) raises as one inside a group does, keeping frame 0."""
    disc = mf.discretize(mf.scenes.impulse_bar(n=300).problem, k=13, weights="voronoi")
    with pytest.raises(RuntimeError, match="critical step") as info:
        mf.simulate(disc, 30.0, save_every=10**6, check_stability="off")
    traj = info.value.trajectory
    assert int(traj.result) in (1, 2) and int(traj.failed_step) > 0
    assert len(traj.times) == len(traj.displacement) == 1 and float(traj.times[0]) == 0.0
    assert np.all(np.isfinite(np.asarray(traj.displacement)))


def test_growth_past_the_bound_is_detected_inside_jit_as_outside():
    # E ten times the problem's: the step planned on the problem's own material (API.md) is
    # about 3x the critical one, and the run grows without becoming non-finite for a while.
    sc = mf.scenes.impulse_bar(n=300)
    disc = sc.discretize()
    stiff = dataclasses.replace(sc.problem.material, E=10 * sc.problem.material.E)
    eager = mf.simulate(disc, 2.0, save_every=50, material=stiff, throw=False)
    run = jax.jit(
        lambda E: mf.simulate(disc, 2.0, save_every=50, material=dataclasses.replace(stiff, E=E))
    )
    traced = run(stiff.E)
    assert int(eager.result) == 2 and int(eager.failed_step) > 0
    # the same bound inside the program: the same failure at the same step, NaN after it
    assert int(traced.result) == 2 and int(traced.failed_step) == int(eager.failed_step)
    frames = np.asarray(traced.displacement)
    after = np.asarray(traced.times) > int(traced.failed_step) * traced.dt
    assert after.any() and np.isnan(frames[after]).all()
    assert np.isfinite(frames[~after]).all()


def test_grad_through_simulate_wrt_E_and_load_amplitude():
    sc = mf.scenes.impulse_bar(n=150)
    disc = mf.discretize(sc.problem, k=9)
    dt = 0.5 * mf.critical_dt(disc)

    def loss(E, amp):
        bcs = {
            **sc.problem.bcs,
            3: mf.Traction(
                lambda x, t: jnp.broadcast_to(
                    jnp.array([amp * jnp.exp(-100 * (t - 0.3) ** 2), 0.0]), x.shape
                )
            ),
        }
        tr = mf.simulate(
            disc, 0.4, dt=dt, save_every=5, bcs=bcs, material=mf.Material(E=E, nu=0.0, rho=100.0)
        )
        return jnp.sum(tr.displacement[-1] ** 2)

    g = jax.grad(loss, argnums=(0, 1))(100.0, -100.0)
    eps = (1e-4, 1e-4)
    fd = [
        (loss(100.0 + eps[0], -100.0) - loss(100.0 - eps[0], -100.0)) / (2 * eps[0]),
        (loss(100.0, -100.0 + eps[1]) - loss(100.0, -100.0 - eps[1])) / (2 * eps[1]),
    ]
    np.testing.assert_allclose(g, fd, rtol=1e-5)


def test_cli_runs_a_dynamic_scene(capsys):
    import json

    from mfpm_jax._cli import main

    assert main(["impulse_bar", "--n", "300", "--t-end", "0.5", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["n_steps"] > 0 and rep["dt"] > 0 and rep["stable"] is True
    assert "critical_dt" in rep["quantities"]


def test_bar_3d_agrees_with_2d_at_matching_resolution():
    # h = 1/20 in both: 21 x 5 x 5 and 21 x 5 particles. With nu = 0 the two bars solve the same
    # 1D wave; they must agree with each other more closely than either agrees with the exact
    # series (their error is the shared axial discretisation error).
    # the same dt for both (the 3D scheme's, the smaller: its damped step is 0.45 of 2/omega_max
    # against 0.62 in 2D), so that the saved times coincide
    r3 = mf.scenes.impulse_bar_3d(n=525).run(t_end=1.5)
    r2 = mf.scenes.impulse_bar(n=105).run(t_end=1.5, dt=r3["dt"])
    s3, s2 = r3["_series"], r2["_series"]
    np.testing.assert_allclose(s3["x"], s2["x"], atol=1e-12)
    np.testing.assert_allclose(s3["t"], s2["t"], atol=1e-12)
    diff = np.max(np.abs(s3["num"] - s2["num"])) / 100.0
    assert r3["stable"] and r2["stable"]
    assert diff < min(r3["errors"]["stress_max"], r2["errors"]["stress_max"]), (diff, r3["errors"])


def test_spectrum_matches_dense_eigvals_and_arpack_extremes():
    # voronoi weights at k = 13 have growing modes (one-sided ties on the bar): ARPACK's
    # right-most eigenvalues of the first-order system converge to a rate worth checking
    disc = mf.discretize(mf.scenes.impulse_bar(n=150).problem, k=13, weights="voronoi")
    from mfpm_jax._dynamics import dense_condensed

    lam = np.linalg.eigvals(dense_condensed(disc))
    spec = mf.stability.spectrum(disc, stabilization=None)
    assert spec.dense and len(spec.eigenvalues) == len(lam)
    np.testing.assert_allclose(np.sort(np.abs(spec.eigenvalues)), np.sort(np.abs(lam)), rtol=1e-8)
    undamped = mf.critical_dt(disc, stabilization=None)
    np.testing.assert_allclose(spec.critical_dt, undamped, rtol=1e-6)
    sparse = mf.stability.spectrum(disc, dense_max=10, stabilization=None)
    assert not sparse.dense
    np.testing.assert_allclose(sparse.omega_max, spec.omega_max, rtol=1e-6)
    # ARPACK's right-most eigenvalues of the first-order system: a lower bound of the growth,
    # here converged to it
    assert spec.growth_rate > 1.0
    assert sparse.growth_rate <= spec.growth_rate * (1 + 1e-6)
    np.testing.assert_allclose(sparse.growth_rate, spec.growth_rate, rtol=1e-6)


def test_simulate_warns_when_the_spectrum_predicts_growth():
    disc = mf.discretize(mf.scenes.impulse_bar(n=150).problem, k=13, weights="voronoi")
    spec = mf.stability.spectrum(disc, stabilization=None)
    assert spec.growth_rate > 1.0  # one-sided ties on the bar: growing modes
    with pytest.warns(RuntimeWarning, match="growing"):
        mf.simulate(disc, 12.0 / spec.growth_rate, throw=False, save_every=50, stabilization=None)


def test_growth_bound_sees_a_short_pulse_in_a_long_run():
    # the bar's load is a pulse of width ~0.1 at t0 = 0.3; sampled at 33 times over t_end = 60
    # it was missed and the displacement scale came out 1e4 x too small (scale ~ sigma0 L / E = 1)
    from mfpm_jax._prepare import displacement_scale

    sc = mf.scenes.impulse_bar(n=150)
    disc = mf.discretize(sc.problem, k=9)
    z = jnp.zeros(2 * len(disc.plan.interior))
    scale = displacement_scale(disc, sc.problem.material, sc.problem.bcs, None, 60.0, z, z)
    assert 0.9 < scale <= 1.0 + 1e-9, scale


@pytest.mark.parametrize(
    "scene,n,k",
    [
        (mf.scenes.impulse_bar, 150, 9),
        (mf.scenes.impulse_bar, 150, 13),
        (mf.scenes.lame_sphere, 300, 27),
    ],
)
def test_matrix_free_force_equals_assembled_rows(scene, n, k):
    # The condensed force gathers particle blocks in compacted neighbour slots. The 2D bar
    # with k = 9 has 9 neighbours at every interior particle but 11 slots (boundary ties), so
    # the slots are cut; with k = 13 interior rows have 13, 15 or 18 neighbours, and the 3D
    # octant 27-30, so padding stays. The result must be the assembled K_II s_I + K_IB s_B.
    from mfpm_jax._assembly import matrix_values
    from mfpm_jax._condense import condensed_operator

    disc = mf.discretize(scene(n=n).problem, k=k)
    st, dim = disc.structure, disc.dim
    counts = st.mask[st.plan.interior].sum(axis=1)
    assert counts.min() < counts.max() or counts.max() < st.mask.shape[1]  # what is tested
    lam, mu = disc.problem.material.lame(dim)
    data = np.asarray(matrix_values(st.pattern, st.plan, disc.d2, disc.d1, lam, mu, dim))
    K = np.zeros(st.pattern.shape)
    np.add.at(K, (st.pattern.row_ids, st.pattern.indices), data)
    bl = blocks(st)
    rng = np.random.default_rng(1)
    s_I, s_B = rng.standard_normal(len(bl.I)), rng.standard_normal(len(bl.B))
    _, force = condensed_operator(st, disc.d2, disc.d1, lam, mu)
    ref = K[np.ix_(bl.I, bl.I)] @ s_I + K[np.ix_(bl.I, bl.B)] @ s_B
    got = np.asarray(force(jnp.asarray(s_I), jnp.asarray(s_B)))
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


@pytest.mark.parametrize("scene,n", [(mf.scenes.impulse_bar, 150), (mf.scenes.impulse_bar_3d, 250)])
def test_condensed_force_by_row_blocks_equals_the_one_pass_force(scene, n, monkeypatch):
    # ARPACK's matvecs apply the interior force by row blocks on large clouds (the last one
    # aligned to the end, overlapping the one before); small blocks here put these clouds on
    # that path. Values and reverse-mode derivatives must be those of the one-pass force.
    from mfpm_jax import _condense

    disc = mf.discretize(scene(n=n).problem)
    st = disc.structure
    lam, mu = disc.problem.material.lame(disc.dim)
    bl = blocks(st)
    P = bl.nav_idx.shape[0]
    rng = np.random.default_rng(2)
    s_I, s_B = (
        jnp.asarray(rng.standard_normal(len(bl.I))),
        jnp.asarray(rng.standard_normal(len(bl.B))),
    )
    w = jnp.asarray(rng.standard_normal(len(bl.I)))
    out = {}
    c_small = 20 if P % 20 else 21
    for c in (P, c_small):  # one pass; small blocks, the last one partial
        assert c == P or (P > 2 * c and P % c)
        monkeypatch.setattr(_condense, "FORCE_BLOCK_ROWS", c)
        monkeypatch.setattr(_condense, "FORCE_ONE_PASS_BYTES", 0)
        arr = _condense.condensed_arrays(st, disc.d2, disc.d1, lam, mu)
        _, force = _condense.condensed_apply(st, arr, blocked=True)
        f, vjp = jax.vjp(force, s_I, s_B)
        out[c] = (f, *vjp(w))
    for a, b in zip(out[P], out[c_small]):
        np.testing.assert_allclose(
            np.asarray(b), np.asarray(a), rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(a)))
        )


@pytest.mark.parametrize("scene,n", [(mf.scenes.impulse_bar, 150), (mf.scenes.impulse_bar_3d, 250)])
def test_condensed_boundary_rows_come_from_the_traction_and_value_blocks(scene, n):
    # On the direct pattern the condensed build gathers the boundary rows (K_BI, K_BB and
    # their scaling) from the traction and value blocks alone; on the general pattern it
    # takes them from all of K's values. Both must give the same arrays, for every K_BB method.
    import dataclasses

    from mfpm_jax import _assembly, _condense

    disc = mf.discretize(scene(n=n).problem)
    st = disc.structure
    assert len(st.plan.t_particle) and len(st.plan.v_particle)  # both kinds of boundary row
    nbr = st.neighbours.astype(np.int64)
    general = _assembly._general_pattern(nbr, st.mask, st.plan, st.dim, st.pattern.indices.dtype)
    assert st.pattern.from_blocks is not None and general.from_blocks is None
    lam, mu = disc.problem.material.lame(disc.dim)
    for method in ("host", "dense", "gmres"):
        got, want = (
            _condense._resolved_builder.__wrapped__(s, method)(disc.d2, disc.d1, lam, mu)
            for s in (st, dataclasses.replace(st, pattern=general))
        )
        assert jax.tree.structure(got) == jax.tree.structure(want)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=method)


# -- prepare / step / driver: transforms, checkpoints, refusals ---------------------------------


@pytest.fixture(scope="module")
def bar150():
    return mf.discretize(mf.scenes.impulse_bar(n=150).problem, k=9)


def test_trajectory_of_a_jitted_run_with_traced_material_gives_stress(bar150):
    # material is pytree data of the Trajectory, so it leaves the jit as values
    dt = 0.5 * mf.critical_dt(bar150)
    run = lambda E: mf.simulate(
        bar150,
        10 * dt,
        dt=dt,  # noqa: E731
        material=mf.Material(E=E, nu=0.0, rho=100.0),
    )
    traj = jax.jit(run)(100.0)
    sig = traj.stress(1)
    ref = mf.simulate(bar150, 10 * dt, dt=dt, material=mf.Material(E=100.0, nu=0.0, rho=100.0))
    assert float(traj.material.E) == 100.0
    np.testing.assert_allclose(sig, ref.stress(1), rtol=1e-12, atol=1e-14)


def test_spectrum_default_is_the_scheme_simulate_runs(bar150):
    spec = mf.stability.spectrum(bar150)
    assert spec.stabilization == "caughey"
    assert spec.critical_dt == mf.critical_dt(bar150)  # one omega_max behind both
    plain = mf.stability.spectrum(bar150, stabilization=None)
    assert plain.critical_dt == mf.critical_dt(bar150, stabilization=None) > spec.critical_dt


def test_second_call_with_new_material_values_does_not_recompile(bar150):
    dt = 0.5 * mf.critical_dt(bar150)
    run = lambda E: mf.simulate(
        bar150,
        12 * dt,
        dt=dt,
        save_every=4,  # noqa: E731
        material=mf.Material(E=E, nu=0.0, rho=100.0),
    )
    run(100.0)
    b, compiles = backend_compiles(lambda: run(120.0))
    assert compiles == 0, compiles
    assert not np.array_equal(np.asarray(run(100.0).displacement), np.asarray(b.displacement))


@pytest.mark.parametrize("stabilization", ["caughey", None])
def test_interrupted_and_resumed_run_is_bit_identical(bar150, tmp_path, stabilization):
    # traction bar: the host LU path; 103 steps, 2 per frame, 5 frames per chunk: 10 chunks
    # and a tail step
    dt = 0.5 * mf.critical_dt(bar150, stabilization=stabilization)
    kw = dict(dt=dt, save_every=2, chunk=5, stabilization=stabilization)
    t_end = 103 * dt
    ref = mf.simulate(bar150, t_end, **kw)
    d = tmp_path / "ck"
    with pytest.raises(KeyboardInterrupt, match="resume=True") as info:
        mf.simulate(
            bar150, t_end, checkpoint_dir=d, progress=stop_after(3, KeyboardInterrupt), **kw
        )
    assert str(d / "manifest.json") in str(info.value)
    assert len(info.value.trajectory.times) == 16  # frames so far: 1 + 3 chunks of 5
    got = mf.simulate(bar150, t_end, checkpoint_dir=d, resume=True, **kw)
    assert got.n_steps == ref.n_steps == 103
    np.testing.assert_array_equal(np.asarray(got.times), np.asarray(ref.times))
    np.testing.assert_array_equal(np.asarray(got.displacement), np.asarray(ref.displacement))
    assert int(got.result) == 0 and int(got.failed_step) == -1


def test_resume_after_a_crash_continues_from_the_last_checkpoint(bar150, tmp_path):
    dt = 0.5 * mf.critical_dt(bar150)
    obs = lambda t, u: (t, u[:5])  # noqa: E731  a pytree observer
    kw = dict(dt=dt, save_every=3, chunk=4, observe=obs, checkpoint_every=2)
    ref = mf.simulate(bar150, 60 * dt, **kw)
    d = tmp_path / "ck"
    with pytest.raises(RuntimeError, match="crash"):  # after chunk 3; checkpoint at chunk 2
        mf.simulate(
            bar150, 60 * dt, checkpoint_dir=d, progress=stop_after(3, RuntimeError("crash")), **kw
        )
    got = mf.simulate(bar150, 60 * dt, checkpoint_dir=d, resume=True, **kw)
    leaves = jax.tree_util.tree_leaves
    for a, b in zip(leaves(got.observed), leaves(ref.observed), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="n_steps"):  # a checkpoint of another run
        mf.simulate(bar150, 61 * dt, checkpoint_dir=d, resume=True, **kw)
    # ... and of another cloud of the same size: the same tables at other positions, or
    # another jittered cloud (other tables)
    moved = bar150.with_points(np.asarray(bar150.points) * 1.001)
    with pytest.raises(ValueError, match="positions: checkpoint") as info:
        mf.simulate(moved, 60 * dt, checkpoint_dir=d, resume=True, **kw)
    assert "structure:" not in str(info.value)
    other = mf.discretize(mf.scenes.impulse_bar(n=150, jitter=0.1).problem, k=9)
    assert other.n == bar150.n
    with pytest.raises(ValueError, match="structure: checkpoint"):
        mf.simulate(other, 60 * dt, checkpoint_dir=d, resume=True, **kw)


def test_checkpoint_seconds_bounds_the_writes_and_an_interrupt_still_saves(bar150, tmp_path):
    dt = 0.5 * mf.critical_dt(bar150)
    kw = dict(dt=dt, save_every=2, chunk=5)
    ref = mf.simulate(bar150, 103 * dt, **kw)
    d, seen = tmp_path / "ck", []

    def progress(step, n_steps):  # after each chunk: no checkpoint yet, then Ctrl-C
        seen.append((d / "manifest.json").exists())
        if len(seen) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt, match="resume=True"):
        mf.simulate(
            bar150, 103 * dt, checkpoint_dir=d, checkpoint_seconds=1e9, progress=progress, **kw
        )
    assert seen == [False, False, False] and (d / "manifest.json").exists()
    got = mf.simulate(bar150, 103 * dt, checkpoint_dir=d, resume=True, **kw)
    np.testing.assert_array_equal(np.asarray(got.displacement), np.asarray(ref.displacement))
    with pytest.raises(ValueError, match="`checkpoint_seconds` = 0"):
        mf.simulate(bar150, 103 * dt, checkpoint_dir=d, checkpoint_seconds=0, **kw)


def test_resume_refuses_other_loads_initial_values_and_observers(bar150, tmp_path):
    # the checkpoint of one run; each call below is another run: a resume must not continue
    # it with its frames as though they were the new run's
    dt = 0.5 * mf.critical_dt(bar150)
    obs = lambda t, u: u[:, 0].max()  # noqa: E731
    kw = dict(dt=dt, save_every=3, chunk=2, check_stability="off")
    d = tmp_path / "ck"
    with pytest.raises(KeyboardInterrupt):
        mf.simulate(bar150, 30 * dt, checkpoint_dir=d, observe=obs, progress=stop_after(2), **kw)
    bcs = {**bar150.problem.bcs, 3: mf.Traction([-2.0, 0.0])}
    u0 = lambda x: 1e-3 * jnp.sin(jnp.pi * x[:, :1]) * jnp.ones((1, 2))  # noqa: E731
    others = {
        "loads: other boundary or body-force values": dict(bcs=bcs, observe=obs),
        "initial: another u0 or v0": dict(u0=u0, observe=obs),
        "observe: another function, or other outputs": dict(observe=lambda t, u: u[:5]),
    }
    for phrase, extra in others.items():
        with pytest.raises(ValueError, match=phrase):
            mf.simulate(bar150, 30 * dt, checkpoint_dir=d, resume=True, **kw, **extra)
    got = mf.simulate(bar150, 30 * dt, checkpoint_dir=d, resume=True, observe=obs, **kw)
    ref = mf.simulate(bar150, 30 * dt, observe=obs, **kw)
    np.testing.assert_array_equal(np.asarray(got.observed), np.asarray(ref.observed))


def test_a_damaged_checkpoint_is_refused_naming_its_directory(bar150, tmp_path):
    import json
    import re
    import shutil

    dt = 0.5 * mf.critical_dt(bar150)
    kw = dict(dt=dt, save_every=3, chunk=2, check_stability="off")
    good = tmp_path / "good"
    with pytest.raises(KeyboardInterrupt):
        mf.simulate(bar150, 30 * dt, checkpoint_dir=good, progress=stop_after(3), **kw)

    def manifest(m):
        m["segments"] = m["segments"][:1]  # frames lost: times and frames out of step
        return m

    damage = {
        "cannot be read (manifest.json: JSONDecodeError": lambda d: (
            d / "manifest.json"
        ).write_text((good / "manifest.json").read_text()[:60]),
        "cannot be read (state-": lambda d: next(d.glob("state-*.npz")).write_bytes(b"x"),
        "inconsistent: its segments hold 3 frames where 7 were saved": lambda d: (
            d / "manifest.json"
        ).write_text(json.dumps(manifest(json.loads((d / "manifest.json").read_text())))),
    }
    for i, (phrase, edit) in enumerate(damage.items()):
        d = tmp_path / f"bad{i}"
        shutil.copytree(good, d)
        edit(d)
        with pytest.raises(ValueError, match=re.escape(phrase)) as info:
            mf.simulate(bar150, 30 * dt, checkpoint_dir=d, resume=True, **kw)
        assert str(d) in str(info.value) and "resume=False" in str(info.value)


def test_simulate_refuses_absurd_runs_and_non_finite_initial_values(bar150):
    with pytest.raises(ValueError, match=r"1e\+12 steps.*max_steps") as info:
        mf.simulate(bar150, 1.0, dt=1e-12)
    assert "max_steps=" in str(info.value)
    with pytest.raises(ValueError, match="max_steps = 10"):
        mf.simulate(bar150, 20 * 1e-3, dt=1e-3, max_steps=10)
    assert mf.simulate(bar150, 20 * 1e-3, dt=1e-3, max_steps=20).n_steps == 20
    u0 = np.zeros((bar150.n, 2))
    i = int(bar150.plan.interior[7])
    u0[i, 1] = np.nan
    with pytest.raises(ValueError, match=f"`u0` is NaN or inf at interior particle\\(s\\) {i}"):
        mf.simulate(bar150, 0.1, u0=u0)
    with pytest.raises(ValueError, match="`v0` is NaN or inf"):
        mf.simulate(bar150, 0.1, v0=lambda x: x / 0.0)


@pytest.mark.parametrize("stabilization", [None, "caughey"])
def test_boundary_solvers_give_the_same_run(bar150, stabilization):
    # the traction bar's K_BB couples particles: dense inverse, host LU and device GMRES
    # (solved to 10 eps relative residual each step) follow the same trajectory
    dt = 0.9 * mf.critical_dt(bar150, stabilization=stabilization)
    u0 = lambda x: jnp.stack([0.01 * jnp.sin(np.pi * x[:, 0]) * x[:, 1], 0 * x[:, 0]], axis=1)
    run = lambda m: mf.simulate(
        bar150, 100 * dt, dt=dt, save_every=10, u0=u0, stabilization=stabilization,
        boundary_solver=m,
    )  # fmt: skip
    ref = run("dense")
    scale = np.abs(np.asarray(ref.displacement)).max()
    assert scale > 1e-4 and int(ref.result) == 0
    for m in ("host", "gmres"):
        tr = run(m)
        err = np.abs(np.asarray(tr.displacement) - np.asarray(ref.displacement)).max() / scale
        assert int(tr.result) == 0 and err <= 1e-11, (m, err)


def test_gmres_boundary_solve_gradient_matches_the_direct_one(bar150):
    dt = 0.9 * mf.critical_dt(bar150)
    u0 = lambda x: jnp.stack([0.01 * jnp.sin(np.pi * x[:, 0]) * x[:, 1], 0 * x[:, 0]], axis=1)

    def loss(E, m):
        mat = mf.Material(E=E, nu=0.0, rho=100.0)
        tr = mf.simulate(bar150, 30 * dt, dt=dt, material=mat, u0=u0, boundary_solver=m)
        return jnp.sum(tr.displacement[-1] ** 2)

    g_dense, g_gmres = (jax.grad(loss)(100.0, m) for m in ("dense", "gmres"))
    assert abs(g_dense) > 0
    np.testing.assert_allclose(g_gmres, g_dense, rtol=1e-10)


def test_gmres_boundary_solve_that_does_not_converge_is_a_reported_failure(monkeypatch):
    # two Krylov vectors cannot reach the tolerance: the step reports a non-finite state
    # instead of running on with an inexact boundary
    from mfpm_jax import _condense

    monkeypatch.setattr(_condense, "GMRES_RESTART", 2)
    monkeypatch.setattr(_condense, "GMRES_MAXITER", 1)
    disc = mf.discretize(mf.scenes.impulse_bar(n=120).problem, k=9)
    dt = 0.9 * mf.critical_dt(disc)
    tr = mf.simulate(disc, 20 * dt, dt=dt, boundary_solver="gmres", throw=False)
    assert int(tr.result) == 1 and 0 <= int(tr.failed_step) <= 2
