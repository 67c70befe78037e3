"""Shared test helpers (plain functions; pytest puts tests/ on sys.path)."""

import numpy as np
import scipy.sparse as sp

from mfpm_jax._assembly import matrix_values
from mfpm_jax._condense import blocks

# The report keys API.md promises, in its order (the JSON of every scene and of the CLI).
API_KEYS = [
    "scene",
    "dim",
    "n_particles",
    "k",
    "weights",
    "errors",
    "quantities",
    "timings",
    "dt",
    "n_steps",
    "stable",
    "growth_rate",
]


def dense_blocks(disc):
    """``(K_II, K_IB, K_BI, K_BB)`` of the assembled collocation matrix, dense numpy."""
    mat, dim = disc.problem.material, disc.dim
    lam, mu = mat.lame(dim)
    data = np.asarray(
        matrix_values(disc.structure.pattern, disc.plan, disc.d2, disc.d1, lam, mu, dim)
    )
    p = disc.structure.pattern
    K = sp.csr_matrix((data, p.indices, p.indptr), shape=p.shape).toarray()
    bl = blocks(disc.structure)
    I, B = bl.I, bl.B
    return K[np.ix_(I, I)], K[np.ix_(I, B)], K[np.ix_(B, I)], K[np.ix_(B, B)]
