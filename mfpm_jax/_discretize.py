"""Discretisation: neighbour tables, volumes, row plan and pattern (numpy) + weights (JAX)."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from ._assembly import Pattern, build_pattern, first_names, second_names
from ._checks import eager, is_traced
from ._linsolve import HostSolver, choose, factor_mixed
from ._operators import (
    Operators,
    build_weights_on_table,
    check_order,
    check_stencils,
    min_neighbours,
    operators,
    unknowns,
)
from ._problem import Problem
from ._rows import RowPlan, classify
from ._stencils import BOUNDARY_STENCILS, COND_MAX, Stencils, default_k, grow, stencil_table
from ._volumes import voronoi_volumes

__all__ = ["Discretization", "discretize", "WEIGHTS"]

WEIGHTS = ("voronoi", "unit", "kernel")


@dataclasses.dataclass(frozen=True, eq=False)
class Structure:
    """The host-side, value-independent part shared by a discretisation and its
    ``with_points`` copies (so that jitted kernels keyed on it are reused).

    Structures compare and hash by content, everything but the solver (:attr:`fingerprint`):
    discretising the same cloud with the same options again gives an equal structure, so the
    kernels cached per structure (the static system, stresses, the condensed dynamics) are
    reused instead of compiled again. Whatever depends on the solver object itself keys on it
    separately.
    """

    n: int
    dim: int
    k: int
    weights: str
    variant: str
    neighbours: np.ndarray
    mask: np.ndarray
    volumes: np.ndarray | None
    plan: RowPlan
    pattern: Pattern
    solver: HostSolver | None
    tags: tuple
    order: int = 2
    k_rows: np.ndarray | None = None
    grown: np.ndarray | None = None
    boundary_stencils: str = "all"

    @functools.cached_property
    def fingerprint(self) -> bytes:
        """A digest of the tables, volumes, row plan and options (not the solver).

        The pattern follows from these, so only its size enters; hashing the neighbour table
        and the row plan costs far less than the compile it saves.
        """
        pattern = None if self.pattern is None else (self.pattern.shape, self.pattern.nnz)
        h = hashlib.sha256()
        meta = (self.n, self.dim, self.k, self.weights, self.variant, self.tags, self.order)
        h.update(repr((meta, self.boundary_stencils, pattern)).encode())
        plan = [getattr(self.plan, f.name) for f in dataclasses.fields(self.plan)]
        for a in (self.neighbours, self.mask, self.volumes, self.k_rows, self.grown, *plan):
            if a is None:
                h.update(b"none")
                continue
            a = np.ascontiguousarray(a)
            h.update(repr((a.dtype.str, a.shape)).encode())
            h.update(a.view(np.uint8).reshape(-1) if a.size else b"")
        return h.digest()

    def __hash__(self):
        return hash(self.fingerprint)

    def __eq__(self, other):
        if not isinstance(other, Structure):
            return NotImplemented
        return self is other or self.fingerprint == other.fingerprint

    @functools.cached_property
    def proj_weights(self):
        """``[N, K]`` projection weights (volumes of the neighbours, 0 on padding)."""
        return _projection(self.volumes, self.neighbours, self.mask, self.variant)


def _projection(volumes, nbr, mask, variant):
    w = np.where(mask, (1.0 if volumes is None else volumes[nbr]), 0.0)
    if variant == "mfpm":
        w[:, 0] = 0.0
    return w


class Discretization:
    """An MFPM discretisation of a :class:`Problem` (build with :func:`discretize`).

    Attributes:
        problem: the problem.
        points: ``[N, dim]`` particle positions (JAX; traced after ``with_points``).
        neighbours: ``[N, K]`` int32 table, self first; ``mask``: ``[N, K]`` bool.
        volumes: ``[N]`` Voronoi volumes (None unless ``weights="voronoi"``).
        tags, normals: the cloud's ``[N, m]`` tags and ``[N, m, dim]`` normals.
        k: the requested neighbour count inside; ``K = neighbours.shape[1]`` is the padded width.
        order: degree of the Taylor fit (2, 3 or 4).
        k_rows: ``[N]`` requested neighbour count of each particle (larger near the boundary
            at orders 3 and 4, and larger still where a stencil was grown).
        d2: second-derivative weights ``{name: [nI, K]}`` at the interior particles.
        d1: first-derivative weights ``{name: [nU, K]}`` at the particles with traction rows.
        pivot: ``[N]`` pivots of the moment matrices (``build_weights``; about 1/cond).
        ops: the full :class:`Operators` (all derivatives at all particles; built on demand).
    """

    def __init__(
        self, problem: Problem, structure: Structure, points, d2, d1, pivot=None, d1_all=None
    ):
        self.problem = problem
        self.structure = structure
        self.points = points
        self.d2 = d2
        self.d1 = d1
        self.pivot = pivot
        self.timings: dict = {}
        self._cache: dict = {}
        self._d1_all = d1_all

    # -- API.md attributes --
    neighbours = property(lambda self: self.structure.neighbours)
    mask = property(lambda self: self.structure.mask)

    @property
    def volumes(self) -> np.ndarray:
        """``[N]`` particle volumes: those the voronoi weights use, else the cloud's own, else
        bounded Voronoi volumes computed on first access (host; kernel and unit weights need
        none, so discretize does not compute them)."""
        if self.structure.volumes is not None:
            return self.structure.volumes
        cloud = self.problem.cloud
        if cloud.volumes is not None:
            return cloud.volumes
        if "volumes" not in self._cache:
            self._cache["volumes"] = voronoi_volumes(cloud.points, cloud.normals)
        return self._cache["volumes"]

    k = property(lambda self: self.structure.k)
    order = property(lambda self: self.structure.order)
    k_rows = property(lambda self: self.structure.k_rows)
    dim = property(lambda self: self.structure.dim)
    n = property(lambda self: self.structure.n)
    tags = property(lambda self: self.problem.cloud.tags)
    normals = property(lambda self: self.problem.cloud.normals)
    plan = property(lambda self: self.structure.plan)

    def _cached(self, name, build):
        # Cache only concrete values: a value first asked for inside a user's jit must not
        # leave a tracer behind, so concrete inputs are evaluated eagerly.
        if name in self._cache:
            return self._cache[name]
        if is_traced(self.points):
            return build()
        with eager():
            val = build()
        self._cache[name] = val
        return val

    @property
    def ops(self) -> Operators:
        s = self.structure
        vol = None if s.weights != "voronoi" else s.volumes
        return self._cached(
            "ops",
            lambda: operators(
                self.points,
                s.neighbours,
                vol,
                s.mask,
                variant=s.variant,
                kernel=s.weights == "kernel",
                check=False,
                order=s.order,
            ),
        )

    @property
    def first_derivatives(self):
        """``[N, K, dim]`` first-derivative weights at every particle (for stresses)."""
        if self._d1_all is not None:
            return self._d1_all

        def build():
            # The same kernel calls as discretize's, so their compiled programs are reused.
            w, _ = _all_weights(self.structure, self.points)
            return jnp.stack([w[a] for a in first_names(self.dim)], axis=-1)

        return self._cached("d1_all", build)

    @property
    def neighbours_device(self):
        """The neighbour table as a JAX array, made once (the stress kernel's argument)."""
        return self._cached("neighbours_device", lambda: jnp.asarray(self.structure.neighbours))

    @property
    def points_digest(self) -> str:
        """SHA-256 (hex) of the concrete positions: with :attr:`Structure.fingerprint`, what
        identifies this discretisation's operator (for results kept across discretisations
        and for checkpoints). Positions under a trace have none: ``ValueError``."""
        if "points_digest" not in self._cache:
            if is_traced(self.points):
                raise ValueError("points_digest: the positions are traced (no concrete digest).")
            pts = np.ascontiguousarray(np.asarray(self.points))
            h = hashlib.sha256(repr((pts.dtype.str, pts.shape)).encode())
            h.update(pts.view(np.uint8).reshape(-1))
            self._cache["points_digest"] = h.hexdigest()
        return self._cache["points_digest"]

    def with_points(self, new_points) -> Discretization:
        """The same tables, volumes, tags and normals at new (possibly traced) positions.

        Operator weights are recomputed, and boundary and body-force functions are evaluated
        at ``new_points``, so ``jax.grad`` flows to particle positions.

        Args:
            new_points: ``[N, dim]`` in the cloud's order.
        """
        q = jnp.asarray(new_points, dtype=jnp.result_type(float))
        if q.shape != (self.n, self.dim):
            raise ValueError(
                f"with_points: `new_points` has shape {q.shape}; expected {(self.n, self.dim)}."
            )
        weights = _operator_weights(self.structure, q)
        return Discretization(self.problem, self.structure, q, *weights)

    def stencil_quality(self) -> dict:
        """Diagnostics: padded width, counts, pivot ratios (~1/cond), stencil asymmetry and the
        ``boundary_stencils`` choice.

        Asymmetry of particle i is ``|mean_j d_ij| / h_i``: 0 for point-symmetric stencils.
        """
        p = np.asarray(self.points)
        nbr, mask = self.neighbours, self.mask
        # One axis at a time: [N, K] arrays, not [N, K, dim] ones (0.2 GB each at Lame 1e5,
        # beside the factor that the solve keeps).
        dist2 = np.zeros(nbr.shape)
        mean = np.zeros((len(p), p.shape[1]))
        for a in range(p.shape[1]):
            da = p[nbr, a]
            da -= p[:, a, None]
            da *= mask  # 0 on padding
            mean[:, a] = da.sum(1)
            da *= da
            dist2 += da
        cnt = np.maximum(mask.sum(1) - 1, 1)
        h = np.sqrt(dist2, out=dist2).sum(1) / cnt
        asym = np.linalg.norm(mean / cnt[:, None], axis=-1) / h
        inner = self.plan.interior
        piv = np.asarray(self.pivot) if self.pivot is not None else np.array([np.nan])
        k_rows = self.structure.k_rows
        grown = self.structure.grown
        return {
            "k": self.k,
            "K": int(nbr.shape[1]),
            "order": self.order,
            "mean_neighbours": float(mask.sum(1).mean()),
            "k_min": int(k_rows.min()),
            "k_max": int(k_rows.max()),
            "k_counts": {int(v): int(c) for v, c in zip(*np.unique(k_rows, return_counts=True))},
            "grown": int(0 if grown is None else len(grown)),
            "boundary_stencils": self.structure.boundary_stencils,
            "min_pivot": float(np.nanmin(piv)),
            "asymmetry_interior_median": float(np.median(asym[inner])) if len(inner) else 0.0,
            "asymmetry_interior_max": float(np.max(asym[inner])) if len(inner) else 0.0,
        }


def _weights(structure: Structure, points, rows, names, width=None):
    """Weights of ``names`` at ``rows``, computed on the first ``width`` table columns.

    Padding comes last, so by default the rows' own widest stencil bounds the columns worth
    computing; the result has ``width`` columns (:func:`_all_weights` pads it to the table's).
    """
    x = jnp.asarray(points)
    K = structure.neighbours.shape[1]
    if width is None:
        width = max(int(structure.mask[rows].sum(axis=1).max()), 2) if len(rows) else K
    nbr = structure.neighbours[rows, :width]
    w = jax.device_put(np.asarray(structure.proj_weights[rows, :width], x.dtype))
    out, h, pivot = build_weights_on_table(
        x,
        nbr,
        w,
        names=names,
        variant=structure.variant,
        kernel=structure.weights == "kernel",
        order=structure.order,
    )
    return out, h, pivot


def _base_width(structure: Structure) -> int:
    """Columns that every stencil but the grown ones fits in (the table before growth)."""
    grown = structure.grown
    if grown is None or not len(grown):
        return max(int(structure.mask.sum(axis=1).max()), 2)
    keep = np.ones(structure.n, dtype=bool)
    keep[grown] = False
    return max(int(structure.mask[keep].sum(axis=1).max()), 2)


def _bucket(rows: np.ndarray) -> np.ndarray:
    """``rows`` padded (repeating the last) to a power of two of at least 16, so that the
    grown rows of clouds of different sizes share one compiled kernel."""
    size = max(16, 1 << int(np.ceil(np.log2(max(len(rows), 1)))))
    return np.concatenate([rows, np.full(size - len(rows), rows[-1], dtype=rows.dtype)])


def _all_weights(structure: Structure, points, base=None):
    """Every first and second derivative at every particle: ``({name: [N, K]}, [N] pivot)``.

    All stencils but the grown ones fit in the table's width before growth, so one kernel call
    on that width serves them (the shape, and the compiled kernel, that discretize's first pass
    already used), and a second call on the few grown rows adds theirs. ``base`` is a result
    of that first call on the table before growth, whose ungrown rows are the same.
    """
    names = first_names(structure.dim) + second_names(structure.dim)
    if base is None:
        w, _, pivot = _weights(
            structure, points, np.arange(structure.n), names, width=_base_width(structure)
        )
    else:
        w, pivot = base
    grown = structure.grown
    K = structure.neighbours.shape[1]
    if grown is None or not len(grown):
        return _pad_columns(w, K), pivot
    wg, _, pg = _weights(structure, points, _bucket(grown), names)
    return _merge_grown(w, pivot, wg, pg, jnp.asarray(grown), K)


def _pad_to(w: dict, K: int) -> dict:
    return {r: jnp.pad(v, ((0, 0), (0, K - v.shape[1]))) for r, v in w.items()}


# One program each (not one per eager operation): the pad of the base weights to the table's
# width, and the pad plus scatter of the grown rows' weights into them.
_pad_columns = jax.jit(_pad_to, static_argnums=1)


@functools.partial(jax.jit, static_argnums=5)
def _merge_grown(w, pivot, wg, pg, grown, K):
    g = grown.shape[0]
    w, wg = _pad_to(w, K), _pad_to(wg, K)
    return {r: v.at[grown].set(wg[r][:g]) for r, v in w.items()}, pivot.at[grown].set(pg[:g])


def _operator_weights(structure: Structure, points, base=None):
    """What the rows and the stresses need, from the kernel calls of :func:`_all_weights`.

    Interior rows need second derivatives, traction rows and stresses first derivatives at
    every particle. One call for all of them compiles the kernel once, which at orders 3 and 4
    costs more than the second derivatives computed at boundary particles that do not use them.

    Returns:
        ``(d2, d1, pivot, d1_all)``: ``{name: [nI, K]}`` at the interior particles,
        ``{name: [nU, K]}`` at the traction particles, ``[N]`` pivots, ``[N, K, dim]``.
    """
    dim, plan = structure.dim, structure.plan
    w, pivot = _all_weights(structure, points, base)
    tp = plan.traction_particles
    d2, d1, d1_all = _split_weights(
        w,
        plan.interior if len(plan.interior) else None,
        tp if len(tp) else None,
        first=first_names(dim),
        second=second_names(dim),
    )
    return d2, d1, pivot, d1_all


@functools.partial(jax.jit, static_argnames=("first", "second"))
def _split_weights(w, interior, tp, *, first, second):
    # one program for the row subsets: gathered op by op, each would compile by itself
    d2 = {} if interior is None else {r: w[r][interior] for r in second}
    d1 = {} if tp is None else {r: w[r][tp] for r in first}
    return d2, d1, jnp.stack([w[a] for a in first], axis=-1)


def _host_only(fn):
    """Run a host-side builder eagerly when it is called inside a user's ``jit`` or ``grad``
    (on its concrete inputs), instead of staging its JAX work into the caller's trace."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with eager():
            return fn(*args, **kwargs)

    return wrapped


@_host_only
def discretize(
    problem: Problem,
    k: int | None = None,
    weights: str = "kernel",
    variant: str = "mfpm",
    tie_rtol: float = 1e-6,
    *,
    order: int | None = None,
    k_boundary: int | None = None,
    boundary_stencils: str = "all",
    solver: str = "auto",
    factor_precision: str = "auto",
) -> Discretization:
    """Discretise a problem: tie-complete neighbour tables, volumes, rows and weights.

    Args:
        problem: the :class:`Problem`.
        k: neighbours per particle including itself; None picks the default for the dimension
            and order: ``DEFAULT_K[dim]`` (5, 13, 27 in 1D, 2D, 3D) at order 2, and
            ``STENCIL_K[dim, order]`` at orders 3 and 4 (2D: 21 and 30; see
            ``mfpm_jax/_stencils.py``).
        weights: projection weights: ``"kernel"`` (``exp(-(|d|/h_i)^2)``, no volumes needed;
            the default, since it is the one whose damped dynamics has no growing mode on
            user-built clouds, see benchmarks/README.md "Stable defaults"), ``"voronoi"``
            (bounded Voronoi volumes, the paper's choice) or ``"unit"``.
        variant: ``"mfpm"`` (u_i is not an unknown) or ``"msph"`` (it is).
        tie_rtol: points within ``(1 + tie_rtol) r_k`` count as tied with the k-th and are kept.
        order: degree of the Taylor fit: 2 (the paper), 3 or 4. The same first and second
            derivatives come out, exact for polynomials of that degree, so the rows, solves,
            condensation and gradients are unchanged. None means 2, the order whose dynamics
            stability is established; the scenes pick their own by measurement
            (``benchmarks/README.md``).
        k_boundary: at orders 3 and 4, neighbours of the particles on a boundary or whose
            stencil reaches one (one-sided stencils need more); None picks the default with
            ``k``'s, or ``k`` itself when ``k`` is given. At orders 3 and 4 a stencil whose
            scaled moment matrix has a condition number above 1e8 is also grown, a few
            neighbours at a time; ``disc.k_rows`` and ``disc.stencil_quality()`` show the counts.
        boundary_stencils: what a boundary particle's stencil is drawn from: ``"all"``
            particles (the default) or only the ``"interior"`` ones (plus itself). With
            ``"interior"`` no boundary row couples two boundary particles, so the condensed
            dynamics inverts its boundary block per particle on the device instead of solving
            a sparse boundary system on the host every step (benchmarks/README.md,
            "Interior-only boundary stencils").
        solver: ``"auto"``, ``"pardiso"``, ``"superlu"``, ``"ilu_gmres"``, ``"block_jacobi"``,
            ``"amg"``, or the aliases ``"direct"`` (PARDISO where MKL loads, else SuperLU) and
            ``"iterative"`` (ILU-GMRES). ``"auto"``: 2D direct up to 1.2M unknowns (PARDISO)
            or 600k (SuperLU), ILU-GMRES beyond; 3D direct up to 20k (PARDISO) or 6k
            (SuperLU), block Jacobi beyond; see ``mfpm_jax/_linsolve/__init__.py``.
        factor_precision: PARDISO's LU, ``"auto"``: in float32 from 2 000 unknowns, every solve
            refined in float64 to a backward error of 1e-15 (a float64 factor's is ~1e-16), and
            redone in float64 where the refinement stalls (an ill-conditioned matrix, a nearly
            incompressible material); ``"float64"``: always float64, for many solves per
            factor (a float32 factor's solve costs a few refinement steps); ``"mixed"``:
            float32 at every size (PARDISO only). Block Jacobi's PARDISO blocks are float32
            (unrefined: GMRES, in float64, converges to the same tolerance) unless
            ``"float64"``. The other solvers factor in float64 either way.

    Returns:
        :class:`Discretization`. Singular stencils raise ``ValueError`` naming the particles.
    """
    if not isinstance(problem, Problem):
        raise ValueError("discretize: `problem` must be an mf.Problem.")
    cloud = problem.cloud
    if is_traced(cloud.points):
        raise ValueError("discretize is host-only; use disc.with_points for traced positions.")
    if weights not in WEIGHTS:
        raise ValueError(f"discretize: `weights` = {weights!r}; use one of {WEIGHTS}.")
    if variant not in ("mfpm", "msph"):
        raise ValueError(f"discretize: `variant` = {variant!r}; use 'mfpm' or 'msph'.")
    if boundary_stencils not in BOUNDARY_STENCILS:
        raise ValueError(
            f"discretize: `boundary_stencils` = {boundary_stencils!r}; use one of "
            f"{BOUNDARY_STENCILS}."
        )
    order = check_order(2 if order is None else order, "discretize")
    dim = cloud.dim
    # checked before the build (a float32 factor exists only for PARDISO), not after it
    factor_mixed(factor_precision, choose(solver, dim, cloud.points.shape[0] * dim), "discretize")
    k_in, k_b = default_k(dim, order)
    if k is not None:
        k_in, k_b = k, k
    if k_boundary is not None:
        if order == 2:
            raise ValueError(
                "discretize: `k_boundary` applies at orders 3 and 4; at order 2 every particle "
                "uses `k`. Drop `k_boundary` or pass order=3 or 4."
            )
        k_b = k_boundary
    clock = [time.perf_counter()]

    def lap():
        clock.append(time.perf_counter())
        return clock[-1] - clock[-2]

    need = min_neighbours(dim, variant, order)
    for name, value in (("k", k_in), ("k_boundary", k_b)):
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value < need:
            raise ValueError(
                f"discretize: `{name}` = {value} is below the {need} neighbours (self included) "
                f"that the {dim}D order-{order} {variant} moment matrix needs; use "
                f"{name} >= {need}."
            )
    boundary = np.any(np.asarray(cloud.tags) > 0, axis=1)
    query, st = stencil_table(
        cloud.points,
        boundary,
        k_in,
        k_b,
        tie_rtol,
        "discretize",
        interior_only=boundary_stencils == "interior",
    )
    timings = {"neighbours": lap()}
    volumes = None
    if weights == "voronoi":
        volumes = cloud.volumes
        if volumes is None:
            volumes = voronoi_volumes(cloud.points, cloud.normals)
    timings["volumes"] = lap()
    plan = classify(cloud, problem.bcs)
    points = jnp.asarray(cloud.points, dtype=jnp.result_type(float))
    structure = _structure(cloud, st, int(k_in), weights, variant, volumes, plan, order)
    base = jax.block_until_ready(_all_weights(structure, points))
    if order > 2:
        grown = _grow(query, cloud.points, st, structure, base[1], tie_rtol)
        if grown is not st:
            st = grown
            structure = _structure(cloud, st, int(k_in), weights, variant, volumes, plan, order)
    weights_ = jax.block_until_ready(_operator_weights(structure, points, base))
    timings["operators"] = lap()
    # The rows' own stencils must be regular; a value row's stencil only serves its stress.
    rows = np.concatenate([plan.interior, plan.traction_particles])
    pivot = np.asarray(weights_[2])[rows]
    _check(cloud.points, st.neighbours, st.mask, rows, pivot, variant, order)
    pattern = build_pattern(st.neighbours.astype(np.int64), st.mask, plan, dim)
    host = HostSolver(pattern, solver, dim, points=cloud.points, factor_precision=factor_precision)
    structure = dataclasses.replace(
        structure, pattern=pattern, solver=host, boundary_stencils=boundary_stencils
    )
    timings["assemble"] = lap()
    disc = Discretization(problem, structure, points, *weights_)
    disc.timings = timings
    return disc


def _structure(cloud, st: Stencils, k, weights, variant, volumes, plan, order) -> Structure:
    """A structure without pattern and solver yet (the stencils may still grow)."""
    return Structure(
        len(cloud.points),
        cloud.dim,
        k,
        weights,
        variant,
        st.neighbours,
        st.mask,
        volumes,
        plan,
        None,
        None,
        cloud.boundary_tags,
        order,
        st.k_rows,
        st.grown,
    )


# How much wider a float32 pivot screens for the exact host check (see _grow).
FLOAT32_SCREEN = 1e3


def _grow(query, points, st: Stencils, structure: Structure, pivot, tie_rtol) -> Stencils:
    """Grow the ill-conditioned stencils, screened by their pivot (``cond > COND_MAX``
    implies ``pivot < m / COND_MAX``, see ``build_weights``) and checked exactly on the host."""
    m = len(unknowns(structure.dim, structure.variant, structure.order))
    pivot = np.asarray(pivot)
    # A float32 kernel (x64 off) estimates the pivots of matrices near COND_MAX (beyond
    # float32's 1/eps) only to within a factor of about ten: screening wider, the exact host
    # check sees every stencil float64 would grow, so the table does not depend on the dtype.
    wide = FLOAT32_SCREEN if pivot.dtype.itemsize < 8 else 1.0
    # `not >=` also takes NaN pivots (a moment matrix that is not positive definite).
    check = np.flatnonzero(~(pivot >= wide * m / COND_MAX))
    if not check.size:
        return st
    grown = grow(
        query,
        points,
        st,
        check,
        lambda nbr, mask: _projection(structure.volumes, nbr, mask, structure.variant),
        variant=structure.variant,
        order=structure.order,
        kernel=structure.weights == "kernel",
        tie_rtol=tie_rtol,
        func="discretize",
    )
    return grown


def _check(points, nbr, mask, rows, pivot, variant, order):
    """Host check of the pivots of the stencils that were built; names global indices."""
    full = np.ones(len(points))
    full[rows] = pivot
    check_stencils(points, nbr, mask, full, variant, order)
