"""A suite of forceful tasks planned end to end: DP against the greedy and naive baselines.

Tasks: drilling four holes then cutting (``task_files/drill_then_cut.toml``), a 3 x 3 puncturing
grid (``task_files/puncture_grid.toml``), a straight diagonal cut across the board, and the
circular cut (r = 8 cm, 20 forces) on a second shape: a standing wooden disc (a cylinder,
r = 15 cm, 4 cm thick, axis vertical), whose top face the circle fits. For each: gripper moves
(each gripper counted separately) of DP / greedy / naive and the time per planning stage;
``figures/task_suite.png``: bars of moves per task and method.

    python experiments/task_suite.py [--quick] [--seed 0] [--out PATH.json]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
from circular_cut import QUICK_GRASPS, QUICK_OPS, moves_table, summarize, timing_table  # noqa: E402

SCRIPT = "task_suite"
METHODS = (("dp", "DP"), ("greedy", "greedy"), ("naive", "naive"))


def line_cut_task(base):
    """A straight 30 cm diagonal cut across the board's top face, 10 forces."""
    from jaxforce.operations import line_cut

    ops = line_cut((-0.12, -0.09, 0.01), (0.12, 0.09, 0.01), n_forces=10)
    return base.replace(name="line-cut", operations=ops)


def disc_circular_cut_task(base):
    """The default circular cut on a standing wooden disc (r = 15 cm, 4 cm thick, 600 kg/m^3)."""
    from jaxforce.objects import Object
    from jaxforce.operations import circular_cut

    disc = Object.cylinder(0.15, 0.04, density=600.0, name="disc")
    ops = circular_cut((0.0, 0.0, 0.02), 0.08, n_forces=20, half_angle=np.deg2rad(30.0))
    return base.replace(name="circular-cut-disc", object=disc, operations=ops)


TASKS = ("drill-then-cut", "puncture-grid", "line-cut", "circular-cut-disc")


def suite(quick: bool, seed: int, grasps: int | None, names=TASKS):
    """The suite's tasks; quick runs keep the first few operations of each."""
    base = common.load_builtin_task("circular_cut")
    make = {
        "drill-then-cut": lambda: common.load_builtin_task("drill_then_cut"),
        "puncture-grid": lambda: common.load_builtin_task("puncture_grid"),
        "line-cut": lambda: line_cut_task(base),
        "circular-cut-disc": lambda: disc_circular_cut_task(base),
    }
    unknown = set(names) - set(make)
    if unknown:
        raise ValueError(f"unknown task(s) {sorted(unknown)}; expected some of {TASKS}")
    n = grasps or (QUICK_GRASPS if quick else None)
    tasks = []
    for name in names:
        t = make[name]().replace(seed=seed, **({"n_grasps": n} if n else {}))
        if quick and len(t.operations) > QUICK_OPS:
            t = t.replace(operations=t.operations[:QUICK_OPS])
        tasks.append(t)
    return tasks


def main(argv=None):
    parser = common.add_common_arguments(
        argparse.ArgumentParser(description=__doc__.splitlines()[0])
    )
    parser.add_argument(
        "--grasps", type=int, help="candidate grasps per arm (default: each task's; quick 16)"
    )
    parser.add_argument(
        "--tasks", nargs="+", default=list(TASKS), help="tasks to plan (default: all)"
    )
    args = parser.parse_args(argv)
    out = common.outputs(SCRIPT, args)
    progress = not args.no_progress

    from tqdm.auto import tqdm

    from jaxforce import plots
    from jaxforce.planner import InfeasibleTaskError

    rows, failed = [], []
    wall = time.perf_counter()
    bar = tqdm(
        suite(args.quick, args.seed, args.grasps, args.tasks), desc="tasks", disable=not progress
    )
    for task in bar:
        bar.set_postfix_str(task.name)
        try:
            plan, info = common.plan_with_tensor(task, progress=progress)
        except InfeasibleTaskError as e:  # reported, not hidden: the table says which task and why
            failed.append({"task": task.name, "n_grasps": task.n_grasps, "error": str(e)})
            continue
        rows.append(summarize(task, plan, info))
        # partial results after each task: a long run that is stopped keeps what it finished
        common.write_json(
            out.json,
            {
                "script": SCRIPT,
                "device": common.device_string(),
                "quick": bool(args.quick),
                "seed": args.seed,
                "partial": True,
                "tasks": rows,
                "infeasible": failed,
            },
        )
        if not args.quick:
            plots.save_plan_figure(
                task,
                plan,
                out.figure(f"task_suite_{task.name}"),
                info["stable"],
                margin=info["margin"],
                sequences={
                    "greedy": info["sequences"]["greedy"].configs,
                    "naive": info["sequences"]["naive"].configs,
                },
            )
    figures = []
    if rows:
        fig, ax = plots.new_figure(1, 1, size=(7.5, 4.0))
        plots.plot_grouped_bars(
            [r["task"] for r in rows],
            {label: [r["moves"][key] for r in rows] for key, label in METHODS},
            ax=ax,
            ylabel="gripper moves (each gripper counted)",
        )
        ax.set_title(
            f"gripper moves per task ({rows[0]['model']} model, {rows[0]['n_grasps']} grasps per "
            "arm)",
            fontsize=9,
        )
        figures.append(str(plots.save_figure(fig, out.figure("task_suite"))))
    result = {
        "script": SCRIPT,
        "device": common.device_string(),
        "quick": bool(args.quick),
        "seed": args.seed,
        "partial": False,
        "tasks": rows,
        "infeasible": failed,
        "figures": figures,
        "wall_s": time.perf_counter() - wall,
    }
    common.write_json(out.json, result)
    print(report(result))
    print(f"wrote {out.json}" + (f" and {', '.join(figures)}" if figures else ""))
    return result


def report(result) -> str:
    lines = [
        f"device: {result['device']} (IK cache warm where a task was planned before)",
        "",
        moves_table(result["tasks"]),
        "",
        timing_table(result["tasks"]),
    ]
    for f in result["infeasible"]:
        lines.append(f"infeasible: {f['task']} ({f['n_grasps']} grasps per arm): {f['error']}")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
