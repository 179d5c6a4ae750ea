"""The Lagrange multipliers behind the safety factor's gradients, recovered independently.

:func:`jaxforce.solver.safety_factor` is differentiable through a custom JVP built from the
multipliers its interior-point method converges to. This module recovers the inequality
multipliers ``u, v`` from the primal solution and the equality multiplier alone, a second and
independent route that the tests check against HiGHS's marginals and use to validate the
gradients (``tests/test_sensitivity.py``). The theory, for both:

The LP (the README's model section)::

    s* = max s  s.t.  G lam + s w = 0,  lam >= 0,  sum_k lam_ck <= fmax_c,  H lam <= h,  0 <= s <=
    s_max

has the Lagrangian

    L = s + y^T (G lam + s w) + u^T (fmax - B lam) + v^T (h - H lam) + z^T lam + p (s_max - s)

(``B`` sums each contact's coefficients, ``u, v, z, p >= 0``). At an optimum whose primal
``(lam*, s*)`` and duals ``(y, u, v)`` are unique, ``s*`` is differentiable in the data and its
derivative is that of ``L`` with the primal and dual solution held fixed:

    d s* = y^T (dG lam* + s* dw) + u^T dfmax + v^T (dh - dH lam*),

``dG`` coming from the contact points, normals, friction coefficients and torsion through
:func:`jaxforce.contacts.contact_generators`. Nothing is differentiated through the interior-point
iterations: the solver's primal ``lam*`` and equality multiplier ``y`` (its ``dual``) are used as
they are, and the inequality multipliers ``u, v`` are recovered from them here (the solver does
not return them, see :func:`_inequality_duals`).

Where the optimum is degenerate (several optimal ``lam`` or several dual solutions, e.g. exactly
at a change of active set) ``s*`` has a kink. The interior-point solver converges to the centre of
the optimal faces, so the formula then gives the derivative of the Lagrangian at one optimal
primal-dual pair: for the right-hand sides ``fmax`` and ``h``, in which ``s*`` is concave, that
is a valid supergradient; for the geometry it is one element of the generalized gradient's
neighbourhood and good enough for ascent, but not a derivative. A saturated optimum
(``s* = s_max``) gets an exactly zero gradient: small changes of the data leave ``s*`` at the cap.

``solver.safety_factor`` is differentiable in forward and reverse mode (``jax.jvp``,
``jax.grad``), under ``jit`` and ``vmap``. The solve and the forward pass run in float64 (the
solver's scoped x64); call
``jax.grad`` inside ``jax.enable_x64(True)`` for a float64 backward pass too (outside it, the
transposed Lagrangian term runs in float32, ~1e-7 relative). Checked on jax 0.10.2 (CPU) and
0.11.2 (CUDA, one H100) against central finite differences.
"""

from __future__ import annotations

import numbers

import jax
import jax.numpy as jnp

from . import solver
from .contacts import contact_generators, generators_per_contact

__all__ = ["lagrangian_duals"]

# A column is active (lam_j > 0) above this fraction of its contact's force budget; a budget or
# an H row is tight when its slack is below this fraction of its scale. The solver converges to
# a relative residual ~1e-10 (solver.N_ITERATIONS), so nonbasic variables sit near 1e-10: the
# thresholds separate them from basic ones by orders of magnitude either way.
_ACTIVE_TOL = 1e-7
# s* within this relative distance of s_max counts as saturated (zero gradient).
_SATURATION_TOL = 1e-9
# Ridge on the dual least-squares system, relative to its diagonal: keeps it solvable when the
# active set leaves some multiplier undetermined (a degenerate vertex) without moving the
# determined ones measurably.
_RIDGE = 1e-12


def _generators_flat(points, normals, mu, torsion, edges, soft):
    """``(..., C*K, 6)`` generator columns, contact-major, from the (broadcast) data."""
    G = contact_generators(points, normals, mu, edges=edges, torsion=torsion if soft else None)
    return G.reshape(G.shape[:-3] + (G.shape[-3] * G.shape[-2], 6))


def _inequality_duals(G, lam, y, fmax, H, h, C, K):
    """Multipliers ``u (..., C)`` of the budgets and ``v (..., m)`` of ``H lam <= h``.

    Dual feasibility and complementary slackness read: ``u_c + (H^T v)_j >= y^T G_j`` for every
    column ``j`` of contact ``c``, with equality where ``lam_j > 0``; ``u_c = 0`` where the
    budget is slack, ``v_i = 0`` where row ``i`` is slack. Without ``H`` this gives
    ``u_c = max(0, max_k y^T G_ck)`` directly. With ``H``, ``v`` is the least-squares solution of
    the equalities on the active columns, restricted to the tight rows and budgets (unique at a
    nondegenerate vertex, where the system is consistent), clipped to ``v >= 0``; ``u`` then
    follows from the closed form so that the pair is dual feasible.
    """
    price = jnp.einsum("...jr,...r->...j", G, y)  # (..., C*K) y^T G_j
    m = H.shape[-2]
    if m == 0:
        u = jnp.maximum(0.0, jnp.max(price.reshape(price.shape[:-1] + (C, K)), axis=-1))
        return u, jnp.zeros(price.shape[:-1] + (0,), price.dtype)
    lam_ck = lam.reshape(lam.shape[:-1] + (C, K))
    fmax_b = jnp.broadcast_to(fmax, lam_ck.shape[:-1])
    active = lam_ck > _ACTIVE_TOL * fmax_b[..., None]  # (..., C, K)
    budget_tight = fmax_b - jnp.sum(lam_ck, axis=-1) <= _ACTIVE_TOL * fmax_b  # (..., C)
    # Row i of H in units of its own size at full budget, so that tightness is scale free.
    row_size = jnp.sum(
        jnp.abs(H).reshape(H.shape[:-1] + (C, K)) * fmax_b[..., None, :, None], axis=(-2, -1)
    )
    row_size = jnp.where(row_size > 0, row_size, 1.0)  # (..., m)
    Hlam = jnp.einsum("...ij,...j->...i", H, lam)
    row_tight = h - Hlam <= _ACTIVE_TOL * row_size
    # Unknowns z = [u (C); v * row_size (m)]; equations on the active columns.
    Hn = H / row_size[..., :, None]  # (..., m, C*K)
    B = jnp.broadcast_to(
        jnp.repeat(jnp.eye(C, dtype=G.dtype), K, axis=1), Hn.shape[:-2] + (C, C * K)
    )
    M = jnp.concatenate([B, Hn], axis=-2)  # (..., C + m, C*K): column j of M^T is [B_j; Hn_j]
    weight = active.reshape(active.shape[:-2] + (C * K,)).astype(G.dtype)
    free = jnp.concatenate([budget_tight, row_tight], axis=-1).astype(G.dtype)  # (..., C + m)
    N = jnp.einsum("...aj,...j,...bj->...ab", M, weight, M)
    N = N * free[..., :, None] * free[..., None, :]
    diag = jnp.diagonal(N, axis1=-2, axis2=-1)
    ridge = _RIDGE * jnp.maximum(jnp.max(diag, axis=-1, keepdims=True), 1.0)
    N = N + jnp.eye(C + m, dtype=G.dtype) * (ridge + (1.0 - free))[..., None, :]
    rhs = jnp.einsum("...aj,...j->...a", M, weight * price) * free
    z = jnp.linalg.solve(N, rhs[..., None])[..., 0]
    v = jnp.maximum(z[..., C:], 0.0) / row_size
    reduced = price - jnp.einsum("...ij,...i->...j", H, v)
    u = jnp.maximum(0.0, jnp.max(reduced.reshape(reduced.shape[:-1] + (C, K)), axis=-1))
    return u, v


def _solve(points, normals, wrench, mu, fmax, torsion, H, h, edges, soft, s_max):
    sol = solver.solve_safety_factor(
        points,
        normals,
        wrench,
        mu=mu,
        fmax=fmax,
        edges=edges,
        torsion=torsion if soft else None,
        s_max=s_max,
        limits=(H, h) if H.shape[-2] else None,
        dtype=jnp.float64,
    )
    return sol


def _per_contact(name, value, C):
    arr = jnp.asarray(value, jnp.float64)
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.shape[-1] not in (1, C):
        raise ValueError(f"{name} must be a scalar or (..., C={C}); got shape {arr.shape}")
    return jnp.broadcast_to(arr, arr.shape[:-1] + (C,))


def lagrangian_duals(
    points, normals, wrench, *, mu, fmax, edges=8, torsion=0.0, s_max=10.0, limits=None
):
    """The primal-dual solution the gradients use: ``(s, lam, y, u, v)``.

    ``s (...,)``, ``lam (..., C*K)``, ``y (..., 6)`` (equality multiplier), ``u (..., C)`` (budget
    multipliers), ``v (..., m)`` (``H`` row multipliers), in the sign convention of the module
    docstring (``ds*/dfmax = u``, ``ds*/dh = v``). For diagnostics and tests.
    """
    soft = not (torsion is None or (isinstance(torsion, numbers.Real) and float(torsion) == 0.0))
    with jax.enable_x64(True):
        points = jnp.asarray(points, jnp.float64)
        C = points.shape[-2]
        K = generators_per_contact(int(edges), soft)
        normals = jnp.asarray(normals, jnp.float64)
        mu_a, fmax_a = _per_contact("mu", mu, C), _per_contact("fmax", fmax, C)
        tors = _per_contact("torsion", torsion if soft else 0.0, C)
        if limits is None:
            H, h = jnp.zeros((0, C * K)), jnp.zeros((0,))
        else:
            H, h = (jnp.asarray(a, jnp.float64) for a in limits)
        sol = _solve(
            points,
            normals,
            jnp.asarray(wrench, jnp.float64),
            mu_a,
            fmax_a,
            tors,
            H,
            h,
            int(edges),
            soft,
            float(s_max),
        )
        G = _generators_flat(points, normals, mu_a, tors, int(edges), soft)
        u, v = _inequality_duals(G, sol.lam, sol.dual, fmax_a, H, h, C, K)
        return sol.s, sol.lam, sol.dual, u, v
