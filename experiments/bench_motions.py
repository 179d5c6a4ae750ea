"""Motions of the default plan, and ``jaxforce plan`` with motions against without.

Runs the command line (``python -m jaxforce.cli plan --quiet --no-figure``, its XLA compile cache
warm, the IK cache shared) alternately with and without ``--no-motions``, ``--repeat`` rounds
each, and reports per run the wall time of the command, the planner's stage total, its
``motions`` stage (every motion planned: those of the plan's steps and those of the candidate
regrasps that were rejected because their motions failed), the number of steps and the length
of the plan's timeline. Targets, on the 2-core CPU: all motions of the default plan
in at most 15 s; ``jaxforce plan`` with motions in at most 1.5x the time without.

    python experiments/bench_motions.py [--quick] [--repeat 2] [--grasps 100]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from experiments.common import (  # noqa: E402
    add_common_arguments,
    device_string,
    format_table,
    outputs,
    write_json,
)  # noqa: E402,E501


def _run(args, out, cache, motions):
    cmd = [
        sys.executable,
        "-m",
        "jaxforce.cli",
        "plan",
        "--quiet",
        "--no-figure",
        "--out",
        str(out),
    ]
    if args.grasps:
        cmd += ["--grasps", str(args.grasps)]
    if not motions:
        cmd.append("--no-motions")
    env = dict(os.environ, JAXFORCE_CACHE=str(cache), PYTHONPATH=str(ROOT))
    start = time.perf_counter()
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stderr[-2000:]}")
    plan = json.loads((out / "plan.json").read_text())
    steps = plan.get("steps", [])
    return {
        "motions": motions,
        "wall_s": wall,
        "stages_s": sum(plan["timings"].values()),
        "motions_s": plan["timings"].get("motions", 0.0),
        "transitions_s": plan["timings"].get("transitions", 0.0),
        "replans": plan["replans"],
        "gripper_moves": plan["gripper_moves"],
        "n_steps": len(steps),
        "timeline_s": steps[-1]["trajectory"]["t"][-1] if steps else 0.0,
        "n_samples": sum(len(s["trajectory"]["t"]) for s in steps),
        "plan_json_bytes": (out / "plan.json").stat().st_size,
        "timings": plan["timings"],
    }


def main(argv=None):
    parser = add_common_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    parser.add_argument("--repeat", type=int, default=None, help="rounds (default 2, quick 1)")
    parser.add_argument(
        "--grasps", type=int, default=None, help="grasps per arm (default: the task's)"
    )
    args = parser.parse_args(argv)
    out = outputs("bench_motions", args)
    repeat = args.repeat or (1 if args.quick else 2)
    if args.quick and args.grasps is None:
        args.grasps = 40
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cache = tmp / "cache"
        _run(args, tmp / "warm", cache, True)  # fills the IK and compile caches of both runs
        for r in range(repeat):
            for motions in (False, True):  # interleaved: the machine's load hits both alike
                runs.append(
                    _run(args, tmp / f"run{r}_{int(motions)}", cache, motions) | {"round": r}
                )
    best = {
        m: min((x for x in runs if x["motions"] == m), key=lambda x: x["stages_s"])
        for m in (False, True)
    }
    ratio_stages = best[True]["stages_s"] / best[False]["stages_s"]
    ratio_wall = best[True]["wall_s"] / best[False]["wall_s"]
    device = device_string()
    rows = [
        [
            x["round"],
            "yes" if x["motions"] else "no",
            x["wall_s"],
            x["stages_s"],
            x["motions_s"],
            x["replans"],
            x["n_steps"],
            x["timeline_s"],
        ]
        for x in runs
    ]
    print(f"device: {device}; default task, {args.grasps or 'task default'} grasps per arm")
    print(
        format_table(
            [
                "round",
                "motions",
                "wall [s]",
                "stages [s]",
                "motions [s]",
                "replans",
                "steps",
                "timeline [s]",
            ],
            rows,
        )
    )
    print(
        f"best with / without motions: stages {ratio_stages:.2f}x, wall {ratio_wall:.2f}x "
        f"(target <= 1.5x); motions {best[True]['motions_s']:.2f} s (target <= 15 s)"
    )
    write_json(
        out.json,
        {
            "device": device,
            "grasps": args.grasps,
            "repeat": repeat,
            "runs": runs,
            "ratio_stages": ratio_stages,
            "ratio_wall": ratio_wall,
            "motions_s": best[True]["motions_s"],
            "targets": {"ratio": 1.5, "motions_s": 15.0},
        },
    )
    print(f"wrote {out.json}")


if __name__ == "__main__":
    main()
