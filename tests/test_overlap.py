"""The vectorized separating-axis tests (jaxforce.overlap) against fcl, box by box."""

from __future__ import annotations

import fcl
import numpy as np
import pytest
import trimesh

from jaxforce import grasps as G
from jaxforce.overlap import ConvexPolytope, box_overlaps_polytope, boxes_overlap


def random_boxes(rng, n, spread=0.1):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    R = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        1,
    )
    return rng.normal(scale=spread, size=(n, 3)), R, rng.uniform(0.005, 0.1, size=(n, 3))


def fcl_box(c, R, h):
    return fcl.CollisionObject(fcl.Box(*(2 * h)), fcl.Transform(R, c))


def test_boxes_overlap_equals_fcl():
    rng = np.random.default_rng(0)
    ca, Ra, ha = random_boxes(rng, 3000)
    cb, Rb, hb = random_boxes(rng, 3000)
    Rb[:500] = Ra[:500]  # parallel edges: the degenerate cross-product axes
    Rb[500:700] = np.eye(3)
    Ra[500:700] = np.eye(3)
    got = boxes_overlap(ca, Ra, ha, cb, Rb, hb)
    ref = np.array(
        [
            fcl.collide(
                fcl_box(ca[i], Ra[i], ha[i]),
                fcl_box(cb[i], Rb[i], hb[i]),
                fcl.CollisionRequest(),
                fcl.CollisionResult(),
            )
            > 0
            for i in range(len(ca))
        ]
    )
    assert 0.1 < ref.mean() < 0.9  # both outcomes well represented
    assert np.array_equal(got, ref)


@pytest.mark.parametrize(
    "mesh",
    [
        trimesh.creation.box((0.4, 0.3, 0.02)),
        trimesh.convex.convex_hull(np.random.default_rng(1).normal(size=(30, 3)) * 0.1),
        trimesh.creation.cylinder(0.05, 0.1, sections=12),
    ],
    ids=["board", "hull", "cylinder"],
)
def test_box_overlaps_polytope_equals_fcl(mesh):
    """fcl tests surfaces against a mesh, so a box wholly inside counts only through its centre."""
    rng = np.random.default_rng(2)
    c, R, h = random_boxes(rng, 3000)
    bvh = fcl.BVHModel()
    bvh.beginModel(len(mesh.vertices), len(mesh.faces))
    bvh.addSubModel(np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces, dtype=np.int32))
    bvh.endModel()
    solid = fcl.CollisionObject(bvh, fcl.Transform())
    ref = np.array(
        [
            fcl.collide(
                fcl_box(c[i], R[i], h[i]), solid, fcl.CollisionRequest(), fcl.CollisionResult()
            )
            > 0
            for i in range(len(c))
        ]
    ) | mesh.contains(c)
    assert 0.1 < ref.mean() < 0.95
    assert np.array_equal(box_overlaps_polytope(c, R, h, ConvexPolytope(mesh)), ref)


def test_convex_ray_exits_equal_trimesh_rays():
    mesh = trimesh.convex.convex_hull(np.random.default_rng(3).normal(size=(40, 3)))
    rng = np.random.default_rng(4)
    p0, face = trimesh.sample.sample_surface(mesh, 500, seed=rng)
    dirs = -mesh.face_normals[face] + 0.3 * rng.normal(size=(500, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    # 1e-3 inside: trimesh can report the ray's own start face as its first hit at 1e-6
    origins = p0 + 1e-3 * dirs
    tri, ray, loc = G._convex_exits(mesh, origins, dirs)
    tri_ref, ray_ref, loc_ref = mesh.ray.intersects_id(
        origins, dirs, multiple_hits=False, return_locations=True
    )
    order = np.argsort(ray_ref)
    assert np.array_equal(ray, ray_ref[order])
    np.testing.assert_allclose(loc, loc_ref[order], atol=1e-9)
    # the face can differ only between coplanar triangles: compare normals
    np.testing.assert_allclose(mesh.face_normals[tri], mesh.face_normals[tri_ref[order]], atol=1e-9)
