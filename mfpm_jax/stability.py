"""Spectrum of the condensed operator K~/rho: explicit-step limit and growing modes.

``mf.stability.spectrum(problem_or_disc)`` analyses the scheme :func:`mfpm_jax.simulate` runs
by default (Caughey damping), so ``spectrum(p).critical_dt == mf.critical_dt(p)``; pass
``stabilization=None`` for the plain operator. The method is documented in
``mfpm_jax/_spectral.py``, where every spectral computation of the package lives.
"""

from ._spectral import Spectrum as Spectrum
from ._spectral import omega_max as omega_max
from ._spectral import spectrum as spectrum

__all__ = ["Spectrum", "spectrum", "omega_max"]
