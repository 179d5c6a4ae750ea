"""Robot loading, IK reachability, Jacobians and the disk cache (jaxforce.kinematics)."""

import math

import numpy as np
import pytest

from jaxforce import kinematics as K
from jaxforce.grasps import Gripper, sample_grasps
from jaxforce.objects import Object

FK_TOL = 1e-6  # URDF vs hand-written DH: pytorch-kinematics parses the URDF origins in float32
JAC_TOL = 1e-4  # central differences, step 1e-3: truncation ~1e-6, FK rotation noise ~1e-8 / step


@pytest.fixture(scope="module")
def robot():
    return K.default_robot()


@pytest.fixture(scope="module")
def board_scene(robot, tmp_path_factory):
    obj = Object.board()
    grasps = sample_grasps(obj, Gripper(), 24, seed=1)
    poses = K.default_object_poses(obj, 2)
    cache = tmp_path_factory.mktemp("cache")
    reach = K.reachability(robot, poses, grasps, cache_dir=cache, progress=False)
    return obj, grasps, poses, reach, cache


def _dh_panda(q, base_y, base=None):
    """Panda FK from Franka's published modified-DH table (Craig), independent of the URDF.

    ``base``: (4, 4) pose of the arm's base, default upright at (0, base_y, 0.8)."""
    a = [0, 0, 0, 0.0825, -0.0825, 0, 0.088]
    d = [0.333, 0, 0.316, 0, 0.384, 0, 0]
    alpha = [0, -math.pi / 2, math.pi / 2, math.pi / 2, -math.pi / 2, math.pi / 2, math.pi / 2]

    def rot_x(t):
        c, s = math.cos(t), math.sin(t)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])

    def rot_z(t):
        c, s = math.cos(t), math.sin(t)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def trans(x, y, z):
        T = np.eye(4)
        T[:3, 3] = (x, y, z)
        return T

    T = trans(0, base_y, 0.8) if base is None else base
    for i in range(7):
        T = T @ rot_x(alpha[i]) @ trans(a[i], 0, 0) @ rot_z(q[i]) @ trans(0, 0, d[i])
    # flange, hand (-45 deg), TCP 0.1034 m, then the grasp convention's +90 deg (x = closing axis)
    return T @ trans(0, 0, 0.107) @ rot_z(-math.pi / 4) @ trans(0, 0, 0.1034) @ rot_z(math.pi / 2)


def test_urdf_matches_published_panda_dh(robot):
    rng = np.random.default_rng(0)
    assert robot.n_dof == 7
    np.testing.assert_array_equal(robot.tau_max_left, [87, 87, 87, 87, 12, 12, 12])
    np.testing.assert_array_equal(robot.tau_max_right, [87, 87, 87, 87, 12, 12, 12])
    for arm, y in (("left", 0.3), ("right", -0.3)):
        _, low, high, _ = robot.arm(arm)
        np.testing.assert_allclose(
            low, [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973], atol=1e-6)
        np.testing.assert_allclose(
            high, [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973], atol=1e-6)
        q = rng.uniform(low, high, size=(5, 7))
        fk = robot.forward_kinematics(arm, q)
        for qi, T in zip(q, fk):
            np.testing.assert_allclose(T, _dh_panda(qi, y), atol=FK_TOL)


@pytest.fixture(scope="module")
def station_urdf(robot, tmp_path_factory):
    return robot.write_urdf(tmp_path_factory.mktemp("robot") / "station.urdf")


def test_station_names_bases_and_written_urdf(robot, station_urdf):
    arm = [f"panda_joint{i}" for i in range(1, 8)]
    assert robot.joint_names == tuple(f"left_{j}" for j in arm) + tuple(f"right_{j}" for j in arm)
    assert robot.finger_joint_names == tuple(f"{s}_panda_finger_joint{i}" for s in ("left", "right")
                                             for i in (1, 2))
    for arm_name, y in (("left", 0.3), ("right", -0.3)):
        expected = np.eye(4)
        expected[:3, 3] = (0, y, 0.8)
        np.testing.assert_allclose(robot.base_pose(arm_name), expected, atol=1e-12)
    assert ("left_panda_link0", "left_panda_link1") in robot.disabled_collision_pairs
    assert ("right_panda_hand", "right_panda_leftfinger") in robot.disabled_collision_pairs
    assert not any(a.startswith("left") != b.startswith("left")
                   for a, b in robot.disabled_collision_pairs)
    # the written file loads alone: absolute mesh paths, the same kinematics
    text = station_urdf.read_text()
    assert text.count("<mesh") == 18 and "package://" not in text
    import xml.etree.ElementTree as ET

    for mesh in ET.fromstring(text).iter("mesh"):
        assert K.Path(mesh.get("filename")).is_absolute()
        assert K.Path(mesh.get("filename")).is_file()
    loaded = K.load_robot(station_urdf, "left_gripper", "right_gripper")
    q = np.random.default_rng(5).uniform(robot.q_low_left, robot.q_high_left, size=(4, 7))
    np.testing.assert_allclose(loaded.forward_kinematics("right", q),
                               robot.forward_kinematics("right", q), atol=1e-12)


def test_base_poses_move_the_arms():
    from jaxforce.objects import make_pose, rotation_matrix
    from jaxforce.tasks import task_from_dict

    d = {"object": {"extents": [0.4, 0.3, 0.02]},
         "operations": [{"type": "drill", "points": [[0, 0, 0.01]]}],
         "robot": {"left_base_xyz": [0.1, 0.4, 0.7], "left_base_rpy": [0.0, 0.0, 0.5]}}
    robot = task_from_dict(d).load_robot(lazy=False)
    q = np.random.default_rng(6).uniform(robot.q_low_left, robot.q_high_left, size=(3, 7))
    base = make_pose(rotation_matrix((0, 0, 1), 0.5), (0.1, 0.4, 0.7))
    for qi, T in zip(q, robot.forward_kinematics("left", q)):
        np.testing.assert_allclose(T, _dh_panda(qi, None, base), atol=FK_TOL)
    for qi, T in zip(q, robot.forward_kinematics("right", q)):  # the right arm stays put
        np.testing.assert_allclose(T, _dh_panda(qi, -0.3), atol=FK_TOL)
    with pytest.raises(ValueError, match="rpy"):
        K.default_robot(bases={"left": ((0, 0, 0), (0, 0))})
    with pytest.raises(ValueError, match="unknown keys"):
        task_from_dict({**d, "robot": {"left_base": [0, 0, 0]}})
    with pytest.raises(ValueError, match="user URDF places its own"):
        task_from_dict({**d, "robot": {"urdf": "r.urdf", "left_link": "a", "right_link": "b",
                                       "right_base_xyz": [0, 0, 0]}})


def test_load_robot_with_srdf(station_urdf, tmp_path):
    srdf = tmp_path / "r.srdf"
    srdf.write_text('<robot name="r"><disable_collisions link1="left_panda_link7" '
                    'link2="left_panda_link5" reason="Default"/></robot>')
    robot = K.load_robot(station_urdf, "left_gripper", "right_gripper", srdf=srdf, lazy=True)
    assert robot.disabled_collision_pairs == {("left_panda_link5", "left_panda_link7")}
    plain = K.load_robot(station_urdf, "left_gripper", "right_gripper", lazy=True)
    assert plain.disabled_collision_pairs == set()
    with pytest.raises(ValueError, match="SRDF file"):
        K.load_robot(station_urdf, "left_gripper", "right_gripper", srdf=tmp_path / "none.srdf")
    srdf.write_text("<robot")
    with pytest.raises(ValueError, match="could not be parsed"):
        K.load_robot(station_urdf, "left_gripper", "right_gripper", srdf=srdf)


def test_load_robot_errors(tmp_path, station_urdf):
    with pytest.raises(ValueError, match="left_hand_tcp"):
        K.load_robot(station_urdf, "left_hand_tcp", "right_gripper")
    with pytest.raises(ValueError, match="right_tool"):
        K.load_robot(station_urdf, "left_gripper", "right_tool")
    with pytest.raises(ValueError, match="does not exist"):
        K.load_robot(tmp_path / "missing.urdf", "a", "b")
    one_arm = tmp_path / "one_arm.urdf"
    one_arm.write_text(
        '<robot name="r"><link name="base"/><link name="tool"/>'
        '<joint name="j" type="revolute"><parent link="base"/><child link="tool"/>'
        '<axis xyz="0 0 1"/>'
        '<limit lower="-1" upper="1" effort="5" velocity="1"/></joint></robot>'
    )
    with pytest.raises(ValueError, match="right_link 'right_gripper'"):
        K.load_robot(one_arm, "tool", "right_gripper")


def test_lazy_robot_reads_the_urdf_on_first_use(robot, tmp_path, station_urdf):
    lazy = K.default_robot(lazy=True)
    assert "_arms" not in lazy.__dict__
    np.testing.assert_array_equal(lazy.tau_max_left, robot.tau_max_left)
    for arm in ("left", "right"):
        for mine, eager in zip(lazy.arm(arm)[1:], robot.arm(arm)[1:]):
            np.testing.assert_array_equal(mine, eager)
    q = np.linspace(-0.5, 0.5, 7)
    np.testing.assert_array_equal(lazy.forward_kinematics("left", q),
                                  robot.forward_kinematics("left", q))
    # a bad link name is found at the first use, with the same message as an eager load's
    typo = K.load_robot(station_urdf, "left_gripper", "right_tool", root_link="world", lazy=True)
    with pytest.raises(ValueError, match="right_link 'right_tool' is not a link"):
        typo.tau_max_left
    # without a root link the root is read from the XML alone; a broken file is reported at once
    one_arm = tmp_path / "one_arm.urdf"
    one_arm.write_text('<robot name="r"><link name="base"/><link name="tool"/>'
                       '<joint name="j" type="fixed">'
                       '<parent link="base"/><child link="tool"/></joint></robot>')
    assert K.load_robot(one_arm, "tool", "tool", lazy=True).root_link == "base"
    broken = tmp_path / "broken.urdf"
    broken.write_text('<robot name="r"><link name="base">')
    with pytest.raises(ValueError, match="could not be parsed"):
        K.load_robot(broken, "a", "b", lazy=True)


def test_task_load_robot(robot, station_urdf):
    from jaxforce.tasks import default_task

    task = default_task()
    built_in = task.load_robot()
    assert "_arms" not in built_in.__dict__ and built_in.urdf_text == robot.urdf_text
    own = task.replace(robot=str(station_urdf), robot_links=("left_gripper", "right_gripper"))
    mine = own.load_robot()
    assert mine.root_link == "world"  # the root read from the XML matches the built-in robot's
    np.testing.assert_array_equal(mine.q_high_right, robot.q_high_right)
    with pytest.raises(ValueError, match="needs robot_links"):
        own.replace(robot_links=None).load_robot()


def test_cache_hit_needs_no_chains(board_scene):
    obj, grasps, poses, reach, cache = board_scene
    lazy = K.default_robot(lazy=True)
    again = K.reachability(lazy, poses, grasps, cache_dir=cache, progress=False)
    assert "_arms" not in lazy.__dict__  # the URDF was not read: no torch on a plan's cached IK
    for name in K.Reachability._fields:
        np.testing.assert_array_equal(getattr(again, name), getattr(reach, name), err_msg=name)


def test_jacobian_matches_finite_differences(robot):
    rng = np.random.default_rng(2)
    _, low, high, _ = robot.arm("right")
    q = rng.uniform(low + 0.1, high - 0.1, size=(3, 7))
    J = robot.jacobian("right", q)
    eps = 1e-3
    for n in range(3):
        for j in range(7):
            plus, minus = q[n].copy(), q[n].copy()
            plus[j] += eps
            minus[j] -= eps
            T1 = robot.forward_kinematics("right", plus)
            T0 = robot.forward_kinematics("right", minus)
            v = (T1[:3, 3] - T0[:3, 3]) / (2 * eps)
            W = (T1[:3, :3] @ T0[:3, :3].T - np.eye(3)) / (2 * eps)  # skew(omega) to first order
            w = 0.5 * np.array([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])
            np.testing.assert_allclose(J[n, :3, j], v, atol=JAC_TOL)  # rows 0-2: linear
            np.testing.assert_allclose(J[n, 3:, j], w, atol=JAC_TOL)  # rows 3-5: angular


def test_reach_bound_never_prunes_reachable_targets(robot):
    rng = np.random.default_rng(3)
    for arm in ("left", "right"):
        chain, low, high, _ = robot.arm(arm)
        test = K._reach_bound(chain, 7)
        assert test is not None
        q = rng.uniform(low, high, size=(2000, 7))
        assert test(robot.forward_kinematics(arm, q)).all()
        far = robot.forward_kinematics(arm, q[:10])
        far[:, 0, 3] += 10.0
        assert not test(far).any()


def test_ik_solutions_reach_targets(robot, board_scene):
    obj, grasps, poses, reach, _ = board_scene
    targets = np.einsum("pij,gjk->pgik", poses, grasps.poses)
    assert reach.reachable_left.any() and reach.reachable_right.any()
    for arm, y in (("left", 0.3), ("right", -0.3)):
        ok = getattr(reach, f"reachable_{arm}")
        q = getattr(reach, f"q_{arm}")
        flipped = getattr(reach, f"flipped_{arm}")
        _, low, high, _ = robot.arm(arm)
        for p, g in zip(*np.nonzero(ok)):
            assert np.all(q[p, g] >= low - 1e-9) and np.all(q[p, g] <= high + 1e-9)
            T = _dh_panda(q[p, g], y)  # independent FK
            goal = targets[p, g] @ (K._FLIP if flipped[p, g] else np.eye(4))
            assert np.linalg.norm(T[:3, 3] - goal[:3, 3]) <= K.FK_POSITION_TOL
            cos = (np.trace(T[:3, :3].T @ goal[:3, :3]) - 1) / 2
            assert math.degrees(math.acos(min(1.0, cos))) <= K.FK_ORIENTATION_TOL_DEG
            # a flipped solution still puts the pads on the same two contacts
            np.testing.assert_allclose(T[:3, 3], targets[p, g][:3, 3], atol=K.FK_POSITION_TOL)
            np.testing.assert_allclose(T[:3, 2], targets[p, g][:3, 2], atol=0.02)
        J = getattr(reach, f"jacobian_{arm}")
        idx = np.nonzero(ok)
        np.testing.assert_allclose(J[idx], robot.jacobian(arm, q[idx]), atol=1e-12)
        assert np.all(J[~ok] == 0)


def test_far_pose_is_unreachable(robot, board_scene, tmp_path):
    obj, grasps, poses, _, _ = board_scene
    far = poses[:1].copy()
    far[0, 0, 3] += 10.0
    reach = K.reachability(robot, far, grasps, cache_dir=tmp_path, progress=False)
    assert not reach.reachable_left.any() and not reach.reachable_right.any()
    # also with pruning off, so the IK itself (not the bound) has to fail
    reach = K.reachability(
        robot, far, grasps.subset(np.arange(4)),
        settings=K.IKSettings(prune=False, n_restarts=2, max_iterations=10),
        use_cache=False, progress=False,
    )
    assert not reach.reachable_left.any() and not reach.reachable_right.any()


def test_cache_hit_is_identical_and_skips_ik(robot, board_scene, monkeypatch):
    obj, grasps, poses, reach, cache = board_scene

    def no_ik(*args, **kwargs):
        raise AssertionError("IK ran on a cache hit")

    monkeypatch.setattr(K, "_solve_arm", no_ik)
    again = K.reachability(robot, poses, grasps, cache_dir=cache, progress=False)
    for name in K.Reachability._fields:
        np.testing.assert_array_equal(getattr(again, name), getattr(reach, name), err_msg=name)
    # the environment variable picks the default cache directory
    monkeypatch.setenv("JAXFORCE_CACHE", str(cache))
    assert K.default_cache_dir() == cache
    again = K.reachability(robot, poses, grasps, progress=False)
    np.testing.assert_array_equal(again.q_left, reach.q_left)
    # other inputs are a miss: IK must run
    with pytest.raises(AssertionError, match="IK ran"):
        K.reachability(robot, poses[:1], grasps, cache_dir=cache, progress=False)


def test_symmetric_default_workspace(robot, board_scene):
    obj, grasps, poses, reach, _ = board_scene
    y = grasps.poses[:, 1, 3]
    left, right = reach.reachable_left[0], reach.reachable_right[0]
    # each arm reaches most of its near half, and the arms' shares mirror each other roughly
    assert left[y > 0.05].mean() > 0.5 and right[y < -0.05].mean() > 0.5
    assert left[y > 0.05].mean() > left[y < -0.05].mean()
    assert right[y < -0.05].mean() > right[y > 0.05].mean()


def test_default_object_poses():
    obj = Object.board()
    poses = K.default_object_poses(obj, 8)
    assert poses.shape == (8, 4, 4)
    for T in poses:
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
        np.testing.assert_allclose(T[:3, :3] @ obj.com + T[:3, 3], [0.55, 0.0, 1.0], atol=1e-12)
    assert len({T.tobytes() for T in poses}) == 8
    assert len({T.round(9).tobytes() for T in K.default_object_poses(obj, 24)}) == 24
    with pytest.raises(ValueError, match="n_poses"):
        K.default_object_poses(obj, 0)


def test_bad_poses_raise(robot, board_scene):
    obj, grasps, poses, _, _ = board_scene
    bad = poses.copy()
    bad[0, :3, :3] *= 2
    with pytest.raises(ValueError, match="object_poses"):
        K.reachability(robot, bad, grasps, use_cache=False, progress=False)
    with pytest.raises(ValueError, match="object_poses"):
        K.reachability(robot, np.full((1, 4, 4), np.nan), grasps, use_cache=False, progress=False)
