"""Where a call's device time goes, kernel by kernel: the simplex's block-kernel path run under
``jax.profiler``, its device events summed by kernel name.

    python experiments/gpu/trace_kernels.py [--n 1048576] [--piece 262144] [--dtype float32] [--out
    F.json]
        [--hlo piece_hlo.txt]

Two calls are traced, each warm, ``--repeats`` times, on bench_solver.py's LPs already on the
device:

- ``piece``: ``kernels.block_piece`` over one piece (start, Pallas pivot loop and certificate as
  one program), its inputs prepared beforehand;
- ``solve``: what gpu_probe.py's ``blocks-*-device`` times, ``--n`` LPs from the device arrays to
  ``s`` on the host: the checks and casts of ``jaxforce.lp.validation.prepare``,
  ``kernels.solve_blocks`` over its pieces, and the fetch.

For each it prints the host's wall time, the device's busy time (the union of its kernels'
intervals) and the idle rest, the kernels that took the most time, with their counts, and the
longest idle gaps, with the kernels on either side. The idle rest is what the host's
dispatches, synchronizations and copies leave the device waiting.
Off a GPU there is no device plane; the host's XLA threads are summed instead, which only checks
that the script works.
"""

from __future__ import annotations

import argparse
import collections
import glob
import math
import sys
import tempfile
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
from jaxforce.lp import kernels  # noqa: E402
from jaxforce.lp import simplex as lp_simplex  # noqa: E402


def _kernel_events(profile):
    """``(plane kind, line names, [(name, start_ns, end_ns)])``: a ``jax.profiler.ProfileData``'s
    device planes' kernel events, or off a GPU those of the host's XLA threads (every line but
    Python's)."""
    device_planes = [p for p in profile.planes if p.name.startswith("/device:")]
    if device_planes:
        lines = [line for p in device_planes for line in p.lines]
        # the streams' kernels and copies; not the derived lines (modules, ops) that repeat them
        streams = [line for line in lines if line.name.startswith("Stream")]
        lines, kind = streams or lines, "device"
    else:
        host = profile.find_plane_with_name("/host:CPU")
        lines = [line for line in (host.lines if host else []) if line.name.startswith("tf_XLA")]
        kind = "host XLA threads"
    events = [
        (e.name, e.start_ns, e.end_ns)
        for line in lines
        for e in line.events
        if e.duration_ns > 0 and not e.name.startswith(("ThreadpoolListener", "SlinkyThreadPool"))
    ]
    return kind, sorted({line.name for line in lines}), events


def _host_events(profile):
    """The host's traced events ``[(name, start_ns, end_ns)]``: Python's calls (``$file:line
    function``) and the runtime's annotations, every host line but XLA's CPU threads."""
    host = profile.find_plane_with_name("/host:CPU")
    return [
        (e.name, e.start_ns, e.end_ns)
        for line in (host.lines if host else [])
        if not line.name.startswith("tf_XLA")
        for e in line.events
        if e.duration_ns > 0
    ]


def _host_during_gaps(device_events, host_events, top, per_gap=6):
    """For each of the ``top`` longest device idle gaps, the innermost host events that cover at
    least a third of it (shortest first): what the host was doing while the device waited."""
    _, gaps = _idle_gaps(device_events)
    first = min(e[1] for e in device_events) if device_events else 0
    rows = []
    for length, at, previous, following in sorted(gaps, key=lambda g: -g[0])[:top]:
        covering = [
            (stop - start, name)
            for name, start, stop in host_events
            if min(stop, at + length) - max(start, at) >= length / 3
        ]
        rows.append(
            dict(
                ms=length / 1e6,
                at_ms=(at - first) / 1e6,
                after=previous[:60],
                before=following[:60],
                host=[dict(name=name[:100], ms=d / 1e6) for d, name in sorted(covering)[:per_gap]],
            )
        )
    return rows


def _idle_gaps(events):
    """``(span_ns, gaps)``: from the first event's start to the last one's end, and the idle gaps
    between the events' busy intervals (their union), in time order, each ``(length_ns, at_ns,
    kernel ending before it, kernel starting after it)``."""
    gaps, first, end, last = (
        [],
        None,
        -np.inf,
        None,
    )  # last: the kernel that ends the busy time so far
    for name, start, stop in sorted(events, key=lambda e: e[1]):
        first = start if first is None else first
        if last is not None and start > end:
            gaps.append((start - end, end, last, name))
        if stop > end:
            end, last = stop, name
    return (0.0 if first is None else end - first), gaps


def _busy_ns(events):
    """The length of the union of the events' intervals: time with at least one kernel running."""
    span, gaps = _idle_gaps(events)
    return span - sum(g[0] for g in gaps)


def _gaps(events, top):
    """The ``top`` longest idle gaps, longest first: each its length and start (ms, from the first
    event) and the kernels on either side. Between repeats the gap holds the host's wait for the
    last result."""
    _, gaps = _idle_gaps(events)
    first = min(e[1] for e in events) if events else 0
    return [
        dict(ms=length / 1e6, at_ms=(at - first) / 1e6, after=previous[:80], before=following[:80])
        for length, at, previous, following in sorted(gaps, key=lambda g: -g[0])[:top]
    ]


def trace(fn, repeats, top, host=False):
    """``fn`` (warm) run ``repeats`` times under the profiler: the per-call wall, device busy and
    idle milliseconds, the ``top`` kernels by total time (per call) and the ``top`` longest idle
    gaps; with ``host``, also the host's events during the longest gaps."""
    jax.block_until_ready(fn())
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp):
            t0 = time.perf_counter()
            for _ in range(repeats):
                jax.block_until_ready(fn())
            wall = (time.perf_counter() - t0) / repeats
        profile = jax.profiler.ProfileData.from_file(
            glob.glob(f"{tmp}/**/*.xplane.pb", recursive=True)[0]
        )
        kind, line_names, events = _kernel_events(profile)
        host_rows = _host_during_gaps(events, _host_events(profile), top) if host else None
    per_name = collections.defaultdict(lambda: [0, 0.0])
    for name, start, stop in events:
        per_name[name][0] += 1
        per_name[name][1] += stop - start
    busy = _busy_ns(events) / repeats / 1e6
    kernels = sorted(per_name.items(), key=lambda kv: -kv[1][1])[:top]
    return dict(
        events_from=kind,
        lines=line_names[:20],
        wall_ms=1e3 * wall,
        busy_ms=busy,
        idle_ms=1e3 * wall - busy,
        kernels=[
            dict(name=name[:160], calls=count / repeats, ms=total / repeats / 1e6)
            for name, (count, total) in kernels
        ],
        gaps=_gaps(events, top),
        **({} if host_rows is None else dict(host_during_gaps=host_rows)),
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=1 << 20, help="LPs of the traced solve")
    ap.add_argument(
        "--piece", type=int, default=kernels.BLOCK_PIECE, help="LPs of the traced piece"
    )
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--top", type=int, default=12, help="kernels listed per call")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument(
        "--host",
        action="store_true",
        help="also list what the host was doing (Python's calls, the runtime's events) in the "
        "longest gaps",
    )
    ap.add_argument(
        "--hlo",
        type=Path,
        default=None,
        help="write the piece's optimized HLO here: which operations each fusion named above holds",
    )
    args = ap.parse_args(argv)
    if min(args.n, args.piece, args.repeats) < 1:
        ap.error("--n, --piece and --repeats must be positive")
    interpret = jax.default_backend() != "gpu"
    dtype = np.dtype(args.dtype)
    P = bench.on_device(bench.random_lps(np.random.default_rng(0), max(args.n, args.piece)))
    device = jax.devices()[0]
    result = dict(
        device=f"{device.platform}:{device.device_kind}",
        jax=jax.__version__,
        dtype=dtype.name,
        n=args.n,
        piece=args.piece,
        calls={},
    )
    print(
        result["device"],
        "jax",
        jax.__version__,
        "(Pallas interpreter)" if interpret else "",
        flush=True,
    )

    args_piece, kw = bench.jax_inputs(P, slice(0, args.piece))
    with jax.enable_x64(True):
        prepared, static, _, dt = bench.prepare_lps(
            *args_piece, kw["mu"], kw["fmax"], bench.EDGES, kw["torsion"], bench.S_MAX, None, dtype
        )
        flat, _ = lp_simplex.flat_lps(prepared)
        flat = jax.block_until_ready(flat)
        s_max = jnp.asarray(bench.S_MAX, dt)
        # solve_blocks's defaults
        L, _ = lp_simplex.layout_and_tolerances(
            prepared.points, prepared.H, static["edges"], static["soft"]
        )
        entries = math.prod(kernels.padded_shape(L))
        block = max(1, kernels.BLOCK_ENTRIES // entries)
        warps = kernels.block_warps(block * entries)
        piece_options = dict(
            static, max_pivots=solver.MAX_PIVOTS, block=block, num_warps=warps, interpret=interpret
        )
        if args.hlo:
            args.hlo.parent.mkdir(parents=True, exist_ok=True)
            args.hlo.write_text(
                kernels.block_piece.lower(*flat, s_max, **piece_options).compile().as_text()
            )
        calls = {
            "piece": lambda: kernels.block_piece(*flat, s_max, **piece_options),
            "solve": lambda: bench.kernel_solve(P, slice(0, args.n), dtype, "blocks", pivots=False)[
                0
            ],
        }
        for name, fn in calls.items():
            row = trace(fn, args.repeats, args.top, host=args.host)
            lps = args.piece if name == "piece" else args.n
            row.update(lps=lps, lps_per_s=lps / (row["wall_ms"] / 1e3))
            result["calls"][name] = row
            print(
                f"{name}: {lps} LPs, wall {row['wall_ms']:.2f} ms ({row['lps_per_s']:.3g} LP/s); "
                f"{row['events_from']} busy {row['busy_ms']:.2f} ms, idle {row['idle_ms']:.2f} ms",
                flush=True,
            )
            for k in row["kernels"]:
                print(f"  {k['ms']:8.3f} ms  x{k['calls']:<5g} {k['name'][:110]}", flush=True)
            print("  longest idle gaps (all repeats):", flush=True)
            for g in row["gaps"]:
                print(
                    f"  {g['ms']:8.3f} ms at {g['at_ms']:8.2f} ms, after {g['after'][:50]}, before "
                    f"{g['before'][:50]}",
                    flush=True,
                )
            for g in row.get("host_during_gaps", []):
                print(
                    f"  gap {g['ms']:.3f} ms at {g['at_ms']:.2f} ms ({g['after'][:30]} -> "
                    f"{g['before'][:30]}), host:",
                    flush=True,
                )
                for h in g["host"]:
                    print(f"      {h['ms']:8.3f} ms  {h['name']}", flush=True)
            if args.out:  # after each call: a run cut short keeps what it traced
                common.write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
