"""MKL PARDISO through a thin ctypes binding of ``libmkl_rt`` (the ``mkl`` wheel).

Why a binding of our own rather than ``pypardiso``: the project needs a factor that is kept
and solved with both ``A`` and ``A^T`` (adjoints), and a fill-reducing ordering computed once
per sparsity pattern. pypardiso's ``solve`` re-runs the whole analysis + factorisation unless
its private state happens to match, resets ``iparm(12)`` (the transposed-solve switch) on every
call, and silently solves the transposed system when given a CSC matrix. Here each factor owns
its PARDISO handle (64 pointers) and frees it explicitly (phase -1), CSR is passed as PARDISO
expects it (zero-based, ``iparm(35) = 1``), and ``iparm(12) = 2`` selects ``A^T x = b`` on the
same factor.

The analysis: the first factor of a pattern runs METIS (``iparm(2) = 2``) and the symbolic
analysis (phase 11) on a handle that its :class:`Ordering` then shares. Later factors of the same
pattern with other values (a new material, a Newton or optimiser step) run only the numeric
factorisation (phase 22) on that handle, each in a numeric slot of its own (``mnum``, up to
``MAXFCT`` factors alive at once), and free just their slot (phase 0); the handle goes (phase -1)
with the last factor once the ordering has let it go. The scaling and matching of the analysis
were computed from the first values: a later factor with perturbed pivots is redone with an
analysis of its own values (on a handle of its own, with the kept permutation,
``iparm(5) = 1``), and :func:`checked_factor`'s checks apply to every factor either way.

Mixed precision (``single=True``): the LU is computed and stored in float32 (``iparm(28) = 1``),
which takes 0.55-0.6x the time and 0.65x the memory of the float64 factor on the project's 2D
and 3D matrices, and every solve is refined in float64 (residual ``b - A x`` with the float64
``A``, correction by the float32 factor) until the normwise backward error is at float64's
level (``REFINE_ETA``). Each refinement step gains about ``cond(A) * 2^-24``; where a step gains
less than ``REFINE_GAIN`` the matrix is too ill-conditioned for it, and the factor redoes itself
in float64 (``precision`` then says so) and solves again, so a solve's answer is a float64
solve's either way (benchmarks/README.md, "Mixed-precision factors").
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
import scipy.sparse.linalg as spla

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
REFINE_ETA = 1e-15  # backward error a mixed-precision solve refines to (its floor: ~1e-16)
REFINE_GAIN = 0.1  # least reduction of the backward error per refinement step
REFINE_MAX = 8  # refinement steps before a mixed-precision factor redoes itself in float64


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


MAXFCT = 8  # numeric factors one analysis (one PARDISO handle) holds at once


class _Handle:
    """One PARDISO handle: a pattern's symbolic analysis and its numeric factors (slots 1 to
    ``MAXFCT``). Every call on it holds its lock: PARDISO's calls on one handle must not
    interleave, whichever factor makes them."""

    def __init__(self, lib, mtype: int, n: int, ia, ja, iparm):
        self.lib, self.mtype, self.n = lib, mtype, n
        self.ia, self.ja = ia, ja
        self.iparm = iparm.copy()  # the analysis' settings, for the factors that join it
        self.pt = np.zeros(64, np.int64)  # the opaque handle: 64 pointers
        # Reentrant: a factor of this handle garbage-collected on a thread that holds the lock
        # releases its slot between that thread's calls instead of deadlocking.
        self.lock = threading.RLock()
        self.free = list(range(MAXFCT, 0, -1))  # pop() gives slot 1 first
        self.live = 0  # slots holding a factor
        self.offered = False  # an Ordering hands it to new factors of the pattern
        self.alive = True  # until phase -1
        self.threads = max_threads()  # MKL's threads for this thread's calls: the analysis' own

    def call(self, phase, mnum, a, perm, iparm, b=None, x=None, nrhs=1):
        i32 = ctypes.c_int32
        err = i32(0)
        null = ctypes.c_void_p()
        ptr = lambda v: null if v is None else v.ctypes.data_as(ctypes.c_void_p)
        self.lib.pardiso(
            ptr(self.pt),
            ctypes.byref(i32(MAXFCT)),
            ctypes.byref(i32(mnum)),
            ctypes.byref(i32(self.mtype)),
            ctypes.byref(i32(phase)),
            ctypes.byref(i32(self.n)),
            ptr(a),
            ptr(self.ia),
            ptr(self.ja),
            ptr(perm),
            ctypes.byref(i32(nrhs)),
            ptr(iparm),
            ctypes.byref(i32(0)),
            ptr(b),
            ptr(x),
            ctypes.byref(err),
        )
        return err.value

    def take(self) -> int | None:
        """A free numeric slot, or None when all ``MAXFCT`` hold factors."""
        with self.lock:
            if not self.alive or not self.free:
                return None
            self.live += 1
            return self.free.pop()

    def release(self, mnum: int) -> None:
        """Free slot ``mnum``'s factor (phase 0), and the handle with its last factor once no
        ordering offers it."""
        with self.lock:
            if not self.alive:
                return
            self.call(0, mnum, None, None, self.iparm.copy())
            self.live -= 1
            self.free.append(mnum)
            if self.live == 0 and not self.offered:
                self._free_all()

    def withdraw(self) -> None:
        """No new factors join; the handle goes with its last factor (now, if none is left)."""
        with self.lock:
            self.offered = False
            if self.alive and self.live == 0:
                self._free_all()

    def _free_all(self):
        self.alive = False
        self.call(-1, 1, None, None, self.iparm.copy())


class Ordering:
    """One sparsity pattern's fill-reducing permutation and its shared PARDISO analysis
    (module docstring), made by the pattern's first factor."""

    def __init__(self):
        self.perm: np.ndarray | None = None
        self.handle: _Handle | None = None
        self.lock = threading.Lock()

    def offer(self, handle: _Handle) -> None:
        with self.lock:
            old, self.handle = self.handle, handle
            handle.offered = True
        if old is not None:
            old.withdraw()

    def drop_analysis(self) -> None:
        """Let the shared analysis go (with its last factor); the permutation stays."""
        with self.lock:
            h, self.handle = self.handle, None
        if h is not None:
            h.withdraw()

    def __del__(self):
        try:
            self.drop_analysis()
        except Exception:  # noqa: BLE001 -- interpreter shutdown
            pass


class PardisoFactor:
    """LU factor of a real nonsymmetric CSR matrix (``mtype = 11``) held by PARDISO, or
    with ``spd=True`` the Cholesky factor of a symmetric positive definite one (``mtype = 2``;
    only the upper triangle is passed).

    Attributes:
        nbytes: PARDISO's own count of the factor memory (``iparm(16) + iparm(17)``, in kB).
        perturbed: pivots PARDISO perturbed (``iparm(14)``): nonzero means the factor is of
            a nearby matrix and the caller must check the solution.
        fill: nnz(L + U) / nnz(A).
        reused_ordering: the permutation came from ``ordering`` (not computed here).
        reused_analysis: only the numeric factorisation ran, on ``ordering``'s analysis.
        precision: ``"double"``, ``"mixed"`` for a float32 factor whose solves are refined
            in float64 (``single=True``; module docstring), or ``"single"`` for a float32
            factor whose solves are not (``single=True, refine=False``: a preconditioner's
            blocks, where GMRES does the refining).
        refinements: refinement steps the last solve took (0 for a float64 factor).
        refine_failed: a mixed-precision factor whose refinement stalled, now float64.

    ``copy=False`` lets a mixed-precision factor keep ``A`` itself (a float64, canonical CSR
    that outlives the factor) for its refinement instead of a copy; PARDISO itself always
    gets arrays of the factor's own.
    """

    def __init__(
        self,
        A,
        ordering: Ordering | None = None,
        spd: bool = False,
        single: bool = False,
        refine: bool = True,
        copy: bool = True,
    ):
        lib = _load()
        if lib is None:
            raise PardisoError(_LOAD_ERROR)
        self.MTYPE = 2 if spd else 11
        self._nnz_full = A.nnz
        precision = ("mixed" if refine else "single") if single else "double"
        self.precision, self.refinements, self._spd = precision, 0, spd
        self.refine_failed = False
        self._swap = threading.RLock()  # a mixed factor's solves and its switch to float64
        full = A.tocsr()
        # float64 PARDISO reads A.data in place: only the float32 factor's refinement may
        # keep the caller's matrix (its PARDISO values are a float32 copy)
        keep = not copy and single and refine and not spd
        A = (sp.triu(full, format="csr") if spd else full).astype(np.float64, copy=not keep)
        A.sort_indices()
        if precision == "mixed":  # the float64 matrix the solves are refined with (all of it)
            self._A = full.astype(np.float64, copy=True) if spd else A
            self._norms = (spla.norm(self._A, np.inf), spla.norm(self._A, 1))  # |A|, |A^T|
        n = A.shape[0]
        self.n = n
        self._a = np.ascontiguousarray(A.data, np.float32 if single else np.float64)
        own = np.array if keep else np.ascontiguousarray  # PARDISO's arrays, not the caller's
        ia, ja = own(A.indptr, np.int32), own(A.indices, np.int32)
        self._handle, self._mnum = None, 0
        self.reused_analysis = False
        shared = None if ordering is None else ordering.handle
        # PARDISO's numeric phase on an analysis made with more MKL threads than it now has
        # (a caller's threadpool limit, say) crashes the process: analyse afresh instead.
        if (
            shared is not None
            and shared.mtype == self.MTYPE
            and shared.n == n
            and shared.iparm[27] == int(single)
            and shared.threads == max_threads()
        ):
            same = np.array_equal(shared.ia, ia) and np.array_equal(shared.ja, ja)
            try:
                if same and self._numeric_on(shared) and self.perturbed == 0:
                    self.reused_analysis = self.reused_ordering = True
                    return
            except PardisoError:
                pass  # the first values' scaling and matching failed these: analyse afresh
            self.close()  # a pattern of its own, a full handle, or perturbed pivots: afresh
        ip = np.zeros(64, np.int32)
        ip[0] = 1  # no solver defaults: all below are set
        ip[1] = 2  # METIS nested dissection
        ip[7] = 0  # iterative refinement only after perturbed pivots (two steps then)
        ip[9] = 8 if spd else 13  # perturb pivots below 1e-13 ||A|| (1e-8 for SPD)
        ip[10] = 0 if spd else 1  # scaling (nonsymmetric default)
        ip[12] = 0 if spd else 1  # weighted matching (nonsymmetric default)
        ip[17] = -1  # report nnz(L + U) in iparm(18)
        ip[27] = int(single)  # the factor in float32
        ip[34] = 1  # zero-based indices
        self._perm = np.zeros(n, np.int32)
        reuse = ordering is not None and ordering.perm is not None
        if reuse:
            self._perm[:] = ordering.perm
            ip[4] = 1  # the user's permutation
        elif ordering is not None:
            ip[4] = 2  # return the permutation computed
        handle = _Handle(lib, self.MTYPE, n, ia, ja, ip)
        self._handle, self._mnum, self._iparm = handle, handle.take(), ip
        self._check(handle.call(11, self._mnum, self._a, self._perm, ip), 11)
        if ordering is not None and not reuse:
            ordering.perm = self._perm.copy()
        ip[4] = 0
        handle.iparm = ip.copy()
        self._check(handle.call(22, self._mnum, self._a, self._perm, ip), 22)
        self._factored(ip)
        self.reused_ordering = reuse
        if ordering is not None and self.perturbed == 0:
            ordering.offer(handle)  # later factors of the pattern share this analysis

    def _numeric_on(self, handle: _Handle) -> bool:
        """Phase 22 of these values in a free slot of ``handle``; False if none is free."""
        mnum = handle.take()
        if mnum is None:
            return False
        self._handle, self._mnum = handle, mnum
        self._iparm, self._perm = handle.iparm.copy(), None
        with handle.lock:
            err = handle.call(22, mnum, self._a, None, self._iparm)
        self._check(err, 22)
        self._factored(self._iparm)
        return True

    def _factored(self, ip):
        self.perturbed = int(ip[13])
        self.nbytes = 1024 * (int(max(ip[15], 0)) + int(max(ip[16], 0)))
        if self.precision == "mixed":  # and the float64 matrix kept for the refinement
            A = self._A
            self.nbytes += A.data.nbytes + A.indices.nbytes + A.indptr.nbytes
        self.fill = float(ip[17]) / max(self._nnz_full, 1)

    def _check(self, err: int, phase: int) -> None:
        if err != 0:
            self.close()
            raise PardisoError(
                f"PARDISO phase {phase} failed: error {err} ({_ERRORS.get(err, 'unknown')})"
            )

    def solve(self, b, transpose: bool = False) -> np.ndarray:
        """``A x = b`` (or ``A^T x = b``); ``b``: ``[n]`` or ``[n, r]``."""
        b = np.asarray(b, np.float64)
        if self.precision == "single":
            return self._scaled(b, transpose)
        if self.precision != "mixed" or not np.isfinite(b).all():
            return self._solve(b, transpose)  # a non-finite b: its NaNs, not a float64 factor
        with self._swap:
            if self.precision == "mixed":
                x = self._refined(b, transpose)
                if x is not None:
                    return x
                self._to_double()  # too ill-conditioned for a float32 factor
        return self._solve(b, transpose)

    def _solve(self, b, transpose):
        """One PARDISO solve (phase 33) in the factor's precision."""
        cols = b.reshape(self.n, -1)
        nrhs = cols.shape[1]
        # PARDISO takes several right-hand sides column after column (Fortran order).
        bf = np.asfortranarray(cols, self._a.dtype)
        xf = np.zeros_like(bf, order="F")
        h = self._handle
        if h is None:
            raise PardisoError("PARDISO factor used after close()")
        with h.lock:
            if self._handle is None:
                raise PardisoError("PARDISO factor used after close()")
            self._iparm[11] = 2 if transpose else 0
            err = h.call(33, self._mnum, self._a, self._perm, self._iparm, bf, xf, nrhs)
            self._iparm[11] = 0
        if err != 0:
            raise PardisoError(f"PARDISO phase 33 failed: error {err} ({_ERRORS.get(err, '')})")
        return np.ascontiguousarray(xf, np.float64).reshape(b.shape)

    def _refined(self, b, transpose):
        """The float32 factor's solve refined in float64 to ``REFINE_ETA``, or None when a
        step gains less than ``REFINE_GAIN`` (or ``REFINE_MAX`` steps do not get there)."""
        from ._superlu import backward_error  # lazily: fem_kirsch.py loads this file alone

        A, norm = (self._A.T, self._norms[1]) if transpose else (self._A, self._norms[0])
        x = self._scaled(b, transpose)
        prev = np.inf
        for step in range(REFINE_MAX + 1):
            r = b - A @ x
            worst = backward_error(A, x, b, r, norm)
            if worst <= REFINE_ETA:
                self.refinements = step
                return x
            if step == REFINE_MAX or not worst <= REFINE_GAIN * prev:  # NaN: not <=
                return None
            prev = worst
            x = x + self._scaled(r, transpose)

    def _scaled(self, b, transpose):
        """A float32 factor's solve of ``b`` scaled column by column to at most 1 in
        magnitude, so that float32 neither overflows nor underflows."""
        s = np.abs(b).max(axis=0)
        s = np.where((s > 0) & np.isfinite(s), s, 1.0)
        return self._solve(b / s, transpose) * s

    def _to_double(self):
        """Replace the float32 factor by a float64 one (a pattern's analysis of its own)."""
        A = self._A
        self.close()
        double = PardisoFactor(A, spd=self._spd)
        self._a, self._perm, self._iparm = double._a, double._perm, double._iparm
        self._handle, self._mnum = double._handle, double._mnum
        double._handle = None  # the handle is now this factor's
        self.perturbed, self.nbytes, self.fill = double.perturbed, double.nbytes, double.fill
        self.precision, self.refinements, self._A = "double", 0, None
        self.refine_failed = True

    def close(self) -> None:
        """Free this factor's memory in PARDISO now (its slot; the handle with its last
        factor); idempotent."""
        h, self._handle = getattr(self, "_handle", None), None
        if h is not None:
            h.release(self._mnum)

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 -- interpreter shutdown
            pass


PARDISO_CHECK_RTOL = 1e-10  # largest backward error accepted from a PARDISO factor
# ... from a float32 factor's unrefined solves (precision "single"): float32's rounding
# (6e-8) times a margin (benchmarks/README.md, "Float32 block factors").
PARDISO_CHECK_RTOL_SINGLE = 1e-5


def checked_factor(
    A,
    ordering: Ordering | None = None,
    rtol: float | None = None,
    fallback: bool = True,
    single: bool = False,
    refine: bool = True,
    copy: bool = True,
    b=None,
    transpose: bool = False,
    solution: list | None = None,
):
    """A PARDISO factor of ``A`` that passed its checks, else a SuperLU factor.

    PARDISO does not pivot across supernodes: a pivot below ``1e-13 ||A||`` is perturbed
    instead, and the factor is then of a nearby matrix. Such a factor, or one whose normwise
    backward error on a random right-hand side exceeds ``rtol`` (``PARDISO_CHECK_RTOL``), is
    discarded and the matrix is factorised by SuperLU, which pivots. With ``fallback=False``
    None is returned instead: a caller on another thread than the factor cache's leaves the
    SuperLU factor to that thread (``_cache.py``). ``single=True`` makes a mixed-precision
    factor (:class:`PardisoFactor`); the check's solve is then a refined one, and it redoes
    the factor in float64 if the refinement does not converge. With ``refine=False`` as well
    the factor's solves stay float32 (a preconditioner's), checked against
    ``PARDISO_CHECK_RTOL_SINGLE``. ``copy``: as :class:`PardisoFactor`'s.

    ``b`` (with ``transpose``): the right-hand side the caller solves first. A mixed factor's
    check solves it instead of a random one and appends its solution to ``solution``, so that
    the caller's first solve is the check's: every later solve of a mixed factor checks itself
    (its refinement reaches ``REFINE_ETA`` or the factor redoes itself in float64). A float64
    factor's later solves check nothing, so it keeps the random check, as does a ``b`` that
    is zero or not finite.
    """
    from ._superlu import SuperLUFactor, backward_error

    if rtol is None:
        rtol = PARDISO_CHECK_RTOL if refine or not single else PARDISO_CHECK_RTOL_SINGLE
    try:
        fac = PardisoFactor(A, ordering, single=single, refine=refine, copy=copy)
    except PardisoError as err:
        reason = str(err)
    else:
        own = b is not None and fac.precision == "mixed" and np.all(np.isfinite(b)) and np.any(b)
        if not own:
            b, transpose = np.random.default_rng(0).standard_normal(A.shape[0]), False
        x = fac.solve(b, transpose)
        eta = backward_error(A.T if transpose else A, x, b)
        if fac.perturbed <= PERTURBED_MAX and eta <= rtol:
            if own and solution is not None:
                solution.append(x)
            return fac
        reason = f"{fac.perturbed} perturbed pivots, backward error {eta:.1e}"
        fac.close()
    if not fallback:
        return None
    out = SuperLUFactor(A)
    out.fallback_reason = reason
    return out
