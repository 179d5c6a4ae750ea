"""The safety-factor IPM fused into one kernel: one LP per lane, in contact-local coordinates.

:mod:`jaxforce.lp.interior_point` writes the interior-point method with arrays ``(C, K, batch)``;
XLA
compiles each iteration into ~140 fused passes that read and write the iteration state in memory,
so on a GPU it runs at the memory roof of that structure. Here
the same Mehrotra predictor-corrector is written for *one LP whose every scalar is a lane vector*
(a ``(lanes,)`` array), so that the whole solve is elementwise arithmetic over lanes:

* on a GPU it runs as one Pallas (Triton) kernel: each program loads a block of LPs, keeps their
  state on chip (registers, spilling to local memory) for every iteration, and stops as soon as
  its own block has converged;
* on a CPU the same function runs under ``jit`` over pieces of lanes (XLA fuses the elementwise
  passes over the SIMD lanes).

Structure (the README's model section). Every generator column of contact ``c`` is ``T_c phi_k``:
``phi_k`` is a constant 4-vector (normal, t1, t2, torsion coefficients: ``(1, cos, sin, 0)`` for
pyramid edge ``k``, ``(1, 0, 0, +-1)`` for the two torsion columns) and ``T_c`` is the contact's
6 x 4 map ``[n, mu t1, mu t2, 0; p x n, mu p x t1, mu p x t2, gamma n]`` (scaled as the solver
scales). So ``A x``, ``A^T y`` and the normal matrix ``sum_c T_c (Phi diag(a) Phi^T - alpha
(Phi a)(Phi a)^T) T_c^T`` need only 4 x 4 sums with constant weights per contact, and a contact's
data is its 21 nonzero entries of ``T_c`` instead of 6 K generator entries.

The algorithm, scaling, starting point, freezing, best-iterate rule and status criteria are those
of :func:`jaxforce.lp.interior_point.lp_kernel`; only the order of floating-point operations
differs, and
step lengths use one division per step (``fraction / max(-dv / v)``) instead of one per entry.
This path has no ``H`` rows and returns ``s``, status and residual (no multipliers): it serves the
stability checks, the hot loop. LPs with limits or that need multipliers use the interior-point
kernel.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

from ..contacts import tangent_basis
from . import pieces, scaling
from .types import START_T, START_X, STEP_FRACTION, tolerances

__all__ = [
    "CPU_LANES",
    "FusedOutputs",
    "GPU_LANES",
    "dual_in_original_rows",
    "lane_features",
    "n_features",
    "solve_fused",
    "solve_lanes",
]


class FusedOutputs(NamedTuple):
    """:func:`solve_fused`'s outputs: ``s``, ``status``, ``residual``, ``iterations`` with the
    batch's shape ``(...)``, and ``y (..., 6)``, the equality multipliers in the scaled LP's rows
    (see :func:`dual_in_original_rows`)."""

    s: jax.Array
    status: jax.Array
    residual: jax.Array
    iterations: jax.Array
    y: jax.Array


# --------------------------------------------------------------------------------------------
# Lane arithmetic with structural zeros: None is an exact zero that emits no operation.
# --------------------------------------------------------------------------------------------


def _dot(pairs):
    """``sum a * b`` over ``pairs``, skipping terms with a ``None`` or ``0.0`` factor and folding
    Python ``+-1.0`` into additions: the constant weights of ``phi`` cost no multiplications."""
    acc = None
    for a, b in pairs:
        if a is None or b is None:
            continue
        if isinstance(b, float):
            a, b = b, a
        if isinstance(a, float):
            if a == 0.0:
                continue
            if a == -1.0:
                acc = -b if acc is None else acc - b
                continue
            term = b if a == 1.0 else a * b
        else:
            term = a * b
        acc = term if acc is None else acc + term
    return acc


def _maximum_all(values):
    """Elementwise maximum of a list of lanes, as a balanced tree (short dependency chains)."""
    values = list(values)
    while len(values) > 1:
        values = [
            jnp.maximum(values[i], values[i + 1]) if i + 1 < len(values) else values[i]
            for i in range(0, len(values), 2)
        ]
    return values[0]


def _sum_all(values):
    values = list(values)
    while len(values) > 1:
        values = [
            values[i] + values[i + 1] if i + 1 < len(values) else values[i]
            for i in range(0, len(values), 2)
        ]
    return values[0]


def _phi(edges, soft):
    """Local coefficients ``phi_k`` (normal, t1, t2[, torsion]) of every generator column."""

    def clean(c):  # cos(pi / 2) is 6e-17, not 0: make structural zeros and units exact
        for exact in (0.0, 1.0, -1.0):
            if abs(c - exact) < 1e-15:
                return exact
        return float(c)

    cols = []
    for k in range(edges):
        angle = 2.0 * math.pi * k / edges
        cols.append(
            (1.0, clean(math.cos(angle)), clean(math.sin(angle))) + ((0.0,) if soft else ())
        )
    if soft:
        cols += [(1.0, 0.0, 0.0, 1.0), (1.0, 0.0, 0.0, -1.0)]
    return cols


# --------------------------------------------------------------------------------------------
# Inputs: the scaled LP, one feature row per lane.
# --------------------------------------------------------------------------------------------


def n_features(C, soft):
    """Rows of :func:`lane_features`: per contact 18 (+3 torsion) entries of ``T_c``, then
    ``v (6)``, the bound ``T``, ``rho`` and ``|v|``."""
    return C * (18 + (3 if soft else 0)) + 9


def lane_features(points, normals, wrench, mu, fmax, torsion, s_max, *, edges, soft):
    """The scaled LP of every problem as feature rows ``(F, n)``, F = :func:`n_features`.

    Arguments as the solver's kernel (batch-leading, broadcasting); the batch is flattened. The
    scaling is the solver's (:mod:`jaxforce.lp.scaling`), so ``s`` and the
    residuals mean the same thing on both paths.
    """
    C = points.shape[-2]
    lead = jnp.broadcast_shapes(
        points.shape[:-2], normals.shape[:-2], mu.shape[:-1], fmax.shape[:-1], torsion.shape[:-1]
    )
    points, normals = (jnp.broadcast_to(a, lead + (C, 3)) for a in (points, normals))
    mu, fmax, torsion = (jnp.broadcast_to(a, lead + (C,)) for a in (mu, fmax, torsion))
    _, _, F, length, rho, v, bound = scaling.scale_lp(
        points, normals, wrench, mu, fmax, torsion, s_max, edges=edges, soft=soft
    )

    t1, t2 = tangent_basis(normals)
    share = (fmax / F[..., None])[..., None]  # (.., C, 1)
    inv_length = (1.0 / length)[..., None, None]
    cols = [share * normals, share * mu[..., None] * t1, share * mu[..., None] * t2]
    rows = []
    for d in cols:  # force part, then torque part p x d / length
        rows.append(d)
        rows.append(jnp.cross(points, d) * inv_length)
    per_contact = [
        jnp.concatenate(rows[2 * j : 2 * j + 2], axis=-1) for j in range(3)
    ]  # 3 x (.., C, 6)
    if soft:
        per_contact.append(share * torsion[..., None] * normals * inv_length)  # torque part only
    contact_rows = jnp.concatenate(per_contact, axis=-1)  # (.., C, 18 [+ 3])

    batch = rho.shape
    v_norm = jnp.linalg.norm(v, axis=-1)
    contact_rows = jnp.broadcast_to(
        contact_rows.reshape(lead + (-1,)),
        batch + (contact_rows.shape[-2] * contact_rows.shape[-1],),
    )
    lp_rows = jnp.concatenate(
        [jnp.broadcast_to(v, batch + (6,))]
        + [jnp.broadcast_to(a, batch)[..., None] for a in (bound, rho, v_norm)],
        axis=-1,
    )
    feats = jnp.concatenate([contact_rows, lp_rows], axis=-1)
    return feats.reshape(-1, feats.shape[-1]).T, batch


def _unpack(rows, C, soft):
    """Feature rows (a list of lanes) -> per-contact columns of ``T_c`` and the LP scalars."""
    J = 4 if soft else 3
    per = 18 + (3 if soft else 0)
    T = []
    for c in range(C):
        r = rows[c * per : (c + 1) * per]
        cols = [list(r[6 * j : 6 * j + 6]) for j in range(3)]
        if soft:
            cols.append([None, None, None] + list(r[18:21]))
        T.append(cols[:J])
    base = C * per
    v = list(rows[base : base + 6])
    bound, rho, v_norm = rows[base + 6], rows[base + 7], rows[base + 8]
    return T, v, bound, rho, v_norm


# --------------------------------------------------------------------------------------------
# The algorithm on lanes.
# --------------------------------------------------------------------------------------------


def _cholesky(M, floor, huge):
    """Lower Cholesky factor of the 6 x 6 lanes ``M[i][j]`` (i >= j), as
    :func:`jaxforce.lp.linalg.cholesky`:
    a pivot at or below ``floor`` becomes ``huge`` (that direction is dropped from the step)."""
    R = len(M)
    L = [[None] * R for _ in range(R)]
    inv_diag = [None] * R
    for j in range(R):
        d = M[j][j] - _sum_all([L[j][k] * L[j][k] for k in range(j)]) if j else M[j][j]
        ljj = jnp.sqrt(jnp.where(d > floor, d, huge))
        L[j][j] = ljj
        inv_diag[j] = 1.0 / ljj
        for i in range(j + 1, R):
            s = M[i][j] - _sum_all([L[i][k] * L[j][k] for k in range(j)]) if j else M[i][j]
            L[i][j] = s * inv_diag[j]
    return L, inv_diag


def _cholesky_solve(L, inv_diag, b):
    R = len(b)
    z = [None] * R
    for i in range(R):
        acc = _dot([(L[i][k], z[k]) for k in range(i)])
        z[i] = ((b[i] - acc) if acc is not None else b[i]) * inv_diag[i]
    x = [None] * R
    for i in reversed(range(R)):
        acc = _dot([(L[k][i], x[k]) for k in range(i + 1, R)])
        x[i] = ((z[i] - acc) if acc is not None else z[i]) * inv_diag[i]
    return x


def solve_lanes(load_rows, *, C, edges, soft, n_iter, s_max, dtype):
    """Solve one LP per lane. ``load_rows()`` returns the :func:`lane_features` rows as a list of
    ``(lanes,)`` arrays (JAX arrays, or values loaded from a Pallas block). Returns lanes
    ``(s, status, residual, iterations, y)`` (``y``: the 6 lanes of the scaled LP's last equality
    multipliers, a dual direction for :func:`jaxforce.lp.certify.dual_bound` once unscaled); all
    lanes of one call iterate together (until every one is frozen, or ``n_iter``), so
    ``iterations`` is the call's count on every lane.

    Written as straight-line code over Python lists of lanes, so that it traces to elementwise
    operations only: the same source runs inside a Pallas kernel and under ``jit``.
    """
    tol = tolerances(dtype)
    freeze, converged_tol, s_unc_tol = tol.freeze, tol.converged, tol.s_uncertainty
    fraction, start_x, start_t = STEP_FRACTION, START_X, START_T
    tiny = float(np.sqrt(np.finfo(dtype).tiny))
    huge = 1e64 if np.dtype(dtype) == np.float64 else 1e18
    phi = _phi(edges, soft)
    K, J = len(phi), len(phi[0])
    N = C * K + 1 + C + 1

    def operators(rows):
        """The LP's operators on the data ``rows``. Called inside the loop body, so that a Pallas
        kernel may re-read its ~90 inputs each iteration (from cache) rather than keep them live
        across the whole solve (not A/B-measured)."""
        T, v, bound, rho, v_norm = _unpack(rows, C, soft)
        zeros = rho * 0.0

        def local(xc):  # Phi x_c: the 4 (or 3) local components of a contact's columns
            return [_dot([(phi[k][j], xc[k]) for k in range(K)]) for j in range(J)]

        def wrench(ell):  # sum_c T_c ell_c
            return [
                _dot([(T[c][j][i], ell[c][j]) for c in range(C) for j in range(J)])
                for i in range(6)
            ]

        def transpose_cols(y):  # A^T y, per column: phi_k . (T_c^T y)
            out = []
            for c in range(C):
                eta = [_dot([(T[c][j][i], y[i]) for i in range(6)]) for j in range(J)]
                out.append([_dot([(phi[k][j], eta[j]) for j in range(J)]) for k in range(K)])
            return out

        def residuals(s):
            x, zx, t, zt, u, pu, q, pq, y = s
            aty = transpose_cols(y)
            r_dx = [[pu[c] - aty[c][k] - zx[c][k] for k in range(K)] for c in range(C)]
            r_dt = pq - zt - 1.0 - _dot(list(zip(v, y)))
            ax = wrench([local(x[c]) for c in range(C)])
            r_E = [ax[i] + v[i] * t for i in range(6)]
            r_u = [_sum_all(x[c]) + u[c] - 1.0 for c in range(C)]
            r_q = t + q - bound
            return r_dx, r_dt, r_E, r_u, r_q

        def measure(s, res):
            _, _, t, _, _, pu, _, pq, _ = s
            r_dx, r_dt, r_E, r_u, r_q = res
            primal = _maximum_all([jnp.abs(r) for r in r_E + r_u + [r_q]])
            dual = _maximum_all([jnp.abs(r) for rc in r_dx for r in rc] + [jnp.abs(r_dt)])
            gap = jnp.abs(_sum_all(pu) + bound * pq - t) / (1.0 + jnp.abs(t))
            err = jnp.maximum(jnp.maximum(primal, dual), gap)
            # the uncertainty the balance residual leaves in s (see interior_point.lp_kernel)
            unc = _maximum_all([jnp.abs(r) for r in r_E]) / jnp.maximum(
                v_norm * jnp.maximum(t, rho), tiny
            )
            return err, unc

        def max_step(inv_vals, steps, frac):
            """``min(1, frac * min_i v_i / -dv_i over dv_i < 0)``, with one division."""
            worst = _maximum_all([-dv * iv for dv, iv in zip(steps, inv_vals)])
            return frac / jnp.maximum(worst, frac)

        def iteration(s, res):
            x, zx, t, zt, u, pu, q, pq, y = s
            r_dx, r_dt, r_E, r_u, r_q = res
            inv_x = [[1.0 / e for e in xc] for xc in x]
            inv_zx = [[1.0 / e for e in zc] for zc in zx]
            inv_t, inv_zt = 1.0 / t, 1.0 / zt
            inv_u, inv_pu = [1.0 / e for e in u], [1.0 / e for e in pu]
            inv_q, inv_pq = 1.0 / q, 1.0 / pq
            a = [[x[c][k] * inv_zx[c][k] for k in range(K)] for c in range(C)]
            th_u = [u[c] * inv_pu[c] for c in range(C)]
            th_q = q * inv_pq
            alpha = [1.0 / (th_u[c] + _sum_all(a[c])) for c in range(C)]
            d_t = zt * inv_t
            dt_scale = 1.0 / (1.0 + th_q * d_t)
            tq = th_q * dt_scale

            # Normal matrix M = sum_c T_c S_c T_c^T + tq v v^T, lower triangle.
            M = [[tq * v[i] * v[j] for j in range(i + 1)] for i in range(6)]
            for c in range(C):
                la = local(a[c])
                S = [[None] * J for _ in range(J)]
                for j in range(J):
                    for jj in range(j + 1):
                        w = [phi[k][j] * phi[k][jj] for k in range(K)]
                        diag = _dot(list(zip(w, a[c])))
                        S[j][jj] = S[jj][j] = (
                            diag - alpha[c] * la[j] * la[jj]
                            if diag is not None
                            else -(alpha[c] * la[j] * la[jj])
                        )
                W = [
                    [_dot([(T[c][j][i], S[j][jj]) for j in range(J)]) for jj in range(J)]
                    for i in range(6)
                ]
                for i in range(6):
                    for ii in range(i + 1):
                        M[i][ii] = M[i][ii] + _dot([(W[i][jj], T[c][jj][ii]) for jj in range(J)])
            L, inv_diag = _cholesky(M, 1e-30, huge)

            def newton(rc_x, rc_t, rc_u, rc_q):
                ru_hat = [r_u[c] - rc_u[c] * inv_pu[c] for c in range(C)]
                rq_hat = r_q - rc_q * inv_pq
                g0 = [[-r_dx[c][k] - rc_x[c][k] * inv_x[c][k] for k in range(K)] for c in range(C)]
                h0 = -r_dt - rc_t * inv_t
                qx = []
                for c in range(C):
                    beta0 = alpha[c] * (_dot(list(zip(a[c], g0[c]))) + ru_hat[c])
                    qx.append([a[c][k] * (g0[c][k] - beta0) for k in range(K)])
                qt = (th_q * h0 - rq_hat) * dt_scale
                aq = wrench([local(qx[c]) for c in range(C)])
                b = [-aq[i] - (r_E[i] + v[i] * qt) for i in range(6)]
                dy = _cholesky_solve(L, inv_diag, b)
                atdy = transpose_cols(dy)
                dx, dzx, dpu, du = [], [], [], []
                for c in range(C):
                    g = [atdy[c][k] + g0[c][k] for k in range(K)]
                    dpu_c = alpha[c] * (_dot(list(zip(a[c], g))) + ru_hat[c])
                    dx_c = [a[c][k] * (g[k] - dpu_c) for k in range(K)]
                    dx.append(dx_c)
                    dpu.append(dpu_c)
                    du.append(-_sum_all(dx_c) - r_u[c])
                    dzx.append([(-rc_x[c][k] - zx[c][k] * dx_c[k]) * inv_x[c][k] for k in range(K)])
                vdy_h = _dot(list(zip(v, dy))) + h0
                dt = (th_q * vdy_h - rq_hat) * dt_scale
                dpq = (vdy_h + rq_hat * d_t) * dt_scale
                dq = -dt - r_q
                dzt = (-rc_t - zt * dt) * inv_t
                return dx, dzx, dt, dzt, du, dpu, dq, dpq, dy

            def steps(d, frac):
                dx, dzx, dt, dzt, du, dpu, dq, dpq, _ = d
                ap = max_step(
                    [e for c in inv_x for e in c] + [inv_t] + inv_u + [inv_q],
                    [e for c in dx for e in c] + [dt] + du + [dq],
                    frac,
                )
                ad = max_step(
                    [e for c in inv_zx for e in c] + [inv_zt] + inv_pu + [inv_pq],
                    [e for c in dzx for e in c] + [dzt] + dpu + [dpq],
                    frac,
                )
                return ap, ad

            def complementarity(P, Z):
                return _sum_all([p * z for p, z in zip(P, Z)])

            def flat(xs, t_, us, q_):
                return [e for c in xs for e in c] + [t_] + list(us) + [q_]

            def unflat(vals):
                return (
                    [vals[c * K : (c + 1) * K] for c in range(C)],
                    vals[C * K],
                    vals[C * K + 1 : C * K + 1 + C],
                    vals[-1],
                )

            P = flat(x, t, u, q)
            Z = flat(zx, zt, pu, pq)
            mu_c = complementarity(P, Z) * (1.0 / N)

            # Pass 0 is the predictor (affine scaling, full steps), pass 1 the corrector, whose
            # complementarity target uses pass 0's direction. A two-trip loop instead of two copies
            # of the Newton step halves the kernel's code (Triton compile time grows with it).
            def newton_pass(p, carry):
                dP, dZ, _, target, _, _ = carry
                rc = [pi * zi + dpi * dzi - target for pi, zi, dpi, dzi in zip(P, Z, dP, dZ)]
                d = newton(*unflat(rc))
                ap, ad = steps(d, 1.0 + (fraction - 1.0) * jax.lax.convert_element_type(p, dtype))
                dP = flat(d[0], d[2], d[4], d[6])
                dZ = flat(d[1], d[3], d[5], d[7])
                mu_aff = complementarity(
                    [e + ap * de for e, de in zip(P, dP)], [e + ad * de for e, de in zip(Z, dZ)]
                ) * (1.0 / N)
                ratio = jnp.clip(mu_aff / jnp.maximum(mu_c, tiny), 0.0, 1.0)
                return dP, dZ, d[8], ratio * ratio * ratio * mu_c, ap, ad

            none = [zeros] * len(P)
            dP, dZ, dy, _, ap, ad = jax.lax.fori_loop(
                0, 2, newton_pass, (none, none, [zeros] * 6, zeros, zeros, zeros)
            )
            dx, dt, du, dq = unflat(dP)
            dzx, dzt, dpu, dpq = unflat(dZ)

            def upd(val, step, alpha_):
                return jnp.maximum(val + alpha_ * step, tiny)

            return (
                [[upd(x[c][k], dx[c][k], ap) for k in range(K)] for c in range(C)],
                [[upd(zx[c][k], dzx[c][k], ad) for k in range(K)] for c in range(C)],
                upd(t, dt, ap),
                upd(zt, dzt, ad),
                [upd(u[c], du[c], ap) for c in range(C)],
                [upd(pu[c], dpu[c], ad) for c in range(C)],
                upd(q, dq, ap),
                upd(pq, dpq, ad),
                [y[i] + ad * dy[i] for i in range(6)],
            )

        return residuals, measure, iteration

    def select(cond, if_true, if_false):
        return jax.tree_util.tree_map(lambda a, b: jnp.where(cond, a, b), if_true, if_false)

    _, _, bound, rho, _ = _unpack(load_rows(), C, soft)
    zeros = rho * 0.0
    ones = zeros + 1.0
    t0 = start_t * bound
    state0 = (
        [[ones * (start_x / K) for _ in range(K)] for _ in range(C)],
        [[ones for _ in range(K)] for _ in range(C)],
        t0,
        ones,
        [ones * (1.0 - start_x) for _ in range(C)],
        [ones for _ in range(C)],
        bound - t0,
        ones,
        [zeros for _ in range(6)],
    )
    inf = zeros + np.inf
    best0 = (t0, inf, inf)

    def cond(carry):
        k, _, best = carry
        pending = jnp.max(jnp.where(best[1] < freeze, 0.0, 1.0))
        return (k < n_iter) & (pending > 0.0)

    def body(carry):
        k, state, best = carry
        residuals, measure, iteration = operators(load_rows())
        res = residuals(state)
        err, unc = measure(state, res)
        better = err < best[1]
        best = select(better, (state[2], err, unc), best)
        new = iteration(state, res)
        return k + 1, select(err < freeze, state, new), best

    n_done, state, best = jax.lax.while_loop(cond, body, (0, state0, best0))
    residuals, measure, _ = operators(load_rows())
    err, unc = measure(state, residuals(state))
    better = err < best[1]
    t, err, unc = select(better, (state[2], err, unc), best)
    ok = (err < converged_tol) & (unc < s_unc_tol)
    status = jnp.where(ok, 0, 1).astype(jnp.int32)
    s = jnp.clip(t / rho, 0.0, s_max)
    residual = jnp.where(err < np.inf, err, np.inf)
    iterations = (zeros + n_done).astype(jnp.int32)  # of the lanes' block (they stop together)
    return s, status, residual, iterations, list(state[8])


# --------------------------------------------------------------------------------------------
# Backends.
# --------------------------------------------------------------------------------------------

# LPs per Pallas program (one per thread at 4 warps) and Triton's warps per program.
BLOCK_LANES = 128
NUM_WARPS = 4
# LPs per call: every batch is solved in padded pieces of exactly this many lanes, so one
# compilation serves every batch size. The Pallas kernel takes ~3.5 min to compile on an H100
# (measured, jax 0.11.2: Triton on ~7,400 straight-line operations per iteration), so a second
# shape must never be compiled; 2^17 lanes are 1,024 programs, ~0.1 s of work. On the CPU a
# piece is one jit call over its lanes.
GPU_LANES = 1 << 17
CPU_LANES = 256


def _pallas_solve(feats, *, C, edges, soft, n_iter, s_max, block, num_warps, interpret=False):
    F, n = feats.shape
    dtype = feats.dtype

    def kernel(f_ref, s_ref, status_ref, res_ref, it_ref, y_ref):
        *out, y = solve_lanes(
            lambda: [f_ref[j, :] for j in range(F)],
            C=C,
            edges=edges,
            soft=soft,
            n_iter=n_iter,
            s_max=s_max,
            dtype=dtype,
        )
        for ref, value in zip((s_ref, status_ref, res_ref, it_ref), out):
            ref[...] = value
        for j in range(6):
            y_ref[j, :] = y[j]

    params = {}
    if not interpret:
        params = dict(compiler_params=pltriton.CompilerParams(num_warps=num_warps, num_stages=1))
    lane = pl.BlockSpec((block,), lambda i: (i,))
    return pl.pallas_call(
        kernel,
        out_shape=(
            jax.ShapeDtypeStruct((n,), dtype),
            jax.ShapeDtypeStruct((n,), jnp.int32),
            jax.ShapeDtypeStruct((n,), dtype),
            jax.ShapeDtypeStruct((n,), jnp.int32),
            jax.ShapeDtypeStruct((6, n), dtype),
        ),
        grid=(n // block,),
        in_specs=[pl.BlockSpec((F, block), lambda i: (0, i))],
        out_specs=(lane,) * 4 + (pl.BlockSpec((6, block), lambda i: (0, i)),),
        interpret=interpret,
        **params,
    )(feats)


@functools.partial(jax.jit, static_argnames=("edges", "soft", "s_max"))
def _features_jit(points, normals, wrench, mu, fmax, torsion, *, edges, soft, s_max):
    return lane_features(points, normals, wrench, mu, fmax, torsion, s_max, edges=edges, soft=soft)


@functools.partial(
    jax.jit,
    static_argnames=("C", "edges", "soft", "n_iter", "s_max", "backend", "block", "num_warps"),
)
def _solve_features_jit(feats, *, C, edges, soft, n_iter, s_max, backend, block, num_warps):
    if backend == "xla":
        rows = list(feats)
        *out, y = solve_lanes(
            lambda: rows, C=C, edges=edges, soft=soft, n_iter=n_iter, s_max=s_max, dtype=feats.dtype
        )
        out = (*out, jnp.stack(y))
    else:
        out = _pallas_solve(
            feats,
            C=C,
            edges=edges,
            soft=soft,
            n_iter=n_iter,
            s_max=s_max,
            block=block,
            num_warps=num_warps,
            interpret=backend == "interpret",
        )
    return out


def solve_fused(
    points,
    normals,
    wrench,
    mu,
    fmax,
    torsion,
    *,
    edges,
    soft,
    n_iter,
    s_max,
    backend=None,
    block=BLOCK_LANES,
    num_warps=NUM_WARPS,
    piece_lanes=None,
):
    """``(s, status, residual, iterations, y)`` of the LPs: ``y`` with shape ``batch + (6,)`` (the
    equality multipliers in the scaled LP's rows, see :func:`dual_in_original_rows`), the others
    with the broadcast batch shape.

    Arguments as the solver's kernel (prepared by :func:`jaxforce.lp.validation.prepare`; no ``H``
    rows). ``backend``: ``"pallas"`` (the Triton kernel; GPUs), ``"xla"`` (``jit`` over lanes),
    ``"interpret"`` (the Pallas kernel interpreted, for tests on a CPU), or ``None``: Pallas on a
    GPU, XLA elsewhere. The batch runs in pieces of :data:`GPU_LANES` (Pallas) or
    :data:`CPU_LANES` (XLA) lanes (or ``piece_lanes``), so every batch shape shares one
    compilation.
    """
    if backend is None:
        backend = "pallas" if jax.default_backend() == "gpu" else "xla"
    if backend not in ("pallas", "xla", "interpret"):
        raise ValueError(f"backend must be 'pallas', 'xla', 'interpret' or None; got {backend!r}")
    C = points.shape[-2]
    feats, batch = _features_jit(
        points, normals, wrench, mu, fmax, torsion, edges=edges, soft=soft, s_max=float(s_max)
    )
    kw = dict(
        C=C,
        edges=edges,
        soft=soft,
        n_iter=int(n_iter),
        s_max=float(s_max),
        backend=backend,
        num_warps=num_warps,
    )
    if backend == "xla":
        piece_lanes, block = piece_lanes or CPU_LANES, 1
    else:
        piece_lanes = piece_lanes or GPU_LANES
    if piece_lanes % block:
        raise ValueError(f"block ({block}) must divide piece_lanes ({piece_lanes})")
    n = feats.shape[1]
    if backend == "xla":  # host memory: NumPy slices, no dispatch per piece
        feats = np.asarray(feats)
        outs = [np.empty(n, dt) for dt in (feats.dtype, np.int32, feats.dtype, np.int32)] + [
            np.empty((6, n), feats.dtype)
        ]
        for idx, lanes in pieces.padded_pieces(np.arange(n), piece_lanes):
            for o, r in zip(
                outs, _solve_features_jit(jnp.asarray(feats[:, lanes]), block=block, **kw)
            ):
                o[..., idx] = np.asarray(r)[..., : len(idx)]
        *outs, y = outs
        return FusedOutputs(
            *(jnp.asarray(o.reshape(batch)) for o in outs), jnp.asarray(y.T.reshape(batch + (6,)))
        )
    # device memory: pad once, then fixed-size dynamic slices (one compiled shape for all)
    total = -(-n // piece_lanes) * piece_lanes
    if total != n:
        feats = jnp.concatenate(
            [feats, jnp.broadcast_to(feats[:, -1:], (feats.shape[0], total - n))], axis=1
        )
    parts = [
        _solve_features_jit(_lane_slice(feats, jnp.int32(start), piece_lanes), block=block, **kw)
        for start in range(0, total, piece_lanes)
    ]
    *outs, y = (jnp.concatenate(p, axis=-1)[..., :n] for p in zip(*parts))
    return FusedOutputs(*(o.reshape(batch) for o in outs), y.T.reshape(batch + (6,)))


def dual_in_original_rows(y, points, normals, wrench, mu, fmax, torsion, s_max, *, edges, soft):
    """The fused kernel's ``y`` (scaled rows) in the original rows' units, as the structured
    solver reports its dual: ``y * row_scale / rho`` (:func:`jaxforce.lp.scaling.scale_lp`)."""
    _, row_scale, _, _, rho, _, _ = scaling.scale_lp(
        points, normals, wrench, mu, fmax, torsion, s_max, edges=edges, soft=soft
    )
    return y * row_scale / rho[..., None]


@functools.partial(jax.jit, static_argnames=("size",))
def _lane_slice(feats, start, size):
    return jax.lax.dynamic_slice_in_dim(feats, start, size, axis=1)
