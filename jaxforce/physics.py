"""Physics validation of grasps in MuJoCo: MJX (jit/vmap, GPU) or MuJoCo's C rollout (CPU threads).

A case is one object at one pose, held by one or more parallel-jaw grippers whose bases are fixed
in the world, loaded by gravity (-z world) and one operation wrench. The protocol, in steps of
``SimParams.timestep``:

  1. settle (``settle_time``): every finger pushes with its full force ``fmax`` (a force-limited
     position servo whose target lies 1.5 fmax / kp past first contact, so it is saturated at the
     contact but cannot chase the object along its axis); a support force that cancels gravity
     fades out over the first third, so the object is not dropped before friction builds;
  2. lock: each servo's target becomes its settled position plus ``1.02 fmax / kp``: a finger
     still pushes with ``fmax`` where it is, a finger pushed back keeps pushing with ``fmax`` (it
     yields), and a finger the object moves away from follows stiffly with less force. So every
     finger's normal force stays in ``[0, fmax]`` while the gripper resists loads along its
     closing axis -- the LP's per-contact limit ``sum(lam) <= fmax`` (the README's model section),
     not a
     force-controlled gripper (which cannot resist a push along its closing axis) and not a
     mechanically coupled one (whose fingers can exceed ``fmax``);
  3. load (``ramp_time`` 0.3 s then ``hold_time`` 1 s): the operation wrench grows linearly from
  zero and
     is held; it is applied through ``xfrc_applied`` (force and torque about the body's COM) in
     the world directions it has at the object's initial pose (the person pushes in a fixed
     direction; slips under threshold change it by a second-order amount).

The slip is measured from the end of settling: the largest displacement, during the load, of
the object's material point at the grasp centre (the mean of the contact points) and the
largest rotation angle. A case slips when either exceeds ``slip_translation`` (5 mm) or
``slip_rotation`` (3 deg), when settling under gravity alone already moved or turned the object
beyond them (the LP's margin includes ``s*(w_g)``; a grasp that slides several millimetres under
gravity and then wedges at a new pose must not count as held), or when the state became
non-finite (``status = 1``).

Contact and solver settings, and why (MuJoCo's documentation and issue tracker):
  * ``cone="elliptic"``: the exact Coulomb cone per contact (condim 4: ``(f_t / mu)^2 +
    (tau_n / gamma)^2 <= f_n^2``); the linearized LP is inside it (an inscribed 8-edge pyramid,
    and the soft-finger columns couple tangential force and torsion linearly), so near the
    boundary physics may hold where the LP says no (by up to sqrt(2) for combined
    tangential-force-and-torsion loads), never the other way round by model construction;
  * ``impratio=100``: MuJoCo's regularized friction lets a held object creep, at a rate
    proportional to the load and to 1/impratio (google-deepmind/mujoco issue 3328: ~2 mm/s at
    impratio 1, ~50-155 um/s at the documented grasping recipe ``cone="elliptic"
    impratio="10"``; the quadruped models of MuJoCo Menagerie use 100). Measured here: a box
    held against half its torsional limit turned 5.1 deg in a 1 s hold at impratio 10 (read as
    a slip) and 0.5 deg at 100; translational creep fell from 0.1 mm to 0.01 mm;
  * ``iterations=100, ls_iterations=50`` (MuJoCo's defaults): at impratio 100 the problem is
    stiffer, and with 20 line-search iterations a grasp with coincident duplicate pads dropped
    the object; the Newton solver stops early when converged, so the cap costs little;
  * ``hold_time=1.0`` s: a slow slip (creep, or a barely overloaded grasp sliding slowly) needs
    time to cross the thresholds. At impratio 10 with a 0.3 s hold, 156 of the agreement study's
    217 "LP unstable but held" cases slipped when held 1.5 s; at impratio 100 with a 1 s hold,
    28 of 178 slipped when held 4 s (experiments/physics_agreement.py, "long_hold_recheck");
  * ``noslip_iterations``: not used -- MJX does not implement it, and the C backend must match;
  * pad ``solref="0.004 1"`` (the time constant MuJoCo allows at 2 ms steps: 2 x timestep) and
    ``solimp dmax=0.99``: stiff pads; at the default 0.02 s the penetration under 70 N is
    millimetres and its change under load alone would read as slip;
  * ``integrator="implicitfast"``: the finger servos' damping ``kv`` is integrated implicitly,
    so the stiff lock (``kp = 1e5`` N/m on 1 kg fingers, omega dt = 0.6) is stable at 2 ms;
  * finger bodies have ``gravcomp=1`` so their weight does not change the squeeze;
  * torsional friction ``gamma = (2/3) mu r`` (uniform pressure on a disc pad of radius r, the
    analytic soft-finger coefficient), as MuJoCo's second friction coefficient (a length);
  * pads default to spheres: sphere-box and sphere-(convex)mesh are MJX's cheap analytic
    collisions (7x faster than box pads there); ``pad="box"`` and ``"capsule"`` are available;
  * pads have ``priority=1`` so the contact takes their friction, condim and solver parameters.

Two modes (``SimParams.mode``). The careful mode is the protocol above with the settings below.
``SimParams.fast()`` is a validation mode for whole sets at once: float32 MJX, the Newton solver
capped at 8 iterations (8 line-search steps) with a tolerance exit at 1e-6, impratio 30 (float32
at impratio 100 with a capped solver let held grasps slip), and a settle/ramp/hold of
0.1/0.1/0.3 s (250 steps instead of 800). Contacts are generated for pad-object pairs only (the
geoms' contype/conaffinity exclude pad-pad pairs), so MJX's collision list has two pairs per
gripper. :func:`validate` re-runs a fast mode's doubtful cases (outcome against ``expected``,
a slip measure near its threshold, a non-finite state) in the careful mode, which decides;
``experiments/bench_physics.py`` measures each lever and the modes' agreement.

Backends: MuJoCo's C rollout (``mujoco.rollout``, a thread pool over ``nthread`` cores, always
float64) and MJX (``jax.jit(jax.vmap(...))``) with ``mjx_impl="jax"``; ``mjx_impl="warp"``
passes MuJoCo Warp to ``mjx.put_model`` where ``warp-lang`` is installed (not measured here).

MuJoCo is imported here only; nothing else in jaxforce imports this module at import time, and
MJX (which prints warp warnings to stdout) is imported lazily with stdout silenced.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import io
import os
import sys
import time
from typing import NamedTuple

import numpy as np

__all__ = [
    "PhysicsResult",
    "SimParams",
    "RECHECK_BAND",
    "build_scene_xml",
    "device_name",
    "gripper_poses_from_contacts",
    "point_wrenches",
    "supported_backends",
    "validate",
    "validate_contacts",
]

_BACKENDS = ("auto", "c", "mjx")
_PADS = ("sphere", "capsule", "box")
_OBJECT_GEOMS = ("auto", "box", "cylinder", "mesh")
# MJX's collision table (mujoco/mjx/_src/collision_driver.py, 4.2) for the pad x object pairs
# this module builds; the C backend collides every pair.
_MJX_PAIRS = {
    ("sphere", "box"),
    ("sphere", "mesh"),
    ("sphere", "cylinder"),
    ("capsule", "box"),
    ("capsule", "mesh"),
    ("capsule", "cylinder"),
    ("box", "box"),
    ("box", "mesh"),
}
STATUS_OK, STATUS_NONFINITE = 0, 1
_MODES = ("careful", "fast")
_MJX_IMPLS = ("jax", "warp")
# The numerical settings of the two modes (SimParams' defaults are the careful ones). The fast
# values are the kept levers of experiments/bench_physics.py.
_CAREFUL = dict(
    mode="careful",
    mjx_float64=True,
    iterations=100,
    ls_iterations=50,
    tolerance=1e-8,
    impratio=100.0,
    settle_time=0.3,
    ramp_time=0.3,
    hold_time=1.0,
)
_FAST = dict(
    mode="fast",
    mjx_float64=False,
    iterations=8,
    ls_iterations=8,
    tolerance=1e-6,
    impratio=30.0,
    settle_time=0.1,
    ramp_time=0.1,
    hold_time=0.3,
)
# A fast verdict is doubtful when a slip measure lies in this band of its threshold: a held case
# that moved half the way might cross it in the careful mode's longer hold, and a slip just over
# it may come from the shorter ramp's dynamics (experiments/bench_physics.py measures the band).
RECHECK_BAND = (0.5, 1.5)
# Settling servo target, in units of fmax / kp past the finger's initial (touching) position: the
# finger pushes with fmax until it has closed 0.5 fmax / kp (0.35 mm by default; pad penetration
# at fmax is ~0.05 mm), so gravity along a tilted closing axis cannot slide the object and both
# fingers along the axis (a target 1 cm deep let it slide 9 mm).
_SETTLE_TARGET = 1.5


@dataclasses.dataclass(frozen=True)
class SimParams:
    """Physical and numerical parameters of the physics check.

    Attributes:
      mu: pad-object friction coefficient.
      fmax: the most each finger pushes with [N] (the actuator's force limit; the LP's fmax).
      pad_radius: finger pad radius r [m] (sphere/capsule radius, half side of a box pad).
      torsion: torsional friction coefficient gamma [m]; ``None`` gives ``(2/3) mu r``.
      pad: ``"sphere"``, ``"capsule"`` (axis along the approach z) or ``"box"``.
      pad_thickness: box pad thickness along the closing axis [m].
      finger_mass: mass of each finger [kg] (weight compensated).
      kp, kv: finger lock stiffness [N/m] and damping [N s/m].
      timestep: [s]; settle_time, ramp_time, hold_time: protocol phases [s].
      slip_translation: [m] and slip_rotation: [rad]: failure thresholds.
      impratio, iterations, ls_iterations, tolerance: MuJoCo solver settings (the Newton
        solver stops once its relative improvement or gradient falls under ``tolerance``).
      mjx_float64: run MJX in float64 (the C backend always is). In float32, impratio 100 with
        stiff pads made MJX diverge from C (a held 60 N case slipped, a spinning one went
        non-finite); in float64 it matched C. Costs GPU throughput.
      object_geom: ``"auto"`` (a box when the mesh is one, else its convex mesh), ``"box"``,
        ``"cylinder"`` (the analytic primitive of a z-axis cylinder mesh such as
        ``Object.cylinder``; MJX collides it with sphere and capsule pads only) or ``"mesh"``.
      mode: ``"careful"`` or ``"fast"``, a label of the numerical settings (see :meth:`fast`);
        :func:`validate` re-runs a fast mode's doubtful cases with :meth:`careful`.
    """

    mu: float = 0.5
    fmax: float = 70.0
    pad_radius: float = 0.01
    torsion: float | None = None
    pad: str = "sphere"
    pad_thickness: float = 0.01
    finger_mass: float = 1.0
    kp: float = 1e5
    kv: float = 450.0
    timestep: float = 0.002
    settle_time: float = 0.3
    ramp_time: float = 0.3
    hold_time: float = 1.0
    slip_translation: float = 0.005
    slip_rotation: float = float(np.deg2rad(3.0))
    impratio: float = 100.0
    iterations: int = 100
    ls_iterations: int = 50
    tolerance: float = 1e-8
    object_geom: str = "auto"
    mjx_float64: bool = True
    mode: str = "careful"

    def __post_init__(self):
        for name in (
            "mu",
            "fmax",
            "pad_radius",
            "pad_thickness",
            "finger_mass",
            "kp",
            "kv",
            "timestep",
            "settle_time",
            "ramp_time",
            "slip_translation",
            "slip_rotation",
            "impratio",
        ):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"SimParams.{name} must be finite and > 0, got {value!r}")
        if not (np.isfinite(self.hold_time) and self.hold_time >= 0):
            raise ValueError(f"SimParams.hold_time must be finite and >= 0, got {self.hold_time!r}")
        if self.torsion is not None and not (np.isfinite(self.torsion) and self.torsion >= 0):
            raise ValueError(f"SimParams.torsion must be finite and >= 0, got {self.torsion!r}")
        if self.pad not in _PADS:
            raise ValueError(f"SimParams.pad must be one of {_PADS}, got {self.pad!r}")
        if self.object_geom not in _OBJECT_GEOMS:
            raise ValueError(
                f"SimParams.object_geom must be one of {_OBJECT_GEOMS}, got {self.object_geom!r}"
            )
        if self.iterations < 1 or self.ls_iterations < 1:
            raise ValueError("SimParams.iterations and ls_iterations must be >= 1")
        if not (np.isfinite(self.tolerance) and self.tolerance >= 0):
            raise ValueError(f"SimParams.tolerance must be finite and >= 0, got {self.tolerance!r}")
        if self.mode not in _MODES:
            raise ValueError(f"SimParams.mode must be one of {_MODES}, got {self.mode!r}")

    @staticmethod
    def fast(**overrides) -> "SimParams":
        """The fast validation mode: float32 MJX, a capped solver with a tolerance exit, and a
        shorter protocol; physical parameters (mu, fmax, pads, thresholds) as given.

        Each lever's effect on speed and on agreement is measured by
        ``experiments/bench_physics.py``. Its doubtful cases are re-run in the careful mode by
        :func:`validate`.
        """
        kwargs = dict(_FAST)
        kwargs.update(overrides)
        return SimParams(**kwargs)

    def careful(self) -> "SimParams":
        """The careful mode with this instance's physical parameters (numerical ones reset)."""
        return dataclasses.replace(self, **_CAREFUL)

    @property
    def gamma(self) -> float:
        """The torsional friction coefficient [m] the scene and the matching LP use."""
        return (
            (2.0 / 3.0) * self.mu * self.pad_radius if self.torsion is None else float(self.torsion)
        )

    @property
    def steps(self) -> tuple[int, int, int]:
        """``(n_settle, n_ramp, n_hold)`` step counts."""
        return tuple(
            max(1, int(round(t / self.timestep))) if i < 2 else int(round(t / self.timestep))
            for i, t in enumerate((self.settle_time, self.ramp_time, self.hold_time))
        )

    @staticmethod
    def from_gripper(gripper, **overrides) -> "SimParams":
        """Parameters from a ``jaxforce.grasps.Gripper`` (its ``mu``, ``fmax``, ``pad_radius``)."""
        fmax = getattr(gripper, "fmax", getattr(gripper, "force_limit", None))
        if fmax is None or not hasattr(gripper, "mu") or not hasattr(gripper, "pad_radius"):
            raise ValueError(
                f"{type(gripper).__name__} lacks mu, fmax (or force_limit) or pad_radius"
            )
        kwargs = {
            "mu": float(gripper.mu),
            "fmax": float(fmax),
            "pad_radius": float(gripper.pad_radius),
        }
        kwargs.update(overrides)
        return SimParams(**kwargs)


class PhysicsResult(NamedTuple):
    """Per-case outcome of :func:`validate`.

    Attributes:
      held: ``(n_cases,)`` bool, the object stayed within both slip thresholds.
      slip_translation: ``(n_cases,)`` largest displacement of the grasp centre during the load [m]
        (``inf`` where the state became non-finite before either slip measure passed its
        threshold; a case with ``status == 1`` has not held).
      slip_rotation: ``(n_cases,)`` largest rotation of the object during the load [rad].
      settle_slip: ``(n_cases,)`` displacement of the grasp centre during settling [m] (gravity
        alone; a case whose settling exceeds a threshold has not held).
      settle_rotation: ``(n_cases,)`` rotation of the object during settling [rad].
      status: ``(n_cases,)`` int, 0 ok, 1 the simulation produced non-finite values.
      rechecked: ``(n_cases,)`` bool, the case was re-run in the careful mode, whose outcome the
        other fields then hold (only in the fast mode, see :func:`validate`).
      mode: ``"careful"`` or ``"fast"`` (``SimParams.mode``).
      backend: ``"c"`` or ``"mjx"``, the backend that ran the cases (re-checks ran on
        ``validate``'s ``recheck_backend``).
      device: that backend's device, in words (:func:`device_name`).
      seconds: wall time of the simulation, re-checks included, compilation excluded [s].
      cases_per_s: ``n_cases / seconds``.
      compile_seconds: MJX compilation time spent in this call [s] (0 when warm, and for C).
    """

    held: np.ndarray
    slip_translation: np.ndarray
    slip_rotation: np.ndarray
    settle_slip: np.ndarray
    settle_rotation: np.ndarray
    status: np.ndarray
    rechecked: np.ndarray
    mode: str
    backend: str
    device: str
    seconds: float
    cases_per_s: float
    compile_seconds: float

    def take(self, index) -> "PhysicsResult":
        """The result of a subset of cases (an index or mask over ``n_cases``)."""
        arrays = [np.asarray(a)[index] for a in self[:7]]
        return PhysicsResult(*arrays, *self[7:])


# ----------------------------------------------------------------------------- scene


def _object_shape(obj, params: SimParams):
    """``("box", centre (3,), half sizes (3,))``, ``("cylinder", centre, (radius, half height))``
    or ``("mesh", vertices, faces)``."""
    mesh = obj.mesh
    lo, hi = mesh.bounds
    box_volume = float(np.prod(hi - lo))
    is_box = len(mesh.vertices) == 8 and abs(mesh.volume - box_volume) <= 1e-9 + 1e-6 * box_volume
    if params.object_geom == "box" and not is_box:
        raise ValueError(
            f"object {obj.name!r} is not an axis-aligned box; use object_geom='mesh' or 'auto'"
        )
    if is_box and params.object_geom in ("auto", "box"):
        return "box", (lo + hi) / 2, (hi - lo) / 2
    if params.object_geom == "cylinder":
        centre = (lo + hi) / 2
        radial = np.linalg.norm(mesh.vertices[:, :2] - centre[:2], axis=1)
        on_caps = np.isclose(mesh.vertices[:, 2], lo[2]) | np.isclose(mesh.vertices[:, 2], hi[2])
        rim = radial[radial > 1e-9]  # trimesh's cylinders also hold the two cap centres
        if not (np.all(on_caps) and len(rim) and np.ptp(rim) <= 1e-6 + 1e-3 * rim.max()):
            raise ValueError(
                f"object {obj.name!r} is not a z-axis cylinder (prism of a regular polygon); "
                f"use object_geom='mesh' or 'auto'"
            )
        return "cylinder", centre, np.array([radial.max(), (hi[2] - lo[2]) / 2])
    if not mesh.is_convex:
        # MuJoCo collides a mesh through its convex hull: a non-convex object would be simulated
        # as a different shape, so refuse instead of answering for the hull.
        raise ValueError(
            f"object {obj.name!r}: non-convex meshes are not supported (MuJoCo and MJX collide a "
            "mesh "
            f"through its convex hull); decompose it or pass its convex hull"
        )
    return "mesh", np.asarray(mesh.vertices, float), np.asarray(mesh.faces, int)


def _check_pairs(obj_kind: str, params: SimParams, backend: str):
    if backend == "mjx" and (params.pad, obj_kind) not in _MJX_PAIRS:
        raise ValueError(
            f"MJX has no collision function for {params.pad} pads against a {obj_kind} object "
            f"(mujoco.mjx 4.2 collision table); use sphere/capsule pads, another object_geom, "
            f"or backend='c'"
        )


def _pad_offset(params: SimParams) -> float:
    """Distance from a finger body's origin to its pad surface along the closing axis."""
    return params.pad_thickness / 2 if params.pad == "box" else params.pad_radius


def _fmt(values) -> str:
    return " ".join(f"{float(v):.10g}" for v in np.ravel(values))


def _quat_wxyz(R):
    """Unit quaternions ``(..., 4)`` (w, x, y, z) of rotation matrices ``(..., 3, 3)``."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=float)
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()  # x, y, z, w
    return np.concatenate([q[:, 3:], q[:, :3]], axis=1).reshape(R.shape[:-2] + (4,))


def build_scene_xml(obj, object_pose, grasp_poses, widths, params: SimParams = SimParams()) -> str:
    """The MJCF of one case: the free object at its pose and fixed grippers at their grasps.

    Args:
      obj: ``jaxforce.objects.Object``.
      object_pose: ``(4, 4)`` object frame in the world.
      grasp_poses: ``(n_grippers, 4, 4)`` gripper frames in the object frame (origin midway
        between the contacts, x the closing axis from finger 0 to finger 1, z the approach).
      widths: ``(n_grippers,)`` distances between the two contacts [m].
      params: :class:`SimParams`.

    Returns:
      An MJCF string; ``mujoco.MjModel.from_xml_string`` compiles it.
    """
    object_pose = np.asarray(object_pose, float)
    grasp_poses = np.asarray(grasp_poses, float).reshape(-1, 4, 4)
    widths = np.asarray(widths, float).reshape(-1)
    kind, a, b = _object_shape(obj, params)
    gamma = params.gamma
    offset = _pad_offset(params)

    inertia = _object_inertia(obj)
    asset = ""
    if kind == "box":
        object_geom = f'type="box" pos="{_fmt(a)}" size="{_fmt(b)}"'
    elif kind == "cylinder":
        object_geom = f'type="cylinder" pos="{_fmt(a)}" size="{_fmt(b)}"'
    else:
        faces = " ".join(map(str, b.ravel()))
        asset = f'<asset><mesh name="object" vertex="{_fmt(a)}" face="{faces}"/></asset>'
        object_geom = 'type="mesh" mesh="object"'
    if params.pad == "sphere":
        pad_geom = f'type="sphere" size="{params.pad_radius:.10g}"'
    elif params.pad == "capsule":
        pad_geom = f'type="capsule" size="{params.pad_radius:.10g} {params.pad_radius:.10g}"'
    else:
        r = params.pad_radius
        pad_geom = f'type="box" size="{params.pad_thickness / 2:.10g} {r:.10g} {r:.10g}"'
    pad_contact = (
        f'contype="2" conaffinity="1" priority="1" condim="4" friction="{params.mu:.10g} '
        f'{gamma:.10g} 0.0001" '
        f'solref="0.004 1" solimp="0.95 0.99 0.001 0.5 2"'
    )

    grippers, actuators = [], []
    world_grasps = object_pose[None] @ grasp_poses
    quats = _quat_wxyz(world_grasps[:, :3, :3])
    for g, (pose, quat, width) in enumerate(zip(world_grasps, quats, widths)):
        fingers = []
        for f, sign in enumerate((-1.0, 1.0)):
            name = f"g{g}f{f}"
            fingers.append(
                f'<body name="{name}" pos="{sign * (width / 2 + offset):.10g} 0 0" gravcomp="1">'
                f'<joint name="{name}" type="slide" axis="{-sign:.0f} 0 0"/>'
                f'<inertial pos="0 0 0" mass="{params.finger_mass:.10g}" diaginertia="1e-4 1e-4 '
                '1e-4"/>'
                f'<geom name="{name}" {pad_geom} {pad_contact} rgba="0.2 0.2 0.8 1"/></body>'
            )
            actuators.append(
                f'<position name="{name}" joint="{name}" kp="{params.kp:.10g}" '
                f'kv="{params.kv:.10g}" '
                f'forcerange="0 {params.fmax:.10g}"/>'
            )
        grippers.append(
            f'<body name="gripper{g}" pos="{_fmt(pose[:3, 3])}" '
            f'quat="{_fmt(quat)}">{"".join(fingers)}</body>'
        )

    obj_quat = _quat_wxyz(object_pose[:3, :3])
    return f"""<mujoco model="jaxforce_physics">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{params.timestep:.10g}" gravity="0 0 -9.81" cone="elliptic"
          impratio="{params.impratio:.10g}" integrator="implicitfast" solver="Newton"
          iterations="{params.iterations}" ls_iterations="{params.ls_iterations}"
          tolerance="{params.tolerance:.10g}"/>
  {asset}
  <worldbody>
    <body name="object" pos="{_fmt(object_pose[:3, 3])}" quat="{_fmt(obj_quat)}">
      <freejoint name="object"/>
      <inertial pos="{_fmt(obj.com)}" mass="{obj.mass:.10g}" fullinertia="{_fmt(inertia)}"/>
      <geom name="object" {object_geom} contype="1" conaffinity="2" condim="4"
            friction="{params.mu:.10g} {gamma:.10g} 0.0001" rgba="0.8 0.6 0.3 1"/>
    </body>
    {"".join(grippers)}
  </worldbody>
  <actuator>{"".join(actuators)}</actuator>
</mujoco>"""


def _object_inertia(obj):
    """``(6,)`` inertia (xx yy zz xy xz yz) about the COM, uniform density scaled to its mass."""
    mesh = obj.mesh
    inertia = np.asarray(mesh.moment_inertia, float) * (obj.mass / mesh.mass)
    shift = obj.com - np.asarray(
        mesh.center_mass, float
    )  # parallel-axis term when com is user-given
    inertia = inertia + obj.mass * (np.dot(shift, shift) * np.eye(3) - np.outer(shift, shift))
    return np.array(
        [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]]
    )


# ----------------------------------------------------------------------------- inputs


def gripper_poses_from_contacts(points, normals=None):
    """Gripper frames and widths from the two contacts of each grasp.

    Args:
      points: ``(..., 2, 3)`` contact points in the object frame (finger 0 then finger 1).
      normals: optional ``(..., 2, 3)`` inward normals, used only to check that the fingers
        push towards each other (a parallel-jaw gripper closes along its x axis).

    Returns:
      ``(poses (..., 4, 4), widths (...,))``: origin midway, x from contact 0 to contact 1,
      z = ``t1(x)`` of the tangent-basis rule of the README's model section (the approach is free
      for round pads).
    """
    points = np.asarray(points, float)
    if points.shape[-2:] != (2, 3):
        raise ValueError(f"contact points must be (..., 2, 3), got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError("contact points contain NaN or inf")
    axis = points[..., 1, :] - points[..., 0, :]
    widths = np.linalg.norm(axis, axis=-1)
    if np.any(widths < 1e-6):
        raise ValueError("two contacts of a grasp coincide (width < 1 um)")
    x = axis / widths[..., None]
    if normals is not None:
        normals = np.asarray(normals, float)
        if normals.shape != points.shape:
            raise ValueError(f"normals {normals.shape} must match points {points.shape}")
        # finger 0 pushes along +x and finger 1 along -x
        if np.any(np.einsum("...i,...i->...", normals[..., 0, :], x) <= 0) or np.any(
            np.einsum("...i,...i->...", normals[..., 1, :], x) >= 0
        ):
            raise ValueError(
                "contact normals must point towards the other finger (inward, along the closing "
                "axis)"
            )
    e = np.eye(3)[np.argmin(np.abs(x), axis=-1)]
    z = np.cross(x, e)
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    y = np.cross(z, x)
    poses = np.zeros(points.shape[:-2] + (4, 4))
    poses[..., :3, 0], poses[..., :3, 1], poses[..., :3, 2] = x, y, z
    poses[..., :3, 3] = points.mean(axis=-2)
    poses[..., 3, 3] = 1.0
    return poses, widths


def _grasp_arrays(grasps, widths):
    """``(poses (n_cases, n_grippers, 4, 4), widths (n_cases, n_grippers))`` from accepted forms."""
    if hasattr(grasps, "poses") and hasattr(grasps, "widths"):  # a jaxforce.grasps.Grasps
        poses, widths = (
            np.asarray(grasps.poses, float)[:, None],
            np.asarray(grasps.widths, float)[:, None],
        )
    elif (
        isinstance(grasps, (list, tuple)) and grasps and hasattr(grasps[0], "poses")
    ):  # one Grasps per gripper
        if len({len(g.widths) for g in grasps}) != 1:
            raise ValueError(
                "the Grasps of the grippers must have the same length (one grasp per case)"
            )
        poses = np.stack([np.asarray(g.poses, float) for g in grasps], axis=1)
        widths = np.stack([np.asarray(g.widths, float) for g in grasps], axis=1)
    else:
        poses = np.asarray(grasps, float)
        if widths is None:
            raise ValueError("widths are required when grasps are given as pose arrays")
        widths = np.asarray(widths, float)
        if poses.ndim == 3:
            poses, widths = poses[:, None], widths.reshape(-1, 1)
    if poses.ndim != 4 or poses.shape[-2:] != (4, 4):
        raise ValueError(f"grasp poses must be (n_cases, n_grippers, 4, 4), got {poses.shape}")
    if widths.shape != poses.shape[:2]:
        raise ValueError(f"widths {widths.shape} must be (n_cases, n_grippers) = {poses.shape[:2]}")
    if not (np.all(np.isfinite(poses)) and np.all(np.isfinite(widths))):
        raise ValueError("grasp poses or widths contain NaN or inf")
    if np.any(widths <= 0):
        raise ValueError(f"grasp widths must be > 0, got min {widths.min():.3g}")
    R = poses[..., :3, :3]
    if np.any(np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)) > 1e-6) or np.any(
        np.linalg.det(R) < 0
    ):
        raise ValueError("grasp poses must hold proper rotations")
    return poses, widths


def supported_backends() -> tuple[str, ...]:
    """``("c",)`` plus ``"mjx"`` when mujoco-mjx imports."""
    try:
        _import_mjx()
        return ("c", "mjx")
    except ImportError:
        return ("c",)


def _import_mjx():
    # MJX prints warp warnings to stdout on import; keep the CLI's and experiments' output clean.
    buffer = io.StringIO()
    try:
        stdout_fd = sys.stdout.fileno()
    except (AttributeError, io.UnsupportedOperation, ValueError):
        stdout_fd = None
    saved = os.dup(stdout_fd) if stdout_fd is not None else None
    try:
        if saved is not None:
            sys.stdout.flush()
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, stdout_fd)
            os.close(devnull)
        with contextlib.redirect_stdout(buffer):
            from mujoco import mjx
    finally:
        if saved is not None:
            sys.stdout.flush()
            os.dup2(saved, stdout_fd)
            os.close(saved)
    return mjx


def _resolve_backend(backend: str) -> str:
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
    if backend != "auto":
        return backend
    import jax

    return "mjx" if any(d.platform == "gpu" for d in jax.devices()) else "c"


# ----------------------------------------------------------------------------- validate


class _Cases(NamedTuple):
    body_pos: np.ndarray  # (n, nbody, 3)
    body_quat: np.ndarray  # (n, nbody, 4)
    qpos: np.ndarray  # (n, nq)
    wrench_world: np.ndarray  # (n, 6) load about the COM, world directions at the initial pose
    support: np.ndarray  # (n, 3) world force that cancels gravity
    centre: np.ndarray  # (n, 3) grasp centre in the object frame


def _prepare(obj, object_pose, grasps, widths, wrenches, params, backend):
    import mujoco

    poses, widths = _grasp_arrays(grasps, widths)
    n_cases, n_grippers = poses.shape[:2]
    object_pose = np.asarray(object_pose, float)
    if object_pose.shape == (4, 4):
        object_pose = np.broadcast_to(object_pose, (n_cases, 4, 4))
    if object_pose.shape != (n_cases, 4, 4) or not np.all(np.isfinite(object_pose)):
        raise ValueError(
            f"object_pose must be a finite (4, 4) or (n_cases, 4, 4) = ({n_cases}, 4, 4); "
            f"got {object_pose.shape}"
        )
    R = object_pose[:, :3, :3]
    if np.any(np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)) > 1e-6) or np.any(
        np.linalg.det(R) < 0
    ):
        raise ValueError("object_pose must hold proper rotations")
    wrenches = np.asarray(wrenches, float)
    if wrenches.shape == (6,):
        wrenches = np.broadcast_to(wrenches, (n_cases, 6))
    if wrenches.shape != (n_cases, 6) or not np.all(np.isfinite(wrenches)):
        raise ValueError(
            f"wrenches must be finite (6,) or (n_cases, 6) = ({n_cases}, 6); got {wrenches.shape}"
        )
    if np.any(widths > 1.0):
        raise ValueError(f"grasp width {widths.max():.3g} m is beyond any parallel-jaw gripper")

    kind = _object_shape(obj, params)[0]
    _check_pairs(kind, params, backend)
    # A template at canonical placements: what a case changes is only body placements and the
    # object's initial qpos, so one compiled model (and one MJX compilation) serves every case.
    xml = build_scene_xml(
        obj,
        np.eye(4),
        np.broadcast_to(np.eye(4), (n_grippers, 4, 4)),
        np.full(n_grippers, 0.05),
        params,
    )
    model = mujoco.MjModel.from_xml_string(xml)

    # MJX vmaps over body_pos/body_quat; C copies the model per case.
    gripper_ids = [model.body(f"gripper{g}").id for g in range(n_grippers)]
    finger_ids = [[model.body(f"g{g}f{f}").id for f in range(2)] for g in range(n_grippers)]
    offset = _pad_offset(params)
    world = object_pose[:, None] @ poses  # (n, g, 4, 4)
    body_pos = np.broadcast_to(model.body_pos, (n_cases,) + model.body_pos.shape).copy()
    body_quat = np.broadcast_to(model.body_quat, (n_cases,) + model.body_quat.shape).copy()
    quats = _quat_wxyz(world[..., :3, :3])
    for g in range(n_grippers):
        body_pos[:, gripper_ids[g]] = world[:, g, :3, 3]
        body_quat[:, gripper_ids[g]] = quats[:, g]
        for f, sign in enumerate((-1.0, 1.0)):
            body_pos[:, finger_ids[g][f], 0] = sign * (widths[:, g] / 2 + offset)
    object_id = model.body("object").id
    body_pos[:, object_id] = object_pose[:, :3, 3]
    body_quat[:, object_id] = _quat_wxyz(R)
    qpos = np.broadcast_to(model.qpos0, (n_cases, model.nq)).copy()
    adr = model.jnt_qposadr[model.joint("object").id]
    qpos[:, adr : adr + 3] = object_pose[:, :3, 3]
    qpos[:, adr + 3 : adr + 7] = _quat_wxyz(R)

    wrench_world = np.concatenate(
        [np.einsum("nij,nj->ni", R, wrenches[:, :3]), np.einsum("nij,nj->ni", R, wrenches[:, 3:])],
        axis=1,
    )
    support = np.broadcast_to(-obj.mass * np.asarray(model.opt.gravity), (n_cases, 3)).copy()
    # The grasp centre: the mean of all finger contacts, in the object frame.
    contacts = poses[..., :3, 3][:, :, None] + np.stack(
        [-(widths / 2)[..., None] * poses[..., :3, 0], (widths / 2)[..., None] * poses[..., :3, 0]],
        axis=2,
    )
    centre = contacts.reshape(n_cases, -1, 3).mean(axis=1)
    return xml, model, _Cases(body_pos, body_quat, qpos, wrench_world, support, centre)


def validate(
    obj,
    object_pose,
    grasps,
    wrenches,
    *,
    widths=None,
    params: SimParams = SimParams(),
    backend: str = "auto",
    chunk_size: int | None = None,
    progress: bool = False,
    nthread: int | None = None,
    mjx_impl: str = "jax",
    expected=None,
    recheck: bool = True,
    recheck_backend: str = "c",
) -> PhysicsResult:
    """Simulate each case and report whether the grasp held.

    Args:
      obj: ``jaxforce.objects.Object`` (box or convex mesh).
      object_pose: ``(4, 4)`` or ``(n_cases, 4, 4)`` object frame in the world (gravity is -z
        world).
      grasps: gripper frames in the object frame: ``(n_cases, n_grippers, 4, 4)`` or
        ``(n_cases, 4, 4)`` arrays (then ``widths`` is needed), a ``jaxforce.grasps.Grasps``
        (one gripper) or a sequence of them (one per gripper, one grasp per case).
      wrenches: ``(n_cases, 6)`` or ``(6,)`` operation wrench ``[f; tau]`` on the object, about
        its COM, in the object frame (``jaxforce.operations.operation_wrenches``); gravity is
        not included (the scene adds it).
      widths: ``(n_cases, n_grippers)`` contact distances, with pose arrays.
      params: :class:`SimParams` (use the same mu, fmax and gamma in the LP);
        ``SimParams.fast()`` for the fast mode.
      backend: ``"c"`` (MuJoCo's threaded C rollout), ``"mjx"`` (jit/vmap; GPU), or ``"auto"``
        (MJX when JAX sees a GPU).
      chunk_size: cases per batch (default 256 for C; for MJX the whole set up to 32,768 on a
        GPU, 512 on a CPU). MJX
        pads every batch to an explicit chunk_size, so it compiles once per scene template for
        all calls.
      progress: show a tqdm bar over chunks.
      nthread: C rollout threads (default: every core ``os.cpu_count()`` reports).
      mjx_impl: MJX's implementation, ``"jax"`` or ``"warp"`` (MuJoCo Warp, where ``warp-lang``
        is installed; ``mujoco.mjx.put_model(impl=...)``).
      expected: optional ``(n_cases,)`` bool verdicts to check against (e.g. the LP's
        ``s* >= 1``); in the fast mode a case whose outcome differs is re-run in the careful
        mode.
      recheck: in the fast mode, re-run in the careful mode (``params.careful()``) every case
        that differs from ``expected``, became non-finite, or whose slip measure lies within
        ``RECHECK_BAND`` of its threshold; the careful outcome decides.
      recheck_backend: backend of the re-checks (``"c"``: MuJoCo's float64 C rollout on the
        host's cores, no compilation).

    Returns:
      :class:`PhysicsResult`.
    """
    if not isinstance(params, SimParams):
        raise ValueError(f"params must be a SimParams, got {type(params).__name__}")
    if mjx_impl not in _MJX_IMPLS:
        raise ValueError(f"mjx_impl must be one of {_MJX_IMPLS}, got {mjx_impl!r}")
    if nthread is not None and (int(nthread) != nthread or nthread < 1):
        raise ValueError(f"nthread must be a positive integer, got {nthread!r}")
    backend = _resolve_backend(backend)
    xml, model, cases = _prepare(obj, object_pose, grasps, widths, wrenches, params, backend)
    n_cases = len(cases.qpos)
    if expected is not None:
        expected = np.asarray(expected)
        if expected.shape != (n_cases,) or expected.dtype != bool:
            raise ValueError(f"expected must be a ({n_cases},) bool array, got {expected.shape}")
    chunk = int(chunk_size or _default_chunk(backend))
    if chunk < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size!r}")
    threads = int(nthread or os.cpu_count() or 1)
    if backend == "c":

        def run(part):
            return _run_c(model, part, params, threads)

    else:
        # An explicit chunk_size pads every batch to it (one compilation for all calls); otherwise a
        # small batch is padded to a power of two, so varying sizes reuse few compilations.
        size = (
            chunk if chunk_size is not None else min(chunk, 1 << max(0, n_cases - 1).bit_length())
        )
        key = (xml, params, size, mjx_impl)
        if key not in _MJX_RUNNERS:  # jit once per scene template, parameters and chunk size
            _MJX_RUNNERS[key] = _make_mjx_runner(model, params, size, mjx_impl)
        run = _MJX_RUNNERS[key]
    outputs = []
    starts = range(0, n_cases, chunk)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc=f"physics ({backend}, {params.mode})", unit="chunk")
    compile_before = getattr(run, "compile_seconds", 0.0)
    t0 = time.perf_counter()
    for start in starts:
        outputs.append(run(_Cases(*(a[start : start + chunk] for a in cases))))
    compile_seconds = getattr(run, "compile_seconds", 0.0) - compile_before
    fields = _outcome(params, *(np.concatenate(x) for x in zip(*outputs)))
    rechecked = np.zeros(n_cases, bool)
    if params.mode == "fast" and recheck and n_cases:
        rechecked = _doubtful(params, fields, expected)
        if rechecked.any():
            careful = params.careful()
            recheck_backend = _resolve_backend(recheck_backend)
            _check_pairs(_object_shape(obj, careful)[0], careful, recheck_backend)
            sub = _Cases(*(a[rechecked] for a in cases))
            if recheck_backend == "c":
                again = _run_c(_model_with(xml, careful), sub, careful, threads)
            else:
                runner = _make_mjx_runner(
                    _model_with(xml, careful), careful, len(sub.qpos), mjx_impl
                )
                again = runner(sub)
                compile_seconds += runner.compile_seconds
            again = _outcome(careful, *again)
            fields = tuple(a.copy() for a in fields)
            for a, b in zip(fields, again):
                a[rechecked] = b
    seconds = time.perf_counter() - t0 - compile_seconds
    return PhysicsResult(
        *fields,
        rechecked,
        params.mode,
        backend,
        device_name(backend, threads),
        seconds,
        n_cases / seconds if seconds > 0 else float("inf"),
        compile_seconds,
    )


def _default_chunk(backend: str) -> int:
    if backend == "c":
        return 256
    import jax

    # a GPU takes the whole set in one batch; on XLA's CPU runtime (JAX 0.10, MuJoCo 4.2) a
    # 2,048-case batch of the fast mode stalled, while 512-case batches ran at full speed
    return 32768 if jax.devices()[0].platform == "gpu" else 512


def _model_with(xml: str, params: SimParams):
    """The compiled template ``xml`` with ``params``' solver options (same bodies and geoms)."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(xml)
    model.opt.impratio = params.impratio
    model.opt.iterations = params.iterations
    model.opt.ls_iterations = params.ls_iterations
    model.opt.tolerance = params.tolerance
    return model


def _outcome(params, settle, settle_rot, trans, rot, status):
    """``(held, trans, rot, settle, settle_rot, status)`` from a backend's raw measures."""
    bad = (status != STATUS_OK) | ~np.isfinite(settle) | ~np.isfinite(settle_rot)
    # a case that had slipped before its state became non-finite keeps its measures: a slip is
    # decided (an object thrown out of the grasp may later meet a degenerate collision)
    slipped_first = bad & (
        (np.nan_to_num(trans) > params.slip_translation)
        | (np.nan_to_num(rot) > params.slip_rotation)
    )
    trans, rot = (np.where(bad & ~slipped_first, np.inf, a) for a in (trans, rot))
    settle, settle_rot = (np.where(bad, np.inf, a) for a in (settle, settle_rot))
    held = (
        (~bad)
        & (trans <= params.slip_translation)
        & (rot <= params.slip_rotation)
        & (settle <= params.slip_translation)
        & (settle_rot <= params.slip_rotation)
    )
    status = np.where(bad, STATUS_NONFINITE, STATUS_OK).astype(np.int32)
    return held, trans, rot, settle, settle_rot, status


def _doubtful(params, fields, expected):
    """``(n_cases,)`` bool: fast outcomes the careful mode must decide."""
    held, trans, rot, settle, settle_rot, status = fields
    lo, hi = RECHECK_BAND
    slipped = (trans > params.slip_translation) | (rot > params.slip_rotation)
    doubt = (status != STATUS_OK) & ~(np.isfinite(trans) & np.isfinite(rot) & slipped)
    for value, limit in (
        (trans, params.slip_translation),
        (rot, params.slip_rotation),
        (settle, params.slip_translation),
        (settle_rot, params.slip_rotation),
    ):
        doubt |= (value >= lo * limit) & (value <= hi * limit)
    if expected is not None:
        doubt |= held != expected
    return doubt


def device_name(backend: str, nthread: int | None = None) -> str:
    """The device a backend runs on, in words (for results and reports)."""
    if backend == "mjx":
        import jax

        d = jax.devices()[0]
        return f"{d.platform}: {getattr(d, 'device_kind', d)}"
    threads = int(nthread or os.cpu_count() or 1)
    return f"cpu: {threads} threads of {os.cpu_count()} cores (MuJoCo C rollout)"


def point_wrenches(com, points, forces, torques=None):
    """Wrenches ``(n, 6)`` about the COM of forces ``(n, 3)`` applied at ``points (n, 3)``.

    ``[f; (p - com) x f + tau]`` in the object frame, ``torques (n, 3)`` optional pure torques
    (a drill's); :func:`validate` applies the result about the body's COM through ``xfrc_applied``.
    """
    points, forces = (
        np.atleast_2d(np.asarray(points, float)),
        np.atleast_2d(np.asarray(forces, float)),
    )
    if points.shape != forces.shape or points.shape[-1] != 3:
        raise ValueError(f"points {points.shape} and forces {forces.shape} must both be (n, 3)")
    torque = np.cross(points - np.asarray(com, float), forces)
    if torques is not None:
        torque = torque + np.asarray(torques, float)
    out = np.concatenate([forces, torque], axis=-1)
    if not np.all(np.isfinite(out)):
        raise ValueError("points, forces or torques contain NaN or inf")
    return out


def validate_contacts(
    obj, object_pose, points, wrenches, *, normals=None, **kwargs
) -> PhysicsResult:
    """:func:`validate` with grippers placed from their contacts.

    Args:
      points: ``(n_cases, n_grippers, 2, 3)`` or ``(n_cases, 2, 3)`` finger contact points in the
        object frame (finger 0, finger 1).
      normals: optional matching inward normals (checked to oppose along the closing axis).
      other arguments: as :func:`validate`.
    """
    points = np.asarray(points, float)
    if points.ndim == 3:
        points = points[:, None]
        normals = None if normals is None else np.asarray(normals, float)[:, None]
    poses, widths = gripper_poses_from_contacts(points, normals)
    return validate(obj, object_pose, poses, wrenches, widths=widths, **kwargs)


# ----------------------------------------------------------------------------- slip measures


def _ramp_profile(params: SimParams):
    n_settle, n_ramp, n_hold = params.steps
    support = np.clip(1.0 - np.arange(n_settle) / max(1, n_settle // 3), 0.0, 1.0)
    load = np.concatenate([np.arange(1, n_ramp + 1) / n_ramp, np.ones(n_hold)])
    return support, load


def _quat_angle_np(q0, q):
    """Rotation angle between unit quaternions ``(..., 4)``."""
    dot = np.abs(np.sum(q0 * q, axis=-1)) / (
        np.linalg.norm(q0, axis=-1) * np.linalg.norm(q, axis=-1)
    )
    return 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))


def _quat_rotate_np(q, v):
    w, u = q[..., :1], q[..., 1:]
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def _point_np(qpos_obj, centre):
    q = qpos_obj[..., 3:7] / np.linalg.norm(qpos_obj[..., 3:7], axis=-1, keepdims=True)
    return qpos_obj[..., :3] + _quat_rotate_np(q, centre)


# ----------------------------------------------------------------------------- C backend


def _run_c(model, cases: _Cases, params: SimParams, nthread: int):
    import mujoco
    from mujoco import rollout

    n = len(cases.qpos)
    support_profile, load_profile = _ramp_profile(params)
    n_settle = len(support_profile)
    obj_adr = model.jnt_qposadr[model.joint("object").id]
    object_id = model.body("object").id
    finger_qadr = model.jnt_qposadr[[model.actuator_trnid[a, 0] for a in range(model.nu)]]

    models = []
    for i in range(n):
        m = copy.copy(model)
        m.body_pos[:] = cases.body_pos[i]
        m.body_quat[:] = cases.body_quat[i]
        # qpos0 far away: if MuJoCo resets a diverged simulation, the reset reads as a huge slip
        # instead of "the object never moved".
        m.qpos0[obj_adr : obj_adr + 3] = 1e3
        models.append(m)
    # one MjData per thread: mujoco.rollout runs its thread pool over them (one: no pool)
    datas = [mujoco.MjData(model) for _ in range(max(1, min(nthread, n)))]

    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    ctrl_spec = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_XFRC_APPLIED
    scratch = mujoco.MjData(model)
    nstate = mujoco.mj_stateSize(model, spec)
    ncontrol = mujoco.mj_stateSize(model, ctrl_spec)
    qpos_off = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_TIME)
    initial = np.empty((n, nstate))
    for i in range(n):
        mujoco.mj_resetData(models[i], scratch)
        scratch.qpos[:] = cases.qpos[i]
        mujoco.mj_getState(models[i], scratch, initial[i], spec)

    def controls(ctrl, xfrc_object):  # ctrl (n, [steps,] nu), xfrc_object (n, steps, 6)
        steps = xfrc_object.shape[1]
        out = np.empty((n, steps, ncontrol))
        ctrl = np.broadcast_to(ctrl[:, None] if ctrl.ndim == 2 else ctrl, (n, steps, model.nu))
        # mj_getState orders CTRL before XFRC_APPLIED (mjtState bit order)
        out[..., : model.nu] = ctrl
        xfrc = np.zeros((n, steps, model.nbody, 6))
        xfrc[:, :, object_id] = xfrc_object
        out[..., model.nu :] = xfrc.reshape(n, steps, -1)
        return out

    settle_target = np.full((n, model.nu), _SETTLE_TARGET * params.fmax / params.kp)
    xfrc_settle = np.concatenate(
        [cases.support[:, None] * support_profile[None, :, None], np.zeros((n, n_settle, 3))],
        axis=2,
    )
    state_settle, _ = rollout.rollout(
        models, datas, initial, controls(settle_target, xfrc_settle), control_spec=ctrl_spec
    )
    last = state_settle[:, -1]
    q_settle = last[:, qpos_off + finger_qadr]
    lock_target = q_settle + 1.02 * params.fmax / params.kp
    xfrc_load = cases.wrench_world[:, None] * load_profile[None, :, None]
    state_load, _ = rollout.rollout(
        models, datas, last, controls(lock_target, xfrc_load), control_spec=ctrl_spec
    )

    obj0 = initial[:, qpos_off + obj_adr : qpos_off + obj_adr + 7]
    obj_s = last[:, qpos_off + obj_adr : qpos_off + obj_adr + 7]
    traj = state_load[:, :, qpos_off + obj_adr : qpos_off + obj_adr + 7]
    finite = np.all(np.isfinite(state_load), axis=(1, 2)) & np.all(np.isfinite(last), axis=1)
    with np.errstate(invalid="ignore", over="ignore"):
        p_s = _point_np(obj_s, cases.centre)
        trans = np.max(
            np.linalg.norm(_point_np(traj, cases.centre[:, None]) - p_s[:, None], axis=-1), axis=1
        )
        rot = np.max(_quat_angle_np(obj_s[:, None, 3:], traj[..., 3:]), axis=1)
        settle = np.linalg.norm(p_s - _point_np(obj0, cases.centre), axis=-1)
        settle_rot = _quat_angle_np(obj0[:, 3:], obj_s[:, 3:])
    status = np.where(finite & np.isfinite(trans) & np.isfinite(rot), STATUS_OK, STATUS_NONFINITE)
    return (
        np.nan_to_num(settle, nan=np.inf),
        np.nan_to_num(settle_rot, nan=np.inf),
        np.nan_to_num(trans, nan=np.inf),
        np.nan_to_num(rot, nan=np.inf),
        status,
    )


# ----------------------------------------------------------------------------- MJX backend


_MJX_RUNNERS: dict = {}


def _make_mjx_runner(model, params: SimParams, chunk: int, impl: str = "jax"):
    """A function ``cases -> outputs`` running a jit(vmap) rollout on chunks of ``chunk`` cases."""
    import jax
    import jax.numpy as jnp

    mjx = _import_mjx()

    # x64 is switched on only inside this runner (tracing and every call), as jaxforce.solver does
    def precision():
        return jax.enable_x64(bool(params.mjx_float64))

    with precision():
        return _build_mjx_runner(jax, jnp, mjx, model, params, chunk, precision, impl)


def _build_mjx_runner(jax, jnp, mjx, model, params, chunk, precision, impl):
    support_profile, load_profile = _ramp_profile(params)
    obj_adr = int(model.jnt_qposadr[model.joint("object").id])
    object_id = int(model.body("object").id)
    finger_qadr = np.asarray(
        [model.jnt_qposadr[model.actuator_trnid[a, 0]] for a in range(model.nu)]
    )
    mx = mjx.put_model(model, impl=impl)
    d0 = mjx.make_data(mx)
    support_profile = jnp.asarray(support_profile, dtype=d0.qpos.dtype)
    load_profile = jnp.asarray(load_profile, dtype=d0.qpos.dtype)
    lock_offset = 1.02 * params.fmax / params.kp
    settle_target = _SETTLE_TARGET * params.fmax / params.kp

    def quat_rotate(q, v):
        w, u = q[:1], q[1:]
        return v + 2.0 * jnp.cross(u, jnp.cross(u, v) + w * v)

    def point(qpos, centre):
        q = qpos[obj_adr + 3 : obj_adr + 7]
        q = q / jnp.linalg.norm(q)
        return qpos[obj_adr : obj_adr + 3] + quat_rotate(q, centre)

    def angle(qa, qb):
        dot = jnp.abs(jnp.dot(qa, qb)) / (jnp.linalg.norm(qa) * jnp.linalg.norm(qb))
        return 2.0 * jnp.arccos(jnp.clip(dot, 0.0, 1.0))

    n_settle = len(support_profile)
    support_scale = jnp.concatenate([support_profile, jnp.zeros_like(load_profile)])
    load_scale = jnp.concatenate([jnp.zeros_like(support_profile), load_profile])
    steps = jnp.arange(len(support_scale))

    def one_case(body_pos, body_quat, qpos, wrench_world, support, centre):
        m = mx.replace(body_pos=body_pos, body_quat=body_quat)
        d = d0.replace(qpos=qpos)
        p_0 = point(qpos, centre)

        # One scan over both phases (one compiled copy of mjx.step, half the compile time of two
        # scans); the settle/load switch is data, selected per step.
        def step(carry, xs):
            d, q_lock, p_s, quat_s, settle, settle_rot, trans, rot, finite = carry
            i, s_support, s_load = xs
            loading = i >= n_settle
            xfrc = jnp.zeros_like(d.xfrc_applied).at[object_id, :3].set(support * s_support)
            xfrc = xfrc.at[object_id].add(wrench_world * s_load)
            ctrl = jnp.where(loading, q_lock, jnp.full_like(q_lock, settle_target))
            d = mjx.step(m, d.replace(ctrl=ctrl, xfrc_applied=xfrc))
            ok = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
            p = point(d.qpos, centre)
            quat = d.qpos[obj_adr + 3 : obj_adr + 7]
            end_of_settle = i == n_settle - 1
            q_lock = jnp.where(end_of_settle, d.qpos[finger_qadr] + lock_offset, q_lock)
            p_s = jnp.where(end_of_settle, p, p_s)
            quat_s = jnp.where(end_of_settle, quat, quat_s)
            settle = jnp.where(end_of_settle, jnp.linalg.norm(p - p_0), settle)
            settle_rot = jnp.where(
                end_of_settle, angle(qpos[obj_adr + 3 : obj_adr + 7], quat), settle_rot
            )
            # a non-finite step would poison the max; keep the maxima finite and flag the case
            measure = loading & ok
            trans = jnp.where(measure, jnp.maximum(trans, jnp.linalg.norm(p - p_s)), trans)
            rot = jnp.where(measure, jnp.maximum(rot, angle(quat_s, quat)), rot)
            return (d, q_lock, p_s, quat_s, settle, settle_rot, trans, rot, finite & ok), None

        zero = jnp.zeros((), d.qpos.dtype)
        init = (
            d,
            jnp.zeros(len(finger_qadr), d.qpos.dtype),
            p_0,
            qpos[obj_adr + 3 : obj_adr + 7],
            zero,
            zero,
            zero,
            zero,
            jnp.array(True),
        )
        (d, _, _, _, settle, settle_rot, trans, rot, finite), _ = jax.lax.scan(
            step, init, (steps, support_scale, load_scale)
        )
        status = jnp.where(finite, STATUS_OK, STATUS_NONFINITE).astype(jnp.int32)
        return (
            jnp.where(finite, settle, 0.0),
            jnp.where(finite, settle_rot, 0.0),
            trans,
            rot,
            status,
        )

    batched = jax.jit(jax.vmap(one_case))
    dtype = np.dtype(d0.qpos.dtype)
    compiled = []

    def run(cases: _Cases):
        n = len(cases.qpos)
        pad = chunk - n
        arrays = [
            np.concatenate([a, np.repeat(a[-1:], pad, axis=0)]) if pad > 0 else a for a in cases
        ]
        with precision():
            args = [jnp.asarray(a, dtype=dtype) for a in arrays]
            if not compiled:  # compiled ahead of the first run, so its time is kept apart
                t0 = time.perf_counter()
                compiled.append(batched.lower(*args).compile())
                run.compile_seconds += time.perf_counter() - t0
            out = [np.asarray(o) for o in compiled[0](*args)]
        return tuple(o[:n].astype(float) if o.dtype != np.int32 else o[:n] for o in out)

    run.compile_seconds = 0.0
    return run
