"""The LP core's data: the kernels' inputs and outputs, status codes, budgets and tolerances.

The bottom layer of :mod:`jaxforce.lp`: every other module of the core imports from here, and
this module imports none of them.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

__all__ = [
    "CORE_NDIM",
    "MAX_PIVOTS",
    "MIXED_BAND",
    "MIXED_RESIDUAL",
    "N_ITERATIONS",
    "OUTPUT_NAMES",
    "START_T",
    "START_X",
    "STALL_PIVOTS",
    "STEP_FRACTION",
    "UNIT_TOL",
    "LPArrays",
    "LPOutputs",
    "SafetyFactorSolution",
    "Status",
    "Tolerances",
    "tolerances",
]

# Mehrotra iterations per LP. Measured on random 1-6 contact sets, with and without H rows,
# near-boundary, unresistable and saturated loads: the worst case reaches a relative residual
# below 1e-10 in float64 by iteration ~20; the margin covers cases that start far from the
# central path.
N_ITERATIONS = 40
# Simplex pivots per LP before an LP gives up (INACCURATE, re-solved by the interior-point
# method). Measured on the benchmark's grasp LPs: 11.3 on average, 26 at most; on the hard test
# sets (1-6 contacts, up to 28 H rows, tests/test_simplex.py) 2.5-18 on average, 65 at most.
MAX_PIVOTS = 120
# After this many degenerate pivots in a row (no progress in t), Bland's rule (smallest indices)
# replaces Dantzig's until a pivot makes progress: it cannot cycle.
STALL_PIVOTS = 12
# Fraction of the distance to the boundary an interior-point iterate may move.
STEP_FRACTION = 0.995
# The interior-point start: x at START_X of each budget, t at START_T of its bound, duals at 1.
START_X = 0.5
START_T = 0.5
# Tolerance on |n| - 1 for unit normals (loose enough for float32-normalized input).
UNIT_TOL = 1e-5
# Relative band around s = 1 re-solved in float64 by the mixed-precision path (float32's error
# on well-conditioned LPs is ~1e-3).
MIXED_BAND = 0.05
# A float32 solve is trusted only below this scaled residual (its CONVERGED tolerance, 1e-4, let
# 3 of 450 ill-conditioned test LPs through with the wrong decision; 1e-5 let none).
MIXED_RESIDUAL = 1e-5


class Tolerances(NamedTuple):
    """The core's tolerances for one floating dtype (:func:`tolerances`).

    Attributes:
      freeze: an interior-point LP whose scaled residual falls below this stops iterating.
      converged: status CONVERGED needs the final scaled residual below this,
      s_uncertainty: and the uncertainty the balance residual leaves in ``s``, relative to
        ``max(s, 1)``, below this. float32 at 1e-2 let through a load just outside a
        two-contact grasp's wrench cone (s* = 0, while loads within 7e-4 of it reach s_max):
        "CONVERGED" at s = s_max with that uncertainty 7e-4 (tests/test_fused.py). Where s*
        jumps like that no residual test is a proof; 1e-4 sends such LPs to float64 in the
        mixed and certified modes.
      optimal: a simplex reduced cost above ``-optimal`` counts as nonnegative;
      pivot: a simplex pivot entry below this counts as zero (the scaled tableau's entries are
        O(1), so both are absolute);
      ratio_tie: ratios within this (relative) of the smallest tie (degenerate ties are common).
    """

    freeze: float
    converged: float
    s_uncertainty: float
    optimal: float
    pivot: float
    ratio_tie: float


_TOLERANCES = {
    np.dtype(np.float64): Tolerances(
        freeze=1e-12, converged=1e-9, s_uncertainty=1e-7, optimal=1e-11, pivot=1e-9, ratio_tie=1e-12
    ),
    np.dtype(np.float32): Tolerances(
        freeze=1e-6, converged=1e-5, s_uncertainty=1e-4, optimal=1e-6, pivot=1e-5, ratio_tie=1e-6
    ),
}


def tolerances(dtype) -> Tolerances:
    """The :class:`Tolerances` of ``dtype`` (float32 or float64)."""
    return _TOLERANCES[np.dtype(dtype)]


class Status:
    """Status codes of :class:`SafetyFactorSolution` (plain ints, usable inside jit)."""

    CONVERGED = 0  # residual below the precision's tolerance
    INACCURATE = 1  # the fixed iteration budget ended above the tolerance; s is approximate
    NAMES = {0: "CONVERGED", 1: "INACCURATE"}


class SafetyFactorSolution(NamedTuple):
    """Result of :func:`jaxforce.solve_safety_factor`; leading axes ``...`` are the batch.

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


class LPArrays(NamedTuple):
    """A batch of LPs as the kernels take it (after :func:`jaxforce.lp.validation.prepare`).

    Every field has the same number of leading batch axes ``...``, each of full size or 1 (axes
    of size 1 are shared, not copied), and one floating dtype.

    Attributes:
      points: ``(..., C, 3)`` contact points relative to the wrench's reference point [m].
      normals: ``(..., C, 3)`` unit inward normals.
      wrench: ``(..., 6)`` external wrench ``[f; tau]`` [N, N m].
      mu: ``(..., C)`` friction coefficients.
      fmax: ``(..., C)`` normal-force limits [N].
      torsion: ``(..., C)`` soft-finger coefficients [m] (zeros, unused, for point contacts).
      H: ``(..., m, C*K)`` extra rows ``H lam <= h``; h: ``(..., m)``.
    """

    points: jax.Array
    normals: jax.Array
    wrench: jax.Array
    mu: jax.Array
    fmax: jax.Array
    torsion: jax.Array
    H: jax.Array
    h: jax.Array


# Core (per-LP) dimensions of LPArrays' fields, in order.
CORE_NDIM = LPArrays(points=2, normals=2, wrench=1, mu=1, fmax=1, torsion=1, H=2, h=1)


class LPOutputs(NamedTuple):
    """A kernel's per-LP outputs; leading axes ``...`` are the batch.

    Attributes:
      s, status, residual, lam, dual: as :class:`SafetyFactorSolution`.
      budget_dual: ``(..., C)`` multipliers of the budgets ``sum_k lam_ck <= fmax_c`` [1/N].
      limit_dual: ``(..., m)`` multipliers of ``H lam <= h``.
    """

    s: jax.Array
    status: jax.Array
    residual: jax.Array
    lam: jax.Array
    dual: jax.Array
    budget_dual: jax.Array
    limit_dual: jax.Array


OUTPUT_NAMES = LPOutputs._fields
