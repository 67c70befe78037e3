"""Reference FEM solution of the Kirsch plate (METHOD.md section 3, "kirsch") with scikit-fem.

Quarter plate [0,1]^2 minus the disc r < a (a = 0.2), E = 1e5, nu = 0.33, sigma0 = 100, plane
stress. The hole is traction-free, x = 0 and y = 0 are symmetry (roller) edges, and x = 1 and
y = 1 carry the exact Kirsch traction sigma_exact . n. The quantity of interest is
SIF = sigma_xx(0, a) / sigma0 (exact 3).

This module depends on numpy, scipy and scikit-fem only (no JAX): the exact Kirsch fields are
re-implemented here in numpy (the same formulas as ``mfpm_jax/scenes/_exact.py``).

Discretisation
--------------
* Mesh: a structured O-grid built here (no external mesher). Line i (i = 0..n_theta) joins
  the hole point a (cos t_i, sin t_i), t_i = (pi/2) i/n_theta, to the point at the same
  arc-length fraction i/n_theta on the outer boundary (x = 1 then y = 1; the corner (1, 1) is
  a node because n_theta is even). Along every line, n_s layers:
  - ``graded=False``: uniform spacing along the line (s_j = j/n_s), with n_s = n_theta;
  - ``graded=True``: geometric spacing, s_j = (rho^(j/n_s) - 1)/(rho - 1), rho = 1 + L_i/a
    (L_i the line length), i.e. r grows ~ a rho^(j/n_s); n_s = round(ln(5) / dtheta) so the
    elements are near-square everywhere (at the hole: a dtheta by a dtheta).
  Each quad is split into two triangles along the diagonal (i, j)-(i+1, j+1).
* Elements: P1 on the straight-sided mesh (the hole is a polygon) or P2 on an isoparametric
  quadratic mesh (``MeshTri2``): the mid-edge nodes of the hole edges are moved onto the arc
  r = a, so the hole is curved (quadratic) for P2.
* Plane-stress linear elasticity, Lame parameters with lambda* = 2 lambda mu/(lambda + 2 mu).
* BCs: roller on x = 0 (u_x = 0) and y = 0 (u_y = 0) as Dirichlet on the normal component
  only (tangential traction zero, natural); exact traction on x = 1 and y = 1 as a facet linear
  form with sigma_exact(x_q) . n at the facet quadrature points; hole natural (free).
* Solve: the fastest SPD solver that installs, on the condensed (SPD) system: PARDISO's
  Cholesky (``mtype = 2``) through the project's MKL binding (``mfpm_jax/_linsolve/_pardiso.py``,
  loaded by file so that no JAX is imported) where ``libmkl_rt`` loads, else SuperLU through
  ``spsolve(..., use_umfpack=False)`` (plain ``spsolve`` switches to UMFPACK silently when
  scikit-umfpack is importable, so its timings would depend on the environment). The
  ``solver`` field of each result names the one used; ``--solver superlu`` forces SuperLU.
* SIF: sigma_xx at the vertex (0, a), from the FE gradient evaluated *at that vertex* in every
  element adjacent to it, then averaged (unweighted). For P1 that is the average of the
  constant element stresses of the adjacent elements (nodal averaging); for P2 it is the
  vertex value of the (discontinuous) P1 stress of each adjacent element.
* displacement_l2: ||u_h - u_exact||_2 / ||u_exact||_2 over all displacement nodes (vertices,
  plus the mid-edge nodes for P2), compared directly (the symmetry edges pin the rigid motion,
  and the exact field satisfies u_x = 0 on x = 0, u_y = 0 on y = 0).

Run ``python benchmarks/fem_kirsch.py`` (full sweep, writes
``benchmarks/results/fem_kirsch.csv``) or ``--quick``.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import time
from dataclasses import replace

import numpy as np
import scipy.sparse.linalg as spla

E_DEFAULT = 1e5
NU_DEFAULT = 0.33
SIGMA0_DEFAULT = 100.0

__all__ = [
    "kirsch_stress_np",
    "kirsch_displacement_np",
    "kirsch_mesh_points",
    "solve_kirsch_fem",
]


# --------------------------------------------------------------------------------------------
# Exact solution (numpy copy of mfpm_jax/scenes/_exact.py)
# --------------------------------------------------------------------------------------------


def kirsch_stress_np(X, Y, sigma0=SIGMA0_DEFAULT, a=0.2):
    """Exact Kirsch stresses (sxx, syy, sxy) at coordinates X, Y (any broadcastable shape)."""
    X = np.asarray(X, dtype=float)
    Y = np.asarray(Y, dtype=float)
    r2 = X * X + Y * Y
    c2 = (X * X - Y * Y) / r2
    s2 = 2.0 * X * Y / r2
    c4 = c2 * c2 - s2 * s2
    s4 = 2.0 * s2 * c2
    ar2 = a * a / r2
    ar4 = ar2 * ar2
    sxx = sigma0 * (1.0 - ar2 * (1.5 * c2 + c4) + 1.5 * ar4 * c4)
    syy = sigma0 * (-ar2 * (0.5 * c2 - c4) - 1.5 * ar4 * c4)
    sxy = sigma0 * (-ar2 * (0.5 * s2 + s4) + 1.5 * ar4 * s4)
    return sxx, syy, sxy


def kirsch_displacement_np(
    X, Y, E=E_DEFAULT, nu=NU_DEFAULT, sigma0=SIGMA0_DEFAULT, a=0.2, plane="stress"
):
    """Exact Kirsch displacement (u_x, u_y); kappa = (3-nu)/(1+nu) (stress) or 3-4nu (strain)."""
    if plane == "stress":
        kappa = (3.0 - nu) / (1.0 + nu)
    elif plane == "strain":
        kappa = 3.0 - 4.0 * nu
    else:
        raise ValueError(f"plane={plane!r} must be 'stress' or 'strain'")
    mu = E / (2.0 * (1.0 + nu))
    X = np.asarray(X, dtype=float)
    Y = np.asarray(Y, dtype=float)
    r2 = X * X + Y * Y
    c3r3 = X * (X * X - 3.0 * Y * Y)
    s3r3 = Y * (3.0 * X * X - Y * Y)
    k = sigma0 * a / (8.0 * mu)
    ux = k * (
        (kappa + 1.0) * X / a
        + 2.0 * ((1.0 + kappa) * a * X / r2 + a * c3r3 / (r2 * r2))
        - 2.0 * a**3 * c3r3 / (r2 * r2 * r2)
    )
    uy = k * (
        (kappa - 3.0) * Y / a
        + 2.0 * ((1.0 - kappa) * a * Y / r2 + a * s3r3 / (r2 * r2))
        - 2.0 * a**3 * s3r3 / (r2 * r2 * r2)
    )
    return ux, uy


# --------------------------------------------------------------------------------------------
# Mesh
# --------------------------------------------------------------------------------------------


def kirsch_mesh_points(n_theta, n_s, graded=False, a=0.2):
    """Structured O-grid of the quarter plate with a hole.

    Returns ``p`` ([2, (n_theta+1)(n_s+1)], node (i, j) at column j*(n_theta+1) + i) and
    ``t`` ([3, 2 n_theta n_s]) triangles, counter-clockwise.
    """
    if n_theta % 2:
        raise ValueError("n_theta must be even (the corner (1, 1) must be a node)")
    u = np.arange(n_theta + 1) / n_theta  # arc-length fraction on both boundaries
    th = 0.5 * np.pi * u
    inner = a * np.stack([np.cos(th), np.sin(th)])  # [2, n_theta+1]
    outer = np.where(
        u <= 0.5, np.stack([np.ones_like(u), 2.0 * u]), np.stack([2.0 - 2.0 * u, np.ones_like(u)])
    )
    # exact values at the ends / corner
    inner[:, 0] = (a, 0.0)
    inner[:, -1] = (0.0, a)
    outer[:, n_theta // 2] = (1.0, 1.0)
    L = np.linalg.norm(outer - inner, axis=0)  # [n_theta+1]
    jj = np.arange(n_s + 1) / n_s
    if graded:
        rho = 1.0 + L / a
        s = (rho[None, :] ** jj[:, None] - 1.0) / (rho[None, :] - 1.0)  # [n_s+1, n_theta+1]
    else:
        s = np.broadcast_to(jj[:, None], (n_s + 1, n_theta + 1))
    P = inner[:, None, :] + s[None, :, :] * (outer - inner)[:, None, :]  # [2, n_s+1, n_theta+1]
    p = P.reshape(2, -1)
    nt1 = n_theta + 1
    I, J = np.meshgrid(np.arange(n_theta), np.arange(n_s), indexing="xy")
    n00 = (J * nt1 + I).ravel()
    n10 = n00 + 1  # i+1
    n01 = n00 + nt1  # j+1
    n11 = n01 + 1
    # (i increases counter-clockwise in theta, j outward: (i,j),(i,j+1),(i+1,j+1) is CW, so
    # order (i,j),(i+1,j+1),(i,j+1) ... check orientation numerically below.)
    t = np.hstack([np.stack([n00, n10, n11]), np.stack([n00, n11, n01])])
    # orient counter-clockwise
    d1 = p[:, t[1]] - p[:, t[0]]
    d2 = p[:, t[2]] - p[:, t[0]]
    cw = d1[0] * d2[1] - d1[1] * d2[0] < 0
    t[1, cw], t[2, cw] = t[2, cw].copy(), t[1, cw].copy()
    return p, t


def _sizes(n_target, order, graded):
    """Choose (n_theta, n_s) so that 2 (order n_theta + 1)(order n_s + 1) ~ n_target."""
    ratio = 2.0 * math.log(5.0) / math.pi if graded else 1.0  # n_s / n_theta
    nth = math.sqrt(n_target / (2.0 * order * order * ratio))
    n_theta = max(2, 2 * int(round(nth / 2.0)))
    n_s = max(1, int(round(ratio * n_theta)))
    return n_theta, n_s


# --------------------------------------------------------------------------------------------
# Solver
# --------------------------------------------------------------------------------------------


def solve_kirsch_fem(
    n_target,
    order=2,
    graded=False,
    a=0.2,
    E=E_DEFAULT,
    nu=NU_DEFAULT,
    sigma0=SIGMA0_DEFAULT,
    curved=True,
    solver="auto",
) -> dict:
    """Solve the Kirsch plate with scikit-fem P1/P2 on an O-grid of ~``n_target`` dofs.

    Args:
        n_target: target number of displacement dofs.
        order: 1 (P1, straight edges) or 2 (P2; isoparametric hole if ``curved``).
        graded: geometric radial grading towards the hole (near-square elements) instead of
            uniform radial spacing.
        a: hole radius.
        E, nu, sigma0: material and load (plane stress).
        curved: for P2, put the hole mid-edge nodes on the arc (``MeshTri2``).
        solver: ``"auto"`` (PARDISO Cholesky where it loads, else SuperLU), ``"pardiso"`` or
            ``"superlu"`` (see :func:`spd_solve`).

    Returns:
        dict with method, graded, n_dofs, n_nodes, sif, sif_error, displacement_l2, timings
        (mesh, assemble, solve, post, total; seconds), and n_theta, n_s, n_elements.
    """
    import skfem
    from skfem import (
        Basis,
        ElementTriP1,
        ElementTriP2,
        ElementVector,
        FacetBasis,
        LinearForm,
        MeshTri1,
        MeshTri2,
        asm,
    )
    from skfem.helpers import dot
    from skfem.models.elasticity import lame_parameters, linear_elasticity

    if order not in (1, 2):
        raise ValueError("order must be 1 or 2")
    t_all = time.perf_counter()

    # ---- mesh --------------------------------------------------------------------------
    t0 = time.perf_counter()
    n_theta, n_s = _sizes(n_target, order, graded)
    p, t = kirsch_mesh_points(n_theta, n_s, graded=graded, a=a)
    mesh = MeshTri1(p, t)
    if order == 2 and curved:
        mesh = MeshTri2.from_mesh(mesh)
        tol = 1e-9
        hole_f = mesh.facets_satisfying(
            lambda x: np.hypot(x[0], x[1]) < a + 1e-3 * (1.0 / n_theta), boundaries_only=True
        )
        # facets whose both vertices lie on the hole circle
        fv = mesh.facets[:, hole_f]
        rv = np.hypot(mesh.doflocs[0, fv], mesh.doflocs[1, fv])
        hole_f = hole_f[np.all(np.abs(rv - a) < tol, axis=0)]
        D = mesh.dofs.get_facet_dofs(hole_f).flatten()
        doflocs = mesh.doflocs.copy()
        doflocs[:, D] *= a / np.linalg.norm(doflocs[:, D], axis=0)
        mesh = replace(mesh, doflocs=doflocs)
    t_mesh = time.perf_counter() - t0

    # ---- assemble ----------------------------------------------------------------------
    t0 = time.perf_counter()
    elem = ElementVector(ElementTriP2() if order == 2 else ElementTriP1())
    intorder = 2 * order if order == 2 else 2
    basis = Basis(mesh, elem, intorder=intorder + (1 if order == 2 and curved else 0))
    lam, mu = lame_parameters(E, nu)
    lam_star = 2.0 * lam * mu / (lam + 2.0 * mu)
    K = asm(linear_elasticity(lam_star, mu), basis)

    eps = 1e-10
    f_x1 = mesh.facets_satisfying(lambda x: np.abs(x[0] - 1.0) < eps, boundaries_only=True)
    f_y1 = mesh.facets_satisfying(lambda x: np.abs(x[1] - 1.0) < eps, boundaries_only=True)
    f_x0 = mesh.facets_satisfying(lambda x: np.abs(x[0]) < eps, boundaries_only=True)
    f_y0 = mesh.facets_satisfying(lambda x: np.abs(x[1]) < eps, boundaries_only=True)
    outer = np.concatenate([f_x1, f_y1])
    fbasis = FacetBasis(mesh, elem, facets=outer, intorder=2 * order + 4)

    @LinearForm
    def traction(v, w):
        X, Y = w.x
        sxx, syy, sxy = kirsch_stress_np(X, Y, sigma0=sigma0, a=a)
        n = w.n
        tr = np.stack([sxx * n[0] + sxy * n[1], sxy * n[0] + syy * n[1]])
        return dot(tr, v)

    f = asm(traction, fbasis)
    D = np.unique(
        np.concatenate([basis.get_dofs(f_x0).all("u^1"), basis.get_dofs(f_y0).all("u^2")])
    )
    t_asm = time.perf_counter() - t0

    # ---- solve -------------------------------------------------------------------------
    t0 = time.perf_counter()
    u = np.zeros(basis.N)
    I = basis.complement_dofs(D)
    Kc = K[I][:, I].tocsc()
    c0 = time.process_time()
    u[I], solver_name = spd_solve(Kc, f[I], solver)
    t_solve, c_solve = time.perf_counter() - t0, time.process_time() - c0

    # ---- post --------------------------------------------------------------------------
    t0 = time.perf_counter()
    # SIF: gradient at the vertex (0, a) in every adjacent element, averaged.
    pv = mesh.doflocs[:, : mesh.t.max() + 1] if order == 2 else mesh.p
    k_node = int(np.argmin((pv[0] - 0.0) ** 2 + (pv[1] - a) ** 2))
    ref_vertices = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    sxx_vals = []
    for e_ix in np.nonzero(np.any(mesh.t == k_node, axis=0))[0]:
        loc = int(np.nonzero(mesh.t[:, e_ix] == k_node)[0][0])
        cb = Basis(
            mesh,
            elem,
            elements=np.array([e_ix]),
            quadrature=(ref_vertices[loc][:, None], np.array([0.5])),
        )
        G = cb.interpolate(u).grad[:, :, 0, 0]  # G[i, j] = du_i / dx_j
        exx, eyy = G[0, 0], G[1, 1]
        sxx_vals.append(lam_star * (exx + eyy) + 2.0 * mu * exx)
    sif = float(np.mean(sxx_vals)) / sigma0
    sif_error = abs(3.0 - sif) / 3.0
    hole_stress_max = _hole_stress_max(mesh, elem, u, pv, a, sigma0, lam_star, mu)

    # displacement error over all displacement nodes
    comp = np.zeros(basis.N, dtype=int)
    comp[basis.nodal_dofs[1]] = 1
    if basis.facet_dofs.size:
        comp[basis.facet_dofs[1]] = 1
    X, Y = basis.doflocs
    uex_x, uex_y = kirsch_displacement_np(X, Y, E=E, nu=nu, sigma0=sigma0, a=a, plane="stress")
    uex = np.where(comp == 0, uex_x, uex_y)
    disp_l2 = float(np.linalg.norm(u - uex) / np.linalg.norm(uex))
    t_post = time.perf_counter() - t0

    return {
        "method": f"fem_p{order}",
        "graded": bool(graded),
        "n_dofs": int(basis.N),
        "n_nodes": int(basis.N // 2),
        "sif": sif,
        "sif_error": float(sif_error),
        "hole_stress_max": hole_stress_max,
        "displacement_l2": disp_l2,
        "timings": {
            "mesh": t_mesh,
            "assemble": t_asm,
            "solve": t_solve,
            "cpu_solve": c_solve,
            "post": t_post,
            "total": time.perf_counter() - t_all,
        },
        "n_theta": n_theta,
        "n_s": n_s,
        "n_elements": int(mesh.t.shape[1]),
        "curved_hole": bool(order == 2 and curved),
        "solver": solver_name,
        "skfem_version": getattr(skfem, "__version__", "?"),
    }


def _hole_stress_max(mesh, elem, u, pv, a, sigma0, lam_star, mu):
    """max over the hole vertices of |sigma_tt - exact| / sigma0, MFPM's ``hole_stress_max``.

    The stress at a vertex is the average over the elements that share it of the element's
    own (discontinuous) stress there, as for the SIF point.
    """
    from skfem import Basis

    on_hole = np.abs(np.hypot(pv[0], pv[1]) - a) < 1e-9 * max(a, 1.0)
    hole = np.flatnonzero(on_hole)
    elems = np.flatnonzero(np.any(np.isin(mesh.t, hole), axis=0))
    # One quadrature point at each reference vertex: gradients at all three corners.
    ref = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    cb = Basis(mesh, elem, elements=elems, quadrature=(ref, np.full(3, 1.0 / 6.0)))
    G = cb.interpolate(u).grad  # [2 (u_i), 2 (x_j), elements, 3 corners]
    tr = G[0, 0] + G[1, 1]
    sxx = lam_star * tr + 2.0 * mu * G[0, 0]
    syy = lam_star * tr + 2.0 * mu * G[1, 1]
    sxy = mu * (G[0, 1] + G[1, 0])
    node = mesh.t[:, elems].T  # [elements, 3 corners], corner order as the reference's
    sel = on_hole[node]
    acc = np.zeros((3, len(on_hole)))
    cnt = np.zeros(len(on_hole))
    for c, v in enumerate((sxx, syy, sxy)):
        np.add.at(acc[c], node[sel], v[sel])
    np.add.at(cnt, node[sel], 1.0)
    sxx, syy, sxy = acc[:, hole] / cnt[hole]
    x, y = pv[0, hole], pv[1, hole]
    th = np.arctan2(y, x)
    c, s = np.cos(th), np.sin(th)
    ex, ey, exy = kirsch_stress_np(x, y, sigma0, a)
    stt = sxx * s**2 + syy * c**2 - 2.0 * sxy * s * c
    ett = ex * s**2 + ey * c**2 - 2.0 * exy * s * c
    return float(np.max(np.abs(stt - ett)) / sigma0)


def _pardiso_module():
    """``mfpm_jax/_linsolve/_pardiso.py`` loaded by path (it imports numpy and scipy only)."""
    import importlib.util

    path = os.path.join(
        os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
        "mfpm_jax",
        "_linsolve",
        "_pardiso.py",
    )
    spec = importlib.util.spec_from_file_location("_mfpm_fem_pardiso", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def spd_solve(K, f, solver="auto"):
    """Solve the SPD system ``K u = f``; returns ``(u, name of the solver used)``."""
    if solver in ("auto", "pardiso"):
        pardiso = _pardiso_module()
        if pardiso.available():
            fac = pardiso.PardisoFactor(K, spd=True)
            try:
                return fac.solve(f), "PARDISO Cholesky (MKL, mtype 2)"
            finally:
                fac.close()
        if solver == "pardiso":
            raise ValueError(f"--solver pardiso: {pardiso.load_error()}")
    return spla.spsolve(K.tocsc(), f, use_umfpack=False), "SuperLU (scipy spsolve)"


# --------------------------------------------------------------------------------------------
# Sweep
# --------------------------------------------------------------------------------------------

FULL_TARGETS = {
    2: [1000, 3000, 13000, 53000, 100000, 160000, 210000],
    1: [1000, 3000, 10000, 30000, 100000, 210000],
}
QUICK_TARGETS = {2: [1000, 3000, 13000], 1: [1000, 3000, 10000]}
P1_TIME_CAP_S = 30.0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes only, no CSV unless --csv")
    ap.add_argument(
        "--csv", default=None, help="CSV path (default benchmarks/results/fem_kirsch.csv)"
    )
    ap.add_argument("--solver", default="auto", choices=("auto", "pardiso", "superlu"))
    ap.add_argument(
        "--compare",
        type=int,
        default=None,
        metavar="DOFS",
        help="only time P2 graded at ~DOFS with PARDISO and SuperLU (3 runs each)",
    )
    args = ap.parse_args(argv)
    if args.compare:
        for _ in range(3):
            for s in ("pardiso", "superlu"):
                r = solve_kirsch_fem(args.compare, order=2, graded=True, solver=s)
                print(
                    f"P2 graded {r['n_dofs']} dofs, {r['solver']}: solve wall "
                    f"{r['timings']['solve']:.3f} s, CPU {r['timings']['cpu_solve']:.3f} s, "
                    f"sif_error {r['sif_error']:.3e}",
                    flush=True,
                )
        return []
    targets = QUICK_TARGETS if args.quick else FULL_TARGETS
    rows = []
    hdr = (
        f"{'method':7s} {'graded':6s} {'n_dofs':>8s} {'n_th':>5s} {'n_s':>5s} {'sif':>10s} "
        f"{'sif_error':>10s} {'hole_max':>10s} {'disp_l2':>10s} {'mesh':>7s} {'asm':>7s} "
        f"{'solve':>7s} {'total':>7s}"
    )
    print(hdr)
    for order in (1, 2):
        for graded in (False, True):
            prev = None
            for n in targets[order]:
                # P1: stop before a size expected (time ~ N^1.5) to exceed the cap
                if (
                    order == 1
                    and prev is not None
                    and prev["timings"]["total"] * (n / prev["n_dofs"]) ** 1.5 > P1_TIME_CAP_S
                ):
                    break
                r = prev = solve_kirsch_fem(n, order=order, graded=graded, solver=args.solver)
                rows.append(r)
                tm = r["timings"]
                print(
                    f"{r['method']:7s} {str(r['graded']):6s} {r['n_dofs']:8d} "
                    f"{r['n_theta']:5d} {r['n_s']:5d} {r['sif']:10.6f} {r['sif_error']:10.3e} "
                    f"{r['hole_stress_max']:10.3e} {r['displacement_l2']:10.3e} "
                    f"{tm['mesh']:7.3f} {tm['assemble']:7.3f} {tm['solve']:7.3f} "
                    f"{tm['total']:7.3f}",
                    flush=True,
                )
    path = args.csv
    if path is None and not args.quick:
        path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "fem_kirsch.csv")
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        keys = [
            "method",
            "graded",
            "n_dofs",
            "n_nodes",
            "n_theta",
            "n_s",
            "n_elements",
            "curved_hole",
            "sif",
            "sif_error",
            "hole_stress_max",
            "displacement_l2",
        ]
        tkeys = ["mesh", "assemble", "solve", "post", "total"]
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(keys + [f"t_{k}" for k in tkeys] + ["solver"])
            for r in rows:
                w.writerow(
                    [r[k] for k in keys] + [f"{r['timings'][k]:.4f}" for k in tkeys] + [r["solver"]]
                )
        print(f"wrote {path}")
    return rows


if __name__ == "__main__":
    main()
