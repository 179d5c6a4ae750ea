"""The simplex's pivot loop as Pallas (Triton) kernels for GPUs: a developer API.

Two forms of the same pivot rule as :func:`jaxforce.lp.simplex.pivot`, the set-up
(:func:`jaxforce.lp.simplex.start_tableaus`) and the certificate
(:func:`jaxforce.lp.simplex.certificate`) shared with the XLA loop, so every result is certified
from the data exactly as there:

* :func:`solve_blocks`: a program holds a block of LPs' padded tableaus as one array (the
  default on a GPU, see :func:`jaxforce.lp.dispatch.gpu_simplex_kernel`);
* :func:`solve_lanes`: one LP per lane, straight-line code.

Both take an :class:`~jaxforce.lp.types.LPArrays` (prepared by
:func:`jaxforce.lp.validation.prepare`) and return :class:`~jaxforce.lp.simplex.SimplexOutputs`;
``backend="interpret"`` / ``"eager"`` runs them on a CPU (tests). Experiments may use the names
in ``__all__``.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

from . import pieces, simplex
from .simplex import SimplexOutputs
from .types import STALL_PIVOTS

__all__ = [
    "BLOCK_ENTRIES",
    "BLOCK_ENTRIES_PER_WARP",
    "BLOCK_PIECE",
    "LANE_BLOCK",
    "LANE_PIECE",
    "LANE_WARPS",
    "MAX_BLOCK_WARPS",
    "block_certify",
    "block_piece",
    "block_start",
    "block_warps",
    "padded_shape",
    "pallas_blocks",
    "solve_blocks",
    "solve_lanes",
]


def _kernel_backend(backend, cpu_stand_in):
    """A Pallas kernel's backend: "pallas" (Triton; the default on a GPU) or its CPU stand-in."""
    if backend is None:
        backend = "pallas" if jax.default_backend() == "gpu" else cpu_stand_in
    if backend not in ("pallas", cpu_stand_in):
        raise ValueError(f"backend must be 'pallas', {cpu_stand_in!r} or None; got {backend!r}")
    return backend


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
# and update as :func:`jaxforce.lp.simplex.pivot`, but for near-ties of the argmins (broken toward
# the first index
# within 2^-17 relative in float32, see :func:`_block_entering` and :func:`_leaving_keys`) and,
# on a GPU, the fused multiply-adds of the update.

# Tableau entries per program, and per warp of a program. One LP of two soft grippers (16 x 64
# padded) gets a program and one warp to itself: on an H200 (float32, 131,072 LPs,
# experiments/profile_kernel.py) its pivot loop ran 6.6e7 LP/s, against 3.1e7 for four LPs
# at one warp, 4.3e7 for two at two and 2.3e7 for four at four (a former default); float64 ranked
# the same (9.0e6 against 5.4e6 for that one). Fewer LPs a program mean fewer pivots waited for
# (a program stops with its block's slowest LP: 11.3 on average for one, 15.3 the slowest of
# four). One LP with joint-torque rows (64 x 128, unmeasured) keeps its four warps.
BLOCK_ENTRIES = 1024
BLOCK_ENTRIES_PER_WARP = 1024
MAX_BLOCK_WARPS = 4
# The block kernel's largest piece (LPs a program of start, pivot loop and certificate solves):
# on H100s at 4,194,304 float32 LPs, pieces of 262,144 ran 0.5-3.4% faster than of 131,072 in six
# interleaved pairs (fewer programs, and a kernel's last wave of LPs a smaller part of each), and
# 524,288 no faster. A piece holds ~2.5 GB of float32 tableaus.
BLOCK_PIECE = 1 << 18


def padded_shape(L):
    """The tableau's ``(rows + 1, n_cols + 1)`` rounded up to powers of two (Triton's blocks)."""
    return 1 << L.rows.bit_length(), 1 << L.n_cols.bit_length()


def block_warps(entries):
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
    excluded = jnp.asarray(
        np.iinfo(itype).max, itype
    )  # all its low bits set: it stays itself below
    packed = jnp.min(keys | jax.lax.broadcasted_iota(itype, keys.shape, axis), axis=axis)
    return (packed & ((1 << index_bits) - 1)).astype(jnp.int32), packed < excluded


def _block_entering(objective, bland, L, optimal_tol):
    """:func:`jaxforce.lp.simplex.entering` for each LP of a block, from its objective rows ``(B,
    CP)``: Dantzig's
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
    index, artificials (-1) first. The same order as :func:`jaxforce.lp.simplex.pivot`'s ``size /
    (1 + size) + 2``
    without a division per row, but for sizes within 2^-18 relative (there, the first row)."""
    itype, width = _int_type(size.dtype)
    flag = (
        width - 2 - index_bits
    )  # above every shifted size's bits, below the sign once shifted back
    magnitude = jax.lax.bitcast_convert_type(size, itype) >> (index_bits + 1)
    dantzig = -(
        magnitude | jnp.where(artificial, jnp.asarray(1 << flag, itype), jnp.zeros((), itype))
    )
    return (
        jnp.where(bland[:, None], jnp.where(artificial, -1, basis).astype(itype), dantzig)
        << index_bits
    )


def _minus_product(c, a, b, fused):
    """``c - a * b`` (``a`` and ``b`` broadcast to ``c``'s shape); with ``fused``, one correctly
    rounded fused multiply-add per entry in PTX, where Triton emits a multiply and a subtract (the
    rank-one update is a third of the loop's floating-point instructions), else in two steps
    (Pallas's interpreter, any backend)."""
    if not fused:
        return c - a * b
    width, register = ("f64", "l") if c.dtype == jnp.float64 else ("f32", "r")
    (out,) = pltriton.elementwise_inline_asm(
        f"fma.rn.{width} $0, $1, $2, $3;",
        args=[jnp.broadcast_to(-a, c.shape), jnp.broadcast_to(b, c.shape), c],
        constraints=",".join(["=" + register] + [register] * 3),
        pack=1,
        result_shape_dtypes=[jax.ShapeDtypeStruct(c.shape, c.dtype)],
    )
    return out


def _block_pivot(state, max_pivots, L, tols, fused=False):
    """:func:`jaxforce.lp.simplex.pivot` for each LP of a block: ``tableau (B, RP, CP)``, its
    objective row
    ``objective (B, CP)`` and right-hand side ``rhs (B, RP)`` carried beside it (updated by the
    same arithmetic, so the pricing and the ratio test need no masked sum over the whole tile),
    ``basis (B, RP)`` (the padding rows' entries unused), the rest ``(B,)``.

    Written for the instructions a warp issues, which bound the loop (ncu on an H200, of a form
    without these choices: 76% of cycles issue, 126 registers, 25% occupancy, ~775 warp
    instructions per LP and pivot; this form issues 20% fewer): a vector over the rows is held 8
    times per thread and replicated over 16 lanes, so each operation on one costs as much as a
    quarter of the tile's
    update. Hence one integer reduction per arg-min, no division in the tie-break, and ``go``
    applied to the pivot row (64 entries) rather than to the factors. ``fused``: the updates as
    fused multiply-adds (Triton only), the same rounding for the tile and the two vectors carried
    beside it."""
    tableau, objective, rhs, basis, j, improvable, blocked, stalled, k = state
    optimal_tol, pivot_tol, tie = tols
    B, RP, CP = tableau.shape
    active = improvable & ~blocked & (k < max_pivots)
    bland = stalled >= STALL_PIVOTS
    column = _block_pick(tableau, 2, j)  # (B, RP): constraint rows, the objective at L.rows, zeros
    row_index = jax.lax.broadcasted_iota(jnp.int32, (B, RP), 1)
    artificial = basis >= L.a
    size = jnp.abs(column)
    # an artificial blocks at ratio 0 either way; the others where the column is positive
    magnitude = jnp.where(artificial, size, column)
    blocks = (row_index < L.rows) & (magnitude > pivot_tol)
    numerator = jnp.where(artificial, 0.0, jnp.maximum(rhs, 0.0))
    ratio = jnp.where(
        blocks, numerator / magnitude, jnp.inf
    )  # the rows that do not block: never read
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
    row = jnp.where(
        go[:, None], _block_pick(tableau, 1, i) / jnp.where(go, pivot, 1.0)[:, None], 0.0
    )
    factor = column - jnp.where(at_i, 1.0, 0.0)  # a zero row (not go) leaves everything as it was
    tableau = _minus_product(tableau, factor[:, :, None], row[:, None, :], fused)
    # The objective row and the right-hand side carried beside the tableau take the same update
    # as their entries in it (so the same pricing and ratios), from vectors: no masked sum over
    # the whole tile for either next pivot (H100: +2-4% LP/s at 4M LPs).
    objective_factor = jnp.sum(jnp.where(row_index == L.rows, factor, 0.0), axis=1)
    objective = _minus_product(objective, objective_factor[:, None], row, fused)
    cols = jax.lax.broadcasted_iota(jnp.int32, (B, CP), 1)
    rhs = _minus_product(
        rhs, factor, jnp.sum(jnp.where(cols == L.n_cols, row, 0.0), axis=1)[:, None], fused
    )
    basis = jnp.where(go[:, None] & at_i, j[:, None], basis)
    stalled = jnp.where(go, jnp.where(best * jnp.abs(pivot) <= tie, stalled + 1, 0), stalled)
    j_next, improvable_next = _block_entering(objective, stalled >= STALL_PIVOTS, L, optimal_tol)
    return (
        tableau,
        objective,
        rhs,
        basis,
        jnp.where(go, j_next, j),
        jnp.where(go, improvable_next, improvable),
        blocked,
        stalled,
        k + active.astype(jnp.int32),
    )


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
        return (
            jnp.max((improvable & ~blocked & (k < max_pivots)).astype(jnp.int32)) > 0
        )  # Triton: no bool max

    tableau, _, _, basis, _, improvable, blocked, _, pivots = jax.lax.while_loop(
        running, lambda st: _block_pivot(st, max_pivots, L, tols, fused), state
    )
    return tableau, basis, improvable.astype(jnp.int32), blocked.astype(jnp.int32), pivots


@functools.partial(
    jax.jit, static_argnames=("L", "tols", "max_pivots", "block", "num_warps", "interpret")
)
def pallas_blocks(padded, *, L, tols, max_pivots, block, num_warps, interpret):
    """:func:`_block_pivots` as one Pallas call over blocks of ``padded (n, RP, CP)``; returns the
    final tableaus, ``(n, RP)`` basis and ``(n,)`` improvable, blocked, pivots. ``interpret``:
    Pallas's interpreter (XLA, any backend) instead of Triton, for tests on a CPU."""
    n, tile = padded.shape[0], padded.shape[1:]
    RP = tile[0]  # the basis has one entry per row

    def kernel(tableau_ref, final_ref, basis_ref, improvable_ref, blocked_ref, pivots_ref):
        tableau, basis, improvable, blocked, pivots = _block_pivots(
            tableau_ref[...], max_pivots, L, tols, fused=not interpret
        )
        final_ref[...] = tableau
        basis_ref[...] = basis
        improvable_ref[...] = improvable
        blocked_ref[...] = blocked
        pivots_ref[...] = pivots

    params = {}
    if not interpret:
        params["compiler_params"] = pltriton.CompilerParams(num_warps=num_warps, num_stages=1)
    flag = jax.ShapeDtypeStruct((n,), jnp.int32)
    flag_block = pl.BlockSpec((block,), lambda p: (p,))
    return pl.pallas_call(
        kernel,
        out_shape=(
            jax.ShapeDtypeStruct((n, *tile), padded.dtype),
            jax.ShapeDtypeStruct((n, RP), jnp.int32),
            flag,
            flag,
            flag,
        ),
        grid=(n // block,),
        in_specs=[pl.BlockSpec((block, *tile), lambda p: (p, 0, 0))],
        out_specs=(
            pl.BlockSpec((block, *tile), lambda p: (p, 0, 0)),
            pl.BlockSpec((block, RP), lambda p: (p, 0)),
            flag_block,
            flag_block,
            flag_block,
        ),
        interpret=interpret,
        **params,
    )(padded)


@functools.partial(jax.jit, static_argnames=("edges", "soft"))
def block_start(points, normals, wrench, mu, fmax, torsion, H, h, s_max, *, edges, soft):
    """The starting tableaus of one flat piece of LPs, padded to :func:`padded_shape` (written as
    such: on an H200 padding them after took as long as writing them), for the block kernel; the
    certificate computes its own (:func:`block_certify`)."""
    L, _ = simplex.layout_and_tolerances(points, H, edges, soft)
    padded, _ = simplex.start_tableaus(
        points,
        normals,
        wrench,
        mu,
        fmax,
        torsion,
        H,
        h,
        s_max,
        edges=edges,
        soft=soft,
        shape=padded_shape(L),
    )
    return padded


@functools.partial(
    jax.jit, static_argnames=("edges", "soft", "max_pivots", "block", "num_warps", "interpret")
)
def block_piece(
    points,
    normals,
    wrench,
    mu,
    fmax,
    torsion,
    H,
    h,
    s_max,
    *,
    edges,
    soft,
    max_pivots,
    block,
    num_warps,
    interpret,
):
    """One flat piece of LPs through the start, the pivot loop and the certificate, as one
    program: one dispatch instead of three; the starting tableaus are written once, padded, for
    the kernel, and the certificate computes its own."""
    L, tols = simplex.layout_and_tolerances(points, H, edges, soft)
    padded = block_start(
        points, normals, wrench, mu, fmax, torsion, H, h, s_max, edges=edges, soft=soft
    )
    pivoted = pallas_blocks(
        padded,
        L=L,
        tols=tols,
        max_pivots=max_pivots,
        block=block,
        num_warps=num_warps,
        interpret=interpret,
    )
    return block_certify(
        points, normals, wrench, mu, fmax, torsion, H, h, s_max, *pivoted, edges=edges, soft=soft
    )


@functools.partial(jax.jit, static_argnames=("edges", "soft"))
def block_certify(
    points,
    normals,
    wrench,
    mu,
    fmax,
    torsion,
    H,
    h,
    s_max,
    final,
    basis,
    improvable,
    blocked,
    pivots,
    *,
    edges,
    soft,
):
    """The certificate of one flat piece's final tableaus (:func:`pallas_blocks`' outputs), with its
    starting tableaus and data computed again from the contact data, behind a barrier so that XLA
    keeps the two computations apart: read back from the padded tableaus, the basis columns were a
    gather of scattered sectors (243 MB for 131,072 LPs on an H100), and the generators written
    out for it the piece's slowest fusion for its bytes. Computed again, first the generators, then
    the whole start, 4M-LP calls on H100s ran 3% and then 5% faster."""
    L, _ = simplex.layout_and_tolerances(points, H, edges, soft)
    again = jax.lax.optimization_barrier((points, normals, wrench, mu, fmax, torsion, H, h))
    start, data = simplex.start_tableaus(*again, s_max, edges=edges, soft=soft)
    final = final[:, : L.rows + 1, : L.n_cols + 1]
    out = jax.vmap(lambda *a: simplex.certificate(*a, s_max, L))(
        start, final, basis[:, : L.rows], improvable > 0, blocked > 0, data
    )
    return SimplexOutputs(*out, pivots)


def solve_blocks(
    lp,
    s_max,
    *,
    edges,
    soft,
    n_iter,
    backend=None,
    block=None,
    num_warps=None,
    piece=None,
    to_host=None,
):
    """The simplex's :class:`~jaxforce.lp.simplex.SimplexOutputs` of the
    :class:`~jaxforce.lp.types.LPArrays` ``lp`` (``n_iter`` is the pivot budget), with the pivot
    loop in block form. ``backend``: "pallas" (the Triton kernel; GPUs, the
    default there) or "interpret" (the same kernel in Pallas's interpreter: tests on a CPU).
    ``block``: LPs per program (default: as many padded tableaus as :data:`BLOCK_ENTRIES` hold,
    at least one; a power of two); ``num_warps``: Triton's warps per program (default
    :func:`block_warps` of the program's entries). The flattened batch runs in padded pieces of
    ``piece`` LPs, a multiple of ``block`` (default for the kernel: the batch rounded up to a
    power of two, at most :data:`BLOCK_PIECE`; for "interpret": the batch rounded up to a whole
    block). ``to_host``: names of the outputs wanted as NumPy arrays; then the return value is a
    function that returns them, their copies to the host overlapping the later pieces' solves."""
    backend = _kernel_backend(backend, "interpret")
    flat, lead = simplex.flat_lps(lp)
    n_lps = math.prod(lead)
    L, _ = simplex.layout_and_tolerances(lp.points, lp.H, edges, soft)
    if block is None:
        block = max(1, BLOCK_ENTRIES // math.prod(padded_shape(L)))
    if num_warps is None:
        num_warps = block_warps(block * math.prod(padded_shape(L)))
    if piece is None and backend == "pallas":
        # a power of two up to BLOCK_PIECE: few shapes, so few compilations, and little padding
        piece = min(BLOCK_PIECE, 1 << (max(n_lps, block) - 1).bit_length())

    def solve_piece(arrays):
        return block_piece(
            *arrays,
            s_max,
            edges=edges,
            soft=soft,
            max_pivots=int(n_iter),
            block=block,
            num_warps=num_warps,
            interpret=backend == "interpret",
        )

    return pieces.in_pieces(flat, lead, piece, block, solve_piece, to_host)


# --------------------------------------------------------------------------------------------
# The pivot loop with one LP per lane: a Pallas (Triton) kernel for GPUs.
# --------------------------------------------------------------------------------------------
#
# Above, XLA runs each pivot as ~18 kernels over the whole batch, and each reads and writes the
# tableaus in memory. Here the same pivot rule is written for ONE LP whose every tableau entry is
# a lane vector, so a pivot is straight-line elementwise arithmetic: in a Pallas kernel a program
# keeps a block of LPs' tableaus on chip for all its pivots and stops with its block's slowest
# LP. Gathers become select chains (the entering column, the leaving row), argmins running
# strict minima. The set-up and the certificate stay XLA
# (:func:`jaxforce.lp.simplex.start_tableau`, :func:`jaxforce.lp.simplex.certificate`,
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
    """:func:`jaxforce.lp.simplex.entering` on the objective row, a list of lanes."""
    keys = [
        jnp.where(bland, jnp.where(rc < -optimal_tol, float(c), np.inf), rc)
        for c, rc in enumerate(objective[: L.a])
    ]
    j, smallest = _lane_argmin(keys)
    return j, jnp.where(bland, smallest < np.inf, smallest < -optimal_tol)


def _lane_pivot(state, max_pivots, L, tols):
    """:func:`jaxforce.lp.simplex.pivot` with the tableau as a list of rows of lanes and the basis
    as a list of
    lanes; the same rule and the same operations per entry."""
    tableau, basis, j, improvable, blocked, stalled, k = state
    optimal_tol, pivot_tol, tie = tols
    R = L.rows
    active = improvable & ~blocked & (k < max_pivots)
    bland = stalled >= STALL_PIVOTS
    j_masks = [j == c for c in range(L.n_cols)]
    column = [_lane_pick(j_masks, row[: L.n_cols]) for row in tableau]  # rows 0..R (objective last)
    ratios, keys = [], []
    for r in range(R):
        artificial = basis[r] >= L.a
        rhs = jnp.maximum(tableau[r][-1], 0.0)
        blocks = jnp.where(artificial, jnp.abs(column[r]) > pivot_tol, column[r] > pivot_tol)
        ratios.append(
            jnp.where(
                blocks, jnp.where(artificial, 0.0, rhs) / jnp.where(blocks, column[r], 1.0), np.inf
            )
        )
        size = jnp.abs(column[r])
        largest = size / (1.0 + size) + jnp.where(artificial, 2.0, 0.0)
        smallest = -jnp.where(artificial, -1, basis[r]).astype(size.dtype)
        keys.append(-jnp.where(bland, smallest, largest))
    best = ratios[0]
    for ratio in ratios[1:]:
        best = jnp.minimum(best, ratio)
    i, _ = _lane_argmin(
        [
            jnp.where(ratio <= best + tie * (1.0 + best), key, np.inf)
            for ratio, key in zip(ratios, keys)
        ]
    )
    blocked = blocked | (active & ~jnp.isfinite(best))
    go = active & ~blocked
    i_masks = [i == r for r in range(R)]
    pivot = _lane_pick(i_masks, column[:R])
    pivot_or_one = jnp.where(go, pivot, 1.0)
    row = [
        _lane_pick(i_masks, [tableau[r][c] for r in range(R)]) / pivot_or_one
        for c in range(L.n_cols + 1)
    ]
    factors = [jnp.where(go, column[r] - jnp.where(i_masks[r], 1.0, 0.0), 0.0) for r in range(R)]
    factors.append(jnp.where(go, column[R], 0.0))
    tableau = [
        [entry - factor * row[c] for c, entry in enumerate(tab_row)]
        for factor, tab_row in zip(factors, tableau)
    ]
    basis = [jnp.where(go & i_masks[r], j, basis[r]) for r in range(R)]
    stalled = jnp.where(go, jnp.where(best * jnp.abs(pivot) <= tie, stalled + 1, 0), stalled)
    j_next, improvable_next = _lane_entering(tableau[R], stalled >= STALL_PIVOTS, L, optimal_tol)
    return (
        tableau,
        basis,
        jnp.where(go, j_next, j),
        jnp.where(go, improvable_next, improvable),
        blocked,
        stalled,
        k + active.astype(jnp.int32),
    )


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
        running, lambda st: _lane_pivot(st, max_pivots, L, tols), state
    )
    return tableau, basis, improvable.astype(jnp.int32), blocked.astype(jnp.int32), pivots


def _pallas_pivots(rows, max_pivots, L, tols, *, block, num_warps):
    """:func:`_lane_pivots` as one Pallas call over lanes: ``rows`` is ``(F, n)``, the tableaus'
    entries (row-major) by LP; returns ``(F, n)`` final entries, ``(rows, n)`` basis and
    ``(3, n)`` int32 flags ``(improvable, blocked, pivots)``."""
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

    return pl.pallas_call(
        kernel,
        out_shape=(
            jax.ShapeDtypeStruct((F, n), rows.dtype),
            jax.ShapeDtypeStruct((L.rows, n), jnp.int32),
            jax.ShapeDtypeStruct((3, n), jnp.int32),
        ),
        grid=(n // block,),
        in_specs=[pl.BlockSpec((F, block), lambda p: (0, p))],
        out_specs=(
            pl.BlockSpec((F, block), lambda p: (0, p)),
            pl.BlockSpec((L.rows, block), lambda p: (0, p)),
            pl.BlockSpec((3, block), lambda p: (0, p)),
        ),
        compiler_params=pltriton.CompilerParams(num_warps=num_warps, num_stages=1),
    )(rows)


@functools.partial(jax.jit, static_argnames=("edges", "soft"))
def _lane_start(points, normals, wrench, mu, fmax, torsion, H, h, s_max, *, edges, soft):
    """The starting tableaus ``(n, rows + 1, n_cols + 1)``, their entries by lane ``(F, n)`` and
    the scaled data, of one flat piece of LPs."""
    start, data = simplex.start_tableaus(
        points, normals, wrench, mu, fmax, torsion, H, h, s_max, edges=edges, soft=soft
    )
    return start, start.reshape(start.shape[0], -1).T, data


@functools.partial(jax.jit, static_argnames=("L", "tols", "max_pivots", "block", "num_warps"))
def _pallas_pivots_jit(rows, *, L, tols, max_pivots, block, num_warps):
    return _pallas_pivots(rows, max_pivots, L, tols, block=block, num_warps=num_warps)


def _eager_pivots(rows, *, L, tols, max_pivots):
    """:func:`_lane_pivots` op by op (``jax.disable_jit``): the lane code checked on a CPU, where
    XLA takes longer to compile its ~4,000 operations per pivot than Triton does."""
    W = L.n_cols + 1
    with jax.disable_jit():
        tableau, basis, *flags = _lane_pivots(
            [[rows[r * W + c] for c in range(W)] for r in range(L.rows + 1)], max_pivots, L, tols
        )
    return (
        jnp.stack([e for tab_row in tableau for e in tab_row]),
        jnp.stack(basis),
        jnp.stack(flags),
    )


@functools.partial(jax.jit, static_argnames=("L",))
def _lane_certificate(start, final, basis, flags, data, s_max, *, L):
    out = jax.vmap(lambda *a: simplex.certificate(*a, s_max, L))(
        start, final.T.reshape(start.shape), basis.T, flags[0] > 0, flags[1] > 0, data
    )
    return SimplexOutputs(*out, flags[2])


def solve_lanes(
    lp,
    s_max,
    *,
    edges,
    soft,
    n_iter,
    backend=None,
    block=LANE_BLOCK,
    num_warps=LANE_WARPS,
    piece=None,
):
    """:func:`solve_blocks`' contract, with the pivot loop in lane form. ``backend``: "pallas" (the
    Triton kernel; GPUs, the
    default there) or "eager" (the same lane code op by op: tests on a CPU). The flattened batch
    runs in padded pieces of ``piece`` LPs, a multiple of ``block`` (default :data:`LANE_PIECE`
    for the kernel, so one compilation serves every batch size; the batch, rounded up to a whole
    block, for "eager")."""
    backend = _kernel_backend(backend, "eager")
    flat, lead = simplex.flat_lps(lp)
    L, tols = simplex.layout_and_tolerances(lp.points, lp.H, edges, soft)

    def solve_piece(arrays):
        start, rows, data = _lane_start(*arrays, s_max, edges=edges, soft=soft)
        if backend == "pallas":
            pivoted = _pallas_pivots_jit(
                rows, L=L, tols=tols, max_pivots=int(n_iter), block=block, num_warps=num_warps
            )
        else:
            pivoted = _eager_pivots(rows, L=L, tols=tols, max_pivots=int(n_iter))
        return _lane_certificate(start, *pivoted, data, s_max, L=L)

    return pieces.in_pieces(
        flat,
        lead,
        LANE_PIECE if piece is None and backend == "pallas" else piece,
        block,
        solve_piece,
    )
