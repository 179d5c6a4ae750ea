"""Collision checks of whole-robot states: arm links, the held object, the table, the tool zone.

A :class:`CollisionScene` holds python-fcl geometries for every collision element of the robot's
URDF (convex hulls of the meshes, boxes, cylinders, spheres), the object, an optional table and a
keep-out cylinder per operation for the person's tool. States are checked in batches: a NumPy
forward kinematics of the whole URDF tree places every element, bounding spheres (capsules for
the tool cylinders, boxes for the table and the object) pick the candidate pairs, and fcl decides
them, so only near pairs cost a call into fcl. Each arm is placed and checked against itself, the
object, the table and the tool zones once per distinct arm state. Link pairs of two arm states
must also have overlapping bounding capsules (the principal axis of each element's vertices),
and fcl tests each state's nearest candidate first, so a colliding state mostly costs one call.
A batch of at least ``PARALLEL_MIN_STATES`` states is split over forked processes, one per core
(python-fcl holds the GIL); the answers are those of testing every candidate in one process.

Categories of a state (each a ``CollisionReport`` field):
  * ``arm_object``: an arm's links (hand and fingers included) penetrate the object;
  * ``arm_arm``: a left-arm link touches a right-arm link;
  * ``self_collision``: two links of one arm touch, except links joined by a joint or rigidly
    attached to each other, and the SRDF's disabled pairs;
  * ``table``: a link touches the table or the robot's static links (a torso), or the object
    touches them;
  * ``tool``: a link other than a finger enters an operation's keep-out cylinder;
  * ``fingers_cover_operation``: a finger enters an operation's keep-out cylinder.

Each operation's keep-out volume is one cylinder of radius ``tool_radius`` on its tool axis (the
outward surface normal at a cut's point, the reversed tool force of a drill or an awl), from
``tool_length`` out of the surface to 1 cm beyond the far side of the object (a blade or a bit
passes through; a finger under the point is covered). A circular cut of 20 forces has 20 such
cylinders.

A holding gripper's fingers are opened to the grasp width plus ``2 * gripper.clearance``: its pads
then stand off the surface they touch by the clearance, and any other part of the fingers that
enters the object still counts.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import os
import warnings
from typing import NamedTuple

import numpy as np

__all__ = [
    "CATEGORIES",
    "CollisionReport",
    "CollisionScene",
    "Table",
    "collision_scene",
    "configuration_report",
]

CATEGORIES = ("arm_object", "arm_arm", "self_collision", "table", "tool",
              "fingers_cover_operation")

TABLE_THICKNESS = 0.04  # m, the table top's slab below its surface
_THROUGH = 0.01  # m, how far the keep-out cylinder reaches beyond the object's far side
# m: bounding spheres and capsules prune a pair only this far apart, so that no pair fcl's GJK
# tolerance would find touching is dropped by rounding
_PRUNE_MARGIN = 1e-4
CHUNK_STATES = 4096  # states whose candidate pairs are gathered at once (memory ~ chunk x pairs)
PARALLEL_MIN_STATES = 32768  # fewer states than this are checked in one process
_FEW_STATES = 4  # batches this small test their candidate pairs in turn


class Table(NamedTuple):
    """A table top: ``center (3,)`` of its upper surface in the world and ``size (2,)`` along
    world x and y [m]; a slab of ``TABLE_THICKNESS`` below that surface."""

    center: tuple
    size: tuple


class CollisionReport(NamedTuple):
    """Collisions of ``n`` states, by category (module docstring).

    Attributes:
      arm_object, arm_arm, self_collision, table, tool, fingers_cover_operation: ``(n,)`` bool.
      blocked_operations: ``(n, n_ops)`` bool: a link (``tool``) or a finger
        (``fingers_cover_operation``) is in that operation's keep-out cylinder.
      in_collision: ``(n,)`` bool, any category.
    """

    arm_object: np.ndarray
    arm_arm: np.ndarray
    self_collision: np.ndarray
    table: np.ndarray
    tool: np.ndarray
    fingers_cover_operation: np.ndarray
    blocked_operations: np.ndarray
    in_collision: np.ndarray


class _Geom(NamedTuple):
    link: str
    shape: object  # fcl geometry
    local: np.ndarray  # (4, 4) element pose in its link frame
    centre: np.ndarray  # (3,) bounding-sphere centre in the element's own frame
    radius: float
    segment: np.ndarray  # (2, 3) bounding-capsule axis ends in the element's own frame
    capsule_radius: float


class _Joint(NamedTuple):
    name: str
    kind: str
    parent: str
    child: str
    origin: np.ndarray  # (4, 4) child frame in the parent frame at q = 0
    axis: np.ndarray  # (3,) unit axis in the child frame
    axis_cross: tuple  # (3, 3) cross-product matrix K of ``axis``, and K @ K


_I3 = np.eye(3)


def _joint(name, kind, parent, child, origin, axis):
    k = np.asarray(axis, dtype=float)
    k = k / np.linalg.norm(k)
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return _Joint(name, kind, parent, child, origin, k, (cross, cross @ cross))


@dataclasses.dataclass(frozen=True, eq=False)
class _TreeKinematics:
    """Forward kinematics of every link of a URDF tree, in NumPy, batched over states."""

    joints: tuple  # _Joint, parents before children
    root: str

    @staticmethod
    def from_spec(spec, root: str) -> "_TreeKinematics":
        """The joints below link ``root`` of a URDF parsed by MuJoCo (links = bodies; a body
        without a joint hangs from its parent by a fixed joint)."""
        kinds = {"mjJNT_HINGE": "revolute", "mjJNT_SLIDE": "prismatic"}
        by_parent = {}
        for body in spec.bodies:
            if body.parent is None or body.name == body.parent.name:
                continue
            origin = _pose(body.pos, body.quat)
            joints = list(body.joints)
            if len(joints) > 1 or (joints and joints[0].type.name not in kinds):
                raise ValueError(f"link {body.name!r}: only revolute, prismatic and fixed joints "
                                 "are supported")
            if joints:
                j = joints[0]
                joint = _joint(j.name, kinds[j.type.name], body.parent.name, body.name, origin,
                               j.axis)
            else:
                joint = _joint(f"fixed:{body.name}", "fixed", body.parent.name, body.name, origin,
                               (1.0, 0.0, 0.0))
            by_parent.setdefault(joint.parent, []).append(joint)
        ordered, todo = [], [root]
        while todo:
            link = todo.pop()
            for joint in by_parent.get(link, ()):
                ordered.append(joint)
                todo.append(joint.child)
        return _TreeKinematics(tuple(ordered), root)

    def frames(self, values: dict, n: int, joints=None) -> dict:
        """``{link: (n, 4, 4)}`` world frames for joint ``values {name: (n,)}`` (others at 0),
        of the links below ``joints`` (default all; a subset must list parents first)."""
        out = {self.root: np.broadcast_to(np.eye(4), (n, 4, 4))}
        for joint in self.joints if joints is None else joints:
            T = out[joint.parent] @ joint.origin
            q = values.get(joint.name)
            if q is not None and joint.kind != "fixed":
                q = np.asarray(q, dtype=float)
                if joint.kind == "prismatic":
                    T[:, :3, 3] += q[:, None] * (T[:, :3, :3] @ joint.axis)
                else:  # Rodrigues: R = I + sin(q) K + (1 - cos(q)) K^2, K = [axis]x
                    K, K2 = joint.axis_cross
                    R = (np.sin(q)[:, None, None] * K + (1 - np.cos(q))[:, None, None] * K2) + _I3
                    T[:, :3, :3] = T[:, :3, :3] @ R
            out[joint.child] = T
        return out


def _pose(pos, quat) -> np.ndarray:
    """``(4, 4)`` transform of a position and a unit quaternion ``(w, x, y, z)``."""
    w, x, y, z = np.asarray(quat, dtype=float) / np.linalg.norm(quat)
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                 [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                 [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = pos
    return T


def _parse_urdf(robot):
    """The robot's URDF parsed by MuJoCo (``mujoco.MjSpec``; links kept as bodies, mesh files
    resolved), without compiling it."""
    import xml.etree.ElementTree as ET

    import mujoco

    tree = ET.fromstring(robot.resolved_urdf())
    for extension in tree.findall("mujoco"):
        tree.remove(extension)
    extension = ET.SubElement(tree, "mujoco")
    ET.SubElement(extension, "compiler", fusestatic="false", discardvisual="true",
                  strippath="false")
    try:
        return mujoco.MjSpec.from_string(ET.tostring(tree, encoding="unicode"))
    except Exception as exc:  # MuJoCo reports malformed URDF as a generic error
        raise ValueError(f"URDF {robot.source!r} could not be parsed: {exc}") from exc


def _convex(vertices, faces):
    import fcl

    faces = np.asarray(faces, dtype=np.int32)
    flat = np.hstack([np.full((len(faces), 1), 3, dtype=np.int32), faces]).ravel()
    return fcl.Convex(np.asarray(vertices, dtype=float), len(faces), flat)


def _mesh_geometry(mesh):
    """fcl geometry of a mesh: its convex hull when it is convex up to 1e-3 of the volume (GJK on
    the hull, as MuJoCo does), else a BVH of its triangles. Returns (geometry, vertices)."""
    import fcl

    hull = mesh.convex_hull
    if mesh.is_watertight and mesh.volume >= (1 - 1e-3) * hull.volume:
        return _convex(hull.vertices, hull.faces), np.asarray(hull.vertices)
    bvh = fcl.BVHModel()
    bvh.beginModel(len(mesh.vertices), len(mesh.faces))
    bvh.addSubModel(np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces, dtype=np.int32))
    bvh.endModel()
    return bvh, np.asarray(mesh.vertices)


def _sphere_of(points):
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    return centre, float(np.max(np.linalg.norm(points - centre, axis=1)))


def capsule_of(points):
    """A capsule ``(segment (2, 3), radius)`` around ``points (p, 3)`` along their principal
    axis; it holds their convex hull, since a capsule is convex."""
    points = np.asarray(points, dtype=float)
    mean = points.mean(axis=0)
    axis = np.linalg.svd(points - mean, full_matrices=False)[2][0]
    t = (points - mean) @ axis
    segment = mean + np.array([t.min(), t.max()])[:, None] * axis
    radius = _segment_distance(points, segment[0], segment[1]).max()
    return segment, float(radius)


def _robot_geoms(spec, source):
    """Every collision element of the URDF (parsed by MuJoCo) as a :class:`_Geom`."""
    import fcl

    meshes = {m.name: m for m in spec.meshes}
    geoms = []
    for body in spec.bodies:
        for g in body.geoms:
            local = _pose(g.pos, g.quat)
            kind = g.type.name
            if kind == "mjGEOM_MESH":
                spec_mesh = meshes[g.meshname]
                mesh = _load_mesh(spec_mesh.file)
                mesh.apply_scale(np.asarray(spec_mesh.scale, dtype=float))
                shape, vertices = _mesh_geometry(mesh)
                centre, radius = _sphere_of(vertices)
                capsule = capsule_of(vertices)
            elif kind == "mjGEOM_BOX":
                size = 2 * np.asarray(g.size, dtype=float)
                shape, centre, radius = fcl.Box(*size), np.zeros(3), float(np.linalg.norm(size) / 2)
                corners = np.array(list(itertools.product((-0.5, 0.5), repeat=3))) * size
                capsule = capsule_of(corners)
            elif kind == "mjGEOM_CYLINDER":
                r, half = float(g.size[0]), float(g.size[1])
                shape, centre = fcl.Cylinder(r, 2 * half), np.zeros(3)
                radius = float(np.hypot(r, half))
                capsule = (np.array([[0.0, 0.0, -half], [0.0, 0.0, half]]), r)
            elif kind == "mjGEOM_SPHERE":
                r = float(g.size[0])
                shape, centre, radius = fcl.Sphere(r), np.zeros(3), r
                capsule = (np.zeros((2, 3)), r)
            else:
                raise ValueError(f"URDF {source!r}: link {body.name!r} has an unsupported "
                                 f"collision geometry {kind}")
            geoms.append(_Geom(body.name, shape, local, centre, radius, *capsule))
    return geoms


@functools.lru_cache(maxsize=64)
def _load_mesh(path):
    import trimesh

    mesh = trimesh.load(str(path), force="mesh")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"collision mesh {str(path)!r} has no triangles")
    return mesh.copy()


class _Arm(NamedTuple):
    """One arm's geoms and what placing them needs."""

    geoms: np.ndarray  # (G,) indices into the scene's geoms
    centres: np.ndarray  # (G, 3) bounding-sphere centres in the geoms' frames
    radii: np.ndarray  # (G,)
    segments: np.ndarray  # (G, 2, 3) bounding-capsule axes in the geoms' frames
    capsule_radii: np.ndarray  # (G,)
    is_finger: np.ndarray  # (G,) bool
    joint_names: tuple  # the arm chain's movable joints
    fingers: tuple  # (name, lower, upper) of its prismatic finger joints
    joints: tuple  # _Joint: every joint above one of its links, parents first


class _PairSet(NamedTuple):
    """Geom pairs of one category; ``a`` static (fixed in the world) when ``static`` is given."""

    a: np.ndarray  # (m,) global geom indices
    b: np.ndarray
    ka: np.ndarray  # (m,) positions in the arm arrays (or in ``static``)
    kb: np.ndarray
    reach: np.ndarray  # (m,) sum of the two bounding radii
    capsule_reach: np.ndarray | None  # (m,) sum of the two capsule radii; None for static ``a``
    segments_a: np.ndarray | None  # (Ga, 2, 3) capsule axes of arm a's geoms, their frames
    segments_b: np.ndarray | None  # (Gb, 2, 3)
    static: tuple | None  # ((m, 4, 4) world poses, (m, 3) sphere centres) of static ``a``


def _tool_axes(obj, operations):
    """Unit tool axes ``(n_ops, 3)`` and the object's depth beneath each point along them [m]."""
    import trimesh

    mesh = obj.mesh
    points = np.asarray(operations.points, dtype=float)
    forces = np.asarray(operations.forces, dtype=float)
    _, _, face = trimesh.proximity.closest_point(mesh, points)
    normals = np.asarray(mesh.face_normals[face], dtype=float)
    axes = np.where(np.asarray([k == "cut" for k in operations.kinds])[:, None], normals,
                    -forces / np.linalg.norm(forces, axis=1, keepdims=True))
    # depth: where the line through the point along -axis leaves the object's far side
    origins = points - 1e-6 * axes
    locations, ray, _ = mesh.ray.intersects_location(origins, -axes)
    depth = np.zeros(len(points))
    for i in range(len(points)):
        hits = locations[ray == i]
        if len(hits):
            depth[i] = float(np.max((hits - points[i]) @ -axes[i]))
    return axes, depth


class CollisionScene:
    """Collision geometry of a robot, an object, its operations' tool zones and a table.

    Build with :func:`collision_scene`. Attributes:
      robot: the ``kinematics.Robot``.
      gripper: the ``grasps.Gripper`` whose ``clearance`` a holding gripper's fingers keep.
      link_names: links that carry collision geometry.
      n_ops: number of operations (keep-out cylinders).
      tool_radius, tool_length: the keep-out cylinders' radius and reach out of the surface [m].
      tool_segments: ``(start (n_ops, 3), end (n_ops, 3))`` axis of each keep-out cylinder in the
        object frame [m], from beyond the object's far side to ``tool_length`` out.
      table: the :class:`Table`, or None.
    """

    def __init__(self, robot, obj, operations, *, table=None, tool_radius=0.03, tool_length=0.30,
                 gripper=None):
        import fcl

        from .grasps import Gripper

        if not (np.isfinite(tool_radius) and tool_radius > 0):
            raise ValueError(f"tool_radius must be > 0, got {tool_radius!r}")
        if not (np.isfinite(tool_length) and tool_length > 0):
            raise ValueError(f"tool_length must be > 0, got {tool_length!r}")
        self.robot = robot
        self.gripper = gripper if gripper is not None else Gripper()
        spec = _parse_urdf(robot)
        self._kin = _TreeKinematics.from_spec(spec, robot.root_link)
        geoms = _robot_geoms(spec, robot.source)
        self._geoms = geoms
        self.link_names = tuple(dict.fromkeys(g.link for g in geoms))
        self._objects = [fcl.CollisionObject(g.shape, fcl.Transform()) for g in geoms]
        self._request = fcl.CollisionRequest()
        self._last_arm = {}  # arm -> (state key, placement, own collision) of the last state
        limits = {j.name: tuple(j.range) for j in spec.joints if j.range[0] < j.range[1]}
        joint_by_name = {j.name: j for j in self._kin.joints}

        # each arm owns the subtree below the link its chain's first movable joint moves; links
        # outside both subtrees are static (fixed to the root, like a torso)
        children = {}
        for joint in self._kin.joints:
            children.setdefault(joint.parent, []).append(joint)
        owner = {}
        for arm in ("left", "right"):
            todo = [joint_by_name[robot.arm_joint_names(arm)[0]].parent]
            while todo:
                link = todo.pop()
                owner[link] = arm
                todo.extend(j.child for j in children.get(link, ()))
        finger_links = {joint_by_name[j].child for j in robot.finger_joint_names}
        parent_joint = {j.child: j for j in self._kin.joints}
        self._arms = {}
        for arm in ("left", "right"):
            idx = np.array([i for i, g in enumerate(geoms) if owner.get(g.link) == arm], dtype=int)
            needed = set()
            for i in idx:
                link = geoms[i].link
                while link in parent_joint:
                    needed.add(parent_joint[link].name)
                    link = parent_joint[link].parent
            fingers = []
            for name in robot.finger_joint_names:
                joint = joint_by_name[name]
                if owner.get(joint.parent) == arm and joint.kind == "prismatic":
                    lo, hi = limits.get(name, (-np.inf, np.inf))
                    fingers.append((name, float(lo), float(hi)))
            self._arms[arm] = _Arm(
                geoms=idx,
                centres=np.array([geoms[i].centre for i in idx]).reshape(-1, 3),
                radii=np.array([geoms[i].radius for i in idx]),
                segments=np.array([geoms[i].segment for i in idx]).reshape(-1, 2, 3),
                capsule_radii=np.array([geoms[i].capsule_radius for i in idx]),
                is_finger=np.array([geoms[i].link in finger_links for i in idx], dtype=bool),
                joint_names=robot.arm_joint_names(arm),
                fingers=tuple(fingers),
                joints=tuple(j for j in self._kin.joints if j.name in needed))
        static = [i for i, g in enumerate(geoms) if g.link not in owner]
        frames = self._kin.frames({}, 1)
        self._static = [(i, frames[geoms[i].link][0] @ geoms[i].local) for i in static]

        excluded = self._excluded_link_pairs()

        def allowed(i, j):
            a, b = geoms[i].link, geoms[j].link
            return a != b and tuple(sorted((a, b))) not in excluded

        left, right = self._arms["left"], self._arms["right"]
        self._self_pairs = {arm: self._pair_set([(i, j) for i, j in itertools.combinations(
            range(len(a.geoms)), 2) if allowed(a.geoms[i], a.geoms[j])], a, a)
            for arm, a in self._arms.items()}
        self._arm_arm_pairs = self._pair_set(
            [(i, j) for i in range(len(left.geoms)) for j in range(len(right.geoms))
             if allowed(left.geoms[i], right.geoms[j])], left, right)
        self._static_pairs = {arm: self._pair_set(
            [(s, j) for s in range(len(static)) for j in range(len(a.geoms))
             if allowed(static[s], a.geoms[j])], None, a) for arm, a in self._arms.items()}

        # the object, the table, the keep-out cylinders
        shape, _ = _mesh_geometry(obj.mesh)
        self._object = fcl.CollisionObject(shape, fcl.Transform())
        self._object_box = np.asarray(obj.mesh.bounds, dtype=float)  # (2, 3), object frame
        self._table = None
        self.table = None
        if table is not None:
            center, size = (np.asarray(v, dtype=float) for v in table)
            if center.shape != (3,) or size.shape != (2,) or np.any(size <= 0):
                raise ValueError(f"table needs center (3,) and a positive size (2,); got {table!r}")
            self.table = Table(tuple(center.tolist()), tuple(size.tolist()))
            half = np.array([size[0], size[1], TABLE_THICKNESS]) / 2
            middle = center - [0, 0, TABLE_THICKNESS / 2]
            box = fcl.CollisionObject(fcl.Box(*(2 * half)), fcl.Transform(np.eye(3), middle))
            self._table = (box, middle, half)
        axes, depth = _tool_axes(obj, operations)
        self.n_ops = len(axes)
        self.tool_radius, self.tool_length = float(tool_radius), float(tool_length)
        points = np.asarray(operations.points, dtype=float)
        start = points - (depth + _THROUGH)[:, None] * axes
        end = points + self.tool_length * axes
        self.tool_segments = (start, end)
        self._tools = []
        for k in range(self.n_ops):
            local = np.eye(4)
            local[:3, :3] = _frame_with_z(axes[k])
            local[:3, 3] = 0.5 * (start[k] + end[k])
            cylinder = fcl.Cylinder(self.tool_radius, float(np.linalg.norm(end[k] - start[k])))
            self._tools.append((fcl.CollisionObject(cylinder, fcl.Transform()), local))

    # ------------------------------------------------------------------------------------------
    # set-up helpers

    def _pair_set(self, pairs, arm_a, arm_b) -> _PairSet:
        pairs = np.asarray(pairs, dtype=int).reshape(-1, 2)
        ka, kb = pairs[:, 0], pairs[:, 1]
        b = arm_b.geoms[kb]
        if arm_a is None:
            a = np.array([self._static[k][0] for k in ka], dtype=int)
            poses = np.array([self._static[k][1] for k in ka]).reshape(-1, 4, 4)
            centres = np.einsum("mij,mj->mi", poses[:, :3, :3],
                                np.array([self._geoms[i].centre for i in a]).reshape(-1, 3))
            static = (poses, centres + poses[:, :3, 3])
            ra = np.array([self._geoms[i].radius for i in a])
        else:
            a, static, ra = arm_a.geoms[ka], None, arm_a.radii[ka]
        if arm_a is None:
            capsules = (None, None, None)
        else:
            capsules = (arm_a.capsule_radii[ka] + arm_b.capsule_radii[kb] + _PRUNE_MARGIN,
                        arm_a.segments, arm_b.segments)
        return _PairSet(a, b, ka, kb, ra + arm_b.radii[kb], *capsules, static)

    def _excluded_link_pairs(self):
        """Link pairs never checked: joined by one joint, rigidly attached, or SRDF-disabled."""
        joints = self._kin.joints
        rigid = {}  # link -> its parent through a fixed joint

        def group(link):
            while link in rigid:
                link = rigid[link]
            return link

        for joint in joints:
            if joint.kind == "fixed":
                rigid[joint.child] = joint.parent
        links = self.link_names
        excluded = set(self.robot.disabled_collision_pairs)
        for a, b in itertools.combinations(links, 2):
            if group(a) == group(b):
                excluded.add(tuple(sorted((a, b))))
        for joint in joints:
            if joint.kind != "fixed":
                parents = [x for x in links if group(x) == group(joint.parent)]
                below = [x for x in links if group(x) == group(joint.child)]
                excluded.update(tuple(sorted((a, b))) for a in parents for b in below)
        return excluded

    # ------------------------------------------------------------------------------------------
    # placing one arm

    def _place(self, arm, q, widths, holding):
        """World poses ``(n, G, 4, 4)`` and sphere centres ``(n, G, 3)`` of one arm's geoms at
        joint angles ``q (n, n_dof)`` and finger openings ``widths (n,)``; a holding gripper's
        fingers open ``2 * gripper.clearance`` wider."""
        spec = self._arms[arm]
        n = len(q)
        values = dict(zip(spec.joint_names, np.asarray(q, dtype=float).T))
        opening = np.asarray(widths, dtype=float) + (2 * self.gripper.clearance if holding else 0.0)
        for name, lo, hi in spec.fingers:
            values[name] = np.clip(opening / 2, lo, hi)
        frames = self._kin.frames(values, n, spec.joints)
        poses = np.stack([frames[self._geoms[i].link] @ self._geoms[i].local for i in spec.geoms],
                         axis=1)
        centres = np.einsum("ngij,gj->ngi", poses[..., :3, :3], spec.centres) + poses[..., :3, 3]
        return poses, centres

    # ------------------------------------------------------------------------------------------
    # narrow phase

    def _collide(self, i, Ti, other, To=None) -> bool:
        """fcl test of geom ``i`` at ``Ti (4, 4)`` against fcl ``other`` (moved to ``To``)."""
        import fcl

        a = self._objects[i]
        a.setTransform(fcl.Transform(Ti[:3, :3], Ti[:3, 3]))
        if To is not None:
            other.setTransform(fcl.Transform(To[:3, :3], To[:3, 3]))
        return fcl.collide(a, other, self._request, fcl.CollisionResult()) > 0

    def _collide_many(self, ia, Ta, ib, Tb) -> np.ndarray:
        """``(k,)`` bool: fcl tests of geoms ``ia`` at ``Ta (k, 4, 4)`` against geoms ``ib`` at
        ``Tb (k, 4, 4)``."""
        import fcl

        objects, request = self._objects, self._request
        out = np.zeros(len(ia), dtype=bool)
        for k, (i, j, A, B) in enumerate(zip(ia.tolist(), ib.tolist(), Ta, Tb)):
            a, b = objects[i], objects[j]
            a.setTransform(fcl.Transform(A[:3, :3], A[:3, 3]))
            b.setTransform(fcl.Transform(B[:3, :3], B[:3, 3]))
            out[k] = fcl.collide(a, b, request, fcl.CollisionResult()) > 0
        return out

    def _pair_hits(self, pairs: _PairSet, placed_a, placed_b, found=None, category="",
                   rows=None):
        """``(n,)`` bool: some pair of ``pairs`` collides. ``placed_*``: :meth:`_place` results
        (``placed_a`` None for static ``a``); state ``s`` is row ``rows[0][s]`` of ``placed_a``
        and ``rows[1][s]`` of ``placed_b`` (default: row ``s`` of both). ``found``: a list that
        collects every colliding pair as ``(category, link_a, link_b)``, then every candidate pair
        is tested; else a state stops at its first hit."""
        n = len(placed_b[0]) if rows is None else len(rows[1])
        if len(pairs.a) == 0:
            return np.zeros(n, dtype=bool)
        if found is None and n > _FEW_STATES:
            rows_a, rows_b = (np.arange(n), np.arange(n)) if rows is None else rows
            if placed_a is None:
                placed_a, rows_a = tuple(v[None] for v in pairs.static), np.zeros(n, dtype=int)
                pairs = pairs._replace(ka=np.arange(len(pairs.a)))
            job = (self, pairs, placed_a, placed_b, rows_a, rows_b)
            return np.concatenate(_map_chunks(job, n))
        # pairs in turn (a motion planner's single states: numpy's per-call cost would dominate
        # the capsules and rounds); every candidate when collecting them
        if rows is not None:
            placed_a = None if placed_a is None else tuple(v[rows[0]] for v in placed_a)
            placed_b = tuple(v[rows[1]] for v in placed_b)
        poses_b, centres_b = placed_b
        hit = np.zeros(n, dtype=bool)
        if placed_a is None:
            poses_a, centres_a = (v[None] for v in pairs.static)
            ka = np.arange(len(pairs.a))
        else:
            poses_a, centres_a = placed_a
            ka = pairs.ka
        gap = np.linalg.norm(centres_a[:, ka] - centres_b[:, pairs.kb], axis=2) - pairs.reach
        for s, p in zip(*np.nonzero(gap <= _PRUNE_MARGIN)):
            if hit[s] and found is None:
                continue
            Ti = poses_a[0 if placed_a is None else s, ka[p]]
            j = pairs.b[p]
            if self._collide(pairs.a[p], Ti, self._objects[j], poses_b[s, pairs.kb[p]]):
                hit[s] = True
                if found is not None:
                    found.append((category, self._geoms[pairs.a[p]].link, self._geoms[j].link))
        return hit

    def _first_hits(self, pairs, placed_a, placed_b, rows_a, rows_b) -> np.ndarray:
        """``(len(rows_b),)`` bool: some pair of ``pairs`` collides (arguments as
        :func:`_candidates`'). fcl tests each state's nearest untested candidate in rounds, until
        the state hits or has none left, so a colliding state mostly costs one test."""
        hit = np.zeros(len(rows_b), dtype=bool)
        s, p, Ta, Tb, gap = _candidates(pairs, placed_a, placed_b, rows_a, rows_b)
        order = np.lexsort((gap, s))
        s, p, Ta, Tb = s[order], p[order], Ta[order], Tb[order]
        while len(s):
            first = np.ones(len(s), dtype=bool)
            first[1:] = s[1:] != s[:-1]
            k = np.nonzero(first)[0]
            hit[s[k]] |= self._collide_many(pairs.a[p[k]], Ta[k], pairs.b[p[k]], Tb[k])
            keep = ~first & ~hit[s]
            s, p, Ta, Tb = s[keep], p[keep], Ta[keep], Tb[keep]
        return hit

    def _arm_checks(self, arm, placed, object_poses, found=None, operations=None):
        """One arm's categories for ``n`` placed states: ``arm_object``, ``self_collision``,
        ``table`` ``(n,)`` and ``tool_ops``, ``cover_ops`` ``(n, n_ops)`` bool arrays."""
        spec = self._arms[arm]
        poses, centres = placed
        n = len(poses)
        out = {}

        def narrow(candidates, target, other, world_of, category, name_of):
            for s, k, *o in zip(*candidates):
                cell = (s, *o)
                if target[cell] and found is None:
                    continue
                if self._collide(spec.geoms[k], poses[s, k], other(o), world_of(s, o)):
                    target[cell] = True
                    if found is not None:
                        found.append((category(k), self._geoms[spec.geoms[k]].link, name_of(o)))

        # the object: spheres against its bounding box, in the object frame
        inv = np.linalg.inv(object_poses)
        local = np.einsum("nij,ngj->ngi", inv[:, :3, :3], centres) + inv[:, None, :3, 3]
        lo, hi = self._object_box
        gap = np.linalg.norm(np.maximum(0, np.maximum(lo - local, local - hi)), axis=2) - spec.radii
        out["arm_object"] = np.zeros(n, dtype=bool)
        narrow(np.nonzero(gap <= 0), out["arm_object"], lambda o: self._object,
               lambda s, o: object_poses[s], lambda k: "arm_object", lambda o: "object")

        out["self_collision"] = self._pair_hits(self._self_pairs[arm], placed, placed, found,
                                                "self_collision")
        out["table"] = self._pair_hits(self._static_pairs[arm], None, placed, found, "table")
        if self._table is not None:
            table, middle, half = self._table
            gap = np.linalg.norm(np.maximum(np.abs(centres - middle) - half, 0), axis=2)
            narrow(np.nonzero(gap <= spec.radii), out["table"], lambda o: table,
                   lambda s, o: None, lambda k: "table", lambda o: "table")

        # keep-out cylinders: spheres against each tool axis segment
        start, end = self.tool_segments
        ops = np.arange(self.n_ops) if operations is None else operations
        R, t = object_poses[:, :3, :3], object_poses[:, None, :3, 3]
        a_w = np.einsum("nij,kj->nki", R, start[ops]) + t
        b_w = np.einsum("nij,kj->nki", R, end[ops]) + t
        d = _segment_distance(centres[:, :, None], a_w[:, None], b_w[:, None])  # (n, G, ops)
        near = np.nonzero(d <= spec.radii[None, :, None] + self.tool_radius)
        blocked = np.zeros((n, self.n_ops), dtype=bool)
        cover = np.zeros((n, self.n_ops), dtype=bool)
        fingers = spec.is_finger[near[1]]
        for target, mask in ((blocked, ~fingers), (cover, fingers)):
            s_, k_, o_ = (v[mask] for v in near)
            narrow((s_, k_, ops[o_]), target, lambda o: self._tools[o[0]][0],
                   lambda s, o: object_poses[s] @ self._tools[o[0]][1],
                   lambda k: "fingers_cover_operation" if spec.is_finger[k] else "tool",
                   lambda o: f"tool zone of operation {o[0]}")
        out["tool_ops"], out["cover_ops"] = blocked, cover
        return out

    def _object_static_hits(self, object_poses, found=None):
        """``(n,)`` bool: the object touches the table or a static link."""
        others = [(self._objects[i], T, self._geoms[i].link) for i, T in self._static]
        if self._table is not None:
            others.append((self._table[0], None, "table"))
        hit = np.zeros(len(object_poses), dtype=bool)
        import fcl

        for s, T in enumerate(object_poses):
            self._object.setTransform(fcl.Transform(T[:3, :3], T[:3, 3]))
            for other, To, name in others:
                if To is not None:
                    other.setTransform(fcl.Transform(To[:3, :3], To[:3, 3]))
                if fcl.collide(self._object, other, self._request, fcl.CollisionResult()) > 0:
                    hit[s] = True
                    if found is None:
                        break
                    found.append(("table", "object", name))
        return hit

    # ------------------------------------------------------------------------------------------
    # public checks

    def configuration_collisions(self, q_left, q_right, object_poses, widths, *,
                                 holding=("left", "right"), operations=None) -> CollisionReport:
        """Collisions of ``n`` dual-arm states, by default configurations where both grippers hold
        the object.

        Args:
          q_left, q_right: ``(n, n_dof)`` joint angles [rad].
          object_poses: ``(n, 4, 4)`` object poses in the world.
          widths: ``(n, 2)`` finger openings of the left and right gripper [m]: the grasp widths
            of holding grippers (see :meth:`state_in_collision`).
          holding: the arms that hold the object in every state.
          operations: indices of the operations whose keep-out cylinders count (default all;
            the others' columns of ``blocked_operations`` are False).

        Returns:
          :class:`CollisionReport`. Each arm's own categories are computed once per distinct
          (joint angles, object pose, width), the arm-arm test once per state.
        """
        q_left, q_right, object_poses, widths = self._check_states(q_left, q_right, object_poses,
                                                                   widths)
        ops = self._check_holding_and_operations(holding, operations)
        n = len(q_left)
        per_arm, placed, rows = {}, {}, {}
        for a, (arm, q) in enumerate((("left", q_left), ("right", q_right))):
            key = np.concatenate([q, object_poses.reshape(n, 16), widths[:, a:a + 1]], axis=1)
            first, inverse = _unique_rows(key)
            unique = self._place(arm, q[first], widths[first, a], arm in holding)
            checks = self._arm_checks(arm, unique, object_poses[first], operations=ops)
            per_arm[arm] = {k: v[inverse] for k, v in checks.items()}
            placed[arm], rows[arm] = unique, inverse
        first, inverse = _unique_rows(object_poses.reshape(n, 16))
        object_static = self._object_static_hits(object_poses[first])[inverse]
        arm_arm = self._pair_hits(self._arm_arm_pairs, placed["left"], placed["right"],
                                  rows=(rows["left"], rows["right"]))
        left, right = per_arm["left"], per_arm["right"]
        blocked = left["tool_ops"] | right["tool_ops"]
        cover = left["cover_ops"] | right["cover_ops"]
        report = dict(
            arm_object=left["arm_object"] | right["arm_object"],
            arm_arm=arm_arm,
            self_collision=left["self_collision"] | right["self_collision"],
            table=left["table"] | right["table"] | object_static,
            tool=blocked.any(axis=1),
            fingers_cover_operation=cover.any(axis=1),
            blocked_operations=blocked | cover,
        )
        report["in_collision"] = np.any([report[c] for c in CATEGORIES], axis=0)
        return CollisionReport(**report)

    def state_in_collision(self, q_left, q_right, object_pose, widths, *,
                           holding=("left", "right"), operations=None) -> bool:
        """Whether one state collides (every category), for motion planning.

        Args:
          q_left, q_right: ``(n_dof,)`` joint angles [rad].
          object_pose: ``(4, 4)`` object pose in the world.
          widths: ``(2,)`` finger openings of the left and right gripper [m]: a holding gripper's
            grasp width (its fingers may touch the object there), a free gripper's opening (it may
            not touch the object at all).
          holding: the arms that hold the object.
          operations: indices of the operations whose keep-out cylinders count (default all).
        """
        return bool(self._state(q_left, q_right, object_pose, widths, holding, operations, None))

    def state_collisions(self, q_left, q_right, object_pose, widths, *,
                         holding=("left", "right"), operations=None) -> list:
        """Every colliding pair of one state as ``(category, name_a, name_b)``: link names, or
        ``"object"``, ``"table"``, ``"tool zone of operation k"``; arguments as
        :meth:`state_in_collision`'s. Empty when the state is collision-free."""
        found = []
        self._state(q_left, q_right, object_pose, widths, holding, operations, found)
        return found

    def state_clearance(self, q_left, q_right, object_pose, widths, *, holding=("left", "right"),
                        operations=None, cutoff: float = 0.05) -> float:
        """The smallest distance [m] between two checked bodies of one state (every pair of
        :meth:`state_in_collision`), 0 when it collides, ``cutoff`` when none is nearer."""
        if self.state_in_collision(q_left, q_right, object_pose, widths, holding=holding,
                                   operations=operations):
            return 0.0
        import fcl

        q_left, q_right, pose, widths = self._check_states(q_left, q_right, object_pose, widths)
        ops = self._check_holding_and_operations(holding, operations)
        placed = {arm: self._place(arm, q, widths[:, a], arm in holding)
                  for a, (arm, q) in enumerate((("left", q_left), ("right", q_right)))}
        best = float(cutoff)
        request = fcl.DistanceRequest()

        def distance(i, Ti, other, To, bound):
            nonlocal best
            if bound >= best:
                return
            a = self._objects[i]
            a.setTransform(fcl.Transform(Ti[:3, :3], Ti[:3, 3]))
            if To is not None:
                other.setTransform(fcl.Transform(To[:3, :3], To[:3, 3]))
            best = min(best, float(fcl.distance(a, other, request, fcl.DistanceResult())))

        pairs = [(self._self_pairs["left"], placed["left"], placed["left"]),
                 (self._self_pairs["right"], placed["right"], placed["right"]),
                 (self._arm_arm_pairs, placed["left"], placed["right"]),
                 (self._static_pairs["left"], None, placed["left"]),
                 (self._static_pairs["right"], None, placed["right"])]
        for pair_set, placed_a, (poses_b, centres_b) in pairs:
            if placed_a is None:
                poses_a, centres_a = pair_set.static
                ka = np.arange(len(pair_set.a))
            else:
                poses_a, centres_a = placed_a[0][0], placed_a[1][0]
                ka = pair_set.ka
            gap = (np.linalg.norm(centres_a[ka] - centres_b[0, pair_set.kb], axis=1)
                   - pair_set.reach)
            for p in np.argsort(gap):
                distance(pair_set.a[p], poses_a[ka[p]], self._objects[pair_set.b[p]],
                         poses_b[0, pair_set.kb[p]], gap[p])
        T = pose[0]
        start, end = self.tool_segments
        for arm, (poses, centres) in placed.items():
            spec = self._arms[arm]
            local = (centres[0] - T[:3, 3]) @ T[:3, :3]
            lo, hi = self._object_box
            gap = np.linalg.norm(np.maximum(0, np.maximum(lo - local, local - hi)), axis=1)
            for k in np.argsort(gap - spec.radii):
                distance(spec.geoms[k], poses[0, k], self._object, T, gap[k] - spec.radii[k])
            if self._table is not None:
                table, middle, half = self._table
                gap = np.linalg.norm(np.maximum(np.abs(centres[0] - middle) - half, 0), axis=1)
                for k in range(len(spec.geoms)):
                    distance(spec.geoms[k], poses[0, k], table, None, gap[k] - spec.radii[k])
            a_w = start[ops] @ T[:3, :3].T + T[:3, 3]
            b_w = end[ops] @ T[:3, :3].T + T[:3, 3]
            d = _segment_distance(centres[0][:, None], a_w[None], b_w[None])  # (G, ops)
            for k, o in zip(*np.nonzero(d - spec.radii[:, None] - self.tool_radius < best)):
                tool, local_T = self._tools[ops[o]]
                distance(spec.geoms[k], poses[0, k], tool, T @ local_T,
                         d[k, o] - spec.radii[k] - self.tool_radius)
        self._object.setTransform(fcl.Transform(T[:3, :3], T[:3, 3]))
        others = [(self._objects[i], Ts) for i, Ts in self._static]
        if self._table is not None:
            others.append((self._table[0], None))
        for other, Ts in others:
            if Ts is not None:
                other.setTransform(fcl.Transform(Ts[:3, :3], Ts[:3, 3]))
            best = min(best, float(fcl.distance(self._object, other, request,
                                                fcl.DistanceResult())))
        return best

    def require_free(self, q_left, q_right, object_pose, widths, *, holding=("left", "right"),
                     operations=None, what: str = "state") -> None:
        """Raise ``ValueError`` naming every colliding pair of one state (``what`` names it in the
        message, e.g. "start configuration"); arguments as :meth:`state_in_collision`'s."""
        found = self.state_collisions(q_left, q_right, object_pose, widths, holding=holding,
                                      operations=operations)
        if found:
            pairs = "; ".join(f"{a} vs {b} ({category})" for category, a, b in found[:6])
            more = f" and {len(found) - 6} more" if len(found) > 6 else ""
            raise ValueError(f"{what} is in collision: {pairs}{more}")

    def _state(self, q_left, q_right, object_pose, widths, holding, operations, found):
        q_left, q_right, pose, widths = self._check_states(q_left, q_right, object_pose, widths)
        ops = self._check_holding_and_operations(holding, operations)
        placed = {}
        for a, (arm, q) in enumerate((("left", q_left), ("right", q_right))):
            # a motion planner moves one arm while the other keeps its state: reuse that arm's
            # placement and own checks from the previous call
            key = (q.tobytes(), widths[:, a].tobytes(), pose.tobytes(), arm in holding,
                   ops.tobytes())
            last = self._last_arm.get(arm)
            if found is None and last is not None and last[0] == key:
                placed[arm], collides = last[1], last[2]
            else:
                placed[arm] = self._place(arm, q, widths[:, a], arm in holding)
                checks = self._arm_checks(arm, placed[arm], pose, found, ops)
                collides = any(v.any() for v in checks.values())
                if found is None:
                    self._last_arm[arm] = (key, placed[arm], collides)
            if found is None and collides:
                return True
        hit = self._pair_hits(self._arm_arm_pairs, placed["left"], placed["right"], found,
                              "arm_arm")[0]
        hit |= self._object_static_hits(pose, found)[0]
        return bool(found) if found is not None else bool(hit)

    def _check_holding_and_operations(self, holding, operations):
        if isinstance(holding, str) or set(holding) - {"left", "right"}:
            raise ValueError(f"holding must be a tuple of 'left' and/or 'right'; got {holding!r}")
        ops = np.arange(self.n_ops) if operations is None else np.asarray(operations, dtype=int)
        ops = ops.reshape(-1)
        bad = ops[(ops < 0) | (ops >= self.n_ops)]
        if len(bad):
            raise ValueError(f"operation index {int(bad[0])} out of range for {self.n_ops} "
                             "operations")
        return ops

    def _check_states(self, q_left, q_right, object_poses, widths):
        dof = len(self._arms["left"].joint_names)
        q_left = np.asarray(q_left, dtype=float)
        q_left = q_left.reshape(-1, dof) if q_left.size % dof == 0 and q_left.size else q_left
        n = len(q_left) if q_left.ndim == 2 else 0
        shapes = {"q_left": (n, dof), "q_right": (n, dof), "object_poses": (n, 4, 4),
                  "widths": (n, 2)}
        values = {"q_left": q_left}
        for name, value in (("q_right", q_right), ("object_poses", object_poses),
                            ("widths", widths)):
            value = np.asarray(value, dtype=float)
            values[name] = value.reshape(shapes[name]) if value.size == np.prod(shapes[name]) \
                else value
        for name, value in values.items():
            if n == 0 or value.shape != shapes[name]:
                raise ValueError(f"{name} must have shape {shapes[name]} (n states, n_dof = {dof});"
                                 f" got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"{name} contains NaN or inf")
        if np.any(values["widths"] < 0):
            raise ValueError(f"widths must be >= 0; got {values['widths'].min()}")
        return values["q_left"], values["q_right"], values["object_poses"], values["widths"]


def _frame_with_z(z):
    """``(3, 3)`` rotation whose third column is the unit vector ``z``."""
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _segment_distance(p, a, b):
    """Distances ``(...)`` from points ``p (..., 3)`` to segments ``a b (..., 3)``."""
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=-1) / np.sum(ab * ab, axis=-1), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def segment_segment_distance(p0, p1, q0, q1):
    """Distances ``(...)`` between segments ``p0 p1`` and ``q0 q1 (..., 3)`` (either may be a
    point), by minimising over the segment parameters (Ericson, Real-Time Collision Detection,
    5.1.9)."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.sum(d1 * d1, axis=-1)
    e = np.sum(d2 * d2, axis=-1)
    f = np.sum(d2 * r, axis=-1)
    c = np.sum(d1 * r, axis=-1)
    b = np.sum(d1 * d2, axis=-1)
    tiny = 1e-12
    a_ok, e_ok = a > tiny, e > tiny
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > tiny * np.maximum(a * e, tiny),
                     np.clip((b * f - c * e) / denom, 0.0, 1.0), 0.0)
        s = np.where(e_ok, s, np.clip(-c / np.where(a_ok, a, 1.0), 0.0, 1.0))
        t = np.where(e_ok, (b * s + f) / np.where(e_ok, e, 1.0), 0.0)
        # t outside [0, 1]: clamp it and recompute s for the clamped t
        t_clamped = np.clip(t, 0.0, 1.0)
        s = np.where(e_ok & (t != t_clamped),
                     np.clip((t_clamped * b - c) / np.where(a_ok, a, 1.0), 0.0, 1.0), s)
    s = np.where(a_ok, s, 0.0)
    t = t_clamped
    return np.linalg.norm(p0 + s[..., None] * d1 - q0 - t[..., None] * d2, axis=-1)


def _unique_rows(key):
    """``(first, inverse)``: row ``i`` of ``key (n, d)`` equals row ``first[inverse[i]]``, and
    the rows ``first`` differ. Rows are grouped by a projection (one sort of ``n`` numbers, not a
    lexicographic sort of ``n x d``); should two different rows share it, by a full row sort."""
    weights = np.random.default_rng(0).normal(size=key.shape[1])
    _, first, inverse = np.unique(key @ weights, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    if not np.array_equal(key[first][inverse], key):
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        inverse = inverse.reshape(-1)
    return first, inverse


_FORKED_JOB = None  # what forked workers of _map_chunks read: inherited, never pickled


def workers_for(n_states: int) -> int:
    """Processes that check ``n_states`` states: one below ``PARALLEL_MIN_STATES`` (a pool's
    start-up would dominate) or where processes cannot be forked, else every usable core."""
    import multiprocessing

    if n_states < PARALLEL_MIN_STATES or "fork" not in multiprocessing.get_all_start_methods():
        return 1
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(cores or 1, -(-n_states // CHUNK_STATES)))


def _chunk_hits(lo):
    scene, pairs, placed_a, placed_b, rows_a, rows_b = _FORKED_JOB
    chunk = slice(lo, lo + CHUNK_STATES)
    return scene._first_hits(pairs, placed_a, placed_b, rows_a[chunk], rows_b[chunk])


def _map_chunks(job, n):
    """:meth:`CollisionScene._first_hits` of ``job = (scene, pairs, placed_a, placed_b, rows_a,
    rows_b)`` in chunks of ``CHUNK_STATES`` states, on :func:`workers_for` forked processes: a
    list of ``(chunk,)`` bool arrays in state order."""
    global _FORKED_JOB
    import multiprocessing

    starts = range(0, n, CHUNK_STATES)
    _FORKED_JOB = job
    try:
        workers = workers_for(n)
        if workers == 1:
            return [_chunk_hits(lo) for lo in starts]
        with warnings.catch_warnings():
            # JAX warns on every fork of a process that imported it; these workers run NumPy
            # and fcl only, never JAX, and exit with the pool
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called",
                                    category=RuntimeWarning)
            with multiprocessing.get_context("fork").Pool(workers) as pool:
                return pool.map(_chunk_hits, starts, chunksize=1)
    finally:
        _FORKED_JOB = None


def _candidates(pairs, placed_a, placed_b, rows_a, rows_b):
    """The pairs of ``pairs`` that may touch in states whose geoms are rows ``rows_a`` of
    ``placed_a`` and ``rows_b`` of ``placed_b`` (``(poses, centres)`` of :meth:`_place`):
    bounding spheres overlap, and bounding capsules too where ``pairs`` has them. Returns
    ``(s, p, Ta, Tb, gap)``: state positions in ``rows_*`` ``(k,)``, pair indices ``(k,)``, the
    two geoms' world poses ``(k, 4, 4)`` and a lower bound of their distance ``(k,)`` [m]."""
    (poses_a, centres_a), (poses_b, centres_b) = placed_a, placed_b
    # one coordinate at a time, gathered by flat index into reused buffers: the (chunk, m) pass
    # over every pair is what this check's time goes to
    ia = rows_a[:, None] * centres_a.shape[1] + pairs.ka
    ib = rows_b[:, None] * centres_b.shape[1] + pairs.kb
    d2, dx = np.zeros(ia.shape), np.empty(ia.shape)
    for x in range(3):
        np.take(np.ascontiguousarray(centres_a[..., x]), ia, out=dx)
        dx -= np.take(np.ascontiguousarray(centres_b[..., x]), ib)
        dx *= dx
        d2 += dx
    s, p = np.nonzero(d2 <= (pairs.reach + _PRUNE_MARGIN) ** 2)
    gap = np.sqrt(d2[s, p]) - pairs.reach[p]
    if pairs.capsule_reach is not None and len(s):
        used_a, used_b = np.unique(rows_a), np.unique(rows_b)
        ends_a = _capsule_ends(poses_a, used_a, pairs.segments_a)
        ends_b = _capsule_ends(poses_b, used_b, pairs.segments_b)
        ea = ends_a[np.searchsorted(used_a, rows_a[s]), pairs.ka[p]]  # (k, 2, 3)
        eb = ends_b[np.searchsorted(used_b, rows_b[s]), pairs.kb[p]]
        gap = segment_segment_distance(ea[:, 0], ea[:, 1], eb[:, 0], eb[:, 1]) \
            - pairs.capsule_reach[p]
        near = gap <= 0
        s, p, gap = s[near], p[near], gap[near]
    Ta = poses_a[rows_a[s], pairs.ka[p]]
    Tb = poses_b[rows_b[s], pairs.kb[p]]
    return s, p, Ta, Tb, gap


def _capsule_ends(poses, rows, segments):
    """World ends ``(len(rows), G, 2, 3)`` of capsule axes ``segments (G, 2, 3)`` of geoms at
    ``poses[rows] (len(rows), G, 4, 4)``."""
    T = poses[rows]
    return np.einsum("ngij,gej->ngei", T[..., :3, :3], segments) + T[:, :, None, :3, 3]


def collision_scene(robot, obj, operations, *, table=None, tool_radius: float = 0.03,
                    tool_length: float = 0.30, gripper=None) -> CollisionScene:
    """A :class:`CollisionScene` of ``robot`` (a ``kinematics.Robot``), the object ``obj`` and the
    keep-out cylinders of ``operations`` (object frame).

    Args:
      table: a :class:`Table` (or ``(center, size)``), or None.
      tool_radius, tool_length: the keep-out cylinder [m].
      gripper: the ``grasps.Gripper`` (its ``clearance``), default ``Gripper()``.
    """
    return CollisionScene(robot, obj, operations, table=table, tool_radius=tool_radius,
                          tool_length=tool_length, gripper=gripper)


def configuration_report(scene: CollisionScene, configs, grasps, reach) -> CollisionReport:
    """:meth:`CollisionScene.configuration_collisions` of dual-arm configurations.

    Args:
      configs: ``grasps.Configurations`` (pose, left grasp, right grasp) triples.
      grasps: the ``grasps.Grasps`` they index (their widths open the fingers).
      reach: the ``kinematics.Reachability`` whose IK solutions place the arms.
    """
    p, left, right = configs.pose_index, configs.left, configs.right
    if len(p) == 0:
        empty = np.zeros(0, dtype=bool)
        return CollisionReport(*([empty] * 6), np.zeros((0, scene.n_ops), dtype=bool), empty)
    widths = np.stack([grasps.widths[left], grasps.widths[right]], axis=1)
    return scene.configuration_collisions(reach.q_left[p, left], reach.q_right[p, right],
                                          reach.object_poses[p], widths)
