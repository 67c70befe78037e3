"""Particle layouts for the benchmark scenes (host side, numpy).

Every layout function returns ``(points, tags, normals)``:

- ``points``: ``[N, dim]`` float64 coordinates.
- ``tags``: ``[N, m]`` int64, padded with 0: 0 = interior, t > 0 = boundary set t. A particle
  on several boundary sets (a corner, an edge) lists each of them, in ascending tag order.
- ``normals``: ``[N, m, dim]`` float64, the exact outward unit normal of each boundary set in
  the matching ``tags`` slot; zeros where the tag is 0.

How the layouts are built: each function places particles by construction (boundary particles
on the boundary, interior particles at least about one local spacing inside), then a shared
classifier finds, for every particle, the boundary faces it lies on (to round-off), snaps it
exactly onto them, and writes the tags and the exact normals. The geometry of each scene is an
intersection of half-spaces ``x_k <= c`` / ``x_k >= c`` and of balls / ball complements
``|x| <= R`` / ``|x| >= R``, so "on the face" and "the normal" are exact.

Jitter (all layouts): interior particles are displaced by independent uniform offsets in
``[-jitter * h_i, jitter * h_i]`` per coordinate, where ``h_i`` is the distance from particle i
to its nearest neighbour in the unjittered layout. **Boundary particles are not moved** (they
stay exactly on the boundary with their exact normals). An offset that would bring a particle
closer than ``0.3 h_i`` to the boundary (or closer than it already was, if that is less), or
closer than ``0.35 max(h_i, h_j)`` to another particle j, is halved, repeatedly, until it does
not; so jittered layouts keep every interior particle inside the domain with healthy stencils.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "kirsch_layout",
    "lame_sphere_layout",
    "bar_layout",
    "annulus_layout",
    "rod_layout",
    "local_spacing",
    "boundary_distance",
]

_HALF_PI = 0.5 * np.pi
_JITTER_MAX = 0.45
_WALL_FRACTION = 0.3  # jittered interior particles keep >= this * h_i from the boundary
_SEP_FRACTION = 0.35  # jittered particles keep >= this * max(h_i, h_j) from each other


# --------------------------------------------------------------------------------------------
# Geometry: faces and the classifier
# --------------------------------------------------------------------------------------------


class _Domain:
    """An intersection of axis-aligned half-spaces and origin-centred balls / ball complements.

    Faces are tuples:
      ``(tag, "plane", axis, value, side)``: the face ``x[axis] = value``; ``side = +1`` means
      the domain is ``x[axis] <= value`` (outward normal +e_axis), ``-1`` means ``>=``.
      ``(tag, "sphere", radius, side)``: the face ``|x| = radius``; ``side = +1`` means the
      domain is ``|x| <= radius`` (outward normal x/r), ``-1`` means ``|x| >= radius``.
    """

    def __init__(self, dim: int, faces, m: int, scale: float):
        self.dim = dim
        self.faces = list(faces)
        self.m = m
        self.scale = scale

    def signed_distances(self, p: np.ndarray) -> np.ndarray:
        """``[N, F]`` distance from each point to each face's full surface; > 0 inside."""
        out = np.empty((p.shape[0], len(self.faces)))
        r = np.linalg.norm(p, axis=1)
        for f, face in enumerate(self.faces):
            if face[1] == "plane":
                _, _, axis, value, side = face
                out[:, f] = side * (value - p[:, axis])
            else:
                _, _, radius, side = face
                out[:, f] = side * (radius - r)
        return out

    def wall_distance(self, p: np.ndarray) -> np.ndarray:
        """``[N]`` distance to the boundary (a lower bound; exact for these domains); > 0 inside."""
        return self.signed_distances(p).min(axis=1)

    def classify(self, p: np.ndarray):
        """Snap points lying on faces exactly onto them; return ``(points, tags, normals)``."""
        p = np.array(p, dtype=np.float64, copy=True)
        n = p.shape[0]
        tol = 1e-10 * self.scale
        on = np.abs(self.signed_distances(p)) <= tol  # [N, F]
        # Snap: planes first (set the coordinate), then spheres (rescale the radius; a
        # coordinate that is exactly 0 stays 0, so a particle on a sphere and a coordinate plane
        # stays on both).
        for f, face in enumerate(self.faces):
            if face[1] == "plane" and on[:, f].any():
                p[on[:, f], face[2]] = face[3]
        for f, face in enumerate(self.faces):
            if face[1] == "sphere" and on[:, f].any():
                rows = on[:, f]
                r = np.linalg.norm(p[rows], axis=1)
                p[rows] *= (face[2] / r)[:, None]
        counts = on.sum(axis=1)
        if counts.max(initial=0) > self.m:
            i = int(np.argmax(counts))
            raise RuntimeError(
                f"layout bug: particle {i} at {p[i].tolist()} lies on {counts[i]} faces, more "
                f"than the {self.m} tag slots of this scene."
            )
        tags = np.zeros((n, self.m), dtype=np.int64)
        normals = np.zeros((n, self.m, self.dim))
        r = np.linalg.norm(p, axis=1)
        face_tags = np.array([face[0] for face in self.faces])
        order = np.argsort(face_tags, kind="stable")  # slots in ascending tag order
        slot = np.zeros(n, dtype=np.int64)
        for f in order:
            face = self.faces[f]
            rows = np.flatnonzero(on[:, f])
            if rows.size == 0:
                continue
            s = slot[rows]
            tags[rows, s] = face[0]
            if face[1] == "plane":
                normals[rows, s, face[2]] = float(face[4])
            else:
                normals[rows, s, :] = face[3] * p[rows] / r[rows, None]
            slot[rows] += 1
        return p, tags, normals


def _domain_kirsch(a: float) -> _Domain:
    return _Domain(
        2,
        [
            (1, "sphere", a, -1),
            (2, "plane", 0, 0.0, -1),
            (3, "plane", 1, 0.0, -1),
            (4, "plane", 0, 1.0, +1),
            (5, "plane", 1, 1.0, +1),
        ],
        m=2,
        scale=1.0,
    )


def _domain_sphere(ri: float, ro: float) -> _Domain:
    return _Domain(
        3,
        [
            (1, "sphere", ri, -1),
            (2, "sphere", ro, +1),
            (3, "plane", 0, 0.0, -1),
            (4, "plane", 1, 0.0, -1),
            (5, "plane", 2, 0.0, -1),
        ],
        m=3,
        scale=ro,
    )


def _domain_annulus(ri: float, ro: float) -> _Domain:
    return _Domain(
        2,
        [
            (1, "sphere", ri, -1),
            (2, "sphere", ro, +1),
            (3, "plane", 0, 0.0, -1),
            (4, "plane", 1, 0.0, -1),
        ],
        m=2,
        scale=ro,
    )


def _domain_bar(dim: int, L: float, H: float) -> _Domain:
    faces = [(1, "plane", 0, 0.0, -1), (3, "plane", 0, L, +1)]
    for axis in range(1, dim):
        faces += [(2, "plane", axis, 0.0, -1), (2, "plane", axis, H, +1)]
    return _Domain(dim, faces, m=dim, scale=max(L, H))


def _domain_rod(L: float) -> _Domain:
    return _Domain(1, [(1, "plane", 0, 0.0, -1), (2, "plane", 0, L, +1)], m=1, scale=L)


# --------------------------------------------------------------------------------------------
# Shared helpers
# --------------------------------------------------------------------------------------------


def local_spacing(points) -> np.ndarray:
    """Distance from each particle to its nearest other particle.

    Args:
        points: ``[N, dim]`` coordinates.

    Returns:
        ``[N]`` nearest-neighbour distances (the ``h_i`` that scales the jitter).
    """
    p = np.asarray(points, dtype=np.float64)
    d, _ = cKDTree(p).query(p, k=2)
    return d[:, 1]


def boundary_distance(scene: str, points, **geometry) -> np.ndarray:
    """Distance from each point to the boundary of a scene's domain (> 0 inside, < 0 outside).

    Args:
        scene: one of ``"kirsch"`` (geometry ``a``), ``"lame_sphere"`` (``ri``, ``ro``),
            ``"bar"`` (``dim``, ``L``, ``H``), ``"annulus"`` (``ri``, ``ro``), ``"rod"`` (``L``).
        points: ``[N, dim]`` coordinates.
        **geometry: the scene's geometry arguments, defaults as in the layout functions.

    Returns:
        ``[N]`` signed distances.
    """
    builders = {
        "kirsch": lambda a=0.2: _domain_kirsch(a),
        "lame_sphere": lambda ri=1.0, ro=2.0: _domain_sphere(ri, ro),
        "bar": lambda dim=2, L=1.0, H=0.2: _domain_bar(dim, L, H),
        "annulus": lambda ri=1.0, ro=2.0: _domain_annulus(ri, ro),
        "rod": lambda L=1.0: _domain_rod(L),
    }
    if scene not in builders:
        raise ValueError(
            f"boundary_distance: unknown scene={scene!r}; choose one of {sorted(builders)}."
        )
    return builders[scene](**geometry).wall_distance(np.asarray(points, dtype=np.float64))


def _check_args(func: str, n, layout, layouts, jitter, n_min: dict):
    """Validate the common arguments; return ``(n, layout, jitter)``."""
    if layout is None:
        layout = layouts[0]
    if not isinstance(layout, str) or layout not in layouts:
        raise ValueError(
            f"{func}: unknown layout={layout!r}; choose one of {list(layouts)}, or None for the "
            f"default {layouts[0]!r}."
        )
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
        if isinstance(n, (float, np.floating)) and float(n).is_integer():
            n = int(n)
        else:
            raise ValueError(f"{func}: n={n!r} must be an integer (the target particle count).")
    n = int(n)
    if n < n_min[layout]:
        raise ValueError(
            f"{func}: n={n} is too small for layout {layout!r}; use n >= {n_min[layout]}."
        )
    try:
        jitter = float(jitter)
    except (TypeError, ValueError):
        raise ValueError(f"{func}: jitter={jitter!r} must be a number in [0, 0.45).") from None
    if not (0.0 <= jitter < _JITTER_MAX):
        raise ValueError(
            f"{func}: jitter={jitter!r} is outside [0, {_JITTER_MAX}); it is the offset "
            f"amplitude as a fraction of the local spacing: use 0 for the regular layout, or "
            f"e.g. 0.1-0.3."
        )
    return n, layout, jitter


def _check_positive(func: str, **values):
    for name, v in values.items():
        if not (isinstance(v, (int, float, np.integer, np.floating)) and np.isfinite(v) and v > 0):
            raise ValueError(f"{func}: {name}={v!r} must be a positive finite number.")


def _closest(candidates, n: int):
    """Pick, among ``(count, payload)`` pairs, the one whose count is closest to n."""
    return min(candidates, key=lambda c: (abs(c[0] - n), c[0]))[1]


def _jitter(p, interior, domain: _Domain, jitter: float, seed):
    """Displace the interior particles (see the module docstring for the rule)."""
    if jitter == 0.0 or not interior.any():
        return p
    rng = np.random.default_rng(seed)
    h = local_spacing(p)
    idx = np.flatnonzero(interior)
    dim = p.shape[1]
    off = np.zeros_like(p)
    off[idx] = rng.uniform(-1.0, 1.0, size=(idx.size, dim)) * (jitter * h[idx, None])
    wall0 = domain.wall_distance(p)
    wall_min = np.minimum(_WALL_FRACTION * h, wall0)
    k = min(2 * dim + 3, p.shape[0])
    for _ in range(60):
        q = p + off
        bad = np.zeros(p.shape[0], dtype=bool)
        bad[idx] = domain.wall_distance(q[idx]) < wall_min[idx]
        d, nb = cKDTree(q).query(q, k=k)
        thr = _SEP_FRACTION * np.maximum(h[:, None], h[nb[:, 1:]])
        close = d[:, 1:] < thr
        rows, cols = np.nonzero(close)
        bad[rows] = True
        bad[nb[:, 1:][rows, cols]] = True
        bad &= interior
        if not bad.any():
            return q
        off[bad] *= 0.5
    off[bad] = 0.0  # practically unreachable: fall back to the unjittered position
    return p + off


def _finish(points, domain: _Domain, jitter: float, seed):
    p, tags, normals = domain.classify(points)
    p = _jitter(p, tags[:, 0] == 0, domain, jitter, seed)
    return p, tags, normals


def _arc(radius: float, m: int, theta0: float = 0.0, theta1: float = _HALF_PI) -> np.ndarray:
    """``m`` points on a circular arc, endpoints included, ``[m, 2]``."""
    t = np.linspace(theta0, theta1, m)
    return radius * np.stack([np.cos(t), np.sin(t)], axis=1)


def _grid(axes) -> np.ndarray:
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in mesh], axis=1)


# --------------------------------------------------------------------------------------------
# kirsch
# --------------------------------------------------------------------------------------------

_KIRSCH_LAYOUTS = ("ogrid", "polar", "cartesian")


def _kirsch_ogrid_points(
    n: int, a: float, grading: float, beta: float = 1.5, exponent: float = 1.0
):
    # Radial spacing h(r) = c r^exponent, with the first step at the hole a d(theta) / beta
    # (cells near-square for beta = 1): n_r - 1 = int_a^1 dr / h(r).
    e = 1.0 - exponent
    span = math.log(1.0 / a) if abs(e) < 1e-12 else (a**-e - 1.0) / e
    cands = []
    nt = 3
    while True:
        nr = max(3, int(round(beta * span * (nt - 1) / _HALF_PI)) + 1)
        cands.append((nt * nr, (nt, nr)))
        if nt * nr > 2 * n:
            break
        nt += 2  # odd, so that theta = pi/4 (the ray to the corner (1, 1)) is a ray
    nt, nr = _closest(cands, n)
    theta = np.linspace(0.0, _HALF_PI, nt)
    theta[(nt - 1) // 2] = 0.25 * np.pi
    theta[-1] = _HALF_PI
    t = np.arange(nr) / (nr - 1)
    # r_j on the ray theta = 0 from equal steps of int dr / h(r), ends a and 1 exact.
    if abs(e) < 1e-12:
        q = (1.0 / a) ** (1.0 / (nr - 1))
        j = np.arange(nr)
        s_r = (q**j - 1.0) / (q ** (nr - 1) - 1.0)
    else:
        s_r = ((a**e + (1.0 - a**e) * t) ** (1.0 / e) - a) / (1.0 - a)
    s = grading * s_r + (1.0 - grading) * t
    s[0], s[-1] = 0.0, 1.0
    R = 1.0 / np.maximum(np.cos(theta), np.sin(theta))
    r = a + (R[:, None] - a) * s[None, :]  # [nt, nr]
    pts = np.stack([r * np.cos(theta)[:, None], r * np.sin(theta)[:, None]], axis=-1)
    return pts.reshape(-1, 2)


def _kirsch_polar_points_h(M: int, a: float, ring_extent: float):
    h = 1.0 / M
    r_max = min(ring_extent * a, a + 0.5 * (1.0 - a))
    K = max(1, int(math.floor((r_max - a) / h + 1e-9)))
    rings = []
    for k in range(K + 1):
        rk = a + k * h
        m = max(2, int(round(rk * _HALF_PI / h)) + 1)
        rings.append(_arc(rk, m))
    r_last = a + K * h
    g = _grid([np.linspace(0.0, 1.0, M + 1)] * 2)
    keep = np.hypot(g[:, 0], g[:, 1]) > r_last + 0.75 * h
    return np.concatenate(rings + [g[keep]], axis=0)


def _kirsch_polar_points(n: int, a: float, ring_extent: float):
    area = 1.0 - 0.25 * np.pi * a * a
    M0 = max(4, int(round(math.sqrt(n / area))) - 1)
    cands = []
    for M in range(max(4, M0 - 4), M0 + 5):
        pts = _kirsch_polar_points_h(M, a, ring_extent)
        cands.append((pts.shape[0], pts))
    return _closest(cands, n)


def _kirsch_cartesian_points(n: int, a: float):
    area = 1.0 - 0.25 * np.pi * a * a
    M0 = max(4, int(round(math.sqrt(n / area))) - 1)
    cands = []
    for M in range(max(4, M0 - 4), M0 + 5):
        h = 1.0 / M
        g = _grid([np.linspace(0.0, 1.0, M + 1)] * 2)
        g = g[np.hypot(g[:, 0], g[:, 1]) >= a + 0.35 * h]
        m = max(2, int(round(a * _HALF_PI / h)) + 1)
        pts = np.concatenate([_arc(a, m), g], axis=0)
        cands.append((pts.shape[0], pts))
    return _closest(cands, n)


def kirsch_layout(
    n: int = 4000,
    layout: str | None = None,
    jitter: float = 0.0,
    seed=0,
    a: float = 0.2,
    grading: float = 1.0,
    ring_extent: float = 2.5,
    radial_refinement: float = 1.5,
    radial_exponent: float = 1.0,
):
    """Particles for the Kirsch plate: the quarter plate ``[0, 1]^2`` minus the disc ``r < a``.

    Tags: 1 = hole arc ``r = a`` (normal ``-x/r``), 2 = edge ``x = 0`` (normal (-1, 0)),
    3 = edge ``y = 0`` (normal (0, -1)), 4 = edge ``x = 1`` (normal (1, 0)), 5 = edge ``y = 1``
    (normal (0, 1)). Corners: (0, a) -> (1, 2); (a, 0) -> (1, 3); (1, 0) -> (3, 4);
    (1, 1) -> (4, 5); (0, 1) -> (2, 5).

    Layouts:
        ``"ogrid"`` (the default): a structured O-grid following both the hole and the square.
            ``n_theta`` (odd) rays at uniform angles in ``[0, pi/2]``, ends included, so that
            ``theta = pi/4`` runs to the corner (1, 1); along each ray
            ``r = a + (R(theta) - a) s_j`` with ``R(theta) = 1 / max(cos, sin)`` the distance to
            the square. ``s_j`` is geometric, with ratio ``q = (1/a)^(1/(n_r - 1))``, and
            ``n_r - 1 = ln(1/a) / d(theta)``, so that the cells are close to square: radial
            spacing ``~ a d(theta)`` at the hole, growing like ``r`` outward. It is graded like
            a good FEM mesh refined towards the hole (smallest spacing ``~ a d(theta)``, largest
            ``~ 2 d(theta)`` near (1, 1)), and its stencils are locally regular, which is why
            it is the default. ``N = n_theta * n_r`` exactly.
        ``"polar"``: uniform spacing ``h = 1/M`` everywhere: circular rings ``r = a + k h``
            from the hole out to ``r ~ ring_extent * a`` (each with ``~ r (pi/2) / h + 1``
            points, ends on the two axes), then the Cartesian grid of spacing ``h`` beyond
            ``r_last + 0.75 h``.
        ``"cartesian"``: the Cartesian grid of spacing ``h = 1/M`` with the points inside
            ``r < a + 0.35 h`` removed (0.35 rather than 0.3 so that the smallest distance stays
            above 0.3 h), plus ``~ a (pi/2) / h + 1`` points on the hole arc. METHOD.md reports
            erratic SIF values for it; it is kept for comparison.

    Args:
        n: target particle count; the result is within a few percent of it.
        layout: ``"ogrid"``, ``"polar"`` or ``"cartesian"``; None means ``"ogrid"``.
        jitter: interior offset amplitude, a fraction in ``[0, 0.45)`` of the local spacing
            (boundary particles do not move; see the module docstring).
        seed: seed for ``np.random.default_rng``.
        a: hole radius, in ``(0, 0.9]``.
        grading: ``"ogrid"`` only, in ``[0, 1]``: the radial distribution is
            ``grading * geometric + (1 - grading) * uniform`` (same counts). 1 gives near-square
            cells everywhere; 0 gives uniform radial spacing (cells near the hole stretched
            radially).
        radial_refinement: ``"ogrid"`` only: radial spacing = tangential spacing / this
            factor, at the same N. 1.5 (default) puts more, thinner layers at the hole, where
            the one-sided Navier rows of the first interior layers dominate the error; with
            k = 21 and kernel weights it cut the N = 16k SIF error from 1.8e-3 (factor 1) to
            7.7e-4. Do not combine factors > 1 with k = 13 (worse; 2 gives singular stencils).
        radial_exponent: ``"ogrid"`` only, in ``[0, 2]``: radial spacing grows like
            ``r^radial_exponent`` from the hole (1, the default: geometric, cells of one
            shape everywhere; 0: uniform; above 1: coarser far from the hole, finer near it at
            the same N). The first radial step at the hole stays ``a d(theta) /
            radial_refinement``.
        ring_extent: ``"polar"`` only: rings run out to about ``ring_extent * a`` (capped at
            halfway between the hole and the square).

    Returns:
        ``(points [N, 2], tags [N, 2], normals [N, 2, 2])``.

    Raises:
        ValueError: for an unknown layout, an n too small, a jitter outside ``[0, 0.45)`` or
            bad geometry arguments.
    """
    func = "kirsch_layout"
    n, layout, jitter = _check_args(
        func, n, layout, _KIRSCH_LAYOUTS, jitter, {"ogrid": 50, "polar": 50, "cartesian": 50}
    )
    _check_positive(func, a=a)
    if a > 0.9:
        raise ValueError(f"{func}: a={a!r} must be in (0, 0.9] (the hole must fit the plate).")
    if not (0.0 <= grading <= 1.0):
        raise ValueError(f"{func}: grading={grading!r} must be in [0, 1] (1 = geometric).")
    if not (0.0 <= radial_exponent <= 2.0):
        raise ValueError(
            f"{func}: radial_exponent={radial_exponent!r} must be in [0, 2] (1 = geometric, "
            f"0 = uniform radial spacing)."
        )
    if not (ring_extent >= 1.0):
        raise ValueError(f"{func}: ring_extent={ring_extent!r} must be >= 1.")
    if layout == "ogrid":
        pts = _kirsch_ogrid_points(
            n, a, float(grading), float(radial_refinement), float(radial_exponent)
        )
    elif layout == "polar":
        pts = _kirsch_polar_points(n, a, float(ring_extent))
    else:
        pts = _kirsch_cartesian_points(n, a)
    return _finish(pts, _domain_kirsch(a), jitter, seed)


# --------------------------------------------------------------------------------------------
# lame_sphere
# --------------------------------------------------------------------------------------------

_SPHERE_LAYOUTS = ("shells", "graded", "cubesphere")


def _octant_pattern(K: int) -> np.ndarray:
    """Unit vectors on the octant of the sphere: rings of constant polar angle.

    ``phi_k = k (pi/2) / K``; k = 0 is the pole (0, 0, 1); ring k > 0 has
    ``max(2, round(K sin(phi_k)) + 1)`` points at uniform azimuths in ``[0, pi/2]``, ends
    included (on the planes y = 0 and x = 0); ring K is the equator (plane z = 0).
    """
    out = [np.array([[0.0, 0.0, 1.0]])]
    for k in range(1, K + 1):
        phi = _HALF_PI if k == K else k * _HALF_PI / K
        m = max(2, int(round(K * math.sin(phi))) + 1)
        th = np.linspace(0.0, _HALF_PI, m)
        sp = math.sin(phi)
        out.append(np.stack([sp * np.cos(th), sp * np.sin(th), np.full(m, math.cos(phi))], 1))
    return np.concatenate(out, axis=0)


def _cubesphere_pattern(M: int) -> np.ndarray:
    """Unit vectors on the octant of the sphere: an equiangular cube-sphere.

    The octant of the cube surface ``max(x, y, z) = 1`` is three ``M x M`` patches
    (``z = 1``, ``x = 1``, ``y = 1``), each with the tangents ``tan(i (pi/4)/M)``,
    ``i = 0..M``, of equally spaced angles as its two coordinates; the points are projected
    onto the unit sphere and the shared seams kept once: ``3 M^2 + 3 M + 1`` points. Points
    with a zero coordinate lie exactly on the symmetry planes, and every grid line is a
    smooth curve within a patch, so stencils are locally regular.
    """
    t = np.tan(np.linspace(0.0, 0.25 * np.pi, M + 1))
    t[0], t[-1] = 0.0, 1.0
    a, b = (g.ravel() for g in np.meshgrid(t, t, indexing="ij"))
    one = np.ones_like(a)
    p = np.concatenate(
        [np.stack([a, b, one], 1), np.stack([one, a, b], 1), np.stack([b, one, a], 1)]
    )
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    _, first = np.unique(np.round(p * 1e12).astype(np.int64), axis=0, return_index=True)
    return p[np.sort(first)]


def lame_sphere_layout(
    n: int = 20000,
    layout: str | None = None,
    jitter: float = 0.0,
    seed=0,
    ri: float = 1.0,
    ro: float = 2.0,
    radial_refinement: float = 1.0,
):
    """Particles for the Lame sphere: the octant of the hollow sphere ``ri <= r <= ro``.

    Tags: 1 = inner sphere ``r = ri`` (normal ``-x/r``), 2 = outer sphere ``r = ro`` (normal
    ``x/r``), 3 = plane ``x = 0`` (normal (-1, 0, 0)), 4 = plane ``y = 0`` (0, -1, 0),
    5 = plane ``z = 0`` (0, 0, -1). Edges carry two tags and the six corners three, e.g. the
    pole of the inner sphere (0, 0, ri) has tags (1, 3, 4).

    Layouts:
        ``"shells"`` (the default): ``n_r`` spherical shells at uniform radii (spacing
            ``h = (ro - ri)/(n_r - 1)``). Every shell carries the same angular pattern: rings of
            constant polar angle ``phi_k = k (pi/2)/K`` (k = 0 is the single pole point on the z
            axis), ring k with ``~ K sin(phi_k) + 1`` points at uniform azimuths whose ends lie
            on the planes y = 0 and x = 0, the last ring on z = 0. ``K`` makes the tangential
            spacing equal to ``h`` at mid-radius (so ``2h/3`` on the inner shell, ``4h/3`` on
            the outer one). Particles line up radially, which keeps stencils nearly symmetric;
            that and its uniform radial resolution make it the default.
        ``"graded"``: the same angular pattern on geometric radii ``r_j = ri q^j``, with
            ``K`` chosen so that ``d(phi) = ln q``: cells are near cubes at every radius and
            spacing grows like ``r`` (denser near the inner, loaded, surface).
        ``"cubesphere"``: an equiangular cube-sphere pattern (three ``M x M`` patches of the
            cube octant projected onto the sphere, ``3 M^2 + 3 M + 1`` directions, see
            ``_cubesphere_pattern``) on geometric radii ``r_j = ri (ro/ri)^(j/(n_r - 1))``
            with ``ln(r_{j+1}/r_j) ~ (pi/4)/(M * radial_refinement)``: near-cube cells at
            every radius, and a logically structured, smoothly varying grid within each
            patch, with boundary particles exactly on the spheres and the symmetry planes.
            The default of ``mf.scenes.lame_sphere`` (with k = 60 and kernel weights it
            converges, at fitted order 1.6 over 1.7k-101k particles and not monotonically,
            where the ring patterns stall; benchmarks/README.md).

    Args:
        n: target particle count; the result is within a few percent of it.
        layout: ``"shells"``, ``"graded"`` or ``"cubesphere"``; None means ``"shells"``.
        jitter: interior offset amplitude, a fraction in ``[0, 0.45)`` of the local spacing
            (boundary particles do not move).
        seed: seed for ``np.random.default_rng``.
        ri: inner radius.
        ro: outer radius, > ri.
        radial_refinement: ``"cubesphere"`` only: radial spacing = angular spacing / this
            factor (ignored by the other layouts).

    Returns:
        ``(points [N, 3], tags [N, 3], normals [N, 3, 3])``.

    Raises:
        ValueError: for an unknown layout, an n too small, a jitter outside ``[0, 0.45)`` or
            bad radii.
    """
    func = "lame_sphere_layout"
    n, layout, jitter = _check_args(
        func, n, layout, _SPHERE_LAYOUTS, jitter, {"shells": 60, "graded": 60, "cubesphere": 60}
    )
    _check_positive(func, ri=ri, ro=ro)
    if not ro > ri:
        raise ValueError(f"{func}: ro={ro!r} must exceed ri={ri!r}.")
    _check_positive(func, radial_refinement=radial_refinement)
    if layout == "cubesphere":
        cands = []
        M = 1
        while True:
            lq = 0.25 * np.pi / M / float(radial_refinement)
            nr = max(3, int(round(math.log(ro / ri) / lq)) + 1)
            count = nr * (3 * M * M + 3 * M + 1)
            cands.append((count, (nr, M)))
            if count > 2 * n:
                break
            M += 1
        nr, M = _closest(cands, n)
        radii = ri * (ro / ri) ** (np.arange(nr) / (nr - 1))
        radii[0], radii[-1] = ri, ro
        u = _cubesphere_pattern(M)
        pts = (radii[:, None, None] * u[None, :, :]).reshape(-1, 3)
        return _finish(pts, _domain_sphere(ri, ro), jitter, seed)
    cands = []
    nr = 3
    while True:
        if layout == "shells":
            h = (ro - ri) / (nr - 1)
            K = max(2, int(round(_HALF_PI * 0.5 * (ri + ro) / h)))
            radii = ri + (ro - ri) * np.arange(nr) / (nr - 1)
        else:
            lq = math.log(ro / ri) / (nr - 1)
            K = max(2, int(round(_HALF_PI / lq)))
            radii = ri * np.exp(lq * np.arange(nr))
        radii[0], radii[-1] = ri, ro
        count = nr * _octant_pattern(K).shape[0]
        cands.append((count, (radii, K)))
        if count > 2 * n:
            break
        nr += 1
    radii, K = _closest(cands, n)
    u = _octant_pattern(K)
    pts = (radii[:, None, None] * u[None, :, :]).reshape(-1, 3)
    return _finish(pts, _domain_sphere(ri, ro), jitter, seed)


# --------------------------------------------------------------------------------------------
# impulse_bar / impulse_bar_3d
# --------------------------------------------------------------------------------------------


def bar_layout(
    n: int = 2000,
    dim: int = 2,
    layout: str | None = None,
    jitter: float = 0.0,
    seed=0,
    L: float = 1.0,
    H: float = 0.2,
):
    """Particles for the impulse bar: ``[0, L] x [0, H]`` (dim 2) or ``[0, L] x [0, H]^2`` (dim 3).

    Tags: 1 = ``x = 0`` (normal (-1, 0[, 0])), 2 = every side face ``y = 0``, ``y = H`` (and in
    3D ``z = 0``, ``z = H``), each with its own outward normal, 3 = ``x = L`` (normal
    (1, 0[, 0])). Corners carry two tags in 2D, e.g. (0, 0) -> (1, 2); in 3D a side edge
    carries tag 2 twice (two slots, two normals) and a corner three tags, e.g. (0, 0, 0) ->
    (1, 2, 2).

    Layouts:
        ``"grid"`` (the only one, the default): the regular grid with ``n_y = n_z`` points
            across, spacing ``h = H/(n_y - 1)``, and ``n_x = round(L/h) + 1`` points along
            (so ``h_x = L/(n_x - 1)``, equal to ``h`` whenever ``L/h`` is an integer, as for
            the defaults). The regular 8/26-neighbour grid gives the most symmetric stencils.

    Args:
        n: target particle count; ``n_y`` is chosen to bring the count closest to it.
        dim: 2 (impulse_bar) or 3 (impulse_bar_3d).
        layout: ``"grid"``, or None for it.
        jitter: interior offset amplitude, a fraction in ``[0, 0.45)`` of the spacing
            (boundary particles do not move).
        seed: seed for ``np.random.default_rng``.
        L: bar length.
        H: bar height (and depth in 3D).

    Returns:
        ``(points [N, dim], tags [N, dim], normals [N, dim, dim])``.

    Raises:
        ValueError: for an unknown layout or dim, an n too small, a jitter outside
            ``[0, 0.45)`` or bad lengths.
    """
    func = "bar_layout"
    if dim not in (2, 3):
        raise ValueError(f"bar_layout: dim={dim!r} must be 2 (impulse_bar) or 3 (impulse_bar_3d).")
    _check_positive(func, L=L, H=H)
    nmin = 3 * (int(round(2 * L / H)) + 1) * (3 if dim == 3 else 1)
    n, layout, jitter = _check_args(func, n, layout, ("grid",), jitter, {"grid": nmin})
    cands = []
    ny = 3
    while True:
        h = H / (ny - 1)
        nx = max(3, int(round(L / h)) + 1)
        count = nx * ny ** (dim - 1)
        cands.append((count, (nx, ny)))
        if count > 2 * n:
            break
        ny += 1
    nx, ny = _closest(cands, n)
    axes = [np.linspace(0.0, L, nx)] + [np.linspace(0.0, H, ny)] * (dim - 1)
    return _finish(_grid(axes), _domain_bar(dim, L, H), jitter, seed)


# --------------------------------------------------------------------------------------------
# annulus
# --------------------------------------------------------------------------------------------

_ANNULUS_LAYOUTS = ("polar", "structured")


def annulus_layout(
    n: int = 4000,
    layout: str | None = None,
    jitter: float = 0.0,
    seed=0,
    ri: float = 1.0,
    ro: float = 2.0,
):
    """Particles for the quarter annulus ``ri <= r <= ro``, ``x, y >= 0``.

    Tags: 1 = ``r = ri`` (normal ``-x/r``), 2 = ``r = ro`` (normal ``x/r``), 3 = ``x = 0``
    (normal (-1, 0)), 4 = ``y = 0`` (normal (0, -1)). Corners: (0, ri) -> (1, 3);
    (ri, 0) -> (1, 4); (0, ro) -> (2, 3); (ro, 0) -> (2, 4).

    Layouts:
        ``"polar"`` (the default): ``n_r`` rings at uniform radii (spacing
            ``h = (ro - ri)/(n_r - 1)``), ring j with ``round(r_j (pi/2)/h) + 1`` points at
            uniform angles, endpoints on the two straight edges: spacing ``~ h`` everywhere
            (points per ring proportional to r), so resolution is uniform.
        ``"structured"``: the same rings, each with the same number of points (chosen so the
            tangential spacing is ``h`` at mid-radius): particles line up on rays, a
            structured polar grid.

    Args:
        n: target particle count; the result is within a few percent of it.
        layout: ``"polar"`` or ``"structured"``; None means ``"polar"``.
        jitter: interior offset amplitude, a fraction in ``[0, 0.45)`` of the local spacing
            (boundary particles do not move).
        seed: seed for ``np.random.default_rng``.
        ri: inner radius.
        ro: outer radius, > ri.

    Returns:
        ``(points [N, 2], tags [N, 2], normals [N, 2, 2])``.

    Raises:
        ValueError: for an unknown layout, an n too small, a jitter outside ``[0, 0.45)`` or
            bad radii.
    """
    func = "annulus_layout"
    n, layout, jitter = _check_args(
        func, n, layout, _ANNULUS_LAYOUTS, jitter, {"polar": 20, "structured": 20}
    )
    _check_positive(func, ri=ri, ro=ro)
    if not ro > ri:
        raise ValueError(f"{func}: ro={ro!r} must exceed ri={ri!r}.")

    def build(nr):
        h = (ro - ri) / (nr - 1)
        radii = ri + (ro - ri) * np.arange(nr) / (nr - 1)
        radii[-1] = ro
        if layout == "polar":
            counts = [max(2, int(round(r * _HALF_PI / h)) + 1) for r in radii]
        else:
            counts = [max(2, int(round(0.5 * (ri + ro) * _HALF_PI / h)) + 1)] * nr
        return radii, counts

    cands = []
    nr = 3
    while True:
        radii, counts = build(nr)
        cands.append((sum(counts), nr))
        if sum(counts) > 2 * n:
            break
        nr += 1
    radii, counts = build(_closest(cands, n))
    pts = np.concatenate([_arc(r, m) for r, m in zip(radii, counts)], axis=0)
    return _finish(pts, _domain_annulus(ri, ro), jitter, seed)


# --------------------------------------------------------------------------------------------
# rod_1d
# --------------------------------------------------------------------------------------------

_ROD_LAYOUTS = ("uniform", "chebyshev")


def rod_layout(
    n: int = 200, layout: str | None = None, jitter: float = 0.0, seed=0, L: float = 1.0
):
    """Particles for the 1D rod ``[0, L]``.

    Tags: 1 = ``x = 0`` (normal (-1,)), 2 = ``x = L`` (normal (+1,)); ``m = 1``.

    Layouts:
        ``"uniform"`` (the default): ``n`` equally spaced points, ends included; the symmetric
            stencils of a uniform grid are the reference case.
        ``"chebyshev"``: ``x_i = L (1 - cos(pi i/(n - 1)))/2``, denser at the ends.

    Args:
        n: particle count (exact).
        layout: ``"uniform"`` or ``"chebyshev"``; None means ``"uniform"``.
        jitter: interior offset amplitude, a fraction in ``[0, 0.45)`` of the local spacing
            (the two end particles do not move).
        seed: seed for ``np.random.default_rng``.
        L: rod length.

    Returns:
        ``(points [N, 1], tags [N, 1], normals [N, 1, 1])``.

    Raises:
        ValueError: for an unknown layout, n < 5, or a jitter outside ``[0, 0.45)``.
    """
    func = "rod_layout"
    n, layout, jitter = _check_args(
        func, n, layout, _ROD_LAYOUTS, jitter, {"uniform": 5, "chebyshev": 5}
    )
    _check_positive(func, L=L)
    if layout == "uniform":
        x = np.linspace(0.0, L, n)
    else:
        x = 0.5 * L * (1.0 - np.cos(np.pi * np.arange(n) / (n - 1)))
    x[0], x[-1] = 0.0, L
    return _finish(x[:, None], _domain_rod(L), jitter, seed)
