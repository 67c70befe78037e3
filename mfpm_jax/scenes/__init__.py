"""Benchmark scenes with exact solutions (METHOD.md section 3), one module per benchmark."""

from . import exact as exact
from ._annulus import annulus as annulus
from ._bar import impulse_bar as impulse_bar
from ._bar import impulse_bar_3d as impulse_bar_3d
from ._base import Scene as Scene
from ._kirsch import kirsch as kirsch
from ._lame import lame_sphere as lame_sphere
from ._report import Report as Report
from ._report import Scores as Scores
from ._rod import rod_1d as rod_1d
from ._rod import rod_frequencies as rod_frequencies


def default_k(name: str, jitter: float = 0.0):
    """The k a scene's ``run()`` uses by default (None: the library's default for the dim)."""
    from . import _annulus, _bar, _kirsch, _lame, _rod

    if name in ("impulse_bar", "impulse_bar_3d"):
        dim = 2 if name == "impulse_bar" else 3
        return (_bar.BAR_K_JITTERED if jitter else _bar.BAR_K)[dim]
    table = {
        "kirsch": _kirsch.KIRSCH_DEFAULTS,
        "lame_sphere": _lame.LAME_DEFAULTS,
        "rod_1d": _rod.ROD_DEFAULTS,
        "annulus": _annulus.ANNULUS_DEFAULTS,
    }
    if name not in table:
        raise ValueError(
            f"default_k: unknown scene {name!r}; choose from {sorted(table)} or "
            f"impulse_bar, impulse_bar_3d."
        )
    from .._stencils import STENCIL_K
    from ._base import measured_k

    opts = table[name]
    order = opts.get("order") or 2
    k = measured_k(opts, order)
    if k is None and order > 2:  # the larger boundary stencils bound the memory
        dim = {"kirsch": 2, "lame_sphere": 3, "rod_1d": 1, "annulus": 2}[name]
        k = STENCIL_K[dim, order][1]
    return k
