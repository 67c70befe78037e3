"""Interior-only boundary stencils (``discretize(boundary_stencils="interior")``): the tables,
exactness, the particle-local boundary block of the dynamics, stability and convergence."""

import numpy as np
import pytest
from helpers import fitted_order, polynomial, polynomial_derivatives, reference_trajectory

import mfpm_jax as mf
from mfpm_jax._condense import blocks
from mfpm_jax._stabilize import DEFAULT_STABILIZATION, resolve_stabilization

NAMES_2D = ("x", "y", "xx", "yy", "xy")


def on_boundary(disc):
    return np.any(np.asarray(disc.tags) > 0, axis=1)


@pytest.mark.parametrize("order", [2, 4])
def test_boundary_stencils_hold_only_interior_particles_and_stay_exact(order):
    prob = mf.scenes.impulse_bar(n=300, jitter=0.2).problem
    disc = mf.discretize(prob, order=order, boundary_stencils="interior")
    ref = mf.discretize(prob, order=order)
    assert disc.stencil_quality()["boundary_stencils"] == "interior"
    assert ref.stencil_quality()["boundary_stencils"] == "all"
    b = on_boundary(disc)
    nbr, mask = disc.neighbours, disc.mask
    assert np.array_equal(nbr[:, 0], np.arange(disc.n))
    others = nbr[:, 1:][mask[:, 1:] & b[:, None]]
    assert others.size and not b[others].any()
    # the default table of the same cloud does put boundary particles in boundary stencils
    assert b[ref.neighbours[:, 1:][ref.mask[:, 1:] & b[:, None]]].any()
    for i in np.flatnonzero(~b):  # interior stencils are the default ones
        assert set(nbr[i][mask[i]]) == set(ref.neighbours[i][ref.mask[i]])
    # every derivative is exact for polynomials of the order's degree at boundary particles
    f = polynomial(2, order)
    want = polynomial_derivatives(f, np.asarray(disc.points), 2)
    got = disc.ops.apply(want["value"])
    for name in NAMES_2D:
        err = np.max(np.abs(np.asarray(got[name])[b] - want[name][b]))
        assert err <= 1e-8 * np.max(np.abs(want[name])), (name, err)


def test_interior_boundary_stencils_make_the_boundary_block_particle_local():
    # the scene's traction boundaries couple boundary particles with the default stencils;
    # with interior-only ones the condensed step inverts per particle and still equals
    # leapfrog on the full collocated system
    sc = mf.scenes.impulse_bar(n=150)
    assert not blocks(sc.discretize().structure).block_local
    disc = sc.discretize(boundary_stencils="interior")
    assert blocks(disc.structure).block_local
    dt = 0.5 * mf.critical_dt(disc)
    traj = mf.simulate(disc, 40 * dt, dt=dt)
    beta = resolve_stabilization(disc, disc.problem.material, DEFAULT_STABILIZATION).beta
    ref = reference_trajectory(disc, traj.dt, traj.n_steps, beta)
    got = np.asarray(traj.displacement[1:])
    assert int(traj.result) == 0 and np.abs(ref).max() > 1e-4
    assert np.max(np.abs(got - ref)) <= 1e-10 * np.max(np.abs(ref))


@pytest.mark.parametrize(
    "make",
    [
        lambda: mf.scenes.impulse_bar(n=300, jitter=0.2),
        lambda: mf.scenes.annulus(n=270, jitter=0.2),
    ],
    ids=["bar_jitter0.2", "annulus_jitter0.2"],
)
def test_interior_boundary_stencils_on_the_scenes_have_no_growing_mode(make):
    disc = make().discretize(boundary_stencils="interior")
    damped = mf.stability.spectrum(disc)
    assert damped.dense and damped.growth_rate <= 1e-6, damped.growth_rate
    # the case needs the damping: the undamped operator grows
    assert mf.stability.spectrum(disc, stabilization=None).growth_rate > 1e-3


# (scene, sizes, error, rate band, band of the error over the default stencils' at the largest
# size, run options): the scenes' full runs at Taylor order 2 (t_end 3 for the bar, 1 for the
# annulus), where the study was made. Measured: rates 1.93 and 2.19 (the default stencils: 1.90
# and 2.25), error ratios 1.10 and 1.25 (benchmarks/README.md, "Interior-only boundary
# stencils").
RATE_CASES = [
    (mf.scenes.impulse_bar, (400, 1000, 2000), "stress_max", (1.6, 2.3), (1.02, 1.2), {}),
    (
        mf.scenes.annulus,
        (250, 500, 1000),
        "displacement_l2",
        (1.85, 2.55),
        (1.1, 1.4),
        {"order": 2},
    ),
]


def test_interior_boundary_stencils_cost_the_bar_a_fifth_in_error():
    # the impulse bar before its reflection, as test_dynamics' default-stencil rate test runs
    # it: interior-only stencils give 1.23x the default's stress_max at 369 particles
    # (benchmarks/README.md, "Interior-only boundary stencils"); the rates are the slow test below
    sc = mf.scenes.impulse_bar(n=400)
    got = sc.run(t_end=1.0, boundary_stencils="interior")
    ref = sc.run(t_end=1.0)
    assert got.stable and blocks(got.disc.structure).block_local
    ratio = got.errors["stress_max"] / ref.errors["stress_max"]
    assert 1.1 <= ratio <= 1.35, ratio


@pytest.mark.slow
@pytest.mark.parametrize(
    ("scene", "sizes", "error", "band", "ratio_band", "opts"), RATE_CASES, ids=["bar", "annulus"]
)
def test_interior_boundary_stencils_converge_like_the_default(
    scene, sizes, error, band, ratio_band, opts
):
    reps = [scene(n=n).run(boundary_stencils="interior", **opts) for n in sizes]
    assert all(r.stable for r in reps)
    errs = [r.errors[error] for r in reps]
    rate = fitted_order([r.n_particles for r in reps], errs, 2)
    assert band[0] <= rate <= band[1], (rate, errs)
    ref = scene(n=sizes[-1]).run(**opts).errors[error]
    assert ratio_band[0] <= errs[-1] / ref <= ratio_band[1], (errs[-1], ref)


def test_a_boundary_stencil_asking_for_more_than_the_interior_holds_gets_all_of_it():
    # stencil growth may ask a boundary row for more neighbours than there are interior
    # particles: it gets every interior particle once, and no padding counts as a neighbour
    from mfpm_jax._neighbours import _cut
    from mfpm_jax._stencils import stencil_table

    p = np.random.default_rng(0).uniform(size=(30, 2))
    b = np.arange(30) < 20
    query, _ = stencil_table(p, b, 6, 6, 1e-6, "test", interior_only=True)
    rows = np.array([0, 1, 25])  # two boundary rows, one interior row (a wider query)
    nbr, mask = _cut(*query(rows, np.full(3, 15)), np.full(3, 15), 1e-6, rows)
    for j, r in enumerate(rows[:2]):
        got = nbr[j][mask[j]]
        assert got[0] == r and sorted(got[1:]) == list(range(20, 30)), got
    assert mask[2].sum() >= 15 and b[nbr[2][mask[2]]].any()  # interior rows draw from all
