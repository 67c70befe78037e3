"""Dynamic benchmark scenes: impulse bar (2D, 3D), annulus, and the rod's vibration."""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from .._condense import blocks
from .._discretize import discretize
from .._dynamics import critical_dt, dense_condensed, simulate
from .._operators import build_weights
from .._problem import Displacement, Material, Problem, Symmetry, Traction
from .._stabilize import DEFAULT_STABILIZATION
from . import _exact, _layouts
from ._report import Report
from ._scene import Scene, _cloud, discretize_kwargs
from .exact import BAR, bar_n_terms

__all__ = ["impulse_bar", "impulse_bar_3d", "annulus", "rod_frequencies"]



# Defaults by measurement (benchmarks/README.md, "Stability"), with the default Caughey
# damping: 2D grid k = 9 (the complete 8-neighbour shell; k = 13 is 2x less accurate on the
# bar's sharp pulse), k = 13 once jittered (k = 9 then has growth 3-15 per unit time that no
# damping of alpha <= 1 removes, or positive real eigenvalues with voronoi weights); 3D
# k = 27 (k = 19 voronoi: positive real eigenvalues when jittered). Kernel weights
# throughout: they cut the undamped growth 2-5x.
BAR_K = {2: 9, 3: 27}
BAR_K_JITTERED = {2: 13, 3: 27}
BAR_DEFAULTS = {"weights": "kernel", "order": None, "t_end": 3.0, "dt": None,
                "save_every": None, "stabilization": DEFAULT_STABILIZATION}  # fmt: skip
# k = 13 with kernel weights and the default Caughey damping: second order at fixed CFL, and
# better than k = 9 / voronoi (benchmarks/README.md, Stability).
ANNULUS_DEFAULTS = {"k": 13, "weights": "kernel", "order": None, "t_end": 1.0, "dt": None,
                    "save_every": None, "stabilization": DEFAULT_STABILIZATION}  # fmt: skip


def _bar_scene(name, n, layout, jitter, seed, dim):
    B = BAR
    p, tags, nrm = _layouts.bar_layout(n, dim, layout, jitter, seed, L=B["L"], H=B["H"])
    e0 = np.eye(dim)[0]

    def load(x, t):
        s = _exact.bar_load(t, B["sigma0"], B["b"], B["t0"])
        return jnp.broadcast_to(s * jnp.asarray(e0, x.dtype), x.shape)

    bcs = {1: Displacement(0.0), 2: Traction(0.0), 3: Traction(load)}
    mat = Material(E=B["E"], nu=B["nu"], rho=B["rho"], plane="strain")
    problem = Problem(_cloud(p, tags, nrm), mat, bcs)
    c = float(np.sqrt(B["E"] / B["rho"]))

    def exact_u(x, t=0.0):
        x = jnp.asarray(x)
        # n_terms=None: as many series terms as t needs (t concrete)
        ux = _exact.bar_displacement_x(x[:, 0], t, B["E"], B["L"], c, B["sigma0"], B["b"],
                                       B["t0"], n_terms=None)  # fmt: skip
        return jnp.zeros_like(x).at[:, 0].set(ux)

    def exact_s(x, t=0.0):
        x = jnp.asarray(x)
        sxx = _exact.bar_stress_xx(x[:, 0], t, B["L"], c, B["sigma0"], B["b"], B["t0"],
                                   n_terms=None)  # fmt: skip
        return jnp.zeros((len(x), dim, dim), x.dtype).at[:, 0, 0].set(sxx)

    k = (BAR_K_JITTERED if jitter else BAR_K)[dim]
    return Scene(name, problem, exact_u, exact_s, {"k": k, **BAR_DEFAULTS},
                 _bar_report, dynamic=True)  # fmt: skip


def impulse_bar(n=2000, layout=None, jitter=0.0, seed=0) -> Scene:
    """2D bar under a quasi-impulsive end load (paper 4.2), plane strain, nu = 0, c = 1.

    Tags: 1 x=0 (clamped), 2 y=0 and y=H (free), 3 x=L (sigma_xx = sigma(t)).
    """
    return _bar_scene("impulse_bar", n, layout, jitter, seed, 2)


def impulse_bar_3d(n=20000, layout=None, jitter=0.0, seed=0) -> Scene:
    """The impulse bar in 3D (L x H x H); with nu = 0 the exact solution is the 1D one."""
    return _bar_scene("impulse_bar_3d", n, layout, jitter, seed, 3)


def _axis(disc):
    """Particles on the row nearest the bar's axis, sorted by x."""
    x = np.asarray(disc.points)
    mid = 0.5 * BAR["H"]
    dist = np.linalg.norm(x[:, 1:] - mid, axis=1)
    row = np.flatnonzero(dist <= dist.min() + 1e-9)
    return row[np.argsort(x[row, 0])]


def _sigma_xx_observer(disc, material, rows):
    """``observe(t, u) -> sigma_xx [n_rows]`` using first-derivative weights at ``rows`` only."""
    s = disc.structure
    names = ("x", "y", "z")[: disc.dim]
    x = disc.points
    w = jnp.asarray(s.proj_weights[rows], x.dtype)
    D, _, _ = build_weights(x[rows], x[s.neighbours[rows]], w, names=names, variant=s.variant,
                            kernel=s.weights == "kernel")  # fmt: skip
    nbr = s.neighbours[rows]
    lam, mu = material.lame(disc.dim)

    def observe(t, u):
        g = u[nbr]  # [r, K, dim]
        div = sum(jnp.sum(D[a] * g[..., i], axis=1) for i, a in enumerate(names))
        return lam * div + 2 * mu * jnp.sum(D["x"] * g[..., 0], axis=1)

    return observe


def _bar_report(scene, disc, opts):
    rows = _axis(disc)
    mat = scene.problem.material
    observe = _sigma_xx_observer(disc, mat, rows)
    if opts.get("keep_frames"):  # the frames too, for a field output of the last one
        sigma = observe
        observe = lambda t, u: (sigma(t, u), u)
    traj = simulate(disc, opts["t_end"], dt=opts.get("dt"), save_every=opts.get("save_every") or 1,
                    observe=observe, throw=False,
                    progress=opts.get("progress", False),
                    stabilization=opts.get("stabilization"))  # fmt: skip
    x = np.asarray(disc.points)[rows, 0]
    t = np.asarray(traj.times)
    c = float(np.sqrt(BAR["E"] / BAR["rho"]))
    ex = np.asarray(_exact.bar_stress_xx(x[None, :], t[:, None], BAR["L"], c, BAR["sigma0"],
                                         BAR["b"], BAR["t0"],
                                         n_terms=bar_n_terms(t[-1], BAR["L"], c)))  # fmt: skip
    if opts.get("keep_frames"):
        sigma_rows, frames = traj.observed
        traj = dataclasses.replace(traj, displacement=frames, observed=sigma_rows)
    num = np.asarray(traj.observed)
    s0 = abs(BAR["sigma0"])
    errors = {"stress_l2": float(np.sqrt(np.mean((num - ex) ** 2)) / s0),
              "stress_max": float(np.max(np.abs(num - ex)) / s0)}  # fmt: skip
    crit = critical_dt(disc, stabilization=opts.get("stabilization"))
    return traj, errors, {"critical_dt": crit}, {"x": x, "t": t, "num": num,
                                                               "exact": ex}  # fmt: skip


def annulus(n=4000, layout=None, jitter=0.0, seed=0) -> Scene:
    """Quarter annulus 1 <= r <= 2 under a sinusoidal body load, plane strain (METHOD.md).

    Tags: 1 r=1 (exact displacement), 2 r=2 (exact traction), 3 x=0 and 4 y=0 (symmetry).
    Starts from s = 0 with the exact velocity. ``displacement_l2`` is
    ``||u - u_exact||(t_end) / max_t ||u_exact(t)||`` (the exact field vanishes at t = 1).
    """
    E, nu, rho = 1.0, 0.25, 1.0
    p, tags, nrm = _layouts.annulus_layout(n, layout, jitter, seed)
    unit = lambda x: x / jnp.linalg.norm(x, axis=1, keepdims=True)
    trac = lambda x, t: jnp.einsum("nab,nb->na", _exact.annulus_stress(x, t, E, nu, "strain"),
                                   unit(x))  # fmt: skip
    bcs = {1: Displacement(lambda x, t: _exact.annulus_displacement(x, t)), 2: Traction(trac),
           3: Symmetry(), 4: Symmetry()}  # fmt: skip
    body = lambda x, t: _exact.annulus_body_force(x, t, E, nu, rho, "strain")
    problem = Problem(_cloud(p, tags, nrm), Material(E=E, nu=nu, rho=rho), bcs, body)
    return Scene(
        "annulus", problem,
        lambda x, t=0.0: _exact.annulus_displacement(jnp.asarray(x), t),
        lambda x, t=0.0: _exact.annulus_stress(jnp.asarray(x), t, E, nu, "strain"),
        dict(ANNULUS_DEFAULTS),
        _annulus_report, dynamic=True,
    )  # fmt: skip


def _annulus_report(scene, disc, opts):
    v0 = lambda x: _exact.annulus_velocity(x, 0.0)
    traj = simulate(disc, opts["t_end"], dt=opts.get("dt"), save_every=opts.get("save_every") or 1,
                    v0=v0, throw=False, progress=opts.get("progress", False),
                    stabilization=opts.get("stabilization"))  # fmt: skip
    x = np.asarray(disc.points)
    t = np.asarray(traj.times)
    u = np.asarray(traj.displacement)
    # The exact field is s(x) sin(2 pi t): it vanishes at t = 0 and t = 1, so errors are
    # relative to the largest exact norm over the saved times, not to the norm at that time.
    ex = [np.asarray(scene.exact_displacement(x, t[i])) for i in range(len(t))]
    ref = max(np.linalg.norm(e) for e in ex)
    errs = [float(np.linalg.norm(u[i] - ex[i]) / ref) for i in range(1, len(t))]
    errors = {"displacement_l2": errs[-1], "displacement_l2_max": max(errs)}
    quantities = {"critical_dt": critical_dt(disc, stabilization=opts.get("stabilization"))}
    return traj, errors, quantities, {"t": t[1:], "err": np.array(errs)}


def rod_frequencies(n=200, layout=None, jitter=0.0, seed=0, k=None, n_modes=5):
    """Angular frequencies of the fixed-free rod (E = rho = 1) from the condensed operator.

    ``k=None`` takes 3 (the two nearest neighbours): its spectrum has no growing mode, on
    uniform and 0.2-jittered rods, and the first 5 frequencies converge at order 1.9-2.0 with
    errors 4x below k = 5. The 1D statics default k = 5 has complex eigenvalues at the top of
    the spectrum (growth 4.8 per unit time at n = 50, 19 at n = 200) that no damping of
    ``alpha <= 1`` removes (benchmarks/README.md, "Stability").
    """
    k = 3 if k is None else k
    p, tags, nrm = _layouts.rod_layout(n, layout, jitter, seed)
    prob = Problem(_cloud(p, tags, nrm), Material(E=1.0, nu=0.0, rho=1.0),
                   {1: Displacement(0.0), 2: Traction(0.0)})  # fmt: skip
    A = dense_condensed(discretize(prob, k=k))
    lam = np.linalg.eigvals(A)
    omega = np.sort(np.sqrt(np.abs(lam)))[:n_modes]
    exact = np.asarray(_exact.rod_frequencies(n_modes))
    return omega, float(np.max(np.abs(omega - exact) / exact))


def run_dynamic_scene(scene: Scene, opts: dict) -> Report:
    t0 = time.perf_counter()
    disc = discretize(scene.problem, **discretize_kwargs(opts))
    t1 = time.perf_counter()
    traj, errors, quantities, series = scene.report(scene, disc, opts)
    jax.block_until_ready(traj.result)
    t2 = time.perf_counter()
    tim = dict(disc.timings)
    tim.update({"solve": t2 - t1, "compile": 0.0, "total": t2 - t0})
    growth = None
    if len(blocks(disc.structure).I) <= opts.get("spectrum_max", 0):  # opt-in: dense eigvals
        from ..stability import spectrum

        growth = spectrum(disc, stabilization=opts.get("stabilization")).growth_rate
    crit = quantities.get("critical_dt")
    stable = int(traj.result) == 0 and (crit is None or traj.dt <= crit * (1 + 1e-9))
    return Report(scene.name, disc.dim, disc.n, disc.k, opts.get("weights", "kernel"), errors,
                  quantities, tim, traj.dt, traj.n_steps, bool(stable), growth,
                  disc.stencil_quality(), disc, traj, series)  # fmt: skip
