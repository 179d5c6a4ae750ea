"""Bounded-memory stability checks: ``configuration_margins`` over a large batch of LPs.

Prints LPs, wall time, LP/s and the process's peak resident memory, and writes JSON. The
default size is 1e7 LPs; ``--quick`` runs 1e5.

    python experiments/bench_stability.py [--lps 1e7] [--quick] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxforce.contacts import ContactSet  # noqa: E402
from jaxforce.objects import Object  # noqa: E402
from jaxforce.operations import operations_on_face  # noqa: E402
from jaxforce.stability import DEFAULT_CHUNK_LPS, configuration_margins  # noqa: E402


def random_edge_grasps(board: Object, n_configs: int, rng) -> ContactSet:
    """Dual-gripper contact sets on the board's long edges: two antipodal pinches per config."""
    hx, hy, hz = board.mesh.extents / 2
    points, normals = [], []
    for _ in range(2):  # two grippers
        x = rng.uniform(-hx + 0.02, hx - 0.02, n_configs)
        side = rng.choice([-1.0, 1.0], n_configs)
        y = side * (hy - rng.uniform(0.005, 0.03, n_configs))
        top = np.stack([x, y, np.full(n_configs, hz)], 1)
        bottom = np.stack([x, y, np.full(n_configs, -hz)], 1)
        points += [top, bottom]
        normals += [np.tile([0, 0, -1.0], (n_configs, 1)), np.tile([0, 0, 1.0], (n_configs, 1))]
    return ContactSet.create(
        np.stack(points, 1), np.stack(normals, 1), mu=0.5, fmax=70.0, torsion=0.0033
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lps", type=float, default=1e7)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--out", default=str(Path(__file__).parent / "results" / "bench_stability.json")
    )
    args = parser.parse_args(argv)
    import jax

    n_lps = int(1e5 if args.quick else args.lps)
    rng = np.random.default_rng(args.seed)
    board = Object.board()
    ops = operations_on_face(board.mesh, "cut", 20, seed=args.seed)
    per_config = 1 + len(ops) * 5  # gravity, then nominal + 4 primitives per operation
    n_configs = max(1, n_lps // per_config)
    contacts = random_edge_grasps(board, n_configs, rng)
    # Every load of every configuration is solved (screen=False), so LPs/s counts real LPs.
    # Warm up the compiled solver on one chunk's shape so the timing is steady-state.
    per_chunk = min(n_configs, DEFAULT_CHUNK_LPS // per_config)
    configuration_margins(
        contacts.take(slice(0, per_chunk)), ops, board, np.eye(3), progress=False, screen=False
    )
    start = time.perf_counter()
    result = configuration_margins(contacts, ops, board, np.eye(3), progress=True, screen=False)
    seconds = time.perf_counter() - start
    peak_gib = (
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    )  # ru_maxrss is KiB on Linux
    total = n_configs * per_config
    row = {
        "device": f"{jax.devices()[0].device_kind} ({platform.processor() or platform.machine()})",
        "lps": total,
        "configs": n_configs,
        "seconds": seconds,
        "lp_per_s": total / seconds,
        "peak_rss_gib": peak_gib,
        "stable_fraction": float(result.stable.mean()),
        "nan_count": int(np.isnan(result.margin).sum()),
    }
    print(f"{'device':<28} {'LPs':>11} {'s':>8} {'LP/s':>10} {'peak RSS':>9}")
    print(
        f"{row['device']:<28} {total:>11.3g} {seconds:>8.1f} {row['lp_per_s']:>10.3g} "
        f"{peak_gib:>7.2f} GiB"
    )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(row, indent=2))


if __name__ == "__main__":
    main()
