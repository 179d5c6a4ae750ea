"""Physics replay of a whole plan in MuJoCo: both arms, their grippers, every operation's forces.

The scene is built with ``mujoco.MjSpec`` from the plan's robot URDF (``plan["robot"]["urdf"]``,
one file with both arms), which MuJoCo imports directly:
  * every arm joint gets a PD position servo with velocity feed-forward (``ctrl = q_d +
    (kv / kp) qdot_d`` gives ``kp (q_d - q) + kv (qdot_d - qdot)`` from one affine actuator),
    joint armature, and every robot body gravity compensation (``gravcomp=1``), so the arms
    follow the planned trajectories closely and the LP's loads are what the fingers carry; the
    servos are not torque-limited (the plan's joint-torque limits are the LP's business);
  * each finger joint gets the force-limited servo of :mod:`jaxforce.physics`: a closing
    finger pushes with the gripper's ``fmax`` (its target lies ``1.5 fmax / kp`` past the
    trajectory's width), and once it has settled its target is locked ``1.02 fmax / kp`` past
    where it stopped, so each finger's normal force stays in ``[0, fmax]`` while the gripper
    resists loads along its closing axis (the LP's per-contact limit); the finger mechanisms'
    coupling (URDF ``mimic``) is removed for that reason;
  * each finger carries a spherical pad of the gripper's pad radius at the gripper frame's
    height, standing ``PAD_PROUD`` proud of the finger's own geometry, with the contact and
    solver settings of :mod:`jaxforce.physics` (elliptic cones, ``impratio``, torsional
    friction ``gamma``, stiff ``solref``), so a grasp touches where the planner's contact model
    says;
  * the object is a free body (box or mesh, the plan's mass and centre of mass), the table a
    static box; robot geoms collide with the object only, the object with the table.

The steps are replayed in order. The object is held kinematically at its planned pose until
the first step that is neither an approach nor a close; then it is released (a support force
cancelling gravity fades out over a third of ``settle_time``). After each close step the arm
waits ``settle_time`` and locks its fingers; that instant is the grasp's reference. An operation
step ramps its forces (the nominal force, then each conic primitive, ``ramp_time`` between
them, each held ``hold_time``, then back to zero) at the operation's point, through
``xfrc_applied`` (force and torque about the object's COM) in the world directions the object
frame has at the planned pose.

The slip of a holding gripper is the displacement, in the gripper frame, of the object's
material point at the grasp centre since the grasp's reference, and the rotation angle of the
object in the gripper frame; it is measured every step while the gripper holds, regrasps
included. A replay holds when every slip stays under ``slip_translation`` (5 mm) and
``slip_rotation`` (3 deg), no body other than the fingers touches the object, and the
simulation stays finite.

MuJoCo is imported on use only.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .physics import SimParams
from .planner import read_plan_file

__all__ = [
    "ReplayResult",
    "ReplayScene",
    "ReplaySettings",
    "Touch",
    "build_replay_scene",
    "load_plan_dict",
    "replay_plan",
]

STEP_KINDS = ("approach", "operation", "move_object", "release", "move_gripper", "close")
ARMS = ("left", "right")
# Pad surface standing this far in front of the finger's own collision geometry, so the pad (the
# planner's contact) touches first.
PAD_PROUD = 1e-3
# A slip beyond this is a dropped object: the replay stops there.
DROP_DISTANCE = 0.05
VIDEO_SUFFIXES = (".gif", ".mp4", ".png")


@dataclasses.dataclass(frozen=True)
class ReplaySettings:
    """Settings of a replay.

    Attributes:
      sim: contact, finger-servo and solver settings, and the slip thresholds
        (:class:`jaxforce.physics.SimParams`; its ``mu``, ``fmax`` and ``pad_radius`` are the
        gripper's).
      arm_kp: ``(7,)`` arm joint stiffness [N m / rad], joints 1..7 of each arm.
      arm_kv: ``(7,)`` arm joint damping [N m s / rad].
      arm_armature: reflected rotor inertia of each arm joint [kg m^2].
      settle_time: wait after each close step before the fingers lock, and after releasing the
        object at the start [s].
      ramp_time: time between successive forces of an operation [s].
      hold_time: time each force is held [s].
      primitives: apply the conic model's primitive forces after the nominal one.
      force_scale: factor on every operation force (1: the plan's forces).
    """

    sim: SimParams = SimParams()
    arm_kp: tuple = (2e4, 2e4, 2e4, 2e4, 5e3, 5e3, 5e3)
    arm_kv: tuple = (400.0, 400.0, 400.0, 400.0, 100.0, 100.0, 100.0)
    arm_armature: float = 0.1
    settle_time: float = 0.3
    ramp_time: float = 0.3
    hold_time: float = 0.5
    primitives: bool = True
    force_scale: float = 1.0

    def __post_init__(self):
        if not isinstance(self.sim, SimParams):
            raise ValueError(
                f"ReplaySettings.sim must be a SimParams, got {type(self.sim).__name__}"
            )
        for name in ("arm_kp", "arm_kv"):
            value = np.asarray(getattr(self, name), float)
            if value.shape != (7,) or not np.all(np.isfinite(value)) or np.any(value <= 0):
                raise ValueError(
                    f"ReplaySettings.{name} must be 7 finite values > 0, got {value!r}"
                )
        for name in ("arm_armature", "settle_time", "ramp_time", "force_scale"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"ReplaySettings.{name} must be finite and > 0, got {value!r}")
        if not (np.isfinite(self.hold_time) and self.hold_time >= 0):
            raise ValueError(
                f"ReplaySettings.hold_time must be finite and >= 0, got {self.hold_time!r}"
            )

    @staticmethod
    def fast(**overrides) -> "ReplaySettings":
        """Short holds and ramps: a quick look (``jaxforce replay --fast``, the tests).

        The time step stays at 2 ms: at 4 ms the default plan's closed-chain object moves
        read 7.6 mm of slip where 2 ms reads 3.0 mm (the pads' ``solref`` follows the step)."""
        sim = overrides.pop("sim", SimParams())
        kwargs = dict(sim=sim, settle_time=0.2, ramp_time=0.1, hold_time=0.1)
        kwargs.update(overrides)
        return ReplaySettings(**kwargs)


class Touch(NamedTuple):
    """A body other than the fingers touching the object: its name, the step index, the time [s]."""

    body: str
    step: int
    time: float


class ReplayResult(NamedTuple):
    """Outcome of :func:`replay_plan`.

    Attributes:
      verdict: ``"ok"`` (the plan holds) or ``"failed"``.
      slip_mm: largest slip of the object relative to a holding gripper [mm].
      slip_mm_step, slip_mm_time: where it happened: the step index in ``plan["steps"]`` and the
        replay time [s] (-1 and 0.0 when no gripper ever held).
      slip_deg: largest rotation of the object relative to a holding gripper [deg].
      slip_deg_step, slip_deg_time: where it happened.
      touching: :class:`Touch` per body other than the fingers that touched the object (its
        first contact).
      reason: why the replay failed ("" when it held).
      wall_time: seconds the replay took.
      sim_time: simulated seconds.
      n_steps: plan steps replayed.
    """

    verdict: str
    slip_mm: float
    slip_mm_step: int
    slip_mm_time: float
    slip_deg: float
    slip_deg_step: int
    slip_deg_time: float
    touching: tuple
    reason: str
    wall_time: float
    sim_time: float
    n_steps: int

    @property
    def ok(self) -> bool:
        return self.verdict == "ok"

    def summary(self) -> str:
        """The one-line verdict."""
        line = (
            f"replay {self.verdict}: largest slip {self.slip_mm:.2f} mm (step {self.slip_mm_step}, "
            f"t={self.slip_mm_time:.2f} s), {self.slip_deg:.2f} deg (step {self.slip_deg_step}, "
            f"t={self.slip_deg_time:.2f} s)"
        )
        if self.touching:
            line += ", touching the object: " + ", ".join(
                f"{t.body} (step {t.step}, t={t.time:.2f} s)" for t in self.touching
            )
        line += f"; {self.n_steps} steps, {self.sim_time:.1f} s simulated in {self.wall_time:.1f} s"
        return line + (f" [{self.reason}]" if self.reason else "")


class ReplayScene(NamedTuple):
    """The compiled scene of a plan and the indices the replay reads.

    Attributes:
      model: ``mujoco.MjModel``.
      arm_qadr, arm_dadr: ``(14,)`` qpos / qvel addresses of the arm joints (``joint_names``).
      arm_actuators: ``(14,)`` actuator ids of the arm joints.
      finger_qadr: ``{"left": (2,), "right": (2,)}`` qpos addresses of each gripper's fingers.
      finger_actuators: ``{"left": (2,), "right": (2,)}`` actuator ids.
      gripper_body: ``{"left": id, "right": id}`` body ids of the gripper frames.
      finger_bodies: ids of the finger bodies (allowed to touch the object).
      object_body: body id of the object; object_qadr, object_dadr: its free joint's addresses.
      allowed_bodies: body ids whose contact with the object is allowed (fingers, table).
    """

    model: object
    arm_qadr: np.ndarray
    arm_dadr: np.ndarray
    arm_actuators: np.ndarray
    finger_qadr: dict
    finger_actuators: dict
    gripper_body: dict
    finger_bodies: frozenset
    object_body: int
    object_qadr: int
    object_dadr: int
    allowed_bodies: frozenset


# ----------------------------------------------------------------------------- the plan file


def load_plan_dict(plan) -> tuple[dict, Path]:
    """A plan as a dict and the folder its relative paths start from.

    ``plan`` is a path of a ``plan.json`` or an already parsed dict (relative paths then start
    from the current folder). Raises ``ValueError`` naming the file on a missing file, bad JSON,
    another schema version or a malformed field.
    """
    data, source, base = read_plan_file(plan)
    for key in ("robot", "object", "operations", "steps"):
        if key not in data:
            raise ValueError(f"{source}: missing field {key!r}")
    _check_plan(data, source)
    return data, base


def _check_plan(data, source):
    robot = data["robot"]
    for key in ("urdf", "joint_names", "finger_joint_names", "left_link", "right_link"):
        if robot.get(key) is None:
            raise ValueError(f"{source}: robot.{key} is missing (write plans with Plan.write)")
    if len(robot["joint_names"]) != 14:
        raise ValueError(
            f"{source}: robot.joint_names must name 14 arm joints, got {len(robot['joint_names'])}"
        )
    obj = data["object"]
    if obj.get("shape") not in ("box", "mesh"):
        raise ValueError(
            f"{source}: object.shape must be 'box' or 'mesh', got {obj.get('shape')!r}"
        )
    if not (np.isfinite(obj.get("mass", np.nan)) and obj["mass"] > 0):
        raise ValueError(f"{source}: object.mass must be > 0, got {obj.get('mass')!r}")
    if obj["shape"] == "box":
        extents = np.asarray(obj.get("extents", ()), float)
        if extents.shape != (3,) or not np.all(extents > 0):
            raise ValueError(
                f"{source}: object.extents must be three positive lengths, "
                f"got {obj.get('extents')!r}"
            )
    elif "file" not in obj:
        raise ValueError(f"{source}: a mesh object needs object.file")
    n_ops = len(data["operations"])
    if not data["steps"]:
        raise ValueError(f"{source}: steps is empty")
    last_t = -np.inf
    for k, step in enumerate(data["steps"]):
        where = f"{source}: steps[{k}]"
        if step.get("kind") not in STEP_KINDS:
            raise ValueError(f"{where}.kind must be one of {STEP_KINDS}, got {step.get('kind')!r}")
        if step.get("arm") not in (*ARMS, None):
            raise ValueError(
                f"{where}.arm must be 'left', 'right' or null, got {step.get('arm')!r}"
            )
        if step["kind"] == "operation" and not (
            isinstance(step.get("op"), int) and 0 <= step["op"] < n_ops
        ):
            raise ValueError(
                f"{where}.op must index operations (0..{n_ops - 1}), got {step.get('op')!r}"
            )
        traj = step.get("trajectory")
        if not isinstance(traj, dict):
            raise ValueError(f"{where}.trajectory is missing")
        try:
            t = np.asarray(traj.get("t", ()), float)
        except (TypeError, ValueError):
            t = np.zeros((0, 0))
        n = len(t)
        shapes = {"q": (n, 14), "object_pose": (n, 4, 4), "gripper_width": (n, 2)}
        if n == 0 or t.ndim != 1:
            raise ValueError(f"{where}.trajectory.t must be a non-empty list of times")
        for key, shape in shapes.items():
            try:
                value = np.asarray(traj.get(key, ()), float)
            except (TypeError, ValueError):
                value = np.zeros(0)  # ragged or non-numeric
            if value.shape != shape:
                raise ValueError(
                    f"{where}.trajectory.{key} must have shape {shape}, got {value.shape}"
                )
            if not np.all(np.isfinite(value)):
                raise ValueError(f"{where}.trajectory.{key} contains NaN or inf")
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0) or t[0] < last_t - 1e-9:
            raise ValueError(f"{where}.trajectory.t must be finite and non-decreasing across steps")
        last_t = t[-1]


def _resolve(base: Path, name) -> Path:
    path = Path(name)
    return path if path.is_absolute() else base / path


# ----------------------------------------------------------------------------- the scene


def _quat_wxyz(R):
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(R, float)).as_quat()
    return np.array([w, x, y, z])


def build_replay_scene(plan, settings: ReplaySettings = ReplaySettings()) -> ReplayScene:
    """The MuJoCo scene of a plan (module docstring): robot, pads and servos, object, table.

    Args:
      plan: a ``plan.json`` path or its dict (:func:`load_plan_dict`).
      settings: :class:`ReplaySettings`.
    """
    import mujoco

    data, base = load_plan_dict(plan)
    sim = settings.sim
    robot = data["robot"]
    urdf = _resolve(base, robot["urdf"])
    if not urdf.is_file():
        raise ValueError(f"robot URDF {str(urdf)!r} (plan robot.urdf) does not exist")
    try:
        spec = mujoco.MjSpec.from_file(str(urdf))
    except Exception as e:  # MuJoCo raises ValueError or its own error on unresolved meshes
        raise ValueError(f"robot URDF {str(urdf)!r}: MuJoCo cannot load it: {e}") from None
    # Keep every URDF link a body (the gripper frames, the hand), so contacts name their link.
    spec.compiler.fusestatic = False
    spec.compiler.discardvisual = True
    opt = spec.option
    opt.timestep = sim.timestep
    opt.gravity = [0.0, 0.0, -9.81]
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = sim.impratio
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    opt.iterations = sim.iterations
    opt.ls_iterations = sim.ls_iterations

    finger_joints = list(robot["finger_joint_names"])
    joint_names = list(robot["joint_names"])
    for eq in list(spec.equalities):  # URDF mimic couplings of the fingers (module docstring)
        spec.delete(eq)
    joints = {j.name: j for j in spec.joints}
    for name in joint_names + finger_joints:
        if name not in joints:
            raise ValueError(
                f"robot URDF {str(urdf)!r} has no joint {name!r} (plan robot.joint_names)"
            )
    bodies = {b.name: b for b in spec.bodies}
    links = {arm: robot[f"{arm}_link"] for arm in ARMS}
    for arm, link in links.items():
        if link not in bodies:
            raise ValueError(
                f"robot URDF {str(urdf)!r} has no link {link!r} (plan robot.{arm}_link)"
            )
    for body in spec.bodies:
        if body.name != "world":
            body.gravcomp = 1.0
    for geom in spec.geoms:
        geom.contype, geom.conaffinity = 1, 0
        geom.rgba = [0.82, 0.83, 0.86, 1.0]
    for name in joint_names:
        joints[name].armature = settings.arm_armature
    fingers = {
        arm: [j for j in finger_joints if _arm_of(j, links[arm], spec, finger_joints, links)]
        for arm in ARMS
    }
    for arm in ARMS:
        if len(fingers[arm]) != 2:
            raise ValueError(
                f"robot URDF {str(urdf)!r}: expected two finger joints under "
                f"{links[arm]!r}'s hand, found {fingers[arm]}"
            )
    for name in finger_joints:
        joints[name].armature = sim.finger_mass  # the stiff lock needs inertia (physics module)

    friction = [sim.mu, sim.gamma, 1e-4]
    # The finger geometry is placed from the compiled kinematics at the zero pose.
    model0 = spec.compile()
    d0 = mujoco.MjData(model0)
    mujoco.mj_kinematics(model0, d0)
    for arm in ARMS:
        g = model0.body(links[arm]).id
        p_grip = d0.xpos[g]
        for name in fingers[arm]:
            j = model0.joint(name)
            b = j.bodyid[0]
            axis_world = d0.xmat[b].reshape(3, 3) @ model0.jnt_axis[j.id]
            # the pad's surface is PAD_PROUD past the gripper centre at q = 0 (fingers closed)
            centre_world = p_grip + axis_world * (sim.pad_radius - PAD_PROUD)
            centre = d0.xmat[b].reshape(3, 3).T @ (centre_world - d0.xpos[b])
            pad = bodies[model0.body(b).name].add_geom()
            pad.name = f"{name}_pad"
            pad.type = mujoco.mjtGeom.mjGEOM_SPHERE
            pad.size = [sim.pad_radius, 0, 0]
            pad.pos = centre
            pad.contype, pad.conaffinity, pad.priority, pad.condim = 1, 0, 1, 4
            pad.friction = friction
            pad.solref = [2 * sim.timestep, 1.0]
            pad.solimp = [0.95, 0.99, 0.001, 0.5, 2.0]
            pad.mass = 0.0
            pad.rgba = [0.2, 0.2, 0.8, 1.0]
            act = spec.add_actuator()
            act.name = f"{name}_servo"
            act.trntype = mujoco.mjtTrn.mjTRN_JOINT
            act.target = name
            _set_position_servo(act, sim.kp, sim.kv, mujoco)
            act.forcelimited = True
            act.forcerange = [-sim.fmax, sim.fmax]
    for i, name in enumerate(joint_names):
        act = spec.add_actuator()
        act.name = f"{name}_servo"
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.target = name
        _set_position_servo(act, settings.arm_kp[i % 7], settings.arm_kv[i % 7], mujoco)

    obj = data["object"]
    pose0 = np.asarray(data["steps"][0]["trajectory"]["object_pose"][0], float)
    body = spec.worldbody.add_body()
    body.name = "object"
    body.pos = pose0[:3, 3]
    body.quat = _quat_wxyz(pose0[:3, :3])
    body.add_freejoint().name = "object"
    geom = body.add_geom()
    geom.name = "object"
    mass = float(obj["mass"])
    com = np.asarray(obj.get("com", (0.0, 0.0, 0.0)), float)
    if obj["shape"] == "box":
        extents = np.asarray(obj["extents"], float)
        geom.type = mujoco.mjtGeom.mjGEOM_BOX
        geom.size = extents / 2
        body.explicitinertial = True
        body.mass = mass
        body.ipos = com
        shift = com @ com * np.eye(3) - np.outer(com, com)  # the box is centred on the origin
        inertia = (
            mass
            / 12
            * np.diag(
                [
                    extents[1] ** 2 + extents[2] ** 2,
                    extents[0] ** 2 + extents[2] ** 2,
                    extents[0] ** 2 + extents[1] ** 2,
                ]
            )
            - mass * shift
        )
        body.fullinertia = [
            inertia[0, 0],
            inertia[1, 1],
            inertia[2, 2],
            inertia[0, 1],
            inertia[0, 2],
            inertia[1, 2],
        ]
    else:
        file = _resolve(base, obj["file"])
        if not file.is_file():
            raise ValueError(f"object mesh {str(file)!r} (plan object.file) does not exist")
        mesh = spec.add_mesh()
        mesh.name = "object"
        mesh.file = str(file)
        geom.type = mujoco.mjtGeom.mjGEOM_MESH
        geom.meshname = "object"
        geom.mass = mass
    geom.contype, geom.conaffinity, geom.condim = 2, 1, 4
    geom.friction = friction
    geom.rgba = [0.8, 0.6, 0.3, 1.0]

    table = (data.get("scene") or {}).get("table")
    if table:
        centre = np.asarray(table["center"], float)
        size = np.asarray(table["size"], float)
        thickness = 0.04
        top = spec.worldbody.add_geom()
        top.name = "table"
        top.type = mujoco.mjtGeom.mjGEOM_BOX
        top.size = [size[0] / 2, size[1] / 2, thickness / 2]
        top.pos = centre - [0.0, 0.0, thickness / 2]
        top.contype, top.conaffinity = 0, 2
        top.rgba = [0.55, 0.55, 0.6, 1.0]
    light = spec.worldbody.add_light()
    light.pos, light.dir = [1.5, -0.5, 3.0], [-0.4, 0.15, -1.0]
    spec.visual.global_.offwidth = max(spec.visual.global_.offwidth, 640)
    spec.visual.global_.offheight = max(spec.visual.global_.offheight, 480)
    try:
        model = spec.compile()
    except Exception as e:
        raise ValueError(
            f"the replay scene of robot URDF {str(urdf)!r} does not compile: {e}"
        ) from None

    arm_qadr = np.array([model.jnt_qposadr[model.joint(n).id] for n in joint_names])
    arm_dadr = np.array([model.jnt_dofadr[model.joint(n).id] for n in joint_names])
    arm_act = np.array([model.actuator(f"{n}_servo").id for n in joint_names])
    finger_qadr = {
        arm: np.array([model.jnt_qposadr[model.joint(n).id] for n in fingers[arm]]) for arm in ARMS
    }
    finger_act = {
        arm: np.array([model.actuator(f"{n}_servo").id for n in fingers[arm]]) for arm in ARMS
    }
    finger_bodies = frozenset(int(model.jnt_bodyid[model.joint(n).id]) for n in finger_joints)
    obj_id = model.body("object").id
    obj_joint = model.joint("object").id
    allowed = set(finger_bodies)
    if table:
        allowed.add(0)
    return ReplayScene(
        model,
        arm_qadr,
        arm_dadr,
        arm_act,
        finger_qadr,
        finger_act,
        {arm: model.body(links[arm]).id for arm in ARMS},
        finger_bodies,
        obj_id,
        int(model.jnt_qposadr[obj_joint]),
        int(model.jnt_dofadr[obj_joint]),
        frozenset(allowed),
    )


def _set_position_servo(act, kp, kv, mujoco):
    act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
    act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
    gain = np.zeros(len(act.gainprm))
    gain[0] = kp
    bias = np.zeros(len(act.biasprm))
    bias[1], bias[2] = -kp, -kv
    act.gainprm, act.biasprm = gain, bias


def _arm_of(joint_name, link, spec, finger_joints, links):
    """Whether a finger joint belongs to the arm whose gripper link is ``link``: the finger's
    body and the gripper link share their nearest common ancestor below the world with no
    other arm (they hang from the same hand)."""
    joint = next(j for j in spec.joints if j.name == joint_name)

    def chain(body):
        names = []
        while body is not None and body.name != "world":
            names.append(body.name)
            body = body.parent
        return names

    finger_chain = chain(joint.parent)
    grip_chain = set(chain(next(b for b in spec.bodies if b.name == link)))
    other = next(v for v in links.values() if v != link)
    other_chain = set(chain(next(b for b in spec.bodies if b.name == other)))
    shared = [b for b in finger_chain if b in grip_chain]
    return bool(shared) and shared[0] not in other_chain


# ----------------------------------------------------------------------------- the replay


class _Trajectory(NamedTuple):
    t: np.ndarray
    q: np.ndarray
    object_pose: np.ndarray
    width: np.ndarray

    @staticmethod
    def of(step):
        traj = step["trajectory"]
        return _Trajectory(
            np.asarray(traj["t"], float),
            np.asarray(traj["q"], float),
            np.asarray(traj["object_pose"], float),
            np.asarray(traj["gripper_width"], float),
        )

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def at(self, t):
        """``(q (14,), qdot (14,), width (2,), sample index)`` at plan time ``t`` (held at the
        ends)."""
        if len(self.t) == 1 or t <= self.t[0]:
            return self.q[0], np.zeros(14), self.width[0], 0
        if t >= self.t[-1]:
            return self.q[-1], np.zeros(14), self.width[-1], len(self.t) - 1
        i = int(np.searchsorted(self.t, t, side="right")) - 1
        dt = self.t[i + 1] - self.t[i]
        s = (t - self.t[i]) / dt if dt > 0 else 1.0
        q = self.q[i] + s * (self.q[i + 1] - self.q[i])
        qdot = (self.q[i + 1] - self.q[i]) / dt if dt > 0 else np.zeros(14)
        return q, qdot, self.width[i] + s * (self.width[i + 1] - self.width[i]), i + int(s >= 0.5)


def _load_profile(operation, settings: ReplaySettings, com):
    """``(times (k,), wrenches (k, 6))`` knots of an operation's piecewise-linear load in the
    object frame, about the COM: 0, f_0 held, f_1 held, ..., 0."""
    point = np.asarray(operation["point"], float)
    nominal = np.asarray(operation["force"], float) * settings.force_scale
    forces = [nominal]
    if settings.primitives:
        forces += [
            np.asarray(f, float) * settings.force_scale for f in operation.get("primitives") or ()
        ]
    torque = np.asarray(operation.get("torque", (0.0, 0.0, 0.0)), float) * settings.force_scale
    axis = nominal / max(np.linalg.norm(nominal), 1e-12)
    drill = float(torque @ axis)  # a drill's torque follows its (deviated) axis
    knots_t, knots_w = [0.0], [np.zeros(6)]
    for f in forces:
        tau = np.cross(point - com, f) + drill * f / max(np.linalg.norm(f), 1e-12)
        w = np.concatenate([f, tau])
        knots_t += [
            knots_t[-1] + settings.ramp_time,
            knots_t[-1] + settings.ramp_time + settings.hold_time,
        ]
        knots_w += [w, w]
    knots_t.append(knots_t[-1] + settings.ramp_time)
    knots_w.append(np.zeros(6))
    return np.asarray(knots_t), np.asarray(knots_w)


def _rotation_angle(R):
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


class _Replayer:
    """The replay's state: the simulation, the finger modes, the grasp references and the maxima."""

    def __init__(self, scene: ReplayScene, data: dict, settings: ReplaySettings, recorder):
        import mujoco

        self.mujoco = mujoco
        self.scene, self.plan, self.settings, self.recorder = scene, data, settings, recorder
        self.model = scene.model
        self.d = mujoco.MjData(self.model)
        self.dt = float(self.model.opt.timestep)
        self.sim = settings.sim
        self.com = np.asarray(data["object"].get("com", (0.0, 0.0, 0.0)), float)
        self.weight = float(data["object"]["mass"]) * 9.81
        first = _Trajectory.of(data["steps"][0])
        q0, _, width0, _ = first.at(first.t[0])
        self.d.qpos[scene.arm_qadr] = q0
        self.finger_mode = {arm: "follow" for arm in ARMS}
        self.finger_lock = {}
        for a, arm in enumerate(ARMS):
            self.d.qpos[scene.finger_qadr[arm]] = width0[a] / 2 + PAD_PROUD
        self.kinematic_pose = first.object_pose[0]
        self._set_object_pose(self.kinematic_pose)
        mujoco.mj_forward(self.model, self.d)
        # arm -> (R_go (3, 3), grasp centre in the gripper frame (3,), in the object frame (3,))
        self.reference = {}
        self.kp = np.tile(np.asarray(settings.arm_kp, float), 2)
        self.kv = np.tile(np.asarray(settings.arm_kv, float), 2)
        self.slip = {"mm": (0.0, -1, 0.0), "deg": (0.0, -1, 0.0)}
        self.touching = {}
        self.reason = ""
        self.step_index = 0

    # -- state helpers
    def _set_object_pose(self, pose):
        s = self.scene
        self.d.qpos[s.object_qadr : s.object_qadr + 3] = pose[:3, 3]
        self.d.qpos[s.object_qadr + 3 : s.object_qadr + 7] = _quat_wxyz(pose[:3, :3])
        self.d.qvel[s.object_dadr : s.object_dadr + 6] = 0.0

    def _frame(self, body):
        return self.d.xmat[body].reshape(3, 3), self.d.xpos[body]

    def set_reference(self, arm):
        R_wg, p_wg = self._frame(self.scene.gripper_body[arm])
        R_wo, p_wo = self._frame(self.scene.object_body)
        centre_object = R_wo.T @ (p_wg - p_wo)  # the grasp centre, a material point of the object
        self.reference[arm] = (
            R_wg.T @ R_wo,
            R_wg.T @ (p_wo + R_wo @ centre_object - p_wg),
            centre_object,
        )

    def lock(self, arm):
        q = self.d.qpos[self.scene.finger_qadr[arm]]
        self.finger_lock[arm] = q - 1.02 * self.sim.fmax / self.sim.kp
        self.finger_mode[arm] = "locked"

    # -- one segment of simulated time
    def run(
        self,
        duration,
        traj: _Trajectory,
        t_plan0,
        t_plan1,
        *,
        wrench_knots=None,
        op_pose=None,
        support=False,
    ):
        """Simulate ``duration`` seconds, following ``traj`` from plan time ``t_plan0`` to
        ``t_plan1`` (mapped linearly onto the duration). Returns False once the replay has
        failed."""
        mujoco, d, s = self.mujoco, self.d, self.scene
        n = max(1, int(round(duration / self.dt)))
        squeeze = 1.5 * self.sim.fmax / self.sim.kp
        if wrench_knots is not None:
            R = op_pose[:3, :3]
        for k in range(n):
            frac = (k + 1) / n
            t_plan = t_plan0 + frac * (t_plan1 - t_plan0)
            q, qdot, width, sample = traj.at(t_plan)
            rate = (t_plan1 - t_plan0) / (n * self.dt)
            d.ctrl[s.arm_actuators] = q + (self.kv / self.kp) * qdot * rate
            for a, arm in enumerate(ARMS):
                mode = self.finger_mode[arm]
                if mode == "locked":
                    target = self.finger_lock[arm]
                else:
                    target = width[a] / 2 + PAD_PROUD - (squeeze if mode == "squeeze" else 0.0)
                d.ctrl[s.finger_actuators[arm]] = target
            d.xfrc_applied[s.object_body] = 0.0
            if wrench_knots is not None:
                t_load = frac * wrench_knots[0][-1]
                w = np.array(
                    [np.interp(t_load, wrench_knots[0], wrench_knots[1][:, i]) for i in range(6)]
                )
                d.xfrc_applied[s.object_body, :3] = R @ w[:3]
                d.xfrc_applied[s.object_body, 3:] = R @ w[3:]
            if support:
                fade = np.clip(1.0 - 3.0 * frac, 0.0, 1.0)
                d.xfrc_applied[s.object_body, 2] += self.weight * fade
            if self.kinematic_pose is not None:
                self.kinematic_pose = traj.object_pose[sample]
                self._set_object_pose(self.kinematic_pose)
            mujoco.mj_step(self.model, d)
            if self.kinematic_pose is not None:
                self._set_object_pose(self.kinematic_pose)
                mujoco.mj_kinematics(self.model, d)
            if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
                self.reason = "the simulation became non-finite"
                return False
            self._measure()
            if self.recorder is not None:
                self.recorder.maybe_capture(self.model, d)
            if self.reason:
                return False
        return True

    def _measure(self):
        d, s = self.d, self.scene
        R_wo, p_wo = self._frame(s.object_body)
        for arm, (R_ref, c_ref, centre_object) in self.reference.items():
            R_wg, p_wg = self._frame(s.gripper_body[arm])
            R_go = R_wg.T @ R_wo
            c = R_wg.T @ (p_wo + R_wo @ centre_object - p_wg)
            mm = 1e3 * float(np.linalg.norm(c - c_ref))
            deg = float(np.degrees(_rotation_angle(R_ref.T @ R_go)))
            if mm > self.slip["mm"][0]:
                self.slip["mm"] = (mm, self.step_index, float(d.time))
            if deg > self.slip["deg"][0]:
                self.slip["deg"] = (deg, self.step_index, float(d.time))
            if mm > 1e3 * DROP_DISTANCE:
                self.reason = (
                    f"the object left the {arm} gripper (slip over {1e3 * DROP_DISTANCE:.0f} mm)"
                )
        if d.ncon:
            geoms = np.asarray(d.contact.geom[: d.ncon])
            bodies = self.model.geom_bodyid[geoms]
            for b1, b2 in bodies:
                if s.object_body in (b1, b2):
                    other = int(b2 if b1 == s.object_body else b1)
                    if other not in s.allowed_bodies and other not in self.touching:
                        self.touching[other] = Touch(
                            self.model.body(other).name, self.step_index, float(d.time)
                        )


def replay_plan(
    plan,
    *,
    settings: ReplaySettings | None = None,
    fast: bool = False,
    video=None,
    video_size=(320, 240),
    fps: float = 12.0,
    progress: bool = False,
) -> ReplayResult:
    """Replay a whole plan in MuJoCo and judge whether it holds (module docstring).

    Args:
      plan: a ``plan.json`` path (schema ``jaxforce.plan/2``) or its dict.
      settings: :class:`ReplaySettings`; default ``ReplaySettings()``, or ``ReplaySettings.fast()``
        with ``fast``.
      video: optional output path: ``.gif`` (Pillow), ``.mp4`` (needs imageio with ffmpeg) or
        ``.png`` (a strip of six frames). Rendering needs an OpenGL backend (``MUJOCO_GL``:
        ``egl`` on a GPU machine, ``osmesa`` on a CPU); without one a message is printed and
        the video is skipped.
      video_size: ``(width, height)`` pixels; fps: frames per simulated second.
      progress: print each step as it is replayed.

    Returns:
      :class:`ReplayResult`.
    """
    start = time.perf_counter()
    if settings is None:
        settings = ReplaySettings.fast() if fast else ReplaySettings()
    data, _ = load_plan_dict(plan)
    recorder = None
    if video is not None:
        recorder = _Recorder.open(video, video_size, fps)
    scene = build_replay_scene(plan if isinstance(plan, dict) else Path(plan), settings)
    r = _Replayer(scene, data, settings, recorder)
    if recorder is not None:
        recorder.attach(scene.model, r.d)
    steps = data["steps"]
    operations = data["operations"]
    ok = True
    for k, step in enumerate(steps):
        r.step_index = k
        kind = step["kind"]
        arms = ARMS if step.get("arm") is None else (step["arm"],)
        traj = _Trajectory.of(step)
        t0, t1 = float(traj.t[0]), float(traj.t[-1])
        if progress:
            print(
                f"step {k} {kind} {step.get('arm') or ''} at t={r.d.time:.2f} s "
                f"(largest slip so far "
                f"{r.slip['mm'][0]:.2f} mm, {r.slip['deg'][0]:.2f} deg)",
                flush=True,
            )
        if r.kinematic_pose is not None and kind not in ("approach", "close"):
            if not r.reference:
                r.reason = f"steps[{k}] ({kind}) starts with no gripper closed on the object"
                ok = False
                break
            r.kinematic_pose = None  # release the object, supported while friction builds
            ok = r.run(settings.settle_time, traj, t0, t0, support=True)
            if not ok:
                break
        if kind == "release":
            for arm in arms:
                r.reference.pop(arm, None)
                r.finger_mode[arm] = "follow"
        if kind == "close":
            for arm in arms:
                r.finger_mode[arm] = "squeeze"
        if kind == "operation":
            knots = _load_profile(operations[step["op"]], settings, r.com)
            ok = r.run(knots[0][-1], traj, t0, t1, wrench_knots=knots, op_pose=traj.object_pose[0])
        else:
            ok = r.run(max(t1 - t0, r.dt), traj, t0, t1)
        if ok and kind == "close":
            ok = r.run(settings.settle_time, traj, t1, t1)
            for arm in arms:
                r.lock(arm)
                r.set_reference(arm)
        if not ok:
            break
    if ok and r.kinematic_pose is not None:
        r.reason = (
            "the plan never releases the object from its start pose (no step after the closes)"
        )
    wall = time.perf_counter() - start
    slip_mm, slip_deg = r.slip["mm"], r.slip["deg"]
    sim = settings.sim
    reasons = [r.reason] if r.reason else []
    if slip_mm[0] > 1e3 * sim.slip_translation:
        reasons.append(f"slip {slip_mm[0]:.1f} mm > {1e3 * sim.slip_translation:.0f} mm")
    if slip_deg[0] > np.degrees(sim.slip_rotation):
        reasons.append(f"rotation {slip_deg[0]:.1f} deg > {np.degrees(sim.slip_rotation):.0f} deg")
    if r.touching:
        reasons.append("links other than the fingers touch the object")
    result = ReplayResult(
        "failed" if reasons else "ok",
        slip_mm[0],
        slip_mm[1],
        slip_mm[2],
        slip_deg[0],
        slip_deg[1],
        slip_deg[2],
        tuple(r.touching.values()),
        "; ".join(reasons),
        wall,
        float(r.d.time),
        r.step_index + 1,
    )
    if recorder is not None:
        recorder.close()
    return result


# ----------------------------------------------------------------------------- video


def _choose_gl():
    """Pick MuJoCo's headless OpenGL backend where none is set: EGL beside an NVIDIA GPU, else
    OSMesa (software). MuJoCo reads ``MUJOCO_GL`` when it is first imported."""
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl" if Path("/dev/nvidia0").exists() else "osmesa"


class _Recorder:
    """Offscreen frames at a fixed rate of simulated time, written at the end."""

    def __init__(self, path: Path, size, fps):
        self.path, self.size, self.fps = path, (int(size[0]), int(size[1])), float(fps)
        self.frames, self.renderer, self.next_time, self.camera = [], None, 0.0, None

    @staticmethod
    def open(path, size, fps):
        path = Path(path)
        if path.suffix.lower() not in VIDEO_SUFFIXES:
            raise ValueError(f"video {str(path)!r}: the file must end in one of {VIDEO_SUFFIXES}")
        if path.suffix.lower() == ".mp4":
            try:
                import imageio  # noqa: F401
            except ImportError:
                raise ValueError(
                    f"video {str(path)!r}: MP4 needs imageio with ffmpeg (pip install "
                    f"imageio[ffmpeg]); write a .gif instead"
                ) from None
        if not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be > 0, got {fps!r}")
        _choose_gl()
        return _Recorder(path, size, fps)

    def attach(self, model, d):
        import mujoco

        try:
            self.renderer = mujoco.Renderer(model, height=self.size[1], width=self.size[0])
        except Exception as e:  # no OpenGL: the replay goes on without its video
            print(
                f"jaxforce replay: no OpenGL for rendering ({type(e).__name__}: {e}); "
                f"set MUJOCO_GL=egl "
                f"(GPU) or osmesa (CPU, Debian package libosmesa6); skipping the video {self.path}"
            )
            self.renderer = None
            return
        self.camera = mujoco.MjvCamera()
        self.camera.lookat[:] = d.xpos[model.body("object").id] + np.array([-0.15, 0.0, 0.1])
        self.camera.distance, self.camera.azimuth, self.camera.elevation = 1.5, 165.0, -18.0
        self.maybe_capture(model, d)

    def maybe_capture(self, model, d):
        if self.renderer is None or d.time + 1e-9 < self.next_time:
            return
        self.renderer.update_scene(d, camera=self.camera)
        self.frames.append(self.renderer.render().copy())
        self.next_time += 1.0 / self.fps

    def close(self):
        if self.renderer is None or not self.frames:
            return
        self.renderer.close()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        suffix = self.path.suffix.lower()
        if suffix == ".mp4":
            import imageio

            imageio.mimwrite(self.path, self.frames, fps=self.fps)
            return
        from PIL import Image

        if suffix == ".png":
            picks = np.linspace(0, len(self.frames) - 1, 6).round().astype(int)
            Image.fromarray(np.concatenate([self.frames[i] for i in picks], axis=1)).save(
                self.path, optimize=True
            )
            return
        images = [Image.fromarray(f).quantize(colors=128) for f in self.frames]
        images[0].save(
            self.path,
            save_all=True,
            append_images=images[1:],
            duration=int(1000 / self.fps),
            loop=0,
            optimize=True,
        )
