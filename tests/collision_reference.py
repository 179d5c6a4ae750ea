"""An independent reference for jaxforce.collisions: MuJoCo's own URDF import, forward kinematics
and collision pipeline on the same meshes (MuJoCo collides the meshes' convex hulls). Shared by the
tests and experiments/bench_collisions.py."""

from __future__ import annotations

import itertools
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np

CATEGORIES = ("arm_object", "arm_arm", "self_collision", "table", "tool",
              "fingers_cover_operation")


class MujocoScene:
    """The robot (from its written URDF), the object, the table and the keep-out cylinders.

    The object, its cylinders and the table are free bodies, so that MuJoCo's filter of welded
    bodies keeps their contacts; its parent-child filter is off: the excluded link pairs (joined
    by a joint, rigidly attached, or in the SRDF) are dropped here from the URDF's joint list.
    """

    def __init__(self, robot, obj, scene, folder: Path):
        urdf = robot.write_urdf(Path(folder) / "robot.urdf")
        tree = ET.parse(urdf)
        extension = ET.SubElement(tree.getroot(), "mujoco")
        ET.SubElement(extension, "compiler", fusestatic="false", discardvisual="true",
                      strippath="false")
        tree.write(urdf)
        spec = mujoco.MjSpec.from_file(str(urdf))
        mesh = spec.add_mesh(name="object_mesh")
        mesh.uservert = np.asarray(obj.mesh.vertices, dtype=float).ravel().tolist()
        mesh.userface = np.asarray(obj.mesh.faces, dtype=np.int32).ravel().tolist()
        body = spec.worldbody.add_body(name="object")
        body.add_freejoint(name="object_free")
        body.add_geom(name="object", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="object_mesh")
        start, end = scene.tool_segments
        for k, (a, b) in enumerate(zip(start, end)):
            quat = np.zeros(4)
            mujoco.mju_quatZ2Vec(quat, b - a)
            body.add_geom(name=f"tool_{k}", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                          size=[scene.tool_radius, 0.5 * np.linalg.norm(b - a), 0],
                          pos=0.5 * (a + b), quat=quat)
        if scene.table is not None:
            table = spec.worldbody.add_body(name="table")
            table.add_freejoint(name="table_free")
            size = list(scene.table.size)
            table.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX,
                           size=[size[0] / 2, size[1] / 2, 0.02], pos=[0, 0, -0.02])
            self._table_center = np.asarray(scene.table.center)
        spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_FILTERPARENT
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.robot, self.clearance = robot, scene.gripper.clearance
        m = self.model

        def address(name):
            return m.jnt_qposadr[m.joint(name).id]

        self._arm_qpos = {arm: np.array([address(j) for j in robot.arm_joint_names(arm)])
                          for arm in ("left", "right")}
        self._fingers = {arm: np.array([address(j) for j in robot.finger_joint_names
                                        if j.startswith(arm)]) for arm in ("left", "right")}
        self._object_qpos = address("object_free")
        self._table_qpos = address("table_free") if scene.table is not None else None
        self._excluded = _excluded_pairs(robot)
        self._geom_role = []
        for g in range(m.ngeom):
            body = m.body(m.geom_bodyid[g]).name
            name = m.geom(g).name
            if name.startswith("tool_"):
                self._geom_role.append(("tool", int(name[5:])))
            elif body in ("object", "table"):
                self._geom_role.append((body, None))
            else:
                arm = "left" if body.startswith("left") else "right" if body.startswith("right") \
                    else None
                self._geom_role.append(("link", (arm, body)))

    def set_state(self, q_left, q_right, object_pose, widths):
        d = self.data
        for arm, q, w in (("left", q_left, widths[0]), ("right", q_right, widths[1])):
            d.qpos[self._arm_qpos[arm]] = q
            d.qpos[self._fingers[arm]] = np.clip(w / 2 + self.clearance, 0, 0.04)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.asarray(object_pose[:3, :3], dtype=float).ravel())
        d.qpos[self._object_qpos:self._object_qpos + 7] = np.r_[object_pose[:3, 3], quat]
        if self._table_qpos is not None:
            d.qpos[self._table_qpos:self._table_qpos + 7] = np.r_[self._table_center, 1, 0, 0, 0]
        mujoco.mj_kinematics(self.model, d)

    def category(self, g1, g2):
        """The category of a geom pair, or None where it is not checked."""
        (r1, x1), (r2, x2) = self._geom_role[g1], self._geom_role[g2]
        if r1 != "link" and r2 != "link":
            if {r1, r2} == {"object", "table"}:
                return "table"
            return None
        if r2 == "link" and r1 != "link":
            (r1, x1), (r2, x2) = (r2, x2), (r1, x1)
        arm, link = x1
        if r2 == "object":
            return "arm_object" if arm is not None else "table"
        if r2 == "table":
            return "table"
        if r2 == "tool":
            if arm is None:
                return None
            return "fingers_cover_operation" if "finger" in link else "tool"
        arm2, link2 = x2
        if link == link2 or tuple(sorted((link, link2))) in self._excluded:
            return None
        if arm is None and arm2 is None:
            return None
        if arm is None or arm2 is None:
            return "table"
        return "self_collision" if arm == arm2 else "arm_arm"

    def collisions(self, q_left, q_right, object_pose, widths) -> dict:
        """``{category: bool}`` of one state, from MuJoCo's contacts (penetrations)."""
        self.set_state(q_left, q_right, object_pose, widths)
        mujoco.mj_collision(self.model, self.data)
        out = dict.fromkeys(CATEGORIES, False)
        for c in self.data.contact[:self.data.ncon]:
            category = self.category(c.geom1, c.geom2)
            if category is not None and c.dist < 0:
                out[category] = True
        return out

    def distances(self, q_left, q_right, object_pose, widths, distmax=0.05) -> dict:
        """``{category: smallest signed distance}`` over the checked geom pairs (``distmax`` where
        none is nearer), by ``mj_geomDistance``."""
        self.set_state(q_left, q_right, object_pose, widths)
        out = dict.fromkeys(CATEGORIES, distmax)
        fromto = np.zeros(6)
        for g1, g2 in itertools.combinations(range(self.model.ngeom), 2):
            category = self.category(g1, g2)
            if category is None:
                continue
            dist = mujoco.mj_geomDistance(self.model, self.data, g1, g2, distmax, fromto)
            out[category] = min(out[category], dist)
        return out


def _excluded_pairs(robot):
    """Link pairs joined by a non-fixed joint, rigidly attached, or disabled in the SRDF."""
    tree = ET.fromstring(robot.urdf_text)
    joints = [(j.get("type"), j.find("parent").get("link"), j.find("child").get("link"))
              for j in tree.iterfind("joint")]
    fixed_parent = {c: p for kind, p, c in joints if kind == "fixed"}

    def body(link):
        while link in fixed_parent:
            link = fixed_parent[link]
        return link

    links = [link.get("name") for link in tree.iterfind("link")]
    excluded = set(robot.disabled_collision_pairs)
    for a, b in itertools.combinations(links, 2):
        if body(a) == body(b):
            excluded.add(tuple(sorted((a, b))))
    for kind, p, c in joints:
        if kind != "fixed":
            excluded.update(tuple(sorted((a, b))) for a in links for b in links
                            if body(a) == body(p) and body(b) == body(c))
    return excluded
