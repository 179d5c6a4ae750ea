"""Certification and fallbacks: every value from a CONVERGED solve.

The first solve (:data:`METHODS`) is checked from the data; an LP it leaves INACCURATE is solved
again by the float64 interior-point method with three times the iterations, and one still not
CONVERGED by HiGHS, whose default-tolerance answers are kept only where weak duality
(:func:`dual_bound`) certifies them. :func:`safety_factor_mixed` solves in float32 and re-solves
the uncertain decisions; :func:`fallback_counts` reports how many LPs each stage took.
"""

from __future__ import annotations

import collections
import functools
import math
import os
import threading
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

from ..contacts import contact_generators, edge_angles, tangent_basis
from . import dispatch, fused, validation
from .types import MIXED_BAND, MIXED_RESIDUAL, N_ITERATIONS, Status

__all__ = [
    "METHODS",
    "FirstSolve",
    "certified_safety_factor",
    "count_fallback",
    "default_method",
    "dual_bound",
    "fallback_counts",
    "first_solve",
    "highs_safety_factor",
    "resolve_float64",
    "safety_factor_mixed",
]


# LPs the certified paths handed on, since the process started or the last reset: to the float64
# interior-point re-solve, to HiGHS, and of those, the ones HiGHS solved only at its default
# tolerances (highs_safety_factor). Long streams report them per chunk.
_FALLBACKS = collections.Counter()
_FALLBACKS_LOCK = threading.Lock()  # the stability stages solve from worker threads


def count_fallback(kind, n=1):
    with _FALLBACKS_LOCK:
        _FALLBACKS[kind] += int(n)


def fallback_counts(reset=False):
    """How many LPs :func:`certified_safety_factor` and :func:`safety_factor_mixed` solved again,
    as ``{"float64": ..., "highs": ..., "highs_default_tolerances": ...}``: re-solved by the
    float64 interior-point method, then by HiGHS, and of those, solved by HiGHS only at its
    default tolerances and certified by weak duality. Counted since the process started, or
    since the last call with ``reset=True`` (which zeroes them after reading)."""
    with _FALLBACKS_LOCK:
        counts = {
            kind: _FALLBACKS[kind] for kind in ("float64", "highs", "highs_default_tolerances")
        }
        if reset:
            _FALLBACKS.clear()
    return counts


def highs_safety_factor(points, normals, wrench, mu, fmax, torsion, H, h, s_max, *, edges, soft):
    """``s*`` of one LP by HiGHS (``scipy.optimize.linprog``), from the library's generators: the
    last resort for an LP the interior-point method leaves INACCURATE."""
    # s* is unchanged when lam, fmax and h are divided by |w| along with w. Solved that way, HiGHS's
    # absolute feasibility tolerance is relative to the load: a load a million times below the
    # grasp's capacity can no longer pass as balanced by nothing.
    scale = float(np.linalg.norm(wrench))
    if scale == 0.0:
        return float(s_max)  # nothing to balance
    wrench, fmax, h = wrench / scale, fmax / scale, h / scale
    C = points.shape[0]
    G = np.asarray(
        contact_generators(points, normals, mu, edges=edges, torsion=torsion if soft else None)
    )
    G = G.reshape(-1, 6).T  # (6, C*K), contact-major columns
    K = G.shape[1] // C
    budget = np.kron(np.eye(C), np.ones((1, K)))
    A_ub = np.vstack([budget, H]) if len(h) else budget
    b_ub = np.concatenate([fmax, h])
    A_ub = np.hstack([A_ub, np.zeros((len(b_ub), 1))])  # s takes part in no inequality row
    cost = np.zeros(C * K + 1)
    cost[-1] = -1.0
    A_eq = np.hstack([G, wrench[:, None]])

    def solve(options):
        return scipy.optimize.linprog(
            cost,
            A_ub=A_ub,
            b_ub=b_ub,
            A_eq=A_eq,
            b_eq=np.zeros(6),
            bounds=[(0, None)] * (C * K) + [(0, s_max)],
            method="highs",
            options=options,
        )

    res = solve(dict(primal_feasibility_tolerance=1e-9, dual_feasibility_tolerance=1e-9))
    if res.status == 0:
        return min(max(-res.fun, 0.0), float(s_max))
    # One of the first 4.7e7 LPs of experiments/bench_streaming.py stalled HiGHS at those tight
    # tolerances ("model status Unknown") and solved at its defaults (1e-7). Such an answer is kept
    # only where its own equality multipliers certify it: by weak duality they bound s* from above
    # (see dual_bound), and that bound must meet the primal value.
    loose = solve({})
    if loose.status == 0:
        s = -loose.fun
        y = loose.eqlin.marginals
        contacts = dict(mu=mu, fmax=fmax, edges=edges, torsion=torsion if soft else 0.0)
        bound = float(
            min(dual_bound(points, normals, wrench, sign * y, **contacts) for sign in (1, -1))
        )
        if abs(bound - s) <= 1e-6 * max(1.0, s):
            count_fallback("highs_default_tolerances")
            return min(max(min(s, bound), 0.0), float(s_max))
    uncertified = (
        "" if loose.status else f" (s = {-loose.fun:.9g}, but its dual bound is {bound:.9g})"
    )
    raise RuntimeError(
        f"HiGHS failed on a safety-factor LP: {res.message}; at HiGHS's default tolerances: "
        f"{loose.message}{uncertified}"
    )


def resolve_float64(idx, batch, points, normals, wrench, mu, fmax, edges, torsion, s_max, limits):
    """Re-solve the LPs at flat indices ``idx`` of the broadcast ``batch`` in float64 with three
    times the iterations, then by HiGHS those still not CONVERGED. Returns their ``s*`` (NumPy)."""

    def pick(a, n_core, per_contact=False):
        """The subset's entries of ``a``, gathered where ``a`` lives: an accelerator array is
        indexed there and only the subset comes to the host, and nothing is broadcast to the
        batch. (Copied whole, as before, a 4M-LP chunk that re-solved one LP took ~1.4 s longer
        and 1.3 GB more host memory than the others in the H200's stream.)"""
        if not isinstance(a, jax.Array):
            a = np.asarray(a, dtype=float)
        if per_contact and a.ndim == 0:
            return np.asarray(a, dtype=float)
        core = a.shape[a.ndim - n_core :]
        lead = a.shape[: a.ndim - n_core]
        skipped = len(batch) - len(lead)  # batch axes that ``a`` lacks (broadcast from the left)
        index = tuple(
            at[skipped + i] if n > 1 else np.zeros_like(padded) for i, n in enumerate(lead)
        )
        return np.broadcast_to(np.asarray(a[index], dtype=float), (size,) + core)

    # Pad the subset to a power of two (>= 64) so re-solves reuse a few compiled shapes.
    size = max(64, 1 << int(np.ceil(np.log2(idx.size))))
    padded = np.concatenate([idx, np.full(size - idx.size, idx[0])])
    at = (
        np.unravel_index(padded, batch) if batch else ()
    )  # the subset's index along each batch axis
    sub = dict(
        points=pick(points, 2),
        normals=pick(normals, 2),
        wrench=pick(wrench, 1),
        mu=pick(mu, 1, True),
        fmax=pick(fmax, 1, True),
        torsion=torsion if validation.is_point_contact(torsion) else pick(torsion, 1, True),
        limits=None if limits is None else (pick(limits[0], 2), pick(limits[1], 1)),
    )
    s, status = dispatch.solve_lps(
        sub["points"],
        sub["normals"],
        sub["wrench"],
        sub["mu"],
        sub["fmax"],
        edges,
        sub["torsion"],
        s_max,
        sub["limits"],
        None,
        "structured",
        3 * N_ITERATIONS,
        outputs=("s", "status"),
    )
    s = s[: idx.size].copy()
    stuck = np.flatnonzero(status[: idx.size] != Status.CONVERGED)
    count_fallback("float64", idx.size)
    count_fallback("highs", stuck.size)
    if stuck.size:
        with jax.enable_x64(True):
            prepared = validation.prepare(
                sub["points"],
                sub["normals"],
                sub["wrench"],
                sub["mu"],
                sub["fmax"],
                edges,
                sub["torsion"],
                s_max,
                sub["limits"],
                np.float64,
            )
        arrays = [np.broadcast_to(np.asarray(a), (size,) + a.shape[1:]) for a in prepared.lp]
        for k in stuck:
            s[k] = highs_safety_factor(*(a[k] for a in arrays), s_max, **prepared.static)
    return s


# The kernel of the first solve in certified_safety_factor and safety_factor_mixed:
# "structured" (jaxforce.lp.interior_point, XLA), "fused" (jaxforce.lp.fused: one Pallas kernel
# on a GPU; see its docstring for when it pays) or "simplex" (jaxforce.lp.simplex).
# JAXFORCE_SOLVER sets the default.
METHODS = ("structured", "fused", "simplex")


def default_method():
    """``$JAXFORCE_SOLVER`` (read at each call), else the simplex: on a CPU 5-6x faster than the
    interior-point method, and on a GPU (its block kernel,
    :func:`jaxforce.lp.dispatch.gpu_simplex_kernel`) 2.0-2.5x at 1,048,576 LPs on an H200."""
    method = os.environ.get("JAXFORCE_SOLVER", "simplex")
    if method not in METHODS:
        raise ValueError(f"JAXFORCE_SOLVER must be one of {METHODS}; got {method!r}")
    return method


class FirstSolve(NamedTuple):
    """:func:`first_solve`'s NumPy outputs: ``s``, ``status``, ``residual`` ``(...)`` and ``dual``
    ``(..., 6)`` or ``None``."""

    s: np.ndarray
    status: np.ndarray
    residual: np.ndarray
    dual: np.ndarray | None


def first_solve(
    points, normals, wrench, mu, fmax, edges, torsion, s_max, limits, dtype, method, want_dual=False
):
    """``(s, status, residual, dual)`` as NumPy, by ``method``; ``dual`` is the equality rows'
    multipliers ``y (..., 6)`` where ``want_dual``, else ``None``. With "fused", LPs with limits
    (H rows; the fused kernel has none) take the structured kernel, and a batch small enough for
    the host CPU (:func:`host_device_for`) the simplex."""
    if method is None:
        method = default_method()
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS} or None; got {method!r}")
    kernel = method
    if method == "fused":
        kernel = "structured"  # for LPs with limits
        with jax.enable_x64(True):
            prepared = validation.prepare(
                points, normals, wrench, mu, fmax, edges, torsion, s_max, None, dtype
            )
            lp = prepared.lp
            if dispatch.host_device_for(math.prod(prepared.batch)) is not None:
                kernel = "simplex"  # a small batch runs on the host CPU: the simplex
            elif limits is None:
                contact = (lp.points, lp.normals, lp.wrench, lp.mu, lp.fmax, lp.torsion)
                out = fused.solve_fused(
                    *contact, n_iter=N_ITERATIONS, s_max=s_max, **prepared.static
                )
                dual = (
                    fused.dual_in_original_rows(out.y, *contact, s_max, **prepared.static)
                    if want_dual
                    else None
                )
                return FirstSolve(
                    np.asarray(out.s),
                    np.asarray(out.status),
                    np.asarray(out.residual),
                    None if dual is None else np.asarray(dual),
                )
    names = ("s", "status", "residual", "dual") if want_dual else ("s", "status", "residual")
    out = dispatch.solve_lps(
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
        kernel,
        outputs=names,
    )
    return FirstSolve(*out[:3], out[3] if want_dual else None)


def certified_safety_factor(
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
    method=None,
    return_dual=False,
):
    """Safety factors ``s* (...,)`` whose every value comes from a CONVERGED solve.

    Arguments as :func:`safety_factor` (host arrays; not traceable, not differentiable). Every LP
    is solved in ``dtype``; those not CONVERGED (see :class:`Status`) are solved again in float64
    with three times the iterations, and any still not CONVERGED by HiGHS. The stability
    functions use this, so that no decision rests on an inaccurate solve. ``method`` picks the
    first solve's kernel (:data:`METHODS`; default ``$JAXFORCE_SOLVER``, else ``"simplex"``).
    Returns float64 NumPy; with ``return_dual`` also ``y (..., 6)``, the first solve's multipliers
    of the equality rows, for :func:`dual_bound` (NaN for the LPs solved again). Any ``y`` gives
    a valid bound; this one is near-optimal.
    """
    s, status, _, dual = first_solve(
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
        want_dual=return_dual,
    )
    s = np.array(s, dtype=np.float64)  # a writable copy
    idx = np.flatnonzero(status.ravel() != Status.CONVERGED)
    if idx.size:
        flat = s.reshape(-1)
        flat[idx] = resolve_float64(
            idx, s.shape, points, normals, wrench, mu, fmax, edges, torsion, s_max, limits
        )
        s = flat.reshape(s.shape)
    if not return_dual:
        return s
    y = np.full(s.shape + (6,), np.nan) if dual is None else np.array(dual, dtype=np.float64)
    y.reshape(-1, 6)[idx] = np.nan
    return s, y


def dual_bound(points, normals, wrench, y, *, mu, fmax, edges=8, torsion=0.0):
    """Upper bounds on ``s*`` by weak duality, from any dual vectors ``y (..., 6)``.

    For ``G lam + s w = 0`` with ``lam >= 0`` and per-contact budgets ``sum_k lam_ck <= fmax_c``,
    ``s (-w . y) = sum lam_ck (g_ck . y) <= sum_c fmax_c max(0, max_k g_ck . y)``, the support of
    the grasp's wrench set in direction ``y``. So ``s* <= support(y) / (-w . y)`` wherever
    ``-w . y > 0``, for every ``y``: no optimality or feasibility of ``y`` is needed, and ``H``
    rows only shrink the feasible set, so the bound holds with limits too. One LP's optimal ``y``
    is its grasp's weakest direction, and it bounds the grasp's other loads as well (the
    stability stages use this to skip LPs whose load certainly fails).

    Arguments as :func:`solve_safety_factor` (broadcasting leading axes; ``torsion`` ``0.0`` or
    ``None``: point contacts). Returns float64 NumPy ``(...,)``, ``inf`` where ``-w . y <= 0`` or
    ``y`` is not finite. Computed in float64: its rounding (~1e-15 relative) is far below the
    margins the callers demand.
    """
    soft = not validation.is_point_contact(torsion)
    arrays = [
        np.asarray(a, dtype=np.float64)
        for a in (points, normals, wrench, y, mu, fmax, torsion if soft else 0.0)
    ]
    # One jitted XLA pass on the default device: the stability stages bound millions of loads,
    # and NumPy's temporaries made that a host-bound share of a GPU plan.
    with jax.enable_x64(True):
        return np.asarray(_dual_bound_jit(*arrays, edges=int(edges), soft=soft))


@functools.partial(jax.jit, static_argnames=("edges", "soft"))
def _dual_bound_jit(points, normals, wrench, y, mu, fmax, torsion, *, edges, soft):
    # Without forming the generators: [d; p x d] . y = d . z with z = y_f + y_tau x p, and
    # d_l = n + mu (cos_l t1 + sin_l t2), so max_l d_l . z = n . z + mu max_l (cos_l t1.z + sin_l
    # t2.z);
    # the torsion columns [n; p x n +- gamma n] reach n . z + gamma |n . y_tau|.
    t1, t2 = tangent_basis(normals)
    y_f, y_tau = y[..., None, :3], y[..., None, 3:]
    z = y_f + jnp.cross(y_tau, points)  # (..., C, 3)
    along, a, b = (jnp.sum(e * z, axis=-1) for e in (normals, t1, t2))
    cos_l, sin_l = edge_angles(edges)
    sideways = jnp.max(cos_l * a[..., None] + sin_l * b[..., None], axis=-1)
    reach = along + mu * sideways  # (..., C)
    if soft:
        twist = jnp.abs(jnp.sum(normals * y_tau, axis=-1))
        reach = jnp.maximum(reach, along + torsion * twist)
    support = jnp.sum(jnp.broadcast_to(fmax, reach.shape) * jnp.maximum(reach, 0.0), axis=-1)
    push = -jnp.sum(wrench * y, axis=-1)
    finite = jnp.all(jnp.isfinite(y), axis=-1) & (push > 0)
    return jnp.where(finite, support / jnp.where(finite, push, 1.0), jnp.inf)


def safety_factor_mixed(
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
    band=MIXED_BAND,
    return_info=False,
    method=None,
):
    """Safety factors solved in float32, re-solved in float64 where the decision is uncertain.

    Every LP is solved in float32; those that are not CONVERGED, whose residual exceeds
    :data:`MIXED_RESIDUAL`, or whose ``s`` lies within ``band`` (relative) of 1 are solved again in
    float64 (and by HiGHS where float64 does not converge either, as
    :func:`certified_safety_factor`), so decisions
    ``s >= 1`` follow float64's wherever float32 is unsure. Arguments as :func:`safety_factor`
    (host arrays; not differentiable). Returns ``s (...,)`` as float64 NumPy, and with
    ``return_info`` also a dict (``rechecked_share``, ``band``, ``n_rechecked``). ``method``: the
    float32 solve's kernel, as :func:`certified_safety_factor`.
    """
    if not (np.isfinite(band) and band >= 0):
        raise ValueError(f"band must be finite and >= 0; got {band!r}")
    s, status, residual, _ = first_solve(
        points, normals, wrench, mu, fmax, edges, torsion, s_max, limits, np.float32, method
    )
    s = np.array(s, dtype=np.float64)  # a writable copy
    uncertain = ~(residual <= MIXED_RESIDUAL) | (status != Status.CONVERGED)
    uncertain |= np.abs(s - 1.0) <= band
    idx = np.flatnonzero(uncertain.ravel())
    if idx.size:
        flat = s.reshape(-1)
        flat[idx] = resolve_float64(
            idx, s.shape, points, normals, wrench, mu, fmax, edges, torsion, s_max, limits
        )
        s = flat.reshape(s.shape)
    if return_info:
        return s, dict(
            rechecked_share=idx.size / max(s.size, 1), band=band, n_rechecked=int(idx.size)
        )
    return s
