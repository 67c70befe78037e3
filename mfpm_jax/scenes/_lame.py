"""The Lame sphere: an octant of a thick sphere under internal pressure (3D statics)."""

from __future__ import annotations

import functools

import jax.numpy as jnp

from .._problem import Material, Problem, Symmetry, Traction
from . import _exact, _layouts
from ._base import Scene, cloud
from ._report import Scores, exact_fields, rel_l2

__all__ = ["lame_sphere", "LAME_DEFAULTS"]


LAME_DEFAULTS = {"k": {2: 60}, "weights": "kernel", "order": None}  # see lame_sphere's docstring


def lame_sphere(n=4000, layout=None, jitter=0.0, seed=0, *, radial_refinement=1.0) -> Scene:
    """Octant of a thick sphere under internal pressure p = 1 (E = 1, nu = 0.3).

    Tags: 1 inner r=1 (pressure), 2 outer r=2 (free), 3/4/5 the planes x/y/z = 0 (symmetry).
    The default layout is ``"cubesphere"`` (an equiangular cube-sphere pattern on geometric
    shells, ``_layouts.lame_sphere_layout``), run with k = 60 and kernel weights.

    The defaults are measured (benchmarks/README.md, "Lamé sphere"). The error is dominated
    by the traction rows on the inner sphere, whose one-sided first derivatives carry an
    O(h^2) residual with a large constant (u_r ~ 1/r^2 has a large third derivative there),
    amplified by the solve. Ring layouts with narrower stencils turn that residual into
    errors that stall or diverge; the cube-sphere, whose boundary particles lie exactly on
    the spheres and planes, with wide kernel-weighted stencils converges. The interior and
    inner-traction rows contribute errors of opposite sign, so the total depends on how the
    shells' radial spacing compares with the angular one and is not monotone in n.
    ``radial_refinement`` is passed to the layout (radial spacing = angular spacing / factor).

    Cost: k = 60 in 3D gives ~170 nonzeros per row, whose LU fill grows too fast for SuperLU,
    so beyond 6k unknowns the automatic solver is block-Jacobi GMRES.
    """
    E, nu, pr = 1.0, 0.3, 1.0
    layout = "cubesphere" if layout is None else layout
    if not isinstance(layout, str) or layout not in _layouts._SPHERE_LAYOUTS:
        raise ValueError(
            f"lame_sphere: unknown layout={layout!r}; choose one of "
            f"{list(_layouts._SPHERE_LAYOUTS)}, or None for the default 'cubesphere'."
        )
    p, tags, nrm = _layouts.lame_sphere_layout(
        n, layout, jitter, seed, radial_refinement=radial_refinement
    )
    inner = lambda x, t: pr * x / jnp.linalg.norm(x, axis=1, keepdims=True)  # -p n, n = -x/r
    bcs = {1: Traction(inner), 2: Traction(0.0), 3: Symmetry(), 4: Symmetry(), 5: Symmetry()}
    problem = Problem(cloud(p, tags, nrm), Material(E=E, nu=nu, rho=1.0), bcs)
    exact_u = lambda x, t=0.0: _exact.lame_displacement(jnp.asarray(x), E, nu, pr)
    exact_s = lambda x, t=0.0: _exact.lame_stress(jnp.asarray(x), pr)
    return Scene(
        "lame_sphere",
        problem,
        exact_u,
        exact_s,
        dict(LAME_DEFAULTS),
        functools.partial(_l2_errors, exact_u, exact_s),
    )


def _l2_errors(exact_u, exact_s, disc, sol) -> Scores:
    u_exact, s_exact = exact_fields(exact_u, exact_s, disc.points)
    errors = {
        "displacement_l2": rel_l2(sol.displacement, u_exact),
        "stress_l2": rel_l2(sol.stress, s_exact),
    }
    return Scores(errors, {})
