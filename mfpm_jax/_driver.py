"""The driver: jitted chunks of saved groups of pure steps (``lax.scan``), host checks between.

A chunk scans ``m`` saved groups of ``save_every`` steps (``_step.step``) and returns the state
and the ``m`` recorded frames. Between chunks the host reads the state's status once (the
blow-up check is reduced once per chunk), reports progress and writes checkpoints. Under a
trace (grad / jit / vmap around simulate) there is no host between chunks: one chunk holds
every saved frame.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from . import _step
from ._prepare import jitted, join_static

__all__ = ["Kernels", "kernels", "chunk", "start", "tail"]


def _loads(load_static, arrays):
    bcs, body_force = join_static(arrays, load_static)
    return _step.Loads(bcs, body_force)


def _group(prep, loads, state, n):
    return jax.lax.fori_loop(0, n, lambda _, s: _step.step(prep, loads, s), state)


def chunk(fns, prep, state, arrays, m):
    """``m`` saved groups from ``state``: ``(state, frames)``, frames stacked over the groups.

    With ``prep.static.remat`` each saved group is a ``jax.checkpoint``, and blocks of about
    sqrt(m) groups are too, so that reverse-mode memory grows like the square root of the
    number of steps (plus the saved outputs) instead of linearly (benchmarks/gradients.py).
    """
    load_static, observe = fns
    loads = _loads(load_static, arrays)
    st = prep.static

    def saved_group(s, _):
        g = functools.partial(_group, prep, loads, n=st.save_every)
        s = (jax.checkpoint(g) if st.remat else g)(s)
        return s, _step.record(prep, loads, observe, s)

    if not st.remat or m < 4:
        return jax.lax.scan(saved_group, state, None, length=m)
    b = math.isqrt(m)
    nb, r = divmod(m, b)
    block = jax.checkpoint(lambda s, _: jax.lax.scan(saved_group, s, None, length=b))
    state, out = jax.lax.scan(block, state, None, length=nb)
    out = jax.tree_util.tree_map(lambda v: v.reshape((nb * b,) + v.shape[2:]), out)
    if r:
        state, tail_ = jax.lax.scan(saved_group, state, None, length=r)
        out = jax.tree_util.tree_map(lambda a, t: jnp.concatenate([a, t]), out, tail_)
    return state, out


def start(fns, prep, arrays, U0, V0):
    """``(state at step 0, frame 0 with a leading axis of 1)``."""
    load_static, observe = fns
    loads = _loads(load_static, arrays)
    state = _step.start(prep, loads, U0, V0)
    frame = _step.record(prep, loads, observe, state)
    return state, jax.tree_util.tree_map(lambda v: v[None], frame)


def tail(fns, prep, state, arrays, n):
    """The ``n`` steps after the last full saved group, and the final frame."""
    load_static, observe = fns
    loads = _loads(load_static, arrays)
    state = _group(prep, loads, state, n)
    frame = _step.record(prep, loads, observe, state)
    return state, jax.tree_util.tree_map(lambda v: v[None], frame)


class Kernels:
    """``start(prep, arrays, U0, V0)``, ``chunk(prep, state, arrays, m)`` and
    ``tail(prep, state, arrays, n)`` for one set of static loads and observer: jitted
    (``m`` and ``n`` static) when ``jit``, else plain functions for a caller's trace."""

    def __init__(self, fns, static, jit: bool):
        if jit:
            key = (fns, static)
            self.start = jitted(_bind(start), key)
            self.chunk = jitted(_bind(chunk), key, static_argnums=3)
            self.tail = jitted(_bind(tail), key, static_argnums=3)
        else:
            self.start = functools.partial(start, fns)
            self.chunk = functools.partial(chunk, fns)
            self.tail = functools.partial(tail, fns)


@functools.cache
def _bind(fn):
    # key = (fns, static): static is already in prep's treedef, the jit key needs only fns
    def bound(key, *args):
        return fn(key[0], *args)

    bound.__name__ = fn.__name__
    return bound


def kernels(load_static, observe, static, jit: bool) -> Kernels:
    return Kernels((load_static, observe), static, jit)
