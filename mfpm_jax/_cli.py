"""``mfpm-jax``: run a benchmark scene and print a summary or a JSON report."""

from __future__ import annotations

import argparse
import json
import sys

STATIC_SCENES = ("kirsch", "lame_sphere", "rod_1d")
DYNAMIC_SCENES = ("impulse_bar", "impulse_bar_3d", "annulus")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="mfpm-jax", description="Run an MFPM benchmark scene against its exact solution."
    )
    ap.add_argument("scene", help=f"one of {', '.join(STATIC_SCENES + DYNAMIC_SCENES)}, or bench")
    ap.add_argument("--n", type=int, default=None, help="target particle count")
    ap.add_argument("--k", type=int, default=None, help="neighbours per particle (self included)")
    ap.add_argument("--layout", default=None)
    ap.add_argument("--jitter", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--weights", default=None, choices=("voronoi", "unit", "kernel"),
                    help="projection weights (default: the scene's)")
    ap.add_argument("--t-end", type=float, default=None)
    ap.add_argument("--dt", type=float, default=None)
    ap.add_argument("--stabilization", default=None,
                    choices=("caughey", "rayleigh", "hyperviscosity", "none"),
                    help="dynamic scenes: velocity damping (default caughey; none = plain)")
    ap.add_argument("--json", action="store_true", help="print exactly one JSON object")
    ap.add_argument("--plot", default=None, metavar="FILE.png")
    ap.add_argument("--vtk", default=None, metavar="FILE.vtu")
    ap.add_argument("--quick", action="store_true", help="bench: small sizes only")
    return ap


def _summary(rep: dict) -> str:
    lines = [f"mfpm-jax {rep['scene']}: {rep['dim']}D, {rep['n_particles']} particles, "
             f"k = {rep['k']} (padded K = {rep['stencils']['K']}), weights = {rep['weights']}"]  # fmt: skip
    for key, val in rep["quantities"].items():
        if isinstance(val, float):
            lines.append(f"  {key:<18s} {val:.6g}")
    for key, val in rep["errors"].items():
        lines.append(f"  {key:<18s} {val:.3e}")
    t = rep["timings"]
    lines.append("  timings [s]: " + ", ".join(f"{k} {v:.2f}" for k, v in t.items()))
    return "\n".join(lines)


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)  # accuracy work runs in float64
    import mfpm_jax as mf

    if args.scene == "bench":
        from ._bench import run_bench

        return run_bench(quick=args.quick)
    if args.scene not in STATIC_SCENES + DYNAMIC_SCENES:
        print(f"mfpm-jax: unknown scene {args.scene!r}; choose from "
              f"{', '.join(STATIC_SCENES + DYNAMIC_SCENES)} or bench.", file=sys.stderr)  # fmt: skip
        return 2
    make = getattr(mf.scenes, args.scene)
    kw = {"layout": args.layout, "jitter": args.jitter, "seed": args.seed}
    if args.n is not None:
        kw["n"] = args.n
    try:
        scene = make(**kw)
        opts = {"k": args.k, "weights": args.weights}
        if args.scene in DYNAMIC_SCENES:
            # growth_rate from a dense spectrum when it is cheap (up to 1500 interior dofs)
            opts.update(t_end=args.t_end, dt=args.dt, progress=not args.json, spectrum_max=1500,
                        stabilization=args.stabilization)
        rep = scene.run(**opts)
    except ValueError as err:
        print(f"mfpm-jax: {err}", file=sys.stderr)
        return 2
    disc, sol, series = rep.pop("_disc"), rep.pop("_solution"), rep.pop("_series", None)
    if args.plot:
        from .plot import plot_dynamic, plot_scene

        if args.scene in DYNAMIC_SCENES:
            plot_dynamic(scene, series, args.plot)
        else:
            plot_scene(scene, disc, sol, args.plot)
    if args.vtk:
        from .io import write_vtu

        if args.scene in DYNAMIC_SCENES:
            fields = {"displacement": sol.displacement[-1]} if sol.displacement is not None else {}
        else:
            fields = {"displacement": sol.displacement, "stress": sol.stress}
        write_vtu(args.vtk, disc.points, fields)
    if args.json:
        print(json.dumps(rep))
    else:
        print(_summary(rep))
    return 0


if __name__ == "__main__":
    sys.exit(main())
