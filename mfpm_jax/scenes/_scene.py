"""Benchmark scenes with exact solutions (METHOD.md section 3) and their reports."""

from __future__ import annotations

import dataclasses
import inspect
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .._cloud import Cloud
from .._discretize import discretize
from .._problem import Displacement, Material, Problem, Symmetry, Traction
from .._solve import solve_static
from . import _exact, _layouts
from ._report import Report, rel_l2
from .exact import KIRSCH

__all__ = ["Scene", "kirsch", "lame_sphere", "rod_1d", "rel_l2", "KIRSCH"]


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A benchmark problem with its exact solution.

    Attributes:
        name: the scene's name (``"kirsch"``, ...).
        problem: the :class:`mfpm_jax.Problem`.
        exact_displacement: ``f(x, t=0.0) -> [n, dim]``.
        exact_stress: ``f(x, t=0.0) -> [n, dim, dim]``.
        defaults: default options of :meth:`run` (k, weights, t_end, ...).
    """

    name: str
    problem: Problem
    exact_displacement: Callable
    exact_stress: Callable
    defaults: dict
    report: Callable  # (scene, disc, result, options) -> (errors, quantities)
    dynamic: bool = False

    def options(self, **overrides) -> dict:
        """The scene's defaults with ``overrides`` applied (None values keep the default)."""
        return {**self.defaults, **{k: v for k, v in overrides.items() if v is not None}}

    def discretize(self, **overrides):
        """The Discretization that :meth:`run` uses with the same options (k, weights, order...)."""
        return discretize(self.problem, **discretize_kwargs(self.options(**overrides)))

    def run(self, **options) -> Report:
        """Solve (or simulate) with the scene's defaults and return a :class:`Report` (API.md).

        Options: ``k``, ``weights``, ``variant``, ``solver`` and ``order`` (passed to
        ``discretize``, ``order`` only when given); ``timing=False`` skips the second, warm
        solve of a static scene (``timings["solve"]`` is then the first solve, compile
        included, and ``timings["compile"]`` is None); dynamic scenes also take ``t_end``,
        ``dt``, ``save_every``, ``stabilization``, ``progress`` and ``keep_frames`` (store
        every frame's displacement, so that the last frame can be written out).
        """
        opts = self.options(**options)

        if self.dynamic:
            from ._dynamic import run_dynamic_scene

            return run_dynamic_scene(self, opts)
        return run_static_scene(self, opts)


def discretize_kwargs(opts: dict) -> dict:
    """``discretize`` arguments from a scene's options; ``order`` only when it is given."""
    kw = {"k": opts.get("k"), "weights": opts.get("weights", "voronoi"),
          "variant": opts.get("variant", "mfpm"), "solver": opts.get("solver", "auto")}  # fmt: skip
    if opts.get("order") is not None:
        if "order" not in inspect.signature(discretize).parameters:
            raise ValueError(
                f"`order` = {opts['order']!r}: this version of mf.discretize has no `order` "
                f"argument (the Taylor fit is second order); leave order unset."
            )
        kw["order"] = opts["order"]
    return kw


def run_static_scene(scene: Scene, opts: dict) -> Report:
    t0 = time.perf_counter()
    disc = discretize(scene.problem, **discretize_kwargs(opts))
    t1 = time.perf_counter()
    sol = solve_static(disc)
    jax.block_until_ready(sol.displacement)
    t2 = time.perf_counter()
    tim = dict(disc.timings)
    if opts.get("timing", True):
        # A second solve with fresh values times the warm path (no compile, no cached LU).
        warm = solve_static(disc, material=dataclasses.replace(
            scene.problem.material, E=scene.problem.material.E * (1 + 1e-12)))  # fmt: skip
        jax.block_until_ready(warm.displacement)
        solve_t = time.perf_counter() - t2
        tim.update({"solve": solve_t, "compile": max(t2 - t1 - solve_t, 0.0)})
    else:
        tim.update({"solve": t2 - t1, "compile": None})
    tim["total"] = t2 - t0
    errors, quantities = scene.report(scene, disc, sol, opts)
    return Report(scene.name, disc.dim, disc.n, disc.k, opts["weights"], errors, quantities,
                  tim, None, 0, True, None, disc.stencil_quality(), disc, sol)


def _cloud(points, tags, normals):
    return Cloud(points, tags=tags, normals=normals)


# -- kirsch --------------------------------------------------------------------------------------

# Defaults by measurement (issue 3 note): k = 21 with kernel weights on the radially refined
# O-grid beat k = 13 / voronoi by 2.5-9x in SIF and 5-6x in displacement. order None is the
# library's default.
KIRSCH_DEFAULTS = {"k": 21, "weights": "kernel", "order": None}


def kirsch(n=4000, layout=None, jitter=0.0, seed=0, *, plane="stress", grading=1.0) -> Scene:
    """Quarter plate with a hole under remote tension (paper 4.1), plane stress by default.

    Tags: 1 hole (traction-free), 2 x=0 and 3 y=0 (symmetry), 4 x=1 and 5 y=1 (exact
    traction). The default layout is the graded O-grid (``_layouts.kirsch_layout``).
    """
    E, nu, s0, a = KIRSCH["E"], KIRSCH["nu"], KIRSCH["sigma0"], KIRSCH["a"]
    p, tags, nrm = _layouts.kirsch_layout(n, layout, jitter, seed, a=a, grading=grading)
    face = lambda n_: (lambda x, t: _exact.kirsch_stress(x, s0, a) @ jnp.asarray(n_, x.dtype))
    bcs = {1: Traction(0.0), 2: Symmetry(), 3: Symmetry(),
           4: Traction(face([1.0, 0.0])), 5: Traction(face([0.0, 1.0]))}  # fmt: skip
    problem = Problem(_cloud(p, tags, nrm), Material(E=E, nu=nu, rho=1.0, plane=plane), bcs)
    return Scene(
        "kirsch", problem,
        lambda x, t=0.0: _exact.kirsch_displacement(jnp.asarray(x), E, nu, s0, a, plane),
        lambda x, t=0.0: _exact.kirsch_stress(jnp.asarray(x), s0, a),
        dict(KIRSCH_DEFAULTS), _kirsch_report,
    )  # fmt: skip


def _kirsch_report(scene, disc, sol, opts):
    x = np.asarray(disc.points)
    sxx = np.asarray(sol.stress[:, 0, 0])
    sif = float(sxx.max() / KIRSCH["sigma0"])
    # hoop stress on the hole, t^T sigma t with t = (-sin, cos), against the exact one
    hole = np.flatnonzero((np.asarray(scene.problem.cloud.tags).reshape(len(x), -1) == 1).any(1))
    th = np.arctan2(x[hole, 1], x[hole, 0])
    tv = np.stack([-np.sin(th), np.cos(th)], axis=1)
    hoop = np.einsum("ni,nij,nj->n", tv, np.asarray(sol.stress)[hole], tv)
    hoop_exact = np.einsum("ni,nij,nj->n", tv, np.asarray(scene.exact_stress(x[hole])), tv)
    errors = {
        "sif_error": abs(3.0 - sif) / 3.0,
        "hole_stress_max": float(np.max(np.abs(hoop - hoop_exact)) / KIRSCH["sigma0"]),
        "displacement_l2": rel_l2(sol.displacement, scene.exact_displacement(x)),
        "stress_l2": rel_l2(sol.stress, scene.exact_stress(x)),
    }
    return errors, {"sif": sif}


# -- lame_sphere ---------------------------------------------------------------------------------

LAME_DEFAULTS = {"k": 60, "weights": "kernel", "order": None}  # see lame_sphere's docstring


def lame_sphere(n=4000, layout=None, jitter=0.0, seed=0, *, radial_refinement=1.0) -> Scene:
    """Octant of a thick sphere under internal pressure p = 1 (E = 1, nu = 0.3).

    Tags: 1 inner r=1 (pressure), 2 outer r=2 (free), 3/4/5 the planes x/y/z = 0 (symmetry).
    The default layout is ``"cubesphere"`` (an equiangular cube-sphere pattern on geometric
    shells, ``_layouts.lame_sphere_layout``), run with k = 60 and kernel weights.

    Defaults by measurement (issue 3): the error is dominated by the traction rows on the
    inner sphere, whose one-sided first derivatives carry an O(h^2) residual with a large
    constant (u_r ~ 1/r^2 has a third derivative ~ 18 there), amplified by the solve. On the
    ring patterns (``"graded"``, ``"shells"``) with k = 27 and Voronoi weights the error stalled
    near 0.1-0.2 (fitted order ~1.2 over 570-6.6k particles); the cube-sphere with k = 27-33
    was unstable (errors > 1) and with k = 45 converged slowly; with k = 60 and kernel weights
    it converges, fast up to ~5k particles (order > 2) and then erratically: displacement_l2
    2.0e-2, 2.6e-2, 1.2e-2, 1.9e-2, 8.5e-3 at 5.6k, 10k, 20k, 30k, 51k particles (fitted order
    1.65 over 1.7k-51k; benchmarks/README.md). The interior and inner-traction rows each
    contribute an error falling at about second order, of opposite sign, and their sum
    depends on how the shells' radial spacing compares with the angular one, which rounding
    changes from one n to the next. ``radial_refinement`` is passed to the layout (radial
    spacing = angular spacing / factor); 1.5 measured worse than 1.

    Cost: k = 60 in 3D gives ~170 nonzeros per row. SuperLU's fill grows too fast for that (60
    s at 10k particles), so beyond 6k unknowns the automatic solver is block-Jacobi GMRES
    (9.5 s there); a warm solve takes 12 s at 10k particles and 80 s at 51k on 2 cores.
    """
    E, nu, pr = 1.0, 0.3, 1.0
    layout = "cubesphere" if layout is None else layout
    p, tags, nrm = _layouts.lame_sphere_layout(n, layout, jitter, seed,
                                               radial_refinement=radial_refinement)
    inner = lambda x, t: pr * x / jnp.linalg.norm(x, axis=1, keepdims=True)  # -p n, n = -x/r
    bcs = {1: Traction(inner), 2: Traction(0.0), 3: Symmetry(), 4: Symmetry(), 5: Symmetry()}
    problem = Problem(_cloud(p, tags, nrm), Material(E=E, nu=nu, rho=1.0), bcs)
    return Scene(
        "lame_sphere", problem,
        lambda x, t=0.0: _exact.lame_displacement(jnp.asarray(x), E, nu, pr),
        lambda x, t=0.0: _exact.lame_stress(jnp.asarray(x), pr),
        dict(LAME_DEFAULTS), _l2_report,
    )  # fmt: skip


def _l2_report(scene, disc, sol, opts):
    x = np.asarray(disc.points)
    return {
        "displacement_l2": rel_l2(sol.displacement, scene.exact_displacement(x)),
        "stress_l2": rel_l2(sol.stress, scene.exact_stress(x)),
    }, {}


# -- rod_1d --------------------------------------------------------------------------------------

ROD_DEFAULTS = {"k": None, "weights": "voronoi", "order": None}  # k None: the library's 1D k


def rod_1d(n=200, layout=None, jitter=0.0, seed=0) -> Scene:
    """1D rod: statics ``u'' = f`` on [0, 1] with u(0) and u'(1) given (E = rho = 1).

    In elasticity form ``E u'' + b = 0`` with ``b = -f``; the traction at x = 1 is ``u'(1)``.
    The report also gives the first 5 angular frequencies of the fixed-free rod on the same
    layout (``frequency_error``, max relative error against ``(2n - 1) pi / 2``).
    """
    p, tags, nrm = _layouts.rod_layout(n, layout, jitter, seed)
    u0 = lambda x, t: _exact.rod_displacement(x)
    tr = lambda x, t: _exact.rod_strain(x)
    body = lambda x, t: -_exact.rod_rhs(x)
    bcs = {1: Displacement(u0), 2: Traction(tr)}
    problem = Problem(_cloud(p, tags, nrm), Material(E=1.0, nu=0.0, rho=1.0), bcs, body)
    return Scene(
        "rod_1d", problem,
        lambda x, t=0.0: _exact.rod_displacement(jnp.asarray(x)),
        lambda x, t=0.0: _exact.rod_strain(jnp.asarray(x))[..., None],
        dict(ROD_DEFAULTS), _rod_report,
    )  # fmt: skip


def _rod_report(scene, disc, sol, opts):
    from ._dynamic import rod_frequencies

    x = np.asarray(disc.points)
    omega, ferr = rod_frequencies(disc.n, k=opts.get("k"))
    return {"displacement_l2": rel_l2(sol.displacement, scene.exact_displacement(x)),
            "frequency_error": ferr}, {"frequencies": [float(w) for w in omega]}  # fmt: skip
