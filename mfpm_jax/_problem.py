"""Problem definition: material, boundary conditions, and the problem container."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import is_traced
from ._cloud import Cloud

__all__ = ["Material", "Traction", "Displacement", "Symmetry", "Mixed", "Problem"]


def _concrete_float(x):
    if is_traced(x):
        return None
    try:
        return float(np.asarray(x))
    except (TypeError, ValueError):
        return None


@functools.partial(
    jax.tree_util.register_dataclass, data_fields=["E", "nu", "rho"], meta_fields=["plane"]
)
@dataclasses.dataclass(frozen=True)
class Material:
    """Isotropic linear elastic material.

    Args:
        E: Young's modulus, > 0 (float or JAX scalar; traced values are allowed).
        nu: Poisson's ratio in (-1, 0.5); ignored in 1D.
        rho: mass density, > 0.
        plane: ``"strain"`` or ``"stress"`` (2D only; static).

    Concrete values out of range raise ``ValueError`` here. Traced values (under ``jit``,
    ``grad`` or ``vmap``) cannot be checked before the run, and :meth:`lame` evaluates its
    formulas as they stand: ``E <= 0`` or ``nu`` outside (-1, 0.5) is an unphysical but finite
    material (an optimiser's line search that strays there gets a large misfit and backs off),
    while ``nu = 0.5`` exactly (or a non-finite value) makes lambda infinite. A jitted
    ``solve_static`` then stops in its host solve, which refuses a stiffness matrix with NaN or
    inf entries (a ``JaxRuntimeError`` whose message says so), and ``simulate`` records a
    non-finite state (``result = 1``) or stops the same way. Keep traced values in range by
    parametrising them (e.g. ``nu = 0.5 * tanh(theta)``).
    """

    E: float = 1.0
    nu: float = 0.3
    rho: float = 1.0
    plane: str = "strain"

    def __post_init__(self):
        if self.plane not in ("strain", "stress"):
            raise ValueError(f"Material: `plane` = {self.plane!r}; use 'strain' or 'stress'.")
        E, nu, rho = (_concrete_float(v) for v in (self.E, self.nu, self.rho))
        if E is not None and not (np.isfinite(E) and E > 0):
            raise ValueError(f"Material: `E` = {E}; Young's modulus must be finite and > 0.")
        if nu is not None and not (-1.0 < nu < 0.5):
            raise ValueError(f"Material: `nu` = {nu}; Poisson's ratio must lie in (-1, 0.5).")
        if rho is not None and not (np.isfinite(rho) and rho > 0):
            raise ValueError(f"Material: `rho` = {rho}; the density must be finite and > 0.")

    def lame(self, dim: int):
        """Lamé parameters ``(lam, mu)`` for ``dim``; plane stress uses lam* = 2 lam mu/(lam+2mu).

        In 1D, ``lam = 0`` and ``mu = E / 2`` so that ``sigma = 2 mu u' = E u'``.
        """
        E, nu = jnp.asarray(self.E), jnp.asarray(self.nu)
        if dim == 1:
            return jnp.zeros_like(E), E / 2
        mu = E / (2 * (1 + nu))
        lam = E * nu / ((1 + nu) * (1 - 2 * nu))
        if dim == 2 and self.plane == "stress":
            lam = 2 * lam * mu / (lam + 2 * mu)
        return lam, mu

    def wave_speed(self, dim: int):
        """The P-wave speed sqrt((lam + 2 mu) / rho)."""
        lam, mu = self.lame(dim)
        return jnp.sqrt((lam + 2 * mu) / jnp.asarray(self.rho))


# -- boundary conditions -------------------------------------------------------------------------


def _value_leaf(value):
    """Constants become arrays (pytree leaves); callables stay callables."""
    if value is None or callable(value):
        return value
    return jnp.asarray(value)


@functools.partial(jax.tree_util.register_dataclass, data_fields=["value"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class Traction:
    """Prescribed traction ``sigma . n = value``: constant ``[dim]`` or ``f(x, t) -> [n, dim]``."""

    value: object = 0.0

    def __post_init__(self):
        object.__setattr__(self, "value", _value_leaf(self.value))


@functools.partial(jax.tree_util.register_dataclass, data_fields=["value"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class Displacement:
    """Prescribed displacement ``s = value``: a constant ``[dim]`` or ``f(x, t) -> [n, dim]``."""

    value: object = 0.0

    def __post_init__(self):
        object.__setattr__(self, "value", _value_leaf(self.value))


@functools.partial(jax.tree_util.register_dataclass, data_fields=[], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class Symmetry:
    """Roller / symmetry plane: ``s . n = 0`` and zero tangential traction."""


@functools.partial(
    jax.tree_util.register_dataclass, data_fields=["displacement", "traction"], meta_fields=[]
)
@dataclasses.dataclass(frozen=True)
class Mixed:
    """Per-component conditions, e.g. ``Mixed(displacement={0: 0.0}, traction={1: 5.0})``.

    Each value is a scalar or ``f(x, t) -> [n]``. A component named in both is an error.
    """

    displacement: dict = dataclasses.field(default_factory=dict)
    traction: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        both = set(self.displacement) & set(self.traction)
        if both:
            raise ValueError(
                f"Mixed: component(s) {sorted(both)} appear in both `displacement` and "
                f"`traction`; give each component one condition."
            )
        object.__setattr__(
            self, "displacement", {int(c): _value_leaf(v) for c, v in self.displacement.items()}
        )
        object.__setattr__(
            self, "traction", {int(c): _value_leaf(v) for c, v in self.traction.items()}
        )


BC_TYPES = (Traction, Displacement, Symmetry, Mixed)


def evaluate(value, x, t, dim: int):
    """Evaluate a BC value (constant ``[dim]`` or callable) at ``x [n, dim]`` -> ``[n, dim]``."""
    if callable(value):
        out = jnp.asarray(value(x, t))
        if out.shape != (x.shape[0], dim):
            raise ValueError(
                f"a boundary or body-force function returned shape {out.shape}; expected "
                f"[n, dim] = {(x.shape[0], dim)} for x of shape {x.shape}."
            )
        return out
    v = jnp.asarray(value, dtype=x.dtype)
    if v.ndim == 0:
        v = jnp.full((dim,), v)
    if v.shape != (dim,):
        raise ValueError(f"a constant boundary value has shape {v.shape}; expected ({dim},).")
    return jnp.broadcast_to(v, (x.shape[0], dim))


def evaluate_scalar(value, x, t):
    """Evaluate a per-component Mixed value (scalar or ``f(x, t) -> [n]``) -> ``[n]``."""
    if callable(value):
        out = jnp.asarray(value(x, t))
        return out.reshape(x.shape[0])
    return jnp.broadcast_to(jnp.asarray(value, dtype=x.dtype), (x.shape[0],))


def check_bcs(bcs, tags: tuple[int, ...], dim: int, where: str = "Problem") -> dict:
    """Every boundary tag has a condition and every condition names a tag."""
    if not isinstance(bcs, dict):
        raise ValueError(f"{where}: `bcs` must be a dict from boundary tag to condition.")
    bcs = {int(t): bc for t, bc in bcs.items()}
    missing = [t for t in tags if t not in bcs]
    if missing:
        raise ValueError(
            f"{where}: boundary tag(s) {missing} have no entry in `bcs`; add e.g. "
            f"bcs[{missing[0]}] = mf.Traction(0.0)."
        )
    extra = [t for t in bcs if t not in tags]
    if extra:
        raise ValueError(
            f"{where}: `bcs` has tag(s) {extra} that no particle carries; the cloud's boundary "
            f"tags are {list(tags)}."
        )
    for t, bc in bcs.items():
        if not isinstance(bc, BC_TYPES):
            raise ValueError(
                f"{where}: bcs[{t}] is {type(bc).__name__}; use Traction, Displacement, "
                f"Symmetry or Mixed."
            )
        if isinstance(bc, Mixed):
            bad = [c for c in (*bc.displacement, *bc.traction) if not 0 <= c < dim]
            if bad:
                raise ValueError(
                    f"{where}: bcs[{t}] names component(s) {bad} outside 0..{dim - 1}."
                )
            for kind, table in (("displacement", bc.displacement), ("traction", bc.traction)):
                for c, v in table.items():
                    if not callable(v) and jnp.ndim(v) != 0:
                        raise ValueError(
                            f"{where}: bcs[{t}] (Mixed {kind} of component {c}) is a constant "
                            f"of shape {jnp.shape(v)}; use a scalar, or a function f(x, t) -> "
                            f"[n] for values that vary along the boundary."
                        )
    return bcs


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """A linear elasticity problem on a particle cloud.

    Args:
        cloud: the :class:`Cloud`.
        material: the :class:`Material`.
        bcs: dict from every boundary tag in ``cloud.tags`` to a condition.
        body_force: None or ``f(x, t) -> [n, dim]`` (force per volume).
    """

    cloud: Cloud
    material: Material
    bcs: dict
    body_force: object = None

    def __post_init__(self):
        if not isinstance(self.cloud, Cloud):
            raise ValueError("Problem: `cloud` must be an mf.Cloud.")
        if not isinstance(self.material, Material):
            raise ValueError("Problem: `material` must be an mf.Material.")
        object.__setattr__(
            self, "bcs", check_bcs(self.bcs, self.cloud.boundary_tags, self.cloud.dim)
        )
        if self.body_force is not None and not callable(self.body_force):
            raise ValueError("Problem: `body_force` must be None or a function f(x, t).")
