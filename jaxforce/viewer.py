"""An interactive 3D viewer of a plan as one standalone HTML file.

:func:`write_viewer` reads a ``jaxforce.plan/2`` plan (its robot URDF, object, operations, scene,
grasps and the trajectories of its steps) and writes a single HTML file that opens offline in a
browser: three.js (vendored in ``viewer_assets/``), a small app, the robot's collision meshes
once and every link's world pose at every shown waypoint are all inside it.

The robot's link poses are computed here, on the host, with pytorch-kinematics from the URDF the
plan names; the page only places meshes. Meshes travel as base64 float32 vertices and uint32
triangle indices, poses as base64 float32 ``(n_frames, n_links, 7)`` (position, quaternion xyzw).
"""

from __future__ import annotations

import base64
import json
import re
from importlib import resources
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .collisions import collision_scene
from .kinematics import load_robot
from .objects import Object
from .operations import Operations
from .planner import read_plan_file

__all__ = ["MAX_FRAMES", "ViewerData", "viewer_data", "viewer_html", "write_viewer"]

# Waypoints kept for the timeline. 30 links x 7 float32 each is ~1.1 KB of base64 a frame, so
# 4000 frames keep the default plan's file a few MB (the page interpolates between frames).
MAX_FRAMES = 4000

_STEP_KINDS = ("approach", "operation", "move_object", "release", "move_gripper", "close")


class ViewerData(NamedTuple):
    """What the page receives, ready for JSON.

    Attributes:
      scene: dict of plain lists and numbers: object, operations, scene, grasps, steps (kind, op,
        arm, configuration, start/end frame), the links' names and arms.
      meshes: ``{link: (vertices (n_v, 3) float32 link frame [m], faces (n_f, 3) uint32)}``.
      times: ``(n_frames,)`` float32 seconds from the start of the plan.
      link_poses: ``(n_frames, n_links, 7)`` float32 world frame: position [m], quaternion xyzw.
      object_poses: ``(n_frames, 7)`` float32 world frame, the same layout.
      frame_steps: ``(n_frames,)`` int32, the step each frame belongs to.
    """

    scene: dict
    meshes: dict
    times: np.ndarray
    link_poses: np.ndarray
    object_poses: np.ndarray
    frame_steps: np.ndarray


def write_viewer(plan, out_path, *, config: int | None = None,
                 max_frames: int = MAX_FRAMES) -> Path:
    """Write the viewer of ``plan`` to ``out_path`` and return that path.

    Args:
      plan: a path to a ``plan.json`` or the plan's dict. Relative paths in it (the URDF, an
        object mesh) resolve against the plan file's folder, or for a dict against the folder
        of ``out_path``.
      out_path: the HTML file to write.
      config: show only configuration ``config`` (operation ``config``'s configuration, the
        first waypoint of its operation step) instead of the whole plan.
      max_frames: the most waypoints kept on the timeline; longer plans are thinned evenly,
        keeping every step's first and last waypoint.

    Raises:
      ValueError: a plan of another schema, a missing or malformed field, a URDF or mesh file
        that does not exist, a ``config`` out of range.
    """
    out_path = Path(out_path)
    base_dir = Path(plan).parent if isinstance(plan, (str, Path)) else out_path.parent
    html = viewer_html(plan, config=config, max_frames=max_frames, base_dir=base_dir)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(html, encoding="utf-8")
    return out_path


def viewer_html(plan, *, config: int | None = None, max_frames: int = MAX_FRAMES,
                base_dir=None) -> str:
    """The viewer page of ``plan`` as one HTML string (arguments as :func:`write_viewer`;
    ``base_dir`` resolves the plan's relative paths, default the plan file's folder or the
    working directory)."""
    data = viewer_data(plan, config=config, max_frames=max_frames, base_dir=base_dir)
    payload = dict(data.scene)
    payload["meshes"] = {name: {"vertices": _b64(v), "faces": _b64(f)}
                         for name, (v, f) in data.meshes.items()}
    payload["times"] = _b64(data.times)
    payload["link_poses"] = _b64(data.link_poses)
    payload["object_poses"] = _b64(data.object_poses)
    payload["frame_steps"] = _b64(data.frame_steps)
    payload["n_frames"] = int(len(data.times))
    text = json.dumps(payload, separators=(",", ":"))
    # Inside <script>, "</" could close the element; JSON allows the escaped form.
    text = text.replace("</", "<\\/")
    assets = resources.files("jaxforce") / "viewer_assets"
    fills = {"/*@THREE@*/": (assets / "three.min.js").read_text(encoding="utf-8"),
             "/*@APP@*/": (assets / "viewer.js").read_text(encoding="utf-8"),
             "@DATA@": text, "@TITLE@": _html_escape(payload["title"])}
    template = (assets / "viewer.html").read_text(encoding="utf-8")
    # One pass, so that no placeholder is looked for inside an inserted script.
    return re.sub("|".join(re.escape(k) for k in fills), lambda m: fills[m.group(0)], template)


def viewer_data(plan, *, config: int | None = None, max_frames: int = MAX_FRAMES,
                base_dir=None) -> ViewerData:
    """The arrays and scene description the page shows (arguments as :func:`viewer_html`)."""
    plan, name, base_dir = _read_plan(plan, base_dir)
    if max_frames < 2:
        raise ValueError(f"max_frames must be at least 2, got {max_frames}")
    robot = _field(plan, "robot", dict, name)
    urdf_path = _resolve(_field(robot, "urdf", str, f"{name}: robot"), base_dir)
    if not urdf_path.is_file():
        raise ValueError(f"{name}: the robot URDF {urdf_path} does not exist")
    joint_names = [str(j) for j in _field(robot, "joint_names", list, f"{name}: robot")]
    finger_names = [str(j) for j in robot.get("finger_joint_names", [])]
    steps = _field(plan, "steps", list, name)
    if not steps:
        raise ValueError(f"{name}: 'steps' is empty")

    q, widths, object_poses, times, frame_steps, step_frames = _trajectories(
        steps, len(joint_names), name)
    if config is not None:
        frame = _config_frame(steps, step_frames, config, name)
        keep = np.array([frame])
    else:
        keep = _thin(step_frames, len(times), max_frames)
    q, widths, object_poses, times, frame_steps = (
        a[keep] for a in (q, widths, object_poses, times, frame_steps))

    model = _Urdf(urdf_path, *(_field(robot, k, str, f"{name}: robot")
                               for k in ("left_link", "right_link")))
    meshes = model.meshes()
    links = list(meshes)
    link_poses = model.link_poses(links, joint_names, finger_names, q, widths)
    arms = model.link_arms(links, joint_names)

    object_record, solid = _object(plan, base_dir, name)
    operations, scene_record = _operations(plan, name), _scene(plan)
    segments = _tool_segments(model.robot, solid, operations, scene_record)
    for k, op in enumerate(operations):
        op["keepout"] = None if segments is None else segments[k].tolist()
    scene = {
        "title": f"jaxforce plan: {plan.get('task', '')}".rstrip(": ")
                 + ("" if config is None else f", configuration {config}"),
        "links": links,
        "link_arms": [arms[link] for link in links],
        "object": object_record,
        "operations": operations,
        "scene": scene_record,
        "grasps": _grasps(plan, name),
        "steps": [_step(s, i, frame_steps) for i, s in enumerate(steps)],
    }
    return ViewerData(scene, meshes, times.astype(np.float32), link_poses.astype(np.float32),
                      _pose7(object_poses).astype(np.float32), frame_steps.astype(np.int32))


def _read_plan(plan, base_dir):
    plan, name, base = read_plan_file(plan)
    return plan, name, Path(base_dir) if base_dir is not None else base


def _field(d, key, kind, where):
    if key not in d:
        raise ValueError(f"{where}: missing field {key!r}")
    if not isinstance(d[key], kind):
        raise ValueError(f"{where}: field {key!r} must be a {kind.__name__}, got "
                         f"{type(d[key]).__name__}")
    return d[key]


def _resolve(path, base_dir):
    path = Path(path[len("file://"):] if path.startswith("file://") else path)
    return path if path.is_absolute() else Path(base_dir) / path


def _trajectories(steps, n_joints, name):
    """All steps' waypoints concatenated, and each step's ``(first, end)`` frame range."""
    qs, ws, ps, ts, owner, ranges = [], [], [], [], [], []
    start, last_t = 0, -np.inf
    for i, step in enumerate(steps):
        where = f"{name}: steps[{i}]"
        if not isinstance(step, dict):
            raise ValueError(f"{where} must be an object")
        kind = step.get("kind")
        if kind not in _STEP_KINDS:
            raise ValueError(f"{where}: kind {kind!r} is not one of {_STEP_KINDS}")
        traj = _field(step, "trajectory", dict, where)
        t = _array(traj, "t", (-1,), where)
        n = len(t)
        q = _array(traj, "q", (n, n_joints), where)
        pose = _array(traj, "object_pose", (n, 4, 4), where)
        width = _array(traj, "gripper_width", (n, 2), where)
        if n and t[0] < last_t:
            raise ValueError(f"{where}: trajectory t starts before the previous step ends")
        if n > 1 and np.any(np.diff(t) < 0):
            raise ValueError(f"{where}: trajectory t decreases")
        qs.append(q)
        ws.append(width)
        ps.append(pose)
        ts.append(t)
        owner.append(np.full(n, i))
        ranges.append((start, start + n))
        start += n
        last_t = t[-1] if n else last_t
    if start == 0:
        raise ValueError(f"{name}: no step has a waypoint")
    return (np.concatenate(qs), np.concatenate(ws), np.concatenate(ps), np.concatenate(ts),
            np.concatenate(owner), ranges)


def _array(d, key, shape, where):
    try:
        a = np.asarray(_field(d, key, list, where), dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: trajectory {key!r} is not a numeric array") from None
    if a.size == 0 and shape[0] in (-1, 0):
        a = a.reshape((0,) + tuple(shape[1:]))
    if a.ndim != len(shape) or any(s not in (-1, n) for s, n in zip(shape, a.shape)):
        raise ValueError(f"{where}: trajectory {key!r} has shape {a.shape}, expected "
                         f"{tuple('n' if s == -1 else s for s in shape)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: trajectory {key!r} has non-finite values")
    return a


def _thin(step_frames, n, max_frames):
    """Frame indices kept: an even spread plus every step's first and last waypoint."""
    ends = [f for a, b in step_frames if b > a for f in (a, b - 1)]
    if n <= max_frames:
        return np.arange(n)
    spread = np.linspace(0, n - 1, max(max_frames - len(ends), 2)).round().astype(int)
    return np.unique(np.concatenate([spread, np.asarray(ends, dtype=int)]))


def _config_frame(steps, step_frames, config, name):
    ops = sorted({s.get("op") for s in steps if s.get("kind") == "operation"
                  and isinstance(s.get("op"), int)})
    for i, step in enumerate(steps):
        if step.get("kind") == "operation" and step.get("op") == config:
            first, end = step_frames[i]
            if end > first:
                return first
            raise ValueError(f"{name}: the operation step of configuration {config} "
                             f"(steps[{i}]) has no waypoint")
    raise ValueError(f"{name}: no configuration {config}; the plan's operation steps are "
                     f"{ops}")


def _step(step, i, frame_steps):
    """A step's label data and its first and last kept frame (``None`` if none is kept)."""
    kept = np.flatnonzero(frame_steps == i)
    first = int(kept[0]) if len(kept) else None
    last = int(kept[-1]) if len(kept) else None
    configuration = step.get("configuration") or {}
    return {"kind": step["kind"], "op": step.get("op"), "arm": step.get("arm"),
            "configuration": {k: configuration.get(k) for k in ("pose", "left", "right", "margin")},
            "first": first, "last": last}


def _pose7(poses):
    """``(n, 4, 4)`` homogeneous transforms -> ``(n, 7)`` position and quaternion xyzw."""
    from scipy.spatial.transform import Rotation

    poses = np.asarray(poses, dtype=float).reshape(-1, 4, 4)
    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    return np.concatenate([poses[:, :3, 3], quat], axis=1)


def _object(plan, base_dir, name):
    """The page's object record and the :class:`objects.Object` (its mass as the plan's or
    1 kg: only its shape is used)."""
    obj = _field(plan, "object", dict, name)
    shape = obj.get("shape")
    out = {"name": str(obj.get("name", "object")), "shape": shape}
    mass = float(obj.get("mass") or 1.0)
    if shape == "box":
        extents = np.asarray(obj.get("extents", []), dtype=float)
        if extents.shape != (3,) or not np.all(extents > 0):
            raise ValueError(f"{name}: object extents must be three positive lengths")
        out["extents"] = extents.tolist()
        solid = Object.box(extents, mass=mass, name=out["name"])
    elif shape == "mesh":
        path = _resolve(_field(obj, "file", str, f"{name}: object"), base_dir)
        if not path.is_file():
            raise ValueError(f"{name}: the object mesh {path} does not exist")
        solid = Object.from_file(path, mass=mass, name=out["name"])
        out["vertices"] = _b64(np.asarray(solid.mesh.vertices, dtype=np.float32))
        out["faces"] = _b64(np.asarray(solid.mesh.faces, dtype=np.uint32))
    else:
        raise ValueError(f"{name}: object shape {shape!r} is neither 'box' nor 'mesh'")
    return out, solid


def _tool_segments(robot, solid, operations, scene):
    """Each operation's keep-out cylinder axis ``(start, end)`` in the object frame, as the
    collision checks place it (``collisions.CollisionScene.tool_segments``), or None without a
    keep-out zone."""
    if not operations or scene["tool_radius"] <= 0 or scene["tool_length"] <= 0:
        return None
    ops = Operations(kinds=tuple(op["kind"] for op in operations),
                     points=np.array([op["point"] for op in operations]),
                     forces=np.array([op["force"] for op in operations]),
                     torques=np.zeros(len(operations)), half_angles=np.zeros(len(operations)))
    start, end = collision_scene(robot, solid, ops, tool_radius=scene["tool_radius"],
                                 tool_length=scene["tool_length"]).tool_segments
    return np.stack([start, end], axis=1)


def _operations(plan, name):
    out = []
    for i, op in enumerate(plan.get("operations", [])):
        where = f"{name}: operations[{i}]"
        point = np.asarray(op.get("point", []), dtype=float)
        direction = np.asarray(op.get("direction", []), dtype=float)
        force = np.asarray(op.get("force", direction), dtype=float)
        prims = np.asarray(op.get("primitives", []), dtype=float).reshape(-1, 3)
        if point.shape != (3,) or direction.shape != (3,) or force.shape != (3,):
            raise ValueError(f"{where}: point, direction and force must be 3-vectors")
        out.append({"index": int(op.get("index", i)), "kind": str(op.get("kind", "")),
                    "point": point.tolist(), "direction": direction.tolist(),
                    "force": force.tolist(), "primitives": _fan_order(prims, force).tolist()})
    return out


def _fan_order(prims, axis):
    """The primitive forces sorted by angle around ``axis``, so the page can draw the cone as a
    triangle fan."""
    if len(prims) < 3:
        return prims
    axis = axis / max(np.linalg.norm(axis), 1e-12)
    u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    return prims[np.argsort(np.arctan2(prims @ v, prims @ u))]


def _scene(plan):
    scene = plan.get("scene") or {}
    table = scene.get("table")
    return {"table": None if not table else {"center": list(map(float, table["center"])),
                                              "size": list(map(float, table["size"]))},
            "tool_radius": float(scene.get("tool_radius", 0.0) or 0.0),
            "tool_length": float(scene.get("tool_length", 0.0) or 0.0)}


def _grasps(plan, name):
    out = {}
    for key, g in (plan.get("grasps") or {}).items():
        frame = np.asarray(g.get("object_frame") if isinstance(g, dict) else g, dtype=float)
        if frame.shape != (4, 4):
            raise ValueError(f"{name}: grasps[{key!r}] object_frame must be 4x4")
        points = np.asarray(g.get("points", []) if isinstance(g, dict) else [], dtype=float)
        out[str(key)] = {"origin": frame[:3, 3].tolist(), "approach": frame[:3, 2].tolist(),
                         "points": points.reshape(-1, 3).tolist()}
    return out


def _b64(a) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def _html_escape(s):
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


class _Urdf:
    """A URDF's collision geometry and forward kinematics (pytorch-kinematics parses it)."""

    def __init__(self, path: Path, left_link: str, right_link: str):
        from pytorch_kinematics.urdf_parser_py.urdf import URDF

        self.path = path
        self.robot = load_robot(path, left_link, right_link, lazy=True)
        self.text = self.robot.urdf_text
        try:
            self.model = URDF.from_xml_string(self.text)
        except Exception as e:  # the parser raises assorted types on bad XML
            raise ValueError(f"cannot parse the robot URDF {path}: {e}") from None

    def meshes(self) -> dict:
        """``{link: (vertices (n_v, 3) float32, faces (n_f, 3) uint32)}`` in each link's frame,
        every collision element of a link merged, for the links that have any."""
        import trimesh

        out = {}
        for link in self.model.links:
            parts = [self._collision_mesh(link.name, c) for c in (link.collisions or [])]
            parts = [p for p in parts if p is not None]
            if parts:
                mesh = trimesh.util.concatenate(parts)
                out[link.name] = (np.asarray(mesh.vertices, dtype=np.float32),
                                  np.asarray(mesh.faces, dtype=np.uint32))
        return out

    def _collision_mesh(self, link, collision):
        import trimesh
        from pytorch_kinematics.urdf_parser_py.urdf import Box, Cylinder, Mesh, Sphere

        g = collision.geometry
        if isinstance(g, Mesh):
            try:
                path = self.robot.mesh_path(g.filename)
            except ValueError as e:
                raise ValueError(f"link {link!r}: {e}") from None
            try:
                mesh = trimesh.load(path, force="mesh")
            except Exception as e:  # trimesh raises assorted types on unreadable files
                raise ValueError(f"robot URDF {self.path}: cannot read the mesh {path}: {e}") \
                    from None
            if g.scale is not None:
                mesh.apply_scale(np.broadcast_to(np.asarray(g.scale, dtype=float), (3,)))
        elif isinstance(g, Box):
            mesh = trimesh.creation.box(g.size)
        elif isinstance(g, Cylinder):
            mesh = trimesh.creation.cylinder(g.radius, g.length, sections=24)
        elif isinstance(g, Sphere):
            mesh = trimesh.creation.icosphere(2, g.radius)
        else:
            return None
        origin = collision.origin
        if origin is not None:
            from scipy.spatial.transform import Rotation

            transform = np.eye(4)
            transform[:3, :3] = Rotation.from_euler("xyz", origin.rpy or [0, 0, 0]).as_matrix()
            transform[:3, 3] = origin.xyz or [0, 0, 0]
            mesh.apply_transform(transform)
        return mesh

    def link_arms(self, links, joint_names) -> dict:
        """``{link: "left" | "right" | "fixed"}``: the arm whose joints (the first or the second
        half of ``joint_names``) move the link, or whose base carries them."""
        half = len(joint_names) // 2
        arm_of_joint = {j: "left" for j in joint_names[:half]}
        arm_of_joint.update({j: "right" for j in joint_names[half:]})
        parent = {j.child: (j.parent, j.name) for j in self.model.joints}
        out = {}
        for link in links:
            arm, node = None, link
            while node in parent:
                node, joint = parent[node]
                arm = arm or arm_of_joint.get(joint)
            out[link] = arm
        for j in self.model.joints:  # an arm's base: the parent link of its first joint
            if j.name in arm_of_joint and out.get(j.parent) is None and j.parent in out:
                out[j.parent] = arm_of_joint[j.name]
        return {link: arm or "fixed" for link, arm in out.items()}

    def link_poses(self, links, joint_names, finger_names, q, widths) -> np.ndarray:
        """``(n, n_links, 7)`` world poses of ``links`` for joint values ``q (n, n_arm_joints)``
        and gripper openings ``widths (n, 2)`` [m], left then right (each finger joint moves half
        the width of the gripper of the arm it is on, within its limits; other joints stay 0)."""
        import pytorch_kinematics as pk
        import torch

        try:
            chain = pk.build_chain_from_urdf(self.text.encode()).to(dtype=torch.float64)
        except Exception as e:  # the parser raises assorted types on bad URDFs
            raise ValueError(f"cannot build the kinematic chain of {self.path}: {e}") from None
        names = chain.get_joint_parameter_names()
        missing = [j for j in joint_names + finger_names if j not in names]
        if missing:
            raise ValueError(f"robot URDF {self.path} has no movable joints {missing}")
        full = np.zeros((len(q), len(names)))
        full[:, [names.index(j) for j in joint_names]] = q
        joints = {j.name: j for j in self.model.joints}
        arms = self.link_arms([joints[j].child for j in finger_names if j in joints], joint_names)
        for j in finger_names:
            arm = arms.get(joints[j].child) if j in joints else None
            if arm not in ("left", "right"):
                raise ValueError(f"robot URDF {self.path}: finger joint {j!r} is on neither arm")
            value = widths[:, 0 if arm == "left" else 1] / 2
            limit = joints[j].limit
            if limit is not None and limit.lower is not None and limit.upper is not None:
                value = np.clip(value, limit.lower, limit.upper)
            full[:, names.index(j)] = value
        frames = chain.forward_kinematics(torch.as_tensor(full, dtype=torch.float64))
        out = np.empty((len(q), len(links), 7))
        for i, link in enumerate(links):
            if link not in frames:
                raise ValueError(f"robot URDF {self.path}: link {link!r} is not in its chain")
            out[:, i] = _pose7(frames[link].get_matrix().detach().numpy())
        return out
