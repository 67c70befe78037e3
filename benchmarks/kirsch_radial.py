"""Kirsch errors against the O-grid's radial spacing exponent, at the scene's defaults.

    python benchmarks/kirsch_radial.py                          # g = 1.0, 1.25, 0.8
    python benchmarks/kirsch_radial.py --exponents 1,1.25 --n 4000,8000

For each exponent g (radial spacing ~ r^g, ``mf.scenes.kirsch(n, radial_exponent=g)``) and each
size, one ``scene.run(timing=False)`` (order 4 by the scene's default), printing sif_error,
hole_stress_max and displacement_l2.
"""

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import mfpm_jax as mf  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--exponents", default="1.0,1.25,0.8")
    ap.add_argument("--n", default="1000,2000,4000,8000,16000")
    args = ap.parse_args(argv)
    for g in (float(v) for v in args.exponents.split(",")):
        for n in (int(v) for v in args.n.split(",")):
            r = mf.scenes.kirsch(n=n, radial_exponent=g).run(timing=False)
            e = r["errors"]
            print(
                f"exp {g} n {r['n_particles']} sif {e['sif_error']:.3e} "
                f"hole {e['hole_stress_max']:.3e} disp {e['displacement_l2']:.3e}",
                flush=True,
            )


if __name__ == "__main__":
    main()
