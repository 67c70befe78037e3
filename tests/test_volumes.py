"""Tests for mfpm_jax._volumes.voronoi_volumes (bounded Voronoi volumes)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfpm_jax._volumes import voronoi_volumes


def _pack(normal_lists, dim):
    """List of per-particle normal lists -> [N, m, dim] zero-padded."""
    m = max(1, max(len(v) for v in normal_lists))
    out = np.zeros((len(normal_lists), m, dim))
    for i, v in enumerate(normal_lists):
        if v:
            out[i, : len(v)] = v
    return out


def _cos_sin(j, n):
    """cos, sin of j/n of a right angle, exact at both ends (so points sit on the axes)."""
    if j == 0:
        return 1.0, 0.0
    if j == n:
        return 0.0, 1.0
    return np.cos(0.5 * np.pi * j / n), np.sin(0.5 * np.pi * j / n)


def box_cloud(n, dim, jitter=0.0, seed=0):
    """(n+1)^dim grid in [0,1]^dim, optionally jittered off the faces; face normals."""
    g = np.linspace(0.0, 1.0, n + 1)
    p = np.stack(np.meshgrid(*[g] * dim, indexing="ij"), -1).reshape(-1, dim)
    on_lo, on_hi = p == 0.0, p == 1.0
    if jitter:
        rng = np.random.default_rng(seed)
        free = ~(on_lo | on_hi)  # boundary points stay on their faces
        p = p + free * rng.uniform(-jitter, jitter, p.shape) / n
    normals = []
    for lo_row, hi_row in zip(on_lo, on_hi):
        eye = np.eye(dim)
        normals.append(
            [-eye[k] for k in np.flatnonzero(lo_row)] + [eye[k] for k in np.flatnonzero(hi_row)]
        )
    return p, _pack(normals, dim), on_lo.sum(1) + on_hi.sum(1)


def plate_with_hole(h, radius=0.2, seed=0):
    """[0,1]^2 minus the disc r < radius: jittered interior, exact boundary points/normals."""
    pts, nrm = [], []
    na = int(np.ceil(0.5 * np.pi * radius / h))
    for j in range(na + 1):
        c, s = _cos_sin(j, na)
        pts.append((radius * c, radius * s))
        nrm.append([(-c, -s)] + ([(0, -1)] if j == 0 else [(-1, 0)] if j == na else []))
    ne = int(np.ceil((1 - radius) / h))
    for t in np.linspace(radius, 1.0, ne + 1)[1:-1]:
        pts += [(t, 0.0), (0.0, t)]
        nrm += [[(0, -1)], [(-1, 0)]]
    n1 = int(np.ceil(1 / h))
    for t in np.linspace(0.0, 1.0, n1 + 1):
        pts.append((1.0, t))
        nrm.append([(1, 0)] + ([(0, -1)] if t == 0 else [(0, 1)] if t == 1 else []))
        if t < 1:
            pts.append((t, 1.0))
            nrm.append([(0, 1)] + ([(-1, 0)] if t == 0 else []))
    # Interior: jittered grid, kept >= 0.6 h off the hole so no interior cell reaches it.
    g = np.arange(1, n1) / n1
    q = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    q = q + np.random.default_rng(seed).uniform(-0.25, 0.25, q.shape) / n1
    q = q[np.linalg.norm(q, axis=1) >= radius + 0.6 / n1]
    p = np.concatenate([np.array(pts), q])
    return p, _pack(nrm + [[]] * len(q), 2), 1.0 - np.pi * radius**2 / 4


def quarter_annulus(h):
    """1 <= r <= 2 in the first quadrant on a polar grid; exact boundary normals.

    The same angular step on every ring (arc spacing h at r = 1.5): with arc spacing h on
    both arcs the O(h^2) gain outside r = 2 and loss inside r = 1 cancel exactly to leading
    order, which would hide the convergence rate being tested.
    """
    pts, nrm = [], []
    nr = int(np.ceil(1 / h))
    nphi = int(np.ceil(0.75 * np.pi / h))
    for r in np.linspace(1.0, 2.0, nr + 1):
        for j in range(nphi + 1):
            c, s = _cos_sin(j, nphi)
            v = [(-c, -s)] if r == 1.0 else ([(c, s)] if r == 2.0 else [])
            v += [(0, -1)] if j == 0 else ([(-1, 0)] if j == nphi else [])
            pts.append((r * c, r * s))
            nrm.append(v)
    return np.array(pts), _pack(nrm, 2), 0.75 * np.pi


def octant_shell(h):
    """Octant of 1 <= r <= 2 on spherical layers; normals of spheres and coordinate planes."""
    pts, nrm = [], []
    nr = int(np.ceil(1 / h))
    for r in np.linspace(1.0, 2.0, nr + 1):
        nth = int(np.ceil(0.5 * np.pi * r / h))
        for i in range(nth + 1):
            ct, st = _cos_sin(i, nth)  # polar angle from +z
            nph = max(1, int(np.ceil(0.5 * np.pi * r * st / h))) if i else 0
            for j in range(nph + 1):
                cp, sp = _cos_sin(j, nph)
                u = np.array([st * cp, st * sp, ct])
                v = [-u] if r == 1.0 else ([u] if r == 2.0 else [])
                v += [(-1, 0, 0)] if u[0] == 0 else []
                v += [(0, -1, 0)] if u[1] == 0 else []
                v += [(0, 0, -1)] if u[2] == 0 else []
                pts.append(r * u)
                nrm.append(v)
    return np.array(pts), _pack(nrm, 3), 7 * np.pi / 6


def _rel_err(cloud):
    p, n, exact = cloud
    v = voronoi_volumes(p, n)
    assert np.all(v > 0)
    return (v.sum() - exact) / exact


def _rate(hs, errs):
    return np.polyfit(np.log(hs), np.log(np.abs(errs)), 1)[0]


@pytest.mark.parametrize("dim,n", [(2, 8), (3, 5)])
def test_regular_grid_exact(dim, n):
    p, normals, nfaces = box_cloud(n, dim)
    v = voronoi_volumes(p, normals)
    np.testing.assert_allclose(v, (1.0 / n) ** dim / 2.0**nfaces, rtol=1e-12, atol=0)
    assert abs(v.sum() - 1.0) < 1e-12
    # Normals along box faces are redundant with the box clip.
    np.testing.assert_allclose(voronoi_volumes(p), v, rtol=1e-12)


@pytest.mark.parametrize("dim,n", [(2, 30), (3, 10)])
def test_jittered_grid_sums_to_measure(dim, n):
    p, normals, _ = box_cloud(n, dim, jitter=0.3, seed=1)
    v = voronoi_volumes(jnp.asarray(p), normals)
    assert v.dtype == np.float64 and v.shape == (len(p),)
    assert np.all(v > 0)
    assert abs(v.sum() - 1.0) < 1e-10


def test_bounds_and_half_space_clip():
    p, _, _ = box_cloud(10, 2, jitter=0.3, seed=2)
    p = 0.5 + 0.8 * (p - 0.5)  # cloud in [0.1, 0.9]^2, box given explicitly
    v = voronoi_volumes(p, bounds=(np.zeros(2), np.ones(2)))
    assert abs(v.sum() - 1.0) < 1e-12
    # A normal that is not a box face cuts the cell: (1,1) corner particle, diagonal normal.
    i = np.argmax(p.sum(1))
    nrm = np.zeros_like(p)
    nrm[i] = (1.0, 1.0)
    w = voronoi_volumes(p, nrm, bounds=(np.zeros(2), np.ones(2)))
    assert w[i] < v[i] and np.allclose(np.delete(w, i), np.delete(v, i))
    # boundary mask switches normals off.
    u = voronoi_volumes(p, nrm, boundary=np.zeros(len(p), bool), bounds=(np.zeros(2), np.ones(2)))
    np.testing.assert_allclose(u, v)


def _brute_force(p, normals, lo, hi):
    """Each cell as an explicit half-space intersection (all bisectors, box, normals)."""
    from scipy.optimize import linprog
    from scipy.spatial import ConvexHull, HalfspaceIntersection

    n, dim = p.shape
    out = np.zeros(n)
    for i in range(n):
        others = np.delete(p, i, axis=0)
        a = [2 * (others - p[i]), -np.eye(dim), np.eye(dim)]
        b = [(others**2).sum(1) - p[i] @ p[i], -lo, hi]
        live = normals[i][np.linalg.norm(normals[i], axis=1) > 0]
        a.append(live)
        b.append(live @ p[i])
        a, b = np.concatenate(a), np.concatenate(b)
        # Chebyshev centre: a strictly interior point for HalfspaceIntersection.
        res = linprog(
            np.r_[np.zeros(dim), -1.0],
            A_ub=np.c_[a, np.linalg.norm(a, axis=1)],
            b_ub=b,
            bounds=[(None, None)] * dim + [(0, None)],
        )
        if res.x[-1] > 1e-12:
            hs = HalfspaceIntersection(np.c_[a, -b], res.x[:dim])
            out[i] = ConvexHull(hs.intersections).volume
    return out


@pytest.mark.parametrize("dim", [2, 3])
def test_cells_match_brute_force(dim):
    """Random cloud with particles on faces/corners and random (multiple) normals."""
    rng = np.random.default_rng(dim)
    p = rng.random((30, dim))
    p[:6, 0], p[6:9, 1], p[9] = 0.0, 1.0, 0.0
    normals = np.zeros((30, 2, dim))
    normals[10:20, 0] = rng.normal(size=(10, dim))
    normals[:6, 1, 0] = -1.0  # redundant with the box face x = 0
    lo, hi = np.zeros(dim), np.ones(dim)
    v = voronoi_volumes(p, normals, bounds=(lo, hi))
    np.testing.assert_allclose(v, _brute_force(p, normals, lo, hi), rtol=0, atol=1e-13)
    assert np.all(v[10:20] < voronoi_volumes(p, bounds=(lo, hi))[10:20] + 1e-15)


def test_plate_with_hole_converges():
    hs = np.array([1 / 10, 1 / 20, 1 / 40, 1 / 80])
    errs = [_rel_err(plate_with_hole(h)) for h in hs]
    assert abs(errs[-1]) < 1e-5
    assert np.all(np.diff(np.abs(errs)) < 0)
    assert _rate(hs, errs) > 1.5


def test_quarter_annulus_converges():
    hs = np.array([1 / 10, 1 / 20, 1 / 40, 1 / 80])
    errs = [_rel_err(quarter_annulus(h)) for h in hs]
    assert abs(errs[-1]) < 3e-5
    assert np.all(np.diff(np.abs(errs)) < 0)
    assert _rate(hs, errs) > 1.5


def test_octant_shell_converges():
    hs = np.array([1 / 4, 1 / 8, 1 / 16])
    errs = [_rel_err(octant_shell(h)) for h in hs]
    assert abs(errs[-1]) < 1e-3
    assert np.all(np.diff(np.abs(errs)) < 0)
    assert _rate(hs, errs) > 1.5


def test_1d():
    x = np.array([0.0, 0.1, 0.3, 0.6, 1.0])
    np.testing.assert_allclose(voronoi_volumes(x[::-1, None])[::-1], [0.05, 0.15, 0.25, 0.35, 0.2])
    v = voronoi_volumes(x[:, None], np.array([[-1.0], [0], [0], [1.0], [0]]), bounds=([0.0], [1.0]))
    np.testing.assert_allclose(v, [0.05, 0.15, 0.25, 0.15, 0.2])


def test_bad_inputs():
    p, _, _ = box_cloud(4, 2)
    with pytest.raises(ValueError, match="points"):
        voronoi_volumes(p[:, 0])
    with pytest.raises(ValueError, match="points"):
        voronoi_volumes(np.zeros((5, 4)))
    with pytest.raises(ValueError, match="NaN"):
        voronoi_volumes(np.where(np.arange(len(p))[:, None] == 3, np.nan, p))
    with pytest.raises(ValueError, match=r"duplicate.*\b0\b.*\b25\b|duplicate.*\b25\b.*\b0\b"):
        voronoi_volumes(np.concatenate([p, p[:1]]))
    with pytest.raises(ValueError, match="normals"):
        voronoi_volumes(p, np.zeros((len(p), 3)))
    with pytest.raises(ValueError, match="normals"):
        voronoi_volumes(p, np.zeros((len(p) - 1, 2)))
    with pytest.raises(ValueError, match="normals"):
        voronoi_volumes(p, np.full((len(p), 2), np.inf))
    with pytest.raises(ValueError, match="at least 4"):
        voronoi_volumes(p[:3])
    with pytest.raises(ValueError, match="at least 5"):
        voronoi_volumes(np.eye(4, 3))
    with pytest.raises(ValueError, match="bounds"):
        voronoi_volumes(p, bounds=(np.zeros(2), 0.5 * np.ones(2)))
    with pytest.raises(ValueError, match="boundary"):
        voronoi_volumes(p, np.zeros_like(p), boundary=np.ones(3, bool))
    with pytest.raises(ValueError, match="host-only"):
        jax.jit(voronoi_volumes)(jnp.asarray(p))


def test_a_discretisation_gives_volumes_whatever_its_weights():
    # API.md lists disc.volumes; kernel weights (the default) need none, so they are the
    # bounded Voronoi volumes of the cloud, computed when asked for
    import mfpm_jax as mf

    p = mf.scenes.kirsch(n=400).problem
    kernel = mf.discretize(p)
    voronoi = mf.discretize(p, weights="voronoi", k=21)
    assert kernel.structure.volumes is None
    np.testing.assert_array_equal(kernel.volumes, voronoi.volumes)
    x = np.asarray(p.cloud.points)
    np.testing.assert_allclose(kernel.volumes, voronoi_volumes(x, p.cloud.normals), rtol=0)
    assert kernel.volumes.shape == (len(x),) and np.all(kernel.volumes > 0)
