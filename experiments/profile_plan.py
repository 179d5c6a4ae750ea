"""Profile the default plan: a fresh process (compiles included), then the same plan again in
that process (everything compiled), the second under cProfile (``--profile cold``: the first).

    python experiments/profile_plan.py [N_GRASPS] [OUT.json] [--host-max-lps N] [--cache DIR]
        [--min-compile-s S] [--profile cold|warm]

Prints the stage timings of both runs as JSON lines and the profile's top entries, and writes
``{"cold": ..., "warm": ...}`` to OUT.json (default ``experiments/results/profile_plan.json``).
The IK cache is a fresh temporary folder, so the first run solves IK too, unless ``--cache DIR``
keeps IK solutions and XLA compilations in ``DIR`` as ``jaxforce plan`` does in its cache: run
twice, the second process shows a user's repeated ``jaxforce plan`` (``--min-compile-s``: the
shortest compilation kept, default ``jaxforce.cli``'s). ``--host-max-lps`` sets
``dispatch.HOST_MAX_LPS`` (0: every batch stays on the accelerator); ``--then-host-max-lps N`` adds
two runs with ``N`` after the warm one, to compare in one process.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import common  # noqa: E402

from jaxforce import cli, planner  # noqa: E402
from jaxforce.lp import dispatch  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("n_grasps", nargs="?", type=int, default=1000)
    parser.add_argument(
        "out", nargs="?", type=Path, default=Path(__file__).parent / "results" / "profile_plan.json"
    )
    parser.add_argument("--host-max-lps", type=int, default=dispatch.HOST_MAX_LPS)
    parser.add_argument(
        "--cache", type=Path, help="IK and XLA compilation caches (default: none kept)"
    )
    parser.add_argument(
        "--min-compile-s",
        type=float,
        default=cli.COMPILE_CACHE_MIN_SECONDS,
        help="with --cache: cache compilations that took at least this long (default: "
        "jaxforce.cli's)",
    )
    parser.add_argument(
        "--profile",
        choices=("cold", "warm"),
        default="warm",
        help="which run to profile (cold: where a fresh process's time goes)",
    )
    parser.add_argument(
        "--then-host-max-lps",
        type=int,
        help="after the warm run, two more with this HOST_MAX_LPS (the first compiles what it "
        "needs)",
    )
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    n_grasps, out = args.n_grasps, args.out
    dispatch.HOST_MAX_LPS = args.host_max_lps
    task = common.load_builtin_task("circular_cut").replace(n_grasps=n_grasps)
    if args.cache:
        import jax

        jax.config.update("jax_compilation_cache_dir", str(args.cache / "xla"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", args.min_compile_s)
        ik_cache = args.cache / "ik"
    else:
        ik_cache = tempfile.mkdtemp(prefix="jaxforce-ik-")
    result = {
        "device": common.device_string(),
        "n_grasps": n_grasps,
        "host_max_lps": args.host_max_lps,
        "disk_caches": bool(args.cache),
        "min_compile_s": args.min_compile_s if args.cache else None,
    }
    runs = [("cold", args.host_max_lps), ("warm", args.host_max_lps)]
    if args.then_host_max_lps is not None:
        runs += [
            (f"host_max_lps={args.then_host_max_lps} {r}", args.then_host_max_lps)
            for r in ("first", "again")
        ]
    for run, host_max_lps in runs:
        dispatch.HOST_MAX_LPS = host_max_lps
        profile = cProfile.Profile() if run == args.profile else None
        start = time.perf_counter()
        if profile:
            profile.enable()
        plan = planner.plan_task(task, progress=False, cache_dir=ik_cache)
        if profile:
            profile.disable()
        result[run] = dict(
            total_s=time.perf_counter() - start,
            timings={k: round(float(v), 3) for k, v in plan.timings.items()},
            moves=int(plan.gripper_moves),
            n_configurations=int(plan.n_configurations),
        )
        print(run, json.dumps(result[run]), flush=True)
        if profile:
            for key, n in (("cumulative", 45), ("tottime", 25)):
                text = io.StringIO()
                pstats.Stats(profile, stream=text).sort_stats(key).print_stats(n)
                print(text.getvalue())
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
