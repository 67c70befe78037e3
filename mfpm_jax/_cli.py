"""``mfpm-jax``: run a benchmark scene and print a summary or a JSON report.

Exit codes: 0 done; 1 a dynamic run blew up (the report is still printed and written);
2 a user error (bad option, missing extra, bad output path, not enough memory, a full disk),
always as one line on stderr; 130 interrupted (Ctrl-C). A library warning (such as simulate's
pre-run growth check) shows as one ``mfpm-jax: warning:`` line on stderr. Output paths, extras
and the memory estimate are checked before anything is computed, and every file is written
atomically.
"""

from __future__ import annotations

import argparse
import errno
import hashlib
import importlib.util
import inspect
import math
import os
import shutil
import sys
import warnings

STATIC_SCENES = ("kirsch", "lame_sphere", "rod_1d")
DYNAMIC_SCENES = ("impulse_bar", "impulse_bar_3d", "annulus")
SCENE_DIM = {
    "kirsch": 2,
    "lame_sphere": 3,
    "rod_1d": 1,
    "impulse_bar": 2,
    "impulse_bar_3d": 3,
    "annulus": 2,
}
EXIT_BLOWUP, EXIT_USAGE, EXIT_INTERRUPT = 1, 2, 130
# A dynamic run's checkpoint: at most this often (and on Ctrl-C), so that its writes stay a
# small part of a run with many short chunks.
CHECKPOINT_SECONDS = 30.0
# simulate's boundary_solver values (_condense.BOUNDARY_SOLVERS), spelled out here so that
# parsing the command line imports no JAX; a test keeps the two equal.
BOUNDARY_SOLVERS = ("auto", "dense", "host", "gmres")


class UserError(Exception):
    """A mistake the user can fix: reported as one line on stderr, exit code 2."""


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="mfpm-jax",
        description="Run an MFPM benchmark scene against its exact solution and print its "
        "errors, or run the benchmark table (mfpm-jax bench [--quick]).",
        epilog="Exit codes: 0 done, 1 a dynamic run blew up, 2 a user error, 130 interrupted. "
        "Compiled kernels are cached in ~/.cache/mfpm_jax (or $XDG_CACHE_HOME, or "
        "$MFPM_JAX_CACHE_DIR); MFPM_JAX_NO_CACHE=1 turns the cache off.",
    )
    ap.add_argument("scene", help=f"one of {', '.join(STATIC_SCENES + DYNAMIC_SCENES)}, or bench")
    ap.add_argument(
        "--n",
        type=int,
        default=None,
        help="target particle count (default: the scene's; the actual count is printed)",
    )
    ap.add_argument(
        "--k",
        type=int,
        default=None,
        help="neighbours per particle, self included (default: the scene's)",
    )
    ap.add_argument(
        "--layout", default=None, help="particle layout (default: the scene's documented one)"
    )
    ap.add_argument(
        "--jitter",
        type=float,
        default=0.0,
        help="random displacement of interior particles, in units of the spacing (default 0)",
    )
    ap.add_argument("--seed", type=int, default=0, help="seed of the jitter (default 0)")
    ap.add_argument(
        "--weights",
        default=None,
        choices=("voronoi", "unit", "kernel"),
        help="projection weights (default: the scene's)",
    )
    ap.add_argument(
        "--order",
        type=int,
        default=None,
        metavar="P",
        help="degree of the Taylor fit, 2, 3 or 4, passed to discretize(order=P) (default: "
        "the scene's own: 4 for kirsch and annulus, 2 for the others)",
    )
    ap.add_argument(
        "--boundary-stencils",
        default=None,
        choices=("all", "interior"),
        help="what boundary particles' stencils are drawn from; 'interior' makes the dynamics' "
        "boundary solve particle-local (default: all particles)",
    )
    ap.add_argument(
        "--t-end", type=float, default=None, help="dynamic scenes: end time (default: the scene's)"
    )
    ap.add_argument(
        "--dt",
        type=float,
        default=None,
        help="dynamic scenes: time step (default: a safety factor times the critical step)",
    )
    ap.add_argument(
        "--stabilization",
        default=None,
        choices=("caughey", "rayleigh", "hyperviscosity", "none"),
        help="dynamic scenes: velocity damping (default caughey; none = plain)",
    )
    ap.add_argument(
        "--boundary-solver",
        default=None,
        choices=BOUNDARY_SOLVERS,
        help="dynamic scenes: how each step recovers the traction-boundary values (default "
        "auto: a dense inverse for small boundaries, else the host LU; gmres runs on the "
        "device)",
    )
    ap.add_argument(
        "--checkpoint",
        default=None,
        metavar="DIR",
        help="dynamic scenes: save the run's state and frames in DIR every 30 s and on "
        "Ctrl-C, so that an interrupt or a crash keeps the work done (default: a folder in "
        "the user cache, removed when the run ends; none with MFPM_JAX_NO_CACHE set)",
    )
    ap.add_argument(
        "--resume",
        action="store_true",
        help="dynamic scenes: continue the interrupted run of the same command from its "
        "checkpoint (a fresh run if there is none)",
    )
    ap.add_argument(
        "--json",
        nargs="?",
        const="-",
        default=None,
        metavar="FILE.json",
        help="print exactly one JSON object (the report) to stdout, or write it to FILE.json",
    )
    ap.add_argument(
        "--plot",
        default=None,
        metavar="FILE.png",
        help="save a figure of the result (needs matplotlib: the plot extra)",
    )
    ap.add_argument(
        "--vtk",
        default=None,
        metavar="FILE.vtu",
        help="save the particles with displacement and stress for ParaView (the "
        "last frame for dynamic scenes; needs meshio: the io extra)",
    )
    ap.add_argument(
        "--max-memory",
        type=float,
        default=None,
        metavar="GB",
        help="refuse runs estimated to need more than GB gigabytes (default: the "
        "memory available now)",
    )
    ap.add_argument(
        "--quick",
        action="store_true",
        help="bench: two small Kirsch sizes only (well under a minute)",
    )
    return ap


def _summary(rep: dict) -> str:
    lines = [
        f"mfpm-jax {rep['scene']}: {rep['dim']}D, {rep['n_particles']} particles, "
        f"k = {rep['k']} (padded K = {rep['stencils']['K']}), weights = {rep['weights']}"
    ]
    for key, val in rep["quantities"].items():
        if isinstance(val, float):
            lines.append(f"  {key:<18s} {val:.6g}")
    for key, val in rep["errors"].items():
        lines.append(f"  {key:<18s} {val:.3e}")
    t = {k: v for k, v in rep["timings"].items() if v is not None}
    lines.append("  timings [s]: " + ", ".join(f"{k} {v:.2f}" for k, v in t.items()))
    return "\n".join(lines)


# -- checks made before anything is computed ----------------------------------------------------


def _check_extras(args) -> None:
    need = [("--vtk", "meshio", "io"), ("--plot", "matplotlib", "plot")]
    for flag, module, extra in need:
        if getattr(args, flag[2:]) and importlib.util.find_spec(module) is None:
            raise UserError(
                f"{flag} needs {module}, which is not installed: "
                f"pip install 'mfpm_jax[{extra}]', or drop {flag}."
            )


def _check_output_path(flag: str, path: str, suffix: str) -> None:
    """The file can be created or replaced: its folder exists, is a folder and is writable."""
    if not path.lower().endswith(suffix):
        raise UserError(f"{flag} {path!r}: the file name must end in {suffix}.")
    if os.path.isdir(path):
        raise UserError(f"{flag} {path!r} is a directory; give a file name ending in {suffix}.")
    folder = os.path.dirname(os.path.abspath(path))
    probe = folder
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not os.path.isdir(probe):
        raise UserError(
            f"{flag} {path!r}: {probe!r} is a file, not a directory; choose another path."
        )
    if probe != folder:
        raise UserError(
            f"{flag} {path!r}: the directory {folder!r} does not exist; create it first (mkdir -p)."
        )
    if not os.access(folder, os.W_OK | os.X_OK):
        raise UserError(
            f"{flag} {path!r}: the directory {folder!r} is not writable; choose another path."
        )
    if os.path.exists(path) and not os.access(path, os.W_OK):
        # the rename would still replace it; refuse rather than overwrite a read-only file
        raise UserError(f"{flag} {path!r} exists and is read-only; choose another path.")


def _scene_defaults(name: str, jitter: float) -> tuple[int, int]:
    """The scene's default (n, k), without building it."""
    from . import scenes

    n = inspect.signature(getattr(scenes, name)).parameters["n"].default
    return n, scenes.default_k(name, jitter)


def _check_memory(args) -> None:
    from ._checks import available_memory, memory_estimate

    n_default, k_default = _scene_defaults(args.scene, args.jitter)
    n = n_default if args.n is None else args.n
    k = k_default if args.k is None else args.k
    if n < 2:
        raise UserError(f"--n {n}: a scene needs at least 2 particles.")
    if k is None:
        k = {1: 5, 2: 13, 3: 27}[SCENE_DIM[args.scene]]
    need = memory_estimate(n, k, SCENE_DIM[args.scene])
    if args.max_memory is not None:
        if not args.max_memory > 0:
            raise UserError(f"--max-memory {args.max_memory}: give a size in GB > 0.")
        limit, what = args.max_memory * 1e9, "the --max-memory limit"
    else:
        limit, what = available_memory(), "the memory available now"
        if limit is None:
            return
    if need > limit:
        raise UserError(
            f"--n {n} with k = {k} needs an estimated {need / 2**30:.1f} GiB, more than "
            f"{what} ({limit / 2**30:.1f} GiB); use a smaller --n or --k, or raise --max-memory."
        )


def _precheck(args) -> None:
    if args.scene not in STATIC_SCENES + DYNAMIC_SCENES:
        raise UserError(
            f"unknown scene {args.scene!r}; choose from "
            f"{', '.join(STATIC_SCENES + DYNAMIC_SCENES)} or bench."
        )
    if args.scene in STATIC_SCENES:
        for flag in ("t_end", "dt", "stabilization", "boundary_solver", "checkpoint"):
            if getattr(args, flag) is not None:
                raise UserError(
                    f"--{flag.replace('_', '-')} applies to the dynamic scenes "
                    f"({', '.join(DYNAMIC_SCENES)}), not to {args.scene}."
                )
        if args.resume:
            raise UserError(
                f"--resume applies to the dynamic scenes ({', '.join(DYNAMIC_SCENES)}), "
                f"not to {args.scene}."
            )
    for flag, val in (("--t-end", args.t_end), ("--dt", args.dt), ("--jitter", args.jitter)):
        if val is not None and not math.isfinite(val):
            raise UserError(f"{flag} {val}: give a finite number.")
    _check_extras(args)
    for flag, path, suffix in (
        ("--json", args.json, ".json"),
        ("--plot", args.plot, ".png"),
        ("--vtk", args.vtk, ".vtu"),
    ):
        if path is not None and path != "-":
            _check_output_path(flag, path, suffix)
    _check_memory(args)


# -- the run and its outputs --------------------------------------------------------------------


def _write(flag: str, path: str, write) -> None:
    try:
        write()
    except OSError as err:
        why = (
            "the disk is full"
            if err.errno in (errno.ENOSPC, errno.EDQUOT)
            else (err.strerror or str(err))
        )
        raise UserError(f"{flag}: could not write {path!r}: {why}; nothing was replaced.") from err


def _print_stdout(text: str) -> None:
    try:
        sys.stdout.write(text + "\n")
        sys.stdout.flush()
    except OSError as err:
        # Python would report the failed flush again at exit: point stdout at /dev/null
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError, AttributeError):
            pass
        why = (
            "the disk is full"
            if err.errno in (errno.ENOSPC, errno.EDQUOT)
            else (err.strerror or str(err))
        )
        raise UserError(f"could not write the report to stdout: {why}.") from err


def _blowup_message(traj) -> str | None:
    if traj is None or int(traj.result) == 0:
        return None
    step = int(traj.failed_step)
    what = {1: "a non-finite state", 2: "the displacement grew past its bound"}.get(
        int(traj.result), f"result code {int(traj.result)}"
    )
    return (
        f"blow-up at step {step} of {traj.n_steps} (t = {step * traj.dt:.4g}): {what}; "
        f"the errors cover only the frames before it. Use the default --stabilization, a "
        f"larger --k, or a smaller --dt."
    )


def _checkpoint_dir(args) -> str | None:
    """``--checkpoint``, else a folder of the user cache named by the run's options (the same
    command finds it again for ``--resume``), else None when the cache is off or not
    writable."""
    if args.checkpoint is not None:
        return args.checkpoint
    from ._cache import ENV_OFF, cache_dir

    if os.environ.get(ENV_OFF, "") not in ("", "0"):
        return None
    keys = ("scene", "n", "k", "layout", "jitter", "seed", "weights", "order", "t_end", "dt")
    keys += ("stabilization", "boundary_solver", "boundary_stencils")
    run = repr([(k, getattr(args, k, None)) for k in keys] + [bool(args.vtk)]).encode()
    name = f"{args.scene}-{hashlib.sha256(run).hexdigest()[:16]}"
    path = os.path.join(os.path.dirname(cache_dir()), "checkpoints", name)
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None
    return path if os.access(path, os.W_OK) else None


def _run(args) -> int:
    import jax

    from ._cache import enable_compilation_cache

    enable_compilation_cache()
    jax.config.update("jax_enable_x64", True)  # accuracy work runs in float64
    import mfpm_jax as mf

    make = getattr(mf.scenes, args.scene)
    kw = {"layout": args.layout, "jitter": args.jitter, "seed": args.seed}
    if args.n is not None:
        kw["n"] = args.n
    dynamic = args.scene in DYNAMIC_SCENES
    try:
        scene = make(**kw)
        opts = {
            "k": args.k,
            "weights": args.weights,
            "order": args.order,
            "boundary_stencils": args.boundary_stencils,
        }
        checkpoint = _checkpoint_dir(args) if dynamic else None
        if dynamic:
            # growth_rate from a dense spectrum when it is cheap (up to 1500 interior dofs)
            opts.update(
                checkpoint_dir=checkpoint,
                resume=args.resume,
                checkpoint_seconds=CHECKPOINT_SECONDS,
                t_end=args.t_end,
                dt=args.dt,
                progress=args.json != "-",
                spectrum_max=1500,
                stabilization=args.stabilization,
                boundary_solver=args.boundary_solver,
                keep_frames=bool(args.vtk),
            )
        rep = scene.run(**opts)
    except ValueError as err:
        raise UserError(str(err)) from err
    if checkpoint is not None and args.checkpoint is None:
        shutil.rmtree(checkpoint, ignore_errors=True)  # the run is done: the default goes
    disc, sol, series = rep.disc, rep.solution, rep.series
    blowup = _blowup_message(sol) if dynamic else None
    # The numbers first: an interrupt or a failed figure later keeps them.
    if args.json == "-":
        _print_stdout(rep.to_json())
    else:
        if args.json is not None:
            from .io import write_json

            _write("--json", args.json, lambda: write_json(args.json, rep.to_dict()))
        _print_stdout(_summary(rep))
    if args.vtk:
        from .io import write_vtu

        if dynamic:
            u = None if sol.displacement is None else sol.displacement[-1]
            fields = {} if u is None else {"displacement": u, "stress": mf.stress(disc, u)}
            if not fields:
                print(
                    f"mfpm-jax: --vtk: {args.scene} stored no frames; writing the particles only.",
                    file=sys.stderr,
                )
            elif blowup:
                print(
                    f"mfpm-jax: --vtk: the fields are those of t = {float(sol.times[-1]):.4g}, "
                    f"the last frame before the blow-up.",
                    file=sys.stderr,
                )
        else:
            fields = {"displacement": sol.displacement, "stress": sol.stress}
        _write("--vtk", args.vtk, lambda: write_vtu(args.vtk, disc.points, fields))
    if args.plot:
        from .plot import plot_dynamic, plot_scene

        if dynamic:
            _write("--plot", args.plot, lambda: plot_dynamic(scene, series, args.plot))
        else:
            _write("--plot", args.plot, lambda: plot_scene(scene, disc, sol, args.plot))
    if blowup:
        print(f"mfpm-jax: {blowup}", file=sys.stderr)
        return EXIT_BLOWUP
    return 0


def _show_warning(message, category, filename, lineno, file=None, line=None):
    # a command-line user needs the message, not the library's source line
    print(f"mfpm-jax: warning: {message}", file=sys.stderr)


def main(argv=None) -> int:
    """Entry point of ``mfpm-jax`` (see the module docstring for the exit codes)."""
    args = _parser().parse_args(argv)
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        return _main(args)


def _main(args) -> int:
    try:
        if args.scene == "bench":
            from ._bench import run_bench

            return run_bench(quick=args.quick)
        _precheck(args)
        return _run(args)
    except UserError as err:
        print(f"mfpm-jax: {err}", file=sys.stderr)
        return EXIT_USAGE
    except MemoryError:
        print("mfpm-jax: out of memory; use a smaller --n or --k.", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as err:
        saved = getattr(err, "checkpoint", None)
        where = (
            f"the state and the frames so far are saved in {os.path.dirname(saved)}; run the "
            "same command with --resume to continue"
            if saved
            else "the outputs written so far are complete, no file was left half-written"
        )
        # after a progress bar's carriage return, on a line of its own
        print(f"\nmfpm-jax: interrupted; {where}.", file=sys.stderr)
        return EXIT_INTERRUPT


if __name__ == "__main__":
    sys.exit(main())
