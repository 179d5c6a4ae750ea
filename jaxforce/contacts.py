"""Linearized contact models: friction pyramids and soft-finger torsion as wrench generators.

Conventions (the README's model section):
  * a wrench is ``[force (3); torque (3)]``, torque about the reference point the contact
    points are expressed relative to;
  * contact normals point *into* the object (the direction a finger pushes);
  * every generator column has unit normal component, so the normal force of a contact is the
    sum of its coefficients and the gripper limit is ``sum(lam_c) <= fmax``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "ContactSet",
    "contact_generators",
    "generators_per_contact",
    "outer_pyramid_mu",
    "tangent_basis",
]


def tangent_basis(n):
    """Tangent vectors ``(t1, t2)`` of unit vectors ``n (..., 3)``, each ``(..., 3)``.

    ``e`` is the world axis with the smallest ``|n_i|`` (the first on ties);
    ``t1 = normalize(n x e)``, ``t2 = n x t1``. Fixing the rule makes every generator column,
    and so every LP, reproducible by an independent implementation.

    NumPy in, NumPy out (host-side geometry stays float64 whatever JAX's precision); JAX arrays
    and tracers stay in JAX.
    """
    xp = _namespace(n)
    n = xp.asarray(n)
    axis = xp.argmin(xp.abs(n), axis=-1)  # argmin returns the first index on ties
    e = xp.eye(3, dtype=n.dtype)[axis]
    t1 = xp.cross(n, e)
    t1 = t1 / xp.linalg.norm(t1, axis=-1, keepdims=True)
    t2 = xp.cross(n, t1)
    return t1, t2


def _namespace(*arrays):
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def outer_pyramid_mu(mu, edges: int):
    """Friction coefficient of the k-edge pyramid that circumscribes the cone of ``mu``.

    The inscribed pyramid (edges on the cone) under-approximates the exact cone and the
    circumscribed one (faces tangent to it, ``mu / cos(pi/k)``) over-approximates it, so the
    two bracket the exact circular-cone answer.
    """
    return mu / math.cos(math.pi / edges)


def edge_angles(edges: int):
    """``(cos, sin)`` of the pyramid's edge angles ``2 pi l / edges``, NumPy ``(edges,)`` each: edge
    ``l`` of a contact's pyramid is ``n + mu (cos_l t1 + sin_l t2)`` (:func:`tangent_basis`)."""
    angles = 2.0 * np.pi * np.arange(edges) / edges
    return np.cos(angles), np.sin(angles)


def generators_per_contact(edges: int, soft: bool) -> int:
    """Number of generator columns per contact: ``edges`` (+2 for a soft finger)."""
    return edges + (2 if soft else 0)


def contact_generators(points, normals, mu, *, edges: int = 8, torsion=None):
    """Wrench generator columns of linearized point or soft-finger contacts.

    Args:
      points: ``(..., C, 3)`` contact points relative to the wrench reference point.
      normals: ``(..., C, 3)`` unit inward normals.
      mu: friction coefficient, scalar or ``(..., C)``.
      edges: number of pyramid edges ``k``.
      torsion: soft-finger torsion coefficient ``gamma`` in metres (``|tau_n| <= gamma f_n``),
        scalar or ``(..., C)``; ``None`` gives point contacts (no torsion columns).

    Returns:
      ``(..., C, K, 6)`` generator wrenches, ``K = edges (+ 2 if torsion is not None)``:
      ``[d_l; p x d_l]`` with ``d_l = n + mu (cos(2 pi l/k) t1 + sin(2 pi l/k) t2)``, then
      ``[n; p x n + gamma n]`` and ``[n; p x n - gamma n]``.
    """
    xp = _namespace(points, normals, mu, torsion)
    return xp.stack(
        generator_components(points, normals, mu, edges=edges, torsion=torsion), axis=-1
    )


def generator_components(points, normals, mu, *, edges: int = 8, torsion=None):
    """:func:`contact_generators`' six wrench components, each ``(..., C, K)``: ``(f_x, f_y, f_z,
    tau_x, tau_y, tau_z)``, the same values.

    Written component by component, with the torsion columns as pyramid columns of zero friction
    plus a signed spin, instead of a cross product and concatenations: so that a compiler can build
    any layout of the generators (the simplex's tableau rows, the interior point's ``(6, C, K)``)
    in one elementwise pass from the contact data, with nothing written in between.
    """
    xp = _namespace(points, normals, mu, torsion)
    points = xp.asarray(points)
    if not xp.issubdtype(points.dtype, xp.floating):
        points = points.astype(float)
    normals = xp.asarray(normals, dtype=points.dtype)
    mu = xp.broadcast_to(xp.asarray(mu, dtype=points.dtype), normals.shape[:-1])[
        ..., None
    ]  # (..., C, 1)
    t1, t2 = tangent_basis(normals)
    cos_l, sin_l = edge_angles(edges)
    extra = 0 if torsion is None else 2
    # the torsion columns: d = n + mu (0 t1 + 0 t2) = n exactly, and a spin of +-gamma n
    cos_l = xp.asarray(np.r_[cos_l, np.zeros(extra)], dtype=points.dtype)
    sin_l = xp.asarray(np.r_[sin_l, np.zeros(extra)], dtype=points.dtype)
    d = [
        normals[..., i, None] + mu * (cos_l * t1[..., i, None] + sin_l * t2[..., i, None])
        for i in range(3)
    ]
    p = [points[..., i, None] for i in range(3)]
    torques = [p[1] * d[2] - p[2] * d[1], p[2] * d[0] - p[0] * d[2], p[0] * d[1] - p[1] * d[0]]
    if torsion is not None:
        gamma = xp.broadcast_to(xp.asarray(torsion, dtype=points.dtype), normals.shape[:-1])[
            ..., None
        ]
        sign = xp.asarray(np.r_[np.zeros(edges), 1.0, -1.0], dtype=points.dtype)
        torques = [tau + sign * (gamma * normals[..., i, None]) for i, tau in enumerate(torques)]
    return (*d, *torques)


class ContactSet(NamedTuple):
    """A batch of contact sets (one per configuration), in the object frame.

    Attributes:
      points: ``(n_configs, C, 3)`` contact points in the object frame.
      normals: ``(n_configs, C, 3)`` unit inward normals.
      mu: ``(n_configs, C)`` friction coefficients.
      fmax: ``(n_configs, C)`` per-contact normal-force limits [N].
      torsion: ``(n_configs, C)`` soft-finger torsion coefficients [m], or ``None``.
      limits: optional ``(H, h)``: ``H (n_configs, m, C*K)`` and ``h (n_configs, m)``, extra
        linear limits ``H lam <= h`` on the generator coefficients (gripper wrench limits, arm
        joint torques), ``K`` as in :func:`contact_generators`.
    """

    points: np.ndarray
    normals: np.ndarray
    mu: np.ndarray
    fmax: np.ndarray
    torsion: np.ndarray | None = None
    limits: tuple | None = None

    @property
    def n_configs(self) -> int:
        return self.points.shape[0]

    @property
    def n_contacts(self) -> int:
        return self.points.shape[1]

    def take(self, index) -> "ContactSet":
        """The configurations at ``index`` (an int array or slice), as a new ``ContactSet``."""
        limits = None if self.limits is None else tuple(a[index] for a in self.limits)
        torsion = None if self.torsion is None else self.torsion[index]
        return ContactSet(
            self.points[index],
            self.normals[index],
            self.mu[index],
            self.fmax[index],
            torsion,
            limits,
        )

    @staticmethod
    def create(points, normals, *, mu, fmax, torsion=None, limits=None) -> "ContactSet":
        """Validate on the host and broadcast per-contact parameters to ``(n_configs, C)``."""
        points = np.asarray(points, dtype=float)
        normals = np.asarray(normals, dtype=float)
        if points.ndim == 2:
            points, normals = points[None], normals[None]
        if points.ndim != 3 or points.shape[-1] != 3 or normals.shape != points.shape:
            raise ValueError(
                f"points and normals must both be (n_configs, C, 3); got {points.shape} and "
                f"{normals.shape}"
            )
        if points.shape[0] == 0 or points.shape[1] == 0:
            raise ValueError(f"empty contact set: points has shape {points.shape}")
        if not (np.all(np.isfinite(points)) and np.all(np.isfinite(normals))):
            raise ValueError("contact points or normals contain NaN or inf")
        norms = np.linalg.norm(normals, axis=-1)
        if np.any(np.abs(norms - 1.0) > 1e-6):
            bad = np.argwhere(np.abs(norms - 1.0) > 1e-6)[0]
            raise ValueError(
                f"contact normal {tuple(bad)} is not unit length (|n| = {norms[tuple(bad)]:.6g})"
            )
        shape = points.shape[:2]
        mu = _positive_per_contact("mu", mu, shape)
        fmax = _positive_per_contact("fmax", fmax, shape)
        if torsion is not None:
            torsion = np.broadcast_to(np.asarray(torsion, dtype=float), shape).copy()
            if not np.all(np.isfinite(torsion)) or np.any(torsion < 0):
                raise ValueError(f"torsion must be finite and >= 0; got min {torsion.min():.6g}")
        if limits is not None:
            H, h = (np.asarray(a, dtype=float) for a in limits)
            if H.ndim == 2:
                H, h = H[None], h[None]
            if H.shape[0] != shape[0] or h.shape != H.shape[:2]:
                raise ValueError(
                    f"limits H {H.shape} and h {h.shape} do not match {shape[0]} configurations"
                )
            if not (np.all(np.isfinite(H)) and np.all(np.isfinite(h))):
                raise ValueError("limits H or h contain NaN or inf")
            if np.any(h < 0):
                raise ValueError("limits h must be >= 0, so that lam = 0 (no load) stays feasible")
            limits = (H, h)
        return ContactSet(points, normals, mu, fmax, torsion, limits)


def _positive_per_contact(name, value, shape):
    value = np.broadcast_to(np.asarray(value, dtype=float), shape).copy()
    if not np.all(np.isfinite(value)):
        raise ValueError(f"{name} contains NaN or inf")
    if np.any(value <= 0):
        raise ValueError(f"{name} must be > 0; got {value.min():.6g}")
    return value
