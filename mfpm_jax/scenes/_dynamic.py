"""Names kept for code that imported them from here; the scenes live one per module."""

from ._annulus import ANNULUS_DEFAULTS, annulus  # noqa: F401
from ._bar import BAR_DEFAULTS, BAR_K, BAR_K_JITTERED, impulse_bar, impulse_bar_3d  # noqa: F401
from ._base import run_dynamic_scene  # noqa: F401
from ._rod import rod_frequencies  # noqa: F401
from .exact import BAR  # noqa: F401
