"""Scaling: safety-factor LP throughput against batch size (float32 / float64, this device), and
end-to-end planning time of the default task against the number of grasps per arm.

The work unit is the project's reference one: one safety-factor LP with 4
soft-finger contacts (two parallel-jaw pinches on the board's edges), 8-edge pyramids, 40
generator columns, against gravity plus a cutting force. HiGHS (``scipy.optimize.linprog``) is
timed on a sample of the same LPs in the same run, and float32 decisions are compared with
float64 ones.

Results of another device (e.g. an H100) are merged with ``--merge gpu.json``: run the script
there with ``--out gpu.json`` (add ``--skip-planning`` to time LPs only), then here
``--no-measure --merge gpu.json`` redraws the figure from the committed JSON plus those points.

    python experiments/bench_scaling.py [--quick] [--seed 0] [--out PATH.json] [--merge OTHER.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

SCRIPT = "bench_scaling"
CPU_BATCHES = tuple(2**k for k in range(6, 17, 2))  # 64 .. 65,536
GPU_BATCHES = tuple(2**k for k in range(8, 23, 2))  # 256 .. 4,194,304
PLAN_GRASPS = (50, 100, 200, 500, 1000)
# A planning size whose predecessor took longer than this is skipped (and said so) on this device.
PLAN_BUDGET_S = 900.0


def edge_pinch_lps(n, rng, board):
    """``n`` LPs: two antipodal pinches on the board's long edges, loaded by gravity at a random
    tilt plus a 20 N cut with 10 N pressure at a random point of the top face.

    Returns ``points (n, 4, 3)`` (about the centre of mass), ``normals (n, 4, 3)``, ``wrench (n,
    6)``.
    """
    from jaxforce.objects import gravity_wrench, rotation_matrix

    hx, hy, hz = board.mesh.extents / 2
    points, normals = [], []
    for _ in range(2):
        x = rng.uniform(-hx + 0.02, hx - 0.02, n)
        y = rng.choice([-1.0, 1.0], n) * (hy - rng.uniform(0.005, 0.03, n))
        points += [np.stack([x, y, np.full(n, hz)], 1), np.stack([x, y, np.full(n, -hz)], 1)]
        normals += [np.tile([0, 0, -1.0], (n, 1)), np.tile([0, 0, 1.0], (n, 1))]
    points, normals = np.stack(points, 1) - board.com, np.stack(normals, 1)
    tilt = np.stack([rotation_matrix(rng.normal(size=3), a) for a in rng.uniform(0, 0.5, n)])
    phi = rng.uniform(0, 2 * np.pi, n)
    force = np.stack([20 * np.cos(phi), 20 * np.sin(phi), np.full(n, -10.0)], 1)
    at = (
        np.stack([rng.uniform(-hx, hx, n) * 0.8, rng.uniform(-hy, hy, n) * 0.8, np.full(n, hz)], 1)
        - board.com
    )
    wrench = gravity_wrench(board.mass, tilt) + np.concatenate([force, np.cross(at, force)], 1)
    return points, normals, wrench


def measure_throughput(batches, dtypes, rng, *, repeat, progress, highs_n, limits_batch=0):
    from tqdm.auto import tqdm

    from jaxforce import solver
    from jaxforce.objects import Object

    board = Object.board()
    mu, fmax, torsion = 0.5, 70.0, (2.0 / 3.0) * 0.5 * 0.01
    points, normals, wrench = edge_pinch_lps(max(batches), rng, board)
    device = common.device_string()
    records, s64 = [], {}
    bar = tqdm(total=len(batches) * len(dtypes), desc="throughput", disable=not progress)
    for dtype in dtypes:
        for b in batches:
            args = (points[:b], normals[:b], wrench[:b])

            def fn(args=args, dtype=dtype):
                return solver.safety_factor(*args, mu=mu, fmax=fmax, torsion=torsion, dtype=dtype)

            start = time.perf_counter()
            s = np.asarray(fn())
            first = time.perf_counter() - start
            _, best = common.timed(fn, repeat=repeat)
            name = np.dtype(dtype).name
            rec = {
                "device": device,
                "dtype": name,
                "batch": int(b),
                "seconds": best,
                "first_call_s": first,
                "lp_per_s": b / best,
                "nan": int(np.isnan(s).sum()),
                "stable_fraction": float((s >= 1).mean()),
            }
            if name == "float64":
                s64[b] = s
            elif b in s64:
                rec["decisions_agree_float64"] = float(np.mean((s >= 1) == (s64[b] >= 1)))
                rec["max_abs_diff_float64"] = float(np.max(np.abs(s - s64[b])))
            records.append(rec)
            bar.update()
    bar.close()
    if limits_batch:
        # The planner's LPs carry the arms' joint-torque rows (28 of them for two 7-joint arms):
        # one float64 point with as many generic rows shows what they cost.
        b = min(limits_batch, max(batches))
        H = rng.normal(scale=0.05, size=(b, 28, 40))
        h = np.full((b, 28), 50.0)
        args = (points[:b], normals[:b], wrench[:b])

        def fn(args=args):
            return solver.safety_factor(*args, mu=mu, fmax=fmax, torsion=torsion, limits=(H, h))

        start = time.perf_counter()
        s = np.asarray(fn())
        first = time.perf_counter() - start
        _, best = common.timed(fn, repeat=repeat)
        records.append(
            {
                "device": device,
                "dtype": "float64",
                "batch": int(b),
                "seconds": best,
                "first_call_s": first,
                "lp_per_s": b / best,
                "nan": int(np.isnan(s).sum()),
                "stable_fraction": float((s >= 1).mean()),
                "limit_rows": 28,
            }
        )
    # HiGHS on LPs of the same set, in this run: the reference rate, and the accuracy on the
    # smallest batch (compared with its float64 answers: no extra solver compilation).
    n = min(highs_n, max(batches))
    start = time.perf_counter()
    ref = np.array(
        [
            common.highs_safety_factor(
                points[i], normals[i], wrench[i], mu=mu, fmax=fmax, torsion=torsion
            )
            for i in range(n)
        ]
    )
    highs_s = time.perf_counter() - start
    b0 = min(s64)
    k = min(n, b0)
    ours = s64[b0][:k]
    highs = {
        "device": device,
        "n": n,
        "seconds": highs_s,
        "lp_per_s": n / highs_s,
        "n_compared": k,
        "max_abs_diff_float64": float(np.max(np.abs(ours - ref[:k]))),
        "decisions_agree": float(np.mean((ours >= 1) == (ref[:k] >= 1))),
    }
    return records, highs


def measure_planning(sizes, *, seed, progress, budget_s):
    """``planner.plan_task`` on the default task per grasps-per-arm size, each with a fresh IK
    cache (cold: IK is part of planning). A size is skipped once the previous one exceeded
    ``budget_s`` (reported as skipped)."""
    import tempfile

    from tqdm.auto import tqdm

    from jaxforce import planner

    task = common.load_builtin_task("circular_cut").replace(seed=seed)
    device = common.device_string()
    records, skipped, last = [], [], 0.0
    for n in tqdm(sizes, desc="planning", disable=not progress):
        if last > budget_s:
            skipped.append(
                {
                    "n_grasps": int(n),
                    "reason": f"previous size took {last:.0f} s > budget {budget_s:.0f} s",
                }
            )
            continue
        start = time.perf_counter()
        plan = planner.plan_task(
            task.replace(n_grasps=int(n)),
            progress=progress,
            cache_dir=tempfile.mkdtemp(prefix="jaxforce-ik-"),
        )
        last = time.perf_counter() - start
        records.append(
            {
                "device": device,
                "n_grasps": int(n),
                "n_configurations": int(plan.n_configurations),
                "total_s": last,
                "timings_s": {k: float(v) for k, v in plan.timings.items()},
                "gripper_moves": int(plan.gripper_moves),
                "baselines": dict(plan.baselines),
            }
        )
    return records, skipped


def merge(result, paths):
    """Add the throughput / planning / HiGHS records of other runs (other devices)."""
    for p in paths:
        other = json.loads(Path(p).read_text())
        result.setdefault("merged_from", []).append({"path": str(p), "device": other.get("device")})
        for key in ("throughput", "planning"):

            def ident(r):
                return (
                    r["device"],
                    r.get("dtype"),
                    r.get("batch"),
                    r.get("n_grasps"),
                    r.get("limit_rows"),
                )

            mine = {ident(r) for r in result[key]}
            result[key] += [r for r in other.get(key, []) if ident(r) not in mine]
        result["highs"] += [h for h in other.get("highs", []) if h not in result["highs"]]
    return result


def make_figure(result, path):
    from jaxforce import plots

    fig, (a1, a2) = plots.new_figure(1, 2, size=(11.0, 4.3))
    curves = {}
    for r in result["throughput"]:
        rows = f", {r['limit_rows']} limit rows" if r.get("limit_rows") else ""
        curves.setdefault(f"{_short(r['device'])}, {r['dtype']}{rows}", []).append(
            (r["batch"], r["lp_per_s"])
        )
    plots.plot_curves(
        None,
        {k: tuple(np.array(sorted(v)).T) for k, v in curves.items()},
        ax=a1,
        xlabel="batch size [LPs per call]",
        ylabel="LP/s",
        logx=True,
        logy=True,
    )
    for k, h in enumerate(result["highs"]):
        a1.axhline(
            h["lp_per_s"],
            color="k",
            ls="--" if k == 0 else ":",
            lw=1,
            label=f"HiGHS, one at a time ({_short(h['device'])})",
        )
    a1.set_ylim(top=a1.get_ylim()[1] * 30)  # room for the legend above the curves
    a1.legend(fontsize=7, loc="upper left")
    a1.set_title("safety-factor LPs (4 soft contacts, k = 8)", fontsize=9)
    plan = {}
    for r in result["planning"]:
        plan.setdefault(_short(r["device"]), []).append((r["n_grasps"], r["total_s"]))
    if plan:
        curves2 = {f"{k}, total": tuple(np.array(sorted(v)).T) for k, v in plan.items()}
        for stage in ("ik", "stability", "dp"):
            for dev in plan:
                pts = sorted(
                    (r["n_grasps"], max(r["timings_s"].get(stage, 0.0), 1e-4))
                    for r in result["planning"]
                    if _short(r["device"]) == dev
                )
                curves2[f"{dev}, {stage}"] = tuple(np.array(pts).T)
        plots.plot_curves(
            None,
            curves2,
            ax=a2,
            xlabel="grasps per arm",
            ylabel="planning time [s]",
            logx=True,
            logy=True,
        )
        a2.set_title(
            "default task (20 cuts, conic nF = 4), cold IK cache;\n"
            "the first size of a device also pays the XLA compiles",
            fontsize=9,
        )
    return plots.save_figure(fig, path)


def _short(device: str) -> str:
    return device.split(", jax")[0].replace(" (host", " [host").split(" [host")[0]


def main(argv=None):
    parser = common.add_common_arguments(
        argparse.ArgumentParser(description=__doc__.splitlines()[0])
    )
    parser.add_argument(
        "--merge", action="append", default=[], help="JSON of another device's run to merge"
    )
    parser.add_argument(
        "--no-measure",
        action="store_true",
        help="measure nothing: start from the existing output JSON (then --merge)",
    )
    parser.add_argument("--skip-planning", action="store_true", help="time LPs only")
    parser.add_argument(
        "--limits-batch",
        type=int,
        default=1024,
        help="batch of the extra float64 point with 28 joint-torque-like rows (0: none)",
    )
    parser.add_argument("--max-grasps", type=int, help="largest planning size (default 1000)")
    parser.add_argument(
        "--plan-grasps", type=int, nargs="+", help=f"planning sizes (default {PLAN_GRASPS})"
    )
    parser.add_argument(
        "--plan-budget",
        type=float,
        default=PLAN_BUDGET_S,
        help="skip the remaining planning sizes once one took longer than this [s]",
    )
    parser.add_argument("--batches", type=int, nargs="+", help="batch sizes (default: by device)")
    args = parser.parse_args(argv)
    out = common.outputs(SCRIPT, args)
    progress = not args.no_progress
    import jax
    import jax.numpy as jnp

    if args.no_measure:
        result = json.loads(out.json.read_text())
    else:
        on_cpu = jax.devices()[0].platform == "cpu"
        batches = args.batches or (
            (64, 256, 1024) if args.quick else (CPU_BATCHES if on_cpu else GPU_BATCHES)
        )
        rng = np.random.default_rng(args.seed)
        wall = time.perf_counter()
        records, highs = measure_throughput(
            batches,
            (jnp.float64, jnp.float32),
            rng,
            repeat=1 if args.quick else 3,
            progress=progress,
            highs_n=20 if args.quick else 300,
            limits_batch=0 if args.quick else args.limits_batch,
        )
        sizes = tuple(args.plan_grasps or ((12, 16) if args.quick else PLAN_GRASPS))
        if args.max_grasps:
            sizes = tuple(n for n in sizes if n <= args.max_grasps)
        planning, skipped = (
            ([], [])
            if args.skip_planning
            else measure_planning(
                sizes, seed=args.seed, progress=progress, budget_s=args.plan_budget
            )
        )
        result = {
            "script": SCRIPT,
            "device": common.device_string(),
            "quick": bool(args.quick),
            "seed": args.seed,
            "throughput": records,
            "highs": [highs],
            "planning": planning,
            "planning_skipped": skipped,
            "plan_budget_s": args.plan_budget,
            "wall_s": time.perf_counter() - wall,
        }
    merge(result, args.merge)
    fig = make_figure(result, out.figure("bench_scaling"))
    result["figures"] = [str(fig)]
    common.write_json(out.json, result)
    print(report(result))
    print(f"wrote {out.json} and {fig}")
    return result


def report(result) -> str:
    lines = [
        common.format_table(
            ["device", "dtype", "limit rows", "batch", "LP/s", "s per call", "f32 decisions = f64"],
            [
                [
                    _short(r["device"]),
                    r["dtype"],
                    r.get("limit_rows", 0),
                    r["batch"],
                    f"{r['lp_per_s']:.3g}",
                    f"{r['seconds']:.3g}",
                    f"{r['decisions_agree_float64']:.4f}" if "decisions_agree_float64" in r else "",
                ]
                for r in result["throughput"]
            ],
        )
    ]
    for h in result["highs"]:
        lines.append(
            f"HiGHS (scipy linprog) on {_short(h['device'])}: {h['lp_per_s']:.3g} LP/s over "
            f"{h['n']} LPs; "
            f"jaxforce float64 max |s - s_HiGHS| = {h['max_abs_diff_float64']:.2e}, decisions "
            "agree "
            f"{100 * h['decisions_agree']:.1f}%"
        )
    if result["planning"]:
        lines += [
            "",
            common.format_table(
                [
                    "device",
                    "grasps per arm",
                    "configurations",
                    "ik [s]",
                    "stability [s]",
                    "dp [s]",
                    "total [s]",
                ],
                [
                    [
                        _short(r["device"]),
                        r["n_grasps"],
                        r["n_configurations"],
                        f"{r['timings_s'].get('ik', 0):.1f}",
                        f"{r['timings_s'].get('stability', 0):.1f}",
                        f"{r['timings_s'].get('dp', 0):.2f}",
                        f"{r['total_s']:.1f}",
                    ]
                    for r in result["planning"]
                ],
            ),
        ]
    for s in result.get("planning_skipped", []):
        lines.append(f"skipped {s['n_grasps']} grasps per arm: {s['reason']}")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
