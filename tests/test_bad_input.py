"""Bad input, table-driven: each case asserts the exception type and a phrase of its message.

The message must name the argument (or tag, or particles) and say what to do; the phrases
below are the part a user needs to find the mistake.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mfpm_jax as mf
from mfpm_jax._checks import check_finite_initial


def _rod():
    return mf.scenes.rod_1d(n=20).problem


def _square(bcs=None, n=6):
    """Unit square grid; tag 1 x = 0 (fixed), tag 2 x = 1 (loaded); nothing else tagged."""
    g = np.linspace(0.0, 1.0, n)
    x = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    tags = np.where(x[:, 0] == 0, 1, np.where(x[:, 0] == 1, 2, 0))
    nrm = np.zeros_like(x)
    nrm[tags == 1] = [-1.0, 0.0]
    nrm[tags == 2] = [1.0, 0.0]
    bcs = bcs or {1: mf.Displacement(0.0), 2: mf.Traction([1.0, 0.0])}
    return mf.Problem(mf.Cloud(x, tags=tags, normals=nrm), mf.Material(E=1.0, nu=0.3), bcs)


def _parallel_symmetry_planes():
    """The square with a second symmetry plane on one particle of x = 0, parallel to the
    first, both tilted: the two planes' value rows at that particle are the same row."""
    g = np.linspace(0.0, 1.0, 6)
    x = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    tags, nrm = np.zeros((len(x), 2), np.int64), np.zeros((len(x), 2, 2))
    left, right = x[:, 0] == 0, x[:, 0] == 1
    tags[left, 0], nrm[left, 0] = 1, [-1.0, 0.0]
    tags[right, 0], nrm[right, 0] = 2, [1.0, 0.0]
    i = int(np.flatnonzero(left)[2])
    tags[i] = [3, 4]
    nrm[i] = [0.6, 0.8]  # both planes
    bcs = {
        1: mf.Displacement(0.0),
        2: mf.Traction([1.0, 0.0]),
        3: mf.Symmetry(),
        4: mf.Symmetry(),
    }
    return mf.Problem(mf.Cloud(x, tags=tags, normals=nrm), mf.Material(E=1.0, nu=0.3), bcs)


def _grid_points():
    g = np.linspace(0.0, 1.0, 5)
    return np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)


CASES = {
    # Material
    "plane": (lambda: mf.Material(plane="plain"), "`plane` = 'plain'; use 'strain' or 'stress'"),
    "E <= 0": (lambda: mf.Material(E=-1.0), "`E` = -1.0; Young's modulus must be finite and > 0"),
    "nu = 0.5": (lambda: mf.Material(nu=0.5), "Poisson's ratio must lie in (-1, 0.5)"),
    "rho = 0": (lambda: mf.Material(rho=0.0), "the density must be finite and > 0"),
    # Cloud and Problem
    "1D points": (lambda: mf.Cloud(np.zeros(5)), "For a 1D cloud pass points[:, None]"),
    "NaN point": (
        lambda: mf.Cloud(np.array([[0.0, 0], [np.nan, 1], [1, 1]])),
        "NaN or inf coordinates at particle(s) 1",
    ),
    "no normals": (
        lambda: mf.Cloud(_grid_points(), tags=(_grid_points()[:, 0] == 0) * 1),
        "`normals` is None but some particles carry boundary tags",
    ),
    "tag without bc": (
        lambda: _square({1: mf.Displacement(0.0)}),
        "boundary tag(s) [2] have no entry in `bcs`",
    ),
    "bc without tag": (
        lambda: _square({1: mf.Displacement(0.0), 2: mf.Traction(0.0), 7: mf.Traction(0.0)}),
        "`bcs` has tag(s) [7] that no particle carries",
    ),
    "dependent value rows": (
        lambda: mf.discretize(_parallel_symmetry_planes()),
        "particle(s) 2 get dependent displacement/symmetry rows",
    ),
    # discretize
    "problem type": (lambda: mf.discretize("x"), "`problem` must be an mf.Problem"),
    "weights": (lambda: mf.discretize(_rod(), weights="vor"), "`weights` = 'vor'; use one of"),
    "variant": (lambda: mf.discretize(_rod(), variant="x"), "`variant` = 'x'; use 'mfpm'"),
    "boundary_stencils": (
        lambda: mf.discretize(_rod(), boundary_stencils="inner"),
        "`boundary_stencils` = 'inner'; use one of",
    ),
    "boundary_stencils, too few interior particles": (
        lambda: mf.discretize(_square(n=3), k=6, boundary_stencils="interior"),
        "use boundary_stencils='all' or a finer cloud",
    ),
    "factor_precision": (
        lambda: mf.discretize(_rod(), factor_precision="half"),
        "`factor_precision` = 'half'; use one of ('auto', 'mixed', 'float64')",
    ),
    "factor_precision mixed without PARDISO": (
        lambda: mf.discretize(_rod(), solver="superlu", factor_precision="mixed"),
        "factor_precision='mixed' needs PARDISO's factors (the direct solver, or block "
        "Jacobi's blocks), and the solver resolves to 'superlu' here",
    ),
    "knn k": (lambda: mf.knn(_grid_points(), 0), "`k` = 0; it counts the particle itself"),
    # solve_static overrides and values
    "material type": (
        lambda: mf.solve_static(_rod(), material="steel"),
        "`material` must be an mf.Material",
    ),
    "bc kind changed": (
        lambda: mf.solve_static(_rod(), bcs={1: mf.Traction(0.0), 2: mf.Traction(0.0)}),
        "tag 1 is Traction but the discretisation was built for Displacement",
    ),
    "NaN traction": (
        lambda: mf.solve_static(_rod(), bcs={1: mf.Displacement(0.0), 2: mf.Traction(np.nan)}),
        "boundary tag 2 (Traction value) is NaN or inf at particle(s) 19",
    ),
    "inf displacement fn": (
        lambda: mf.solve_static(
            _square(
                {
                    1: mf.Displacement(
                        lambda x, t: jnp.where(x[:, 1:] > 0.5, jnp.inf, 0.0) * jnp.ones(2)
                    ),
                    2: mf.Traction(0.0),
                }
            )
        ),
        "boundary tag 1 (Displacement value) is NaN or inf at particle(s) 3, 4, 5",
    ),
    "NaN mixed component": (
        lambda: mf.solve_static(
            _square(
                {1: mf.Displacement(0.0), 2: mf.Mixed(displacement={0: np.nan}, traction={1: 0.0})}
            )
        ),
        "boundary tag 2 (Mixed displacement component 0) is NaN or inf",
    ),
    "inf body force": (
        lambda: mf.solve_static(_rod(), body_force=lambda x, t: 1 / (x - x)),
        "`body_force` is NaN or inf at particle(s) 1, 2, 3",
    ),
    "stress shape": (
        lambda: mf.stress(mf.discretize(_rod()), np.zeros((3, 1))),
        "`u` has shape (3, 1); expected (20, 1)",
    ),
    "Mixed array value": (
        lambda: _square(
            {1: mf.Displacement(0.0), 2: mf.Mixed(displacement={0: np.ones(6)}, traction={1: 0.0})}
        ),
        "bcs[2] (Mixed displacement of component 0) is a constant of shape (6,)",
    ),
    "lame layout": (
        lambda: mf.scenes.lame_sphere(n=1000, layout="x"),
        "or None for the default 'cubesphere'",
    ),
    "stress frame": (
        lambda: mf.simulate(_rod(), 0.1, save_every=1000).stress(5),
        "frame `i` = 5 is out of range; the trajectory has 2 saved frames",
    ),
    # simulate
    "t_end": (lambda: mf.simulate(_rod(), -1.0), "`t_end` = -1.0; use a finite time > 0"),
    "save_every": (lambda: mf.simulate(_rod(), 1.0, save_every=0), "`save_every` = 0"),
    "dt too large": (lambda: mf.simulate(_rod(), 1.0, dt=10.0), "exceeds the critical step"),
    "boundary_solver": (
        lambda: mf.simulate(_rod(), 1.0, boundary_solver="lu"),
        "`boundary_solver` = 'lu'; use one of ('auto', 'dense', 'host', 'gmres')",
    ),
    "NaN traction, simulate": (
        lambda: mf.simulate(_rod(), 0.1, bcs={1: mf.Displacement(0.0), 2: mf.Traction(np.inf)}),
        "boundary tag 2 (Traction value) is NaN or inf",
    ),
    # initial values (the check simulate's u0 / v0 go through)
    "NaN u0": (
        lambda: check_finite_initial(np.full((4, 2), np.nan), np.zeros((4, 2)), "u0"),
        "`u0` is NaN or inf at particle(s) 0, 1, 2, 3",
    ),
    "inf v0 fn": (
        lambda: check_finite_initial(lambda x: x + jnp.inf, np.eye(2), "v0"),
        "`v0` is NaN or inf at particle(s) 0, 1",
    ),
    # output
    "vtu field rows": (
        lambda: mf.io.write_vtu("never.vtu", _grid_points(), {"u": np.zeros(3)}),
        "field 'u' has 3 rows; expected 25",
    ),
}


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_raises_value_error_naming_the_problem(name):
    make, phrase = CASES[name]
    with pytest.raises(ValueError) as info:
        make()
    assert phrase in str(info.value), str(info.value)


def test_finite_values_pass_the_checks():
    sol = mf.solve_static(_square())
    assert np.isfinite(np.asarray(sol.displacement)).all()
    check_finite_initial(lambda x: x, np.eye(2), "u0")


def test_traced_material_values_have_the_documented_outcome():
    # Under jit the values cannot be checked before the run (documented on mf.Material):
    # out-of-range values pass through the formulas (line searches rely on a finite misfit
    # there), nu = 0.5 makes lambda infinite, and simulate records a non-finite state.
    lame = jax.jit(lambda E, nu: mf.Material(E=E, nu=nu).lame(2))
    lam, mu = lame(1.0, 0.6)
    assert float(lam) == pytest.approx(0.6 / (1.6 * -0.2)) and float(mu) == pytest.approx(1 / 3.2)
    assert np.isinf(float(lame(1.0, 0.5)[0]))
    disc = mf.discretize(mf.scenes.impulse_bar(n=60).problem, k=9)
    run = jax.jit(
        lambda nu: (
            mf.simulate(
                disc, 0.2, material=mf.Material(E=100.0, nu=nu, rho=100.0), save_every=1000
            ).result
        )
    )
    assert int(run(0.0)) == 0
    assert int(run(0.5)) == 1  # non-finite state, recorded instead of a traceback
    # a static solve has no result code: its host solve stops, and the message names the cause
    square = mf.discretize(_square())
    solve = jax.jit(
        lambda nu: mf.solve_static(square, material=mf.Material(E=1.0, nu=nu)).displacement
    )
    assert np.isfinite(np.asarray(solve(0.3))).all()
    with pytest.raises(Exception, match=r"nu must lie in \(-1, 0.5\)"):
        solve(0.5)
