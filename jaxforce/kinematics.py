"""Robot kinematics at the host edge: URDF loading, batched IK, reachability masks and Jacobians.

Everything here runs in torch on the CPU (pytorch-kinematics parses the URDF and solves the IK) and
hands NumPy arrays to the JAX core. Results are cached on disk, keyed by a hash
of every input, because IK over thousands of (pose, grasp, arm) targets is the slowest step of a
plan.

Conventions:
  * world frame = the URDF root link; poses are 4x4 homogeneous transforms;
  * a grasp pose is the gripper frame in the object frame (``grasps.Grasps``): origin midway between
    the pads, x the closing axis, z the approach direction; the IK target of an arm is
    ``object_pose @ grasp_pose``;
  * Jacobians are pytorch-kinematics' geometric Jacobians in the world frame at the gripper frame
    origin, rows ``[linear (3); angular (3)]``, so ``tau = J^T [f; m]`` for a wrench ``[f; m]``
    (force first, as in the README's model section) applied at the gripper origin, expressed in
    the world frame.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = [
    "DEFAULT_BASES",
    "PANDA_DESCRIPTION",
    "FK_ORIENTATION_TOL_DEG",
    "FK_POSITION_TOL",
    "IKSettings",
    "Reachability",
    "Robot",
    "default_cache_dir",
    "default_object_poses",
    "default_robot",
    "load_robot",
    "panda_station_srdf",
    "panda_station_urdf",
    "reachability",
    "rpy_matrix",
    "srdf_disabled_pairs",
]

PANDA_DESCRIPTION = Path(__file__).parent / "robots" / "panda_description"

# (xyz [m], rpy [rad]) of each arm's base (panda_link0) in the world: upright, facing +x (the
# person), 0.6 m apart, 0.8 m up, so both shoulders (joint 2) are at z = 1.133 m.
DEFAULT_BASES = {"left": ((0.0, 0.30, 0.80), (0.0, 0.0, 0.0)),
                 "right": ((0.0, -0.30, 0.80), (0.0, 0.0, 0.0))}

# Every IK solution is checked by forward kinematics against these; failures are unreachable.
FK_POSITION_TOL = 2e-3  # m
FK_ORIENTATION_TOL_DEG = 1.0  # degrees

# Bumped whenever the meaning of cached results changes, so that old caches are never reused.
_CACHE_VERSION = "reach-v1"


class _Arms(NamedTuple):
    """What a :class:`Robot` reads from its URDF: each arm's chain and limits."""

    chain_left: object
    chain_right: object
    tau_max_left: np.ndarray
    tau_max_right: np.ndarray
    q_low_left: np.ndarray
    q_high_left: np.ndarray
    q_low_right: np.ndarray
    q_high_right: np.ndarray


def _read_from_urdf(name):
    return property(lambda self: getattr(self._arms, name),
                    doc=f"``{name}``, read from the URDF on first use.")


@dataclasses.dataclass(frozen=True, eq=False)
class Robot:
    """A dual-arm robot: two serial chains from a common root link to two gripper frames.

    Attributes:
      urdf_text: the URDF source (part of the cache key).
      root_link, left_link, right_link: link names; the gripper links follow the grasp convention
        (origin between the pads, x closing, z approach).
      source: where the URDF came from, for error messages.
      srdf_text: an SRDF whose ``disable_collisions`` pairs the collision checks skip, or None.
      base_dir: folder that relative mesh filenames of the URDF resolve from, or None.

    Read from the URDF on first use (by pytorch-kinematics, whose import of torch takes ~3 s: a
    plan whose IK is all in the cache never needs them); :func:`load_robot` reads them at once
    unless asked not to:
      chain_left, chain_right: ``pytorch_kinematics.SerialChain`` in float64 on the CPU.
      tau_max_left, tau_max_right: ``(n_dof,)`` joint effort limits [N m] from the URDF.
      q_low_left, q_high_left, q_low_right, q_high_right: ``(n_dof,)`` joint position limits [rad].
    """

    urdf_text: str
    root_link: str
    left_link: str
    right_link: str
    source: str = "URDF"
    srdf_text: str | None = None
    base_dir: str | None = None

    @functools.cached_property
    def _arms(self) -> _Arms:
        return _read_arms(self.urdf_text, self.root_link, self.left_link, self.right_link,
                          self.source)

    @functools.cached_property
    def _tree(self):
        import xml.etree.ElementTree as ET

        return ET.fromstring(self.urdf_text)

    chain_left = _read_from_urdf("chain_left")
    chain_right = _read_from_urdf("chain_right")
    tau_max_left = _read_from_urdf("tau_max_left")
    tau_max_right = _read_from_urdf("tau_max_right")
    q_low_left = _read_from_urdf("q_low_left")
    q_high_left = _read_from_urdf("q_high_left")
    q_low_right = _read_from_urdf("q_low_right")
    q_high_right = _read_from_urdf("q_high_right")

    @property
    def n_dof(self) -> int:
        return len(self.tau_max_left)

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The ``2 n_dof`` movable joints of both arms' chains, left (root to tip) then right."""
        return self.arm_joint_names("left") + self.arm_joint_names("right")

    def arm_joint_names(self, arm: str) -> tuple[str, ...]:
        """The movable joints from the root link to ``arm``'s gripper link, root first."""
        tip = {"left": self.left_link, "right": self.right_link}.get(arm)
        if tip is None:
            raise ValueError(f"arm must be 'left' or 'right', got {arm!r}")
        joints = _chain_joints(self._tree, self.root_link, tip, self.source)
        return tuple(j.get("name") for j in joints if j.get("type") != "fixed")

    @property
    def finger_joint_names(self) -> tuple[str, ...]:
        """The movable joints outside both arm chains (the grippers' fingers), in URDF order."""
        arms = set(self.joint_names)
        return tuple(j.get("name") for j in self._tree.iterfind("joint")
                     if j.get("type") != "fixed" and j.get("name") not in arms)

    @property
    def disabled_collision_pairs(self) -> frozenset:
        """Sorted ``(link_a, link_b)`` pairs the SRDF disables (empty without an SRDF)."""
        if self.srdf_text is None:
            return frozenset()
        return srdf_disabled_pairs(self.srdf_text, self.source)

    def mesh_path(self, filename: str) -> Path:
        """The file a URDF mesh ``filename`` names: absolute, ``file://``, relative to ``base_dir``,
        or ``package://<package>/<path>`` found under ``base_dir`` or a folder above it."""
        if filename.startswith("file://"):
            filename = filename[len("file://"):]
        path = Path(filename)
        if path.is_absolute():
            candidates = [path]
        else:
            base = Path(self.base_dir) if self.base_dir is not None else Path.cwd()
            if filename.startswith("package://"):
                package, _, rest = filename[len("package://"):].partition("/")
                candidates = [folder / part for folder in (base, *base.parents)
                              for part in (Path(package) / rest, Path(rest))]
            else:
                candidates = [base / path]
        for candidate in candidates:
            if candidate.is_file():
                return candidate.resolve()
        raise ValueError(f"mesh {filename!r} of URDF {self.source!r} not found (looked in "
                         f"{str(candidates[0].parent)!r} and {len(candidates) - 1} other places)")

    def write_urdf(self, path) -> Path:
        """Write the URDF (both arms) to ``path`` with absolute mesh filenames; returns the path."""
        import copy
        import xml.etree.ElementTree as ET

        tree = copy.deepcopy(self._tree)
        for mesh in tree.iter("mesh"):
            mesh.set("filename", str(self.mesh_path(mesh.get("filename"))))
        path = Path(path)
        ET.indent(tree)
        path.write_text(ET.tostring(tree, encoding="unicode") + "\n")
        return path

    def base_pose(self, arm: str) -> np.ndarray:
        """``(4, 4)`` world pose of ``arm``'s base: the link its first movable joint moves from."""
        joints = _chain_joints(self._tree, self.root_link,
                               self.left_link if arm == "left" else self.right_link, self.source)
        T = np.eye(4)
        for joint in joints:
            if joint.get("type") != "fixed":
                return T
            T = T @ _origin(joint.find("origin"))
        return T

    def arm(self, arm: str):
        """``(chain, q_low, q_high, tau_max)`` of ``arm`` in {"left", "right"}."""
        if arm == "left":
            return self.chain_left, self.q_low_left, self.q_high_left, self.tau_max_left
        if arm == "right":
            return self.chain_right, self.q_low_right, self.q_high_right, self.tau_max_right
        raise ValueError(f"arm must be 'left' or 'right', got {arm!r}")

    def forward_kinematics(self, arm: str, q) -> np.ndarray:
        """Gripper frames ``(..., 4, 4)`` in the world for joint angles ``q (..., n_dof)``."""
        import torch

        chain = self.arm(arm)[0]
        q = np.asarray(q, dtype=float)
        flat = torch.as_tensor(q.reshape(-1, q.shape[-1]), dtype=torch.float64)
        with torch.no_grad():
            m = chain.forward_kinematics(flat).get_matrix().numpy()
        return m.reshape(q.shape[:-1] + (4, 4))

    def jacobian(self, arm: str, q) -> np.ndarray:
        """World-frame Jacobians ``(..., 6, n_dof)`` at the gripper origin, rows [linear;
        angular]."""
        import torch

        chain = self.arm(arm)[0]
        q = np.asarray(q, dtype=float)
        flat = torch.as_tensor(q.reshape(-1, q.shape[-1]), dtype=torch.float64)
        with torch.no_grad():
            J = chain.jacobian(flat).numpy()
        return J.reshape(q.shape[:-1] + (6, q.shape[-1]))


def load_robot(urdf_path, left_link: str, right_link: str, *, srdf=None,
               root_link: str | None = None, lazy: bool = False) -> Robot:
    """Load a dual-arm robot from a URDF: one serial chain per gripper link.

    Args:
      urdf_path: path to the URDF file; relative mesh filenames resolve from its folder.
      left_link, right_link: names of the two gripper-frame links (grasp convention).
      srdf: path of an SRDF whose ``disable_collisions`` pairs the collision checks skip.
      root_link: common root (the world frame); default: the URDF's root link.
      lazy: read the chains and limits only when first used (``planner.plan_task`` does this, so
        a plan whose IK is all cached never imports torch). Then only a missing file, and without
        ``root_link`` an unparsable one, is reported here; the other errors below come at that
        first use.

    Raises:
      ValueError: a file is missing or cannot be parsed, a named link is not in the URDF, or
        the chains have no movable joints, a joint without a positive effort limit, or different
        numbers of joints.
    """
    path = Path(urdf_path)
    if not path.is_file():
        raise ValueError(f"URDF file {str(path)!r} does not exist")
    text = path.read_text()
    srdf_text = None
    if srdf is not None:
        srdf_path = Path(srdf)
        if not srdf_path.is_file():
            raise ValueError(f"SRDF file {str(srdf_path)!r} does not exist")
        srdf_text = srdf_path.read_text()
        srdf_disabled_pairs(srdf_text, str(srdf_path))
    root = root_link if root_link is not None else _urdf_root(text, str(path))
    robot = Robot(urdf_text=text, root_link=root, left_link=left_link, right_link=right_link,
                  source=str(path), srdf_text=srdf_text, base_dir=str(path.parent.resolve()))
    if not lazy:
        robot._arms  # noqa: B018 (reads and checks the chains now)
    return robot


def srdf_disabled_pairs(srdf_text: str, source: str = "SRDF") -> frozenset:
    """The sorted ``(link_a, link_b)`` pairs of an SRDF's ``disable_collisions`` elements."""
    import xml.etree.ElementTree as ET

    try:
        tree = ET.fromstring(srdf_text)
    except ET.ParseError as exc:
        raise ValueError(f"SRDF {source!r} could not be parsed: {exc}") from exc
    pairs = set()
    for element in tree.iterfind("disable_collisions"):
        a, b = element.get("link1"), element.get("link2")
        if not a or not b:
            raise ValueError(f"SRDF {source!r}: disable_collisions needs link1 and link2")
        pairs.add(tuple(sorted((a, b))))
    return frozenset(pairs)


def _chain_joints(tree, root, tip, source):
    """The URDF ``joint`` elements from ``root`` to ``tip``, root first (XML only, no torch)."""
    parent_joint = {j.find("child").get("link"): j for j in tree.iterfind("joint")}
    joints, link = [], tip
    while link != root:
        joint = parent_joint.get(link)
        if joint is None:
            raise ValueError(f"link {tip!r} is not below {root!r} in URDF {source!r}")
        joints.append(joint)
        link = joint.find("parent").get("link")
    return joints[::-1]


def _origin(element) -> np.ndarray:
    """``(4, 4)`` transform of a URDF ``origin`` element (xyz, then fixed-axis roll-pitch-yaw)."""
    T = np.eye(4)
    if element is None:
        return T
    xyz = [float(v) for v in element.get("xyz", "0 0 0").split()]
    T[:3, :3] = rpy_matrix([float(v) for v in element.get("rpy", "0 0 0").split()])
    T[:3, 3] = xyz
    return T


def rpy_matrix(rpy) -> np.ndarray:
    """``(3, 3)`` rotation of URDF roll-pitch-yaw angles [rad]: ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp = math.cos(r), math.sin(r), math.cos(p), math.sin(p)
    cy, sy = math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _urdf_root(text, source):
    """The URDF's root link: the one link that is no joint's child (XML only, no torch)."""
    import xml.etree.ElementTree as ET

    try:
        tree = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ValueError(f"URDF {source!r} could not be parsed: {exc}") from exc
    children = {child.get("link") for child in tree.iterfind("joint/child")}
    roots = [link.get("name") for link in tree.iterfind("link") if link.get("name") not in children]
    if len(roots) != 1:
        raise ValueError(f"URDF {source!r} needs exactly one root link (no joint's child); "
                         f"it has {roots}")
    return roots[0]


def _read_arms(text, root, left_link, right_link, source) -> _Arms:
    """Each arm's serial chain from ``root`` and its limits, checked (see :func:`load_robot`)."""
    import pytorch_kinematics as pk
    import torch
    from pytorch_kinematics.urdf_parser_py.urdf import URDF

    try:
        model = URDF.from_xml_string(text)
    except Exception as exc:  # the parser raises assorted errors on malformed XML
        raise ValueError(f"URDF {source!r} could not be parsed: {exc}") from exc
    links = {link.name for link in model.links}
    for role, name in (("root_link", root), ("left_link", left_link), ("right_link", right_link)):
        if name not in links:
            raise ValueError(f"{role} {name!r} is not a link of URDF {source!r}; "
                             f"its links are {sorted(links)}")
    chains, limits = [], []
    for role, name in (("left_link", left_link), ("right_link", right_link)):
        try:
            chain = pk.build_serial_chain_from_urdf(text.encode(), name, root)
        except Exception as exc:
            raise ValueError(f"no serial chain from {root!r} to {role} {name!r}: {exc}") from exc
        chain = chain.to(dtype=torch.float64)
        joints = chain.get_joints(exclude_fixed=True)
        if not joints:
            raise ValueError(f"the chain from {root!r} to {role} {name!r} has no movable joints")
        effort = np.array([abs(j.effort_limits[1]) if j.effort_limits is not None else np.inf
                           for j in joints])
        if not np.all(np.isfinite(effort)) or np.any(effort <= 0):
            raise ValueError(f"every joint to {role} {name!r} needs a positive effort limit; "
                             f"got {effort}")
        chains.append(chain)
        limits.append((effort, chain.low.numpy().astype(float), chain.high.numpy().astype(float)))
    if len(limits[0][0]) != len(limits[1][0]):
        raise ValueError(
            f"left and right chains have {len(limits[0][0])} and {len(limits[1][0])} joints; "
            "they must match"
        )
    (tau_left, low_left, high_left), (tau_right, low_right, high_right) = limits
    return _Arms(chains[0], chains[1], tau_left, tau_right, low_left, high_left, low_right,
                 high_right)


def panda_station_urdf(bases=None) -> str:
    """The dual-arm station's URDF text, composed from the vendored single-arm Panda URDF.

    Root link ``world``; a fixed ``torso`` column (a box behind the arms); two arms with every
    link and joint of ``panda.urdf`` prefixed ``left_`` / ``right_``, their ``panda_link0`` at
    the ``bases`` poses; gripper links ``left_gripper`` / ``right_gripper`` at the hand TCP
    (0.1034 m along the hand's z) turned +90 deg about z, so that x is the closing axis (the
    fingers slide along the hand's y). Visual meshes are dropped (not vendored); collision mesh
    filenames are relative to ``robots/panda_description/urdf``.

    Args:
      bases: ``{"left": (xyz, rpy), "right": (xyz, rpy)}`` base poses in the world [m, rad];
        missing arms take :data:`DEFAULT_BASES`.
    """
    import copy
    import xml.etree.ElementTree as ET

    bases = _check_bases(bases)
    arm = ET.parse(PANDA_DESCRIPTION / "urdf" / "panda.urdf").getroot()
    station = ET.Element("robot", name="dual_panda")
    ET.SubElement(station, "link", name="world")
    torso = ET.SubElement(station, "link", name="torso")
    collision = ET.SubElement(torso, "collision")
    ET.SubElement(collision, "origin", xyz="-0.15 0 0.4", rpy="0 0 0")
    ET.SubElement(ET.SubElement(collision, "geometry"), "box", size="0.2 0.4 0.8")
    _fixed_joint(station, "world_torso", "world", "torso", (0, 0, 0), (0, 0, 0))
    package = "package://example-robot-data/robots/panda_description/"
    for side in ("left", "right"):
        for element in arm:
            if element.tag not in ("link", "joint"):
                continue
            element = copy.deepcopy(element)
            element.set("name", f"{side}_{element.get('name')}")
            for visual in element.findall("visual"):
                element.remove(visual)
            for ref in [*element.findall("parent"), *element.findall("child")]:
                ref.set("link", f"{side}_{ref.get('link')}")
            for mimic in element.findall("mimic"):
                mimic.set("joint", f"{side}_{mimic.get('joint')}")
            for dynamics in element.findall("dynamics"):  # keep the attributes URDF defines
                for key in list(dynamics.keys()):
                    if key not in ("damping", "friction"):
                        del dynamics.attrib[key]
            for mesh in element.iter("mesh"):
                mesh.set("filename", "../" + mesh.get("filename").removeprefix(package))
            station.append(element)
        xyz, rpy = bases[side]
        _fixed_joint(station, f"{side}_base", "world", f"{side}_panda_link0", xyz, rpy)
        ET.SubElement(station, "link", name=f"{side}_gripper")
        _fixed_joint(station, f"{side}_gripper_joint", f"{side}_panda_hand", f"{side}_gripper",
                     (0, 0, 0.1034), (0, 0, math.pi / 2))
    ET.indent(station)
    return ET.tostring(station, encoding="unicode") + "\n"


def panda_station_srdf() -> str:
    """The station's SRDF: the vendored Panda SRDF's disabled pairs, for each arm's prefix."""
    import xml.etree.ElementTree as ET

    pairs = srdf_disabled_pairs((PANDA_DESCRIPTION / "srdf" / "panda.srdf").read_text())
    station = ET.Element("robot", name="dual_panda")
    for side in ("left", "right"):
        for a, b in sorted(pairs):
            ET.SubElement(station, "disable_collisions", link1=f"{side}_{a}", link2=f"{side}_{b}")
    ET.indent(station)
    return ET.tostring(station, encoding="unicode") + "\n"


def _fixed_joint(parent, name, parent_link, child_link, xyz, rpy):
    import xml.etree.ElementTree as ET

    joint = ET.SubElement(parent, "joint", name=name, type="fixed")
    ET.SubElement(joint, "parent", link=parent_link)
    ET.SubElement(joint, "child", link=child_link)
    ET.SubElement(joint, "origin", xyz=" ".join(repr(float(v)) for v in xyz),
                  rpy=" ".join(repr(float(v)) for v in rpy))


def _check_bases(bases):
    bases = dict(bases or {})
    unknown = set(bases) - set(DEFAULT_BASES)
    if unknown:
        raise ValueError(f"base poses are for arms 'left' and 'right'; got {sorted(unknown)}")
    out = {}
    for side, default in DEFAULT_BASES.items():
        xyz, rpy = bases.get(side, default)
        xyz, rpy = np.asarray(xyz, dtype=float), np.asarray(rpy, dtype=float)
        if xyz.shape != (3,) or rpy.shape != (3,) or not np.all(np.isfinite(np.r_[xyz, rpy])):
            raise ValueError(f"{side} base pose needs finite xyz (3,) and rpy (3,); got "
                             f"{xyz.tolist()}, {rpy.tolist()}")
        out[side] = (tuple(xyz), tuple(rpy))
    return out


def default_robot(*, lazy: bool = False, bases=None) -> Robot:
    """The dual-arm Panda station (:func:`panda_station_urdf`, :func:`panda_station_srdf`).

    ``lazy``: as :func:`load_robot`'s; ``bases``: as :func:`panda_station_urdf`'s.
    """
    robot = Robot(urdf_text=panda_station_urdf(bases), root_link="world", left_link="left_gripper",
                  right_link="right_gripper", source="the built-in Panda station",
                  srdf_text=panda_station_srdf(), base_dir=str(PANDA_DESCRIPTION / "urdf"))
    if not lazy:
        robot._arms  # noqa: B018 (reads and checks the chains now)
    return robot


def default_object_poses(obj=None, n_poses: int = 8, *, centre=(0.55, 0.0, 1.0)) -> np.ndarray:
    """Object poses ``(n_poses, 4, 4)`` in front of the default robot, at working height.

    The object's centre of mass is placed at ``centre`` (0.55 m in front of the torso, midway
    between the arm bases at y = +-0.3 m, 1.0 m up, just below the shoulders at 1.13 m). Pose 0 is
    the object as modelled (a board lies flat); the others tilt it about the world x and y axes
    (+-20 deg) and turn it about z (+-30, 90 deg), all left-right symmetric so both arms get the
    same chances. Poses beyond the first eight repeat the cycle with growing angles (and a half
    turn about z in place of the identity).
    """
    if int(n_poses) != n_poses or n_poses <= 0:
        raise ValueError(f"n_poses must be a positive integer, got {n_poses!r}")
    from .objects import make_pose, rotation_matrix

    com = np.zeros(3) if obj is None else np.asarray(obj.com, dtype=float)
    base = [
        ("z", 0.0),
        ("y", math.radians(20)),
        ("y", -math.radians(20)),
        ("x", math.radians(20)),
        ("x", -math.radians(20)),
        ("z", math.radians(30)),
        ("z", -math.radians(30)),
        ("z", math.radians(90)),
    ]
    axes = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1)}
    poses = []
    for i in range(n_poses):
        axis, angle = base[i % len(base)]
        cycle = i // len(base)
        angle = angle * (1 + 0.5 * cycle)
        if cycle and i % len(base) == 0:  # the identity would repeat: turn the object round instead
            angle = math.pi - math.radians(15) * cycle
        R = rotation_matrix(axes[axis], angle) if angle != 0 else np.eye(3)
        poses.append(make_pose(R, np.asarray(centre, dtype=float) - R @ com))
    return np.stack(poses)


@dataclasses.dataclass(frozen=True)
class IKSettings:
    """Settings of the batched pseudo-inverse IK (all part of the cache key).

    ``n_restarts`` random initial configurations per target (plus the target's gripper flipped by
    180 deg about its approach axis: a parallel-jaw grasp is symmetric, so both are tried);
    ``max_iterations`` damped least-squares steps; ``batch`` targets per torch call (memory);
    ``prune``: skip targets that violate a necessary reach condition (:func:`_reach_bound`), a
    pure speed-up.
    """

    n_restarts: int = 6
    max_iterations: int = 40
    seed: int = 0
    batch: int = 1024
    prune: bool = True
    try_flipped: bool = True


class Reachability(NamedTuple):
    """IK results for every (pose, grasp, arm).

    Attributes:
      object_poses: ``(n_poses, 4, 4)`` object poses in the world.
      reachable_left, reachable_right: ``(n_poses, n_grasps)`` bool: an IK solution within the
        joint limits reaches the gripper target within FK_POSITION_TOL / FK_ORIENTATION_TOL_DEG.
      q_left, q_right: ``(n_poses, n_grasps, n_dof)`` joint angles (zeros where unreachable).
      jacobian_left, jacobian_right: ``(n_poses, n_grasps, 6, n_dof)`` world-frame Jacobians at
        the gripper origin, rows ``[linear; angular]`` (zeros where unreachable).
      flipped_left, flipped_right: ``(n_poses, n_grasps)`` bool: the solution holds the gripper
        turned 180 deg about its approach axis (same contacts, pads swapped).
      tau_max_left, tau_max_right: ``(n_dof,)`` joint effort limits [N m].
    """

    object_poses: np.ndarray
    reachable_left: np.ndarray
    reachable_right: np.ndarray
    q_left: np.ndarray
    q_right: np.ndarray
    jacobian_left: np.ndarray
    jacobian_right: np.ndarray
    flipped_left: np.ndarray
    flipped_right: np.ndarray
    tau_max_left: np.ndarray
    tau_max_right: np.ndarray

    @property
    def n_poses(self) -> int:
        return self.reachable_left.shape[0]

    @property
    def n_grasps(self) -> int:
        return self.reachable_left.shape[1]


def default_cache_dir() -> Path:
    """``$JAXFORCE_CACHE`` if set, else ``~/.cache/jaxforce``."""
    env = os.environ.get("JAXFORCE_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "jaxforce"


_FLIP = np.diag([-1.0, -1.0, 1.0, 1.0])  # 180 deg about the gripper's approach (z) axis


def reachability(
    robot: Robot,
    object_poses,
    grasps,
    *,
    settings: IKSettings = IKSettings(),
    cache_dir=None,
    use_cache: bool = True,
    progress: bool = True,
    threads: int = 1,
) -> Reachability:
    """IK for every (object pose, grasp, arm); FK-verified reachability, joint angles, Jacobians.

    Args:
      robot: a :class:`Robot`.
      object_poses: ``(n_poses, 4, 4)`` object poses in the world.
      grasps: a ``grasps.Grasps`` (its ``poses``) or ``(n_grasps, 4, 4)`` gripper frames in the
        object frame.
      settings: :class:`IKSettings`.
      cache_dir: directory of the disk cache (default :func:`default_cache_dir`).
      use_cache: read and write the cache.
      progress: show a tqdm bar over IK batches.
      threads: torch intra-op threads during IK. The IK's small batched matrices gain little
        from threads, and on a loaded 2-core machine two threads ran up to 5x slower than one.

    Returns:
      :class:`Reachability`.
    """
    object_poses = _check_poses("object_poses", object_poses)
    grasp_poses = _check_poses("grasps.poses", getattr(grasps, "poses", grasps))
    if not isinstance(settings, IKSettings):
        raise ValueError(f"settings must be an IKSettings, got {type(settings).__name__}")
    if settings.n_restarts < 1 or settings.max_iterations < 1 or settings.batch < 1:
        raise ValueError(f"IK settings need n_restarts, max_iterations and batch >= 1; "
                         f"got {settings}")

    key = _cache_key(robot, object_poses, grasp_poses, settings)
    path = Path(cache_dir if cache_dir is not None else default_cache_dir()) / f"{key}.npz"
    if use_cache and path.is_file():
        with np.load(path) as data:
            return Reachability(**{name: data[name] for name in Reachability._fields})

    # target of every (pose, grasp): the gripper frame in the world
    targets = np.einsum("pij,gjk->pgik", object_poses, grasp_poses)
    n_poses, n_grasps = targets.shape[:2]
    out = {"object_poses": object_poses}
    import torch

    previous_threads = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    try:
        solved = {arm: _solve_arm(robot, arm, targets.reshape(-1, 4, 4), settings, progress)
                  for arm in ("left", "right")}
    finally:
        torch.set_num_threads(previous_threads)
    for arm, (ok, q, J, flipped) in solved.items():
        out[f"reachable_{arm}"] = ok.reshape(n_poses, n_grasps)
        out[f"q_{arm}"] = q.reshape(n_poses, n_grasps, -1)
        out[f"jacobian_{arm}"] = J.reshape(n_poses, n_grasps, 6, -1)
        out[f"flipped_{arm}"] = flipped.reshape(n_poses, n_grasps)
        out[f"tau_max_{arm}"] = robot.arm(arm)[3].copy()
    result = Reachability(**out)
    if use_cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **result._asdict())
        os.replace(tmp, path)  # atomic: a concurrent reader never sees half a file
    return result


def _solve_arm(robot, arm, targets, settings, progress):
    """IK of one arm for ``targets (N, 4, 4)``.

    Returns (ok (N,), q (N, dof), J (N, 6, dof), flipped (N,))."""
    import pytorch_kinematics as pk
    import torch
    from tqdm.auto import tqdm

    chain, low, high, _ = robot.arm(arm)
    dof = len(low)
    n = len(targets)
    ok = np.zeros(n, dtype=bool)
    q_out = np.zeros((n, dof))
    J_out = np.zeros((n, 6, dof))
    flipped = np.zeros(n, dtype=bool)

    reach_test = _reach_bound(chain, dof) if settings.prune else None
    candidates = np.arange(n)

    # the same seeded initial configurations for every target
    gen = torch.Generator().manual_seed(settings.seed + (0 if arm == "left" else 1))
    lo = torch.as_tensor(low)
    hi = torch.as_tensor(high)
    mid = 0.5 * (lo + hi)
    rand = torch.rand(settings.n_restarts - 1, dof, generator=gen, dtype=torch.float64)
    inits = torch.cat([mid[None], lo + rand * (hi - lo)], dim=0)  # first restart: mid-range

    variants = [np.eye(4), _FLIP] if settings.try_flipped else [np.eye(4)]
    solver = pk.PseudoInverseIK(
        chain,
        retry_configs=inits,
        max_iterations=settings.max_iterations,
        pos_tolerance=0.5 * FK_POSITION_TOL,
        rot_tolerance=0.5 * math.radians(FK_ORIENTATION_TOL_DEG),
        early_stopping_any_converged=True,
        early_stopping_no_improvement="all",
        lr=0.5,
    )
    # per variant: prune, then batch only the targets still unsolved (the flipped gripper is tried
    # only where the plain one failed). pytorch-kinematics runs a batch until all its problems stop,
    # so an unconverged target's last iterate can depend on its batch-mates: the batching is fixed
    # by the inputs and settings (all in the cache key), which keeps results deterministic.
    bar = tqdm(total=len(variants) * n, desc=f"IK {arm}", disable=not progress, leave=False)
    for v, flip in enumerate(variants):
        todo_all = candidates[~ok[candidates]]
        if reach_test is not None and len(todo_all):
            todo_all = todo_all[reach_test(targets[todo_all] @ flip)]
        bar.update(n - len(todo_all))
        for start in range(0, len(todo_all), settings.batch):
            todo = todo_all[start : start + settings.batch]
            goal = targets[todo] @ flip
            with torch.no_grad():
                goal_t = torch.as_tensor(goal, dtype=torch.float64)
                sol = solver.solve(pk.Transform3d(matrix=goal_t))
            q_all = sol.solutions.numpy()  # (M, restarts, dof)
            q_all = q_all.reshape(len(todo), -1, dof)
            # verify every restart independently by FK; keep the first that passes
            good, _ = _verify(robot, arm, q_all.reshape(-1, dof),
                              np.repeat(goal, q_all.shape[1], axis=0), low, high)
            good = good.reshape(len(todo), -1)
            has = good.any(axis=1)
            first = np.argmax(good, axis=1)
            sel = todo[has]
            q_sel = q_all[np.nonzero(has)[0], first[has]]
            ok[sel] = True
            q_out[sel] = q_sel
            flipped[sel] = v == 1
            bar.update(len(todo))
    bar.close()
    if ok.any():
        J_out[ok] = robot.jacobian(arm, q_out[ok])
    return ok, q_out, J_out, flipped


def _reach_bound(chain, dof):
    """A necessary reach condition for targets, or None when it does not apply.

    The last movable joint's origin is rigidly attached to the gripper frame, and consecutive
    joint origins of revolute joints keep constant distances, so that origin lies within the sum
    of those distances of the last joint origin that no joint moves (a Panda's shoulder, joint 2).
    Targets violating it are certainly unreachable: skipping them is a pure speed-up.
    Returns a function ``(targets (N, 4, 4)) -> (N,) bool`` (True: may be reachable).
    """
    import torch

    joints = chain.get_joints(exclude_fixed=True)
    if any(j.joint_type != "revolute" for j in joints):
        return None
    gen = torch.Generator().manual_seed(1234)
    q = torch.rand(4, dof, generator=gen, dtype=torch.float64) * 2 - 1
    with torch.no_grad():
        frames = chain.forward_kinematics(q, end_only=False)
    names = list(frames)
    mats = np.stack([frames[k].get_matrix().numpy() for k in names], axis=1)  # (4, F, 4, 4)
    movable = [i for i, k in enumerate(names) if chain.find_frame(k).joint.joint_type == "revolute"]
    last = movable[-1]
    pos = mats[:, :, :3, 3]
    still = np.all(np.ptp(pos, axis=0) < 1e-9, axis=1)
    anchor = 0
    while anchor + 1 <= last and still[anchor + 1]:
        anchor += 1
    bound = float(np.sum(np.linalg.norm(np.diff(pos[0, anchor : last + 1], axis=0), axis=1)))
    end = mats[0, -1]
    # the last joint's origin in the gripper frame
    p_last = np.linalg.solve(end, np.append(pos[0, last], 1.0))
    centre = pos[0, anchor]

    def maybe_reachable(targets):
        p = targets @ p_last
        return np.linalg.norm(p[:, :3] - centre, axis=1) <= bound + FK_POSITION_TOL

    return maybe_reachable


def _verify(robot, arm, q, goal, low, high):
    """FK check of ``q (N, dof)`` against ``goal (N, 4, 4)``: (ok (N,), (pos_err, rot_err_deg))."""
    within = np.all((q >= low - 1e-9) & (q <= high + 1e-9), axis=1) & np.all(np.isfinite(q), axis=1)
    q_safe = np.where(np.isfinite(q), q, 0.0)
    m = robot.forward_kinematics(arm, q_safe)
    pos_err = np.linalg.norm(m[:, :3, 3] - goal[:, :3, 3], axis=1)
    R_err = np.einsum("nji,njk->nik", m[:, :3, :3], goal[:, :3, :3])
    cos = np.clip((np.trace(R_err, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    rot_err = np.degrees(np.arccos(cos))
    good = within & (pos_err <= FK_POSITION_TOL) & (rot_err <= FK_ORIENTATION_TOL_DEG)
    return good, (pos_err, rot_err)


def _check_poses(name, poses):
    poses = np.asarray(poses, dtype=float)
    if poses.ndim == 2:
        poses = poses[None]
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or poses.shape[0] == 0:
        raise ValueError(f"{name} must be (n, 4, 4) homogeneous transforms; "
                         f"got shape {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError(f"{name} contains NaN or inf")
    R = poses[:, :3, :3]
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    if np.any(err > 1e-6) or np.any(np.linalg.det(R) < 0):
        bad = int(np.argmax(err))
        raise ValueError(f"{name}[{bad}] does not have a proper rotation block "
                         f"(|R^T R - I| = {err[bad]:.3g})")
    if np.any(np.abs(poses[:, 3] - [0, 0, 0, 1]) > 1e-9):
        raise ValueError(f"{name} last rows must be [0, 0, 0, 1]")
    return poses


def _cache_key(robot, object_poses, grasp_poses, settings):
    h = hashlib.sha256()
    h.update(_CACHE_VERSION.encode())
    h.update(robot.urdf_text.encode())
    h.update(json.dumps([robot.root_link, robot.left_link, robot.right_link]).encode())
    h.update(json.dumps(dataclasses.asdict(settings), sort_keys=True).encode())
    h.update(json.dumps([FK_POSITION_TOL, FK_ORIENTATION_TOL_DEG]).encode())
    for a in (object_poses, grasp_poses):
        a = np.ascontiguousarray(a, dtype=np.float64)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:32]
