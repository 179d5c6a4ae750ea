"""Regrasps in the air: every step of a planned transition re-checks as reachable and
gravity-stable, by an independent IK call and the stability module's gravity margins."""

import numpy as np
import pytest

from jaxforce import grasps as G
from jaxforce import kinematics as K
from jaxforce.objects import Object
from jaxforce.operations import Operations, drilling, puncturing
from jaxforce.planner import count_moves, plan_task
from jaxforce.stability import gravity_margins
from jaxforce.tasks import Task
from jaxforce.transitions import Transition, TransitionPlanner, fibonacci_axes, replay_transition

# The gravity safety factor is an LP optimum: the recheck uses another code path (and the
# solver's accuracy is far better than this), so allow for that much disagreement only.
MARGIN_TOL = 1e-6


def test_fibonacci_axes_cover_the_sphere():
    axes = fibonacci_axes(50)
    np.testing.assert_allclose(np.linalg.norm(axes, axis=1), 1.0, atol=1e-12)
    # every direction of a fine random sample lies within 35 deg of some axis
    rng = np.random.default_rng(0)
    probe = rng.normal(size=(2000, 3))
    probe /= np.linalg.norm(probe, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip((probe @ axes.T).max(axis=1), -1, 1))).max() < 35.0
    with pytest.raises(ValueError):
        fibonacci_axes(0)


def test_replay_checks_step_consistency():
    good = Transition(
        1,
        (0, 3, 4),
        (2, 5, 4),
        (
            ("move_object", 1),
            ("release", "left"),
            ("move_gripper", "left", 5),
            ("close", "left"),
            ("move_object", 2),
        ),
        (1.5,),
    )
    seen = list(replay_transition(good))
    assert seen[1] == (("release", "left"), 1, {"left": 3, "right": 4})
    assert seen[-1][1] == 1 and seen[-1][2] == {"left": 5, "right": 4}
    bad_end = good._replace(target=(2, 6, 4))
    with pytest.raises(ValueError, match="not"):
        list(replay_transition(bad_end))
    moving_released = good._replace(steps=(("release", "left"), ("move_object", 1)))
    with pytest.raises(ValueError, match="released"):
        list(replay_transition(moving_released))


def _recheck(transition, poses, obj, gripper, grasps, robot, cache_dir):
    """Walk the steps; at each release, recompute reachability (fresh IK) of every gripper and
    the gravity margin of the remaining one (stability.gravity_margins), independently."""
    releases = 0
    for step, pose_index, holding in replay_transition(transition):
        if step[0] != "release":
            continue
        releases += 1
        pose = np.asarray(poses[pose_index])
        moving = step[1]
        stay = "right" if moving == "left" else "left"
        # the grasp the moving gripper will close on: the next move_gripper step
        k = transition.steps.index(step)
        new = transition.steps[k + 1][2]
        sub = grasps.subset(np.array([holding[stay], holding[moving], new]))
        reach = K.reachability(robot, pose[None], sub, cache_dir=cache_dir, progress=False)
        assert getattr(reach, f"reachable_{stay}")[0, 0], (
            f"{transition}: {stay} does not reach its grasp"
        )
        assert getattr(reach, f"reachable_{moving}")[0, 1], f"{transition}: {moving} cannot release"
        assert getattr(reach, f"reachable_{moving}")[0, 2], f"{transition}: {moving} cannot close"
        cs = G.single_arm_contact_set(gripper, sub, reach, [0], [0], arm=stay)
        m = gravity_margins(cs, obj, pose[None, :3, :3], progress=False)[0, 0]
        assert m >= 1.0 - MARGIN_TOL, f"{transition}: the {stay} gripper alone slips (s = {m:.4f})"
    return releases


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A light board, 10 grasps, the default pose: small enough for CI's CPU."""
    cache = tmp_path_factory.mktemp("ik")
    obj = Object.box((0.30, 0.20, 0.02), mass=0.6, name="board")
    gripper = G.Gripper()
    grasps = G.sample_grasps(obj, gripper, 10, seed=1)
    robot = K.default_robot()
    poses = K.default_object_poses(obj, 1)
    reach = K.reachability(robot, poses, grasps, cache_dir=cache, progress=False)
    configs = G.dual_arm_configurations(obj, gripper, grasps, reach)
    valid = np.zeros((1, len(grasps), len(grasps)), dtype=bool)
    valid[configs.pose_index, configs.left, configs.right] = True
    planner = TransitionPlanner(
        obj,
        gripper,
        grasps,
        robot,
        reach,
        valid,
        cache_dir=cache,
        n_axes=8,
        angles_deg=(30.0, 90.0),
    )
    return dict(
        obj=obj,
        gripper=gripper,
        grasps=grasps,
        robot=robot,
        reach=reach,
        valid=valid,
        planner=planner,
        cache=cache,
    )


def test_planned_transitions_recheck(scene):
    valid, planner = scene["valid"], scene["planner"]
    pairs = np.argwhere(valid[0])
    assert len(pairs) >= 2, "the scene needs at least two valid configurations"
    rng = np.random.default_rng(0)
    order = rng.permutation(len(pairs))[:1]  # one single and one double move: CI time
    checked = found = 0
    for j in order:
        a, b = pairs[j]
        # a single move (left) and a double move, to other valid configurations
        others = [
            tuple(pairs[k]) for k in range(len(pairs)) if pairs[k][1] == b and pairs[k][0] != a
        ][:1]
        others += [
            tuple(pairs[k]) for k in range(len(pairs)) if pairs[k][0] != a and pairs[k][1] != b
        ][:1]
        for a2, b2 in others:
            t = planner.transition(1, (0, a, b), (0, a2, b2))
            checked += 1
            if t is None:
                continue
            found += 1
            n_moves = int(a != a2) + int(b != b2)
            assert (
                _recheck(
                    t,
                    planner.poses,
                    scene["obj"],
                    scene["gripper"],
                    scene["grasps"],
                    scene["robot"],
                    scene["cache"],
                )
                == n_moves
            )
            assert len(t.hold_margins) == n_moves and min(t.hold_margins) >= 1.0
    assert checked > 0
    print(f"{found} of {checked} transitions executable")


def test_unreachable_intermediate_returns_none(scene):
    # A gripper so weak that nothing holds the board alone: every gripper move is infeasible,
    # while a pose-only change needs no regrasp.
    weak = G.Gripper(fmax=0.5)
    s = scene
    planner = TransitionPlanner(
        s["obj"],
        weak,
        s["grasps"],
        s["robot"],
        s["reach"],
        s["valid"],
        cache_dir=s["cache"],
        n_axes=4,
        angles_deg=(90.0,),
    )
    a, b = np.argwhere(s["valid"][0])[0]
    others = [tuple(p) for p in np.argwhere(s["valid"][0]) if p[1] == b and p[0] != a]
    if others:
        assert planner.transition(1, (0, a, b), (0,) + others[0]) is None
    t = planner.transition(1, (0, a, b), (0, a, b))
    assert t.steps == () and t.hold_margins == ()


@pytest.mark.slow
def test_plan_task_end_to_end(scene):
    """A tiny task: every transition of the returned plan re-checks; DP <= both baselines."""
    obj = Object.box((0.30, 0.20, 0.02), mass=0.6, name="board")
    ops = Operations.concatenate(
        [
            drilling([[-0.12, -0.08, 0.01]], [[0.0, 0.0, -1.0]]),
            puncturing([[0.12, 0.08, 0.01]], [[0.0, 0.0, -1.0]]),
            drilling([[0.12, -0.08, 0.01]], [[0.0, 0.0, -1.0]]),
        ]
    )
    # 30 grasps: with the arms' collision checks 10 leave some operation without a configuration
    task = Task(name="tiny", object=obj, operations=ops, n_grasps=30, n_poses=1, seed=1)
    plan = plan_task(task, progress=False, cache_dir=scene["cache"], motions=False)
    cfg = plan.configurations
    assert cfg.shape == (3, 3)
    assert plan.gripper_moves == count_moves(cfg[:, 1:])[0]
    assert plan.sequences["dp"].cost <= min(plan.baselines.values())  # on the tensor
    if plan.baselines_executable["greedy"]:  # the executable plan against an executable greedy
        assert plan.gripper_moves <= plan.baselines["greedy"]
    assert np.all(plan.margins >= 1.0) and plan.min_margin == plan.margins.min()
    changes = [i for i in range(1, 3) if tuple(cfg[i - 1]) != tuple(cfg[i])]
    assert [t.before_op for t in plan.transitions] == changes
    robot = K.default_robot()
    for t in plan.transitions:
        n_moves = int(t.source[1] != t.target[1]) + int(t.source[2] != t.target[2])
        assert (
            _recheck(t, plan.object_poses, obj, task.gripper, plan.grasps, robot, scene["cache"])
            == n_moves
        )
    print(
        f"plan: {plan.gripper_moves} moves, {len(plan.transitions)} transitions, "
        f"baselines {plan.baselines}"
    )
    d = plan.to_dict()
    for key in ("gripper_moves", "configurations", "transitions", "timings", "baselines"):
        assert key in d
    assert len(d["configurations"]) == 3
    assert set(d["timings"]) >= {"sampling", "ik", "stability", "dp", "transitions"}
    import json

    assert json.loads(plan.to_json())["gripper_moves"] == plan.gripper_moves
