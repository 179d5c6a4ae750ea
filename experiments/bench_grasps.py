"""Grasp sampling, IK reachability and dual-arm configurations in the default scene.

The default scene: the wooden board (``Object.board()``) held at ``default_object_poses`` in front
of the bundled two-Panda robot. Prints grasps sampled per second, IK targets solved per second,
what dominates, and the fractions of grasps each arm reaches; writes JSON and
``figures/grasps.png``. The default size, 500 grasps and their reachability over 8 poses for both
arms, takes under a minute on 2 CPU cores.

    python experiments/bench_grasps.py [--quick] [--seed 0] [--grasps 500] [--poses 8]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.common import (
    add_common_arguments,
    device_string,
    format_table,
    outputs,
    write_json,
)  # noqa: E402
from jaxforce import grasps as G  # noqa: E402
from jaxforce import kinematics as K  # noqa: E402
from jaxforce.objects import Object  # noqa: E402


def main(argv=None):
    parser = add_common_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    parser.add_argument(
        "--grasps", type=int, default=None, help="grasps to sample (default 500, quick 60)"
    )
    parser.add_argument("--poses", type=int, default=None, help="object poses (default 8, quick 2)")
    args = parser.parse_args(argv)
    n_grasps = args.grasps or (60 if args.quick else 500)
    n_poses = args.poses or (2 if args.quick else 8)
    out = outputs("bench_grasps", args)
    progress = not args.no_progress

    obj = Object.board()
    gripper = G.Gripper()
    robot = K.default_robot()
    times, cpu = {}, {}

    def stage(name, t, c):
        times[name] = time.perf_counter() - t
        cpu[name] = time.process_time() - c

    t, c = time.perf_counter(), time.process_time()
    grasps = G.sample_grasps(obj, gripper, n_grasps, seed=args.seed)
    stage("sample grasps", t, c)

    poses = K.default_object_poses(obj, n_poses)
    settings = K.IKSettings(seed=args.seed)
    with tempfile.TemporaryDirectory() as cache:
        t, c = time.perf_counter(), time.process_time()
        reach = K.reachability(
            robot, poses, grasps, settings=settings, cache_dir=cache, progress=progress
        )
        stage("IK (both arms)", t, c)
        t = time.perf_counter()
        K.reachability(robot, poses, grasps, settings=settings, cache_dir=cache, progress=progress)
        t_cached = time.perf_counter() - t

    t, c = time.perf_counter(), time.process_time()
    cfg = G.dual_arm_configurations(obj, gripper, grasps, reach)
    stage("dual-arm configurations", t, c)
    n_sub = min(len(cfg), 2000)
    t, c = time.perf_counter(), time.process_time()
    sub = G.Configurations(cfg.pose_index[:n_sub], cfg.left[:n_sub], cfg.right[:n_sub])
    if n_sub:
        sub.contact_set(gripper, grasps, reach)
    stage(f"contact sets + J^T limits ({n_sub} cfg)", t, c)

    # how many targets the reach bound let through to the IK
    targets = np.einsum("pij,gjk->pgik", poses, grasps.poses).reshape(-1, 4, 4)
    to_ik = {}
    for arm in ("left", "right"):
        test = K._reach_bound(robot.arm(arm)[0], robot.n_dof)
        to_ik[arm] = int((test(targets) | test(targets @ K._FLIP)).sum())
    n_targets = 2 * len(targets)
    pairs = sum(
        int(reach.reachable_left[p].sum()) * int(reach.reachable_right[p].sum())
        for p in range(n_poses)
    )

    y = grasps.poses[:, 1, 3]
    frac = {
        "left": float(reach.reachable_left.mean()),
        "right": float(reach.reachable_right.mean()),
        "left_near_half": float(reach.reachable_left[:, y > 0].mean()),
        "left_far_half": float(reach.reachable_left[:, y < 0].mean()),
        "right_near_half": float(reach.reachable_right[:, y < 0].mean()),
        "right_far_half": float(reach.reachable_right[:, y > 0].mean()),
        "either": float((reach.reachable_left | reach.reachable_right).mean()),
    }
    total = times["sample grasps"] + times["IK (both arms)"]
    device = device_string()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"device: {device}; load average at the end {load:.1f} (wall times inflate on a shared "
        "machine; "
        f"CPU seconds do not)"
    )
    print(
        f"board {obj.mesh.extents.round(3).tolist()} m, {len(grasps)} grasps, {n_poses} poses, "
        f"IK {settings}"
    )
    rows = [
        [name, f"{sec:.2f}", f"{cpu[name]:.2f}", f"{100 * sec / sum(times.values()):.0f}%"]
        for name, sec in times.items()
    ]
    print(format_table(["stage", "wall s", "CPU s", "share of wall"], rows))
    print(f"grasps sampled per second: {len(grasps) / times['sample grasps']:.0f}")
    print(
        f"IK targets per second: {n_targets / times['IK (both arms)']:.0f} "
        f"({n_targets} (pose, grasp, arm) targets, {sum(to_ik.values())} passed the reach bound to "
        "the IK)"
    )
    print(f"cached reachability re-run: {t_cached:.3f} s")
    total_cpu = cpu["sample grasps"] + cpu["IK (both arms)"]
    print(
        f"grasps + reachability: {total:.1f} s wall, {total_cpu:.1f} s CPU "
        f"(target <= 60 s for 500 grasps x 8 poses x 2 arms)"
    )
    print(f"dominant stage: {max(times, key=times.get)}")
    print(
        "fraction of (pose, grasp) reachable: " + ", ".join(f"{k} {v:.2f}" for k, v in frac.items())
    )
    print(
        f"dual-arm configurations: {len(cfg)} valid of {pairs} (pose, left, right) with both "
        "reachable "
        f"({pairs - len(cfg)} excluded by gripper collision or left == right); per pose "
        f"{np.bincount(cfg.pose_index, minlength=n_poses).tolist()}"
    )

    figure = None
    if len(cfg):
        at0 = np.nonzero(cfg.pose_index == 0)[0]
        pick = at0 if len(at0) else np.arange(len(cfg))
        # show a representative pair: each gripper on its own arm's half (left = +y), far apart
        cl, cr = grasps.poses[cfg.left[pick], :3, 3], grasps.poses[cfg.right[pick], :3, 3]
        score = np.linalg.norm(cl - cr, axis=1) + (cl[:, 1] - cr[:, 1])
        best = pick[int(np.argmax(score))]
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from jaxforce.plots import plot_grasps

        fig = plt.figure(figsize=(13, 6))
        for k, (elev, azim) in enumerate(((25, -60), (90, -90))):
            ax = fig.add_subplot(1, 2, k + 1, projection="3d")
            plot_grasps(
                obj, grasps, configuration=(cfg.left[best], cfg.right[best]), ax=ax, gripper=gripper
            )
            ax.view_init(elev=elev, azim=azim)
            if elev == 90:
                ax.set_zticks([])
                ax.set_zlabel("")
        fig.suptitle(
            f"{len(grasps)} antipodal grasps on the board (object frame; the robot stands at -x, "
            f"left arm +y); one dual-arm configuration at pose {cfg.pose_index[best]}"
        )
        figure = out.figure("grasps")
        figure.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(figure, dpi=110, bbox_inches="tight")
        plt.close(fig)
        print(f"figure: {figure}")

    write_json(
        out.json,
        {
            "device": device,
            "seed": args.seed,
            "quick": args.quick,
            "n_grasps": len(grasps),
            "n_poses": n_poses,
            "ik_settings": vars(settings) if hasattr(settings, "__dict__") else str(settings),
            "seconds": times,
            "cpu_seconds": cpu,
            "load_average": load,
            "seconds_cached_reachability": t_cached,
            "grasps_per_second": len(grasps) / times["sample grasps"],
            "ik_targets_per_second": n_targets / times["IK (both arms)"],
            "targets": n_targets,
            "targets_to_ik": to_ik,
            "reachable_fraction": frac,
            "n_configurations": len(cfg),
            "n_pairs_both_reachable": pairs,
            "figure": str(figure) if figure else None,
        },
    )
    print(f"json: {out.json}")


if __name__ == "__main__":
    main()
