"""Host-side set-up of a dynamic run: everything the pure step needs, computed once.

:func:`prepare` returns a :class:`Prepared` pytree (the condensed operator arrays, the
particle positions, rho, the growth bound, the damping coefficients) whose static metadata
(:class:`Static`) holds what sets shapes and code (the layout of the dofs, dt, the scheme),
and a :class:`Plan` of host numbers for the driver (step count, critical step, scale).
Operator data are arguments of the jitted step, never closed-over constants, so a second
call with new material values reuses the compiled code and a sharded driver can pass its own
blocks.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import eager, head, is_traced, under_trace
from ._condense import blocks, boundary_method, condensed_arrays
from ._lru import kept
from ._problem import evaluate
from ._solve import body_force_at, boundary_rhs
from ._spectral import critical_dt
from ._stabilize import resolve_stabilization

__all__ = [
    "Layout",
    "Static",
    "Prepared",
    "Plan",
    "layout",
    "prepare",
    "split_static",
    "SAFETY",
    "GROWTH_BOUND",
    "MAX_STEPS",
]

SAFETY = 0.9  # dt = SAFETY * critical step when dt is None
GROWTH_BOUND = 1e6  # a state larger than this times the problem's displacement scale has blown up
# Largest step count simulate starts without max_steps= being raised: 1e7 steps of the 2D bar
# at N = 1e5 take about 10 hours on one CPU (3.7 ms a step, benchmarks/README.md).
MAX_STEPS = 10_000_000
_JIT_CACHE = 32  # jitted kernels kept, all runs together (least recently used dropped)


@dataclasses.dataclass(frozen=True, eq=False)
class Layout:
    """Host index maps of the dofs of one structure (compared by identity).

    Attributes:
        structure: the discretisation's :class:`~mfpm_jax._discretize.Structure`.
        plan: its row plan; n, dim: particle count and dimension.
        I, B: ``[nI]``, ``[nB]`` interior / boundary dofs (``particle * dim + component``).
        loc_t, loc_v: positions in B of the traction and value rows' dofs.
    """

    structure: object
    plan: object
    n: int
    dim: int
    I: np.ndarray
    B: np.ndarray
    loc_t: np.ndarray
    loc_v: np.ndarray

    @property
    def nI(self):
        return len(self.I)

    @property
    def nB(self):
        return len(self.B)


@functools.lru_cache(maxsize=8)
def layout(structure) -> Layout:
    bl = blocks(structure)
    plan, dim = structure.plan, structure.dim
    locmap = np.empty(structure.n * dim, np.int64)
    locmap[bl.B] = np.arange(len(bl.B))
    return Layout(
        structure,
        plan,
        structure.n,
        dim,
        bl.I,
        bl.B,
        locmap[plan.t_particle * dim + plan.t_slot],
        locmap[plan.v_particle * dim + plan.v_slot],
    )


@dataclasses.dataclass(frozen=True)
class Static:
    """What sets the step's shapes and code (hashable; a change recompiles).

    Attributes:
        layout: the dof layout; dt: the step; save_every: steps per saved frame.
        kind, p: the resolved stabilisation (``"none"``, ``"rayleigh"``, ``"caughey"``,
            ``"hyperviscosity"``) and its power.
        remat: ``jax.checkpoint`` the saved groups (simulate's ``checkpoint=``).
        boundary_solver: the resolved K_BB recovery (``_condense.boundary_method``).
    """

    layout: Layout
    dt: float
    save_every: int
    kind: str
    p: int
    remat: bool
    boundary_solver: str = "auto"


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["ops", "points", "rho", "bound", "beta", "hv", "index"],
    meta_fields=["static"],
)
@dataclasses.dataclass(frozen=True)
class Prepared:
    """The arrays of a dynamic run (a pytree; traced where the material or points are).

    Attributes:
        ops: condensed operator arrays (:func:`mfpm_jax._condense.condensed_arrays`).
        points: ``[N, dim]`` positions, where loads are evaluated.
        rho: ``[]`` density; bound: ``[]`` growth bound on ``max |s|`` (inf when unknown).
        beta: ``[]`` Caughey / Rayleigh coefficient (0 otherwise).
        hv: hyperviscosity ``(w [N, K] Laplacian weights, scale [N])``, or None.
        static: :class:`Static`.
        index: ``{"I": [nI], "B": [nB]}`` int32 dofs of the layout (and ``"nbr"``, the
            ``[N, K]`` neighbour table, with hyperviscosity) as device arrays: arguments of
            the step, where the layout's host copies would be constants of its program.
    """

    ops: dict
    points: jax.Array
    rho: jax.Array
    bound: jax.Array
    beta: jax.Array
    hv: tuple | None
    static: Static
    index: dict | None = None


@dataclasses.dataclass(frozen=True)
class Plan:
    """Host numbers of a run: ``n_steps`` of ``dt`` (``t_end / n_steps``), ``n_saves`` full
    saved groups and ``rest`` steps after them, the critical step, the displacement scale
    (None when traced) and the resolved stabilisation."""

    t_end: float
    dt: float
    n_steps: int
    n_saves: int
    rest: int
    dt_crit: float
    scale: float | None
    res: object


def split_static(tree):
    """``(arrays, static)``: a pytree's array leaves, and a hashable rest (the tree structure
    and every non-array leaf, e.g. load functions, kept by reference)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    arrays, others = [], []
    for i, leaf in enumerate(leaves):
        if callable(leaf) or leaf is None:
            others.append((i, leaf))
        else:
            arrays.append(leaf)
    return arrays, (treedef, len(leaves), tuple(others))


def join_static(arrays, static):
    treedef, n, others = static
    leaves, it, fixed = [None] * n, iter(arrays), dict(others)
    for i in range(n):
        leaves[i] = fixed[i] if i in fixed else next(it)
    return jax.tree_util.tree_unflatten(treedef, leaves)


_JITTED: collections.OrderedDict = collections.OrderedDict()


def jitted(fn, key, **jit_kw):
    """``jax.jit(functools.partial(fn, key))``, one per (fn, key), least recently used
    dropped beyond ``_JIT_CACHE``. The key holds the static objects themselves (layouts, load
    functions, observers), so an entry can never be matched by a new object that reuses a
    freed one's id; dropping an entry frees its compiled code."""
    k = (fn, key, tuple(sorted(jit_kw.items())))
    return kept(_JITTED, k, lambda: jax.jit(functools.partial(fn, key), **jit_kw), _JIT_CACHE)


def initial(value, x, dim, name, interior):
    """``[N, dim]`` initial field from None / an array / ``f(x)``; a concrete non-finite value
    at an interior particle (the values used) raises ``ValueError`` naming the particles."""
    if value is None:
        return jnp.zeros_like(x)
    if callable(value):
        v = evaluate(lambda y, t: value(y), x, 0.0, dim)
    else:
        v = jnp.asarray(value, x.dtype)
        if v.shape != x.shape:
            raise ValueError(
                f"simulate: `{name}` has shape {v.shape}; expected {x.shape} "
                "([N, dim] in the cloud's order) or a function f(x) -> [n, dim]."
            )
    if not is_traced(v):
        bad = interior[~np.isfinite(np.asarray(v)[interior]).all(axis=1)]
        if bad.size:
            raise ValueError(
                f"simulate: `{name}` is NaN or inf at interior particle(s) "
                f"{head(bad)}; give finite initial values (boundary values are "
                "not used: they follow from the boundary conditions)."
            )
    return v


def _peak_at(key, points, arrays, L, E, t):
    """Largest load-driven displacement estimate at time t: value rows' |g|, traction
    |g| L / E, body force |b| L^2 / E."""
    lay, load_static = key
    bcs, body_force = join_static(arrays, load_static)
    view = _LoadView(lay.plan, points, lay.dim)
    gT, gV = boundary_rhs(view, bcs, t)
    out = [jnp.max(jnp.abs(gV), initial=0.0), jnp.max(jnp.abs(gT), initial=0.0) * L / E]
    if body_force is not None:
        out.append(jnp.max(jnp.abs(body_force_at(view, body_force, t))) * L * L / E)
    return jnp.max(jnp.stack(out))


def _peaks(key, points, arrays, L, E, ts):
    return jnp.max(jax.vmap(lambda t: _peak_at(key, points, arrays, L, E, t))(ts))


class _LoadView:
    # the attributes boundary_rhs / body_force_at read from a discretisation
    def __init__(self, plan, points, dim):
        self.plan, self.points, self.dim = plan, points, dim


# What sampling a load function under a trace or on the host may raise when it cannot be
# vmapped over t (or evaluated at all there).
_SAMPLE_ERRORS = (
    jax.errors.ConcretizationTypeError,
    jax.errors.TracerBoolConversionError,
    TypeError,
    ValueError,
)


def displacement_scale(disc, material, bcs, body_force, t_end, U0, V0):
    """A characteristic displacement, for the growth bound.

    Concrete inputs give a float (host). Under a trace (``jit``, ``grad``, ``vmap``, or any
    traced material, load, initial value or position) the same estimate is computed from the
    run's own values inside the program, as a traced scalar, so that growth past the bound is
    detected there too; None only where the loads cannot be sampled under the trace.

    The loads are sampled at up to 1025 times (one ``vmap`` over time, jitted and compiled
    once per load set and size on the host), so a short pulse in a long run is not missed;
    loads that cannot be vmapped over t fall back to 33 samples.
    """
    x = disc.points
    lay = layout(disc.structure)
    nB = max(len(lay.plan.t_particle) + len(lay.plan.v_particle), 1)
    # a fixed count (not tied to n_steps) so the kernel is compiled once per size
    n_t = int(min(1025, max(33, 20_000_000 // (nB + len(lay.plan.interior)))))
    arrays, static = split_static((bcs, body_force))
    key = (lay, static)
    leaves = (x, material.E, material.rho, material.nu, U0, V0, arrays)
    if under_trace() or is_traced(leaves):
        try:  # inline: the estimate joins the traced program
            scale = _scale(key, disc.dim, x, arrays, material, t_end, n_t, U0, V0, _peaks)
        except _SAMPLE_ERRORS:
            return None
        return jax.lax.stop_gradient(scale)
    try:
        peaks = lambda key, *a: jitted(_peaks, key)(*a)  # noqa: E731  compiled once, kept
        return float(_scale(key, disc.dim, x, arrays, material, t_end, n_t, U0, V0, peaks))
    except (jax.errors.ConcretizationTypeError, TypeError):
        return None


def _scale(key, dim, x, arrays, material, t_end, n_t, U0, V0, peaks):
    """:func:`displacement_scale`'s estimate as a JAX scalar, the loads' peak sampled by
    ``peaks`` over ``n_t`` times, or at 33 by :func:`_peak_at` where they cannot be vmapped
    over t."""
    x = jnp.asarray(x)
    L = jnp.max(jnp.ptp(x, axis=0))
    E = jnp.asarray(material.E, x.dtype)
    c = material.wave_speed(dim)
    try:
        ts = jnp.asarray(np.linspace(0.0, float(t_end), max(n_t, 2)), x.dtype)
        peak = peaks(key, x, arrays, L, E, ts)
    except _SAMPLE_ERRORS:
        ts = np.linspace(0.0, float(t_end), 33)
        peak = jnp.max(jnp.stack([_peak_at(key, x, arrays, L, E, float(t)) for t in ts]))
    scale = jnp.maximum(jnp.maximum(peak, jnp.max(jnp.abs(U0))), jnp.max(jnp.abs(V0)) * L / c)
    return jnp.where(scale > 0, scale, 1.0)


def plan_steps(disc, base, stab, t_end, dt, save_every, max_steps):
    """Check t_end / dt / save_every and the step count; returns a :class:`Plan` without the
    scale. ``base`` is the problem's concrete material (API.md: the dt check never uses a
    traced override)."""
    t_end = float(t_end)
    if not (t_end > 0 and math.isfinite(t_end)):
        raise ValueError(f"simulate: `t_end` = {t_end}; use a finite time > 0.")
    if isinstance(save_every, bool) or int(save_every) != save_every or save_every < 1:
        raise ValueError(f"simulate: `save_every` = {save_every!r}; use an int >= 1.")
    if isinstance(max_steps, bool) or int(max_steps) != max_steps or max_steps < 1:
        raise ValueError(f"simulate: `max_steps` = {max_steps!r}; use an int >= 1.")

    def count(dt_):
        n = max(1, math.ceil(t_end / dt_ - 1e-9))
        if n > max_steps:
            raise ValueError(
                f"simulate: t_end = {t_end:g} with dt = {dt_:.4g} needs {n:.4g} steps, above "
                f"max_steps = {int(max_steps):.4g}; shorten t_end, use a larger dt (up to the "
                f"critical step), or pass max_steps={n} if the run is meant to be that long."
            )
        return n

    if dt is not None:
        dt = float(dt)
        if not dt > 0:
            raise ValueError(f"simulate: `dt` = {dt}; use dt > 0 or dt=None.")
        count(dt)  # refuse an absurd run before the critical step's eigensolve
    res = resolve_stabilization(disc, base, stab)
    dt_crit = critical_dt(disc, base, stab)
    if dt is None:
        dt = SAFETY * dt_crit
    if dt > dt_crit * (1 + 1e-9):
        raise ValueError(
            f"simulate: `dt` = {dt:.4g} exceeds the critical step {dt_crit:.4g} of the "
            f"condensed operator with stabilization={res.kind!r} (critical_dt(disc, "
            f"stabilization={res.kind!r})); use dt <= {dt_crit:.4g} or dt=None"
            + (
                ", or stabilization=None for the undamped step "
                f"{critical_dt(disc, base, None):.4g}."
                if res.kind != "none"
                else "."
            )
        )
    n_steps = count(dt)
    dt = t_end / n_steps
    n_saves, rest = divmod(n_steps, int(save_every))
    return Plan(t_end, dt, n_steps, n_saves, rest, dt_crit, None, res)


def _hyperviscosity(disc, res):
    names = ("xx", "yy", "zz")[: disc.dim]
    w = sum(disc.ops.weights[a] for a in names)  # [N, K], 0 on padding
    scale = jnp.asarray((-1.0) ** (res.p + 1) * res.gamma * res.h ** (2 * res.p))
    return w, scale


def prepare(
    disc, material, plan: Plan, save_every: int, remat: bool, bound, boundary_solver="auto"
) -> Prepared:
    """The :class:`Prepared` arrays of a run (JAX; traced when the material or points are).

    The condensed operator is built here once, eagerly when everything is concrete (one
    compiled call), instead of inside every jitted chunk.
    """
    method = boundary_method(disc.structure, boundary_solver)
    lay = layout(disc.structure)
    res = plan.res
    x = disc.points
    lam, mu = material.lame(disc.dim)
    dtype = x.dtype
    lam, mu = jnp.asarray(lam, dtype), jnp.asarray(mu, dtype)
    ops = condensed_arrays(disc.structure, disc.d2, disc.d1, lam, mu, method)
    hv = _hyperviscosity(disc, res) if res.kind == "hyperviscosity" else None
    static = Static(lay, plan.dt, int(save_every), res.kind, res.p, bool(remat), method)
    return Prepared(
        ops,
        x,
        jnp.asarray(material.rho, dtype),
        jnp.asarray(bound, dtype),
        jnp.asarray(res.beta, dtype),
        hv,
        static,
        _index(lay, hv is not None),
    )


@functools.lru_cache(maxsize=8)
def _index(lay: Layout, with_neighbours: bool) -> dict:
    """:attr:`Prepared.index` of a layout, made once (concrete even under a trace)."""
    with eager():
        out = {"I": jnp.asarray(lay.I, jnp.int32), "B": jnp.asarray(lay.B, jnp.int32)}
        if with_neighbours:
            out["nbr"] = jnp.asarray(lay.structure.neighbours)
    return out
