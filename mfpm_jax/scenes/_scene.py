"""Names kept for code that imported them from here; the scenes live one per module."""

from ._base import Scene, discretize_kwargs, run_static_scene  # noqa: F401
from ._base import cloud as _cloud  # noqa: F401
from ._kirsch import KIRSCH_DEFAULTS, kirsch  # noqa: F401
from ._lame import LAME_DEFAULTS, lame_sphere  # noqa: F401
from ._report import rel_l2  # noqa: F401
from ._rod import ROD_DEFAULTS, rod_1d  # noqa: F401
from .exact import KIRSCH  # noqa: F401
