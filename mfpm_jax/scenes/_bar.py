"""The impulse bar in 2D and 3D: a quasi-impulsive end load against the d'Alembert series."""

from __future__ import annotations

import collections

import jax.numpy as jnp
import numpy as np

from .._lru import kept
from .._operators import build_weights
from .._problem import Displacement, Material, Problem, Traction
from .._stabilize import DEFAULT_STABILIZATION
from . import _exact, _layouts
from ._base import Scene, cloud
from ._report import Scores
from .exact import BAR, bar_n_terms

__all__ = ["impulse_bar", "impulse_bar_3d", "BAR_K", "BAR_K_JITTERED", "BAR_DEFAULTS"]

# Defaults by measurement (benchmarks/README.md, "Stability"), with the default Caughey
# damping: 2D grid k = 9 (the complete 8-neighbour shell; k = 13 is 2x less accurate on the
# bar's sharp pulse), k = 13 once jittered (k = 9 then has growth 3-15 per unit time that no
# damping of alpha <= 1 removes, or positive real eigenvalues with voronoi weights); 3D
# k = 27 (k = 19 voronoi: positive real eigenvalues when jittered). Kernel weights
# throughout: they cut the undamped growth 2-5x.
BAR_K = {2: 9, 3: 27}
BAR_K_JITTERED = {2: 13, 3: 27}
BAR_DEFAULTS = {
    "weights": "kernel",
    "order": None,
    "t_end": 3.0,
    "dt": None,
    "save_every": None,
    "stabilization": DEFAULT_STABILIZATION,
}


def _bar_scene(name, n, layout, jitter, seed, dim):
    B = BAR
    p, tags, nrm = _layouts.bar_layout(n, dim, layout, jitter, seed, L=B["L"], H=B["H"])
    e0 = np.eye(dim)[0]

    def load(x, t):
        s = _exact.bar_load(t, B["sigma0"], B["b"], B["t0"])
        return jnp.broadcast_to(s * jnp.asarray(e0, x.dtype), x.shape)

    bcs = {1: Displacement(0.0), 2: Traction(0.0), 3: Traction(load)}
    mat = Material(E=B["E"], nu=B["nu"], rho=B["rho"], plane="strain")
    problem = Problem(cloud(p, tags, nrm), mat, bcs)
    c = float(np.sqrt(B["E"] / B["rho"]))

    def exact_u(x, t=0.0):
        x = jnp.asarray(x)
        # n_terms=None: as many series terms as t needs (t concrete)
        ux = _exact.bar_displacement_x(
            x[:, 0], t, B["E"], B["L"], c, B["sigma0"], B["b"], B["t0"], n_terms=None
        )
        return jnp.zeros_like(x).at[:, 0].set(ux)

    def exact_s(x, t=0.0):
        x = jnp.asarray(x)
        sxx = _exact.bar_stress_xx(
            x[:, 0], t, B["L"], c, B["sigma0"], B["b"], B["t0"], n_terms=None
        )
        return jnp.zeros((len(x), dim, dim), x.dtype).at[:, 0, 0].set(sxx)

    k = (BAR_K_JITTERED if jitter else BAR_K)[dim]
    return Scene(
        name,
        problem,
        exact_u,
        exact_s,
        {"k": {2: k}, **BAR_DEFAULTS},
        _bar_errors,
        dynamic=True,
        simulate_kwargs=_bar_simulate_kwargs,
    )


def impulse_bar(n=2000, layout=None, jitter=0.0, seed=0) -> Scene:
    """2D bar under a quasi-impulsive end load (paper 4.2), plane strain, nu = 0, c = 1.

    Tags: 1 x=0 (clamped), 2 y=0 and y=H (free), 3 x=L (sigma_xx = sigma(t)).

    ``n`` is the target particle count; the one layout is ``"grid"`` (the default, a regular
    grid); ``jitter`` moves each interior particle by up to that fraction of the spacing,
    drawn with ``seed`` (``_layouts.bar_layout``).
    """
    return _bar_scene("impulse_bar", n, layout, jitter, seed, 2)


def impulse_bar_3d(n=20000, layout=None, jitter=0.0, seed=0) -> Scene:
    """The impulse bar in 3D (L x H x H); with nu = 0 the exact solution is the 1D one.

    ``n``, ``layout`` (``"grid"``, the one layout), ``jitter`` and ``seed`` as in
    :func:`impulse_bar`.
    """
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
    D, _, _ = build_weights(
        x[rows],
        x[s.neighbours[rows]],
        w,
        names=names,
        variant=s.variant,
        kernel=s.weights == "kernel",
        order=s.order,
    )
    nbr = s.neighbours[rows]
    lam, mu = material.lame(disc.dim)

    def observe(t, u):
        g = u[nbr]  # [r, K, dim]
        div = sum(jnp.sum(D[a] * g[..., i], axis=1) for i, a in enumerate(names))
        return lam * div + 2 * mu * jnp.sum(D["x"] * g[..., 0], axis=1)

    return observe


_OBSERVERS: collections.OrderedDict = collections.OrderedDict()
_OBSERVERS_KEPT = 8


def _bar_simulate_kwargs(disc, keep_frames):
    """sigma_xx on the axis row as the observer (with the frame too when ``keep_frames``).

    One observer per structure, positions and material (least recently used dropped beyond
    ``_OBSERVERS_KEPT``): the compiled loop is keyed on the observer object, so a scene's
    repeated runs, each with a discretisation of its own, reuse it instead of compiling again.
    """
    m = disc.problem.material
    key = (disc.structure, disc.points_digest, float(m.E), float(m.nu), float(m.rho), m.plane)
    key += (keep_frames,)

    def make():
        sigma = _sigma_xx_observer(disc, m, _axis(disc))
        return (lambda t, u: (sigma(t, u), u)) if keep_frames else sigma

    return {"observe": kept(_OBSERVERS, key, make, _OBSERVERS_KEPT)}


def _bar_errors(disc, traj) -> Scores:
    x = np.asarray(disc.points)[_axis(disc), 0]
    t = np.asarray(traj.times)
    c = float(np.sqrt(BAR["E"] / BAR["rho"]))
    ex = np.asarray(
        _exact.bar_stress_xx(
            x[None, :],
            t[:, None],
            BAR["L"],
            c,
            BAR["sigma0"],
            BAR["b"],
            BAR["t0"],
            n_terms=bar_n_terms(t[-1], BAR["L"], c),
        )
    )
    num = np.asarray(traj.observed)
    s0 = abs(BAR["sigma0"])
    errors = {
        "stress_l2": float(np.sqrt(np.mean((num - ex) ** 2)) / s0),
        "stress_max": float(np.max(np.abs(num - ex)) / s0),
    }
    return Scores(errors, {}, {"x": x, "t": t, "num": num, "exact": ex})
