"""Test helper: a ``jaxforce.plan/2`` plan dict from a ``planner.Plan``, for the replay tests.

Joint trajectories come from damped least-squares IK on the robot's own FK and Jacobian
(pytorch-kinematics), warm-started along each path: approaches and retreats are straight lines
of the gripper along its approach axis, object moves follow the SE(3) interpolation of the
object pose with both arms' IK at every waypoint, free moves interpolate in joint space. Timing
is a smooth (cubic) profile at a modest speed. This is a reference plan in the file format,
not a motion planner (no collision checks).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from jaxforce import kinematics
from jaxforce.operations import primitive_forces

HOME = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
RETREAT = 0.08  # m along the gripper's -z before and after a grasp
OPEN_MARGIN = 0.03  # m wider than the grasp when open
JOINT_SPEED = 0.6  # rad/s
LINEAR_SPEED = 0.1  # m/s
ROBOT_JOINTS = [f"{arm}_panda_joint{i}" for arm in ("left", "right") for i in range(1, 8)]
FINGER_JOINTS = [f"{arm}_panda_finger_joint{i}" for arm in ("left", "right") for i in (1, 2)]
VENDORED = (Path(kinematics.__file__).parent / "robots" / "panda_description",
            Path("/tmp/erd/cmeel.prefix/share/example-robot-data/robots/panda_description"))


def panda_description():
    """The Panda description folder, or None."""
    return next((p for p in VENDORED if (p / "urdf" / "panda.urdf").is_file()), None)


def station_urdf(path) -> Path:
    """The dual-Panda station URDF at ``path``: the robot module's when it writes one, else the
    same layout generated here from the vendored description (absolute mesh paths)."""
    path = Path(path)
    robot = kinematics.default_robot(lazy=True)
    if hasattr(robot, "write_urdf"):
        return Path(robot.write_urdf(path))
    desc = panda_description()
    text = (desc / "urdf" / "panda.urdf").read_text()
    body = text[text.index(">", text.index("<robot")) + 1:text.rindex("</robot>")]
    body = re.sub(r"<visual>.*?</visual>", "", body, flags=re.S)
    body = body.replace("package://example-robot-data/robots/panda_description/", str(desc) + "/")
    parts = ['<?xml version="1.0"?>', '<robot name="dual_panda">', '<link name="world"/>']
    for side, y in (("left", 0.3), ("right", -0.3)):
        arm = re.sub(r'(name|link|joint)="panda_', rf'\1="{side}_panda_', body)
        parts += [arm,
                  f'<joint name="{side}_base" type="fixed"><parent link="world"/><child link="{side}_panda_link0"/>'
                  f'<origin xyz="0 {y} 0.8" rpy="0 0 0"/></joint>',
                  f'<link name="{side}_gripper"/><joint name="{side}_gripper_joint" type="fixed">'
                  f'<parent link="{side}_panda_hand"/><child link="{side}_gripper"/>'
                  f'<origin xyz="0 0 0.1034" rpy="0 0 1.570796327"/></joint>']
    parts.append("</robot>\n")
    path.write_text("\n".join(parts))
    return path


def _ik(robot, arm, target, q0, iters=60, damping=1e-3):
    _, low, high, _ = robot.arm(arm)
    q = np.clip(np.array(q0, float), low + 1e-3, high - 1e-3)
    for _ in range(iters):
        T = robot.forward_kinematics(arm, q)
        err = np.concatenate([target[:3, 3] - T[:3, 3],
                              Rotation.from_matrix(target[:3, :3] @ T[:3, :3].T).as_rotvec()])
        if np.linalg.norm(err) < 1e-7:
            break
        J = robot.jacobian(arm, q)
        q = np.clip(q + J.T @ np.linalg.solve(J @ J.T + damping ** 2 * np.eye(6), err), low + 1e-3, high - 1e-3)
    return q


def _smooth(n):
    s = np.linspace(0.0, 1.0, n)
    return 3 * s ** 2 - 2 * s ** 3


class _Builder:
    def __init__(self, robot, object_pose, q_left, q_right, widths):
        self.robot = robot
        self.t = 0.0
        self.state = {"q": np.concatenate([q_left, q_right]), "pose": np.asarray(object_pose, float),
                      "width": np.asarray(widths, float)}
        self.steps = []

    def add(self, kind, samples, duration, *, op=None, arm=None, configuration=None):
        """samples: list of (q (14,), pose (4, 4), width (2,)) at the smooth-profile times."""
        n = len(samples)
        times = self.t + duration * (np.linspace(0, 1, n) if n > 1 else np.zeros(1))
        self.steps.append({
            "kind": kind, "op": op, "arm": arm, "configuration": configuration,
            "trajectory": {"t": times.tolist(), "q": [s[0].tolist() for s in samples],
                           "object_pose": [s[1].tolist() for s in samples],
                           "gripper_width": [s[2].tolist() for s in samples]}})
        self.t = float(times[-1])
        self.state = {"q": samples[-1][0], "pose": samples[-1][1], "width": samples[-1][2]}

    def joint_move(self, kind, arm, q_goal, configuration):
        q = self.state["q"]
        sl = slice(0, 7) if arm == "left" else slice(7, 14)
        goal = q.copy()
        goal[sl] = q_goal
        duration = max(0.5, float(np.abs(goal - q).max()) / JOINT_SPEED * 1.5)
        samples = [(q + s * (goal - q), self.state["pose"], self.state["width"]) for s in _smooth(12)]
        self.add(kind, samples, duration, arm=arm, configuration=configuration)

    def linear_move(self, kind, arm, start, end, configuration):
        """The gripper of ``arm`` along a straight line from frame ``start`` to ``end``."""
        q = self.state["q"].copy()
        sl = slice(0, 7) if arm == "left" else slice(7, 14)
        samples = []
        for s in _smooth(8):
            target = start.copy()
            target[:3, 3] = start[:3, 3] + s * (end[:3, 3] - start[:3, 3])
            q[sl] = _ik(self.robot, arm, target, q[sl])
            samples.append((q.copy(), self.state["pose"], self.state["width"]))
        duration = max(0.5, float(np.linalg.norm(end[:3, 3] - start[:3, 3])) / LINEAR_SPEED * 1.5)
        self.add(kind, samples, duration, arm=arm, configuration=configuration)

    def width_move(self, kind, arm, width, configuration):
        a = 0 if arm == "left" else 1
        w = self.state["width"]
        samples = []
        for s in _smooth(6):
            ws = w.copy()
            ws[a] = w[a] + s * (width - w[a])
            samples.append((self.state["q"], self.state["pose"], ws))
        self.add(kind, samples, 0.4, arm=arm, configuration=configuration)

    def object_move(self, pose_goal, grasp_left, grasp_right, configuration, q_goal=None):
        P0, P1 = self.state["pose"], np.asarray(pose_goal, float)
        slerp = Slerp([0, 1], Rotation.from_matrix([P0[:3, :3], P1[:3, :3]]))
        q_start = self.state["q"].copy()
        q = q_start.copy()
        samples = []
        for s in _smooth(24):
            if q_goal is not None:  # stay on the endpoints' IK branch: start from the interpolant
                q = q_start + s * (np.asarray(q_goal, float) - q_start)
            P = np.eye(4)
            P[:3, :3] = slerp(s).as_matrix()
            P[:3, 3] = P0[:3, 3] + s * (P1[:3, 3] - P0[:3, 3])
            q[:7] = _ik(self.robot, "left", P @ grasp_left, q[:7])
            q[7:] = _ik(self.robot, "right", P @ grasp_right, q[7:])
            samples.append((q.copy(), P, self.state["width"]))
        angle = Rotation.from_matrix(P0[:3, :3].T @ P1[:3, :3]).magnitude()
        duration = max(1.0, 1.5 * max(np.linalg.norm(P1[:3, 3] - P0[:3, 3]) / LINEAR_SPEED, angle / 0.4))
        self.add("move_object", samples, duration, configuration=configuration)


def _retreat(frame):
    out = frame.copy()
    out[:3, 3] -= RETREAT * frame[:3, 2]
    return out


def contract_plan(plan, task, urdf, *, operations=None, hold=1.0) -> dict:
    """The plan dict of ``plan`` (a ``planner.Plan`` of ``task``) with ``steps``, robot ``urdf``.

    ``operations``: optional indices of the operations to keep (the others' steps are dropped,
    configuration changes stay), to make a short replay.
    """
    robot = kinematics.default_robot()
    grasps = plan.grasps
    cfgs = np.asarray(plan.configurations)
    n_ops = len(cfgs)
    keep = set(range(n_ops) if operations is None else operations)
    poses = np.asarray(plan.object_poses)
    ops = task.operations
    prims = (primitive_forces(ops.forces, ops.half_angles, task.n_primitives) if task.model == "conic"
             else np.zeros((n_ops, 0, 3)))

    def conf(c, margin=0.0):
        return {"pose": int(c[0]), "left": int(c[1]), "right": int(c[2]), "margin": float(margin)}

    p0, a0, b0 = cfgs[0]
    open_w = [grasps.widths[a0] + OPEN_MARGIN, grasps.widths[b0] + OPEN_MARGIN]
    build = _Builder(robot, poses[p0], HOME, HOME, open_w)
    state = {"pose": int(p0), "left": int(a0), "right": int(b0)}
    q_task = {"left": plan.q_left[0], "right": plan.q_right[0]}
    for arm, a in (("left", 0), ("right", 1)):
        g = state[arm]
        frame = poses[p0] @ grasps.poses[g]
        q_pre = _ik(robot, arm, _retreat(frame), q_task[arm])
        build.joint_move("approach", arm, q_pre, conf(cfgs[0]))
        build.linear_move("approach", arm, _retreat(frame), frame, conf(cfgs[0]))
    for arm in ("left", "right"):
        build.width_move("close", arm, float(grasps.widths[state[arm]]), conf(cfgs[0]))
    transitions = {int(t.before_op): t for t in plan.transitions}
    for i in range(n_ops):
        if i in transitions:
            for s in transitions[i].steps:
                kind = s[0]
                c = conf((state["pose"], state["left"], state["right"]))
                if kind == "move_object":
                    x = int(s[1])
                    if x == int(cfgs[i][0]):
                        q_goal = np.concatenate([plan.q_left[i], plan.q_right[i]])
                    else:
                        q_goal = np.concatenate([plan.joints_intermediate[(x, "left", state["left"])],
                                                 plan.joints_intermediate[(x, "right", state["right"])]])
                    build.object_move(poses[x], grasps.poses[state["left"]], grasps.poses[state["right"]], c,
                                      q_goal)
                    state["pose"] = int(s[1])
                elif kind == "release":
                    build.width_move("release", s[1], float(grasps.widths[state[s[1]]]) + OPEN_MARGIN, c)
                elif kind == "move_gripper":
                    arm, new = s[1], int(s[2])
                    P = build.state["pose"]
                    old_frame, new_frame = P @ grasps.poses[state[arm]], P @ grasps.poses[new]
                    build.linear_move("move_gripper", arm, old_frame, _retreat(old_frame), c)
                    sl = slice(0, 7) if arm == "left" else slice(7, 14)
                    q_pre = _ik(robot, arm, _retreat(new_frame), build.state["q"][sl])
                    build.joint_move("move_gripper", arm, q_pre, c)
                    build.linear_move("move_gripper", arm, _retreat(new_frame), new_frame, c)
                    state[arm] = new
                elif kind == "close":
                    build.width_move("close", s[1], float(grasps.widths[state[s[1]]]),
                                     conf((state["pose"], state["left"], state["right"])))
        if i in keep:
            samples = [(build.state["q"], build.state["pose"], build.state["width"])] * 2
            build.add("operation", samples, hold, op=i, configuration=conf(cfgs[i], plan.margins[i]))
    obj = task.object
    lo, hi = obj.mesh.bounds
    used = sorted({int(g) for c in cfgs for g in c[1:]}
                  | {int(s[2]) for t in plan.transitions for s in t.steps if s[0] == "move_gripper"})
    return {
        "schema": "jaxforce.plan/2",
        "task": plan.task_name,
        "robot": {"urdf": str(urdf), "joint_names": ROBOT_JOINTS, "finger_joint_names": FINGER_JOINTS,
                  "left_link": "left_gripper", "right_link": "right_gripper",
                  "base_poses": {"left": np.eye(4).tolist(), "right": np.eye(4).tolist()}},
        "object": {"name": obj.name, "shape": "box", "extents": (hi - lo).tolist(), "mass": float(obj.mass),
                   "com": np.asarray(obj.com).tolist()},
        "operations": [{"index": i, "kind": ops.kinds[i], "point": ops.points[i].tolist(),
                        "direction": (ops.forces[i] / np.linalg.norm(ops.forces[i])).tolist(),
                        "force": ops.forces[i].tolist(), "primitives": prims[i].tolist(),
                        "torque": (ops.torques[i] * ops.forces[i] / np.linalg.norm(ops.forces[i])).tolist()}
                       for i in range(n_ops)],
        "scene": {"table": None, "tool_radius": 0.03, "tool_length": 0.3},
        "grasps": {str(g): {"object_frame": grasps.poses[g].tolist(), "width": float(grasps.widths[g]),
                            "points": grasps.points[g].tolist()} for g in used},
        "steps": build.steps,
    }
