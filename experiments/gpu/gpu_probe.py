"""A short GPU probe, for a device call of two or three minutes: LP/s of the simplex's block
kernel (its LPs in host memory or already on the device), the XLA simplex, the structured IPM
and the simplex's lane kernel at one batch, each line printed as soon as it is measured, so a
call stopped at its time limit still returns what it finished.

    python experiments/gpu/gpu_probe.py [--n 1048576] [--methods blocks-f32 ...] [--out probe.json]

Decisions (``s >= 1``) of each method's first ``--check`` LPs are compared with the structured
IPM in float64; a method that fails (say, a kernel Triton cannot build) is recorded and skipped.
The LPs are bench_solver.py's (4 soft contacts, 8-edge pyramids); the full comparison, HiGHS and
the naive baseline included, is bench_solver.py's. Off a GPU the kernels run in their CPU
stand-ins (Pallas's interpreter), which only checks that the probe works.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # experiments/: bench_solver, common
sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_solver as bench  # noqa: E402  (also puts the package on the path)
import common  # noqa: E402
import jax  # noqa: E402

from jaxforce import solver  # noqa: E402


def _kernel(form, dtype):
    return lambda P, idx, piece=None: bench.kernel_solve(
        P, idx, np.dtype(dtype), form, pivots=False, piece=piece
    )[0]


def _library(dtype=None, method="structured"):
    def solve(P, idx, piece=None):  # piece: the kernels' option only
        args, kw = bench.jax_inputs(P, idx)
        return np.asarray(solver.solve_safety_factor(*args, **kw, method=method, dtype=dtype).s)

    return solve


def _mixed(P, idx, piece=None):
    args, kw = bench.jax_inputs(P, idx)
    return np.asarray(solver.safety_factor_mixed(*args, **kw))


# In the order they run: the target first. A "-device" method is timed on LPs already
# on the device (bench_solver.on_device), the others on LPs in host memory, copied in each call.
# A kernel's timed call ends with s and the certificate's status of every LP on the host (the
# pivot counts, a diagnostic, are not fetched: 3.9 ms more of a 4,194,304-LP call of ~89 ms on
# an H100, 4.70e7 against 4.91e7 LP/s).
METHODS = {
    "blocks-f32-device": _kernel("blocks", "float32"),
    "blocks-f32": _kernel("blocks", "float32"),
    "blocks-f64-device": _kernel("blocks", "float64"),
    "blocks-f64": _kernel("blocks", "float64"),
    "simplex-f64": _library(method="simplex"),
    "mixed": _mixed,
    "structured-f64": _library(),
    "structured-f32": _library(np.float32),
    "lanes-f32": _kernel("lanes", "float32"),
    "lanes-f64": _kernel("lanes", "float64"),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=1 << 20, help="LPs per timed call")
    ap.add_argument(
        "--check", type=int, default=4096, help="LPs whose decisions are compared with float64"
    )
    ap.add_argument("--methods", nargs="*", default=list(METHODS), choices=list(METHODS))
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument(
        "--piece",
        type=int,
        default=None,
        help="LPs per kernel program (default: the kernels' own, kernels.BLOCK_PIECE at most)",
    )
    ap.add_argument(
        "--out", type=Path, default=None, help="JSON of the rows (default: none written)"
    )
    args = ap.parse_args(argv)
    if args.n < 1 or args.check < 1:
        ap.error("--n and --check must be positive")
    P = bench.random_lps(np.random.default_rng(0), max(args.n, args.check))
    P_device = bench.on_device(P) if any(m.endswith("-device") for m in args.methods) else None
    device = jax.devices()[0]
    result = dict(
        device=f"{device.platform}:{device.device_kind}",
        jax=jax.__version__,
        n=args.n,
        piece=args.piece,
        rows=[],
    )
    print(result["device"], "jax", jax.__version__, flush=True)
    check = slice(0, args.check)
    s64 = _library()(P, check)
    for name in args.methods:
        solve = functools.partial(METHODS[name], piece=args.piece)
        lps = P_device if name.endswith("-device") else P
        try:
            t0 = time.perf_counter()
            s = solve(
                lps, check
            )  # compiles too (structured-f64: already compiled for the reference)
            first = time.perf_counter() - t0
            seconds = bench.time_best(lambda: solve(lps, slice(0, args.n)), args.repeats)
        except Exception as e:  # recorded, and the probe goes on with the next method
            row = dict(method=name, error=f"{type(e).__name__}: {str(e)[:500]}")
            print(f"{name:18s} failed: {row['error'][:300]}", flush=True)
        else:
            row = dict(
                method=name,
                lps=args.n / seconds,
                first_call_s=first,
                decision_mismatches=int(np.sum((s >= 1) != (s64 >= 1))),
                checked=args.check,
                stable=int(np.sum(s >= 1)),
            )
            print(
                f"{name:18s} {row['lps']:11.4g} LP/s at {args.n}; first call {first:.1f} s; "
                f"{row['decision_mismatches']} of {args.check} decisions differ from float64",
                flush=True,
            )
        result["rows"].append(row)
        if args.out:  # after every method: a run killed later keeps what it measured
            common.write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
