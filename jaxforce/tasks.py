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

    [robot]                       # optional: the built-in dual-arm Panda station by default
    left_base_xyz = [0.0, 0.30, 0.80]   # m, world frame; also left_base_rpy (rad), right_base_*
    # or a URDF of your own: urdf, left_link, right_link (gripper frames), srdf, root_link

    [scene]                       # optional
    table = true                  # table_center = [0.55, 0.0, 0.70], table_size = [0.6, 0.8] (m)
    tool_radius = 0.03            # m, keep-out cylinder around each operation's tool axis,
    tool_length = 0.30            # m, reaching this far out of the surface

    [[operations]]                # in task order; fields per type in OPERATION_TYPES
    type = "circular_cut"
    center = [0.0, 0.0, 0.01]
    radius = 0.08
    n_forces = 20

Optional tables ``[robot]`` (base poses, or a URDF of one's own), ``[scene]`` (table, tool
keep-out) and ``[motion]`` (the motion planner) are listed in :data:`SCHEMA`. Every file is
checked against that one schema before anything is built: types, ranges with their units, the
fields each shape and operation type requires or allows, and unknown keys (with a "did you mean"
suggestion). Operations are then checked against the object (:func:`check_operations`).
Lengths in metres, forces in newtons, torques in N m, angles of operations in degrees.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib.resources
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from . import operations as op
from .objects import Object

__all__ = [
    "OBJECT_SHAPES",
    "OPERATION_TYPES",
    "SCHEMA",
    "SURFACE_TOLERANCE",
    "Field",
    "Task",
    "check_operations",
    "default_task",
    "load_task",
    "task_from_dict",
]

# An operation point may lie this fraction of the object's bounding-box diagonal off its surface
# (task files round coordinates; a point further away is a mistake, not rounding).
SURFACE_TOLERANCE = 0.02

# The default table under the held object: the centre of its top surface and its size [m].
_TABLE_CENTER = (0.55, 0.0, 0.70)
_TABLE_SIZE = (0.6, 0.8)


@dataclasses.dataclass(frozen=True)
class Field:
    """One key of a task file.

    Attributes:
      kind: ``"str"``, ``"bool"``, ``"int"``, ``"float"``, ``"vec2"``, ``"vec3"`` (a list of 2 or
        3 numbers), ``"points"`` (``[x, y, z]`` or a list of them) or ``"vectors"`` (one
        ``[x, y, z]`` for all points or one per point).
      unit: named in messages (``"m"``, ``"N"``, ...).
      low, high: bounds of every number; ``open_low`` / ``open_high`` make them strict.
      choices: the allowed strings.
      nonzero: a vector must not be zero (a direction).
    """

    kind: str
    unit: str = ""
    low: float | None = None
    high: float | None = None
    open_low: bool = False
    open_high: bool = False
    choices: tuple = ()
    nonzero: bool = False


_POSITIVE = dict(low=0.0, open_low=True)
_LENGTH = Field("float", "m", **_POSITIVE)
_FORCE = Field("float", "N", **_POSITIVE)
_COUNT = Field("int", low=1)
_DIRECTION = Field("vec3", nonzero=True)
_HALF_ANGLE = Field("float", "deg", low=0.0, high=90.0, open_high=True)

_GRIPPER = {
    "max_opening": _LENGTH, "min_opening": Field("float", "m", low=0.0),
    "pad_radius": _LENGTH, "mu": Field("float", **_POSITIVE), "fmax": _FORCE,
    "finger_length": _LENGTH, "finger_thickness": _LENGTH, "finger_width": _LENGTH,
    "palm_size": Field("vec3", "m", **_POSITIVE), "mass": Field("float", "kg", low=0.0),
    "clearance": Field("float", "m", low=0.0),
}

# Every table and key of a task file. ``[object]`` and ``[[operations]]`` list the union of their
# keys here; which of them a shape or type requires or allows is in OBJECT_SHAPES and
# OPERATION_TYPES.
SCHEMA: dict[str, Any] = {
    "name": Field("str"),
    "object": {
        "shape": Field("str", choices=("box", "cylinder", "mesh")), "name": Field("str"),
        "extents": Field("vec3", "m", **_POSITIVE), "radius": _LENGTH, "height": _LENGTH,
        "file": Field("str"), "scale": Field("float", **_POSITIVE),
        "mass": Field("float", "kg", **_POSITIVE), "density": Field("float", "kg/m^3", **_POSITIVE),
        "com": Field("vec3", "m"),
    },
    "gripper": _GRIPPER,
    "planner": {
        "model": Field("str", choices=("conic", "ideal")), "n_primitives": Field("int", low=3),
        "n_grasps": _COUNT, "n_poses": _COUNT, "seed": Field("int", low=0),
    },
    "robot": {
        "left_base_xyz": Field("vec3", "m"), "left_base_rpy": Field("vec3", "rad"),
        "right_base_xyz": Field("vec3", "m"), "right_base_rpy": Field("vec3", "rad"),
        "urdf": Field("str"), "srdf": Field("str"), "left_link": Field("str"),
        "right_link": Field("str"), "root_link": Field("str"),
    },
    "scene": {
        "table": Field("bool"), "table_center": Field("vec3", "m"),
        "table_size": Field("vec2", "m", **_POSITIVE), "tool_radius": _LENGTH,
        "tool_length": _LENGTH,
    },
    "motion": {
        "planner": Field("str"), "time_limit": Field("float", "s", **_POSITIVE),
        "resolution": Field("float", "rad", **_POSITIVE),
    },
    "operations": {
        "type": Field("str", choices=("circular_cut", "line_cut", "cut", "drill", "puncture")),
        "center": Field("vec3", "m"), "radius": _LENGTH, "normal": _DIRECTION,
        "start": Field("vec3", "m"), "end": Field("vec3", "m"), "n_forces": _COUNT,
        "clockwise": Field("bool"), "points": Field("points", "m"),
        "cut_direction": Field("vectors", nonzero=True),
        "press_direction": Field("vectors", nonzero=True), "axis": Field("vectors", nonzero=True),
        "cut_force": _FORCE, "press_force": _FORCE, "thrust": _FORCE,
        "torque": Field("float", "N m"), "half_angle_deg": _HALF_ANGLE,
    },
}

# shape -> (required keys, further allowed keys); every shape also takes these:
_OBJECT_COMMON = ("shape", "name", "mass", "density", "com")
OBJECT_SHAPES = {
    "box": (("extents",), ()),
    "cylinder": (("radius", "height"), ()),
    "mesh": (("file",), ("scale",)),
}
_CUT_KEYS = ("cut_force", "press_force", "half_angle_deg")
OPERATION_TYPES = {
    "circular_cut": (("center", "radius"), ("normal", "n_forces", "clockwise") + _CUT_KEYS),
    "line_cut": (("start", "end"), ("normal", "n_forces") + _CUT_KEYS),
    "cut": (("points", "cut_direction"), ("press_direction",) + _CUT_KEYS),
    "drill": (("points",), ("axis", "thrust", "torque", "half_angle_deg")),
    "puncture": (("points",), ("axis", "thrust", "half_angle_deg")),
}


@dataclasses.dataclass(frozen=True, eq=False)
class Task:
    """Everything ``jaxforce plan`` needs.

    Attributes:
      name: label for output files.
      object: the object.
      operations: the forceful operations, in task order (checked by :func:`check_operations`).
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
      motion: the ``[motion]`` table as given, keys ``planner`` (str), ``time_limit`` (s),
        ``resolution`` (rad); empty: defaults.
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
    motion: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        where = f"task {self.name!r}"
        if not isinstance(self.object, Object):
            raise ValueError(f"{where}: object must be a jaxforce.Object, "
                             f"got {type(self.object).__name__}")
        if not isinstance(self.operations, op.Operations):
            raise ValueError(f"{where}: operations must be jaxforce.Operations, "
                             f"got {type(self.operations).__name__}")
        if self.model not in ("conic", "ideal"):
            raise ValueError(f"{where}: model must be 'conic' or 'ideal', got {self.model!r}")
        for key, low in (("n_grasps", 1), ("n_poses", 1), ("n_primitives", 3), ("seed", 0)):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"{where}: {key} must be an integer >= {low}, got {value!r}")
        if self.robot is not None and self.robot_links is None:
            raise ValueError(f"{where}: a robot URDF needs robot_links (left, right)")
        for key in ("tool_radius", "tool_length"):
            value = getattr(self, key)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{where}: [scene] {key} must be > 0 m, got {value!r}")
        if self.gripper is None:
            from .grasps import Gripper

            object.__setattr__(self, "gripper", Gripper())
        check_operations(self.object, self.operations)

    def replace(self, **changes) -> "Task":
        return dataclasses.replace(self, **changes)

    def load_robot(self, *, lazy: bool = True):
        """The task's ``kinematics.Robot`` (the built-in one when ``robot`` is ``None``), by default
        lazy: its URDF is read when first needed, so a plan whose IK is cached skips torch."""
        from . import kinematics as K

        if self.robot is None:
            return K.default_robot(lazy=lazy, bases=self.robot_bases)
        return K.load_robot(self.robot, *self.robot_links, srdf=self.robot_srdf,
                            root_link=self.robot_root, lazy=lazy)


# --------------------------------------------------------------------------------------------
# Operations against the object


def check_operations(obj: Object, ops: op.Operations, labels=None) -> None:
    """Check that every operation acts on the object's surface and pushes into it.

    A point must lie within :data:`SURFACE_TOLERANCE` of the bounding-box diagonal of the surface;
    every operation's nominal force (drilling and puncturing thrust, cutting's press force with
    its cut) must point into the object at the nearest surface point.

    Args:
      obj: the object.
      ops: ``n_ops`` operations in the object frame.
      labels: ``n_ops`` names used in messages (default ``"operation <i>"``).

    Raises:
      ValueError: naming the operation and the field (``point``, ``force``).
    """
    import trimesh

    labels = labels or [f"operation {i} ({k})" for i, k in enumerate(ops.kinds)]
    mesh = obj.mesh
    diagonal = float(np.linalg.norm(mesh.extents))
    tolerance = SURFACE_TOLERANCE * diagonal
    closest, distance, triangle = trimesh.proximity.closest_point(mesh, ops.points)
    for i in np.flatnonzero(distance > tolerance):
        raise ValueError(
            f"{labels[i]}: point {np.round(ops.points[i], 4).tolist()} m lies {distance[i]:.3g} m "
            f"from the surface of {obj.name!r} (tolerance {tolerance:.3g} m, "
            f"{SURFACE_TOLERANCE:.0%} of its size); the nearest surface point is "
            f"{np.round(closest[i], 4).tolist()}")
    direction = ops.forces / np.linalg.norm(ops.forces, axis=1, keepdims=True)
    inward = np.einsum("ij,ij->i", direction, mesh.face_normals[triangle]) < 0.0
    if not inward.all():
        # at an edge or corner the nearest face is one of several: a step along the force from the
        # surface point must enter the solid
        step = closest[~inward] + 1e-3 * diagonal * direction[~inward]
        inward[~inward] = mesh.contains(step)
    for i in np.flatnonzero(~inward):
        field = "press_direction / normal" if ops.kinds[i] == "cut" else "axis"
        raise ValueError(
            f"{labels[i]}: force {np.round(ops.forces[i], 3).tolist()} N points out of "
            f"{obj.name!r} at its point (outward normal there "
            f"{np.round(mesh.face_normals[triangle[i]], 3).tolist()}); a {ops.kinds[i]} pushes "
            f"into the object: check {field}")


# --------------------------------------------------------------------------------------------
# Schema checks: every value is converted here, with a message naming its table and key


def _unknown(key, known, where):
    close = difflib.get_close_matches(key, list(known), n=1, cutoff=0.6)
    hint = f"; did you mean {close[0]!r}?" if close else f"; known: {', '.join(sorted(known))}"
    return ValueError(f"{where}: unknown key {key!r}{hint}")


def _number(value, field: Field, name):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a number{_in(field)}, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return float(value)


def _in(field: Field):
    return f" in {field.unit}" if field.unit else ""


def _check_range(value, field: Field, name):
    unit = f" {field.unit}" if field.unit else ""
    if field.low is not None and (value <= field.low if field.open_low else value < field.low):
        relation = ">" if field.open_low else ">="
        raise ValueError(f"{name} must be {relation} {field.low:g}{unit}, got {value!r}{unit}")
    if field.high is not None and (value >= field.high if field.open_high else value > field.high):
        relation = "<" if field.open_high else "<="
        raise ValueError(f"{name} must be {relation} {field.high:g}{unit}, got {value!r}{unit}")


def _convert(value, field: Field, name):
    """The checked value of one key (``name`` is ``"<table> <key>"`` for messages)."""
    kind = field.kind
    if kind == "str":
        if not isinstance(value, str):
            raise ValueError(f"{name} must be a string, got {value!r}")
        if field.choices and value not in field.choices:
            close = difflib.get_close_matches(value, field.choices, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(f"{name} must be one of {', '.join(map(repr, field.choices))}, "
                             f"got {value!r}{hint}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise ValueError(f"{name} must be true or false, got {value!r}")
        return value
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{name} must be an integer, got {value!r}")
        _check_range(value, field, name)
        return value
    if kind == "float":
        value = _number(value, field, name)
        _check_range(value, field, name)
        return value
    # vectors: vec2, vec3, points (n, 3), vectors (3,) or (n, 3)
    length = 2 if kind == "vec2" else 3
    shape = f"[{', '.join('xyz'[:length])}]" if length == 3 else "[sx, sy]"
    if not isinstance(value, list) or not value:
        many = " or a list of them" if kind in ("points", "vectors") else ""
        raise ValueError(f"{name} must be a list {shape}{many}{_in(field)}, got {value!r}")
    many = kind in ("points", "vectors") and isinstance(value[0], list)
    rows = value if many else [value]
    for row in rows:
        if not isinstance(row, list) or len(row) != length:
            raise ValueError(f"{name} must hold {length} numbers {shape}{_in(field)}, got {row!r}")
        for x in row:
            _number(x, field, name)
    array = np.asarray(rows, dtype=float)
    for x in array.ravel():
        _check_range(float(x), field, name)
    if field.nonzero and np.any(np.linalg.norm(array, axis=1) < 1e-12):
        raise ValueError(f"{name} must be a non-zero direction, got {value!r}")
    return array if kind in ("points", "vectors") else array[0]


def _check_table(table, schema, where, allowed=None, required=(), context=""):
    """Convert a table's keys by ``schema``; ``allowed`` and ``required`` narrow it (a shape)."""
    if not isinstance(table, dict):
        raise ValueError(f"{where} must be a table, got {table!r}")
    out = {}
    for key, value in table.items():
        if key not in schema:
            raise _unknown(key, allowed if allowed is not None else schema, where)
        if allowed is not None and key not in allowed:
            raise ValueError(f"{where}: key {key!r} does not apply {context} (its keys: "
                             f"{', '.join(allowed)})")
        out[key] = _convert(value, schema[key], f"{where} {key}")
    for key in required:
        if key not in out:
            unit = schema[key].unit
            raise ValueError(f"{where}: missing required key {key!r}{f' ({unit})' if unit else ''}"
                             f" {context}".rstrip())
    return out


def _resolve(path, base):
    path = Path(path).expanduser()
    return path if base is None or path.is_absolute() else base / path


# --------------------------------------------------------------------------------------------
# Building the task


def _object_from_table(d: dict, base: Path | None) -> Object:
    shape = d.get("shape", "box")
    shape = _convert(shape, SCHEMA["object"]["shape"], "[object] shape")
    required, extra = OBJECT_SHAPES[shape]
    d = _check_table(d, SCHEMA["object"], "[object]", _OBJECT_COMMON + required + extra, required,
                     f"to shape {shape!r}")
    if "mass" in d and "density" in d:
        raise ValueError("[object]: give mass (kg) or density (kg/m^3), not both")
    mass, density = d.get("mass"), d.get("density")
    if mass is None and density is None:
        density = 600.0
    name = d.get("name", shape)
    kw = dict(mass=mass, density=density, name=name)
    if shape == "box":
        obj = Object.box(d["extents"], **kw)
    elif shape == "cylinder":
        obj = Object.cylinder(d["radius"], d["height"], **kw)
    else:
        path = _resolve(d["file"], base)
        if not path.is_file():
            raise ValueError(f"[object] file: mesh file {str(path)!r} does not exist")
        obj = Object.from_file(path, scale=d.get("scale", 1.0), **kw)
    if "com" in d:
        obj = dataclasses.replace(obj, com=d["com"])
    return obj


def _operations_from_table(d: dict, index: int):
    """``(Operations, labels)`` of one ``[[operations]]`` entry."""
    where = f"[[operations]] #{index}"
    if not isinstance(d, dict):
        raise ValueError(f"{where} must be a table, got {d!r}")
    if "type" not in d:
        raise ValueError(f"{where}: missing required key 'type' "
                         f"({', '.join(OPERATION_TYPES)})")
    kind = _convert(d["type"], SCHEMA["operations"]["type"], f"{where} type")
    where = f"[[operations]] #{index} ({kind})"
    required, extra = OPERATION_TYPES[kind]
    d = _check_table(d, SCHEMA["operations"], where, ("type",) + required + extra, required,
                     f"to type {kind!r}")
    kwargs = {key: d[key] for key in ("cut_force", "press_force", "thrust", "torque") if key in d}
    if "half_angle_deg" in d:
        kwargs["half_angle"] = np.deg2rad(d["half_angle_deg"])
    points = d.get("points")
    for key in ("cut_direction", "press_direction", "axis"):
        if key in d and len(d[key]) not in (1, len(points)):
            raise ValueError(f"{where} {key}: give one direction or one per point ({len(points)}), "
                             f"got {len(d[key])}")
    normal = d.get("normal", (0.0, 0.0, 1.0))
    down = np.array([0.0, 0.0, -1.0])
    if kind == "circular_cut":
        ops = op.circular_cut(d["center"], d["radius"], normal=normal,
                              n_forces=d.get("n_forces", 20),
                              clockwise=d.get("clockwise", False), **kwargs)
    elif kind == "line_cut":
        if np.linalg.norm(d["end"] - d["start"]) < 1e-12:
            raise ValueError(f"{where} end: the cut has zero length (end equals start)")
        ops = op.line_cut(d["start"], d["end"], normal=normal, n_forces=d.get("n_forces", 10),
                          **kwargs)
    elif kind == "cut":
        ops = op.cutting(points, d["cut_direction"], d.get("press_direction", down), **kwargs)
    elif kind == "drill":
        ops = op.drilling(points, d.get("axis", down), **kwargs)
    else:
        ops = op.puncturing(points, d.get("axis", down), **kwargs)
    field = "points" if points is not None else "the path"
    labels = [f"{where} {field}[{j}]" for j in range(len(ops))]
    return ops, labels


def task_from_dict(d: dict, base: Path | None = None) -> Task:
    """A :class:`Task` from a parsed TOML document, checked against :data:`SCHEMA`.

    Args:
      d: the document.
      base: folder for relative paths (mesh, URDF, SRDF), usually the task file's.

    Raises:
      ValueError: naming the table, the key (and the operation's index) at fault.
    """
    if not isinstance(d, dict):
        raise ValueError(f"a task must be a table, got {type(d).__name__}")
    for key in d:
        if key not in SCHEMA:
            raise _unknown(key, SCHEMA, "task")
    name = _convert(d.get("name", "task"), SCHEMA["name"], "name")
    entries = d.get("operations")
    if not entries:
        raise ValueError("task has no [[operations]] (add at least one [[operations]] table)")
    if not isinstance(entries, list):
        raise ValueError("operations must be an array of tables, written [[operations]]")
    tables = {key: _check_table(d.get(key, {}), SCHEMA[key], f"[{key}]")
              for key in ("gripper", "planner", "robot", "scene", "motion")}
    robot = tables["robot"]
    if "urdf" in robot:
        for key in ("left_link", "right_link"):
            if key not in robot:
                raise ValueError(f"[robot]: a urdf needs {key!r} (the gripper link of that arm)")
    else:
        for key in ("srdf", "left_link", "right_link", "root_link"):
            if key in robot:
                raise ValueError(f"[robot] {key}: only applies with a urdf (add urdf = \"...\")")
    given = [f"{arm}_base_{part}" for arm in ("left", "right") for part in ("xyz", "rpy")
             if f"{arm}_base_{part}" in robot]
    if given and "urdf" in robot:
        raise ValueError(f"[robot] {given[0]}: base poses place the built-in Panda station's "
                         "arms; a user URDF places its own")
    for key in ("urdf", "srdf"):
        if key in robot:
            robot[key] = str(_resolve(robot[key], base))
            if not Path(robot[key]).is_file():
                raise ValueError(f"[robot] {key}: file {robot[key]!r} does not exist")
    obj = _object_from_table(d.get("object", {}), base)
    built = [_operations_from_table(o, i) for i, o in enumerate(entries)]
    ops = op.Operations.concatenate([b[0] for b in built])
    check_operations(obj, ops, [label for b in built for label in b[1]])
    from .grasps import Gripper

    gripper = tables["gripper"]
    if "palm_size" in gripper:
        gripper["palm_size"] = tuple(gripper["palm_size"].tolist())
    try:
        gripper = Gripper(**gripper)
    except ValueError as e:
        raise ValueError(f"[gripper]: {e}") from None
    planner = tables["planner"]
    bases = None
    if given:
        from .kinematics import DEFAULT_BASES

        bases = {arm: tuple(tuple(robot[f"{arm}_base_{part}"].tolist())
                            if f"{arm}_base_{part}" in robot else default[i]
                            for i, part in enumerate(("xyz", "rpy")))
                 for arm, default in DEFAULT_BASES.items()}
    scene = tables["scene"]
    table = None
    if scene.get("table", False):
        center = scene.get("table_center", np.array(_TABLE_CENTER))
        size = scene.get("table_size", np.array(_TABLE_SIZE))
        table = (tuple(center.tolist()), tuple(size.tolist()))
    elif "table_center" in scene or "table_size" in scene:
        raise ValueError("[scene] table_center / table_size: given without table = true")
    return Task(
        name=name,
        object=obj,
        operations=ops,
        model=planner.get("model", "conic"),
        n_primitives=planner.get("n_primitives", 4),
        gripper=gripper,
        robot=robot.get("urdf"),
        robot_links=(robot["left_link"], robot["right_link"]) if "urdf" in robot else None,
        robot_root=robot.get("root_link"),
        robot_srdf=robot.get("srdf"),
        robot_bases=bases,
        table=table,
        tool_radius=scene.get("tool_radius", 0.03),
        tool_length=scene.get("tool_length", 0.30),
        motion=tables["motion"],
        n_grasps=planner.get("n_grasps", 200),
        n_poses=planner.get("n_poses", 1),
        seed=planner.get("seed", 0),
    )


def load_task(path) -> Task:
    """Load a TOML task file; every error names the file, then the table and key."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"task file {str(path)!r} does not exist")
    with open(path, "rb") as f:
        try:
            d = tomllib.load(f)
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"task file {str(path)!r} is not valid TOML: {e}") from None
        except UnicodeDecodeError as e:
            raise ValueError(f"task file {str(path)!r} is not UTF-8 text: {e}") from None
    try:
        return task_from_dict(d, base=path.parent)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def default_task() -> Task:
    """The built-in task: a circular cut of 20 forces on a wooden board, conic model nF = 4."""
    path = importlib.resources.files("jaxforce").joinpath("task_files/circular_cut.toml")
    return task_from_dict(tomllib.loads(path.read_bytes().decode()))
