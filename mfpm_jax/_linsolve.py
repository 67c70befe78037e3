"""Differentiable sparse solves of K(theta) x = f(theta) with a host factorisation.

The solve is a ``lax.custom_linear_solve`` whose matvec is the JAX CSR product and whose
``solve`` / ``transpose_solve`` call scipy on the host through ``pure_callback``. JAX then
differentiates by the implicit-function theorem: tangents cost one more solve with the same
factorisation (forward mode), cotangents one transposed solve (reverse mode), and the two
compose, so Hessian-vector products work. The factorisation is cached by the bytes of the
matrix values, so the adjoint and tangent solves reuse the primal's LU.

Methods (``HostSolver``): ``"direct"``, SuperLU (``scipy.sparse.linalg.splu``);
``"iterative"``, GMRES preconditioned by SuperLU's incomplete LU; ``"block_jacobi"``, GMRES
preconditioned by exact SuperLU factors of the diagonal blocks of particle groups cut by
recursive coordinate bisection (non-overlapping additive Schwarz). All three transpose
cleanly. The automatic choice is direct up to ``DIRECT_MAX_DOFS`` unknowns in 2D (ILU-GMRES
beyond) and up to ``DIRECT_MAX_DOFS_3D`` in 3D (block Jacobi beyond), where LU fill grows much
faster. Factorisation + one solve on the Lame octant, k = 60 (``python benchmarks/probes.py
solver_3d``): SuperLU / ILU-GMRES / block Jacobi 1.0 / - / 0.96 s at 5.2k dofs, 3.8 / - / 1.7 s
at 7.3k, 5.5 / 6.9 / 2.1 s at 9.9k and 60 / 87 / 9.5 s at 30k dofs (fill 28x / 18x / 5.4x;
block Jacobi took 113 GMRES iterations there).
"""

from __future__ import annotations

import collections
import concurrent.futures
import functools
import hashlib
import itertools
import threading
import weakref

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ._assembly import Pattern, matvec

__all__ = ["HostSolver", "linear_solve", "DIRECT_MAX_DOFS", "DIRECT_MAX_DOFS_3D"]

# Above this many unknowns the automatic choice is ILU-preconditioned GMRES in 2D, and above
# DIRECT_MAX_DOFS_3D block-Jacobi GMRES in 3D (see the module docstring).
DIRECT_MAX_DOFS = 600_000
DIRECT_MAX_DOFS_3D = 6_000
BLOCK_PARTICLES = 1250  # particles per block-Jacobi group (fastest of 1.2k / 2.5k at Lame 30k)
# Factors kept beyond the newest, by their L + U size, over all solvers together: a sweep over
# sizes keeps each discretisation's solver alive (jitted closures hold it), and with a
# per-solver bound a Kirsch sweep was killed for memory at N = 128k.
CACHE_BYTES = 2 * 1024**3
# Resident bytes per L + U entry of a SuperLU factor, for that bound: the process grew by
# 1.6-1.9x the 12 B of a float64 value and an int32 index (Kirsch k = 21 at 32k direct: 0.92
# GB for 0.48 GB counted that way; Lame k = 60 at 3.3k direct 0.54 / 0.30 GB, at 10k block
# Jacobi 0.54 / 0.34 GB). Counted at 12 B, the factors kept under the bound took twice it.
FACTOR_BYTES_PER_ENTRY = 24
SPLU_CHECK_RTOL = 1e-10  # largest backward error of the fast SuperLU factor (_splu)
ROW_SPREAD_MAX = 10.0  # largest row-maximum ratio for that factor; else COLAMD (_splu)
_LU_THREAD = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="mfpm-lu")
_SOLVERS: weakref.WeakSet = weakref.WeakSet()
_TICK = itertools.count()  # global use order of cached factors


def _evict(limit: int, keep=None) -> None:
    """Drop the least recently used factors of all solvers until their bytes are <= limit
    (never ``keep = (solver, key)``). Runs on ``_LU_THREAD``, so SuperLU frees there."""
    while True:
        total, cands = 0, []
        for sol in list(_SOLVERS):
            with sol._lock:
                for key, e in sol._cache.items():
                    total += e[3]
                    if keep is None or keep[0] is not sol or keep[1] != key:
                        cands.append((sol._used.get(key, -1), id(sol), key, sol))
        if total <= limit or not cands:
            return
        _, _, key, sol = min(cands, key=lambda c: c[:2])
        with sol._lock:
            entry = sol._cache.pop(key)
            sol._used.pop(key, None)
            if sol._last is not None and sol._last[1][1] is entry[1]:
                sol._last = None
        del entry


class HostSolver:
    """Factorises CSR matrices of one pattern and caches the factors by value.

    Args:
        pattern: the fixed sparsity.
        method: ``"direct"``, ``"iterative"``, ``"block_jacobi"`` or ``"auto"`` (module
            docstring).
        dim: spatial dimension (for the automatic choice, and the dofs of a particle:
            unknowns are interleaved, dof = particle * dim + component).
        rtol: GMRES relative tolerance.
        cache_size: factorisations kept (least recently used dropped). A vmapped batch of
            distinct matrices needs one entry per member, or every step refactorises.
        points: ``[N, dim]`` positions, for the block-Jacobi groups (None: consecutive
            particles).
    """

    def __init__(self, pattern: Pattern, method: str = "auto", dim: int = 2, rtol=1e-12,
                 cache_size: int = 4, points=None):  # fmt: skip
        methods = ("auto", "direct", "iterative", "block_jacobi")
        if method not in methods:
            raise ValueError(f"solver: `method` = {method!r}; use one of {methods}.")
        if method == "auto":
            if dim < 3:
                method = "direct" if pattern.shape[0] <= DIRECT_MAX_DOFS else "iterative"
            else:
                method = "direct" if pattern.shape[0] <= DIRECT_MAX_DOFS_3D else "block_jacobi"
        self.pattern, self.method, self.rtol = pattern, method, rtol
        self.restart, self.maxiter = 200, 50  # GMRES: Krylov size, restarts
        self.groups = None
        if method == "block_jacobi":
            n = pattern.shape[0] // dim
            if points is None:
                points = np.arange(n, dtype=np.float64)[:, None]
            points = np.asarray(points, np.float64).reshape(n, -1)
            self.groups = [(g[:, None] * dim + np.arange(dim)).ravel()
                           for g in _bisect(points, np.arange(n), BLOCK_PARTICLES)]  # fmt: skip
        self.cache_size = int(cache_size)
        self._cache: collections.OrderedDict = collections.OrderedDict()
        self._lock = threading.Lock()
        self._last = None  # (data, entry, key) of the latest lookup: the per-step fast path
        self._used: dict = {}  # key -> global use tick (for the cross-solver byte bound)
        self.n_factorisations = 0
        _SOLVERS.add(self)

    def matrix(self, data) -> sp.csr_matrix:
        p = self.pattern
        return sp.csr_matrix((np.asarray(data, np.float64), p.indices, p.indptr), shape=p.shape)

    def factor(self, data):
        data = np.ascontiguousarray(np.asarray(data, np.float64))
        last = self._last
        # The dynamics solve K_BB with the same values every step: an exact comparison with
        # the last values (memory speed) replaces the blake2b hash of them (the 2D bar's
        # 250 kB of K_BB values at N = 1e5; its step went from 5.59 to 5.47 ms).
        if last is not None and last[0].shape == data.shape and np.array_equal(last[0], data):
            with self._lock:
                if last[2] in self._used:
                    self._used[last[2]] = next(_TICK)
            return last[1]
        # Drop this thread's reference now, while self._last still holds the factor: the LU
        # thread must be the one that frees it (see below).
        del last
        key = hashlib.blake2b(data.view(np.uint8), digest_size=16).digest()
        with self._lock:
            if key in self._cache:
                self._cache.move_to_end(key)
                self._used[key] = next(_TICK)
                entry = self._cache[key][:3]
                self._last = (data.copy(), entry, key)
                return entry
        if not np.all(np.isfinite(data)):
            raise FloatingPointError("the stiffness matrix has NaN or inf entries")
        # Factorise and evict on one long-lived thread. scipy's SuperLU tracks its
        # allocations per thread and leaks a factor freed on another thread than the one that
        # made it (scipy issue 15921): under jit the solves run on XLA's threads, and the
        # N = 1e5 Kirsch gradient benchmark grew by one ~3 GB factor per call until it was
        # killed at 24 GB. tests/test_statics.py::test_factors_are_freed_across_threads.
        return _LU_THREAD.submit(self._factor, data, key).result()

    def _factor(self, data, key):
        with self._lock:
            self._last = None  # it may hold a factor that is about to be evicted
            # Make room *before* factorising: the peak is the cached factors plus the new one.
            while len(self._cache) >= self.cache_size:
                self._used.pop(self._cache.popitem(last=False)[0], None)
        _evict(CACHE_BYTES)
        A = self.matrix(data)
        if self.method == "direct":
            try:
                fac = _splu(A)
            except RuntimeError as err:  # "Factor is exactly singular"
                raise np.linalg.LinAlgError(
                    f"the collocation matrix is singular ({err}); check that every boundary "
                    f"set has a condition that pins rigid motions (a Displacement or Symmetry)."
                ) from err
            entry = ("lu", fac, A, _factor_bytes(fac))
        elif self.method == "block_jacobi":
            fac = []
            for g in self.groups:
                try:
                    fac.append((g, _splu(A[g][:, g])))
                except RuntimeError as err:
                    raise np.linalg.LinAlgError(
                        f"a diagonal block of the collocation matrix is singular ({err}); "
                        f"use solver='direct' or 'iterative'."
                    ) from err
            entry = ("bj", fac, A, sum(_factor_bytes(f) for _, f in fac))
        else:
            fac = spla.spilu(A.tocsc(), drop_tol=1e-5, fill_factor=20)
            entry = ("ilu", fac, A, _factor_bytes(fac))
        self.n_factorisations += 1
        with self._lock:
            self._cache[key] = entry
            self._used[key] = next(_TICK)
            self._last = (data.copy(), entry[:3], key)
            # Bound by count and by bytes again (another thread may have added meanwhile).
            while len(self._cache) > self.cache_size:
                self._used.pop(self._cache.popitem(last=False)[0], None)
        _evict(CACHE_BYTES + entry[3], keep=(self, key))  # the others stay within the bound
        return entry[:3]

    def clear(self) -> None:
        """Free every cached factor now (on the LU thread, where SuperLU must free them).

        The discretisation keeps its solver, and jitted kernels keep the discretisation, so
        a script that moves on to another large problem calls this to release the old factors
        before the next one is built (the byte bound only evicts when a new factor is made).
        """

        def run():
            with self._lock:
                self._last = None
                self._cache.clear()
                self._used.clear()

        _LU_THREAD.submit(run).result()

    def _bytes(self) -> int:
        return sum(e[3] for e in self._cache.values())

    def solve(self, data, b, trans: bool = False) -> np.ndarray:
        """Solve ``K x = b`` (or ``K^T x = b``) on the host; ``b``: ``[ndof]`` or ``[ndof, r]``."""
        kind, fac, A = self.factor(data)
        b64 = np.asarray(b, np.float64)
        if kind == "lu":
            return fac.solve(b64, trans="T" if trans else "N")
        op = A.T.tocsr() if trans else A
        tr = "T" if trans else "N"
        if kind == "bj":
            precondition = functools.partial(_block_solve, fac, tr)
        else:
            precondition = functools.partial(fac.solve, trans=tr)
        M = spla.LinearOperator(op.shape, precondition, dtype=np.float64)
        cols = b64.reshape(b64.shape[0], -1)
        out = np.empty_like(cols)
        for j in range(cols.shape[1]):
            x, info = spla.gmres(op, cols[:, j], M=M, rtol=self.rtol, atol=0.0,
                                 restart=self.restart, maxiter=self.maxiter)  # fmt: skip
            if info != 0:
                res = np.linalg.norm(op @ x - cols[:, j]) / max(np.linalg.norm(cols[:, j]), 1e-300)
                raise RuntimeError(
                    f"GMRES ({self.method}) did not converge (info={info}, relative residual "
                    f"{res:.1e}); use solver='direct', another iterative solver, or a larger k."
                )
            out[:, j] = x
        return out.reshape(b64.shape)


def _factor_bytes(fac) -> int:
    return FACTOR_BYTES_PER_ENTRY * (fac.L.nnz + fac.U.nnz)


def _block_solve(fac, trans, v):
    """Block-Jacobi preconditioner: each group's dofs solved with its own diagonal block."""
    z = np.empty_like(v)
    for g, f in fac:
        z[g] = f.solve(v[g], trans=trans)
    return z


def _bisect(points, idx, size):
    """Recursive coordinate bisection of particles ``idx`` into groups of about ``size``:
    each cut halves the group count across the widest extent (compact, near-cubic groups)."""
    parts = -(-len(idx) // size)
    if parts <= 1:
        return [np.sort(idx)]
    x = points[idx]
    order = idx[np.argsort(x[:, np.argmax(np.ptp(x, axis=0))], kind="stable")]
    cut = len(order) * (parts // 2) // parts
    return _bisect(points, order[:cut], size) + _bisect(points, order[cut:], size)


def _splu(A: sp.csr_matrix):
    """SuperLU with a minimum-degree ordering of A + A^T and diagonal-preferring pivoting.

    MFPM's pattern is nearly symmetric (neighbour relations mostly are: 95-97 % on Kirsch),
    and this ordering fills less than the column ordering COLAMD: Kirsch k = 21, N = 16k and
    64k: fill 12.3x / 18.0x against 18.5x / 29.1x, factorisation 1.8x / 2.1x faster (Lame
    k = 60, N = 3.3k: 1.2x faster). Pivoting only below 0.1 of the column maximum can be less
    stable, so the factor is checked on a random right-hand side and redone with COLAMD and
    partial pivoting if its normwise backward error |Ax - b| / (|A| |x| + |b|) (infinity
    norms) is above ``SPLU_CHECK_RTOL``. Measured on the Kirsch and Lame matrices, raw and
    row-equilibrated: 4e-17 to 4e-16 with either ordering.

    Diagonal pivoting needs comparable rows: on the raw Kirsch matrix (value rows ~1, Navier
    rows ~E/h^2) it departed from the ordering and took 47 s against COLAMD's 3.1 s at
    N = 16k (fill 75x). The callers pass row-equilibrated matrices (solve_static and the
    K_BB of the dynamics); a matrix whose row maxima spread by more than ``ROW_SPREAD_MAX``
    goes straight to COLAMD. All figures: ``python benchmarks/probes.py splu_ordering``.
    """
    Ac = A.tocsc()
    row_max = abs(A).max(axis=1).toarray().ravel()
    if not row_max.max() <= ROW_SPREAD_MAX * row_max.min():
        return spla.splu(Ac, permc_spec="COLAMD")
    fac = spla.splu(Ac, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.1,
                    options={"SymmetricMode": True})  # fmt: skip
    b = np.random.default_rng(0).standard_normal(A.shape[0])
    x = fac.solve(b)
    norm_A = spla.norm(A, np.inf)
    eta = np.abs(A @ x - b).max() / (norm_A * np.abs(x).max() + np.abs(b).max())
    if not eta <= SPLU_CHECK_RTOL:
        del fac
        fac = spla.splu(Ac, permc_spec="COLAMD")
    return fac


def _callback(host: HostSolver, data, b, trans: bool):
    def run(d, bb):
        return host.solve(d, bb, trans).astype(bb.dtype)

    return jax.pure_callback(
        run, jax.ShapeDtypeStruct(b.shape, b.dtype), data, b, vmap_method="sequential"
    )


def linear_solve(host: HostSolver, data, b, pattern: Pattern | None = None):
    """``x = K(data)^{-1} b``, differentiable in ``data`` and ``b`` (all modes, vmap).

    ``pattern``: the JAX matvec's pattern, if its index arrays are traced (default
    ``host.pattern``); the host solve always uses ``host.pattern``.
    """
    pattern = host.pattern if pattern is None else pattern
    data = jnp.asarray(data)
    b = jnp.asarray(b, data.dtype)
    return jax.lax.custom_linear_solve(
        lambda v: matvec(pattern, data, v),
        b,
        solve=lambda _, r: _callback(host, data, r, False),
        transpose_solve=lambda _, r: _callback(host, data, r, True),
    )
