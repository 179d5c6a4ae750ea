"""The operation graph: regrasp-minimal grasp sequences over an operation-by-configuration
feasibility tensor, the naive and greedy baselines, and the end-to-end :func:`plan_task`.

State of the robot at one operation: ``(pose p, left grasp a, right grasp b)``. The cost of a
sequence is the number of gripper moves, each gripper counted separately,
``sum_i [a_i != a_{i+1}] + [b_i != b_{i+1}]`` (the README's model section); a change of the
object pose moves no gripper and only breaks ties (lexicographic order: gripper moves, then pose
changes, then the larger smallest margin along the sequence).

The DP never enumerates pairs of states. Going from step ``i`` to ``i + 1`` a state can be
reached by 8 kinds of transition (each of left gripper, right gripper and pose either stays or
changes); the best predecessor of each kind is a lexicographic minimum of the previous table
over the axes that change (none, a row, a column, the whole table, ...), so a step costs
``O(8 n_poses n_a n_b)``. A kind that "changes" an axis also considers keeping its value, at a
strictly higher cost, so it is always dominated by the kind that keeps it and needs no masking.
The lexicographic DP is exact because ``min(x, m)`` is monotone in ``x``: a better predecessor
never gives a worse successor.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "PLAN_SCHEMA",
    "InfeasibleTaskError",
    "Plan",
    "RegraspSequence",
    "check_feasible",
    "count_moves",
    "executable_sequence",
    "sequence_is_executable",
    "feasibility_tensor",
    "greedy_sequence",
    "min_regrasp_sequence",
    "naive_sequence",
    "plan_task",
]

# Cost of an unreachable state. Keys stay below 2**31 because the largest real key is
# 2 n_ops W + n_ops with W = n_ops + 2 (checked by _MAX_OPS) and INF + 2 W + 1 < 2**31.
_INF = 1 << 30
_MAX_OPS = 20_000
# Transition kinds: bit 0 = left gripper moves, bit 1 = right gripper moves, bit 2 = pose changes.
# The axes of the (pose, left, right) table each kind minimizes over.
_KIND_AXES = tuple(
    tuple(ax for bit, ax in ((2, 0), (0, 1), (1, 2)) if k >> bit & 1) for k in range(8)
)
_EXPLICIT = 8  # a state whose best predecessor was recomputed because of a forbidden edge


class InfeasibleTaskError(ValueError):
    """No executable sequence exists.

    Attributes:
      operations: indices of the operations without any stable configuration (may be empty when
        the task fails for another reason, e.g. every remaining transition is forbidden).
      best_margins: the best margin each of those operations had (``None`` when no margins were
        given).
    """

    def __init__(self, message, operations=(), best_margins=None):
        super().__init__(message)
        self.operations = tuple(int(i) for i in operations)
        self.best_margins = None if best_margins is None else tuple(float(m) for m in best_margins)


class RegraspSequence(NamedTuple):
    """A grasp sequence, one configuration per operation.

    Attributes:
      configs: ``(n_ops, n_arms)`` int grasp indices per operation (``n_arms`` = 1 or 2), or
        ``(n_ops, 1 + n_arms)`` with the pose index first when poses vary.
      cost: number of gripper moves (each gripper counted separately), including the moves from
        ``initial`` when one was given.
      min_margin: smallest margin along the sequence (``None`` when no margins were given).
      pose_changes: number of object pose changes (0 without a pose axis).
    """

    configs: np.ndarray
    cost: int
    min_margin: float | None
    pose_changes: int = 0


# --------------------------------------------------------------------------------------------
# Host-side validation and normalization to the (n_ops, n_poses, n_a, n_b) layout.


def _normalize(stable, margin, initial, poses, forbidden=None):
    """Validate inputs; return 4-D stable/margin, initial (3,), layout info."""
    stable = np.asarray(stable)
    if stable.dtype != bool:
        if stable.dtype.kind not in "iub" or not np.all((stable == 0) | (stable == 1)):
            raise ValueError(f"stable must be a boolean array, got dtype {stable.dtype}")
        stable = stable.astype(bool)
    expected = (3, 4) if poses else (2, 3)
    if stable.ndim not in expected:
        layout = (
            "(n_ops, n_poses, n_a) or (n_ops, n_poses, n_a, n_b)"
            if poses
            else "(n_ops, n_a) or (n_ops, n_a, n_b)"
        )
        raise ValueError(f"stable must have shape {layout}, got {stable.shape}")
    n_arms = stable.ndim - (2 if poses else 1)
    if min(stable.shape) == 0:
        raise ValueError(f"stable has an empty axis: shape {stable.shape}")
    n_ops = stable.shape[0]
    if n_ops > _MAX_OPS:
        raise ValueError(f"at most {_MAX_OPS} operations are supported, got {n_ops}")
    if margin is not None:
        margin = np.asarray(margin)
        if margin.shape != stable.shape:
            raise ValueError(f"margin has shape {margin.shape}, stable has {stable.shape}")
        if not np.issubdtype(margin.dtype, np.floating):
            margin = margin.astype(np.float32)
        if not np.all(np.isfinite(margin)):
            bad = np.unique(np.argwhere(~np.isfinite(margin))[:, 0])
            raise ValueError(f"margin contains NaN or inf at operations {bad.tolist()}")
    shape4 = stable.shape if poses else (n_ops, 1) + stable.shape[1:]
    if n_arms == 1:
        shape4 = shape4 + (1,)
    stable4 = stable.reshape(shape4)
    margin4 = None if margin is None else margin.reshape(shape4)
    init = np.full(3, -1, dtype=np.int32)
    if initial is not None:
        initial = np.asarray(initial)
        n_init = n_arms + (1 if poses else 0)
        if initial.size != n_init or initial.ndim > 1:
            raise ValueError(
                f"initial must hold {n_init} indices ({'pose, ' if poses else ''}"
                f"{'left, right' if n_arms == 2 else 'grasp'}), got shape {initial.shape}"
            )
        initial = initial.reshape(-1).astype(np.int64)
        full = ([] if poses else [0]) + list(initial) + ([0] if n_arms == 1 else [])
        for name, value, size in zip(("pose", "left", "right"), full, shape4[1:]):
            if not 0 <= value < size:
                raise ValueError(f"initial {name} index {value} is out of range [0, {size})")
        init[:] = full
    check_feasible(stable, margin)
    return stable4, margin4, init, n_arms


def check_feasible(stable, margin=None):
    """Raise :class:`InfeasibleTaskError` naming the operations without a stable configuration.

    ``stable`` and ``margin`` are ``(n_ops, ...)``.
    """
    stable = np.asarray(stable, dtype=bool)
    flat = stable.reshape(stable.shape[0], -1)
    bad = np.flatnonzero(~flat.any(axis=1))
    if bad.size == 0:
        return
    if margin is None:
        best, detail = None, "no margins were given"
    else:
        best = np.asarray(margin).reshape(stable.shape[0], -1)[bad].max(axis=1)
        detail = ", ".join(f"op {i}: best margin {m:.4g}" for i, m in zip(bad, best))
    raise InfeasibleTaskError(
        f"operations {bad.tolist()} have no stable configuration ({detail})", bad, best
    )


# --------------------------------------------------------------------------------------------
# The DP kernel (one instance; shapes are static, W/initial are traced so nothing recompiles).


def _lex_best(K, M, axes):
    """Lexicographic best (min K, then max M, then first index) over ``axes`` (keepdims).

    Returns ``(K_best, M_best, flat_index)``; the flat index is row-major over ``axes``. Three
    plain reductions (min, max, then the first index where both are attained): XLA CPU runs
    ``argmax`` as a variadic reduction with a comparator, 3-6x slower over a DP state tensor,
    and needs no transposes this way.
    """
    kmin = K.min(axis=axes, keepdims=True)
    Mm = jnp.where(K == kmin, M, -jnp.inf)
    mbest = Mm.max(axis=axes, keepdims=True)
    return kmin, mbest, _first_index(Mm == mbest, axes)


def _first_index(mask, axes):
    """The first True of ``mask`` over ``axes`` (keepdims) as a row-major flat index over them;
    0 where there is none."""
    flat = jnp.zeros((1,) * mask.ndim, jnp.int32)
    stride = 1
    for ax in sorted(axes, reverse=True):
        shape = [1] * mask.ndim
        shape[ax] = mask.shape[ax]
        flat = flat + jnp.arange(mask.shape[ax], dtype=jnp.int32).reshape(shape) * stride
        stride *= mask.shape[ax]
    none = jnp.iinfo(jnp.int32).max
    first = jnp.min(jnp.where(mask, flat, none), axis=axes, keepdims=True)
    return jnp.where(first == none, 0, first)


def _transition_add(k, W):
    return W * ((k & 1) + (k >> 1 & 1)) + (k >> 2 & 1)


def _dp_step(carry, xs, W):
    K, M = carry
    stable, margin, fsrc, fdst = xs
    shape = K.shape
    # The best kind of move into each state, folded kind by kind (lexicographic: fewest changes,
    # then largest margin, then the first kind, which changes least): one fused pass over the
    # states instead of a stack of eight candidates and an argmax over it.
    pointers = []
    newK, newM, kind = K + _transition_add(0, W), M, jnp.zeros(shape, jnp.int8)
    for k, axes in enumerate(_KIND_AXES[1:], start=1):
        Kb, Mb, idx = _lex_best(K, M, axes)
        pointers.append(idx)
        Kb = Kb + _transition_add(k, W)
        better = (Kb < newK) | ((Kb == newK) & (Mb > newM))
        newK, newM = jnp.where(better, Kb, newK), jnp.where(better, Mb, newM)
        kind = jnp.where(better, jnp.int8(k), kind)

    # Forbidden edges (src -> dst, flat state indices; -1 = padding): recompute the best
    # predecessor of each such dst directly over all states, excluding its forbidden sources.
    # The states' coordinates broadcast, not divided out of flat indices: integer division has
    # no vector instruction on a CPU, and this ran over every state for every forbidden edge.
    n = K.size
    P, A, B = shape
    p, a, b = (
        jnp.arange(P)[:, None, None],
        jnp.arange(A)[None, :, None],
        jnp.arange(B)[None, None, :],
    )
    Mf = M.reshape(-1)

    def explicit(dst):
        dp, da, db = dst // (A * B), dst // B % A, dst % B
        key = (K + W * ((a != da).astype(jnp.int32) + (b != db)) + (p != dp)).reshape(-1)
        key = key.at[jnp.where((fdst == dst) & (fsrc >= 0), fsrc, n)].set(
            _INF, mode="drop"
        )  # its banned sources
        kb, mb, src = _lex_best(key, Mf, (0,))
        return jnp.minimum(kb[0], _INF), mb[0], src[0]

    eK, eM, esrc = jax.vmap(explicit)(jnp.maximum(fdst, 0))
    active = fdst >= 0
    target = jnp.where(active, fdst, n)  # out of range: dropped by the scatter
    newK = newK.reshape(-1).at[target].set(eK, mode="drop").reshape(shape)
    newM = newM.reshape(-1).at[target].set(eM, mode="drop").reshape(shape)
    kind = kind.reshape(-1).at[target].set(jnp.int8(_EXPLICIT), mode="drop").reshape(shape)

    newK = jnp.where(stable, jnp.minimum(newK, _INF), _INF)
    newM = jnp.where(stable & (newK < _INF), jnp.minimum(newM, margin), -jnp.inf)
    return (newK, newM), (kind, tuple(pointers), esrc, jnp.any(newK < _INF))


def _decode(k, idx, p, a, b, A, B):
    """Predecessor state of (p, a, b) under kind k, from that kind's reduced flat index."""
    axes = _KIND_AXES[k]
    sizes = {0: None, 1: A, 2: B}
    coords = {0: p, 1: a, 2: b}
    rem = idx
    for ax in reversed(axes):  # row-major: the last reduced axis varies fastest
        if ax == 0:
            coords[0] = rem  # the pose is always the first reduced axis
        else:
            coords[ax] = rem % sizes[ax]
            rem = rem // sizes[ax]
    return coords[0], coords[1], coords[2]


def _backtrack_step(state, xs, shape):
    kind_tab, pointers, esrc, fdst = xs
    P, A, B = shape
    p, a, b = state
    kind = kind_tab[p, a, b].astype(jnp.int32)
    preds = [(p, a, b)]
    for k in range(1, 8):
        tab = pointers[k - 1]
        idx = tab[tuple(0 if tab.shape[ax] == 1 else c for ax, c in enumerate((p, a, b)))]
        preds.append(_decode(k, idx, p, a, b, A, B))
    flat = (p * A + a) * B + b
    j = jnp.argmax(fdst == flat)
    src = esrc[j]
    preds.append((src // (A * B), src // B % A, src % B))
    stacked = jnp.array([[q[0], q[1], q[2]] for q in preds], dtype=jnp.int32)
    pred = stacked[kind]
    return (pred[0], pred[1], pred[2]), jnp.stack([p, a, b]).astype(jnp.int32)


@jax.jit
def _dp(stable, margin, init, W, fsrc, fdst):
    """stable/margin (n_ops, P, A, B); init (3,) (-1 = none); fsrc/fdst (n_ops, F)."""
    shape = stable.shape[1:]
    P, A, B = shape
    p = jnp.arange(P)[:, None, None]
    a = jnp.arange(A)[None, :, None]
    b = jnp.arange(B)[None, None, :]
    has_init = init[0] >= 0
    K0 = jnp.where(
        has_init, W * ((a != init[1]).astype(jnp.int32) + (b != init[2])) + (p != init[0]), 0
    )
    K0 = jnp.where(stable[0], K0, _INF).astype(jnp.int32)
    M0 = jnp.where(stable[0], margin[0], -jnp.inf)
    step = functools.partial(_dp_step, W=W)
    (K, M), (kinds, pointers, esrc, alive) = jax.lax.scan(
        step, (K0, M0), (stable[1:], margin[1:], fsrc[1:], fdst[1:])
    )
    Kb, Mb, flat = _lex_best(K, M, (0, 1, 2))
    flat = flat.reshape(())
    last = (flat // (A * B), flat // B % A, flat % B)
    first, states = jax.lax.scan(
        functools.partial(_backtrack_step, shape=shape),
        last,
        (kinds, pointers, esrc, fdst[1:]),
        reverse=True,
    )
    states = jnp.concatenate([jnp.stack(first).astype(jnp.int32)[None], states], axis=0)
    alive = jnp.concatenate([jnp.any(K0 < _INF)[None], alive])
    return states, Kb.reshape(()), Mb.reshape(()), alive


def _forbidden_arrays(forbidden, n_ops, shape):
    """Pack ``{step: [(src_state, dst_state), ...]}`` into padded (n_ops, F) flat-index arrays.

    F is rounded up to a power of two so that re-planning rounds reuse compilations.
    """
    P, A, B = shape
    edges = {} if forbidden is None else forbidden
    count = max([len(v) for v in edges.values()] + [0])
    F = 1 if count == 0 else 4  # one padded entry when nothing is forbidden
    while F < count:
        F *= 2
    fsrc = np.full((n_ops, F), -1, dtype=np.int32)
    fdst = np.full((n_ops, F), -1, dtype=np.int32)
    for step, pairs in edges.items():
        if not 1 <= step < n_ops:
            raise ValueError(
                f"forbidden edges must enter an operation in [1, {n_ops}), got step {step}"
            )
        for j, (src, dst) in enumerate(pairs):
            for name, st in (("source", src), ("destination", dst)):
                if len(st) != 3 or not all(0 <= int(v) < n for v, n in zip(st, shape)):
                    raise ValueError(
                        f"forbidden edge {name} {tuple(st)} into step {step} is out of range "
                        f"{shape}"
                    )
            fsrc[step, j] = (int(src[0]) * A + int(src[1])) * B + int(src[2])
            fdst[step, j] = (int(dst[0]) * A + int(dst[1])) * B + int(dst[2])
    return fsrc, fdst


def min_regrasp_sequence(
    stable, margin=None, initial=None, *, poses: bool = False, forbidden=None
) -> RegraspSequence:
    """The regrasp-minimal grasp sequence (exact DP).

    Args:
      stable: bool ``(n_ops, n_a)`` (one arm) or ``(n_ops, n_a, n_b)`` (dual arm); with
        ``poses=True`` an object-pose axis follows the operation axis: ``(n_ops, n_poses, n_a)``
        or ``(n_ops, n_poses, n_a, n_b)``.
      margin: float, same shape as ``stable``, or ``None``; among minimal sequences the one with
        the largest smallest margin is returned.
      initial: the configuration the robot holds before the first operation (``(pose,) left
        (, right)`` indices); moves away from it are counted. ``None``: the first is free.
      poses: whether ``stable`` has the pose axis. A pose change moves no gripper; it is a
        secondary cost (any number of pose changes is cheaper than one gripper move).
      forbidden: optional ``{step: [(src_state, dst_state), ...]}``: transitions from state
        ``src`` at operation ``step - 1`` to ``dst`` at ``step`` that must not be used (a regrasp
        in the air found impossible). States are ``(pose, left, right)`` in the 4-D layout (use
        pose 0 without a pose axis and right 0 for one arm).

    Returns:
      :class:`RegraspSequence`. Ties left after (moves, pose changes, margin) go to the
      smallest flat state index of the last operation and to keeping a gripper over moving it.

    Raises:
      InfeasibleTaskError: an operation has no stable configuration, or forbidden edges leave
        no sequence.
    """
    stable4, margin4, init, n_arms = _normalize(stable, margin, initial, poses)
    n_ops, shape = stable4.shape[0], stable4.shape[1:]
    m = np.where(stable4, 1.0, 0.0).astype(np.float32) if margin4 is None else margin4
    W = n_ops + 2  # more than the largest possible number of pose changes
    fsrc, fdst = _forbidden_arrays(forbidden, n_ops, shape)
    states, key, best, alive = _dp(
        jnp.asarray(stable4),
        jnp.asarray(m),
        jnp.asarray(init),
        jnp.int32(W),
        jnp.asarray(fsrc),
        jnp.asarray(fdst),
    )
    key = int(key)
    if key >= _INF:
        dead = int(np.argmin(np.asarray(alive)))
        raise InfeasibleTaskError(
            f"no executable sequence: with the forbidden transitions no stable configuration "
            f"of operation {dead} can be reached"
        )
    states = np.asarray(states).astype(np.int64)
    configs = _states_to_configs(states, poses, n_arms)
    moves, pose_changes = divmod(key, W)
    # the DP compares margins in JAX's float32; the sequence's margin is read at input precision
    best = (
        None if margin4 is None else min(float(margin4[i][tuple(s)]) for i, s in enumerate(states))
    )
    result = RegraspSequence(configs, int(moves), best, int(pose_changes))
    # Exact by construction; the cross-check guards the backtrack against silent indexing bugs.
    check_moves, check_poses = count_moves(configs, initial, poses=poses)
    if (check_moves, check_poses) != (result.cost, result.pose_changes):
        raise AssertionError(
            f"DP backtrack inconsistent: {(check_moves, check_poses)} vs "
            f"{(result.cost, result.pose_changes)}"
        )
    return result


def _states_to_configs(states, poses, n_arms):
    cols = ([0] if poses else []) + ([1, 2] if n_arms == 2 else [1])
    return states[:, cols]


def _configs_to_states(configs, poses, n_arms):
    configs = np.asarray(configs, dtype=np.int64)
    n = configs.shape[0]
    p = configs[:, 0] if poses else np.zeros(n, np.int64)
    arms = configs[:, 1:] if poses else configs
    a = arms[:, 0]
    b = arms[:, 1] if n_arms == 2 else np.zeros(n, np.int64)
    return np.stack([p, a, b], axis=1)


def count_moves(configs, initial=None, *, poses: bool = False):
    """``(gripper moves, pose changes)`` of a sequence ``configs (n_ops, [1 +] n_arms)``."""
    configs = np.asarray(configs, dtype=np.int64)
    if initial is not None:
        configs = np.concatenate([np.asarray(initial, dtype=np.int64).reshape(1, -1), configs])
    diff = configs[1:] != configs[:-1]
    if poses:
        return int(diff[:, 1:].sum()), int(diff[:, 0].sum())
    return int(diff.sum()), 0


# --------------------------------------------------------------------------------------------
# Baselines (host NumPy: they are references, not the planner).


def _sequence_from_states(states, stable4, margin4, initial, poses, n_arms):
    configs = _states_to_configs(np.asarray(states, dtype=np.int64), poses, n_arms)
    moves, pose_changes = count_moves(configs, initial, poses=poses)
    if margin4 is None:
        mm = None
    else:
        mm = float(min(margin4[i][tuple(s)] for i, s in enumerate(states)))
    return RegraspSequence(configs, moves, mm, pose_changes)


def naive_sequence(stable, margin=None, initial=None, *, poses: bool = False) -> RegraspSequence:
    """Best-margin configuration for each operation on its own; regrasp whenever it changes.

    Same arguments as :func:`min_regrasp_sequence`. Without margins, the first stable state
    (flat index order) is taken.
    """
    stable4, margin4, _, n_arms = _normalize(stable, margin, initial, poses)
    n_ops, shape = stable4.shape[0], stable4.shape[1:]
    flat_s = stable4.reshape(n_ops, -1)
    if margin4 is None:
        best = np.argmax(flat_s, axis=1)
    else:
        best = np.argmax(np.where(flat_s, margin4.reshape(n_ops, -1), -np.inf), axis=1)
    states = np.stack(np.unravel_index(best, shape), axis=1)
    return _sequence_from_states(states, stable4, margin4, initial, poses, n_arms)


def greedy_sequence(stable, margin=None, initial=None, *, poses: bool = False) -> RegraspSequence:
    """Keep the current configuration while it stays stable; then switch to the stable one that
    lasts the longest from there, ties by the larger smallest margin over that run.

    Same arguments as :func:`min_regrasp_sequence`. It starts from ``initial`` if that is stable
    for the first operation.
    """
    stable4, margin4, init, n_arms = _normalize(stable, margin, initial, poses)
    n_ops, shape = stable4.shape[0], stable4.shape[1:]
    flat_s = stable4.reshape(n_ops, -1)
    flat_m = np.where(flat_s, 1.0, 0.0) if margin4 is None else margin4.reshape(n_ops, -1)
    current = None
    if initial is not None:
        current = int(np.ravel_multi_index(tuple(init), shape))
    chosen = []
    for i in range(n_ops):
        if current is None or not flat_s[i, current]:
            alive = flat_s[i].copy()
            run_min = np.where(alive, flat_m[i], np.inf)
            j = i + 1
            while j < n_ops:
                nxt = alive & flat_s[j]
                if not nxt.any():
                    break
                alive = nxt
                run_min = np.minimum(run_min, flat_m[j])
                j += 1
            current = int(np.argmax(np.where(alive, run_min, -np.inf)))
        chosen.append(current)
    states = np.stack(np.unravel_index(np.array(chosen), shape), axis=1)
    return _sequence_from_states(states, stable4, margin4, initial, poses, n_arms)


# --------------------------------------------------------------------------------------------
# Feasibility tensor from a sparse list of valid configurations.


def feasibility_tensor(
    margin, pose_index, left, right, *, n_poses: int, n_left: int, n_right: int, stable=None
):
    """Scatter per-configuration results into dense ``(n_ops, n_poses, n_left, n_right)`` tensors.

    Only valid configurations (reachable, collision-free) are listed; every other
    ``(pose, a, b)`` is unstable with margin 0.

    Args:
      margin: ``(n_ops, n_configs)`` safety margins of the listed configurations.
      pose_index, left, right: ``(n_configs,)`` int indices of each configuration.
      n_poses, n_left, n_right: sizes of the dense axes.
      stable: optional ``(n_ops, n_configs)`` bool; default ``margin >= 1``.

    Returns:
      ``(stable, margin)``: bool and float64 ``(n_ops, n_poses, n_left, n_right)`` (margins keep
      the LPs' precision). Memory is ``9 n_ops n_poses n_left n_right`` bytes (20 ops x 1000 x
      1000 grasps: 180 MB per pose).
    """
    margin = np.asarray(margin, dtype=np.float64)
    if margin.ndim != 2:
        raise ValueError(f"margin must be (n_ops, n_configs), got shape {margin.shape}")
    if not np.all(np.isfinite(margin)):
        raise ValueError("margin contains NaN or inf")
    n_ops, n_configs = margin.shape
    idx = []
    for name, values, size in (
        ("pose_index", pose_index, n_poses),
        ("left", left, n_left),
        ("right", right, n_right),
    ):
        values = np.asarray(values)
        if values.shape != (n_configs,) or values.dtype.kind not in "iu":
            raise ValueError(
                f"{name} must be an int array of shape ({n_configs},), got {values.dtype} "
                f"{values.shape}"
            )
        if n_configs and (values.min() < 0 or values.max() >= size):
            raise ValueError(
                f"{name} indices must lie in [0, {size}), got [{values.min()}, {values.max()}]"
            )
        idx.append(values.astype(np.int64))
    if stable is None:
        stable = margin >= 1.0
    else:
        stable = np.asarray(stable, dtype=bool)
        if stable.shape != margin.shape:
            raise ValueError(f"stable has shape {stable.shape}, margin has {margin.shape}")
    flat = np.ravel_multi_index(tuple(idx), (n_poses, n_left, n_right))
    if np.unique(flat).size != flat.size:
        raise ValueError("the configuration list contains duplicate (pose, left, right) entries")
    dense_s = np.zeros((n_ops, n_poses * n_left * n_right), dtype=bool)
    dense_m = np.zeros((n_ops, n_poses * n_left * n_right), dtype=np.float64)
    dense_s[:, flat] = stable
    dense_m[:, flat] = margin
    shape = (n_ops, n_poses, n_left, n_right)
    return dense_s.reshape(shape), dense_m.reshape(shape)


# --------------------------------------------------------------------------------------------
# Executable plans: DP + lazy evaluation of regrasps in the air.


@dataclasses.dataclass(frozen=True, eq=False)
class Plan:
    """A complete plan for a task.

    Attributes:
      task_name: the task's name.
      operation_kinds: ``n_ops`` operation categories.
      configurations: ``(n_ops, 3)`` int ``(pose, left grasp, right grasp)`` per operation.
      margins: ``(n_ops,)`` safety margin of each operation's configuration.
      q_left, q_right: ``(n_ops, n_dof)`` joint solutions of each arm per operation.
      transitions: ``transitions.Transition`` per configuration change, in order.
      gripper_moves: number of gripper moves (each gripper counted separately).
      pose_changes: number of object pose changes between operations.
      min_margin: smallest margin over the operations.
      object_poses: ``(n_task_poses + n_intermediate, 4, 4)`` world poses the pose indices
        refer to (task poses first, then intermediate poses of regrasps in the air).
      n_task_poses: number of task poses.
      grasps: the candidate ``grasps.Grasps`` the grasp indices refer to.
      joints_intermediate: ``{(pose, arm, grasp): q}`` joint solutions at intermediate poses.
      baselines: gripper moves of the baselines, ``{"greedy": n, "naive": n}``, planned on the
        feasibility tensor (their regrasps in the air are not planned).
      baselines_executable: ``{"greedy": bool}``: whether every regrasp of the greedy sequence
        can be made in the air (naive's many regrasps are not checked).
      n_configurations: number of valid dual-arm configurations considered.
      replans: DP re-runs caused by infeasible regrasps.
      timings: seconds per stage (sampling, ik, configurations, collisions, stability, dp,
        transitions, joint_limits, baseline_check).
      stable, margin: ``(n_ops, n_task_poses, n_grasps, n_grasps)`` the feasibility tensor the
        DP ran on (figures, studies); not part of the JSON summary.
      sequences: ``{"dp", "greedy", "naive": RegraspSequence}`` on that tensor before regrasps
        in the air were checked (the executed plan is ``configurations``).
      steps: ``motions.Step`` s of the whole plan in execution order, each with its timed
        trajectory (empty when planned without motions).
      robot: the ``kinematics.Robot`` (its URDF is written beside the plan file).
      task: the ``tasks.Task`` (the object, operations and scene of the plan file).
      record: for a plan read by :meth:`load`, the file's ``n_grasps``, ``grasps``, ``robot``,
        ``object``, ``operations`` and ``scene`` entries (``None`` otherwise).
    """

    task_name: str
    operation_kinds: tuple
    configurations: np.ndarray
    margins: np.ndarray
    q_left: np.ndarray
    q_right: np.ndarray
    transitions: tuple
    gripper_moves: int
    pose_changes: int
    min_margin: float
    object_poses: np.ndarray
    n_task_poses: int
    grasps: Any
    joints_intermediate: dict
    baselines: dict
    n_configurations: int
    replans: int
    timings: dict
    stable: np.ndarray | None = None
    margin: np.ndarray | None = None
    sequences: dict | None = None
    baselines_executable: dict | None = None
    steps: tuple = ()
    robot: Any = None
    task: Any = None
    record: dict | None = None

    def to_dict(self, *, urdf: str | None = None, mesh_file: str = "object.stl") -> dict:
        """The plan file's content (schema :data:`PLAN_SCHEMA`; plain lists, ints, floats,
        strings).

        Args:
          urdf: the ``"robot"`` entry's URDF path (relative to the plan file, or absolute);
            ``None`` where no URDF was written.
          mesh_file: the ``"object"`` entry's file, for an object that is not a box.
        """
        if self.record is not None:  # a plan read from a file describes itself as it was written
            sections = dict(self.record)
        else:
            used = sorted(
                {int(g) for c in self.configurations for g in c[1:]}
                | {int(s[2]) for t in self.transitions for s in t.steps if s[0] == "move_gripper"}
            )
            sections = {"n_grasps": len(self.grasps), "grasps": _grasps_record(self.grasps, used)}
            if self.task is not None:
                sections.update(
                    object=_object_record(self.task.object, mesh_file),
                    operations=_operations_record(self.task),
                    scene=_scene_record(self.task),
                )
            if self.robot is not None:
                sections["robot"] = _robot_record(self.robot, urdf)
        poses = np.asarray(self.object_poses)
        grasp_frames = {
            int(g): np.asarray(v["object_frame"]) for g, v in sections["grasps"].items()
        }
        d = {
            "schema": PLAN_SCHEMA,
            "task": self.task_name,
            "gripper_moves": int(self.gripper_moves),
            "pose_changes": int(self.pose_changes),
            "min_margin": float(self.min_margin),
            "configurations": [
                {
                    "op": i,
                    "kind": self.operation_kinds[i],
                    "pose": int(c[0]),
                    "left": int(c[1]),
                    "right": int(c[2]),
                    "margin": float(m),
                    "q_left": self.q_left[i].tolist(),
                    "q_right": self.q_right[i].tolist(),
                    "gripper_frames": {
                        arm: (poses[int(c[0])] @ grasp_frames[int(g)]).tolist()
                        for arm, g in (("left", c[1]), ("right", c[2]))
                    },
                }
                for i, (c, m) in enumerate(zip(self.configurations, self.margins))
            ],
            "transitions": [
                {
                    "before_op": int(t.before_op),
                    "from": list(t.source),
                    "to": list(t.target),
                    "steps": [list(s) for s in t.steps],
                    "hold_margins": [float(m) for m in t.hold_margins],
                }
                for t in self.transitions
            ],
            "object_poses": poses.tolist(),
            "n_task_poses": int(self.n_task_poses),
            "baselines": {k: int(v) for k, v in self.baselines.items()},
            "baselines_executable": dict(self.baselines_executable or {}),
            "n_configurations": int(self.n_configurations),
            "replans": int(self.replans),
            "timings": {k: float(v) for k, v in self.timings.items()},
        }
        d.update(sections)
        d["steps"] = [_step_record(step) for step in self.steps]
        return d

    def to_json(self, **kwargs) -> str:
        return json.dumps(self.to_dict(), **kwargs)

    def write(self, path) -> Path:
        """Write the plan file to ``path`` (e.g. ``out/plan.json``) with the robot's URDF beside
        it (``robot.urdf``, by ``Robot.write_urdf``) and, for an object that is not a box, its
        mesh (``object.stl``). Returns ``path``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        urdf = None
        if self.record is None and self.robot is not None:
            self.robot.write_urdf(path.parent / "robot.urdf")
            urdf = "robot.urdf"
        d = self.to_dict(urdf=urdf)
        if d.get("object", {}).get("shape") == "mesh" and self.task is not None:
            self.task.object.mesh.export(path.parent / d["object"]["file"])
        path.write_text(json.dumps(d, indent=1))
        return path

    @staticmethod
    def load(path) -> "Plan":
        """Read a plan file written by :meth:`write`.

        The result has every field the file holds; ``grasps``, the feasibility tensor and the
        sequences of the baselines are not in the file (``None``); ``record`` keeps the file's
        robot, object, operations, scene and grasps entries.

        Raises:
          ValueError: the file is missing, is not JSON, is of another schema than
            :data:`PLAN_SCHEMA`, or lacks a field.
        """
        d, name, _ = read_plan_file(path)
        try:
            return _plan_from_dict(d)
        except (KeyError, TypeError, IndexError) as e:
            raise ValueError(f"{name}: missing or malformed field {e}") from None


def read_plan_file(plan) -> tuple[dict, str, Path]:
    """A plan file as a dict, the name messages give it, and the folder its relative paths
    start from: the one reader of plan files (:meth:`Plan.load`, the viewer, the replay).

    Args:
      plan: the path of a ``plan.json``, or its already parsed dict (whose relative paths then
        start from the current folder).

    Raises:
      ValueError: naming the file: it is missing, is not JSON, is no JSON object, or is of
        another schema than :data:`PLAN_SCHEMA`.
    """
    if isinstance(plan, dict):
        data, name, base = plan, "plan", Path.cwd()
    else:
        path = Path(plan)
        name = str(path)
        if not path.is_file():
            raise ValueError(f"plan file {name!r} does not exist")
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"plan file {name!r} is not valid JSON: {e}") from None
        base = path.resolve().parent
    if not isinstance(data, dict):
        raise ValueError(f"{name}: a plan is a JSON object, got {type(data).__name__}")
    schema = data.get("schema")
    if schema != PLAN_SCHEMA:
        raise ValueError(f"{name}: schema {schema!r}; expected {PLAN_SCHEMA!r} (write the plan "
                         "again with `jaxforce plan`)")
    return data, name, base


# The plan file's schema; a file of any other version is refused by Plan.load.
PLAN_SCHEMA = "jaxforce.plan/2"
_RECORDED = ("n_grasps", "grasps", "robot", "object", "operations", "scene")


def _grasps_record(grasps, used) -> dict:
    return {
        str(g): {
            "object_frame": grasps.poses[g].tolist(),
            "width": float(grasps.widths[g]),
            "points": grasps.points[g].tolist(),
        }
        for g in used
    }


def _object_record(obj, mesh_file) -> dict:
    """A box centred on the object frame's origin is named by its extents; any other shape by
    its mesh file."""
    mesh = obj.mesh
    low, high = mesh.bounds
    extents = high - low
    box = (
        len(mesh.vertices) == 8
        and np.allclose(low, -high, atol=1e-9)
        and abs(mesh.volume - np.prod(extents)) <= 1e-9 * max(np.prod(extents), 1e-12)
    )
    shape = (
        {"shape": "box", "extents": extents.tolist()}
        if box
        else {"shape": "mesh", "file": mesh_file}
    )
    return {"name": obj.name, **shape, "mass": float(obj.mass), "com": np.asarray(obj.com).tolist()}


def _operations_record(task) -> list:
    from .operations import primitive_forces

    ops = task.operations
    n = len(ops)
    direction = ops.forces / np.linalg.norm(ops.forces, axis=1, keepdims=True)
    primitives = (
        primitive_forces(ops.forces, ops.half_angles, task.n_primitives)
        if task.model == "conic"
        else np.zeros((n, 0, 3))
    )
    return [
        {
            "index": i,
            "kind": ops.kinds[i],
            "point": ops.points[i].tolist(),
            "direction": direction[i].tolist(),
            "force": ops.forces[i].tolist(),
            "primitives": primitives[i].tolist(),
            "torque": (ops.torques[i] * direction[i]).tolist(),
        }
        for i in range(n)
    ]


def _scene_record(task) -> dict:
    table = (
        None
        if task.table is None
        else {"center": list(map(float, task.table[0])), "size": list(map(float, task.table[1]))}
    )
    return {
        "table": table,
        "tool_radius": float(task.tool_radius),
        "tool_length": float(task.tool_length),
    }


def _robot_record(robot, urdf) -> dict:
    return {
        "urdf": urdf,
        "joint_names": list(robot.joint_names),
        "finger_joint_names": list(robot.finger_joint_names),
        "left_link": robot.left_link,
        "right_link": robot.right_link,
        "base_poses": {arm: robot.base_pose(arm).tolist() for arm in ("left", "right")},
    }


def _step_record(step) -> dict:
    c, tr = step.configuration, step.trajectory
    return {
        "kind": step.kind,
        "op": None if step.op is None else int(step.op),
        "arm": step.arm,
        "configuration": {
            "pose": int(c.pose),
            "left": int(c.left),
            "right": int(c.right),
            "margin": float(c.margin),
        },
        "trajectory": {
            "t": np.asarray(tr.t).tolist(),
            "q": np.asarray(tr.q).tolist(),
            "object_pose": np.asarray(tr.object_pose).tolist(),
            "gripper_width": np.asarray(tr.gripper_width).tolist(),
        },
    }


def _plan_from_dict(d) -> Plan:
    from .motions import Step, StepConfiguration, Trajectory
    from .transitions import Transition

    configs = d["configurations"]
    steps = tuple(
        Step(
            s["kind"],
            s["op"],
            s["arm"],
            StepConfiguration(**s["configuration"]),
            Trajectory(
                *(
                    np.asarray(s["trajectory"][k], dtype=float)
                    for k in ("t", "q", "object_pose", "gripper_width")
                )
            ),
        )
        for s in d["steps"]
    )
    transitions = tuple(
        Transition(
            t["before_op"],
            tuple(t["from"]),
            tuple(t["to"]),
            tuple(tuple(x) for x in t["steps"]),
            tuple(t["hold_margins"]),
        )
        for t in d["transitions"]
    )
    return Plan(
        task_name=d["task"],
        operation_kinds=tuple(c["kind"] for c in configs),
        configurations=np.array(
            [[c["pose"], c["left"], c["right"]] for c in configs], dtype=np.int64
        ),
        margins=np.array([c["margin"] for c in configs], dtype=float),
        q_left=np.array([c["q_left"] for c in configs], dtype=float),
        q_right=np.array([c["q_right"] for c in configs], dtype=float),
        transitions=transitions,
        gripper_moves=d["gripper_moves"],
        pose_changes=d["pose_changes"],
        min_margin=d["min_margin"],
        object_poses=np.asarray(d["object_poses"], dtype=float),
        n_task_poses=d["n_task_poses"],
        grasps=None,
        joints_intermediate={},
        baselines=d["baselines"],
        n_configurations=d["n_configurations"],
        replans=d["replans"],
        timings=d["timings"],
        baselines_executable=d["baselines_executable"],
        steps=steps,
        record={k: d[k] for k in _RECORDED if k in d},
    )


def executable_sequence(
    stable, margin, transition_of, *, poses: bool = True, max_replans: int = 100
):
    """The regrasp-minimal sequence whose every configuration change is executable.

    Lazy edge evaluation: plan with the DP, evaluate the plan's transitions, forbid the ones
    that fail and re-plan, until all succeed.

    Args:
      stable, margin: as :func:`min_regrasp_sequence` (4-D with ``poses=True``).
      transition_of: ``f(before_op, source_state, target_state) -> object | None`` (``None``:
        not executable); states are ``(pose, left, right)``.
      max_replans: give up after this many re-plans.

    Returns:
      ``(RegraspSequence, transitions list, number of re-plans)``.

    Raises:
      InfeasibleTaskError: no executable sequence (or none within ``max_replans``).
    """
    stable4, _, _, n_arms = _normalize(stable, margin, None, poses)
    forbidden: dict = {}
    for replans in range(max_replans + 1):
        seq = min_regrasp_sequence(stable, margin, poses=poses, forbidden=forbidden or None)
        states = _configs_to_states(seq.configs, poses, n_arms)
        found, failed = [], []
        for i in range(1, len(states)):
            if np.array_equal(states[i - 1], states[i]):
                continue
            t = transition_of(i, tuple(states[i - 1]), tuple(states[i]))
            (failed if t is None else found).append(i if t is None else t)
        if not failed:
            return seq, found, replans
        for i in failed:
            forbidden.setdefault(i, []).append((tuple(states[i - 1]), tuple(states[i])))
    raise InfeasibleTaskError(
        f"no executable sequence found within {max_replans} re-plans "
        f"({sum(map(len, forbidden.values()))} transitions were found impossible)"
    )


def sequence_is_executable(configs, transition_of, *, poses: bool = True) -> bool:
    """Whether every configuration change of ``configs`` (a sequence of
    :func:`min_regrasp_sequence`'s layout) has a transition, ``transition_of`` as in
    :func:`executable_sequence`."""
    configs = np.asarray(configs)
    states = _configs_to_states(configs, poses, configs.shape[1] - int(poses))
    return all(
        transition_of(i, tuple(states[i - 1]), tuple(states[i])) is not None
        for i in range(1, len(states))
        if not np.array_equal(states[i - 1], states[i])
    )


def _verify_joint_limits(task, obj, grasps, reach, configs, verified, stable, margin):
    """Check a sequence's configurations with the arms' joint-torque limits.

    Margins of configurations not yet verified are re-solved with the limits (cached in
    ``verified``) and written into ``margin``/``stable`` for every operation, so the DP sees the
    exact values from now on. Returns whether any operation of the sequence lost its stability.
    """
    from . import grasps as G
    from .stability import configuration_margins

    states = {tuple(int(v) for v in c) for c in configs} - set(verified)
    if states:
        todo = np.array(sorted(states))
        subset = G.Configurations(todo[:, 0], todo[:, 1], todo[:, 2])
        contacts = subset.contact_set(task.gripper, grasps, reach, joint_limits=True)
        exact = configuration_margins(
            contacts,
            task.operations,
            obj,
            reach.object_poses[todo[:, 0], :3, :3],
            model=task.model,
            n_primitives=task.n_primitives,
            progress=False,
        )
        for k, (p, a, b) in enumerate(todo):
            verified[(p, a, b)] = exact.margin[:, k]
            margin[:, p, a, b] = np.minimum(margin[:, p, a, b], exact.margin[:, k])
            stable[:, p, a, b] &= exact.margin[:, k] >= 1.0
    return any(not stable[i, p, a, b] for i, (p, a, b) in enumerate(configs))


def plan_task(
    task,
    *,
    progress: bool = True,
    max_replans: int = 100,
    cache_dir=None,
    motions: bool = True,
    motion_settings=None,
    on_stage=None,
) -> Plan:
    """Plan a task end to end: grasp sampling -> IK -> dual-arm configurations -> stability ->
    DP (+ baselines) -> regrasps in the air -> motions of every step.

    Args:
      task: a ``tasks.Task``.
      progress: show progress bars.
      max_replans: bound on DP re-runs when a regrasp in the air (or its motion) is impossible.
      cache_dir: IK cache folder (default ``kinematics.default_cache_dir()``).
      motions: plan the joint trajectories of every step (``Plan.steps``); a transition whose
        motion fails (no collision-free path within OMPL's time limit, an arm that cannot follow
        the object, a gravity margin below 1 along the way) is infeasible, and the DP re-plans.
      motion_settings: ``motions.MotionSettings`` (default: its defaults).
      on_stage: ``f(name, seconds)`` called as each stage (a key of ``Plan.timings``) ends.

    Raises:
      InfeasibleTaskError: an operation has no stable configuration, no executable plan, or the
        approach from the home configuration fails (the message names the step and why).
    """
    from . import grasps as G
    from . import kinematics as K
    from .collisions import collision_scene, configuration_report
    from .stability import configuration_margins
    from .transitions import Transition, TransitionPlanner

    timings = {}
    clock = time.perf_counter()

    def lap(name):
        nonlocal clock
        now = time.perf_counter()
        timings[name] = timings.get(name, 0.0) + now - clock
        if on_stage is not None:
            on_stage(name, now - clock)
        clock = now

    ops, obj = task.operations, task.object
    n_ops = len(ops.kinds)
    grasps = G.sample_grasps(obj, task.gripper, task.n_grasps, seed=task.seed)
    lap("sampling")
    robot = task.load_robot()  # lazy: with every IK result cached, torch is never imported (~3 s)
    object_poses = (
        task.object_poses
        if task.object_poses is not None
        else K.default_object_poses(obj, task.n_poses)
    )
    reach = K.reachability(robot, object_poses, grasps, progress=progress, cache_dir=cache_dir)
    lap("ik")
    configs = G.dual_arm_configurations(obj, task.gripper, grasps, reach)
    n_poses, n_grasps = reach.reachable_left.shape
    lap("configurations")
    # Arm links in collision rule a configuration out; an arm or a finger in an operation's
    # keep-out cylinder rules it out for that operation only (``blocked``, applied below).
    scene = collision_scene(
        robot,
        obj,
        ops,
        table=task.table,
        tool_radius=task.tool_radius,
        tool_length=task.tool_length,
        gripper=task.gripper,
    )
    report = configuration_report(scene, configs, grasps, reach)
    free = ~(report.arm_object | report.arm_arm | report.self_collision | report.table)
    n_colliding = int(np.count_nonzero(~free))
    configs = G.Configurations(configs.pose_index[free], configs.left[free], configs.right[free])
    blocked = report.blocked_operations[free].T  # (n_ops, n_configs)
    lap("collisions")
    if len(configs) == 0:
        raise InfeasibleTaskError(
            f"task {task.name!r}: no valid dual-arm configuration (reachable grasps per pose: left "
            f"{reach.reachable_left.sum(1).tolist()}, right "
            f"{reach.reachable_right.sum(1).tolist()} of {n_grasps}; "
            f"{n_colliding} configurations in collision)",
            range(n_ops),
            [0.0] * n_ops,
        )
    # Joint-torque limits only shrink the LP's feasible set, so margins without them bound the
    # true margins from above. Check every candidate without limits (6 equality rows instead of
    # 6 + 28, several times faster), then verify the configurations a plan actually uses with
    # the limits, and re-plan when one fails: lazy constraint generation, exact at the end.
    contacts = configs.contact_set(task.gripper, grasps, reach, joint_limits=False)
    rotations = reach.object_poses[configs.pose_index, :3, :3]
    result = configuration_margins(
        contacts,
        ops,
        obj,
        rotations,
        model=task.model,
        n_primitives=task.n_primitives,
        progress=None if progress else False,
    )
    stable, margin = feasibility_tensor(
        result.margin,
        configs.pose_index,
        configs.left,
        configs.right,
        n_poses=n_poses,
        n_left=n_grasps,
        n_right=n_grasps,
        stable=result.stable & ~blocked,
    )
    lap("stability")
    hopeless = np.flatnonzero(~stable.reshape(n_ops, -1).any(axis=1))
    if hopeless.size:
        # Screening leaves margins below 1 as upper bounds: name each hopeless operation's best
        # margin exactly before raising.
        exact = configuration_margins(
            contacts,
            ops[hopeless],
            obj,
            rotations,
            model=task.model,
            n_primitives=task.n_primitives,
            progress=False,
            screen=False,
        )
        margin[hopeless] = feasibility_tensor(
            exact.margin,
            configs.pose_index,
            configs.left,
            configs.right,
            n_poses=n_poses,
            n_left=n_grasps,
            n_right=n_grasps,
        )[1]
    check_feasible(stable, margin)
    valid = np.zeros((n_poses, n_grasps, n_grasps), dtype=bool)
    valid[configs.pose_index, configs.left, configs.right] = True
    mp, motion_paths, motion_seconds = None, {}, [0.0]
    if motions:
        from .motions import MotionError, MotionPlanner, MotionSettings

        mp = MotionPlanner(
            robot,
            scene,
            settings=motion_settings or MotionSettings(),
            open_width=task.gripper.max_opening,
        )
        lap("motions")  # reading the arms' chains (torch): only motions need them once IK is cached

    single_paths = {}  # (source, target, steps) -> the motions of a single gripper move

    def motion_filter(source, target, steps, hold_margins, new_pose):
        # A candidate regrasp in the air is kept only where its motions exist: the transition
        # planner then tries its next candidate instead of the DP re-planning around the edge.
        start = time.perf_counter()
        poses = list(tp.poses) + ([np.asarray(new_pose)] if new_pose is not None else [])
        candidate = Transition(0, tuple(source), tuple(target), tuple(steps), tuple(hold_margins))
        try:
            single_paths[(candidate.source, candidate.target, candidate.steps)] = (
                mp.transition_paths(
                    candidate,
                    poses,
                    tp.n_task_poses,
                    tp.joints_at,
                    grasps.widths,
                    tp.path_hold_margins,
                )
            )
            ok = True
        except MotionError:
            ok = False
        motion_seconds[0] += time.perf_counter() - start
        return ok

    tp = TransitionPlanner(
        obj,
        task.gripper,
        grasps,
        robot,
        reach,
        valid,
        cache_dir=cache_dir,
        motion_filter=motion_filter if motions else None,
    )

    def transition_of(before_op, source, target):
        found = tp.transition(before_op, source, target)
        if found is None or mp is None:
            return found
        key = (tuple(source), tuple(target))
        if key not in motion_paths:
            start = time.perf_counter()
            try:
                cached = _chain_paths(single_paths, found)
                motion_paths[key] = (
                    [p._replace(op=int(before_op)) for p in cached]
                    if cached
                    else mp.transition_paths(
                        found,
                        tp.poses,
                        tp.n_task_poses,
                        tp.joints_at,
                        grasps.widths,
                        tp.path_hold_margins,
                    )
                )
            except MotionError as e:
                motion_paths[key] = e
            motion_seconds[0] += time.perf_counter() - start
        return None if isinstance(motion_paths[key], Exception) else found

    verified: dict = {}  # (pose, left, right) -> (n_ops,) margins with joint-torque limits
    approaches: dict = {}  # (pose, left, right) -> the approach's step paths, or its MotionError
    for _ in range(max_replans + 1):
        sequences = {
            "dp": min_regrasp_sequence(stable, margin, poses=True),
            "greedy": greedy_sequence(stable, margin, poses=True),
            "naive": naive_sequence(stable, margin, poses=True),
        }
        lap("dp")
        seq, transitions, replans = executable_sequence(
            stable, margin, transition_of, poses=True, max_replans=max_replans
        )
        lap("transitions")
        timings["transitions"] -= motion_seconds[0]
        timings["motions"] = timings.get("motions", 0.0) + motion_seconds[0]
        motion_seconds[0] = 0.0
        failed = _verify_joint_limits(
            task, obj, grasps, reach, seq.configs, verified, stable, margin
        )
        lap("joint_limits")
        if not failed and mp is not None:
            # The arms come from home to the first configuration; where they cannot, that
            # configuration is ruled out for the first operation and the DP plans again.
            first = tuple(int(v) for v in seq.configs[0])
            if first not in approaches:
                try:
                    approaches[first] = _approach(mp, tp, first, float(margin[(0,) + first]))
                except MotionError as e:
                    approaches[first] = e
            lap("motions")
            if isinstance(approaches[first], MotionError):
                stable[(0,) + first] = False
                if not stable[0].any():
                    raise InfeasibleTaskError(
                        f"task {task.name!r}: no stable configuration of operation 0 can be "
                        f"approached from home (the last: {approaches[first]})",
                        [0],
                        [0.0],
                    )
                failed = True
        if not failed:
            break
    else:
        raise InfeasibleTaskError(
            f"task {task.name!r}: joint-torque limits or the approach from "
            f"home rejected every plan within {max_replans} re-plans"
        )
    object_poses, joints = np.stack(tp.poses), dict(tp.joints)  # before the baseline check adds any
    # The baselines are planned on the tensor alone. Check the greedy one's regrasps in the air as
    # well (it makes few), so that the DP's executable plan is compared with what greedy could
    # execute: the DP never needs more moves than an executable greedy sequence.
    greedy_executable = sequence_is_executable(sequences["greedy"].configs, tp.transition)
    lap("baseline_check")
    cfg = seq.configs
    margins = margin[np.arange(n_ops), cfg[:, 0], cfg[:, 1], cfg[:, 2]]
    steps = ()
    if mp is not None:
        steps = _plan_steps(
            mp, tp, cfg, margins, approaches[tuple(int(v) for v in cfg[0])], motion_paths
        )
        lap("motions")
    return Plan(
        task_name=task.name,
        operation_kinds=tuple(ops.kinds),
        configurations=cfg,
        margins=margins,
        q_left=reach.q_left[cfg[:, 0], cfg[:, 1]],
        q_right=reach.q_right[cfg[:, 0], cfg[:, 2]],
        transitions=tuple(transitions),
        gripper_moves=seq.cost,
        pose_changes=seq.pose_changes,
        min_margin=float(margins.min()),
        object_poses=object_poses,
        n_task_poses=n_poses,
        grasps=grasps,
        joints_intermediate=joints,
        baselines={k: sequences[k].cost for k in ("greedy", "naive")},
        baselines_executable={"greedy": greedy_executable},
        n_configurations=len(configs),
        replans=replans,
        timings=timings,
        stable=stable,
        margin=margin,
        sequences=sequences,
        steps=steps,
        robot=robot,
        task=task,
    )


def _chain_paths(single_paths, transition):
    """The motions of ``transition`` from those of its single gripper moves (``{(source,
    target, steps): step paths}``, as the motion filter planned them), or ``None``."""
    out, state, rest = [], tuple(transition.source), tuple(transition.steps)
    while rest:
        hit = next(
            (
                (k, v)
                for k, v in single_paths.items()
                if k[0] == state and rest[: len(k[2])] == k[2]
            ),
            None,
        )
        if hit is None:
            return None
        out += hit[1]
        state, rest = hit[0][1], rest[len(hit[0][2]) :]
    return out if state == tuple(transition.target) else None


def _approach(mp, tp, config, margin) -> list:
    """The step paths from home to ``config`` (``motions.MotionPlanner.approach_paths``)."""
    from .motions import home_configuration

    p, a, b = config
    widths = tp.grasps.widths
    return mp.approach_paths(
        home_configuration(mp.robot),
        config,
        tp.joints_at(p, "left", a),
        tp.joints_at(p, "right", b),
        tp.poses[p],
        (widths[a], widths[b]),
        margin,
    )


def _plan_steps(mp, tp, configs, margins, approach, transition_paths) -> tuple:
    """The timed steps of a plan: the ``approach`` step paths from home to the first
    configuration, each operation's hold, and the planned motions of each configuration change
    between them."""
    from .motions import StepConfiguration, StepPath, stationary

    widths = tp.grasps.widths
    paths = list(approach)
    for i, state in enumerate(configs):
        state = tuple(int(v) for v in state)
        if i and state != tuple(int(v) for v in configs[i - 1]):
            paths += transition_paths[(tuple(int(v) for v in configs[i - 1]), state)]
        p, a, b = state
        hold = stationary(
            tp.joints_at(p, "left", a),
            tp.joints_at(p, "right", b),
            tp.poses[p],
            (widths[a], widths[b]),
            mp.settings.operation_duration,
        )
        paths.append(
            StepPath("operation", i, None, StepConfiguration(p, a, b, float(margins[i])), hold)
        )
    return mp.time_steps(paths)
