"""The simplex's import path: :mod:`jaxforce.lp.simplex` (the XLA pivot loop) and
:mod:`jaxforce.lp.kernels` (its Pallas kernels), public names re-exported."""

from .lp.kernels import BLOCK_ENTRIES, BLOCK_PIECE, LANE_BLOCK, solve_blocks, solve_lanes
from .lp.simplex import SimplexOutputs, solve_batched
from .lp.types import MAX_PIVOTS

__all__ = [
    "BLOCK_ENTRIES",
    "BLOCK_PIECE",
    "LANE_BLOCK",
    "MAX_PIVOTS",
    "SimplexOutputs",
    "solve_batched",
    "solve_blocks",
    "solve_lanes",
]
