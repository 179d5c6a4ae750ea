"""Collision checks of every configuration of the default task: python-fcl vs MuJoCo.

The default task's dual-arm configurations (reachable grasp pairs whose grippers do not
intersect) with their IK solutions are checked for every category of ``jaxforce.collisions``,
once by the library (python-fcl) and once by MuJoCo's collision pipeline on a model of the same
meshes (its URDF import, ``mj_kinematics`` + ``mj_collision`` per configuration; the model of
tests/collision_reference.py). Prints the setup and check times of both, their ratio, how many
configurations each category removes and whether both agree; also the time of one
``state_in_collision`` call (both arms moved since the last call, or only one). Batches of at
least ``collisions.PARALLEL_MIN_STATES`` states are split over forked processes, one per core:
such a batch is also timed in one process, and both reports must be equal. Target: all
configurations in at most 2 s on the 2-core CPU.

    python experiments/bench_collisions.py [--quick] [--grasps 100] [--repeat 3] [--table]
        [--no-mujoco]

``--grasps 1000 --no-mujoco --out experiments/results/bench_collisions_1000.json``: the
1,000-grasp plan's collision stage (MuJoCo would take minutes there).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from collision_reference import CATEGORIES, MujocoScene  # noqa: E402
from experiments.common import (  # noqa: E402
    add_common_arguments,
    device_string,
    format_table,
    outputs,
    write_json,
)
from jaxforce import collisions as C  # noqa: E402
from jaxforce import grasps as G  # noqa: E402
from jaxforce import kinematics as K  # noqa: E402
from jaxforce.tasks import default_task  # noqa: E402


def main(argv=None):
    parser = add_common_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    parser.add_argument("--grasps", type=int, default=None,
                        help="grasps per arm (default: the task's 100; quick 30)")
    parser.add_argument("--repeat", type=int, default=None, help="timed runs (default 3, quick 1)")
    parser.add_argument("--no-mujoco", action="store_true",
                        help="skip the MuJoCo reference (python-fcl timings only)")
    parser.add_argument("--table", action="store_true",
                        help="a table under the board (the [scene] default: top at z = 0.70 m)")
    args = parser.parse_args(argv)
    out = outputs("bench_collisions", args)
    task = default_task()
    if args.table:
        task = task.replace(table=((0.55, 0.0, 0.70), (0.6, 0.8)))
    n_grasps = args.grasps or (30 if args.quick else task.n_grasps)
    repeat = args.repeat or (1 if args.quick else 3)
    obj = task.object
    grasps = G.sample_grasps(obj, task.gripper, n_grasps, seed=task.seed)
    robot = task.load_robot(lazy=False)
    poses = K.default_object_poses(obj, task.n_poses)
    with tempfile.TemporaryDirectory() as cache:
        reach = K.reachability(robot, poses, grasps, cache_dir=cache,
                               progress=not args.no_progress)
    configs = G.dual_arm_configurations(obj, task.gripper, grasps, reach)
    p, left, right = configs.pose_index, configs.left, configs.right
    states = (reach.q_left[p, left], reach.q_right[p, right], reach.object_poses[p],
              np.stack([grasps.widths[left], grasps.widths[right]], axis=1))
    n = len(p)

    t = time.perf_counter()
    scene = C.collision_scene(robot, obj, task.operations, table=task.table,
                              tool_radius=task.tool_radius, tool_length=task.tool_length,
                              gripper=task.gripper)
    fcl_setup = time.perf_counter() - t
    fcl_times = []
    for _ in range(repeat):
        t = time.perf_counter()
        report = scene.configuration_collisions(*states)
        fcl_times.append(time.perf_counter() - t)
    workers = C.workers_for(n)
    one_process_times = []
    if workers > 1:  # the same batch in this process alone
        saved, C.PARALLEL_MIN_STATES = C.PARALLEL_MIN_STATES, n + 1
        try:
            for _ in range(repeat):
                t = time.perf_counter()
                alone = scene.configuration_collisions(*states)
                one_process_times.append(time.perf_counter() - t)
        finally:
            C.PARALLEL_MIN_STATES = saved
        for field, value in report._asdict().items():
            if not np.array_equal(getattr(alone, field), value):
                raise AssertionError(f"{field}: one process and {workers} processes disagree")
    # one state at a time: both arms new in every call (shuffled), then the right arm held still
    k = min(n, 200)
    order = np.random.default_rng(args.seed).permutation(n)[:k]
    t = time.perf_counter()
    for i in order:
        scene.state_in_collision(*(s[i] for s in states))
    single = (time.perf_counter() - t) / k
    t = time.perf_counter()
    for i in order:
        scene.state_in_collision(states[0][i], states[1][0], states[2][i],
                                 [states[3][i, 0], states[3][0, 1]], holding=("left",))
    one_arm = (time.perf_counter() - t) / k

    if args.no_mujoco:
        return _report_fcl_only(args, out, n_grasps, n, repeat, report, fcl_setup, fcl_times,
                                workers, one_process_times, single, one_arm)
    with tempfile.TemporaryDirectory() as folder:
        t = time.perf_counter()
        reference = MujocoScene(robot, obj, scene, Path(folder))
        mj_setup = time.perf_counter() - t
        mj_times, raw_times = [], []
        for _ in range(repeat):
            t = time.perf_counter()
            mj = [reference.collisions(*(s[i] for s in states)) for i in range(n)]
            mj_times.append(time.perf_counter() - t)
            t = time.perf_counter()
            for i in range(n):  # MuJoCo's part alone: placing the state, finding its contacts
                reference.set_state(*(s[i] for s in states))
                mujoco.mj_collision(reference.model, reference.data)
            raw_times.append(time.perf_counter() - t)
    fcl_best, mj_best, raw_best = min(fcl_times), min(mj_times), min(raw_times)

    rows, counts = [], {}
    for c in CATEGORIES + ("in_collision",):
        mine = getattr(report, c)
        theirs = (np.array([any(m.values()) for m in mj]) if c == "in_collision"
                  else np.array([m[c] for m in mj]))
        counts[c] = {"fcl": int(mine.sum()), "mujoco": int(theirs.sum()),
                     "disagree": int(np.count_nonzero(mine != theirs))}
        rows.append([c, counts[c]["fcl"], counts[c]["mujoco"], counts[c]["disagree"]])
    device = device_string()
    print(f"device: {device}")
    print(f"default task, {n_grasps} grasps per arm: {n} configurations to check\n")
    print(format_table(["library", "setup [s]", "check all [s]", "per config [us]", "vs fcl"], [
        [f"python-fcl (jaxforce.collisions), {workers} process(es)", fcl_setup, fcl_best,
         1e6 * fcl_best / n, 1.0],
        *_one_process_rows(one_process_times, n, fcl_best),
        ["MuJoCo mj_kinematics + mj_collision", mj_setup, mj_best, 1e6 * mj_best / n,
         mj_best / fcl_best],
        ["  of which MuJoCo itself (contacts not sorted)", "", raw_best, 1e6 * raw_best / n,
         raw_best / fcl_best],
    ]))
    print(f"\nstate_in_collision, one state: {1e6 * single:.0f} us with both arms moved, "
          f"{1e6 * one_arm:.0f} us with one")
    print("\nconfigurations in collision, by category:")
    print(format_table(["category", "fcl", "MuJoCo", "disagree"], rows))
    write_json(out.json, {
        "device": device, "quick": args.quick, "table": args.table, "n_grasps": n_grasps,
        "n_configurations": n,
        "repeat": repeat,
        "fcl": {"setup_s": fcl_setup, "check_s": fcl_times, "best_s": fcl_best,
                "workers": workers, "one_process_check_s": one_process_times,
                "state_in_collision_s": single, "state_in_collision_one_arm_s": one_arm},
        "mujoco": {"setup_s": mj_setup, "check_s": mj_times, "best_s": mj_best,
                   "kinematics_and_collision_only_s": raw_best},
        "mujoco_over_fcl": mj_best / fcl_best,
        "counts": counts,
        "target_s": 2.0,
    })
    print(f"\nwrote {out.json}")


def _one_process_rows(times, n, best):
    if not times:
        return []
    alone = min(times)
    return [["  the same batch in one process", "", alone, 1e6 * alone / n, alone / best]]


def _report_fcl_only(args, out, n_grasps, n, repeat, report, setup, times, workers,
                     one_process_times, single, one_arm):
    device = device_string()
    best = min(times)
    print(f"device: {device}")
    print(f"default task, {n_grasps} grasps per arm: {n} configurations to check\n")
    print(format_table(["library", "setup [s]", "check all [s]", "per config [us]", "vs fcl"], [
        [f"python-fcl (jaxforce.collisions), {workers} process(es)", setup, best,
         1e6 * best / n, 1.0],
        *_one_process_rows(one_process_times, n, best)]))
    print(f"\nstate_in_collision, one state: {1e6 * single:.0f} us with both arms moved, "
          f"{1e6 * one_arm:.0f} us with one")
    counts = {c: {"fcl": int(getattr(report, c).sum())} for c in CATEGORIES + ("in_collision",)}
    print("\nconfigurations in collision, by category:")
    print(format_table(["category", "fcl"], [[c, v["fcl"]] for c, v in counts.items()]))
    write_json(out.json, {
        "device": device, "quick": args.quick, "table": args.table, "n_grasps": n_grasps,
        "n_configurations": n, "repeat": repeat,
        "fcl": {"setup_s": setup, "check_s": times, "best_s": best, "workers": workers,
                "one_process_check_s": one_process_times, "state_in_collision_s": single,
                "state_in_collision_one_arm_s": one_arm},
        "counts": counts,
    })
    print(f"\nwrote {out.json}")


if __name__ == "__main__":
    main()
