"""Physics validation speed: the fast mode's levers, one at a time, and the two modes' agreement.

Cases are the board cases of experiments/physics_agreement.py (two grippers across the board,
random orientation, a random tool load); the LP margin of each comes from jaxforce.solver.

Stages (each prints a table and writes experiments/results/<name>.json):
  sweep      (GPU) the careful mode, the fast mode, and the fast mode with one lever reverted at a
             time (float64, the careful solver, impratio 100, the careful protocol, a 1,024-case
             batch; and impratio 10), each
             timed on MJX and compared with the LP and with the careful mode's verdicts (MuJoCo's
             C rollout, float64, on every core); the C rollout's cases/s per core in both modes.
  agreement  (GPU) --n cases (16,384) in both modes on the same cases: agreement tables against
             the LP, the cases where the modes differ, the fast mode with its careful re-check
             (``physics.validate(expected=...)``), and the fast mode's best cases/s.
  all        (GPU) agreement, then the sweep on its first --sweep-n cases.
  cpu        the C rollout in both modes on this machine's cores: cases/s, per core, and the
             single-threaded rollout's verdicts against the threaded one's.

Usage:
  python experiments/bench_physics.py --stage cpu --n 128
  python experiments/bench_physics.py --stage sweep --n 4096 --tag gpu_sweep
  python experiments/bench_physics.py --stage agreement --n 16384 --tag gpu
  python experiments/bench_physics.py --stage all --n 16384 --sweep-n 4096 --tag gpu  # both
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from jaxforce import physics  # noqa: E402
from jaxforce.objects import Object  # noqa: E402

_spec = importlib.util.spec_from_file_location(
    "physics_agreement", ROOT / "experiments" / "physics_agreement.py"
)
agreement_study = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(agreement_study)
BOUNDARY = agreement_study.BOUNDARY


def board_cases(n, seed):
    """``(poses, points, normals, wrenches, s)`` of ``n`` board cases and their LP margins."""
    rng = np.random.default_rng(seed)
    board = Object.board()
    params = physics.SimParams()
    R = agreement_study.random_rotations(rng, n)
    points = agreement_study.board_grasps(rng, n, board, params.pad_radius, 2)
    normals = agreement_study.contact_normals(points)
    wrenches = agreement_study.random_tool_wrenches(rng, board, n)
    wg = agreement_study.gravity_wrenches(board, R)
    s = agreement_study.lp_margins(points, normals, board.com, wg, wrenches, params)
    poses = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    poses[:, :3, :3] = R
    poses[:, :3, 3] = [0.0, 0.0, 1.0]
    return board, poses, points, normals, wrenches, s


def simulate(cases, index, params, backend, **kwargs):
    board, poses, points, normals, wrenches, _ = cases
    return physics.validate_contacts(
        board,
        poses[index],
        points[index],
        wrenches[index],
        normals=normals[index],
        params=params,
        backend=backend,
        **kwargs,
    )


def verdicts(s, held, reference=None):
    """Agreement with the LP (all cases and away from the boundary) and with a reference."""
    stable = s >= 1.0
    away = np.abs(s - 1.0) > BOUNDARY
    out = {
        "n": int(len(s)),
        "agreement": float(np.mean(stable == held)),
        "agreement_away_from_boundary": float(np.mean(stable[away] == held[away])),
        "n_away_from_boundary": int(away.sum()),
        "lp_stable_slipped": int(np.sum(stable & ~held)),
        "lp_stable": int(stable.sum()),
        "lp_unstable_held_away": int(np.sum(~stable & held & away)),
        "confusion_away_from_boundary": agreement_study.confusion(stable[away], held[away]),
    }
    if reference is not None:
        out["differ_from_careful"] = int(np.sum(held != reference))
        out["differ_from_careful_away"] = int(np.sum((held != reference) & away))
    return out


def measures(res):
    """The slip measures, relative to their thresholds, for choosing the re-check band."""
    p = physics.SimParams()
    return {
        "trans": np.round(np.minimum(res.slip_translation / p.slip_translation, 1e3), 4).tolist(),
        "rot": np.round(np.minimum(res.slip_rotation / p.slip_rotation, 1e3), 4).tolist(),
        "settle": np.round(np.minimum(res.settle_slip / p.slip_translation, 1e3), 4).tolist(),
        "settle_rot": np.round(
            np.minimum(res.settle_rotation / p.slip_rotation, 1e3), 4
        ).tolist(),
        "status": res.status.tolist(),
    }


def levers():
    """``(name, params, batch or None)``: the fast mode, then one lever reverted at a time."""
    fast = physics.SimParams.fast()
    careful = physics.SimParams()
    protocol = {k: getattr(careful, k) for k in ("settle_time", "ramp_time", "hold_time")}
    solver = {k: getattr(careful, k) for k in ("iterations", "ls_iterations", "tolerance")}
    return [
        ("fast", fast, None),
        ("careful", careful, 512),
        ("fast, float64", dataclasses.replace(fast, mjx_float64=True), None),
        ("fast, careful solver", dataclasses.replace(fast, **solver), None),
        ("fast, impratio 100", dataclasses.replace(fast, impratio=careful.impratio), None),
        ("fast, careful protocol", dataclasses.replace(fast, **protocol), None),
        ("fast, batch 1024", fast, 1024),
        ("fast, impratio 10", dataclasses.replace(fast, impratio=10.0), None),
    ]


def c_throughput(cases, index, params, threads):
    out = {}
    for t in threads:
        res = simulate(cases, index, params, "c", nthread=t, recheck=False)
        out[str(t)] = {"cases_per_s": res.cases_per_s, "per_core": res.cases_per_s / t}
    return out


def stage_sweep(args, result, save, cases=None, reference=None):
    """The levers on ``args.sweep_n`` cases (the first of ``cases`` where given, with their
    careful verdicts ``reference``)."""
    n_sweep = args.sweep_n if args.stage == "all" else args.n
    if cases is None:
        cases = board_cases(n_sweep, args.seed)
    cases = tuple(a[:n_sweep] if isinstance(a, np.ndarray) else a for a in cases)
    s = cases[-1]
    everything = np.arange(n_sweep)
    if reference is None:
        reference = simulate(cases, everything, physics.SimParams(), "c", recheck=False)
    else:
        reference = reference.take(everything)
    result["careful_c"] = {
        "device": reference.device,
        "cases_per_s": reference.cases_per_s,
        "verdicts": verdicts(s, reference.held),
    }
    print(f"careful C reference: {reference.cases_per_s:.0f} cases/s on {reference.device}")
    save()
    rows = result.setdefault("levers", [])
    for name, params, batch in levers():
        if args.skip and name in args.skip.split(";"):
            continue
        if time.perf_counter() - START > args.budget_s:
            print(f"  {name}: skipped (time budget)")
            continue
        n = min(n_sweep, batch or n_sweep) if name == "careful" else n_sweep
        index = np.arange(n)
        chunk = min(batch or n, n)
        res = simulate(cases, index, params, "mjx", chunk_size=chunk, recheck=False)
        row = {
            "lever": name,
            "cases": n,
            "chunk": chunk,
            "cases_per_s": res.cases_per_s,
            "compile_seconds": res.compile_seconds,
            "steps": list(params.steps),
            "world_steps_per_s": res.cases_per_s * sum(params.steps),
            "params": dataclasses.asdict(params),
            "verdicts": verdicts(s[index], res.held, reference.held[index]),
            "nonfinite": int(np.sum(res.status != 0)),
        }
        if name == "fast":
            row["measures"] = measures(res)
            row["careful_held"] = reference.held.tolist()
            row["s"] = np.round(s, 5).tolist()
        rows.append(row)
        v = row["verdicts"]
        print(
            f"  {name:24s} {n:6d} cases  {res.cases_per_s:9.0f} cases/s  compile "
            f"{res.compile_seconds:5.1f} s  away {v['agreement_away_from_boundary']:.4f}  "
            f"stable-slipped {v['lp_stable_slipped']}  differ {v['differ_from_careful']}",
            flush=True,
        )
        save()
    if "c_rollout" not in result:
        sub = np.arange(min(n_sweep, 512))
        result["c_rollout"] = {
            "careful": c_throughput(cases, sub, physics.SimParams(), (1, os.cpu_count())),
            "fast": c_throughput(cases, sub, physics.SimParams.fast(), (1, os.cpu_count())),
        }
        save()


def stage_agreement(args, result, save):
    """Both modes on ``args.n`` cases; returns ``(cases, careful result)``."""
    cases = board_cases(args.n, args.seed)
    s = cases[-1]
    everything = np.arange(args.n)
    careful = simulate(cases, everything, physics.SimParams(), "c", recheck=False)
    result["careful"] = {
        "backend": "c",
        "device": careful.device,
        "cases_per_s": careful.cases_per_s,
        "cases_per_s_per_core": careful.cases_per_s / (os.cpu_count() or 1),
        "verdicts": verdicts(s, careful.held),
    }
    print(f"careful (C, {careful.device}): {careful.cases_per_s:.0f} cases/s", flush=True)
    save()
    fast = physics.SimParams.fast()
    chunk = args.chunk or args.n
    raw = simulate(cases, everything, fast, "mjx", chunk_size=chunk, recheck=False)
    checked = simulate(cases, everything, fast, "mjx", chunk_size=chunk, expected=s >= 1.0)
    differ = raw.held != careful.held
    result["fast"] = {
        "backend": "mjx",
        "device": raw.device,
        "cases_per_s": raw.cases_per_s,
        "compile_seconds": raw.compile_seconds,
        "verdicts": verdicts(s, raw.held, careful.held),
        "differ_lp_margins": np.round(s[differ], 4).tolist()[:200],
        "nonfinite": int(np.sum(raw.status != 0)),
    }
    result["fast_rechecked"] = {
        "cases_per_s": checked.cases_per_s,
        "rechecked": int(checked.rechecked.sum()),
        "rechecked_fraction": float(checked.rechecked.mean()),
        "differ_not_rechecked": int(np.sum(differ & ~checked.rechecked)),
        "verdicts": verdicts(s, checked.held, careful.held),
    }
    print(
        f"fast (MJX, {raw.device}): {raw.cases_per_s:.0f} cases/s; with re-check "
        f"{checked.cases_per_s:.0f} cases/s, {int(checked.rechecked.sum())} re-checked",
        flush=True,
    )
    save()
    best = {}
    for mult in (2,) if args.best_batch else ():
        index = np.tile(everything, mult)
        res = simulate(cases, index, fast, "mjx", chunk_size=len(index), recheck=False)
        res = simulate(cases, index, fast, "mjx", chunk_size=len(index), recheck=False)
        best[str(len(index))] = res.cases_per_s
        print(f"  fast, batch {len(index)}: {res.cases_per_s:.0f} cases/s", flush=True)
    result["fast_best_batch"] = best
    sub = np.arange(min(args.n, 1024))
    result["c_rollout"] = {
        "careful": c_throughput(cases, sub, physics.SimParams(), (1, os.cpu_count())),
        "fast": c_throughput(cases, sub, fast, (1, os.cpu_count())),
    }
    save()
    return cases, careful


def stage_all(args, result, save):
    """The agreement stage, then the lever sweep on its first ``--sweep-n`` cases."""
    cases, careful = stage_agreement(args, result, save)
    stage_sweep(args, result, save, cases, careful)


def stage_cpu(args, result, save):
    cases = board_cases(args.n, args.seed)
    s = cases[-1]
    index = np.arange(args.n)
    threads = sorted({1, os.cpu_count() or 1})
    for mode, params in (("careful", physics.SimParams()), ("fast", physics.SimParams.fast())):
        rows = {}
        held = {}
        for t in threads:
            res = simulate(cases, index, params, "c", nthread=t, recheck=False)
            held[t] = res.held
            rows[str(t)] = {
                "cases_per_s": res.cases_per_s,
                "per_core": res.cases_per_s / t,
                "device": res.device,
            }
            print(f"  {mode:8s} C, {t} thread(s): {res.cases_per_s:7.1f} cases/s", flush=True)
        result[mode] = {
            "threads": rows,
            "verdicts": verdicts(s, held[threads[-1]]),
            "threaded_equals_single": bool(np.array_equal(held[threads[0]], held[threads[-1]])),
        }
        save()
    result["fast"]["differ_from_careful"] = int(
        np.sum(
            simulate(cases, index, physics.SimParams.fast(), "c", recheck=False).held
            != simulate(cases, index, physics.SimParams(), "c", recheck=False).held
        )
    )
    save()


START = time.perf_counter()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stage", choices=["sweep", "agreement", "all", "cpu"], required=True)
    ap.add_argument("--n", type=int, default=None)
    ap.add_argument("--sweep-n", type=int, default=4096, help="cases of the lever sweep")
    ap.add_argument("--chunk", type=int, default=None, help="agreement: MJX batch (default --n)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--budget-s", type=float, default=240.0, help="sweep: skip levers after this")
    ap.add_argument("--skip", default="", help="sweep: levers to skip, ';'-separated names")
    ap.add_argument(
        "--no-best-batch",
        dest="best_batch",
        action="store_false",
        help="agreement: skip timing the fast mode on twice the cases",
    )
    ap.add_argument("--tag", default=None, help="JSON name suffix (default: the stage)")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    args = ap.parse_args(argv)
    args.n = args.n or {"sweep": 4096, "agreement": 16384, "all": 16384, "cpu": 128}[args.stage]
    import jax
    import mujoco

    result = {
        "stage": args.stage,
        "n": args.n,
        "seed": args.seed,
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "devices": [str(getattr(d, "device_kind", d)) for d in jax.devices()],
        "cpu_cores": os.cpu_count(),
        "versions": {"mujoco": mujoco.__version__, "jax": jax.__version__},
        "fast_params": dataclasses.asdict(physics.SimParams.fast()),
        "recheck_band": list(physics.RECHECK_BAND),
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"bench_physics_{args.tag or args.stage}.json"

    def save():
        # the CPU may be shared: its load averages qualify every CPU timing
        result["cpu_load_average"] = list(os.getloadavg())
        path.write_text(json.dumps(result, indent=1))

    print(f"bench_physics {args.stage}: {args.n} board cases on {result['devices']}", flush=True)
    stages = {"sweep": stage_sweep, "agreement": stage_agreement, "all": stage_all}
    stages.get(args.stage, stage_cpu)(args, result, save)
    save()
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
