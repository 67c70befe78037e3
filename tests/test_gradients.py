"""Gradients: finite-difference checks (statics and dynamics), forward mode and Hessian-vector
products, vmap against loops, checkpointing, and a small optax identification."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers import backend_compiles

import mfpm_jax as mf
from mfpm_jax.scenes import exact
from mfpm_jax.scenes.exact import BAR

RTOL = 1e-5  # API.md: gradients agree with central differences to 1e-5 relative


def central(f, x, eps):
    return (f(x + eps) - f(x - eps)) / (2 * eps)


@pytest.fixture(scope="module")
def kirsch_disc():
    return mf.discretize(mf.scenes.kirsch(n=400).problem, k=21, weights="kernel")


@pytest.fixture(scope="module")
def bar_disc():
    return mf.discretize(mf.scenes.impulse_bar(n=150).problem, k=9)


def static_loss(disc, E, nu, amp=1.0, body=0.0):
    base = disc.problem
    bcs = dict(base.bcs)
    for tag in (4, 5):  # the exact-traction edges, scaled by a load amplitude
        f = base.bcs[tag].value
        bcs[tag] = mf.Traction(lambda x, t, f=f: amp * f(x, t))
    force = lambda x, t: jnp.broadcast_to(jnp.asarray([0.0, 1.0], x.dtype) * body, x.shape)
    mat = dataclasses.replace(base.material, E=E, nu=nu)
    u = mf.solve_static(disc, material=mat, bcs=bcs, body_force=force).displacement
    return 1e6 * jnp.sum(u**2)


def test_static_gradients_match_central_differences(kirsch_disc):
    E, nu = 1e5, 0.33
    f = jax.jit(lambda E, nu, amp, body: static_loss(kirsch_disc, E, nu, amp, body))
    args = (E, nu, 1.0, 50.0)
    grads = jax.grad(f, argnums=(0, 1, 2, 3))(*args)
    steps = (1e-4 * E, 1e-5, 1e-5, 1e-3)
    for i, (g, eps) in enumerate(zip(grads, steps)):
        fd = central(lambda v: f(*(args[:i] + (v,) + args[i + 1 :])), args[i], eps)
        assert float(g) == pytest.approx(float(fd), rel=RTOL), f"argument {i}"


def test_forward_mode_and_hessian_vector_product(kirsch_disc):
    f = lambda p: static_loss(kirsch_disc, 1e5 * p[0], 0.33 * p[1])
    p = jnp.array([1.0, 1.0])
    g = jax.grad(f)(p)
    _, jv = jax.jvp(f, (p,), (jnp.array([0.3, -0.7]),))
    assert float(jv) == pytest.approx(float(g @ jnp.array([0.3, -0.7])), rel=1e-10)
    v = jnp.array([1.0, -2.0])
    hvp = jax.jvp(jax.grad(f), (p,), (v,))[1]  # forward over reverse
    eps = 1e-5
    fd = (jax.grad(f)(p + eps * v) - jax.grad(f)(p - eps * v)) / (2 * eps)
    np.testing.assert_allclose(hvp, fd, rtol=RTOL)
    H = jax.jacfwd(jax.grad(f))(p)  # the full 2x2 Hessian, symmetric
    np.testing.assert_allclose(H @ v, hvp, rtol=1e-8)
    assert float(H[0, 1]) == pytest.approx(float(H[1, 0]), rel=1e-8)


def test_position_gradient_of_the_hole_stress(kirsch_disc):
    # the loss the layout example minimises, against central differences of with_points
    x0 = jnp.asarray(kirsch_disc.points)
    hole = np.flatnonzero((np.asarray(kirsch_disc.problem.cloud.tags) == 1).any(axis=1))
    free = np.flatnonzero(~kirsch_disc.problem.cloud.is_boundary)[:3]

    def loss(d):
        s = mf.solve_static(kirsch_disc.with_points(x0.at[free].add(d))).stress
        return jnp.mean(s[hole, 0, 0] ** 2) / 1e4

    g = jax.grad(loss)(jnp.zeros((3, 2)))
    for i, c in [(0, 0), (1, 1), (2, 0)]:
        e = jnp.zeros((3, 2)).at[i, c].set(1.0)
        fd = central(lambda s: loss(s * e), 0.0, 1e-6)
        assert float(g[i, c]) == pytest.approx(float(fd), rel=1e-4, abs=1e-9 * abs(float(fd)))


def bar_loss(disc, E=BAR["E"], rho=BAR["rho"], amp=1.0, v_scale=0.0, checkpoint=True):
    def load(x, t):
        e0 = jnp.asarray([1.0, 0.0], x.dtype)
        return jnp.broadcast_to(
            e0 * amp * exact.bar_load(t, BAR["sigma0"], BAR["b"], BAR["t0"]), x.shape
        )

    bcs = {1: mf.Displacement(0.0), 2: mf.Traction(0.0), 3: mf.Traction(load)}
    mat = mf.Material(E=E, nu=0.0, rho=rho, plane="strain")
    v0 = lambda x: jnp.stack([v_scale * jnp.sin(jnp.pi * x[:, 0]), 0 * x[:, 1]], -1)
    tr = mf.simulate(
        disc, 0.6, dt=0.01, save_every=5, material=mat, bcs=bcs, v0=v0, checkpoint=checkpoint
    )
    return 1e6 * jnp.sum(tr.displacement[-5:] ** 2)


def test_dynamic_gradients_match_central_differences(bar_disc):
    args = (BAR["E"], BAR["rho"], 1.0, 0.01)
    f = jax.jit(lambda *a: bar_loss(bar_disc, *a))
    grads = jax.grad(f, argnums=(0, 1, 2, 3))(*args)
    for i, (g, eps) in enumerate(zip(grads, (1e-3, 1e-3, 1e-5, 1e-5))):
        fd = central(lambda v: f(*(args[:i] + (v,) + args[i + 1 :])), args[i], eps)
        assert float(g) == pytest.approx(float(fd), rel=RTOL), f"argument {i}"


def test_a_problem_built_inside_jit_with_a_traced_material_solves_and_differentiates():
    # discretize is host-only and runs on the concrete cloud, eagerly, inside the caller's
    # trace; the traced material then flows as an override would
    p = mf.scenes.kirsch(n=300).problem
    disc = mf.discretize(p)

    def inside(E):
        prob = mf.Problem(p.cloud, dataclasses.replace(p.material, E=E), p.bcs)
        return 1e6 * jnp.sum(mf.solve_static(prob).displacement ** 2)

    def override(E):
        mat = dataclasses.replace(p.material, E=E)
        return 1e6 * jnp.sum(mf.solve_static(disc, material=mat).displacement ** 2)

    E = p.material.E
    assert float(jax.jit(inside)(E)) == pytest.approx(float(override(E)), rel=1e-12)
    assert float(jax.grad(inside)(E)) == pytest.approx(float(jax.grad(override)(E)), rel=1e-10)
    # the host-only spectral functions say so for a traced material
    for f in (mf.critical_dt, mf.stability.spectrum):
        prob = lambda E: mf.Problem(p.cloud, dataclasses.replace(p.material, E=E), p.bcs)
        with pytest.raises(ValueError, match="host-only"):
            jax.jit(lambda E, f=f: f(prob(E)) and 0.0)(E)


def test_simulate_differentiates_through_with_points_under_grad_and_jit(bar_disc):
    # API.md: gradients flow to particle positions through with_points, and simulate supports
    # jit and grad; its step is planned on the cloud's own (concrete) positions.
    x0 = jnp.asarray(bar_disc.points)

    def loss(x):
        tr = bar_disc.with_points(x)
        return 1e6 * jnp.sum(mf.simulate(tr, 0.3, dt=0.01, save_every=5).displacement[-1] ** 2)

    assert float(jax.jit(loss)(x0)) == pytest.approx(float(loss(x0)), rel=1e-12)
    g = np.asarray(jax.jit(jax.grad(loss))(x0))
    i, c = np.unravel_index(np.argmax(np.abs(g)), g.shape)
    assert abs(g[i, c]) > 0
    e = jnp.zeros_like(x0).at[i, c].set(1e-6)
    fd = (loss(x0 + e) - loss(x0 - e)) / 2e-6  # differences of with_points (API.md)
    assert float(g[i, c]) == pytest.approx(float(fd), rel=RTOL)


def test_repeated_eager_gradient_reuses_the_compiled_kernels(bar_disc):
    # An inverse loop that calls jax.grad without jit: with the same loads, the second call
    # compiles nothing (the step kernels are jitted under an eager grad, and cached).
    def loss(E):
        mat = mf.Material(E=E, nu=0.0, rho=BAR["rho"], plane="strain")
        tr = mf.simulate(bar_disc, 0.3, dt=0.01, save_every=5, material=mat)
        return 1e6 * jnp.sum(tr.displacement[-1] ** 2)

    g0 = jax.grad(loss)(BAR["E"])
    g1, compiles = backend_compiles(lambda: jax.grad(loss)(1.01 * BAR["E"]))
    assert compiles == 0, compiles
    # a new value, not a stale one (test_dynamics checks eager gradients against differences)
    assert np.isfinite(float(g1)) and float(g0) != float(g1)


def test_checkpointed_gradient_equals_plain_and_uses_less_memory(bar_disc):
    grads, temp = [], []
    for ck in (True, False):
        f = jax.jit(jax.grad(lambda E: bar_loss(bar_disc, E, checkpoint=ck)))
        compiled = f.lower(BAR["E"]).compile()
        grads.append(float(compiled(BAR["E"])))
        temp.append(compiled.memory_analysis().temp_size_in_bytes)
    assert grads[0] == pytest.approx(grads[1], rel=1e-12)
    assert temp[0] < 0.5 * temp[1]


def test_vmap_over_E_matches_a_loop_for_simulate(bar_disc):
    Es = jnp.array([80.0, 100.0, 125.0])
    batched = jax.vmap(lambda E: bar_loss(bar_disc, E))(Es)
    looped = jnp.stack([bar_loss(bar_disc, E) for E in Es])
    np.testing.assert_allclose(batched, looped, rtol=1e-10)


def test_identify_E_and_nu_of_the_kirsch_plate_from_a_50_percent_off_start(kirsch_disc):
    scene = mf.scenes.kirsch(n=800)
    disc = mf.discretize(scene.problem, k=21, weights="kernel")
    idx = mf.inverse.sensors(disc, 20)
    data = mf.inverse.noisy(scene.exact_displacement(disc.points[idx]), 0.01, seed=0)

    def loss(theta):
        mat = mf.Material(E=0.5e5 * jnp.exp(theta[0]), nu=0.165 * jnp.exp(theta[1]), plane="stress")
        return mf.inverse.misfit(mf.solve_static(disc, material=mat).displacement[idx], data)

    res = mf.inverse.fit(loss, jnp.zeros(2), optax.lbfgs(), n_steps=10)
    E, nu = 0.5e5 * np.exp(float(res.params[0])), 0.165 * np.exp(float(res.params[1]))
    assert res.losses[-1] < 1e-3 * res.losses[0]
    assert abs(E / 1e5 - 1) < 0.02 and abs(nu / 0.33 - 1) < 0.02


def test_inverse_helpers_validate_input(kirsch_disc):
    with pytest.raises(ValueError, match="`n`"):
        mf.inverse.sensors(kirsch_disc, 0)
    with pytest.raises(ValueError, match="`level`"):
        mf.inverse.noisy(np.ones(3), -1.0)
    with pytest.raises(ValueError, match="`n_steps`"):
        mf.inverse.fit(lambda p: p**2, 1.0, optax.sgd(0.1), n_steps=0)
    with pytest.raises(ValueError, match="`n_steps` = 2.5; use an int"):
        mf.inverse.fit(lambda p: p**2, 1.0, optax.sgd(0.1), n_steps=2.5)
    with pytest.raises(ValueError, match="`optimizer` is str; pass an optax"):
        mf.inverse.fit(lambda p: p**2, 1.0, "adam")
    with pytest.raises(ValueError, match="`n` = 2.5; use an int"):
        mf.inverse.sensors(kirsch_disc, 2.5)
    with pytest.raises(ValueError, match="`mesh` is list; pass"):
        mf.simulate(mf.scenes.rod_1d(n=20).problem, 0.1, mesh=jax.devices())
    with pytest.raises(FloatingPointError, match="iteration"):
        mf.inverse.fit(lambda p: jnp.log(p), -1.0, optax.sgd(0.1), n_steps=3)
    idx = mf.inverse.sensors(kirsch_disc, 10)
    assert len(set(idx.tolist())) == 10 and set(idx) <= set(kirsch_disc.plan.interior.tolist())


def test_checkpointed_gradient_memory_grows_like_the_square_root_of_the_steps(bar_disc):
    # save_every = 1 and a scalar record: per-step checkpointing alone would keep one carry a
    # step (linear); the two-level scan keeps ~2 sqrt(n) carries
    s = int(mf.inverse.nearest(bar_disc, [[0.5, 0.1]])[0])
    temp = []
    for n_steps in (100, 1600):

        def loss(E, n_steps=n_steps):
            mat = mf.Material(E=E, nu=0.0, rho=BAR["rho"], plane="strain")
            tr = mf.simulate(
                bar_disc, 0.001 * n_steps, dt=0.001, material=mat, observe=lambda t, u: u[s, 0]
            )
            return jnp.sum(tr.observed**2)

        compiled = jax.jit(jax.grad(loss)).lower(BAR["E"]).compile()
        temp.append(compiled.memory_analysis().temp_size_in_bytes)
    assert temp[1] < 6 * temp[0], temp  # sqrt(16) = 4; linear growth would be 16
