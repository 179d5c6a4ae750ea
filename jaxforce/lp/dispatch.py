"""Dispatch: where and how a batch of LPs is solved.

One layer routes every solve: a batch on a CPU (the default device, or the host's for a small
batch on an accelerator, :func:`host_device_for`) runs in padded pieces on the worker threads
(:func:`solve_pieces`); a large batch on an accelerator, or traced arrays, in one call, the
simplex's on a GPU through the Pallas kernel :func:`gpu_simplex_kernel` names;
:func:`sharded_map` spreads a batch over devices. Settings are read when a call is made.
"""

from __future__ import annotations

import math
import numbers
import os

import jax
import jax.numpy as jnp
import numpy as np

from . import interior_point, kernels, pieces, simplex, validation
from .types import (
    CORE_NDIM,
    MAX_PIVOTS,
    N_ITERATIONS,
    OUTPUT_NAMES,
    LPArrays,
    LPOutputs,
    SafetyFactorSolution,
    tolerances,
)

try:
    from jax import shard_map as _shard_map
except ImportError:  # pragma: no cover - older JAX
    from jax.experimental.shard_map import shard_map as _shard_map

__all__ = [
    "CPU_CHUNK_LPS",
    "CPU_FIRST_SEGMENT",
    "GPU_SIMPLEX_KERNELS",
    "HOST_MAX_LPS",
    "SIMPLEX_GROUP_LPS",
    "SIMPLEX_PIECE_LPS",
    "batched_solver",
    "gpu_simplex_kernel",
    "host_device_for",
    "sharded_map",
    "solve",
    "solve_lps",
    "solve_pieces",
    "solve_safety_factor",
]

# On CPU the batch is solved in pieces of exactly this many LPs: a piece's iteration state stays in
# cache between XLA's fused passes, a piece of easy LPs stops iterating early, and one compiled
# Measured on 2 cores (4096 grasp LPs): 1.05e4 LP/s with 64-LP pieces, 6.3e3 with 256, 4.2e3 with
# 512. GPUs want the whole batch at once.
CPU_CHUNK_LPS = 64
# The simplex's pieces, pivoted in groups: a group's pivot loop runs as long as its slowest LP
# (11 pivots on average, ~20 for the slowest of 16), and its pivots are small (a 12 x 53 tableau
# per LP), so small groups waste less; a call carries several groups, since each call costs tens
# of microseconds of dispatch. Measured on one core, 8,192 bench LPs in 256-LP calls: 12-13 us
# per LP with groups of 16 or 32, 22 with 64 or more; on 2 cores with the worker threads, 32,768
# bench LPs: 1.0e5 / 1.2e5 / 1.3-1.46e5 / 1.49e5 LP/s with 128 / 256 / 512 / 1024-LP pieces.
SIMPLEX_PIECE_LPS = 512
SIMPLEX_GROUP_LPS = 16
# A short simplex piece (a batch's last or only one) keeps the full piece shape, padded, and its
# call skips the groups past its real LPs (:func:`jaxforce.lp.simplex.solve_batched`'s ``n_real``):
# one compile per LP
# variant (1.3 s each on 2 cores, whatever the piece size), and a tiny batch pays for one group.
# Iterations every CPU piece gets before the LPs not yet frozen are re-solved with the full budget
# (see :func:`solve_pieces`; 99.4% of grasp LPs freeze within 16).
CPU_FIRST_SEGMENT = 16
# On an accelerator, batches of at most this many LPs are solved on the host CPU instead. A GPU
# solve is bound by kernel launches (each IPM iteration is dozens of tiny kernels), so a handful
# of LPs costs milliseconds there, however few; the regrasp search and the pose ascent make
# hundreds of such calls, one after another. 0 turns this off.
HOST_MAX_LPS = 256


def host_device_for(n_lps: int):
    """The host CPU device for a batch of ``n_lps`` LPs when the default backend is an
    accelerator and the batch is small (``HOST_MAX_LPS``), else ``None`` (stay on the default
    device). Use as ``with jax.default_device(host_device_for(n)):``."""
    if n_lps > HOST_MAX_LPS or jax.default_backend() == "cpu":
        return None
    try:
        return jax.devices("cpu")[0]
    except RuntimeError:  # pragma: no cover - a JAX build without the CPU platform
        return None


# The Pallas kernels ``$JAXFORCE_GPU_SIMPLEX`` may name for concrete GPU batches of the simplex:
# "blocks" (:func:`jaxforce.lp.kernels.solve_blocks`, the default), "lanes"
# (:func:`jaxforce.lp.kernels.solve_lanes`) or "xla" / "" (the grouped XLA loop). "blocks" by
# measurement: on an H200 at 1,048,576 LPs it ran 2.3e6 LP/s in float64 and 2.8e6 in float32
# against the XLA loop's 2.1e6, and the 1,000-grasp plan warm in 6.0 s against 7.1 s.
GPU_SIMPLEX_KERNELS = ("blocks", "lanes", "xla", "")


def gpu_simplex_kernel() -> str:
    """``$JAXFORCE_GPU_SIMPLEX`` (default "blocks"), read at each call; a name outside
    :data:`GPU_SIMPLEX_KERNELS` raises ``ValueError``."""
    name = os.environ.get("JAXFORCE_GPU_SIMPLEX", "blocks")
    if name not in GPU_SIMPLEX_KERNELS:
        raise ValueError(f"JAXFORCE_GPU_SIMPLEX must be 'blocks', 'lanes' or 'xla'; got {name!r}")
    return name


def batched_solver(method, group=None):
    """The XLA kernel of ``method`` as ``f(lp, s_max, *, edges, soft, n_iter, n_real=None) ->
    LPOutputs``: "structured" (:func:`jaxforce.lp.interior_point.solve_batched`) or "simplex"
    (:func:`jaxforce.lp.simplex.solve_batched`, in groups of ``group`` LPs; ``n_real``: the
    piece's real LPs, the rest padding)."""
    if method == "simplex":

        def solve_simplex(lp, s_max, *, edges, soft, n_iter, n_real=None):
            return simplex.solve_batched(
                lp, s_max, edges=edges, soft=soft, n_iter=n_iter, group=group, n_real=n_real
            )

        return solve_simplex

    def solve_structured(lp, s_max, *, edges, soft, n_iter, n_real=None):
        return interior_point.solve_batched(lp, s_max, edges=edges, soft=soft, n_iter=n_iter)

    return solve_structured


def _batch_of(lp):
    return tuple(np.broadcast_shapes(*(a.shape[: a.ndim - n] for a, n in zip(lp, CORE_NDIM))))


def solve_whole(lp, s_max, *, edges, soft, n_iter, method, to_host=None):
    """``lp`` in one call of ``method``'s kernel on the default device: the kernels'
    :class:`~jaxforce.lp.types.LPOutputs`, or with ``to_host`` (output names) a function that
    returns those as NumPy arrays (see :func:`jaxforce.lp.pieces.fetcher`). A concrete simplex
    batch of at least :data:`jaxforce.lp.kernels.LANE_BLOCK` LPs on a GPU takes the Pallas kernel
    that :func:`gpu_simplex_kernel` names."""
    if method == "simplex":
        kernel = {"blocks": kernels.solve_blocks, "lanes": kernels.solve_lanes}.get(
            gpu_simplex_kernel()
        )
        if (
            kernel is not None
            and jax.default_backend() == "gpu"
            and all(validation.is_concrete(a) for a in lp)
            and math.prod(_batch_of(lp)) >= kernels.LANE_BLOCK
        ):
            if to_host is not None and kernel is kernels.solve_blocks:
                return kernel(lp, s_max, edges=edges, soft=soft, n_iter=n_iter, to_host=to_host)
            out = kernel(lp, s_max, edges=edges, soft=soft, n_iter=n_iter).lp_outputs()
            return pieces.fetcher(out, to_host)
    # on a CPU (traced arrays) the simplex pivots in groups, each loop as long as its slowest LP
    group = SIMPLEX_GROUP_LPS if jax.default_backend() == "cpu" else None
    out = batched_solver(method, group=group)(lp, s_max, edges=edges, soft=soft, n_iter=n_iter)
    return pieces.fetcher(out, to_host)


def solve(lp, s_max, *, edges, soft, n_iter, method="structured", outputs=None, check_values=None):
    """The batched kernel of ``method`` where it is fastest: on the CPU (the default one, or the
    host's for a small batch on an accelerator, see :func:`host_device_for`) in
    :func:`solve_pieces`; a large batch on an accelerator, or traced arrays, in one call
    (:func:`solve_whole`). ``n_iter`` is the interior-point iteration budget, or the simplex's
    pivot budget.

    Returns the kernel's :class:`~jaxforce.lp.types.LPOutputs` as JAX arrays, or with
    ``outputs`` (names of its fields) only those, as a tuple of NumPy arrays: the contact forces
    and the budget and limit multipliers are about 90% of the outputs' bytes (with joint limits),
    and a caller that needs only ``s`` and the status should not copy them (copying them all
    took 3.6 s of a 30 s CPU plan).

    ``check_values``: :func:`jaxforce.lp.validation.prepare_deferred`'s value checks, run once
    the kernel is dispatched on an accelerator (before any output is fetched or returned), else
    before it runs."""
    batch = _batch_of(lp)
    n_lps = math.prod(batch)
    keep = OUTPUT_NAMES if outputs is None else tuple(outputs)

    def checked():
        if check_values is not None:
            check_values()

    def whole():
        out = solve_whole(
            lp,
            s_max,
            edges=edges,
            soft=soft,
            n_iter=n_iter,
            method=method,
            to_host=None if outputs is None else keep,
        )
        checked()  # a bad input raises here, its facts fetched while the kernel runs
        return out if outputs is None else out()

    def in_pieces():
        checked()
        out = solve_pieces(
            batch, lp, s_max, edges=edges, soft=soft, n_iter=n_iter, method=method, outputs=keep
        )
        if outputs is None:
            return LPOutputs(*(jnp.asarray(o) for o in out))
        return out

    if n_lps == 0 or not all(validation.is_concrete(a) for a in lp):
        return whole()
    if jax.default_backend() != "cpu":
        host = host_device_for(n_lps)
        if host is None:
            return whole()
        with jax.default_device(host):
            return in_pieces()
    return in_pieces()


def solve_pieces(
    batch, lp, s_max, *, edges, soft, n_iter, method="structured", outputs=OUTPUT_NAMES
):
    """The kernel outputs ``outputs`` (field names, as NumPy arrays) of ``method`` over the
    flattened ``batch``, in padded pieces of :data:`CPU_CHUNK_LPS` LPs
    (:data:`SIMPLEX_PIECE_LPS` for the simplex) on the default device (a CPU), on the worker
    threads. Gathers run in NumPy: eager JAX indexing costs a dispatch, and a compile per new
    shape, for every piece.

    Two segments for the interior-point method: every piece first gets
    :data:`CPU_FIRST_SEGMENT` iterations; the LPs not frozen by then are solved again, from the
    start, with the full budget, in pieces of their own. A frozen LP's state never changes, and
    an LP's arithmetic does not depend on its piece-mates, so the result is bitwise that of one
    full-budget pass; but a piece no longer runs all its LPs as long as its slowest one needs.
    """
    kernel = batched_solver(method, group=SIMPLEX_GROUP_LPS)
    first = n_iter if method == "simplex" else min(n_iter, CPU_FIRST_SEGMENT)
    wanted = tuple(outputs)
    # the residual decides which LPs the second segment solves again
    outputs = wanted + ("residual",) if first < n_iter and "residual" not in wanted else wanted
    piece_lps = SIMPLEX_PIECE_LPS if method == "simplex" else CPU_CHUNK_LPS
    n_lps = math.prod(batch)
    shape = batch
    host = [np.asarray(a) for a in lp]
    if not batch:  # one LP: a batch of one, so it too runs in the piece shape
        batch, host = (1,), [a[None] for a in host]
    s_max = np.asarray(s_max)
    freeze = tolerances(host[0].dtype).freeze

    def solve_piece(flat, n_real, budget):
        """Outputs ``(piece_lps, ...)`` of the LPs at flat batch indices ``flat``, of which the
        first ``n_real`` are wanted (the simplex skips the groups past them)."""
        multi = np.unravel_index(flat, batch)
        sub = []
        for a, n_core in zip(host, CORE_NDIM):
            lead = a.shape[: a.ndim - n_core]  # as many axes as batch (see prepare), each full or 1
            sub.append(a[tuple(m if d > 1 else np.zeros_like(m) for m, d in zip(multi, lead))])
        real = n_real if method == "simplex" else None
        out = kernel(LPArrays(*sub), s_max, edges=edges, soft=soft, n_iter=budget, n_real=real)
        return [np.asarray(getattr(out, k)) for k in outputs]

    def run(indices, budget):
        """Yields ``(idx, outputs)`` for the pieces of ``indices``, solved by the worker threads."""
        return pieces.map_on_cpu_workers(
            lambda piece: (piece[0], solve_piece(piece[1], len(piece[0]), budget)),
            list(pieces.padded_pieces(indices, piece_lps)),
        )

    outs = None
    for idx, res in run(np.arange(n_lps), first):
        if outs is None:
            outs = [np.empty((n_lps,) + r.shape[1:], r.dtype) for r in res]
        rows = slice(idx[0], idx[0] + len(idx))  # consecutive: a slice copies faster than an index
        for o, r in zip(outs, res):
            o[rows] = r[: len(idx)]
    if first < n_iter:
        residual = outs[outputs.index("residual")]
        for idx, res in run(np.flatnonzero(~(residual < freeze)), n_iter):
            for o, r in zip(outs, res):
                o[idx] = r[: len(idx)]
    by_name = dict(zip(outputs, outs))
    return tuple(by_name[k].reshape(shape + by_name[k].shape[1:]) for k in wanted)


METHOD_NAMES = ("structured", "simplex")


def solve_lps(
    points,
    normals,
    wrench,
    mu,
    fmax,
    edges,
    torsion,
    s_max,
    limits,
    dtype,
    method,
    n_iter=None,
    outputs=None,
):
    """:func:`solve_safety_factor`'s work: validation, then :func:`solve` (its return value)."""
    if method not in METHOD_NAMES:
        raise ValueError(f"method must be 'structured' or 'simplex'; got {method!r}")
    if n_iter is None:
        n_iter = MAX_PIVOTS if method == "simplex" else N_ITERATIONS
    with jax.enable_x64(True):
        prepared = validation.prepare_deferred(
            points, normals, wrench, mu, fmax, edges, torsion, s_max, limits, dtype
        )
        return solve(
            prepared.lp,
            jnp.asarray(s_max, prepared.dtype),
            n_iter=int(n_iter),
            method=method,
            outputs=outputs,
            check_values=prepared.check_values,
            **prepared.static,
        )


def solve_safety_factor(
    points,
    normals,
    wrench,
    *,
    mu,
    fmax,
    edges=8,
    torsion=0.0,
    s_max=10.0,
    limits=None,
    dtype=None,
    n_iter=None,
    method="structured",
) -> SafetyFactorSolution:
    """Solve safety-factor LPs, with diagnostics.

    Args:
      points: ``(..., C, 3)`` contact points relative to the wrench's reference point [m].
      normals: ``(..., C, 3)`` unit inward contact normals.
      wrench: ``(..., 6)`` external wrench ``[f; tau]`` the contacts must balance [N, N m].
      mu: friction coefficient, scalar or ``(..., C)``, > 0.
      fmax: per-contact normal-force limit [N], scalar or ``(..., C)``, > 0.
      edges: friction pyramid edges ``k >= 3``.
      torsion: soft-finger coefficient gamma [m], scalar or ``(..., C)``; the python scalar 0.0
        or ``None`` means point contacts (no torsion columns), anything else soft fingers.
      s_max: cap on ``s`` (> 0); a load the grasp resists ``s_max`` times or more returns it.
      limits: ``None`` or ``(H (..., m, C*K), h (..., m))``, extra ``H lam <= h`` with ``h >= 0``.
      dtype: ``None`` (float64, the library default) or float32.
      n_iter: most interior-point iterations (a batch stops once all its LPs are frozen), or
        simplex pivots per LP; ``None``: :data:`N_ITERATIONS` or :data:`MAX_PIVOTS`, measured
        to suffice.
      method: ``"structured"`` (the interior-point method: multipliers near the analytic centre
        of the optimal face) or ``"simplex"`` (:mod:`jaxforce.lp.simplex`: an exact vertex and its
        multipliers, several times faster on a CPU). Both certify ``status`` from the data.

    Leading axes ``...`` of every argument broadcast against each other; axes of size 1 are
    shared, not copied (e.g. points ``(n_cfg, 1, C, 3)`` with wrench ``(n_cfg, n_w, 6)``).

    Returns:
      :class:`SafetyFactorSolution` with leading axes the broadcast batch shape.
    """
    out = solve_lps(
        points, normals, wrench, mu, fmax, edges, torsion, s_max, limits, dtype, method, n_iter
    )
    return SafetyFactorSolution(out.s, out.status, out.residual, out.lam, out.dual)


# --------------------------------------------------------------------------------------------
# Spreading a batch over devices.
# --------------------------------------------------------------------------------------------


def sharded_map(fn, *arrays, chunk=65536, devices=None):
    """Apply a batched ``fn`` to ``arrays`` (all with the same leading axis ``n``), spreading the
    leading axis over ``devices`` (default: all visible) and processing at most ``chunk`` rows per
    device at a time, so memory stays bounded.

    Each piece is placed with a ``NamedSharding`` over a 1-D mesh (axis ``"batch"``) and ``fn``
    (e.g. a lambda around :func:`safety_factor`) runs on it once: jit partitions the batch, one
    slice per device. The last piece is padded by repeating its final row, so every call has the
    same shape and compiles once. Returns ``fn``'s outputs (a pytree of arrays with leading axis
    ``n``) as NumPy arrays. Results equal a one-device run: LPs are independent and each device
    runs the same per-LP arithmetic.
    """
    if not arrays:
        raise ValueError("sharded_map needs at least one array")
    arrays = [np.asarray(a) for a in arrays]
    n = arrays[0].shape[0]
    for i, a in enumerate(arrays):
        if a.ndim == 0 or a.shape[0] != n:
            raise ValueError(f"arrays[{i}] has shape {a.shape}; every array needs leading axis {n}")
    if not isinstance(chunk, numbers.Integral) or chunk < 1:
        raise ValueError(f"chunk must be a positive integer; got {chunk!r}")
    devices = list(jax.devices() if devices is None else devices)
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    per_call = min(chunk, -(-n // len(devices))) * len(devices)
    # shard_map: every device runs the one-device program on its own rows, so results are
    # bitwise those of a one-device run with the same rows per call (plain jit partitioning
    # re-fuses the program and differed in the last bits).
    spec = jax.sharding.PartitionSpec("batch")
    try:  # the solver's loop carry starts from constants: skip the varying-axis type check
        mapped = _shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    except TypeError:  # pragma: no cover - older JAX spells it check_rep
        mapped = _shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_rep=False)
    local = jax.jit(mapped)
    chunks = []
    with jax.enable_x64(True):  # float64 inputs stay float64 (the solver's default precision)
        for start in range(0, n, per_call):
            stop = min(start + per_call, n)
            take_rows = np.minimum(np.arange(start, start + per_call), stop - 1)
            placed = [jax.device_put(a[take_rows], sharding) for a in arrays]
            out = local(*placed)
            chunks.append(jax.tree_util.tree_map(lambda o: np.asarray(o)[: stop - start], out))
    return jax.tree_util.tree_map(lambda *parts: np.concatenate(parts, axis=0), *chunks)
