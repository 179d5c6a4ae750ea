"""Gradients: :func:`safety_factor`, differentiable by LP sensitivity.

The fastest exact route solves (the simplex: on a CPU in pieces on the worker threads, on a GPU
its block kernel); its multipliers give the custom JVP, by the envelope theorem, and where the
simplex leaves an LP INACCURATE the interior-point method's take their place.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..contacts import contact_generators, generators_per_contact
from . import certify, dispatch, validation
from .types import MAX_PIVOTS, N_ITERATIONS, OUTPUT_NAMES, LPArrays, LPOutputs, Status

__all__ = ["safety_factor"]


def safety_factor(
    points, normals, wrench, *, mu, fmax, edges=8, torsion=0.0, s_max=10.0, limits=None, dtype=None
):
    """Safety factors ``s* (...,)`` of contact sets against wrenches (``s* >= 1``: stable).

    Arguments as :func:`jaxforce.solve_safety_factor`.

    Route: the simplex (:mod:`jaxforce.lp.simplex`), because it is the fastest exact solver on
    both platforms: on a CPU its pieces run on the worker threads (5-7x the interior-point
    method's LP/s), on a GPU concrete batches take its Pallas block kernel
    (:func:`jaxforce.lp.kernels.solve_blocks`). Every result is certified from the data; on
    concrete inputs an LP the simplex leaves INACCURATE is solved again as
    :func:`jaxforce.certified_safety_factor` does (float64 interior point, then HiGHS), so the
    values equal that function's with ``method="simplex"``. Under ``jit`` (traced inputs) such
    an LP takes the interior-point method's ``s`` instead.

    Differentiable (``jax.grad``/``jax.jvp``, under ``jax.enable_x64`` for float64) with respect
    to points, normals, wrench, mu, fmax, torsion and limits, by LP sensitivity (envelope theorem
    on the Lagrangian at the simplex's optimal vertex and multipliers), not through the pivots:
    ``ds* = y^T (dG lam + s* dw) + sum_c pu_c (dfmax_c - 0) + pr^T (dh - dH lam)``. Where the
    simplex leaves an LP INACCURATE (its multipliers unresolved), the interior-point method's
    multipliers are used. Where ``s* = s_max`` the gradient is zero. At a degenerate optimum
    (non-unique multipliers) the result is the directional derivative for the vertex's
    multipliers: a valid subgradient-type element, not a unique gradient.
    """
    with jax.enable_x64(True):
        prepared = validation.prepare(
            points, normals, wrench, mu, fmax, edges, torsion, s_max, limits, dtype
        )
        return _differentiable_s(
            *prepared.lp, jnp.asarray(s_max, prepared.dtype), prepared.edges, prepared.soft
        )


def _concrete(*arrays):
    """Whether every one of ``arrays`` holds values (not a tracer)."""
    return all(validation.is_concrete(a) for a in arrays)


def _solve(lp, s_max, edges, soft, method, n_iter, names=OUTPUT_NAMES):
    """:func:`jaxforce.lp.dispatch.solve`'s outputs: for concrete inputs the fields ``names`` as
    NumPy arrays (so that they stay values inside a trace of the JVP; the others ``None``), else
    all of them as traced JAX arrays."""
    kw = dict(edges=edges, soft=soft, n_iter=n_iter, method=method)
    if _concrete(*lp, s_max):
        fetched = dict(zip(names, dispatch.solve(lp, s_max, outputs=names, **kw)))
        return LPOutputs(*(fetched.get(k) for k in OUTPUT_NAMES))
    return dispatch.solve(lp, s_max, **kw)


def _exact(lp, s_max, edges, soft):
    """The simplex's :class:`~jaxforce.lp.types.LPOutputs`, with the interior-point method's in
    place of those of LPs the simplex leaves INACCURATE."""
    fast = _solve(lp, s_max, edges, soft, "simplex", MAX_PIVOTS)

    def with_interior_point(fast, lp, s_max):
        slow = _solve(lp, s_max, edges, soft, "structured", N_ITERATIONS)
        bad = fast.status != Status.CONVERGED
        return LPOutputs(
            *(
                jnp.where(bad.reshape(bad.shape + (1,) * (f.ndim - bad.ndim)), i, f)
                for f, i in zip(fast, slow)
            )
        )

    if isinstance(fast.status, np.ndarray):
        if np.all(fast.status == Status.CONVERGED):
            return fast
        return with_interior_point(fast, lp, s_max)
    return jax.lax.cond(
        jnp.all(fast.status == Status.CONVERGED),
        lambda f, *_: f,
        with_interior_point,
        fast,
        lp,
        s_max,
    )


def _certified_s(out, lp, s_max, edges, soft):
    """``out.s``, where concrete with its INACCURATE LPs solved again as
    :func:`jaxforce.certified_safety_factor` does."""
    if not isinstance(out.status, np.ndarray):
        return out.s
    status = out.status
    idx = np.flatnonzero(status.ravel() != Status.CONVERGED)
    if not idx.size:
        return out.s
    s = np.array(out.s)
    limits = (lp.H, lp.h) if lp.H.shape[-2] else None
    torsion = lp.torsion if soft else 0.0
    s.reshape(-1)[idx] = certify.resolve_float64(
        idx,
        s.shape,
        lp.points,
        lp.normals,
        lp.wrench,
        lp.mu,
        lp.fmax,
        edges,
        torsion,
        float(s_max),
        limits,
    )
    return s


@functools.partial(jax.custom_jvp, nondiff_argnums=(9, 10))
def _differentiable_s(points, normals, wrench, mu, fmax, torsion, H, h, s_max, edges, soft):
    lp = LPArrays(points, normals, wrench, mu, fmax, torsion, H, h)
    fast = _solve(lp, s_max, edges, soft, "simplex", MAX_PIVOTS, names=("s", "status"))
    if isinstance(fast.status, np.ndarray):
        return jnp.asarray(_certified_s(fast, lp, s_max, edges, soft))
    return _exact(lp, s_max, edges, soft).s


@_differentiable_s.defjvp
def _differentiable_s_jvp(edges, soft, primals, tangents):
    points, normals, wrench, mu, fmax, torsion, H, h, s_max = primals
    lp, s_max = LPArrays(*primals[:8]), primals[8]
    out = _exact(lp, s_max, edges, soft)
    s = _certified_s(out, lp, s_max, edges, soft)
    lam, y, pu, pr = out.lam, out.dual, out.budget_dual, out.limit_dual
    s, lam, y, pu, pr = (jax.lax.stop_gradient(a) for a in (s, lam, y, pu, pr))
    C = points.shape[-2]
    K = generators_per_contact(edges, soft)

    def lagrangian(points, normals, wrench, mu, fmax, torsion, H, h):
        G = contact_generators(
            points, normals, mu, edges=edges, torsion=torsion if soft else None
        )  # (.., C, K, 6)
        G = G.reshape(G.shape[:-3] + (C * K, 6))
        balance = jnp.sum(G * lam[..., :, None], axis=-2) + s[..., None] * wrench
        value = jnp.sum(y * balance, axis=-1)
        value = value + jnp.sum(
            pu * (fmax - jnp.sum(lam.reshape(lam.shape[:-1] + (C, K)), axis=-1)), axis=-1
        )
        if H.shape[-2]:
            value = value + jnp.sum(pr * (h - jnp.sum(H * lam[..., None, :], axis=-1)), axis=-1)
        return value

    _, ds = jax.jvp(lagrangian, primals[:8], tangents[:8])
    saturated = s >= s_max * (1.0 - 1e-9)
    ds = jnp.where(saturated, 0.0, jnp.broadcast_to(ds, s.shape))
    return s, ds
