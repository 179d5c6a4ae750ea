"""The safety-factor LP by a structured primal-dual interior-point method.

The LP (the README's model section): for one contact set and one external wrench ``w``,

    s* = max s  s.t.  G lam + s w = 0,  lam >= 0,  sum_k lam_ck <= fmax_c,  H lam <= h,
                      0 <= s <= s_max.

``G`` holds the generator columns of :func:`jaxforce.contacts.contact_generators`. The problem
is always feasible (``s = 0, lam = 0``) and ``s* >= 1`` means the grasp resists ``w``.

How it is solved (written for one LP, batched at the edge):

* Scaling: :mod:`jaxforce.lp.scaling`.
* Mehrotra predictor-corrector on the scaled LP, at most :data:`~jaxforce.lp.types.N_ITERATIONS`
  iterations (chosen from measured convergence); a problem that has converged is frozen so later
  iterations cannot divide by its zeros, and a batch stops once all of its problems are frozen.
* Structure. The per-contact budget rows are block-diagonal: they are eliminated with
  Sherman-Morrison, so the normal equations shrink to a ``(6 + m) x (6 + m)`` Schur complement
  (6 equilibrium rows plus the ``m`` rows of ``H``), factorized by
  :func:`jaxforce.lp.linalg.cholesky`. A pivot that vanishes (a rank-deficient grasp, e.g.
  one contact cannot span six wrench directions) is replaced by a huge one, which drops that
  direction from the step instead of dividing by zero.
* No NaN inside jit: divisions are guarded, iterates are clipped to stay positive, and every
  problem gets a status code and a relative residual.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..contacts import generators_per_contact
from . import linalg, scaling
from .types import START_T, START_X, STEP_FRACTION, LPOutputs, Status, tolerances

__all__ = ["lp_kernel", "solve_batched"]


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
    return jnp.transpose(x, tuple(range(n_core, x.ndim)) + tuple(range(n_core)))


def lp_kernel(points, normals, wrench, mu, fmax, torsion, H, h, s_max, *, edges, soft, n_iter):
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
    lead_cfg = jnp.broadcast_shapes(
        points.shape[:-2],
        normals.shape[:-2],
        mu.shape[:-1],
        fmax.shape[:-1],
        torsion.shape[:-1],
        H.shape[:-2],
        h.shape[:-1],
    )
    points = jnp.broadcast_to(points, lead_cfg + (C, 3))
    normals = jnp.broadcast_to(normals, lead_cfg + (C, 3))
    mu = jnp.broadcast_to(mu, lead_cfg + (C,))
    fmax = jnp.broadcast_to(fmax, lead_cfg + (C,))
    torsion = jnp.broadcast_to(torsion, lead_cfg + (C,))
    A, row_scale, _, _, rho, v, T = scaling.scale_lp(
        points, normals, wrench, mu, fmax, torsion, s_max, edges=edges, soft=soft
    )
    if m:
        Hs, hs, hnorm = scaling.scaled_limits(H, h, fmax, C, K)
        A = jnp.concatenate(
            [A, jnp.broadcast_to(Hs, lead_cfg + Hs.shape[-3:])], axis=-3
        )  # (.., 6 + m, C, K)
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
        return (
            vec[:CK].reshape((C, K) + vec.shape[1:]),
            vec[CK],
            vec[CK + 1 : CK + 1 + C],
            vec[CK + 1 + C : N - 1],
            vec[N - 1],
        )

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
        dyn = linalg.cholesky_solve(L, b)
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
        done = err < tolerances(dtype).freeze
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
        if (
            R > linalg.UNROLL_MAX_ROWS
        ):  # a contraction: R (R + 1) / 2 unrolled reductions compile slowly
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
        L = linalg.cholesky(M, jnp.asarray(1e-30, dtype))
        fac = (a, alpha, dt_scale, L, th_q, d_t)

        # Predictor (affine scaling).
        dP, dZ, dy = newton(P, Z, res, fac, P * Z)
        ap = _max_step(P, dP, 1.0)
        ad = _max_step(Z, dZ, 1.0)
        mu_aff = jnp.sum((P + ap * dP) * (Z + ad * dZ), axis=0) / N
        sigma = jnp.clip(mu_aff / jnp.maximum(mu_c, tiny), 0.0, 1.0) ** 3

        # Corrector.
        dP, dZ, dy = newton(P, Z, res, fac, P * Z + dP * dZ - sigma * mu_c)
        ap = _max_step(P, dP, STEP_FRACTION)
        ad = _max_step(Z, dZ, STEP_FRACTION)
        P_new = jnp.maximum(P + ap * dP, tiny)
        Z_new = jnp.maximum(Z + ad * dZ, tiny)
        y_new = y + ad * dy
        P, Z, y = (jnp.where(done, old, new) for old, new in ((P, P_new), (Z, Z_new), (y, y_new)))
        return P, Z, y, best

    # ---- starting point (interior, roughly centred) -----------------------------------------
    def const(value, n):
        return jnp.broadcast_to(jnp.full((n,), value, dtype)[col], (n,) + batch)

    xf, tf = START_X, START_T
    t0 = tf * T_full
    P0 = join(
        const(xf / K, CK).reshape((C, K) + batch),
        t0,
        const(1.0 - xf, C),
        const(1.0, m),
        T_full - t0,
    )
    Z0 = const(1.0, N)
    y0 = const(0.0, 6)
    inf = jnp.full(batch, np.inf, dtype)
    freeze = tolerances(dtype).freeze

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
    P, Z, y, residual = jax.tree_util.tree_map(
        lambda b, c: jnp.where(better, c, b), best, (P, Z, y, err)
    )
    # The balance residual r_E = A x + v t is absolute; what it leaves uncertain in s is
    # |r_E| / |w_hat| (v t = w_hat s). Where the load is tiny next to the grasp's capacity (rho =
    # cap / s_max, so |v| << 1), a small r_E can hide any s: a load no grasp resists once ended
    # "converged" at s ~ s_max with nothing balancing it. Count that uncertainty, relative to
    # max(s, 1), in the status.
    x, t, _, _, _ = split(P)
    r_E = residuals(P, Z, y)[2]
    v_norm = jnp.sqrt(jnp.sum(v * v, axis=0))
    rho_t = jnp.broadcast_to(rho, batch)
    s_uncertainty = jnp.max(jnp.abs(r_E), axis=0) / jnp.maximum(
        v_norm * jnp.maximum(t, rho_t), tiny
    )

    ok = jnp.isfinite(residual) & (residual < tolerances(dtype).converged)
    ok = ok & (s_uncertainty < tolerances(dtype).s_uncertainty)
    status = jnp.where(ok, Status.CONVERGED, Status.INACCURATE).astype(jnp.int32)
    s = jnp.clip(t / rho, 0.0, s_max)
    lam = _to_leading(x * _to_trailing(fmax, 1)[:, None], 2)  # (.., C, K)
    lam = lam.reshape(lam.shape[:-2] + (CK,))
    dual = _to_leading(y, 1) * row_scale / rho[..., None]
    # Multipliers of the budget rows and H rows in original units (for the envelope gradient):
    # the scaled Lagrangian is rho * (s + dual^T (G lam + s w) + pu_o (fmax - S lam) + ...).
    _, _, pu, pr, _ = split(Z)
    budget_dual = _to_leading(pu, 1) / (rho[..., None] * fmax)
    limit_dual = (
        (_to_leading(pr, 1) / (rho[..., None] * hnorm)) if m else jnp.zeros(batch + (0,), dtype)
    )
    residual = jnp.where(jnp.isfinite(residual), residual, inf)
    return LPOutputs(s, status, residual, lam, dual, budget_dual, limit_dual)


@functools.partial(jax.jit, static_argnames=("edges", "soft"))
def _solve_batched_jit(lp, s_max, n_iter, *, edges, soft):
    return lp_kernel(*lp, s_max, edges=edges, soft=soft, n_iter=n_iter)


def solve_batched(lp, s_max, *, edges, soft, n_iter) -> LPOutputs:
    """:func:`lp_kernel` of the :class:`~jaxforce.lp.types.LPArrays` ``lp``, jitted (one
    compilation per shape and ``(edges, soft)``)."""
    # The iteration budget is a traced argument (it only bounds the while loop): a re-solve with
    # more iterations reuses the compiled solver (compiles take seconds on 2 cores). A NumPy
    # scalar, not jnp.int32: that is an eager JAX op, 0.2 ms a call, 12 s of a 1,000-grasp CPU
    # plan.
    return _solve_batched_jit(lp, s_max, np.int32(n_iter), edges=edges, soft=soft)
