"""The physical model: objects, contact generators and force models (the README's model section)."""

import numpy as np
import pytest
import trimesh

from jaxforce.contacts import ContactSet, contact_generators, outer_pyramid_mu, tangent_basis
from jaxforce.objects import Object, gravity_wrench, rotation_matrix
from jaxforce.operations import (
    Operations,
    circular_cut,
    drilling,
    operation_wrenches,
    operations_on_face,
    primitive_forces,
    puncturing,
)

TOL = 1e-12


def random_units(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_tangent_basis_rule_and_orthonormality():
    rng = np.random.default_rng(0)
    n = random_units(rng, 200)
    t1, t2 = (np.asarray(t) for t in tangent_basis(n))
    frame = np.stack([t1, t2, n], axis=-1)
    assert np.allclose(np.einsum("nji,njk->nik", frame, frame), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(frame), 1.0)  # right-handed: t1 x t2 = n
    # The rule: e is the axis of smallest |n_i|, first on ties.
    t1_z, _ = tangent_basis(np.array([[0.0, 0.0, 1.0]]))
    assert np.allclose(np.asarray(t1_z), [[0.0, 1.0, 0.0]])  # z x x


def test_generator_columns_match_design_formula():
    rng = np.random.default_rng(1)
    p, n = rng.normal(size=(3, 3)), random_units(rng, 3)
    mu, gamma, k = 0.4, 0.01, 8
    G = np.asarray(contact_generators(p, n, mu, edges=k, torsion=gamma))
    assert G.shape == (3, k + 2, 6)
    t1, t2 = (np.asarray(t) for t in tangent_basis(n))
    for c in range(3):
        for j in range(k):
            d = n[c] + mu * (np.cos(2 * np.pi * j / k) * t1[c] + np.sin(2 * np.pi * j / k) * t2[c])
            assert np.allclose(G[c, j], np.r_[d, np.cross(p[c], d)], atol=TOL)
        assert np.allclose(G[c, k], np.r_[n[c], np.cross(p[c], n[c]) + gamma * n[c]], atol=TOL)
        assert np.allclose(G[c, k + 1], np.r_[n[c], np.cross(p[c], n[c]) - gamma * n[c]], atol=TOL)
    # Unit normal component: the normal force is the sum of coefficients.
    assert np.allclose(np.einsum("ckj,cj->ck", G[..., :3], n), 1.0)
    assert np.asarray(contact_generators(p, n, mu, edges=k)).shape == (3, k, 6)


def test_outer_pyramid_contains_cone():
    # The circumscribed pyramid's face midpoints touch the cone: mu_out cos(pi/k) = mu.
    assert np.isclose(outer_pyramid_mu(0.5, 8) * np.cos(np.pi / 8), 0.5)


def test_contact_set_rejects_bad_input():
    p, n = np.zeros((1, 2, 3)), np.array([[[1.0, 0, 0], [-1.0, 0, 0]]])
    ContactSet.create(p, n, mu=0.5, fmax=70.0)
    with pytest.raises(ValueError, match="mu must be > 0"):
        ContactSet.create(p, n, mu=0.0, fmax=70.0)
    with pytest.raises(ValueError, match="fmax must be > 0"):
        ContactSet.create(p, n, mu=0.5, fmax=-1.0)
    with pytest.raises(ValueError, match="NaN"):
        ContactSet.create(np.full((1, 2, 3), np.nan), n, mu=0.5, fmax=70.0)
    with pytest.raises(ValueError, match="not unit length"):
        ContactSet.create(p, 2 * n, mu=0.5, fmax=70.0)
    with pytest.raises(ValueError, match="empty contact set"):
        ContactSet.create(np.zeros((0, 2, 3)), np.zeros((0, 2, 3)), mu=0.5, fmax=70.0)


def test_objects_mass_com_and_errors():
    board = Object.board()
    assert np.isclose(board.mass, 0.4 * 0.3 * 0.02 * 600.0)
    assert np.allclose(board.com, 0.0, atol=1e-12)
    cyl = Object.cylinder(0.05, 0.2, mass=2.0)
    assert cyl.mass == 2.0
    with pytest.raises(ValueError, match="mass must be finite and > 0"):
        Object.box([0.1, 0.1, 0.1], mass=0.0)
    with pytest.raises(ValueError, match="density must be finite and > 0"):
        Object.box([0.1, 0.1, 0.1], density=-3.0)
    with pytest.raises(ValueError, match="extents"):
        Object.box([0.1, 0.0, 0.1], mass=1.0)
    open_mesh = trimesh.creation.box([0.1, 0.1, 0.1])
    sides = (open_mesh.face_normals[:, 0] > 0.5) | (open_mesh.face_normals[:, 1] > 0.5)
    open_mesh.faces = open_mesh.faces[~sides]  # two sides: a hole larger than repair fills
    with pytest.raises(ValueError, match="not watertight"):
        Object.from_mesh(open_mesh, mass=1.0)
    flat = trimesh.Trimesh(
        vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]],
        faces=[[0, 1, 2], [1, 3, 2], [0, 2, 1], [1, 2, 3]],
        process=False,
    )
    with pytest.raises(ValueError, match="(zero|not watertight)"):
        Object.from_mesh(flat, mass=1.0)
    bad = trimesh.creation.box([0.1, 0.1, 0.1])
    bad.vertices[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        Object.from_mesh(bad, mass=1.0)
    with pytest.raises(ValueError, match="does not exist"):
        Object.from_file("/nonexistent/part.stl", mass=1.0)


def test_gravity_wrench_rotates_into_object_frame():
    R = rotation_matrix([1, 0, 0], np.pi / 2)  # object x-axis roll by 90 deg
    w = gravity_wrench(2.0, R)
    assert np.allclose(w, [0, -2 * 9.81, 0, 0, 0, 0], atol=1e-12)  # R^T g = (0, -9.81, 0)


def test_primitive_forces_lie_on_cone_with_nominal_magnitude():
    rng = np.random.default_rng(2)
    f = 30 * random_units(rng, 5)
    theta = np.deg2rad([10, 20, 30, 40, 5])
    prims = primitive_forces(f, theta, 6)
    assert np.allclose(np.linalg.norm(prims, axis=-1), 30.0)
    cos_angle = np.einsum("nkj,nj->nk", prims, f) / 900.0
    assert np.allclose(cos_angle, np.cos(theta)[:, None])
    # Evenly spread about the axis: the primitives average back to cos(theta) * f.
    assert np.allclose(prims.mean(axis=1), np.cos(theta)[:, None] * f, atol=1e-9)


def test_operation_wrenches_torques_about_com():
    ops = drilling([[0.1, 0.0, 0.01]], [0, 0, -1], thrust=40.0, torque=0.5)
    w = operation_wrenches(ops, com=np.zeros(3), model="ideal")
    assert w.shape == (1, 1, 6)
    f = np.array([0, 0, -40.0])
    assert np.allclose(
        w[0, 0], np.r_[f, np.cross([0.1, 0, 0.01], f) + 0.5 * np.array([0, 0, -1.0])]
    )
    wc = operation_wrenches(ops, com=np.zeros(3), model="conic", n_primitives=4)
    assert wc.shape == (1, 5, 6) and np.allclose(wc[:, 0], w[:, 0])
    # The drilling torque follows the deviated axis.
    for j in range(1, 5):
        axis = wc[0, j, :3] / 40.0
        assert np.allclose(wc[0, j, 3:], np.cross([0.1, 0, 0.01], wc[0, j, :3]) + 0.5 * axis)


def test_circular_cut_geometry():
    ops = circular_cut([0, 0, 0.01], 0.08, n_forces=20)
    assert len(ops) == 20
    assert np.allclose(np.linalg.norm(ops.points[:, :2], axis=1), 0.08)
    # Tangential cut component is perpendicular to the radius; press is into the board (-z).
    tangential = ops.forces.copy()
    tangential[:, 2] = 0
    assert np.allclose(np.einsum("ij,ij->i", tangential[:, :2], ops.points[:, :2]), 0, atol=1e-12)
    assert np.allclose(ops.forces[:, 2], -10.0)
    assert np.allclose(np.linalg.norm(tangential, axis=1), 20.0)


def test_operations_on_face_spread_and_errors():
    board = Object.board()
    ops = operations_on_face(board.mesh, "puncture", 20, seed=0)
    assert len(ops) == 20 and np.allclose(ops.points[:, 2], 0.01)
    assert np.all(np.abs(ops.points[:, 0]) <= 0.2 - 0.02 + 1e-9)
    pairwise = np.linalg.norm(ops.points[:, None] - ops.points[None], axis=-1) + np.eye(20)
    assert pairwise.min() > 0.03  # spread out, not clumped
    assert (
        operations_on_face(board.mesh, "puncture", 20, seed=0).points.tolist()
        == ops.points.tolist()
    )
    with pytest.raises(ValueError, match="no face"):
        operations_on_face(board.mesh, "drill", 3, face_normal=(1, 1, 0))


def test_operations_reject_bad_input():
    with pytest.raises(ValueError, match="NaN"):
        puncturing([[np.nan, 0, 0]], [0, 0, -1])
    with pytest.raises(ValueError, match="unknown operation kind"):
        Operations(("saw",), np.zeros((1, 3)), np.ones((1, 3)), np.zeros(1), np.zeros(1))
    with pytest.raises(ValueError, match="zero force"):
        Operations(("cut",), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1), np.zeros(1))
    with pytest.raises(ValueError, match="non-zero"):
        drilling([[0, 0, 0]], [0, 0, 0])
    with pytest.raises(ValueError, match="force model"):
        operation_wrenches(puncturing([[0, 0, 0]], [0, 0, -1]), np.zeros(3), model="cone")
