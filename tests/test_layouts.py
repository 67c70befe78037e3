"""Tests of the scene layouts (mfpm_jax.scenes._layouts) and exact solutions (_exact)."""

import os
import sys

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from mfpm_jax.scenes import _exact, _layouts  # noqa: E402

# --------------------------------------------------------------------------------------------
# Independent geometry: faces as (tag, signed distance (> 0 inside), outward normal)
# --------------------------------------------------------------------------------------------


def _plane(tag, axis, value, side):
    def dist(p):
        return side * (value - p[:, axis])

    def normal(p):
        n = np.zeros_like(p)
        n[:, axis] = side
        return n

    return tag, dist, normal


def _sphere(tag, radius, side):
    def dist(p):
        return side * (radius - np.linalg.norm(p, axis=1))

    def normal(p):
        return side * p / np.linalg.norm(p, axis=1, keepdims=True)

    return tag, dist, normal


def _kirsch_faces(a=0.2):
    return [
        _sphere(1, a, -1),
        _plane(2, 0, 0.0, -1),
        _plane(3, 1, 0.0, -1),
        _plane(4, 0, 1.0, +1),
        _plane(5, 1, 1.0, +1),
    ]


SPHERE_FACES = [
    _sphere(1, 1.0, -1),
    _sphere(2, 2.0, +1),
    _plane(3, 0, 0.0, -1),
    _plane(4, 1, 0.0, -1),
    _plane(5, 2, 0.0, -1),
]
ANNULUS_FACES = [
    _sphere(1, 1.0, -1),
    _sphere(2, 2.0, +1),
    _plane(3, 0, 0.0, -1),
    _plane(4, 1, 0.0, -1),
]
BAR2_FACES = [
    _plane(1, 0, 0.0, -1),
    _plane(3, 0, 1.0, +1),
    _plane(2, 1, 0.0, -1),
    _plane(2, 1, 0.2, +1),
]
BAR3_FACES = BAR2_FACES + [_plane(2, 2, 0.0, -1), _plane(2, 2, 0.2, +1)]
ROD_FACES = [_plane(1, 0, 0.0, -1), _plane(2, 0, 1.0, +1)]

# (id, function, fixed kwargs, default n, faces, m, dim)
CASES = [
    ("kirsch-ogrid", _layouts.kirsch_layout, {"layout": "ogrid"}, 4000, _kirsch_faces(), 2, 2),
    ("kirsch-default", _layouts.kirsch_layout, {}, 4000, _kirsch_faces(), 2, 2),
    (
        "kirsch-ogrid-exp1.25",
        _layouts.kirsch_layout,
        {"layout": "ogrid", "radial_exponent": 1.25},
        4000,
        _kirsch_faces(),
        2,
        2,
    ),
    (
        "kirsch-ogrid-a0.35-g0.5",
        _layouts.kirsch_layout,
        {"layout": "ogrid", "a": 0.35, "grading": 0.5},
        4000,
        _kirsch_faces(0.35),
        2,
        2,
    ),
    ("kirsch-polar", _layouts.kirsch_layout, {"layout": "polar"}, 4000, _kirsch_faces(), 2, 2),
    (
        "kirsch-cartesian",
        _layouts.kirsch_layout,
        {"layout": "cartesian"},
        4000,
        _kirsch_faces(),
        2,
        2,
    ),
    ("sphere-shells", _layouts.lame_sphere_layout, {}, 20000, SPHERE_FACES, 3, 3),
    ("sphere-graded", _layouts.lame_sphere_layout, {"layout": "graded"}, 20000, SPHERE_FACES, 3, 3),
    (
        "sphere-cubesphere",
        _layouts.lame_sphere_layout,
        {"layout": "cubesphere"},
        20000,
        SPHERE_FACES,
        3,
        3,
    ),
    ("bar-2d", _layouts.bar_layout, {"dim": 2}, 2000, BAR2_FACES, 2, 2),
    ("bar-3d", _layouts.bar_layout, {"dim": 3}, 20000, BAR3_FACES, 3, 3),
    ("annulus-polar", _layouts.annulus_layout, {}, 4000, ANNULUS_FACES, 2, 2),
    (
        "annulus-structured",
        _layouts.annulus_layout,
        {"layout": "structured"},
        4000,
        ANNULUS_FACES,
        2,
        2,
    ),
    ("rod-uniform", _layouts.rod_layout, {}, 200, ROD_FACES, 1, 1),
    ("rod-chebyshev", _layouts.rod_layout, {"layout": "chebyshev"}, 200, ROD_FACES, 1, 1),
]
IDS = [c[0] for c in CASES]

_CACHE = {}


def _build(case, **extra):
    key = (case[0], tuple(sorted(extra.items())))
    if key not in _CACHE:
        _, fn, kw, n, *_ = case
        _CACHE[key] = fn(n=extra.pop("n", n), **kw, **extra)
    return _CACHE[key]


def _nn(points):
    """Nearest-neighbour distance and the mean distance to the 2*dim nearest neighbours."""
    dim = points.shape[1]
    d, _ = cKDTree(points).query(points, k=2 * dim + 1)
    return d[:, 1], d[:, 1:].mean(axis=1)


def _face_distances(faces, p):
    return np.stack([f[1](p) for f in faces], axis=1)  # [N, F]


# --------------------------------------------------------------------------------------------
# Layouts
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_shapes_dtypes_and_count(case):
    _, fn, kw, n, faces, m, dim = case
    p, tags, normals = _build(case)
    N = p.shape[0]
    assert p.shape == (N, dim) and p.dtype == np.float64
    assert tags.shape == (N, m) and np.issubdtype(tags.dtype, np.integer)
    assert normals.shape == (N, m, dim) and normals.dtype == np.float64
    assert abs(N / n - 1.0) <= 0.15, (N, n)
    # also at a quarter of the default count
    p2, _, _ = _build(case, n=n // 4)
    assert abs(p2.shape[0] / (n // 4) - 1.0) <= 0.15, (p2.shape[0], n // 4)
    # padding: non-zero tags first, then zeros
    nz = tags > 0
    assert np.all(nz[:, :-1] | ~nz[:, 1:])
    # every boundary set appears; there are interior particles
    assert set(np.unique(tags[tags > 0])) == {f[0] for f in faces}
    assert (tags[:, 0] == 0).sum() > 0.5 * N


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_boundary_particles_exact(case):
    _, fn, kw, n, faces, m, dim = case
    p, tags, normals = _build(case)
    D = _face_distances(faces, p)
    on = np.abs(D) <= 1e-9  # faces each particle lies on (geometrically)
    # tag 0 slots have zero normals
    assert np.all(normals[tags == 0] == 0.0)
    # every tagged slot: on a face of that tag, to 1e-12, with that face's exact normal
    matched = np.zeros_like(on)
    for slot in range(m):
        rows = np.flatnonzero(tags[:, slot] > 0)
        nrm = normals[rows, slot]
        np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-13)
        ok = np.zeros(rows.size, dtype=bool)
        for f, (tag, dist, normal) in enumerate(faces):
            sel = tags[rows, slot] == tag
            if not sel.any():
                continue
            r = rows[sel]
            hit = (np.abs(dist(p[r])) <= 1e-12) & (
                np.abs(normal(p[r]) - nrm[sel]).max(axis=1) <= 1e-12
            )
            ok[np.flatnonzero(sel)[hit]] = True
            matched[r[hit], f] = True
        assert ok.all(), p[rows[~ok]][:5]
    # and no face a particle lies on is missing from its tags
    assert np.array_equal(matched, on), p[np.any(matched != on, axis=1)][:5]
    # outward: a small step along the normal leaves the domain
    rows, slots = np.nonzero(tags > 0)
    step = p[rows] + 1e-6 * normals[rows, slots]
    assert np.all(_face_distances(faces, step).min(axis=1) < 0)


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_interior_inside_and_spacing(case):
    _, fn, kw, n, faces, m, dim = case
    p, tags, _ = _build(case)
    h, h_mean = _nn(p)
    interior = tags[:, 0] == 0
    wall = _face_distances(faces, p).min(axis=1)
    assert np.all(wall[interior] >= 0.25 * h[interior])
    # no near-duplicates
    assert np.all(h > 0.3 * h_mean), np.min(h / h_mean)


def test_kirsch_corner_tags():
    a = 0.2
    corners = {
        (0.0, a): (1, 2),
        (a, 0.0): (1, 3),
        (1.0, 0.0): (3, 4),
        (1.0, 1.0): (4, 5),
        (0.0, 1.0): (2, 5),
    }
    for layout in ("ogrid", "polar", "cartesian"):
        p, tags, normals = _layouts.kirsch_layout(n=1000, layout=layout)
        for c, want in corners.items():
            i = np.flatnonzero(np.all(p == np.array(c), axis=1))
            assert i.size == 1, (layout, c)
            assert tuple(tags[i[0]]) == want, (layout, c, tags[i[0]])
        assert (np.count_nonzero(tags, axis=1) == 2).sum() == 5, layout


def test_ogrid_structure():
    p, tags, _ = _layouts.kirsch_layout(n=4000)
    # the structured grid: rays of equal length in index space; near-square cells at the hole
    h, _ = _nn(p)
    r = np.hypot(p[:, 0], p[:, 1])
    near = r < 0.2 + 1e-9
    # spacing grows outward: spacing at the hole << spacing far away
    assert h[near].max() < 0.5 * h[r > 1.0].min()
    # polar: spacing uniform within 40%
    pp, _, _ = _layouts.kirsch_layout(n=4000, layout="polar")
    hp, _ = _nn(pp)
    assert hp.max() / hp.min() < 1.4


def test_other_corner_tags():
    p, tags, normals = _layouts.bar_layout(n=2000)
    i = np.flatnonzero(np.all(p == 0.0, axis=1))[0]
    assert tuple(tags[i]) == (1, 2)
    np.testing.assert_array_equal(normals[i], [[-1.0, 0.0], [0.0, -1.0]])
    # equal spacing in x and y
    xs, ys = np.unique(p[:, 0]), np.unique(p[:, 1])
    np.testing.assert_allclose(np.diff(xs), np.diff(ys)[0], rtol=1e-9)
    p, tags, normals = _layouts.bar_layout(n=20000, dim=3)
    i = np.flatnonzero(np.all(p == [1.0, 0.2, 0.0], axis=1))[0]
    assert tuple(tags[i]) == (2, 2, 3)
    assert {tuple(v) for v in normals[i, :2]} == {(0.0, 1.0, 0.0), (0.0, 0.0, -1.0)}
    p, tags, _ = _layouts.lame_sphere_layout(n=5000)
    for c, want in {
        (0.0, 0.0, 1.0): (1, 3, 4),
        (2.0, 0.0, 0.0): (2, 4, 5),
        (0.0, 2.0, 0.0): (2, 3, 5),
    }.items():
        i = np.flatnonzero(np.all(p == np.array(c), axis=1))
        assert i.size == 1 and tuple(tags[i[0]]) == want, (c, tags[i])
    p, tags, _ = _layouts.annulus_layout(n=1000)
    for c, want in {
        (0.0, 1.0): (1, 3),
        (1.0, 0.0): (1, 4),
        (0.0, 2.0): (2, 3),
        (2.0, 0.0): (2, 4),
    }.items():
        i = np.flatnonzero(np.all(p == np.array(c), axis=1))
        assert i.size == 1 and tuple(tags[i[0]]) == want, (c, tags[i])
    p, tags, normals = _layouts.rod_layout(n=50)
    assert p[0, 0] == 0.0 and p[-1, 0] == 1.0 and tags[0, 0] == 1 and tags[-1, 0] == 2
    assert normals[0, 0, 0] == -1.0 and normals[-1, 0, 0] == 1.0
    assert p.shape[0] == 50 and np.all(np.diff(p[:, 0]) > 0)


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_jitter(case):
    _, fn, kw, n, faces, m, dim = case
    jit = 0.4
    p0, t0, n0 = _build(case)
    p1, t1, n1 = _build(case, jitter=jit, seed=3)
    p2, _, _ = _build(case, jitter=jit, seed=3)
    p3, _, _ = _build(case, jitter=jit, seed=4)
    np.testing.assert_array_equal(t0, t1)
    np.testing.assert_array_equal(n0, n1)
    np.testing.assert_array_equal(p1, p2)  # reproducible
    assert not np.array_equal(p1, p3)  # seed matters
    b = t0[:, 0] > 0
    np.testing.assert_array_equal(p1[b], p0[b])  # boundary particles stay put
    h, _ = _nn(p0)
    off = np.abs(p1 - p0)
    assert np.mean(off[~b].max(axis=1) > 0) > 0.9  # interior particles do move
    assert np.all(off <= jit * h[:, None] * (1 + 1e-12))
    assert off[~b].max() > 0.5 * jit * np.median(h)  # and by about the requested amount
    wall = _face_distances(faces, p1).min(axis=1)
    assert np.all(wall[~b] >= 0.25 * h[~b])
    h1, _ = _nn(p1)
    assert np.all(h1 > 0.3 * h)


@pytest.mark.parametrize(
    "fn",
    [
        _layouts.kirsch_layout,
        _layouts.lame_sphere_layout,
        _layouts.bar_layout,
        _layouts.annulus_layout,
        _layouts.rod_layout,
    ],
)
def test_bad_arguments(fn):
    with pytest.raises(ValueError, match="layout"):
        fn(layout="hexagonal")
    with pytest.raises(ValueError, match="n=3"):
        fn(n=3)
    with pytest.raises(ValueError, match="n="):
        fn(n=100.5)
    for bad in (-0.1, 0.45, 0.7, float("nan")):
        with pytest.raises(ValueError, match="jitter"):
            fn(jitter=bad)
    fn(n=fn.__defaults__[0] // 4, jitter=0.44)  # the edge of the range is accepted


def test_bad_geometry_arguments():
    with pytest.raises(ValueError, match="a="):
        _layouts.kirsch_layout(a=1.5)
    with pytest.raises(ValueError, match="grading"):
        _layouts.kirsch_layout(grading=2.0)
    for bad in (-0.5, 2.5, float("nan")):
        with pytest.raises(ValueError, match="radial_exponent"):
            _layouts.kirsch_layout(radial_exponent=bad)
    with pytest.raises(ValueError, match="ro="):
        _layouts.lame_sphere_layout(ri=2.0, ro=1.0)
    with pytest.raises(ValueError, match="dim"):
        _layouts.bar_layout(dim=1)


def test_boundary_distance_helper():
    p, tags, _ = _layouts.annulus_layout(n=1000)
    d = _layouts.boundary_distance("annulus", p)
    b = tags[:, 0] > 0
    assert np.all(np.abs(d[b]) < 1e-12) and np.all(d[~b] > 0)
    assert _layouts.boundary_distance("kirsch", np.array([[0.1, 0.1]]))[0] < 0  # in the hole
    with pytest.raises(ValueError, match="scene"):
        _layouts.boundary_distance("torus", p)


# --------------------------------------------------------------------------------------------
# Exact solutions
# --------------------------------------------------------------------------------------------

RNG = np.random.default_rng(1234)


def _div(stress_fn, pts):
    """Divergence of a stress field by jax.jacfwd, [n, dim]."""

    def one(p):
        return jnp.einsum("ijj->i", jax.jacfwd(lambda q: stress_fn(q[None])[0])(p))

    return jax.jit(jax.vmap(one))(jnp.asarray(pts))


def _kirsch_points(k=50, a=0.2):
    r = RNG.uniform(a * 1.05, 1.4, k)
    th = RNG.uniform(0, np.pi / 2, k)
    return np.stack([r * np.cos(th), r * np.sin(th)], 1)


def test_kirsch_exact():
    a, s0 = 0.2, 100.0
    th = np.linspace(0, np.pi / 2, 31)
    hole = a * np.stack([np.cos(th), np.sin(th)], 1)
    S = np.asarray(_exact.kirsch_stress(hole, s0, a))
    n = -hole / a
    assert np.abs(np.einsum("kij,kj->ki", S, n)).max() < 1e-11 * s0
    sxx = _exact.kirsch_stress(np.array([[0.0, a], [a, 0.0]]))[:, 0, 0]
    np.testing.assert_allclose(sxx, [3 * s0, 0.0], rtol=1e-14, atol=1e-12)
    far = np.asarray(_exact.kirsch_stress(np.array([[1e4, 3e3]])))[0]
    np.testing.assert_allclose(far, [[s0, 0], [0, 0]], atol=1e-4)
    x = _kirsch_points()
    assert np.abs(_div(_exact.kirsch_stress, x)).max() < 1e-10 * s0 / a
    for plane in ("stress", "strain"):
        sig = _exact.stress_from_displacement(
            lambda q, t: _exact.kirsch_displacement(q, plane=plane), 1e5, 0.33, plane
        )(x)
        np.testing.assert_allclose(sig, _exact.kirsch_stress(x), atol=1e-10 * s0)
    # the two planes give different displacements
    diff = _exact.kirsch_displacement(x) - _exact.kirsch_displacement(x, plane="strain")
    assert np.abs(diff).max() > 1e-6
    # symmetry edges
    y = np.stack([np.zeros(10), np.linspace(a, 1, 10)], 1)
    assert np.abs(_exact.kirsch_displacement(y)[:, 0]).max() < 1e-18
    assert np.abs(_exact.kirsch_displacement(y[:, ::-1])[:, 1]).max() < 1e-18
    with pytest.raises(ValueError, match="plane"):
        _exact.kirsch_displacement(x, plane="membrane")


def test_lame_exact():
    p, ri, ro = 1.0, 1.0, 2.0
    v = RNG.normal(size=(40, 3))
    v = np.abs(v) / np.linalg.norm(v, axis=1, keepdims=True)
    x = v * RNG.uniform(ri, ro, (40, 1))
    assert np.abs(_div(_exact.lame_stress, x)).max() < 1e-12
    sig = _exact.stress_from_displacement(lambda q, t: _exact.lame_displacement(q), 1.0, 0.3)(x)
    np.testing.assert_allclose(sig, _exact.lame_stress(x), atol=1e-12)
    S_in = np.asarray(_exact.lame_stress(v * ri))
    np.testing.assert_allclose(np.einsum("kij,kj->ki", S_in, -v), p * v, atol=1e-12)  # = -p n
    S_out = np.asarray(_exact.lame_stress(v * ro))
    assert np.abs(np.einsum("kij,kj->ki", S_out, v)).max() < 1e-12
    # radial displacement: u = u_r(r) rhat, zero normal component on the symmetry planes
    u = np.asarray(_exact.lame_displacement(x * np.array([0.0, 1.0, 1.0])))
    assert np.abs(u[:, 0]).max() == 0.0
    # dependence on E: u scales as 1/E
    np.testing.assert_allclose(_exact.lame_displacement(x, E=2.0), _exact.lame_displacement(x) / 2)


def test_bar_exact():
    L, c, E = 1.0, 1.0, 100.0
    t = np.linspace(0.0, 3.0, 301)
    at_end = _exact.bar_stress_xx(np.full_like(t, L), t)
    np.testing.assert_allclose(at_end, _exact.bar_load(t) * (t > 0), atol=1e-12)
    assert np.abs(_exact.bar_displacement_x(np.zeros_like(t), t)).max() == 0.0
    # E du/dx = sigma_xx (central differences)
    x = np.linspace(0.05, 0.95, 19)
    T = 2.23  # no wave front (where u has a kink) within eps of the sample points
    eps = 1e-6
    du = (_exact.bar_displacement_x(x + eps, T) - _exact.bar_displacement_x(x - eps, T)) / (2 * eps)
    np.testing.assert_allclose(E * du, _exact.bar_stress_xx(x, T), atol=1e-5)

    # wave equation u_tt = c^2 u_xx (autodiff, smooth region)
    def u1(x_, t_):
        return _exact.bar_displacement_x(x_, t_, n_terms=3)

    u_tt = jax.grad(jax.grad(u1, 1), 1)(0.37, 1.72)
    u_xx = jax.grad(jax.grad(u1, 0), 0)(0.37, 1.72)
    assert abs(u_xx) > 1.0
    np.testing.assert_allclose(u_tt, c**2 * u_xx, rtol=1e-10)
    # the events of METHOD.md
    events = [(0.5, 0.8, -100.0), (0.0, 1.3, -200.0), (0.5, 1.8, -100.0), (0.5, 2.8, 100.0)]
    for xe, te, want in events:
        np.testing.assert_allclose(_exact.bar_stress_xx(xe, te), want, rtol=0.01)
    # x = 0.5 is quiet at t = 1.3 (the doubled peak is at the clamped end)
    assert abs(_exact.bar_stress_xx(0.5, 1.3)) < 1e-6
    # broadcasting and n_terms
    out = _exact.bar_stress_xx(x[:, None], t[None, ::50])
    assert out.shape == (x.size, 7)
    many = _exact.bar_stress_xx(x, 2.9, n_terms=10)
    np.testing.assert_allclose(many, _exact.bar_stress_xx(x, 2.9), atol=1e-12)
    assert abs(_exact.bar_stress_xx(0.5, 2.8, n_terms=1) - 100.0) > 50  # too few terms is wrong
    f = jax.jit(lambda x_, t_: _exact.bar_stress_xx(x_, t_, n_terms=2))
    np.testing.assert_allclose(f(x, 2.8), _exact.bar_stress_xx(x, 2.8), atol=1e-12)
    with pytest.raises(ValueError, match="n_terms"):
        jax.jit(_exact.bar_stress_xx)(x, 2.8)


def test_annulus_exact():
    t = 0.37
    y = np.stack([np.zeros(20), np.linspace(1, 2, 20)], 1)
    xs = y[:, ::-1].copy()
    S = _exact.annulus_stress
    assert np.abs(_exact.annulus_displacement(y, t)[:, 0]).max() == 0.0
    assert np.abs(S(y, t)[:, 0, 1]).max() < 1e-15
    assert np.abs(_exact.annulus_displacement(xs, t)[:, 1]).max() == 0.0
    assert np.abs(S(xs, t)[:, 0, 1]).max() < 1e-15
    assert np.abs(_exact.annulus_displacement(y, t)[:, 1]).max() > 0.1
    # velocity = d/dt displacement; s(0) = 0
    x = RNG.uniform(0, 2, (20, 2))
    v = jax.vmap(lambda q: jax.jacfwd(lambda tt: _exact.annulus_displacement(q[None], tt)[0])(t))(x)
    np.testing.assert_allclose(_exact.annulus_velocity(x, t), v, atol=1e-13)
    assert np.abs(_exact.annulus_displacement(x, 0.0)).max() == 0.0
    # the body force is sinusoidal in time: b(t) = b(1/4) sin(2 pi t)
    b1 = _exact.annulus_body_force(x, 0.25)
    bt = _exact.annulus_body_force(x, t)
    np.testing.assert_allclose(bt, b1 * np.sin(2 * np.pi * t), atol=1e-12)
    assert np.abs(b1).max() > 1.0


@pytest.mark.parametrize("plane", ["strain", "stress"])
def test_body_force_helper_2d(plane):
    E, nu, rho, t = 3.0, 0.25, 2.0, 0.7
    lam = E * nu / ((1 + nu) * (1 - 2 * nu))
    mu = E / (2 * (1 + nu))
    if plane == "stress":
        lam = 2 * lam * mu / (lam + 2 * mu)

    def s(q, tt):  # u = x^2 y + t^2 x,  v = x y^3 - t^3 y
        X, Y = q[:, 0], q[:, 1]
        return jnp.stack([X**2 * Y + tt**2 * X, X * Y**3 - tt**3 * Y], -1)

    x = RNG.uniform(-1, 1, (15, 2))
    X, Y = x[:, 0], x[:, 1]
    u_xx, u_yy, u_xy = 2 * Y, 0 * X, 2 * X
    v_xx, v_yy, v_xy = 0 * X, 6 * X * Y, 3 * Y**2
    div_x = (lam + 2 * mu) * u_xx + mu * u_yy + (lam + mu) * v_xy
    div_y = (lam + 2 * mu) * v_yy + mu * v_xx + (lam + mu) * u_xy
    s_tt = np.stack([2 * X, -6 * t * Y], 1)
    want = rho * s_tt - np.stack([div_x, div_y], 1)
    got = _exact.body_force_from_displacement(s, E, nu, rho, plane)(x, t)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    # per-point times broadcast
    tt = RNG.uniform(0, 1, 15)
    got = _exact.body_force_from_displacement(s, E, nu, rho, plane)(x, tt)
    np.testing.assert_allclose(got[:, 1], rho * (-6 * tt * Y) - div_y, rtol=1e-12, atol=1e-12)


def test_body_force_helper_1d_3d():
    E, nu, rho, t = 2.0, 0.3, 1.5, 0.4
    x1 = RNG.uniform(0, 1, (10, 1))
    b1 = _exact.body_force_from_displacement(lambda q, tt: q**3 * tt**2, E, nu, rho)(x1, t)
    np.testing.assert_allclose(b1, rho * 2 * x1**3 - E * 6 * x1 * t**2, rtol=1e-12)
    lam = E * nu / ((1 + nu) * (1 - 2 * nu))
    mu = E / (2 * (1 + nu))

    def s(q, tt):  # (x y z, x^2, y^2 z t^2)
        X, Y, Z = q[:, 0], q[:, 1], q[:, 2]
        return jnp.stack([X * Y * Z, X**2, Y**2 * Z * tt**2], -1)

    x = RNG.uniform(-1, 1, (10, 3))
    X, Y, Z = x.T
    lap = np.stack([0 * X, 2 + 0 * X, 2 * Z * t**2], 1)
    grad_div = np.stack([0 * X, Z + 2 * Y * t**2, Y], 1)
    want = rho * np.stack([0 * X, 0 * X, 2 * Y**2 * Z], 1) - (mu * lap + (lam + mu) * grad_div)
    got = _exact.body_force_from_displacement(s, E, nu, rho)(x, t)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="plane"):
        _exact.body_force_from_displacement(s, E, nu, rho, "membrane")


def test_rod_exact():
    x = np.linspace(0, 1, 11)[:, None]
    du = jax.vmap(jax.grad(lambda q: _exact.rod_displacement(q[None, None])[0, 0]))(x[:, 0])
    d2u = jax.vmap(jax.grad(jax.grad(lambda q: _exact.rod_displacement(q[None, None])[0, 0])))(
        x[:, 0]
    )
    np.testing.assert_allclose(_exact.rod_strain(x)[:, 0], du, rtol=1e-13)
    np.testing.assert_allclose(_exact.rod_rhs(x)[:, 0], d2u, rtol=1e-12, atol=1e-13)
    assert _exact.rod_displacement(x).shape == (11, 1)
    assert abs(float(_exact.rod_displacement(x)[0, 0]) - 0.5) < 1e-15
    # not a polynomial: its 5th derivative does not vanish
    d5 = jax.grad(jax.grad(jax.grad(jax.grad(jax.grad(lambda q: _exact.rod_displacement(q)[()])))))
    assert abs(d5(0.3)) > 1.0
    w = _exact.rod_frequencies(3, L=2.0, c=3.0)
    np.testing.assert_allclose(w, np.array([1, 3, 5]) * np.pi * 3.0 / 4.0, rtol=1e-15)


def test_float64_and_jit():
    x = jnp.asarray(_kirsch_points(5))
    for fn in (_exact.kirsch_stress, _exact.kirsch_displacement):
        out = fn(x)
        assert out.dtype == jnp.float64
        np.testing.assert_allclose(jax.jit(fn)(x), out, rtol=1e-15)
    x3 = jnp.asarray(np.abs(RNG.normal(size=(5, 3))) + 0.5)
    assert _exact.lame_stress(x3).shape == (5, 3, 3) and _exact.lame_stress(x3).dtype == jnp.float64
    np.testing.assert_allclose(jax.jit(_exact.lame_displacement)(x3), _exact.lame_displacement(x3))
    b = jax.jit(_exact.annulus_body_force)(x, 0.3)
    np.testing.assert_allclose(b, _exact.annulus_body_force(x, 0.3), rtol=1e-13)
    # differentiable with respect to parameters
    g = jax.grad(lambda a: _exact.kirsch_stress(jnp.array([[0.0, 0.5]]), 100.0, a)[0, 0, 0])(0.2)
    assert np.isfinite(g) and g != 0


@pytest.mark.parametrize("exponent", [0.0, 0.8, 1.0, 1.25, 2.0])
def test_kirsch_radial_spacing_follows_its_exponent(exponent):
    """Along the ray theta = 0 the radial step grows like r^exponent, and the first step at the
    hole is a d(theta) / radial_refinement whatever the exponent."""
    a, beta = 0.2, 1.5
    p, _, _ = _layouts.kirsch_layout(4000, a=a, radial_exponent=exponent, radial_refinement=beta)
    r = np.sort(np.hypot(*p[np.abs(p[:, 1]) < 1e-12].T))
    dr = np.diff(r)
    slope = np.polyfit(np.log(r[:-1]), np.log(dr), 1)[0]
    assert abs(slope - exponent) < 0.05
    n_theta = np.sum(np.abs(np.hypot(*p.T) - a) < 1e-12)
    assert dr[0] == pytest.approx(a * (np.pi / 2) / (n_theta - 1) / beta, rel=0.1)
