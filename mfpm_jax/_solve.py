"""Static solve K s = f and stress recovery (differentiable, jit- and vmap-friendly)."""

from __future__ import annotations

import dataclasses
import functools
import weakref

import jax
import jax.numpy as jnp
import numpy as np

from ._assembly import matrix_values
from ._checks import check_finite_loads, eager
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
    """Static right-hand side: ``-b`` on Navier rows, BC values on boundary rows."""
    plan, dim = disc.plan, disc.dim
    f = jnp.zeros((disc.n * dim,), disc.points.dtype)
    b = body_force_at(disc, body_force, t)
    f = f.at[(plan.interior[:, None] * dim + np.arange(dim)).ravel()].set(-b.ravel())
    gT, gV = boundary_rhs(disc, bcs, t)
    f = f.at[plan.t_particle * dim + plan.t_slot].set(gT)
    return f.at[plan.v_particle * dim + plan.v_slot].set(gV)


# The pattern's nnz-long index arrays go into the static kernel as arguments: closed over,
# they were constants, copied into each compiled executable and kept alive by this cache
# (Lame N = 20k, k = 60: resident 1.91 -> 1.78 GB when the first factorisation starts).
_PATTERN_ARRAYS = ("indices", "row_ids", "n_keep", "t_keep", "to_csr", "t_unique")


@functools.lru_cache(maxsize=8)
def _static_kernel(structure: Structure):
    @jax.jit
    def run(d2, d1, lam, mu, f, arrays):
        pattern = dataclasses.replace(structure.pattern, **arrays)
        data = matrix_values(pattern, structure.plan, d2, d1, lam, mu, structure.dim)
        # Equilibrate rows: Navier rows scale like E/h^2, traction rows like E/h, value rows
        # like 1. Any positive row scaling leaves the solution (and its derivatives) unchanged,
        # so the scale is held out of differentiation.
        rows = pattern.row_ids
        r = jax.lax.stop_gradient(jax.ops.segment_max(jnp.abs(data), rows, num_segments=f.shape[0]))
        return linear_solve(structure.solver, data / r[rows], f / r, pattern)

    arrays = {name: getattr(structure.pattern, name) for name in _PATTERN_ARRAYS}  # numpy
    return functools.partial(run, arrays=arrays)


@functools.lru_cache(maxsize=8)
def _stress_kernel(structure: Structure):
    nbr = structure.neighbours  # numpy: a jnp constant made here could leak a tracer
    dim = structure.dim

    @jax.jit
    def run(D1, u, lam, mu):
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
    lam, mu = material.lame(disc.dim)
    u = jnp.asarray(u)
    if u.shape != (disc.n, disc.dim):
        raise ValueError(f"stress: `u` has shape {u.shape}; expected {(disc.n, disc.dim)}.")
    return _stress_kernel(disc.structure)(disc.first_derivatives, u, lam, mu)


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
            data = np.asarray(matrix_values(p, st.plan, disc.d2, disc.d1, 1.0, 1.0, st.dim))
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
    lam, mu = material.lame(disc.dim)
    f = assemble_rhs(disc, bcs, body_force, 0.0)
    dtype = disc.points.dtype
    s = _static_kernel(disc.structure)(
        disc.d2, disc.d1, jnp.asarray(lam, dtype), jnp.asarray(mu, dtype), f
    )
    u = s.reshape(disc.n, disc.dim)
    return StaticSolution(u, stress(disc, u, material))
