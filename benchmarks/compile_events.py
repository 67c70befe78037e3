"""A pytest plugin that sums JAX's compile events per test (where the suite's time goes).

It listens to ``jax.monitoring``'s duration events (tracing, lowering, backend compile, cache
retrieval) and, per test, writes their sums and counts and the backend compile time of each
jitted function to ``benchmarks/results/compile_events_<worker>.json``; a summary by test file
is printed by ``python benchmarks/compile_events.py``.

    PYTHONPATH=benchmarks python -m pytest -n 2 -q -p compile_events   # the whole suite
    python benchmarks/compile_events.py                                # the summary

Tests that run JAX in a child process (the notebooks, the sharding and example tests) show
no events.
"""

from __future__ import annotations

import collections
import glob
import json
import os
import time

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "results")
BACKEND = "/jax/core/compile/backend_compile_duration"

_sums: dict = collections.defaultdict(float)
_counts: dict = collections.defaultdict(int)
_funs: dict = collections.defaultdict(lambda: [0.0, 0])
_rows: list = []


def _listen(event, duration, **kw):
    _sums[event] += duration
    _counts[event] += 1
    if event == BACKEND:
        f = _funs[kw.get("fun_name", "?")]
        f[0] += duration
        f[1] += 1


def pytest_configure(config):
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_listen)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    # runs where the test runs (an xdist worker), never in the controller
    _sums.clear(), _counts.clear(), _funs.clear()
    t0 = time.perf_counter()
    yield
    _rows.append(
        {
            "test": item.nodeid,
            "wall": time.perf_counter() - t0,
            "sums": {k: round(v, 3) for k, v in _sums.items()},
            "counts": dict(_counts),
            "functions": {k: [round(v[0], 3), v[1]] for k, v in _funs.items()},
        }
    )


def pytest_sessionfinish(session):
    if not _rows:
        return  # the xdist controller
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    os.makedirs(OUT, exist_ok=True)
    with open(os.path.join(OUT, f"compile_events_{worker}.json"), "w") as fh:
        json.dump(_rows, fh)


def main() -> None:
    rows = []
    for path in glob.glob(os.path.join(OUT, "compile_events_*.json")):
        with open(path) as fh:
            rows += json.load(fh)
    by_file = collections.defaultdict(lambda: [0.0, 0.0, 0])
    for r in rows:
        f = by_file[r["test"].split("::")[0]]
        f[0] += r["wall"]
        f[1] += r["sums"].get(BACKEND, 0.0)
        f[2] += r["counts"].get(BACKEND, 0)
    print("| test file | wall (s) | backend compile (s) | programs |")
    print("|---|---:|---:|---:|")
    for name, (w, c, n) in sorted(by_file.items(), key=lambda kv: -kv[1][0]):
        print(f"| {name} | {w:.1f} | {c:.1f} | {n} |")
    totals = collections.defaultdict(float)
    for r in rows:
        for k, v in r["sums"].items():
            totals[k] += v
    print()
    for k, v in sorted(totals.items(), key=lambda kv: -kv[1]):
        print(f"{v:8.1f} s  {k}")


if __name__ == "__main__":
    main()
