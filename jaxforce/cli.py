"""The ``jaxforce`` command line: ``jaxforce plan [TASK.toml]``."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

__all__ = ["main"]


def _parser():
    parser = argparse.ArgumentParser(
        prog="jaxforce",
        description="Plan how a dual-arm robot holds an object under forceful operations.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    plan = sub.add_parser("plan", help="plan grasps and regrasps for a task (default: the built-in circular cut)")
    plan.add_argument("task", nargs="?", help="TOML task file; omit for the built-in circular cut on a board")
    plan.add_argument("--out", default="jaxforce-out", help="output folder for plan JSON and figure (default: %(default)s)")
    plan.add_argument("--grasps", type=int, help="candidate grasps per arm (overrides the task)")
    plan.add_argument("--poses", type=int, help="candidate object poses (overrides the task)")
    plan.add_argument("--model", choices=("conic", "ideal"), help="force model (overrides the task)")
    plan.add_argument("--seed", type=int, help="sampling seed (overrides the task)")
    plan.add_argument("--no-figure", action="store_true", help="skip the plan figure")
    plan.add_argument("--quiet", action="store_true", help="no progress bars")
    plan.add_argument("--no-compile-cache", action="store_true",
                      help="do not keep XLA compilations on disk (default: $JAXFORCE_CACHE/xla, "
                           "or ~/.cache/jaxforce/xla)")
    _add_replay_parser(sub)
    return parser


def _add_replay_parser(sub):
    replay = sub.add_parser("replay", help="replay a plan.json in MuJoCo physics; exit 0 if it holds, 1 if it slips")
    replay.add_argument("plan", help="plan.json written by `jaxforce plan` (schema jaxforce.plan/2)")
    replay.add_argument("--video", help="write the replay to a .gif, .mp4 or .png (frame strip)")
    replay.add_argument("--fast", action="store_true", help="coarser steps and short holds")


def _replay(args) -> int:
    from . import replay

    result = replay.replay_plan(args.plan, fast=args.fast, video=args.video)
    print(result.summary())
    return 0 if result.ok else 1


# Cache every compilation, however quick: besides the solvers a plan compiles ~50 small programs,
# and at a 0.5 s minimum each new process compiled those again. On the 2-core CPU a repeated
# `jaxforce plan` took 9.6 s instead of 12.3 (four interleaved rounds), and the cache holds 56
# programs in 820 KB instead of 5 in 516 KB (experiments/solver_notes.md, fifty-eighth session).
COMPILE_CACHE_MIN_SECONDS = 0.0


def _enable_compile_cache():
    """Keep XLA's compiled solvers on disk between runs: on a small CPU compiling takes a good
    share of a plan's time. Only the command does this; the library leaves the user's JAX
    configuration alone. A cache the user configured (``JAX_COMPILATION_CACHE_DIR``) wins."""
    import jax

    from .kinematics import default_cache_dir

    if jax.config.jax_compilation_cache_dir:
        return
    jax.config.update("jax_compilation_cache_dir", str(default_cache_dir() / "xla"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", COMPILE_CACHE_MIN_SECONDS)


def _load(args):
    from .tasks import default_task, load_task

    task = load_task(args.task) if args.task else default_task()
    overrides = {k: v for k, v in (("n_grasps", args.grasps), ("n_poses", args.poses), ("model", args.model),
                                   ("seed", args.seed)) if v is not None}
    return task.replace(**overrides) if overrides else task


def format_plan(task, summary: dict) -> str:
    """A readable table of a plan's JSON summary."""
    lines = [f"task {task.name!r}: {len(task.operations)} operations on {task.object.name!r} "
             f"({task.object.mass:.2f} kg), {task.model} model, {task.n_grasps} grasps per arm, "
             f"{task.n_poses} object pose(s)", ""]
    lines.append(f"{'op':>3} {'kind':<9} {'pose':>4} {'left':>5} {'right':>5} {'margin':>7}")
    previous = None
    for i, c in enumerate(summary["configurations"]):
        key = (c["pose"], c["left"], c["right"])
        mark = "" if previous is None or key == previous else "  <- regrasp"
        lines.append(f"{i:>3} {task.operations.kinds[i]:<9} {c['pose']:>4} {c['left']:>5} {c['right']:>5} "
                     f"{c['margin']:>7.3f}{mark}")
        previous = key
    lines.append("")
    base = summary.get("baselines", {})
    moves = f"gripper moves: {summary['gripper_moves']} (DP)"
    executable = summary.get("baselines_executable", {})
    if base:
        moves += ", " + ", ".join(
            f"{k} {v}" + ("" if executable.get(k, True) else " (not executable: a regrasp in the air fails)")
            for k, v in base.items())
    lines.append(moves)
    for t in summary["transitions"]:
        steps = "; ".join(" ".join(str(x) for x in s) if isinstance(s, (list, tuple)) else str(s)
                          for s in t.get("steps", []))
        lines.append(f"  before op {t.get('before_op', '?')}: {steps}")
    lines.append("")
    lines.append("timings [s]: " + ", ".join(f"{k} {v:.2f}" for k, v in summary["timings"].items()))
    return "\n".join(lines)


def _plan(args) -> int:
    from . import planner

    start = time.perf_counter()
    if not args.no_compile_cache:
        _enable_compile_cache()
    task = _load(args)
    plan = planner.plan_task(task, progress=not args.quiet)
    summary = plan.to_dict()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "plan.json").write_text(json.dumps(summary, indent=2))
    if not args.no_figure:
        from . import plots

        baselines = {k: plan.sequences[k].configs for k in ("greedy", "naive")} if plan.sequences else None
        plots.save_plan_figure(task, plan, out / "plan.png", plan.stable, margin=plan.margin, sequences=baselines)
    print(format_plan(task, summary))
    print(f"total {time.perf_counter() - start:.1f} s; wrote {out / 'plan.json'}"
          + ("" if args.no_figure else f" and {out / 'plan.png'}"))
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "plan":
            return _plan(args)
        if args.command == "replay":
            return _replay(args)
    except ValueError as e:  # bad input of any kind: a clear message, no traceback
        from .planner import InfeasibleTaskError

        kind = "infeasible task" if isinstance(e, InfeasibleTaskError) else "error"
        print(f"jaxforce: {kind}: {e}", file=sys.stderr)
        return 2
    return 1


if __name__ == "__main__":
    sys.exit(main())
