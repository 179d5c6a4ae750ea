"""Batched safety-factor LPs: the public functions of :mod:`jaxforce.lp`, under their import path.

The LP, its scaling and its solvers live in :mod:`jaxforce.lp` (one module per concern); this
module re-exports the public API by name.
"""

from .lp import (
    MAX_PIVOTS,
    METHODS,
    MIXED_BAND,
    N_ITERATIONS,
    SafetyFactorSolution,
    Status,
    certified_safety_factor,
    dual_bound,
    fallback_counts,
    host_device_for,
    safety_factor,
    safety_factor_mixed,
    sharded_map,
    solve_safety_factor,
)

__all__ = [
    "MAX_PIVOTS",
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
