"""Tasks: an object, a sequence of forceful operations and the planner's settings, from TOML.

A task file (see README "Task files" and ``jaxforce/task_files/*.toml``)::

    name = "circular-cut"

    [object]                      # shape = "box" | "cylinder" | "mesh"
    shape = "box"
    extents = [0.40, 0.30, 0.02]  # m
    density = 600.0               # kg/m^3 (or: mass = 1.44)

    [gripper]                     # any field of jaxforce.grasps.Gripper
    fmax = 70.0                   # N per finger

    [planner]
    model = "conic"               # or "ideal"
    n_primitives = 4
    n_grasps = 200                # candidate grasps per arm
    n_poses = 1                   # candidate object poses (the first is the working pose)
    seed = 0

    [[operations]]                # in task order; fields per type below
    type = "circular_cut"
    center = [0.0, 0.0, 0.01]
    radius = 0.08
    n_forces = 20

Operation types: ``circular_cut`` (center, radius, normal, n_forces, cut_force, press_force,
half_angle_deg), ``line_cut`` (start, end, normal, n_forces, ...), ``cut`` / ``drill`` /
``puncture`` (points, and cut_direction + press_direction, or axis; thrust, torque,
half_angle_deg). Lengths in metres, forces in newtons, torques in N m, angles in degrees.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from . import operations as op
from .objects import Object

__all__ = ["Task", "default_task", "load_task", "task_from_dict"]


@dataclasses.dataclass(frozen=True, eq=False)
class Task:
    """Everything ``jaxforce plan`` needs.

    Attributes:
      name: label for output files.
      object: the object.
      operations: the forceful operations, in task order.
      model: force model, ``"conic"`` or ``"ideal"``.
      n_primitives: primitive forces per cone.
      gripper: a ``jaxforce.grasps.Gripper``.
      robot: path of a URDF, or ``None`` for the built-in dual-arm robot.
      robot_links: ``(left, right)`` end-effector link names of a user URDF.
      robot_srdf: path of the user URDF's SRDF (its disabled collision pairs), or ``None``.
      robot_root: root link of a user URDF (default: its root).
      robot_bases: ``{"left": (xyz, rpy), "right": (xyz, rpy)}`` base poses of the built-in
        robot's arms [m, rad], ``None`` for the default placement.
      table: ``(center (3,), size (2,))`` of a table top under the object [m], or ``None``.
      tool_radius, tool_length: the keep-out cylinder around each operation's tool axis [m].
      n_grasps: candidate grasps per arm.
      n_poses: candidate object poses when ``object_poses`` is ``None``.
      object_poses: ``(n_poses, 4, 4)`` world poses of the object, or ``None`` for the default.
      seed: seed of all sampling.
    """

    name: str
    object: Object
    operations: op.Operations
    model: str = "conic"
    n_primitives: int = 4
    gripper: Any = None
    robot: str | None = None
    robot_links: tuple[str, str] | None = None
    robot_srdf: str | None = None
    robot_root: str | None = None
    robot_bases: dict | None = None
    table: tuple | None = None
    tool_radius: float = 0.03
    tool_length: float = 0.30
    n_grasps: int = 200
    n_poses: int = 1
    object_poses: np.ndarray | None = None
    seed: int = 0

    def __post_init__(self):
        if self.model not in ("conic", "ideal"):
            raise ValueError(f"task {self.name!r}: model must be 'conic' or 'ideal', got {self.model!r}")
        if self.n_grasps <= 0 or self.n_poses <= 0:
            raise ValueError(f"task {self.name!r}: n_grasps and n_poses must be > 0")
        for key in ("tool_radius", "tool_length"):
            value = getattr(self, key)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"task {self.name!r}: [scene] {key} must be > 0, got {value!r}")
        if self.gripper is None:
            from .grasps import Gripper

            object.__setattr__(self, "gripper", Gripper())

    def replace(self, **changes) -> "Task":
        return dataclasses.replace(self, **changes)

    def load_robot(self, *, lazy: bool = True):
        """The task's ``kinematics.Robot`` (the built-in one when ``robot`` is ``None``), by default
        lazy: its URDF is read when first needed, so a plan whose IK is cached skips torch."""
        from . import kinematics as K

        if self.robot is None:
            return K.default_robot(lazy=lazy, bases=self.robot_bases)
        if self.robot_links is None:
            raise ValueError(f"task {self.name!r}: a robot URDF needs robot_links (left, right)")
        return K.load_robot(self.robot, *self.robot_links, srdf=self.robot_srdf,
                            root_link=self.robot_root, lazy=lazy)


def _vec(section, key, default=None, name="value"):
    value = section.get(key, default)
    if value is None:
        raise ValueError(f"{name}: missing required field {key!r}")
    return np.asarray(value, dtype=float)


def _object_from_dict(d: dict, base: Path | None) -> Object:
    shape = d.get("shape", "box")
    mass, density = d.get("mass"), d.get("density")
    if mass is None and density is None:
        density = 600.0
    name = d.get("name", shape)
    if shape == "box":
        return Object.box(_vec(d, "extents", name="[object]"), mass=mass, density=density, name=name)
    if shape == "cylinder":
        return Object.cylinder(float(d["radius"]), float(d["height"]), mass=mass, density=density, name=name)
    if shape == "mesh":
        path = Path(d["file"])
        if base is not None and not path.is_absolute():
            path = base / path
        return Object.from_file(path, mass=mass, density=density, scale=float(d.get("scale", 1.0)), name=name)
    raise ValueError(f"[object] shape must be 'box', 'cylinder' or 'mesh', got {shape!r}")


def _operations_from_dict(d: dict, index: int) -> op.Operations:
    kind = d.get("type")
    where = f"[[operations]] #{index} ({kind})"
    kwargs = {}
    if "half_angle_deg" in d:
        kwargs["half_angle"] = np.deg2rad(float(d["half_angle_deg"]))
    for key in ("cut_force", "press_force", "thrust", "torque"):
        if key in d:
            kwargs[key] = float(d[key])
    normal = d.get("normal", (0.0, 0.0, 1.0))
    try:
        if kind == "circular_cut":
            return op.circular_cut(_vec(d, "center", name=where), float(d["radius"]), normal=normal,
                                   n_forces=int(d.get("n_forces", 20)), **kwargs)
        if kind == "line_cut":
            return op.line_cut(_vec(d, "start", name=where), _vec(d, "end", name=where), normal=normal,
                               n_forces=int(d.get("n_forces", 10)), **kwargs)
        if kind == "cut":
            return op.cutting(_vec(d, "points", name=where), _vec(d, "cut_direction", name=where),
                              _vec(d, "press_direction", (0, 0, -1), name=where), **kwargs)
        if kind == "drill":
            return op.drilling(_vec(d, "points", name=where), _vec(d, "axis", (0, 0, -1), name=where), **kwargs)
        if kind == "puncture":
            return op.puncturing(_vec(d, "points", name=where), _vec(d, "axis", (0, 0, -1), name=where), **kwargs)
    except (KeyError, TypeError) as e:
        raise ValueError(f"{where}: bad or missing field: {e}") from None
    raise ValueError(f"{where}: unknown type; expected circular_cut, line_cut, cut, drill or puncture")


def task_from_dict(d: dict, base: Path | None = None) -> Task:
    """A :class:`Task` from a parsed TOML document (``base``: folder for relative mesh paths)."""
    if not d.get("operations"):
        raise ValueError("task has no [[operations]]")
    obj = _object_from_dict(d.get("object", {}), base)
    ops = op.Operations.concatenate([_operations_from_dict(o, i) for i, o in enumerate(d["operations"])])
    planner = d.get("planner", {})
    from .grasps import Gripper

    try:
        gripper = Gripper(**d.get("gripper", {}))
    except TypeError as e:
        fields = ", ".join(f.name for f in dataclasses.fields(Gripper))
        raise ValueError(f"[gripper]: {e}; known fields: {fields}") from None
    robot = d.get("robot", {})
    robot_keys = {"urdf", "srdf", "left_link", "right_link", "root_link"}
    base_keys = {f"{side}_base_{k}" for side in ("left", "right") for k in ("xyz", "rpy")}
    unknown = set(robot) - robot_keys - base_keys
    if unknown:
        raise ValueError(f"[robot]: unknown keys {sorted(unknown)}; known: "
                         f"{sorted(robot_keys | base_keys)}")
    if "urdf" in robot and set(robot) & base_keys:
        raise ValueError(f"[robot]: {sorted(set(robot) & base_keys)} place the built-in Panda "
                         "station's arms; a user URDF places its own")
    if "urdf" in robot and not {"left_link", "right_link"} <= set(robot):
        raise ValueError("[robot]: a urdf needs left_link and right_link")
    links = (robot["left_link"], robot["right_link"]) if "urdf" in robot else None
    bases = None
    if set(robot) & base_keys:
        from .kinematics import DEFAULT_BASES

        bases = {side: tuple(robot.get(f"{side}_base_{k}", default[i])
                             for i, k in enumerate(("xyz", "rpy")))
                 for side, default in DEFAULT_BASES.items()}
    scene = d.get("scene", {})
    scene_keys = {"table", "table_center", "table_size", "tool_radius", "tool_length"}
    if set(scene) - scene_keys:
        raise ValueError(f"[scene]: unknown keys {sorted(set(scene) - scene_keys)}; known: "
                         f"{sorted(scene_keys)}")
    table = None
    if scene.get("table", False):
        center = _vec(scene, "table_center", (0.55, 0.0, 0.70), name="[scene]")
        size = _vec(scene, "table_size", (0.6, 0.8), name="[scene]")
        if center.shape != (3,) or size.shape != (2,) or np.any(size <= 0):
            raise ValueError(f"[scene]: table_center needs 3 values and table_size 2 positive ones; "
                             f"got {center.tolist()}, {size.tolist()}")
        table = (tuple(center), tuple(size))
    elif "table_center" in scene or "table_size" in scene:
        raise ValueError("[scene]: table_center / table_size given without table = true")

    def resolve(name):
        value = robot.get(name)
        return str(base / value) if value is not None and base else value
    return Task(
        name=d.get("name", "task"),
        object=obj,
        operations=ops,
        model=planner.get("model", "conic"),
        n_primitives=int(planner.get("n_primitives", 4)),
        gripper=gripper,
        robot=resolve("urdf"),
        robot_links=links,
        robot_srdf=resolve("srdf"),
        robot_root=robot.get("root_link"),
        robot_bases=bases,
        table=table,
        tool_radius=float(scene.get("tool_radius", 0.03)),
        tool_length=float(scene.get("tool_length", 0.30)),
        n_grasps=int(planner.get("n_grasps", 200)),
        n_poses=int(planner.get("n_poses", 1)),
        seed=int(planner.get("seed", 0)),
    )


def load_task(path) -> Task:
    """Load a TOML task file."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"task file {str(path)!r} does not exist")
    with open(path, "rb") as f:
        try:
            d = tomllib.load(f)
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"task file {str(path)!r} is not valid TOML: {e}") from None
    return task_from_dict(d, base=path.parent)


def default_task() -> Task:
    """The built-in task: a circular cut of 20 forces on a wooden board, conic model nF = 4."""
    text = importlib.resources.files("jaxforce").joinpath("task_files/circular_cut.toml").read_bytes()
    return task_from_dict(tomllib.loads(text.decode()))
