"""Safety-factor LPs by a dense-tableau primal simplex, certified from the data.

The LP and its scaling are :mod:`jaxforce.solver`'s (``solver._scaling``): variables
``x = lam / fmax_c`` with budgets ``sum_k x_ck <= 1``, ``t = s rho <= T``, the equality rows
``A x + v t = 0`` and the normalized ``H`` rows ``Hs x <= hs``. It is small (``R = 6 + C + m + 1``
rows, ``C K + 1`` structural columns; 11 x 41 for two soft grippers) and its optimum is a vertex,
so a primal simplex reaches it exactly in a few pivots: on the benchmark's grasp LPs 11.3 on
average, 26 at most (``experiments/solver_notes.md``), where the interior-point method needs
16-40 iterations of a 6 x 6 factorization each. On a CPU that makes it 5-6x faster.

The method, written for one LP (vmapped at the edge; the pivot loop runs over a group of LPs
until the group's slowest is done, with masked pivots, see :func:`_solve_group`):

* Tableau ``[x, t, u, r, q, a | rhs]`` with slacks ``u`` (budgets), ``r`` (H rows), ``q``
  (``t <= T``) and one artificial ``a`` per equality row. The start ``x = 0, t = 0`` is feasible,
  so there is no phase 1: the artificials start basic at zero and are *fixed* at zero, so any
  pivot column with a nonzero entry in an artificial's row is blocked there at ratio 0 (they
  leave the basis first; an artificial that never leaves marks a rank-deficient grasp, and its
  row stays satisfied). An artificial never re-enters.
* Dantzig pricing (most negative reduced cost); ratio test with ties (degenerate vertices, which
  this homogeneous LP has many of) broken toward artificials, then the largest pivot. After
  ``_STALL_PIVOTS`` degenerate pivots in a row, Bland's rule until one makes progress (it cannot
  cycle; Dantzig's alone cycled on 2 of the 1,000 hard test LPs).
* An LP stops when no reduced cost is below ``-tol``, or after ``max_pivots``.
* One step of iterative refinement with ``B^-1`` (the columns that started as the identity).

Nothing of the tableau is trusted. The primal ``x, t`` (basic values) and the duals (``y``, and
the budget, limit and bound multipliers, read from the objective row) are checked against the
scaled data itself: primal infeasibility, dual infeasibility and the duality gap, the same
``residual`` and ``s`` uncertainty the interior-point method reports, with the same CONVERGED
tolerances. A lane that cycles, stalls or drifts ends INACCURATE, and the certified paths
(:func:`jaxforce.solver.certified_safety_factor`) re-solve it with the interior-point method,
then HiGHS. So a decision never rests on an unverified pivot sequence.
"""

from __future__ import annotations

import functools
import math
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import solver
from .contacts import generators_per_contact

__all__ = ["MAX_PIVOTS"]

# Pivots per LP before a lane gives up (INACCURATE, re-solved by the interior-point method).
# Measured on the benchmark's grasp LPs: 11.3 on average, 26 at most; on the hard test sets
# (1-6 contacts, up to 28 H rows, tests/test_simplex.py) 2.5-18 on average, 65 at most.
MAX_PIVOTS = 120

# A reduced cost above -_OPTIMAL_TOL counts as nonnegative; a pivot entry below _PIVOT_TOL as zero.
# The scaled tableau's entries are O(1) (solver._scaling), so these are absolute.
_OPTIMAL_TOL = {np.dtype(np.float64): 1e-11, np.dtype(np.float32): 1e-6}
_PIVOT_TOL = {np.dtype(np.float64): 1e-9, np.dtype(np.float32): 1e-5}
# After this many degenerate pivots in a row (no progress in t), Bland's rule (smallest indices)
# replaces Dantzig's until a pivot makes progress: it cannot cycle.
_STALL_PIVOTS = 12
# Ratios within this (relative) of the smallest tie: degenerate ties are common in this LP.
_RATIO_TIE = {np.dtype(np.float64): 1e-12, np.dtype(np.float32): 1e-6}


class _Layout(NamedTuple):
    """Column offsets of the tableau ``[x (C K), t, u (C), r (m), q, a (6) | rhs]``; its rows are
    ``[equality (6), budget (C), limits (m), t bound, objective]``."""

    C: int
    K: int
    m: int

    @property
    def t(self):
        return self.C * self.K

    @property
    def u(self):
        return self.t + 1

    @property
    def r(self):
        return self.u + self.C

    @property
    def q(self):
        return self.r + self.m

    @property
    def a(self):
        return self.q + 1

    @property
    def n_cols(self):
        return self.a + 6

    @property
    def rows(self):
        return 6 + self.C + self.m + 1

    def identity_columns(self):
        """The columns that start as the identity, in row order: they hold ``B^-1`` later."""
        return np.r_[np.arange(self.a, self.a + 6), np.arange(self.u, self.u + self.C),
                     np.arange(self.r, self.r + self.m), [self.q]]


class _Data(NamedTuple):
    """One LP's scaled data, kept for the certificate and for the outputs in original units."""

    A_eq: jax.Array  # (6, C K)
    v: jax.Array  # (6,)
    T: jax.Array  # ()
    rho: jax.Array  # ()
    row_scale: jax.Array  # (6,)
    fmax: jax.Array  # (C,)
    Hs: jax.Array  # (m, C K)
    hs: jax.Array  # (m,)
    hnorm: jax.Array  # (m,)


def _start(points, normals, wrench, mu, fmax, torsion, H, h, s_max, *, edges, soft, shape=None):
    """One LP's starting tableau ``(rows + 1, n_cols + 1)`` (artificials and slacks basic) and its
    scaled data. ``shape``: a larger ``(rows, columns)`` to write the tableau into, zeros around it
    (the block kernel's padding, written once instead of padded after)."""
    dtype = points.dtype
    C = points.shape[0]
    K = generators_per_contact(edges, soft)
    m = H.shape[0]
    L = _Layout(C, K, m)
    A, row_scale, _, _, rho, v, T = solver._scaling(points, normals, wrench, mu, fmax, torsion, s_max, edges=edges,
                                                    soft=soft)
    A_eq = A.reshape(6, C * K)  # contact-major columns
    if m:
        Hs, hs, hnorm = solver._scaled_limits(H, h, fmax, C, K)
        Hs = Hs.reshape(m, C * K)
    else:
        Hs, hs, hnorm = jnp.zeros((0, C * K), dtype), jnp.zeros((0,), dtype), jnp.ones((0,), dtype)
    # Everything but the data is a NumPy constant: the tableau is one concatenation per block of
    # rows (assembling it from many small pieces cost more than the scaling, under vmap).
    template = _template(L, dtype, shape or (L.rows + 1, L.n_cols + 1))
    rhs = L.n_cols
    tableau = jnp.concatenate([
        jnp.concatenate([A_eq, v[:, None], template[:6, L.t + 1:]], axis=1),
        template[6:6 + C],
        jnp.concatenate([Hs, template[6 + C:6 + C + m, L.t:rhs], hs[:, None], template[6 + C:6 + C + m, rhs + 1:]],
                        axis=1),
        jnp.concatenate([template[L.rows - 1:L.rows, :rhs], T[None, None], template[L.rows - 1:L.rows, rhs + 1:]],
                        axis=1),
        template[L.rows:],
    ], axis=0)
    return tableau, _Data(A_eq, v, T, rho, row_scale, fmax, Hs, hs, hnorm)


@functools.lru_cache(maxsize=None)
def _template(L, dtype, shape):
    """The tableau's constant entries, in a zero array of ``shape``: budget rows (ones over each
    contact's columns, the slack, the right-hand side 1), the slacks' and artificials' identity,
    the t-bound row and the objective (minimize -t)."""
    table = np.zeros(shape, dtype)
    for c in range(L.C):
        table[6 + c, c * L.K:(c + 1) * L.K] = 1.0
        table[6 + c, L.n_cols] = 1.0
    table[np.arange(L.rows), L.identity_columns()] = 1.0
    table[L.rows - 1, L.t] = 1.0
    table[L.rows, L.t] = -1.0
    return table


def _min(values):
    """``jnp.min`` of a vector, folded in halves to at most 32 entries first: XLA CPU splits a
    wider reduction into two kernels, and kernels, not arithmetic, bound the pivot loop."""
    while values.shape[0] > 32:
        half = (values.shape[0] + 1) // 2
        values = jnp.minimum(values[:half], values[values.shape[0] - half:])  # overlapping halves
    return jnp.min(values)


def _first_argmin(values):
    """``(i, v)``: the index of the smallest of ``values`` (a vector) and that value, in ONE plain
    integer reduction, where ``jnp.argmin`` is a variadic reduction with a comparator that XLA
    CPU runs slower than the whole tableau update.

    Each value's order-preserving integer image (its bits, all but the sign flipped where
    negative) gets the index in its lowest ``ceil(log2 n)`` bits; the smallest of those is the
    smallest value, and among values that agree but for those bits (within 2^-46 relative in
    float64 with 52 columns, 2^-17 in float32), the first. Such near-ties are broken toward the
    first index, which Dantzig's rule allows, and Bland's keys (small integers) are exact. A NaN
    sorts last; -0.0 equals 0.0. ``v`` is the smallest value with those low bits cleared."""
    n = values.shape[0]
    bits = max(1, (n - 1).bit_length())
    itype = jnp.int64 if values.dtype == jnp.float64 else jnp.int32
    ones = jnp.asarray(np.iinfo(itype).max, itype)
    image = jax.lax.bitcast_convert_type(values + 0.0, itype)  # + 0.0: -0.0 becomes 0.0, its equal
    image = jnp.where(image < 0, image ^ ones, image)  # negative floats: larger bits, smaller value
    low = jnp.asarray((1 << bits) - 1, itype)
    packed = _min((image & ~low) | jnp.arange(n, dtype=itype))
    index = (packed & low).astype(jnp.int32)
    value = packed & ~low
    # back to the float's bits, with the low bits cleared there too (toward zero: -inf stays -inf)
    value = jax.lax.bitcast_convert_type(jnp.where(value < 0, value ^ ones, value) & ~low, values.dtype)
    return jnp.minimum(index, n - 1), value


def _entering(tableau, bland, L, optimal_tol):
    """``(j, improvable)``: the entering column, by Dantzig's rule (most negative reduced cost)
    or Bland's (the first negative one), and whether any reduced cost is negative."""
    index = jnp.arange(L.n_cols)
    reduced = jnp.where(index < L.a, tableau[L.rows, :L.n_cols], jnp.inf)
    # One reduction for both rules (each reduction is a kernel of its own in the pivot loop).
    key = jnp.where(bland, jnp.where(reduced < -optimal_tol, index.astype(reduced.dtype), jnp.inf), reduced)
    j, smallest = _first_argmin(key)
    return j, jnp.where(bland, smallest < jnp.inf, smallest < -optimal_tol)


def _pivot(state, max_pivots, L, tols):
    """One LP's next pivot, or nothing where it is finished: the update is masked, so a group's
    loop carries no select over its whole state. ``state = (tableau, basis, j, improvable,
    blocked, stalled, pivots)``."""
    tableau, basis, j, improvable, blocked, stalled, k = state
    optimal_tol, pivot_tol, tie = tols
    R = L.rows
    active = improvable & ~blocked & (k < max_pivots)
    bland = stalled >= _STALL_PIVOTS
    column_full = tableau[:, j]
    column = column_full[:R]
    rhs = jnp.maximum(tableau[:R, -1], 0.0)
    artificial = basis >= L.a
    blocks = jnp.where(artificial, jnp.abs(column) > pivot_tol, column > pivot_tol)
    ratio = jnp.where(blocks, jnp.where(artificial, 0.0, rhs) / jnp.where(blocks, column, 1.0), jnp.inf)
    best = jnp.min(ratio)
    tied = ratio <= best + tie * (1.0 + best)
    # Among tied rows: artificials first, then the largest pivot (stable), or under Bland's rule
    # the smallest basic index (artificials count as smallest: they never re-enter).
    size = jnp.abs(column)
    largest = size / (1.0 + size) + 2.0 * artificial  # artificials in [2, 3), the others in [0, 1)
    smallest = -jnp.where(artificial, -1, basis).astype(column.dtype)
    i, _ = _first_argmin(jnp.where(tied, -jnp.where(bland, smallest, largest), jnp.inf))
    # No blocking row cannot happen in this bounded LP but by round-off: the LP stops there.
    blocked = blocked | (active & ~jnp.isfinite(best))
    go = active & ~blocked
    row = tableau[i] / jnp.where(go, column[i], 1.0)
    # Row i becomes row / pivot and every other row loses its multiple of it, in one update with
    # the factors column - e_i (row i: tableau_i - (pivot - 1) tableau_i / pivot).
    factor = jnp.where(go, column_full - (jnp.arange(R + 1) == i), 0.0)
    tableau = tableau - factor[:, None] * row[None, :]
    basis = jnp.where(go & (jnp.arange(R) == i), j, basis)
    stalled = jnp.where(go, jnp.where(best * jnp.abs(column[i]) <= tie, stalled + 1, 0), stalled)
    j_next, improvable_next = _entering(tableau, stalled >= _STALL_PIVOTS, L, optimal_tol)
    return (tableau, basis, jnp.where(go, j_next, j), jnp.where(go, improvable_next, improvable), blocked, stalled,
            k + active)


def _certificate(start, tableau, basis, improvable, blocked, data, s_max, L):
    """One LP's outputs in ``solver._lp_kernel``'s form, ``(s, status, residual, lam (C K,),
    dual (6,), budget_dual (C,), limit_dual (m,))``, after one step of iterative refinement, with
    the residual measured against the scaled data (nothing of the tableau is trusted)."""
    dtype = tableau.dtype
    d = np.dtype(dtype)
    R, CK = L.rows, L.C * L.K
    # The columns that started as the identity now hold B^-1, row for row: one refinement step
    # with it corrects the pivots' round-off (~1e-9 after 30 pivots on ill-conditioned LPs).
    constraints, rhs, cost = start[:R, :L.n_cols], start[:R, -1], start[R, :L.n_cols]
    B_inv = _identity_block(tableau[:R], L)
    B = constraints[:, basis]
    values = tableau[:R, -1]
    values = values + B_inv @ (rhs - B @ values)
    prices = -_identity_block(tableau[R], L)  # simplex multipliers: reduced costs = cost - constraints^T prices
    prices = prices + B_inv.T @ (cost[basis] - B.T @ prices)
    primal = jnp.zeros((L.n_cols,), dtype).at[basis].set(values)
    x, t = primal[:CK], primal[L.t]
    # In the interior-point method's sign convention (solver._lp_kernel's residuals).
    y = prices[:6]
    pu, pr, pq = -prices[6:6 + L.C], -prices[6 + L.C:6 + L.C + L.m], -prices[R - 1]
    A_eq, v, T, rho = data.A_eq, data.v, data.T, data.rho
    r_E = A_eq @ x + v * t
    # The budget rows are ones over each contact's columns: as sums and repeats, not read from the
    # start (on a GPU the reads of the start's budget rows were a pass of their own).
    budget_use = jnp.sum(x.reshape(L.C, L.K), axis=1)
    primal_infeasibility = _largest(jnp.abs(r_E), budget_use - 1.0, data.Hs @ x - data.hs, -x, t - T, -t)
    zx = jnp.repeat(pu, L.K) + pr @ data.Hs - y @ A_eq
    zt = -1.0 - v @ y + pq
    dual_infeasibility = _largest(-zx, -zt, -pu, -pr, -pq)
    gap = jnp.abs(jnp.sum(pu) + data.hs @ pr + T * pq - t) / (1.0 + jnp.abs(t))
    residual = jnp.maximum(jnp.maximum(primal_infeasibility, dual_infeasibility), gap)
    tiny = jnp.asarray(np.sqrt(np.finfo(d).tiny), dtype)
    s_uncertainty = jnp.max(jnp.abs(r_E)) / jnp.maximum(jnp.linalg.norm(v) * jnp.maximum(t, rho), tiny)
    ok = ~improvable & ~blocked & jnp.isfinite(residual) & (residual < solver._CONVERGED_TOL[d])
    ok = ok & (s_uncertainty < solver._S_UNCERTAINTY_TOL[d])
    status = jnp.where(ok, solver.Status.CONVERGED, solver.Status.INACCURATE).astype(jnp.int32)
    residual = jnp.where(jnp.isfinite(residual), residual, jnp.inf)
    s = jnp.clip(t / rho, 0.0, s_max)
    lam = jnp.maximum(x, 0.0) * jnp.repeat(data.fmax, L.K)
    return (s, status, residual, lam, y * data.row_scale / rho, pu / (rho * data.fmax), pr / (rho * data.hnorm))


def _identity_block(rows, L):
    """``rows[..., L.identity_columns()]`` as two static slices: the identity columns are the
    artificials ``[a, a + 6)`` then the slacks ``[u, a)``, both contiguous. (An index array is a
    gather, which on a GPU reads a memory sector per entry of the final tableaus.)"""
    assert np.array_equal(L.identity_columns(), np.r_[L.a:L.a + 6, L.u:L.a])
    return jnp.concatenate([rows[..., L.a:L.a + 6], rows[..., L.u:L.a]], axis=-1)


def _largest(*values):
    """The largest entry of all ``values`` (scalars and vectors, the empty ones skipped), and at
    least 0: as a maximum of maxima, with no concatenation for XLA to write out (on a GPU the
    certificate's two concatenations were kernels of their own)."""
    return functools.reduce(jnp.maximum, [jnp.max(v) for v in values if v.size], jnp.zeros((), values[0].dtype))


def _layout_and_tolerances(points, H, edges, soft):
    """The tableau's layout and the tolerances ``(optimal, pivot, tie)`` for these LPs."""
    d = np.dtype(points.dtype)
    return (_Layout(points.shape[-2], generators_per_contact(edges, soft), H.shape[-2]),
            (_OPTIMAL_TOL[d], _PIVOT_TOL[d], _RATIO_TIE[d]))


def _batch_shape(arrays):
    """The broadcast batch shape of the kernel's arrays."""
    return tuple(np.broadcast_shapes(*(a.shape[:a.ndim - n] for a, n in zip(arrays, solver._CORE_NDIM))))


def _flat_lps(arrays):
    """The kernel's arrays broadcast and flattened to one leading axis, and the batch shape."""
    lead = _batch_shape(arrays)
    n_lps = math.prod(lead)
    return [jnp.broadcast_to(a, lead + a.shape[a.ndim - n:]).reshape((n_lps,) + a.shape[a.ndim - n:])
            for a, n in zip(arrays, solver._CORE_NDIM)], lead


def _starts(points, normals, wrench, mu, fmax, torsion, H, h, s_max, *, edges, soft, shape=None):
    """:func:`_start` for each LP of a flat batch (one leading axis)."""
    return jax.vmap(functools.partial(_start, edges=edges, soft=soft, shape=shape), in_axes=(0,) * 8 + (None,))(
        points, normals, wrench, mu, fmax, torsion, H, h, s_max)


def _solve_group(points, normals, wrench, mu, fmax, torsion, H, h, s_max, max_pivots, *, edges, soft):
    """A group of LPs (one leading axis): set-up and certificate vmapped per LP, the pivots in one
    loop over the group that stops with its slowest LP. Returns the certificate's outputs and
    the pivots each LP took."""
    n = points.shape[0]
    L, tols = _layout_and_tolerances(points, H, edges, soft)
    start, data = _starts(points, normals, wrench, mu, fmax, torsion, H, h, s_max, edges=edges, soft=soft)
    basis = jnp.broadcast_to(jnp.asarray(L.identity_columns(), jnp.int32), (n, L.rows))
    j, improvable = jax.vmap(lambda tab: _entering(tab, False, L, tols[0]))(start)
    zero = jnp.zeros((n,), jnp.int32)
    state = (start, basis, j, improvable, jnp.zeros((n,), bool), zero, zero)
    step = jax.vmap(lambda st: _pivot(st, max_pivots, L, tols))

    def running(state):
        _, _, _, improvable, blocked, _, k = state
        return jnp.any(improvable & ~blocked & (k < max_pivots))

    tableau, basis, _, improvable, blocked, _, pivots = jax.lax.while_loop(running, step, state)
    out = jax.vmap(lambda *a: _certificate(*a, s_max, L))(start, tableau, basis, improvable, blocked, data)
    return out + (pivots,)


@functools.partial(jax.jit, static_argnames=("edges", "soft", "group"))
def _solve_batched_jit(points, normals, wrench, mu, fmax, torsion, H, h, s_max, max_pivots, n_real=None, *, edges,
                       soft, group=None):
    """:func:`_solve_group` over broadcasting leading axes (``solver._lp_kernel``'s arguments).

    ``group``: solve the flattened batch in consecutive groups of this many LPs, one after
    another (``lax.map``); each group's pivot loop stops with its own slowest LP. On a CPU that
    wastes fewer pivots than one loop over the whole batch, while one call still carries many
    LPs (a call costs tens of microseconds of dispatch). ``None``: one loop over the batch (a GPU).

    ``n_real`` (traced): only the first ``n_real`` flat LPs are wanted; groups wholly past them
    are skipped and their outputs are zeros. One compiled shape then serves every batch up to its
    size for the price of the LPs actually in it (on 2 cores a compile, about 1.3 s, costs as
    much as solving 1e5 LPs).
    """
    flat, lead = _flat_lps((points, normals, wrench, mu, fmax, torsion, H, h))
    n_lps = math.prod(lead)
    if group is None or n_lps % group or n_lps <= group:
        group = n_lps
    solve = functools.partial(_solve_group, s_max=s_max, max_pivots=max_pivots, edges=edges, soft=soft)
    groups = [a.reshape((n_lps // group, group) + a.shape[1:]) for a in flat]
    if n_real is None:
        out = jax.lax.map(lambda a: solve(*a), groups)
    else:
        shapes = jax.eval_shape(solve, *(g[0] for g in groups))

        def live_group(args):
            first, arrays = args
            return jax.lax.cond(first < n_real, lambda a: solve(*a),
                                lambda a: tuple(jnp.zeros(o.shape, o.dtype) for o in shapes), arrays)

        out = jax.lax.map(live_group, (jnp.arange(0, n_lps, group, dtype=jnp.int32), groups))
    return tuple(o.reshape(lead + o.shape[2:]) for o in out)


def solve_batched(points, normals, wrench, mu, fmax, torsion, H, h, s_max, *, edges, soft, n_iter, group=None,
                  n_real=None, to_host=None):
    """``solver._solve_batched``'s contract (``n_iter`` is the pivot budget), by the simplex; with
    ``n_real``, only the first ``n_real`` flat LPs are solved (see :func:`_solve_batched_jit`: the
    CPU pieces' padding). On a GPU, other concrete batches of at least :data:`LANE_BLOCK` LPs take
    the Pallas kernel that :data:`GPU_KERNEL` names (:func:`solve_blocks` or :func:`solve_lanes`),
    if any. ``to_host``: indices of the outputs wanted as NumPy arrays; then a function that
    returns them (the block kernel's copies overlap its later pieces, see :func:`solve_blocks`)."""
    arrays = (points, normals, wrench, mu, fmax, torsion, H, h)
    kernels = {"blocks": solve_blocks, "lanes": solve_lanes, "xla": None, "": None}
    if GPU_KERNEL not in kernels:
        raise ValueError(f"JAXFORCE_GPU_SIMPLEX must be 'blocks', 'lanes' or 'xla'; got {GPU_KERNEL!r}")
    kernel = kernels[GPU_KERNEL]
    if kernel and n_real is None and jax.default_backend() == "gpu" and all(solver._is_concrete(a) for a in arrays):
        if math.prod(_batch_shape(arrays)) >= LANE_BLOCK:
            if to_host is not None and kernel is solve_blocks:
                return kernel(*arrays, s_max, edges=edges, soft=soft, n_iter=n_iter, to_host=to_host)
            return solver._fetcher(kernel(*arrays, s_max, edges=edges, soft=soft, n_iter=n_iter)[:7], to_host)
    n_real = None if n_real is None else np.int32(n_real)
    return solver._fetcher(_solve_batched_jit(points, normals, wrench, mu, fmax, torsion, H, h, s_max,
                                              np.int32(n_iter), n_real, edges=edges, soft=soft, group=group)[:7],
                           to_host)


# --------------------------------------------------------------------------------------------
# The pivot loop over a few LPs per program: a small Pallas (Triton) kernel for GPUs.
# --------------------------------------------------------------------------------------------
#
# The lane form below keeps 128 LPs per program, one per thread, so each thread holds a whole
# 636-entry tableau (far beyond its registers) and the program waits for the slowest of 128 LPs.
# Here a program holds a block of a few LPs as one (B, RP, CP) array, the tableaus padded to
# powers of two (16 x 64 for two soft grippers). Triton spreads each tableau over the program's
# threads (32 entries a thread: one 16 x 64 tableau on one warp), so it stays in registers, and
# the entering column, the leaving row and the objective row are masked sums along an axis (warp
# shuffles), each argmin one integer reduction. The traced kernel is ~30x smaller than the lane
# form's. The padding rows and columns are zero and can neither leave nor enter. Same pivot rule
# and update as :func:`_pivot`, but for near-ties of the argmins (broken toward the first index
# within 2^-17 relative in float32, see :func:`_block_entering` and :func:`_leaving_keys`) and,
# on a GPU, the fused multiply-adds of the update.

# Tableau entries per program, and per warp of a program. One LP of two soft grippers (16 x 64
# padded) gets a program and one warp to itself: on an H200 (float32, 131,072 LPs,
# experiments/profile_kernel.py) its pivot loop ran 6.6e7 LP/s, against 3.1e7 for four LPs
# at one warp, 4.3e7 for two at two and 2.3e7 for four at four (the old default); float64 ranked
# the same (9.0e6 against 5.4e6 for the old). Fewer LPs a program mean fewer pivots waited for
# (a program stops with its block's slowest LP: 11.3 on average for one, 15.3 the slowest of
# four). One LP with joint-torque rows (64 x 128, unmeasured) keeps its four warps.
BLOCK_ENTRIES = 1024
BLOCK_ENTRIES_PER_WARP = 1024
MAX_BLOCK_WARPS = 4
# Which kernel :func:`solve_batched` sends concrete GPU batches of ``method="simplex"`` to:
# "blocks" (:func:`solve_blocks`), "lanes" (:func:`solve_lanes`) or "xla" (the grouped XLA loop;
# "" too). ``JAXFORCE_GPU_SIMPLEX`` sets it. "blocks" by measurement: on an H200 at 1,048,576
# LPs it ran 2.3e6 LP/s in float64 and 2.8e6 in float32 against the XLA loop's 2.1e6, and the
# 1,000-grasp plan warm in 6.0 s against 7.1 s (experiments/solver_notes.md).
GPU_KERNEL = os.environ.get("JAXFORCE_GPU_SIMPLEX", "blocks")
# The block kernel's largest piece (LPs a program of start, pivot loop and certificate solves):
# on H100s at 4,194,304 float32 LPs, pieces of 262,144 ran 0.5-3.4% faster than of 131,072 in six
# interleaved pairs (fewer programs, and a kernel's last wave of LPs a smaller part of each), and
# 524,288 no faster (sixty-fourth session). A piece holds ~2.5 GB of float32 tableaus.
BLOCK_PIECE = 1 << 18


def _padded_shape(L):
    """The tableau's ``(rows + 1, n_cols + 1)`` rounded up to powers of two (Triton's blocks)."""
    return 1 << L.rows.bit_length(), 1 << L.n_cols.bit_length()


def _block_warps(entries):
    """Triton's warps for a program of ``entries`` padded tableau entries: one per
    :data:`BLOCK_ENTRIES_PER_WARP`, from 1 to :data:`MAX_BLOCK_WARPS` (a power of two)."""
    warps = 1
    while warps < MAX_BLOCK_WARPS and warps * BLOCK_ENTRIES_PER_WARP < entries:
        warps *= 2
    return warps


def _block_pick(tableau, axis, index):
    """Per LP of a block, the row (``axis=1``) or column (``axis=2``) ``index`` ``(B,)`` of the
    ``(B, RP, CP)`` tableaus: a masked sum, exact (one nonzero term)."""
    at = jax.lax.broadcasted_iota(jnp.int32, tableau.shape, axis) == index[:, None, None]
    return jnp.sum(jnp.where(at, tableau, 0.0), axis=axis)


def _int_type(dtype):
    """The signed integer type as wide as ``dtype``, and its width in bits."""
    return (jnp.int64, 64) if np.dtype(dtype) == np.float64 else (jnp.int32, 32)


def _ordered_bits(values):
    """Each float's bits as a signed integer, all but the sign flipped where negative, so that the
    integers order as the floats do (NaNs aside: callers exclude them)."""
    itype, width = _int_type(values.dtype)
    bits = jax.lax.bitcast_convert_type(values, itype)
    return jnp.where(bits < 0, bits ^ jnp.asarray((1 << (width - 1)) - 1, itype), bits)


def _packed_first_min(keys, axis, index_bits):
    """``(index, found)``: per LP, the index along ``axis`` of the smallest of the integer ``keys``
    (the first among equals), and whether any key is below the integer maximum (the mark of an
    excluded entry). ONE integer reduction: each key's lowest ``index_bits`` bits hold its index,
    so the keys must leave them free (shifted or cleared); the arg-min and its value were two
    reductions, and the pivot loop is bound by the instructions it issues (ncu, H200)."""
    itype = keys.dtype
    excluded = jnp.asarray(np.iinfo(itype).max, itype)  # all its low bits set: it stays itself below
    packed = jnp.min(keys | jax.lax.broadcasted_iota(itype, keys.shape, axis), axis=axis)
    return (packed & ((1 << index_bits) - 1)).astype(jnp.int32), packed < excluded


def _block_entering(objective, bland, L, optimal_tol):
    """:func:`_entering` for each LP of a block, from its objective rows ``(B, CP)``: Dantzig's
    rule on the reduced costs' ordered bits, their lowest bits cleared for the column index
    (ties within 2^-17 relative in float32 go to the first column, which the rule allows), or
    Bland's first eligible column."""
    B, CP = objective.shape
    index_bits = (CP - 1).bit_length()
    itype, _ = _int_type(objective.dtype)
    cols = jax.lax.broadcasted_iota(itype, (B, CP), 1)
    eligible = (cols < L.a) & (objective < -optimal_tol)  # a NaN is never eligible
    dantzig = _ordered_bits(objective) & ~((1 << index_bits) - 1)
    excluded = jnp.asarray(np.iinfo(itype).max, itype)
    keys = jnp.where(eligible, jnp.where(bland[:, None], 0, dantzig), excluded)
    return _packed_first_min(keys, 1, index_bits)


def _leaving_keys(size, artificial, basis, bland, index_bits):
    """Integer keys of the tied rows' tie-break, smallest first, their lowest ``index_bits`` bits
    free: under Dantzig's rule artificials first, then the largest pivot ``size`` (its bits, which
    order as nonnegative floats do, shifted right to make room); under Bland's the smallest basic
    index, artificials (-1) first. The same order as :func:`_pivot`'s ``size / (1 + size) + 2``
    without a division per row, but for sizes within 2^-18 relative (there, the first row)."""
    itype, width = _int_type(size.dtype)
    flag = width - 2 - index_bits  # above every shifted size's bits, below the sign once shifted back
    magnitude = jax.lax.bitcast_convert_type(size, itype) >> (index_bits + 1)
    dantzig = -(magnitude | jnp.where(artificial, jnp.asarray(1 << flag, itype), jnp.zeros((), itype)))
    return jnp.where(bland[:, None], jnp.where(artificial, -1, basis).astype(itype), dantzig) << index_bits


def _minus_product(c, a, b, fused):
    """``c - a * b`` (``a`` and ``b`` broadcast to ``c``'s shape); with ``fused``, one correctly
    rounded fused multiply-add per entry in PTX, where Triton emits a multiply and a subtract (the
    rank-one update is a third of the loop's floating-point instructions), else in two steps
    (Pallas's interpreter, any backend)."""
    if not fused:
        return c - a * b
    from jax.experimental.pallas import triton as pltriton

    width, register = ("f64", "l") if c.dtype == jnp.float64 else ("f32", "r")
    (out,) = pltriton.elementwise_inline_asm(
        f"fma.rn.{width} $0, $1, $2, $3;", args=[jnp.broadcast_to(-a, c.shape), jnp.broadcast_to(b, c.shape), c],
        constraints=",".join(["=" + register] + [register] * 3), pack=1,
        result_shape_dtypes=[jax.ShapeDtypeStruct(c.shape, c.dtype)])
    return out


def _block_pivot(state, max_pivots, L, tols, fused=False):
    """:func:`_pivot` for each LP of a block: ``tableau (B, RP, CP)``, its objective row
    ``objective (B, CP)`` and right-hand side ``rhs (B, RP)`` carried beside it (updated by the
    same arithmetic, so the pricing and the ratio test need no masked sum over the whole tile),
    ``basis (B, RP)`` (the padding rows' entries unused), the rest ``(B,)``.

    Written for the instructions a warp issues, which bound the loop (ncu on an H200, of the form
    before this one: 76% of cycles issue, 126 registers, 25% occupancy, ~775 warp instructions per
    LP and pivot; this form issues 20% fewer): a vector over the rows is held 8 times per thread and
    replicated over 16 lanes, so each operation on one costs as much as a quarter of the tile's
    update. Hence one integer reduction per arg-min, no division in the tie-break, and ``go``
    applied to the pivot row (64 entries) rather than to the factors. ``fused``: the updates as
    fused multiply-adds (Triton only), the same rounding for the tile and the two vectors carried
    beside it."""
    tableau, objective, rhs, basis, j, improvable, blocked, stalled, k = state
    optimal_tol, pivot_tol, tie = tols
    B, RP, CP = tableau.shape
    active = improvable & ~blocked & (k < max_pivots)
    bland = stalled >= _STALL_PIVOTS
    column = _block_pick(tableau, 2, j)  # (B, RP): constraint rows, the objective at L.rows, zeros
    row_index = jax.lax.broadcasted_iota(jnp.int32, (B, RP), 1)
    artificial = basis >= L.a
    size = jnp.abs(column)
    # an artificial blocks at ratio 0 either way; the others where the column is positive
    magnitude = jnp.where(artificial, size, column)
    blocks = (row_index < L.rows) & (magnitude > pivot_tol)
    numerator = jnp.where(artificial, 0.0, jnp.maximum(rhs, 0.0))
    ratio = jnp.where(blocks, numerator / magnitude, jnp.inf)  # the rows that do not block: never read
    best = jnp.min(ratio, axis=1)
    tied = ratio <= (best + tie * (1.0 + best))[:, None]
    index_bits = (RP - 1).bit_length()
    keys = _leaving_keys(size, artificial, basis, bland, index_bits)
    excluded = jnp.asarray(np.iinfo(keys.dtype).max, keys.dtype)
    i, _ = _packed_first_min(jnp.where(tied, keys, excluded), 1, index_bits)
    blocked = blocked | (active & ~jnp.isfinite(best))
    go = active & ~blocked
    at_i = row_index == i[:, None]
    pivot = jnp.sum(jnp.where(at_i, column, 0.0), axis=1)
    # a division, not a reciprocal: the entering column's entry becomes exactly 1 (x / x)
    row = jnp.where(go[:, None], _block_pick(tableau, 1, i) / jnp.where(go, pivot, 1.0)[:, None], 0.0)
    factor = column - jnp.where(at_i, 1.0, 0.0)  # a zero row (not go) leaves everything as it was
    tableau = _minus_product(tableau, factor[:, :, None], row[:, None, :], fused)
    # The objective row and the right-hand side carried beside the tableau take the same update
    # as their entries in it (so the same pricing and ratios), from vectors: no masked sum over
    # the whole tile for either next pivot (H100: +2-4% LP/s at 4M LPs).
    objective_factor = jnp.sum(jnp.where(row_index == L.rows, factor, 0.0), axis=1)
    objective = _minus_product(objective, objective_factor[:, None], row, fused)
    cols = jax.lax.broadcasted_iota(jnp.int32, (B, CP), 1)
    rhs = _minus_product(rhs, factor, jnp.sum(jnp.where(cols == L.n_cols, row, 0.0), axis=1)[:, None], fused)
    basis = jnp.where(go[:, None] & at_i, j[:, None], basis)
    stalled = jnp.where(go, jnp.where(best * jnp.abs(pivot) <= tie, stalled + 1, 0), stalled)
    j_next, improvable_next = _block_entering(objective, stalled >= _STALL_PIVOTS, L, optimal_tol)
    return (tableau, objective, rhs, basis, jnp.where(go, j_next, j), jnp.where(go, improvable_next, improvable),
            blocked, stalled, k + active.astype(jnp.int32))


def _block_pivots(tableau, max_pivots, L, tols, fused=False):
    """The pivot loop of a block of padded starting tableaus ``(B, RP, CP)`` until all its LPs are
    done: the final tableaus, the basis ``(B, RP)`` and ``improvable``, ``blocked``, ``pivots``
    ``(B,)`` int32. ``fused``: see :func:`_block_pivot`."""
    B, RP, _ = tableau.shape
    row_index = jax.lax.broadcasted_iota(jnp.int32, (B, RP), 1)
    basis = jnp.zeros((B, RP), jnp.int32)
    for r, col in enumerate(L.identity_columns()):  # no constant arrays inside a Triton kernel
        basis = jnp.where(row_index == r, int(col), basis)
    zero = jnp.zeros((B,), jnp.int32)
    objective = _block_pick(tableau, 1, jnp.full((B,), L.rows, jnp.int32))
    j, improvable = _block_entering(objective, zero > 0, L, tols[0])
    rhs = _block_pick(tableau, 2, jnp.full((B,), L.n_cols, jnp.int32))
    state = (tableau, objective, rhs, basis, j, improvable, zero > 0, zero, zero)

    def running(state):
        *_, improvable, blocked, _, k = state
        return jnp.max((improvable & ~blocked & (k < max_pivots)).astype(jnp.int32)) > 0  # Triton: no bool max

    tableau, _, _, basis, _, improvable, blocked, _, pivots = jax.lax.while_loop(
        running, lambda st: _block_pivot(st, max_pivots, L, tols, fused), state)
    return tableau, basis, improvable.astype(jnp.int32), blocked.astype(jnp.int32), pivots


@functools.partial(jax.jit, static_argnames=("L", "tols", "max_pivots", "block", "num_warps", "interpret"))
def _pallas_blocks(padded, *, L, tols, max_pivots, block, num_warps, interpret):
    """:func:`_block_pivots` as one Pallas call over blocks of ``padded (n, RP, CP)``; returns the
    final tableaus, ``(n, RP)`` basis and ``(n,)`` improvable, blocked, pivots. ``interpret``:
    Pallas's interpreter (XLA, any backend) instead of Triton, for tests on a CPU."""
    from jax.experimental import pallas as pl

    n, tile = padded.shape[0], padded.shape[1:]
    RP = tile[0]  # the basis has one entry per row

    def kernel(tableau_ref, final_ref, basis_ref, improvable_ref, blocked_ref, pivots_ref):
        tableau, basis, improvable, blocked, pivots = _block_pivots(tableau_ref[...], max_pivots, L, tols,
                                                                    fused=not interpret)
        final_ref[...] = tableau
        basis_ref[...] = basis
        improvable_ref[...] = improvable
        blocked_ref[...] = blocked
        pivots_ref[...] = pivots

    params = {}
    if not interpret:
        from jax.experimental.pallas import triton as pltriton

        params["compiler_params"] = pltriton.CompilerParams(num_warps=num_warps, num_stages=1)
    flag = jax.ShapeDtypeStruct((n,), jnp.int32)
    flag_block = pl.BlockSpec((block,), lambda p: (p,))
    return pl.pallas_call(
        kernel,
        out_shape=(jax.ShapeDtypeStruct((n, *tile), padded.dtype), jax.ShapeDtypeStruct((n, RP), jnp.int32),
                   flag, flag, flag),
        grid=(n // block,),
        in_specs=[pl.BlockSpec((block, *tile), lambda p: (p, 0, 0))],
        out_specs=(pl.BlockSpec((block, *tile), lambda p: (p, 0, 0)), pl.BlockSpec((block, RP), lambda p: (p, 0)),
                   flag_block, flag_block, flag_block),
        interpret=interpret,
        **params,
    )(padded)


@functools.partial(jax.jit, static_argnames=("edges", "soft"))
def _block_start(points, normals, wrench, mu, fmax, torsion, H, h, s_max, *, edges, soft):
    """The starting tableaus of one flat piece of LPs, padded to :func:`_padded_shape` (written as
    such: on an H200 padding them after took as long as writing them), for the block kernel; the
    certificate computes its own (:func:`_block_certify`)."""
    L, _ = _layout_and_tolerances(points, H, edges, soft)
    padded, _ = _starts(points, normals, wrench, mu, fmax, torsion, H, h, s_max, edges=edges, soft=soft,
                        shape=_padded_shape(L))
    return padded


@functools.partial(jax.jit, static_argnames=("edges", "soft", "max_pivots", "block", "num_warps", "interpret"))
def _block_piece(points, normals, wrench, mu, fmax, torsion, H, h, s_max, *, edges, soft, max_pivots, block,
                 num_warps, interpret):
    """One flat piece of LPs through the start, the pivot loop and the certificate, as one
    program: one dispatch instead of three; the starting tableaus are written once, padded, for
    the kernel, and the certificate computes its own."""
    L, tols = _layout_and_tolerances(points, H, edges, soft)
    padded = _block_start(points, normals, wrench, mu, fmax, torsion, H, h, s_max, edges=edges, soft=soft)
    pivoted = _pallas_blocks(padded, L=L, tols=tols, max_pivots=max_pivots, block=block, num_warps=num_warps,
                             interpret=interpret)
    return _block_certify(points, normals, wrench, mu, fmax, torsion, H, h, s_max, *pivoted, edges=edges, soft=soft)


@functools.partial(jax.jit, static_argnames=("edges", "soft"))
def _block_certify(points, normals, wrench, mu, fmax, torsion, H, h, s_max, final, basis, improvable, blocked,
                   pivots, *, edges, soft):
    """The certificate of one flat piece's final tableaus (:func:`_pallas_blocks`' outputs), with its
    starting tableaus and data computed again from the contact data, behind a barrier so that XLA
    keeps the two computations apart: read back from the padded tableaus, the basis columns were a
    gather of scattered sectors (243 MB for 131,072 LPs on an H100), and the generators written
    out for it the piece's slowest fusion for its bytes. Computed again, first the generators, then
    the whole start, 4M-LP calls on H100s ran 3% and then 5% faster (experiments/solver_notes.md,
    sixty-third session)."""
    L, _ = _layout_and_tolerances(points, H, edges, soft)
    again = jax.lax.optimization_barrier((points, normals, wrench, mu, fmax, torsion, H, h))
    start, data = _starts(*again, s_max, edges=edges, soft=soft)
    final = final[:, :L.rows + 1, :L.n_cols + 1]
    out = jax.vmap(lambda *a: _certificate(*a, s_max, L))(start, final, basis[:, :L.rows], improvable > 0,
                                                           blocked > 0, data)
    return out + (pivots,)


def _kernel_backend(backend, cpu_stand_in):
    """A Pallas kernel's backend: "pallas" (Triton; the default on a GPU) or its CPU stand-in."""
    if backend is None:
        backend = "pallas" if jax.default_backend() == "gpu" else cpu_stand_in
    if backend not in ("pallas", cpu_stand_in):
        raise ValueError(f"backend must be 'pallas', {cpu_stand_in!r} or None; got {backend!r}")
    return backend


def _in_pieces(flat, lead, piece, block, solve_piece, to_host=None):
    """``solve_piece`` (arrays of ``piece`` LPs -> a tuple of per-LP outputs) over a flat batch in
    padded pieces (the last repeats its last LP), the outputs reshaped to the batch ``lead``.
    ``piece``: a multiple of ``block``; ``None``, the whole batch rounded up to a whole block.
    ``to_host``: see :func:`_on_host`; then a function that returns those outputs."""
    n_lps = math.prod(lead)
    if piece is None:
        piece = -(-max(n_lps, 1) // block) * block
    if piece % block:
        raise ValueError(f"block ({block}) must divide piece ({piece})")
    if to_host is not None:
        return _on_host(flat, lead, piece, solve_piece, to_host)
    return _join_pieces(_pieces(flat, n_lps, piece, solve_piece), lead=lead)


def _pieces(flat, n_lps, piece, solve_piece, started=lambda out: out):
    """``solve_piece``'s outputs per piece of ``piece`` LPs, each passed through ``started`` as
    soon as it is dispatched."""
    if n_lps == piece:
        return [started(solve_piece(list(flat)))]
    n_pieces = -(-n_lps // piece)
    flat = tuple(flat)
    if n_lps != n_pieces * piece:
        flat = tuple(_padded_to(flat, n=n_pieces * piece))
    # Each piece's LPs are sliced by a program of its own, dispatched just before the piece, so
    # that pieces come one by one for _on_host. Against one program cutting every piece at once
    # (193 copies for 4,194,304 LPs, busy 2.3 ms on an H100) it was a tie (sixty-fourth session).
    # The start indices are device scalars: as Python ints each was a copy from the host, and the
    # device idled between pieces (forty-third session).
    firsts = _piece_firsts(n_pieces=n_pieces, piece=piece)
    return [started(solve_piece(_piece_of(flat, first, piece=piece))) for first in firsts]


def _on_host(flat, lead, piece, solve_piece, to_host):
    """The outputs ``to_host`` (indices into a piece's outputs) of :func:`_in_pieces`, as NumPy
    arrays shaped to the batch ``lead``, returned by a function: each piece's copies to the host
    start as soon as the piece is dispatched, so they run while the device solves the pieces after
    it, and the function only waits for the last. Joined on the device and fetched after, the
    copies waited for the whole batch, and the host's copy out of the transfer's staging buffer
    (~6 GB/s) left the device idle: on an H100, 7-8 ms of a 4,194,304-LP call that solves in ~80
    (sixty-fourth session). The function blocks until the last piece's copies have arrived."""
    n_lps = math.prod(lead)

    def started(out):
        kept = tuple(out[k] for k in to_host)
        for array in kept:
            array.copy_to_host_async()
        return kept

    parts = _pieces(flat, n_lps, piece, solve_piece, started)

    def fetch():
        host = [np.empty((len(parts) * piece,) + a.shape[1:], a.dtype) for a in parts[0]]
        for i, part in enumerate(parts):  # in order: each piece's copy has likely arrived
            for joined, array in zip(host, part):
                joined[i * piece:(i + 1) * piece] = np.asarray(array)
        return tuple(joined[:n_lps].reshape(lead + joined.shape[1:]) for joined in host)

    return fetch


@functools.partial(jax.jit, static_argnames="n")
def _padded_to(flat, n):
    """The flat arrays padded to ``n`` LPs with copies of their last LP."""
    return [jnp.concatenate([a, jnp.broadcast_to(a[-1:], (n - a.shape[0],) + a.shape[1:])]) for a in flat]


@functools.partial(jax.jit, static_argnames=("n_pieces", "piece"))
def _piece_firsts(n_pieces, piece):
    """Each piece's first LP, as device scalars from one program."""
    return tuple(jnp.int32(k * piece) for k in range(n_pieces))


@functools.partial(jax.jit, static_argnames="piece")
def _piece_of(flat, first, piece):
    """The ``piece`` LPs of the flat arrays from LP ``first`` (a device scalar)."""
    return [jax.lax.dynamic_slice_in_dim(a, first, piece) for a in flat]


@functools.partial(jax.jit, static_argnames="lead")
def _join_pieces(parts, lead):
    """The pieces' outputs (per piece a tuple) joined, cut to the batch and reshaped to ``lead``."""
    n_lps = math.prod(lead)
    return tuple(jnp.concatenate(p)[:n_lps].reshape(lead + p[0].shape[1:]) for p in zip(*parts))


def solve_blocks(points, normals, wrench, mu, fmax, torsion, H, h, s_max, *, edges, soft, n_iter, backend=None,
                 block=None, num_warps=None, piece=None, to_host=None):
    """:func:`solve_batched`'s contract (``n_iter`` is the pivot budget), plus the pivots per LP
    last, with the pivot loop in block form. ``backend``: "pallas" (the Triton kernel; GPUs, the
    default there) or "interpret" (the same kernel in Pallas's interpreter: tests on a CPU).
    ``block``: LPs per program (default: as many padded tableaus as :data:`BLOCK_ENTRIES` hold,
    at least one; a power of two); ``num_warps``: Triton's warps per program (default
    :func:`_block_warps` of the program's entries). The flattened batch runs in padded pieces of
    ``piece`` LPs, a multiple of ``block`` (default for the kernel: the batch rounded up to a
    power of two, at most :data:`BLOCK_PIECE`; for "interpret": the batch rounded up to a whole
    block). ``to_host``: indices of the outputs wanted as NumPy arrays; then the return value is a
    function that returns them, their copies to the host overlapping the later pieces' solves."""
    backend = _kernel_backend(backend, "interpret")
    flat, lead = _flat_lps((points, normals, wrench, mu, fmax, torsion, H, h))
    n_lps = math.prod(lead)
    L, _ = _layout_and_tolerances(points, H, edges, soft)
    if block is None:
        block = max(1, BLOCK_ENTRIES // math.prod(_padded_shape(L)))
    if num_warps is None:
        num_warps = _block_warps(block * math.prod(_padded_shape(L)))
    if piece is None and backend == "pallas":
        # a power of two up to BLOCK_PIECE: few shapes, so few compilations, and little padding
        piece = min(BLOCK_PIECE, 1 << (max(n_lps, block) - 1).bit_length())

    def solve_piece(arrays):
        return _block_piece(*arrays, s_max, edges=edges, soft=soft, max_pivots=int(n_iter), block=block,
                            num_warps=num_warps, interpret=backend == "interpret")

    return _in_pieces(flat, lead, piece, block, solve_piece, to_host)


# --------------------------------------------------------------------------------------------
# The pivot loop with one LP per lane: a Pallas (Triton) kernel for GPUs.
# --------------------------------------------------------------------------------------------
#
# Above, XLA runs each pivot as ~18 kernels over the whole batch, and each reads and writes the
# tableaus in memory. Here the same pivot rule is written for ONE LP whose every tableau entry is
# a lane vector, so a pivot is straight-line elementwise arithmetic: in a Pallas kernel a program
# keeps a block of LPs' tableaus on chip for all its pivots and stops with its block's slowest
# LP. Gathers become select chains (the entering column, the leaving row), argmins running
# strict minima. The set-up and the certificate stay XLA (:func:`_start`, :func:`_certificate`,
# vmapped), so every result is certified exactly as above. Its cost is the compilation: on an
# H200 (jax 0.11.2) Triton had not built the float32 kernel for the bench LP after 380 s, so it
# was never timed there, and it is not a default.

# LPs per Pallas program (one per thread at 4 warps) and Triton's warps per program.
LANE_BLOCK = 128
LANE_WARPS = 4
# LPs per kernel call: a batch runs in padded pieces of exactly this many lanes, so one Triton
# compilation (minutes for the fused IPM, see jaxforce.fused) serves every batch size.
LANE_PIECE = 1 << 17


def _lane_argmin(keys):
    """``(index, value)``: the first smallest of a list of lanes (a running strict minimum; a NaN
    never wins)."""
    best, index = keys[0], jnp.zeros(keys[0].shape, jnp.int32)
    for c in range(1, len(keys)):
        better = keys[c] < best
        best = jnp.where(better, keys[c], best)
        index = jnp.where(better, c, index)
    return index, best


def _lane_pick(masks, values):
    """``values[i]`` per lane, where ``masks[c]`` is ``i == c``: a select chain."""
    out = values[0]
    for c in range(1, len(values)):
        out = jnp.where(masks[c], values[c], out)
    return out


def _lane_entering(objective, bland, L, optimal_tol):
    """:func:`_entering` on the objective row, a list of lanes."""
    keys = [jnp.where(bland, jnp.where(rc < -optimal_tol, float(c), np.inf), rc) for c, rc in enumerate(objective[:L.a])]
    j, smallest = _lane_argmin(keys)
    return j, jnp.where(bland, smallest < np.inf, smallest < -optimal_tol)


def _lane_pivot(state, max_pivots, L, tols):
    """:func:`_pivot` with the tableau as a list of rows of lanes and the basis as a list of
    lanes; the same rule and the same operations per entry."""
    tableau, basis, j, improvable, blocked, stalled, k = state
    optimal_tol, pivot_tol, tie = tols
    R = L.rows
    active = improvable & ~blocked & (k < max_pivots)
    bland = stalled >= _STALL_PIVOTS
    j_masks = [j == c for c in range(L.n_cols)]
    column = [_lane_pick(j_masks, row[:L.n_cols]) for row in tableau]  # rows 0..R (objective last)
    ratios, keys = [], []
    for r in range(R):
        artificial = basis[r] >= L.a
        rhs = jnp.maximum(tableau[r][-1], 0.0)
        blocks = jnp.where(artificial, jnp.abs(column[r]) > pivot_tol, column[r] > pivot_tol)
        ratios.append(jnp.where(blocks, jnp.where(artificial, 0.0, rhs) / jnp.where(blocks, column[r], 1.0), np.inf))
        size = jnp.abs(column[r])
        largest = size / (1.0 + size) + jnp.where(artificial, 2.0, 0.0)
        smallest = -jnp.where(artificial, -1, basis[r]).astype(size.dtype)
        keys.append(-jnp.where(bland, smallest, largest))
    best = ratios[0]
    for ratio in ratios[1:]:
        best = jnp.minimum(best, ratio)
    i, _ = _lane_argmin([jnp.where(ratio <= best + tie * (1.0 + best), key, np.inf)
                         for ratio, key in zip(ratios, keys)])
    blocked = blocked | (active & ~jnp.isfinite(best))
    go = active & ~blocked
    i_masks = [i == r for r in range(R)]
    pivot = _lane_pick(i_masks, column[:R])
    pivot_or_one = jnp.where(go, pivot, 1.0)
    row = [_lane_pick(i_masks, [tableau[r][c] for r in range(R)]) / pivot_or_one for c in range(L.n_cols + 1)]
    factors = [jnp.where(go, column[r] - jnp.where(i_masks[r], 1.0, 0.0), 0.0) for r in range(R)]
    factors.append(jnp.where(go, column[R], 0.0))
    tableau = [[entry - factor * row[c] for c, entry in enumerate(tab_row)] for factor, tab_row in zip(factors, tableau)]
    basis = [jnp.where(go & i_masks[r], j, basis[r]) for r in range(R)]
    stalled = jnp.where(go, jnp.where(best * jnp.abs(pivot) <= tie, stalled + 1, 0), stalled)
    j_next, improvable_next = _lane_entering(tableau[R], stalled >= _STALL_PIVOTS, L, optimal_tol)
    return (tableau, basis, jnp.where(go, j_next, j), jnp.where(go, improvable_next, improvable), blocked, stalled,
            k + active.astype(jnp.int32))


def _lane_pivots(tableau, max_pivots, L, tols):
    """The pivot loop over lanes until every lane is done: ``tableau`` is a list of rows of lanes
    (the starting tableaus); returns the final ones, the basis (a list of lanes), and the lanes
    ``improvable``, ``blocked`` and ``pivots`` (int32)."""
    shape = tableau[0][0].shape
    basis = [jnp.full(shape, col, jnp.int32) for col in L.identity_columns()]
    j, improvable = _lane_entering(tableau[L.rows], jnp.zeros(shape, bool), L, tols[0])
    zero = jnp.zeros(shape, jnp.int32)
    state = (tableau, basis, j, improvable, jnp.zeros(shape, bool), zero, zero)

    def running(state):
        _, _, _, improvable, blocked, _, k = state
        # a max over int32 lanes: Triton reduces numbers, not booleans
        return jnp.max((improvable & ~blocked & (k < max_pivots)).astype(jnp.int32)) > 0

    tableau, basis, _, improvable, blocked, _, pivots = jax.lax.while_loop(
        running, lambda st: _lane_pivot(st, max_pivots, L, tols), state)
    return tableau, basis, improvable.astype(jnp.int32), blocked.astype(jnp.int32), pivots


def _pallas_pivots(rows, max_pivots, L, tols, *, block, num_warps):
    """:func:`_lane_pivots` as one Pallas call over lanes: ``rows`` is ``(F, n)``, the tableaus'
    entries (row-major) by LP; returns ``(F, n)`` final entries, ``(rows, n)`` basis and
    ``(3, n)`` int32 flags ``(improvable, blocked, pivots)``."""
    from jax.experimental import pallas as pl

    F, n = rows.shape
    W = L.n_cols + 1

    def kernel(rows_ref, out_ref, basis_ref, flags_ref):
        tableau = [[rows_ref[r * W + c, :] for c in range(W)] for r in range(L.rows + 1)]
        tableau, basis, *flags = _lane_pivots(tableau, max_pivots, L, tols)
        for r, tab_row in enumerate(tableau):
            for c, entry in enumerate(tab_row):
                out_ref[r * W + c, :] = entry
        for r, b in enumerate(basis):
            basis_ref[r, :] = b
        for f, flag in enumerate(flags):
            flags_ref[f, :] = flag

    from jax.experimental.pallas import triton as pltriton

    return pl.pallas_call(
        kernel,
        out_shape=(jax.ShapeDtypeStruct((F, n), rows.dtype), jax.ShapeDtypeStruct((L.rows, n), jnp.int32),
                   jax.ShapeDtypeStruct((3, n), jnp.int32)),
        grid=(n // block,),
        in_specs=[pl.BlockSpec((F, block), lambda p: (0, p))],
        out_specs=(pl.BlockSpec((F, block), lambda p: (0, p)), pl.BlockSpec((L.rows, block), lambda p: (0, p)),
                   pl.BlockSpec((3, block), lambda p: (0, p))),
        compiler_params=pltriton.CompilerParams(num_warps=num_warps, num_stages=1),
    )(rows)


@functools.partial(jax.jit, static_argnames=("edges", "soft"))
def _lane_start(points, normals, wrench, mu, fmax, torsion, H, h, s_max, *, edges, soft):
    """The starting tableaus ``(n, rows + 1, n_cols + 1)``, their entries by lane ``(F, n)`` and
    the scaled data, of one flat piece of LPs."""
    start, data = _starts(points, normals, wrench, mu, fmax, torsion, H, h, s_max, edges=edges, soft=soft)
    return start, start.reshape(start.shape[0], -1).T, data


@functools.partial(jax.jit, static_argnames=("L", "tols", "max_pivots", "block", "num_warps"))
def _pallas_pivots_jit(rows, *, L, tols, max_pivots, block, num_warps):
    return _pallas_pivots(rows, max_pivots, L, tols, block=block, num_warps=num_warps)


def _eager_pivots(rows, *, L, tols, max_pivots):
    """:func:`_lane_pivots` op by op (``jax.disable_jit``): the lane code checked on a CPU, where
    XLA takes longer to compile its ~4,000 operations per pivot than Triton does."""
    W = L.n_cols + 1
    with jax.disable_jit():
        tableau, basis, *flags = _lane_pivots([[rows[r * W + c] for c in range(W)] for r in range(L.rows + 1)],
                                              max_pivots, L, tols)
    return jnp.stack([e for tab_row in tableau for e in tab_row]), jnp.stack(basis), jnp.stack(flags)


@functools.partial(jax.jit, static_argnames=("L",))
def _lane_certificate(start, final, basis, flags, data, s_max, *, L):
    out = jax.vmap(lambda *a: _certificate(*a, s_max, L))(start, final.T.reshape(start.shape), basis.T, flags[0] > 0,
                                                           flags[1] > 0, data)
    return out + (flags[2],)


def solve_lanes(points, normals, wrench, mu, fmax, torsion, H, h, s_max, *, edges, soft, n_iter, backend=None,
                block=LANE_BLOCK, num_warps=LANE_WARPS, piece=None):
    """:func:`solve_batched`'s contract (``n_iter`` is the pivot budget), plus the pivots per LP
    last, with the pivot loop in lane form. ``backend``: "pallas" (the Triton kernel; GPUs, the
    default there) or "eager" (the same lane code op by op: tests on a CPU). The flattened batch
    runs in padded pieces of ``piece`` LPs, a multiple of ``block`` (default :data:`LANE_PIECE`
    for the kernel, so one compilation serves every batch size; the batch, rounded up to a whole
    block, for "eager")."""
    backend = _kernel_backend(backend, "eager")
    flat, lead = _flat_lps((points, normals, wrench, mu, fmax, torsion, H, h))
    L, tols = _layout_and_tolerances(points, H, edges, soft)

    def solve_piece(arrays):
        start, rows, data = _lane_start(*arrays, s_max, edges=edges, soft=soft)
        if backend == "pallas":
            pivoted = _pallas_pivots_jit(rows, L=L, tols=tols, max_pivots=int(n_iter), block=block,
                                         num_warps=num_warps)
        else:
            pivoted = _eager_pivots(rows, L=L, tols=tols, max_pivots=int(n_iter))
        return _lane_certificate(start, *pivoted, data, s_max, L=L)

    return _in_pieces(flat, lead, LANE_PIECE if piece is None and backend == "pallas" else piece, block, solve_piece)
