"""The core's one Cholesky factorization and solve, for the small SPD systems of the
interior-point method: ``M (R, R, ...)`` with the batch on the trailing axes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["UNROLL_MAX_ROWS", "cholesky", "cholesky_solve"]

# Systems up to this size are factorized by fully unrolled code (fast: the common R = 6 + 0);
# larger ones (joint-torque rows, R = 20 or 34) by loops over columns, whose trace stays small:
# unrolled, R = 34 took 14 s to compile on 2 cores, more than the LPs it is used for.
UNROLL_MAX_ROWS = 12


def cholesky(M, floor):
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

    if R > UNROLL_MAX_ROWS:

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


def cholesky_solve(L, b):
    """Solve ``L L^T x = b`` (``L (R, R, ...)``, ``b (R, ...)``) by column-oriented substitution."""
    R = L.shape[0]
    if R > UNROLL_MAX_ROWS:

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
