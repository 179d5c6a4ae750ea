"""Joint-space motions for every step of a plan, and their timing.

Three kinds of path, each a list of joint waypoints of both arms ``(n, 14)`` (left arm's 7 joints,
then the right's) with the object pose and the two gripper widths at each waypoint:

* **Gripper move** (one arm free, the other holding, the object still): the free arm backs out of
  its grasp along its approach axis (the gripper frame's -z, ``MotionSettings.retreat`` metres, a
  Cartesian line tracked by damped least squares warm-started waypoint by waypoint), OMPL's
  RRTConnect plus path simplification in the arm's joint space to the pre-grasp of the new grasp,
  then in along that grasp's approach axis.
* **Object move** (both arms holding): the object follows the SE(3) geodesic between two poses
  (``exp(s log(T0^-1 T1))``; a turn about the centre of mass keeps it in place), both arms track
  their grasps by damped least squares warm-started from the last waypoint and pulled, in their
  null space, towards the straight joint-space line between the IK solutions at the two ends, so
  that they arrive at the recorded solution. A joint step above ``max_joint_step`` between
  waypoints (a jump between IK branches) fails the move.
* **Approach** from the home configuration to a grasp: OMPL to the pre-grasp, then in.

Every waypoint is collision-checked by a scene with ``state_in_collision(q_left (7,), q_right (7,),
object_pose (4, 4), widths (2,), *, holding=...)`` (``collisions.CollisionScene``); OMPL checks
the segments between its states at ``collision_resolution`` radians.

Timing: each path segment between waypoints is a straight joint-space line run with a trapezoidal
speed profile, synchronized over the joints and at rest at both ends (time-optimal per segment,
not over the whole path), within each joint's velocity limit (from the URDF) and acceleration
limit (:data:`PANDA_ACCELERATION_LIMITS`, Franka's datasheet values). Trajectories are sampled
every ``sample_period`` seconds; the samples' finite differences stay within those limits.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

__all__ = [
    "ARMS",
    "PANDA_ACCELERATION_LIMITS",
    "PANDA_HOME",
    "MotionError",
    "MotionPlanner",
    "MotionSettings",
    "Path",
    "Step",
    "StepConfiguration",
    "StepPath",
    "Trajectory",
    "geodesic",
    "home_configuration",
    "joint_velocity_limits",
    "stationary",
    "time_parameterize",
]

ARMS = ("left", "right")
# rad/s^2, joints 1-7, from Franka Emika's Panda datasheet ("Robot and interface specifications").
PANDA_ACCELERATION_LIMITS = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
# rad, joints 1-7: the Panda SRDF's "default" group state (``panda_description/srdf/panda.srdf``).
PANDA_HOME = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])

_IK_POSITION_TOL = 1e-4  # m, a tracked waypoint counts as reached within this
_IK_ROTATION_TOL = 1e-3  # rad
_IK_ITERATIONS = 40
_DAMPING = 1e-2


class MotionError(ValueError):
    """A motion could not be planned. ``step`` names the step, ``reason`` says why."""

    def __init__(self, step: str, reason: str):
        super().__init__(f"{step}: {reason}")
        self.step = step
        self.reason = reason


@dataclasses.dataclass(frozen=True)
class MotionSettings:
    """Settings of the motion planner. Lengths in metres, angles in radians, times in seconds.

    Attributes:
      retreat: how far a gripper backs out of a grasp along its approach axis before (and
        comes in after) a free-space motion.
      cartesian_step: waypoint spacing of the straight retreat / approach lines.
      angle_step: largest object rotation between waypoints of an object move [rad].
      max_joint_step: largest joint change between consecutive tracked waypoints; a larger one
        is a jump between IK branches and fails the motion.
      collision_resolution: joint-space distance between OMPL's collision checks on a segment.
      planning_time: OMPL's time limit for one free-space motion; no path in that time fails it.
      simplify_time: time for OMPL's shortcutting and smoothing of a found path.
      seed: OMPL's random seed (set once per planner, so a plan's motions are reproducible).
      velocity_scale, acceleration_scale: fractions of the joint limits the timing uses.
      sample_period: time between trajectory samples.
      gripper_speed: rate of change of a gripper's opening [m/s] (the Franka Hand: 0.05 m/s per
        finger).
      operation_duration: how long each operation's hold lasts in the plan's timeline.
    """

    retreat: float = 0.08
    cartesian_step: float = 0.01
    angle_step: float = math.radians(3.0)
    max_joint_step: float = 0.15
    collision_resolution: float = 0.02
    planning_time: float = 2.0
    simplify_time: float = 0.5
    seed: int = 0
    velocity_scale: float = 1.0
    acceleration_scale: float = 1.0
    sample_period: float = 0.02
    gripper_speed: float = 0.1
    operation_duration: float = 2.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "seed":
                continue
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"MotionSettings.{f.name} must be finite and > 0, got {value!r}")
        for name in ("velocity_scale", "acceleration_scale"):
            if getattr(self, name) > 1.0:
                raise ValueError(f"MotionSettings.{name} must be at most 1, got {getattr(self, name)!r}")


class Path(NamedTuple):
    """A geometric path (no timing).

    Attributes:
      q: ``(n, 14)`` joint waypoints, left arm then right arm [rad].
      object_pose: ``(n, 4, 4)`` object poses in the world.
      gripper_width: ``(n, 2)`` gripper openings, left then right [m].
      min_duration: the least time the path takes [s] (a hold of an operation; 0 otherwise).
    """

    q: np.ndarray
    object_pose: np.ndarray
    gripper_width: np.ndarray
    min_duration: float = 0.0

    def then(self, other: "Path") -> "Path":
        """This path followed by ``other`` (whose first waypoint repeats this one's last)."""
        return Path(np.concatenate([self.q, other.q[1:]]),
                    np.concatenate([self.object_pose, other.object_pose[1:]]),
                    np.concatenate([self.gripper_width, other.gripper_width[1:]]),
                    self.min_duration + other.min_duration)


class Trajectory(NamedTuple):
    """A timed path.

    Attributes:
      t: ``(n,)`` non-decreasing times [s].
      q: ``(n, 14)`` joint angles [rad].
      object_pose: ``(n, 4, 4)`` object poses in the world.
      gripper_width: ``(n, 2)`` gripper openings [m].
    """

    t: np.ndarray
    q: np.ndarray
    object_pose: np.ndarray
    gripper_width: np.ndarray


class StepConfiguration(NamedTuple):
    """The configuration a step is in or goes to: object pose index, the grasp each arm holds
    (or is about to hold, or has just let go), and the safety factor that governs the step (the
    operation's margin for an operation and an approach, the holding gripper's gravity margin for
    a release, a gripper move and a close, the smallest two-gripper gravity margin along an
    object move)."""

    pose: int
    left: int
    right: int
    margin: float


class StepPath(NamedTuple):
    """One plan step with its untimed :class:`Path` (``kind`` as :class:`Step`'s)."""

    kind: str
    op: int | None
    arm: str | None
    configuration: StepConfiguration
    path: Path


class Step(NamedTuple):
    """One plan step in execution order.

    Attributes:
      kind: ``"approach"``, ``"close"``, ``"operation"``, ``"move_object"``, ``"release"`` or
        ``"move_gripper"``.
      op: the operation held (``"operation"``) or the one the step prepares (transitions);
        ``None`` for the approach and its closes.
      arm: the arm that moves or grips, ``None`` where both hold.
      configuration: :class:`StepConfiguration`.
      trajectory: :class:`Trajectory` (times from the start of the plan).
    """

    kind: str
    op: int | None
    arm: str | None
    configuration: StepConfiguration
    trajectory: "Trajectory"


def home_configuration(robot) -> np.ndarray:
    """``(14,)`` the robot's home: each arm at the Panda SRDF's ``"default"`` group state when its
    joints are Panda joints (named ``<prefix>panda_joint1..7``), else at the middle of its joint
    limits."""
    import xml.etree.ElementTree as ET

    from .kinematics import PANDA_DESCRIPTION

    tree = ET.parse(PANDA_DESCRIPTION / "srdf" / "panda.srdf")
    state = next((g for g in tree.iterfind("group_state") if g.get("name") == "default"), None)
    values = {} if state is None else {j.get("name"): float(j.get("value")) for j in state.iterfind("joint")}
    out = []
    for arm in ARMS:
        names = robot.arm_joint_names(arm)
        found = [next((v for k, v in values.items() if n.endswith(k)), None) for n in names]
        if any(v is None for v in found):
            low, high = robot.arm(arm)[1:3]
            found = 0.5 * (np.asarray(low) + np.asarray(high))
        out.append(np.asarray(found, dtype=float))
    return np.concatenate(out)


def stationary(q_left, q_right, object_pose, widths, duration: float = 0.0) -> Path:
    """A path that stays at one state (a hold), lasting at least ``duration`` seconds."""
    q = np.concatenate([np.asarray(q_left, float), np.asarray(q_right, float)])[None]
    pose = np.asarray(object_pose, float)[None]
    w = np.asarray(widths, float)[None]
    return Path(np.repeat(q, 2, 0), np.repeat(pose, 2, 0), np.repeat(w, 2, 0), float(duration))


def _se3_log(T):
    """Twist ``(6,)`` [v; w] with ``expm(hat(twist)) = T``."""
    w = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    theta = np.linalg.norm(w)
    W = _hat(w)
    if theta < 1e-9:
        V_inv = np.eye(3) - 0.5 * W
    else:
        V_inv = (np.eye(3) - 0.5 * W
                 + (1 - theta * np.sin(theta) / (2 * (1 - np.cos(theta)))) / theta**2 * W @ W)
    return np.concatenate([V_inv @ T[:3, 3], w])


def _hat(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def geodesic(T0, T1, s) -> np.ndarray:
    """Poses ``(len(s), 4, 4)`` at fractions ``s`` along the SE(3) geodesic from ``T0`` to ``T1``
    (``T0 exp(s log(T0^-1 T1))``: a constant-velocity screw motion in the body frame)."""
    T0 = np.asarray(T0, float)
    xi = _se3_log(np.linalg.solve(T0, np.asarray(T1, float)))
    X = np.zeros((4, 4))
    X[:3, :3], X[:3, 3] = _hat(xi[3:]), xi[:3]
    out = np.stack([T0 @ expm(float(f) * X) for f in np.atleast_1d(s)])
    out[:, 3] = (0.0, 0.0, 0.0, 1.0)
    return out


def joint_velocity_limits(robot) -> np.ndarray:
    """``(14,)`` joint velocity limits [rad/s] of both arms from the URDF, left then right."""
    limits = []
    for arm in ARMS:
        for j in robot.arm(arm)[0].get_joints(exclude_fixed=True):
            v = None if j.velocity_limits is None else abs(float(j.velocity_limits[1]))
            if v is None or not np.isfinite(v) or v <= 0:
                raise ValueError(f"joint {j.name!r} has no positive velocity limit in the URDF")
            limits.append(v)
    return np.array(limits)


def _segment_profile(delta, vmax, amax):
    """Duration and ``(V, A)`` of a synchronized trapezoidal motion of the path parameter
    ``s`` from 0 to 1 along joint change ``delta``, at rest at both ends."""
    mag = np.abs(delta)
    moving = mag > 1e-12
    if not moving.any():
        return 0.0, 1.0, 1.0
    V = float(np.min(vmax[moving] / mag[moving]))
    A = float(np.min(amax[moving] / mag[moving]))
    if V * V / A <= 1.0:
        return 1.0 / V + V / A, V, A
    V = math.sqrt(A)  # triangular: the peak speed is never reached
    return 2.0 / V, V, A


def _profile_s(t, T, V, A):
    """Path parameter ``s(t)`` of a trapezoidal profile (duration ``T``, peak ``V``, rate ``A``)."""
    if T <= 0:
        return np.ones_like(t)
    ta = V / A
    s = np.where(t < ta, 0.5 * A * t**2,
                 np.where(t > T - ta, 1.0 - 0.5 * A * (T - t) ** 2, 0.5 * A * ta**2 + V * (t - ta)))
    return np.clip(s, 0.0, 1.0)


def time_parameterize(path: Path, vmax, amax, *, t0: float = 0.0, sample_period: float = 0.02,
                      gripper_speed: float = 0.1) -> Trajectory:
    """Time a path: each segment a synchronized trapezoidal profile at rest at its ends, lasting
    at least as long as its gripper opening change needs at ``gripper_speed``; the whole path at
    least ``path.min_duration``. Sampled every ``sample_period`` seconds from ``t0``, plus each
    path's last waypoint.

    Args:
      path: the :class:`Path`.
      vmax, amax: ``(14,)`` joint velocity [rad/s] and acceleration [rad/s^2] limits.

    Returns:
      :class:`Trajectory` (its first sample is the path's first waypoint at ``t0``).
    """
    q, poses, widths = path.q, path.object_pose, path.gripper_width
    vmax, amax = np.asarray(vmax, float), np.asarray(amax, float)
    profiles, durations = [], []
    for k in range(len(q) - 1):
        T, V, A = _segment_profile(q[k + 1] - q[k], vmax, amax)
        grip = float(np.max(np.abs(widths[k + 1] - widths[k]))) / gripper_speed
        if grip > T:  # slower than the arm: the same profile stretched in time, or a triangle
            if T > 0:
                c = T / grip
                V, A = V * c, A * c * c
            else:
                V, A = 2.0 / grip, 4.0 / grip**2
            T = grip
        profiles.append((T, V, A))
        durations.append(T)
    total = float(np.sum(durations))
    extra = max(0.0, path.min_duration - total)
    n = max(int(math.ceil((total + extra) / sample_period - 1e-9)), 1)
    t_rel = np.minimum(np.arange(n + 1) * sample_period, total + extra)
    t_rel[-1] = total + extra
    ends = np.cumsum([0.0] + durations)
    out_q = np.empty((len(t_rel), q.shape[1]))
    out_pose = np.empty((len(t_rel), 4, 4))
    out_w = np.empty((len(t_rel), widths.shape[1]))
    seg = np.clip(np.searchsorted(ends, t_rel, side="right") - 1, 0, max(len(durations) - 1, 0))
    for i, (t, k) in enumerate(zip(t_rel, seg)):
        if len(durations) == 0 or t >= total:
            out_q[i], out_pose[i], out_w[i] = q[-1], poses[-1], widths[-1]
            continue
        T, V, A = profiles[k]
        s = float(_profile_s(np.array(t - ends[k]), T, V, A))
        out_q[i] = q[k] + s * (q[k + 1] - q[k])
        out_w[i] = widths[k] + s * (widths[k + 1] - widths[k])
        out_pose[i] = poses[k] if np.allclose(poses[k], poses[k + 1]) else geodesic(poses[k], poses[k + 1], s)[0]
    return Trajectory(t0 + t_rel, out_q, out_pose, out_w)


class MotionPlanner:
    """Plans the paths of a plan's steps for a dual-arm robot in a collision scene.

    Args:
      robot: a ``kinematics.Robot`` (7-joint arms).
      scene: an object with ``state_in_collision(q_left, q_right, object_pose, widths, *,
        holding)`` (``collisions.CollisionScene``).
      settings: :class:`MotionSettings`.
      open_width: the gripper opening of a free arm [m].
      acceleration_limits: ``(7,)`` per-arm joint acceleration limits [rad/s^2] (default:
        :data:`PANDA_ACCELERATION_LIMITS`).
    """

    def __init__(self, robot, scene, *, settings: MotionSettings = MotionSettings(),
                 open_width: float = 0.08, acceleration_limits=None):
        if not isinstance(settings, MotionSettings):
            raise ValueError(f"settings must be a MotionSettings, got {type(settings).__name__}")
        if not (np.isfinite(open_width) and open_width > 0):
            raise ValueError(f"open_width must be finite and > 0, got {open_width!r}")
        self.robot, self.scene, self.settings = robot, scene, settings
        self.open_width = float(open_width)
        self.dof = robot.n_dof
        acc = PANDA_ACCELERATION_LIMITS if acceleration_limits is None else np.asarray(acceleration_limits, float)
        if acc.shape != (self.dof,) or not np.all(np.isfinite(acc)) or np.any(acc <= 0):
            raise ValueError(f"acceleration_limits must be {self.dof} positive values, got {acc!r}")
        self.vmax = joint_velocity_limits(robot) * settings.velocity_scale
        self.amax = np.tile(acc, 2) * settings.acceleration_scale
        self.low = {arm: np.asarray(robot.arm(arm)[1], float) for arm in ARMS}
        self.high = {arm: np.asarray(robot.arm(arm)[2], float) for arm in ARMS}
        from ompl import util as ou

        ou.setLogLevel(ou.LogLevel.LOG_ERROR)
        ou.RNG.setSeed(int(settings.seed) + 1)  # OMPL takes 0 as "no seed given"

    # ---- checks

    def in_collision(self, q_left, q_right, object_pose, widths, holding) -> bool:
        """Whether one state collides (``holding``: the arms whose fingers may touch the object)."""
        return bool(self.scene.state_in_collision(np.asarray(q_left, float), np.asarray(q_right, float),
                                                  np.asarray(object_pose, float), np.asarray(widths, float),
                                                  holding=tuple(holding)))

    def within_limits(self, arm, q) -> bool:
        return bool(np.all(q >= self.low[arm] - 1e-9) and np.all(q <= self.high[arm] + 1e-9))

    def _check_start(self, step, q_left, q_right, pose, widths, holding):
        for arm, q in zip(ARMS, (q_left, q_right)):
            if not self.within_limits(arm, q):
                raise MotionError(step, f"the start configuration is outside the {arm} arm's joint limits")
        if self.in_collision(q_left, q_right, pose, widths, holding):
            raise MotionError(step, "the start configuration is in collision")

    # ---- tracking (damped least squares)

    def track(self, arm, q0, targets, line=None, *, step="tracking"):
        """Joint waypoints ``(n, 7)`` of ``arm`` following gripper frames ``targets (n, 4, 4)``,
        each solved from the previous waypoint (the first from ``q0``). ``line (n + 1, 7)``: a
        joint-space line (starting at ``q0``) whose increments are added to each warm start, so
        that the redundant arm drifts along it instead of wherever the least-squares steps take
        it.

        Raises:
          MotionError: a waypoint is not reached within the IK tolerances, or is reached only
            by a joint step above ``max_joint_step``.
        """
        q = np.asarray(q0, float).copy()
        out = np.empty((len(targets), self.dof))
        for k, target in enumerate(targets):
            previous = q.copy()
            guess = q if line is None else np.clip(q + line[k + 1] - line[k], self.low[arm], self.high[arm])
            q = self._solve(arm, guess, target)
            if q is None:
                raise MotionError(step, f"the {arm} arm cannot reach waypoint {k + 1} of {len(targets)} "
                                        f"(gripper at {np.round(target[:3, 3], 3).tolist()} m)")
            jump = float(np.max(np.abs(q - previous)))
            if jump > self.settings.max_joint_step:
                raise MotionError(step, f"the {arm} arm jumps {jump:.3f} rad at waypoint {k + 1} of "
                                        f"{len(targets)} (more than max_joint_step {self.settings.max_joint_step})")
            out[k] = q
        return out

    def _solve(self, arm, q, target):
        """Damped least squares from ``q`` to gripper frame ``target``; ``None`` if it stalls."""
        import torch

        chain = self.robot.arm(arm)[0]
        low, high = self.low[arm], self.high[arm]
        for _ in range(_IK_ITERATIONS):
            with torch.no_grad():
                J, T = chain.jacobian(torch.as_tensor(q[None], dtype=torch.float64), ret_eef_pose=True)
            J, T = J[0].numpy(), T[0].numpy()
            err = np.concatenate([target[:3, 3] - T[:3, 3],
                                  Rotation.from_matrix(target[:3, :3] @ T[:3, :3].T).as_rotvec()])
            if np.linalg.norm(err[:3]) < _IK_POSITION_TOL and np.linalg.norm(err[3:]) < _IK_ROTATION_TOL:
                return q
            dq = J.T @ np.linalg.solve(J @ J.T + _DAMPING**2 * np.eye(6), err)
            scale = max(1.0, float(np.max(np.abs(dq))) / 0.2)  # at most 0.2 rad per iteration
            q = np.clip(q + dq / scale, low, high)
        return None

    def _line(self, arm, q_grasp, *, step):
        """Joint waypoints ``(n, 7)`` from ``q_grasp`` straight back along the gripper's approach
        axis by ``retreat`` metres (waypoint 0 is ``q_grasp``)."""
        T = self.robot.forward_kinematics(arm, np.asarray(q_grasp, float))
        n = max(int(math.ceil(self.settings.retreat / self.settings.cartesian_step)), 1)
        offsets = np.linspace(0.0, self.settings.retreat, n + 1)[1:]
        targets = np.repeat(T[None], n, 0)
        targets[:, :3, 3] = T[:3, 3] - offsets[:, None] * T[:3, 2]
        return np.concatenate([np.asarray(q_grasp, float)[None], self.track(arm, q_grasp, targets, step=step)])

    # ---- free-space motion (OMPL)

    def transit(self, arm, q_start, q_goal, q_other, object_pose, widths, holding, *, step="transit"):
        """Joint waypoints ``(n, 7)`` of ``arm`` from ``q_start`` to ``q_goal`` with the other arm
        at ``q_other``, collision-free: OMPL RRTConnect plus path simplification (or the straight
        line where it is free).

        Raises:
          MotionError: the start or goal collides, or OMPL finds no path within ``planning_time``.
        """
        from ompl import base as ob
        from ompl import geometric as og

        dof = self.dof
        q_other = np.asarray(q_other, float)
        pose = np.asarray(object_pose, float)
        widths = np.asarray(widths, float)

        def collides(q):
            pair = (q, q_other) if arm == "left" else (q_other, q)
            return self.in_collision(*pair, pose, widths, holding)

        for name, q in (("start", q_start), ("goal", q_goal)):
            if not self.within_limits(arm, q):
                raise MotionError(step, f"the {name} of the {arm} arm's free motion is outside its joint limits")
            if collides(q):
                raise MotionError(step, f"the {name} of the {arm} arm's free motion is in collision")
        space = ob.RealVectorStateSpace(dof)
        bounds = ob.RealVectorBounds(dof)
        for i in range(dof):
            bounds.setLow(i, float(self.low[arm][i]))
            bounds.setHigh(i, float(self.high[arm][i]))
        space.setBounds(bounds)
        setup = og.SimpleSetup(space)
        setup.setStateValidityChecker(lambda s: not collides(np.array([s[i] for i in range(dof)])))
        info = setup.getSpaceInformation()
        info.setStateValidityCheckingResolution(self.settings.collision_resolution / space.getMaximumExtent())
        start, goal = space.allocState(), space.allocState()
        for i in range(dof):
            start[i], goal[i] = float(q_start[i]), float(q_goal[i])
        setup.setStartAndGoalStates(start, goal)
        setup.setup()
        if info.checkMotion(start, goal):
            return np.stack([np.asarray(q_start, float), np.asarray(q_goal, float)])
        planner = og.RRTConnect(info)
        setup.setPlanner(planner)
        solved = setup.solve(self.settings.planning_time)
        if not (solved and setup.haveExactSolutionPath()):
            raise MotionError(step, f"OMPL found no collision-free path for the {arm} arm within "
                                    f"{self.settings.planning_time} s")
        setup.simplifySolution(self.settings.simplify_time)
        states = setup.getSolutionPath().getStates()
        return np.array([[s[i] for i in range(dof)] for s in states])

    # ---- the three kinds of path

    def gripper_move(self, arm, q_left, q_right, object_pose, widths, q_new, new_width, *, step="move_gripper"):
        """The free ``arm`` goes from its grasp (``q_left``/``q_right``, fingers already open) to
        the grasp reached by ``q_new (7,)``, fingers open; the other arm holds.

        Returns the :class:`Path` (the moving arm's fingers at ``open_width`` throughout);
        ``new_width`` is the closing width the arm will take at the new grasp (unused here,
        but checked to fit the open fingers)."""
        if new_width > self.open_width + 1e-9:
            raise MotionError(step, f"the new grasp is {new_width:.3f} m wide, wider than the open gripper")
        q_left, q_right = np.asarray(q_left, float), np.asarray(q_right, float)
        i = ARMS.index(arm)
        hold_arm = ARMS[1 - i]
        q_arm, q_other = (q_left, q_right) if arm == "left" else (q_right, q_left)
        self._check_start(step, q_left, q_right, object_pose, widths, ARMS)
        out = self._line(arm, q_arm, step=f"{step} (retreat)")
        into = self._line(arm, q_new, step=f"{step} (approach)")[::-1]
        mid = self.transit(arm, out[-1], into[0], q_other, object_pose, widths, (hold_arm,), step=step)
        arm_path = np.concatenate([out, mid[1:], into[1:]])
        return self._arm_path(arm, arm_path, q_other, object_pose, widths, step, hold_arm)

    def approach(self, arm, q_left, q_right, object_pose, widths, q_goal, holding=(), *, step="approach"):
        """``arm`` goes from its configuration in ``q_left``/``q_right`` (home) to the grasp reached
        by ``q_goal (7,)``, fingers open; ``holding``: the arms already holding the object."""
        q_left, q_right = np.asarray(q_left, float), np.asarray(q_right, float)
        q_arm, q_other = (q_left, q_right) if arm == "left" else (q_right, q_left)
        self._check_start(step, q_left, q_right, object_pose, widths, tuple(holding))
        into = self._line(arm, q_goal, step=f"{step} (approach)")[::-1]
        mid = self.transit(arm, q_arm, into[0], q_other, object_pose, widths, tuple(holding), step=step)
        arm_path = np.concatenate([mid, into[1:]])
        return self._arm_path(arm, arm_path, q_other, object_pose, widths, step, tuple(holding))

    def _arm_path(self, arm, arm_path, q_other, object_pose, widths, step, holding):
        n = len(arm_path)
        other = np.repeat(np.asarray(q_other, float)[None], n, 0)
        q = np.concatenate([arm_path, other] if arm == "left" else [other, arm_path], axis=1)
        poses = np.repeat(np.asarray(object_pose, float)[None], n, 0)
        w = np.repeat(np.asarray(widths, float)[None], n, 0)
        # The first and last waypoints sit at grasps (fingers open around the object); the line
        # waypoints and OMPL's segments between them must be free.
        holding = tuple(holding) if isinstance(holding, tuple) else (holding,)
        for k in range(1, n - 1):
            a, b = (q[k, : self.dof], q[k, self.dof :])
            if self.in_collision(a, b, poses[k], w[k], holding):
                raise MotionError(step, f"waypoint {k} of {n} of the {arm} arm's path is in collision")
        return Path(q, poses, w)

    def object_move(self, q_left, q_right, pose_from, pose_to, widths, q_left_goal=None, q_right_goal=None,
                    *, step="move_object"):
        """Both arms carry the object along the SE(3) geodesic from ``pose_from`` to ``pose_to``,
        arriving at ``q_left_goal``/``q_right_goal`` (IK solutions at ``pose_to``; ``None``:
        wherever tracking the object takes that arm).

        Raises:
          MotionError: the start collides, an arm cannot follow the object (a waypoint out of
            reach or a jump), it arrives on another IK branch than the goal, or a waypoint collides.
        """
        q_left, q_right = np.asarray(q_left, float), np.asarray(q_right, float)
        pose_from, pose_to = np.asarray(pose_from, float), np.asarray(pose_to, float)
        self._check_start(step, q_left, q_right, pose_from, widths, ARMS)
        xi = _se3_log(np.linalg.solve(pose_from, pose_to))
        centre_move = np.linalg.norm(pose_to[:3, 3] - pose_from[:3, 3])
        n = max(int(math.ceil(np.linalg.norm(xi[3:]) / self.settings.angle_step)),
                int(math.ceil(centre_move / self.settings.cartesian_step)), 1)
        s = np.linspace(0.0, 1.0, n + 1)
        poses = geodesic(pose_from, pose_to, s)
        paths = {}
        for arm, q0, q1 in (("left", q_left, q_left_goal), ("right", q_right, q_right_goal)):
            grip = np.linalg.solve(pose_from, self.robot.forward_kinematics(arm, q0))  # gripper in the object
            if q1 is None:
                paths[arm] = np.concatenate([q0[None], self.track(arm, q0, poses[1:] @ grip, step=f"{step} ({arm} arm)")])
                continue
            q1 = np.asarray(q1, float)
            line = q0[None] + s[:, None] * (q1 - q0)[None]
            path = self.track(arm, q0, poses[1:] @ grip, line, step=f"{step} ({arm} arm)")
            miss = float(np.max(np.abs(path[-1] - q1)))
            if miss > 1e-3:
                # The redundant arm drifted along its self-motion at the final pose: move along
                # it, the gripper still, to the recorded solution.
                m = int(math.ceil(2 * miss / self.settings.max_joint_step))
                back = np.linspace(path[-1], q1, m + 1)
                path = np.concatenate([path, self.track(arm, path[-1], np.repeat(poses[-1:] @ grip, m, 0), back,
                                                        step=f"{step} ({arm} arm, self-motion)")])
                miss = float(np.max(np.abs(path[-1] - q1)))
            if miss > self.settings.max_joint_step:
                raise MotionError(step, f"the {arm} arm arrives {miss:.3f} rad from its IK solution at "
                                        "the target pose (another IK branch)")
            path[-1] = q1
            paths[arm] = np.concatenate([q0[None], path])
        n = max(len(paths["left"]), len(paths["right"])) - 1
        for arm in ARMS:  # the arm that finished first waits while the other moves in place
            extra = n + 1 - len(paths[arm])
            paths[arm] = np.concatenate([paths[arm], np.repeat(paths[arm][-1:], extra, 0)])
        poses = np.concatenate([poses, np.repeat(poses[-1:], n + 1 - len(poses), 0)])
        q = np.concatenate([paths["left"], paths["right"]], axis=1)
        w = np.repeat(np.asarray(widths, float)[None], n + 1, 0)
        for k in range(1, n + 1):
            if self.in_collision(q[k, : self.dof], q[k, self.dof :], poses[k], w[k], ARMS):
                raise MotionError(step, f"waypoint {k} of {n + 1} of the object's path is in collision")
        return Path(q, poses, w)

    def grip(self, q_left, q_right, object_pose, widths_from, widths_to) -> Path:
        """A gripper opening or closing in place (``widths (2,)`` from, to)."""
        q = np.concatenate([np.asarray(q_left, float), np.asarray(q_right, float)])
        return Path(np.stack([q, q]), np.stack([object_pose, object_pose]).astype(float),
                    np.stack([widths_from, widths_to]).astype(float))

    def time(self, path: Path, t0: float) -> Trajectory:
        """:func:`time_parameterize` with this planner's limits and settings."""
        return time_parameterize(path, self.vmax, self.amax, t0=t0, sample_period=self.settings.sample_period,
                                 gripper_speed=self.settings.gripper_speed)

    # ---- whole plan steps

    def approach_paths(self, home, config, q_left, q_right, object_pose, widths, margin) -> list:
        """From ``home (14,)`` to configuration ``config = (pose, left, right)`` with the grasps'
        joint solutions ``q_left``, ``q_right (7,)`` and closing widths ``widths (2,)``: the left
        arm approaches and closes, then the right one (the object waits at ``object_pose``, on
        its support). Returns :class:`StepPath` s.

        Raises:
          MotionError: the home configuration collides, or an approach finds no path.
        """
        dof = self.dof
        cfg = StepConfiguration(*(int(c) for c in config), float(margin))
        home = np.asarray(home, float)
        if home.shape != (2 * dof,):
            raise ValueError(f"home must be ({2 * dof},) joint angles, got shape {home.shape}")
        w_open = np.full(2, self.open_width)
        out = []
        a = self.approach("left", home[:dof], home[dof:], object_pose, w_open, q_left, (),
                          step="approach (left arm)")
        out.append(StepPath("approach", None, "left", cfg, a))
        w_left = np.array([widths[0], self.open_width])
        out.append(StepPath("close", None, "left", cfg, self.grip(q_left, home[dof:], object_pose, w_open, w_left)))
        b = self.approach("right", q_left, home[dof:], object_pose, w_left, q_right, ("left",),
                          step="approach (right arm)")
        out.append(StepPath("approach", None, "right", cfg, b))
        out.append(StepPath("close", None, "right", cfg,
                            self.grip(q_left, q_right, object_pose, w_left, np.asarray(widths, float))))
        return out

    def transition_paths(self, transition, object_poses, n_task_poses, joints_at, widths, hold_check) -> list:
        """The :class:`StepPath` s of a ``transitions.Transition``'s steps.

        The arms start and end at the recorded IK solutions of the task poses. At an
        intermediate pose an arm is wherever carrying the object took it, and a gripper comes to
        its new grasp at the solution that carrying the object back reaches the recorded one
        from (found by tracking from the recorded solution to the intermediate pose): recorded
        solutions of different poses may lie on different IK branches, which no continuous
        motion of a holding arm joins. The gravity margins are checked at the joints the arms
        are really at.

        Args:
          transition: the transition.
          object_poses: ``(n, 4, 4)`` the poses its pose indices refer to.
          n_task_poses: the first ``n_task_poses`` of them are task poses.
          joints_at: ``f(pose, arm, grasp) -> (7,)`` the recorded IK solution.
          widths: ``(n_grasps,)`` closing widths of the grasps [m].
          hold_check: ``f(left, right, object_poses (n, 4, 4), q_left (n, 7), q_right (n, 7))
            -> (n,)`` gravity margins of the grippers holding grasps ``left``, ``right`` (``None``:
            open), e.g. ``transitions.TransitionPlanner.path_hold_margins``.

        Raises:
          MotionError: a step's motion fails (which step and why).
        """
        from .transitions import replay_transition

        dof = self.dof
        pose, left, right = transition.source
        q = {"left": np.asarray(joints_at(pose, "left", left), float),
             "right": np.asarray(joints_at(pose, "right", right), float)}
        w = np.array([widths[left], widths[right]], dtype=float)
        steps = transition.steps
        hold_margin = 0.0
        out = []
        for n, (step, pose, holding) in enumerate(replay_transition(transition)):
            kind = step[0]
            label = f"{' '.join(str(x) for x in step)} before op {transition.before_op}"
            grasp = {arm: g[1] if isinstance(g, tuple) else g for arm, g in holding.items()}
            if kind == "move_object":
                target = step[1]
                goal = {arm: (np.asarray(joints_at(target, arm, grasp[arm]), float) if target < n_task_poses
                              else None) for arm in ARMS}
                path = self.object_move(q["left"], q["right"], object_poses[pose], object_poses[target], w,
                                        goal["left"], goal["right"], step=label)
                margins = np.asarray(hold_check(grasp["left"], grasp["right"], path.object_pose,
                                                path.q[:, :dof], path.q[:, dof:]))
                k = int(np.argmin(margins))
                if margins[k] < 1.0:
                    raise MotionError(label, f"the two grippers' gravity margin drops to {margins[k]:.3f} "
                                             f"at waypoint {k} of {len(margins)}")
                q = {"left": path.q[-1, :dof], "right": path.q[-1, dof:]}
                cfg = StepConfiguration(int(target), int(grasp["left"]), int(grasp["right"]),
                                        float(margins.min()))
                out.append(StepPath(kind, int(transition.before_op), None, cfg, path))
                continue
            arm = step[1]
            i = ARMS.index(arm)
            if kind == "release":
                hold = {a: (None if a == arm else grasp[a]) for a in ARMS}
                hold_margin = float(np.asarray(hold_check(hold["left"], hold["right"], object_poses[pose][None],
                                                          q["left"][None], q["right"][None]))[0])
                if hold_margin < 1.0:
                    raise MotionError(label, f"the {ARMS[1 - i]} gripper alone holds with a gravity margin of "
                                             f"{hold_margin:.3f} at the arms' joints")
                w_new = w.copy()
                w_new[i] = self.open_width
                path = self.grip(q["left"], q["right"], object_poses[pose], w, w_new)
            elif kind == "move_gripper":
                grasp[arm] = int(step[2])
                q_new = self._grasp_joints(arm, grasp[arm], pose, steps[n + 1:], object_poses, n_task_poses,
                                           joints_at, label)
                path = self.gripper_move(arm, q["left"], q["right"], object_poses[pose], w, q_new,
                                         float(widths[grasp[arm]]), step=label)
                w_new = w
                q[arm] = q_new
            else:  # close
                w_new = w.copy()
                w_new[i] = widths[grasp[arm]]
                path = self.grip(q["left"], q["right"], object_poses[pose], w, w_new)
            w = w_new
            cfg = StepConfiguration(int(pose), int(grasp["left"]), int(grasp["right"]), hold_margin)
            out.append(StepPath(kind, int(transition.before_op), arm, cfg, path))
        return out

    def _grasp_joints(self, arm, grasp, pose, later_steps, object_poses, n_task_poses, joints_at, label):
        """The joints ``arm`` takes ``grasp`` with at ``pose``: the recorded solution at a task
        pose; at an intermediate pose the one tracked back from the recorded solution at the
        task pose the object moves to next."""
        if pose < n_task_poses:
            return np.asarray(joints_at(pose, arm, grasp), float)
        target = next((s[1] for s in later_steps if s[0] == "move_object" and s[1] < n_task_poses), None)
        if target is None:
            return np.asarray(joints_at(pose, arm, grasp), float)
        anchor = np.asarray(joints_at(target, arm, grasp), float)
        T0, T1 = object_poses[target], object_poses[pose]
        grip = np.linalg.solve(T0, self.robot.forward_kinematics(arm, anchor))
        xi = _se3_log(np.linalg.solve(T0, T1))
        m = max(int(math.ceil(np.linalg.norm(xi[3:]) / self.settings.angle_step)),
                int(math.ceil(np.linalg.norm(T1[:3, 3] - T0[:3, 3]) / self.settings.cartesian_step)), 1)
        poses = geodesic(T0, T1, np.linspace(0.0, 1.0, m + 1)[1:])
        return self.track(arm, anchor, poses @ grip, step=f"{label} (the {arm} arm's grasp)")[-1]

    def time_steps(self, step_paths, t0: float = 0.0) -> tuple:
        """Time :class:`StepPath` s one after the other from ``t0``; returns :class:`Step` s."""
        out, t = [], float(t0)
        for sp in step_paths:
            traj = self.time(sp.path, t)
            t = float(traj.t[-1])
            out.append(Step(sp.kind, sp.op, sp.arm, sp.configuration, traj))
        return tuple(out)
