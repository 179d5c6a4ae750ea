"""``jaxforce plan``: the default task end to end at a small size, bad input as a clear error."""

import json
import os
import subprocess
import sys

import pytest

from jaxforce import cli

DEFAULT_TASK_SIZE = ["--grasps", "20"]  # CI-sized; the built-in default is 100 per arm


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXFORCE_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.mark.slow
def test_plan_default_task_end_to_end(tmp_path, cache, capsys):
    out = tmp_path / "out"
    rc = cli.main(["plan", *DEFAULT_TASK_SIZE, "--out", str(out), "--quiet"])
    printed = capsys.readouterr().out
    assert rc == 0
    plan = json.loads((out / "plan.json").read_text())
    assert (out / "plan.png").stat().st_size > 10_000
    assert len(plan["configurations"]) == 20  # one per cutting force of the circle
    assert all(c["margin"] >= 1.0 for c in plan["configurations"])
    moves = plan["gripper_moves"]
    # The DP is minimal over sequences whose regrasps can be made in the air: never above an
    # executable greedy sequence (baselines are planned on the tensor alone, see Plan).
    if plan["baselines_executable"]["greedy"]:
        assert moves <= plan["baselines"]["greedy"]
    assert moves <= plan["baselines"]["naive"]
    assert set(plan["timings"]) >= {"sampling", "ik", "stability", "dp", "transitions"}
    assert len(plan["transitions"]) == sum(
        (a["pose"], a["left"], a["right"]) != (b["pose"], b["left"], b["right"])
        for a, b in zip(plan["configurations"], plan["configurations"][1:]))
    assert f"gripper moves: {moves} (DP)" in printed and "timings [s]:" in printed
    # the command keeps its XLA compilations on disk for the next run
    assert any((cache / "xla").iterdir())


def test_bad_task_file_is_a_clear_error(tmp_path, cache, capsys):
    task = tmp_path / "bad.toml"
    task.write_text('name = "bad"\n[object]\nshape = "box"\nextents = [0.4, 0.3, 0.02]\n'
                    'density = 600.0\n[gripper]\nmu = 0.0\n[[operations]]\ntype = "puncture"\n'
                    'points = [[0, 0, 0.01]]\n')
    rc = cli.main(["plan", str(task), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("jaxforce: error:") and "[gripper] mu" in err
    assert err.splitlines()[1].startswith("  hint: ") and "Traceback" not in err
    assert not (tmp_path / "out").exists()  # checked, not made, before the task is read


def test_the_compile_cache_keeps_quick_programs(tmp_path):
    """Every compilation is kept, however quick: a plan's ~50 small programs were compiled again
    in each new process while only those over 0.5 s were (a fresh process: jax's configuration
    is global)."""
    code = ("import jax, jax.numpy as jnp; from jaxforce import cli; cli._enable_compile_cache(); "
            "jax.jit(lambda x: 2 * x + 1)(jnp.arange(3.0)).block_until_ready()")
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    subprocess.run([sys.executable, "-c", code], env={**env, "JAXFORCE_CACHE": str(tmp_path)},
                   check=True)
    assert len(list((tmp_path / "xla").iterdir())) >= 1
