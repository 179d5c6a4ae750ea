"""Regrasps in the air: turning each configuration change of a plan into executable steps.

While a gripper moves, the person pauses and the remaining gripper alone must hold the object
against gravity (the README's model section): its two-contact safety factor against ``w_g`` at
the current object pose, with that arm's joint-torque limits at its IK solution, must be >= 1.
When it is not, the robot first turns the object (both grippers holding) to a nearby pose where
it is. A change of both grippers becomes two single moves through an intermediate configuration
(old left + new right, or new left + old right) that is valid and gravity-stable with both
grippers.

Step vocabulary (tuples, in order):
  ``("move_object", k)``: both (or all remaining) grippers move the object to pose ``k`` (an index
  into the task poses followed by the intermediate poses this module adds);
  ``("release", arm)``, ``("move_gripper", arm, grasp)``, ``("close", arm)``.

Intermediate poses are rotations of the current pose about its centre of mass (which stays
where it is): about world axes on a Fibonacci sphere by growing angles, and towards the pose in
which the object hangs straight below the holding gripper. The nearest candidate group with a
feasible pose wins, ties within a group by the larger holding margin. Gradient ascent (optax,
:func:`jaxforce.refine.optimize_hold_pose`) on the holding gripper's gravity margin proposes one
more candidate per hold, ranked by its angle like the others; where it finds none, the sampled
candidates are all there is.

What is checked here: reachability (FK-verified IK) of every gripper at every pose it is at,
gravity stability of every hold (one and two grippers), collision-freedom of the two grippers
(relative to each other, so independent of the object pose). The motions between poses, with
the arms' links collision-checked, are ``motions.py``'s; :meth:`TransitionPlanner.path_hold_margins`
checks gravity stability along them.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import numpy as np

from . import solver
from .contacts import ContactSet, generators_per_contact
from .grasps import Configurations, Grasps, grippers_collide, single_arm_contact_set
from .kinematics import IKSettings, Reachability, reachability
from .objects import gravity_wrench, rotation_matrix

__all__ = [
    "ARMS",
    "Transition",
    "TransitionPlanner",
    "fibonacci_axes",
    "hold_margins",
    "replay_transition",
]

ARMS = ("left", "right")
DEFAULT_ANGLES_DEG = (15.0, 30.0, 45.0, 60.0, 90.0, 135.0, 180.0)
DEFAULT_N_AXES = 14
# Gravity LPs per accelerator call are padded to a power of two at least this large: a handful
# of compiled shapes serves a whole plan. (CPU calls are not: the solver cuts them into padded
# pieces of its own.)
_MIN_BATCH = 16
# Intermediate poses per candidate group whose motions are checked (``motion_filter``).
_MOTION_CHECKS = 4
_PER_GRASP_FIELDS = (
    "reachable_left",
    "reachable_right",
    "q_left",
    "q_right",
    "jacobian_left",
    "jacobian_right",
    "flipped_left",
    "flipped_right",
)


class Transition(NamedTuple):
    """The steps between two consecutive operations.

    Attributes:
      before_op: index of the operation the robot gets ready for (the change is from the
        configuration of ``before_op - 1``).
      source, target: ``(pose, left, right)`` configurations before and after.
      steps: ordered step tuples (module docstring).
      hold_margins: the gravity safety factor of the remaining gripper at each release, in order.
    """

    before_op: int
    source: tuple
    target: tuple
    steps: tuple
    hold_margins: tuple


def fibonacci_axes(n: int) -> np.ndarray:
    """``(n, 3)`` unit vectors spread evenly over the sphere (Fibonacci lattice)."""
    if n < 1:
        raise ValueError(f"need at least one axis, got {n}")
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def hold_margins(contacts, obj, rotations, *, edges: int = 8, s_max: float = 10.0):
    """Gravity-only safety factors ``(n,)`` of contact sets ``contacts`` (n configurations), each
    at its own object orientation ``rotations (n, 3, 3)``.

    On an accelerator the batch is padded to a power of two (repeating the last entry) so that
    repeated calls reuse a few compiled solver shapes. Certified
    (``solver.certified_safety_factor``): a regrasp is planned on these decisions, and no gradient
    is needed.
    """
    R = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
    n = contacts.n_configs
    if len(R) != n:
        raise ValueError(f"{n} contact sets but {len(R)} rotations")
    size = n
    if jax.default_backend() != "cpu" and solver.host_device_for(n) is None:
        size = _MIN_BATCH
        while size < n:
            size *= 2
    idx = np.minimum(np.arange(size), n - 1)
    limits = None if contacts.limits is None else tuple(a[idx] for a in contacts.limits)
    s = solver.certified_safety_factor(
        contacts.points[idx] - obj.com,
        contacts.normals[idx],
        gravity_wrench(obj.mass, R[idx]),
        mu=contacts.mu[idx],
        fmax=contacts.fmax[idx],
        edges=edges,
        torsion=None if contacts.torsion is None else contacts.torsion[idx],
        s_max=s_max,
        limits=limits,
    )
    return np.asarray(s)[:n]


class TransitionPlanner:
    """Plans regrasps in the air for configuration changes, with caches shared across re-plans.

    Args:
      obj: the object.
      gripper: the gripper.
      grasps: the candidate grasps (the same for both arms).
      robot: the robot (IK at intermediate poses).
      reach: ``kinematics.Reachability`` at the task poses for ``grasps``.
      valid: ``(n_poses, n_grasps, n_grasps)`` bool: valid dual-arm configurations (reachable,
        collision-free), e.g. from ``grasps.dual_arm_configurations``.
      edges, soft, joint_limits: contact model of the gravity checks (as for the plan).
      n_axes, angles_deg: the intermediate pose search (rings of ``n_axes`` rotations per angle).
      ik_settings, cache_dir, use_cache: passed to ``kinematics.reachability``.
      motion_filter: ``f(source, target, steps, hold_margins, new_pose) -> bool``: whether the
        robot can move through a candidate single gripper move (its configurations, steps and
        margins as a :class:`Transition`'s; ``new_pose (4, 4)``: the intermediate pose its steps
        name by the next free pose index, or ``None`` where they name known poses only).
        Candidates it rejects are skipped (``None``: every candidate is accepted).
    """

    def __init__(
        self,
        obj,
        gripper,
        grasps: Grasps,
        robot,
        reach,
        valid,
        *,
        edges: int = 8,
        soft: bool = True,
        joint_limits: bool = True,
        n_axes: int = DEFAULT_N_AXES,
        angles_deg=DEFAULT_ANGLES_DEG,
        ik_settings: IKSettings = IKSettings(),
        cache_dir=None,
        use_cache: bool = True,
        optimize_poses: bool = True,
        motion_filter=None,
    ):
        valid = np.asarray(valid, dtype=bool)
        n_poses, n_grasps = reach.reachable_left.shape
        if valid.shape != (n_poses, n_grasps, n_grasps):
            raise ValueError(
                f"valid must be (n_poses, n_grasps, n_grasps) = {(n_poses, n_grasps, n_grasps)}, "
                f"got {valid.shape}"
            )
        if len(grasps) != n_grasps:
            raise ValueError(f"reach has {n_grasps} grasps but grasps has {len(grasps)}")
        self.obj, self.gripper, self.grasps, self.robot, self.reach = (
            obj,
            gripper,
            grasps,
            robot,
            reach,
        )
        self.valid = valid
        self.contact_kw = dict(edges=edges, soft=soft, joint_limits=joint_limits)
        self.edges = edges
        self.axes = fibonacci_axes(n_axes)
        self.angles = np.deg2rad(np.asarray(angles_deg, dtype=float))
        self.ik_kw = dict(
            settings=ik_settings, cache_dir=cache_dir, use_cache=use_cache, progress=False
        )
        self.poses = [
            p for p in np.asarray(reach.object_poses)
        ]  # task poses, then intermediate ones
        self.n_task_poses = n_poses
        # Joint solutions at intermediate poses, for the plan's record: {(pose, arm, grasp): q}.
        self.joints = {}
        self._edge_cache = {}
        self._hold_cache = {}
        self._dual_cache = {}
        self._collide_cache = {}
        self._rings = {}
        self._ring_ik = {}
        self.optimize_poses = optimize_poses
        self.motion_filter = motion_filter
        self._optax_poses = {}

    # ---- gravity checks at task poses (cached)

    def task_hold_margin(self, pose: int, arm: str, grasp: int) -> float:
        """Gravity safety factor of ``arm`` alone holding ``grasp`` at task pose ``pose``."""
        key = (pose, arm, grasp)
        if key not in self._hold_cache:
            cs = single_arm_contact_set(
                self.gripper, self.grasps, self.reach, [pose], [grasp], arm=arm, **self.contact_kw
            )
            self._hold_cache[key] = float(
                hold_margins(cs, self.obj, self.poses[pose][None, :3, :3], edges=self.edges)[0]
            )
        return self._hold_cache[key]

    def task_dual_margin(self, pose: int, left: int, right: int) -> float:
        """Gravity safety factor of both grippers holding ``(left, right)`` at task pose
        ``pose``."""
        key = (pose, left, right)
        if key not in self._dual_cache:
            cs = Configurations([pose], [left], [right]).contact_set(
                self.gripper, self.grasps, self.reach, **self.contact_kw
            )
            self._dual_cache[key] = float(
                hold_margins(cs, self.obj, self.poses[pose][None, :3, :3], edges=self.edges)[0]
            )
        return self._dual_cache[key]

    def grippers_free(self, left: int, right: int) -> bool:
        """Whether grippers at grasps ``left`` and ``right`` do not intersect (pose independent)."""
        key = (left, right)
        if key not in self._collide_cache:
            g = self.grasps
            self._collide_cache[key] = left != right and not grippers_collide(
                self.gripper, g.poses[left], g.widths[left], g.poses[right], g.widths[right]
            )
        return self._collide_cache[key]

    def path_hold_margins(self, left, right, object_poses, q_left, q_right) -> np.ndarray:
        """Gravity safety factors ``(n,)`` of the grippers holding grasps ``left`` and ``right``
        (either ``None``: that gripper is open) along a path: the object at ``object_poses
        (n, 4, 4)``, the arms at ``q_left``, ``q_right (n, n_dof)`` (their Jacobians there give the
        joint-torque limits; an open arm's are ignored)."""
        poses = np.asarray(object_poses, dtype=float).reshape(-1, 4, 4)
        n = len(poses)
        held = [
            (arm, g, q)
            for arm, g, q in (("left", left, q_left), ("right", right, q_right))
            if g is not None
        ]
        if not held:
            raise ValueError("path_hold_margins needs at least one holding gripper")
        fields = {}
        for arm, q in (("left", q_left), ("right", q_right)):
            q = np.asarray(q, dtype=float).reshape(n, -1)
            J = self.robot.jacobian(arm, q)
            fields[f"reachable_{arm}"] = np.ones((n, 2), dtype=bool)
            fields[f"q_{arm}"] = np.stack([q, q], axis=1)
            fields[f"jacobian_{arm}"] = np.stack([J, J], axis=1)
            fields[f"flipped_{arm}"] = np.zeros((n, 2), dtype=bool)
        along = Reachability(
            object_poses=poses,
            tau_max_left=self.reach.tau_max_left,
            tau_max_right=self.reach.tau_max_right,
            **fields,
        )
        index = np.arange(n)
        if len(held) == 2:
            sub = self.grasps.subset(np.array([left, right]))
            cs = Configurations(index, np.zeros(n, dtype=int), np.ones(n, dtype=int)).contact_set(
                self.gripper, sub, along, **self.contact_kw
            )
        else:
            arm, g, _ = held[0]
            cs = single_arm_contact_set(
                self.gripper,
                self.grasps.subset(np.array([g, g])),
                along,
                index,
                np.zeros(n, dtype=int),
                arm=arm,
                **self.contact_kw,
            )
        return hold_margins(cs, self.obj, poses[:, :3, :3], edges=self.edges)

    def joints_at(self, pose: int, arm: str, grasp: int) -> np.ndarray:
        """``(n_dof,)`` the IK solution of ``arm`` at ``grasp`` with the object at ``pose`` (a
        task pose or an intermediate pose this planner added)."""
        if pose < self.n_task_poses:
            return np.asarray(getattr(self.reach, f"q_{arm}")[pose, grasp])
        return np.asarray(self.joints[(pose, arm, grasp)])

    # ---- transitions

    def transition(self, before_op: int, source, target) -> Transition | None:
        """Steps from configuration ``source`` to ``target`` (``(pose, left, right)``), or ``None``
        when no regrasp in the air is found. Cached per edge."""
        source = tuple(int(v) for v in source)
        target = tuple(int(v) for v in target)
        key = (source, target)
        if key not in self._edge_cache:
            self._edge_cache[key] = self._plan_edge(source, target)
        found = self._edge_cache[key]
        if found is None:
            return None
        steps, margins = found
        return Transition(before_op, source, target, steps, margins)

    def _plan_edge(self, source, target):
        (p, a, b), (q, a2, b2) = source, target
        moved = [arm for arm, old, new in (("left", a, a2), ("right", b, b2)) if old != new]
        if not moved:
            return ((("move_object", q),), ()) if p != q else ((), ())
        if len(moved) == 1:
            return self._single_move(source, target, moved[0])
        # Both grippers change: two single moves through a valid, gravity-stable intermediate
        # configuration at the source or the target pose.
        best = None
        for pose in dict.fromkeys((p, q)):
            for first, mid in (("right", (pose, a, b2)), ("left", (pose, a2, b))):
                _, ml, mr = mid
                if not self.valid[pose, ml, mr] or self.task_dual_margin(pose, ml, mr) < 1.0:
                    continue
                one = self._single_move(source, mid, first)
                if one is None:
                    continue
                two = self._single_move(mid, target, "left" if first == "right" else "right")
                if two is None:
                    continue
                candidate = (one[0] + two[0], one[1] + two[1])
                if best is None or min(candidate[1]) > min(best[1]):
                    best = candidate
            if best is not None:
                break  # prefer staying at the source pose
        return best

    def _single_move(self, source, target, arm):
        """One gripper (``arm``) moves; the other holds. Returns (steps, margins) or None."""
        (p, a, b), (q, a2, b2) = source, target
        hold_arm = "right" if arm == "left" else "left"
        old, new = (a, a2) if arm == "left" else (b, b2)
        hold = b if arm == "left" else a
        R_p = self.poses[p][:3, :3]

        # 1. the task poses involved (no IK needed), nearest first
        candidates = sorted(dict.fromkeys((p, q)), key=lambda k: _angle(R_p, self.poses[k][:3, :3]))
        r = self.reach
        reach_of = {"left": r.reachable_left, "right": r.reachable_right}
        for x in candidates:
            if not (
                reach_of[hold_arm][x, hold] and reach_of[arm][x, old] and reach_of[arm][x, new]
            ):
                continue
            if x != p and self.task_dual_margin(x, *_config(arm, old, hold)) < 1.0:
                continue
            if x != q and self.task_dual_margin(x, *_config(arm, new, hold)) < 1.0:
                continue
            m = self.task_hold_margin(x, hold_arm, hold)
            steps = self._steps(p, x, q, arm, new)
            if m >= 1.0 and (
                self.motion_filter is None or self.motion_filter(source, target, steps, (m,), None)
            ):
                return steps, (m,)

        # 2. intermediate poses about the COM, ring by ring (nearest first)
        if not self.grippers_free(*_config(arm, new, hold)):
            return None
        sub = np.array([old, new, hold])
        sub_grasps = self.grasps.subset(sub)
        for key in self._candidate_groups(p, hold):
            ring = self._ring_poses(key)
            # Friction and grip force alone bound the hold from above (joint-torque limits only
            # add constraints): poses that fail it need no IK.
            k = np.flatnonzero(self._friction_hold(hold, ring[:, :3, :3]) >= 1.0)
            if len(k) == 0:
                continue
            rc = self._ring_reach(key, sub)
            ok = (
                getattr(rc, f"reachable_{arm}")[k, 0]
                & getattr(rc, f"reachable_{arm}")[k, 1]
                & getattr(rc, f"reachable_{hold_arm}")[k, 2]
            )
            k = k[ok]
            if len(k) == 0:
                continue
            # the old and new holds with both grippers and the single hold, at each candidate
            checks = []
            for moving_sub in (0, 1):
                left, right = _config(arm, moving_sub, 2)
                cs = Configurations(k, np.full(len(k), left), np.full(len(k), right)).contact_set(
                    self.gripper, sub_grasps, rc, **self.contact_kw
                )
                checks.append(hold_margins(cs, self.obj, ring[k, :3, :3], edges=self.edges))
            cs = single_arm_contact_set(
                self.gripper, sub_grasps, rc, k, np.full(len(k), 2), arm=hold_arm, **self.contact_kw
            )
            single = hold_margins(cs, self.obj, ring[k, :3, :3], edges=self.edges)
            good = (checks[0] >= 1.0) & (checks[1] >= 1.0) & (single >= 1.0)
            if not good.any():
                continue
            best = None
            # the best holds first; a few per group, each costing a closed-chain motion check
            x = len(self.poses)
            steps = self._steps(p, x, q, arm, new)
            order = np.argsort(-np.where(good, single, -np.inf))
            order = order[: min(int(good.sum()), _MOTION_CHECKS)]
            for j in order:
                if self.motion_filter is None or self.motion_filter(
                    source, target, steps, (float(single[j]),), ring[k[j]]
                ):
                    best = int(j)
                    break
            if best is None:
                continue
            self.poses.append(ring[k[best]])
            q_arm = getattr(rc, f"q_{arm}")[k[best]]
            self.joints[(x, arm, old)] = q_arm[0]
            self.joints[(x, arm, new)] = q_arm[1]
            self.joints[(x, hold_arm, hold)] = getattr(rc, f"q_{hold_arm}")[k[best], 2]
            return steps, (float(single[best]),)
        return None

    def _candidate_groups(self, p, hold):
        """Keys of the intermediate pose groups for holding ``hold`` at task pose ``p``, nearest
        first: rings ``("ring", p, j)`` of the Fibonacci axes at angle ``j``, and single poses
        ``("hang", p, hold, f)`` turning the object by a fraction ``f`` of the rotation that
        brings its centre of mass straight below the holding grasp (a hanging object loads the
        gripper with the least moment)."""
        groups = [(float(a), ("ring", p, j)) for j, a in enumerate(self.angles)]
        T_p = self.poses[p]
        v = T_p[:3, :3] @ (self.obj.com - self.grasps.poses[hold, :3, 3])
        norm = np.linalg.norm(v)
        if norm > 1e-9:
            v = v / norm
            down = np.array([0.0, 0.0, -1.0])
            phi = float(np.arccos(np.clip(v @ down, -1.0, 1.0)))
            if phi > 1e-6:
                for f in (2.0 / 3.0, 1.0):
                    groups.append((f * phi, ("hang", p, int(hold), f)))
        if self.optimize_poses:
            found = self._optax_pose(p, int(hold))
            if found is not None:
                groups.append((found[1], ("optax", p, int(hold))))
        return [key for _, key in sorted(groups, key=lambda g: g[0])]

    def _optax_pose(self, p, hold):
        """The smallest turn of task pose ``p`` (about the COM) that gradient ascent on the
        gripper's friction-only gravity margin finds for ``hold``, as ``((1, 4, 4) pose, angle)``,
        or ``None``. It joins the sampled candidates; the usual checks (IK, arm limits, the
        two-gripper holds) then decide, so a pose the optimizer finds is never trusted as is."""
        key = (p, hold)
        if key not in self._optax_poses:
            from .refine import optimize_hold_pose

            g = self.grasps
            cs = ContactSet.create(
                g.points[hold][None],
                g.normals[hold][None],
                mu=self.gripper.mu,
                fmax=self.gripper.fmax,
                torsion=self.gripper.torsion() if self.contact_kw["soft"] else None,
            )
            # the verification gets the inactive rows of _friction_hold: one compilation fewer
            hp = optimize_hold_pose(
                cs,
                self.obj,
                self.poses[p][None],
                edges=self.edges,
                inactive_limit_rows=self._inactive_limit_rows(),
            )
            self._optax_poses[key] = (
                (np.asarray(hp.poses), float(hp.angle[0])) if bool(hp.found[0]) else None
            )
        return self._optax_poses[key]

    def _ring_poses(self, key):
        """``(n, 4, 4)`` poses of a candidate group: task pose ``p`` turned about its COM (or the
        one pose the optimizer found, for an ``("optax", p, hold)`` key)."""
        if key[0] == "optax":
            return self._optax_poses[(key[1], key[2])][0]
        if key not in self._rings:
            p = key[1]
            T_p = self.poses[p]
            centre = T_p[:3, :3] @ self.obj.com + T_p[:3, 3]
            if key[0] == "ring":
                rotations = [rotation_matrix(axis, self.angles[key[2]]) for axis in self.axes]
            else:
                # Hanging: the minimal rotation taking the grasp -> COM direction to straight
                # down (a fraction f of it), then yaws about the vertical (the object still
                # hangs), pivoting about the COM or about the holding grasp: different arm
                # postures for the same load.
                hold, f = key[2], key[3]
                grasp_centre = self.grasps.poses[hold, :3, 3]
                v = T_p[:3, :3] @ (self.obj.com - grasp_centre)
                v = v / np.linalg.norm(v)
                down = np.array([0.0, 0.0, -1.0])
                axis = np.cross(v, down)
                if np.linalg.norm(axis) < 1e-9:  # COM straight above: any horizontal axis
                    axis = (
                        np.cross(v, [1.0, 0.0, 0.0])
                        if abs(v[0]) < 0.9
                        else np.cross(v, [0.0, 1.0, 0.0])
                    )
                phi = float(np.arccos(np.clip(v @ down, -1.0, 1.0)))
                R_hang = rotation_matrix(axis, f * phi)
                yaws = (0.0, 0.5 * np.pi, np.pi, 1.5 * np.pi) if f == 1.0 else (0.0,)
                ring = []
                for pivot in (self.obj.com, grasp_centre):
                    world_pivot = T_p[:3, :3] @ pivot + T_p[:3, 3]
                    for yaw in yaws:
                        R = (
                            (rotation_matrix((0.0, 0.0, 1.0), yaw) if yaw else np.eye(3))
                            @ R_hang
                            @ T_p[:3, :3]
                        )
                        T = np.eye(4)
                        T[:3, :3], T[:3, 3] = R, world_pivot - R @ pivot
                        ring.append(T)
                self._rings[key] = np.stack(ring)
                return self._rings[key]
            ring = np.zeros((len(rotations), 4, 4))
            for n, Rw in enumerate(rotations):
                R = Rw @ T_p[:3, :3]
                ring[n, :3, :3], ring[n, :3, 3], ring[n, 3, 3] = R, centre - R @ self.obj.com, 1.0
            self._rings[key] = ring
        return self._rings[key]

    def _ring_reach(self, key, sub):
        """Reachability of grasps ``sub`` at candidate group ``key``; IK runs once per (group,
        grasp)."""
        ring = self._ring_poses(key)
        cache = self._ring_ik.setdefault(key, {})
        missing = [int(g) for g in dict.fromkeys(sub.tolist()) if int(g) not in cache]
        if missing:
            rc = reachability(self.robot, ring, self.grasps.subset(np.array(missing)), **self.ik_kw)
            for c, g in enumerate(missing):
                cache[g] = {f: getattr(rc, f)[:, c] for f in _PER_GRASP_FIELDS}
        fields = {f: np.stack([cache[int(g)][f] for g in sub], axis=1) for f in _PER_GRASP_FIELDS}
        return Reachability(
            object_poses=ring,
            tau_max_left=self.reach.tau_max_left,
            tau_max_right=self.reach.tau_max_right,
            **fields,
        )

    def _inactive_limit_rows(self):
        """How many rows that never bind (0 <= 1) the checks without arm limits get: as many as
        the arm's joint-torque limits (two per joint), so that the solver reuses the compilation
        of the real single-gripper check; 0 where the plan has no joint limits."""
        return 2 * len(self.reach.tau_max_left) if self.contact_kw["joint_limits"] else 0

    def _friction_hold(self, grasp, rotations):
        """Gravity safety factors ``(n,)`` of one gripper at ``grasp`` without arm limits."""
        g = self.grasps
        n = len(rotations)
        limits = None
        rows = self._inactive_limit_rows()
        if rows:
            K = generators_per_contact(self.edges, self.contact_kw["soft"])
            limits = (np.zeros((n, rows, 2 * K)), np.ones((n, rows)))
        cs = ContactSet.create(
            np.broadcast_to(g.points[grasp], (n, 2, 3)),
            np.broadcast_to(g.normals[grasp], (n, 2, 3)),
            mu=self.gripper.mu,
            fmax=self.gripper.fmax,
            torsion=self.gripper.torsion() if self.contact_kw["soft"] else None,
            limits=limits,
        )
        return hold_margins(cs, self.obj, rotations, edges=self.edges)

    @staticmethod
    def _steps(p, x, q, arm, new):
        steps = []
        if x != p:
            steps.append(("move_object", int(x)))
        steps += [("release", arm), ("move_gripper", arm, int(new)), ("close", arm)]
        if x != q:
            steps.append(("move_object", int(q)))
        return tuple(steps)


def _config(arm, moving_grasp, hold_grasp):
    """``(left, right)`` with ``arm`` holding ``moving_grasp`` and the other ``hold_grasp``."""
    return (moving_grasp, hold_grasp) if arm == "left" else (hold_grasp, moving_grasp)


def _angle(R1, R2):
    cos = (np.trace(R1.T @ R2) - 1.0) / 2.0
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))


def replay_transition(transition: Transition):
    """Walk a transition's steps from its source: yields ``(step, pose, holding)`` before each
    step, ``holding`` a dict arm -> grasp or ``None`` (released). Raises ``ValueError`` when the
    steps are inconsistent (releasing a free gripper, closing a held one, ending elsewhere)."""
    pose, left, right = transition.source
    holding = {"left": left, "right": right}
    for step in transition.steps:
        yield step, pose, dict(holding)
        kind = step[0]
        if kind == "move_object":
            if None in holding.values():
                raise ValueError(f"{step}: the object moves while a gripper is released")
            pose = step[1]
        elif kind == "release":
            if holding[step[1]] is None:
                raise ValueError(f"{step}: the {step[1]} gripper is not holding")
            holding[step[1]] = None
        elif kind == "move_gripper":
            if holding[step[1]] is not None:
                raise ValueError(f"{step}: the {step[1]} gripper moves while holding")
            holding[step[1]] = ("moving", step[2])
        elif kind == "close":
            held = holding[step[1]]
            if not (isinstance(held, tuple) and held[0] == "moving"):
                raise ValueError(f"{step}: the {step[1]} gripper closes without moving to a grasp")
            holding[step[1]] = held[1]
        else:
            raise ValueError(f"unknown step {step!r}")
    if (pose, holding["left"], holding["right"]) != tuple(transition.target):
        raise ValueError(
            f"steps end at {(pose, holding['left'], holding['right'])}, not {transition.target}"
        )
