"""Exact static condensation of the boundary rows (paper eqs. 15-17), without forming K~.

Split dofs and rows into interior (I, Navier rows) and boundary (B, BC rows):

    [K_II K_IB] [s_I]   [rho s_I'' - b_I]
    [K_BI K_BB] [s_B] = [      g        ]

so s_B = K_BB^{-1} (g - K_BI s_I) and rho s_I'' = K~ s_I + K_IB K_BB^{-1} g + b_I with
K~ = K_II - K_IB K_BB^{-1} K_BI. K~ is never formed: each step applies K_BI, one K_BB solve,
and the interior force K_II s_I + K_IB s_B. That force is applied matrix-free in particle blocks:
one gather of each neighbour's displacement vector (one int32 index per neighbour, not one per
matrix entry) contracted with the ``[nI, dim, W dim]`` Navier blocks built once per operator.
On 2 CPU cores it is 2.3-2.5x faster than the per-dof padded-row (ELL) product it replaced,
and on par with a scipy CSR product (2D bar N = 1e5, 3D bar N = 2e4;
``python benchmarks/probes.py force_layout``). The K_BB solve is

* skipped when every boundary row is a value row on the particle's own dofs (pure
  displacement / symmetry-normal boundaries): K_BB is block diagonal and its dim x dim blocks are
  inverted once, in JAX, so the per-step cost is a batched tiny matvec;
* a dense inverse of K_BB, built in JAX once per operator, when K_BB is small
  (``nB <= DENSE_BB_MAX``): its per-step matvec is cheaper than a host round trip and a
  sparse triangular solve up to about 2 000 rows, and it vmaps and differentiates natively;
* otherwise a sparse LU of K_BB on the host, reused every step (``pure_callback``; exact to
  round-off and transposable for gradients). K_BB has O(N^(1/2)) rows in 2D and O(N^(2/3)) in
  3D, so its solve stays a small part of a step;
* or, on request (``boundary_solver="gmres"``), restarted GMRES on the device with the
  particle-block Jacobi preconditioner (the inverses of K_BB's ``dim x dim`` diagonal blocks),
  to a relative residual of ``GMRES_RTOL`` times the unit round-off, warm-started from the
  previous step's boundary values where the scheme keeps them. No host call and no
  ``nB^2`` array: it is the recovery for accelerators and for boundaries too large for a dense
  inverse. Gradients go through ``custom_linear_solve`` (a transposed GMRES). A solve whose
  relative residual stays above the square root of the round-off returns NaN, which the step's
  blow-up check reports as a non-finite state. On one CPU it is slower than the host LU
  (benchmarks/README.md, "Boundary recovery: dense inverse, host LU, device GMRES").

``boundary_method`` resolves a requested ``boundary_solver`` (``BOUNDARY_SOLVERS``) to the
method a structure uses: ``"block"``, ``"dense"``, ``"host"`` or ``"gmres"``.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ._assembly import Pattern, boundary_sources, matrix_values, navier_block, value_blocks
from ._checks import eager
from ._discretize import Structure
from ._linsolve import HostSolver, linear_solve

__all__ = [
    "Blocks",
    "blocks",
    "condensed_operator",
    "condensed_arrays",
    "condensed_apply",
    "navier_blocks",
    "boundary_method",
    "check_boundary_solver",
    "BOUNDARY_SOLVERS",
    "DENSE_BB_MAX",
]

# Largest K_BB (rows) inverted densely by default; above it the host sparse LU is used per
# step. The crossover of the two per-step costs is near 2 000 rows on the 2D traction bar
# (benchmarks/README.md, "Boundary recovery"); the inverse is 18 MB at this bound.
DENSE_BB_MAX = 1500
# The condensed force by row blocks (condensed_apply's ``blocked``): interior particles per
# block (of 2k / 8k / 32k on the 2D bar at 1e6, 2k was slowest), and the
# largest gathered temporary kept in one pass. glibc maps allocations above 32 MiB afresh on
# every call (its largest dynamic mmap threshold); below it the buffer is reused, and blocks
# made the 2D bar's matvec at 1e5 (a 17 MB temporary) slower, not faster
# (benchmarks/README.md, "The condensed force by row blocks").
FORCE_BLOCK_ROWS = 8192
FORCE_ONE_PASS_BYTES = 32 * 2**20
BOUNDARY_SOLVERS = ("auto", "dense", "host", "gmres")
# GMRES on K_BB: Krylov basis size and restarts (the 2D bar's K_BB needs 17-22 iterations
# at any N with the particle-block Jacobi preconditioner) and the target relative residual
# in units of the dtype's round-off.
GMRES_RESTART = 30
GMRES_MAXITER = 5
GMRES_RTOL = 10.0


def check_boundary_solver(requested, caller: str) -> None:
    """``ValueError`` naming ``caller`` unless ``requested`` is one of ``BOUNDARY_SOLVERS``."""
    if requested not in BOUNDARY_SOLVERS:
        raise ValueError(
            f'{caller}: `boundary_solver` = {requested!r}; use one of {BOUNDARY_SOLVERS} ("auto" '
            "picks a dense inverse for small boundaries and the host sparse LU above)."
        )


def boundary_method(structure: Structure, requested: str = "auto") -> str:
    """The K_BB recovery a structure uses for ``boundary_solver=requested``:
    ``"block"`` (K_BB block-local: per-particle inverses, whatever was requested),
    ``"dense"``, ``"host"`` or ``"gmres"``; ``"auto"`` is ``"dense"`` up to
    ``DENSE_BB_MAX`` boundary rows and ``"host"`` above."""
    bl = blocks(structure)
    if requested == "block" and bl.block_local:  # already resolved
        return "block"
    check_boundary_solver(requested, "boundary_method")
    if bl.block_local:
        return "block"
    if requested == "auto":
        return "dense" if len(bl.B) <= DENSE_BB_MAX else "host"
    return requested


def _sub_pattern(rows_local, cols_local, n_rows, n_cols) -> Pattern:
    counts = np.bincount(rows_local, minlength=n_rows)
    indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    e = np.zeros(0, np.int64)
    return Pattern(
        (n_rows, n_cols),
        indptr,
        cols_local.astype(np.int64),
        rows_local.astype(np.int64),
        e,
        e,
        e,
        e,
    )


@dataclasses.dataclass(frozen=True, eq=False)
class Blocks:
    """Host index maps from the CSR data of K into its boundary-row blocks K_BI and K_BB,
    and the particle-block gather of the interior rows.

    Attributes:
        I, B: ``[nI]``, ``[nB]`` interior and boundary dofs (rows = dofs).
        pos: ``"BI"``/``"BB"`` -> ``[nnz_block]`` positions in the CSR data.
        rows, cols: ``"BI"``/``"BB"`` -> local row / column indices.
        block_local: K_BB couples only dofs of the same particle.
        bb_block: ``(particle_index, c, e)`` of each K_BB entry for the block inverse.
        n_bp: number of boundary particles.
        ell: ``{"BI": (pos, col)}`` padded-row layout of K_BI.
        nav_idx: ``[nI_particles, W]`` int32 neighbours of each interior particle, as rows of
            ``concatenate([s_I, s_B]).reshape(-1, dim)``; W is the largest interior neighbour
            count (boundary rows may have more neighbours, and their padding is dropped).
        nav_valid: ``[nI_particles, W]`` whether each slot is a real neighbour. The slots are
            the first W of the neighbour table, which is padded at the end.
    """

    I: np.ndarray
    B: np.ndarray
    pos: dict
    rows: dict
    cols: dict
    block_local: bool
    bb_block: tuple
    n_bp: int
    ell: dict
    nav_idx: np.ndarray
    nav_valid: np.ndarray


@functools.lru_cache(maxsize=8)
def blocks(structure: Structure) -> Blocks:
    dim, n = structure.dim, structure.n
    p = structure.pattern
    is_b = np.zeros(n * dim, bool)
    bparts = np.setdiff1d(np.arange(n), structure.plan.interior)
    is_b[(bparts[:, None] * dim + np.arange(dim)).ravel()] = True
    I, B = np.flatnonzero(~is_b), np.flatnonzero(is_b)
    loc = np.empty(n * dim, np.int64)
    loc[I], loc[B] = np.arange(len(I)), np.arange(len(B))
    r, c = p.row_ids, p.indices
    pos, rows, cols = {}, {}, {}
    # Boundary rows only: the interior rows are applied from the Navier blocks, and their index
    # maps would be three nnz-long int64 arrays (about 0.9 GB at the 2D bar's N = 1e6).
    row_b = is_b[r]
    for name, cb in (("BI", False), ("BB", True)):
        sel = np.flatnonzero(row_b & (is_b[c] == cb))
        pos[name], rows[name], cols[name] = sel, loc[r[sel]], loc[c[sel]]
    rb_, cb_ = r[pos["BB"]], c[pos["BB"]]
    block_local = bool(np.all(rb_ // dim == cb_ // dim))
    bpart_loc = np.searchsorted(bparts, rb_ // dim)
    ell = {"BI": _ell(rows["BI"], cols["BI"], len(B))}
    # Interior particles come first in I (particle-major, ascending), boundary ones in B.
    interior = structure.plan.interior
    row_of = np.empty(n, np.int64)
    row_of[interior] = np.arange(len(interior))
    row_of[bparts] = len(interior) + np.arange(len(bparts))
    mask = structure.mask[interior]
    width = max(int(mask.sum(axis=1).max(initial=0)), 1)
    if np.any(mask[:, width:]):
        raise RuntimeError("internal: the neighbour table must be padded at the end of rows")
    nav_idx = row_of[structure.neighbours[interior, :width]].astype(np.int32)
    return Blocks(
        I,
        B,
        pos,
        rows,
        cols,
        block_local,
        (bpart_loc, rb_ % dim, cb_ % dim),
        len(bparts),
        ell,
        nav_idx,
        mask[:, :width],
    )


@functools.lru_cache(maxsize=8)
def bb_host_solver(structure: Structure) -> HostSolver:
    """The host LU of a general K_BB (its pattern; factors cached by values)."""
    bl = blocks(structure)
    nB = len(bl.B)
    sub = _sub_pattern(bl.rows["BB"], bl.cols["BB"], nB, nB)
    # K_BB is small (boundary rows only); keep enough LUs for a vmapped batch of materials
    solver = HostSolver(sub, "direct", structure.dim, cache_size=256)
    # Its solves repeat every step from XLA's callback thread: one MKL thread is faster there
    # (benchmarks/README.md, "Boundary recovery").
    solver.solve_threads = 1
    solver.mixed = False  # one factor, a solve per step: a float32 factor's refinement costs
    return solver


@functools.lru_cache(maxsize=8)
def bb_gmres_tables(structure: Structure):
    """``(ell, diag)``: the padded-row layout ``(pos, col)`` of K_BB, and the K_BB entries on
    each boundary particle's own dofs as ``(entry, particle, c, e)`` for the block Jacobi."""
    bl = blocks(structure)
    dim = structure.dim
    ell = _ell(bl.rows["BB"], bl.cols["BB"], len(bl.B))
    pb, cc, ee = bl.bb_block
    rb, cb = bl.B[bl.rows["BB"]], bl.B[bl.cols["BB"]]
    same = np.flatnonzero(rb // dim == cb // dim)
    return ell, (same, pb[same], cc[same], ee[same])


def gmres_bb(vals, cols, jac, r, guess=None):
    """``K_BB^{-1} r`` by preconditioned restarted GMRES (JAX; ``custom_linear_solve`` for
    gradients). ``vals``/``cols``: K_BB's padded rows; ``jac``: ``[n_bp, dim, dim]`` inverses
    of its particle diagonal blocks; ``guess``: an initial iterate (not differentiated)."""
    dim = jac.shape[-1]
    eps = float(jnp.finfo(r.dtype).eps)
    jac_t = jnp.swapaxes(jac, -1, -2)
    x0 = None if guess is None else jax.lax.stop_gradient(guess)

    def matvec(x):
        return _ell_matvec(vals, cols, x)

    def run(mv, b, blocks_, start):
        def prec(v):
            return jnp.einsum("pce,pe->pc", blocks_, v.reshape(-1, dim)).reshape(-1)

        x, _ = jax.scipy.sparse.linalg.gmres(
            mv,
            b,
            x0=start,
            tol=GMRES_RTOL * eps,
            atol=0.0,
            restart=GMRES_RESTART,
            maxiter=GMRES_MAXITER,
            M=prec,
            solve_method="incremental",
        )
        bad = jnp.linalg.norm(mv(x) - b) > np.sqrt(eps) * jnp.linalg.norm(b)
        return jnp.where(bad, jnp.nan, x)

    return jax.lax.custom_linear_solve(
        matvec,
        r,
        solve=lambda mv, b: run(mv, b, jac, x0),
        transpose_solve=lambda mv, b: run(mv, b, jac_t, None),
    )


def _ell(rows, cols, n_rows):
    """Padded-row (ELL) layout of a COO block: gathers instead of scatter-adds per step."""
    counts = np.bincount(rows, minlength=n_rows)
    width = max(int(counts.max(initial=0)), 1)
    order = np.argsort(rows, kind="stable")
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(len(rows)) - start[rows[order]]
    pos = np.full((n_rows, width), len(rows), np.int64)  # sentinel -> an appended zero
    col = np.zeros((n_rows, width), np.int32)  # int32 halves the index bytes a step reads
    pos[rows[order], slot] = order
    col[rows[order], slot] = cols[order]
    return pos, col


def _ell_matvec(vals, cols, x):
    return jnp.sum(vals * x[cols], axis=1)


def navier_blocks(structure: Structure, d2: dict, lam, mu):
    """``[nI, dim(c), W dim(e)]`` Navier blocks of the interior rows in the slots of
    ``Blocks.nav_idx``, zero on padding (the values of the interior rows of
    :func:`matrix_values`)."""
    bl, dim = blocks(structure), structure.dim
    W = bl.nav_idx.shape[1]
    w = {k: v[:, :W] for k, v in d2.items()}  # a slice: nothing to constant-fold at compile
    blk = navier_block(w, lam, mu, dim)  # [nI, dim(c), W, dim(e)]
    blk = jnp.where(bl.nav_valid[:, None, :, None], blk, 0.0)
    return blk.reshape(blk.shape[0], dim, -1)


def _builder(structure: Structure, method: str = "auto"):
    """One jitted build of the condensed blocks per structure and resolved K_BB method (so
    ``"auto"`` and the method it resolves to share one compile): called eagerly (critical_dt,
    spectra) it compiles once, instead of once per primitive; under a trace it inlines."""
    return _resolved_builder(structure, boundary_method(structure, method))


@functools.lru_cache(maxsize=16)
def _resolved_builder(structure: Structure, method: str):
    bl = blocks(structure)
    nB, dim = len(bl.B), structure.dim

    def ell_vals(d, name):
        return jnp.concatenate([d, jnp.zeros((1,), d.dtype)])[bl.ell[name][0]]

    # The boundary rows are traction and value rows: on the direct path their entries are
    # gathered from those blocks alone, not from all of K's values (whose Navier entries the
    # interior force takes from navier_blocks), and no nnz-long index enters the program.
    K = structure.neighbours.shape[1]
    src = {
        k: boundary_sources(structure.pattern, structure.plan, dim, K, bl.pos[k])
        for k in ("BI", "BB")
    }

    def boundary_values(d2, d1, lam, mu):
        p, plan = structure.pattern, structure.plan
        if src["BI"] is None:
            data = matrix_values(p, plan, d2, d1, lam, mu, dim)
            return tuple(data[bl.pos[k]] for k in ("BI", "BB"))
        parts = value_blocks(p, plan, d2, d1, lam, mu, dim, kinds=("traction", "value"))
        if not parts:  # no boundary rows
            z = jnp.zeros((0,), jnp.result_type(*d2.values(), *d1.values(), lam, mu))
            return z, z
        coo = jnp.concatenate([b.reshape(-1) for b in parts.values()])
        return tuple(coo[src[k]] for k in ("BI", "BB"))

    @jax.jit
    def build(d2, d1, lam, mu):
        dBI, dBB = boundary_values(d2, d1, lam, mu)
        # Equilibrate boundary rows (value rows ~1, traction rows ~E/h): exact, better
        # conditioned.
        scale = jax.lax.stop_gradient(
            jax.ops.segment_max(
                jnp.abs(jnp.concatenate([dBB, dBI])),
                np.concatenate([bl.rows["BB"], bl.rows["BI"]]),
                num_segments=nB,
            )
        )
        dBB = dBB / scale[bl.rows["BB"]]
        dBI = dBI / scale[bl.rows["BI"]]
        if method == "block":
            pb, cc, ee = bl.bb_block
            bb = jnp.linalg.inv(jnp.zeros((bl.n_bp, dim, dim), dBB.dtype).at[pb, cc, ee].add(dBB))
        elif method == "dense":  # small general K_BB: dense inverse, once per operator build
            K_BB = jnp.zeros((nB, nB), dBB.dtype).at[bl.rows["BB"], bl.cols["BB"]].add(dBB)
            bb = jnp.linalg.inv(K_BB)
        elif method == "gmres":
            (pos, _), (sel, pb, cc, ee) = bb_gmres_tables(structure)
            D = jnp.zeros((bl.n_bp, dim, dim), dBB.dtype).at[pb, cc, ee].add(dBB[sel])
            vals = jnp.concatenate([dBB, jnp.zeros((1,), dBB.dtype)])[pos]
            bb = {"vals": vals, "jac": jnp.linalg.inv(D)}
        else:
            bb = dBB  # the host LU is built (and cached) from the values
        return {
            "nav": navier_blocks(structure, d2, lam, mu),
            "BI": ell_vals(dBI, "BI"),
            "scale": scale,
            "bb": bb,
        }

    return build


def condensed_operator(structure: Structure, d2, d1, lam, mu, method: str = "auto"):
    """Closures for the condensed dynamics (JAX, traceable in the material).

    Returns:
        ``(boundary, accel_I)`` where ``boundary(s_I, g, guess=None) -> s_B`` solves the
        boundary rows (``guess``: a starting iterate, used by ``method="gmres"`` only) and
        ``accel_I(s_I, s_B) -> K_II s_I + K_IB s_B`` is the elastic force on interior dofs.
    """
    arr = condensed_arrays(structure, d2, d1, lam, mu, method)
    return condensed_apply(structure, arr, method)


def condensed_arrays(structure: Structure, d2, d1, lam, mu, method: str = "auto") -> dict:
    """The arrays behind :func:`condensed_operator` (JAX, traceable in the material):
    ``nav`` ``[nI_particles, dim, W dim]`` Navier blocks, ``BI`` padded K_BI rows, ``scale``
    ``[nB]`` boundary-row equilibration and ``bb`` (the K_BB inverse, block inverses, values
    for the host LU, or ``{"vals", "jac"}`` for GMRES, as ``boundary_method`` says). Built
    once, they can be passed to a jitted step as arguments, and so are the interior force's
    gather indices (``nav_idx``, ``[nI_particles, W]``) and K_BI's columns (``BI_cols``)."""
    return {**_builder(structure, method)(d2, d1, lam, mu), **_index_arrays(structure)}


@functools.lru_cache(maxsize=8)
def _index_arrays(structure: Structure) -> dict:
    """The condensed operator's gather indices as device arrays, made once per structure.

    They travel with the operator's values as arguments: closed over, the ``[nI, W]`` table
    was a constant of every program that applies the operator (the stepping chunks, ARPACK's
    matvec), compiled into each and copied into each persistent-cache entry."""
    bl = blocks(structure)
    with eager():  # concrete even when first asked for under a trace
        return {"nav_idx": jnp.asarray(bl.nav_idx), "BI_cols": jnp.asarray(bl.ell["BI"][1])}


def condensed_apply(structure: Structure, arr: dict, method: str = "auto", blocked: bool = False):
    """``(boundary, accel_I)`` closures of :func:`condensed_operator` over prebuilt
    :func:`condensed_arrays` (built with the same ``method``).

    ``blocked``: apply the interior force by row blocks of ``FORCE_BLOCK_ROWS`` particles
    where the one-pass contraction's ``[nI, W, dim]`` gathered temporary would exceed
    ``FORCE_ONE_PASS_BYTES``, for a program called once at a time (ARPACK's matvecs): there
    such a temporary is memory mapped afresh on every call. Inside the stepping loop its
    buffer is reused, and blocks gave no gain beyond the machine's noise
    (benchmarks/README.md, "The condensed force by row blocks")."""
    bl = blocks(structure)
    dim, bb = structure.dim, arr["bb"]
    method = boundary_method(structure, method)
    if method == "block":

        def solve_bb(r, guess):
            return jnp.einsum("pce,pe->pc", bb, r.reshape(bl.n_bp, dim)).reshape(-1)
    elif method == "dense":

        def solve_bb(r, guess):
            return bb @ r
    elif method == "gmres":
        cBB = bb_gmres_tables(structure)[0][1]

        def solve_bb(r, guess):
            return gmres_bb(bb["vals"], cBB, bb["jac"], r, guess)
    else:
        host = bb_host_solver(structure)

        def solve_bb(r, guess):
            return linear_solve(host, bb, r)

    # the arrays' copies (arguments of the caller's program), else the host tables (constants)
    cBI, nav_idx = arr.get("BI_cols", bl.ell["BI"][1]), arr.get("nav_idx", bl.nav_idx)

    def boundary(s_I, g, guess=None):
        return solve_bb(g / arr["scale"] - _ell_matvec(arr["BI"], cBI, s_I), guess)

    def rows_force(nav, idx, full):
        # One contraction over the flattened (neighbour, component) axis: XLA:CPU runs the
        # four-index einsum ("pcke,pke->pc") slower (benchmarks/README.md, force_layout).
        G = full[idx]  # [rows, W, dim(e)]
        return jnp.einsum("pcq,pq->pc", nav, G.reshape(G.shape[0], -1))

    def force_I(s_I, s_B):
        full = jnp.concatenate([s_I, s_B]).reshape(-1, dim)
        nav, P, c = arr["nav"], nav_idx.shape[0], FORCE_BLOCK_ROWS
        one_pass = nav_idx.size * dim * jnp.dtype(jnp.result_type(nav, full)).itemsize
        if not blocked or P <= 2 * c or one_pass <= FORCE_ONE_PASS_BYTES:
            return rows_force(nav, nav_idx, full).reshape(-1)
        # By row blocks, written in place: the gathered values stay a cache-sized temporary.
        # The last block is aligned to the end; the rows it shares with the one before come
        # out equal.
        idx = jnp.asarray(nav_idx)

        def body(b, out):
            s = jnp.minimum(b * c, P - c)
            cut = lambda a: jax.lax.dynamic_slice_in_dim(a, s, c)  # noqa: E731
            return jax.lax.dynamic_update_slice_in_dim(
                out, rows_force(cut(nav), cut(idx), full), s, 0
            )

        out = jnp.zeros((P, dim), jnp.result_type(nav, full))
        return jax.lax.fori_loop(0, -(-P // c), body, out).reshape(-1)

    return boundary, force_I
