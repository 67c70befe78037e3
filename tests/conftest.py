import os
import shutil
import subprocess
import sys
import tempfile

import jax

jax.config.update("jax_enable_x64", True)
os.environ.setdefault("MFPM_SMALL", "1")
# The CLI and the notebooks turn on JAX's persistent compilation cache in the user's cache
# directory; the tests stay hermetic (tests/test_output.py checks the cache itself).
os.environ.setdefault("MFPM_JAX_NO_CACHE", "1")

# The suite is compile-bound: its problems are small and most of its time is XLA compiling
# programs that then run for milliseconds. Unless MFPM_JAX_TEST_OPTIMIZE=1, XLA skips its
# expensive LLVM passes (the same floating-point semantics, slower code) and emits fusions
# with its older elemental emitters, which compile faster and run slower (the tests' programs
# run for milliseconds, so compile time is what counts); the workers of one run share a compilation
# cache of their own, so a program that several tests build is compiled once. None of it
# outlives the run.
_FAST = os.environ.get("MFPM_JAX_TEST_OPTIMIZE", "") in ("", "0")
_WORKER = "PYTEST_XDIST_WORKER" in os.environ
_EMITTERS = "--xla_cpu_use_fusion_emitters=false"


def _with_xla_flag(flag):
    """XLA_FLAGS plus ``flag`` if this jaxlib knows it (XLA aborts on an unknown flag, so a
    child process tries it first), else XLA_FLAGS unchanged."""
    flags = f"{os.environ.get('XLA_FLAGS', '')} {flag}".strip()
    probe = [sys.executable, "-c", "import jax; jax.devices()"]
    ok = subprocess.run(probe, env=dict(os.environ, XLA_FLAGS=flags), capture_output=True)
    return flags if ok.returncode == 0 else os.environ.get("XLA_FLAGS", "")


if _FAST:
    # a user's own choice of emitters (in XLA_FLAGS) wins
    if not _WORKER and _EMITTERS.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = _with_xla_flag(_EMITTERS)  # workers and kernels inherit it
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
