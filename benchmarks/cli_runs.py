"""First and second ``mfpm-jax SCENE`` runs: wall and process CPU seconds, one process per run.

Each repeat starts from an empty persistent-cache directory (``MFPM_JAX_CACHE_DIR``), runs the
command once to fill it (``first``) and again to read it (``second``). ``--baseline DIR`` runs
the same sequence from another checkout (its ``mfpm_jax`` on ``PYTHONPATH``), alternating with
this one within every repeat so that both see the same machine load; ``--baseline-python``
runs the baseline with another interpreter (another virtualenv's packages, say). CPU is
user + sys of the child process (``os.wait4``); medians over the repeats are printed as a
Markdown table.

    python benchmarks/cli_runs.py                                   # this checkout, kirsch
    python benchmarks/cli_runs.py --baseline /tmp/base --repeats 3  # against another checkout
    python benchmarks/cli_runs.py --baseline . --baseline-python /tmp/venv/bin/python
    python benchmarks/cli_runs.py --scene lame_sphere --args --n 2000

Writes ``benchmarks/results/cli_runs.csv`` (every run).
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
CMD = "import sys; from mfpm_jax._cli import main; sys.exit(main(sys.argv[1:]))"


def run_once(root: str, cache: str, argv: list[str], python: str = sys.executable) -> dict:
    """One CLI process: wall and CPU seconds, peak resident MB, exit code."""
    env = dict(os.environ, PYTHONPATH=root, MFPM_JAX_CACHE_DIR=cache)
    env.pop("MFPM_JAX_NO_CACHE", None)
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [python, "-c", CMD, *argv], env=env, stdout=subprocess.DEVNULL, cwd=root
    )
    _, status, ru = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise SystemExit(f"{root}: mfpm-jax {' '.join(argv)} exited {proc.returncode}")
    return {
        "wall": wall,
        "cpu": ru.ru_utime + ru.ru_stime,
        "rss_mb": ru.ru_maxrss / 1024.0,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="kirsch")
    ap.add_argument("--args", nargs=argparse.REMAINDER, default=[], help="further CLI options")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline", default=None, help="another checkout to time alongside")
    ap.add_argument("--baseline-python", default=sys.executable, help="the baseline's interpreter")
    ap.add_argument("--csv", default=os.path.join(HERE, "results", "cli_runs.csv"))
    opts = ap.parse_args()
    argv = [opts.scene, *opts.args]
    variants = [("this", ROOT, sys.executable)]
    if opts.baseline:
        variants.insert(0, ("baseline", os.path.abspath(opts.baseline), opts.baseline_python))
    rows = []
    for rep in range(opts.repeats):
        for name, root, python in variants:
            cache = tempfile.mkdtemp(prefix="mfpm-cli-cache-")
            try:
                for which in ("first", "second"):
                    r = run_once(root, cache, argv, python)
                    rows.append({"variant": name, "run": which, "repeat": rep, **r})
                    print(
                        f"{name:8s} {which:6s} repeat {rep}: wall {r['wall']:.2f} s, "
                        f"cpu {r['cpu']:.2f} s, rss {r['rss_mb']:.0f} MB",
                        flush=True,
                    )
            finally:
                shutil.rmtree(cache, ignore_errors=True)
    os.makedirs(os.path.dirname(opts.csv), exist_ok=True)
    with open(opts.csv, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"\n`mfpm-jax {' '.join(argv)}`, medians of {opts.repeats}:\n")
    print("| checkout | run | wall [s] | CPU [s] | peak RSS [MB] |")
    print("|---|---|---|---|---|")
    for name, *_ in variants:
        for which in ("first", "second"):
            sel = [r for r in rows if r["variant"] == name and r["run"] == which]
            med = {k: statistics.median(r[k] for r in sel) for k in ("wall", "cpu", "rss_mb")}
            print(
                f"| {name} | {which} | {med['wall']:.1f} | {med['cpu']:.1f} | {med['rss_mb']:.0f} |"
            )


if __name__ == "__main__":
    main()
