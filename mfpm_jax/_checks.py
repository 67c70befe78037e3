"""Input validation shared by the host-side (numpy) stages.

Every structural mistake is caught here, before anything is traced, with a message that names
the argument, what was wrong, and the fix.
"""

from __future__ import annotations

import contextlib
import functools

import jax
import jax.numpy as jnp
import numpy as np


def is_traced(x) -> bool:
    """True if ``x`` (or any leaf of it) is a JAX tracer."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x))


def host_array(x, name: str, func: str) -> np.ndarray:
    """Return ``x`` as a float64 numpy array, refusing tracers.

    Host-only stages (neighbour search, Voronoi cells) cannot run under ``jit`` or ``grad``.
    """
    if is_traced(x):
        raise ValueError(
            f"{func}: `{name}` is a JAX tracer, but {func} is host-only (it runs numpy/scipy "
            f"once, outside jit/grad). Call it on concrete arrays; to differentiate with "
            f"respect to particle positions use `disc.with_points(points)` instead."
        )
    return np.asarray(x, dtype=np.float64)


def check_points(points, func: str = "points", name: str = "points") -> np.ndarray:
    """Validate a point cloud: ``[N, dim]``, dim in {1, 2, 3}, finite, no duplicates."""
    p = host_array(points, name, func)
    if p.ndim == 1:
        raise ValueError(
            f"{func}: `{name}` has shape {p.shape}; expected [N, dim]. "
            f"For a 1D cloud pass points[:, None]."
        )
    if p.ndim != 2 or p.shape[1] not in (1, 2, 3):
        raise ValueError(
            f"{func}: `{name}` has shape {p.shape}; expected [N, dim] with dim in {{1, 2, 3}}."
        )
    if p.shape[0] < 2:
        raise ValueError(f"{func}: `{name}` holds {p.shape[0]} point(s); at least 2 are needed.")
    bad = np.flatnonzero(~np.isfinite(p).all(axis=1))
    if bad.size:
        raise ValueError(
            f"{func}: `{name}` has NaN or inf coordinates at particle(s) "
            f"{_head(bad)}; remove or fix them."
        )
    return p


def check_no_duplicates(p: np.ndarray, tree, func: str, name: str = "points") -> None:
    """Raise if two particles coincide (to 1e-12 of the cloud's extent)."""
    extent = float(np.max(np.ptp(p, axis=0))) or 1.0
    pairs = tree.query_pairs(1e-12 * extent, output_type="ndarray")
    if len(pairs):
        i, j = pairs[0]
        raise ValueError(
            f"{func}: `{name}` has {len(pairs)} duplicate pair(s), e.g. particles {i} and {j} "
            f"at {p[i].tolist()}; remove duplicates (np.unique(points, axis=0))."
        )


def _head(idx, n: int = 8) -> str:
    idx = np.asarray(idx).ravel()
    s = ", ".join(str(int(i)) for i in idx[:n])
    return s + (f", ... ({idx.size} in all)" if idx.size > n else "")


head = _head


def under_trace() -> bool:
    """True inside a ``jit``/``grad``/``vmap`` trace (or ``ensure_compile_time_eval``)."""
    try:
        from jax._src import core

        return not core.trace_state_clean()
    except (ImportError, AttributeError):  # an operation's result is a tracer inside a trace
        return isinstance(jnp.zeros(()) + 0, jax.core.Tracer)


def eager():
    """``jax.ensure_compile_time_eval()`` under an outer trace, else a no-op context.

    Host set-up on concrete values (operator weights, critical_dt) called from inside a user's
    jit/grad must run eagerly rather than be staged into the caller's trace. Outside a trace
    the context would only make jitted kernels run op by op, one compile per primitive.
    """
    if under_trace():
        return jax.ensure_compile_time_eval()
    return contextlib.nullcontext()


# A jitted function cannot take a boundary function as an argument: the callables of a load
# tree (bcs, body force) become static arguments, hashed by identity, and its arrays stay
# traced arguments, so that one compiled program serves every value of the same shapes.


def split_callables(tree):
    """``(treedef, fns, arrays)``: ``fns`` holds the callable leaves (None elsewhere),
    ``arrays`` the others (None where a callable was)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    fns = tuple(v if callable(v) else None for v in leaves)
    return treedef, fns, [None if callable(v) else v for v in leaves]


def merge_callables(treedef, fns, arrays):
    """The inverse of :func:`split_callables`."""
    leaves = [f if f is not None else a for f, a in zip(fns, arrays, strict=True)]
    return jax.tree_util.tree_unflatten(treedef, leaves)


def hashable(*args) -> bool:
    """Whether ``args`` can be static arguments of a jitted function."""
    try:
        hash(args)
    except TypeError:
        return False
    return True


# Errors that a boundary function written with numpy (not traceable) raises under jit; the
# loads are then evaluated eagerly, as on the first call of such a function.
NOT_TRACEABLE = (
    jax.errors.ConcretizationTypeError,
    jax.errors.TracerArrayConversionError,
    jax.errors.TracerIntegerConversionError,
)


# Peak resident bytes per entry of the block pattern (N k dim^2 entries), and a fixed part for
# the JAX runtime and compiled kernels: fitted so that the estimate bounds the peak resident
# sets of the Kirsch (2D, k = 21, SuperLU) and Lame (3D, k = 60) runs from above, and in 2D
# with PARDISO (its mixed-precision LU) those of Kirsch at orders 2 and 4 (benchmarks/README.md,
# "CLI memory estimate").
BYTES_PER_ENTRY = 800
BYTES_PER_ENTRY_2D_PARDISO = 300
BASE_BYTES = 6e8


def memory_estimate(n: int, k: int, dim: int, pardiso: bool | None = None) -> float:
    """Upper estimate in bytes of a scene run's peak memory from N, k and the dimension;
    ``pardiso``: whether the direct solver is PARDISO (None: whether it loads here)."""
    if pardiso is None:
        from ._linsolve import available

        pardiso = available("pardiso")
    per = BYTES_PER_ENTRY_2D_PARDISO if pardiso and dim < 3 else BYTES_PER_ENTRY
    return BASE_BYTES + per * float(n) * float(k) * dim * dim


def available_memory() -> float | None:
    """Bytes of memory available to a new allocation (``MemAvailable``), or None if unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        pass
    try:
        import os

        return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_finite_loads(disc, bcs, body_force, t: float = 0.0) -> None:
    """Raise if a boundary or body-force value is NaN or inf, naming the tag and particles.

    The values are evaluated at ``t`` (the statics' time, and a dynamic run's first step) on
    every particle of each tag and on the interior particles, in one jitted program. Traced
    values (inside ``jit``, ``grad`` or ``vmap``) cannot be checked on the host and are
    skipped: there a non-finite value shows as a NaN result, or as ``result = 1`` of
    ``simulate``.
    """
    from ._problem import Symmetry

    x = disc.points
    if is_traced(x):
        return
    tags = np.asarray(disc.problem.cloud.tags).reshape(disc.n, -1)
    tag_idx = {
        int(tag): np.flatnonzero((tags == tag).any(axis=1))
        for tag, bc in bcs.items()
        if not isinstance(bc, Symmetry)
    }
    interior = np.asarray(disc.plan.interior) if body_force is not None else None
    checks = _checked_loads(bcs, body_force, tag_idx)
    treedef, fns, arrays = split_callables((bcs, body_force))
    flags = None
    with eager():
        if isinstance(t, (int, float)) and hashable(treedef, fns) and not is_traced(arrays):
            try:
                flags = _finite_flags(
                    x, arrays, tag_idx, interior, treedef=treedef, fns=fns, t=t, dim=disc.dim
                )
            except NOT_TRACEABLE:
                flags = None
        if flags is None:
            flags = [
                _finite_rows(_load_value(v, scalar, x[_at(key, tag_idx, interior)], t, disc.dim))
                for _, key, v, scalar in checks
            ]
    for (what, key, _, _), ok in zip(checks, flags, strict=True):
        if is_traced(ok):
            continue
        ok = np.asarray(ok)
        if not ok.all():
            idx = _at(key, tag_idx, interior)
            raise ValueError(
                f"{what} is NaN or inf at particle(s) {_head(idx[~ok])}; make the "
                f"value (or the function at those points) finite."
            )


def _checked_loads(bcs, body_force, tag_idx):
    """``[(what, key, value, scalar)]``: each value that :func:`check_finite_loads` checks, on
    the particles ``tag_idx[key]`` (``key`` None: the interior); ``scalar`` for Mixed."""
    from ._problem import Mixed

    out = []
    for tag in sorted(tag_idx):
        bc = bcs[tag]
        if isinstance(bc, Mixed):
            for kind, table in (("displacement", bc.displacement), ("traction", bc.traction)):
                for c, v in table.items():
                    out.append((f"boundary tag {tag} (Mixed {kind} component {c})", tag, v, True))
        else:
            out.append((f"boundary tag {tag} ({type(bc).__name__} value)", tag, bc.value, False))
    if body_force is not None:
        out.append(("`body_force`", None, body_force, False))
    return out


def _at(key, tag_idx, interior):
    return interior if key is None else tag_idx[key]


def _load_value(value, scalar, x, t, dim):
    from ._problem import evaluate, evaluate_scalar

    return evaluate_scalar(value, x, t) if scalar else evaluate(value, x, t, dim)


def _finite_rows(vals):
    """``[n]`` whether each row of ``[n, ...]`` values is finite."""
    return jnp.all(jnp.isfinite(vals).reshape(vals.shape[0], -1), axis=1)


@functools.partial(jax.jit, static_argnames=("treedef", "fns", "t", "dim"))
def _finite_flags(x, arrays, tag_idx, interior, *, treedef, fns, t, dim):
    bcs, body_force = merge_callables(treedef, fns, arrays)
    return [
        _finite_rows(_load_value(v, scalar, x[_at(key, tag_idx, interior)], t, dim))
        for _, key, v, scalar in _checked_loads(bcs, body_force, tag_idx)
    ]


def check_finite_initial(value, points, name: str) -> None:
    """Raise if an initial field (``u0``/``v0``: ``[N, dim]`` or ``f(x)``) has NaN or inf."""
    if value is None or is_traced(points):
        return
    with eager():
        vals = value(points) if callable(value) else value
        _raise_if_not_finite(vals, np.arange(len(points)), f"`{name}`")


def _raise_if_not_finite(vals, idx, what: str) -> None:
    if is_traced(vals):
        return
    v = np.asarray(vals, dtype=np.float64).reshape(len(idx), -1)
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise ValueError(
            f"{what} is NaN or inf at particle(s) {_head(np.asarray(idx)[bad])}; make the "
            f"value (or the function at those points) finite."
        )
