"""MKL PARDISO through a thin ctypes binding of ``libmkl_rt`` (the ``mkl`` wheel).

Why a binding of our own rather than ``pypardiso``: the project needs a factor that is kept
and solved with both ``A`` and ``A^T`` (adjoints), and a fill-reducing ordering computed once
per sparsity pattern. pypardiso's ``solve`` re-runs the whole analysis + factorisation unless
its private state happens to match, resets ``iparm(12)`` (the transposed-solve switch) on every
call, and silently solves the transposed system when given a CSC matrix. Here each factor owns
its PARDISO handle (64 pointers) and frees it explicitly (phase -1), CSR is passed as PARDISO
expects it (zero-based, ``iparm(35) = 1``), and ``iparm(12) = 2`` selects ``A^T x = b`` on the
same factor.

The ordering: the first factor of a pattern runs METIS (``iparm(2) = 2``) and returns its
permutation (``iparm(5) = 2``); later factors of the same pattern pass it back
(``iparm(5) = 1``), so only the cheaper parts of the analysis and the numeric factorisation run.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import ctypes
import glob
import os
import sys
import threading

import numpy as np
import scipy.sparse as sp

__all__ = [
    "available",
    "PardisoFactor",
    "Ordering",
    "max_threads",
    "pool",
    "set_threads",
    "local_threads",
]

_LIB = None
_LOAD_ERROR: str | None = None
PERTURBED_MAX = 0  # perturbed pivots tolerated before the caller falls back to SuperLU


def _candidates():
    names = ("libmkl_rt.so.3", "libmkl_rt.so.2", "libmkl_rt.so")
    dirs = [os.path.join(sys.prefix, "lib"), os.path.join(sys.base_prefix, "lib")]
    try:
        from importlib import metadata

        for f in metadata.distribution("mkl").files or ():
            if "libmkl_rt" in f.name:
                dirs.insert(0, os.path.dirname(str(f.locate())))
    except Exception:  # noqa: BLE001 -- no mkl distribution: try the default search path
        pass
    for d in dirs:
        for n in names:
            yield from glob.glob(os.path.join(d, n))
    yield from names  # the dynamic loader's own search path


def _load():
    global _LIB, _LOAD_ERROR
    if _LIB is not None or _LOAD_ERROR is not None:
        return _LIB
    if sys.platform != "linux":
        _LOAD_ERROR = f"PARDISO binding supports Linux only (this is {sys.platform})"
        return None
    errors = []
    for path in _candidates():
        try:
            lib = ctypes.CDLL(path)
            lib.pardiso  # noqa: B018 -- the symbol must exist
        except (OSError, AttributeError) as err:
            errors.append(str(err))
            continue
        # 32-bit integers (LP64) for the pardiso() interface; must precede other MKL calls.
        lib.MKL_Set_Interface_Layer.argtypes = [ctypes.c_int]
        lib.MKL_Set_Interface_Layer(0)
        p = ctypes.POINTER
        i32 = ctypes.c_int32
        lib.pardiso.argtypes = [
            ctypes.c_void_p,
            p(i32),
            p(i32),
            p(i32),
            p(i32),
            p(i32),
            ctypes.c_void_p,
            ctypes.c_void_p,
            ctypes.c_void_p,
            ctypes.c_void_p,
            p(i32),
            ctypes.c_void_p,
            p(i32),
            ctypes.c_void_p,
            ctypes.c_void_p,
            p(i32),
        ]
        lib.pardiso.restype = None
        _LIB = lib
        return lib
    _LOAD_ERROR = "libmkl_rt not found (pip install mkl); " + "; ".join(errors[-1:])
    return None


def available() -> bool:
    """True where MKL's PARDISO loads (x86-64 Linux with the ``mkl`` wheel)."""
    return _load() is not None


def load_error() -> str | None:
    _load()
    return _LOAD_ERROR


def set_threads(n: int) -> None:
    """MKL threads for PARDISO (all cores by default; ``MKL_NUM_THREADS`` also sets it)."""
    lib = _load()
    if lib is not None:
        lib.MKL_Set_Num_Threads(ctypes.c_int(int(n)))


def max_threads() -> int:
    """The threads MKL would use (``MKL_NUM_THREADS``, :func:`set_threads`, else the cores)."""
    lib = _load()
    return 1 if lib is None else max(int(lib.MKL_Get_Max_Threads()), 1)


_POOLS: dict = {}
_POOLS_LOCK = threading.Lock()


def _one_mkl_thread():
    _load().MKL_Set_Num_Threads_Local(ctypes.c_int(1))


@contextlib.contextmanager
def local_threads(n: int):
    """MKL on ``n`` threads in the calling thread only, restored on exit (a no-op without
    MKL). For small solves repeated from a JAX host callback, where waking MKL's threads
    beside XLA's costs more than they give."""
    lib = _load()
    if lib is None:
        yield
        return
    prev = int(lib.MKL_Set_Num_Threads_Local(ctypes.c_int(int(n))))
    try:
        yield
    finally:
        lib.MKL_Set_Num_Threads_Local(ctypes.c_int(prev))


def pool(workers: int) -> concurrent.futures.ThreadPoolExecutor:
    """A process-wide pool of ``workers`` threads, each running MKL on one thread.

    For many small factors (block Jacobi's blocks): one factor per thread, side by side, beats
    MKL's threads inside each small factor (benchmarks/README.md, "Two-level block Jacobi").
    The ctypes calls release the GIL, and each factor's lock keeps its own calls apart.
    """
    key = (os.getpid(), workers)  # a forked child has none of its parent's threads
    with _POOLS_LOCK:
        if key not in _POOLS:
            _POOLS[key] = concurrent.futures.ThreadPoolExecutor(
                workers, thread_name_prefix="mfpm-pardiso", initializer=_one_mkl_thread
            )
        return _POOLS[key]


_ERRORS = {
    -1: "input inconsistent",
    -2: "not enough memory",
    -3: "reordering problem",
    -4: "zero pivot, numerical factorization or iterative refinement problem",
    -5: "unclassified (internal) error",
    -6: "reordering failed",
    -7: "diagonal matrix is singular",
    -8: "32-bit integer overflow problem",
    -9: "not enough memory for OOC",
    -10: "error opening OOC files",
    -11: "read/write error with OOC files",
}


class PardisoError(RuntimeError):
    pass


class Ordering:
    """The fill-reducing permutation of one sparsity pattern, computed by the first factor."""

    def __init__(self):
        self.perm: np.ndarray | None = None
        self.lock = threading.Lock()


class PardisoFactor:
    """LU factor of a real nonsymmetric CSR matrix (``mtype = 11``) held by PARDISO, or
    with ``spd=True`` the Cholesky factor of a symmetric positive definite one (``mtype = 2``;
    only the upper triangle is passed).

    Attributes:
        nbytes: PARDISO's own count of the factor memory (``iparm(16) + iparm(17)``, in kB).
        perturbed: pivots PARDISO perturbed (``iparm(14)``): nonzero means the factor is of
            a nearby matrix and the caller must check the solution.
        fill: nnz(L + U) / nnz(A).
    """

    def __init__(self, A, ordering: Ordering | None = None, spd: bool = False):
        lib = _load()
        if lib is None:
            raise PardisoError(_LOAD_ERROR)
        self.MTYPE = 2 if spd else 11
        nnz_full = A.nnz
        A = (sp.triu(A, format="csr") if spd else A.tocsr()).copy()
        A.sort_indices()
        n = A.shape[0]
        self.n = n
        self._lib = lib
        self._pt = np.zeros(64, np.int64)  # the opaque handle: 64 pointers
        self._a = np.ascontiguousarray(A.data, np.float64)
        self._ia = np.ascontiguousarray(A.indptr, np.int32)
        self._ja = np.ascontiguousarray(A.indices, np.int32)
        self._lock = threading.Lock()  # one handle: its solves must not interleave
        self._alive = False
        ip = np.zeros(64, np.int32)
        ip[0] = 1  # no solver defaults: all below are set
        ip[1] = 2  # METIS nested dissection
        ip[7] = 0  # iterative refinement only after perturbed pivots (two steps then)
        ip[9] = 8 if spd else 13  # perturb pivots below 1e-13 ||A|| (1e-8 for SPD)
        ip[10] = 0 if spd else 1  # scaling (nonsymmetric default)
        ip[12] = 0 if spd else 1  # weighted matching (nonsymmetric default)
        ip[17] = -1  # report nnz(L + U) in iparm(18)
        ip[34] = 1  # zero-based indices
        self._iparm = ip
        self._perm = np.zeros(n, np.int32)
        reuse = ordering is not None and ordering.perm is not None
        if reuse:
            self._perm[:] = ordering.perm
            ip[4] = 1  # the user's permutation
        elif ordering is not None:
            ip[4] = 2  # return the permutation computed
        self._alive = True
        self._call(11)
        if ordering is not None and not reuse:
            ordering.perm = self._perm.copy()
        ip[4] = 0
        self._call(22)
        self.perturbed = int(ip[13])
        self.nbytes = 1024 * (int(max(ip[15], 0)) + int(max(ip[16], 0)))
        self.fill = float(ip[17]) / max(nnz_full, 1)
        self.reused_ordering = reuse

    def _call(self, phase, b=None, x=None, nrhs=1):
        i32 = ctypes.c_int32
        err = i32(0)
        null = ctypes.c_void_p()
        self._lib.pardiso(
            self._pt.ctypes.data_as(ctypes.c_void_p),
            ctypes.byref(i32(1)),
            ctypes.byref(i32(1)),
            ctypes.byref(i32(self.MTYPE)),
            ctypes.byref(i32(phase)),
            ctypes.byref(i32(self.n)),
            self._a.ctypes.data_as(ctypes.c_void_p),
            self._ia.ctypes.data_as(ctypes.c_void_p),
            self._ja.ctypes.data_as(ctypes.c_void_p),
            self._perm.ctypes.data_as(ctypes.c_void_p),
            ctypes.byref(i32(nrhs)),
            self._iparm.ctypes.data_as(ctypes.c_void_p),
            ctypes.byref(i32(0)),
            null if b is None else b.ctypes.data_as(ctypes.c_void_p),
            null if x is None else x.ctypes.data_as(ctypes.c_void_p),
            ctypes.byref(err),
        )
        if err.value != 0:
            if phase in (11, 22, 12):
                self.close()
            raise PardisoError(
                f"PARDISO phase {phase} failed: error {err.value} "
                f"({_ERRORS.get(err.value, 'unknown')})"
            )

    def solve(self, b, transpose: bool = False) -> np.ndarray:
        """``A x = b`` (or ``A^T x = b``); ``b``: ``[n]`` or ``[n, r]``."""
        b = np.asarray(b, np.float64)
        cols = b.reshape(self.n, -1)
        nrhs = cols.shape[1]
        # PARDISO takes several right-hand sides column after column (Fortran order).
        bf = np.asfortranarray(cols)
        xf = np.zeros_like(bf, order="F")
        with self._lock:
            if not self._alive:
                raise PardisoError("PARDISO factor used after close()")
            self._iparm[11] = 2 if transpose else 0
            self._call(33, bf, xf, nrhs)
            self._iparm[11] = 0
        return np.ascontiguousarray(xf).reshape(b.shape)

    def close(self) -> None:
        """Free PARDISO's memory for this factor now (phase -1); idempotent."""
        if self._alive:
            self._alive = False
            i32 = ctypes.c_int32
            err = i32(0)
            null = ctypes.c_void_p()
            self._lib.pardiso(
                self._pt.ctypes.data_as(ctypes.c_void_p),
                ctypes.byref(i32(1)),
                ctypes.byref(i32(1)),
                ctypes.byref(i32(self.MTYPE)),
                ctypes.byref(i32(-1)),
                ctypes.byref(i32(self.n)),
                null,
                null,
                null,
                null,
                ctypes.byref(i32(1)),
                self._iparm.ctypes.data_as(ctypes.c_void_p),
                ctypes.byref(i32(0)),
                null,
                null,
                ctypes.byref(err),
            )

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 -- interpreter shutdown
            pass


PARDISO_CHECK_RTOL = 1e-10  # largest backward error accepted from a PARDISO factor


def checked_factor(
    A, ordering: Ordering | None = None, rtol: float | None = None, fallback: bool = True
):
    """A PARDISO factor of ``A`` that passed its checks, else a SuperLU factor.

    PARDISO does not pivot across supernodes: a pivot below ``1e-13 ||A||`` is perturbed
    instead, and the factor is then of a nearby matrix. Such a factor, or one whose normwise
    backward error on a random right-hand side exceeds ``rtol`` (``PARDISO_CHECK_RTOL``), is
    discarded and the matrix is factorised by SuperLU, which pivots. With ``fallback=False``
    None is returned instead: a caller on another thread than the factor cache's leaves the
    SuperLU factor to that thread (``_cache.py``).
    """
    from ._superlu import SuperLUFactor, backward_error

    rtol = PARDISO_CHECK_RTOL if rtol is None else rtol
    try:
        fac = PardisoFactor(A, ordering)
    except PardisoError as err:
        reason = str(err)
    else:
        b = np.random.default_rng(0).standard_normal(A.shape[0])
        eta = backward_error(A, fac.solve(b), b)
        if fac.perturbed <= PERTURBED_MAX and eta <= rtol:
            return fac
        reason = f"{fac.perturbed} perturbed pivots, backward error {eta:.1e}"
        fac.close()
    if not fallback:
        return None
    out = SuperLUFactor(A)
    out.fallback_reason = reason
    return out
