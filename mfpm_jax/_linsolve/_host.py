"""The solver of one sparsity pattern: method choice, factor construction, host solves."""

from __future__ import annotations

import functools
import os
import sys

import numpy as np
import scipy.sparse as sp

from . import _amg, _pardiso
from ._amg import AmgFactor
from ._block_jacobi import BlockJacobiFactor, groups_of
from ._cache import FactorCache
from ._ilu import IluGmresFactor
from ._superlu import SuperLUFactor

__all__ = [
    "HostSolver",
    "SOLVERS",
    "ALIASES",
    "FACTOR_PRECISIONS",
    "factor_mixed",
    "choose",
    "available",
    "CACHE",
    "ENV",
]

SOLVERS = ("superlu", "pardiso", "ilu_gmres", "block_jacobi", "amg")
# Older names: "direct" is the default direct solver (PARDISO where it loads, else SuperLU),
# "iterative" is ILU-GMRES.
ALIASES = {"direct": None, "iterative": "ilu_gmres"}
ENV = "MFPM_JAX_SOLVER"  # "superlu" forces the fallback (PARDISO treated as absent)

# The automatic choice (``choose``). 2D: direct up to DIRECT_MAX_DOFS (SuperLU) or
# PARDISO_MAX_DOFS_2D (PARDISO) unknowns, ILU-GMRES beyond. At Kirsch order 4 with 1.0M
# unknowns the mixed-precision PARDISO solve took 53 s and 12.5 GB peak on 2 threads, while
# ILU-GMRES's incomplete factor alone ran past 16 min at 14 GB; at 2.0M the direct run passed
# 19 GB (benchmarks/README.md, "Kirsch at 1M unknowns"). 3D: direct up to DIRECT_MAX_DOFS_3D
# (SuperLU) or PARDISO_MAX_DOFS_3D (PARDISO), block-Jacobi GMRES beyond. Lame k = 60, factor +
# one solve, wall s, 1 / 2 threads (PARDISO mixed precision / block Jacobi with PARDISO
# blocks): 0.91 / 1.27 and 0.68 / 0.81 at 7.3k dofs, 2.75 / 3.10 and 1.96 / 2.57 at 16.9k,
# 8.24 / 6.06 and 4.97 / 4.97 at 30.3k; the log-interpolated crossover is ~20k dofs on 1
# thread, ~30k on 2 (benchmarks/README.md, "Mixed-precision factors"). A gradient's transposed
# solve moves it further up. Float32 blocks moved the one-solve crossover down to ~7k, but
# with a gradient's transposed solve PARDISO still leads to ~22k on 1 thread and past 30k on
# 2 (benchmarks/README.md, "Float32 block factors"), so the threshold stays at 20k.
DIRECT_MAX_DOFS = 600_000
PARDISO_MAX_DOFS_2D = 1_200_000
DIRECT_MAX_DOFS_3D = 6_000
PARDISO_MAX_DOFS_3D = 20_000
# PARDISO factors in mixed precision (a float32 LU, float64-refined solves; _pardiso.py) from
# this many unknowns: below it the factor is cheap and the refinement's extra solves are not.
MIXED_MIN_DOFS = 2_000
# What ``discretize(factor_precision=)`` asks of a direct factor, as ``HostSolver.mixed``.
FACTOR_PRECISIONS = {"auto": None, "mixed": True, "float64": False}
BLOCK_PARTICLES = 1250  # particles per block-Jacobi group (fastest of 1.2k / 2.5k at Lame 30k)

CACHE = FactorCache()  # the process's factor cache (all solvers)


@functools.cache
def _notice():
    print(
        f"mfpm_jax: PARDISO unavailable ({_pardiso.load_error()}); using SuperLU, "
        f"which is several times slower. On x86-64 Linux: pip install mkl.",
        file=sys.stderr,
    )


def available(name: str) -> bool:
    """Whether solver ``name`` can run here (``MFPM_JAX_SOLVER=superlu`` hides PARDISO)."""
    if name == "pardiso":
        return os.environ.get(ENV, "").lower() != "superlu" and _pardiso.available()
    if name == "amg":
        return _amg.available()
    return name in SOLVERS


def default_direct() -> str:
    if available("pardiso"):
        return "pardiso"
    if os.environ.get(ENV, "").lower() != "superlu":
        _notice()
    return "superlu"


def choose(name: str, dim: int, ndof: int) -> str:
    """The solver that ``name`` (a solver, an alias or ``"auto"``) resolves to."""
    names = ("auto", *SOLVERS, *ALIASES)
    if name not in names:
        raise ValueError(f"solver: {name!r} is not a solver; use one of {names}.")
    if name in ALIASES:
        name = ALIASES[name] or default_direct()
    if name == "auto":
        direct = default_direct()
        if dim < 3:
            limit = PARDISO_MAX_DOFS_2D if direct == "pardiso" else DIRECT_MAX_DOFS
            return direct if ndof <= limit else "ilu_gmres"
        limit = PARDISO_MAX_DOFS_3D if direct == "pardiso" else DIRECT_MAX_DOFS_3D
        return direct if ndof <= limit else "block_jacobi"
    if not available(name):
        why = (
            _pardiso.load_error() or f"{ENV} = {os.environ.get(ENV)!r}"
            if name == "pardiso"
            else "pyamg is not installed (pip install pyamg)"
        )
        raise ValueError(f"solver: {name!r} is not available here: {why}; use 'auto'.")
    return name


def factor_mixed(factor_precision: str, method: str, who: str):
    """``HostSolver.mixed`` for ``factor_precision`` with the resolved ``method``; a
    ``ValueError`` names the choices, or the solver a float32 factor needs."""
    if factor_precision not in FACTOR_PRECISIONS:
        raise ValueError(
            f"{who}: `factor_precision` = {factor_precision!r}; use one of "
            f"{tuple(FACTOR_PRECISIONS)}."
        )
    float32 = method in ("pardiso", "block_jacobi") and available("pardiso")
    if factor_precision == "mixed" and not float32:
        raise ValueError(
            f"{who}: factor_precision='mixed' needs PARDISO's factors (the direct solver, or "
            f"block Jacobi's blocks), and the solver resolves to {method!r} here; pass "
            f"solver='pardiso' (pip install mkl), or factor_precision='auto'."
        )
    return FACTOR_PRECISIONS[factor_precision]


class HostSolver:
    """Factorises CSR matrices of one pattern, through a :class:`FactorCache`.

    Args:
        pattern: the fixed sparsity (``shape``, ``indptr``, ``indices``).
        method: a solver of ``SOLVERS``, an alias of ``ALIASES`` or ``"auto"`` (``choose``).
        dim: spatial dimension (for the automatic choice, the block-Jacobi groups and the
            AMG near-null space: unknowns are interleaved, dof = particle * dim + component).
        rtol: GMRES relative tolerance.
        cache_size: factorisations kept for this solver. A vmapped batch of distinct matrices
            needs one entry per member, or every step refactorises.
        points: ``[N, dim]`` positions, for the block-Jacobi groups (None: consecutive
            particles).
        cache: the :class:`FactorCache` (default: the process's ``CACHE``).
        factor_precision: a key of ``FACTOR_PRECISIONS``: PARDISO's factor in mixed precision
            from ``MIXED_MIN_DOFS`` unknowns (``"auto"``), always (``"mixed"``: only with
            PARDISO) or never (``"float64"``). Sets :attr:`mixed`. Block Jacobi's PARDISO
            blocks are float32 (unrefined, under flexible GCROT) unless it is ``"float64"``.

    Attributes:
        method: the resolved solver name (``method`` as asked, with aliases and ``"auto"``
            resolved).
        mixed: PARDISO's factor precision, True (float32 LU, refined solves), False
            (float64) or None (by size); a refinement that stalls sets it to False. Block
            Jacobi: float32 blocks unless False.
    """

    def __init__(
        self,
        pattern,
        method: str = "auto",
        dim: int = 2,
        rtol=1e-12,
        cache_size: int = 4,
        points=None,
        cache: FactorCache | None = None,
        factor_precision: str = "auto",
    ):
        self.pattern, self.dim, self.rtol = pattern, dim, rtol
        self.method = choose(method, dim, pattern.shape[0])
        mixed = factor_mixed(factor_precision, self.method, "HostSolver")
        self.restart, self.maxiter = 200, 50  # GMRES: Krylov size, restarts
        self.coarse = True  # block Jacobi: the two-level preconditioner (_block_jacobi.py)
        # PARDISO blocks: threads that factor and solve blocks side by side, one MKL thread
        # each (None: MKL's thread count, which MKL_NUM_THREADS sets).
        self.block_workers = None
        # PARDISO solves: MKL threads in the calling thread (None: MKL's count).
        self.solve_threads = None
        # PARDISO: a mixed-precision factor (True), float64 (False), or by size (None:
        # from MIXED_MIN_DOFS unknowns). Many solves per factor favour float64.
        self.mixed = mixed
        self.groups = None
        if self.method == "block_jacobi":
            self.groups = groups_of(points, pattern.shape[0] // dim, dim, BLOCK_PARTICLES)
        self.cache = CACHE if cache is None else cache
        self.cache.register(self, cache_size)
        self._ordering = _pardiso.Ordering()
        self._block_orderings = None
        self._inputs = None  # what determined the latest concrete values (new_inputs)

    @property
    def n_factorisations(self) -> int:
        return self.cache.made(self)

    @functools.cached_property
    def _canonical(self) -> bool:
        """Whether every row's column indices strictly increase (sorted, no duplicates)."""
        p = self.pattern
        if len(p.indices) < 2:
            return True
        rising = np.diff(p.indices) > 0
        starts = p.indptr[1:-1]
        rising[starts[(starts > 0) & (starts < len(p.indices))] - 1] = True  # a new row
        return bool(rising.all())

    def matrix(self, data, share: bool = False) -> sp.csr_matrix:
        """CSR ``K`` with values ``data``.

        scipy sorts a non-canonical CSR's indices in place (``max(axis)``,
        ``sum_duplicates``), which would corrupt the pattern for every later matrix, so the
        index arrays are copies unless ``share`` is set and the pattern is canonical; shared
        ones are read-only views, so that a write fails instead of corrupting.
        """
        p = self.pattern
        data = np.asarray(data, np.float64)
        if share and self._canonical:
            A = sp.csr_matrix((data, _read_only(p.indices), _read_only(p.indptr)), shape=p.shape)
            A.has_canonical_format = True
            return A
        return sp.csr_matrix((data, np.array(p.indices), np.array(p.indptr)), shape=p.shape)

    def _make(self, data, persistent: bool = False, first=None):
        if not np.all(np.isfinite(data)):
            raise FloatingPointError(
                "the stiffness matrix has NaN or inf entries. Under jit, grad or vmap the "
                "material is not checked before the solve: nu must lie in (-1, 0.5) and E be "
                "> 0 (mf.Material checks concrete values); positions passed to with_points "
                "must not coincide."
            )
        # The factor keeps A. Its values are a copy unless the caller's array outlives the
        # factor (``persistent``: a concrete JAX array's host view, say); a callback's views
        # of XLA's buffers do not outlive the callback. pyamg's hierarchy writes into A.
        keep = persistent and self.method != "amg"
        A = self.matrix(data if keep else np.array(data), share=keep)
        m = self.method
        if m == "superlu":
            return _singular_hint(SuperLUFactor, A)
        if m == "pardiso":
            mixed = A.shape[0] >= MIXED_MIN_DOFS if self.mixed is None else self.mixed
            b, trans, solution = first or (None, False, None)
            fac = _singular_hint(
                _pardiso.checked_factor,
                A,
                self._ordering,
                single=mixed,
                copy=not keep,
                b=b,
                transpose=trans,
                solution=solution,
            )
            return self._note_precision(fac)
        kw = {"rtol": self.rtol, "restart": self.restart, "maxiter": self.maxiter}
        if m == "ilu_gmres":
            return IluGmresFactor(A, **kw)
        if m == "amg":
            return AmgFactor(A, self.dim, **kw)
        if available("pardiso"):
            if self._block_orderings is None:
                self._block_orderings = [_pardiso.Ordering() for _ in self.groups]
            orderings = self._block_orderings

            # float32 blocks under flexible GCROT (_krylov.py), unless asked otherwise
            single = self.mixed is not False

            def try_factor(i, Ab):  # on a pool thread: no SuperLU there (_cache.py)
                return _pardiso.checked_factor(
                    Ab, orderings[i], fallback=False, single=single, refine=False
                )

            workers = _pardiso.max_threads() if self.block_workers is None else self.block_workers
            return BlockJacobiFactor(
                A,
                self.groups,
                SuperLUFactor,  # the blocks PARDISO's checks rejected, on this thread
                self.dim,
                self.coarse,
                **kw,
                try_factor=try_factor,
                pool=_pardiso.pool(workers) if workers > 1 else None,
            )
        return BlockJacobiFactor(A, self.groups, SuperLUFactor, self.dim, self.coarse, **kw)

    def new_inputs(self, key) -> None:
        """Say what determines the values about to be computed (``key``, compared with ``==``).

        Where it differs from the previous call's, those values cannot be the newest
        factor's, and a factor over the cache's byte bound is dropped before they are
        computed rather than after (:meth:`FactorCache.release_oversize`).
        """
        if self._inputs is not None and key != self._inputs:
            self.cache.release_oversize(self)
        self._inputs = key

    def factor(self, data, persistent: bool = False, first=None):
        """The factor of the matrix with CSR values ``data`` (kept in the cache).

        ``persistent``: ``data`` stays alive and unchanged as long as the factor does (a
        read-only host view of a concrete JAX array, which keeps its buffer), so the factor
        may keep it instead of a copy. ``first``: ``(b, transpose, solution)``, the solve the
        caller makes next; a mixed PARDISO factor made now checks itself on it and appends
        its solution to the list ``solution`` (``_pardiso.checked_factor``).
        """
        make = functools.partial(self._make, persistent=persistent, first=first)
        return self.cache.get(self, data, make)

    def clear(self) -> None:
        """Free this solver's factors now (on the cache's thread).

        The discretisation keeps its solver, and jitted kernels keep the discretisation, so
        a script that moves on to another large problem calls this to release the old factors
        before the next one is built (the byte bound only evicts when a new factor is made).
        PARDISO's shared analyses of the pattern go with them; the orderings stay.
        """
        self.cache.clear(self)
        for o in [self._ordering, *(self._block_orderings or ())]:
            o.drop_analysis()

    def solve(self, data, b, trans: bool = False, persistent: bool = False) -> np.ndarray:
        """Solve ``K x = b`` (or ``K^T x = b``) on the host; ``b``: ``[ndof]`` or ``[ndof, r]``.

        ``persistent``: as :meth:`factor`.
        """
        # A factor made for this call checks itself on ``b``; that solve is then the answer.
        solution = []
        fac = self.factor(data, persistent, first=(b, trans, solution))
        if solution:
            return solution[0]
        if hasattr(fac, "rtol"):  # iterative: this solver's current settings
            fac.rtol, fac.restart, fac.maxiter = self.rtol, self.restart, self.maxiter
        if self.solve_threads is not None and self.method == "pardiso":
            with _pardiso.local_threads(self.solve_threads):
                x = fac.solve(b, trans)
        else:
            x = fac.solve(b, trans)
        self._note_precision(fac)
        return x

    def _note_precision(self, fac):
        """A float32 factor that had to redo itself in float64 says this pattern's matrices are
        too ill-conditioned for one (a nearly incompressible material, say): the later factors
        go straight to float64 instead of failing their refinement one by one."""
        if getattr(fac, "refine_failed", False):
            self.mixed = False
        return fac


def _read_only(a: np.ndarray) -> np.ndarray:
    view = a.view()
    view.flags.writeable = False
    return view


def _singular_hint(make, *args, **kwargs):
    try:
        return make(*args, **kwargs)
    except np.linalg.LinAlgError as err:
        raise np.linalg.LinAlgError(
            f"the collocation matrix is singular ({err}); check that every boundary set has "
            f"a condition that pins rigid motions (a Displacement or Symmetry)."
        ) from err
