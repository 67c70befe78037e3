"""Static solve K s = f and stress recovery (differentiable, jit- and vmap-friendly)."""

from __future__ import annotations

import dataclasses
import functools
import weakref

import jax
import jax.numpy as jnp
import numpy as np

from ._assembly import equilibrated_values, matrix_values
from ._checks import (
    NOT_TRACEABLE,
    check_finite_loads,
    eager,
    hashable,
    merge_callables,
    split_callables,
    under_trace,
)
from ._discretize import Discretization, Structure, discretize
from ._linsolve import linear_solve
from ._problem import Material, Mixed, Problem, check_bcs, evaluate, evaluate_scalar

__all__ = ["StaticSolution", "solve_static", "stress", "as_discretization", "resolve"]


@functools.partial(
    jax.tree_util.register_dataclass, data_fields=["displacement", "stress"], meta_fields=[]
)
@dataclasses.dataclass(frozen=True)
class StaticSolution:
    """Result of :func:`solve_static`.

    Attributes:
        displacement: ``[N, dim]``.
        stress: ``[N, dim, dim]`` Cauchy stress at every particle.
    """

    displacement: jax.Array
    stress: jax.Array


def as_discretization(problem_or_disc) -> Discretization:
    if isinstance(problem_or_disc, Discretization):
        return problem_or_disc
    if isinstance(problem_or_disc, Problem):
        return discretize(problem_or_disc)
    raise ValueError("expected an mf.Problem or the result of mf.discretize.")


def resolve(disc: Discretization, material=None, bcs=None, body_force=None):
    """Apply per-call overrides; the tag set, BC kinds and ``plane`` must match the problem."""
    prob = disc.problem
    if material is None:
        material = prob.material
    elif not isinstance(material, Material):
        raise ValueError("`material` must be an mf.Material.")
    elif material.plane != prob.material.plane:
        raise ValueError(
            f"`material.plane` = {material.plane!r} differs from the problem's "
            f"{prob.material.plane!r}; plane is static: rebuild the Problem to change it."
        )
    if bcs is None:
        bcs = prob.bcs
    else:
        bcs = check_bcs(bcs, disc.structure.tags, disc.dim, "bcs override")
        for t, bc in bcs.items():
            old = prob.bcs[t]
            same = type(bc) is type(old) and (
                not isinstance(bc, Mixed)
                or (
                    set(bc.displacement) == set(old.displacement)
                    and set(bc.traction) == set(old.traction)
                )
            )
            if not same:
                raise ValueError(
                    f"bcs override: tag {t} is {type(bc).__name__} but the discretisation was "
                    f"built for {type(old).__name__}; only values may change. Re-discretize."
                )
    if body_force is None:
        body_force = prob.body_force
    check_finite_loads(disc, bcs, body_force)  # NaN/inf values name their tag and particles
    return material, bcs, body_force


def _group_values(points, particle, src, bcs, t, dim, which):
    """Right-hand sides of a group of boundary rows from their (tag, component) sources."""
    g = jnp.zeros((len(particle),), points.dtype)
    for tag in np.unique(src[:, 0]):
        if tag == 0:
            continue
        sel = np.flatnonzero(src[:, 0] == tag)
        comps = src[sel, 1]
        bc = bcs[int(tag)]
        x = points[particle[sel]]
        if isinstance(bc, Mixed):
            table = bc.traction if which == "t" else bc.displacement
            vals = jnp.zeros((len(sel),), points.dtype)
            for c, v in table.items():
                sub = np.flatnonzero(comps == c)
                if sub.size:
                    vals = vals.at[sub].set(evaluate_scalar(v, x[sub], t))
        else:
            vals = evaluate(bc.value, x, t, dim)[np.arange(len(sel)), comps]
        g = g.at[sel].set(vals)
    return g


def boundary_rhs(disc: Discretization, bcs, t):
    """``(g_T, g_V)``: traction-row and value-row right-hand sides at time t."""
    plan, x = disc.plan, disc.points
    gT = _group_values(x, plan.t_particle, plan.t_src, bcs, t, disc.dim, "t")
    gV = _group_values(x, plan.v_particle, plan.v_src, bcs, t, disc.dim, "v")
    return gT, gV


def body_force_at(disc: Discretization, body_force, t):
    """``[nI, dim]`` body force at the interior particles (zeros if None)."""
    xI = disc.points[disc.plan.interior]
    if body_force is None:
        return jnp.zeros_like(xI)
    return evaluate(body_force, xI, t, disc.dim)


def assemble_rhs(disc: Discretization, bcs, body_force, t=0.0):
    """Static right-hand side: ``-b`` on Navier rows, BC values on boundary rows.

    One jitted program per structure evaluates every boundary and body-force function and
    scatters the values (op by op, each of the few dozen operations would compile by itself).
    """
    treedef, fns, arrays = split_callables((bcs, body_force))
    if isinstance(t, (int, float)) and hashable(treedef, fns):
        plan = disc.plan
        nav = (plan.interior[:, None] * disc.dim + np.arange(disc.dim)).ravel()
        try:
            return _rhs_kernel(disc.structure)(
                disc.points, arrays, plan.interior, nav, treedef=treedef, fns=fns, t=float(t)
            )
        except NOT_TRACEABLE:
            pass  # a boundary function that needs concrete values: evaluate it eagerly
    return _rhs(disc, disc.points, bcs, body_force, t, disc.plan.interior, None)


def _rhs(disc, points, bcs, body_force, t, interior, nav):
    plan, dim = disc.plan, disc.dim
    f = jnp.zeros((disc.n * dim,), points.dtype)
    if nav is None:
        nav = (interior[:, None] * dim + np.arange(dim)).ravel()
    if body_force is None:
        b = jnp.zeros((len(interior), dim), points.dtype)
    else:
        b = evaluate(body_force, points[interior], t, dim)
    f = f.at[nav].set(-b.ravel())
    gT = _group_values(points, plan.t_particle, plan.t_src, bcs, t, dim, "t")
    gV = _group_values(points, plan.v_particle, plan.v_src, bcs, t, dim, "v")
    f = f.at[plan.t_particle * dim + plan.t_slot].set(gT)
    return f.at[plan.v_particle * dim + plan.v_slot].set(gV)


@functools.lru_cache(maxsize=8)
def _rhs_kernel(structure: Structure):
    # The interior's index arrays (N long) are arguments, not constants of the program; the
    # boundary rows' are closed over.
    @functools.partial(jax.jit, static_argnames=("treedef", "fns", "t"))
    def run(points, arrays, interior, nav, *, treedef, fns, t):
        bcs, body_force = merge_callables(treedef, fns, arrays)
        return _rhs(structure, points, bcs, body_force, t, interior, nav)

    return run


# The pattern's nnz-long index arrays go into the static kernel as arguments: closed over,
# they were constants, copied into each compiled executable and kept alive by this cache
# (Lame N = 20k, k = 60: resident 1.91 -> 1.78 GB when the first factorisation starts).
_PATTERN_ARRAYS = (
    "indptr",
    "indices",
    "_row_ids",
    "n_keep",
    "t_keep",
    "to_csr",
    "t_unique",
    "from_blocks",
    "row_source",
)


def _equilibrated(structure: Structure, arrays, d2, d1, lam, mu, f):
    """``(data * scale[rows], f * scale)``: K's CSR data and the right-hand side, rows
    equilibrated (:func:`equilibrated_values`).

    Navier rows scale like E/h^2, traction rows like E/h, value rows like 1. Any positive row
    scaling leaves the solution (and its derivatives) unchanged, so the scale is held out of
    differentiation.
    """
    pattern = dataclasses.replace(structure.pattern, **arrays)
    data, scale = equilibrated_values(pattern, structure.plan, d2, d1, lam, mu, structure.dim)
    return data, f * scale, pattern


@functools.lru_cache(maxsize=8)
def _static_kernel(structure: Structure, solver):
    """``u [N, dim]``: the differentiable solve, with the host solve as a callback.

    Keyed on the solver as well: structures compare by content, and each discretisation's
    callback must factor with its own solver (its options, its cache)."""

    @jax.jit
    def run(d2, d1, lam, mu, f, arrays):
        data, b, pattern = _equilibrated(structure, arrays, d2, d1, lam, mu, f)
        s = linear_solve(solver, data, b, pattern)
        return s.reshape(structure.n, structure.dim)

    return functools.partial(run, arrays=_pattern_arrays(structure))


@functools.lru_cache(maxsize=8)
def _system_kernel(structure: Structure):
    """The equilibrated system alone: with no host callback in it, JAX's persistent cache
    keeps its compiled program between processes (one with a callback is never stored)."""

    @jax.jit
    def run(d2, d1, lam, mu, f, arrays):
        return _equilibrated(structure, arrays, d2, d1, lam, mu, f)[:2]

    return functools.partial(run, arrays=_pattern_arrays(structure))


def _solve_concrete(structure: Structure, d2, d1, lam, mu, f):
    """What ``_static_kernel`` computes, for concrete inputs outside any trace: the system in
    one jitted program, then the same host solve that the kernel's callback runs."""
    # The values depend on the weights (one set per discretisation) and the Lame parameters.
    material = tuple(np.asarray(v).tobytes() for v in (lam, mu))
    structure.solver.new_inputs((id(d2), id(d1), material))
    data, b = _system_kernel(structure)(d2, d1, lam, mu, f)
    b = np.asarray(b)
    # The host view of a concrete JAX array keeps its buffer: the factor may keep it as is.
    s = structure.solver.solve(np.asarray(data), b, False, persistent=True).astype(b.dtype)
    return jax.device_put(s.reshape(structure.n, structure.dim))


def _pattern_arrays(structure: Structure) -> dict:
    return {name: getattr(structure.pattern, name) for name in _PATTERN_ARRAYS}  # numpy


@functools.lru_cache(maxsize=8)
def _unit_values_kernel(structure: Structure):
    """CSR data of K with Lame parameters 1 (the rigid-motion check's matrix)."""

    @jax.jit
    def run(d2, d1, arrays):
        pattern = dataclasses.replace(structure.pattern, **arrays)
        return matrix_values(pattern, structure.plan, d2, d1, 1.0, 1.0, structure.dim)

    return functools.partial(run, arrays=_pattern_arrays(structure))


@functools.partial(jax.jit, static_argnames=("dim", "dtype"))
def _lame(material: Material, dim: int, dtype=None):
    lam, mu = material.lame(dim)
    if dtype is not None:
        lam, mu = jnp.asarray(lam, dtype), jnp.asarray(mu, dtype)
    return lam, mu


@functools.lru_cache(maxsize=8)
def _stress_kernel(structure: Structure):
    # The neighbour table is an argument (``Discretization.neighbours_device``): closed over,
    # it would be a constant of the program, copied into each executable and into each
    # persistent-cache entry, one per cloud.
    dim = structure.dim

    @jax.jit
    def run(D1, u, lam, mu, nbr):
        grad = jnp.einsum("nkb,nka->nab", D1, u[nbr])  # grad[n, a, b] = d u_a / d x_b
        eps = 0.5 * (grad + jnp.swapaxes(grad, 1, 2))
        tr = jnp.trace(eps, axis1=1, axis2=2)
        return lam * tr[:, None, None] * jnp.eye(dim) + 2 * mu * eps

    return run


def stress(disc: Discretization, u, material: Material | None = None):
    """Cauchy stress ``sigma = lam tr(eps) I + 2 mu eps`` at every particle.

    Args:
        disc: the discretisation.
        u: ``[N, dim]`` displacement.
        material: overrides the problem's material.

    Returns:
        ``[N, dim, dim]``.
    """
    disc = as_discretization(disc)
    material = disc.problem.material if material is None else material
    lam, mu = _lame(material, disc.dim)
    u = jnp.asarray(u)
    if u.shape != (disc.n, disc.dim):
        raise ValueError(f"stress: `u` has shape {u.shape}; expected {(disc.n, disc.dim)}.")
    return _stress_kernel(disc.structure)(
        disc.first_derivatives, u, lam, mu, disc.neighbours_device
    )


# Rigid-body check per structure: None (all motions pinned) or the ValueError's message.
_RIGID_CHECKED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
RIGID_TOL = 1e-8  # |K r| / |r| below this (row-equilibrated K): rigid motion r is free


def _rigid_modes(points):
    """``[N dim, m]`` rigid motions (translations, then rotations) with unit max-norm, and
    their names."""
    x = np.asarray(points, np.float64)
    n, dim = x.shape
    c = x - x.mean(axis=0)
    c = c / max(np.abs(c).max(), 1e-300)
    modes, names = [], []
    for a in range(dim):
        r = np.zeros((n, dim))
        r[:, a] = 1.0
        modes.append(r), names.append(f"translation along {'xyz'[a]}")
    planes = [(0, 1)] if dim == 2 else [(1, 2), (2, 0), (0, 1)] if dim == 3 else []
    for a, b in planes:
        r = np.zeros((n, dim))
        r[:, a], r[:, b] = -c[:, b], c[:, a]
        axis = "z" if dim == 2 else "xyz"[3 - a - b]
        modes.append(r / np.abs(r).max()), names.append(f"rotation about {axis}")
    return np.stack([m.ravel() for m in modes], axis=1), names


def check_rigid_motions(disc: Discretization):
    """Raise ``ValueError`` if the boundary conditions leave a rigid motion free.

    Translations and rotations are exact null vectors of the Navier and traction rows (the
    operators reproduce linear fields), so ``K`` is singular exactly when the value rows
    (Displacement, Symmetry normals, Mixed displacement components) do not pin every one of
    them; such a system factorises without complaint and gives displacements of ~1e12. The
    check applies ``K`` (Lame parameters 1, rows equilibrated) to the rigid motions and looks
    for combinations it maps to ~0: the null space does not depend on the material or on the
    BC values, so it runs once per structure. Skipped when the weights are traced.
    """
    st = disc.structure
    if isinstance(disc.d2, jax.core.Tracer) or any(
        isinstance(v, jax.core.Tracer) for v in (*disc.d2.values(), *disc.d1.values())
    ):
        return
    if st not in _RIGID_CHECKED:
        import scipy.sparse as sp

        p = st.pattern
        with eager():  # concrete weights inside a user's jit: evaluate, do not stage
            data = np.asarray(_unit_values_kernel(st)(disc.d2, disc.d1))
        A = sp.csr_matrix((data, p.indices, p.indptr), shape=p.shape)
        row = np.maximum(abs(A).max(axis=1).toarray().ravel(), 1e-300)
        R, names = _rigid_modes(np.asarray(disc.points))
        C = (A @ R) / row[:, None]
        _, s, vt = np.linalg.svd(C, full_matrices=False)
        free = vt[s <= RIGID_TOL * np.sqrt(R.shape[0])]
        msg = None
        if len(free):
            weight = np.sum(free**2, axis=0)  # share of each basis motion in the null space
            named = [nm for nm, w in zip(names, weight, strict=True) if w > 0.5]
            which = ", ".join(named) if named else "a combination of " + ", ".join(names)
            msg = (
                f"solve_static: the boundary conditions leave {len(free)} rigid-body "
                f"motion(s) free ({which}), so the system is singular. Add a Displacement "
                f"(or Symmetry, or a Mixed displacement component) on boundary sets that "
                f"pin them, e.g. mf.Displacement on one edge or Symmetry on two "
                f"non-parallel edges."
            )
        _RIGID_CHECKED[st] = msg
    if _RIGID_CHECKED[st] is not None:
        raise ValueError(_RIGID_CHECKED[st])


def solve_static(problem_or_disc, material=None, bcs=None, body_force=None) -> StaticSolution:
    """Solve the collocated static system ``K s = f`` (paper eq. 11).

    Differentiable (``grad``, ``jvp``, ``jacfwd``) with respect to material values, BC and
    body-force values, and particle positions through ``disc.with_points``; vmappable over
    material and load values. Tangent and adjoint solves reuse the primal factorisation.

    Args:
        problem_or_disc: an :class:`Problem` (discretised with defaults) or a discretisation.
        material, bcs, body_force: per-call replacements of the problem's (same tags, kinds
            and plane).

    Returns:
        :class:`StaticSolution` with ``displacement`` ``[N, dim]`` and ``stress`` ``[N, dim, dim]``.

    Raises:
        ValueError: the boundary conditions leave a rigid-body motion free (named).

    Example:
        >>> sol = mf.solve_static(mf.discretize(problem))
        >>> g = jax.grad(lambda E: sol_loss(mf.solve_static(disc, material=mf.Material(E=E))))(1.0)
    """
    disc = as_discretization(problem_or_disc)
    material, bcs, body_force = resolve(disc, material, bcs, body_force)
    check_rigid_motions(disc)
    lam, mu = _lame(material, disc.dim, disc.points.dtype)
    f = assemble_rhs(disc, bcs, body_force, 0.0)
    if under_trace():  # jit, grad, vmap: the differentiable kernel
        u = _static_kernel(disc.structure, disc.structure.solver)(disc.d2, disc.d1, lam, mu, f)
    else:
        u = _solve_concrete(disc.structure, disc.d2, disc.d1, lam, mu, f)
    sigma = _stress_kernel(disc.structure)(
        disc.first_derivatives, u, lam, mu, disc.neighbours_device
    )
    return StaticSolution(u, sigma)
