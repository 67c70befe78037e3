"""Interior-only boundary stencils (``discretize(boundary_stencils="interior")``): the tables,
exactness, the particle-local boundary block of the dynamics, stability and convergence."""

import numpy as np
import pytest
from helpers import polynomial, polynomial_derivatives
from test_dynamics import reference_trajectory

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
