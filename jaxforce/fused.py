"""The fused interior-point kernel's import path: :mod:`jaxforce.lp.fused`, re-exported."""

from .lp.fused import (
    FusedOutputs,
    dual_in_original_rows,
    lane_features,
    n_features,
    solve_fused,
    solve_lanes,
)

__all__ = [
    "FusedOutputs",
    "dual_in_original_rows",
    "lane_features",
    "n_features",
    "solve_fused",
    "solve_lanes",
]
