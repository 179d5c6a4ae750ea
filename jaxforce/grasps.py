"""Parallel-jaw grasps: the gripper model, antipodal grasp sampling, dual-arm configurations.

Frames (the README's model section, kinematics.py):
  * a grasp pose is the gripper frame in the object frame: origin midway between the two pad
    contacts, x the closing axis (from contact 0 to contact 1), z the approach direction (from the
    palm towards the object, along the fingers), y = z x x;
  * contact normals are unit *inward* normals: the direction the finger pushes;
  * contact points are in the object frame (not relative to the centre of mass).

Collision checks use python-fcl with box primitives for the gripper (palm + two fingers). fcl
tests the solid boxes against each other (so containment counts), but box-vs-mesh only tests the
mesh surface, so a box wholly inside the object is caught separately by ``mesh.contains``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .contacts import ContactSet, contact_generators, generators_per_contact, tangent_basis
from .overlap import ConvexPolytope, box_overlaps_polytope, boxes_overlap

__all__ = [
    "Configurations",
    "Gripper",
    "Grasps",
    "dual_arm_configurations",
    "gripper_in_collision",
    "grippers_collide",
    "joint_torque_map",
    "sample_grasps",
    "single_arm_contact_set",
]


@dataclasses.dataclass(frozen=True)
class Gripper:
    """A parallel-jaw gripper made of three boxes: a palm and two fingers.

    Defaults resemble a Franka Emika Hand (80 mm stroke, 70 N continuous grip force, about 0.73 kg,
    hand body about 204 x 63 x 60 mm) with rubber finger pads; a Robotiq 2F-85 is close (85 mm
    stroke, 20-235 N). Lengths in metres, in the gripper frame (x closing, z approach).

    Attributes:
      max_opening: largest distance between the pads [m].
      min_opening: smallest graspable width [m].
      pad_radius: radius ``r`` of the circular finger pad [m]; the contact is the pad centre.
      mu: pad friction coefficient (0.5: wood on rubber).
      fmax: per-finger normal-force limit [N].
      finger_length: finger length from the palm face to the tip [m] (the grasp depth available);
        the contact sits ``pad_radius`` below the fingertip.
      finger_thickness: finger size along x (behind the pad) [m].
      finger_width: finger size along y [m].
      palm_size: ``(x, y, z)`` palm box [m]; its face towards the object is at the finger roots.
      mass: gripper mass [kg] (informational: gravity on the arms is ignored).
      clearance: gap [m] between pads and object surface in collision checks, since a pad touches
        the object by definition.
    """

    max_opening: float = 0.08
    min_opening: float = 0.0
    pad_radius: float = 0.01
    mu: float = 0.5
    fmax: float = 70.0
    finger_length: float = 0.045
    finger_thickness: float = 0.012
    finger_width: float = 0.02
    palm_size: tuple = (0.204, 0.063, 0.06)
    mass: float = 0.73
    clearance: float = 1e-3

    def __post_init__(self):
        for name in ("max_opening", "pad_radius", "mu", "fmax", "finger_length", "finger_thickness", "finger_width"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"Gripper.{name} must be finite and > 0, got {value!r}")
        for name in ("min_opening", "mass", "clearance"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"Gripper.{name} must be finite and >= 0, got {value!r}")
        if self.min_opening >= self.max_opening:
            raise ValueError(f"Gripper.min_opening {self.min_opening} must be < max_opening {self.max_opening}")
        palm = tuple(float(v) for v in self.palm_size)
        if len(palm) != 3 or not all(np.isfinite(v) and v > 0 for v in palm):
            raise ValueError(f"Gripper.palm_size must be three positive lengths, got {self.palm_size!r}")
        if self.pad_radius >= self.finger_length:
            raise ValueError(f"Gripper.pad_radius {self.pad_radius} must be < finger_length {self.finger_length}")
        object.__setattr__(self, "palm_size", palm)

    def torsion(self) -> float:
        """Soft-finger torsion coefficient ``gamma = (2/3) mu r`` [m].

        A circular pad of radius r under uniform pressure p = f_n / (pi r^2) slipping in pure
        rotation resists with ``int_0^r mu p (2 pi rho) rho drho = (2/3) mu r f_n``, so
        ``|tau_n| <= gamma f_n``.
        """
        return (2.0 / 3.0) * self.mu * self.pad_radius

    def boxes(self, width: float):
        """The gripper's boxes closed on an object of ``width``: ``[(extents (3,), pose (4, 4))]``.

        Poses are in the gripper frame; the order is palm, finger 0 (at -x, contact 0), finger 1.
        The fingers' inner faces stand ``clearance`` off the contacts.
        """
        tip = self.pad_radius
        root = tip - self.finger_length
        px, py, pz = self.palm_size
        palm = (np.array([px, py, pz]), _translation([0.0, 0.0, root - pz / 2]))
        finger = np.array([self.finger_thickness, self.finger_width, self.finger_length])
        x = width / 2 + self.clearance + self.finger_thickness / 2
        z = (tip + root) / 2
        return [palm, (finger, _translation([-x, 0.0, z])), (finger, _translation([x, 0.0, z]))]


@dataclasses.dataclass(frozen=True, eq=False)
class Grasps:
    """A set of parallel-jaw grasps on one object.

    Attributes:
      poses: ``(n_grasps, 4, 4)`` gripper frames in the object frame.
      points: ``(n_grasps, 2, 3)`` contacts in the object frame (contact 0 at -x, contact 1 at +x).
      normals: ``(n_grasps, 2, 3)`` unit inward normals at the contacts.
      widths: ``(n_grasps,)`` distances between the contacts [m].
    """

    poses: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    widths: np.ndarray

    def __post_init__(self):
        n = len(self.poses)
        shapes = {"poses": (n, 4, 4), "points": (n, 2, 3), "normals": (n, 2, 3), "widths": (n,)}
        for name, shape in shapes.items():
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != shape:
                raise ValueError(f"Grasps.{name} must have shape {shape}, got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"Grasps.{name} contains NaN or inf")
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return len(self.poses)

    def subset(self, index) -> "Grasps":
        """The grasps at ``index`` (an int array or a boolean mask)."""
        return Grasps(self.poses[index], self.points[index], self.normals[index], self.widths[index])


def sample_grasps(
    obj,
    gripper: Gripper = Gripper(),
    n_grasps: int = 200,
    *,
    seed: int = 0,
    n_approach: int = 8,
    n_rays: int | None = None,
    cone_fraction: float = 0.5,
    approach_weight: float = 0.03,
    pool_factor: int = 4,
    max_rounds: int = 8,
) -> Grasps:
    """Collision-free antipodal grasps spread evenly over an object's surface.

    Rays are cast from random surface points into the object along directions inside
    ``cone_fraction`` of the friction cone about the inward normal; the exit point is the second
    contact. A pair is kept when it fits the opening and both inward normals lie inside the
    friction cone (``atan(mu)``) of the line between them. Each pair gets ``n_approach`` approach
    directions around its closing axis (evenly spaced, random phase); a grasp survives when no
    gripper box penetrates the object. Candidates are checked in random order until
    ``pool_factor * n_grasps`` survive, and farthest-point sampling on ``[centre, approach_weight
    * approach]`` picks ``n_grasps`` of them, so a board gets grasps all along its edges.
    Deterministic for a ``seed``.

    Args:
      obj: an ``objects.Object``.
      gripper: the :class:`Gripper`.
      n_grasps: number of grasps wanted; fewer are returned when fewer exist.
      seed: random seed.
      n_approach: approach directions per antipodal pair.
      n_rays: surface points to cast rays from per round (default ``max(2000, 20 n_grasps)``).
      cone_fraction: ray directions deviate from the inward normal by up to this fraction of the
        friction-cone half-angle.
      approach_weight: metres per unit of approach-direction difference in the spread metric.
      pool_factor: collision-free candidates gathered per grasp wanted before the spread step.
      max_rounds: rounds of ``n_rays`` rays at most, while the pool is not full.

    Returns:
      :class:`Grasps` with ``min(n_grasps, found)`` grasps.

    Raises:
      ValueError: bad arguments, or no grasp exists (e.g. the object is thicker than the opening).
    """
    if int(n_grasps) != n_grasps or n_grasps <= 0:
        raise ValueError(f"n_grasps must be a positive integer, got {n_grasps!r}")
    if int(n_approach) != n_approach or n_approach <= 0:
        raise ValueError(f"n_approach must be a positive integer, got {n_approach!r}")
    if not isinstance(gripper, Gripper):
        raise ValueError(f"gripper must be a Gripper, got {type(gripper).__name__}")
    if not (0.0 <= cone_fraction < 1.0):
        raise ValueError(f"cone_fraction must be in [0, 1), got {cone_fraction!r}")
    n_grasps, n_approach = int(n_grasps), int(n_approach)
    mesh = obj.mesh
    rng = np.random.default_rng(seed)
    n_rays = int(n_rays) if n_rays is not None else max(2000, 20 * n_grasps)
    target = pool_factor * n_grasps
    checker = _ObjectCollision(mesh)
    pools = {"poses": [], "p0": [], "p1": [], "n0": [], "n1": [], "width": []}
    n_pool, n_pairs = 0, 0
    # rounds of rays until the pool is full: a thin board keeps only grasps near its edges
    for _ in range(max_rounds):
        found = _antipodal_candidates(mesh, gripper, n_rays, n_approach, cone_fraction, rng)
        if found["poses"] is None:
            continue
        n_pairs += len(found["width"])
        poses, width = found["poses"], found["width"]
        n_cand, n_app = poses.shape[:2]
        flat_poses = poses.reshape(-1, 4, 4)
        flat_width = np.repeat(width, n_app)
        free = ~checker.in_collision(gripper, flat_poses, flat_width)
        pair = np.repeat(np.arange(n_cand), n_app)[free]
        pools["poses"].append(flat_poses[free])
        for name in ("p0", "p1", "n0", "n1", "width"):
            pools[name].append(found[name][pair])
        n_pool += int(free.sum())
        if n_pool >= target:
            break
    if n_pairs == 0:
        thin = _thickness(mesh, rng)
        thin = f"{thin:.4g} m" if np.isfinite(thin) else "unknown (no ray crossed the object)"
        raise ValueError(
            f"no antipodal grasp on object {obj.name!r}: its thinnest section (1st percentile of the "
            f"thickness along inward normals) is {thin}, the gripper opens {gripper.max_opening:.4g} m "
            f"(mu = {gripper.mu})"
        )
    if n_pool == 0:
        raise ValueError(
            f"no collision-free grasp on object {obj.name!r}: {n_pairs} antipodal pairs were found but "
            f"every approach of the gripper (finger length {gripper.finger_length} m, palm "
            f"{gripper.palm_size}) penetrates the object"
        )
    pool = {name: np.concatenate(parts)[:target] for name, parts in pools.items()}

    # even coverage: farthest-point sampling on centre + weighted approach direction
    features = np.concatenate([pool["poses"][:, :3, 3], approach_weight * pool["poses"][:, :3, 2]], axis=1)
    chosen = _farthest_points(features, min(n_grasps, len(features)))
    return Grasps(
        poses=pool["poses"][chosen],
        points=np.stack([pool["p0"][chosen], pool["p1"][chosen]], axis=1),
        normals=np.stack([pool["n0"][chosen], pool["n1"][chosen]], axis=1),
        widths=pool["width"][chosen],
    )


def _antipodal_candidates(mesh, gripper, n_rays, n_approach, cone_fraction, rng):
    """Antipodal pairs from ``n_rays`` random rays, each with ``n_approach`` gripper frames."""
    p0, face = _sample_surface(mesh, n_rays, rng)
    n0 = -mesh.face_normals[face]
    half = math.atan(gripper.mu)
    dirs = _perturb_in_cone(n0, cone_fraction * half, rng)
    hit, p1, n1, _ = _exit_points(mesh, p0, dirs)
    p0, n0, p1, n1 = p0[hit], n0[hit], p1[hit], n1[hit]
    width = np.linalg.norm(p1 - p0, axis=1)
    axis = (p1 - p0) / np.maximum(width, 1e-12)[:, None]
    cos_cone = math.cos(half) - 1e-9
    ok = (
        (width <= gripper.max_opening)
        & (width >= max(gripper.min_opening, 1e-4))
        & (np.einsum("ij,ij->i", n0, axis) >= cos_cone)
        & (np.einsum("ij,ij->i", n1, -axis) >= cos_cone)
    )
    out = {"poses": None}
    if not ok.any():
        return out
    p0, n0, p1, n1, width, axis = (a[ok] for a in (p0, n0, p1, n1, width, axis))
    # approach directions evenly around each closing axis, random phase
    b1, b2 = (np.asarray(b) for b in tangent_basis(axis))
    phase = rng.uniform(0, 2 * np.pi / n_approach, size=len(axis))
    phi = phase[:, None] + 2 * np.pi * np.arange(n_approach)[None] / n_approach
    z = np.cos(phi)[..., None] * b1[:, None] + np.sin(phi)[..., None] * b2[:, None]
    x = np.broadcast_to(axis[:, None], z.shape)
    poses = np.zeros(z.shape[:2] + (4, 4))
    poses[..., :3, 0], poses[..., :3, 1], poses[..., :3, 2] = x, np.cross(z, x), z
    poses[..., :3, 3] = (0.5 * (p0 + p1))[:, None]
    poses[..., 3, 3] = 1.0
    out.update(poses=poses, p0=p0, p1=p1, n0=n0, n1=n1, width=width)
    return out


def gripper_in_collision(obj, gripper: Gripper, grasps: Grasps) -> np.ndarray:
    """``(n_grasps,)`` bool: whether the gripper at each grasp penetrates the object."""
    return _ObjectCollision(obj.mesh).in_collision(gripper, grasps.poses, grasps.widths)


@dataclasses.dataclass(frozen=True, eq=False)
class Configurations:
    """Dual-arm configurations: a left grasp and a right grasp at one object pose.

    Attributes:
      pose_index: ``(n_cfg,)`` index into the object poses (``Reachability.object_poses``).
      left, right: ``(n_cfg,)`` grasp indices held by the left and right gripper.
    """

    pose_index: np.ndarray
    left: np.ndarray
    right: np.ndarray

    def __post_init__(self):
        arrays = [np.asarray(getattr(self, n), dtype=np.int64).reshape(-1) for n in ("pose_index", "left", "right")]
        if not (len(arrays[0]) == len(arrays[1]) == len(arrays[2])):
            raise ValueError(f"pose_index, left, right must have equal lengths; got {[len(a) for a in arrays]}")
        for name, a in zip(("pose_index", "left", "right"), arrays):
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return len(self.pose_index)

    def contact_set(self, gripper: Gripper, grasps: Grasps, reach, *, edges: int = 8, soft: bool = True,
                    joint_limits: bool = True) -> ContactSet:
        """Each configuration's four contacts (left's two, then right's two) as a ``ContactSet``.

        mu and fmax come from the gripper; torsion ``gamma = (2/3) mu r`` when ``soft``. With
        ``joint_limits``, ``limits = (H (n_cfg, 28, 4 K), h (n_cfg, 28))``: rows 0-6 the left
        arm's joint torques ``+J_L^T w_L``, 7-13 the right arm's ``+J_R^T w_R``, 14-27 the same
        negated; ``h`` repeats ``tau_max``. See :func:`joint_torque_map` for the physics.
        """
        _check_indices(self.pose_index, self.left, self.right, grasps, reach)
        points = np.concatenate([grasps.points[self.left], grasps.points[self.right]], axis=1)
        normals = np.concatenate([grasps.normals[self.left], grasps.normals[self.right]], axis=1)
        limits = None
        if joint_limits:
            A_l = joint_torque_map(gripper, grasps, reach, self.pose_index, self.left, "left", edges=edges, soft=soft)
            A_r = joint_torque_map(gripper, grasps, reach, self.pose_index, self.right, "right", edges=edges, soft=soft)
            n, dof, cols = A_l.shape
            H = np.zeros((n, 4 * dof, 2 * cols))  # block-diagonal: each arm feels its own fingers only
            H[:, :dof, :cols] = A_l
            H[:, dof : 2 * dof, cols:] = A_r
            H[:, 2 * dof :] = -H[:, : 2 * dof]
            tau = np.concatenate([reach.tau_max_left, reach.tau_max_right])
            h = np.broadcast_to(np.concatenate([tau, tau]), (n, 4 * dof)).copy()
            limits = (H, h)
        return ContactSet.create(
            points, normals, mu=gripper.mu, fmax=gripper.fmax,
            torsion=gripper.torsion() if soft else None, limits=limits,
        )


def single_arm_contact_set(gripper: Gripper, grasps: Grasps, reach, pose_index, grasp_index, *, arm: str,
                           edges: int = 8, soft: bool = True, joint_limits: bool = True) -> ContactSet:
    """One gripper's two contacts as a ``ContactSet`` (the "remaining gripper alone" during a regrasp).

    Args:
      pose_index, grasp_index: ``(n,)`` object pose and grasp held by ``arm`` ("left"/"right").

    Returns:
      ``ContactSet`` with C = 2 and, with ``joint_limits``, ``H (n, 14, 2 K)`` (rows ``+J^T w``
      then ``-J^T w``) and ``h (n, 14)``.
    """
    pose_index = np.asarray(pose_index, dtype=np.int64).reshape(-1)
    grasp_index = np.asarray(grasp_index, dtype=np.int64).reshape(-1)
    if len(pose_index) != len(grasp_index):
        raise ValueError(f"pose_index ({len(pose_index)}) and grasp_index ({len(grasp_index)}) differ in length")
    if arm not in ("left", "right"):
        raise ValueError(f"arm must be 'left' or 'right', got {arm!r}")
    _check_indices(pose_index, *(grasp_index, grasp_index), grasps, reach, arms=(arm,))
    limits = None
    if joint_limits:
        A = joint_torque_map(gripper, grasps, reach, pose_index, grasp_index, arm, edges=edges, soft=soft)
        tau = getattr(reach, f"tau_max_{arm}")
        limits = (np.concatenate([A, -A], axis=1), np.broadcast_to(np.concatenate([tau, tau]), (len(A), 2 * len(tau))).copy())
    return ContactSet.create(
        grasps.points[grasp_index], grasps.normals[grasp_index], mu=gripper.mu, fmax=gripper.fmax,
        torsion=gripper.torsion() if soft else None, limits=limits,
    )


def joint_torque_map(gripper: Gripper, grasps: Grasps, reach, pose_index, grasp_index, arm: str, *,
                     edges: int = 8, soft: bool = True) -> np.ndarray:
    """Joint torques per unit generator coefficient: ``(n, n_dof, 2 K)``, columns contact-major.

    A generator coefficient ``lam`` of a finger is a force ``lam d`` (plus a torsion moment
    ``+-lam gamma n`` for the soft-finger columns) that the finger applies to the object; the
    object pushes back on the gripper with the opposite wrench. The motors hold the arm still
    when ``tau = -J^T w_on_gripper = J^T w_finger``, with ``w_finger`` the finger's wrench on the
    object expressed in the world frame about the gripper origin (J's reference point), rows
    force then moment, as pytorch-kinematics' [linear; angular] Jacobian expects. Generators are
    built in the object frame about the gripper origin and rotated to the world by the object
    pose. Gravity on the arm links and the gripper is ignored (the motors' gravity compensation
    is assumed to have its own headroom).
    """
    pose_index = np.asarray(pose_index, dtype=np.int64).reshape(-1)
    grasp_index = np.asarray(grasp_index, dtype=np.int64).reshape(-1)
    # the map depends on (pose, grasp) only: compute each distinct pair once, then gather
    key = pose_index * reach.n_grasps + grasp_index
    unique, inverse = np.unique(key, return_inverse=True)
    if len(unique) < len(key):
        A = joint_torque_map(gripper, grasps, reach, unique // reach.n_grasps, unique % reach.n_grasps, arm,
                             edges=edges, soft=soft)
        return A[inverse.reshape(-1)]
    J = getattr(reach, f"jacobian_{arm}")[pose_index, grasp_index]  # (n, 6, dof)
    R = reach.object_poses[pose_index, :3, :3]  # (n, 3, 3)
    origin = grasps.poses[grasp_index, :3, 3]  # (n, 3) object frame
    pts = grasps.points[grasp_index] - origin[:, None]
    gens = np.asarray(contact_generators(
        pts, grasps.normals[grasp_index], gripper.mu, edges=edges, torsion=gripper.torsion() if soft else None
    ))  # (n, 2, K, 6)
    K = generators_per_contact(edges, soft)
    gens = gens.reshape(len(pts), 2 * K, 6)
    world = np.concatenate(
        [np.einsum("nij,nkj->nki", R, gens[..., :3]), np.einsum("nij,nkj->nki", R, gens[..., 3:])], axis=-1
    )  # (n, 2K, 6)
    return np.einsum("nrj,nkr->njk", J, world)


def dual_arm_configurations(obj, gripper: Gripper, grasps: Grasps, reach, *, distinct: bool = True,
                            pose_indices=None) -> Configurations:
    """All (pose, left grasp, right grasp) triples that are physically possible.

    Valid: both arms reach their grasp at that pose (``reach``), the two grippers' boxes do not
    intersect (exact separating-axis box-box tests after a bounding-sphere broad phase, all
    vectorized: see :func:`_grippers_collide_all`), and, with ``distinct``,
    the two grasps differ. Each gripper is also collision-free with the object by construction of
    the grasps. Arm links are not checked against each other or the object (only the grippers).

    Args:
      obj: the object (its name is used in errors).
      gripper: the :class:`Gripper`.
      grasps: the grasps ``reach`` was computed for.
      reach: ``kinematics.Reachability``.
      distinct: exclude left == right.
      pose_indices: poses to consider (default all).

    Returns:
      :class:`Configurations`, sorted by pose, then left, then right.
    """
    if reach.reachable_left.shape[1] != len(grasps):
        raise ValueError(
            f"reach has {reach.reachable_left.shape[1]} grasps but grasps has {len(grasps)}: "
            f"compute reachability for these grasps"
        )
    poses = range(reach.n_poses) if pose_indices is None else np.asarray(pose_indices, dtype=int).reshape(-1)
    out = []
    for p in poses:
        if not 0 <= p < reach.n_poses:
            raise ValueError(f"pose index {p} out of range for {reach.n_poses} poses")
        left = np.nonzero(reach.reachable_left[p])[0]
        right = np.nonzero(reach.reachable_right[p])[0]
        if len(left) == 0 or len(right) == 0:
            continue
        world = reach.object_poses[p] @ grasps.poses
        ok = ~_grippers_collide_all(gripper, world[left], grasps.widths[left], world[right], grasps.widths[right])
        if distinct:
            ok &= left[:, None] != right[None, :]
        ia, ib = np.nonzero(ok)
        out.append(np.stack([np.full(len(ia), p), left[ia], right[ib]], axis=1))
    if not out:
        return Configurations(np.zeros(0, int), np.zeros(0, int), np.zeros(0, int))
    triples = np.concatenate(out)
    return Configurations(triples[:, 0], triples[:, 1], triples[:, 2])


def grippers_collide(gripper: Gripper, pose_a, width_a, pose_b, width_b) -> bool:
    """Whether two grippers at world (or common-frame) poses ``(4, 4)`` intersect (fcl boxes)."""
    import fcl

    objs_a = _box_objects(gripper, np.asarray(pose_a, dtype=float), float(width_a))
    objs_b = _box_objects(gripper, np.asarray(pose_b, dtype=float), float(width_b))
    for oa in objs_a:
        for ob in objs_b:
            if fcl.collide(oa, ob, fcl.CollisionRequest(), fcl.CollisionResult()) > 0:
                return True
    return False


# ----------------------------------------------------------------------------------------------
# helpers


def _translation(t):
    pose = np.eye(4)
    pose[:3, 3] = t
    return pose


def _box_objects(gripper, pose, width):
    import fcl

    objs = []
    for extents, local in gripper.boxes(width):
        T = pose @ local
        objs.append(fcl.CollisionObject(fcl.Box(*extents), fcl.Transform(T[:3, :3], T[:3, 3])))
    return objs


def _grippers_collide_all(gripper, poses_a, widths_a, poses_b, widths_b, *, chunk=200_000):
    """``(n_a, n_b)`` bool: whether gripper ``i`` of set a intersects gripper ``j`` of set b.

    Bounding spheres (per gripper, then per box) pick the candidate box pairs, and the exact
    separating-axis test (overlap.boxes_overlap) decides them, in chunks of ``chunk`` pairs: the
    same answer as fcl's box-box test pair by pair (tests/test_overlap.py), without a Python call
    per candidate (the fcl broad phase's callbacks took 5 s for 1,000 grasps per arm).
    """
    extents, ca, Ra = _box_poses(gripper, poses_a, widths_a)  # (3, 3), (n_a, 3 boxes, 3), (n_a, 3, 3)
    _, cb, Rb = _box_poses(gripper, poses_b, widths_b)
    half = extents / 2
    box_radius = np.linalg.norm(half, axis=1)  # (3,) palm, finger, finger

    def sphere(c):
        centre = c.mean(axis=1)
        return centre, np.max(np.linalg.norm(c - centre[:, None], axis=2) + box_radius, axis=1)

    (sa, ra), (sb, rb) = sphere(ca), sphere(cb)
    collide = np.zeros((len(ca), len(cb)), dtype=bool)
    gap = np.linalg.norm(sa[:, None] - sb[None], axis=2) - (ra[:, None] + rb[None])
    ia, ib = np.nonzero(gap <= 0)
    for s in range(0, len(ia), chunk):
        i, j = ia[s:s + chunk], ib[s:s + chunk]
        hit = np.zeros(len(i), dtype=bool)
        for u in range(3):
            for v in range(3):
                near = ~hit & (np.linalg.norm(ca[i, u] - cb[j, v], axis=1) <= box_radius[u] + box_radius[v])
                k = np.flatnonzero(near)
                if len(k):
                    hit[k] |= boxes_overlap(ca[i[k], u], Ra[i[k]], half[u], cb[j[k], v], Rb[j[k]], half[v])
        collide[i, j] = hit
    return collide


# Convex objects whose separating-axis test costs at most this many projections per box (a box
# or board: 105) are tested in NumPy (overlap.py; 4.5x faster than fcl called box by box from
# Python on a board, measured); others by fcl.
_VECTORIZED_MAX_COST = 512


class _ObjectCollision:
    """Gripper-vs-object penetration tests against one mesh."""

    def __init__(self, mesh):
        import fcl

        self.mesh = mesh
        self._polytope = None
        if mesh.is_convex:
            polytope = ConvexPolytope(mesh)
            if polytope.cost <= _VECTORIZED_MAX_COST:
                self._polytope = polytope
                return
        bvh = fcl.BVHModel()
        bvh.beginModel(len(mesh.vertices), len(mesh.faces))
        bvh.addSubModel(np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces, dtype=np.int32))
        bvh.endModel()
        self._bvh = bvh
        self._obj = fcl.CollisionObject(bvh, fcl.Transform())

    def in_collision(self, gripper, poses, widths) -> np.ndarray:
        """``(n,)`` bool for gripper frames ``poses (n, 4, 4)`` in the object frame.

        Exact for solid boxes: a box penetrates the object iff its surface crosses the mesh
        surface (fcl) or it lies wholly inside (its centre is inside the mesh). The object can
        not lie wholly inside a box because its contacts are outside every box. The cheap,
        vectorised centre test runs first and settles most colliding candidates.
        """
        import fcl

        poses = np.asarray(poses, dtype=float).reshape(-1, 4, 4)
        widths = np.asarray(widths, dtype=float).reshape(-1)
        n = len(poses)
        if n == 0:
            return np.zeros(0, dtype=bool)
        extents, centres, R = _box_poses(gripper, poses, widths)  # (3, 3), (n, 3, 3), (n, 3, 3)
        if self._polytope is not None:  # exact for convex solids, boxes inside included
            hit = np.zeros(n, dtype=bool)
            for b in range(len(extents)):  # palm first: most colliding approaches hit with it
                k = np.flatnonzero(~hit)
                hit[k] = box_overlaps_polytope(centres[k, b], R[k], extents[b] / 2, self._polytope)
            return hit
        hit = _contains(self.mesh, centres.reshape(-1, 3)).reshape(n, -1).any(axis=1)
        request = fcl.CollisionRequest()
        shapes = [fcl.Box(*e) for e in extents]
        for i in np.nonzero(~hit)[0]:
            for b, shape in enumerate(shapes):
                box = fcl.CollisionObject(shape, fcl.Transform(R[i], centres[i, b]))
                if fcl.collide(box, self._obj, request, fcl.CollisionResult()) > 0:
                    hit[i] = True
                    break
        return hit


def _box_poses(gripper, poses, widths):
    """Box extents ``(3, 3)`` (palm, finger 0, finger 1), centres ``(n, 3, 3)`` and rotations
    ``(n, 3, 3)`` for gripper frames ``poses (n, 4, 4)``. The boxes are translations in the gripper
    frame (``Gripper.boxes``), so all three share the frame's rotation."""
    local = [(e, m[:3, 3]) for e, m in gripper.boxes(0.0)]
    extents = np.stack([e for e, _ in local])
    offsets = np.broadcast_to(np.stack([t for _, t in local]), (len(poses), 3, 3)).copy()  # (n, box, xyz)
    offsets[:, 1, 0] -= widths / 2  # the fingers stand off the contacts by half the width
    offsets[:, 2, 0] += widths / 2
    R = poses[:, :3, :3]
    return extents, np.einsum("nij,nbj->nbi", R, offsets) + poses[:, None, :3, 3], R


def _contains(mesh, points, *, max_faces=4000, chunk=2_000_000):
    """``(n,)`` bool: points strictly inside a watertight mesh.

    Points outside the bounding box are outside; a convex mesh needs only its face planes; other
    meshes use the winding number (solid-angle sum, Van Oosterom & Strackee), vectorised over
    points x faces with none of a ray-parity test's edge cases, and trimesh's rtree ray test for
    large meshes, where the points x faces product would be too big.
    """
    points = np.asarray(points, dtype=float)
    out = np.zeros(len(points), dtype=bool)
    lo, hi = mesh.bounds
    todo = np.nonzero(np.all((points > lo) & (points < hi), axis=1))[0]
    if len(todo) == 0:
        return out
    pts = points[todo]
    faces = mesh.faces
    step = max(1, chunk // len(faces))
    if mesh.is_convex:
        normals = np.asarray(mesh.face_normals, dtype=float)
        offsets = np.einsum("fi,fi->f", normals, np.asarray(mesh.triangles_center, dtype=float))
        for s in range(0, len(pts), step):
            out[todo[s : s + step]] = np.all(pts[s : s + step] @ normals.T < offsets, axis=1)
        return out
    if len(faces) > max_faces:
        out[todo] = np.asarray(mesh.contains(pts))
        return out
    tri = np.asarray(mesh.vertices, dtype=float)[faces]  # (F, 3, 3)
    for s in range(0, len(pts), step):
        d = tri[None] - pts[s : s + step, None, None]  # (P, F, 3, 3)
        a, b, c = d[..., 0, :], d[..., 1, :], d[..., 2, :]
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc
               + np.einsum("pfi,pfi->pf", b, c) * la + np.einsum("pfi,pfi->pf", c, a) * lb)
        winding = np.arctan2(det, den).sum(axis=1) / (2 * np.pi)  # = solid angle / (4 pi)
        out[todo[s : s + step]] = np.abs(winding) > 0.5
    return out


def _sample_surface(mesh, count, rng):
    import trimesh

    points, face = trimesh.sample.sample_surface(mesh, count, seed=rng)
    return np.asarray(points, dtype=float), np.asarray(face)


def _perturb_in_cone(n, half_angle, rng):
    """Unit directions uniformly (in solid angle) within ``half_angle`` of unit vectors ``n``."""
    if half_angle <= 0:
        return n.copy()
    t1, t2 = (np.asarray(b) for b in tangent_basis(n))
    cos_t = rng.uniform(math.cos(half_angle), 1.0, size=len(n))
    sin_t = np.sqrt(1 - cos_t**2)
    phi = rng.uniform(0, 2 * np.pi, size=len(n))
    d = cos_t[:, None] * n + sin_t[:, None] * (np.cos(phi)[:, None] * t1 + np.sin(phi)[:, None] * t2)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _exit_points(mesh, p0, dirs):
    """First surface hit of rays from inside; returns (hit, p1, inward n1, thickness along the ray)."""
    eps = 1e-6 * max(1.0, float(mesh.scale))
    origins = p0 + eps * dirs
    if mesh.is_convex:
        tri, ray, loc = _convex_exits(mesh, origins, dirs)
    else:
        tri, ray, loc = _first_hits_beyond(mesh, origins, dirs, 10.0 * eps)
    hit = np.zeros(len(p0), dtype=bool)
    p1 = np.zeros_like(p0)
    n1 = np.zeros_like(p0)
    hit[ray] = True
    p1[ray] = loc
    n1[ray] = -mesh.face_normals[tri]
    thickness = np.full(len(p0), np.inf)
    thickness[ray] = np.linalg.norm(loc - p0[ray], axis=1)
    return hit, p1, n1, thickness


def _first_hits_beyond(mesh, origins, dirs, min_distance):
    """``(face, ray, location)`` of each ray's nearest hit farther than ``min_distance``.

    trimesh's own first hit (``multiple_hits=False``) is often the face the ray starts on: on a
    non-convex annulus, half the rays from just inside its side walls reported that face at
    distance 0, and their grasps were lost. All hits are taken here (twice the time) and those
    within ``min_distance`` of the origin dropped."""
    tri, ray, loc = mesh.ray.intersects_id(origins, dirs, multiple_hits=True, return_locations=True)
    tri, ray = np.asarray(tri, dtype=int), np.asarray(ray, dtype=int)
    loc = np.asarray(loc, dtype=float).reshape(-1, 3)
    dist = np.einsum("ij,ij->i", loc - origins[ray], dirs[ray])
    ahead = dist > min_distance
    tri, ray, loc, dist = tri[ahead], ray[ahead], loc[ahead], dist[ahead]
    order = np.lexsort((dist, ray))  # by ray, nearest first
    first = order[np.r_[True, ray[order][1:] != ray[order][:-1]]] if len(order) else order
    return tri[first], ray[first], loc[first]


def _convex_exits(mesh, origins, dirs, chunk=2_000_000):
    """Where rays from inside a convex mesh leave it: the nearest face plane ahead of each ray.

    Exact for a convex solid (its inside is the intersection of the faces' half-spaces) and
    vectorized, where trimesh casts ray by ray through an rtree. Returns ``(face, ray, location)``
    like ``mesh.ray.intersects_id`` with one hit per ray that hits.
    """
    normals = np.asarray(mesh.face_normals, dtype=float)
    offsets = np.einsum("fi,fi->f", normals, np.asarray(mesh.triangles_center, dtype=float))
    face = np.full(len(origins), -1)
    dist = np.full(len(origins), np.inf)
    step = max(1, chunk // len(normals))
    for s in range(0, len(origins), step):
        o, d = origins[s:s + step], dirs[s:s + step]
        rate = d @ normals.T  # > 0: moving towards the outside of that face's plane
        gap = offsets[None] - o @ normals.T
        t = np.where(rate > 1e-12, gap / np.where(rate > 1e-12, rate, 1.0), np.inf)
        t = np.where(t >= 0, t, np.inf)
        face[s:s + step] = np.argmin(t, axis=1)
        dist[s:s + step] = t[np.arange(len(t)), face[s:s + step]]
    ray = np.flatnonzero(np.isfinite(dist))
    return face[ray], ray, origins[ray] + dist[ray, None] * dirs[ray]


def _thickness(mesh, rng, n=2000):
    """The object's thin-section thickness: 1st percentile along inward normals (edges cut rays short)."""
    p, face = _sample_surface(mesh, n, rng)
    _, _, _, t = _exit_points(mesh, p, -mesh.face_normals[face])
    t = t[np.isfinite(t)]
    return float(np.percentile(t, 1)) if len(t) else np.inf


def _farthest_points(features, k):
    """Indices of ``k`` farthest-point samples of ``features (n, d)``, starting from row 0."""
    n = len(features)
    chosen = np.zeros(k, dtype=int)
    dist = np.full(n, np.inf)
    current = 0
    for i in range(k):
        chosen[i] = current
        dist = np.minimum(dist, np.linalg.norm(features - features[current], axis=1))
        current = int(np.argmax(dist))
    return chosen


def _check_indices(pose_index, left, right, grasps, reach, arms=("left", "right")):
    n_poses, n_grasps = reach.reachable_left.shape
    if n_grasps != len(grasps):
        raise ValueError(f"reach has {n_grasps} grasps but grasps has {len(grasps)}")
    for name, idx, bound in (("pose_index", pose_index, n_poses), ("left", left, n_grasps), ("right", right, n_grasps)):
        if len(idx) and (idx.min() < 0 or idx.max() >= bound):
            raise ValueError(f"{name} indices must be in [0, {bound}); got range [{idx.min()}, {idx.max()}]")
    for arm, idx in zip(("left", "right"), (left, right)):
        if arm not in arms:
            continue
        ok = getattr(reach, f"reachable_{arm}")[pose_index, idx]
        if not np.all(ok):
            bad = int(np.argmin(ok))
            raise ValueError(
                f"the {arm} arm does not reach grasp {idx[bad]} at pose {pose_index[bad]}: no Jacobian for its "
                f"joint-torque limits"
            )
