"""Motions of a plan's steps: every trajectory re-checked at a finer resolution than it was planned
(collisions by the collision scene, joint limits, joint steps, velocities and accelerations),
closed-chain waypoints against forward kinematics, the plan file round trip, and bad input."""

import json

import numpy as np
import pytest
from scipy.linalg import expm, logm
from scipy.spatial.transform import Rotation

from jaxforce import kinematics as K
from jaxforce import motions as M
from jaxforce.collisions import collision_scene
from jaxforce.objects import Object
from jaxforce.operations import Operations, drilling, puncturing
from jaxforce.planner import PLAN_SCHEMA, Plan, plan_task
from jaxforce.tasks import Task

REFINE = 4  # re-check points per planned sample interval
FK_TOL = 2e-3  # m, a holding gripper's distance from its grasp on the object
LIMIT_TOL = 1e-6  # relative slack of the velocity / acceleration checks (float rounding)


def _task():
    obj = Object.box((0.30, 0.20, 0.02), mass=0.6, name="board")
    ops = Operations.concatenate(
        [
            drilling([[0.0, 0.0, 0.01]], [[0.0, 0.0, -1.0]]),
            puncturing([[0.05, 0.0, 0.01]], [[0.0, 0.0, -1.0]]),
        ]
    )
    return Task(name="tiny", object=obj, operations=ops, n_grasps=20, n_poses=1, seed=1)


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    task = _task()
    cache = tmp_path_factory.mktemp("ik")
    plan = plan_task(task, progress=False, cache_dir=cache)
    robot = plan.robot
    scene = collision_scene(robot, task.object, task.operations, gripper=task.gripper)
    reach = K.reachability(
        robot, plan.object_poses[:1], plan.grasps, cache_dir=cache, progress=False
    )  # the plan's own IK, from the cache
    return dict(
        task=task,
        plan=plan,
        robot=robot,
        scene=scene,
        reach=reach,
        mp=M.MotionPlanner(robot, scene, open_width=task.gripper.max_opening),
    )


def _holding(step):
    """The arms whose fingers may touch the object during a step."""
    if step.kind == "approach":
        return ("left",) if step.arm == "right" else ()
    if step.kind in ("move_gripper",):
        return tuple(a for a in M.ARMS if a != step.arm)
    return M.ARMS


def _refined(traj):
    """Joint angles, object poses and widths at REFINE points per sample interval (linear in q
    and widths, geodesic in the pose), plus the samples themselves."""
    q, poses, w = [traj.q[:1]], [traj.object_pose[:1]], [traj.gripper_width[:1]]
    for k in range(len(traj.t) - 1):
        s = np.linspace(0.0, 1.0, REFINE + 1)[1:]
        q.append(traj.q[k] + s[:, None] * (traj.q[k + 1] - traj.q[k]))
        w.append(
            traj.gripper_width[k] + s[:, None] * (traj.gripper_width[k + 1] - traj.gripper_width[k])
        )
        poses.append(M.geodesic(traj.object_pose[k], traj.object_pose[k + 1], s))
    return np.concatenate(q), np.concatenate(poses), np.concatenate(w)


def test_geodesic_matches_the_matrix_exponential():
    rng = np.random.default_rng(0)
    for seed in range(5):
        T0, T1 = np.eye(4), np.eye(4)
        T0[:3, :3] = Rotation.random(random_state=seed).as_matrix()
        T1[:3, :3] = Rotation.random(random_state=seed + 10).as_matrix()
        T0[:3, 3], T1[:3, 3] = rng.normal(size=3), rng.normal(size=3)
        X = logm(np.linalg.solve(T0, T1)).real
        s = np.array([0.0, 0.25, 0.7, 1.0])
        ref = np.stack([T0 @ expm(v * X) for v in s])
        np.testing.assert_allclose(M.geodesic(T0, T1, s), ref, atol=1e-9)
    for angle in (1e-9, 1e-7, 1e-5):  # nearly equal poses, where closed forms cancel
        T1 = T0.copy()
        T1[:3, :3] = Rotation.from_rotvec([angle, 0.0, 0.0]).as_matrix() @ T0[:3, :3]
        T1[:3, 3] += 1e-3
        X = logm(np.linalg.solve(T0, T1)).real
        np.testing.assert_allclose(M.geodesic(T0, T1, [0.5])[0], T0 @ expm(0.5 * X), atol=1e-9)


def test_time_parameterization_stays_within_the_limits():
    rng = np.random.default_rng(1)
    q = np.cumsum(rng.normal(scale=0.4, size=(6, 14)), axis=0)
    q[2] = q[1]  # a segment without joint motion, where only a gripper moves
    widths = np.full((6, 2), 0.08)
    widths[2, 0] = 0.02
    path = M.Path(q, np.repeat(np.eye(4)[None], 6, 0), widths, 0.0)
    vmax, amax = np.full(14, 2.0), np.tile(M.PANDA_ACCELERATION_LIMITS, 2)
    traj = M.time_parameterize(path, vmax, amax, t0=3.0, sample_period=0.01, gripper_speed=0.1)
    assert traj.t[0] == 3.0 and np.all(np.diff(traj.t) > 0)
    np.testing.assert_allclose(traj.q[[0, -1]], q[[0, -1]])
    for waypoint in q:  # the path is followed exactly: it stops at every waypoint
        assert np.min(np.abs(traj.q - waypoint).max(axis=1)) < 1e-9
    _check_dynamics(traj, vmax, amax)
    dw = np.abs(np.diff(traj.gripper_width, axis=0)) / np.diff(traj.t)[:, None]
    assert dw.max() <= 2 * 0.1 * (1 + LIMIT_TOL)  # a triangular profile peaks at twice the mean


def _check_dynamics(traj, vmax, amax):
    dt = np.diff(traj.t)
    keep = dt > 1e-12
    v = np.diff(traj.q, axis=0)[keep] / dt[keep, None]
    assert np.all(np.abs(v) <= vmax * (1 + LIMIT_TOL)), "a joint velocity exceeds its limit"
    t = traj.t[np.r_[True, keep]]
    mid = 0.5 * (t[1:] + t[:-1])
    a = np.diff(v, axis=0) / np.diff(mid)[:, None]
    assert np.all(np.abs(a) <= amax * (1 + 1e-3)), "a joint acceleration exceeds its limit"


def _recheck(step, robot, scene, mp, label):
    """A step's trajectory at REFINE points per sample interval: joint limits, joint steps,
    velocities and accelerations, and collisions (``step.kind`` says which arms hold)."""
    traj = step.trajectory
    low = np.concatenate([robot.q_low_left, robot.q_low_right])
    high = np.concatenate([robot.q_high_left, robot.q_high_right])
    q, poses, w = _refined(traj)
    assert np.all(q >= low - 1e-9) and np.all(q <= high + 1e-9), f"{label} leaves a joint limit"
    assert np.abs(np.diff(q, axis=0)).max(initial=0.0) <= mp.settings.max_joint_step
    _check_dynamics(traj, mp.vmax, mp.amax)
    holding = _holding(step)
    # the tool is at work during an operation's hold only (in its own zone)
    zones = (step.op,) if step.kind == "operation" else ()
    # a grasp's first and last instants sit with open fingers around the object
    moving = step.kind in ("approach", "move_gripper")
    inner = range(1, len(q) - 1) if moving else range(len(q))
    for k in inner:
        state = (q[k, :7], q[k, 7:], poses[k], w[k])
        assert not scene.state_in_collision(*state, holding=holding, operations=zones), (
            f"{label} collides at refined point {k} of {len(q)}: "
            f"{scene.state_collisions(*state, holding=holding, operations=zones)[:3]}"
        )
    return len(q)


def test_every_trajectory_rechecks_finer(planned):
    plan, robot, scene, mp = planned["plan"], planned["robot"], planned["scene"], planned["mp"]
    steps = plan.steps
    kinds = [s.kind for s in steps]
    assert kinds[:4] == ["approach", "close", "approach", "close"]
    assert kinds.count("operation") == len(plan.configurations)
    t_end = -np.inf
    for i, step in enumerate(steps):
        traj = step.trajectory
        assert traj.t[0] >= t_end - 1e-12, f"step {i}: time runs back"
        assert np.all(np.diff(traj.t) >= 0), f"step {i}: time runs back"
        if i:  # continuous with the step before
            prev = steps[i - 1].trajectory
            np.testing.assert_allclose(traj.q[0], prev.q[-1], atol=1e-12)
            np.testing.assert_allclose(traj.object_pose[0], prev.object_pose[-1], atol=1e-12)
            np.testing.assert_allclose(traj.gripper_width[0], prev.gripper_width[-1], atol=1e-12)
        t_end = traj.t[-1]
        _recheck(step, robot, scene, mp, f"step {i} ({step.kind})")


def test_gripper_move_rechecks_finer(planned):
    """The left gripper moves to another grasp while the right one holds: OMPL's path, timed,
    re-checked as the plan's steps are."""
    plan, robot, scene, mp, reach = (planned[k] for k in ("plan", "robot", "scene", "mp", "reach"))
    p, a, b = plan.configurations[0]
    pose, grasps = plan.object_poses[p], plan.grasps
    ql, qr = plan.q_left[0], plan.q_right[0]
    open_left = np.array([mp.open_width, grasps.widths[b]])
    moved = 0
    for g in np.flatnonzero(reach.reachable_left[0]):
        state = (reach.q_left[0, g], qr, pose, [grasps.widths[g], grasps.widths[b]])
        if g == a or scene.state_in_collision(*state, operations=()):
            continue
        try:
            path = mp.gripper_move(
                "left", ql, qr, pose, open_left, reach.q_left[0, g], grasps.widths[g]
            )
        except M.MotionError:
            continue
        np.testing.assert_allclose(path.q[[0, -1], :7], [ql, reach.q_left[0, g]])
        assert np.all(path.q[:, 7:] == qr), "the holding arm moved"
        config = M.StepConfiguration(int(p), int(g), int(b), 1.0)
        step = M.Step("move_gripper", 0, "left", config, mp.time(path, 0.0))
        assert _recheck(step, robot, scene, mp, f"move_gripper to grasp {g}") > REFINE
        moved += 1
        if moved == 2:
            break
    assert moved, "no other left grasp could be reached"


def test_holding_grippers_stay_at_their_grasps(planned):
    plan, robot = planned["plan"], planned["robot"]
    grasps = plan.grasps
    for step in plan.steps:
        if step.op is None:  # the approach: the arms arrive one by one
            continue
        c, traj = step.configuration, step.trajectory
        for j, arm in enumerate(M.ARMS):
            if step.kind in ("move_gripper", "release", "close") and step.arm == arm:
                continue
            grasp = (c.left, c.right)[j]
            want = traj.object_pose @ grasps.poses[grasp]
            got = robot.forward_kinematics(arm, traj.q[:, 7 * j : 7 * j + 7])
            err = np.linalg.norm(got[:, :3, 3] - want[:, :3, 3], axis=1)
            assert err.max() < FK_TOL, (
                f"{step.kind}: the {arm} gripper leaves its grasp by {err.max():.4f} m"
            )


def test_object_move_is_closed_chain(planned):
    """A closed-chain move of the tiny plan's first configuration by 20 degrees and back."""
    plan, robot, mp = planned["plan"], planned["robot"], planned["mp"]
    p, a, b = plan.configurations[0]
    T0 = plan.object_poses[p]
    T1 = T0.copy()
    R = Rotation.from_rotvec([0.0, np.radians(20.0), 0.0]).as_matrix()
    T1[:3, :3] = R @ T0[:3, :3]
    widths = plan.grasps.widths[[a, b]]
    path = mp.object_move(plan.q_left[0], plan.q_right[0], T0, T1, widths)
    assert len(path.q) >= 20 / np.degrees(mp.settings.angle_step)
    for j, (arm, g) in enumerate((("left", a), ("right", b))):
        got = robot.forward_kinematics(arm, path.q[:, 7 * j : 7 * j + 7])
        want = path.object_pose @ plan.grasps.poses[g]
        assert np.linalg.norm(got[:, :3, 3] - want[:, :3, 3], axis=1).max() < FK_TOL
    back = mp.object_move(
        path.q[-1, :7], path.q[-1, 7:], T1, T0, widths, plan.q_left[0], plan.q_right[0]
    )
    np.testing.assert_allclose(back.q[-1], np.concatenate([plan.q_left[0], plan.q_right[0]]))
    assert np.abs(np.diff(back.q, axis=0)).max() <= mp.settings.max_joint_step


def test_plan_file_round_trip(planned, tmp_path):
    plan = planned["plan"]
    path = plan.write(tmp_path / "plan.json")
    d = json.loads(path.read_text())
    assert d["schema"] == PLAN_SCHEMA
    assert (tmp_path / d["robot"]["urdf"]).is_file()
    assert len(d["robot"]["joint_names"]) == 14 and d["object"]["shape"] == "box"
    np.testing.assert_allclose(d["object"]["extents"], (0.30, 0.20, 0.02))
    assert [o["index"] for o in d["operations"]] == [0, 1]
    assert len(d["steps"]) == len(plan.steps)
    for s in d["steps"]:
        n = len(s["trajectory"]["t"])
        assert np.shape(s["trajectory"]["q"]) == (n, 14)
        assert np.shape(s["trajectory"]["object_pose"]) == (n, 4, 4)
        assert np.shape(s["trajectory"]["gripper_width"]) == (n, 2)
    loaded = Plan.load(path)
    assert loaded.to_dict() == d
    np.testing.assert_array_equal(loaded.configurations, plan.configurations)
    np.testing.assert_array_equal(loaded.steps[-1].trajectory.q, plan.steps[-1].trajectory.q)


def test_plan_load_refuses_other_schemas(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        Plan.load(tmp_path / "missing.json")
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"task": "x", "configurations": []}))
    with pytest.raises(ValueError, match=r"old\.json.*schema None; expected 'jaxforce\.plan/2'"):
        Plan.load(old)
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"schema": "jaxforce.plan/3"}))
    with pytest.raises(ValueError, match="jaxforce.plan/3"):
        Plan.load(other)


def test_start_in_collision_is_a_clear_error(planned):
    plan, task, robot = planned["plan"], planned["task"], planned["robot"]
    p, a, b = plan.configurations[0]
    widths = plan.grasps.widths[[a, b]]
    # a table top through the left arm's shoulder
    scene = collision_scene(
        robot,
        task.object,
        task.operations,
        gripper=task.gripper,
        table=((0.0, 0.30, 0.95), (0.3, 0.3)),
    )
    mp = M.MotionPlanner(robot, scene, open_width=task.gripper.max_opening)
    with pytest.raises(M.MotionError, match="move_object.*start configuration is in collision"):
        mp.object_move(
            plan.q_left[0], plan.q_right[0], plan.object_poses[p], plan.object_poses[p], widths
        )
    home = M.home_configuration(robot)
    with pytest.raises(
        M.MotionError, match=r"approach \(left arm\).*start configuration is in collision"
    ):
        mp.approach_paths(
            home, (p, a, b), plan.q_left[0], plan.q_right[0], plan.object_poses[p], widths, 1.0
        )


def test_unreachable_pose_is_a_clear_error(planned):
    plan, mp = planned["plan"], planned["mp"]
    p, a, b = plan.configurations[0]
    far = plan.object_poses[p].copy()
    far[0, 3] += 1.5  # 1.5 m further out than the arms reach
    with pytest.raises(M.MotionError, match=r"move_object.*cannot reach"):
        mp.object_move(
            plan.q_left[0], plan.q_right[0], plan.object_poses[p], far, plan.grasps.widths[[a, b]]
        )


def test_home_is_the_srdf_default_state():
    robot = K.default_robot()
    home = M.home_configuration(robot)
    np.testing.assert_allclose(home[:7], M.PANDA_HOME, atol=1e-12)
    np.testing.assert_allclose(home[7:], M.PANDA_HOME, atol=1e-12)


def test_bad_settings_are_named():
    with pytest.raises(ValueError, match="MotionSettings.planning_time"):
        M.MotionSettings(planning_time=0.0)
    with pytest.raises(ValueError, match="velocity_scale"):
        M.MotionSettings(velocity_scale=1.5)


class _Walls:
    """A stand-in scene: every state collides except the two given ones."""

    def __init__(self, *free):
        self.free = [np.asarray(q) for q in free]

    def state_in_collision(
        self, q_left, q_right, object_pose, widths, *, holding=(), operations=None
    ):
        return not any(np.allclose(q_left, q) for q in self.free)


def test_no_path_in_time_is_a_motion_error(planned):
    robot = planned["robot"]
    home = M.home_configuration(robot)
    goal = home[:7] + 0.5
    mp = M.MotionPlanner(
        robot, _Walls(home[:7], goal), settings=M.MotionSettings(planning_time=0.05)
    )
    with pytest.raises(M.MotionError, match="OMPL found no collision-free path for the left arm"):
        mp.transit("left", home[:7], goal, home[7:], np.eye(4), (0.08, 0.08), ())
