"""Benchmark scenes with exact solutions (METHOD.md section 3)."""

from . import exact as exact
from ._dynamic import annulus as annulus
from ._dynamic import impulse_bar as impulse_bar
from ._dynamic import impulse_bar_3d as impulse_bar_3d
from ._dynamic import rod_frequencies as rod_frequencies
from ._report import Report as Report
from ._scene import Scene as Scene
from ._scene import kirsch as kirsch
from ._scene import lame_sphere as lame_sphere
from ._scene import rod_1d as rod_1d


def default_k(name: str, jitter: float = 0.0):
    """The k a scene's ``run()`` uses by default (None: the library's default for the dim)."""
    from . import _dynamic, _scene

    if name in ("impulse_bar", "impulse_bar_3d"):
        dim = 2 if name == "impulse_bar" else 3
        return (_dynamic.BAR_K_JITTERED if jitter else _dynamic.BAR_K)[dim]
    table = {"kirsch": _scene.KIRSCH_DEFAULTS, "lame_sphere": _scene.LAME_DEFAULTS,
             "rod_1d": _scene.ROD_DEFAULTS, "annulus": _dynamic.ANNULUS_DEFAULTS}  # fmt: skip
    if name not in table:
        raise ValueError(f"default_k: unknown scene {name!r}; choose from {sorted(table)} or "
                         f"impulse_bar, impulse_bar_3d.")  # fmt: skip
    return table[name]["k"]
