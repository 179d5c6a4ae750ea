"""Test helper: a ``jaxforce.plan/2`` plan dict from a ``planner.Plan``, for the replay tests.

The paths and their timing come from ``jaxforce.motions.MotionPlanner`` (approaches, gripper
moves, closed-chain object moves, trapezoidal timing) with a scene that reports no collisions:
the plan file of the planner's steps, made without its collision checks, for the replay.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxforce import kinematics
from jaxforce.operations import primitive_forces


def station_urdf(path) -> Path:
    """The dual-Panda station URDF (``kinematics.default_robot``) written at ``path``."""
    return Path(kinematics.default_robot(lazy=True).write_urdf(Path(path)))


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
    prims = (
        primitive_forces(ops.forces, ops.half_angles, task.n_primitives)
        if task.model == "conic"
        else np.zeros((n_ops, 0, 3))
    )
    mp = MotionPlanner(robot, _NoCollisions(), open_width=task.gripper.max_opening)
    open_w = task.gripper.max_opening
    steps = []
    state = {"t": 0.0}

    def conf(c, margin=0.0):
        return {"pose": int(c[0]), "left": int(c[1]), "right": int(c[2]), "margin": float(margin)}

    def add(kind, path, c, *, arm=None, op=None):
        traj = mp.time(path, state["t"])
        state["t"] = float(traj.t[-1])
        steps.append(
            {
                "kind": kind,
                "op": op,
                "arm": arm,
                "configuration": c,
                "trajectory": {
                    "t": traj.t.tolist(),
                    "q": traj.q.tolist(),
                    "object_pose": traj.object_pose.tolist(),
                    "gripper_width": traj.gripper_width.tolist(),
                },
            }
        )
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
        for s in transitions[i].steps if i in transitions else ():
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
                path = mp.gripper_move(
                    arm, q["left"], q["right"], pose, widths, q_new, grasps.widths[g]
                )
                q[arm] = path.q[-1, :7] if arm == "left" else path.q[-1, 7:]
                held[arm] = g
            add(kind, path, c, arm=arm)
        if i in keep:
            add(
                "operation",
                stationary(q["left"], q["right"], pose, widths, 1.0),
                conf(cfgs[i], plan.margins[i]),
                op=i,
            )
    obj = task.object
    lo, hi = obj.mesh.bounds
    used = sorted(
        {int(g) for c in cfgs for g in c[1:]}
        | {int(s[2]) for t in plan.transitions for s in t.steps if s[0] == "move_gripper"}
    )
    return {
        "schema": "jaxforce.plan/2",
        "task": plan.task_name,
        "robot": {
            "urdf": str(urdf),
            "joint_names": list(robot.joint_names),
            "finger_joint_names": list(robot.finger_joint_names),
            "left_link": "left_gripper",
            "right_link": "right_gripper",
            "base_poses": {arm: robot.base_pose(arm).tolist() for arm in ("left", "right")},
        },
        "object": {
            "name": obj.name,
            "shape": "box",
            "extents": (hi - lo).tolist(),
            "mass": float(obj.mass),
            "com": np.asarray(obj.com).tolist(),
        },
        "operations": [
            {
                "index": i,
                "kind": ops.kinds[i],
                "point": ops.points[i].tolist(),
                "direction": (ops.forces[i] / np.linalg.norm(ops.forces[i])).tolist(),
                "force": ops.forces[i].tolist(),
                "primitives": prims[i].tolist(),
                "torque": (ops.torques[i] * ops.forces[i] / np.linalg.norm(ops.forces[i])).tolist(),
            }
            for i in range(n_ops)
        ],
        "scene": {"table": None, "tool_radius": 0.03, "tool_length": 0.3},
        "grasps": {
            str(g): {
                "object_frame": grasps.poses[g].tolist(),
                "width": float(grasps.widths[g]),
                "points": grasps.points[g].tolist(),
            }
            for g in used
        },
        "steps": steps,
    }
