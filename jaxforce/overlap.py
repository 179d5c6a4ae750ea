"""Vectorized overlap tests of oriented boxes with boxes and with small convex polytopes.

Both are separating-axis tests (two convex solids are disjoint iff their projections onto some
axis are): for two boxes the 15 axes of Gottschalk et al. (the 3 + 3 face normals and the 9 edge
cross products); for a box and a convex polytope the box's 3 face normals, the polytope's distinct
face normals, and the cross products of the box's edges with the polytope's distinct edge
directions. NumPy over any number of pairs at once, where fcl would be called pair by pair from
Python (the grasp sampler and the dual-arm configurations spent most of their time in that
loop).

Overlap means the solids share a point (touching counts, up to ``tol``); a box inside the other
solid overlaps it. Boxes are ``(centre (..., 3), rotation (..., 3, 3) with the box axes as
columns, half extents (..., 3))``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["ConvexPolytope", "boxes_overlap", "box_overlaps_polytope"]

# Cross products of nearly parallel edges are nearly zero and carry no separating information
# (the face normals cover that case); |R| is padded by this much so that round-off cannot make
# such an axis separate (Ericson, "Real-Time Collision Detection", 4.4.1).
_PARALLEL_EPS = 1e-9


def boxes_overlap(c_a, R_a, h_a, c_b, R_b, h_b, *, tol=0.0):
    """``(...)`` bool: whether box a and box b overlap (arrays broadcast over ``...``).

    ``tol`` [m] > 0 also reports boxes closer than ``tol`` as overlapping.
    """
    c_a, R_a, h_a, c_b, R_b, h_b = (
        np.asarray(x, dtype=float) for x in (c_a, R_a, h_a, c_b, R_b, h_b)
    )
    R = np.einsum("...ji,...jk->...ik", R_a, R_b)  # b's axes in a's frame
    absR = np.abs(R) + _PARALLEL_EPS
    t = np.einsum("...ji,...j->...i", R_a, c_b - c_a)  # centre offset in a's frame
    separated = np.zeros(np.broadcast_shapes(t.shape[:-1], absR.shape[:-2]), dtype=bool)
    # a's face normals
    ra, rb = h_a, np.einsum("...ij,...j->...i", absR, h_b)
    separated |= np.any(np.abs(t) > ra + rb + tol, axis=-1)
    # b's face normals
    ra = np.einsum("...ji,...j->...i", absR, h_a)
    tb = np.einsum("...ji,...j->...i", R, t)
    separated |= np.any(np.abs(tb) > ra + h_b + tol, axis=-1)
    # edge cross products a_i x b_j
    for i in range(3):
        i1, i2 = (i + 1) % 3, (i + 2) % 3
        for j in range(3):
            j1, j2 = (j + 1) % 3, (j + 2) % 3
            ra = h_a[..., i1] * absR[..., i2, j] + h_a[..., i2] * absR[..., i1, j]
            rb = h_b[..., j1] * absR[..., i, j2] + h_b[..., j2] * absR[..., i, j1]
            d = np.abs(t[..., i2] * R[..., i1, j] - t[..., i1] * R[..., i2, j])
            # the axis has length |a_i x b_j| = sin(angle); scale tol by it
            length = np.sqrt(np.maximum(0.0, 1.0 - R[..., i, j] ** 2))
            separated |= d > ra + rb + tol * length
    return ~separated


class ConvexPolytope:
    """A convex polytope prepared for :func:`box_overlaps_polytope`: its vertices, distinct face
    normals and distinct edge directions (up to sign; edges inside a flat face, like a
    triangulation's diagonals, are not edges), and its extent along each face normal."""

    def __init__(self, mesh):
        vertices = np.asarray(mesh.vertices, dtype=float)
        self.vertices = vertices
        self.normals = _distinct_directions(np.asarray(mesh.face_normals, dtype=float))
        ends = vertices[np.asarray(mesh.face_adjacency_edges, dtype=int)]  # (m, 2, 3)
        bent = np.asarray(mesh.face_adjacency_angles, dtype=float) > 1e-9
        self.edges = _distinct_directions(ends[bent, 1] - ends[bent, 0])
        proj = vertices @ self.normals.T  # (V, F)
        self.normal_lo, self.normal_hi = proj.min(axis=0), proj.max(axis=0)
        # e_k x v for every edge direction and vertex: the projection of vertex v on the axis
        # b x e_k is b . (e_k x v), one matrix product for all boxes
        self._edge_cross_vertex = np.cross(
            self.edges[:, None, :], vertices[None, :, :]
        )  # (E, V, 3)

    @property
    def n_axes(self) -> int:
        """Separating axes a box test needs beyond the box's own: faces plus 3 x edges."""
        return len(self.normals) + 3 * len(self.edges)

    @property
    def cost(self) -> int:
        """Scalar projections per box test, a measure of the vectorized test's work."""
        return len(self.vertices) * (3 + 3 * len(self.edges)) + 3 * len(self.normals)


def _distinct_directions(vectors, tol=1e-9):
    """Unit vectors of ``vectors (n, 3)`` with duplicates up to sign removed."""
    v = vectors[np.linalg.norm(vectors, axis=1) > 0]
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    # a canonical sign: the first clearly nonzero component positive
    first = np.argmax(np.abs(v) > 1e-6, axis=1)
    v = v * np.sign(v[np.arange(len(v)), first])[:, None]
    out = []
    for d in v:
        if not out or np.min(np.linalg.norm(np.asarray(out) - d, axis=1)) > tol:
            out.append(d)
    return np.asarray(out).reshape(-1, 3)


def box_overlaps_polytope(c, R, h, poly: ConvexPolytope, *, tol=0.0, chunk=1 << 16):
    """``(n,)`` bool: whether each box ``(c (n, 3), R (n, 3, 3), h (n, 3) or (3,))`` overlaps the
    convex polytope (in the same frame).

    Boxes whose centre lies inside the polytope overlap it, and boxes whose bounding sphere lies
    beyond one of its face planes do not; the separating-axis test decides the rest. One jitted
    float64 XLA pass per chunk of ``chunk`` boxes (padded to a power of two, so a few
    compilations serve every call) on the default device: the grasp sampler tests ~1e5 boxes
    per round, and NumPy's temporaries made that most of its time.
    """
    c, R = np.asarray(c, dtype=float).reshape(-1, 3), np.asarray(R, dtype=float).reshape(-1, 3, 3)
    h = np.ascontiguousarray(np.broadcast_to(np.asarray(h, dtype=float), c.shape))
    n = len(c)
    out = np.zeros(n, dtype=bool)
    if n == 0:
        return out
    size = min(int(chunk), 1 << max(0, n - 1).bit_length())
    polytope = (
        poly.normals,
        poly.normal_lo,
        poly.normal_hi,
        poly.vertices,
        poly.edges,
        poly._edge_cross_vertex,
    )
    with jax.enable_x64(True):
        for lo in range(0, n, size):
            hi = min(lo + size, n)
            k = np.minimum(np.arange(lo, lo + size), hi - 1)  # padded by repeating the last box
            out[lo:hi] = np.asarray(_box_polytope_jit(c[k], R[k], h[k], *polytope, float(tol)))[
                : hi - lo
            ]
    return out


@jax.jit
def _box_polytope_jit(
    c, R, h, normals, normal_lo, normal_hi, vertices, edges, edge_cross_vertex, tol
):
    # The polytope is the intersection of its face slabs [lo, hi] (each outward face's plane is
    # its slab's far side), so the largest slab excess bounds the centre's distance from below.
    centre = c @ normals.T  # (n, F)
    excess = jnp.max(jnp.maximum(centre - normal_hi, normal_lo - centre), axis=1)
    inside = excess < 0.0
    near = excess <= jnp.linalg.norm(h, axis=1) + tol
    b = jnp.swapaxes(R, 1, 2)  # (n, 3, 3): row j is box axis b_j
    # the polytope's face normals: fixed intervals, the box's radius varies
    radius = jnp.einsum("njf,nj->nf", jnp.abs(b @ normals.T), h)  # sum_j h_j |b_j . f|
    separated = jnp.any(
        (centre - radius > normal_hi + tol) | (centre + radius < normal_lo - tol), axis=1
    )
    # the box's face normals b_j: project the vertices
    proj = b @ vertices.T  # (n, 3, V)
    centre_b = jnp.einsum("nji,ni->nj", b, c)
    separated |= jnp.any(
        (centre_b - h > proj.max(axis=2) + tol) | (centre_b + h < proj.min(axis=2) - tol), axis=1
    )
    if edges.shape[0]:
        # axes b_j x e_k, unnormalized (|b_j x e_k| = sin of their angle; 0 when parallel, and
        # then every projection below is 0 and the axis separates nothing)
        proj = jnp.einsum("nji,kvi->njkv", b, edge_cross_vertex)  # b_j . (e_k x v)
        lo, hi = proj.min(axis=3), proj.max(axis=3)  # (n, 3, E)
        centre_e = jnp.einsum(
            "nji,nki->njk", b, jnp.cross(edges[None, :, :], c[:, None, :])
        )  # c . (b_j x e_k)
        cos = b @ edges.T  # (n, 3, E): b_m . e_k
        dots = jnp.abs(cos)
        radius = jnp.stack(
            [
                h[:, (j + 1) % 3, None] * dots[:, (j + 2) % 3]
                + h[:, (j + 2) % 3, None] * dots[:, (j + 1) % 3]
                for j in range(3)
            ],
            axis=1,
        )
        length = jnp.sqrt(jnp.maximum(0.0, 1.0 - cos**2))
        separated |= jnp.any(
            (centre_e - radius > hi + tol * length) | (centre_e + radius < lo - tol * length),
            axis=(1, 2),
        )
    return inside | (near & ~separated)
