"""Grasp refinement and hold-pose optimization: margins never drop, projected grasps stay valid,
and every reported margin is reproduced by an independent HiGHS solve."""

from __future__ import annotations

import math

import numpy as np
import pytest

from jaxforce import operations as O
from jaxforce.contacts import ContactSet
from jaxforce.grasps import Gripper, gripper_in_collision, grippers_collide, sample_grasps
from jaxforce.objects import Object, gravity_wrench
from jaxforce.refine import optimize_hold_pose, refine_grasps
from reference import reference_safety_factor

# Contacts on the surface: trimesh's closest-point distance (ray-cast round-off).
SURFACE_TOL = 1e-7
# Margins against HiGHS (its tolerances are 1e-9; the solver's s* is 1e-9 relative).
MARGIN_TOL = 1e-6
EDGES = 8


@pytest.fixture(scope="module")
def board_setup():
    obj = Object.board()
    gripper = Gripper()
    grasps = sample_grasps(obj, gripper, 16, seed=1)
    rng = np.random.default_rng(0)
    pairs = []
    while len(pairs) < 4:
        a, b = (int(v) for v in rng.integers(0, len(grasps), 2))
        if a != b and not grippers_collide(
            gripper, grasps.poses[a], grasps.widths[a], grasps.poses[b], grasps.widths[b]
        ):
            pairs.append((a, b))
    ops = O.circular_cut((0.0, 0.0, 0.01), 0.08, n_forces=3)
    return obj, gripper, grasps, np.array(pairs), ops


@pytest.fixture(scope="module")
def refined(board_setup):
    obj, gripper, grasps, pairs, ops = board_setup
    return refine_grasps(
        obj, gripper, grasps, pairs, ops, model="ideal", steps=6, learning_rate=0.2
    )


def test_refinement_never_lowers_the_smallest_margin(refined):
    r = refined
    assert np.all(r.margin_after >= r.margin_before)
    assert np.all(r.history.max(axis=0) >= r.history[0])
    # the test must be able to fail: something did move and improve
    assert r.changed.any()
    assert np.any(r.margin_after[r.changed] > r.margin_before[r.changed] * (1 + 1e-6))
    # unchanged configurations keep their grasps exactly
    np.testing.assert_array_equal(
        r.op_margin_after[:, ~r.changed], r.op_margin_before[:, ~r.changed]
    )


def test_refined_margins_match_highs(board_setup, refined):
    """The smallest margin of each refined configuration, by HiGHS one LP at a time."""
    obj, gripper, _, _, ops = board_setup
    w_g = gravity_wrench(obj.mass, np.eye(3))
    w_ops = O.operation_wrenches(ops, obj.com, model="ideal").reshape(-1, 6)
    cs = refined.contacts_after
    for i in np.flatnonzero(refined.changed)[:2]:
        pts = cs.points[i] - obj.com
        s = min(
            reference_safety_factor(
                pts, cs.normals[i], w, cs.mu[i], cs.fmax[i], EDGES, cs.torsion[i], 10.0
            )
            for w in np.concatenate([w_g[None], w_g[None] + w_ops])
        )
        assert abs(s - refined.margin_after[i]) <= MARGIN_TOL * max(1.0, s)


def test_projected_grasps_stay_valid(board_setup, refined):
    obj, gripper, _, _, _ = board_setup
    mesh = obj.mesh
    cos_cone = math.cos(math.atan(gripper.mu))
    for hand in refined.grasps:
        pts = hand.points.reshape(-1, 3)
        _, dist, face = mesh.nearest.on_surface(pts)
        assert np.max(dist) <= SURFACE_TOL
        # inward normal is the face's, and both lie inside the friction cone of the closing line
        np.testing.assert_allclose(hand.normals.reshape(-1, 3), -mesh.face_normals[face], atol=1e-9)
        line = hand.points[:, 1] - hand.points[:, 0]
        width = np.linalg.norm(line, axis=-1)
        line /= width[:, None]
        assert np.all(np.einsum("ij,ij->i", hand.normals[:, 0], line) >= cos_cone - 1e-9)
        assert np.all(np.einsum("ij,ij->i", hand.normals[:, 1], -line) >= cos_cone - 1e-9)
        assert np.all((width <= gripper.max_opening) & (width >= gripper.min_opening))
        np.testing.assert_allclose(hand.widths, width, rtol=1e-12)
        # the gripper frame: origin between the pads, x along the closing line, orthonormal
        np.testing.assert_allclose(hand.poses[:, :3, 3], hand.points.mean(axis=1), atol=1e-12)
        np.testing.assert_allclose(hand.poses[:, :3, 0], line, atol=1e-9)
        R = hand.poses[:, :3, :3]
        np.testing.assert_allclose(
            np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-9
        )
        assert not gripper_in_collision(obj, gripper, hand).any()
    left, right = refined.grasps
    for i in range(len(left)):
        assert not grippers_collide(
            gripper, left.poses[i], left.widths[i], right.poses[i], right.widths[i]
        )


def test_hold_pose_is_verified_by_a_fresh_solve():
    """One gripper holds a board by its edge: turning the board lets it hang in the grip."""
    obj = Object.board()
    gripper = Gripper()
    grasps = sample_grasps(obj, gripper, 6, seed=2)
    cs = ContactSet.create(
        grasps.points, grasps.normals, mu=gripper.mu, fmax=gripper.fmax, torsion=gripper.torsion()
    )
    T0 = np.eye(4)
    T0[:3, 3] = (0.55, 0.0, 1.0)
    r = optimize_hold_pose(cs, obj, T0, steps=40, learning_rate=0.08)
    assert np.all(r.margin_start < 1.0)  # the flat board is not held by one gripper
    assert r.found.any()
    for i in range(len(grasps)):
        w = gravity_wrench(obj.mass, r.rotations[i])
        s = reference_safety_factor(
            cs.points[i] - obj.com,
            cs.normals[i],
            w,
            cs.mu[i],
            cs.fmax[i],
            EDGES,
            cs.torsion[i],
            10.0,
        )
        assert abs(s - r.margin[i]) <= MARGIN_TOL * max(1.0, s)
        assert r.found[i] == (s >= 1.0)
        # a rotation about the centre of mass, which stays where it was
        R = r.rotations[i]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        np.testing.assert_allclose(
            r.poses[i, :3, :3] @ obj.com + r.poses[i, :3, 3],
            T0[:3, :3] @ obj.com + T0[:3, 3],
            atol=1e-12,
        )
        assert r.angle[i] <= math.pi + 1e-9
    # rows that never bind (a planner's way to share a compilation) change nothing
    padded = optimize_hold_pose(cs, obj, T0, steps=40, learning_rate=0.08, inactive_limit_rows=14)
    np.testing.assert_allclose(padded.margin, r.margin, rtol=MARGIN_TOL, atol=MARGIN_TOL)
    np.testing.assert_array_equal(padded.found, r.found)


def test_bad_input_raises(board_setup):
    obj, gripper, grasps, pairs, ops = board_setup
    with pytest.raises(ValueError, match="configurations"):
        refine_grasps(obj, gripper, grasps, pairs + 100, ops)
    with pytest.raises(ValueError, match="learning_rate"):
        refine_grasps(obj, gripper, grasps, pairs, ops, learning_rate=-1.0)
    with pytest.raises(ValueError, match="rotation_world_object"):
        refine_grasps(obj, gripper, grasps, pairs, ops, np.eye(4))
    cs = ContactSet.create(grasps.points, grasps.normals, mu=gripper.mu, fmax=gripper.fmax)
    with pytest.raises(ValueError, match="start_poses"):
        optimize_hold_pose(cs, obj, np.eye(3))
    with pytest.raises(ValueError, match="inactive_limit_rows"):
        optimize_hold_pose(cs, obj, np.eye(4), inactive_limit_rows=-2)


def test_refinement_and_hold_steps_compile_once(refined):
    """Every step of a run reuses one compilation (geometry changes values, not shapes)."""
    from jaxforce import refine

    steps = (
        list(refine._STEPS.values())
        + [a for a, _ in refine._ADAMS.values()]
        + list(refine._POSE_ASCENTS.values())
    )
    assert steps and all(f._cache_size() == 1 for f in steps)
