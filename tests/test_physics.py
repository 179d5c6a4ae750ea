"""Physics validation in MuJoCo's C backend, against closed-form statics and a HiGHS LP reference.

MJX runs once, in the fast mode (float32; its compilation takes ~10 s on two CPU cores), against
the careful C mode; experiments/bench_physics.py compares the modes on thousands of cases.
"""

import numpy as np
import pytest
import trimesh
from scipy.optimize import linprog

from jaxforce import physics
from jaxforce.contacts import contact_generators
from jaxforce.objects import GRAVITY, Object, make_pose, rotation_matrix

# A decision is only asked of physics away from the LP boundary: the LP's inscribed pyramid and
# linear torsion coupling sit inside MuJoCo's elliptic cone by up to ~1.4x for combined loads.
CLEAR_MARGIN = 0.3

BOX = Object.box((0.10, 0.06, 0.04), mass=0.5)
POSE = make_pose(translation=[0.0, 0.0, 0.5])
# One gripper closing along x through the box centre.
POINTS = np.array([[-0.05, 0.0, 0.0], [0.05, 0.0, 0.0]])
NORMALS = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
PARAMS = physics.SimParams(mu=0.5, fmax=70.0, pad_radius=0.01)


def highs_safety_factor(points, normals, wrench, *, mu, fmax, gamma, edges=8, s_max=10.0):
    """The safety-factor LP (README's model section) by HiGHS, independent of jaxforce.solver."""
    G = np.asarray(contact_generators(points, normals, mu, edges=edges, torsion=gamma))
    C, K, _ = G.shape
    n = C * K + 1
    cost = np.zeros(n)
    cost[-1] = -1.0
    A_eq = np.hstack([G.reshape(C * K, 6).T, wrench[:, None]])
    A_ub = np.zeros((C, n))
    for c in range(C):
        A_ub[c, c * K : (c + 1) * K] = 1.0
    res = linprog(
        cost,
        A_ub=A_ub,
        b_ub=np.full(C, fmax),
        A_eq=A_eq,
        b_eq=np.zeros(6),
        bounds=[(0, None)] * (C * K) + [(0, s_max)],
        method="highs",
    )
    assert res.status == 0
    return res.x[-1]


def run(wrenches, params=PARAMS, points=POINTS, obj=BOX, pose=POSE):
    wrenches = np.atleast_2d(np.asarray(wrenches, float))
    pts = np.broadcast_to(points, (len(wrenches),) + np.shape(points))
    return physics.validate_contacts(obj, pose, pts, wrenches, params=params, backend="c")


def test_ample_squeeze_holds_under_gravity():
    result = run(np.zeros(6))
    assert result.held[0]
    assert result.status[0] == 0
    assert result.slip_translation[0] < 1e-3 and result.slip_rotation[0] < np.deg2rad(0.5)
    assert result.settle_slip[0] < 1e-3


def test_frictionless_pads_let_the_box_fall():
    result = run(np.zeros(6), params=physics.SimParams(mu=0.01, fmax=70.0))
    assert not result.held[0]
    assert result.slip_translation[0] > 0.05  # it falls through the grip, not a marginal creep


def test_vertical_load_boundary_matches_coulomb_and_the_lp():
    # Two contacts with mu fmax each carry 2 mu fmax = 70 N of tangential load minus the weight.
    capacity = 2 * PARAMS.mu * PARAMS.fmax - BOX.mass * 9.81
    loads = np.array([0.6, 0.9, 1.1, 1.6]) * capacity
    wrenches = np.zeros((4, 6))
    wrenches[:, 2] = -loads
    result = run(wrenches)
    np.testing.assert_array_equal(result.held, [True, True, False, False])


def test_lp_decisions_far_from_the_boundary_agree():
    rng = np.random.default_rng(3)
    gravity = np.concatenate([BOX.mass * GRAVITY, np.zeros(3)])
    wrenches, s = [], []
    while len(wrenches) < 12:
        direction = rng.normal(size=6)
        direction[3:] *= 0.02  # torques of the size a 2 cm lever gives
        w = direction / np.linalg.norm(direction[:3]) * rng.uniform(5, 150)
        margin = min(
            highs_safety_factor(
                POINTS - BOX.com,
                NORMALS,
                gravity + w,
                mu=PARAMS.mu,
                fmax=PARAMS.fmax,
                gamma=PARAMS.gamma,
            ),
            highs_safety_factor(
                POINTS - BOX.com,
                NORMALS,
                gravity,
                mu=PARAMS.mu,
                fmax=PARAMS.fmax,
                gamma=PARAMS.gamma,
            ),
        )
        if abs(margin - 1) > CLEAR_MARGIN:
            wrenches.append(w)
            s.append(margin)
    s = np.array(s)
    assert (s > 1).any() and (s < 1).any()  # both decisions are exercised
    result = run(np.array(wrenches))
    np.testing.assert_array_equal(result.held, s >= 1)


def test_force_far_beyond_the_safety_factor_slips():
    gravity = np.concatenate([BOX.mass * GRAVITY, np.zeros(3)])
    w = np.array([0.0, 150.0, -100.0, 0.0, 0.0, 0.0])
    s = highs_safety_factor(
        POINTS - BOX.com, NORMALS, gravity + w, mu=PARAMS.mu, fmax=PARAMS.fmax, gamma=PARAMS.gamma
    )
    assert s < 0.5  # the load is more than twice what the LP allows
    result = run(w)
    assert not result.held[0]


def clear_cases(rng, count):
    """Wrenches whose LP margin (HiGHS) is clearly above or below 1 (half each), and margins."""
    gravity = np.concatenate([BOX.mass * GRAVITY, np.zeros(3)])
    lp = dict(mu=PARAMS.mu, fmax=PARAMS.fmax, gamma=PARAMS.gamma)
    s_gravity = highs_safety_factor(POINTS - BOX.com, NORMALS, gravity, **lp)
    wrenches, s = [], []
    while len(wrenches) < count:
        direction = rng.normal(size=6)
        direction[3:] *= 0.02  # torques of the size a 2 cm lever gives
        w = direction / np.linalg.norm(direction[:3]) * rng.uniform(5, 150)
        margin = min(highs_safety_factor(POINTS - BOX.com, NORMALS, gravity + w, **lp), s_gravity)
        if abs(margin - 1) > CLEAR_MARGIN and sum((x > 1) == (margin > 1) for x in s) < count / 2:
            wrenches.append(w)
            s.append(margin)
    return np.array(wrenches), np.array(s)


def test_fast_mode_agrees_with_the_careful_mode_and_the_lp_on_clear_cases():
    wrenches, s = clear_cases(np.random.default_rng(5), 8)
    assert (s > 1).any() and (s < 1).any()
    fast_params = physics.SimParams.fast(mu=PARAMS.mu, fmax=PARAMS.fmax)
    assert fast_params.steps < PARAMS.steps and not fast_params.mjx_float64
    careful = run(wrenches)
    fast = physics.validate_contacts(
        BOX,
        POSE,
        np.broadcast_to(POINTS, (8, 2, 3)),
        wrenches,
        params=fast_params,
        backend="c",
        recheck=False,
    )
    np.testing.assert_array_equal(careful.held, s >= 1)
    np.testing.assert_array_equal(fast.held, careful.held)
    assert (fast.mode, careful.mode) == ("fast", "careful")
    assert fast.device.startswith("cpu") and fast.cases_per_s > 0 and not fast.rechecked.any()


def test_fast_mjx_float32_agrees_with_the_careful_c_mode_on_clear_cases():
    pytest.importorskip("mujoco.mjx")
    wrenches, s = clear_cases(np.random.default_rng(8), 8)
    pts = np.broadcast_to(POINTS, (8, 2, 3))
    fast = physics.validate_contacts(
        BOX, POSE, pts, wrenches, params=physics.SimParams.fast(), backend="mjx", recheck=False
    )
    careful = run(wrenches)
    assert fast.backend == "mjx" and fast.mode == "fast"
    assert (s > 1).any() and (s < 1).any()
    assert np.all(fast.status[fast.held] == 0)
    np.testing.assert_array_equal(fast.held, careful.held)
    np.testing.assert_array_equal(fast.held, s >= 1)


def test_the_careful_mode_decides_where_the_fast_mode_is_contradicted():
    wrenches, s = clear_cases(np.random.default_rng(6), 4)
    pts = np.broadcast_to(POINTS, (4, 2, 3))
    fast_params = physics.SimParams.fast()
    expected = s >= 1
    expected[0] = ~expected[0]  # a verdict the fast mode will contradict
    checked = physics.validate_contacts(
        BOX, POSE, pts, wrenches, params=fast_params, backend="c", expected=expected
    )
    careful = run(wrenches)
    assert checked.rechecked[0]
    for a, b in zip(checked[:6], careful[:6]):  # re-checked cases hold the careful outcome
        np.testing.assert_array_equal(a[checked.rechecked], b[checked.rechecked])
    np.testing.assert_array_equal(checked.held, s >= 1)


def test_threaded_rollout_gives_the_single_threaded_verdicts():
    wrenches, s = clear_cases(np.random.default_rng(7), 6)
    pts = np.broadcast_to(POINTS, (6, 2, 3))
    single, threaded = (
        physics.validate_contacts(BOX, POSE, pts, wrenches, params=PARAMS, backend="c", nthread=t)
        for t in (1, 3)
    )
    assert single.device.startswith("cpu: 1 thread") and threaded.device.startswith("cpu: 3")
    np.testing.assert_array_equal(threaded.held, single.held)
    np.testing.assert_array_equal(threaded.slip_translation, single.slip_translation)
    np.testing.assert_array_equal(single.held, s >= 1)


def test_torque_about_the_grasp_axis_uses_torsional_friction():
    # |tau| <= 2 gamma fmax (both pads), slightly less with the weight's tangential share.
    limit = 2 * PARAMS.gamma * PARAMS.fmax
    wrenches = np.zeros((2, 6))
    wrenches[:, 0] = [0.5 * limit, 1.5 * limit]  # (the x-force is taken by the locked fingers)
    wrenches[:, 3] = [0.5 * limit, 1.5 * limit]
    result = run(wrenches)
    np.testing.assert_array_equal(result.held, [True, False])
    assert result.slip_rotation[1] > np.deg2rad(3.0)


def test_two_grippers_hold_what_one_cannot():
    obj = Object.box((0.30, 0.06, 0.04), mass=0.5)
    one = np.array([[[-0.1, -0.03, 0.0], [-0.1, 0.03, 0.0]]])
    two = np.array([[[-0.1, -0.03, 0.0], [-0.1, 0.03, 0.0]], [[0.1, -0.03, 0.0], [0.1, 0.03, 0.0]]])
    w = np.array([[0.0, 0.0, -100.0, 0.0, 0.0, 0.0]])
    held_one = physics.validate_contacts(obj, POSE, one[None], w, params=PARAMS, backend="c").held[
        0
    ]
    held_two = physics.validate_contacts(obj, POSE, two[None], w, params=PARAMS, backend="c").held[
        0
    ]
    assert not held_one and held_two


def test_convex_mesh_object_and_rotated_pose_hold():
    cyl = Object.cylinder(0.03, 0.12, mass=0.4)
    pose = make_pose(rotation_matrix([1.0, 1.0, 0.0], 0.7), [0.1, -0.2, 0.4])
    # contacts at the centres of two opposite facets of the 48-gon prism (not on its edges)
    a = np.pi / 48
    points = (
        0.03 * np.cos(a) * np.array([[-np.cos(a), -np.sin(a), 0.0], [np.cos(a), np.sin(a), 0.0]])
    )
    result = run(np.zeros((1, 6)), points=points, obj=cyl, pose=pose)
    assert result.held[0], result
    # gravity has a component along the tilted closing axis: the settling fingers must not let the
    # object slide along it (a deep settling target once let it slide 9 mm)
    assert result.settle_slip[0] < 1e-3


def test_batch_equals_singles_and_is_deterministic():
    wrenches = np.array(
        [[0, 0, -20.0, 0, 0, 0], [10.0, 0, 0, 0, 0.2, 0], [0, 40.0, -50.0, 0, 0, 0]]
    )
    batch = run(wrenches)
    again = run(wrenches)
    for a, b in zip(batch[:7], again[:7]):  # the per-case arrays (timings differ)
        np.testing.assert_array_equal(a, b)
    for i, w in enumerate(wrenches):
        single = run(w)
        np.testing.assert_array_equal(single.held[0], batch.held[i])
        np.testing.assert_allclose(
            single.slip_translation[0], batch.slip_translation[i], rtol=1e-12, atol=0
        )


def test_a_point_force_is_applied_about_the_com():
    # 10 N down at the box's +x end equals 10 N down plus a 0.5 N m torque about -y at the COM.
    w = physics.point_wrenches(BOX.com, [[0.05, 0.0, 0.0]], [[0.0, 0.0, -10.0]])
    np.testing.assert_allclose(w, [[0, 0, -10.0, 0, 0.5, 0]], atol=1e-12)
    # far from the grasp axis, a force whose torque exceeds the torsional friction slips; the same
    # force through the grasp axis holds
    far = physics.point_wrenches(
        BOX.com, [[0.0, 0.03, 0.0]], [[0.0, 0.0, -30.0]]
    )  # 0.9 N m about x
    near = physics.point_wrenches(BOX.com, [[0.0, 0.0, 0.0]], [[0.0, 0.0, -30.0]])
    result = run(np.concatenate([far, near]))
    np.testing.assert_array_equal(result.held, [False, True])


def test_experiment_sampling_is_deterministic_for_a_seed():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / "physics_agreement.py"
    spec = importlib.util.spec_from_file_location("physics_agreement", path)
    exp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(exp)

    def sample(seed):
        rng = np.random.default_rng(seed)
        board = Object.board()
        pts = exp.board_grasps(rng, 6, board, PARAMS.pad_radius, 2)
        return exp.random_rotations(rng, 6), pts, exp.random_tool_wrenches(rng, board, 6)

    a, b, c = sample(7), sample(7), sample(8)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[2], c[2])
    R, pts, w = a
    poses = np.broadcast_to(np.eye(4), (6, 4, 4)).copy()
    poses[:, :3, :3] = R
    first = physics.validate_contacts(Object.board(), poses, pts, w, params=PARAMS, backend="c")
    second = physics.validate_contacts(Object.board(), poses, pts, w, params=PARAMS, backend="c")
    np.testing.assert_array_equal(first.slip_translation, second.slip_translation)


def test_grasps_as_pose_arrays_match_contacts():
    poses, widths = physics.gripper_poses_from_contacts(POINTS, NORMALS)
    w = np.array([[0, 0, -30.0, 0, 0, 0]])
    a = physics.validate(
        BOX, POSE, poses[None, None], w, widths=widths[None, None], params=PARAMS, backend="c"
    )
    b = run(w)
    np.testing.assert_array_equal(a.slip_translation, b.slip_translation)


def test_unsupported_geometry_is_refused():
    # two separate blocks: watertight, but MuJoCo would collide their convex hull
    mesh = trimesh.util.concatenate(
        [
            trimesh.creation.box((0.02, 0.1, 0.02)),
            trimesh.creation.box((0.02, 0.1, 0.02), transform=make_pose(translation=[0.08, 0, 0])),
        ]
    )
    obj = Object.from_mesh(mesh, mass=0.3, name="L")
    with pytest.raises(ValueError, match="non-convex"):
        physics.validate_contacts(
            obj, POSE, np.array([[[0.0, 0.01, 0.01], [0.1, 0.01, 0.01]]]), np.zeros(6)
        )
    cyl = Object.cylinder(0.03, 0.1, mass=0.4)
    with pytest.raises(ValueError, match="not an axis-aligned box"):
        physics.validate_contacts(
            cyl,
            POSE,
            POINTS[None],
            np.zeros(6),
            params=physics.SimParams(object_geom="box"),
            backend="c",
        )


def test_pairs_mjx_cannot_collide_are_refused_before_simulation():
    cyl = Object.cylinder(0.03, 0.1, mass=0.4)
    params = physics.SimParams(pad="box", object_geom="cylinder")
    with pytest.raises(
        ValueError, match="MJX has no collision function for box pads against a cylinder"
    ):
        physics.validate_contacts(
            cyl,
            POSE,
            np.array([[[-0.03, 0, 0], [0.03, 0, 0]]]),
            np.zeros(6),
            params=params,
            backend="mjx",
        )


def test_cylinder_primitive_holds_like_its_mesh():
    cyl = Object.cylinder(0.03, 0.12, mass=0.4)
    points = np.array([[-0.03, 0.0, 0.0], [0.03, 0.0, 0.0]])
    w = np.array([[0, 0, -20.0, 0, 0, 0], [0, 0, -80.0, 0, 0, 0]])
    prim = run(w, points=points, obj=cyl, params=physics.SimParams(object_geom="cylinder"))
    mesh = run(w, points=points, obj=cyl, params=physics.SimParams(object_geom="mesh"))
    np.testing.assert_array_equal(prim.held, [True, False])
    np.testing.assert_array_equal(mesh.held, prim.held)


@pytest.mark.parametrize(
    "bad, match",
    [
        (dict(wrenches=np.full(6, np.nan)), "wrenches"),
        (dict(wrenches=np.zeros((2, 6))), "wrenches"),
        (dict(backend="gpu"), "backend"),
        (dict(pose=np.eye(3)), "object_pose"),
        (dict(nthread=0), "nthread"),
        (dict(mjx_impl="triton"), "mjx_impl"),
        (dict(expected=np.ones(2, bool)), "expected"),
    ],
)
def test_bad_inputs_name_the_culprit(bad, match):
    kwargs = dict(wrenches=np.zeros(6), backend="c", pose=POSE)
    kwargs.update(bad)
    pose, w = kwargs.pop("pose"), kwargs.pop("wrenches")
    with pytest.raises(ValueError, match=match):
        physics.validate_contacts(BOX, pose, POINTS[None], w, **kwargs)


def test_bad_params_and_contacts_are_refused():
    with pytest.raises(ValueError, match="mu"):
        physics.SimParams(mu=0.0)
    with pytest.raises(ValueError, match="pad"):
        physics.SimParams(pad="cone")
    with pytest.raises(ValueError, match="mode"):
        physics.SimParams(mode="turbo")
    assert physics.SimParams.fast(mu=0.3).careful() == physics.SimParams(mu=0.3)
    with pytest.raises(ValueError, match="coincide"):
        physics.gripper_poses_from_contacts(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="normals"):
        physics.gripper_poses_from_contacts(POINTS, -NORMALS)


def test_params_from_a_gripper_and_grasps_objects():
    from types import SimpleNamespace

    params = physics.SimParams.from_gripper(SimpleNamespace(mu=0.4, fmax=50.0, pad_radius=0.012))
    assert (params.mu, params.fmax, params.pad_radius) == (0.4, 50.0, 0.012)
    assert params.gamma == pytest.approx(2 / 3 * 0.4 * 0.012)
    poses, widths = physics.gripper_poses_from_contacts(POINTS[None], NORMALS[None])
    grasps = SimpleNamespace(poses=poses, widths=widths)  # a jaxforce.grasps.Grasps, duck-typed
    w = np.array([[0, 0, -30.0, 0, 0, 0]])
    one = physics.validate(BOX, POSE, grasps, w, params=PARAMS, backend="c")
    shifted = physics.gripper_poses_from_contacts(POINTS[None] + [0.0, 0.02, 0.0], NORMALS[None])
    both = physics.validate(
        BOX,
        POSE,
        [grasps, SimpleNamespace(poses=shifted[0], widths=shifted[1])],
        w,
        params=PARAMS,
        backend="c",
    )
    np.testing.assert_array_equal(one.slip_translation, run(w).slip_translation)
    assert one.held[0] and both.held[0]


def test_scene_xml_compiles_with_the_documented_settings():
    import mujoco

    poses, widths = physics.gripper_poses_from_contacts(POINTS, NORMALS)
    model = mujoco.MjModel.from_xml_string(
        physics.build_scene_xml(BOX, POSE, poses[None], widths[None], PARAMS)
    )
    assert model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert model.opt.impratio == pytest.approx(PARAMS.impratio)
    pad = model.geom("g0f0")
    assert pad.condim[0] == 4
    np.testing.assert_allclose(pad.friction[:2], [PARAMS.mu, 2 / 3 * PARAMS.mu * PARAMS.pad_radius])
    np.testing.assert_allclose(model.actuator_forcerange[0], [0.0, PARAMS.fmax])


def test_physics_is_not_imported_by_the_package():
    import subprocess
    import sys

    code = "import jaxforce, sys; print('jaxforce.physics' in sys.modules, 'mujoco' in sys.modules)"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.split()[0] == "False"
