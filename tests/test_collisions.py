"""Collision checks (jaxforce.collisions) against MuJoCo's collision pipeline on the same meshes."""

import os

import numpy as np
import pytest

from collision_reference import CATEGORIES, MujocoScene
from jaxforce import collisions as C
from jaxforce import kinematics as K
from jaxforce.objects import make_pose, rotation_matrix
from jaxforce.tasks import default_task

# Pairs MuJoCo finds nearer than this to touching (its penetration depth or distance) may fall
# either way: its convex-hull and fcl's GJK answers differ by ~1e-4 m near contact.
BORDERLINE = 1e-3  # m
TABLE = ((0.55, 0.0, 0.75), (0.6, 0.8))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    task = default_task()
    robot = K.default_robot()
    scene = C.collision_scene(robot, task.object, task.operations, table=TABLE,
                              gripper=task.gripper)
    reference = MujocoScene(robot, task.object, scene, tmp_path_factory.mktemp("mujoco"))
    return task, robot, scene, reference


def _random_states(robot, n, seed):
    rng = np.random.default_rng(seed)
    q_left = rng.uniform(robot.q_low_left, robot.q_high_left, (n, 7))
    q_right = rng.uniform(robot.q_low_right, robot.q_high_right, (n, 7))
    poses = []
    for _ in range(n):
        axis = rng.normal(size=3)
        centre = [rng.uniform(0.3, 0.7), rng.uniform(-0.3, 0.3), rng.uniform(0.8, 1.3)]
        poses.append(make_pose(rotation_matrix(axis / np.linalg.norm(axis), rng.uniform(0, 3)),
                               centre))
    return q_left, q_right, np.array(poses), rng.uniform(0.0, 0.08, (n, 2))


def test_random_states_match_mujoco(setup):
    _, robot, scene, reference = setup
    states = _random_states(robot, 200, seed=0)
    report = scene.configuration_collisions(*states)
    for i in range(len(states[0])):
        state = [s[i] for s in states]
        mine = {c: bool(getattr(report, c)[i]) for c in CATEGORIES}
        theirs = reference.collisions(*state)
        if mine != theirs:
            dist = reference.distances(*state)
            for c in CATEGORIES:
                assert mine[c] == theirs[c] or abs(dist[c]) < BORDERLINE, (i, c, dist[c])
    for c in CATEGORIES:  # the sample holds both answers of every category
        assert 0 < getattr(report, c).sum() < len(states[0]), c
    assert np.array_equal(report.in_collision, np.any([getattr(report, c) for c in CATEGORIES], 0))
    assert np.array_equal(report.tool | report.fingers_cover_operation,
                          report.blocked_operations.any(axis=1))


def _blend(a, b, s):
    """The state a fraction ``s`` of the way from state ``a`` to ``b`` (poses: translation only)."""
    pose = a[2].copy()
    pose[:3, 3] = (1 - s) * a[2][:3, 3] + s * b[2][:3, 3]
    return [(1 - s) * a[0] + s * b[0], (1 - s) * a[1] + s * b[1], pose, a[3]]


def _at_distance(reference, category, inside, outside, target):
    """Bisect between a state ``inside`` and one ``outside`` the category's collision for a state
    whose MuJoCo distance is ``target`` (within 2 mm); None if none is found."""
    lo, hi = 0.0, 1.0
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        state = _blend(inside, outside, mid)
        d = reference.distances(*state)[category]
        if abs(d - target) < 2e-3:
            return state
        lo, hi = (mid, hi) if d < target else (lo, mid)
    return None


def test_near_misses_and_shallow_penetrations_match_mujoco(setup):
    _, robot, scene, reference = setup
    states = _random_states(robot, 120, seed=1)
    report = scene.configuration_collisions(*states)
    checked = 0
    for c in ("arm_object", "arm_arm", "self_collision", "table", "tool"):
        hits = np.flatnonzero(getattr(report, c))
        free = np.flatnonzero(~report.in_collision)
        assert len(hits) and len(free), c
        for i, j in zip(hits[:2], free[:2]):
            inside, outside = ([s[k] for s in states] for k in (i, j))
            for target, expected in ((0.015, False), (-0.004, True)):
                state = _at_distance(reference, c, inside, outside, target)
                if state is None:
                    continue
                got = scene.configuration_collisions(*(np.asarray(s)[None] for s in state))
                assert bool(getattr(got, c)[0]) == expected, (c, i, j, target)
                checked += 1
    assert checked >= 12


def test_batched_equals_single_states(setup):
    _, robot, scene, _ = setup
    states = _random_states(robot, 40, seed=2)
    # repeated arm states are checked once per arm: the answers must not change
    states = [np.concatenate([s, s[::-1]]) for s in states]
    states[1][:40] = states[1][40:]
    report = scene.configuration_collisions(*states)
    for i in range(len(states[0])):
        state = [s[i] for s in states]
        assert scene.state_in_collision(*state) == report.in_collision[i]
        assert bool(scene.state_collisions(*state)) == report.in_collision[i]
        blocked = np.flatnonzero(report.blocked_operations[i])
        if len(blocked) and not (report.in_collision[i] & ~report.tool[i]
                                 & ~report.fingers_cover_operation[i]):
            free_ops = np.setdiff1d(np.arange(scene.n_ops), blocked)
            others = report.arm_object | report.arm_arm | report.self_collision | report.table
            assert scene.state_in_collision(*state, operations=free_ops) == others[i]


def test_holding_and_operations_in_batches(setup):
    _, robot, scene, _ = setup
    states = _random_states(robot, 30, seed=4)
    for holding, ops in ((("left",), None), ((), [0, 5, 9]), (("right",), [])):
        report = scene.configuration_collisions(*states, holding=holding, operations=ops)
        for i in range(len(states[0])):
            single = scene.state_in_collision(*(s[i] for s in states), holding=holding,
                                              operations=ops)
            assert single == report.in_collision[i], (holding, ops, i)
        if ops is not None:
            others = np.setdiff1d(np.arange(scene.n_ops), ops)
            assert not report.blocked_operations[:, others].any()


def test_clearance_matches_mujoco_distances(setup):
    _, robot, scene, reference = setup
    states = _random_states(robot, 60, seed=5)
    report = scene.configuration_collisions(*states)
    free = np.flatnonzero(~report.in_collision)[:12]
    assert len(free) >= 8
    for i in free:
        state = [s[i] for s in states]
        theirs = min(reference.distances(*state, distmax=0.1).values())
        mine = scene.state_clearance(*state, cutoff=0.1)
        assert abs(mine - theirs) < BORDERLINE, (i, mine, theirs)
    hit = int(np.flatnonzero(report.in_collision)[0])
    assert scene.state_clearance(*(s[hit] for s in states)) == 0.0


def test_keep_out_cylinders_of_the_board(setup):
    task, _, scene, _ = setup
    start, end = scene.tool_segments
    points = task.operations.points
    np.testing.assert_allclose(end, points + [0, 0, 0.30], atol=1e-9)  # out of the top face
    np.testing.assert_allclose(start, points - [0, 0, 0.02 + 0.01], atol=1e-9)  # through it
    assert scene.n_ops == 20 and scene.tool_radius == 0.03


def test_holding_fingers_may_touch_their_grasp(setup):
    from jaxforce import grasps as G

    task, robot, scene, _ = setup
    obj = task.object
    grasps = G.sample_grasps(obj, task.gripper, 40, seed=0)
    pose = K.default_object_poses(obj, 1)
    reach = K.reachability(robot, pose, grasps, use_cache=False, progress=False)
    left = np.flatnonzero(reach.reachable_left[0])
    right = np.flatnonzero(reach.reachable_right[0])
    assert len(left) and len(right)
    q_right = reach.q_right[0, right[0]]
    tested = 0
    for g in left:
        closing = np.diff(grasps.points[g], axis=0)[0]
        if abs(closing[2]) < np.cos(np.radians(2.0)) * np.linalg.norm(closing):
            continue  # a flat pad tilted on the face digs an edge in: such grasps are removed
        widths = np.array([grasps.widths[g], grasps.widths[right[0]]])
        state = (reach.q_left[0, g], q_right, pose[0], widths)
        held = scene.state_collisions(*state)
        if any(category != "arm_object" for category, _, _ in held):
            continue  # this pair of grasps collides otherwise (arm against arm)
        assert not held  # the holding fingers touch the board but do not collide
        # a free gripper closed tighter than the board squeezes into it
        squeezed = scene.state_collisions(*state[:3], widths - [0.006, 0], holding=("right",))
        assert ("arm_object", "left_panda_leftfinger", "object") in squeezed
        tested += 1
    assert tested >= 3


def test_require_free_names_the_pair(setup):
    _, robot, scene, _ = setup
    states = _random_states(robot, 60, seed=3)
    report = scene.configuration_collisions(*states)
    i = int(np.flatnonzero(report.arm_arm)[0])
    with pytest.raises(ValueError, match=r"start configuration is in collision: .*left_panda_\w+ "
                                         r"vs right_panda_\w+ \(arm_arm\)"):
        scene.require_free(*(s[i] for s in states), what="start configuration")
    j = int(np.flatnonzero(~report.in_collision)[0])
    scene.require_free(*(s[j] for s in states))


def test_bad_input(setup):
    task, robot, scene, _ = setup
    q = np.zeros(7)
    q[3] = -1.5
    pose = K.default_object_poses(task.object, 1)[0]
    with pytest.raises(ValueError, match="q_right"):
        scene.configuration_collisions(q[None], np.zeros((2, 7)), pose[None], [[0.02, 0.02]])
    with pytest.raises(ValueError, match="widths"):
        scene.state_in_collision(q, q, pose, [0.02])
    with pytest.raises(ValueError, match="NaN"):
        scene.state_in_collision(q, q, pose, [np.nan, 0.02])
    with pytest.raises(ValueError, match="holding"):
        scene.state_in_collision(q, q, pose, [0.02, 0.02], holding="left")
    with pytest.raises(ValueError, match="operation index 20"):
        scene.state_in_collision(q, q, pose, [0.02, 0.02], operations=[20])
    with pytest.raises(ValueError, match="tool_radius"):
        C.collision_scene(robot, task.object, task.operations, tool_radius=0.0)
    with pytest.raises(ValueError, match="table"):
        C.collision_scene(robot, task.object, task.operations, table=((0, 0), (1, 1)))


def test_scene_keys_of_task_files():
    from jaxforce.tasks import task_from_dict

    d = {"object": {"extents": [0.4, 0.3, 0.02]},
         "operations": [{"type": "drill", "points": [[0, 0, 0.01]]}]}
    plain = task_from_dict(d)
    assert plain.table is None and (plain.tool_radius, plain.tool_length) == (0.03, 0.30)
    task = task_from_dict({**d, "scene": {"table": True, "tool_radius": 0.05}})
    assert task.table == ((0.55, 0.0, 0.70), (0.6, 0.8)) and task.tool_radius == 0.05
    task = task_from_dict({**d, "scene": {"table": True, "table_center": [0.5, 0, 0.8],
                                          "table_size": [1.0, 1.0]}})
    assert task.table == ((0.5, 0.0, 0.8), (1.0, 1.0))
    with pytest.raises(ValueError, match="unknown key"):
        task_from_dict({**d, "scene": {"tabel": True}})
    with pytest.raises(ValueError, match="without table = true"):
        task_from_dict({**d, "scene": {"table_size": [1.0, 1.0]}})
    with pytest.raises(ValueError, match="tool_length"):
        task_from_dict({**d, "scene": {"tool_length": -1.0}})


def _plain_report(scene, states):
    """Each state's categories and blocked operations from ``state_collisions``, which tests
    every pair whose bounding spheres overlap with fcl (no capsules, no early exit, no
    processes)."""
    n = len(states[0])
    categories = {c: np.zeros(n, dtype=bool) for c in CATEGORIES}
    blocked = np.zeros((n, scene.n_ops), dtype=bool)
    for i in range(n):
        for category, _, name in scene.state_collisions(*(s[i] for s in states)):
            categories[category][i] = True
            if name.startswith("tool zone of operation "):
                blocked[i, int(name.rsplit(" ", 1)[1])] = True
    return categories, blocked


def _near_misses(scene, states, n_pairs):
    """States on both sides of the border of collision, within 1e-5 of the way along a blend
    from a colliding state to a free one (bisected with ``state_collisions``)."""
    report = scene.configuration_collisions(*states)
    hits, free = np.flatnonzero(report.arm_arm | report.self_collision),\
        np.flatnonzero(~report.in_collision)
    out = []
    for i, j in zip(hits[:n_pairs], free[:n_pairs]):
        inside, outside = ([s[k] for s in states] for k in (i, j))
        lo, hi = 0.0, 1.0
        for _ in range(17):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if scene.state_collisions(*_blend(inside, outside, mid)) else \
                (lo, mid)
        out += [_blend(inside, outside, lo), _blend(inside, outside, hi)]
    return [np.array(column) for column in zip(*out)]


def test_fast_batch_equals_plain_fcl_checks(setup, monkeypatch):
    _, robot, scene, _ = setup
    states = _random_states(robot, 150, seed=5)
    near = _near_misses(scene, states, 12)
    states = [np.concatenate([s, m]) for s, m in zip(states, near)]
    serial = scene.configuration_collisions(*states)
    categories, blocked = _plain_report(scene, states)
    for c in CATEGORIES:
        assert np.array_equal(getattr(serial, c), categories[c]), c
    assert np.array_equal(serial.blocked_operations, blocked)
    flips = serial.in_collision[-len(near[0]):]
    assert flips[0::2].all() and not flips[1::2].any()  # the near misses sit on both sides
    # the same states in chunks of 16, on forked worker processes
    monkeypatch.setattr(C, "CHUNK_STATES", 16)
    monkeypatch.setattr(C, "PARALLEL_MIN_STATES", 1)
    chunks = -(-len(states[0]) // 16)
    assert C.workers_for(len(states[0])) == min(len(os.sched_getaffinity(0)), chunks)
    forked = scene.configuration_collisions(*states)
    for field, value in serial._asdict().items():
        assert np.array_equal(getattr(forked, field), value), field


def test_segment_distances_and_capsules_against_brute_force():
    rng = np.random.default_rng(6)
    grid = np.linspace(0.0, 1.0, 401)
    cases = [rng.normal(size=(4, 3)) for _ in range(40)]
    p0, p1 = rng.normal(size=(2, 3))
    cases += [np.array([p0, p0, *rng.normal(size=(2, 3))]),  # a point and a segment
              np.array([*rng.normal(size=(2, 3)), p1, p1]),
              np.array([p0, p0, p1, p1]),  # two points
              np.array([p0, p1, p0 + [0, 0, 0.3], p1 + [0, 0, 0.3]]),  # parallel
              np.array([p0, p1, p1 + 0.5 * (p1 - p0), p1 + 2 * (p1 - p0)])]  # collinear
    for a0, a1, b0, b1 in cases:
        got = C.segment_segment_distance(a0, a1, b0, b1)
        on_a = a0 + grid[:, None] * (a1 - a0)
        on_b = b0 + grid[:, None] * (b1 - b0)
        brute = np.min(np.linalg.norm(on_a[:, None] - on_b[None], axis=2))
        step = (np.linalg.norm(a1 - a0) + np.linalg.norm(b1 - b0)) / 400
        assert brute - step - 1e-12 <= got <= brute + 1e-12
    for shape in ((50, 3), (8, 3), (3, 3)):
        points = rng.normal(size=shape) * [0.2, 0.05, 0.03] + rng.normal(size=3)
        segment, radius = C.capsule_of(points)
        inside = C.segment_segment_distance(points, points, segment[0], segment[1])
        assert np.all(inside <= radius + 1e-12)
        assert radius <= np.max(np.linalg.norm(points - points.mean(0), axis=1)) + 1e-12
