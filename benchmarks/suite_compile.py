"""Wall time of a few compile-heavy tests under the suite's XLA settings, one process per run.

The test suite is compile-bound, and ``tests/conftest.py`` chooses how XLA compiles. This
script runs the same tests (one pytest process, no xdist) under each setting, alternating the
settings within every repeat so that they share the machine's load, and prints the median wall
time of each with its ratio to the fully optimised run:

- ``optimised``: ``MFPM_JAX_TEST_OPTIMIZE=1``, XLA's defaults;
- ``fast, fusion emitters``: the conftest flags with XLA's current fusion emitters;
- ``fast`` (the suite's default): the conftest flags with the older elemental emitters.

    python benchmarks/suite_compile.py                 # 3 repeats of the default tests
    python benchmarks/suite_compile.py --repeats 5 tests/test_operators.py

Writes ``benchmarks/results/suite_compile.csv`` (every run).
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
TESTS = [
    "tests/test_operators.py::test_convergence_2d",
    "tests/test_high_order.py::test_kirsch_order_four_converges_fast",
    "tests/test_dynamics.py::test_bar_3d_agrees_with_2d_at_matching_resolution",
    "tests/test_gradients.py::test_position_gradient_of_the_hole_stress",
]
SETTINGS = {
    "optimised": {"MFPM_JAX_TEST_OPTIMIZE": "1"},
    "fast, fusion emitters": {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"},
    "fast": {},
}


def run_once(extra: dict, tests: list[str]) -> float:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "MFPM_JAX_TEST_OPTIMIZE")}
    env.update(extra)
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *tests]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode:
        raise SystemExit(f"{extra}: pytest exited {proc.returncode}\n{proc.stdout[-2000:]}")
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("tests", nargs="*", default=TESTS)
    args = ap.parse_args()
    rows = []
    for r in range(args.repeats):
        for name, extra in SETTINGS.items():
            wall = run_once(extra, args.tests)
            rows.append({"repeat": r, "setting": name, "wall_s": round(wall, 2)})
            print(f"repeat {r}: {name:22s} {wall:7.1f} s", flush=True)
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    with open(os.path.join(HERE, "results", "suite_compile.csv"), "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    med = {n: statistics.median(x["wall_s"] for x in rows if x["setting"] == n) for n in SETTINGS}
    print(f"\n{len(args.tests)} test ids, {args.repeats} repeats, median wall:\n")
    print("| setting | wall (s) | / optimised |")
    print("|---|---:|---:|")
    for name, m in med.items():
        print(f"| {name} | {m:.1f} | {m / med['optimised']:.2f} |")


if __name__ == "__main__":
    main()
