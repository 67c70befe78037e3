"""The Kirsch plate: a quarter plate with a hole under remote tension (paper 4.1)."""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

from .._problem import Material, Problem, Symmetry, Traction
from . import _exact, _layouts
from ._base import Scene, cloud
from ._report import Scores, exact_fields, rel_l2
from .exact import KIRSCH

__all__ = ["kirsch", "KIRSCH_DEFAULTS"]


# Defaults by measurement (benchmarks/README.md, Statics): the Taylor order 4 operators with
# their own stencils (mfpm_jax/_stencils.py) reach a given SIF and hole-edge stress error with
# far fewer unknowns than order 2, in less time. At order 2, k = 21 with kernel weights on the
# radially refined O-grid beat k = 13 / voronoi.
KIRSCH_DEFAULTS = {"k": {2: 21}, "weights": "kernel", "order": 4}


def kirsch(
    n=4000, layout=None, jitter=0.0, seed=0, *, plane="stress", grading=1.0, radial_exponent=1.0
) -> Scene:
    """Quarter plate with a hole under remote tension (paper 4.1), plane stress by default.

    Tags: 1 hole (traction-free), 2 x=0 and 3 y=0 (symmetry), 4 x=1 and 5 y=1 (exact
    traction). The default layout is the graded O-grid (``_layouts.kirsch_layout``), whose
    radial spacing grows like ``r^radial_exponent`` (1: geometric).
    """
    E, nu, s0, a = KIRSCH["E"], KIRSCH["nu"], KIRSCH["sigma0"], KIRSCH["a"]
    p, tags, nrm = _layouts.kirsch_layout(
        n, layout, jitter, seed, a=a, grading=grading, radial_exponent=radial_exponent
    )
    face = lambda n_: lambda x, t: _exact.kirsch_stress(x, s0, a) @ jnp.asarray(n_, x.dtype)
    bcs = {
        1: Traction(0.0),
        2: Symmetry(),
        3: Symmetry(),
        4: Traction(face([1.0, 0.0])),
        5: Traction(face([0.0, 1.0])),
    }
    problem = Problem(cloud(p, tags, nrm), Material(E=E, nu=nu, rho=1.0, plane=plane), bcs)
    exact_u = lambda x, t=0.0: _exact.kirsch_displacement(jnp.asarray(x), E, nu, s0, a, plane)
    exact_s = lambda x, t=0.0: _exact.kirsch_stress(jnp.asarray(x), s0, a)
    return Scene(
        "kirsch",
        problem,
        exact_u,
        exact_s,
        dict(KIRSCH_DEFAULTS),
        functools.partial(_kirsch_errors, exact_u, exact_s),
    )


def _kirsch_errors(exact_u, exact_s, disc, sol) -> Scores:
    x = np.asarray(disc.points)
    stress = np.asarray(sol.stress)
    u_exact, s_exact = exact_fields(exact_u, exact_s, x)
    sif = float(stress[:, 0, 0].max() / KIRSCH["sigma0"])
    # hoop stress on the hole, t^T sigma t with t = (-sin, cos), against the exact one
    hole = np.flatnonzero((np.asarray(disc.problem.cloud.tags).reshape(len(x), -1) == 1).any(1))
    th = np.arctan2(x[hole, 1], x[hole, 0])
    tv = np.stack([-np.sin(th), np.cos(th)], axis=1)
    hoop = np.einsum("ni,nij,nj->n", tv, stress[hole], tv)
    hoop_exact = np.einsum("ni,nij,nj->n", tv, s_exact[hole], tv)
    errors = {
        "sif_error": abs(3.0 - sif) / 3.0,
        "hole_stress_max": float(np.max(np.abs(hoop - hoop_exact)) / KIRSCH["sigma0"]),
        "displacement_l2": rel_l2(sol.displacement, u_exact),
        "stress_l2": rel_l2(stress, s_exact),
    }
    return Scores(errors, {"sif": sif})
