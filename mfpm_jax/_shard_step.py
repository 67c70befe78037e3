"""Sharded condensed leapfrog: ``shard_map`` over particle blocks with ``ppermute`` halos.

The scheme is :func:`mfpm_jax.simulate`'s (``_condense.py``, ``_stabilize.py``), per shard:

    h_I = halo(s_I)                                  one ppermute per round with traffic
    s_B = K_BB^{-1} (g / scale - K_BI [s_I, h_I])    own boundary dofs
    h_B = halo(s_B)
    a_I = (nav . [s_I, s_B, h_I, h_B] + b_I) / rho   own interior particles

Boundary recovery on the shard that owns the boundary particle:

* displacement / symmetry-normal boundaries (K_BB block-local): each particle's ``dim x dim``
  inverse, no communication;
* traction boundaries (K_BB couples particles along the whole boundary): the boundary
  residual r_B is all-gathered (boundary-sized, ``P nB dim`` values, never the state), then
  - ``"dense"``: each shard applies its own rows of the dense inverse of K_BB, built once per
    chunk in JAX. This is exact to round-off and differentiable natively; its memory is
    ``nB_total^2 / P`` per device, so it suits boundaries up to a few thousand dofs;
  - ``"gmres"``: every shard runs the same block-Jacobi GMRES on the whole K_BB (its padded
    rows, ``nnz(K_BB)`` per device; ``_condense.gmres_bb``) and keeps its own dofs. The
    boundary work is repeated on each shard, which costs little beside the interior force
    while the boundary is O(N^(1/2)) of the particles in 2D and O(N^(2/3)) in 3D.

Caughey damping ``C = beta (-A)^p`` applies A to the half-step velocity with its boundary
values and then with homogeneous boundary data, as the single-device step; the last force
evaluation is on ``s + beta w``, whose interior halo is ``h(s) + beta h(w)`` (both exchanged
already), so a damped step (p = 2) costs five halo exchanges and the plain step two.

The blow-up flags are kept per shard in the carry and reduced (``pmax``) once per chunk.
"""

from __future__ import annotations

import types
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from ._condense import _builder, bb_gmres_tables, blocks, boundary_method, gmres_bb
from ._problem import evaluate
from ._solve import boundary_rhs

__all__ = ["State", "program"]

_NO_FAILURE = np.iinfo(np.int32).max


class State(NamedTuple):
    """Leapfrog carry, sharded over its first axis (per shard: the block's slots).

    Fields:
        s_prev: ``[P nI, dim]`` interior displacement at step n - 1.
        s_cur: ``[P nI, dim]`` at step n.
        sB_prev: ``[P nB, dim]`` boundary displacement at step n - 1 (``[0, dim]`` undamped).
        status: ``[P]`` int32, 0 ok, 1 non-finite, 2 growth past the bound (per shard).
        failed: ``[P]`` int32 first failing step on the shard, -1 if none.
        step: ``[P]`` int32 step index n (equal on every shard).
    """

    s_prev: jax.Array
    s_cur: jax.Array
    sB_prev: jax.Array
    status: jax.Array
    failed: jax.Array
    step: jax.Array


def operator_values(sh, d2, d1, lam, mu, xp=jnp, method="dense"):
    """Per-shard operator values ``[P, ...]`` from the material.

    The global condensed blocks (``_condense._builder``, the single-device step's own build)
    are gathered into the shards' slots with the host tables. With ``xp=numpy`` the gather
    runs on the host (concrete values: nothing more to compile), with ``jax.numpy`` it is
    traced (gradients flow to the material). ``method``: the resolved K_BB recovery
    (``"block"``, ``"dense"`` or ``"gmres"``).
    """
    disc, T = sh.disc, sh.tables
    s, dim = disc.structure, disc.dim
    bl = blocks(s)
    arr = _builder(s, "gmres" if method == "gmres" else "auto")(d2, d1, lam, mu)
    if xp is np:
        arr = jax.tree_util.tree_map(np.asarray, arr)
    nB_dofs = len(bl.B)
    Pn, nB = sh.P, sh.nB
    own = (T["B_rows"][:, :, None] * dim + np.arange(dim)).reshape(Pn, nB * dim)
    bvalid = np.repeat(T["B_valid"], dim, axis=1)
    nav = xp.where(T["I_valid"][:, :, None, None], arr["nav"][T["I_rows"]], 0.0)
    BI = xp.where(bvalid[:, :, None], arr["BI"][own], 0.0)
    scale = xp.where(bvalid, arr["scale"][own], 1.0)
    out = {"nav": nav, "BI": BI, "scale": scale}
    # columns in the all-gathered order (shard-major slots); padding columns are zero
    gathered = np.where(bvalid, own, nB_dofs).reshape(-1)
    if bl.block_local:
        eye = np.eye(dim)
        out["bb"] = xp.where(T["B_valid"][:, :, None, None], arr["bb"][T["B_rows"]], eye)
    elif method == "gmres":
        for name, a in (("bbv", arr["bb"]["vals"]), ("bbj", arr["bb"]["jac"])):
            out[name] = xp.broadcast_to(a[None], (Pn,) + a.shape)
        # where each all-gathered slot goes in K_BB's order (padding: a dropped sentinel)
        out["bb_at"] = np.broadcast_to(gathered[None], (Pn, len(gathered)))
        out["bb_own"] = np.where(bvalid, own, nB_dofs)
    else:
        if boundary_method(s) == "dense":
            inv = arr["bb"]  # the dense inverse the single-device step uses
        elif xp is np:
            K = np.zeros((nB_dofs, nB_dofs))
            np.add.at(K, (bl.rows["BB"], bl.cols["BB"]), arr["bb"])
            inv = np.linalg.inv(K)
        else:
            K = jnp.zeros((nB_dofs, nB_dofs), nav.dtype)
            inv = jnp.linalg.inv(K.at[bl.rows["BB"], bl.cols["BB"]].add(arr["bb"]))
        inv = xp.concatenate([inv, xp.zeros((nB_dofs, 1), inv.dtype)], axis=1)
        out["kbb"] = xp.where(bvalid[:, :, None], inv[own][:, :, gathered], 0.0)
    return out


def program(sh, res, dt, save_every, bcs, body_force, method="dense"):
    """``(start, chunk)`` of the sharded leapfrog, both pure (jit them, or trace under grad).

    ``start(V, T, R, U0, V0) -> (State, frame_I, frame_B)`` takes the Taylor start step;
    ``chunk(V, T, R, state, m, n_last) -> (State, frames_I, frames_B, status, failed)`` runs
    ``m`` saved groups of ``save_every`` steps, then ``n_last`` more steps with one more frame
    (``n_last = 0``: none). V: :func:`operator_values`; T: the sharded tables; R: replicated
    ``{"points", "rho", "bound"}``. Frames are ``[m, P nI, dim]`` / ``[m, P nB, dim]``.
    """
    disc, mesh, axis = sh.disc, sh.mesh, sh.axis
    dim, Pn, nI, nB = disc.dim, sh.P, sh.nI, sh.nB
    bl = blocks(disc.structure)
    plan = disc.plan
    locmap = np.empty(disc.n * dim, np.int64)
    locmap[bl.B] = np.arange(len(bl.B))
    loc_t = locmap[plan.t_particle * dim + plan.t_slot]
    loc_v = locmap[plan.v_particle * dim + plan.v_slot]
    damped = res.kind in ("rayleigh", "caughey")
    beta = res.beta
    rounds = {"I": sh.rounds_I, "B": sh.rounds_B}
    cBB = bb_gmres_tables(disc.structure)[0][1] if method == "gmres" else None

    def local(V, T, R):
        """The per-shard kernels (inside shard_map: every leaf is one shard's block)."""
        here = types.SimpleNamespace(plan=plan, points=R["points"], dim=dim)
        xI = R["points"][plan.interior][T["I_rows"]]  # own interior points (padding: row 0)
        own_dofs = jnp.where(
            jnp.repeat(T["B_valid"], dim),
            (T["B_rows"][:, None] * dim + jnp.arange(dim)).reshape(-1),
            len(bl.B),
        )

        def exchange(x, kind):
            bufs = [
                jax.lax.ppermute(
                    x[T[f"send{kind}{k}"]], axis, [(q, (q + k) % Pn) for q in range(Pn)]
                )
                for k in rounds[kind]
            ]
            return jnp.concatenate(bufs) if bufs else jnp.zeros((0, dim), x.dtype)

        def g_own(t):
            # the boundary loads are evaluated on every shard (boundary-sized), own dofs kept
            gT, gV = boundary_rhs(here, bcs, t)
            g = jnp.zeros((len(bl.B) + 1,), R["points"].dtype)
            return g.at[loc_t].set(gT).at[loc_v].set(gV)[own_dofs]

        def body(t):
            if body_force is None:
                return 0.0
            b = evaluate(body_force, xI, t, dim)
            return jnp.where(T["I_valid"][:, None], b, 0.0)

        def glob(v_all):  # all-gathered shard rows -> K_BB's rows (padding to the sentinel)
            return jnp.zeros((len(bl.B) + 1,), v_all.dtype).at[V["bb_at"]].set(v_all)[:-1]

        def boundary(xI_, hI, g, guess=None):
            ext = jnp.concatenate([xI_, hI]).reshape(-1)
            r = g / V["scale"] - jnp.sum(V["BI"] * ext[T["BI"]], axis=1)
            if bl.block_local:
                return jnp.einsum("pce,pe->pc", V["bb"], r.reshape(nB, dim))
            if method != "gmres":
                r_all = jax.lax.all_gather(r, axis, tiled=True)  # [P nB dim]: boundary-sized
                return (V["kbb"] @ r_all).reshape(nB, dim)
            # the previous step's boundary values (where the scheme keeps them) start GMRES,
            # as on one device; they travel in the residual's all-gather (one collective)
            rows = [r] if guess is None else [r, guess.reshape(-1)]
            both = jax.lax.all_gather(jnp.stack(rows), axis, axis=1, tiled=True)
            start = None if guess is None else glob(both[1])
            x = gmres_bb(V["bbv"], cBB, V["bbj"], glob(both[0]), start)
            return jnp.concatenate([x, jnp.zeros((1,), x.dtype)])[V["bb_own"]].reshape(nB, dim)

        def force(xI_, hI, xB, hB):
            G = jnp.concatenate([xI_, xB, hI, hB])[T["nav"]]  # [nI, W, dim]
            return jnp.einsum("pcq,pq->pc", V["nav"], G.reshape(nI, -1))

        rho = R["rho"]

        def accel(s, t):
            hI = exchange(s, "I")
            sB = boundary(s, hI, g_own(t))
            return (force(s, hI, sB, exchange(sB, "B")) + body(t)) / rho, sB

        def accel_damped(s, s_prev, sB_prev, t):
            hI = exchange(s, "I")
            sB = boundary(s, hI, g_own(t), sB_prev)
            wI, wB = (s - s_prev) / dt, (sB - sB_prev) / dt
            hwI = None
            for _ in range(res.p - 1):
                hwI = exchange(wI, "I")
                wI = -force(wI, hwI, wB, exchange(wB, "B")) / rho
                hwI = exchange(wI, "I")
                wB = boundary(wI, hwI, jnp.zeros((nB * dim,), sB.dtype))
            if hwI is None:
                hwI = exchange(wI, "I")
            xB = sB + beta * wB
            f = force(s + beta * wI, hI + beta * hwI, xB, exchange(xB, "B"))
            return (f + body(t)) / rho, sB

        def recover(s, t):
            return boundary(s, exchange(s, "I"), g_own(t))

        return accel, accel_damped, recover

    def one_step(kernels, bound, c: State) -> State:
        accel, accel_damped, _ = kernels
        t = c.step[0] * dt
        if damped:
            a, sB = accel_damped(c.s_cur, c.s_prev, c.sB_prev, t)
        else:
            a, sB = accel(c.s_cur, t)
        s_next = 2 * c.s_cur - c.s_prev + dt * dt * a
        finite = jnp.all(jnp.isfinite(s_next))
        big = jnp.max(jnp.abs(s_next)) > bound
        new = jnp.where(finite, jnp.where(big, 2, 0), 1)
        fail_now = (c.status == 0) & (new > 0)
        status = jnp.where(c.status == 0, new, c.status).astype(jnp.int32)
        failed = jnp.where(fail_now, c.step + 1, c.failed).astype(jnp.int32)
        s_next = jnp.where(status > 0, jnp.nan, s_next)
        return State(c.s_cur, s_next, sB if damped else c.sB_prev, status, failed, c.step + 1)

    def start_local(V, T, R, U0, V0):
        accel, accel_damped, recover = local(V, T, R)
        a0, sB0 = accel(U0, 0.0)
        s_prev = U0 - dt * V0 + 0.5 * dt * dt * a0
        sB_prev = jnp.zeros((0, dim), U0.dtype)
        if damped:  # the Taylor start with the damped acceleration, as the single-device step
            sB_prev = recover(s_prev, -dt)
            a0, _ = accel_damped(U0, s_prev, sB_prev, 0.0)
            s_prev = U0 - dt * V0 + 0.5 * dt * dt * a0
            sB_prev = recover(s_prev, -dt)
        z = jnp.zeros((1,), jnp.int32)
        return State(s_prev, U0, sB_prev, z, z - 1, z), U0[None], sB0[None]

    def chunk_local(V, T, R, c, m, n_last):
        kernels = local(V, T, R)
        recover = kernels[2]

        def group(c, n):
            return jax.lax.fori_loop(0, n, lambda _, c: one_step(kernels, R["bound"], c), c)

        def saved(c, _):
            c = group(c, save_every)
            return c, (c.s_cur, recover(c.s_cur, c.step[0] * dt))

        c, (fI, fB) = jax.lax.scan(saved, c, None, length=m)
        if n_last:
            c = group(c, n_last)
            fI = jnp.concatenate([fI, c.s_cur[None]])
            fB = jnp.concatenate([fB, recover(c.s_cur, c.step[0] * dt)[None]])
        status = jax.lax.pmax(c.status, axis)
        failed = jax.lax.pmin(jnp.where(c.failed >= 0, c.failed, _NO_FAILURE), axis)
        return c, fI, fB, status, jnp.where(failed == _NO_FAILURE, -1, failed)

    sp = P(axis)
    state_spec = State(sp, sp, sp, sp, sp, sp)
    frame_spec = P(None, axis)

    def start(V, T, R, U0, V0):
        f = jax.shard_map(
            start_local,
            mesh=mesh,
            in_specs=(sp, sp, P(), sp, sp),
            out_specs=(state_spec, frame_spec, frame_spec),
            check_vma=False,
        )
        return f(_strip(V), _strip(T), R, U0, V0)

    def chunk(V, T, R, c, m, n_last=0):
        f = jax.shard_map(
            lambda V, T, R, c: chunk_local(V, T, R, c, m, n_last),
            mesh=mesh,
            in_specs=(sp, sp, P(), state_spec),
            out_specs=(state_spec, frame_spec, frame_spec, P(), P()),
            check_vma=False,
        )
        return f(_strip(V), _strip(T), R, c)

    return start, chunk


def _strip(tree):
    """``[P, a, ...] -> [P a, ...]``: shard_map hands each shard ``[a, ...]`` blocks."""
    return jax.tree_util.tree_map(lambda v: v.reshape((-1,) + v.shape[2:]), tree)
