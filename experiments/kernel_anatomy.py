"""What one pivot of the simplex's block kernel costs, and what Triton compiled it to.

    python experiments/kernel_anatomy.py [--piece 131072] [--dtypes float32 float64]
        [--budgets 0 2 4 8 16 120] [--ptx DIR] [--out F.json]

Two measurements that the stage timings of profile_kernel.py cannot give:

- **Time against the pivot budget.** The Pallas pivot loop (``simplex._pallas_blocks``) over one
  piece of bench_solver.py's LPs, already on the device, with its budget cut to each of
  ``--budgets`` (the full budget, ``simplex.MAX_PIVOTS``, last). Every LP stops at its own count
  or the budget, so the loop's time against the mean pivots actually taken splits the kernel into
  a fixed part (loading the tableaus, the first pricing, storing them) and a cost per pivot: a
  least-squares line through the points, printed with the share of the full-budget time that the
  pivots take.
- **What was compiled.** Every Triton compilation of the process is captured (``jax._src.lib.
  triton.compile``, through which jax >= 0.10.3 builds a Pallas kernel) and its PTX written to
  ``--ptx``; where ``ptxas`` is found (PATH, CUDA's folder, or the ``nvidia-cuda-nvcc`` wheel that
  jax's CUDA build installs), ``ptxas -v`` reports each kernel's registers and spills. From
  those, the resident warps an SM can hold (65,536 registers, at most 32 programs) bound how
  much latency the loop can hide. The PTX's instruction counts (shuffles, barriers, shared and
  local memory) are printed beside them.

Off a GPU the loop runs in Pallas's interpreter and nothing is compiled by Triton: that only
checks that the script works.
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_solver as bench  # noqa: E402  (also puts the package on the path)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from jaxforce import simplex, solver  # noqa: E402

# H100 / H200 (sm_90): per SM
REGISTERS_PER_SM = 65536
MAX_WARPS_PER_SM = 64
MAX_PROGRAMS_PER_SM = 32

CAPTURED = []  # (kernel name, num_warps, PTX) of every Triton compilation in this process


def capture_triton_ptx():
    """Wrap jax's Triton compilation entry point so that each kernel's PTX is kept in
    :data:`CAPTURED`. Returns False where this jax has no such entry point (it builds Triton
    kernels inside XLA instead)."""
    try:
        from jax._src.lib import triton
    except ImportError:
        return False
    compile_kernel = getattr(triton, "compile", None)
    if compile_kernel is None:
        return False

    def compile_and_keep(platform, module, arch_name, *, num_warps, num_ctas, num_stages):
        result = compile_kernel(platform, module, arch_name, num_warps=num_warps, num_ctas=num_ctas,
                                num_stages=num_stages)
        ptx = getattr(result, "asm", "") or ""
        name = re.search(r"\.entry\s+(\w+)", ptx)
        CAPTURED.append((name.group(1) if name else f"kernel{len(CAPTURED)}", num_warps, ptx))
        return result

    triton.compile = compile_and_keep
    return True


def find_ptxas():
    """A ptxas executable, or None."""
    found = shutil.which("ptxas")
    if found:
        return found
    candidates = glob.glob("/usr/local/cuda*/bin/ptxas")
    for entry in sys.path:
        candidates += glob.glob(os.path.join(entry, "nvidia", "cuda_nvcc", "bin", "ptxas"))
    return next((c for c in candidates if os.access(c, os.X_OK)), None)


def ptx_counts(ptx):
    """Instruction counts of a PTX text that say where a kernel's time may go."""
    patterns = dict(instructions=r"^\s+[a-z]", shuffles=r"\bshfl\.", barriers=r"\bbar\.sync|\bbarrier\.",
                    shared_loads=r"\bld\.shared", shared_stores=r"\bst\.shared", local_loads=r"\bld\.local",
                    local_stores=r"\bst\.local", global_loads=r"\bld\.global", global_stores=r"\bst\.global",
                    fma=r"\bfma\.rn", divisions=r"\bdiv\.|\brcp\.", branches=r"\bbra\b")
    return {k: len(re.findall(p, ptx, flags=re.M)) for k, p in patterns.items()}


def ptxas_report(ptxas, ptx_path):
    """``ptxas -v`` of one PTX file: registers, spill bytes and shared memory, or the error."""
    target = re.search(r"^\.target\s+(\w+)", ptx_path.read_text(), flags=re.M)
    arch = target.group(1) if target else "sm_90"
    run = subprocess.run([ptxas, f"-arch={arch}", "-v", str(ptx_path), "-o", os.devnull], capture_output=True,
                         text=True, timeout=300)
    text = run.stdout + run.stderr
    if run.returncode:
        return dict(error=text.strip()[-400:])
    number = lambda pattern: int(m.group(1)) if (m := re.search(pattern, text)) else None  # noqa: E731
    return dict(arch=arch, registers=number(r"Used (\d+) registers"), spill_stores=number(r"(\d+) bytes spill stores"),
                spill_loads=number(r"(\d+) bytes spill loads"), stack_frame=number(r"(\d+) bytes stack frame"),
                shared=number(r"(\d+) bytes smem"))


def resident_warps(registers, num_warps):
    """Warps an sm_90 SM can hold at once for programs of ``num_warps`` warps using
    ``registers`` each thread (registers are allocated per warp in units of 256)."""
    per_warp = math.ceil(registers * 32 / 256) * 256
    programs = min(MAX_PROGRAMS_PER_SM, REGISTERS_PER_SM // (per_warp * num_warps), MAX_WARPS_PER_SM // num_warps)
    return programs * num_warps


def _best_seconds(fn, repeats):
    jax.block_until_ready(fn())
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def budget_rows(P, n, dtype, budgets, repeats, interpret):
    """Per pivot budget: the pivot loop's best seconds over ``n`` LPs and the mean pivots taken."""
    args, kw = bench.jax_inputs(P, slice(0, n))
    rows = []
    with jax.enable_x64(True):
        prepared, static, _, dt = solver._prepare(*args, kw["mu"], kw["fmax"], bench.EDGES, kw["torsion"],
                                                  bench.S_MAX, None, dtype)
        flat, _ = simplex._flat_lps(prepared)
        L, tols = simplex._layout_and_tolerances(flat[0], flat[6], static["edges"], static["soft"])
        _, padded, _ = jax.block_until_ready(simplex._block_start(*flat, jnp.asarray(bench.S_MAX, dt), **static))
        for budget in budgets:
            def loop():
                return simplex._pallas_blocks(padded, L=L, tols=tols, max_pivots=budget, block=1, num_warps=1,
                                              interpret=interpret)

            seconds = _best_seconds(loop, repeats)
            taken = np.asarray(loop()[-1])
            rows.append(dict(budget=budget, seconds=seconds, pivots_mean=float(taken.mean()),
                             pivots_max=int(taken.max())))
            print(f"{np.dtype(dtype).name} budget {budget:4d}: {1e3 * seconds:7.3f} ms, "
                  f"{taken.mean():5.2f} pivots per LP ({taken.max()} at most)", flush=True)
    return rows


def fit_line(rows):
    """Least squares ``seconds = fixed + per_pivot * pivots_mean`` over the rows."""
    x = np.array([r["pivots_mean"] for r in rows])
    y = np.array([r["seconds"] for r in rows])
    if len(rows) < 2 or np.ptp(x) == 0:
        return None
    per_pivot, fixed = np.polyfit(x, y, 1)
    full = rows[-1]
    return dict(fixed_seconds=float(fixed), seconds_per_mean_pivot=float(per_pivot),
                pivot_share_of_full=float(per_pivot * full["pivots_mean"] / full["seconds"]),
                worst_residual_seconds=float(np.max(np.abs(fixed + per_pivot * x - y))))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--piece", type=int, default=simplex.LANE_PIECE, help="LPs in the timed pivot loop")
    ap.add_argument("--dtypes", nargs="*", default=["float32", "float64"])
    ap.add_argument("--budgets", type=int, nargs="*", default=[0, 2, 4, 8, 16, simplex.MAX_PIVOTS])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--ptx", type=Path, default=None, help="folder for the captured PTX (default: not written)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    interpret = jax.default_backend() != "gpu"
    captured = capture_triton_ptx()
    device = jax.devices()[0]
    result = dict(device=f"{device.platform}:{device.device_kind}", jax=jax.__version__, piece=args.piece, dtypes={})
    print(result["device"], "jax", jax.__version__, "(Pallas interpreter)" if interpret else "", flush=True)
    P = bench.on_device(bench.random_lps(np.random.default_rng(0), args.piece))
    for dtype in args.dtypes:
        rows = budget_rows(P, args.piece, np.dtype(dtype), args.budgets, args.repeats, interpret)
        line = fit_line(rows)
        result["dtypes"][dtype] = dict(rows=rows, line=line)
        if line:
            print(f"{dtype}: fixed {1e3 * line['fixed_seconds']:.3f} ms + {1e6 * line['seconds_per_mean_pivot']:.1f} us "
                  f"per mean pivot; the pivots are {100 * line['pivot_share_of_full']:.0f}% of the full budget's "
                  f"time (worst residual {1e3 * line['worst_residual_seconds']:.3f} ms)", flush=True)
    ptxas = find_ptxas()
    kernels = []
    names = collections.Counter()
    for name, num_warps, ptx in CAPTURED:
        names[name] += 1
        row = dict(name=name, num_warps=num_warps, counts=ptx_counts(ptx))
        if args.ptx:
            args.ptx.mkdir(parents=True, exist_ok=True)
            path = args.ptx / f"{name}_{names[name]}.ptx"
            path.write_text(ptx)
            row["ptx"] = str(path)
            if ptxas:
                row["ptxas"] = ptxas_report(ptxas, path)
                if row["ptxas"].get("registers"):
                    row["resident_warps_per_sm"] = resident_warps(row["ptxas"]["registers"], num_warps)
        kernels.append(row)
        print(f"kernel {name} (warps {num_warps}): {row.get('ptxas', 'no ptxas report')}; "
              f"resident warps per SM {row.get('resident_warps_per_sm')}; PTX {row['counts']}", flush=True)
    result.update(triton_capture=captured, ptxas=ptxas, kernels=kernels)
    if not CAPTURED:
        print("no Triton compilation captured" + ("" if captured else " (this jax builds Triton kernels in XLA)"))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
