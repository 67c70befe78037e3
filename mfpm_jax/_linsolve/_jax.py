"""``linear_solve``: a ``lax.custom_linear_solve`` whose solves run on the host."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._assembly import Pattern, matvec

__all__ = ["linear_solve"]


def _callback(host, data, b, trans: bool):
    def run(d, bb):
        return host.solve(d, bb, trans).astype(bb.dtype)

    return jax.pure_callback(
        run, jax.ShapeDtypeStruct(b.shape, b.dtype), data, b, vmap_method="sequential"
    )


def linear_solve(host, data, b, pattern: Pattern | None = None):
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
