"""The physics replay of whole plans (jaxforce.replay): good and bad plans, bad files."""

import json

import numpy as np
import pytest

from contract_plan import contract_plan, station_urdf
from jaxforce import cli, planner, replay, tasks

# The default plan's first operations (no regrasp), replayed with the fast settings.
GOOD_OPERATIONS = [0, 1, 2]


@pytest.fixture(scope="module")
def default_plan(tmp_path_factory):
    task = tasks.default_task()
    plan = planner.plan_task(task, progress=False)
    folder = tmp_path_factory.mktemp("replay")
    station_urdf(folder / "robot.urdf")
    return task, plan, folder


@pytest.fixture(scope="module")
def good_plan_file(default_plan):
    task, plan, folder = default_plan
    path = folder / "good.json"
    path.write_text(json.dumps(contract_plan(plan, task, "robot.urdf", operations=GOOD_OPERATIONS)))
    return path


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
    """The same plan with every operation force 8x: the grasps cannot hold (margins 1.2-3.1)."""
    data = json.loads(good_plan_file.read_text())
    for op in data["operations"]:
        for key in ("force", "torque"):
            op[key] = (8 * np.asarray(op[key])).tolist()
        op["primitives"] = (8 * np.asarray(op["primitives"])).tolist()
    bad = good_plan_file.with_name("overloaded.json")
    bad.write_text(json.dumps(data))
    assert cli.main(["replay", str(bad), "--fast"]) == 1
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("replay failed") and "slip" in line
    # the library says the same, and names an operation step as where it slipped
    result = replay.replay_plan(bad, settings=replay.ReplaySettings.fast())
    assert not result.ok and result.slip_mm > 5.0
    assert data["steps"][result.slip_mm_step]["kind"] == "operation"


def test_regrasp_without_its_intermediate_pose_fails(default_plan):
    """The default plan regrasps the right arm before operation 11 at an intermediate pose; at
    the task pose instead, the replay fails."""
    task, plan, folder = default_plan
    before = [int(t.before_op) for t in plan.transitions]
    assert before, "the default plan has a regrasp"
    i = before[0]
    assert any(s[0] == "move_object" for s in plan.transitions[0].steps)
    data = contract_plan(plan, task, "robot.urdf", operations=[0, i], object_moves=False)
    path = folder / "no_intermediate.json"
    path.write_text(json.dumps(data))
    result = replay.replay_plan(path, fast=True)
    assert result.verdict == "failed", result.summary()
    assert result.slip_mm > 5.0 or result.slip_deg > 3.0


def test_old_schema_is_a_clear_error(default_plan, capsys):
    _, plan, folder = default_plan
    old = folder / "old.json"
    old.write_text(json.dumps(plan.to_dict() | {"schema": "jaxforce.plan/1"}))
    with pytest.raises(ValueError, match=r"old\.json.*'jaxforce\.plan/1'.*'jaxforce\.plan/2'"):
        replay.replay_plan(old)
    legacy = folder / "legacy.json"
    data = plan.to_dict()
    data.pop("schema", None)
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
