"""Batched safety-factor LPs: a structured primal-dual interior-point method in JAX.

The LP (DESIGN.md "Safety factor"): for one contact set and one external wrench ``w``,

    s* = max s  s.t.  G lam + s w = 0,  lam >= 0,  sum_k lam_ck <= fmax_c,  H lam <= h,
                      0 <= s <= s_max.

``G`` holds the generator columns of :func:`jaxforce.contacts.contact_generators`. The problem
is always feasible (``s = 0, lam = 0``) and ``s* >= 1`` means the grasp resists ``w``.

How it is solved (one problem per kernel, vmapped at the edge, STYLE.md 3):

* Scaling. ``lam = fmax_c x`` puts every contact's budget at ``sum_k x_ck <= 1``; force rows are
  divided by the mean ``fmax`` and torque rows by that times a length (the farthest contact, or
  the largest torsion coefficient); the wrench is rescaled to a unit-size column ``v`` and
  ``s = t / rho``. Iteration counts then do not depend on units (newtons or millinewtons,
  metres or millimetres) or on the load's magnitude.
* Mehrotra predictor-corrector on the scaled LP, at most :data:`N_ITERATIONS` iterations (chosen
  from measured convergence, see ``experiments/solver_notes.md``); a problem that has converged is
  frozen so later iterations cannot divide by its zeros, and a batch stops once all of its
  problems are frozen.
* Structure. The per-contact budget rows are block-diagonal: they are eliminated with
  Sherman-Morrison, so the normal equations shrink to a ``(6 + m) x (6 + m)`` Schur complement
  (6 equilibrium rows plus the ``m`` rows of ``H``), factorized by an unrolled Cholesky of
  elementwise arithmetic (no ``jnp.linalg`` on tiny matrices, which batches badly). A pivot that
  vanishes (a rank-deficient grasp, e.g. one contact cannot span six wrench directions) is
  replaced by a huge one, which drops that direction from the step instead of dividing by zero.
* No NaN inside jit: divisions are guarded, iterates are clipped to stay positive, and every
  problem gets a status code and a relative residual.

Public entry points: :func:`safety_factor` (``s*`` only) and :func:`solve_safety_factor` (with
status, residual, primal ``lam`` and the 6-vector equality multiplier ``dual``).
"""

from __future__ import annotations

import collections
import functools
import math
import numbers
import os
import threading
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .contacts import contact_generators, edge_angles, generator_components, generators_per_contact, tangent_basis

__all__ = [
    "METHODS",
    "MIXED_BAND",
    "N_ITERATIONS",
    "SafetyFactorSolution",
    "Status",
    "certified_safety_factor",
    "dual_bound",
    "fallback_counts",
    "host_device_for",
    "safety_factor",
    "safety_factor_mixed",
    "sharded_map",
    "solve_safety_factor",
]

# Mehrotra iterations per LP. Measured on random 1-6 contact sets, with and without H rows,
# near-boundary, unresistable and saturated loads (experiments/solver_notes.md): the worst case
# reaches a relative residual below 1e-10 in float64 by iteration ~20; the margin covers cases
# that start far from the central path.
N_ITERATIONS = 40

# A problem whose scaled residual falls below this is frozen (float64; float32 uses its own).
_FREEZE_TOL = {np.dtype(np.float64): 1e-12, np.dtype(np.float32): 1e-6}
# Status CONVERGED needs the final scaled residual below this,
_CONVERGED_TOL = {np.dtype(np.float64): 1e-9, np.dtype(np.float32): 1e-5}
# and the uncertainty the balance residual leaves in s, relative to max(s, 1), below this. float32
# at 1e-2 let through a load just outside a two-contact grasp's wrench cone (s* = 0, while loads
# within 7e-4 of it reach s_max): "CONVERGED" at s = s_max with that uncertainty 7e-4
# (tests/test_fused.py). Where s* jumps like that no residual test is a proof; 1e-4 sends such
# LPs to float64 in the mixed and certified modes.
_S_UNCERTAINTY_TOL = {np.dtype(np.float64): 1e-7, np.dtype(np.float32): 1e-4}
# Fraction of the distance to the boundary an iterate may move (keeps iterates interior).
_STEP_FRACTION = 0.995
# Tolerance on |n| - 1 for unit normals (loose enough for float32-normalized input).
_UNIT_TOL = 1e-5
_START = (0.5, 0.5, 1.0)
_CENTRED = False


class Status:
    """Status codes of :class:`SafetyFactorSolution` (plain ints, usable inside jit)."""

    CONVERGED = 0  # residual below the precision's tolerance
    INACCURATE = 1  # the fixed iteration budget ended above the tolerance; s is approximate
    NAMES = {0: "CONVERGED", 1: "INACCURATE"}


class SafetyFactorSolution(NamedTuple):
    """Result of :func:`solve_safety_factor`; leading axes ``...`` are the broadcast batch.

    Attributes:
      s: ``(...,)`` safety factors ``s*`` in ``[0, s_max]``.
      status: ``(...,)`` int32 :class:`Status` codes.
      residual: ``(...,)`` max of primal infeasibility, dual infeasibility and relative duality
        gap, in the solver's scaled units (relative to the problem's own magnitudes).
      lam: ``(..., C*K)`` generator coefficients [N], contact-major (``c*K + k``).
      dual: ``(..., 6)`` multiplier ``y`` of ``G lam + s w = 0`` in the Lagrangian
        ``s + y^T (G lam + s w) + ...``: ``ds*/dw = s* y`` where the optimum is nondegenerate.
    """

    s: jax.Array
    status: jax.Array
    residual: jax.Array
    lam: jax.Array
    dual: jax.Array


# --------------------------------------------------------------------------------------------
# Kernel: one LP.
# --------------------------------------------------------------------------------------------


# Systems up to this size are factorized by fully unrolled code (fast: the common R = 6 + 0);
# larger ones (joint-torque rows, R = 20 or 34) by loops over columns, whose trace stays small:
# unrolled, R = 34 took 14 s to compile on 2 cores, more than the LPs it is used for.
_UNROLL_MAX_ROWS = 12


def _cholesky(M, floor):
    """Cholesky factor of small SPD matrices ``M (R, R, ...)``, column by column, vector ops.

    A pivot at or below ``floor`` is replaced by a huge one: the matching solution component
    becomes ~0, i.e. a direction the constraints cannot move (a rank-deficient grasp: one contact
    cannot span six wrench directions) is left alone instead of divided by zero.
    """
    R = M.shape[0]
    huge = jnp.asarray(1e64 if M.dtype == jnp.float64 else 1e18, M.dtype)
    rows = np.arange(R).reshape((R,) + (1,) * (M.ndim - 2))

    def finish(col, j):
        d = col[j]
        ljj = jnp.sqrt(jnp.where(d > floor, d, huge))
        col = jnp.where(rows > j, col / ljj, 0.0)
        return jnp.where(rows == j, ljj, col)

    if R > _UNROLL_MAX_ROWS:
        def column(j, L):
            # L's columns j.. are still zero, so the full sum subtracts exactly columns < j.
            col = M[:, j] - jnp.sum(L * L[j][None], axis=1)
            return L.at[:, j].set(finish(col, j))

        return jax.lax.fori_loop(0, R, column, jnp.zeros_like(M))
    cols = []  # columns of L, stacked at the end: no scatter (slow on CPU under vmap)
    for j in range(R):
        # column j of M minus the contribution of the columns already factored
        col = M[:, j]
        for k in range(j):
            col = col - cols[k] * cols[k][j]
        cols.append(finish(col, j))
    return jnp.stack(cols, axis=1)


def _cholesky_solve(L, b):
    """Solve ``L L^T x = b`` (``L (R, R, ...)``, ``b (R, ...)``) by column-oriented substitution."""
    R = L.shape[0]
    if R > _UNROLL_MAX_ROWS:
        def forward(i, zx):
            z, x = zx
            xi = z[i] / L[i, i]
            return z - L[:, i] * xi, x.at[i].set(xi)

        def backward(k, zx):
            i = R - 1 - k
            z, x = zx
            xi = z[i] / L[i, i]
            return z - L[i, :] * xi, x.at[i].set(xi)

        _, z = jax.lax.fori_loop(0, R, forward, (b, jnp.zeros_like(b)))
        _, x = jax.lax.fori_loop(0, R, backward, (z, jnp.zeros_like(b)))
        return x
    z = b
    out = []
    for i in range(R):
        zi = z[i] / L[i, i]
        out.append(zi)
        z = z - L[:, i] * zi
    z = jnp.stack(out)
    x = [None] * R
    for i in reversed(range(R)):
        xi = z[i] / L[i, i]
        x[i] = xi
        z = z - L[i, :] * xi
    return jnp.stack(x)


def _combine(c, A):
    """``sum_i c_i A_i``: ``c (R, ...)``, ``A (R, C, K, ...)`` -> ``(C, K, ...)``."""
    return jnp.sum(c[:, None, None] * A, axis=0)


def _apply(A, x):
    """``A x``: ``A (R, C, K, ...)``, ``x (C, K, ...)`` -> ``(R, ...)``."""
    return jnp.sum(A * x[None], axis=(1, 2))


def _max_step(v, dv, fraction):
    """Largest alpha in [0, 1] with ``v + alpha dv >= (1 - fraction) v`` over axis 0."""
    neg = dv < 0
    ratio = jnp.where(neg, -v / jnp.where(neg, dv, -1.0), jnp.inf)
    return jnp.minimum(1.0, fraction * jnp.min(ratio, axis=0))


def _to_trailing(x, n_core):
    """``(*batch, *core)`` -> ``(*core, *batch)``: the batch becomes the fast (minor) axes."""
    n_lead = x.ndim - n_core
    return jnp.transpose(x, tuple(range(n_lead, x.ndim)) + tuple(range(n_lead)))


def _to_leading(x, n_core):
    n_lead = x.ndim - n_core
    return jnp.transpose(x, tuple(range(n_core, x.ndim)) + tuple(range(n_core)))


def _scaling(points, normals, wrench, mu, fmax, torsion, s_max, *, edges, soft):
    """The LP's scaling (module docstring) for configuration arrays of one lead shape.

    Returns ``A (.., 6, C, K)`` (the scaled generators' six rows: ``lam = fmax_c x``, rows divided
    by ``row_scale (.., 6)``), the mean ``F`` and the ``length`` behind ``row_scale``, and per LP
    ``rho``, ``v = w_hat / rho (.., 6)`` and the bound ``T`` on ``t = s rho``. Shared by this
    kernel and :func:`jaxforce.fused.lane_features`, so that both solve the same scaled LP.
    """
    G = generator_components(points, normals, mu, edges=edges, torsion=torsion if soft else None)  # 6 x (.., C, K)
    F = jnp.mean(fmax, axis=-1)
    length = jnp.max(jnp.linalg.norm(points, axis=-1), axis=-1)
    if soft:
        length = jnp.maximum(length, jnp.max(torsion, axis=-1))
    length = jnp.where(length > 0, length, 1.0)
    ones3 = jnp.ones((3,), points.dtype)
    row_scale = jnp.concatenate([ones3 / F[..., None], ones3 / (F * length)[..., None]], axis=-1)  # (.., 6)
    A = jnp.stack([g * row_scale[..., i, None, None] * fmax[..., :, None] for i, g in enumerate(G)], axis=-3)
    w_hat = wrench * row_scale
    # |G' x|_2 <= cap for every feasible x, so t* <= cap: an upper bound on t above 2 cap never
    # binds, and replacing it keeps every variable O(1).
    cap = jnp.sum(_largest_generator_norm(points, normals, mu, fmax, torsion, row_scale, edges=edges, soft=soft),
                  axis=-1)
    rho = jnp.maximum(jnp.linalg.norm(w_hat, axis=-1), cap / s_max)
    v = w_hat / rho[..., None]
    T = jnp.minimum(s_max * rho, 2.0 * cap)
    return A, row_scale, F, length, rho, v, T


def _largest_generator_norm(points, normals, mu, fmax, torsion, row_scale, *, edges, soft):
    """Per contact ``(.., C)``, the largest norm of its scaled generator columns ``A_ck``, from
    per-contact scalars: ``|d_l|^2 = 1 + mu^2`` and ``|p x d_l|^2 = |p|^2 |d_l|^2 - (p . d_l)^2``
    for the pyramid's edges ``d_l = n + mu (cos t1 + sin t2)``, and ``|p x n +- gamma n|^2 =
    |p|^2 - (p . n)^2 + gamma^2`` for a soft finger's torsion columns (``n`` unit, ``t1, t2``
    orthonormal to it). Equal to ``max_k |A_ck|`` in exact arithmetic for unit normals (the
    solver's are unit to ``_UNIT_TOL``; ``cap`` is a scale and, doubled, a bound with room to
    spare), but it reads no ``(C, K, 6)`` array, so on a GPU the generators need not be written out
    for a reduction of their own."""
    t1, t2 = tangent_basis(normals)
    cos_l, sin_l = (jnp.asarray(a, points.dtype) for a in edge_angles(edges))
    pn = jnp.sum(points * normals, axis=-1)[..., None]
    p1 = jnp.sum(points * t1, axis=-1)[..., None]
    p2 = jnp.sum(points * t2, axis=-1)[..., None]
    pp = jnp.sum(points * points, axis=-1)[..., None]
    mu2 = (mu * mu)[..., None]
    force_scale, torque_scale = row_scale[..., None, 0:1], row_scale[..., None, 3:4]  # (.., 1, 1)
    pd = pn + mu[..., None] * (cos_l * p1 + sin_l * p2)
    edge2 = (force_scale ** 2) * (1.0 + mu2) + (torque_scale ** 2) * jnp.maximum(pp * (1.0 + mu2) - pd * pd, 0.0)
    largest2 = jnp.max(edge2, axis=-1)
    if soft:
        spin2 = (torque_scale[..., 0] ** 2) * (jnp.maximum(pp[..., 0] - pn[..., 0] ** 2, 0.0) + torsion ** 2)
        largest2 = jnp.maximum(largest2, force_scale[..., 0] ** 2 + spin2)
    return fmax * jnp.sqrt(largest2)


def _scaled_limits(H, h, fmax, C, K):
    """The ``H`` rows in the scaled variables ``x = lam / fmax_c``, each row normalized:
    ``(Hs (.., m, C, K), hs (.., m), hnorm (.., m))``, so that ``H lam <= h`` reads
    ``Hs x <= hs``. Shared by the interior-point and simplex kernels."""
    Hs = H.reshape(H.shape[:-1] + (C, K)) * fmax[..., None, :, None]
    hnorm = jnp.sqrt(jnp.sum(Hs * Hs, axis=(-1, -2)))
    hnorm = jnp.where(hnorm > 0, hnorm, 1.0)
    Hs = Hs / hnorm[..., None, None]
    # |H' x| <= |x|_2 <= sqrt(C) on the feasible set: larger h never binds.
    hs = jnp.minimum(h / hnorm, 2.0 * math.sqrt(C))
    return Hs, hs, hnorm


def _lp_kernel(points, normals, wrench, mu, fmax, torsion, H, h, s_max, *, edges, soft, n_iter):
    """Solve safety-factor LPs; the algorithm is written for one LP.

    Args (``...`` = batch axes, the same number on every argument, each of full size or 1):
      points, normals: ``(..., C, 3)``; wrench: ``(..., 6)``; mu, fmax, torsion: ``(..., C)``;
      H: ``(..., m, C*K)``; h: ``(..., m)``; s_max: scalar. All of one floating dtype.

    Every per-LP quantity carries the batch axes *trailing*, so each operation below is one
    elementwise pass with the batch as the contiguous, vectorized axis (the CPU's SIMD lanes, the
    GPU's threads), instead of vmap's batch-major layout whose minor axes are the tiny per-LP
    dimensions (K = 10, R = 6). Axes of size 1 broadcast inside the fused operations: a
    configuration's generator data is stored once and shared by all of its wrenches.

    Returns:
      ``(s (...), status (...), residual (...), lam (..., C*K), dual (..., 6))``.
    """
    dtype = points.dtype
    C = points.shape[-2]
    K = generators_per_contact(edges, soft)
    m = H.shape[-2]
    tiny = jnp.asarray(np.sqrt(np.finfo(dtype).tiny), dtype)

    # ---- scaling (batch leading) ----------------------------------------------------------
    lead_cfg = jnp.broadcast_shapes(points.shape[:-2], normals.shape[:-2], mu.shape[:-1], fmax.shape[:-1],
                                    torsion.shape[:-1], H.shape[:-2], h.shape[:-1])
    points = jnp.broadcast_to(points, lead_cfg + (C, 3))
    normals = jnp.broadcast_to(normals, lead_cfg + (C, 3))
    mu = jnp.broadcast_to(mu, lead_cfg + (C,))
    fmax = jnp.broadcast_to(fmax, lead_cfg + (C,))
    torsion = jnp.broadcast_to(torsion, lead_cfg + (C,))
    A, row_scale, _, _, rho, v, T = _scaling(points, normals, wrench, mu, fmax, torsion, s_max, edges=edges,
                                             soft=soft)
    if m:
        Hs, hs, hnorm = _scaled_limits(H, h, fmax, C, K)
        A = jnp.concatenate([A, jnp.broadcast_to(Hs, lead_cfg + Hs.shape[-3:])], axis=-3)  # (.., 6 + m, C, K)
    else:
        hs = jnp.zeros(lead_cfg + (0,), dtype)
    R = 6 + m
    batch = jnp.broadcast_shapes(lead_cfg, T.shape)
    nb = len(batch)

    # ---- batch to the trailing (fast) axes --------------------------------------------------
    A = _to_trailing(A, 3)  # (R, C, K, ..cfg)
    v = _to_trailing(v, 1)  # (6, ..)
    hs = _to_trailing(hs, 1)  # (m, ..cfg)
    T_full = jnp.broadcast_to(T, batch)
    col = (slice(None),) + (None,) * nb  # index that appends nb unit axes to a 1-D constant

    # ---- flat layout: primal P = [x, t, u, r, q], dual Z = [zx, zt, pu, pr, pq] -------------
    # Complementary pairs line up elementwise (x zx, t zt, u pu, r pr, q pq), so products,
    # step lengths and the centring measure are single vector operations.
    CK = C * K
    N = CK + 1 + C + m + 1

    def split(vec):
        return (vec[:CK].reshape((C, K) + vec.shape[1:]), vec[CK], vec[CK + 1:CK + 1 + C],
                vec[CK + 1 + C:N - 1], vec[N - 1])

    def join(x, t, u, r, q):
        return jnp.concatenate([x.reshape((CK,) + x.shape[2:]), t[None], u, r, q[None]], axis=0)

    def residuals(P, Z, y):
        x, t, u, r, q = split(P)
        zx, zt, pu, pr, pq = split(Z)
        r_dx = -_combine(y, A[:6]) + pu[:, None] - zx
        if m:
            r_dx = r_dx + _combine(pr, A[6:])
        r_dt = -1.0 - jnp.sum(v * y, axis=0) + pq - zt
        r_E = _apply(A[:6], x) + v * t
        r_u = jnp.sum(x, axis=1) + u - 1.0
        r_r = (_apply(A[6:], x) + r - hs) if m else r
        r_q = t + q - T
        return r_dx, r_dt, r_E, r_u, r_r, r_q

    def measure(P, Z, res):
        r_dx, r_dt, r_E, r_u, r_r, r_q = res
        primal = jnp.max(jnp.abs(jnp.concatenate([r_E, r_u, r_r, r_q[None]], axis=0)), axis=0)
        dual = jnp.maximum(jnp.max(jnp.abs(r_dx), axis=(0, 1)), jnp.abs(r_dt))
        _, t, _, _, _ = split(P)
        _, _, pu, pr, pq = split(Z)
        dual_obj = jnp.sum(pu, axis=0) + T * pq + jnp.sum(hs * pr, axis=0)
        gap = jnp.abs(dual_obj - t) / (1.0 + jnp.abs(t))
        return jnp.maximum(jnp.maximum(primal, dual), gap)

    def newton(P, Z, res, fac, rc):
        """Newton direction for complementarity residuals ``rc (N, ...)`` (product - target).

        Written so that no slack ratio is ever divided by: at a vertex a budget or the s bound
        is tight (theta -> 0) while a basic edge has x/z -> inf, and the textbook forms
        (``rhs - ru / theta``, ``Q^-1 = diag(a) - alpha a a^T`` applied to it) cancel
        catastrophically there. Eliminating the budget row analytically instead gives
        ``dx = a (g - beta)``, ``dpu = beta``.
        """
        x, t, u, r, q = split(P)
        zx, zt, pu, pr, pq = split(Z)
        r_dx, r_dt, r_E, r_u, r_r, r_q = res
        a, alpha, dt_scale, L, th_q, d_t = fac
        rc_x, rc_t, rc_u, rc_r, rc_q = split(rc)
        ru_hat = r_u - rc_u / pu
        rr_hat = r_r - rc_r / pr
        rq_hat = r_q - rc_q / pq
        g0 = -r_dx - rc_x / x  # (C, K, ..)
        h0 = -r_dt - rc_t / t
        # Q^-1 of the right-hand side with the budget rows eliminated.
        beta0 = alpha * (jnp.sum(a * g0, axis=1) + ru_hat)
        qx = a * (g0 - beta0[:, None])
        qt = (th_q * h0 - rq_hat) * dt_scale
        b = -_apply(A, qx) - jnp.concatenate([r_E + v * qt, rr_hat], axis=0)
        dyn = _cholesky_solve(L, b)
        dy = dyn[:6]
        g = _combine(dyn, A) + g0
        dpu = alpha * (jnp.sum(a * g, axis=1) + ru_hat)
        dx = a * (g - dpu[:, None])
        vdy = jnp.sum(v * dy, axis=0)
        dt = (th_q * (vdy + h0) - rq_hat) * dt_scale
        dpq = (vdy + h0 + rq_hat * d_t) * dt_scale
        dpr = -dyn[6:]
        # Primal slacks from their (linear) rows: exact, and no division by a vanishing dual.
        du = -jnp.sum(dx, axis=1) - r_u
        dq = -dt - r_q
        dr = (-_apply(A[6:], dx) - r_r) if m else r_r
        dP = join(dx, dt, du, dr, dq)
        # Dual slacks of x and t from their complementarity rows.
        dZ = join((-rc_x - zx * dx) / x, (-rc_t - zt * dt) / t, dpu, dpr, dpq)
        return dP, dZ, dy

    def iteration(_, state):
        P, Z, y, best = state
        res = residuals(P, Z, y)
        err = measure(P, Z, res)
        # Keep the best iterate seen: once round-off dominates (float32 especially), further
        # steps can only make things worse, and a fixed count must not.
        better = err < best[3]
        best = jax.tree_util.tree_map(lambda b, c: jnp.where(better, c, b), best, (P, Z, y, err))
        done = err < _FREEZE_TOL[np.dtype(dtype)]
        x, t, u, r, q = split(P)
        zx, zt, pu, pr, pq = split(Z)
        mu_c = jnp.sum(P * Z, axis=0) / N

        # Factorization shared by predictor and corrector.
        a = x / zx  # inverse of the diagonal zx / x
        th_u, th_r, th_q = u / pu, r / pr, q / pq
        alpha = 1.0 / (th_u + jnp.sum(a, axis=1))
        d_t = zt / t
        dt_scale = 1.0 / (1.0 + th_q * d_t)  # (t's diagonal + 1/th_q)^-1 = th_q * dt_scale
        B = a[None] * (A - (alpha[None] * jnp.sum(a[None] * A, axis=2))[:, :, None])  # Q^-1 A^T
        vpad = jnp.concatenate([v, jnp.zeros((m,) + v.shape[1:], dtype)], axis=0)
        # Entry by entry over the lower triangle: one product tensor (R, R, C, K, ...) would be
        # materialized by XLA instead of fused into its reduction.
        if R > _UNROLL_MAX_ROWS:  # a contraction: R (R + 1) / 2 unrolled reductions compile slowly
            M = jnp.einsum("ick...,jck...->ij...", A, B)
        else:
            entries = {}
            for i in range(R):
                for j in range(i + 1):
                    entries[i, j] = entries[j, i] = jnp.sum(A[i] * B[j], axis=(0, 1))
            M = jnp.stack([jnp.stack([entries[i, j] for j in range(R)]) for i in range(R)])
        M = M + (th_q * dt_scale) * vpad[:, None] * vpad[None, :]
        if m:
            diag = jnp.concatenate([jnp.zeros((6,) + th_r.shape[1:], dtype), th_r], axis=0)
            M = M + jnp.eye(R, dtype=dtype)[(slice(None), slice(None)) + (None,) * nb] * diag[None]
        L = _cholesky(M, jnp.asarray(1e-30, dtype))
        fac = (a, alpha, dt_scale, L, th_q, d_t)

        # Predictor (affine scaling).
        dP, dZ, dy = newton(P, Z, res, fac, P * Z)
        ap = _max_step(P, dP, 1.0)
        ad = _max_step(Z, dZ, 1.0)
        mu_aff = jnp.sum((P + ap * dP) * (Z + ad * dZ), axis=0) / N
        sigma = jnp.clip(mu_aff / jnp.maximum(mu_c, tiny), 0.0, 1.0) ** 3

        # Corrector.
        dP, dZ, dy = newton(P, Z, res, fac, P * Z + dP * dZ - sigma * mu_c)
        ap = _max_step(P, dP, _STEP_FRACTION)
        ad = _max_step(Z, dZ, _STEP_FRACTION)
        P_new = jnp.maximum(P + ap * dP, tiny)
        Z_new = jnp.maximum(Z + ad * dZ, tiny)
        y_new = y + ad * dy
        P, Z, y = (jnp.where(done, old, new) for old, new in ((P, P_new), (Z, Z_new), (y, y_new)))
        return P, Z, y, best

    # ---- starting point (interior, roughly centred) -----------------------------------------
    def const(value, n):
        return jnp.broadcast_to(jnp.full((n,), value, dtype)[col], (n,) + batch)

    xf, tf, mu0 = _START
    t0 = tf * T_full
    P0 = join(const(xf / K, CK).reshape((C, K) + batch), t0, const(1.0 - xf, C), const(1.0, m), T_full - t0)
    Z0 = mu0 / P0 if _CENTRED else const(1.0, N)
    y0 = const(0.0, 6)
    inf = jnp.full(batch, np.inf, dtype)
    freeze = _FREEZE_TOL[np.dtype(dtype)]

    # Up to n_iter iterations, stopping early once every problem of the batch is frozen. A frozen
    # problem's state no longer changes, so the result is bitwise the one of all n_iter
    # iterations; a small batch of easy LPs (CPU pieces) stops after ~15.
    def running(state):
        k, (_, _, _, best) = state
        return (k < n_iter) & ~jnp.all(best[3] < freeze)

    def step(state):
        k, inner = state
        return k + 1, iteration(k, inner)

    _, (P, Z, y, best) = jax.lax.while_loop(running, step, (0, (P0, Z0, y0, (P0, Z0, y0, inf))))
    err = measure(P, Z, residuals(P, Z, y))
    better = err < best[3]
    P, Z, y, residual = jax.tree_util.tree_map(lambda b, c: jnp.where(better, c, b), best, (P, Z, y, err))
    # The balance residual r_E = A x + v t is absolute; what it leaves uncertain in s is
    # |r_E| / |w_hat| (v t = w_hat s). Where the load is tiny next to the grasp's capacity (rho =
    # cap / s_max, so |v| << 1), a small r_E can hide any s: a load no grasp resists once ended
    # "converged" at s ~ s_max with nothing balancing it. Count that uncertainty, relative to
    # max(s, 1), in the status.
    x, t, _, _, _ = split(P)
    r_E = residuals(P, Z, y)[2]
    v_norm = jnp.sqrt(jnp.sum(v * v, axis=0))
    rho_t = jnp.broadcast_to(rho, batch)
    s_uncertainty = jnp.max(jnp.abs(r_E), axis=0) / jnp.maximum(v_norm * jnp.maximum(t, rho_t), tiny)

    ok = jnp.isfinite(residual) & (residual < _CONVERGED_TOL[np.dtype(dtype)])
    ok = ok & (s_uncertainty < _S_UNCERTAINTY_TOL[np.dtype(dtype)])
    status = jnp.where(ok, Status.CONVERGED, Status.INACCURATE).astype(jnp.int32)
    s = jnp.clip(t / rho, 0.0, s_max)
    lam = _to_leading(x * _to_trailing(fmax, 1)[:, None], 2)  # (.., C, K)
    lam = lam.reshape(lam.shape[:-2] + (CK,))
    dual = _to_leading(y, 1) * row_scale / rho[..., None]
    # Multipliers of the budget rows and H rows in original units (for the envelope gradient):
    # the scaled Lagrangian is rho * (s + dual^T (G lam + s w) + pu_o (fmax - S lam) + ...).
    _, _, pu, pr, _ = split(Z)
    budget_dual = _to_leading(pu, 1) / (rho[..., None] * fmax)
    limit_dual = (_to_leading(pr, 1) / (rho[..., None] * hnorm)) if m else jnp.zeros(batch + (0,), dtype)
    residual = jnp.where(jnp.isfinite(residual), residual, inf)
    return s, status, residual, lam, dual, budget_dual, limit_dual


@functools.partial(jax.jit, static_argnames=("edges", "soft"))
def _solve_batched_jit(points, normals, wrench, mu, fmax, torsion, H, h, s_max, n_iter, *, edges, soft):
    return _lp_kernel(points, normals, wrench, mu, fmax, torsion, H, h, s_max, edges=edges, soft=soft,
                      n_iter=n_iter)


def _solve_batched(points, normals, wrench, mu, fmax, torsion, H, h, s_max, *, edges, soft, n_iter, to_host=None):
    """The interior-point kernel's seven outputs; with ``to_host``, see :func:`_fetcher`."""
    # The iteration budget is a traced argument (it only bounds the while loop): a re-solve with
    # more iterations reuses the compiled solver (compiles take seconds on 2 cores). A NumPy
    # scalar, not jnp.int32: that is an eager JAX op, 0.2 ms a call, 12 s of a 1,000-grasp CPU plan.
    return _fetcher(_solve_batched_jit(points, normals, wrench, mu, fmax, torsion, H, h, s_max, np.int32(n_iter),
                                       edges=edges, soft=soft), to_host)


def _fetcher(out, to_host):
    """``out`` itself, or with ``to_host`` (indices into it) a function that returns those of its
    arrays as NumPy arrays: the batched solvers' contract, so that a caller dispatches the solve,
    does other host work, and only then waits. One ``jax.device_get`` starts every copy to the
    host before it waits on the first: fetched one by one, each array's host-side copy left the
    GPU idle (trace_kernels.py on an H100: 2.1-2.7 ms gaps between the fetches of a 1,048,576-LP
    call)."""
    if to_host is None:
        return out
    return lambda: tuple(np.asarray(o) for o in jax.device_get(tuple(out[k] for k in to_host)))


# On CPU the batch is solved in pieces of exactly this many LPs: a piece's iteration state stays in
# cache between XLA's fused passes, a piece of easy LPs stops iterating early, and one compiled
# shape serves every batch shape (a compile takes 3-16 s on 2 cores, more than most batches).
# Measured on 2 cores (4096 grasp LPs): 1.05e4 LP/s with 64-LP pieces, 6.3e3 with 256, 4.2e3 with
# 512. GPUs want the whole batch at once.
CPU_CHUNK_LPS = 64
# The simplex's pieces, pivoted in groups: a group's pivot loop runs as long as its slowest LP
# (11 pivots on average, ~20 for the slowest of 16), and its pivots are small (a 12 x 53 tableau
# per LP), so small groups waste less; a call carries several groups, since each call costs tens
# of microseconds of dispatch. Measured on one core, 8,192 bench LPs in 256-LP calls: 12-13 us
# per LP with groups of 16 or 32, 22 with 64 or more; on 2 cores with the worker threads, 32,768
# bench LPs: 1.0e5 / 1.2e5 / 1.3-1.46e5 / 1.49e5 LP/s with 128 / 256 / 512 / 1024-LP pieces.
SIMPLEX_PIECE_LPS = 512
SIMPLEX_GROUP_LPS = 16
# A short simplex piece (a batch's last or only one) keeps the full piece shape, padded, and its
# call skips the groups past its real LPs (simplex.solve_batched's n_real): one compile per LP
# variant (1.3 s each on 2 cores, whatever the piece size), and a tiny batch pays for one group.
# Iterations every CPU piece gets before the LPs not yet frozen are re-solved with the full budget
# (see _solve_chunked; 99.4% of grasp LPs freeze within 16).
CPU_FIRST_SEGMENT = 16
# Core (per-LP) dimensions of the kernel's array arguments, in order.
_CORE_NDIM = (2, 2, 1, 1, 1, 1, 2, 1)
# On an accelerator, batches of at most this many LPs are solved on the host CPU instead. A GPU
# solve is bound by kernel launches (each IPM iteration is dozens of tiny kernels), so a handful
# of LPs costs milliseconds there, however few; the regrasp search and the pose ascent make
# hundreds of such calls, one after another. 0 turns this off.
HOST_MAX_LPS = 256


def host_device_for(n_lps: int):
    """The host CPU device for a batch of ``n_lps`` LPs when the default backend is an
    accelerator and the batch is small (``HOST_MAX_LPS``), else ``None`` (stay on the default
    device). Use as ``with jax.default_device(host_device_for(n)):``."""
    if n_lps > HOST_MAX_LPS or jax.default_backend() == "cpu":
        return None
    try:
        return jax.devices("cpu")[0]
    except RuntimeError:  # pragma: no cover - a JAX build without the CPU platform
        return None


def _padded_pieces(indices, size):
    """``(idx, padded)`` for consecutive pieces of ``indices``: ``padded`` has exactly ``size``
    entries, the piece followed by copies of its last index, so every piece has one shape (one
    compilation) and a padded slot solves a real LP (no degenerate filler)."""
    for start in range(0, len(indices), size):
        idx = indices[start:start + size]
        yield idx, np.concatenate([idx, np.full(size - len(idx), idx[-1])])


def _batched_solver(method, group=None):
    """The batched kernel of ``method`` ("structured": :func:`_solve_batched`, the interior-point
    method; "simplex": :func:`jaxforce.simplex.solve_batched`, in groups of ``group`` LPs), one
    calling convention."""
    if method == "simplex":
        from . import simplex

        return functools.partial(simplex.solve_batched, group=group)
    return _solve_batched


def _solve_chunked(*args, edges, soft, n_iter, method="structured", outputs=None, check_values=None):
    """The batched kernel of ``method`` where it is fastest: on the CPU (the default one, or the
    host's for a small batch on an accelerator, see :func:`host_device_for`) in
    :func:`_solve_pieces`; a large batch on an accelerator, or traced arrays, in one call.
    ``n_iter`` is the interior-point iteration budget, or the simplex's pivot budget.

    Returns the kernel's seven outputs as JAX arrays, or with ``outputs`` (indices into them)
    only those, as NumPy arrays: the contact forces and the budget and limit multipliers are
    about 90% of the outputs' bytes (with joint limits), and a caller that needs only ``s`` and
    the status should not copy them (copying them all took 3.6 s of a 30 s CPU plan).

    ``check_values``: :func:`_prepare_deferred`'s value checks, run once the kernel is dispatched
    on an accelerator (before any output is fetched or returned), else before it runs."""
    arrays = args[:8]
    batch = tuple(np.broadcast_shapes(*(a.shape[:a.ndim - n] for a, n in zip(arrays, _CORE_NDIM))))
    n_lps = math.prod(batch)
    keep = tuple(range(7)) if outputs is None else tuple(outputs)

    def checked():
        if check_values is not None:
            check_values()

    def whole():
        # With outputs, a function that fetches them (the simplex's block kernel copies each
        # piece's outputs to the host while it solves the next).
        out = _batched_solver(method)(*args, edges=edges, soft=soft, n_iter=n_iter,
                                      to_host=None if outputs is None else keep)
        checked()  # a bad input raises here, its facts fetched while the kernel runs
        return out if outputs is None else out()

    def pieces():
        checked()
        out = _solve_pieces(batch, *args, edges=edges, soft=soft, n_iter=n_iter, method=method, outputs=keep)
        return tuple(jnp.asarray(o) for o in out) if outputs is None else out

    if n_lps == 0 or not all(_is_concrete(a) for a in arrays):
        return whole()
    if jax.default_backend() != "cpu":
        host = host_device_for(n_lps)
        if host is None:
            return whole()
        with jax.default_device(host):
            return pieces()
    return pieces()


def _solve_pieces(batch, *args, edges, soft, n_iter, method="structured", outputs=tuple(range(7))):
    """The kernel outputs ``outputs`` (indices, as NumPy arrays) of ``method`` over the flattened
    ``batch``, in padded pieces of ``CPU_CHUNK_LPS`` LPs (``SIMPLEX_PIECE_LPS`` for the simplex)
    on the default device (a CPU). Gathers run in NumPy: eager JAX indexing costs a dispatch, and
    a compile per new shape, for every piece.

    Two segments for the interior-point method: every piece first gets ``CPU_FIRST_SEGMENT``
    iterations; the LPs not frozen by then are solved again, from the start, with the full
    budget, in pieces of their own. A frozen LP's state never changes, and an LP's arithmetic
    does not depend on its piece-mates, so the result is bitwise that of one full-budget pass;
    but a piece no longer runs all its LPs as long as its slowest one needs.
    """
    kernel = _batched_solver(method, group=SIMPLEX_GROUP_LPS)
    first = n_iter if method == "simplex" else min(n_iter, CPU_FIRST_SEGMENT)
    wanted = tuple(outputs)
    # the residual decides which LPs the second segment solves again
    outputs = wanted + (2,) if first < n_iter and 2 not in wanted else wanted
    piece_lps = SIMPLEX_PIECE_LPS if method == "simplex" else CPU_CHUNK_LPS
    arrays = args[:8]
    n_lps = math.prod(batch)
    shape = batch
    host = [np.asarray(a) for a in arrays]
    if not batch:  # one LP: a batch of one, so it too runs in the piece shape
        batch, host = (1,), [a[None] for a in host]

    def solve(flat, n_real, budget):
        """Outputs ``(piece_lps, ...)`` of the LPs at flat batch indices ``flat``, of which the
        first ``n_real`` are wanted (the simplex skips the groups past them)."""
        multi = np.unravel_index(flat, batch)
        sub = []
        for a, n_core in zip(host, _CORE_NDIM):
            lead = a.shape[:a.ndim - n_core]  # as many axes as batch (see _prepare), each full or 1
            sub.append(a[tuple(m if d > 1 else np.zeros_like(m) for m, d in zip(multi, lead))])
        real = {"n_real": n_real} if method == "simplex" else {}
        out = kernel(*sub, np.asarray(args[8]), edges=edges, soft=soft, n_iter=budget, **real)
        return [np.asarray(out[k]) for k in outputs]

    def run(indices, budget):
        """Yields ``(idx, outputs)`` for the pieces of ``indices``, solved by the worker threads."""
        return map_on_cpu_workers(lambda piece: (piece[0], solve(piece[1], len(piece[0]), budget)),
                                  list(_padded_pieces(indices, piece_lps)))

    outs = None
    for idx, res in run(np.arange(n_lps), first):
        if outs is None:
            outs = [np.empty((n_lps,) + r.shape[1:], r.dtype) for r in res]
        rows = slice(idx[0], idx[0] + len(idx))  # consecutive: a slice copies faster than an index
        for o, r in zip(outs, res):
            o[rows] = r[:len(idx)]
    if first < n_iter:
        residual = outs[outputs.index(2)]
        for idx, res in run(np.flatnonzero(~(residual < _FREEZE_TOL[host[0].dtype])), n_iter):
            for o, r in zip(outs, res):
                o[idx] = r[:len(idx)]
    by_index = dict(zip(outputs, outs))
    return tuple(by_index[k].reshape(shape + by_index[k].shape[1:]) for k in wanted)


# Threads that solve CPU pieces at once. One 64-LP piece keeps about 1.2 of 2 cores busy (XLA's
# intra-op parallelism has little to split in it), so pieces run side by side, one per core, plus
# one whose Python side (gathers, dispatch) overlaps the others' arithmetic. Measured on 2 cores,
# 8,192 LPs: 1.0-1.2e4 LP/s with 1 thread, 2.0-2.3e4 with 2, 2.3-2.5e4 with 3, 2.2-2.3e4 with 4.
CPU_WORKERS = (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)) + 1
_POOL = None


def map_on_cpu_workers(fn, items):
    """``fn`` over ``items`` (a list), in order, on ``CPU_WORKERS`` threads: for independent
    jitted CPU calls, which release the GIL. Each worker takes the caller's x64 and default-device
    settings, which JAX keeps per thread. (The fused kernel's XLA lanes gained nothing from it:
    6.0e3 LP/s with two workers, 6.9e3 with one, 8,192 LPs on 2 cores.)"""
    global _POOL
    # the public probe of the x64 setting in force (context managers included)
    x64 = jax.dtypes.canonicalize_dtype(np.float64) == np.float64
    device = getattr(jax.config, "jax_default_device", None)

    def in_worker(item):
        with jax.enable_x64(x64), jax.default_device(device):
            return fn(item)

    if len(items) < 2 or CPU_WORKERS < 2:
        return map(in_worker, items)
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=CPU_WORKERS, thread_name_prefix="jaxforce-cpu")
    return _POOL.map(in_worker, items)


# --------------------------------------------------------------------------------------------
# Host-side validation and the public functions.
# --------------------------------------------------------------------------------------------


try:
    from jax import shard_map as _shard_map
except ImportError:  # pragma: no cover - older JAX
    from jax.experimental.shard_map import shard_map as _shard_map

try:  # jax.core.Tracer moved in newer JAX releases
    from jax.core import Tracer as _Tracer
except ImportError:  # pragma: no cover
    from jax._src.core import Tracer as _Tracer


def _is_concrete(x):
    return not isinstance(x, _Tracer)


# A call whose inputs live on an accelerator is checked there, all its arrays together: one fused
# reduction, and one transfer of a few scalars back. Checked one by one, each array below the
# size rule was copied to the host and each above it cost a synchronizing reduction: on two H200
# hosts (forty-second session) that took 10-17 ms for 131,072 LPs already on the device, against
# 2 ms for their pivots; fused, 4 ms. A call whose accelerator arrays all hold fewer entries than
# this is checked in NumPy, which needs no compilation per shape.
DEVICE_CHECK_MIN_SIZE = 1 << 18


def _arrays_to_check_on_device(named):
    """The concrete, non-empty accelerator arrays among ``named`` (name -> array), if one of them
    holds at least :data:`DEVICE_CHECK_MIN_SIZE` entries; else none."""
    on_device = {k: v for k, v in named.items()
                 if isinstance(v, jax.Array) and _is_concrete(v) and v.size
                 and any(d.platform != "cpu" for d in v.devices())}
    if not on_device or max(v.size for v in on_device.values()) < DEVICE_CHECK_MIN_SIZE:
        return {}
    return on_device


def _fact_layout(names, unit):
    """The ``(name, fact)`` pairs that :func:`_facts_on_device` stacks, in its order."""
    norms = ("smallest squared norm", "largest squared norm")
    return tuple((name, fact) for name in names for fact in ("finite", "min") + (norms if name in unit else ()))


@functools.partial(jax.jit, static_argnames="unit")
def _facts_on_device(arrays, unit):
    """:func:`_fact_layout`'s facts of ``arrays`` (name -> array) as one vector: per array whether
    all entries are finite (1 or 0) and its smallest entry, and for the names in ``unit`` the
    smallest and largest squared norm over the last axis. One vector, so that fetching it is one
    transfer (a tree of scalars was one transfer each, 17 on the benchmark's calls)."""
    def facts(name, a):
        out = [jnp.all(jnp.isfinite(a)), jnp.min(a)]
        if name in unit:
            squared = jnp.sum(a * a, axis=-1)
            out += [jnp.min(squared), jnp.max(squared)]
        return out

    values = [v for name in sorted(arrays) for v in facts(name, arrays[name])]
    # the widest dtype among them: a float32 or float64 entry, and 0 or 1, convert exactly
    dtype = jnp.result_type(*(v.dtype for v in values), jnp.float32)
    return jnp.stack([v.astype(dtype) for v in values])


def _dispatch_facts(named, unit=("normals",)):
    """:func:`_facts_on_device` of :func:`_arrays_to_check_on_device`'s arrays, dispatched but not
    fetched: ``(layout, vector)`` for :func:`_fetch_facts`, or ``None`` where none are checked
    there."""
    arrays = _arrays_to_check_on_device(named)
    if not arrays:
        return None
    unit = tuple(k for k in unit if k in arrays)
    return _fact_layout(sorted(arrays), unit), _facts_on_device(arrays, unit=unit)


def _fetch_facts(pending):
    """:func:`_dispatch_facts`'s facts on the host: name -> {fact: float} with
    :func:`_fact_layout`'s facts ("finite" is 1.0 or 0.0); ``{}`` for ``None``."""
    if pending is None:
        return {}
    layout, vector = pending
    facts = {}
    for (name, fact), value in zip(layout, np.asarray(jax.device_get(vector)).tolist()):
        facts.setdefault(name, {})[fact] = value
    return facts


def _device_facts(named, unit=("normals",)):
    """:func:`_dispatch_facts`, fetched (:func:`_fetch_facts`)."""
    return _fetch_facts(_dispatch_facts(named, unit))


def _check_finite(name, value, facts=None):
    """A concrete array with a NaN or inf raises, naming the first. ``facts``: those of
    :func:`_device_facts`, used where they hold ``name``; otherwise the check runs in NumPy."""
    if not _is_concrete(value):
        return
    fact = (facts or {}).get(name)
    ok = bool(fact["finite"]) if fact else bool(np.all(np.isfinite(value)))
    if not ok:
        arr = np.asarray(value)
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name} contains NaN or inf (first at index {tuple(int(i) for i in bad)})")


def _check_unit(name, vectors, facts=None):
    """Concrete vectors ``(..., 3)`` whose norm is off 1 by more than ``_UNIT_TOL`` raise, naming
    the first. Compared as squared norms against the squared bounds (the same test, monotone in
    the norm, without a square root per vector: 4x faster on 1M LPs' normals)."""
    if not _is_concrete(vectors) or np.size(vectors) == 0:
        return
    low, high = (1.0 - _UNIT_TOL) ** 2, (1.0 + _UNIT_TOL) ** 2
    fact = (facts or {}).get(name)
    if fact:
        smallest, largest = fact["smallest squared norm"], fact["largest squared norm"]
    else:
        squared = np.einsum("...i,...i->...", *(np.asarray(vectors),) * 2)
        smallest, largest = squared.min(), squared.max()
    if low <= smallest and largest <= high:
        return
    norms = np.linalg.norm(np.asarray(vectors, dtype=float), axis=-1)  # the exact test, to name one
    bad = np.argwhere(np.abs(norms - 1.0) > _UNIT_TOL)
    if not len(bad):  # within the bounds but for the squares' rounding
        return
    bad = bad[0]
    raise ValueError(f"{name} must be unit vectors; {name}{tuple(int(i) for i in bad)} has norm "
                     f"{norms[tuple(bad)]:.6g}")


def _as_per_contact(name, value, C):
    """Scalar or ``(..., C)`` per-contact parameter -> array with a trailing contact axis."""
    arr = value if isinstance(value, jax.Array) else np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.shape[-1] not in (1, C):
        raise ValueError(f"{name} must be a scalar or (..., C={C}); got shape {arr.shape}")
    return arr


def _check_sign(name, arr, *, positive, facts=None):
    """A per-contact parameter with a NaN or inf, or whose smallest entry is <= 0 (``positive``)
    or < 0, raises."""
    _check_finite(name, arr, facts)
    if _is_concrete(arr) and np.size(arr):
        fact = (facts or {}).get(name)
        smallest = fact["min"] if fact else float(np.min(arr))
        if positive and smallest <= 0:
            raise ValueError(f"{name} must be > 0; got min {smallest:.6g}")
        if not positive and smallest < 0:
            raise ValueError(f"{name} must be >= 0; got min {smallest:.6g}")


def _is_point_contact(torsion):
    return torsion is None or (isinstance(torsion, numbers.Real) and float(torsion) == 0.0)


def _prepare(points, normals, wrench, mu, fmax, edges, torsion, s_max, limits, dtype):
    """Validate on the host and bring every argument to (batch..., per-problem...) form."""
    *prepared, check_values = _prepare_deferred(points, normals, wrench, mu, fmax, edges, torsion, s_max, limits,
                                                dtype)
    check_values()
    return tuple(prepared)


def _prepare_deferred(points, normals, wrench, mu, fmax, edges, torsion, s_max, limits, dtype):
    """:func:`_prepare`'s outputs, its shape checks done, and a function that runs its value checks
    (NaN or inf, unit normals, signs), raising as :func:`_prepare` would. For a large call on an
    accelerator the checks' one reduction is dispatched here, before the solve, and fetched when the
    function is called: called after the solve is dispatched, the fetch waits only for that
    reduction, and the device runs on instead of idling through the host's round trip (an H100's
    trace of 1,048,576 LPs, sixty-first session: 3.0 ms idle after the facts' transfer, before the
    casts). Call it before using any output."""
    if dtype is None:
        dtype = np.float64
    dtype = np.dtype(dtype)
    if dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ValueError(f"dtype must be float32 or float64; got {dtype}")
    if not isinstance(edges, numbers.Integral) or isinstance(edges, bool) or edges < 3:
        raise ValueError(f"edges must be an integer >= 3; got {edges!r}")
    edges = int(edges)
    if not isinstance(s_max, numbers.Real) or not np.isfinite(s_max) or s_max <= 0:
        raise ValueError(f"s_max must be a finite number > 0; got {s_max!r}")

    def as_array(value):
        return value if isinstance(value, jax.Array) else np.asarray(value, dtype=float)

    soft = not _is_point_contact(torsion)
    if limits is not None and (not isinstance(limits, (tuple, list)) or len(limits) != 2):
        raise ValueError("limits must be a pair (H, h) or None")
    named = dict(points=points, normals=normals, wrench=wrench, mu=mu, fmax=fmax)
    if soft:
        named["torsion"] = torsion
    if limits is not None:
        named["limits H"], named["limits h"] = limits
    named = {k: as_array(v) for k, v in named.items()}
    pending = _dispatch_facts(named)  # every accelerator array's checks in one reduction and transfer

    points, normals, wrench = named["points"], named["normals"], named["wrench"]
    if points.ndim < 2 or points.shape[-1] != 3 or points.shape[-2] < 1:
        raise ValueError(f"points must be (..., C, 3) with C >= 1; got shape {points.shape}")
    C = points.shape[-2]
    if normals.ndim < 2 or normals.shape[-2:] != (C, 3):
        raise ValueError(f"normals must be (..., C={C}, 3) like points; got shape {normals.shape}")
    if wrench.ndim < 1 or wrench.shape[-1] != 6:
        raise ValueError(f"wrench must be (..., 6) [force; torque]; got shape {wrench.shape}")
    signs = {"mu": True, "fmax": True, "torsion": False}  # name -> must be > 0 (else >= 0)
    per_contact = {name: _as_per_contact(name, named[name], C) for name in signs if name in named}
    mu, fmax = per_contact["mu"], per_contact["fmax"]
    torsion = per_contact["torsion"] if soft else np.zeros((1,))
    K = generators_per_contact(edges, soft)
    if limits is None:
        H = np.zeros((0, C * K))
        h = np.zeros((0,))
    else:
        H, h = named["limits H"], named["limits h"]
        if H.ndim < 2 or H.shape[-1] != C * K:
            raise ValueError(f"limits H must be (..., m, C*K={C * K}); got shape {H.shape}")
        if h.ndim < 1 or h.shape[-1] != H.shape[-2]:
            raise ValueError(f"limits h must be (..., m={H.shape[-2]}); got shape {h.shape}")

    def check_values():
        facts = _fetch_facts(pending)
        for name in ("points", "normals", "wrench"):
            _check_finite(name, named[name], facts)
        _check_unit("normals", normals, facts)
        for name, array in per_contact.items():
            _check_sign(name, array, positive=signs[name], facts=facts)
        if limits is not None:
            _check_finite("limits H", H, facts)
            _check_finite("limits h", h, facts)
            smallest_h = facts["limits h"]["min"] if "limits h" in facts else (
                float(np.min(np.asarray(h))) if _is_concrete(h) and np.size(h) else 0.0)
            if smallest_h < 0:
                raise ValueError("limits h must be >= 0, so that lam = 0 (no load) stays feasible")

    core = {"points": 2, "normals": 2, "wrench": 1, "mu": 1, "fmax": 1, "torsion": 1, "H": 2, "h": 1}
    arrays = {"points": points, "normals": normals, "wrench": wrench, "mu": mu, "fmax": fmax,
              "torsion": torsion, "H": H, "h": h}
    leads = {k: arrays[k].shape[: arrays[k].ndim - core[k]] for k in arrays}
    try:
        batch = np.broadcast_shapes(*leads.values())
    except ValueError:
        raise ValueError(
            "leading (batch) axes do not broadcast: " + ", ".join(f"{k} {v}" for k, v in leads.items())
        ) from None
    n_lead = len(batch)
    shapes = []  # per array: its shape with the batch's rank, and that with C contacts per contact
    for k, a in arrays.items():
        lead = leads[k]
        shape = (1,) * (n_lead - len(lead)) + tuple(lead) + tuple(a.shape[a.ndim - core[k]:])
        shapes.append((shape, shape[:-1] + (C,) if k in ("mu", "fmax", "torsion") else shape))
    values = [a if isinstance(a, jax.Array) else np.asarray(a, dtype) for a in arrays.values()]
    if pending is not None:  # a large call on an accelerator: its casts, reshapes and broadcasts as one program
        out = list(_cast_and_shape(values, shapes=tuple(shapes), dtype=dtype))
    else:  # one small op each, compiled once per shape and shared across calls
        out = [jnp.broadcast_to(jnp.reshape(jnp.asarray(a, dtype), shape), final)
               for a, (shape, final) in zip(values, shapes)]
    return out, dict(edges=edges, soft=soft), batch, dtype, check_values


@functools.partial(jax.jit, static_argnames=("shapes", "dtype"))
def _cast_and_shape(arrays, shapes, dtype):
    """``arrays`` cast to ``dtype``, reshaped and broadcast: ``shapes`` holds (reshape, broadcast)
    pairs. One dispatch for what were ~20 eager ops on accelerator inputs."""
    return [jnp.broadcast_to(jnp.reshape(jnp.asarray(a, dtype), shape), final) for a, (shape, final) in
            zip(arrays, shapes)]


def solve_safety_factor(points, normals, wrench, *, mu, fmax, edges=8, torsion=0.0, s_max=10.0,
                        limits=None, dtype=None, n_iter=None, method="structured") -> SafetyFactorSolution:
    """Solve safety-factor LPs, with diagnostics.

    Args:
      points: ``(..., C, 3)`` contact points relative to the wrench's reference point [m].
      normals: ``(..., C, 3)`` unit inward contact normals.
      wrench: ``(..., 6)`` external wrench ``[f; tau]`` the contacts must balance [N, N m].
      mu: friction coefficient, scalar or ``(..., C)``, > 0.
      fmax: per-contact normal-force limit [N], scalar or ``(..., C)``, > 0.
      edges: friction pyramid edges ``k >= 3``.
      torsion: soft-finger coefficient gamma [m], scalar or ``(..., C)``; the python scalar 0.0
        or ``None`` means point contacts (no torsion columns), anything else soft fingers.
      s_max: cap on ``s`` (> 0); a load the grasp resists ``s_max`` times or more returns it.
      limits: ``None`` or ``(H (..., m, C*K), h (..., m))``, extra ``H lam <= h`` with ``h >= 0``.
      dtype: ``None`` (float64, the library default) or float32.
      n_iter: most interior-point iterations (a batch stops once all its LPs are frozen), or
        simplex pivots per LP; ``None``: :data:`N_ITERATIONS` or ``simplex.MAX_PIVOTS``, measured
        to suffice.
      method: ``"structured"`` (the interior-point method: multipliers near the analytic centre
        of the optimal face) or ``"simplex"`` (:mod:`jaxforce.simplex`: an exact vertex and its
        multipliers, several times faster on a CPU). Both certify ``status`` from the data.

    Leading axes ``...`` of every argument broadcast against each other; axes of size 1 are
    shared, not copied (e.g. points ``(n_cfg, 1, C, 3)`` with wrench ``(n_cfg, n_w, 6)``).

    Returns:
      :class:`SafetyFactorSolution` with leading axes the broadcast batch shape.
    """
    s, status, residual, lam, dual, _, _ = _solve_lps(points, normals, wrench, mu, fmax, edges, torsion, s_max,
                                                      limits, dtype, method, n_iter)
    return SafetyFactorSolution(s, status, residual, lam, dual)


def _solve_lps(points, normals, wrench, mu, fmax, edges, torsion, s_max, limits, dtype, method, n_iter=None,
               outputs=None):
    """:func:`solve_safety_factor`'s work: the kernel's outputs, all seven as JAX arrays, or
    ``outputs`` (indices into them) as NumPy arrays (see :func:`_solve_chunked`)."""
    if method not in ("structured", "simplex"):
        raise ValueError(f"method must be 'structured' or 'simplex'; got {method!r}")
    if n_iter is None:
        from . import simplex

        n_iter = simplex.MAX_PIVOTS if method == "simplex" else N_ITERATIONS
    with jax.enable_x64(True):
        args, static, batch, dtype, check_values = _prepare_deferred(points, normals, wrench, mu, fmax, edges,
                                                                     torsion, s_max, limits, dtype)
        return _solve_chunked(*args, jnp.asarray(s_max, dtype), n_iter=int(n_iter), method=method, outputs=outputs,
                              check_values=check_values, **static)


def safety_factor(points, normals, wrench, *, mu, fmax, edges=8, torsion=0.0, s_max=10.0, limits=None,
                  dtype=None):
    """Safety factors ``s* (...,)`` of contact sets against wrenches (``s* >= 1``: stable).

    Arguments as :func:`solve_safety_factor`. Differentiable (``jax.grad``/``jax.jvp``, under
    ``jax.enable_x64`` for float64) with respect to points, normals, wrench, mu, fmax, torsion
    and limits, by LP sensitivity (envelope theorem on the Lagrangian at the solver's primal-dual
    optimum), not through the iterations:
    ``ds* = y^T (dG lam + s* dw) + sum_c pu_c (dfmax_c - 0) + pr^T (dh - dH lam)``.
    Where ``s* = s_max`` the gradient is zero. At a degenerate optimum (non-unique multipliers)
    the result is the directional derivative for the multipliers the IPM converged to (near the
    analytic centre of the optimal face): a valid subgradient-type element, not a unique gradient.
    """
    with jax.enable_x64(True):
        args, static, batch, dt = _prepare(points, normals, wrench, mu, fmax, edges, torsion, s_max, limits, dtype)
        return _differentiable_s(*args, jnp.asarray(s_max, dt), static["edges"], static["soft"], N_ITERATIONS)


@functools.partial(jax.custom_jvp, nondiff_argnums=(9, 10, 11))
def _differentiable_s(points, normals, wrench, mu, fmax, torsion, H, h, s_max, edges, soft, n_iter):
    return _solve_chunked(points, normals, wrench, mu, fmax, torsion, H, h, s_max, edges=edges, soft=soft,
                          n_iter=n_iter)[0]


@_differentiable_s.defjvp
def _differentiable_s_jvp(edges, soft, n_iter, primals, tangents):
    points, normals, wrench, mu, fmax, torsion, H, h, s_max = primals
    s, _, _, lam, y, pu, pr = _solve_chunked(*primals, edges=edges, soft=soft, n_iter=n_iter)
    s, lam, y, pu, pr = (jax.lax.stop_gradient(a) for a in (s, lam, y, pu, pr))
    C = points.shape[-2]
    K = generators_per_contact(edges, soft)

    def lagrangian(points, normals, wrench, mu, fmax, torsion, H, h):
        G = contact_generators(points, normals, mu, edges=edges, torsion=torsion if soft else None)  # (.., C, K, 6)
        G = G.reshape(G.shape[:-3] + (C * K, 6))
        balance = jnp.sum(G * lam[..., :, None], axis=-2) + s[..., None] * wrench
        value = jnp.sum(y * balance, axis=-1)
        value = value + jnp.sum(pu * (fmax - jnp.sum(lam.reshape(lam.shape[:-1] + (C, K)), axis=-1)), axis=-1)
        if H.shape[-2]:
            value = value + jnp.sum(pr * (h - jnp.sum(H * lam[..., None, :], axis=-1)), axis=-1)
        return value

    _, ds = jax.jvp(lagrangian, primals[:8], tangents[:8])
    saturated = s >= s_max * (1.0 - 1e-9)
    ds = jnp.where(saturated, 0.0, jnp.broadcast_to(ds, s.shape))
    return s, ds


# --------------------------------------------------------------------------------------------
# Mixed precision: float32 everywhere, float64 where the decision s* >= 1 is uncertain.
# --------------------------------------------------------------------------------------------

# Relative band around s = 1 re-solved in float64 (float32's error on well-conditioned LPs is
# ~1e-3, see experiments/solver_notes.md).
MIXED_BAND = 0.05
# A float32 solve is trusted only below this scaled residual (its CONVERGED tolerance, 1e-4, let
# 3 of 450 ill-conditioned test LPs through with the wrong decision; 1e-5 let none).
MIXED_RESIDUAL = 1e-5


# LPs the certified paths handed on, since the process started or the last reset: to the float64
# interior-point re-solve, to HiGHS, and of those, the ones HiGHS solved only at its default
# tolerances (_highs_safety_factor). Long streams report them per chunk.
_FALLBACKS = collections.Counter()
_FALLBACKS_LOCK = threading.Lock()  # the stability stages solve from worker threads


def _count_fallback(kind, n=1):
    with _FALLBACKS_LOCK:
        _FALLBACKS[kind] += int(n)


def fallback_counts(reset=False):
    """How many LPs :func:`certified_safety_factor` and :func:`safety_factor_mixed` solved again,
    as ``{"float64": ..., "highs": ..., "highs_default_tolerances": ...}``: re-solved by the
    float64 interior-point method, then by HiGHS, and of those, solved by HiGHS only at its
    default tolerances and certified by weak duality. Counted since the process started, or
    since the last call with ``reset=True`` (which zeroes them after reading)."""
    with _FALLBACKS_LOCK:
        counts = {kind: _FALLBACKS[kind] for kind in ("float64", "highs", "highs_default_tolerances")}
        if reset:
            _FALLBACKS.clear()
    return counts


def _highs_safety_factor(points, normals, wrench, mu, fmax, torsion, H, h, s_max, *, edges, soft):
    """``s*`` of one LP by HiGHS (``scipy.optimize.linprog``), from the library's generators: the
    last resort for an LP the interior-point method leaves INACCURATE."""
    from scipy.optimize import linprog

    # s* is unchanged when lam, fmax and h are divided by |w| along with w. Solved that way, HiGHS's
    # absolute feasibility tolerance is relative to the load: a load a million times below the
    # grasp's capacity can no longer pass as balanced by nothing.
    scale = float(np.linalg.norm(wrench))
    if scale == 0.0:
        return float(s_max)  # nothing to balance
    wrench, fmax, h = wrench / scale, fmax / scale, h / scale
    C = points.shape[0]
    G = np.asarray(contact_generators(points, normals, mu, edges=edges, torsion=torsion if soft else None))
    G = G.reshape(-1, 6).T  # (6, C*K), contact-major columns
    K = G.shape[1] // C
    budget = np.kron(np.eye(C), np.ones((1, K)))
    A_ub = np.vstack([budget, H]) if len(h) else budget
    b_ub = np.concatenate([fmax, h])
    A_ub = np.hstack([A_ub, np.zeros((len(b_ub), 1))])  # s takes part in no inequality row
    cost = np.zeros(C * K + 1)
    cost[-1] = -1.0
    A_eq = np.hstack([G, wrench[:, None]])

    def solve(options):
        return linprog(cost, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=np.zeros(6),
                       bounds=[(0, None)] * (C * K) + [(0, s_max)], method="highs", options=options)

    res = solve(dict(primal_feasibility_tolerance=1e-9, dual_feasibility_tolerance=1e-9))
    if res.status == 0:
        return min(max(-res.fun, 0.0), float(s_max))
    # One of the first 4.7e7 LPs of experiments/bench_streaming.py stalled HiGHS at those tight
    # tolerances ("model status Unknown") and solved at its defaults (1e-7). Such an answer is kept
    # only where its own equality multipliers certify it: by weak duality they bound s* from above
    # (see dual_bound), and that bound must meet the primal value.
    loose = solve({})
    if loose.status == 0:
        s = -loose.fun
        y = loose.eqlin.marginals
        contacts = dict(mu=mu, fmax=fmax, edges=edges, torsion=torsion if soft else 0.0)
        bound = float(min(dual_bound(points, normals, wrench, sign * y, **contacts) for sign in (1, -1)))
        if abs(bound - s) <= 1e-6 * max(1.0, s):
            _count_fallback("highs_default_tolerances")
            return min(max(min(s, bound), 0.0), float(s_max))
    uncertified = "" if loose.status else f" (s = {-loose.fun:.9g}, but its dual bound is {bound:.9g})"
    raise RuntimeError(f"HiGHS failed on a safety-factor LP: {res.message}; at HiGHS's default tolerances: "
                       f"{loose.message}{uncertified}")


def _resolve_float64(idx, batch, points, normals, wrench, mu, fmax, edges, torsion, s_max, limits):
    """Re-solve the LPs at flat indices ``idx`` of the broadcast ``batch`` in float64 with three
    times the iterations, then by HiGHS those still not CONVERGED. Returns their ``s*`` (NumPy)."""

    def pick(a, n_core, per_contact=False):
        """The subset's entries of ``a``, gathered where ``a`` lives: an accelerator array is
        indexed there and only the subset comes to the host, and nothing is broadcast to the
        batch. (Copied whole, as before, a 4M-LP chunk that re-solved one LP took ~1.4 s longer
        and 1.3 GB more host memory than the others in the H200's stream.)"""
        if not isinstance(a, jax.Array):
            a = np.asarray(a, dtype=float)
        if per_contact and a.ndim == 0:
            return np.asarray(a, dtype=float)
        core = a.shape[a.ndim - n_core:]
        lead = a.shape[: a.ndim - n_core]
        skipped = len(batch) - len(lead)  # batch axes that ``a`` lacks (broadcast from the left)
        index = tuple(at[skipped + i] if n > 1 else np.zeros_like(padded) for i, n in enumerate(lead))
        return np.broadcast_to(np.asarray(a[index], dtype=float), (size,) + core)

    # Pad the subset to a power of two (>= 64) so re-solves reuse a few compiled shapes.
    size = max(64, 1 << int(np.ceil(np.log2(idx.size))))
    padded = np.concatenate([idx, np.full(size - idx.size, idx[0])])
    at = np.unravel_index(padded, batch) if batch else ()  # the subset's index along each batch axis
    sub = dict(points=pick(points, 2), normals=pick(normals, 2), wrench=pick(wrench, 1), mu=pick(mu, 1, True),
               fmax=pick(fmax, 1, True), torsion=torsion if _is_point_contact(torsion) else pick(torsion, 1, True),
               limits=None if limits is None else (pick(limits[0], 2), pick(limits[1], 1)))
    s, status = _solve_lps(sub["points"], sub["normals"], sub["wrench"], sub["mu"], sub["fmax"], edges, sub["torsion"],
                           s_max, sub["limits"], None, "structured", 3 * N_ITERATIONS, outputs=(0, 1))
    s = s[: idx.size].copy()
    stuck = np.flatnonzero(status[: idx.size] != Status.CONVERGED)
    _count_fallback("float64", idx.size)
    _count_fallback("highs", stuck.size)
    if stuck.size:
        with jax.enable_x64(True):
            args, static, _, _ = _prepare(sub["points"], sub["normals"], sub["wrench"], sub["mu"], sub["fmax"], edges,
                                          sub["torsion"], s_max, sub["limits"], np.float64)
        arrays = [np.broadcast_to(np.asarray(a), (size,) + a.shape[1:]) for a in args]
        for k in stuck:
            s[k] = _highs_safety_factor(*(a[k] for a in arrays), s_max, **static)
    return s


# The kernel of the first solve in certified_safety_factor and safety_factor_mixed:
# "structured" (_lp_kernel, XLA), "fused" (jaxforce.fused: one Pallas kernel on a GPU; see its
# docstring and experiments/solver_notes.md for when it pays) or "simplex" (jaxforce.simplex).
# JAXFORCE_SOLVER sets the default.
METHODS = ("structured", "fused", "simplex")


def _default_method():
    """``$JAXFORCE_SOLVER``, else the simplex: on a CPU 5-6x faster than the interior-point
    method, and on a GPU (its block kernel, :data:`jaxforce.simplex.GPU_KERNEL`) 2.0-2.5x at
    1,048,576 LPs on an H200 (experiments/solver_notes.md)."""
    method = os.environ.get("JAXFORCE_SOLVER", "simplex")
    if method not in METHODS:
        raise ValueError(f"JAXFORCE_SOLVER must be one of {METHODS}; got {method!r}")
    return method


def _first_solve(points, normals, wrench, mu, fmax, edges, torsion, s_max, limits, dtype, method, want_dual=False):
    """``(s, status, residual, dual)`` as NumPy, by ``method``; ``dual`` is the equality rows'
    multipliers ``y (..., 6)`` where ``want_dual``, else ``None``. With "fused", LPs with limits
    (H rows; the fused kernel has none) take the structured kernel, and a batch small enough for
    the host CPU (:func:`host_device_for`) the simplex."""
    if method is None:
        method = _default_method()
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS} or None; got {method!r}")
    kernel = method
    if method == "fused":
        from . import fused

        kernel = "structured"  # for LPs with limits
        with jax.enable_x64(True):
            args, static, batch, _ = _prepare(points, normals, wrench, mu, fmax, edges, torsion, s_max, None, dtype)
            if host_device_for(math.prod(batch)) is not None:  # a small batch runs on the host CPU: the simplex
                kernel = "simplex"
            elif limits is None:
                out = fused.solve_fused(*args[:6], n_iter=N_ITERATIONS, s_max=s_max, **static)
                dual = fused.dual_in_original_rows(out[4], *args[:6], s_max, **static) if want_dual else None
                return tuple(np.asarray(o) for o in out[:3]) + (None if dual is None else np.asarray(dual),)
    out = _solve_lps(points, normals, wrench, mu, fmax, edges, torsion, s_max, limits, dtype, kernel,
                     outputs=(0, 1, 2, 4) if want_dual else (0, 1, 2))
    return out[:3] + (out[3] if want_dual else None,)


def certified_safety_factor(points, normals, wrench, *, mu, fmax, edges=8, torsion=0.0, s_max=10.0, limits=None,
                            dtype=None, method=None, return_dual=False):
    """Safety factors ``s* (...,)`` whose every value comes from a CONVERGED solve.

    Arguments as :func:`safety_factor` (host arrays; not traceable, not differentiable). Every LP
    is solved in ``dtype``; those not CONVERGED (see :class:`Status`) are solved again in float64
    with three times the iterations, and any still not CONVERGED by HiGHS. The stability
    functions use this, so that no decision rests on an inaccurate solve. ``method`` picks the
    first solve's kernel (:data:`METHODS`; default ``$JAXFORCE_SOLVER``, else ``"simplex"``).
    Returns float64 NumPy; with ``return_dual`` also ``y (..., 6)``, the first solve's multipliers
    of the equality rows, for :func:`dual_bound` (NaN for the LPs solved again). Any ``y`` gives
    a valid bound; this one is near-optimal.
    """
    s, status, _, dual = _first_solve(points, normals, wrench, mu, fmax, edges, torsion, s_max, limits, dtype, method,
                                      want_dual=return_dual)
    s = np.array(s, dtype=np.float64)  # a writable copy
    idx = np.flatnonzero(status.ravel() != Status.CONVERGED)
    if idx.size:
        flat = s.reshape(-1)
        flat[idx] = _resolve_float64(idx, s.shape, points, normals, wrench, mu, fmax, edges, torsion, s_max, limits)
        s = flat.reshape(s.shape)
    if not return_dual:
        return s
    y = np.full(s.shape + (6,), np.nan) if dual is None else np.array(dual, dtype=np.float64)
    y.reshape(-1, 6)[idx] = np.nan
    return s, y


def dual_bound(points, normals, wrench, y, *, mu, fmax, edges=8, torsion=0.0):
    """Upper bounds on ``s*`` by weak duality, from any dual vectors ``y (..., 6)``.

    For ``G lam + s w = 0`` with ``lam >= 0`` and per-contact budgets ``sum_k lam_ck <= fmax_c``,
    ``s (-w . y) = sum lam_ck (g_ck . y) <= sum_c fmax_c max(0, max_k g_ck . y)``, the support of
    the grasp's wrench set in direction ``y``. So ``s* <= support(y) / (-w . y)`` wherever
    ``-w . y > 0``, for every ``y``: no optimality or feasibility of ``y`` is needed, and ``H``
    rows only shrink the feasible set, so the bound holds with limits too. One LP's optimal ``y``
    is its grasp's weakest direction, and it bounds the grasp's other loads as well (the
    stability stages use this to skip LPs whose load certainly fails).

    Arguments as :func:`solve_safety_factor` (broadcasting leading axes; ``torsion`` ``0.0`` or
    ``None``: point contacts). Returns float64 NumPy ``(...,)``, ``inf`` where ``-w . y <= 0`` or
    ``y`` is not finite. Computed in float64: its rounding (~1e-15 relative) is far below the
    margins the callers demand.
    """
    soft = not _is_point_contact(torsion)
    arrays = [np.asarray(a, dtype=np.float64) for a in (points, normals, wrench, y, mu, fmax,
                                                         torsion if soft else 0.0)]
    # One jitted XLA pass on the default device: the stability stages bound millions of loads,
    # and NumPy's temporaries made that a host-bound share of a GPU plan.
    with jax.enable_x64(True):
        return np.asarray(_dual_bound_jit(*arrays, edges=int(edges), soft=soft))


@functools.partial(jax.jit, static_argnames=("edges", "soft"))
def _dual_bound_jit(points, normals, wrench, y, mu, fmax, torsion, *, edges, soft):
    # Without forming the generators: [d; p x d] . y = d . z with z = y_f + y_tau x p, and
    # d_l = n + mu (cos_l t1 + sin_l t2), so max_l d_l . z = n . z + mu max_l (cos_l t1.z + sin_l t2.z);
    # the torsion columns [n; p x n +- gamma n] reach n . z + gamma |n . y_tau|.
    t1, t2 = tangent_basis(normals)
    y_f, y_tau = y[..., None, :3], y[..., None, 3:]
    z = y_f + jnp.cross(y_tau, points)  # (..., C, 3)
    along, a, b = (jnp.sum(e * z, axis=-1) for e in (normals, t1, t2))
    cos_l, sin_l = edge_angles(edges)
    sideways = jnp.max(cos_l * a[..., None] + sin_l * b[..., None], axis=-1)
    reach = along + mu * sideways  # (..., C)
    if soft:
        twist = jnp.abs(jnp.sum(normals * y_tau, axis=-1))
        reach = jnp.maximum(reach, along + torsion * twist)
    support = jnp.sum(jnp.broadcast_to(fmax, reach.shape) * jnp.maximum(reach, 0.0), axis=-1)
    push = -jnp.sum(wrench * y, axis=-1)
    finite = jnp.all(jnp.isfinite(y), axis=-1) & (push > 0)
    return jnp.where(finite, support / jnp.where(finite, push, 1.0), jnp.inf)


def safety_factor_mixed(points, normals, wrench, *, mu, fmax, edges=8, torsion=0.0, s_max=10.0, limits=None,
                        band=MIXED_BAND, return_info=False, method=None):
    """Safety factors solved in float32, re-solved in float64 where the decision is uncertain.

    Every LP is solved in float32; those that are not CONVERGED, whose residual exceeds
    :data:`MIXED_RESIDUAL`, or whose ``s`` lies within ``band`` (relative) of 1 are solved again in
    float64 (and by HiGHS where float64 does not converge either, as
    :func:`certified_safety_factor`), so decisions
    ``s >= 1`` follow float64's wherever float32 is unsure. Arguments as :func:`safety_factor`
    (host arrays; not differentiable). Returns ``s (...,)`` as float64 NumPy, and with
    ``return_info`` also a dict (``rechecked_share``, ``band``, ``n_rechecked``). ``method``: the
    float32 solve's kernel, as :func:`certified_safety_factor`.
    """
    if not (np.isfinite(band) and band >= 0):
        raise ValueError(f"band must be finite and >= 0; got {band!r}")
    s, status, residual, _ = _first_solve(points, normals, wrench, mu, fmax, edges, torsion, s_max, limits,
                                          np.float32, method)
    s = np.array(s, dtype=np.float64)  # a writable copy
    uncertain = ~(residual <= MIXED_RESIDUAL) | (status != Status.CONVERGED)
    uncertain |= np.abs(s - 1.0) <= band
    idx = np.flatnonzero(uncertain.ravel())
    if idx.size:
        flat = s.reshape(-1)
        flat[idx] = _resolve_float64(idx, s.shape, points, normals, wrench, mu, fmax, edges, torsion, s_max, limits)
        s = flat.reshape(s.shape)
    if return_info:
        return s, dict(rechecked_share=idx.size / max(s.size, 1), band=band, n_rechecked=int(idx.size))
    return s


# --------------------------------------------------------------------------------------------
# Spreading a batch over devices.
# --------------------------------------------------------------------------------------------


def sharded_map(fn, *arrays, chunk=65536, devices=None):
    """Apply a batched ``fn`` to ``arrays`` (all with the same leading axis ``n``), spreading the
    leading axis over ``devices`` (default: all visible) and processing at most ``chunk`` rows per
    device at a time, so memory stays bounded.

    Each piece is placed with a ``NamedSharding`` over a 1-D mesh (axis ``"batch"``) and ``fn``
    (e.g. a lambda around :func:`safety_factor`) runs on it once: jit partitions the batch, one
    slice per device. The last piece is padded by repeating its final row, so every call has the
    same shape and compiles once. Returns ``fn``'s outputs (a pytree of arrays with leading axis
    ``n``) as NumPy arrays. Results equal a one-device run: LPs are independent and each device
    runs the same per-LP arithmetic.
    """
    if not arrays:
        raise ValueError("sharded_map needs at least one array")
    arrays = [np.asarray(a) for a in arrays]
    n = arrays[0].shape[0]
    for i, a in enumerate(arrays):
        if a.ndim == 0 or a.shape[0] != n:
            raise ValueError(f"arrays[{i}] has shape {a.shape}; every array needs leading axis {n}")
    if not isinstance(chunk, numbers.Integral) or chunk < 1:
        raise ValueError(f"chunk must be a positive integer; got {chunk!r}")
    devices = list(jax.devices() if devices is None else devices)
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    per_call = min(chunk, -(-n // len(devices))) * len(devices)
    # shard_map: every device runs the one-device program on its own rows, so results are
    # bitwise those of a one-device run with the same rows per call (plain jit partitioning
    # re-fuses the program and differed in the last bits).
    spec = jax.sharding.PartitionSpec("batch")
    try:  # the solver's loop carry starts from constants: skip the varying-axis type check
        mapped = _shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    except TypeError:  # pragma: no cover - older JAX spells it check_rep
        mapped = _shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_rep=False)
    local = jax.jit(mapped)
    pieces = []
    with jax.enable_x64(True):  # float64 inputs stay float64 (the solver's default precision)
        for start in range(0, n, per_call):
            stop = min(start + per_call, n)
            take_rows = np.minimum(np.arange(start, start + per_call), stop - 1)
            placed = [jax.device_put(a[take_rows], sharding) for a in arrays]
            out = local(*placed)
            pieces.append(jax.tree_util.tree_map(lambda o: np.asarray(o)[: stop - start], out))
    return jax.tree_util.tree_map(lambda *parts: np.concatenate(parts, axis=0), *pieces)
