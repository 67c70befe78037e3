"""Differentiable sparse solves of K(theta) x = f(theta) with host factorisations.

The solve is a ``lax.custom_linear_solve`` (:func:`linear_solve`) whose matvec is the JAX CSR
product and whose ``solve`` / ``transpose_solve`` run on the host through ``pure_callback``.
JAX differentiates it by the implicit-function theorem: tangents cost one more solve with the
same factorisation, cotangents one transposed solve, and the two compose (Hessian-vector
products work). One :class:`FactorCache` keeps the factorisations of every solver by their
matrix values, under one byte bound, and makes and frees them on a thread of its own.

Solvers (``solver=`` of ``discretize``; factor classes, one module each, with
``.solve(b, transpose=False)`` and ``.nbytes``):

- ``"pardiso"``: MKL PARDISO through a ctypes binding (``_pardiso.py``), the default direct
  solver where ``libmkl_rt`` loads (the ``mkl`` wheel, x86-64 Linux). Its ordering and
  symbolic analysis are computed once per pattern (new values refactorise numerically only,
  up to ``_pardiso.MAXFCT`` factors at once); a factor with perturbed pivots or a backward
  error above 1e-10 (on a random right-hand side, or for a mixed-precision factor made inside
  a solve on that solve's own) is redone by SuperLU. From ``MIXED_MIN_DOFS`` = 2000 unknowns
  its LU is computed in float32 and every solve refined in float64 to a float64 solve's
  backward error (``HostSolver.mixed``; a matrix too ill-conditioned for that gets a float64
  factor).
- ``"superlu"``: ``scipy.sparse.linalg.splu`` (``_superlu.py``), everywhere.
- ``"ilu_gmres"``: GMRES with SuperLU's incomplete LU (``_ilu.py``).
- ``"block_jacobi"``: GMRES with factors (PARDISO, else SuperLU) of the diagonal blocks of
  ~1250-particle groups cut by recursive coordinate bisection, and a coarse correction by
  each group's translations: two-level Schwarz (``_block_jacobi.py``). PARDISO blocks are
  factored and applied side by side, one per thread of ``_pardiso.pool``, in float32 under
  flexible GCROT(m, k) (``_krylov.py``; ``factor_precision="float64"``: float64 blocks under
  GMRES).
- ``"amg"``: GMRES with pyamg's nonsymmetric smoothed aggregation (``_amg.py``; needs pyamg).
- Aliases: ``"direct"`` (PARDISO where it loads, else SuperLU), ``"iterative"`` (ILU-GMRES).
- ``"auto"`` (:func:`choose`): 2D direct up to ``PARDISO_MAX_DOFS_2D`` = 1.2M unknowns with
  PARDISO or ``DIRECT_MAX_DOFS`` = 600k with SuperLU (ILU-GMRES beyond); 3D direct up to
  ``PARDISO_MAX_DOFS_3D`` = 20k with PARDISO or ``DIRECT_MAX_DOFS_3D`` = 6k with SuperLU,
  block-Jacobi GMRES beyond. Measured (1 thread, CPU time, factor + solve): PARDISO is
  4.5x / 4.4x faster than SuperLU on Kirsch 16k / 64k, and its transposed solve costs 2 % of
  a factorisation; in 3D block Jacobi overtakes mixed-precision PARDISO between 16.9k and
  30.3k dofs (Lame k = 60). A gradient adds one transposed solve, which is nearly free with
  a direct factor and a whole GMRES run with block Jacobi.

``MFPM_JAX_SOLVER=superlu`` in the environment hides PARDISO (CI runs the solver tests both
ways). The crossovers and the solver table: ``benchmarks/solvers.py`` and the "Linear solvers"
section of ``benchmarks/README.md``.
"""

from ._cache import CACHE_BYTES, FactorCache
from ._host import (
    ALIASES,
    BLOCK_PARTICLES,
    CACHE,
    DIRECT_MAX_DOFS,
    DIRECT_MAX_DOFS_3D,
    ENV,
    FACTOR_PRECISIONS,
    MIXED_MIN_DOFS,
    PARDISO_MAX_DOFS_2D,
    PARDISO_MAX_DOFS_3D,
    SOLVERS,
    HostSolver,
    available,
    choose,
    factor_mixed,
)
from ._jax import linear_solve
from ._krylov import ConvergenceError

__all__ = [
    "HostSolver",
    "linear_solve",
    "FactorCache",
    "ConvergenceError",
    "choose",
    "available",
    "SOLVERS",
    "ALIASES",
    "CACHE",
    "CACHE_BYTES",
    "ENV",
    "DIRECT_MAX_DOFS",
    "DIRECT_MAX_DOFS_3D",
    "PARDISO_MAX_DOFS_2D",
    "PARDISO_MAX_DOFS_3D",
    "MIXED_MIN_DOFS",
    "FACTOR_PRECISIONS",
    "factor_mixed",
    "BLOCK_PARTICLES",
]
