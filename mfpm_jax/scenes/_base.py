"""What every scene shares: the Scene container, its run() for static and dynamic scenes."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import jax

from .._cloud import Cloud
from .._condense import blocks
from .._discretize import discretize
from .._dynamics import critical_dt, simulate
from .._problem import Problem
from .._solve import solve_static
from ._report import Report, Scores

__all__ = ["Scene", "Scores", "discretize_kwargs", "simulate_scene", "cloud"]


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A benchmark problem with its exact solution.

    Attributes:
        name: the scene's name (``"kirsch"``, ...).
        problem: the :class:`mfpm_jax.Problem`.
        exact_displacement: ``f(x, t=0.0) -> [n, dim]``.
        exact_stress: ``f(x, t=0.0) -> [n, dim, dim]``.
        defaults: default options of :meth:`run` (k, weights, order, t_end, ...), a copy of
            the scene module's ``*_DEFAULTS`` dict; its ``k`` is a dict from Taylor order to
            the k measured there. :meth:`options` gives them resolved for one run.
        errors: ``errors(disc, result) -> Scores`` for every scene, ``result`` being the
            StaticSolution of :func:`mfpm_jax.solve_static` or the Trajectory of
            :func:`mfpm_jax.simulate` on ``disc``.
        dynamic: whether :meth:`run` simulates.
        simulate_kwargs: dynamic scenes, ``(disc, keep_frames) -> dict`` of the extra
            :func:`mfpm_jax.simulate` arguments the scene's errors need (its observer, its
            initial velocity). An observer that also returns the frame, ``(value, u)``, is
            unpacked into the trajectory's displacement. The same callables come back for
            the same ``disc``, so that repeated runs reuse the compiled loop.
    """

    name: str
    problem: Problem
    exact_displacement: Callable
    exact_stress: Callable
    defaults: dict
    errors: Callable
    dynamic: bool = False
    simulate_kwargs: Callable | None = None

    def options(self, **overrides) -> dict:
        """The scene's defaults with ``overrides`` applied (None values keep the default).

        ``k`` comes back resolved: an explicit ``k`` wins; otherwise the k the scene's defaults
        measure at the run's Taylor order (``defaults["k"]``, a dict from order to k), or None,
        the library's default stencils of that order, for an order the scene did not measure.
        """
        opts = {**self.defaults, **{k: v for k, v in overrides.items() if v is not None}}
        if overrides.get("k") is None:
            opts["k"] = measured_k(self.defaults, opts.get("order"))
        return opts

    def discretize(self, **overrides):
        """The Discretization that :meth:`run` uses with the same options (k, weights, order...)."""
        return discretize(self.problem, **discretize_kwargs(self.options(**overrides)))

    def run(self, **options) -> Report:
        """Solve (or simulate) with the scene's defaults and return a :class:`Report` (API.md).

        Options: ``k``, ``weights``, ``variant``, ``solver``, ``order``,
        ``boundary_stencils`` and ``factor_precision`` (passed to ``discretize``, the last
        three only when given);
        ``timing=False`` skips the second, warm solve of a static scene (``timings["solve"]``
        is then the first solve, compile included, and ``timings["compile"]`` is None);
        dynamic scenes also take ``t_end``, ``dt``, ``save_every``, ``stabilization``,
        ``boundary_solver`` (``simulate``'s), ``progress`` and ``keep_frames`` (store every
        frame's displacement, so that the last frame can be written out),
        ``checkpoint_dir``, ``resume`` and ``checkpoint_seconds`` (``simulate``'s) and
        ``spectrum_max``: the report's ``growth_rate`` comes from a dense spectrum when the
        run has at most that many interior dofs (default 0: None; the CLI passes 1500).
        """
        opts = self.options(**options)

        if self.dynamic:
            return run_dynamic_scene(self, opts)
        return run_static_scene(self, opts)


def discretize_kwargs(opts: dict) -> dict:
    """``discretize`` arguments from a scene's resolved options (:meth:`Scene.options`)."""
    kw = {
        "k": opts.get("k"),
        "weights": opts.get("weights", "voronoi"),
        "variant": opts.get("variant", "mfpm"),
        "solver": opts.get("solver", "auto"),
    }
    for name in ("order", "boundary_stencils", "factor_precision"):
        if opts.get(name) is not None:
            kw[name] = opts[name]
    return kw


def measured_k(defaults: dict, order) -> int | None:
    """The k a scene's ``defaults`` measure at Taylor ``order`` (None: not measured there).

    Each scene measures its k at one order (the Kirsch plate's 21 at order 2, for instance); at
    another order the library's default stencils, sized for that order, apply.
    """
    return (defaults.get("k") or {}).get(order or 2)


def run_static_scene(scene: Scene, opts: dict) -> Report:
    t0 = time.perf_counter()
    disc = discretize(scene.problem, **discretize_kwargs(opts))
    t1 = time.perf_counter()
    sol = solve_static(disc)
    jax.block_until_ready(sol.displacement)
    t2 = time.perf_counter()
    tim = dict(disc.timings)
    if opts.get("timing", True):
        # A second solve with fresh values times the warm path (no compile, no cached LU).
        warm = solve_static(
            disc,
            material=dataclasses.replace(
                scene.problem.material, E=scene.problem.material.E * (1 + 1e-12)
            ),
        )
        jax.block_until_ready(warm.displacement)
        solve_t = time.perf_counter() - t2
        tim.update({"solve": solve_t, "compile": max(t2 - t1 - solve_t, 0.0)})
    else:
        tim.update({"solve": t2 - t1, "compile": None})
    tim["total"] = t2 - t0
    scores = scene.errors(disc, sol)
    return Report(
        scene.name,
        disc.dim,
        disc.n,
        disc.k,
        opts["weights"],
        scores.errors,
        scores.quantities,
        tim,
        None,
        0,
        True,
        None,
        disc.stencil_quality(),
        disc,
        sol,
    )


def cloud(points, tags, normals):
    return Cloud(points, tags=tags, normals=normals)


def simulate_scene(scene: Scene, disc, opts: dict):
    """``simulate`` a dynamic scene on ``disc`` with the run's options, then score it.

    Returns ``(trajectory, scores)``; the scores' quantities carry the ``critical_dt`` of
    the run's stabilisation.
    """
    extra = scene.simulate_kwargs(disc, bool(opts.get("keep_frames")))
    traj = simulate(
        disc,
        opts["t_end"],
        dt=opts.get("dt"),
        save_every=opts.get("save_every") or 1,
        throw=False,
        progress=opts.get("progress", False),
        stabilization=opts.get("stabilization"),
        boundary_solver=opts.get("boundary_solver") or "auto",
        checkpoint_dir=opts.get("checkpoint_dir"),
        resume=bool(opts.get("resume", False)),
        checkpoint_seconds=opts.get("checkpoint_seconds"),
        **extra,
    )
    if opts.get("keep_frames") and "observe" in extra:
        observed, frames = traj.observed
        traj = dataclasses.replace(traj, displacement=frames, observed=observed)
    scores = scene.errors(disc, traj)
    crit = critical_dt(disc, stabilization=opts.get("stabilization"))
    return traj, scores._replace(quantities={**scores.quantities, "critical_dt": crit})


def run_dynamic_scene(scene: Scene, opts: dict) -> Report:
    t0 = time.perf_counter()
    disc = discretize(scene.problem, **discretize_kwargs(opts))
    t1 = time.perf_counter()
    traj, scores = simulate_scene(scene, disc, opts)
    jax.block_until_ready(traj.result)
    t2 = time.perf_counter()
    tim = dict(disc.timings)
    tim.update({"solve": t2 - t1, "compile": 0.0, "total": t2 - t0})
    growth = None
    if len(blocks(disc.structure).I) <= opts.get("spectrum_max", 0):  # opt-in: dense eigvals
        from ..stability import spectrum

        growth = spectrum(disc, stabilization=opts.get("stabilization")).growth_rate
    crit = scores.quantities["critical_dt"]
    stable = int(traj.result) == 0 and traj.dt <= crit * (1 + 1e-9)
    return Report(
        scene.name,
        disc.dim,
        disc.n,
        disc.k,
        opts.get("weights", "kernel"),
        scores.errors,
        scores.quantities,
        tim,
        traj.dt,
        traj.n_steps,
        bool(stable),
        growth,
        disc.stencil_quality(),
        disc,
        traj,
        scores.series,
    )
