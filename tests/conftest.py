import os

import jax

jax.config.update("jax_enable_x64", True)
os.environ.setdefault("MFPM_SMALL", "1")
# The CLI and the notebooks turn on JAX's persistent compilation cache in the user's cache
# directory; the tests stay hermetic (tests/test_output.py checks the cache itself).
os.environ.setdefault("MFPM_JAX_NO_CACHE", "1")
