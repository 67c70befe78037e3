import os
import shutil
import tempfile

import jax

jax.config.update("jax_enable_x64", True)
os.environ.setdefault("MFPM_SMALL", "1")
# The CLI and the notebooks turn on JAX's persistent compilation cache in the user's cache
# directory; the tests stay hermetic (tests/test_output.py checks the cache itself).
os.environ.setdefault("MFPM_JAX_NO_CACHE", "1")

# The suite is compile-bound: its problems are small and most of its time is XLA compiling
# programs that then run for milliseconds. Unless MFPM_JAX_TEST_OPTIMIZE=1, XLA skips its
# expensive LLVM passes (the same floating-point semantics, slower code), and the workers of
# one run share a compilation cache of their own, so a program that several tests build is
# compiled once. Neither outlives the run.
_FAST = os.environ.get("MFPM_JAX_TEST_OPTIMIZE", "") in ("", "0")
_WORKER = "PYTEST_XDIST_WORKER" in os.environ
if _FAST:
    os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1"  # the notebooks' kernels read it
    jax.config.update("jax_disable_most_optimizations", True)
    if not _WORKER:  # the controller (or a plain run) makes the cache; workers inherit it
        os.environ["MFPM_JAX_TEST_CACHE"] = tempfile.mkdtemp(prefix="mfpm_jax_tests_")
    jax.config.update("jax_compilation_cache_dir", os.environ["MFPM_JAX_TEST_CACHE"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_sessionfinish(session, exitstatus):
    # the controller finishes after its workers
    if _FAST and not _WORKER:
        shutil.rmtree(os.environ.pop("MFPM_JAX_TEST_CACHE"), ignore_errors=True)
