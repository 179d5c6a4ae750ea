"""Forceful operations (cutting, drilling, puncturing) and their idealized and conic force models.

An operation acts at a point of the object surface with a nominal tool force (and, for
drilling, a torque about the tool axis). Everything here is in the object frame: the person
works relative to the object, so only gravity changes with the object's pose.

Physical assumptions (documented defaults, see README "Physical assumptions"):
  * cutting: a hand saw / knife stroke, 20 N along the cut plus 10 N pressing into the surface,
    deviating up to 30 deg;
  * drilling: a hand drill, 40 N thrust along the axis plus 0.5 N m about it, deviating up to
    20 deg (the torque follows the deviated axis);
  * puncturing: an awl, 30 N thrust along the tool, deviating up to 10 deg.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, Sequence

import numpy as np
import trimesh

__all__ = [
    "CATEGORIES",
    "DEFAULT_HALF_ANGLE",
    "Operations",
    "circular_cut",
    "cutting",
    "drilling",
    "line_cut",
    "operation_wrenches",
    "operations_on_face",
    "primitive_forces",
    "puncturing",
]

Kind = Literal["cut", "drill", "puncture"]
CATEGORIES: tuple[str, ...] = ("cut", "drill", "puncture")
DEFAULT_HALF_ANGLE = {
    "cut": np.deg2rad(30.0),
    "drill": np.deg2rad(20.0),
    "puncture": np.deg2rad(10.0),
}
DEFAULT_CUT_FORCE, DEFAULT_PRESS_FORCE = 20.0, 10.0
DEFAULT_DRILL_THRUST, DEFAULT_DRILL_TORQUE = 40.0, 0.5
DEFAULT_PUNCTURE_THRUST = 30.0


@dataclasses.dataclass(frozen=True, eq=False)
class Operations:
    """A sequence of ``n_ops`` forceful operations, in task order.

    Attributes:
      kinds: ``n_ops`` category names (``"cut"``, ``"drill"``, ``"puncture"``).
      points: ``(n_ops, 3)`` points of application in the object frame [m].
      forces: ``(n_ops, 3)`` nominal tool forces on the object [N].
      torques: ``(n_ops,)`` torque about the nominal force direction [N m] (drilling), else 0.
      half_angles: ``(n_ops,)`` cone half-angles of the conic model [rad].
    """

    kinds: tuple[str, ...]
    points: np.ndarray
    forces: np.ndarray
    torques: np.ndarray
    half_angles: np.ndarray

    def __post_init__(self):
        n = len(self.kinds)
        for k in self.kinds:
            if k not in CATEGORIES:
                raise ValueError(f"unknown operation kind {k!r}; expected one of {CATEGORIES}")
        for name, shape in (
            ("points", (n, 3)),
            ("forces", (n, 3)),
            ("torques", (n,)),
            ("half_angles", (n,)),
        ):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != shape:
                raise ValueError(f"operations {name} must have shape {shape}, got {value.shape}")
            if not np.all(np.isfinite(value)):
                bad = np.unique(np.argwhere(~np.isfinite(value))[:, 0])
                raise ValueError(
                    f"operations {name} contain NaN or inf at operations {bad.tolist()}"
                )
            object.__setattr__(self, name, value)
        if n == 0:
            raise ValueError("a task needs at least one operation")
        magnitude = np.linalg.norm(self.forces, axis=-1)
        if np.any(magnitude <= 0):
            raise ValueError(
                f"operations {np.flatnonzero(magnitude <= 0).tolist()} have zero force"
            )
        if np.any(self.half_angles < 0) or np.any(self.half_angles >= np.pi / 2):
            raise ValueError("cone half-angles must lie in [0, pi/2)")

    def __len__(self):
        return len(self.kinds)

    def __getitem__(self, index) -> "Operations":
        index = np.atleast_1d(np.arange(len(self))[index])
        return Operations(
            tuple(self.kinds[i] for i in index),
            self.points[index],
            self.forces[index],
            self.torques[index],
            self.half_angles[index],
        )

    @staticmethod
    def concatenate(parts: Sequence["Operations"]) -> "Operations":
        return Operations(
            tuple(k for p in parts for k in p.kinds),
            np.concatenate([p.points for p in parts]),
            np.concatenate([p.forces for p in parts]),
            np.concatenate([p.torques for p in parts]),
            np.concatenate([p.half_angles for p in parts]),
        )


def _unit(v, name):
    v = np.asarray(v, dtype=float)
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(~np.isfinite(v)) or np.any(norm < 1e-12):
        raise ValueError(f"{name} must be finite non-zero vectors")
    return v / norm


def _batch(points, *vectors):
    points = np.atleast_2d(np.asarray(points, dtype=float))
    return (points,) + tuple(np.broadcast_to(np.atleast_2d(v), points.shape) for v in vectors)


def cutting(
    points,
    cut_directions,
    press_directions,
    *,
    cut_force=DEFAULT_CUT_FORCE,
    press_force=DEFAULT_PRESS_FORCE,
    half_angle=DEFAULT_HALF_ANGLE["cut"],
) -> Operations:
    """Cutting: ``cut_force`` along the cut direction plus ``press_force`` into the surface.

    Args:
      points: ``(n, 3)`` points on the cut path.
      cut_directions: ``(n, 3)`` or ``(3,)`` directions of the tool's motion along the path.
      press_directions: ``(n, 3)`` or ``(3,)`` directions into the object (inward normal).
    """
    points, cut, press = _batch(points, cut_directions, press_directions)
    force = cut_force * _unit(cut, "cut_directions") + press_force * _unit(
        press, "press_directions"
    )
    n = len(points)
    return Operations(("cut",) * n, points, force, np.zeros(n), np.full(n, half_angle))


def drilling(
    points,
    axes,
    *,
    thrust=DEFAULT_DRILL_THRUST,
    torque=DEFAULT_DRILL_TORQUE,
    half_angle=DEFAULT_HALF_ANGLE["drill"],
) -> Operations:
    """Drilling: ``thrust`` along the drill axis (into the object) and ``torque`` about it."""
    points, axes = _batch(points, axes)
    n = len(points)
    return Operations(
        ("drill",) * n,
        points,
        thrust * _unit(axes, "axes"),
        np.full(n, float(torque)),
        np.full(n, half_angle),
    )


def puncturing(
    points, axes, *, thrust=DEFAULT_PUNCTURE_THRUST, half_angle=DEFAULT_HALF_ANGLE["puncture"]
) -> Operations:
    """Puncturing: ``thrust`` along the tool axis (into the object)."""
    points, axes = _batch(points, axes)
    n = len(points)
    return Operations(
        ("puncture",) * n, points, thrust * _unit(axes, "axes"), np.zeros(n), np.full(n, half_angle)
    )


def circular_cut(
    center, radius, *, normal=(0.0, 0.0, 1.0), n_forces=20, clockwise=False, **cutting_kwargs
) -> Operations:
    """``n_forces`` cutting forces evenly along a circle on a face.

    Args:
      center: ``(3,)`` circle centre on the face [m].
      radius: circle radius [m].
      normal: ``(3,)`` outward normal of the face; the tool presses along ``-normal``.
    """
    from .contacts import tangent_basis

    if not radius > 0:
        raise ValueError(f"circle radius must be > 0, got {radius!r}")
    normal = _unit(normal, "normal")
    u, v = (np.asarray(t) for t in tangent_basis(normal))
    phi = 2 * np.pi * np.arange(n_forces) / n_forces * (-1 if clockwise else 1)
    radial = np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v
    tangent = -np.sin(phi)[:, None] * u + np.cos(phi)[:, None] * v
    if clockwise:
        tangent = -tangent
    points = np.asarray(center, dtype=float) + radius * radial
    return cutting(points, tangent, -normal, **cutting_kwargs)


def line_cut(start, end, *, normal=(0.0, 0.0, 1.0), n_forces=10, **cutting_kwargs) -> Operations:
    """``n_forces`` cutting forces evenly along a straight cut from ``start`` to ``end``."""
    start, end = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
    direction = _unit(end - start, "end - start")
    points = start + np.linspace(0.0, 1.0, n_forces)[:, None] * (end - start)
    return cutting(points, direction, -_unit(normal, "normal"), **cutting_kwargs)


def operations_on_face(
    mesh: trimesh.Trimesh,
    kind: Kind,
    n: int,
    *,
    face_normal=(0.0, 0.0, 1.0),
    margin=0.02,
    seed=0,
    **kwargs,
) -> Operations:
    """``n`` operations of one kind spread evenly over the mesh faces whose outward normal is
    ``face_normal``, keeping ``margin`` metres from the face's edge.

    The tool acts along ``-face_normal`` (into the object); cuts run along a direction drawn
    with ``seed`` in the face plane.
    """
    face_normal = _unit(face_normal, "face_normal")
    faces = np.flatnonzero(mesh.face_normals @ face_normal > 0.99)
    if len(faces) == 0:
        raise ValueError(f"mesh has no face with outward normal {face_normal.tolist()}")
    face_mesh = mesh.submesh([faces], append=True)
    rng = np.random.default_rng(seed)
    # Farthest-point selection over a dense sample gives even coverage deterministically.
    dense, _ = trimesh.sample.sample_surface(face_mesh, max(200 * n, 2000), seed=seed)
    edge_distance = _distance_to_boundary(face_mesh, dense)
    dense = dense[edge_distance >= margin]
    if len(dense) < n:
        raise ValueError(
            f"face with normal {face_normal.tolist()} is too small for margin {margin} m"
        )
    chosen = [int(rng.integers(len(dense)))]
    distance = np.linalg.norm(dense - dense[chosen[0]], axis=1)
    for _ in range(n - 1):
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.linalg.norm(dense - dense[chosen[-1]], axis=1))
    points = dense[chosen]
    axes = -face_normal
    if kind == "cut":
        from .contacts import tangent_basis

        u, v = (np.asarray(t) for t in tangent_basis(face_normal))
        phi = rng.uniform(0, 2 * np.pi, n)
        directions = np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v
        return cutting(points, directions, axes, **kwargs)
    if kind == "drill":
        return drilling(points, axes, **kwargs)
    if kind == "puncture":
        return puncturing(points, axes, **kwargs)
    raise ValueError(f"unknown operation kind {kind!r}; expected one of {CATEGORIES}")


def _distance_to_boundary(face_mesh, points):
    """Distance of points on a planar face patch to the patch's outline."""
    outline = face_mesh.outline()
    segments = np.concatenate(
        [
            outline.vertices[e.points[[i, i + 1]]][None]
            for e in outline.entities
            for i in range(len(e.points) - 1)
        ]
    )
    a, b = segments[:, 0], segments[:, 1]
    ab = b - a
    t = np.clip(
        np.einsum("pij,ij->pi", points[:, None] - a, ab) / np.einsum("ij,ij->i", ab, ab), 0, 1
    )
    closest = a + t[..., None] * ab
    return np.linalg.norm(points[:, None] - closest, axis=-1).min(axis=1)


def primitive_forces(forces, half_angles, n_primitives: int):
    """Primitive forces on each operation's cone.

    ``f_k = F (cos(theta) d + sin(theta) (cos(phi_k) t1(d) + sin(phi_k) t2(d)))``,
    ``phi_k = 2 pi k / nF``, with ``d = f / |f|`` and the tangent-basis rule (the README's model
    section).

    Args:
      forces: ``(n_ops, 3)`` nominal forces.
      half_angles: ``(n_ops,)`` cone half-angles [rad].

    Returns:
      ``(n_ops, n_primitives, 3)``.
    """
    from .contacts import tangent_basis

    magnitude = np.linalg.norm(forces, axis=-1)
    d = forces / magnitude[:, None]
    t1, t2 = (np.asarray(t) for t in tangent_basis(d))
    phi = 2 * np.pi * np.arange(n_primitives) / n_primitives
    theta = np.asarray(half_angles)[:, None, None]
    around = np.cos(phi)[None, :, None] * t1[:, None] + np.sin(phi)[None, :, None] * t2[:, None]
    return magnitude[:, None, None] * (np.cos(theta) * d[:, None] + np.sin(theta) * around)


def operation_wrenches(
    ops: Operations, com, *, model: Literal["ideal", "conic"] = "conic", n_primitives: int = 4
):
    """The operation wrenches of a force model, about the centre of mass, in the object frame.

    Args:
      ops: the operations.
      com: ``(3,)`` centre of mass (the wrench reference point).
      model: ``"ideal"`` (the nominal force only) or ``"conic"`` (the nominal force and
        ``n_primitives`` primitive forces on the cone).

    Returns:
      ``(n_ops, n_forces, 6)``, ``n_forces = 1`` (ideal) or ``1 + n_primitives`` (conic); index 0
      is the nominal force. A drilling torque acts about its (deviated) force direction.
    """
    if model == "ideal":
        forces = ops.forces[:, None]
    elif model == "conic":
        if n_primitives < 3:
            raise ValueError(
                f"the conic model needs n_primitives >= 3 to span a cone, got {n_primitives}"
            )
        forces = np.concatenate(
            [ops.forces[:, None], primitive_forces(ops.forces, ops.half_angles, n_primitives)], 1
        )
    else:
        raise ValueError(f"unknown force model {model!r}; expected 'ideal' or 'conic'")
    arm = ops.points - np.asarray(com, dtype=float)
    axis = forces / np.linalg.norm(forces, axis=-1, keepdims=True)
    torque = np.cross(arm[:, None], forces) + ops.torques[:, None, None] * axis
    return np.concatenate([forces, torque], axis=-1)
