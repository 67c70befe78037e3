"""Exact solutions and parameters of the benchmark scenes (public: ``mf.scenes.exact``).

The functions are those the scenes compare against (METHOD.md section 3); the parameter
dicts are the scenes' own, so that examples and tests build the same loads and materials.
"""

from ._exact import *  # noqa: F401,F403
from ._exact import __all__ as _names
from ._report import rel_l2

KIRSCH = {"E": 1e5, "nu": 0.33, "sigma0": 100.0, "a": 0.2}
"""Kirsch plate: Young's modulus, Poisson's ratio, remote stress, hole radius (plane stress)."""

BAR = {
    "E": 100.0,
    "rho": 100.0,
    "nu": 0.0,
    "sigma0": -100.0,
    "b": 100.0,
    "t0": 0.3,
    "L": 1.0,
    "H": 0.2,
}
"""Impulse bar: material, load amplitude sigma0, load shape b and t0, length L, height H."""

__all__ = [*_names, "rel_l2", "KIRSCH", "BAR", "bar_n_terms"]


def bar_n_terms(t_end: float, L: float = 1.0, c: float = 1.0) -> int:
    """Series terms that make the bar's d'Alembert series exact up to ``t_end``.

    Term n vanishes for 2 n L > c t, so ``floor(c t_end / (2 L)) + 1`` terms are exact.
    """
    return int(c * float(t_end) // (2 * L)) + 1
