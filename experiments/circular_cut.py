"""The thesis's Fig. 5.3 task: a circle of 20 cutting forces on a board, planned end to end.

The default task (``tasks.default_task()``): the DP plan against the greedy and naive baselines
(gripper moves, each gripper counted separately), the time per planning stage (the thesis's
Table 5.2 breakdown), and ``figures/circular_cut.png``: the board from above with the forces and
the plan's grasps, and the feasibility matrix with the DP path (and the baselines) drawn on it.

IK results are cached on disk by ``jaxforce.kinematics``; a full run uses a fresh cache folder so
that the IK time in the table is a cold one (``--warm-cache`` to reuse the default cache).

    python experiments/circular_cut.py [--quick] [--seed 0] [--out PATH.json]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

SCRIPT = "circular_cut"
# Quick runs: few grasps and the first few cuts. With the arms' joint-torque rows a CPU solves
# only a few hundred LPs per second, and the first call of each shape compiles for ~a minute.
QUICK_GRASPS, QUICK_OPS = 16, 6
STAGES = ("sampling", "ik", "configurations", "stability", "dp", "transitions")


def summarize(task, plan, info) -> dict:
    """Moves of DP / greedy / naive and the stage times of one planned task (JSON-ready)."""
    seqs = info["sequences"]
    timings = {k: float(v) for k, v in plan.timings.items()}
    total = sum(timings.values())
    n_states = int(np.asarray(info["stable"]).reshape(len(task.operations), -1).any(axis=0).sum())
    return {
        "task": task.name,
        "object": task.object.name,
        "mass_kg": float(task.object.mass),
        "n_operations": len(task.operations),
        "kinds": sorted(set(task.operations.kinds)),
        "model": task.model,
        "n_grasps": len(plan.grasps),
        "n_poses": int(plan.n_task_poses),
        "n_configurations": int(plan.n_configurations),
        "n_useful_configurations": n_states,
        "moves": {
            "dp": int(plan.gripper_moves),  # executable plan (after lazy re-planning of regrasps)
            "dp_tensor": int(seqs["dp"].cost),  # DP optimum on the feasibility tensor
            "greedy": int(seqs["greedy"].cost),
            "naive": int(seqs["naive"].cost),
        },
        "baselines_from_plan": {k: int(v) for k, v in plan.baselines.items()},
        "greedy_executable": bool((plan.baselines_executable or {}).get("greedy", False)),
        "distinct_configurations": {
            name: len({tuple(c) for c in np.asarray(s.configs).tolist()})
            for name, s in seqs.items()
        },
        # "dp": the executable plan; "dp_tensor": the DP optimum before lazy re-planning
        "min_margin": {
            "dp": float(plan.min_margin),
            "dp_tensor": float(seqs["dp"].min_margin),
            "greedy": float(seqs["greedy"].min_margin),
            "naive": float(seqs["naive"].min_margin),
        },
        "pose_changes": int(plan.pose_changes),
        "replans": int(plan.replans),
        "transitions": [
            {
                "before_op": int(t.before_op),
                "steps": [list(map(str, s)) for s in t.steps],
                "hold_margins": [float(m) for m in t.hold_margins],
            }
            for t in plan.transitions
        ],
        "configurations": np.asarray(plan.configurations).tolist(),
        "sequences": {k: np.asarray(s.configs).tolist() for k, s in seqs.items()},
        "timings_s": timings,
        "total_s": total,
        "wall_s": float(info["wall_s"]),
        "dp_alone_s": float(info["dp_s"]),
        "share": {
            "stability": timings.get("stability", 0.0) / total,
            "dp": timings.get("dp", 0.0) / total,
            "stable_sequence_search": (timings.get("stability", 0.0) + timings.get("dp", 0.0))
            / total,
        },
    }


def moves_table(rows) -> str:
    return common.format_table(
        [
            "task",
            "ops",
            "configs",
            "DP (executable)",
            "DP (tensor)",
            "greedy",
            "naive",
            "DP min margin",
        ],
        [
            [
                r["task"],
                r["n_operations"],
                r["n_configurations"],
                r["moves"]["dp"],
                r["moves"]["dp_tensor"],
                r["moves"]["greedy"],
                r["moves"]["naive"],
                f"{r['min_margin']['dp']:.2f}",
            ]
            for r in rows
        ],
    )


def timing_table(rows) -> str:
    return common.format_table(
        ["task"] + [f"{s} [s]" for s in STAGES] + ["total [s]", "stability+DP share"],
        [
            [r["task"]]
            + [f"{r['timings_s'].get(s, 0.0):.2f}" for s in STAGES]
            + [f"{r['total_s']:.1f}", f"{100 * r['share']['stable_sequence_search']:.0f}%"]
            for r in rows
        ],
    )


def main(argv=None):
    parser = common.add_common_arguments(
        argparse.ArgumentParser(description=__doc__.splitlines()[0])
    )
    parser.add_argument(
        "--grasps", type=int, help="candidate grasps per arm (default: the task's, 100; quick 16)"
    )
    parser.add_argument(
        "--ops", type=int, help="plan only the first OPS operations (default all 20; quick 6)"
    )
    parser.add_argument(
        "--warm-cache", action="store_true", help="reuse the default IK cache (quick runs do)"
    )
    args = parser.parse_args(argv)
    out = common.outputs(SCRIPT, args)
    progress = not args.no_progress

    from jaxforce import plots

    task = common.load_builtin_task("circular_cut")
    task = task.replace(
        seed=args.seed, n_grasps=args.grasps or (QUICK_GRASPS if args.quick else task.n_grasps)
    )
    n_ops = args.ops or (QUICK_OPS if args.quick else len(task.operations))
    if n_ops < len(task.operations):
        task = task.replace(operations=task.operations[:n_ops])
    cache = None if (args.quick or args.warm_cache) else tempfile.mkdtemp(prefix="jaxforce-ik-")
    plan, info = common.plan_with_tensor(task, progress=progress, cache_dir=cache)
    row = summarize(task, plan, info)
    start = time.perf_counter()
    seqs = info["sequences"]
    fig = plots.plot_plan(
        task,
        plan,
        info["stable"],
        margin=info["margin"],
        sequences={"greedy": seqs["greedy"].configs, "naive": seqs["naive"].configs},
    )
    path = plots.save_figure(fig, out.figure("circular_cut"))
    row["figure_s"] = time.perf_counter() - start
    # What ``jaxforce plan`` draws (no tensor at hand: the plan's own configurations are
    # re-checked against every operation).
    cli = plots.save_plan_figure(task, plan, out.figure("circular_cut_cli"))
    result = {
        "script": SCRIPT,
        "device": common.device_string(),
        "quick": bool(args.quick),
        "seed": args.seed,
        "cold_ik_cache": cache is not None,
        "result": row,
        "figures": [str(path), str(cli)],
    }
    common.write_json(out.json, result)
    print(report(result))
    print(f"wrote {out.json}, {path} and {cli}")
    return result


def report(result) -> str:
    r = result["result"]
    lines = [
        f"device: {result['device']}; IK cache {'cold' if result['cold_ik_cache'] else 'warm'}",
        "",
        moves_table([r]),
        "",
        timing_table([r]),
        "",
        f"DP alone (compiled) {1e3 * r['dp_alone_s']:.1f} ms; {r['replans']} re-plans; "
        f"{len(r['transitions'])} configuration changes:",
    ]
    for t in r["transitions"]:
        lines.append(
            f"  before op {t['before_op']}: "
            + "; ".join(" ".join(s) for s in t["steps"])
            + f"  (hold margins {', '.join(f'{m:.2f}' for m in t['hold_margins'])})"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
