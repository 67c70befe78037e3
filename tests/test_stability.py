"""Stability: damped spectra, stabilised growth rates, long runs, float32.

The plain-spectrum check against numpy on the dense condensed matrix lives in
test_dynamics.py (test_spectrum_matches_dense_eigvals_and_arpack_extremes); here the condensed
matrix is formed independently (dense Schur complement of the assembled K) and the damped
first-order spectrum is checked against numpy.linalg.eigvals of the explicit block matrix.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import dense_blocks
from test_default_stability import Started, box_problem, counting_estimates, stop_at_start

import mfpm_jax as mf
from mfpm_jax._dynamics import damping_matvec
from mfpm_jax._stabilize import resolve_stabilization


def explicit_condensed(disc):
    """K~ / rho = (K_II - K_IB K_BB^-1 K_BI) / rho from the assembled sparse K (dense numpy)."""
    KII, KIB, KBI, KBB = dense_blocks(disc)
    return (KII - KIB @ np.linalg.solve(KBB, KBI)) / float(disc.problem.material.rho)


@pytest.fixture(scope="module")
def small_bar():
    return mf.discretize(mf.scenes.impulse_bar(n=100).problem, k=13, weights="kernel")


def test_spectrum_agrees_with_explicit_condensation(small_bar):
    A = explicit_condensed(small_bar)
    lam = np.linalg.eigvals(A)
    spec = mf.stability.spectrum(small_bar, stabilization=None)
    np.testing.assert_allclose(
        np.sort_complex(spec.eigenvalues),
        np.sort_complex(lam),
        rtol=1e-7,
        atol=1e-9 * np.abs(lam).max(),
    )
    np.testing.assert_allclose(spec.growth_rate, np.abs(np.sqrt(lam + 0j).real).max(), rtol=1e-6)


@pytest.mark.parametrize("kind", ["rayleigh", "caughey", "hyperviscosity"])
def test_damped_spectrum_agrees_with_first_order_block_matrix(small_bar, kind):
    disc = small_bar
    A = explicit_condensed(disc)
    res = resolve_stabilization(disc, disc.problem.material, kind)
    nI = len(A)
    C = np.asarray(
        jax.vmap(damping_matvec(disc, disc.problem.material, res), in_axes=1, out_axes=1)(
            jnp.eye(nI)
        )
    )
    if kind == "rayleigh":
        np.testing.assert_allclose(C, -res.beta * A, atol=1e-9 * np.abs(A).max() * res.beta)
    if kind == "caughey":  # the default: C = beta A^2
        ref = res.beta * A @ A
        np.testing.assert_allclose(C, ref, atol=1e-9 * np.abs(ref).max())
    M = np.block([[np.zeros((nI, nI)), np.eye(nI)], [A, -C]])
    mu = np.linalg.eigvals(M)
    spec = mf.stability.spectrum(disc, stabilization=kind)
    assert spec.stabilization == kind
    top = mu.real.max()
    np.testing.assert_allclose(max(top, 0.0), spec.growth_rate, atol=1e-8)
    np.testing.assert_allclose(-top, spec.decay_rate, rtol=1e-5, atol=1e-10)
    assert spec.growth_rate == 0.0 and spec.decay_rate > 0  # both remove the growth here
    # the damped explicit limit is below the plain one and matches critical_dt
    assert spec.critical_dt < mf.critical_dt(disc, stabilization=None)
    np.testing.assert_allclose(
        spec.critical_dt, mf.critical_dt(disc, stabilization=kind), rtol=1e-3
    )


# The criterion: with the default stabilisation (Caughey, C = beta A^2) and each
# scene's own discretisation, max Re mu <= 1e-6 on every dynamic scene, structured and
# 0.2-jittered, at two resolutions. Measured: 0 (every mode decays) in all 12 cases, while the
# plain scheme grows at 0.08-1.2 per unit time; the damped step is 0.45-0.69 of the plain one
# at order 2 (bar, bar3d) and 0.24-0.26 on the order-4 annulus (N = 300).
DEFAULT_CASES = [
    (mf.scenes.impulse_bar, (150, 300)),
    (mf.scenes.annulus, (150, 270)),
    (mf.scenes.impulse_bar_3d, (300, 500)),
]


@pytest.mark.parametrize("scene,ns", DEFAULT_CASES, ids=["bar", "annulus", "bar3d"])
@pytest.mark.parametrize("jitter", [0.0, 0.2])
def test_default_stabilization_removes_growing_modes(scene, ns, jitter):
    for n in ns:
        sc = scene(n=n, jitter=jitter)
        opts = sc.options()
        assert opts["stabilization"] == "caughey"
        disc = sc.discretize()  # the scene's own discretisation (k, weights, Taylor order)
        plain = mf.stability.spectrum(disc, stabilization=None)
        damped = mf.stability.spectrum(disc, stabilization=opts["stabilization"])
        assert plain.growth_rate > 0.01  # the plain scheme grows (bar3d n = 300: 0.043)
        assert damped.growth_rate <= 1e-6, (n, jitter, damped.growth_rate)
        low = 0.2 if opts.get("order") == 4 else 0.3  # order 4: the damping is stiffer
        assert low * plain.critical_dt < damped.critical_dt < plain.critical_dt, (
            damped.critical_dt / plain.critical_dt
        )


@pytest.mark.parametrize("jitter", [0.0, 0.2])
def test_rod_default_k_has_no_growing_mode(jitter):
    # rod_frequencies' default k = 3; the 1D statics default k = 5 grows (asserted too)
    from mfpm_jax.scenes import _layouts

    p, tags, nrm = _layouts.rod_layout(100, None, jitter, 0)
    prob = mf.Problem(
        mf.Cloud(p, tags=tags, normals=nrm),
        mf.Material(E=1.0, nu=0.0, rho=1.0),
        {1: mf.Displacement(0.0), 2: mf.Traction(0.0)},
    )
    plain = lambda k: mf.stability.spectrum(
        mf.discretize(prob, k=k, weights="voronoi"), stabilization=None
    )
    assert plain(3).growth_rate <= 1e-6
    assert plain(5).growth_rate > 1.0
    # and rod_frequencies' default is that k = 3 operator
    np.testing.assert_array_equal(
        mf.scenes.rod_frequencies(100, jitter=jitter)[0],
        mf.scenes.rod_frequencies(100, jitter=jitter, k=3)[0],
    )


@pytest.mark.slow
def test_rayleigh_removes_growing_modes_at_k13():
    # the shipped alternative: Rayleigh (beta = 0.3 h/c) at k = 13 kernel, bar and annulus
    for scene, n in ((mf.scenes.impulse_bar, 150), (mf.scenes.annulus, 250)):
        disc = mf.discretize(scene(n=n, jitter=0.2).problem, k=13, weights="kernel")
        assert mf.stability.spectrum(disc, stabilization=None).growth_rate > 0.1
        assert mf.stability.spectrum(disc, stabilization="rayleigh").growth_rate <= 1e-6


def test_k9_jittered_has_positive_real_eigenvalues_that_damping_cannot_remove():
    disc = mf.discretize(mf.scenes.impulse_bar(n=150, jitter=0.2).problem, k=9, weights="voronoi")
    spec = mf.stability.spectrum(disc, stabilization=None)
    lam = spec.eigenvalues
    tol = 1e-8 * np.abs(lam).max()
    assert np.any((lam.real > tol) & (np.abs(lam.imag) <= tol))
    assert mf.stability.spectrum(disc, stabilization="rayleigh").growth_rate > 1.0


def test_simulate_warning_follows_the_stabilised_spectrum():
    import warnings

    disc = mf.discretize(mf.scenes.impulse_bar(n=100).problem, k=13, weights="kernel")
    spec = mf.stability.spectrum(disc, stabilization=None)
    t_end = 12.0 / spec.growth_rate
    with pytest.warns(RuntimeWarning, match="growing"):
        mf.simulate(disc, t_end, throw=False, save_every=10**6, stabilization=None)
    assert mf.stability.spectrum(disc, stabilization="caughey").growth_rate == 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        tr = mf.simulate(disc, t_end, throw=False, save_every=10**6)  # the default: caughey
    assert int(tr.result) == 0


def _free_bar(n, k, weights):
    p = mf.scenes.impulse_bar(n=n).problem
    bcs = {1: mf.Displacement(0.0), 2: mf.Traction(0.0), 3: mf.Traction(0.0)}
    return mf.discretize(mf.Problem(p.cloud, p.material, bcs), k=k, weights=weights)


def _observer():
    import pathlib
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).parents[1] / "benchmarks"))
    from stability import strain_energy_observer

    return strain_energy_observer


@pytest.mark.slow
def test_long_free_vibration_keeps_energy():
    # Free vibration from the fundamental longitudinal mode u = sin(pi x / 2L) (no load): the
    # exact energy is constant, and its initial value is the strain energy of u0 (v0 = 0). The
    # discrete energy is estimated as 2 <W> (twice the mean strain energy over 4 periods; the
    # virial theorem). 2e4 steps with the defaults (k = 9 kernel, Caughey damping, dt = 0.9 of
    # the damped critical step, t ~ 326). Measured energy after 2e4 steps: 0.9751 / 0.9943 /
    # 0.9986 at 156 / 288 / 561 particles (the damping of the fundamental, beta omega_1^4, is
    # O(h^3) per unit time, and 2e4 steps span a time O(h)); the plain k = 13 scheme blows up.
    disc = _free_bar(300, 9, "kernel")
    dt = 0.9 * mf.critical_dt(disc, stabilization="caughey")
    u0 = lambda x: jnp.stack([jnp.sin(jnp.pi * x[:, 0] / 2), 0 * x[:, 0]], axis=1)
    tr = mf.simulate(
        disc, 20000 * dt, dt=dt, u0=u0, save_every=1, observe=_observer()(disc), chunk=5000
    )
    assert tr.n_steps == 20000 and int(tr.result) == 0
    W = np.asarray(tr.observed)
    win = int(round(16 / tr.dt))
    first, last = 2 * np.mean(W[:win]) / W[0], 2 * np.mean(W[-win:]) / W[0]
    # the virial estimate over the first 4 periods: measured 1.00009 (save_every=1; sampling
    # every 4th step gave 0.9945 before, so the estimate needs every step)
    assert abs(first - 1) < 2e-3, first
    assert 0.99 < last <= 1.0 + 2e-3, last  # the 1 %


@pytest.mark.slow
def test_long_annulus_run_keeps_energy_history():
    # 2e4 steps of the forced annulus (t ~ 394 at the scene's Taylor order 4, 394 periods of
    # the exact s(x) sin(2 pi t)) with the scene defaults. Energy = strain energy (same
    # quadrature as above) + kinetic energy (central differences of the saved frames); the
    # exact history is the same discrete energy of the exact field. Measured: max deviation
    # over the last period 0.60 % of the peak energy (order 2, k = 13, t ~ 781: 0.65 %, first
    # period 1.3 %: the spatial error, not drift). Without damping the run blows up.
    from mfpm_jax.scenes import exact

    sc = mf.scenes.annulus(n=510)
    disc = sc.discretize()
    W_of = _observer()(disc)
    vol = jnp.asarray(disc.volumes)  # bounded Voronoi volumes (kernel weights use none)
    rho = float(disc.problem.material.rho)
    dt = 0.9 * mf.critical_dt(disc, stabilization="caughey")
    v0 = lambda x: exact.annulus_velocity(x, 0.0)
    tr = mf.simulate(
        disc,
        20000 * dt,
        dt=dt,
        save_every=1,
        v0=v0,
        observe=lambda t, u: (W_of(t, u), u),
        chunk=5000,
    )
    assert tr.n_steps == 20000 and int(tr.result) == 0
    W, U = (np.asarray(a) for a in tr.observed)
    V = (U[2:] - U[:-2]) / (2 * tr.dt)
    E = W[1:-1] + 0.5 * rho * np.einsum("n,tnc->t", np.asarray(vol), V**2)
    per = int(round(1.0 / tr.dt))
    times = np.asarray(tr.times)[1:-1][-per:]
    x = disc.points

    def exact_energy(t):
        u, v = exact.annulus_displacement(x, t), exact.annulus_velocity(x, t)
        return float(W_of(t, u)) + 0.5 * rho * float(jnp.sum(vol[:, None] * v**2))

    E_ex = np.array([exact_energy(float(t)) for t in times])
    dev = np.max(np.abs(E[-per:] - E_ex)) / E_ex.max()
    assert dev < 0.01, dev


@pytest.mark.slow
def test_float32_bar_stable_and_close_to_float64():
    sc = mf.scenes.impulse_bar(n=300)
    errs = {}
    for x64 in (True, False):
        jax.config.update("jax_enable_x64", x64)
        try:
            rep = sc.run(t_end=1.5)
            errs[x64] = rep["errors"]["stress_l2"]
            assert rep["stable"] and np.isfinite(errs[x64])
        finally:
            jax.config.update("jax_enable_x64", True)
    # float32 moves the error by 9e-7 of itself (measured; the README's accuracy table):
    # the discretisation error dominates round-off at this size
    assert abs(errs[False] - errs[True]) <= 1e-4 * errs[True], errs


# -- simulate's pre-run growth check (issue 17) -------------------------------------------------


@pytest.fixture
def count_estimates():
    with counting_estimates() as calls:
        yield calls


def voronoi_bar():
    # a known growing case: voronoi weights, k = 13, 0.2-jittered bar (plain growth 2.26)
    return mf.discretize(mf.scenes.impulse_bar(n=300, jitter=0.2).problem, k=13, weights="voronoi")


@pytest.mark.parametrize(
    "make,stabilization",
    [
        (voronoi_bar, None),
        # the square with voronoi weights keeps a growth of 0.66 under the default damping
        (lambda: mf.discretize(box_problem(17, 2, "DTDT"), k=13, weights="voronoi"), "caughey"),
    ],
    ids=["bar_voronoi_plain", "square_voronoi_caughey"],
)
def test_simulate_says_before_running_that_a_cloud_grows(make, stabilization, count_estimates):
    from mfpm_jax._spectral import GROWTH_STEPS

    disc = make()
    bcs = stop_at_start(disc)
    with pytest.raises(RuntimeError, match="Arnoldi.*growing at") as info:
        mf.simulate(disc, 40.0, bcs=bcs, stabilization=stabilization, check_stability="raise")
    assert count_estimates == [GROWTH_STEPS]  # one capped Arnoldi run
    assert "check_stability='off'" in str(info.value) and "kernel weights" in str(info.value)
    true = mf.stability.spectrum(disc, stabilization=stabilization).growth_rate
    got = float(str(info.value).split("growing at ")[1].split()[0])
    # measured: 2.14 of 2.26 (plain bar), 0.615 of 0.663 (damped square); a lower bound
    assert 0.8 * true <= got <= true * (1 + 1e-2), (got, true)
    # the default mode warns, before the run starts (the load is first sampled after it)
    with pytest.warns(RuntimeWarning, match="condensed operator has a mode growing"):
        with pytest.raises(Started):
            mf.simulate(disc, 40.0, bcs=bcs, stabilization=stabilization)


def test_growth_estimate_is_cached_and_replaced_by_the_spectrum(count_estimates):
    disc = voronoi_bar()
    bcs = stop_at_start(disc)
    for _ in range(2):
        with pytest.warns(RuntimeWarning, match="Arnoldi") as record:
            with pytest.raises(Started):
                mf.simulate(disc, 40.0, bcs=bcs, stabilization=None)
        first = record[0]
    assert len(count_estimates) == 1  # the second call reads the cached estimate
    # other E and rho at the same nu: the cached Ritz values, scaled by E / rho (the growth
    # rate of the plain scheme scales like sqrt(E / rho))
    mat = disc.problem.material
    stiff = mf.Material(E=4 * mat.E, nu=mat.nu, rho=mat.rho, plane=mat.plane)
    with pytest.raises(RuntimeError, match="Arnoldi") as info:
        mf.simulate(
            disc, 40.0, material=stiff, bcs=bcs, stabilization=None, check_stability="raise"
        )
    assert len(count_estimates) == 1
    rates = [float(str(e).split("growing at ")[1].split()[0]) for e in (first.message, info.value)]
    np.testing.assert_allclose(rates[1], 2 * rates[0], rtol=5e-3)  # printed to 3 digits
    mf.stability.spectrum(disc, stabilization=None)  # the full spectrum takes its place
    with pytest.raises(RuntimeError, match="condensed operator has a mode growing"):
        mf.simulate(disc, 40.0, bcs=bcs, stabilization=None, check_stability="raise")
    # a short run is not warned about (growth 2.3 x t_end 1 < 10), and "off" skips the check
    with pytest.raises(Started):
        mf.simulate(disc, 1.0, bcs=bcs, stabilization=None, check_stability="raise")
    with pytest.raises(Started):
        mf.simulate(disc, 40.0, bcs=bcs, stabilization=None, check_stability="off")
    assert len(count_estimates) == 1
    with pytest.raises(ValueError, match="`check_stability` = 'loud'"):
        mf.simulate(disc, 1.0, check_stability="loud")


def test_growth_check_does_not_run_under_a_trace(count_estimates):
    disc = mf.discretize(mf.scenes.impulse_bar(n=100).problem)
    bcs = stop_at_start(disc)
    mat = disc.problem.material

    def run(E, **kw):  # a traced material: no host eigen-work may be staged into the trace
        m = mf.Material(E=E, nu=mat.nu, rho=mat.rho, plane=mat.plane)
        return mf.simulate(disc, 40.0, material=m, bcs=bcs, stabilization=None, **kw).result

    for transform in (jax.jit, jax.grad):
        with pytest.raises(Started):  # the step is being traced: the check is behind it
            transform(run)(float(mat.E))
    assert count_estimates == []
    with pytest.raises(Started):  # concrete: it runs
        run(float(mat.E))
    assert len(count_estimates) == 1


def test_a_new_discretisation_of_the_same_cloud_reuses_the_critical_step(monkeypatch):
    # A notebook cell run again discretises the same cloud afresh: its ARPACK results are
    # found, not paid again. The same tables at other positions are another operator.
    from mfpm_jax import _spectral

    _spectral._SHARED.clear()
    calls = []
    arpack = _spectral._arpack
    monkeypatch.setattr(_spectral, "_arpack", lambda *a, **k: calls.append(1) or arpack(*a, **k))
    problem = mf.scenes.impulse_bar(n=300).problem
    disc = mf.discretize(problem, k=13, weights="kernel")
    first = mf.critical_dt(disc)
    assert len(calls) >= 1
    made = len(calls)
    assert mf.critical_dt(mf.discretize(problem, k=13, weights="kernel")) == first
    assert len(calls) == made
    stretched = disc.with_points(np.asarray(disc.points) * np.array([1.0, 1.1]))
    assert stretched.structure == disc.structure
    assert mf.critical_dt(stretched) != first and len(calls) > made
