"""Streaming: a stream of LPs far larger than memory, solved chunk by chunk, with steady throughput
and flat memory.

Each chunk of bench_solver's LPs (4 soft fingers, 8-edge pyramids, 40 generator columns) is drawn
on the fly from its own seed: in NumPy on the host, or (``--draw device``) by ``jax.random`` where
the solve runs, since on a GPU the host's NumPy draw (1-2 us per LP) would bound the stream.
It is solved by ``solver.certified_safety_factor`` (the stability stage's call: every value from a
CONVERGED solve; ``--precision float64``, the default) or ``solver.safety_factor_mixed``
(``--precision mixed``: float32 first, float64 again within its band around 1, so the decisions are
float64's while the other values carry float32's error) and reduced to running counts (stable, the
smallest ``s``, a histogram), so nothing grows with the stream. Per chunk it records the solve
time, the process's resident memory, on a GPU the device's bytes in use, how many LPs the certified
path solved again (``solver.fallback_counts``), and in the mixed mode how many it re-checked in
float64. It prints the throughput of the first, middle and last tenth of the stream and the memory
growth after the first tenth, and draws both against LPs solved.

    python experiments/bench_streaming.py [--n 4194304] [--chunk 65536] [--draw host|device]
    [--quick]
        [--precision float64|mixed] [--max-seconds S] [--out PATH.json]
"""

from __future__ import annotations

import argparse
import collections
import functools
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from bench_solver import N_CONTACTS, jax_inputs, random_lps  # noqa: E402

SCRIPT = "bench_streaming"
PRECISIONS = ("float64", "mixed")
HISTOGRAM_EDGES = np.linspace(0.0, 10.0, 41)  # s is capped at s_max = 10


def resident_mib() -> float:
    """This process's resident memory now (Linux ``/proc/self/statm``), in MiB."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def device_mib():
    """Bytes in use on the default device (a GPU), in MiB; ``None`` where JAX does not say."""
    import jax

    in_use = (jax.devices()[0].memory_stats() or {}).get("bytes_in_use")
    return None if in_use is None else in_use / 2**20


@functools.partial(jax.jit, static_argnums=1)
def random_lps_on_device(key, n):
    """bench_solver.random_lps's distribution, drawn by ``jax.random`` on the default device."""
    k_radius, k_p, k_normal, k_mu, k_dir, k_mag, k_tau, k_tau_mag = jax.random.split(key, 8)
    dtype = jnp.float64  # as the host draw: traced under enable_x64 (draw_chunk)
    radius = jax.random.uniform(k_radius, (n, 1, 1), dtype, 0.03, 0.10)
    p = jax.random.normal(k_p, (n, N_CONTACTS, 3), dtype)
    p /= jnp.linalg.norm(p, axis=-1, keepdims=True)
    normals = -p + 0.3 * jax.random.normal(k_normal, p.shape, dtype)
    normals /= jnp.linalg.norm(normals, axis=-1, keepdims=True)
    f = jax.random.normal(k_dir, (n, 3), dtype)
    f *= jax.random.uniform(k_mag, (n, 1), dtype, 5, 60) / jnp.linalg.norm(
        f, axis=-1, keepdims=True
    )
    tau = jax.random.normal(k_tau, (n, 3), dtype) * jax.random.uniform(
        k_tau_mag, (n, 1), dtype, 0, 2
    )
    return dict(
        points=p * radius,
        normals=normals,
        mu=jax.random.uniform(k_mu, (n, N_CONTACTS), dtype, 0.3, 0.8),
        fmax=jnp.full((n, N_CONTACTS), 70.0, dtype),
        torsion=jnp.full((n, N_CONTACTS), 0.005, dtype),
        wrench=jnp.concatenate([f, tau], -1),
    )


def draw_chunk(draw, seed, k, size):
    """Chunk ``k``'s LPs: from NumPy seed ``[seed, k]`` on the host, or on the device from
    ``fold_in(PRNGKey(seed), k)``; each chunk's LPs are the same whatever the chunk count."""
    if draw == "host":
        return random_lps(np.random.default_rng([seed, k]), size)
    with jax.enable_x64(True):
        P = random_lps_on_device(jax.random.fold_in(jax.random.PRNGKey(seed), k), size)
    jax.block_until_ready(P)  # so that the draw's time is not counted as the solve's
    return P


def stream(n_lps, chunk, seed, progress=True, draw="host", max_seconds=None, precision="float64"):
    """Solve ``n_lps`` LPs in chunks of ``chunk`` drawn by ``draw`` (see :func:`draw_chunk`),
    or fewer: the stream stops after the first chunk that ends past ``max_seconds``. ``precision``:
    ``"float64"`` (``certified_safety_factor``) or ``"mixed"`` (``safety_factor_mixed``). Returns
    the per-chunk records and the totals."""
    from tqdm.auto import tqdm

    from jaxforce import solver

    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}; got {precision!r}")
    records, stable, s_min, rechecked = [], 0, np.inf, 0
    solver.fallback_counts(reset=True)  # zeroed, so that each chunk reports its own
    fallbacks = collections.Counter()
    histogram = np.zeros(len(HISTOGRAM_EDGES) - 1, np.int64)
    bar = tqdm(total=n_lps, desc="LPs", unit="LP", unit_scale=True, disable=not progress)
    began = time.perf_counter()
    for k, first in enumerate(range(0, n_lps, chunk)):
        if max_seconds is not None and records and time.perf_counter() - began > max_seconds:
            break
        size = min(chunk, n_lps - first)
        start = time.perf_counter()
        args, kw = jax_inputs(draw_chunk(draw, seed, k, size))
        drawn = time.perf_counter()
        if precision == "mixed":
            s, info = solver.safety_factor_mixed(*args, **kw, return_info=True)
        else:
            s, info = solver.certified_safety_factor(*args, **kw), {"n_rechecked": 0}
        solved = time.perf_counter()
        rechecked += info["n_rechecked"]
        resolved = solver.fallback_counts(reset=True)
        fallbacks.update(resolved)
        stable += int(np.sum(s >= 1.0))
        s_min = min(s_min, float(s.min()))
        histogram += np.histogram(s, HISTOGRAM_EDGES)[0]
        records.append(
            {
                "lps_done": first + size,
                "lps": size,
                "draw_s": drawn - start,
                "solve_s": solved - drawn,
                "lp_per_s": size / (solved - drawn),
                "resident_mib": resident_mib(),
                "device_mib": device_mib(),
                "fallbacks": resolved,
                "rechecked": info["n_rechecked"],
            }
        )
        bar.update(size)
    bar.close()
    return records, {
        "stable": stable,
        "s_min": s_min,
        "histogram": histogram,
        "fallbacks": dict(fallbacks),
        "rechecked": rechecked,
    }


def summarize(records):
    """Throughput and peak resident memory of the first, middle and last tenth of the stream, and
    memory growth after the first tenth (the first chunks compile and warm caches). Resident
    memory steps up and down by about a chunk's inputs as the allocator reuses or returns them,
    so the tenths' peaks show a trend better than the growth from one chunk's value."""
    tenth = max(1, len(records) // 10)
    parts = {
        "first": records[:tenth],
        "middle": records[len(records) // 2 - tenth // 2 :][:tenth],
        "last": records[-tenth:],
    }
    rate = {
        name: sum(r["lps"] for r in part) / sum(r["solve_s"] for r in part)
        for name, part in parts.items()
    }
    after_warm_up = records[tenth - 1]
    return {
        "lp_per_s": rate,
        "last_over_middle": rate["last"] / rate["middle"],
        "resident_mib_after_first_tenth": after_warm_up["resident_mib"],
        "resident_mib_peak": max(r["resident_mib"] for r in records),
        "resident_mib_peak_by_tenth": {
            name: max(r["resident_mib"] for r in part) for name, part in parts.items()
        },
        "resident_growth_mib": max(r["resident_mib"] for r in records[tenth - 1 :])
        - after_warm_up["resident_mib"],
        "device_mib_peak": None
        if records[0]["device_mib"] is None
        else max(r["device_mib"] for r in records),
    }


def plot(records, summary, device, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = np.array([r["lps_done"] for r in records])
    fig, (ax_rate, ax_mem) = plt.subplots(1, 2, figsize=(10, 3.6))
    ax_rate.plot(done, [r["lp_per_s"] for r in records], ".", ms=3)
    ax_rate.axhline(
        summary["lp_per_s"]["middle"], color="0.5", lw=0.8, ls="--", label="middle tenth"
    )
    ax_rate.set(xlabel="LPs solved", ylabel="LP/s (per chunk)", title="throughput", ylim=(0, None))
    ax_rate.legend(frameon=False)
    ax_mem.plot(done, [r["resident_mib"] for r in records], label="host resident")
    if summary["device_mib_peak"] is not None:
        ax_mem.plot(done, [r["device_mib"] for r in records], label="device in use")
    ax_mem.set(xlabel="LPs solved", ylabel="MiB", title="memory", ylim=(0, None))
    ax_mem.legend(frameon=False)
    fig.suptitle(f"{done[-1]:,} LPs in chunks of {records[0]['lps']:,}: {device}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None):
    parser = common.add_common_arguments(
        argparse.ArgumentParser(description=__doc__.splitlines()[0])
    )
    parser.add_argument("--n", type=int, help="LPs in the stream (default 4,194,304; quick 65,536)")
    parser.add_argument(
        "--chunk",
        type=int,
        help="LPs per solve (default: stability.DEFAULT_CHUNK_LPS; quick 4,096)",
    )
    parser.add_argument(
        "--max-seconds",
        type=float,
        help="stop after the chunk that ends past this many seconds (and report what was done)",
    )
    parser.add_argument(
        "--draw",
        choices=("host", "device"),
        help="where chunks are drawn (default: host on a CPU, device on an accelerator)",
    )
    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="float64",
        help="certified float64 (the stability stage's call) or mixed: float32 first, float64 "
        "within the band around 1 (default: %(default)s)",
    )
    args = parser.parse_args(argv)
    from jaxforce import stability

    n_lps = args.n or (1 << 16 if args.quick else 1 << 22)
    chunk = args.chunk or (1 << 12 if args.quick else stability.DEFAULT_CHUNK_LPS)
    if n_lps <= 0 or chunk <= 0:
        parser.error("--n and --chunk must be positive")
    out = common.outputs(SCRIPT, args)
    device = common.device_string()
    draw = args.draw or ("host" if jax.default_backend() == "cpu" else "device")
    records, totals = stream(
        n_lps,
        chunk,
        args.seed,
        progress=not args.no_progress,
        draw=draw,
        max_seconds=args.max_seconds,
        precision=args.precision,
    )
    summary = summarize(records)
    rate = summary["lp_per_s"]
    requested, n_lps = (
        n_lps,
        records[-1]["lps_done"],
    )  # fewer where --max-seconds stopped the stream
    print(f"device: {device}")
    if n_lps < requested:
        print(
            f"stopped after {args.max_seconds:g} s (--max-seconds): {n_lps:,} of the {requested:,} "
            "LPs solved"
        )
    print(
        f"{n_lps:,} LPs ({args.precision}) in {len(records)} chunks of {chunk:,} drawn on the "
        f"{draw}: LP/s "
        f"first tenth {rate['first']:.4g}, middle {rate['middle']:.4g}, last {rate['last']:.4g} "
        f"(last / middle {summary['last_over_middle']:.3f})"
    )
    device_peak = summary["device_mib_peak"]
    print(
        f"resident memory {summary['resident_mib_after_first_tenth']:.0f} MiB after the first "
        "tenth, peak "
        f"{summary['resident_mib_peak']:.0f} MiB (growth {summary['resident_growth_mib']:+.0f} MiB)"
        + ("" if device_peak is None else f"; device peak {device_peak:.0f} MiB")
    )
    peaks = summary["resident_mib_peak_by_tenth"]
    print(
        f"peak resident memory by tenth: first {peaks['first']:.0f}, middle {peaks['middle']:.0f}, "
        f"last {peaks['last']:.0f} MiB"
    )
    print(f"stable (s >= 1): {totals['stable']:,} of {n_lps:,}; smallest s {totals['s_min']:.3g}")
    resolved = totals["fallbacks"]
    print(
        f"solved again: {resolved['float64']:,} in float64, {resolved['highs']:,} of them by HiGHS "
        f"({resolved['highs_default_tolerances']:,} only at its default tolerances)"
    )
    if args.precision == "mixed":
        share = totals["rechecked"] / n_lps
        print(f"re-checked in float64 (mixed): {totals['rechecked']:,} of {n_lps:,} ({share:.2%})")
    plot(records, summary, device, out.figure(SCRIPT))
    common.write_json(
        out.json,
        {
            "script": SCRIPT,
            "device": device,
            "quick": bool(args.quick),
            "n": n_lps,
            "n_requested": requested,
            "max_seconds": args.max_seconds,
            "chunk": chunk,
            "seed": args.seed,
            "draw": draw,
            "precision": args.precision,
            "summary": summary,
            "totals": totals,
            "records": records,
            "figures": [out.figure(SCRIPT)],
        },
    )
    print(f"wrote {out.json} and {out.figure(SCRIPT)}")
    return summary


if __name__ == "__main__":
    main()
