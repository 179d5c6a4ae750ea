"""The ``jaxforce`` command line: ``jaxforce plan [TASK.toml]`` and ``jaxforce cache clear|info``.

A user's mistake (a bad task file, an infeasible task, an unusable ``--out``) is one line on
stderr plus a hint, with exit status 2; Ctrl-C prints "interrupted" and exits 130. ``--debug``
adds the traceback. Progress goes to stderr: bars and a live stage line on a terminal, one line
per finished stage otherwise (a log).
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import threading
import time
import traceback
import warnings
from pathlib import Path

__all__ = ["main"]

EXIT_USER_ERROR = 2
EXIT_SLIPPED = 3  # `jaxforce replay`: the object slipped or a link touched it
EXIT_INTERRUPTED = 130

TASK_HINT = "see the README's task-file section, or jaxforce/task_files/*.toml for examples"
INFEASIBLE_HINT = "try more candidates (--grasps, --poses), smaller forces, or --model ideal"


def _parser():
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", help="show the traceback of any error")
    parser = argparse.ArgumentParser(
        prog="jaxforce",
        description="Plan how a dual-arm robot holds an object under forceful operations.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    plan = sub.add_parser("plan", parents=[common], help="plan grasps and regrasps for a task "
                          "(default: the built-in circular cut)")
    plan.add_argument("task", nargs="?",
                      help="TOML task file; omit for the built-in circular cut on a board")
    plan.add_argument("--out", default="jaxforce-out",
                      help="output folder for plan JSON and figure (default: %(default)s)")
    plan.add_argument("--grasps", type=int, help="candidate grasps per arm (overrides the task)")
    plan.add_argument("--poses", type=int, help="candidate object poses (overrides the task)")
    plan.add_argument("--model", choices=("conic", "ideal"),
                      help="force model (overrides the task)")
    plan.add_argument("--seed", type=int, help="sampling seed (overrides the task)")
    plan.add_argument("--no-figure", action="store_true", help="skip the plan figure")
    plan.add_argument("--no-motions", action="store_true",
                      help="skip the steps' joint trajectories (plan.json's steps stay empty)")
    plan.add_argument("--quiet", action="store_true", help="no progress output")
    plan.add_argument("--no-compile-cache", action="store_true",
                      help="do not keep XLA compilations on disk (default: $JAXFORCE_CACHE/xla, "
                           "or ~/.cache/jaxforce/xla)")
    cache = sub.add_parser("cache", parents=[common], help="the IK and XLA cache "
                           "($JAXFORCE_CACHE, or ~/.cache/jaxforce)")
    cache.add_argument("action", choices=("clear", "info"),
                       help="clear: remove every entry; info: count them")
    view = sub.add_parser("view", parents=[common],
                          help="write a plan's 3D viewer (one offline HTML file)")
    view.add_argument("plan", help="a plan.json written by `jaxforce plan`")
    view.add_argument("--out", help="HTML file to write (default: the plan's path with .html)")
    view.add_argument("--config", type=int, metavar="K",
                      help="show configuration K alone (its first waypoint)")
    replay = sub.add_parser("replay", parents=[common], help="replay a plan.json in MuJoCo "
                            f"physics; exit 0 if it holds, {EXIT_SLIPPED} if it slips")
    replay.add_argument("plan", help="plan.json written by `jaxforce plan` (schema "
                        "jaxforce.plan/2)")
    replay.add_argument("--video", help="write the replay to a .gif, .mp4 or .png (frame strip)")
    replay.add_argument("--fast", action="store_true", help="short holds and ramps")
    return parser


class UserError(ValueError):
    """A mistake of the user's that the command reports with a hint."""

    def __init__(self, message, hint=TASK_HINT):
        super().__init__(message)
        self.hint = hint


# Cache every compilation, however quick: besides the solvers a plan compiles ~50 small programs,
# and at a 0.5 s minimum each new process compiled those again. On the 2-core CPU a repeated
# `jaxforce plan` took 9.6 s instead of 12.3 (four interleaved rounds), and the cache holds 56
# programs in 820 KB instead of 5 in 516 KB (experiments/NOTES.md).
COMPILE_CACHE_MIN_SECONDS = 0.0


def _enable_compile_cache():
    """Keep XLA's compiled solvers on disk between runs: on a small CPU compiling takes a good
    share of a plan's time. Only the command does this; the library leaves the user's JAX
    configuration alone. A cache the user configured (``JAX_COMPILATION_CACHE_DIR``) wins.
    Entries that cannot be decoded are removed first, so that they are compiled and rewritten."""
    import jax

    from .cache import check_compile_cache, default_cache_dir

    if not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", str(default_cache_dir() / "xla"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", COMPILE_CACHE_MIN_SECONDS)
    check_compile_cache(jax.config.jax_compilation_cache_dir)


def _check_out(out: Path) -> Path:
    """The output folder, checked before any work starts: a folder, or one that can be made (it
    is made when the plan is written)."""
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {str(out)!r} is an existing file, not a folder",
                        "name a new or existing folder")
    existing = out.absolute()
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise UserError(f"--out {str(out)!r} lies inside {str(existing)!r}, which is a file",
                        "name a new or existing folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise UserError(f"--out {str(out)!r}: {str(existing)!r} is not writable",
                        "name a folder you can write to")
    return out


def _load(args):
    from .tasks import default_task, load_task

    task = load_task(args.task) if args.task else default_task()
    overrides = {k: v for k, v in (("n_grasps", args.grasps), ("n_poses", args.poses),
                                   ("model", args.model), ("seed", args.seed)) if v is not None}
    for flag, key in (("--grasps", "n_grasps"), ("--poses", "n_poses")):
        if key in overrides and overrides[key] < 1:
            raise UserError(f"{flag} must be >= 1, got {overrides[key]}", f"e.g. {flag} 20")
    if args.seed is not None and args.seed < 0:
        raise UserError(f"--seed must be >= 0, got {args.seed}", "e.g. --seed 0")
    return task.replace(**overrides) if overrides else task


class Stages:
    """Progress of the stages of a plan on stderr.

    On a terminal a live line names the running stage and its elapsed time (stages with their own
    progress bars, ``bars``, are left to those); otherwise one line per finished stage.
    Call :meth:`done` when a stage ends; ``next_of`` names the stage that usually follows.
    """

    next_of = {None: "sampling", "sampling": "ik", "ik": "configurations",
               "configurations": "stability", "stability": "dp", "dp": "transitions",
               "transitions": "joint_limits", "joint_limits": "baseline_check",
               "baseline_check": "writing", "writing": "figure"}
    bars = ("ik", "stability")

    def __init__(self, enabled: bool, stream=None):
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.live = enabled and self.stream.isatty()
        self.current, self.start = self.next_of[None], time.perf_counter()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = None
        if self.live:
            self._thread = threading.Thread(target=self._tick, daemon=True)
            self._thread.start()

    def _tick(self):
        while not self._stop.wait(0.25):
            with self._lock:
                elapsed = time.perf_counter() - self.start
                if elapsed > 1.0 and self.current not in self.bars:
                    self.stream.write(f"\r\033[K  {self.current} ... {elapsed:.1f} s")
                    self.stream.flush()

    def done(self, name, seconds=None):
        with self._lock:
            seconds = time.perf_counter() - self.start if seconds is None else seconds
            if self.live:
                self.stream.write("\r\033[K")
            elif self.enabled:
                self.stream.write(f"jaxforce: {name} done in {seconds:.1f} s\n")
            self.stream.flush()
            self.current, self.start = self.next_of.get(name, "working"), time.perf_counter()

    def begin(self, name):
        with self._lock:
            self.current, self.start = name, time.perf_counter()

    def close(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self.stream.write("\r\033[K")
            self.stream.flush()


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
        lines.append(f"{i:>3} {task.operations.kinds[i]:<9} {c['pose']:>4} {c['left']:>5} "
                     f"{c['right']:>5} {c['margin']:>7.3f}{mark}")
        previous = key
    lines.append("")
    base = summary.get("baselines", {})
    moves = f"gripper moves: {summary['gripper_moves']} (DP)"
    executable = summary.get("baselines_executable", {})
    if base:
        moves += ", " + ", ".join(
            f"{k} {v}" + ("" if executable.get(k, True)
                          else " (not executable: a regrasp in the air fails)")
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
    from . import planner, viewer

    start = time.perf_counter()
    out = _check_out(Path(args.out))
    if not args.no_compile_cache:
        _enable_compile_cache()
    task = _load(args)
    stages = Stages(not args.quiet)
    try:
        plan = planner.plan_task(task, progress=stages.live, on_stage=stages.done,
                                 motions=not args.no_motions)
        summary = plan.to_dict()
        stages.begin("writing")
        out.mkdir(parents=True, exist_ok=True)
        plan.write(out / "plan.json")  # with the robot's URDF beside it
        stages.done("writing")
        if plan.steps:  # the viewer replays the steps' trajectories (none with --no-motions)
            stages.begin("viewer")
            viewer.write_viewer(out / "plan.json", out / "plan.html")
            stages.done("viewer")
        if not args.no_figure:
            from . import plots

            baselines = ({k: plan.sequences[k].configs for k in ("greedy", "naive")}
                         if plan.sequences else None)
            plots.save_plan_figure(task, plan, out / "plan.png", plan.stable, margin=plan.margin,
                                   sequences=baselines)
            stages.done("figure")
    finally:
        stages.close()
    print(format_plan(task, summary))
    written = ["plan.json"] + ["plan.html"] * bool(plan.steps) + ["plan.png"] * (not args.no_figure)
    print(f"total {time.perf_counter() - start:.1f} s; wrote {', '.join(written)} in {out}")
    return 0


def _replay(args) -> int:
    from . import replay

    result = replay.replay_plan(args.plan, fast=args.fast, video=args.video)
    print(result.summary())
    return 0 if result.ok else EXIT_SLIPPED


def _view(args) -> int:
    from . import viewer

    out = Path(args.out) if args.out else Path(args.plan).with_suffix(".html")
    viewer.write_viewer(args.plan, out, config=args.config)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB); open it in a browser")
    return 0


def _cache(args) -> int:
    from .cache import cache_info, clear_cache

    info = clear_cache() if args.action == "clear" else cache_info()
    verb = "removed" if args.action == "clear" else "holds"
    print(f"{info.folder}: {verb} {info.ik_entries} IK entries ({info.ik_bytes / 1e6:.1f} MB) and "
          f"{info.xla_entries} XLA programs ({info.xla_bytes / 1e6:.1f} MB)")
    return 0


COMMANDS = {"plan": _plan, "view": _view, "replay": _replay, "cache": _cache}


def _show_warning(message, category, filename, lineno, file=None, line=None, show=None):
    if category.__module__.startswith("jaxforce"):  # ours: one line, no source location
        print(f"jaxforce: warning: {message}", file=sys.stderr)
    else:
        show(message, category, filename, lineno, file, line)


def _report(e: BaseException, debug: bool) -> int:
    if debug:
        traceback.print_exception(e)
    if isinstance(e, KeyboardInterrupt):
        print("jaxforce: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    from .planner import InfeasibleTaskError

    if isinstance(e, InfeasibleTaskError):
        kind, hint = "infeasible task", INFEASIBLE_HINT
    elif isinstance(e, (ValueError, OSError)):
        kind, hint = "error", getattr(e, "hint", TASK_HINT)
        if isinstance(e, OSError) and not isinstance(e, UserError):
            hint = "check the file or folder named above"
    else:
        print(f"jaxforce: internal error: {type(e).__name__}: {e}", file=sys.stderr)
        print("  hint: rerun with --debug and report the traceback", file=sys.stderr)
        return 1
    message = " ".join(str(e).split("\n"))
    print(f"jaxforce: {kind}: {message}", file=sys.stderr)
    print(f"  hint: {hint}", file=sys.stderr)
    return EXIT_USER_ERROR


def main(argv=None) -> int:
    args = _parser().parse_args(argv)  # argparse itself exits 2 with a usage line
    previous = warnings.showwarning
    warnings.showwarning = functools.partial(_show_warning, show=previous)
    try:
        return COMMANDS[args.command](args)
    except (Exception, KeyboardInterrupt) as e:
        return _report(e, args.debug)
    finally:
        warnings.showwarning = previous


if __name__ == "__main__":
    sys.exit(main())
