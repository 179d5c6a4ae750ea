"""Gripper model, antipodal sampling, dual-arm configurations and their limits (jaxforce.grasps)."""

import itertools
import math

import numpy as np
import pytest
import trimesh

from jaxforce import grasps as G
from jaxforce import kinematics as K
from jaxforce.contacts import generators_per_contact
from jaxforce.objects import Object

SURFACE_TOL = 1e-7  # m, contacts on the mesh surface
TORQUE_TOL = 1e-4  # N m per unit coefficient, virtual work by finite differences vs J^T


@pytest.fixture(scope="module")
def board():
    return Object.board()


@pytest.fixture(scope="module")
def gripper():
    return G.Gripper()


@pytest.fixture(scope="module")
def board_grasps(board, gripper):
    return G.sample_grasps(board, gripper, 40, seed=0)


@pytest.fixture(scope="module")
def board_reach(board, board_grasps, tmp_path_factory):
    robot = K.default_robot()
    poses = K.default_object_poses(board, 2)
    reach = K.reachability(
        robot, poses, board_grasps, cache_dir=tmp_path_factory.mktemp("reach"), progress=False
    )
    return robot, reach


def test_torsion_coefficient_matches_pad_integral(gripper):
    # uniform pressure on a disk spinning about its centre: friction moment / normal force
    r, mu = gripper.pad_radius, gripper.mu
    rho = (np.arange(20000) + 0.5) / 20000 * r
    moment = np.sum(mu / (np.pi * r**2) * 2 * np.pi * rho * rho * (r / 20000))
    assert gripper.torsion() == pytest.approx(moment, rel=1e-6)
    assert gripper.torsion() == pytest.approx(2 / 3 * 0.5 * 0.01)


@pytest.mark.parametrize(
    "make",
    [
        lambda: Object.board(),
        lambda: Object.box((0.05, 0.06, 0.2), density=600),
        lambda: Object.cylinder(0.03, 0.15, density=600),
    ],
    ids=["board", "box", "cylinder"],
)
def test_sampled_grasps_are_antipodal(make, gripper):
    obj = make()
    grasps = G.sample_grasps(obj, gripper, 30, seed=3)
    assert len(grasps) == 30
    p, n, T = grasps.points, grasps.normals, grasps.poses
    width = np.linalg.norm(p[:, 1] - p[:, 0], axis=1)
    np.testing.assert_allclose(grasps.widths, width, atol=1e-12)
    assert np.all(width <= gripper.max_opening) and np.all(width > 0)
    axis = (p[:, 1] - p[:, 0]) / width[:, None]
    cos_cone = math.cos(math.atan(gripper.mu))
    assert np.all(np.einsum("ij,ij->i", n[:, 0], axis) >= cos_cone - 1e-9)
    assert np.all(np.einsum("ij,ij->i", n[:, 1], -axis) >= cos_cone - 1e-9)
    # contacts lie on the surface and the normals are the faces' inward normals there
    closest, dist, tri = trimesh.proximity.closest_point(obj.mesh, p.reshape(-1, 3))
    assert dist.max() <= SURFACE_TOL
    inward = -obj.mesh.face_normals[tri].reshape(-1, 2, 3)
    # on a cylinder's facets the nearest face can be a neighbour sharing the same point; allow
    # the facet angle
    assert np.all(np.einsum("gci,gci->gc", inward, n) >= math.cos(2 * math.pi / 48) - 1e-9)
    # gripper frames follow the convention
    np.testing.assert_allclose(T[:, :3, 0], axis, atol=1e-9)
    np.testing.assert_allclose(T[:, :3, 3], p.mean(axis=1), atol=1e-12)
    np.testing.assert_allclose(
        np.einsum("gji,gjk->gik", T[:, :3, :3], T[:, :3, :3]),
        np.broadcast_to(np.eye(3), (30, 3, 3)),
        atol=1e-9,
    )
    assert np.allclose(np.linalg.det(T[:, :3, :3]), 1.0)


def _box_samples(extents, pose, n=5):
    """Points on a grid filling a box (strictly inside it)."""
    u = (np.arange(n) + 0.5) / n - 0.5
    grid = np.stack(np.meshgrid(u, u, u, indexing="ij"), -1).reshape(-1, 3) * extents
    return grid @ pose[:3, :3].T + pose[:3, 3]


def _penetrates(obj, gripper, pose, width):
    pts = np.concatenate([_box_samples(e, pose @ local) for e, local in gripper.boxes(width)])
    return bool(trimesh.Trimesh.contains(obj.mesh, pts).any())  # trimesh's own ray test


@pytest.mark.parametrize("name", ["board", "cylinder"])
def test_no_sampled_gripper_penetrates(name, gripper):
    obj = Object.board() if name == "board" else Object.cylinder(0.03, 0.15, density=600)
    grasps = G.sample_grasps(obj, gripper, 30, seed=1)
    assert not G.gripper_in_collision(obj, gripper, grasps).any()
    for T, w in zip(grasps.poses, grasps.widths):
        assert not _penetrates(obj, gripper, T, w)
    # the check can fail: push each gripper 5 cm further along its approach, into the object
    pushed = grasps.poses.copy()
    pushed[:, :3, 3] += 0.05 * pushed[:, :3, 2]
    moved = G.Grasps(pushed, grasps.points, grasps.normals, grasps.widths)
    hits = G.gripper_in_collision(obj, gripper, moved)
    ref = np.array([_penetrates(obj, gripper, T, w) for T, w in zip(pushed, grasps.widths)])
    assert ref.all() and hits.all()


def test_contains_matches_trimesh():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.2, 0.2, size=(3000, 3))
    for mesh in (trimesh.creation.torus(0.1, 0.04), trimesh.creation.box((0.3, 0.1, 0.05))):
        np.testing.assert_array_equal(G._contains(mesh, pts), mesh.contains(pts))


def test_rays_leave_a_non_convex_mesh_where_its_wall_ends():
    # An annulus 2 cm high with 3 cm walls: a ray along the inward normal of any face leaves
    # through the opposite face, 2 cm away (top, bottom) or about 3 cm (side walls; the walls
    # are 32-gons, so chords differ from 3 cm by up to ~3e-4 m). trimesh's own first hit is
    # often the starting face itself (distance 0).
    mesh = trimesh.creation.annulus(r_min=0.03, r_max=0.06, height=0.02)
    assert not mesh.is_convex
    p0, face = G._sample_surface(mesh, 3000, np.random.default_rng(0))
    hit, p1, n1, thickness = G._exit_points(mesh, p0, -mesh.face_normals[face])
    assert hit.all()
    caps = np.abs(mesh.face_normals[face, 2]) > 0.5
    np.testing.assert_allclose(thickness[caps], 0.02, atol=1e-6)
    np.testing.assert_allclose(thickness[~caps], 0.03, atol=5e-4)
    assert (~caps).sum() > 500  # the side walls were sampled
    # on the caps the exit face's inward normal points back along the ray: the start face's
    # outward normal
    np.testing.assert_allclose(n1[caps], mesh.face_normals[face][caps], atol=1e-9)


def test_board_grasps_cover_all_edges(board, board_grasps):
    c = board_grasps.poses[:, :3, 3]
    x, y = board.mesh.extents[:2] / 2
    near = 0.04
    for mask in (c[:, 0] > x - near, c[:, 0] < -x + near, c[:, 1] > y - near, c[:, 1] < -y + near):
        assert mask.sum() >= 5
    # each edge is covered along its length, not at one spot
    top = c[c[:, 1] > y - near]
    assert np.ptp(top[:, 0]) > x


def test_sampling_is_deterministic(board, gripper):
    a = G.sample_grasps(board, gripper, 10, seed=5)
    b = G.sample_grasps(board, gripper, 10, seed=5)
    c = G.sample_grasps(board, gripper, 10, seed=6)
    np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.array_equal(a.poses, c.poses)


def test_sampling_errors(gripper):
    cube = Object.box((0.2, 0.2, 0.2), density=600)
    with pytest.raises(
        ValueError, match=r"thinnest section .* is 0\.2 m, the gripper opens 0\.08 m"
    ):
        G.sample_grasps(cube, gripper, 10)
    with pytest.raises(ValueError, match="n_grasps"):
        G.sample_grasps(Object.board(), gripper, 0)
    with pytest.raises(ValueError, match="mu"):
        G.Gripper(mu=0.0)
    with pytest.raises(ValueError, match="mu"):
        G.Gripper(mu=-0.5)
    with pytest.raises(ValueError, match="palm_size"):
        G.Gripper(palm_size=(0.1, 0.1))


def _all_reachable(poses, n_grasps):
    n_poses = len(poses)
    z = np.zeros((n_poses, n_grasps, 7))
    return K.Reachability(
        object_poses=poses,
        reachable_left=np.ones((n_poses, n_grasps), bool),
        reachable_right=np.ones((n_poses, n_grasps), bool),
        q_left=z,
        q_right=z,
        jacobian_left=np.zeros((n_poses, n_grasps, 6, 7)),
        jacobian_right=np.zeros((n_poses, n_grasps, 6, 7)),
        flipped_left=np.zeros((n_poses, n_grasps), bool),
        flipped_right=np.zeros((n_poses, n_grasps), bool),
        tau_max_left=np.full(7, 87.0),
        tau_max_right=np.full(7, 87.0),
    )


def test_colliding_gripper_pairs_are_excluded(board, gripper, board_grasps):
    grasps = board_grasps.subset(np.arange(16))
    # a constructed colliding pair: grasp 0 again, shifted 1 cm along its edge (fingers overlap)
    shifted = grasps.poses[0].copy()
    shifted[:3, 3] += 0.01 * shifted[:3, 1]
    grasps = G.Grasps(
        np.concatenate([grasps.poses, shifted[None]]),
        np.concatenate([grasps.points, grasps.points[:1] + 0.01 * shifted[:3, 1]]),
        grasps.normals[np.r_[np.arange(16), 0]],
        grasps.widths[np.r_[np.arange(16), 0]],
    )
    poses = K.default_object_poses(board, 1)
    reach = _all_reachable(poses, len(grasps))
    cfg = G.dual_arm_configurations(board, gripper, grasps, reach)
    got = set(zip(cfg.left.tolist(), cfg.right.tolist()))
    world = poses[0] @ grasps.poses
    expected = {
        (a, b)
        for a, b in itertools.permutations(range(len(grasps)), 2)
        if not G.grippers_collide(gripper, world[a], grasps.widths[a], world[b], grasps.widths[b])
    }
    assert got == expected
    assert (0, 16) not in got and (16, 0) not in got
    assert len(got) < len(grasps) * (len(grasps) - 1)  # the test excluded something
    assert all(a != b for a, b in got)
    with_same = G.dual_arm_configurations(board, gripper, grasps, reach, distinct=False)
    assert len(with_same) == len(cfg)  # a grasp always collides with itself


def test_dual_arm_configurations_need_both_arms(board, gripper, board_grasps, board_reach):
    robot, reach = board_reach
    cfg = G.dual_arm_configurations(board, gripper, board_grasps, reach)
    assert len(cfg) > 0
    assert np.all(reach.reachable_left[cfg.pose_index, cfg.left])
    assert np.all(reach.reachable_right[cfg.pose_index, cfg.right])
    assert np.all(cfg.left != cfg.right)


def test_joint_torque_limits_match_virtual_work(board, gripper, board_grasps, board_reach):
    """H's rows against the joint torques that hold each contact force, by finite-difference FK."""
    robot, reach = board_reach
    cfg = G.dual_arm_configurations(board, gripper, board_grasps, reach)
    pick = cfg.left.shape[0] // 2
    one = G.Configurations(
        cfg.pose_index[pick : pick + 1], cfg.left[pick : pick + 1], cfg.right[pick : pick + 1]
    )
    edges = 4
    cs = one.contact_set(gripper, board_grasps, reach, edges=edges, soft=True)
    K_ = generators_per_contact(edges, True)
    H, h = cs.limits
    assert H.shape == (1, 28, 4 * K_) and h.shape == (1, 28)
    np.testing.assert_array_equal(
        h[0], np.concatenate([robot.tau_max_left, robot.tau_max_right] * 2)
    )
    np.testing.assert_array_equal(H[0, 14:], -H[0, :14])
    assert np.all(H[0, :7, 2 * K_ :] == 0) and np.all(H[0, 7:14, : 2 * K_] == 0)
    np.testing.assert_array_equal(
        cs.points[0],
        np.concatenate([board_grasps.points[one.left[0]], board_grasps.points[one.right[0]]]),
    )
    assert cs.torsion[0, 0] == pytest.approx(gripper.torsion())

    p = one.pose_index[0]
    T_obj = reach.object_poses[p]
    eps = 1e-3
    for arm, g, rows, cols in (
        ("left", one.left[0], slice(0, 7), slice(0, 2 * K_)),
        ("right", one.right[0], slice(7, 14), slice(2 * K_, 4 * K_)),
    ):
        q = getattr(reach, f"q_{arm}")[p, g]
        T0 = robot.forward_kinematics(arm, q)
        A = H[0, rows, cols]
        # generator directions and spins, in the world
        R = T_obj[:3, :3]
        pts_w = board_grasps.points[g] @ R.T + T_obj[:3, 3]
        n_w = board_grasps.normals[g] @ R.T
        for c in range(2):
            from jaxforce.contacts import tangent_basis

            t1, t2 = (np.asarray(v) for v in tangent_basis(board_grasps.normals[g][c]))
            for k in range(K_):
                if k < edges:
                    phi = 2 * np.pi * k / edges
                    d = board_grasps.normals[g][c] + gripper.mu * (
                        np.cos(phi) * t1 + np.sin(phi) * t2
                    )
                    force, moment = R @ d, np.zeros(3)
                else:
                    sign = 1 if k == edges else -1
                    force, moment = n_w[c], sign * gripper.torsion() * n_w[c]
                # virtual work: the motors must supply tau_j = dW/dq_j of the finger's wrench
                # moving with the gripper
                tau = np.zeros(7)
                for j in range(7):
                    qp, qm = q.copy(), q.copy()
                    qp[j] += eps
                    qm[j] -= eps
                    Tp, Tm = robot.forward_kinematics(arm, qp), robot.forward_kinematics(arm, qm)
                    # the rigid motion of the gripper, which carries the contact along
                    Mp, Mm = Tp @ np.linalg.inv(T0), Tm @ np.linalg.inv(T0)
                    xp = Mp[:3, :3] @ pts_w[c] + Mp[:3, 3]
                    xm = Mm[:3, :3] @ pts_w[c] + Mm[:3, 3]
                    W = (Mp[:3, :3] - Mm[:3, :3]) / (2 * eps)
                    omega = 0.5 * np.array(
                        [W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]]
                    )
                    tau[j] = force @ (xp - xm) / (2 * eps) + moment @ omega
                np.testing.assert_allclose(A[:, c * K_ + k], tau, atol=TORQUE_TOL)


def test_single_arm_contact_set(gripper, board, board_grasps, board_reach):
    robot, reach = board_reach
    p, g = np.nonzero(reach.reachable_right)
    cs = G.single_arm_contact_set(
        gripper, board_grasps, reach, p[:3], g[:3], arm="right", edges=8, soft=False
    )
    assert cs.points.shape == (3, 2, 3)
    assert cs.torsion is None
    H, h = cs.limits
    assert H.shape == (3, 14, 16) and h.shape == (3, 14)
    full = G.joint_torque_map(
        gripper, board_grasps, reach, p[:3], g[:3], "right", edges=8, soft=False
    )
    np.testing.assert_array_equal(H[:, :7], full)
    unreachable = np.argwhere(~reach.reachable_left)
    if len(unreachable):
        with pytest.raises(ValueError, match="does not reach"):
            G.single_arm_contact_set(
                gripper, board_grasps, reach, unreachable[:1, 0], unreachable[:1, 1], arm="left"
            )
    with pytest.raises(ValueError, match="arm"):
        G.single_arm_contact_set(gripper, board_grasps, reach, p[:1], g[:1], arm="middle")
