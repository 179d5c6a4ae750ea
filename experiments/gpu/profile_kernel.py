"""Where the simplex's block kernel spends its time: each stage of ``kernels.solve_blocks`` timed
on its own over one piece of LPs, already on the device, with ``block_until_ready``.

    python experiments/gpu/profile_kernel.py [--piece 131072] [--settings 1:1 4:4 ...] [--inputs
    host device]
        [--out F.json]

Stages: the preparation (``jaxforce.lp.validation.prepare``: the input checks, and the copy to
the device where ``--inputs host``; with ``--inputs device`` the LPs are on the device already),
the XLA start (``_block_start``: the starting tableaus, padded), the Pallas pivot loop
(``_pallas_blocks``) and the XLA certificate (``_block_certify``, which computes its own start);
then the three as the one program that ``solve_blocks`` runs per piece (``_block_piece``). For the
pivot loop it
prints the bytes each LP's padded tableau moves (read once, written once) and the HBM bandwidth
that would imply, and the lane operations of its pivots, so one can see whether the loop is
bound by memory, arithmetic, or neither (latency and occupancy). Off a GPU the loop runs in
Pallas's interpreter, which only checks that the script works.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # experiments/: bench_solver, common
sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_solver as bench  # noqa: E402  (also puts the package on the path)
import common  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from jaxforce import solver  # noqa: E402
from jaxforce.lp import kernels, validation  # noqa: E402
from jaxforce.lp import simplex as lp_simplex  # noqa: E402


def best_seconds(fn, repeats):
    """The best of ``repeats`` timed calls of ``fn``, each until its outputs are ready, after one
    call that compiles and warms up."""
    jax.block_until_ready(fn())  # compile / warm up
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def profile(P, n, dtype, block, num_warps, repeats, interpret, inputs):
    """One row: the stages' best seconds over ``repeats`` of the ``n`` LPs ``P`` (on the host for
    ``inputs`` "host", on the device for "device")."""
    args, kw = bench.jax_inputs(P, slice(0, n))
    with jax.enable_x64(True):

        def prepare():
            prepared, static, _, dt = bench.prepare_lps(
                *args, kw["mu"], kw["fmax"], bench.EDGES, kw["torsion"], bench.S_MAX, None, dtype
            )
            flat, _ = lp_simplex.flat_lps(prepared)  # H, h broadcast per LP, as solve_blocks does
            return flat, static, dt

        t_prepare = best_seconds(lambda: prepare()[0], repeats)
        # of which the fused input checks (accelerator inputs; NumPy inputs are checked on the host)
        named = dict(
            points=args[0],
            normals=args[1],
            wrench=args[2],
            mu=kw["mu"],
            fmax=kw["fmax"],
            torsion=kw["torsion"],
        )
        t_checks = best_seconds(lambda: validation.device_facts(named), repeats)
        prepared, static, dt = prepare()
        s_max = jnp.asarray(bench.S_MAX, dt)
        L, tols = lp_simplex.layout_and_tolerances(
            prepared.points, prepared.H, static["edges"], static["soft"]
        )
        padded = jax.block_until_ready(kernels.block_start(*prepared, s_max, **static))
        t_start = best_seconds(lambda: kernels.block_start(*prepared, s_max, **static), repeats)

        def pivots():
            return kernels.pallas_blocks(
                padded,
                L=L,
                tols=tols,
                max_pivots=solver.MAX_PIVOTS,
                block=block,
                num_warps=num_warps,
                interpret=interpret,
            )

        t_pivots = best_seconds(pivots, repeats)
        pivoted = pivots()
        t_cert = best_seconds(
            lambda: kernels.block_certify(*prepared, s_max, *pivoted, **static), repeats
        )
        t_piece = best_seconds(
            lambda: kernels.block_piece(
                *prepared,
                s_max,
                **static,
                max_pivots=solver.MAX_PIVOTS,
                block=block,
                num_warps=num_warps,
                interpret=interpret,
            ),
            repeats,
        )
        counts = np.asarray(pivoted[-1])
    RP, CP = padded.shape[1:]
    itemsize = np.dtype(dtype).itemsize
    tableau_bytes = 2 * RP * CP * itemsize  # read in, written out
    # per pivot, over the padded tableau: the rank-one update (a multiply and a subtract), the
    # column, row and objective picks (a compare, select and add each), and the entering reductions
    ops_per_pivot = RP * CP * (2 + 3 * 3)
    # a program runs until its block's slowest LP: its pivots are the block's largest count
    slowest = counts[: n // block * block].reshape(-1, block).max(axis=1)
    stages = dict(prepare=t_prepare, start=t_start, pivots=t_pivots, certificate=t_cert)
    total = sum(stages.values())
    return dict(
        dtype=np.dtype(dtype).name,
        block=block,
        num_warps=num_warps,
        inputs=inputs,
        n=n,
        padded_shape=[RP, CP],
        seconds=stages,
        share={k: v / total for k, v in stages.items()},
        lps_all_stages=n / total,
        piece_seconds=t_piece,
        lps_prepare_and_piece=n / (t_prepare + t_piece),
        device_checks_seconds=t_checks,
        lps_pivot_loop=n / t_pivots,
        pivots_mean=float(counts.mean()),
        pivots_block_slowest_mean=float(slowest.mean()),
        pivot_loop_gb_per_s=n * tableau_bytes / t_pivots / 1e9,
        pivot_loop_gops_per_s=n * float(slowest.mean()) * ops_per_pivot / t_pivots / 1e9,
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--piece", type=int, default=kernels.LANE_PIECE, help="LPs timed in one call of each stage"
    )
    ap.add_argument(
        "--settings",
        nargs="*",
        default=["1:1", "4:4", "2:2", "4:1", "4:8", "8:8"],
        help="kernel settings B:W (LPs per program : warps per program; 1:1 is the default's)",
    )
    ap.add_argument("--dtypes", nargs="*", default=["float32", "float64"])
    ap.add_argument(
        "--inputs",
        nargs="*",
        default=["device", "host"],
        choices=["device", "host"],
        help="where the LPs start: on the device, or in host memory (copied in the preparation)",
    )
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    interpret = jax.default_backend() != "gpu"
    host = bench.random_lps(np.random.default_rng(0), args.piece)
    lps = dict(host=host, device=bench.on_device(host) if "device" in args.inputs else None)
    device = jax.devices()[0]
    result = dict(device=f"{device.platform}:{device.device_kind}", jax=jax.__version__, rows=[])
    print(
        result["device"],
        "jax",
        jax.__version__,
        "(Pallas interpreter)" if interpret else "",
        flush=True,
    )
    for inputs, dtype, setting in itertools.product(args.inputs, args.dtypes, args.settings):
        block, warps = (int(v) for v in setting.split(":"))
        label = f"{dtype} B={block} w={warps} inputs on {inputs}"
        try:
            row = profile(
                lps[inputs],
                args.piece,
                np.dtype(dtype),
                block,
                warps,
                args.repeats,
                interpret,
                inputs,
            )
        except Exception as e:  # a setting Triton cannot build is recorded; the next one runs
            row = dict(
                dtype=dtype,
                block=block,
                num_warps=warps,
                inputs=inputs,
                error=f"{type(e).__name__}: {str(e)[:400]}",
            )
            print(f"{label}: failed: {row['error'][:200]}", flush=True)
        else:
            sec = row["seconds"]
            print(
                f"{label}: {row['lps_all_stages']:.3g} LP/s all stages, "
                f"pivot loop {row['lps_pivot_loop']:.3g} LP/s "
                f"({row['pivot_loop_gb_per_s']:.0f} GB/s, {row['pivot_loop_gops_per_s']:.0f} "
                "Gop/s); "
                "ms: "
                + ", ".join(f"{k} {1e3 * v:.1f}" for k, v in sec.items())
                + f" (of it the device's fused checks {1e3 * row['device_checks_seconds']:.1f})"
                + f"; pivots {row['pivots_mean']:.1f} (block's slowest "
                f"{row['pivots_block_slowest_mean']:.1f})"
                + f"; start, loop and certificate as one program {1e3 * row['piece_seconds']:.1f} "
                "ms, "
                f"with the preparation {row['lps_prepare_and_piece']:.3g} LP/s",
                flush=True,
            )
        result["rows"].append(row)
        if args.out:
            common.write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
