"""Stability of grasp configurations against operations: margins and stable masks.

A configuration is stable for an operation iff ``s*(w_g) >= 1`` and ``s*(w_g + w_j) >= 1`` for
every force ``j`` of the force model (the README's model section). By convexity of the LP's
feasible set this covers the whole load ramp from zero to full force and every force in the hull of
the primitives; the margin is the smallest of those safety factors.
"""

from __future__ import annotations

import functools
from typing import Literal, NamedTuple

import jax
import numpy as np

from .lp import certify, pieces
from .contacts import ContactSet, outer_pyramid_mu
from .objects import Object, gravity_wrench
from .operations import Operations, operation_wrenches

__all__ = ["StabilityResult", "configuration_margins", "gravity_margins"]

# LPs per solver call. Large enough to amortize dispatch, small enough that the IPM's working
# set (a few hundred floats per LP) stays far below a GiB whatever the task size.
DEFAULT_CHUNK_LPS = 1 << 16
# Show a progress bar above this many LPs when ``progress`` is left to decide.
PROGRESS_THRESHOLD_LPS = 100_000


class StabilityResult(NamedTuple):
    """Margins of configurations against operations.

    Attributes:
      margin: ``(n_ops, n_configs)`` smallest safety factor over gravity alone and gravity plus
        each force of the model.
      stable: ``(n_ops, n_configs)`` ``margin >= 1``.
      gravity_margin: ``(n_configs,)`` safety factor against gravity alone.
    """

    margin: np.ndarray
    stable: np.ndarray
    gravity_margin: np.ndarray


def _rotations_per_config(rotation_world_object, n_configs):
    R = np.asarray(rotation_world_object, dtype=float)
    if R.shape == (3, 3):
        R = np.broadcast_to(R, (n_configs, 3, 3))
    if R.shape != (n_configs, 3, 3):
        raise ValueError(
            f"rotation_world_object must be (3, 3) or ({n_configs}, 3, 3), got {R.shape}"
        )
    if (
        not np.all(np.isfinite(R))
        or np.max(np.abs(np.einsum("nij,nkj->nik", R, R) - np.eye(3))) > 1e-6
    ):
        raise ValueError("rotation_world_object must hold finite orthonormal rotation matrices")
    return R


def _lp_mu(contacts: ContactSet, pyramid, edges):
    """The friction coefficients of the LP's pyramid (inner: the contacts' own; outer: widened)."""
    return contacts.mu if pyramid == "inner" else outer_pyramid_mu(contacts.mu, edges)


def _solve_chunked(
    contacts: ContactSet,
    com,
    rows,
    loads_of,
    *,
    edges,
    s_max,
    pyramid,
    chunk_lps,
    progress,
    dtype,
    label,
    want_dual=False,
):
    """Safety factors ``(n_rows, n_loads)``: row ``k`` is configuration ``rows[k]`` against the
    loads ``loads_of(ks)[j]`` (``loads_of`` maps row positions ``ks`` to ``(len(ks), n_loads, 6)``
    loads). Rows go through the solver in fixed-size chunks, so memory stays bounded (neither the
    loads nor the rows' contact data exist for all rows at once) and every chunk reuses one
    compiled solver. With ``want_dual`` also the LPs' dual vectors ``(n_rows, n_loads, 6)``
    (float32: any ``y`` is a valid certificate, see :func:`jaxforce.dual_bound`; NaN where the
    solver kept none)."""
    rows = np.asarray(rows)
    n_rows = len(rows)
    n_loads = loads_of(np.zeros(1, dtype=int)).shape[1]
    mu = _lp_mu(contacts, pyramid, edges)
    # On an accelerator, chunks of a power-of-two row count (the last padded): it compiles the
    # solver per batch shape, and stage sizes vary from plan to plan. The CPU solves fixed-size
    # pieces whatever the chunk (jaxforce.lp.dispatch.CPU_CHUNK_LPS), so padding there would only
    # add LPs.
    rows_wanted = n_rows if jax.default_backend() == "cpu" else 1 << max(0, n_rows - 1).bit_length()
    per_chunk = max(1, min(rows_wanted, chunk_lps // max(n_loads, 1)))
    total = n_rows * n_loads
    show = progress if progress is not None else total >= PROGRESS_THRESHOLD_LPS
    bar = None
    if show:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, desc=label, unit="LP", unit_scale=True, leave=False)
    points = contacts.points - np.asarray(com, dtype=float)
    out = np.empty((n_rows, n_loads))
    duals = np.empty((n_rows, n_loads, 6), dtype=np.float32) if want_dual else None
    # the core's pieces: the last padded by repeating its final row, so every call has one shape
    for real, ks in pieces.padded_pieces(np.arange(n_rows), per_chunk):
        lo, hi = int(real[0]), int(real[-1]) + 1
        idx = rows[ks]
        chunk = contacts.take(idx)
        limits = None if chunk.limits is None else tuple(a[:, None] for a in chunk.limits)
        s = certify.certified_safety_factor(
            points[idx][:, None],
            chunk.normals[:, None],
            loads_of(ks),
            mu=mu[idx][:, None],
            fmax=chunk.fmax[:, None],
            edges=edges,
            torsion=None if chunk.torsion is None else chunk.torsion[:, None],
            s_max=s_max,
            limits=limits,
            dtype=dtype,
            return_dual=want_dual,
        )
        if want_dual:
            s, y = s
            duals[lo:hi] = y[: hi - lo]
        out[lo:hi] = np.asarray(s)[: hi - lo]
        if bar is not None:
            bar.update((hi - lo) * n_loads)
    if bar is not None:
        bar.close()
    return (out, duals) if want_dual else out


# Rows per dual-bound call: bounds the memory per call (a few dozen doubles per contact and
# load); calls are padded to this size or the next power of two, so a few compilations serve
# every stage of every plan.
BOUND_CHUNK_ROWS = 16384
# A load whose dual bound lies below this certainly fails (s* < 1) and needs no LP. The gap to 1
# covers the bound's float64 rounding (~1e-15 relative) many times over.
CERTAIN_FAILURE = 1.0 - 1e-9


def _bound_chunked(contacts: ContactSet, com, rows, duals, loads_of, *, edges, pyramid):
    """Weak-duality upper bounds ``(n_rows, n_loads)`` on the safety factors of
    :func:`_solve_chunked`'s LPs (same ``rows`` and ``loads_of``), from one dual vector per row
    (``duals (n_rows, 6)``, e.g. the optimal dual of another load on the same configuration)."""
    rows = np.asarray(rows)
    mu = _lp_mu(contacts, pyramid, edges)
    points = contacts.points - np.asarray(com, dtype=float)
    parts = []
    size = min(BOUND_CHUNK_ROWS, 1 << max(0, len(rows) - 1).bit_length())  # few distinct shapes
    for real, ks in pieces.padded_pieces(np.arange(len(rows)), size):  # padded with the last row
        idx = rows[ks]
        torsion = None if contacts.torsion is None else contacts.torsion[idx][:, None]
        parts.append(
            certify.dual_bound(
                points[idx][:, None],
                contacts.normals[idx][:, None],
                loads_of(ks),
                duals[ks][:, None],
                mu=mu[idx][:, None],
                fmax=contacts.fmax[idx][:, None],
                edges=edges,
                torsion=torsion,
            )[: len(real)]
        )
    return np.concatenate(parts) if parts else np.zeros((0, 0))


def configuration_margins(
    contacts: ContactSet,
    ops: Operations,
    obj: Object,
    rotation_world_object,
    *,
    model: Literal["ideal", "conic"] = "conic",
    n_primitives: int = 4,
    edges: int = 8,
    s_max: float = 10.0,
    pyramid: Literal["inner", "outer"] = "inner",
    chunk_lps: int = DEFAULT_CHUNK_LPS,
    progress: bool | None = None,
    dtype=None,
    screen: bool = True,
) -> StabilityResult:
    """Margins and stable masks of configurations against operations (the README's model section).

    Args:
      contacts: ``n_configs`` contact sets (any number of grippers) in the object frame.
      ops: ``n_ops`` operations in the object frame.
      obj: the object (mass and centre of mass).
      rotation_world_object: ``(3, 3)`` object orientation, or ``(n_configs, 3, 3)`` one per
        configuration (configurations at different object poses); it sets gravity's direction.
      model: ``"ideal"`` or ``"conic"`` force model.
      n_primitives: primitive forces per cone (conic model).
      edges: friction pyramid edges ``k``.
      s_max: cap of the safety factor.
      pyramid: ``"inner"`` (inscribed, conservative: stable here is stable under the exact cone)
        or ``"outer"`` (circumscribed: unstable here is unstable under the exact cone).
      chunk_lps: LPs per solver call (bounds memory).
      progress: show a progress bar; ``None`` shows one for long runs.
      dtype: solver precision; ``None`` is float64.
      screen: solve in stages (gravity, then each operation's nominal force, then its cone
        primitives) and skip the loads of a configuration-operation pair once one has failed.
        Before each stage the previous stage's dual vectors bound the new loads from above
        (:func:`jaxforce.dual_bound`); a load whose bound is below 1 certainly fails, takes no LP,
        and its bound stands in for its safety factor. ``stable`` is unchanged and ``margin`` is
        exact wherever it is >= 1; below 1 it is the smallest safety factor or bound among the
        loads examined, so an upper bound of the exact margin that is itself below 1. ``False``
        solves every load (exact margins everywhere).

    Returns:
      :class:`StabilityResult` with ``margin`` and ``stable`` of shape ``(n_ops, n_configs)``.
    """
    if pyramid not in ("inner", "outer"):
        raise ValueError(f"pyramid must be 'inner' or 'outer', got {pyramid!r}")
    n_configs = contacts.n_configs
    R = _rotations_per_config(rotation_world_object, n_configs)
    w_g = gravity_wrench(obj.mass, R)  # (n_configs, 6)
    w_ops = operation_wrenches(
        ops, obj.com, model=model, n_primitives=n_primitives
    )  # (n_ops, n_f, 6)
    n_ops, n_forces = w_ops.shape[:2]
    solve = functools.partial(
        _solve_chunked,
        contacts,
        obj.com,
        edges=edges,
        s_max=s_max,
        pyramid=pyramid,
        chunk_lps=chunk_lps,
        dtype=dtype,
    )
    everyone = np.arange(n_configs)
    if not screen:
        all_forces = w_ops.reshape(1, n_ops * n_forces, 6)
        s = solve(
            everyone,
            lambda k: np.concatenate([w_g[k, None], w_g[k, None] + all_forces], axis=1),
            progress=progress,
            label=f"stability ({model})",
        )  # gravity alone first
        gravity = s[:, 0]
        per_force = s[:, 1:].reshape(n_configs, n_ops, n_forces).min(axis=-1)  # (n_configs, n_ops)
        margin = np.minimum(per_force, gravity[:, None]).T
        return StabilityResult(margin=margin, stable=margin >= 1.0, gravity_margin=gravity)

    show = (
        progress
        if progress is not None
        else n_configs * (1 + n_ops * n_forces) >= PROGRESS_THRESHOLD_LPS
    )
    bounds = functools.partial(_bound_chunked, contacts, obj.com, edges=edges, pyramid=pyramid)
    # Stage 1: gravity alone, every configuration. One that cannot hold its own object fails
    # every operation. Its dual vector is the grasp's weakest direction under gravity.
    gravity, y_gravity = solve(
        everyone, lambda k: w_g[k, None], progress=show, label="stability: gravity", want_dual=True
    )
    gravity, y_gravity = gravity[:, 0], y_gravity[:, 0]
    margin = np.repeat(gravity[:, None], n_ops, axis=1)  # (n_configs, n_ops)
    # Stage 2: gravity plus each nominal force, for the configurations that hold gravity. The
    # gravity LP's dual bounds these loads first (weak duality, certify.dual_bound): a pair whose
    # bound is below 1 certainly fails and takes no LP. On the default task this settles 96% of
    # the failing pairs.
    alive = np.flatnonzero(gravity >= 1.0)
    pair_cfg, pair_op, y_nominal = np.zeros(0, int), np.zeros(0, int), np.zeros((0, 6))
    if alive.size:
        bound = bounds(alive, y_gravity[alive], lambda k: w_g[alive[k], None] + w_ops[None, :, 0])
        certain = bound < CERTAIN_FAILURE  # (n_alive, n_ops)
        margin[alive] = np.where(certain, np.minimum(margin[alive], bound), margin[alive])
        a, pair_op = np.nonzero(~certain)
        pair_cfg = alive[a]
    if pair_cfg.size:
        nominal, y_nominal = solve(
            pair_cfg,
            lambda k: w_g[pair_cfg[k], None] + w_ops[pair_op[k], None, 0],
            progress=show,
            label="stability: nominal forces",
            want_dual=True,
        )
        margin[pair_cfg, pair_op] = np.minimum(margin[pair_cfg, pair_op], nominal[:, 0])
        y_nominal = y_nominal[:, 0]
    # Stage 3: the cone primitives, for the pairs still stable, screened first by the nominal
    # LP's dual (the primitives lie around the nominal force).
    keep = margin[pair_cfg, pair_op] >= 1.0
    cfg, op = pair_cfg[keep], pair_op[keep]
    if n_forces > 1 and cfg.size:
        bound = bounds(cfg, y_nominal[keep], lambda k: w_g[cfg[k], None] + w_ops[op[k], 1:]).min(
            axis=1
        )
        certain = bound < CERTAIN_FAILURE
        margin[cfg[certain], op[certain]] = bound[
            certain
        ]  # below 1, so below the pair's margin so far
        cfg, op = cfg[~certain], op[~certain]
    if n_forces > 1 and cfg.size:
        primitive = solve(
            cfg,
            lambda k: w_g[cfg[k], None] + w_ops[op[k], 1:],
            progress=show,
            label=f"stability: {n_forces - 1} cone primitives",
        )
        margin[cfg, op] = np.minimum(margin[cfg, op], primitive.min(axis=1))
    margin = margin.T
    return StabilityResult(margin=margin, stable=margin >= 1.0, gravity_margin=gravity)


def gravity_margins(
    contacts: ContactSet,
    obj: Object,
    rotations_world_object,
    *,
    edges: int = 8,
    s_max: float = 10.0,
    chunk_lps: int = DEFAULT_CHUNK_LPS,
    progress: bool | None = None,
    dtype=None,
):
    """Safety factors against gravity alone, ``(n_poses, n_configs)``, for object orientations
    ``(n_poses, 3, 3)``: what a regrasp in the air needs of the gripper(s) that stay."""
    R = np.asarray(rotations_world_object, dtype=float)
    if R.ndim == 2:
        R = R[None]
    for r in R:
        _rotations_per_config(r, 1)
    w_g = gravity_wrench(obj.mass, R)  # (n_poses, 6)
    s = _solve_chunked(
        contacts,
        obj.com,
        np.arange(contacts.n_configs),
        lambda k: np.broadcast_to(w_g[None], (len(k),) + w_g.shape),
        edges=edges,
        s_max=s_max,
        pyramid="inner",
        chunk_lps=chunk_lps,
        progress=progress,
        dtype=dtype,
        label="gravity",
    )
    return s.T
