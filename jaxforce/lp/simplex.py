"""Safety-factor LPs by a dense-tableau primal simplex, certified from the data.

The LP and its scaling are :mod:`jaxforce.lp.scaling`'s: variables
``x = lam / fmax_c`` with budgets ``sum_k x_ck <= 1``, ``t = s rho <= T``, the equality rows
``A x + v t = 0`` and the normalized ``H`` rows ``Hs x <= hs``. It is small (``R = 6 + C + m + 1``
rows, ``C K + 1`` structural columns; 11 x 41 for two soft grippers) and its optimum is a vertex,
so a primal simplex reaches it exactly in a few pivots: on the benchmark's grasp LPs 11.3 on
average, 26 at most , where the interior-point method needs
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
  ``types.STALL_PIVOTS`` degenerate pivots in a row, Bland's rule until one makes progress (it
  cannot
  cycle; Dantzig's alone cycled on 2 of the 1,000 hard test LPs).
* An LP stops when no reduced cost is below ``-tol``, or after ``max_pivots``.
* One step of iterative refinement with ``B^-1`` (the columns that started as the identity).

Nothing of the tableau is trusted. The primal ``x, t`` (basic values) and the duals (``y``, and
the budget, limit and bound multipliers, read from the objective row) are checked against the
scaled data itself: primal infeasibility, dual infeasibility and the duality gap, the same
``residual`` and ``s`` uncertainty the interior-point method reports, with the same CONVERGED
tolerances. A lane that cycles, stalls or drifts ends INACCURATE, and the certified paths
(:mod:`jaxforce.lp.certify`) re-solve it with the interior-point method,
then HiGHS. So a decision never rests on an unverified pivot sequence.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..contacts import generators_per_contact
from . import scaling
from .types import CORE_NDIM, STALL_PIVOTS, LPOutputs, Status, tolerances

__all__ = [
    "Layout",
    "ScaledData",
    "SimplexOutputs",
    "batch_shape",
    "certificate",
    "entering",
    "first_argmin",
    "flat_lps",
    "folded_min",
    "layout_and_tolerances",
    "pivot",
    "solve_batched",
    "solve_with_pivots",
    "start_tableau",
    "start_tableaus",
]


class SimplexOutputs(NamedTuple):
    """:class:`~jaxforce.lp.types.LPOutputs`' fields, and ``pivots (...)`` int32, the pivots
    each LP took."""

    s: jax.Array
    status: jax.Array
    residual: jax.Array
    lam: jax.Array
    dual: jax.Array
    budget_dual: jax.Array
    limit_dual: jax.Array
    pivots: jax.Array

    def lp_outputs(self) -> LPOutputs:
        return LPOutputs(*self[:7])


class Layout(NamedTuple):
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
        return np.r_[
            np.arange(self.a, self.a + 6),
            np.arange(self.u, self.u + self.C),
            np.arange(self.r, self.r + self.m),
            [self.q],
        ]


class ScaledData(NamedTuple):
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


def start_tableau(
    points, normals, wrench, mu, fmax, torsion, H, h, s_max, *, edges, soft, shape=None
):
    """One LP's starting tableau ``(rows + 1, n_cols + 1)`` (artificials and slacks basic) and its
    scaled data. ``shape``: a larger ``(rows, columns)`` to write the tableau into, zeros around it
    (the block kernel's padding, written once instead of padded after)."""
    dtype = points.dtype
    C = points.shape[0]
    K = generators_per_contact(edges, soft)
    m = H.shape[0]
    L = Layout(C, K, m)
    A, row_scale, _, _, rho, v, T = scaling.scale_lp(
        points, normals, wrench, mu, fmax, torsion, s_max, edges=edges, soft=soft
    )
    A_eq = A.reshape(6, C * K)  # contact-major columns
    if m:
        Hs, hs, hnorm = scaling.scaled_limits(H, h, fmax, C, K)
        Hs = Hs.reshape(m, C * K)
    else:
        Hs, hs, hnorm = jnp.zeros((0, C * K), dtype), jnp.zeros((0,), dtype), jnp.ones((0,), dtype)
    # Everything but the data is a NumPy constant: the tableau is one concatenation per block of
    # rows (assembling it from many small pieces cost more than the scaling, under vmap).
    template = _template(L, dtype, shape or (L.rows + 1, L.n_cols + 1))
    rhs = L.n_cols
    tableau = jnp.concatenate(
        [
            jnp.concatenate([A_eq, v[:, None], template[:6, L.t + 1 :]], axis=1),
            template[6 : 6 + C],
            jnp.concatenate(
                [
                    Hs,
                    template[6 + C : 6 + C + m, L.t : rhs],
                    hs[:, None],
                    template[6 + C : 6 + C + m, rhs + 1 :],
                ],
                axis=1,
            ),
            jnp.concatenate(
                [
                    template[L.rows - 1 : L.rows, :rhs],
                    T[None, None],
                    template[L.rows - 1 : L.rows, rhs + 1 :],
                ],
                axis=1,
            ),
            template[L.rows :],
        ],
        axis=0,
    )
    return tableau, ScaledData(A_eq, v, T, rho, row_scale, fmax, Hs, hs, hnorm)


@functools.lru_cache(maxsize=None)
def _template(L, dtype, shape):
    """The tableau's constant entries, in a zero array of ``shape``: budget rows (ones over each
    contact's columns, the slack, the right-hand side 1), the slacks' and artificials' identity,
    the t-bound row and the objective (minimize -t)."""
    table = np.zeros(shape, dtype)
    for c in range(L.C):
        table[6 + c, c * L.K : (c + 1) * L.K] = 1.0
        table[6 + c, L.n_cols] = 1.0
    table[np.arange(L.rows), L.identity_columns()] = 1.0
    table[L.rows - 1, L.t] = 1.0
    table[L.rows, L.t] = -1.0
    return table


def folded_min(values):
    """``jnp.min`` of a vector, folded in halves to at most 32 entries first: XLA CPU splits a
    wider reduction into two kernels, and kernels, not arithmetic, bound the pivot loop."""
    while values.shape[0] > 32:
        half = (values.shape[0] + 1) // 2
        values = jnp.minimum(values[:half], values[values.shape[0] - half :])  # overlapping halves
    return jnp.min(values)


def first_argmin(values):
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
    packed = folded_min((image & ~low) | jnp.arange(n, dtype=itype))
    index = (packed & low).astype(jnp.int32)
    value = packed & ~low
    # back to the float's bits, with the low bits cleared there too (toward zero: -inf stays -inf)
    value = jax.lax.bitcast_convert_type(
        jnp.where(value < 0, value ^ ones, value) & ~low, values.dtype
    )
    return jnp.minimum(index, n - 1), value


def entering(tableau, bland, L, optimal_tol):
    """``(j, improvable)``: the entering column, by Dantzig's rule (most negative reduced cost)
    or Bland's (the first negative one), and whether any reduced cost is negative."""
    index = jnp.arange(L.n_cols)
    reduced = jnp.where(index < L.a, tableau[L.rows, : L.n_cols], jnp.inf)
    # One reduction for both rules (each reduction is a kernel of its own in the pivot loop).
    key = jnp.where(
        bland, jnp.where(reduced < -optimal_tol, index.astype(reduced.dtype), jnp.inf), reduced
    )
    j, smallest = first_argmin(key)
    return j, jnp.where(bland, smallest < jnp.inf, smallest < -optimal_tol)


def pivot(state, max_pivots, L, tols):
    """One LP's next pivot, or nothing where it is finished: the update is masked, so a group's
    loop carries no select over its whole state. ``state = (tableau, basis, j, improvable,
    blocked, stalled, pivots)``."""
    tableau, basis, j, improvable, blocked, stalled, k = state
    optimal_tol, pivot_tol, tie = tols
    R = L.rows
    active = improvable & ~blocked & (k < max_pivots)
    bland = stalled >= STALL_PIVOTS
    column_full = tableau[:, j]
    column = column_full[:R]
    rhs = jnp.maximum(tableau[:R, -1], 0.0)
    artificial = basis >= L.a
    blocks = jnp.where(artificial, jnp.abs(column) > pivot_tol, column > pivot_tol)
    ratio = jnp.where(
        blocks, jnp.where(artificial, 0.0, rhs) / jnp.where(blocks, column, 1.0), jnp.inf
    )
    best = jnp.min(ratio)
    tied = ratio <= best + tie * (1.0 + best)
    # Among tied rows: artificials first, then the largest pivot (stable), or under Bland's rule
    # the smallest basic index (artificials count as smallest: they never re-enter).
    size = jnp.abs(column)
    largest = size / (1.0 + size) + 2.0 * artificial  # artificials in [2, 3), the others in [0, 1)
    smallest = -jnp.where(artificial, -1, basis).astype(column.dtype)
    i, _ = first_argmin(jnp.where(tied, -jnp.where(bland, smallest, largest), jnp.inf))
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
    j_next, improvable_next = entering(tableau, stalled >= STALL_PIVOTS, L, optimal_tol)
    return (
        tableau,
        basis,
        jnp.where(go, j_next, j),
        jnp.where(go, improvable_next, improvable),
        blocked,
        stalled,
        k + active,
    )


def certificate(start, tableau, basis, improvable, blocked, data, s_max, L):
    """One LP's outputs in ``solver._lp_kernel``'s form, ``(s, status, residual, lam (C K,),
    dual (6,), budget_dual (C,), limit_dual (m,))``, after one step of iterative refinement, with
    the residual measured against the scaled data (nothing of the tableau is trusted)."""
    dtype = tableau.dtype
    d = np.dtype(dtype)
    R, CK = L.rows, L.C * L.K
    # The columns that started as the identity now hold B^-1, row for row: one refinement step
    # with it corrects the pivots' round-off (~1e-9 after 30 pivots on ill-conditioned LPs).
    constraints, rhs, cost = start[:R, : L.n_cols], start[:R, -1], start[R, : L.n_cols]
    B_inv = _identity_block(tableau[:R], L)
    B = constraints[:, basis]
    values = tableau[:R, -1]
    values = values + B_inv @ (rhs - B @ values)
    prices = -_identity_block(
        tableau[R], L
    )  # simplex multipliers: reduced costs = cost - constraints^T prices
    prices = prices + B_inv.T @ (cost[basis] - B.T @ prices)
    primal = jnp.zeros((L.n_cols,), dtype).at[basis].set(values)
    x, t = primal[:CK], primal[L.t]
    # In the interior-point method's sign convention (solver._lp_kernel's residuals).
    y = prices[:6]
    pu, pr, pq = -prices[6 : 6 + L.C], -prices[6 + L.C : 6 + L.C + L.m], -prices[R - 1]
    A_eq, v, T, rho = data.A_eq, data.v, data.T, data.rho
    r_E = A_eq @ x + v * t
    # The budget rows are ones over each contact's columns: as sums and repeats, not read from the
    # start (on a GPU the reads of the start's budget rows were a pass of their own).
    budget_use = jnp.sum(x.reshape(L.C, L.K), axis=1)
    primal_infeasibility = _largest(
        jnp.abs(r_E), budget_use - 1.0, data.Hs @ x - data.hs, -x, t - T, -t
    )
    zx = jnp.repeat(pu, L.K) + pr @ data.Hs - y @ A_eq
    zt = -1.0 - v @ y + pq
    dual_infeasibility = _largest(-zx, -zt, -pu, -pr, -pq)
    gap = jnp.abs(jnp.sum(pu) + data.hs @ pr + T * pq - t) / (1.0 + jnp.abs(t))
    residual = jnp.maximum(jnp.maximum(primal_infeasibility, dual_infeasibility), gap)
    tiny = jnp.asarray(np.sqrt(np.finfo(d).tiny), dtype)
    s_uncertainty = jnp.max(jnp.abs(r_E)) / jnp.maximum(
        jnp.linalg.norm(v) * jnp.maximum(t, rho), tiny
    )
    ok = ~improvable & ~blocked & jnp.isfinite(residual) & (residual < tolerances(d).converged)
    ok = ok & (s_uncertainty < tolerances(d).s_uncertainty)
    status = jnp.where(ok, Status.CONVERGED, Status.INACCURATE).astype(jnp.int32)
    residual = jnp.where(jnp.isfinite(residual), residual, jnp.inf)
    s = jnp.clip(t / rho, 0.0, s_max)
    lam = jnp.maximum(x, 0.0) * jnp.repeat(data.fmax, L.K)
    return LPOutputs(
        s,
        status,
        residual,
        lam,
        y * data.row_scale / rho,
        pu / (rho * data.fmax),
        pr / (rho * data.hnorm),
    )


def _identity_block(rows, L):
    """``rows[..., L.identity_columns()]`` as two static slices: the identity columns are the
    artificials ``[a, a + 6)`` then the slacks ``[u, a)``, both contiguous. (An index array is a
    gather, which on a GPU reads a memory sector per entry of the final tableaus.)"""
    assert np.array_equal(L.identity_columns(), np.r_[L.a : L.a + 6, L.u : L.a])
    return jnp.concatenate([rows[..., L.a : L.a + 6], rows[..., L.u : L.a]], axis=-1)


def _largest(*values):
    """The largest entry of all ``values`` (scalars and vectors, the empty ones skipped), and at
    least 0: as a maximum of maxima, with no concatenation for XLA to write out (on a GPU the
    certificate's two concatenations were kernels of their own)."""
    return functools.reduce(
        jnp.maximum, [jnp.max(v) for v in values if v.size], jnp.zeros((), values[0].dtype)
    )


def layout_and_tolerances(points, H, edges, soft):
    """The tableau's layout and the tolerances ``(optimal, pivot, tie)`` for these LPs."""
    d = np.dtype(points.dtype)
    return (
        Layout(points.shape[-2], generators_per_contact(edges, soft), H.shape[-2]),
        (tolerances(d).optimal, tolerances(d).pivot, tolerances(d).ratio_tie),
    )


def batch_shape(arrays):
    """The broadcast batch shape of the kernel's arrays."""
    return tuple(np.broadcast_shapes(*(a.shape[: a.ndim - n] for a, n in zip(arrays, CORE_NDIM))))


def flat_lps(arrays):
    """The kernel's arrays broadcast and flattened to one leading axis, and the batch shape."""
    lead = batch_shape(arrays)
    n_lps = math.prod(lead)
    return [
        jnp.broadcast_to(a, lead + a.shape[a.ndim - n :]).reshape((n_lps,) + a.shape[a.ndim - n :])
        for a, n in zip(arrays, CORE_NDIM)
    ], lead


def start_tableaus(
    points, normals, wrench, mu, fmax, torsion, H, h, s_max, *, edges, soft, shape=None
):
    """:func:`start_tableau` for each LP of a flat batch (one leading axis)."""
    return jax.vmap(
        functools.partial(start_tableau, edges=edges, soft=soft, shape=shape),
        in_axes=(0,) * 8 + (None,),
    )(points, normals, wrench, mu, fmax, torsion, H, h, s_max)


def _solve_group(
    points, normals, wrench, mu, fmax, torsion, H, h, s_max, max_pivots, *, edges, soft
):
    """A group of LPs (one leading axis): set-up and certificate vmapped per LP, the pivots in one
    loop over the group that stops with its slowest LP. Returns the certificate's outputs and
    the pivots each LP took."""
    n = points.shape[0]
    L, tols = layout_and_tolerances(points, H, edges, soft)
    start, data = start_tableaus(
        points, normals, wrench, mu, fmax, torsion, H, h, s_max, edges=edges, soft=soft
    )
    basis = jnp.broadcast_to(jnp.asarray(L.identity_columns(), jnp.int32), (n, L.rows))
    j, improvable = jax.vmap(lambda tab: entering(tab, False, L, tols[0]))(start)
    zero = jnp.zeros((n,), jnp.int32)
    state = (start, basis, j, improvable, jnp.zeros((n,), bool), zero, zero)
    step = jax.vmap(lambda st: pivot(st, max_pivots, L, tols))

    def running(state):
        _, _, _, improvable, blocked, _, k = state
        return jnp.any(improvable & ~blocked & (k < max_pivots))

    tableau, basis, _, improvable, blocked, _, pivots = jax.lax.while_loop(running, step, state)
    out = jax.vmap(lambda *a: certificate(*a, s_max, L))(
        start, tableau, basis, improvable, blocked, data
    )
    return SimplexOutputs(*out, pivots)


@functools.partial(jax.jit, static_argnames=("edges", "soft", "group"))
def _solve_batched_jit(
    points,
    normals,
    wrench,
    mu,
    fmax,
    torsion,
    H,
    h,
    s_max,
    max_pivots,
    n_real=None,
    *,
    edges,
    soft,
    group=None,
):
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
    flat, lead = flat_lps((points, normals, wrench, mu, fmax, torsion, H, h))
    n_lps = math.prod(lead)
    if group is None or n_lps % group or n_lps <= group:
        group = n_lps
    solve = functools.partial(
        _solve_group, s_max=s_max, max_pivots=max_pivots, edges=edges, soft=soft
    )
    groups = [a.reshape((n_lps // group, group) + a.shape[1:]) for a in flat]
    if n_real is None:
        out = jax.lax.map(lambda a: solve(*a), groups)
    else:
        shapes = jax.eval_shape(solve, *(g[0] for g in groups))

        def live_group(args):
            first, arrays = args
            return jax.lax.cond(
                first < n_real,
                lambda a: solve(*a),
                lambda a: type(shapes)(*(jnp.zeros(o.shape, o.dtype) for o in shapes)),
                arrays,
            )

        out = jax.lax.map(live_group, (jnp.arange(0, n_lps, group, dtype=jnp.int32), groups))
    return SimplexOutputs(*(o.reshape(lead + o.shape[2:]) for o in out))


def solve_with_pivots(lp, s_max, *, edges, soft, n_iter, group=None, n_real=None) -> SimplexOutputs:
    """The simplex's outputs for the :class:`~jaxforce.lp.types.LPArrays` ``lp`` (``n_iter`` is
    the pivot budget), by the XLA pivot loop in groups of ``group`` LPs (see
    :func:`_solve_batched_jit`); with ``n_real``, only the first ``n_real`` flat LPs are solved
    (the CPU pieces' padding)."""
    n_real = None if n_real is None else np.int32(n_real)
    return _solve_batched_jit(
        *lp, s_max, np.int32(n_iter), n_real, edges=edges, soft=soft, group=group
    )


def solve_batched(lp, s_max, *, edges, soft, n_iter, group=None, n_real=None) -> LPOutputs:
    """:func:`solve_with_pivots`' :class:`~jaxforce.lp.types.LPOutputs`."""
    return solve_with_pivots(
        lp, s_max, edges=edges, soft=soft, n_iter=n_iter, group=group, n_real=n_real
    ).lp_outputs()
