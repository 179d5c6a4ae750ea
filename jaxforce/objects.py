"""Rigid objects: a watertight mesh, its mass and centre of mass, and gravity at a pose.

Meshes from files or from the caller are repaired where that is safe (:func:`repair_mesh`: seam
duplicates merged, winding and normals made consistent, triangle and quad holes filled), with a
:class:`MeshRepairWarning` saying what was done; a mesh that stays open is rejected with a hint.
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import numpy as np
import trimesh

__all__ = ["GRAVITY", "MeshRepairWarning", "Object", "gravity_wrench", "make_pose", "repair_mesh",
           "rotation_matrix"]

GRAVITY = np.array([0.0, 0.0, -9.81])  # world frame, m/s^2

# Density of a dry softwood/plywood board, kg/m^3 (the default task's material).
WOOD_DENSITY = 600.0


@dataclasses.dataclass(frozen=True, eq=False)
class Object:
    """A rigid object in its own frame.

    Attributes:
      mesh: watertight ``trimesh.Trimesh`` in the object frame [m].
      mass: mass [kg].
      com: ``(3,)`` centre of mass in the object frame [m].
      name: label used in plans and figures.
    """

    mesh: trimesh.Trimesh
    mass: float
    com: np.ndarray
    name: str = "object"

    def __post_init__(self):
        _check_mesh(self.mesh, self.name)
        _positive(self.mass, f"object {self.name!r}: mass", "kg")
        com = np.asarray(self.com, dtype=float)
        if com.shape != (3,) or not np.all(np.isfinite(com)):
            raise ValueError(f"object {self.name!r}: com must be a finite (3,) vector in m, "
                             f"got {self.com!r}")
        object.__setattr__(self, "com", com)

    @staticmethod
    def from_mesh(mesh, *, mass=None, density=None, com=None, name="object") -> "Object":
        """An object from a ``trimesh.Trimesh``; give ``mass`` or ``density`` (kg/m^3), not both.

        The centre of mass defaults to that of a uniform solid. A mesh that is not watertight or
        not consistently wound is repaired on a copy (:func:`repair_mesh`, with a
        :class:`MeshRepairWarning`).
        """
        repairable = (isinstance(mesh, trimesh.Trimesh) and len(mesh.faces)
                      and np.all(np.isfinite(mesh.vertices)))  # NaN is rejected, not "repaired"
        if repairable and not _is_sound(mesh):
            mesh, actions = repair_mesh(mesh)
            if actions and _is_sound(mesh):  # an unrepaired mesh is rejected below instead
                warnings.warn(f"mesh of {name!r} repaired: {'; '.join(actions)}",
                              MeshRepairWarning, stacklevel=2)
        _check_mesh(mesh, name)
        if (mass is None) == (density is None):
            raise ValueError(f"object {name!r}: give exactly one of mass or density")
        if density is not None:
            _positive(density, f"object {name!r}: density", "kg/m^3")
            mass = float(density) * float(mesh.volume)
        _positive(mass, f"object {name!r}: mass", "kg")
        com = mesh.center_mass if com is None else com
        return Object(mesh=mesh, mass=float(mass), com=np.asarray(com, dtype=float), name=name)

    @staticmethod
    def from_file(path, *, mass=None, density=None, scale=1.0, com=None, name=None) -> "Object":
        """Load a mesh file (STL, OBJ, PLY, ...) through trimesh; ``scale`` converts to metres."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"mesh file {str(path)!r} does not exist")
        try:
            mesh = trimesh.load(path, force="mesh", process=True)
        except Exception as e:  # noqa: BLE001 - trimesh raises many kinds for a bad file
            raise ValueError(f"mesh file {str(path)!r} cannot be read: {type(e).__name__}: {e}"
                             ) from None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError(f"mesh file {str(path)!r} holds no triangles")
        _positive(scale, f"mesh file {str(path)!r}: scale", "")
        if scale != 1.0:
            mesh.apply_scale(scale)
        return Object.from_mesh(mesh, mass=mass, density=density, com=com, name=name or path.stem)

    @staticmethod
    def box(extents, *, mass=None, density=None, name="box") -> "Object":
        """A box centred on the origin with side lengths ``extents (3,)`` [m]."""
        try:
            extents = np.asarray(extents, dtype=float)
        except (TypeError, ValueError):
            extents = np.zeros(0)
        if extents.shape != (3,) or not np.all(np.isfinite(extents)) or np.any(extents <= 0):
            raise ValueError(f"box {name!r}: extents must be three positive lengths in m, "
                             f"got {extents!r}")
        mesh = trimesh.creation.box(extents)
        return Object.from_mesh(mesh, mass=mass, density=density, name=name)

    @staticmethod
    def cylinder(radius, height, *, mass=None, density=None, sections=48,
                 name="cylinder") -> "Object":
        """A cylinder centred on the origin, axis along z; ``radius``, ``height`` in m."""
        _positive(radius, f"cylinder {name!r}: radius", "m")
        _positive(height, f"cylinder {name!r}: height", "m")
        mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
        return Object.from_mesh(mesh, mass=mass, density=density, name=name)

    @staticmethod
    def board(extents=(0.40, 0.30, 0.02), *, density=WOOD_DENSITY, name="board") -> "Object":
        """The default task's wooden board: 40 x 30 x 2 cm of wood (about 1.4 kg)."""
        return Object.box(extents, density=density, name=name)


def _positive(value, what, unit):
    ok = isinstance(value, (int, float, np.number)) and not isinstance(value, bool)
    if not (ok and np.isfinite(value) and value > 0):
        raise ValueError(f"{what} must be finite and > 0{' ' + unit if unit else ''}, "
                         f"got {value!r}")


class MeshRepairWarning(UserWarning):
    """A mesh was repaired on loading; the message says what was done."""


_HINT = ("use its convex hull (trimesh: mesh.convex_hull) or repair it in a mesh tool "
         "(MeshLab, Blender's 3D-Print toolbox, PyMeshFix)")


def _is_sound(mesh) -> bool:
    return mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0


def repair_mesh(mesh: trimesh.Trimesh):
    """Repair a copy of ``mesh`` where that is safe; return ``(mesh, actions)``.

    In order: duplicate vertices merged (also those split only by texture coordinates or
    normals, as at a textured model's seams), degenerate and duplicate faces dropped, triangle
    and quad holes filled, face winding made consistent, inverted normals flipped outward.
    ``actions`` lists what changed, in words (empty: nothing did). The result may still be open
    (a larger hole): :class:`Object` then rejects it with a hint.
    """
    mesh = mesh.copy()
    actions = []
    n_vertices, n_faces = len(mesh.vertices), len(mesh.faces)
    mesh.remove_unreferenced_vertices()
    n_vertices = len(mesh.vertices)
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    if len(mesh.vertices) < n_vertices:
        actions.append(f"merged {n_vertices - len(mesh.vertices)} duplicate vertices")
    mesh.update_faces(mesh.nondegenerate_faces() & mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) < n_faces:
        actions.append(f"dropped {n_faces - len(mesh.faces)} degenerate or duplicate faces")
    if not mesh.is_watertight:
        before = len(mesh.faces)
        trimesh.repair.fill_holes(mesh)
        if len(mesh.faces) > before:
            actions.append(f"filled small holes with {len(mesh.faces) - before} faces")
    if not mesh.is_winding_consistent:
        trimesh.repair.fix_winding(mesh)
        actions.append("made the face winding consistent")
    if mesh.is_watertight and mesh.volume < 0:
        trimesh.repair.fix_inversion(mesh)
        actions.append("turned inverted normals outward")
    return mesh, actions


def _check_mesh(mesh, name):
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"object {name!r}: expected a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0:
        raise ValueError(f"object {name!r}: mesh has no faces")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError(f"object {name!r}: mesh vertices contain NaN or inf")
    if not mesh.is_watertight:
        n_open = len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1))
        raise ValueError(f"object {name!r}: mesh is not watertight ({n_open} open edges, holes "
                         f"larger than a quad are not filled automatically); {_HINT}")
    if not mesh.is_winding_consistent:
        raise ValueError(f"object {name!r}: mesh faces are not consistently wound; {_HINT}")
    if not mesh.volume > 1e-12:
        raise ValueError(f"object {name!r}: mesh encloses zero or negative volume "
                         f"({mesh.volume:.3g} m^3); {_HINT}")


def rotation_matrix(axis, angle):
    """Rotation matrix ``(3, 3)`` of ``angle`` radians about ``axis (3,)``."""
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    return trimesh.transformations.rotation_matrix(angle, axis)[:3, :3]


def make_pose(rotation=None, translation=None):
    """A 4x4 homogeneous transform from a rotation ``(3, 3)`` and a translation ``(3,)``."""
    pose = np.eye(4)
    if rotation is not None:
        pose[:3, :3] = rotation
    if translation is not None:
        pose[:3, 3] = translation
    return pose


def gravity_wrench(mass, rotation_world_object):
    """Gravity on the object as a wrench about its centre of mass, in the object frame.

    ``w_g = [m R_WO^T g_W; 0]``.

    Args:
      mass: object mass [kg].
      rotation_world_object: ``(..., 3, 3)`` orientation(s) of the object in the world.

    Returns:
      ``(..., 6)`` wrenches.
    """
    R = np.asarray(rotation_world_object, dtype=float)
    force = mass * np.einsum("...ji,j->...i", R, GRAVITY)
    return np.concatenate([force, np.zeros_like(force)], axis=-1)
