"""The LP core: batched safety-factor LPs, solved exactly and certified from the data.

Layers, each importing only those above it in this list:

* :mod:`~jaxforce.lp.types`: the kernels' inputs and outputs, status codes, tolerances;
* :mod:`~jaxforce.lp.scaling`: the scaled LP every kernel solves;
* :mod:`~jaxforce.lp.linalg`: the one Cholesky of the interior-point method;
* :mod:`~jaxforce.lp.validation`: checks on the host before jit;
* :mod:`~jaxforce.lp.pieces`: the one way a batch is cut into pieces;
* :mod:`~jaxforce.lp.interior_point`, :mod:`~jaxforce.lp.simplex`: the kernels, for one LP;
* :mod:`~jaxforce.lp.kernels`, :mod:`~jaxforce.lp.fused`: Pallas kernels (a developer API);
* :mod:`~jaxforce.lp.dispatch`: routing (CPU pieces and threads, devices, sharding);
* :mod:`~jaxforce.lp.certify`: certification and fallbacks;
* :mod:`~jaxforce.lp.gradients`: :func:`safety_factor` and its JVP.
"""

from .certify import (
    METHODS,
    certified_safety_factor,
    dual_bound,
    fallback_counts,
    safety_factor_mixed,
)
from .dispatch import host_device_for, sharded_map, solve_safety_factor
from .gradients import safety_factor
from .types import MAX_PIVOTS, MIXED_BAND, N_ITERATIONS, SafetyFactorSolution, Status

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
