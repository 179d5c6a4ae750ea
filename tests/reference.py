"""An independent reference for the safety-factor LP: the README's model conventions in NumPy,
solved
one problem at a time by ``scipy.optimize.linprog(method="highs")``. Shared by the tests."""

import numpy as np
from scipy.optimize import linprog

# HiGHS's own accuracy (its default feasibility/optimality tolerances are 1e-7).
HIGHS_TOL = 1e-9


def reference_generators(points, normals, mu, edges, torsion):
    """(6, C*K) generators of one contact set, contact-major columns (README's model section)."""
    cols = []
    for p, n, m_c, g in zip(
        points, normals, mu, torsion if torsion is not None else [None] * len(points)
    ):
        e = np.zeros(3)
        e[int(np.argmin(np.abs(n)))] = 1.0
        t1 = np.cross(n, e)
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(n, t1)
        for j in range(edges):
            ang = 2 * np.pi * j / edges
            d = n + m_c * (np.cos(ang) * t1 + np.sin(ang) * t2)
            cols.append(np.concatenate([d, np.cross(p, d)]))
        if g is not None:
            cols.append(np.concatenate([n, np.cross(p, n) + g * n]))
            cols.append(np.concatenate([n, np.cross(p, n) - g * n]))
    return np.array(cols).T


def reference_safety_factor(
    points, normals, wrench, mu, fmax, edges, torsion, s_max, H=None, h=None, tol=HIGHS_TOL
):
    """s* of one LP by HiGHS; variables [lam (n), s]. ``tol``: HiGHS's primal and dual feasibility
    tolerances (``None``: HiGHS's defaults)."""
    C = len(points)
    G = reference_generators(points, normals, mu, edges, torsion)
    n = G.shape[1]
    K = n // C
    c = np.zeros(n + 1)
    c[-1] = -1.0
    A_eq = np.hstack([G, wrench[:, None]])
    budget = np.zeros((C, n + 1))
    for i in range(C):
        budget[i, i * K : (i + 1) * K] = 1.0
    A_ub, b_ub = budget, np.asarray(fmax, float)
    if H is not None and len(h):
        A_ub = np.vstack([A_ub, np.hstack([H, np.zeros((len(h), 1))])])
        b_ub = np.concatenate([b_ub, h])
    res = linprog(
        c,
        A_ub=A_ub,
        b_ub=b_ub,
        A_eq=A_eq,
        b_eq=np.zeros(6),
        bounds=[(0, None)] * n + [(0, s_max)],
        method="highs",
        options={}
        if tol is None
        else dict(primal_feasibility_tolerance=tol, dual_feasibility_tolerance=tol),
    )
    assert res.status == 0, res.message
    return -res.fun
