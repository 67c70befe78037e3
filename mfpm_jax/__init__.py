"""mfpm_jax: a JAX-accelerated, differentiable Modified Finite Particle Method for elasticity.

Importing the package changes no global JAX setting; enable float64 yourself with
``jax.config.update("jax_enable_x64", True)`` for accuracy work.
"""

from . import inverse as inverse
from . import io as io
from . import plot as plot
from . import scenes as scenes
from . import stability as stability
from ._cache import enable_compilation_cache as enable_compilation_cache
from ._cloud import Cloud as Cloud
from ._discretize import Discretization as Discretization
from ._discretize import discretize as discretize
from ._dynamics import Trajectory as Trajectory
from ._dynamics import critical_dt as critical_dt
from ._dynamics import simulate as simulate
from ._neighbours import DEFAULT_K as DEFAULT_K
from ._neighbours import knn as knn
from ._neighbours import morton_order as morton_order
from ._neighbours import neighbours as neighbours
from ._operators import Operators as Operators
from ._operators import condition_numbers as condition_numbers
from ._operators import derivative_names as derivative_names
from ._operators import operators as operators
from ._problem import Displacement as Displacement
from ._problem import Material as Material
from ._problem import Mixed as Mixed
from ._problem import Problem as Problem
from ._problem import Symmetry as Symmetry
from ._problem import Traction as Traction
from ._shard import Sharded as Sharded
from ._shard import shard as shard
from ._shard_run import simulate_sharded as simulate_sharded
from ._solve import StaticSolution as StaticSolution
from ._solve import solve_static as solve_static
from ._solve import stress as stress
from ._stabilize import Stabilization as Stabilization
from ._volumes import voronoi_volumes as voronoi_volumes

__version__ = "0.1.0"
