"""The driver: jitted chunks of saved groups of pure steps (``lax.scan``), host checks between.

A chunk scans ``m`` saved groups of ``save_every`` steps (``_step.step``) and returns the state
and the ``m`` recorded frames. Between chunks the host reads the state's status once (the
blow-up check is reduced once per chunk), reports progress and writes checkpoints
(:func:`run_chunks`, which the single-device and the sharded runs share). Under a trace
(grad / jit / vmap around simulate) there is no host between chunks: one chunk holds every
saved frame.
"""

from __future__ import annotations

import functools
import math
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _checkpoint, _step
from ._prepare import GROWTH_BOUND, jitted, join_static

__all__ = [
    "Kernels",
    "kernels",
    "chunk",
    "start",
    "tail",
    "run_chunks",
    "Schedule",
    "schedule",
    "saved_times",
    "kept_frames",
    "blow_up_error",
]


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


def _bar(frac, elapsed):
    w = 30
    k = int(round(w * frac))
    eta = elapsed / frac - elapsed if frac > 0 else 0.0
    sys.stderr.write(f"\r[{'#' * k}{'.' * (w - k)}] {100 * frac:5.1f}%  eta {eta:6.1f} s")
    sys.stderr.flush()


CHUNK_SAVES = 200  # saved groups per chunk by default: the host checks between them


class Schedule(NamedTuple):
    """How a run's steps are cut: ``n_saves`` groups of ``save_every`` steps, then ``rest``
    steps, scanned ``chunk`` groups at a time."""

    n_steps: int
    save_every: int
    chunk: int

    @property
    def n_saves(self) -> int:
        return self.n_steps // self.save_every

    @property
    def rest(self) -> int:
        return self.n_steps % self.save_every


def schedule(n_steps: int, save_every: int, chunk=None, traced: bool = False) -> Schedule:
    """The :class:`Schedule` of a run; ``chunk`` None: ``CHUNK_SAVES`` groups, or every group
    when traced (under grad / jit / vmap there is no host to report to between chunks)."""
    n_saves = n_steps // save_every
    if not chunk:
        chunk = max(n_saves, 1) if traced else max(1, min(n_saves, CHUNK_SAVES))
    return Schedule(int(n_steps), int(save_every), int(chunk))


def check_checkpoint_seconds(value, func: str) -> None:
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if value is not None and not (number and 0 < value < math.inf):
        raise ValueError(
            f"{func}: `checkpoint_seconds` = {value!r}; use a number of seconds > 0, or None "
            "to checkpoint every `checkpoint_every` chunks."
        )


def run_chunks(
    advance,
    finish,
    failed,
    state,
    frames,
    done,
    plan: Schedule,
    *,
    save=None,
    checkpoint_every=1,
    checkpoint_seconds=None,
    progress=False,
    partial=None,
):
    """The host loop of a run: chunks of saved groups until the last, a failure or Ctrl-C.

    Args:
        advance: ``advance(state, m) -> (state, frames)``, ``m`` saved groups.
        finish: ``finish(state, rest) -> (state, frame)``, the steps after the last group.
        failed: ``failed(state) -> bool``, the chunk's one host read of the blow-up check.
        state, frames, done: where the run stands: its state, the list of frame blocks so
            far (extended in place) and the saved groups done.
        plan: the run's :class:`Schedule`.
        save: ``save(state, n_done, n_frames) -> path`` writes a checkpoint (None: none),
            every ``checkpoint_every`` chunks, or where ``checkpoint_seconds`` is given once
            that many seconds have passed since the last one, and after the last full one.
        progress: ``True`` for a bar on stderr, or ``f(step, n_steps)`` after each chunk.
        partial: ``partial(state, frames, n_done) -> Trajectory``, the frames so far, which
            a ``KeyboardInterrupt`` carries (``.trajectory``); with ``save``, it is re-raised
            naming the checkpoint of the last chunk done. None (a traced run, whose frames
            are tracers): it is re-raised as it is.

    Returns:
        ``(state, done, fail, tail)``: ``fail`` where the check failed (no chunk runs after
        it; the last steps' too), ``tail`` where ``finish`` ran.
    """
    n_saves, rest, chunk = plan.n_saves, plan.rest, plan.chunk
    save_every, n_steps = plan.save_every, plan.n_steps
    t0, fail = time.perf_counter(), failed(state)
    committed, since, last = (state, done, len(frames)), 0, t0
    try:
        while done < n_saves and not fail:
            m = min(chunk, n_saves - done)
            state, out = advance(state, m)
            frames.append(out)
            done += m
            fail = failed(state)
            committed = (state, done, len(frames))
            since += 1
            due = (
                since >= checkpoint_every
                if checkpoint_seconds is None
                else time.perf_counter() - last >= checkpoint_seconds
            )
            if save is not None and not fail and (due or done == n_saves):
                save(*committed)
                since, last = 0, time.perf_counter()
            if callable(progress):
                progress(done * save_every, n_steps)
            elif progress:
                _bar(done / max(n_saves, 1), time.perf_counter() - t0)
    except KeyboardInterrupt as err:
        if partial is None:
            raise
        st, n_done, n_frames = committed
        traj = partial(st, frames[:n_frames], n_done)
        if save is None:
            err.trajectory = traj
            raise
        path = save(st, n_done, n_frames)
        raise _checkpoint.interrupted(path, n_done * save_every, n_steps, traj) from err
    tail = bool(rest) and not fail
    if tail:
        state, frame = finish(state, rest)
        frames.append(frame)
        fail = failed(state)
    if progress is True:
        sys.stderr.write("\n")
    return state, done, fail, tail


def saved_times(n_done, save_every, dt, n_steps, tail):
    """The times of frame 0, of ``n_done`` saved groups and (``tail``) of the last step."""
    return np.concatenate(
        [np.zeros(1), (1 + np.arange(n_done)) * save_every * dt]
        + ([np.array([n_steps * dt])] if tail else [])
    )


def kept_frames(times, failed_step, dt) -> int:
    """How many frames were saved before the failing step (all finite; at least frame 0)."""
    return max(int(np.searchsorted(times, (failed_step - 0.5) * dt)), 1)


def blow_up_error(who, code, failed_step, dt, dt_crit, scale, trajectory) -> RuntimeError:
    """The error a failed run raises: what failed and when, carrying its frames."""
    what = (
        "a non-finite state"
        if code == 1
        else f"the displacement grew past {GROWTH_BOUND:.0e} x its scale {scale:.3g}"
    )
    err = RuntimeError(
        f"{who}: {what} at step {failed_step} (t = {failed_step * dt:.4g}) with dt = "
        f"{dt:.4g}; the critical step is {dt_crit:.4g}. The semi-discrete operator may have "
        f"growing modes (mf.stability.spectrum); frames so far are in err.trajectory."
    )
    err.trajectory = trajectory
    return err
