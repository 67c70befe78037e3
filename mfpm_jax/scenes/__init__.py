"""Benchmark scenes with exact solutions (METHOD.md section 3)."""

from ._scene import Scene as Scene
from ._scene import kirsch as kirsch
from ._scene import lame_sphere as lame_sphere
from ._scene import rod_1d as rod_1d
from ._dynamic import annulus as annulus
from ._dynamic import impulse_bar as impulse_bar
from ._dynamic import impulse_bar_3d as impulse_bar_3d
from ._dynamic import rod_frequencies as rod_frequencies
