"""The typed report a scene's ``run()`` returns, and the relative error it uses."""

from __future__ import annotations

import dataclasses
import functools
import json
from typing import NamedTuple

import jax
import numpy as np

__all__ = ["Report", "Scores", "rel_l2", "exact_fields"]


class Scores(NamedTuple):
    """What a scene's ``errors(disc, result)`` returns (``result``: the solution or trajectory)."""

    errors: dict  # relative errors by name (API.md's table)
    quantities: dict  # computed values (the SIF, frequencies, ...)
    series: dict | None = None  # the dynamic scenes' plotted series


def exact_fields(exact_u, exact_s, x) -> tuple[np.ndarray, np.ndarray]:
    """The exact displacement ``[n, dim]`` and stress ``[n, dim, dim]`` at ``x`` (t = 0).

    One jitted program for both (evaluated op by op, each operation compiles by itself),
    kept per pair of functions so that a scene's repeated runs do not compile it again.
    """
    u, sigma = _fields_program(exact_u, exact_s)(np.asarray(x))
    return np.asarray(u), np.asarray(sigma)


@functools.lru_cache(maxsize=32)
def _fields_program(exact_u, exact_s):
    return jax.jit(lambda y: (exact_u(y), exact_s(y)))


def rel_l2(num, exact) -> float:
    """``||num - exact||_2 / ||exact||_2`` over all particles and components."""
    num, exact = np.asarray(num), np.asarray(exact)
    return float(np.linalg.norm(num - exact) / np.linalg.norm(exact))


# Read-only aliases for code written against the report dict, which carried these objects
# under private keys; they are not part of to_dict() / to_json().
_ALIASES = {"_disc": "disc", "_solution": "solution", "_series": "series"}


@dataclasses.dataclass(frozen=True, eq=False)
class Report:
    """What a scene's run measured (API.md, "Command line" lists the JSON keys).

    Attributes:
        scene, dim, n_particles, k, weights: what was run.
        errors: relative errors by name (per scene, API.md table); quantities: computed values.
        timings: seconds per stage (``compile`` is None with ``run(timing=False)``).
        dt, n_steps: the time step and step count (None and 0 for static scenes).
        stable: the run finished (``result == 0``) with dt at or below the critical step.
        growth_rate: the spectrum's growth rate when it was computed, else None.
        stencils: ``disc.stencil_quality()``.
        disc: the Discretization; solution: the StaticSolution or Trajectory.
        series: the dynamic scenes' plotted series (dict of arrays), else None.

    ``report["errors"]`` and the other JSON keys also work, so code written for the report
    dict keeps working.
    """

    scene: str
    dim: int
    n_particles: int
    k: int
    weights: str
    errors: dict
    quantities: dict
    timings: dict
    dt: float | None
    n_steps: int
    stable: bool
    growth_rate: float | None
    stencils: dict
    disc: object = dataclasses.field(default=None, repr=False)
    solution: object = dataclasses.field(default=None, repr=False)
    series: dict | None = dataclasses.field(default=None, repr=False)

    _KEYS = (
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
        "stencils",
    )

    def to_dict(self) -> dict:
        """The JSON-able report (plain Python numbers)."""
        return {key: _plain(getattr(self, key)) for key in self._KEYS}

    def to_json(self, **kw) -> str:
        """``json.dumps(self.to_dict())``."""
        return json.dumps(self.to_dict(), **kw)

    def __getitem__(self, key):
        if key in self._KEYS:
            return getattr(self, key)
        if key in _ALIASES:
            return getattr(self, _ALIASES[key])
        raise KeyError(key)

    def __contains__(self, key) -> bool:
        return key in self._KEYS

    def keys(self):
        return self.to_dict().keys()

    def get(self, key, default=None):
        return self[key] if key in self._KEYS or key in _ALIASES else default


def _plain(v):
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, (np.generic, np.ndarray)) or hasattr(v, "__array__"):
        a = np.asarray(v)
        return a.item() if a.ndim == 0 else a.tolist()
    return v
