"""Bounded Voronoi volumes of a particle cloud (host side, numpy/scipy, no JAX).

Method (2D/3D). The cloud is scaled to a unit box and every particle within two local
spacings (its distance to the 2*dim-th neighbour) of a box face is mirrored across that face,
and across pairs/triples of faces near edges and corners. For x inside the box an image is
never nearer than its original, so the mirrored diagram restricted to the box *is* the
box-clipped Voronoi diagram, and a cell next to a face is cut exactly by it (the bisector of
a particle and its image). 2**dim far "ghost" corners make every real cell bounded. Volumes
are a vectorised sum over Voronoi ridges of pyramid volumes ``|ridge| * |p - q| / 2 / dim``.
A particle on a face (edge, corner) whose neighbours all have their mirror images has a cell
symmetric about that face, so its clipped volume is the full cell over ``2**faces``. The few
remaining cells (normals not along a box face, cells still poking out of the box) are clipped
explicitly: Sutherland-Hodgman in 2D; in 3D the inside vertices plus the crossing points of
every inside/outside vertex pair (a superset of the clipped polytope's vertices) go to
``ConvexHull(...).volume``.

Accuracy. Box-shaped domains: the volumes sum to the box measure to round-off (<1e-13
relative; cells match an explicit half-space intersection to 1e-13). Curved boundaries with
particles on them and exact normals: the tangent half-space clip replaces the curve by the
tangent polygon between particles, an O(h^2) error in the sum (h = boundary spacing).
Measured relative error of the sum (tests/test_volumes.py clouds: jittered grid + exact arc
points for the plate; polar/spherical layers for the annulus and the shell):

    2D: h                          1/10      1/20      1/40      1/80     fitted rate
        plate with hole r = 0.2   -4.2e-4   -1.4e-4   -4.0e-5   -9.9e-6   1.8
        quarter annulus (*)       +3.6e-4   +8.9e-5   +2.3e-5   +5.8e-6   2.0
    3D: h                          1/4       1/8       1/16
        octant shell              +2.2e-3   +5.4e-4   +1.4e-4             2.0

(*) one angular step on every ring. With arc spacing h on both arcs the gain outside r = 2
and the loss inside r = 1 (each ~ pi h^2 / 48 in 2D) cancel and the sum error is ~1e-10.
Particles closer than ~1e-8 of the box size to each other lose accuracy (Qhull round-off).

Timings (jittered grid in the unit box, boundary particles on the faces, 2 busy cores):
2D 1e4: 0.14 s, 1e5: 2.8 s; 3D 1e4: 1.0 s, 1e5: 16 s (nearly all of it inside Qhull).
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import ConvexHull, QhullError, Voronoi, cKDTree

from ._checks import check_points, head, host_array

__all__ = ["voronoi_volumes"]

_FN = "voronoi_volumes"
_ON_FACE = 1e-14  # a particle this close (relative to the box size) to a face lies on it
_NEAR = 1e-6  # mirror only beyond this: Qhull cannot separate a point from an image ~1e-8 away
_TOL = 1e-12  # clipping / containment tolerance, relative to the box size
_MIRROR = 2.0  # mirror particles within this many local spacings of a face


def voronoi_volumes(points, normals=None, *, boundary=None, bounds=None) -> np.ndarray:
    """Bounded Voronoi volume (length/area/volume) of every particle.

    Each particle's Voronoi cell is clipped to the axis-aligned box ``bounds`` (default: the
    cloud's bounding box) and, for boundary particles, to the half-space
    ``(x - x_i) . n_i <= 0`` of each of its outward normals ``n_i``. Polygonal box domains are
    exact to round-off; on curved boundaries the sum converges like O(h^2) (see the module
    docstring for the measured table).

    Args:
        points: ``[N, dim]`` coordinates, dim in {1, 2, 3}; numpy or concrete JAX array.
        normals: ``[N, dim]`` or ``[N, m, dim]`` outward normals (need not be unit). An
            all-zero row means "no normal"; a corner particle carries several. None: only
            the box clip.
        boundary: optional ``[N]`` bool; if given, only the normals of particles flagged True
            are used.
        bounds: optional ``(lo, hi)``, each ``[dim]``: the clipping box; it must contain
            all points.

    Returns:
        ``[N]`` float64 volumes, >= 0.

    Raises:
        ValueError: malformed or non-finite ``points``/``normals``/``boundary``/``bounds``,
            duplicate particles, too few particles (N < dim + 2 in 2D/3D), or a JAX tracer
            (this function is host-only and cannot be traced by jit/grad).
    """
    p = check_points(points, _FN)
    n, dim = p.shape
    if dim > 1 and n < dim + 2:
        raise ValueError(
            f"{_FN}: `points` holds {n} particles; a {dim}D Voronoi diagram "
            f"needs at least {dim + 2}. Add particles."
        )
    if bounds is None:
        lo, hi = p.min(axis=0), p.max(axis=0)
    else:
        try:
            lo, hi = (host_array(b, "bounds", _FN).reshape(-1) for b in bounds)
        except (TypeError, ValueError) as err:
            if "tracer" in str(err):
                raise
            raise ValueError(f"{_FN}: `bounds` must be a pair (lo, hi) of [dim] arrays.") from None
        if lo.shape != (dim,) or hi.shape != (dim,) or not np.all(np.isfinite([lo, hi])):
            raise ValueError(
                f"{_FN}: `bounds` must be (lo, hi), two finite arrays of shape "
                f"({dim},); got shapes {lo.shape}, {hi.shape}."
            )
    ext = hi - lo
    if np.any(ext <= 0):
        raise ValueError(
            f"{_FN}: the box has zero extent along axis "
            f"{head(np.flatnonzero(ext <= 0))} (hi <= lo, or all points on a "
            f"plane); pass `bounds` with hi > lo and a non-degenerate cloud."
        )
    scale = float(ext.max())
    out = np.flatnonzero(np.any((p < lo - _TOL * scale) | (p > hi + _TOL * scale), axis=1))
    if out.size:
        raise ValueError(f"{_FN}: particle(s) {head(out)} lie outside `bounds`; enlarge it.")
    # Work in box-centred unit coordinates so Qhull sees a well-scaled problem.
    x = (p - (lo + hi) / 2) / scale
    lo, hi = (lo - hi) / (2 * scale), (hi - lo) / (2 * scale)
    nrm = _normals(normals, boundary, n, dim)

    k = min(2 * dim + 1, n)
    dist, idx = cKDTree(x).query(x, k=k)
    dup = np.flatnonzero(dist[:, 1] <= _TOL)
    if dup.size:
        i = dup[0]
        raise ValueError(
            f"{_FN}: `points` has duplicate particles, e.g. {i} and {idx[i, 1]} "
            f"(indices {head(dup)}); remove duplicates (np.unique(points, axis=0))."
        )
    if dim == 1:
        return _volumes_1d(x[:, 0], nrm[..., 0], lo[0], hi[0]) * scale
    return _volumes_nd(x, nrm, lo, hi, _MIRROR * dist[:, -1]) * scale**dim


def _normals(normals, boundary, n, dim) -> np.ndarray:
    """Validate normals/boundary; return ``[N, m, dim]`` unit normals (zero rows = none)."""
    if normals is None:
        return np.zeros((n, 0, dim))
    nr = host_array(normals, "normals", _FN)
    if nr.ndim == 2:
        nr = nr[:, None, :]
    if nr.ndim != 3 or nr.shape[0] != n or nr.shape[2] != dim:
        raise ValueError(
            f"{_FN}: `normals` has shape {np.shape(normals)}; expected [N, dim] = "
            f"({n}, {dim}) or [N, m, dim] = ({n}, m, {dim})."
        )
    if not np.all(np.isfinite(nr)):
        raise ValueError(f"{_FN}: `normals` has NaN or inf entries; fix them.")
    if boundary is not None:
        b = np.asarray(host_array(boundary, "boundary", _FN))
        if b.shape != (n,):
            raise ValueError(f"{_FN}: `boundary` has shape {b.shape}; expected [N] = ({n},).")
        nr = nr * (b != 0)[:, None, None]
    length = np.linalg.norm(nr, axis=-1, keepdims=True)
    return np.where(length > 1e-12, nr / np.maximum(length, 1e-300), 0.0)


def _volumes_1d(x, nrm, lo, hi) -> np.ndarray:
    """Interval between midpoints to the neighbours, clipped to [lo, hi] and the normals."""
    order = np.argsort(x)
    xs = x[order]
    mid = (xs[1:] + xs[:-1]) / 2
    left = np.empty_like(x)
    right = np.empty_like(x)
    left[order] = np.concatenate([[lo], mid])
    right[order] = np.concatenate([mid, [hi]])
    # (y - x_i) n <= 0: n > 0 cuts the interval at x_i from the right, n < 0 from the left.
    right = np.minimum(right, np.where((nrm > 0).any(axis=1), x, np.inf))
    left = np.maximum(left, np.where((nrm < 0).any(axis=1), x, -np.inf))
    return np.maximum(right - left, 0.0)


def _volumes_nd(x, nrm, lo, hi, cut) -> np.ndarray:
    """Volumes ``[N]`` for unit-scaled ``x`` ``[N, dim]``, normals ``[N, m, dim]``, box
    ``lo``/``hi`` ``[dim]`` and per-particle mirroring distance ``cut`` ``[N]``."""
    n, dim = x.shape
    faces = 2 * dim  # face f = 2k (x_k = lo_k) or 2k + 1 (x_k = hi_k)
    dlo, dhi = x - lo, hi - x
    on = np.stack([dlo <= _ON_FACE, dhi <= _ON_FACE], axis=-1).reshape(n, faces)
    # Particles in (_ON_FACE, _NEAR] of a face are neither mirrored nor "on" it: their cells
    # (and their face neighbours' cells, which lose their symmetry) are clipped explicitly.
    mir = np.stack(
        [(dlo > _NEAR) & (dlo < cut[:, None]), (dhi > _NEAR) & (dhi < cut[:, None])], axis=-1
    ).reshape(n, faces)
    bit = 1 << np.arange(faces)
    # has_mirror bits: R_f(w) is in the augmented set (trivially so for on-face points).
    pts, mbits = [x], [((on | mir) * bit).sum(axis=1)]
    for pat in itertools.product(range(3), repeat=dim):  # per axis: 0 none, 1 lo, 2 hi
        if not any(pat):
            continue
        ok = np.ones(n, bool)
        y = x.copy()
        mb = np.zeros(n, np.int64)
        for k, s in enumerate(pat):
            if s == 0:
                mb |= (on[:, 2 * k] | mir[:, 2 * k]) * bit[2 * k]
                mb |= (on[:, 2 * k + 1] | mir[:, 2 * k + 1]) * bit[2 * k + 1]
            else:
                ok &= mir[:, 2 * k + s - 1]
                y[:, k] = 2 * (lo[k] if s == 1 else hi[k]) - x[:, k]
                mb |= bit[2 * k + s - 1]  # reflecting back across the same face: the parent
        pts.append(y[ok])
        mbits.append(mb[ok])
    # Far ghosts bound every real and mirrored cell without touching the box.
    ghosts = np.array(list(itertools.product((-4.0, 4.0), repeat=dim))) * np.sqrt(dim)
    pts.append(ghosts)
    mbits.append(np.zeros(len(ghosts), np.int64))
    aug = np.concatenate(pts)
    mbits = np.concatenate(mbits)
    try:
        vor = Voronoi(aug)
    except QhullError as err:
        raise ValueError(
            f"{_FN}: Qhull could not build the Voronoi diagram of `points` (are "
            f"they all on one line/plane?): {str(err).splitlines()[0]}"
        ) from None
    V = vor.vertices

    rp = vor.ridge_points
    lost = np.flatnonzero(np.bincount(rp[rp < n], minlength=n) == 0)
    if lost.size:  # Qhull merged a particle into a neighbour it could not resolve
        raise ValueError(
            f"{_FN}: particle(s) {head(lost)} are too close to another particle "
            f"(below ~1e-8 of the box size) for Qhull to separate; merge them."
        )
    keep = (rp < n).any(axis=1)
    rv = [r for r, kp in zip(vor.ridge_vertices, keep) if kp]
    rp = rp[keep]
    lens = np.fromiter(map(len, rv), np.int64, len(rv))
    flat = np.fromiter(itertools.chain.from_iterable(rv), np.int64, lens.sum())
    start = np.concatenate([[0], np.cumsum(lens)[:-1]])
    # Per vertex: which box faces it lies beyond (bit `faces` = vertex at infinity).
    vb = (
        ((V < lo - _TOL)[:, :, None] & np.array([True, False]))
        | ((V > hi + _TOL)[:, :, None] & np.array([False, True]))
    ).reshape(-1, faces)
    vbits = np.append((vb * bit).sum(axis=1), 1 << faces)
    rbits = np.bitwise_or.reduceat(vbits[flat], start)
    cbits = np.zeros(n, np.int64)
    onbits = (on * bit).sum(axis=1)
    asym = np.zeros(n, bool)
    for a, b in ((0, 1), (1, 0)):
        u, w = rp[:, a], rp[:, b]
        m = u < n
        np.bitwise_or.at(cbits, u[m], rbits[m])
        # A face cell is symmetric iff every neighbour has its mirror across that face.
        asym[u[m & ((onbits[np.minimum(u, n - 1)] & ~mbits[w]) != 0)]] = True

    h = np.linalg.norm(aug[rp[:, 0]] - aug[rp[:, 1]], axis=1) / 2
    Vf = V[flat]
    if dim == 2:
        area = np.linalg.norm(Vf[1::2] - Vf[0::2], axis=1)
    else:
        d = Vf - np.repeat(Vf[start], lens, axis=0)
        nxt = np.arange(len(flat)) + 1
        nxt[start + lens - 1] = start
        area = np.linalg.norm(np.add.reduceat(np.cross(d, d[nxt]), start, axis=0), axis=1) / 2
    contrib = area * h / dim
    vol = np.zeros(n)
    for a in (0, 1):
        m = rp[:, a] < n
        vol += np.bincount(rp[m, a], contrib[m], minlength=n)
    vol /= 2.0 ** on.sum(axis=1)

    # Normals along a box face the particle lies on are already the box clip.
    axis_n = np.zeros((faces, dim))
    axis_n[0::2] = -np.eye(dim)
    axis_n[1::2] = np.eye(dim)
    live = np.linalg.norm(nrm, axis=-1) > 0
    redundant = ((nrm @ axis_n.T > 1 - 1e-12) & on[:, None, :]).any(axis=-1)
    live &= ~redundant
    slow = live.any(axis=1) | asym | ((cbits & ~onbits) != 0)
    for i in np.flatnonzero(slow):
        region = vor.regions[vor.point_region[i]]
        if -1 in region or not region:  # cannot happen with the ghosts; fail loudly
            raise RuntimeError(f"{_FN}: unbounded Voronoi cell for particle {i}.")
        planes = [
            (axis_n[f], (lo[f // 2], hi[f // 2])[f % 2] * (1 if f % 2 else -1))
            for f in range(faces)
        ]
        planes += [(c, c @ x[i]) for c in nrm[i][live[i]]]
        vol[i] = _clipped_volume(V[region], x[i], planes)
    return vol


def _clipped_volume(P, centre, planes) -> float:
    """Volume of conv(P) intersected with the half-spaces ``a . y <= b``."""
    if P.shape[1] == 2:
        # Voronoi regions are convex and contain their site: sort by angle about it.
        P = P[np.argsort(np.arctan2(*(P - centre).T[::-1]))]
        for a, b in planes:
            P = _sutherland_hodgman(P, a, b)
            if len(P) < 3:
                return 0.0
        q = P - P[0]
        return 0.5 * abs(np.sum(q[:-1, 0] * q[1:, 1] - q[1:, 0] * q[:-1, 1]))
    for a, b in planes:
        s = P @ a - b
        out = s > _TOL
        if not out.any():
            continue
        if out.all():
            return 0.0
        si, so = s[~out, None], s[None, out]
        t = np.clip(si / (si - so), 0.0, 1.0)[..., None]
        Pi, Po = P[~out][:, None], P[out][None]
        P = np.concatenate([P[~out], (Pi + t * (Po - Pi)).reshape(-1, 3)])
        if len(P) > 64:  # keep the candidate set small for the next plane
            P = _hull(P, vertices=True)
            if P is None:
                return 0.0
    return _hull(P)


def _hull(P, vertices=False):
    try:
        h = ConvexHull(P)
    except (QhullError, ValueError):  # flat or fewer than 4 points: zero volume
        return None if vertices else 0.0
    return P[h.vertices] if vertices else float(h.volume)


def _sutherland_hodgman(P, a, b) -> np.ndarray:
    """Clip the ordered convex polygon ``P`` ``[k, 2]`` to ``a . y <= b``."""
    s = P @ a - b
    inside = s <= _TOL
    if inside.all():
        return P
    out = []
    for j in range(len(P)):
        jn = (j + 1) % len(P)
        if inside[j]:
            out.append(P[j])
        if inside[j] != inside[jn]:
            t = min(max(s[j] / (s[j] - s[jn]), 0.0), 1.0)
            out.append(P[j] + t * (P[jn] - P[j]))
    return np.array(out).reshape(-1, 2)
