"""The Lame sphere: an octant of a thick sphere under internal pressure (3D statics)."""

from __future__ import annotations

import jax.numpy as jnp

from .._problem import Material, Problem, Symmetry, Traction
from . import _exact, _layouts
from ._base import Scene, cloud
from ._report import exact_fields, rel_l2

__all__ = ["lame_sphere", "LAME_DEFAULTS"]


LAME_DEFAULTS = {"k": {2: 60}, "weights": "kernel", "order": None}  # see lame_sphere's docstring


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
    p, tags, nrm = _layouts.lame_sphere_layout(
        n, layout, jitter, seed, radial_refinement=radial_refinement
    )
    inner = lambda x, t: pr * x / jnp.linalg.norm(x, axis=1, keepdims=True)  # -p n, n = -x/r
    bcs = {1: Traction(inner), 2: Traction(0.0), 3: Symmetry(), 4: Symmetry(), 5: Symmetry()}
    problem = Problem(cloud(p, tags, nrm), Material(E=E, nu=nu, rho=1.0), bcs)
    return Scene(
        "lame_sphere",
        problem,
        lambda x, t=0.0: _exact.lame_displacement(jnp.asarray(x), E, nu, pr),
        lambda x, t=0.0: _exact.lame_stress(jnp.asarray(x), pr),
        dict(LAME_DEFAULTS),
        _l2_report,
    )


def _l2_report(scene, disc, sol, opts):
    u_exact, s_exact = exact_fields(scene, disc.points)
    return {
        "displacement_l2": rel_l2(sol.displacement, u_exact),
        "stress_l2": rel_l2(sol.stress, s_exact),
    }, {}
