"""Driver of the sharded dynamics: :func:`simulate_sharded`, :func:`mfpm_jax.simulate` on a mesh.

Host work runs once per call (critical step, damping coefficients, growth bound, partition);
the chunks are jitted once per (partition, loads, dt, save_every, damping) and take every
array as an argument, so the same code runs on one process or under ``jax.distributed``.

Statics on a mesh are not offered: ``solve_static`` factorises K on one host (SuperLU or
block-Jacobi GMRES), and a sharded static solve is a different algorithm (a distributed
Krylov method with a domain-decomposition preconditioner). Pass the discretisation without a
mesh for statics.
"""

from __future__ import annotations

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from . import _checkpoint
from ._checks import is_traced
from ._condense import blocks, boundary_method, check_boundary_solver
from ._driver import (
    blow_up_error,
    check_checkpoint_seconds,
    kept_frames,
    run_chunks,
    saved_times,
    schedule,
)
from ._prepare import displacement_scale
from ._problem import evaluate
from ._shard import Sharded, shard
from ._shard_step import State, operator_values, program
from ._solve import as_discretization, resolve
from ._stabilize import DEFAULT_STABILIZATION, as_stabilization, resolve_stabilization

__all__ = ["simulate_sharded", "state_to_particles", "state_from_particles"]

PROGRAM_CACHE = 8  # compiled programs kept per partition (least recently used dropped)
# Largest per-device share of the dense K_BB inverse rows ("auto" switches to GMRES above)
SHARD_DENSE_BB_BYTES = 256 * 2**20


def shard_boundary_method(sh: Sharded, requested: str = "auto") -> str:
    """The K_BB recovery of a sharded run: ``"block"``, ``"dense"`` or ``"gmres"``
    (``"auto"``: dense rows while they fit ``SHARD_DENSE_BB_BYTES`` per device)."""
    disc = sh.disc
    check_boundary_solver(requested, "simulate_sharded")
    if requested == "host":
        raise ValueError(
            "simulate_sharded: `boundary_solver='host'` is not offered on a mesh (a host "
            "callback would run on one device with the gathered operand); use 'auto', "
            "'dense' or 'gmres'."
        )
    method = boundary_method(disc.structure, requested)
    if requested == "auto" and method != "block":
        nB = len(blocks(disc.structure).B)
        method = "dense" if nB * nB * 8 / sh.P <= SHARD_DENSE_BB_BYTES else "gmres"
    return method


def _initial(value, x, dim):
    if value is None:
        return jnp.zeros_like(x)
    if callable(value):
        return evaluate(lambda y, t: value(y), x, 0.0, dim)
    v = jnp.asarray(value, x.dtype)
    if v.shape != x.shape:
        raise ValueError(
            f"simulate_sharded: an initial condition has shape {v.shape}; "
            f"expected [N, dim] = {x.shape}."
        )
    return v


def _particle_order(sh: Sharded) -> np.ndarray:
    """``[N]`` position of each particle in ``concatenate([frames_I, frames_B], axis=1)``."""
    T, disc = sh.tables, sh.disc
    interior = disc.plan.interior
    bparts = np.setdiff1d(np.arange(disc.n), interior)
    perm = np.empty(disc.n, np.int64)
    for q in range(sh.P):
        ni, nb = sh.n_interior[q], sh.n_boundary[q]
        perm[interior[T["I_rows"][q, :ni]]] = q * sh.nI + np.arange(ni)
        perm[bparts[T["B_rows"][q, :nb]]] = sh.P * sh.nI + q * sh.nB + np.arange(nb)
    return perm


def _device_data(sh: Sharded) -> dict:
    """The tables on the mesh and the operator inputs replicated on it (built once)."""
    cache = sh.disc._cache.setdefault("shard_device", {})
    key = id(sh)
    if key not in cache or cache[key][0] is not sh:
        disc = sh.disc
        host = lambda t: jax.tree_util.tree_map(np.asarray, t)
        data = {
            "T": sh.put(sh.tables),
            "d": sh.replicate((host(disc.d2), host(disc.d1), np.asarray(disc.points))),
        }
        cache.clear()  # one partition at a time: the device copies are operator-sized
        cache[key] = (sh, data)
    return cache[key][1]


def simulate_sharded(
    disc_or_sharded,
    t_end,
    dt=None,
    mesh: Mesh | None = None,
    save_every: int = 1,
    material=None,
    bcs=None,
    body_force=None,
    u0=None,
    v0=None,
    observe=None,
    throw: bool = True,
    stabilization=DEFAULT_STABILIZATION,
    *,
    chunk: int | None = None,
    boundary_solver: str = "auto",
    progress=False,
    checkpoint_dir=None,
    resume: bool = False,
    checkpoint_every: int = 1,
    checkpoint_seconds: float | None = None,
):
    """:func:`mfpm_jax.simulate` with the particles partitioned over a device mesh.

    The same central-difference scheme on the condensed system, undamped or with Rayleigh /
    Caughey damping (the default), run as a ``shard_map`` over the mesh's particle axis with
    ``ppermute`` halo exchange (``_shard_step.py``). It agrees with the single-device run to
    round-off, and gradients flow as there (material values, load values, ``u0``, ``v0``).
    Frames come back in the cloud's particle order, replicated on every process.

    Args:
        disc_or_sharded: a problem, a discretisation (partitioned by :func:`mfpm_jax.shard`
            over ``mesh``) or the result of :func:`mfpm_jax.shard`.
        t_end, dt, save_every, material, bcs, body_force, u0, v0, throw, stabilization: as
            :func:`mfpm_jax.simulate` (``stabilization="hyperviscosity"`` is not offered).
        mesh: a one-axis ``jax.sharding.Mesh``; needed unless a :class:`Sharded` is given.
        observe: optional ``f(t, u) -> pytree``, applied to each saved frame after it is
            gathered in particle order.
        chunk: saved frames per jitted chunk (the blow-up check runs once per chunk).
        boundary_solver: ``"auto"``, ``"dense"`` or ``"gmres"`` (:func:`mfpm_jax.simulate`;
            ``"host"`` is not offered on a mesh).
        progress, checkpoint_dir, resume, checkpoint_every, checkpoint_seconds: as
            :func:`mfpm_jax.simulate`
            (host runs only). The checkpoint stores the state in the cloud's particle order,
            so a run checkpointed on P devices resumes on any other number, or on one device
            with ``mf.simulate``, and back. With ``observe`` there is no checkpoint on a mesh
            (the observer runs on the frames at the end).

    Returns:
        :class:`mfpm_jax.Trajectory`. ``mf.solve_static`` has no mesh form: statics run on
        one host (module docstring).
    """
    from ._dynamics import GROWTH_BOUND, SAFETY, Trajectory, critical_dt

    if isinstance(disc_or_sharded, Sharded):
        sh = disc_or_sharded
        if mesh is not None and mesh != sh.mesh:
            raise ValueError(
                "simulate_sharded: `mesh` differs from the mesh the Sharded "
                "partition was built on; pass one of them."
            )
    else:
        disc = as_discretization(disc_or_sharded)
        if not isinstance(mesh, Mesh):
            raise ValueError(
                f"simulate_sharded: `mesh` is {type(mesh).__name__}; pass "
                "`mesh=jax.sharding.Mesh(devices, ('p',))` or a partition from "
                "mf.shard(disc, mesh)."
            )
        cache = disc._cache.setdefault("shard", {})
        if mesh not in cache:
            cache[mesh] = shard(disc, mesh)
        sh = cache[mesh]
    disc = sh.disc
    method = shard_boundary_method(sh, boundary_solver)
    if (
        isinstance(checkpoint_every, bool)
        or int(checkpoint_every) != checkpoint_every
        or checkpoint_every < 1
    ):
        raise ValueError(
            f"simulate_sharded: `checkpoint_every` = {checkpoint_every!r}; use an int >= 1."
        )
    check_checkpoint_seconds(checkpoint_seconds, "simulate_sharded")
    if resume and checkpoint_dir is None:
        raise ValueError(
            "simulate_sharded: `resume=True` needs `checkpoint_dir=` (the directory a "
            "previous call wrote its checkpoint to)."
        )
    if checkpoint_dir is not None and observe is not None:
        raise ValueError(
            "simulate_sharded: `checkpoint_dir=` with `observe=` is not offered on a mesh "
            "(frames are observed after the run); drop observe= and apply it to "
            "traj.displacement, or run on one device."
        )
    material, bcs, body_force = resolve(disc, material, bcs, body_force)
    t_end = float(t_end)
    if not (t_end > 0 and math.isfinite(t_end)):
        raise ValueError(f"simulate_sharded: `t_end` = {t_end}; use a finite time > 0.")
    if isinstance(save_every, bool) or int(save_every) != save_every or save_every < 1:
        raise ValueError(f"simulate_sharded: `save_every` = {save_every!r}; use an int >= 1.")
    save_every = int(save_every)
    stab = as_stabilization(stabilization)
    base = disc.problem.material
    res = resolve_stabilization(disc, base, stab)
    if res.kind == "hyperviscosity":
        raise ValueError(
            "simulate_sharded: stabilization='hyperviscosity' is not offered on a "
            "mesh; use the default 'caughey', 'rayleigh' or None."
        )
    dt_crit = critical_dt(disc, base, stab)
    dt = SAFETY * dt_crit if dt is None else float(dt)
    if not dt > 0:
        raise ValueError(f"simulate_sharded: `dt` = {dt}; use dt > 0 or dt=None.")
    if dt > dt_crit * (1 + 1e-9):
        raise ValueError(
            f"simulate_sharded: `dt` = {dt:.4g} exceeds the critical step "
            f"{dt_crit:.4g} with stabilization={res.kind!r}; use dt <= "
            f"{dt_crit:.4g} or dt=None."
        )
    n_steps = max(1, math.ceil(t_end / dt - 1e-9))
    dt = t_end / n_steps
    sched = schedule(n_steps, save_every, chunk)
    n_saves, rest = sched.n_saves, sched.rest

    x, dim = disc.points, disc.dim
    interior = disc.plan.interior
    U0 = _initial(u0, x, dim)[interior]
    V0 = _initial(v0, x, dim)[interior]
    # the single-device run's measure (traced inside a traced run)
    scale = displacement_scale(disc, material, bcs, body_force, t_end, U0, V0)
    bound = jnp.inf if scale is None else GROWTH_BOUND * scale
    lam, mu = material.lame(dim)
    dtype = x.dtype
    params = (
        jnp.asarray(lam, dtype),
        jnp.asarray(mu, dtype),
        jnp.asarray(material.rho, dtype),
        jnp.asarray(bound, dtype),
    )
    traced = is_traced((U0, V0, params))
    start_fn, chunk_fn, frames_fn = _functions(sh, res, dt, save_every, bcs, body_force, method)

    if traced:
        # Under grad / jit there is no host between chunks: one chunk holds the whole run,
        # inside one jit (eager shard_map would dispatch per primitive and per device). It is
        # not cached: its closure may hold the caller's tracers (load values).
        def run(params, U0, V0):
            T, d = sh.tables, (disc.d2, disc.d1, x)
            V = operator_values(sh, disc.d2, disc.d1, params[0], params[1], method=method)
            c, fI, fB = start_fn(V, d, T, params, U0, V0)
            c, gI, gB, status, failed = chunk_fn(V, d, T, params, c, n_saves, rest)
            frames = frames_fn(jnp.concatenate([fI, gI]), jnp.concatenate([fB, gB]))
            return frames, status[0], failed[0]

        if checkpoint_dir is not None:
            raise ValueError(
                "simulate_sharded: `checkpoint_dir=` is host-only, but this call is traced "
                "(jit / grad / vmap); checkpoint outside the transformation."
            )
        frames, status, failed = jax.jit(run)(params, U0, V0)
        times = saved_times(n_saves, save_every, dt, n_steps, bool(rest))
        return _trajectory(
            Trajectory, disc, material, dt, n_steps, times, frames, observe, status, failed
        )

    dev = _device_data(sh)
    key = (id(bcs), id(body_force), dt, save_every, res.key, method)
    progs = disc._cache.setdefault("shard_programs", {})
    if key not in progs or progs[key][0] is not sh:
        rep = NamedSharding(sh.mesh, P())
        progs[key] = (
            sh,
            bcs,
            body_force,
            jax.jit(start_fn),
            jax.jit(chunk_fn, static_argnums=(5, 6)),
            jax.jit(frames_fn, out_shardings=rep),
        )
        while len(progs) > PROGRAM_CACHE:
            progs.pop(next(iter(progs)))
    _, _, _, start_j, chunk_j, frames_j = progs[key]
    host = lambda a: np.asarray(frames_j(*a))
    U0r, V0r = sh.replicate((np.asarray(U0), np.asarray(V0)))
    # the values on the host, from the single-device build (compiled once per structure)
    # (lam, mu as material.lame gives them, as critical_dt passed them: no new compile)
    V = sh.put(operator_values(sh, disc.d2, disc.d1, lam, mu, xp=np, method=method))
    c, fI, fB = start_j(V, dev["d"], dev["T"], params, U0r, V0r)
    frames = [host((fI, fB))]
    chunk = sched.chunk
    done, status, failed, segments, written = 0, 0, -1, [], 0
    damped = res.kind != "none"
    fp = None
    if checkpoint_dir is not None:
        os.makedirs(checkpoint_dir, exist_ok=True)
        fp = _checkpoint.fingerprint(
            disc,
            t_end,
            dt,
            n_steps,
            save_every,
            chunk,
            res,
            material,
            observe,
            bcs=bcs,
            body_force=body_force,
            u0=U0,
            v0=V0,
            frame0=None,  # no observe with a checkpoint on a mesh
        )
        loaded = _checkpoint.read(checkpoint_dir, fp) if resume else None
        if loaded is None:
            _checkpoint.clear(checkpoint_dir)
        else:
            c, frames, done, segments = _restore(sh, loaded, damped)
            written = len(frames)
            status, failed = int(loaded[0]["status"]), int(loaded[0]["failed"])

    def save(c, n_done, n_frames):
        nonlocal written
        if n_frames > written:
            new = np.concatenate(frames[written:n_frames])
            segments.append(_checkpoint.write_segment(checkpoint_dir, len(segments), [new]))
            written = n_frames
        saved = state_to_particles(sh, c)
        progress_ = {
            "saves_done": int(n_done),
            "step": saved["step"],
            "status": saved["status"],
            "failed": saved["failed"],
        }
        return _checkpoint.write_state(
            checkpoint_dir, fp, progress_, *_fields(disc, saved), segments
        )

    def traj_of(st, fr, n_done, tail=False):
        frames, times = np.concatenate(fr), saved_times(n_done, save_every, dt, n_steps, tail)
        status, failed = st[1:]
        if status != 0:
            keep = kept_frames(times, failed, dt)
            frames, times = frames[:keep], times[:keep]
        return _trajectory(
            Trajectory,
            disc,
            material,
            dt,
            n_steps,
            times,
            jnp.asarray(frames),
            observe,
            jnp.int32(status),
            jnp.int32(failed),
        )

    def advance(st, m, n_last=0):  # the run's state here: (c, status, failed) on the host
        c, fI, fB, status, failed = chunk_j(V, dev["d"], dev["T"], params, st[0], m, n_last)
        return (c, int(np.asarray(status)[0]), int(np.asarray(failed)[0])), host((fI, fB))

    (c, status, failed), done, fail, tail = run_chunks(
        advance,
        lambda st, n: advance(st, 0, n),
        lambda st: st[1] != 0,
        (c, status, failed),
        frames,
        done,
        sched,
        save=None if checkpoint_dir is None else lambda st, *a: save(st[0], *a),
        checkpoint_every=checkpoint_every,
        checkpoint_seconds=checkpoint_seconds,
        progress=progress,
        partial=lambda st, fr, n_done: traj_of(st, fr, n_done),
    )
    traj = traj_of((c, status, failed), frames, done, tail)
    if fail and throw:
        raise blow_up_error("simulate_sharded", status, failed, dt, dt_crit, scale, traj)
    return traj


def _fields(disc, saved):
    """``(u_prev, u_cur)`` ``[N, dim]`` in the cloud's order from :func:`state_to_particles`
    (the checkpoint's state, as the single-device run writes it)."""
    interior = disc.plan.interior
    u_prev, u_cur = np.zeros((disc.n, disc.dim)), np.zeros((disc.n, disc.dim))
    u_prev[interior], u_cur[interior] = saved["s_prev"], saved["s_cur"]
    if saved["sB_prev"] is not None:
        u_prev[np.setdiff1d(np.arange(disc.n), interior)] = saved["sB_prev"]
    return u_prev, u_cur


def _restore(sh, loaded, damped):
    """``(state, frames, saves_done, segment names)`` from :func:`_checkpoint.read`."""
    progress, u_prev, u_cur, segs = loaded
    disc = sh.disc
    interior = disc.plan.interior
    saved = {
        "s_prev": u_prev[interior],
        "s_cur": u_cur[interior],
        "sB_prev": u_prev[np.setdiff1d(np.arange(disc.n), interior)] if damped else None,
        **{k: int(progress[k]) for k in ("status", "failed", "step")},
    }
    frames = [np.asarray(seg[0]) for seg in segs]
    names = [f"frames-{i:06d}.npz" for i in range(len(segs))]
    return state_from_particles(sh, saved), frames, int(progress["saves_done"]), names


def _functions(sh, res, dt, save_every, bcs, body_force, method="dense"):
    """``(start_fn, chunk_fn, frames_fn)``: the program on global arrays (jit each)."""
    start, run_chunk = program(sh, res, dt, save_every, bcs, body_force, method)
    perm = _particle_order(sh)
    dim = sh.disc.dim

    def local_state(T, U):
        U = jnp.where(T["I_valid"][:, :, None], U[T["I_rows"]], 0.0)
        return U.reshape(-1, dim)

    def start_fn(V, d, T, p, U0, V0):
        R = {"points": d[2], "rho": p[2], "bound": p[3]}
        return start(V, T, R, local_state(T, U0), local_state(T, V0))

    def chunk_fn(V, d, T, p, c, m, n_last):
        R = {"points": d[2], "rho": p[2], "bound": p[3]}
        return run_chunk(V, T, R, c, m, n_last)

    def frames_fn(fI, fB):
        return jnp.concatenate([fI, fB], axis=1)[:, perm]

    return start_fn, chunk_fn, frames_fn


def compiled_chunk(
    sh: Sharded,
    dt: float,
    stabilization=DEFAULT_STABILIZATION,
    save_every: int = 1,
    m: int = 1,
    boundary_solver: str = "auto",
):
    """``(compiled, args)``: the jitted chunk of ``m`` saved groups on the problem's own
    material and loads, compiled, and arguments to call it with (for HLO checks and
    per-step timing; single process)."""
    disc = sh.disc
    method = shard_boundary_method(sh, boundary_solver)
    material, bcs, body_force = resolve(disc, None, None, None)
    res = resolve_stabilization(disc, material, as_stabilization(stabilization))
    start_fn, chunk_fn, _ = _functions(sh, res, float(dt), save_every, bcs, body_force, method)
    lam, mu = material.lame(disc.dim)
    dev = _device_data(sh)
    V = sh.put(operator_values(sh, disc.d2, disc.d1, lam, mu, xp=np, method=method))
    x = disc.points
    params = tuple(jnp.asarray(v, x.dtype) for v in (lam, mu, material.rho, jnp.inf))
    U0 = sh.replicate(np.zeros((len(disc.plan.interior), disc.dim)))
    c, _, _ = jax.jit(start_fn)(V, dev["d"], dev["T"], params, U0, U0)
    args = (V, dev["d"], dev["T"], params, c)
    compiled = jax.jit(chunk_fn, static_argnums=(5, 6)).lower(*args, m, 0).compile()
    return compiled, args


def _trajectory(cls, disc, material, dt, n_steps, times, frames, observe, status, failed):
    times = jnp.asarray(times)
    observed = None if observe is None else jax.vmap(observe)(times, frames)
    return cls(
        times=times,
        displacement=frames if observe is None else None,
        observed=observed,
        result=status,
        failed_step=failed,
        material=material,
        points=disc.points,
        disc=disc,
        dt=dt,
        n_steps=n_steps,
    )


def _host(x):
    """A global array on the host, gathered from every process if needed."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def state_to_particles(sh: Sharded, state: State) -> dict:
    """A sharded :class:`State` in the cloud's order, independent of the partition (host).

    Returns:
        ``{"s_prev", "s_cur": [nI_particles, dim]`` in ``disc.plan.interior`` order,
        ``"sB_prev": [nB_particles, dim]`` (boundary particles ascending) or None undamped,
        ``"status", "failed", "step": int}`` (status and failed reduced over the shards).
        :func:`state_from_particles` places it on any partition, so a saved state restores
        on another device count.
    """
    T = sh.tables
    rows_I = np.concatenate([q * sh.nI + np.arange(sh.n_interior[q]) for q in range(sh.P)])
    order_I = np.concatenate([T["I_rows"][q, : sh.n_interior[q]] for q in range(sh.P)])
    rows_B = np.concatenate([q * sh.nB + np.arange(sh.n_boundary[q]) for q in range(sh.P)])
    order_B = np.concatenate([T["B_rows"][q, : sh.n_boundary[q]] for q in range(sh.P)])
    out = {}
    for name in ("s_prev", "s_cur"):
        v = _host(getattr(state, name))
        out[name] = np.empty((len(order_I), v.shape[1]), v.dtype)
        out[name][order_I] = v[rows_I]
    sB = _host(state.sB_prev)
    out["sB_prev"] = None
    if sB.shape[0]:
        out["sB_prev"] = np.empty((len(order_B), sB.shape[1]), sB.dtype)
        out["sB_prev"][order_B] = sB[rows_B]
    failed = _host(state.failed)
    out["status"] = int(_host(state.status).max())
    out["failed"] = int(failed[failed >= 0].min()) if np.any(failed >= 0) else -1
    out["step"] = int(_host(state.step)[0])
    return out


def state_from_particles(sh: Sharded, saved: dict) -> State:
    """:func:`state_to_particles`'s dict -> a :class:`State` sharded over ``sh``'s mesh."""
    T, dim = sh.tables, sh.disc.dim
    spec = NamedSharding(sh.mesh, P(sh.axis))

    def place(values, rows, valid, width):
        v = np.where(valid[:, :, None], np.asarray(values)[rows], 0.0).reshape(-1, width)
        return jax.make_array_from_callback(v.shape, spec, lambda i: v[i])

    n_int = len(sh.disc.plan.interior)
    for name in ("s_prev", "s_cur"):
        if np.shape(saved[name]) != (n_int, dim):
            raise ValueError(
                f"state_from_particles: `{name}` has shape "
                f"{np.shape(saved[name])}; expected ({n_int}, {dim})."
            )
    s_prev = place(saved["s_prev"], T["I_rows"], T["I_valid"], dim)
    s_cur = place(saved["s_cur"], T["I_rows"], T["I_valid"], dim)
    if saved.get("sB_prev") is None:
        sB = np.zeros((0, dim))
        sB_prev = jax.make_array_from_callback(sB.shape, spec, lambda i: sB[i])
    else:
        sB_prev = place(saved["sB_prev"], T["B_rows"], T["B_valid"], dim)
    ints = {k: np.full(sh.P, saved[k], np.int32) for k in ("status", "failed", "step")}
    ints = {
        k: jax.make_array_from_callback(v.shape, spec, lambda i, v=v: v[i]) for k, v in ints.items()
    }
    return State(s_prev, s_cur, sB_prev, ints["status"], ints["failed"], ints["step"])
