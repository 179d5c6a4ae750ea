"""Gradient refinement of grasps and of intermediate object poses (optax on LP sensitivities).

Grasp refinement (:func:`refine_grasps`). Each gripper of a configuration is parameterized by
four numbers relative to its sampled grasp: a 2-D offset of its closing line in the plane normal
to the closing axis, and a 2-D tilt of the closing axis (a rotation vector normal to it). The
contacts are where the closing line meets the two contact faces' planes, so they move smoothly
with the parameters, and :func:`jaxforce.solver.safety_factor` (a custom JVP) gives the
gradient of every safety factor. Adam ascends a soft minimum ``-t logsumexp(-s / t)`` over gravity
alone and gravity plus every force of every operation: the smallest margin of the configuration,
smoothed. After each step a projection on the host re-casts the closing line against the mesh
(trimesh rays), so the contacts are on the surface again, and accepts the new grasp only if it is
antipodal (both inward normals inside the friction cone of the closing line), fits the opening,
does not make the gripper penetrate the object, and (two grippers) the grippers do not collide;
a rejected gripper stays where it was. The best iterate per configuration (by its exact smallest
margin, which the step computes anyway) is kept, the result is verified with
:func:`jaxforce.stability.configuration_margins`, and a configuration whose verified margin would
drop is returned unchanged: refinement never lowers the smallest margin.

The approach direction (rotation about the closing axis) is carried along but not optimized: the
contact LP does not depend on it (it matters to reachability and collisions, which are checked).
Margins here are friction and force-limit margins without arm joint-torque limits (those need an
IK solution per iterate); with a robot, reachability of the result is checked by IK and an
unreachable configuration is returned unchanged.

Intermediate poses (:func:`optimize_hold_pose`): the remaining gripper's gravity safety factor as
a function of the object's orientation ``R = exp([omega]) R_start`` (rotation about the centre of
mass, world-frame rotation vector), ascended with Adam from the current pose; the smallest
rotation along the path that reaches the goal is taken, verified by a fresh
:func:`jaxforce.solver.safety_factor` solve (and, with a robot, by IK at the new pose with that
pose's joint-torque limits). Callers fall back to the sampled ring search when it fails.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import solver
from .contacts import ContactSet
from .grasps import Configurations, Gripper, Grasps, gripper_in_collision, grippers_collide
from .objects import GRAVITY, Object, gravity_wrench
from .operations import Operations, operation_wrenches
from .solver import safety_factor as differentiable_safety_factor
from .stability import configuration_margins

__all__ = ["HoldPoses", "RefinedGrasps", "optimize_hold_pose", "refine_grasps"]

# Parameter units: Adam's step is about ``learning_rate`` in these units per iteration, so the
# offset moves ~learning_rate * 1 cm and the tilt ~learning_rate * 0.1 rad per step.
OFFSET_UNIT = 0.01  # m
TILT_UNIT = 0.1  # rad


@dataclasses.dataclass(frozen=True, eq=False)
class RefinedGrasps:
    """Result of :func:`refine_grasps` for ``n_cfg`` configurations of ``n_hands`` grippers.

    Attributes:
      grasps: ``n_hands`` :class:`Grasps` of ``n_cfg`` each: gripper ``h`` of configuration ``i``
        is ``grasps[h].poses[i]`` (the original grasp where nothing better was found).
      margin_before, margin_after: ``(n_cfg,)`` smallest margin over the operations (gravity
        included), from ``configuration_margins`` before and after.
      op_margin_before, op_margin_after: ``(n_ops, n_cfg)`` per-operation margins.
      history: ``(steps + 1, n_cfg)`` exact smallest margin of each iterate (projected state).
      changed: ``(n_cfg,)`` whether the returned configuration differs from the original.
      rejected: ``(n_cfg,)`` projections rejected over the run (all grippers).
      contacts_after: the refined configurations' ``ContactSet`` (object frame).
    """

    grasps: tuple
    margin_before: np.ndarray
    margin_after: np.ndarray
    op_margin_before: np.ndarray
    op_margin_after: np.ndarray
    history: np.ndarray
    changed: np.ndarray
    rejected: np.ndarray
    contacts_after: ContactSet


# ----------------------------------------------------------------------------------------------
# Geometry of one gripper as a function of its parameters (JAX, one instance, vmapped).


def _rodrigues(omega):
    """Rotation matrix ``(3, 3)`` of a rotation vector ``omega (3,)``, smooth at 0."""
    theta2 = jnp.sum(omega * omega)
    small = theta2 < 1e-12
    # The unused branch must stay finite too, or its NaN leaks into the gradient through where.
    safe2 = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(safe2)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / safe2)
    K = jnp.array(
        [[0.0, -omega[2], omega[1]], [omega[2], 0.0, -omega[0]], [-omega[1], omega[0], 0.0]]
    )
    return jnp.eye(3) + a * K + b * (K @ K)


def _line(theta, base):
    """Closing line ``(centre (3,), axis (3,))`` of parameters ``theta (4,)`` about ``base``:
    ``(c0, a0, b1, b2)`` (centre, axis and two unit vectors normal to it)."""
    c0, a0, b1, b2 = base
    centre = c0 + OFFSET_UNIT * (theta[0] * b1 + theta[1] * b2)
    axis = _rodrigues(TILT_UNIT * (theta[2] * b1 + theta[3] * b2)) @ a0
    return centre, axis


def _line_np(theta, base):
    """NumPy twin of :func:`_line` for ``theta (n, 4)`` and ``base`` of ``(n, 3)`` arrays (the
    host-side projection; an eager vmap would retrace every step)."""
    c0, a0, b1, b2 = base
    centre = c0 + OFFSET_UNIT * (theta[:, :1] * b1 + theta[:, 1:2] * b2)
    omega = TILT_UNIT * (theta[:, 2:3] * b1 + theta[:, 3:4] * b2)
    angle = np.linalg.norm(omega, axis=-1, keepdims=True)
    k = omega / np.maximum(angle, 1e-300)
    # Rodrigues' formula applied to a vector
    axis = (
        a0 * np.cos(angle)
        + np.cross(k, a0) * np.sin(angle)
        + k * np.sum(k * a0, axis=-1, keepdims=True) * (1.0 - np.cos(angle))
    )
    return centre, axis / np.linalg.norm(axis, axis=-1, keepdims=True)


def _contacts(theta, base, faces):
    """Contact points ``(2, 3)`` where the closing line meets the contact faces' planes
    ``faces = (q (2, 3) points on the planes, n (2, 3) their unit normals)``."""
    centre, axis = _line(theta, base)
    q, n = faces
    t = jnp.sum(n * (q - centre), axis=-1) / jnp.sum(n * axis, axis=-1)
    return centre + t[:, None] * axis


# ----------------------------------------------------------------------------------------------
# Host-side projection onto valid grasps.


def _frame(axis):
    """Two unit vectors normal to ``axis (n, 3)``: ``(n, 3)`` each."""
    axis = np.asarray(axis, dtype=float)
    helper = np.eye(3)[np.argmin(np.abs(axis), axis=-1)]
    b1 = np.cross(axis, helper)
    b1 /= np.linalg.norm(b1, axis=-1, keepdims=True)
    return b1, np.cross(axis, b1)


def _cast(mesh, centres, axes):
    """Where lines ``centre + t axis`` enter and leave the solid around their centres.

    Returns ``ok (n,)``, ``p0, p1 (n, 3)`` (entry at t <= 0, exit at t >= 0) and the inward
    normals ``n0, n1 (n, 3)`` of the faces hit. A centre outside the solid fails.
    """
    n = len(centres)
    span = 2.0 * float(mesh.scale) + 1.0
    origins = centres - span * axes
    tri, ray, loc = mesh.ray.intersects_id(origins, axes, multiple_hits=True, return_locations=True)
    ok = np.zeros(n, bool)
    p0 = np.zeros((n, 3))
    p1 = np.zeros((n, 3))
    n0 = np.zeros((n, 3))
    n1 = np.zeros((n, 3))
    t = np.einsum("ij,ij->i", loc - centres[ray], axes[ray])
    order = np.lexsort((t, ray))
    tri, ray, t = tri[order], ray[order], t[order]
    normals = np.asarray(mesh.face_normals)
    tol = 1e-9 * span
    for i in np.unique(ray):
        sel = ray == i
        ti, fi = t[sel], tri[sel]
        keep = np.concatenate([[True], np.diff(ti) > tol])  # a ray through an edge hits twice
        ti, fi = ti[keep], fi[keep]
        if len(ti) % 2:
            continue  # grazing or open: no clean entry/exit pairs
        for k in range(0, len(ti), 2):
            if ti[k] <= 0.0 <= ti[k + 1]:
                ok[i] = True
                p0[i] = centres[i] + ti[k] * axes[i]
                p1[i] = centres[i] + ti[k + 1] * axes[i]
                n0[i] = -normals[fi[k]]
                n1[i] = -normals[fi[k + 1]]
                break
    return ok, p0, p1, n0, n1


def _pose_from(p0, p1, approach_hint):
    """Gripper frames ``(n, 4, 4)``: x from contact 0 to 1, z the hint made normal to x."""
    x = p1 - p0
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    z = approach_hint - np.einsum("ij,ij->i", approach_hint, x)[:, None] * x
    norm = np.linalg.norm(z, axis=-1, keepdims=True)
    fallback = _frame(x)[0]
    z = np.where(norm > 1e-6, z / np.maximum(norm, 1e-12), fallback)
    poses = np.zeros((len(x), 4, 4))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = x, np.cross(z, x), z
    poses[:, :3, 3] = 0.5 * (p0 + p1)
    poses[:, 3, 3] = 1.0
    return poses


def _project(obj, gripper, centres, axes, approach, todo=None):
    """Valid grasps on the closing lines: ``(ok (n,), Grasps of n)`` (invalid rows are junk);
    rows outside ``todo (n,)`` are skipped (not ok)."""
    todo = np.ones(len(centres), bool) if todo is None else todo
    hit, p0, p1, n0, n1 = _cast(obj.mesh, centres, axes)
    hit &= todo
    width = np.linalg.norm(p1 - p0, axis=-1)
    cos_cone = math.cos(math.atan(gripper.mu)) - 1e-9
    unit = (p1 - p0) / np.maximum(width, 1e-12)[:, None]
    ok = (
        hit
        & (width <= gripper.max_opening)
        & (width >= max(gripper.min_opening, 1e-4))
        & (np.einsum("ij,ij->i", n0, unit) >= cos_cone)
        & (np.einsum("ij,ij->i", n1, -unit) >= cos_cone)
    )
    # Rejected rows get a finite placeholder (the caller discards them).
    p0 = np.where(ok[:, None], p0, centres)
    p1 = np.where(ok[:, None], p1, centres + 1e-3 * axes)
    n0 = np.where(ok[:, None], n0, axes)
    n1 = np.where(ok[:, None], n1, -axes)
    grasps = Grasps(
        _pose_from(p0, p1, approach),
        np.stack([p0, p1], 1),
        np.stack([n0, n1], 1),
        np.linalg.norm(p1 - p0, axis=-1),
    )
    if ok.any():
        idx = np.flatnonzero(ok)
        ok[idx[gripper_in_collision(obj, gripper, grasps.subset(idx))]] = False
    return ok, grasps


def _merge(a: Grasps, b: Grasps, take_b) -> Grasps:
    """Rows of ``b`` where ``take_b (n,)``, else of ``a``."""
    m3 = take_b[:, None, None]
    return Grasps(
        np.where(m3, b.poses, a.poses),
        np.where(m3, b.points, a.points),
        np.where(m3, b.normals, a.normals),
        np.where(take_b, b.widths, a.widths),
    )


# ----------------------------------------------------------------------------------------------
# The jitted margin evaluation.


def _soft_min(s, temperature):
    return -temperature * jax.nn.logsumexp(-s / temperature, axis=-1)


def _make_step(edges, soft, s_max, temperature):
    """Jitted ``(theta, geometry) -> (soft (n_cfg,), exact min (n_cfg,), grad)``; one compile per
    static setting and shape."""

    def objective(theta, base, faces, normals, loads, com, mu, fmax, torsion):
        pts = jax.vmap(jax.vmap(_contacts))(theta, base, faces)  # (n_cfg, H, 2, 3)
        n_cfg = pts.shape[0]
        points = pts.reshape(n_cfg, -1, 3) - com
        nrm = normals.reshape(n_cfg, -1, 3)
        s = differentiable_safety_factor(
            points[:, None],
            nrm[:, None],
            loads,
            mu=mu[:, None],
            fmax=fmax[:, None],
            edges=edges,
            torsion=torsion[:, None] if soft else 0.0,
            s_max=s_max,
        )
        soft_min = _soft_min(s, temperature)
        return jnp.sum(soft_min), (soft_min, jnp.min(s, axis=-1))

    grad = jax.value_and_grad(objective, has_aux=True)

    @jax.jit
    def step(theta, base, faces, normals, loads, com, mu, fmax, torsion):
        (_, (soft_min, exact)), g = grad(theta, base, faces, normals, loads, com, mu, fmax, torsion)
        return soft_min, exact, g

    return step


_STEPS = {}
_ADAMS = {}


def _adam_fn(learning_rate, max_offset, max_tilt):
    """Jitted Adam ascent step ``(grad, state, theta) -> (proposal, state)`` with the trust
    region (offset and tilt norms, in parameter units), and its ``init``."""
    key = (float(learning_rate), float(max_offset), float(max_tilt))
    if key not in _ADAMS:
        tx = optax.adam(learning_rate)

        @jax.jit
        def adam(g, state, theta):
            updates, state = tx.update(-g, state)  # ascent
            proposal = optax.apply_updates(theta, updates)
            off, tilt = proposal[..., :2], proposal[..., 2:]
            off = (
                off
                * jnp.minimum(1.0, max_offset / jnp.maximum(jnp.linalg.norm(off, axis=-1), 1e-12))[
                    ..., None
                ]
            )
            tilt = (
                tilt
                * jnp.minimum(1.0, max_tilt / jnp.maximum(jnp.linalg.norm(tilt, axis=-1), 1e-12))[
                    ..., None
                ]
            )
            return jnp.concatenate([off, tilt], axis=-1), state

        _ADAMS[key] = (adam, jax.jit(tx.init))
    return _ADAMS[key]


def _step_fn(edges, soft, s_max, temperature):
    key = (int(edges), bool(soft), float(s_max), float(temperature))
    if key not in _STEPS:
        _STEPS[key] = _make_step(*key)
    return _STEPS[key]


def _hands(configurations, n_grasps):
    if isinstance(configurations, Configurations):
        idx = np.stack([configurations.left, configurations.right], axis=1)
    else:
        idx = np.asarray(configurations)
        if idx.ndim == 1:
            idx = idx[:, None]
    if idx.ndim != 2 or idx.shape[0] == 0 or not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(
            f"configurations must be a Configurations or an int array (n_cfg, n_hands); got "
            f"shape {np.shape(idx)} of {np.asarray(idx).dtype}"
        )
    if idx.min() < 0 or idx.max() >= n_grasps:
        raise ValueError(
            f"configurations index grasps in [0, {n_grasps}); got range [{idx.min()}, {idx.max()}]"
        )
    return idx.astype(np.int64)


def _contact_set(gripper, hands, soft):
    points = np.concatenate([g.points for g in hands], axis=1)
    normals = np.concatenate([g.normals for g in hands], axis=1)
    return ContactSet.create(
        points,
        normals,
        mu=gripper.mu,
        fmax=gripper.fmax,
        torsion=gripper.torsion() if soft else None,
    )


def refine_grasps(
    obj: Object,
    gripper: Gripper,
    grasps: Grasps,
    configurations,
    ops: Operations,
    rotation_world_object=np.eye(3),
    *,
    model: Literal["ideal", "conic"] = "conic",
    n_primitives: int = 4,
    edges: int = 8,
    soft: bool = True,
    s_max: float = 10.0,
    steps: int = 30,
    learning_rate: float = 0.1,
    temperature: float = 0.05,
    max_offset: float = 0.03,
    max_tilt: float = 0.3,
    robot=None,
    object_poses=None,
    progress: bool = False,
) -> RefinedGrasps:
    """Refine configurations' grasps by gradient ascent on their smallest margin (module docstring).

    Args:
      obj, gripper: the object and the gripper.
      grasps: the candidate grasps the configurations index.
      configurations: a ``grasps.Configurations`` (left, right) or an int array ``(n_cfg,
        n_hands)`` of grasp indices (``(n_cfg,)`` for one gripper).
      ops: the operations (object frame).
      rotation_world_object: ``(3, 3)`` or ``(n_cfg, 3, 3)`` object orientation (gravity).
      model, n_primitives, edges, soft, s_max: the stability model (as ``configuration_margins``).
      steps: Adam steps (fixed).
      learning_rate: Adam step size in parameter units (offset 1 cm, tilt 0.1 rad).
      temperature: soft-min temperature (margin units).
      max_offset: largest move of a closing line [m]; max_tilt: largest axis tilt [rad].
      robot, object_poses: optional ``kinematics.Robot`` and ``(n_cfg, 4, 4)`` object poses in the
        world: refined configurations must be reachable (IK), else they are returned unchanged.
      progress: print one line per step.

    Returns:
      :class:`RefinedGrasps`.
    """
    if not isinstance(obj, Object):
        raise ValueError(f"obj must be an Object, got {type(obj).__name__}")
    if not isinstance(gripper, Gripper):
        raise ValueError(f"gripper must be a Gripper, got {type(gripper).__name__}")
    for name, value in (("steps", steps),):
        if int(value) != value or value < 0:
            raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    for name, value in (
        ("learning_rate", learning_rate),
        ("temperature", temperature),
        ("max_offset", max_offset),
        ("max_tilt", max_tilt),
    ):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    if (robot is None) != (object_poses is None):
        raise ValueError("give both robot and object_poses (reachability check) or neither")
    idx = _hands(configurations, len(grasps))
    n_cfg, n_hands = idx.shape
    R = np.asarray(rotation_world_object, dtype=float)
    R = np.broadcast_to(R, (n_cfg, 3, 3)) if R.shape == (3, 3) else R
    if R.shape != (n_cfg, 3, 3):
        raise ValueError(f"rotation_world_object must be (3, 3) or ({n_cfg}, 3, 3), got {R.shape}")
    if object_poses is not None:
        object_poses = np.asarray(object_poses, dtype=float)
        if object_poses.shape != (n_cfg, 4, 4):
            raise ValueError(f"object_poses must be ({n_cfg}, 4, 4), got {object_poses.shape}")

    original = [grasps.subset(idx[:, h]) for h in range(n_hands)]
    # Exact margins below 1 too (screen=False): refinement compares them before and after.
    stab_kw = dict(
        model=model,
        n_primitives=n_primitives,
        edges=edges,
        s_max=s_max,
        progress=False,
        screen=False,
    )
    before = configuration_margins(_contact_set(gripper, original, soft), ops, obj, R, **stab_kw)

    # loads of every configuration: gravity alone, then gravity + each force (as stability.py)
    w_g = gravity_wrench(obj.mass, R)
    w_ops = operation_wrenches(ops, obj.com, model=model, n_primitives=n_primitives).reshape(-1, 6)
    loads = np.concatenate([w_g[:, None], w_g[:, None] + w_ops[None]], axis=1)

    # per-gripper state (n_cfg, n_hands, ...): base frame fixed, faces and grasps updated
    def flat(a):
        return a.reshape((n_cfg * n_hands,) + a.shape[2:])

    def unflat(a):
        return a.reshape((n_cfg, n_hands) + a.shape[1:])

    pts0 = np.stack([g.points for g in original], 1)  # (n_cfg, H, 2, 3)
    nrm0 = np.stack([g.normals for g in original], 1)
    c0 = pts0.mean(axis=2)
    a0 = pts0[:, :, 1] - pts0[:, :, 0]
    a0 /= np.linalg.norm(a0, axis=-1, keepdims=True)
    b1, b2 = (unflat(b) for b in _frame(flat(a0)))
    approach = np.stack([g.poses[:, :3, 2] for g in original], 1)
    base = tuple(jnp.asarray(b) for b in (c0, a0, b1, b2))
    cur_pts, cur_nrm, cur_pose = pts0.copy(), nrm0.copy(), np.stack([g.poses for g in original], 1)
    theta = np.zeros((n_cfg, n_hands, 4))

    step_fn = _step_fn(edges, soft, s_max, temperature)
    adam, init = _adam_fn(learning_rate, max_offset / OFFSET_UNIT, max_tilt / TILT_UNIT)
    base_np = tuple(flat(np.asarray(b)) for b in (c0, a0, b1, b2))
    with jax.enable_x64(True):
        opt_state = init(jnp.asarray(theta))
        const = dict(
            loads=jnp.asarray(loads),
            com=jnp.asarray(obj.com),
            mu=jnp.full((n_cfg, 2 * n_hands), gripper.mu),
            fmax=jnp.full((n_cfg, 2 * n_hands), gripper.fmax),
            torsion=jnp.full((n_cfg, 2 * n_hands), gripper.torsion()),
        )
        history = np.zeros((steps + 1, n_cfg))
        best = np.full(n_cfg, -np.inf)
        best_pts, best_nrm, best_pose = cur_pts.copy(), cur_nrm.copy(), cur_pose.copy()
        rejected = np.zeros(n_cfg, dtype=int)
        for it in range(steps + 1):
            soft_min, exact, g = step_fn(
                jnp.asarray(theta),
                base,
                (jnp.asarray(cur_pts), jnp.asarray(cur_nrm)),
                jnp.asarray(cur_nrm),
                const["loads"],
                const["com"],
                const["mu"],
                const["fmax"],
                const["torsion"],
            )
            exact = np.asarray(exact)
            history[it] = exact
            better = exact > best
            best = np.where(better, exact, best)
            best_pts[better], best_nrm[better], best_pose[better] = (
                cur_pts[better],
                cur_nrm[better],
                cur_pose[better],
            )
            if progress:
                print(
                    f"refine step {it:3d}: min margin mean {exact.mean():.4f}, best mean "
                    f"{best.mean():.4f}, "
                    f"soft-min mean {float(jnp.mean(soft_min)):.4f}"
                )
            if it == steps:
                break
            proposal, opt_state = adam(g, opt_state, jnp.asarray(theta))
            proposal = np.array(proposal)
            # Backtracking: a gripper whose proposal is rejected tries half the step, twice.
            ok = np.zeros((n_cfg, n_hands), dtype=bool)
            proj = None
            for _ in range(3):
                todo = ~ok
                centres, axes = _line_np(flat(proposal), base_np)
                ok_try, grasps_try = _project(
                    obj, gripper, centres, axes, flat(approach), flat(todo)
                )
                ok_try = unflat(ok_try) & todo
                proj = grasps_try if proj is None else _merge(proj, grasps_try, flat(ok_try))
                ok |= ok_try
                if ok.all():
                    break
                proposal = np.where(ok[..., None], proposal, 0.5 * (proposal + theta))
            if n_hands == 2:  # the two grippers must stay apart (pose independent)
                new_pose = np.where(ok[..., None, None], unflat(proj.poses), cur_pose)
                new_width = np.where(
                    ok,
                    unflat(proj.widths),
                    np.linalg.norm(cur_pts[:, :, 1] - cur_pts[:, :, 0], axis=-1),
                )
                for i in np.flatnonzero(ok.any(axis=1)):
                    if grippers_collide(
                        gripper, new_pose[i, 0], new_width[i, 0], new_pose[i, 1], new_width[i, 1]
                    ):
                        ok[i] = False
            rejected += (~ok).sum(axis=1)
            theta = np.where(ok[..., None], proposal, theta)
            cur_pts = np.where(ok[..., None, None], unflat(proj.points), cur_pts)
            cur_nrm = np.where(ok[..., None, None], unflat(proj.normals), cur_nrm)
            cur_pose = np.where(ok[..., None, None], unflat(proj.poses), cur_pose)

    changed = np.any(np.abs(best_pts - pts0) > 1e-12, axis=(1, 2, 3))
    refined = [
        Grasps(
            best_pose[:, h],
            best_pts[:, h],
            best_nrm[:, h],
            np.linalg.norm(best_pts[:, h, 1] - best_pts[:, h, 0], axis=-1),
        )
        for h in range(n_hands)
    ]
    if robot is not None and changed.any():
        changed &= _reachable(robot, object_poses, refined, changed)
    refined = [
        Grasps(
            np.where(changed[:, None, None], r.poses, o.poses),
            np.where(changed[:, None, None], r.points, o.points),
            np.where(changed[:, None, None], r.normals, o.normals),
            np.where(changed, r.widths, o.widths),
        )
        for r, o in zip(refined, original)
    ]
    contacts_after = _contact_set(gripper, refined, soft)
    after = configuration_margins(contacts_after, ops, obj, R, **stab_kw)
    margin_before = before.margin.min(axis=0)
    margin_after = after.margin.min(axis=0)
    # Never lower the margin: a configuration whose verified margin dropped (the soft-min and the
    # verification disagree only at solver round-off) is returned as it was.
    worse = margin_after < margin_before
    if worse.any():
        changed &= ~worse
        refined = [
            Grasps(
                np.where(changed[:, None, None], r.poses, o.poses),
                np.where(changed[:, None, None], r.points, o.points),
                np.where(changed[:, None, None], r.normals, o.normals),
                np.where(changed, r.widths, o.widths),
            )
            for r, o in zip(refined, original)
        ]
        contacts_after = _contact_set(gripper, refined, soft)
        op_after = np.where(changed[None], after.margin, before.margin)
    else:
        op_after = after.margin
    return RefinedGrasps(
        grasps=tuple(refined),
        margin_before=margin_before,
        margin_after=op_after.min(axis=0),
        op_margin_before=before.margin,
        op_margin_after=op_after,
        history=history,
        changed=changed,
        rejected=rejected,
        contacts_after=contacts_after,
    )


def _reachable(robot, object_poses, refined, todo):
    """``(n_cfg,)`` bool: every gripper of each configuration in ``todo`` is reachable by its arm
    (hand 0 the left arm, hand 1 the right) at the configuration's object pose."""
    from .kinematics import reachability

    ok = np.zeros(len(todo), dtype=bool)
    arms = ("left", "right")
    for i in np.flatnonzero(todo):
        poses = np.stack([r.poses[i] for r in refined])
        rc = reachability(robot, object_poses[i][None], poses, progress=False)
        ok[i] = all(getattr(rc, f"reachable_{arms[h]}")[0, h] for h in range(len(refined)))
    return ok


# ----------------------------------------------------------------------------------------------
# Intermediate poses for regrasps in the air.


@dataclasses.dataclass(frozen=True, eq=False)
class HoldPoses:
    """Result of :func:`optimize_hold_pose` for ``n`` holds.

    Attributes:
      rotations: ``(n, 3, 3)`` object orientations found (the start where none was found).
      poses: ``(n, 4, 4)`` object poses: the rotation about the centre of mass of the start pose.
      margin_start: ``(n,)`` gravity safety factor at the start.
      margin: ``(n,)`` gravity safety factor at the pose found, from a fresh ``solver`` solve
        (with the joint-torque limits at the new IK solution when a robot was given).
      angle: ``(n,)`` rotation from the start [rad].
      found: ``(n,)`` the pose reaches ``goal`` (verified, and reachable with a robot).
    """

    rotations: np.ndarray
    poses: np.ndarray
    margin_start: np.ndarray
    margin: np.ndarray
    angle: np.ndarray
    found: np.ndarray


def _make_pose_ascent(edges, soft, s_max, mass, use_limits, goal, steps, learning_rate, max_angle):
    """The whole Adam ascent of :func:`optimize_hold_pose` as one compiled ``while_loop``.

    A Python loop over the steps paid a host round trip and a dozen small dispatches per step,
    which on a GPU cost more than the LP itself. Returns ``ascent(R0, points, normals, mu, fmax,
    torsion, H, h) -> (omega_pick (n, 3), margin_pick (n,), margin_start (n,))``, where each
    hold's pick is its first iterate at ``goal``, else its best iterate (the first of equal ones).
    """
    tx = optax.adam(learning_rate)

    def margin(omega, R0, points, normals, mu, fmax, torsion, H, h):
        R = jax.vmap(_rodrigues)(omega) @ R0  # (n, 3, 3)
        force = mass * jnp.einsum("nji,j->ni", R, jnp.asarray(GRAVITY))
        w = jnp.concatenate([force, jnp.zeros_like(force)], axis=-1)
        s = differentiable_safety_factor(
            points,
            normals,
            w,
            mu=mu,
            fmax=fmax,
            edges=edges,
            torsion=torsion if soft else 0.0,
            s_max=s_max,
            limits=(H, h) if use_limits else None,
        )
        return jnp.sum(s), s

    grad = jax.value_and_grad(margin, has_aux=True)

    @jax.jit
    def ascent(R0, *lp):
        n = R0.shape[0]
        omega = jnp.zeros((n, 3), R0.dtype)
        never = jnp.full((n,), -jnp.inf, R0.dtype)
        carry = dict(
            k=0,
            omega=omega,
            opt=tx.init(omega),
            reached=jnp.zeros(n, bool),
            pick=omega,
            pick_margin=never,
            best=omega,
            best_margin=never,
            start=never,
        )

        def running(c):
            return (c["k"] <= steps) & ~jnp.all(c["reached"])

        def step(c):
            (_, s), g = grad(c["omega"], R0, *lp)
            first = ~c["reached"] & (s >= goal)
            better = s > c["best_margin"]
            updates, opt = tx.update(-g, c["opt"])
            omega = optax.apply_updates(c["omega"], updates)
            norm = jnp.linalg.norm(omega, axis=-1, keepdims=True)
            return dict(
                k=c["k"] + 1,
                omega=omega * jnp.minimum(1.0, max_angle / jnp.maximum(norm, 1e-12)),
                opt=opt,
                reached=c["reached"] | first,
                pick=jnp.where(first[:, None], c["omega"], c["pick"]),
                pick_margin=jnp.where(first, s, c["pick_margin"]),
                best=jnp.where(better[:, None], c["omega"], c["best"]),
                best_margin=jnp.where(better, s, c["best_margin"]),
                start=jnp.where(c["k"] == 0, s, c["start"]),
            )

        c = jax.lax.while_loop(running, step, carry)
        return (
            jnp.where(c["reached"][:, None], c["pick"], c["best"]),
            jnp.where(c["reached"], c["pick_margin"], c["best_margin"]),
            c["start"],
        )

    return ascent


_POSE_ASCENTS = {}


def optimize_hold_pose(
    contacts: ContactSet,
    obj: Object,
    start_poses,
    *,
    goal: float = 1.05,
    steps: int = 60,
    learning_rate: float = 0.05,
    max_angle: float = math.pi,
    edges: int = 8,
    s_max: float = 10.0,
    use_limits: bool = False,
    robot=None,
    grasp_poses=None,
    arm: str = "left",
    inactive_limit_rows: int = 0,
) -> HoldPoses:
    """Turn the object so that the holding contacts resist gravity (module docstring).

    Args:
      contacts: ``n`` contact sets in the object frame (e.g. one gripper's,
        ``grasps.single_arm_contact_set``); their ``limits`` are used during the ascent only with
        ``use_limits`` (they belong to the start pose's IK solution).
      obj: the object.
      start_poses: ``(n, 4, 4)`` current object poses in the world (or ``(4, 4)``).
      goal: safety factor to reach (>= 1; a little above 1 leaves room for the verification).
      steps, learning_rate: Adam ascent on the rotation vector [rad].
      max_angle: largest rotation from the start [rad].
      edges, s_max: LP settings.
      robot, grasp_poses, arm: with a ``kinematics.Robot``, ``grasp_poses (n, 4, 4)`` (the holding
        gripper frames in the object frame) must be reachable by ``arm`` at the new pose, and the
        verification uses that arm's joint-torque limits there.
      inactive_limit_rows: without a robot, the verification LP gets this many rows that never
        bind (0 <= 1), so that it reuses the compilation of a check with that many joint-torque
        rows (a planner's single-gripper check: twice the arm's joint count). Decisions do not
        change.

    Returns:
      :class:`HoldPoses`; where ``found`` is False the caller falls back to a sampled search.
    """
    if not isinstance(contacts, ContactSet):
        raise ValueError(f"contacts must be a ContactSet, got {type(contacts).__name__}")
    n = contacts.n_configs
    T0 = np.asarray(start_poses, dtype=float)
    T0 = np.broadcast_to(T0, (n, 4, 4)) if T0.shape == (4, 4) else T0
    if T0.shape != (n, 4, 4) or not np.all(np.isfinite(T0)):
        raise ValueError(f"start_poses must be finite (4, 4) or ({n}, 4, 4), got {T0.shape}")
    if not (np.isfinite(goal) and goal > 0):
        raise ValueError(f"goal must be finite and > 0, got {goal!r}")
    if int(steps) != steps or steps < 1:
        raise ValueError(f"steps must be an integer >= 1, got {steps!r}")
    if (robot is None) != (grasp_poses is None):
        raise ValueError("give both robot and grasp_poses (reachability check) or neither")
    if use_limits and contacts.limits is None:
        raise ValueError("use_limits needs contacts with limits")
    if int(inactive_limit_rows) != inactive_limit_rows or inactive_limit_rows < 0:
        raise ValueError(
            f"inactive_limit_rows must be an integer >= 0, got {inactive_limit_rows!r}"
        )
    soft = contacts.torsion is not None
    R0 = T0[:, :3, :3]
    key = (
        int(edges),
        soft,
        float(s_max),
        float(obj.mass),
        bool(use_limits),
        float(goal),
        int(steps),
        float(learning_rate),
        float(max_angle),
    )
    if key not in _POSE_ASCENTS:
        _POSE_ASCENTS[key] = _make_pose_ascent(*key)
    K = edges + (2 if soft else 0)
    H, h = contacts.limits if use_limits else (np.zeros((n, 0, 2 * K)), np.zeros((n, 0)))
    # a few holds: one LP each per step, latency-bound on an accelerator (see host_device_for)
    with jax.enable_x64(True), jax.default_device(solver.host_device_for(n)):
        args = [
            jnp.asarray(a)
            for a in (
                R0,
                contacts.points - obj.com,
                contacts.normals,
                contacts.mu,
                contacts.fmax,
                contacts.torsion if soft else np.zeros_like(contacts.mu),
                H,
                h,
            )
        ]
        omega_best, margin_pick, margin_start = (np.asarray(x) for x in _POSE_ASCENTS[key](*args))
    angle = np.linalg.norm(omega_best, axis=-1)
    with jax.enable_x64(True):
        rot = np.asarray(jax.vmap(_rodrigues)(jnp.asarray(omega_best))) @ R0
    centre = np.einsum("nij,j->ni", R0, obj.com) + T0[:, :3, 3]
    poses = np.zeros((n, 4, 4))
    poses[:, :3, :3] = rot
    poses[:, :3, 3] = centre - np.einsum("nij,j->ni", rot, obj.com)
    poses[:, 3, 3] = 1.0

    # fresh verification (and reachability + joint limits at the new pose with a robot)
    limits = None
    reachable = np.ones(n, dtype=bool)
    if robot is not None:
        limits, reachable = _limits_at(
            robot, poses, np.asarray(grasp_poses, dtype=float), contacts, arm, edges, soft
        )
    elif inactive_limit_rows:
        rows = int(inactive_limit_rows)
        limits = (np.zeros((n, rows, contacts.points.shape[1] * K)), np.ones((n, rows)))
    s_new = np.asarray(
        solver.certified_safety_factor(
            contacts.points - obj.com,
            contacts.normals,
            gravity_wrench(obj.mass, rot),
            mu=contacts.mu,
            fmax=contacts.fmax,
            edges=edges,
            torsion=contacts.torsion,
            s_max=s_max,
            limits=limits,
        )
    )
    found = (s_new >= 1.0) & reachable & (margin_pick >= goal)
    return HoldPoses(
        rotations=rot,
        poses=poses,
        margin_start=margin_start,
        margin=s_new,
        angle=angle,
        found=found,
    )


def _limits_at(robot, poses, grasp_poses, contacts, arm, edges, soft):
    """Joint-torque limits ``(H (n, 2 n_dof, C*K), h)`` of ``arm`` holding ``grasp_poses`` at
    object ``poses``, from a fresh IK, and ``reachable (n,)``. An unreachable hold has a zero
    Jacobian, so its rows do not bind; it is marked not found through ``reachable``."""
    from .grasps import joint_torque_map
    from .kinematics import reachability

    n = len(poses)
    H_all, h_all, ok = [], [], np.zeros(n, dtype=bool)
    for i in range(n):
        rc = reachability(robot, poses[i][None], grasp_poses[i][None], progress=False)
        ok[i] = bool(getattr(rc, f"reachable_{arm}")[0, 0])
        g = Grasps(
            grasp_poses[i][None],
            contacts.points[i][None],
            contacts.normals[i][None],
            np.linalg.norm(contacts.points[i, 1] - contacts.points[i, 0])[None],
        )
        gripper = _GripperView(contacts, i)
        A = joint_torque_map(
            gripper, g, rc, np.zeros(1, int), np.zeros(1, int), arm, edges=edges, soft=soft
        )[0]
        tau = getattr(rc, f"tau_max_{arm}")
        H_all.append(np.concatenate([A, -A], axis=0))
        h_all.append(np.concatenate([tau, tau]))
    return (np.stack(H_all), np.stack(h_all)), ok


class _GripperView:
    """The two fields of ``Gripper`` that ``joint_torque_map`` reads, from a contact set."""

    def __init__(self, contacts, i):
        self.mu = float(contacts.mu[i, 0])
        self._torsion = None if contacts.torsion is None else float(contacts.torsion[i, 0])

    def torsion(self):
        return self._torsion
