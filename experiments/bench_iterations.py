"""Convergence and throughput against the iteration budget: how many LPs of one big batch are
CONVERGED within k interior-point iterations, what k iterations cost, and how far ``s`` is from
the 40-iteration float64 answer. The data behind compacting a batch between iteration segments
(on a GPU every LP runs until the slowest of the batch is done).

    python experiments/bench_iterations.py [--n 1048576] [--quick] [--seed 0] [--out PATH.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_scaling  # noqa: E402  (its work unit: the edge-pinch LPs)
import common  # noqa: E402

BUDGETS = (8, 12, 16, 20, 24, 40)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, help="LPs in the batch (default 1,048,576; quick 256)")
    parser.add_argument("--quick", action="store_true", help="a small batch (seconds)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="JSON output path (default: print only)")
    args = parser.parse_args(argv)

    from jaxforce import solver
    from jaxforce.objects import Object

    n = args.n or (256 if args.quick else 1 << 20)
    rng = np.random.default_rng(args.seed)
    points, normals, wrench = bench_scaling.edge_pinch_lps(n, rng, Object.board())
    kw = dict(mu=0.5, fmax=70.0, torsion=(2.0 / 3.0) * 0.5 * 0.01)
    reference = np.asarray(solver.solve_safety_factor(points, normals, wrench, **kw, n_iter=40).s)
    rows = []
    for name, dtype in (("float64", None), ("float32", np.float32)):
        solver.solve_safety_factor(points, normals, wrench, **kw, n_iter=BUDGETS[0], dtype=dtype)  # compile
        for n_iter in BUDGETS:
            start = time.perf_counter()
            for _ in range(2):
                sol = solver.solve_safety_factor(points, normals, wrench, **kw, n_iter=n_iter, dtype=dtype)
                s = np.asarray(sol.s)
            seconds = (time.perf_counter() - start) / 2
            rows.append({"dtype": name, "n_iter": n_iter, "lp_per_s": n / seconds,
                         "converged": float(np.mean(np.asarray(sol.status) == solver.Status.CONVERGED)),
                         "max_abs_diff_vs_float64_40": float(np.max(np.abs(s - reference)))})
            print(f"{name} {n_iter:2d} iterations: {rows[-1]['lp_per_s']:9.4g} LP/s, converged "
                  f"{rows[-1]['converged']:.5f}, max |s - s_40| {rows[-1]['max_abs_diff_vs_float64_40']:.2e}",
                  flush=True)
    result = {"script": "bench_iterations", "device": common.device_string(), "quick": bool(args.quick), "n": n,
              "seed": args.seed,
              "rows": rows}
    if args.out:
        common.write_json(Path(args.out), result)
        print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
