"""Explicit elastodynamics: central differences on the condensed system (paper eqs. 12-17).

:func:`simulate` is wiring: ``_prepare.prepare`` computes the run's arrays once on the host
(condensed blocks, damping, critical step, load scale), ``_step.step`` is the pure leapfrog
step on a named ``State``, and ``_driver`` scans saved groups of steps inside jitted chunks
with the host checking for blow-up, reporting progress and writing checkpoints
(``_checkpoint``) between chunks, so a long run keeps every frame computed before a failure.
Spectral code (``critical_dt``) lives in ``_spectral``.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import hashlib
import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from . import _checkpoint
from ._checks import eager, is_traced
from ._condense import check_boundary_solver
from ._discretize import Discretization
from ._driver import (
    blow_up_error,
    check_checkpoint_seconds,
    kept_frames,
    kernels,
    run_chunks,
    saved_times,
    schedule,
)
from ._lru import kept
from ._prepare import (
    GROWTH_BOUND,
    MAX_STEPS,
    SAFETY,
    displacement_scale,
    initial,
    layout,
    plan_steps,
    prepare,
    split_static,
)
from ._solve import as_discretization, resolve, stress
from ._spectral import (
    GrowthEstimate,
    cached_spectrum,
    critical_dt,
    damping_matvec,
    dense_condensed,
    growth_estimate,
)
from ._spectral import condensed_matvec as _condensed_matvec
from ._stabilize import DEFAULT_STABILIZATION, as_stabilization
from ._step import State

__all__ = [
    "Trajectory",
    "simulate",
    "critical_dt",
    "SAFETY",
    "GROWTH_BOUND",
    "MAX_STEPS",
    "GROWTH_WARN",
    "CHECKS",
    "State",
    "damping_matvec",
    "dense_condensed",
    "_condensed_matvec",
]

GROWTH_WARN = 10.0  # warn when a spectrum or the estimate predicts more than e^10 amplification
CHECKS = ("warn", "raise", "off")  # simulate's check_stability=


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "times",
        "displacement",
        "observed",
        "result",
        "failed_step",
        "material",
        "points",
    ],
    meta_fields=["disc", "dt", "n_steps"],
)
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Result of :func:`simulate`.

    Attributes:
        times: ``[T]`` saved times (every ``save_every``-th step, the first and the last).
        displacement: ``[T, N, dim]`` frames, boundary values included (None with ``observe``).
        observed: what ``observe(t, u)`` returned, stacked over saved times, or None.
        result: 0 ok, 1 non-finite state, 2 growth past the bound.
        failed_step: first failing step, -1 if none. Inside jit the frames after it are NaN;
            outside jit (``err.trajectory``, or ``throw=False``) the trajectory stops at the last
            frame saved before it.
        material: the material of the run (pytree data, so a traced material leaves a jit as
            values, not as a leaked tracer).
        points: ``[N, dim]`` the positions of the run (data, for the same reason under
            ``disc.with_points``).
        disc: the discretisation (static); dt: the step used; n_steps: the steps planned.
    """

    times: jax.Array
    displacement: jax.Array | None
    observed: object
    result: jax.Array
    failed_step: jax.Array
    material: object = None
    points: jax.Array | None = None
    disc: Discretization = None
    dt: float = 0.0
    n_steps: int = 0

    def stress(self, i: int):
        """``[N, dim, dim]`` stress at saved frame i."""
        if self.displacement is None:
            raise ValueError("Trajectory.stress: frames were not stored (observe= was given).")
        n = len(self.displacement)
        if not is_traced(i) and not -n <= int(i) < n:
            raise ValueError(
                f"Trajectory.stress: frame `i` = {int(i)} is out of range; the trajectory has "
                f"{n} saved frames (traj.times), so use -{n} <= i < {n}."
            )
        disc = self.disc
        if self.points is not None and is_traced(disc.points):
            # the run's positions came out of a trace (with_points under jit): rebuild the
            # weights at the returned values instead of touching the traced discretisation
            disc = Discretization(disc.problem, disc.structure, self.points, None, None)
        return stress(disc, self.displacement[i], self.material)


def simulate(
    problem_or_disc,
    t_end,
    dt=None,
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
    progress=False,
    checkpoint: bool = True,
    mesh=None,
    checkpoint_dir=None,
    resume: bool = False,
    checkpoint_every: int = 1,
    checkpoint_seconds: float | None = None,
    max_steps: int = MAX_STEPS,
    check_stability: str = "warn",
    boundary_solver: str = "auto",
) -> Trajectory:
    """Central-difference time stepping of the condensed collocated system.

    Args:
        problem_or_disc: a problem or discretisation.
        t_end: end time (static). ``n_steps = ceil(t_end / dt)``; the step used is
            ``t_end / n_steps``.
        dt: time step (static); None takes ``SAFETY * critical_dt``. A dt above the critical
            step raises ``ValueError``.
        save_every: store every ``save_every``-th step (the first and last always).
        material, bcs, body_force: per-call replacements (traced values allowed).
        u0, v0: initial displacement and velocity: ``[N, dim]`` arrays or ``f(x) -> [n, dim]``;
            interior values are used, boundary values follow from the BCs. A concrete NaN or
            inf at an interior particle raises ``ValueError`` naming the particles.
        observe: optional ``f(t, u) -> pytree`` stored instead of the frames.
        throw: outside jit, raise ``RuntimeError`` on blow-up (the frames computed so far are
            attached as ``err.trajectory``).
        stabilization: ``"caughey"`` (the default), ``"rayleigh"``, ``"hyperviscosity"``, an
            :class:`mfpm_jax.Stabilization`, or None / ``"none"`` for the plain scheme: a
            velocity damping ``s'' = A s - C v`` with the half-step velocity
            ``v = (s^n - s^{n-1}) / dt`` (``mfpm_jax/_stabilize.py``). The default is the
            Caughey member ``C = beta A^2``, ``beta = 0.06 h^3 / c^3``: it removes every growing
            mode of the dynamic scenes at their default k (structured and 0.2-jittered), keeps
            second order (an O(h^3) term), and costs one extra force evaluation per step and a
            ~35 % shorter critical step. Measured costs of each option are in
            benchmarks/README.md, "Stability". No damping removes the positive real eigenvalues
            of k = 9 stencils on jittered layouts. The dt check and ``dt=None`` use the damped
            critical step, ``critical_dt(disc, stabilization=...)``, which is also
            ``mf.stability.spectrum(disc, stabilization=...).critical_dt``.
        chunk: saved frames per jitted chunk (host checks, progress and checkpoints between
            chunks).
        progress: True prints a progress bar on stderr; a callable is called as
            ``progress(step, n_steps)`` after each chunk (it may raise, e.g.
            ``KeyboardInterrupt``, to stop the run).
        checkpoint: ``jax.checkpoint`` each saved group of steps, and blocks of about
            sqrt(saves) groups, so that reverse-mode memory grows like the square root of the
            number of steps (plus the saved outputs) instead of linearly.
        mesh: a ``jax.sharding.Mesh`` with one particle axis: the run is sharded over its
            devices (and processes under ``jax.distributed``) by
            :func:`mfpm_jax.simulate_sharded`, with the same results (to round-off);
            ``max_steps`` and ``check_stability`` are single-device options. A checkpoint
            written with or without a mesh resumes on any device count.
        checkpoint_dir: a directory to write the run's state to every ``checkpoint_every``
            chunks and after the last full chunk (format: ``mfpm_jax/_checkpoint.py``; the
            state is stored in the cloud's particle order). A ``KeyboardInterrupt`` during the
            run saves the state reached and is re-raised with a message naming the checkpoint
            (the frames so far are attached as ``err.trajectory``). Host-only: under a trace it
            raises ``ValueError``.
        resume: with ``checkpoint_dir``, continue from its checkpoint, bit-identically to an
            uninterrupted run (same arguments, including ``chunk``; a checkpoint of another run
            raises ``ValueError`` naming what differs); with no checkpoint there the run starts
            from step 0. ``resume=False`` starts afresh and replaces the directory's checkpoint.
        checkpoint_every: chunks between checkpoints (int >= 1).
        checkpoint_seconds: instead, a checkpoint once this many seconds of the run have
            passed since the last one (and after the last full chunk, and on Ctrl-C): a
            bounded cost where chunks are short and each checkpoint writes the state.
        max_steps: the largest step count accepted (default ``MAX_STEPS`` = 1e7); a longer run
            raises ``ValueError`` with the count, before any eigensolve when dt is given.
        check_stability: what to do, before the first step, when the scheme's growth rate
            predicts an amplification above ``e^GROWTH_WARN`` (e^10) over ``t_end``:
            ``"warn"`` (the default) a ``RuntimeWarning``, ``"raise"`` a ``RuntimeError``
            with the same message, ``"off"`` no check. The rate is a spectrum of this
            discretisation, material and stabilisation computed earlier
            (``mf.stability.spectrum``), else a cheap estimate computed here and cached on
            the discretisation (a second call pays nothing, nor one with other E or rho):
            80 Arnoldi steps on ``K~ / rho``, one matvec each, mapped exactly to the
            first-order eigenvalues of the plain, Rayleigh or Caughey scheme
            (``mfpm_jax/_spectral.py``, ``growth_estimate``). The estimate is in practice a
            lower bound: it finds the fast-growing modes that blow a run up and may miss slow
            ones. It is skipped for ``"hyperviscosity"``, above 2e5 interior dofs, under
            ``jit`` / ``grad`` / ``vmap``, when the material, loads or initial values are
            traced (the in-run growth bound still applies), and with ``mesh=``. Its cost is in
            benchmarks/README.md ("Stable defaults").
        boundary_solver: how each step recovers the boundary dofs where the boundary rows
            couple particles (traction boundaries; pure displacement / symmetry boundaries
            always use per-particle inverses): ``"auto"`` (the default: ``"dense"`` up to 1 500
            boundary rows, ``"host"`` above; on a mesh ``"dense"`` while its rows fit
            ``SHARD_DENSE_BB_BYTES`` per device, ``"gmres"`` above), ``"dense"`` (an inverse
            of K_BB built once in JAX), ``"host"`` (a sparse LU on the host, one callback a
            solve; not offered on a mesh) or ``"gmres"`` (block-Jacobi GMRES on the device,
            warm-started, to 10 eps relative residual: no host call and no
            ``nB^2`` array, for accelerators and large boundaries; slower than the host LU
            on a CPU). ``mfpm_jax/_condense.py`` has the details.

    Returns:
        :class:`Trajectory`.

    Inside ``jit`` / ``grad`` / ``vmap`` no host check runs: a non-finite or traced initial
    value, a material that makes the boundary rows singular, or a blow-up shows as
    ``traj.result`` (1 non-finite, 2 growth) and ``traj.failed_step`` with NaN frames after
    it; the growth bound is infinite when the material or loads are traced, so only result 1
    can occur then.
    """
    if mesh is not None:
        from ._shard_run import simulate_sharded

        return simulate_sharded(
            problem_or_disc,
            t_end,
            dt,
            mesh=mesh,
            save_every=save_every,
            material=material,
            bcs=bcs,
            body_force=body_force,
            u0=u0,
            v0=v0,
            observe=observe,
            throw=throw,
            stabilization=stabilization,
            chunk=chunk,
            boundary_solver=boundary_solver,
            progress=progress,
            checkpoint_dir=checkpoint_dir,
            resume=resume,
            checkpoint_every=checkpoint_every,
            checkpoint_seconds=checkpoint_seconds,
        )
    disc = as_discretization(problem_or_disc)
    material, bcs, body_force = resolve(disc, material, bcs, body_force)
    if (
        isinstance(checkpoint_every, bool)
        or int(checkpoint_every) != checkpoint_every
        or checkpoint_every < 1
    ):
        raise ValueError(f"simulate: `checkpoint_every` = {checkpoint_every!r}; use an int >= 1.")
    check_checkpoint_seconds(checkpoint_seconds, "simulate")
    if resume and checkpoint_dir is None:
        raise ValueError(
            "simulate: `resume=True` needs `checkpoint_dir=` (the directory a "
            "previous call wrote its checkpoint to)."
        )
    check_boundary_solver(boundary_solver, "simulate")  # before the eigensolve
    if check_stability not in CHECKS:
        raise ValueError(
            f"simulate: `check_stability` = {check_stability!r}; use one of {CHECKS} "
            '("warn" warns before a run that its growth rate says will blow up).'
        )
    base = disc.problem.material  # the dt check uses the problem's concrete material (API.md)
    stab = as_stabilization(stabilization)
    ref = _planning_disc(disc)
    plan = plan_steps(ref, base, stab, t_end, dt, save_every, max_steps)
    save_every = int(save_every)
    lay = layout(disc.structure)
    x, interior = disc.points, disc.plan.interior
    u0_at, v0_at = (initial(v, x, disc.dim, n, interior) for v, n in ((u0, "u0"), (v0, "v0")))
    U0, V0 = u0_at.reshape(-1)[lay.I], v0_at.reshape(-1)[lay.I]
    _check_growth(check_stability, ref, material, bcs, body_force, plan, U0, V0)
    scale = displacement_scale(disc, material, bcs, body_force, plan.t_end, U0, V0)
    bound = jnp.inf if scale is None else GROWTH_BOUND * scale
    prep = prepare(disc, material, plan, save_every, checkpoint, bound, boundary_solver)
    arrays, load_static = split_static((bcs, body_force))
    traced = is_traced((jax.tree_util.tree_leaves(prep), U0, V0, arrays))
    if traced and checkpoint_dir is not None:
        raise ValueError(
            "simulate: `checkpoint_dir=` is host-only, but this call is traced "
            "(jit / grad / vmap); checkpoint outside the transformation."
        )
    dt = plan.dt
    # Traced, one chunk holds every saved frame and the checkpointing above spans the run.
    sched = schedule(plan.n_steps, save_every, chunk, traced)
    chunk = sched.chunk
    # Jitted kernels unless an outer jit compiles them with the caller's program: under an
    # eager grad or vmap they are still one compiled program each, not op-by-op dispatch.
    K = kernels(load_static, observe, prep.static, jit=not _in_trace())
    state, frame0 = K.start(prep, arrays, U0, V0)
    frames, done, written, segments = [frame0], 0, 0, []
    fp = None
    if checkpoint_dir is not None:
        os.makedirs(checkpoint_dir, exist_ok=True)
        fp = _checkpoint.fingerprint(
            disc,
            plan.t_end,
            plan.dt,
            plan.n_steps,
            save_every,
            chunk,
            plan.res,
            material,
            observe,
            bcs=bcs,
            body_force=body_force,
            u0=u0_at[interior],
            v0=v0_at[interior],
            frame0=frame0,
        )
        loaded = _checkpoint.read(checkpoint_dir, fp) if resume else None
        if loaded is None:
            _checkpoint.clear(checkpoint_dir)
        else:
            state, frames, done, segments = _restore(loaded, lay, prep, frame0)
            written = len(frames)

    def save(st, n_done, n_frames):
        nonlocal written
        if n_frames > written:
            new = frames[written:n_frames]
            leaves = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *new)
            segments.append(
                _checkpoint.write_segment(
                    checkpoint_dir, len(segments), jax.tree_util.tree_leaves(leaves)
                )
            )
            written = n_frames
        return _checkpoint.write_state(
            checkpoint_dir, fp, _progress(st, n_done), *_fields(lay, prep, st), segments
        )

    def traj_of(st, fr, n_done, fail, with_tail=False):
        stacked = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *fr)
        times = saved_times(n_done, save_every, dt, plan.n_steps, with_tail)
        if fail:
            keep = kept_frames(times, int(st.failed), dt)
            times = times[:keep]
            stacked = jax.tree_util.tree_map(lambda v: v[:keep], stacked)
        return Trajectory(
            jnp.asarray(times),
            None if observe is not None else stacked,
            stacked if observe is not None else None,
            st.status,
            st.failed,
            material,
            x,
            disc,
            dt,
            plan.n_steps,
        )

    state, done, fail, tail = run_chunks(
        lambda st, m: K.chunk(prep, st, arrays, m),
        lambda st, n: K.tail(prep, st, arrays, n),
        # the one host read of the chunk (traced: none, and no progress or checkpoints)
        (lambda st: False) if traced else (lambda st: int(st.status) != 0),
        state,
        frames,
        done,
        sched,
        save=None if checkpoint_dir is None else save,
        checkpoint_every=checkpoint_every,
        checkpoint_seconds=checkpoint_seconds,
        progress=False if traced else progress,
        partial=None
        if traced
        else lambda st, fr, n_done: traj_of(st, fr, n_done, int(st.status) != 0),
    )
    traj = traj_of(state, frames, done, fail, with_tail=tail)
    if fail and throw:
        raise blow_up_error(
            "simulate",
            int(state.status),
            int(state.failed),
            dt,
            plan.dt_crit,
            scale,
            traj,
        )
    return traj


_PLANNING: collections.OrderedDict = collections.OrderedDict()  # (structure, cloud) -> disc


def _planning_disc(disc):
    """The discretisation a run's step is planned on: critical step, damping coefficients and
    the growth check.

    ``disc`` itself, unless its positions are traced (``with_points`` under ``jit`` or
    ``grad``). Then it is the same tables at the cloud's own positions: the step is planned on
    concrete positions, as it is on the problem's own material rather than a traced override
    (API.md), and no eigensolve is staged into the trace. Kept per structure and cloud."""
    if not is_traced(disc.points):
        return disc
    cloud = np.ascontiguousarray(disc.problem.cloud.points)
    key = (disc.structure, cloud.shape, hashlib.sha256(cloud.view(np.uint8)).hexdigest())

    def make():
        with eager():
            return disc.with_points(cloud)

    return kept(_PLANNING, key, make, 4)


def _in_trace() -> bool:
    """True inside a ``jit`` / ``grad`` / ``vmap`` trace (constants become tracers)."""
    return isinstance(jnp.zeros(()) + 0, jax.core.Tracer)


def _check_growth(mode, disc, material, bcs, body_force, plan, U0, V0):
    """simulate's pre-run check: warn (or raise) when the growth rate of the scheme it runs
    predicts more than ``e^GROWTH_WARN`` amplification over ``t_end``.

    The rate comes from a spectrum cached on the discretisation, else from the cheap
    :func:`mfpm_jax._spectral.growth_estimate` (cached there too). Traced runs only read the
    cache, and not at all for a traced material: no host eigen-work is staged into a trace.
    """
    if mode == "off":
        return
    arrays, _ = split_static((bcs, body_force))
    mat_leaves = (material.E, material.nu, material.rho)
    traced = _in_trace() or is_traced((mat_leaves, disc.points, arrays, U0, V0))
    res = plan.res
    if is_traced(mat_leaves):
        est = None  # no spectrum of a traced material exists
    elif traced:
        est = cached_spectrum(disc, material, res)
    else:
        est = cached_spectrum(disc, material, res) or growth_estimate(disc, material, res)
    if est is None or est.growth_rate * plan.t_end <= GROWTH_WARN:
        return
    what = (
        "the condensed operator has"
        if not isinstance(est, GrowthEstimate)
        else f"a cheap estimate ({est.n_matvecs} Arnoldi steps on the condensed operator) finds"
    )
    msg = (
        f"simulate: {what} a mode growing at {est.growth_rate:.3g} per unit time "
        f"(stabilization={res.kind!r}), so a run to t_end = {plan.t_end:g} amplifies it by "
        f"about e^{est.growth_rate * plan.t_end:.1f}; expect blow-up. Use the default "
        f"stabilization='caughey' (with k >= 13 on jittered layouts), symmetric stencils "
        f"(complete neighbour shells) and kernel weights, or shorten the run "
        f"(mf.stability.spectrum gives the full spectrum; check_stability='off' skips "
        f"this check)."
    )
    if mode == "raise":
        raise RuntimeError(msg)
    warnings.warn(msg, RuntimeWarning, stacklevel=3)


def _progress(state, done):
    return {
        "saves_done": int(done),
        "step": int(state.step),
        "status": int(state.status),
        "failed": int(state.failed),
    }


def _fields(lay, prep, state):
    """``(u_prev, u_cur)`` ``[N, dim]`` in the cloud's order (the checkpoint's state)."""
    u_prev = np.zeros(lay.n * lay.dim)
    u_cur = np.zeros(lay.n * lay.dim)
    u_prev[lay.I], u_cur[lay.I] = np.asarray(state.s_prev), np.asarray(state.s_cur)
    if prep.static.kind != "none":
        u_prev[lay.B] = np.asarray(state.sB_prev)
    return u_prev.reshape(lay.n, lay.dim), u_cur.reshape(lay.n, lay.dim)


def _restore(loaded, lay, prep, frame0):
    progress, u_prev, u_cur, segs = loaded
    dtype = prep.points.dtype
    up, uc = u_prev.reshape(-1), u_cur.reshape(-1)
    sB = up[lay.B] if prep.static.kind != "none" else np.zeros(0)
    state = State(
        jnp.asarray(up[lay.I], dtype),
        jnp.asarray(uc[lay.I], dtype),
        jnp.asarray(sB, dtype),
        jnp.int32(progress["step"]),
        jnp.int32(progress["status"]),
        jnp.int32(progress["failed"]),
    )
    treedef = jax.tree_util.tree_structure(frame0)
    frames = [jax.tree_util.tree_unflatten(treedef, [jnp.asarray(v) for v in seg]) for seg in segs]
    names = [f"frames-{i:06d}.npz" for i in range(len(segs))]
    return state, frames, int(progress["saves_done"]), names
