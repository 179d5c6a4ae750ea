"""Test helper: a ``jaxforce.plan/2`` plan dict from a ``planner.Plan``, for the replay tests.

The paths and their timing come from ``jaxforce.motions.MotionPlanner`` (approaches, gripper
moves, closed-chain object moves, trapezoidal timing) with a scene that reports no collisions:
the plan file of the planner's steps, made without its collision checks, for the replay.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from jaxforce import kinematics
from jaxforce.operations import primitive_forces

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


class _NoCollisions:
    def state_in_collision(self, *args, **kwargs):
        return False


def contract_plan(plan, task, urdf, *, operations=None, object_moves=True) -> dict:
    """The plan dict of ``plan`` (a ``planner.Plan`` of ``task``) with ``steps``, robot ``urdf``.

    ``operations``: optional indices of the operations to keep (the others' holds are dropped,
    configuration changes stay), to make a short replay. ``object_moves=False`` drops the moves
    to intermediate poses: each regrasp happens at the task pose (a plan that may not hold).
    """
    from jaxforce.motions import PANDA_HOME, MotionPlanner, stationary

    robot = kinematics.default_robot()
    grasps = plan.grasps
    cfgs = np.asarray(plan.configurations)
    n_ops = len(cfgs)
    keep = set(range(n_ops) if operations is None else operations)
    poses = np.asarray(plan.object_poses)
    ops = task.operations
    prims = (primitive_forces(ops.forces, ops.half_angles, task.n_primitives) if task.model == "conic"
             else np.zeros((n_ops, 0, 3)))
    mp = MotionPlanner(robot, _NoCollisions(), open_width=task.gripper.max_opening)
    open_w = task.gripper.max_opening
    steps = []
    state = {"t": 0.0}

    def conf(c, margin=0.0):
        return {"pose": int(c[0]), "left": int(c[1]), "right": int(c[2]), "margin": float(margin)}

    def add(kind, path, c, *, arm=None, op=None):
        traj = mp.time(path, state["t"])
        state["t"] = float(traj.t[-1])
        steps.append({"kind": kind, "op": op, "arm": arm, "configuration": c,
                      "trajectory": {"t": traj.t.tolist(), "q": traj.q.tolist(),
                                     "object_pose": traj.object_pose.tolist(),
                                     "gripper_width": traj.gripper_width.tolist()}})
        return traj

    p, a, b = (int(v) for v in cfgs[0])
    q = {"left": np.asarray(PANDA_HOME, float), "right": np.asarray(PANDA_HOME, float)}
    widths = np.array([open_w, open_w])
    pose = poses[p]
    held = {"left": a, "right": b}
    goal = {"left": plan.q_left[0], "right": plan.q_right[0]}
    for arm in ("left", "right"):
        path = mp.approach(arm, q["left"], q["right"], pose, widths, goal[arm])
        q[arm] = path.q[-1, :7] if arm == "left" else path.q[-1, 7:]
        add("approach", path, conf(cfgs[0]), arm=arm)
    for i, arm in enumerate(("left", "right")):
        new = widths.copy()
        new[i] = grasps.widths[held[arm]]
        add("close", mp.grip(q["left"], q["right"], pose, widths, new), conf(cfgs[0]), arm=arm)
        widths = new
    transitions = {int(t.before_op): t for t in plan.transitions}
    for i in range(max(keep) + 1):
        for s in (transitions[i].steps if i in transitions else ()):
            c = conf((p, held["left"], held["right"]))
            kind, arm = s[0], (s[1] if s[0] != "move_object" else None)
            if kind == "move_object" and not object_moves:
                continue
            if kind == "move_object":
                x = int(s[1])
                if x == int(cfgs[i][0]):
                    ql, qr = plan.q_left[i], plan.q_right[i]
                else:
                    ql = plan.joints_intermediate[(x, "left", held["left"])]
                    qr = plan.joints_intermediate[(x, "right", held["right"])]
                path = mp.object_move(q["left"], q["right"], pose, poses[x], widths, ql, qr)
                q = {"left": path.q[-1, :7], "right": path.q[-1, 7:]}
                p, pose = x, poses[x]
            elif kind in ("release", "close"):
                k = 0 if arm == "left" else 1
                new = widths.copy()
                new[k] = open_w if kind == "release" else grasps.widths[held[arm]]
                path = mp.grip(q["left"], q["right"], pose, widths, new)
                widths = new
            else:
                g = int(s[2])
                q_new = plan.joints_intermediate.get((p, arm, g))
                if q_new is None:
                    q_new = plan.q_left[i] if arm == "left" else plan.q_right[i]
                path = mp.gripper_move(arm, q["left"], q["right"], pose, widths, q_new, grasps.widths[g])
                q[arm] = path.q[-1, :7] if arm == "left" else path.q[-1, 7:]
                held[arm] = g
            add(kind, path, c, arm=arm)
        if i in keep:
            add("operation", stationary(q["left"], q["right"], pose, widths, 1.0), conf(cfgs[i], plan.margins[i]),
                op=i)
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
        "steps": steps,
    }
