"""The physics replay of whole plans (jaxforce.replay): good and bad plans, bad files."""

import copy
import json

import numpy as np
import pytest

from jaxforce import cli, planner, replay, tasks

# The default task's first operations (no regrasp): a small plan of the default task.
N_OPERATIONS = 3


@pytest.fixture(scope="module")
def good_plan_file(tmp_path_factory):
    task = tasks.default_task()
    task = task.replace(operations=task.operations[:N_OPERATIONS])
    plan = planner.plan_task(task, progress=False)
    return plan.write(tmp_path_factory.mktemp("replay") / "plan.json")


def test_default_plan_holds(good_plan_file, capsys):
    result = replay.replay_plan(good_plan_file, fast=True)
    assert result.ok, result.summary()
    assert result.touching == ()
    # the grasps were measured: a little slip (pad compliance under the loads), far from the limits
    assert 0.0 < result.slip_mm < 5.0 and 0.0 < result.slip_deg < 3.0
    steps = json.loads(good_plan_file.read_text())["steps"]
    assert result.n_steps == len(steps)
    assert steps[result.slip_mm_step]["kind"] in ("operation", "close")
    assert cli.main(["replay", str(good_plan_file), "--fast"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("replay ok: largest slip")


def test_overloaded_plan_slips(good_plan_file, capsys):
    """The same plan with every operation force 8x: the grasps cannot hold (margins below 8)."""
    data = json.loads(good_plan_file.read_text())
    assert max(c["margin"] for c in data["configurations"]) < 8.0  # the LP: unstable at 8x
    for op in data["operations"]:
        for key in ("force", "torque"):
            op[key] = (8 * np.asarray(op[key])).tolist()
        op["primitives"] = (8 * np.asarray(op["primitives"])).tolist()
    bad = good_plan_file.with_name("overloaded.json")
    bad.write_text(json.dumps(data))
    assert cli.main(["replay", str(bad), "--fast"]) == cli.EXIT_SLIPPED
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("replay failed") and "slip" in line
    # the library says the same, and names an operation step as where it slipped
    result = replay.replay_plan(bad, settings=replay.ReplaySettings.fast())
    assert not result.ok and result.slip_mm > 5.0
    assert data["steps"][result.slip_mm_step]["kind"] == "operation"


def test_single_grasp_under_the_operations_fails(good_plan_file):
    """The right gripper opens before the first operation: the left grasp alone turns the board
    beyond 3 degrees under the cutting forces."""
    data = json.loads(good_plan_file.read_text())
    steps = data["steps"]
    k = next(i for i, s in enumerate(steps) if s["kind"] == "operation")
    traj = steps[k]["trajectory"]
    t0, q0, pose0, w = traj["t"][0], traj["q"][0], traj["object_pose"][0], traj["gripper_width"][0]
    release = {"kind": "release", "arm": "right", "op": None,
               "configuration": steps[k]["configuration"],
               "trajectory": {"t": [t0, t0], "q": [q0, q0], "object_pose": [pose0, pose0],
                              "gripper_width": [w, [w[0], 0.08]]}}
    later = copy.deepcopy(steps[k:])
    for step in later:
        for width in step["trajectory"]["gripper_width"]:
            width[1] = 0.08
    data["steps"] = steps[:k] + [release] + later
    bad = good_plan_file.with_name("single.json")
    bad.write_text(json.dumps(data))
    result = replay.replay_plan(bad, fast=True)
    assert result.verdict == "failed", result.summary()
    assert result.slip_mm > 5.0 or result.slip_deg > 3.0
    assert data["steps"][result.slip_deg_step]["kind"] == "operation"


def test_links_touching_the_object_are_named(good_plan_file):
    """A board 1.5x larger than planned: the hands run into it as they take their grasps."""
    data = json.loads(good_plan_file.read_text())
    data["object"]["extents"] = (1.5 * np.asarray(data["object"]["extents"]) * [1, 1, 0]
                                 + [0, 0, data["object"]["extents"][2]]).tolist()
    result = replay.replay_plan(data | {"robot": data["robot"] | {
        "urdf": str(good_plan_file.parent / data["robot"]["urdf"])}}, fast=True)
    assert not result.ok
    names = {t.body for t in result.touching}
    assert names and all("finger" not in n for n in names)
    assert any(n.endswith("panda_hand") for n in names), names
    assert data["steps"][result.touching[0].step]["kind"] in ("approach", "close")


def test_old_schema_is_a_clear_error(good_plan_file, capsys):
    folder = good_plan_file.parent
    data = json.loads(good_plan_file.read_text())
    old = folder / "old.json"
    old.write_text(json.dumps(data | {"schema": "jaxforce.plan/1"}))
    with pytest.raises(ValueError, match=r"old\.json.*'jaxforce\.plan/1'.*'jaxforce\.plan/2'"):
        replay.replay_plan(old)
    legacy = folder / "legacy.json"
    data.pop("schema")
    legacy.write_text(json.dumps(data))
    assert cli.main(["replay", str(legacy)]) == 2
    err = capsys.readouterr().err
    assert "legacy.json" in err and "jaxforce.plan/2" in err


def test_bad_plan_fields_are_named(good_plan_file):
    data = json.loads(good_plan_file.read_text())
    data["steps"][1]["trajectory"]["q"][0] = [0.0] * 13
    with pytest.raises(ValueError, match=r"steps\[1\]\.trajectory\.q"):
        replay.load_plan_dict(data)
    data = json.loads(good_plan_file.read_text())
    data["robot"]["urdf"] = "missing.urdf"
    with pytest.raises(ValueError, match="missing.urdf"):
        replay.build_replay_scene(data)
