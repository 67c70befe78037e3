"""Shared test helpers (plain functions; pytest puts tests/ on sys.path)."""

import itertools
import math

import numpy as np
import scipy.sparse as sp

from mfpm_jax._assembly import matrix_values
from mfpm_jax._condense import blocks

AX = "xyz"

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


def polynomial(dim, degree, seed=3):
    """A random polynomial with every monomial of degree <= ``degree``, differentiated by
    hand: ``f(x, alpha)`` is its ``alpha``-th partial derivative at ``[n, dim]`` points."""
    exps = [e for e in itertools.product(range(degree + 1), repeat=dim) if sum(e) <= degree]
    c = np.random.default_rng(seed).normal(size=len(exps))

    def f(x, alpha=(0,) * dim):
        out = np.zeros(len(x))
        for ci, e in zip(c, exps):
            if all(ea >= aa for ea, aa in zip(e, alpha)):
                factor = np.prod([math.perm(ea, aa) for ea, aa in zip(e, alpha)])
                out += ci * factor * np.prod([x[:, a] ** (e[a] - alpha[a]) for a in range(dim)], 0)
        return out

    return f


def polynomial_derivatives(f, x, dim):
    """Values (``"value"``) and first and second derivatives of :func:`polynomial`'s ``f``."""
    unit = lambda *axes: tuple(sum(1 for b in axes if b == a) for a in range(dim))
    out = {"value": f(x)} | {AX[a]: f(x, unit(a)) for a in range(dim)}
    for a, b in itertools.combinations_with_replacement(range(dim), 2):
        out["".join(sorted(AX[a] + AX[b]))] = f(x, unit(a, b))
    return out
