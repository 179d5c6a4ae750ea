"""The safety-factor LP's scaling, shared by every kernel so that all solve the same scaled LP.

``lam = fmax_c x`` puts every contact's budget at ``sum_k x_ck <= 1``; force rows are divided by
the mean ``fmax`` and torque rows by that times a length (the farthest contact, or the largest
torsion coefficient); the wrench is rescaled to a unit-size column ``v`` and ``s = t / rho``.
Iteration counts then do not depend on units (newtons or millinewtons, metres or millimetres) or
on the load's magnitude.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..contacts import edge_angles, generator_components, tangent_basis

__all__ = ["ScaledLP", "largest_generator_norm", "scale_lp", "scaled_limits"]


class ScaledLP(NamedTuple):
    """:func:`scale_lp`'s outputs for a lead shape ``..``.

    Attributes:
      A: ``(.., 6, C, K)`` the scaled generators' six rows.
      row_scale: ``(.., 6)`` the rows' divisors' reciprocals (``1/F`` forces, ``1/(F length)``
        torques).
      F: ``(..)`` mean ``fmax`` [N]; length: ``(..)`` the torque rows' length [m].
      rho: ``(..)`` the load's scale, ``s = t / rho``; v: ``(.., 6)`` the scaled load column.
      T: ``(..)`` the bound on ``t``.
    """

    A: jax.Array
    row_scale: jax.Array
    F: jax.Array
    length: jax.Array
    rho: jax.Array
    v: jax.Array
    T: jax.Array


def scale_lp(points, normals, wrench, mu, fmax, torsion, s_max, *, edges, soft):
    """The LP's scaling (module docstring) for configuration arrays of one lead shape.

    Returns ``A (.., 6, C, K)`` (the scaled generators' six rows: ``lam = fmax_c x``, rows divided
    by ``row_scale (.., 6)``), the mean ``F`` and the ``length`` behind ``row_scale``, and per LP
    ``rho``, ``v = w_hat / rho (.., 6)`` and the bound ``T`` on ``t = s rho``. Shared by every
    kernel, so that all solve the same scaled LP.
    """
    G = generator_components(
        points, normals, mu, edges=edges, torsion=torsion if soft else None
    )  # 6 x (.., C, K)
    F = jnp.mean(fmax, axis=-1)
    length = jnp.max(jnp.linalg.norm(points, axis=-1), axis=-1)
    if soft:
        length = jnp.maximum(length, jnp.max(torsion, axis=-1))
    length = jnp.where(length > 0, length, 1.0)
    ones3 = jnp.ones((3,), points.dtype)
    row_scale = jnp.concatenate(
        [ones3 / F[..., None], ones3 / (F * length)[..., None]], axis=-1
    )  # (.., 6)
    A = jnp.stack(
        [g * row_scale[..., i, None, None] * fmax[..., :, None] for i, g in enumerate(G)], axis=-3
    )
    w_hat = wrench * row_scale
    # |G' x|_2 <= cap for every feasible x, so t* <= cap: an upper bound on t above 2 cap never
    # binds, and replacing it keeps every variable O(1).
    cap = jnp.sum(
        largest_generator_norm(
            points, normals, mu, fmax, torsion, row_scale, edges=edges, soft=soft
        ),
        axis=-1,
    )
    rho = jnp.maximum(jnp.linalg.norm(w_hat, axis=-1), cap / s_max)
    v = w_hat / rho[..., None]
    T = jnp.minimum(s_max * rho, 2.0 * cap)
    return ScaledLP(A, row_scale, F, length, rho, v, T)


def largest_generator_norm(points, normals, mu, fmax, torsion, row_scale, *, edges, soft):
    """Per contact ``(.., C)``, the largest norm of its scaled generator columns ``A_ck``, from
    per-contact scalars: ``|d_l|^2 = 1 + mu^2`` and ``|p x d_l|^2 = |p|^2 |d_l|^2 - (p . d_l)^2``
    for the pyramid's edges ``d_l = n + mu (cos t1 + sin t2)``, and ``|p x n +- gamma n|^2 =
    |p|^2 - (p . n)^2 + gamma^2`` for a soft finger's torsion columns (``n`` unit, ``t1, t2``
    orthonormal to it). Equal to ``max_k |A_ck|`` in exact arithmetic for unit normals (the
    solver's are unit to ``UNIT_TOL``; ``cap`` is a scale and, doubled, a bound with room to
    spare), but it reads no ``(C, K, 6)`` array, so on a GPU the generators need not be written out
    for a reduction of their own."""
    t1, t2 = tangent_basis(normals)
    cos_l, sin_l = (jnp.asarray(a, points.dtype) for a in edge_angles(edges))
    pn = jnp.sum(points * normals, axis=-1)[..., None]
    p1 = jnp.sum(points * t1, axis=-1)[..., None]
    p2 = jnp.sum(points * t2, axis=-1)[..., None]
    pp = jnp.sum(points * points, axis=-1)[..., None]
    mu2 = (mu * mu)[..., None]
    force_scale, torque_scale = row_scale[..., None, 0:1], row_scale[..., None, 3:4]  # (.., 1, 1)
    pd = pn + mu[..., None] * (cos_l * p1 + sin_l * p2)
    edge2 = (force_scale**2) * (1.0 + mu2) + (torque_scale**2) * jnp.maximum(
        pp * (1.0 + mu2) - pd * pd, 0.0
    )
    largest2 = jnp.max(edge2, axis=-1)
    if soft:
        spin2 = (torque_scale[..., 0] ** 2) * (
            jnp.maximum(pp[..., 0] - pn[..., 0] ** 2, 0.0) + torsion**2
        )
        largest2 = jnp.maximum(largest2, force_scale[..., 0] ** 2 + spin2)
    return fmax * jnp.sqrt(largest2)


def scaled_limits(H, h, fmax, C, K):
    """The ``H`` rows in the scaled variables ``x = lam / fmax_c``, each row normalized:
    ``(Hs (.., m, C, K), hs (.., m), hnorm (.., m))``, so that ``H lam <= h`` reads
    ``Hs x <= hs``. Shared by the interior-point and simplex kernels."""
    Hs = H.reshape(H.shape[:-1] + (C, K)) * fmax[..., None, :, None]
    hnorm = jnp.sqrt(jnp.sum(Hs * Hs, axis=(-1, -2)))
    hnorm = jnp.where(hnorm > 0, hnorm, 1.0)
    Hs = Hs / hnorm[..., None, None]
    # |H' x| <= |x|_2 <= sqrt(C) on the feasible set: larger h never binds.
    hs = jnp.minimum(h / hnorm, 2.0 * math.sqrt(C))
    return Hs, hs, hnorm
