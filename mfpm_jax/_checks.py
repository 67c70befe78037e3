"""Input validation shared by the host-side (numpy) stages.

Every structural mistake is caught here, before anything is traced, with a message that names
the argument, what was wrong, and the fix.
"""

from __future__ import annotations

import contextlib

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


def eager():
    """``jax.ensure_compile_time_eval()`` under an outer trace, else a no-op context.

    Host set-up on concrete values (operator weights, critical_dt) called from inside a user's
    jit/grad must run eagerly rather than be staged into the caller's trace. Outside a trace
    the context would only make jitted kernels run op by op, one compile per primitive.
    """
    if isinstance(jnp.zeros(()) + 0, jax.core.Tracer):
        return jax.ensure_compile_time_eval()
    return contextlib.nullcontext()


# Peak resident bytes per entry of the block pattern (N k dim^2 entries), and a fixed part for
# the JAX runtime and compiled kernels: fitted so that the estimate bounds the peak resident
# sets of the Kirsch (2D, k = 21, direct) and Lame (3D, k = 60) runs from above
# (benchmarks/README.md, "CLI memory estimate").
BYTES_PER_ENTRY = 800
BASE_BYTES = 6e8


def memory_estimate(n: int, k: int, dim: int) -> float:
    """Upper estimate in bytes of a scene run's peak memory from N, k and the dimension."""
    return BASE_BYTES + BYTES_PER_ENTRY * float(n) * float(k) * dim * dim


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

    The values are evaluated at ``t`` (the statics' time, and a dynamic run's first step).
    Traced values (inside ``jit``, ``grad`` or ``vmap``) cannot be checked on the host and are
    skipped: there a non-finite value shows as a NaN result, or as ``result = 1`` of
    ``simulate``.
    """
    from ._problem import Mixed, Symmetry, evaluate, evaluate_scalar

    x = disc.points
    if is_traced(x):
        return
    dim = disc.dim
    tags = np.asarray(disc.problem.cloud.tags).reshape(disc.n, -1)
    with eager():
        for tag, bc in bcs.items():
            if isinstance(bc, Symmetry):
                continue
            idx = np.flatnonzero((tags == tag).any(axis=1))
            if isinstance(bc, Mixed):
                parts = [
                    (f"{kind} component {c}", evaluate_scalar(v, x[idx], t))
                    for kind, table in (
                        ("displacement", bc.displacement),
                        ("traction", bc.traction),
                    )
                    for c, v in table.items()
                ]
            else:
                parts = [("value", evaluate(bc.value, x[idx], t, dim))]
            for what, vals in parts:
                _raise_if_not_finite(vals, idx, f"boundary tag {tag} ({type(bc).__name__} {what})")
        if body_force is not None:
            idx = np.asarray(disc.plan.interior)
            _raise_if_not_finite(evaluate(body_force, x[idx], t, dim), idx, "`body_force`")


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
