"""Benchmark: ``safety_factor`` (the differentiable entry point) against ``certified_safety_factor``
on the same LPs, in one run, and the interior-point route ``safety_factor`` takes no longer.

    .venv/bin/python experiments/bench_safety_factor.py [--batch 8192] [--repeats 3] [--out ...]

The LPs are bench_solver.py's (4 soft contacts, 8-edge pyramids, 40 generator columns). Prints a
table (device, batch, LP/s, ratio to ``certified_safety_factor`` in the same process, largest
difference from it) and writes JSON to ``experiments/results/bench_safety_factor.json``.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import bench_solver as bench  # noqa: E402  (also puts the package on the path)
import common  # noqa: E402
import jax  # noqa: E402

from jaxforce import solver  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=8192)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument(
        "--out",
        default=os.path.join(os.path.dirname(__file__), "results", "bench_safety_factor.json"),
    )
    args = ap.parse_args(argv)
    P = bench.random_lps(np.random.default_rng(args.seed), args.batch)
    lps, kw = bench.jax_inputs(P)

    def certified():
        return solver.certified_safety_factor(*lps, **kw)

    def differentiable():
        with jax.enable_x64(True):
            return np.asarray(solver.safety_factor(*lps, **kw))

    def interior_point():
        return np.asarray(solver.solve_safety_factor(*lps, **kw, method="structured").s)

    methods = {
        "certified_safety_factor": certified,
        "safety_factor": differentiable,
        "interior point (solve_safety_factor, structured)": interior_point,
    }
    reference = certified()
    rows = []
    for name, fn in methods.items():
        s = fn()  # compiles
        seconds = bench.time_best(fn, args.repeats)
        rows.append(
            dict(
                method=name,
                batch=args.batch,
                lps=args.batch / seconds,
                max_abs_diff=float(np.max(np.abs(s - reference))),
            )
        )
    base = rows[0]["lps"]
    device = jax.devices()[0]
    header = dict(
        device=f"{device.platform}:{device.device_kind} ({os.cpu_count()} cores)",
        jax=jax.__version__,
        seed=args.seed,
    )
    print(f"device {header['device']}, jax {header['jax']}")
    print(
        f"{'method':52s} {'batch':>7s} {'LP/s':>10s} {'vs certified':>13s} {'max |s - cert|':>15s}"
    )
    for row in rows:
        row["ratio_to_certified"] = row["lps"] / base
        print(
            f"{row['method']:52s} {row['batch']:7d} {row['lps']:10.4g} "
            f"{row['ratio_to_certified']:13.3f} "
            f"{row['max_abs_diff']:15.3g}"
        )
    common.write_json(args.out, dict(header, rows=rows))
    return rows


if __name__ == "__main__":
    main()
