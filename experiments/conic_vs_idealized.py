"""Effect of the conic force model on stability checks (the thesis's Sec. 4.4.2 protocol).

For each category (cutting, drilling, puncturing): 20 operations spread evenly over the board's
top face; for each operation, 50 configurations drawn (with ``--seed``) from the candidates that
are stable under the idealized model; all 1,000 re-checked under the conic model (nF = 4). We
report how many remain stable, the checking time of both models on the same 1,000 pairs, and
sweeps over the cone half-angle and nF. Finally, on the default task: how many decisions lie
between the inscribed and the circumscribed friction pyramid (k = 8), i.e. are undecided with
respect to the exact friction cone.

The candidates are the default task's: valid dual-arm configurations of the default robot
holding the board (``tasks.default_task()``: 200 grasps per arm, one object pose).

    python experiments/conic_vs_idealized.py [--quick] [--seed 0] [--out PATH.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

SCRIPT = "conic_vs_idealized"
CATEGORY_NAMES = {"cut": "cutting", "drill": "drilling", "puncture": "puncturing"}
# The thesis's Sec. 4.4.2 numbers (of 50 per operation); cutting's is lost from the excerpt.
SEED_REMAINING = {"cut": None, "drill": 41, "puncture": 49}
HALF_ANGLES_DEG = (0.0, 10.0, 20.0, 30.0, 40.0)
N_PRIMITIVES = (3, 4, 6, 8, 16)


def solve_loads(cands: common.CandidateSet, obj, config_index, loads, *, chunk):
    """Safety factors ``(n,)`` of LP ``j``: configuration ``config_index[j]`` against the wrench
    ``loads[j]`` (about the centre of mass, object frame).

    Every solver call has the same shape (``chunk`` LPs; the tail is padded by repeating the last
    LP), so one compilation serves the whole study: on a CPU a compile costs far more than the
    checks themselves.
    """
    from jaxforce import solver

    config_index, loads = np.asarray(config_index), np.asarray(loads)
    n = len(loads)
    out = np.empty(n)
    for lo in range(0, n, chunk):
        idx = np.minimum(np.arange(lo, lo + chunk), n - 1)
        sub = cands.contacts.take(config_index[idx])
        s = solver.safety_factor(
            sub.points - obj.com,
            sub.normals,
            loads[idx],
            mu=sub.mu,
            fmax=sub.fmax,
            edges=8,
            torsion=sub.torsion,
            limits=sub.limits,
        )
        out[lo : lo + chunk] = np.asarray(s)[: min(chunk, n - lo)]
    return out


def pair_margins(
    cands: common.CandidateSet, obj, ops, op_index, config_index, *, model, chunk, n_primitives=4
):
    """Margins ``(n_pairs,)`` of ``(operation, configuration)`` pairs.

    The same quantity as ``stability.configuration_margins(...).margin[op, cfg]``: the smallest
    safety factor over gravity alone and gravity plus each force of the model (``1 + 1`` LPs per
    pair for the idealized model, ``1 + 1 + nF`` for the conic one).
    """
    from jaxforce.objects import gravity_wrench
    from jaxforce.operations import operation_wrenches

    op_index, config_index = np.asarray(op_index), np.asarray(config_index)
    w_ops = operation_wrenches(
        ops, obj.com, model=model, n_primitives=n_primitives
    )  # (n_ops, n_f, 6)
    w_g = gravity_wrench(obj.mass, cands.rotations[config_index])  # (n_pairs, 6)
    loads = np.concatenate(
        [w_g[:, None], w_g[:, None] + w_ops[op_index]], axis=1
    )  # (n_pairs, 1 + n_f, 6)
    n_pairs, n_loads = loads.shape[:2]
    s = solve_loads(cands, obj, np.repeat(config_index, n_loads), loads.reshape(-1, 6), chunk=chunk)
    return s.reshape(n_pairs, n_loads).min(axis=1)


def ideal_matrix(cands: common.CandidateSet, obj, ops, *, chunk):
    """Idealized margins ``(n_ops, n_configs)`` of every candidate against every operation."""
    from jaxforce.objects import gravity_wrench
    from jaxforce.operations import operation_wrenches

    n_configs = cands.contacts.n_configs
    w_g = gravity_wrench(obj.mass, cands.rotations)  # (n_configs, 6)
    w = operation_wrenches(ops, obj.com, model="ideal")[:, 0]  # (n_ops, 6)
    loads = np.concatenate(
        [w_g[:, None], w_g[:, None] + w[None]], axis=1
    )  # (n_configs, 1 + n_ops, 6)
    s = solve_loads(
        cands,
        obj,
        np.repeat(np.arange(n_configs), loads.shape[1]),
        loads.reshape(-1, 6),
        chunk=chunk,
    )
    s = s.reshape(n_configs, -1)
    return np.minimum(s[:, 1:], s[:, :1]).T


def highs_pair_margins(
    cands: common.CandidateSet, obj, ops, op_index, config_index, *, model, n_primitives=4
):
    """:func:`pair_margins` by HiGHS, one LP at a time (the independent reference)."""
    from jaxforce.objects import gravity_wrench
    from jaxforce.operations import operation_wrenches

    w_ops = operation_wrenches(ops, obj.com, model=model, n_primitives=n_primitives)
    out = []
    for i, c in zip(op_index, config_index):
        sub = cands.contacts.take(np.array([c]))
        w_g = gravity_wrench(obj.mass, cands.rotations[c])
        limits = None if sub.limits is None else (sub.limits[0][0], sub.limits[1][0])
        torsion = None if sub.torsion is None else sub.torsion[0]
        out.append(
            min(
                common.highs_safety_factor(
                    sub.points[0] - obj.com,
                    sub.normals[0],
                    w,
                    mu=sub.mu[0],
                    fmax=sub.fmax[0],
                    torsion=torsion,
                    limits=limits,
                )
                for w in np.concatenate([w_g[None], w_g[None] + w_ops[i]])
            )
        )
    return np.array(out)


def draw_ideal_stable(stable_ideal, n_draw, rng):
    """For each operation, ``n_draw`` distinct configurations stable under the idealized model
    (all of them when fewer exist). Returns ``(op_index, config_index, per-op counts)``."""
    ops_idx, cfg_idx, counts = [], [], []
    for i, row in enumerate(stable_ideal):
        pool = np.flatnonzero(row)
        take = rng.choice(pool, size=min(n_draw, len(pool)), replace=False) if len(pool) else pool
        ops_idx.append(np.full(len(take), i))
        cfg_idx.append(np.sort(take))
        counts.append(len(take))
    return np.concatenate(ops_idx), np.concatenate(cfg_idx), np.array(counts)


def timed_check(fn, repeat):
    """Seconds of a compiled check (the first call compiles and is reported separately)."""
    start = time.perf_counter()
    out = fn()
    first = time.perf_counter() - start
    best = np.inf
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return out, first, best


def main(argv=None):
    parser = common.add_common_arguments(
        argparse.ArgumentParser(description=__doc__.splitlines()[0])
    )
    parser.add_argument("--n-ops", type=int, help="operations per category (default 20; quick 4)")
    parser.add_argument(
        "--n-draw", type=int, help="configurations per operation (default 50; quick 10)"
    )
    parser.add_argument(
        "--grasps", type=int, help="candidate grasps per arm (default: the task's, 100; quick 30)"
    )
    parser.add_argument(
        "--joint-limits",
        action="store_true",
        help="include the arms' joint-torque rows in every check (about 12x slower on a CPU)",
    )
    parser.add_argument(
        "--candidates",
        type=int,
        default=600,
        help="configurations (a seeded random sample of the valid ones) to draw from; 0 = all",
    )
    parser.add_argument(
        "--sweep-draw",
        type=int,
        default=10,
        help="of each operation's drawn configurations, how many the sweeps re-check; 0 = all",
    )
    parser.add_argument(
        "--pyramid-configs",
        type=int,
        default=200,
        help="configurations (a seeded random sample) for the inner/outer pyramid count; 0 = all",
    )
    parser.add_argument(
        "--from-json", action="store_true", help="only redraw the figures from the output JSON"
    )
    args = parser.parse_args(argv)
    if args.from_json:
        import json

        out = common.outputs(SCRIPT, args)
        result = json.loads(out.json.read_text())
        print(report(result))
        print("redrew", *make_figures(result, out))
        return result
    out = common.outputs(SCRIPT, args)
    progress = not args.no_progress
    n_ops = args.n_ops or (4 if args.quick else 20)
    n_draw = args.n_draw or (10 if args.quick else 50)
    half_angles = (0.0, 10.0, 30.0) if args.quick else HALF_ANGLES_DEG
    n_prims = (3, 4, 8) if args.quick else N_PRIMITIVES
    repeat = 1 if args.quick else 2
    n_highs = 5 if args.quick else 40
    # LPs per solver call: the idealized check of all pairs is exactly one call, the conic one
    # (nF = 4) three, so their timings compare like for like.
    chunk = 2 * n_ops * n_draw

    from tqdm.auto import tqdm

    from jaxforce.operations import CATEGORIES, operations_on_face
    from jaxforce.stability import configuration_margins

    task = common.load_builtin_task("circular_cut")
    task = task.replace(
        seed=args.seed, n_grasps=args.grasps or (30 if args.quick else task.n_grasps)
    )
    obj = task.object
    wall = time.perf_counter()
    cands = common.candidate_set(task, progress=progress, joint_limits=args.joint_limits)
    n_valid = len(cands.configs)
    if 0 < args.candidates < n_valid:
        keep = np.sort(
            np.random.default_rng(args.seed).choice(n_valid, args.candidates, replace=False)
        )
        cands = common.CandidateSet(
            cands.grasps,
            cands.reach,
            cands.configs,
            cands.contacts.take(keep),
            cands.rotations[keep],
            cands.seconds,
        )
    n_configs = cands.contacts.n_configs
    rng = np.random.default_rng(args.seed)

    categories = {}
    bar = tqdm(CATEGORIES, desc="categories", disable=not progress)
    for kind in bar:
        ops = operations_on_face(obj.mesh, kind, n_ops, seed=args.seed)
        start = time.perf_counter()
        ideal_margin = ideal_matrix(cands, obj, ops, chunk=chunk)
        ideal_matrix_s = time.perf_counter() - start
        op_i, cfg_i, counts = draw_ideal_stable(ideal_margin >= 1.0, n_draw, rng)
        if len(op_i) == 0:
            raise ValueError(
                f"no configuration is stable under the idealized model for any {kind} operation"
            )
        ideal_m, ideal_first, ideal_s = timed_check(
            lambda: pair_margins(cands, obj, ops, op_i, cfg_i, model="ideal", chunk=chunk), repeat
        )
        conic_m, conic_first, conic_s = timed_check(
            lambda: pair_margins(
                cands, obj, ops, op_i, cfg_i, model="conic", n_primitives=4, chunk=chunk
            ),
            repeat,
        )
        # The pair check must reproduce the matrix check (same LPs, another batch layout).
        agreement = float(np.max(np.abs(ideal_m - ideal_margin[op_i, cfg_i])))
        remaining = conic_m >= 1.0
        # HiGHS on a sample of the pairs, both models: the batched solver's error on these checks.
        check = np.random.default_rng(args.seed).choice(
            len(op_i), min(n_highs, len(op_i)), replace=False
        )
        highs_error = max(
            float(np.max(np.abs(np.minimum(ref, 10.0) - mine[check])))
            for model, mine in (("ideal", ideal_m), ("conic", conic_m))
            for ref in [highs_pair_margins(cands, obj, ops, op_i[check], cfg_i[check], model=model)]
        )
        per_op = np.bincount(op_i, weights=remaining, minlength=n_ops)

        # Sweeps on the first ``sweep_draw`` drawn configurations of each operation (cost).
        rank = np.concatenate([np.arange(k) for k in counts])
        sw = (
            rank < args.sweep_draw
            if args.sweep_draw > 0 and not args.quick
            else np.ones(len(op_i), bool)
        )
        sweep_angle = []
        for deg in half_angles:
            ops_a = dataclasses.replace(ops, half_angles=np.full(len(ops), np.deg2rad(deg)))
            m = pair_margins(
                cands, obj, ops_a, op_i[sw], cfg_i[sw], model="conic", n_primitives=4, chunk=chunk
            )
            sweep_angle.append(
                {
                    "half_angle_deg": deg,
                    "checked": int(sw.sum()),
                    "remaining": int((m >= 1).sum()),
                    "fraction": float((m >= 1).mean()),
                }
            )
        sweep_nf = []
        for nf in n_prims:
            m = (
                conic_m[sw]
                if nf == 4
                else pair_margins(
                    cands,
                    obj,
                    ops,
                    op_i[sw],
                    cfg_i[sw],
                    model="conic",
                    n_primitives=nf,
                    chunk=chunk,
                )
            )
            sweep_nf.append(
                {
                    "n_primitives": nf,
                    "checked": int(sw.sum()),
                    "remaining": int((m >= 1).sum()),
                    "fraction": float((m >= 1).mean()),
                }
            )

        categories[kind] = {
            "n_operations": n_ops,
            "half_angle_deg": float(np.rad2deg(ops.half_angles[0])),
            "nominal_force_n": float(np.linalg.norm(ops.forces[0])),
            "drill_torque_nm": float(ops.torques[0]),
            "ideal_stable_candidates_per_op": (ideal_margin >= 1.0).sum(axis=1).tolist(),
            "drawn_per_op": counts.tolist(),
            "checked": int(len(op_i)),
            "ideal_stable": int((ideal_m >= 1).sum()),
            "conic_remaining": int(remaining.sum()),
            "conic_remaining_per_op": per_op.astype(int).tolist(),
            "mean_remaining_per_op": float(per_op.mean()),
            "mean_remaining_of_50": float(remaining.mean() * 50),
            "remaining_fraction": float(remaining.mean()),
            "seed_remaining_of_50": SEED_REMAINING[kind],
            "seconds": {
                "ideal_pairs": ideal_s,
                "conic_pairs": conic_s,
                "ideal_pairs_first_call": ideal_first,
                "conic_pairs_first_call": conic_first,
                "ideal_matrix": ideal_matrix_s,
            },
            "lps": {
                "ideal_pairs": int(len(op_i) * 2),
                "conic_pairs": int(len(op_i) * 6),
                "ideal_matrix": int(n_configs * (1 + n_ops)),
            },
            "conic_over_ideal_time": conic_s / ideal_s,
            "pair_vs_matrix_max_abs_diff": agreement,
            "highs_checked_pairs": int(len(check)),
            "highs_max_abs_diff": highs_error,
            "sweep_half_angle": sweep_angle,
            "sweep_n_primitives": sweep_nf,
        }
        bar.set_postfix({kind: f"{int(remaining.sum())}/{len(op_i)}"})

    # Inner vs outer pyramid (k = 8) on the default task's decisions.
    default_ops = task.operations
    sample = np.arange(n_configs)
    if 0 < args.pyramid_configs < n_configs:
        sample = np.sort(
            np.random.default_rng(args.seed).choice(n_configs, args.pyramid_configs, replace=False)
        )
    start = time.perf_counter()
    inner = configuration_margins(
        cands.contacts.take(sample),
        default_ops,
        obj,
        cands.rotations[sample],
        model=task.model,
        n_primitives=task.n_primitives,
        pyramid="inner",
        progress=progress,
    )
    outer = configuration_margins(
        cands.contacts.take(sample),
        default_ops,
        obj,
        cands.rotations[sample],
        model=task.model,
        n_primitives=task.n_primitives,
        pyramid="outer",
        progress=progress,
    )
    pyramid_s = time.perf_counter() - start
    undecided = outer.stable & ~inner.stable
    pyramid = {
        "task": task.name,
        "edges": 8,
        "configurations": int(len(sample)),
        "of_configurations": int(n_configs),
        "decisions": int(inner.stable.size),
        "stable_inner": int(inner.stable.sum()),
        "stable_outer": int(outer.stable.sum()),
        "undecided": int(undecided.sum()),
        "undecided_fraction": float(undecided.mean()),
        "undecided_per_op": undecided.sum(axis=1).tolist(),
        "inner_not_outer": int(
            (inner.stable & ~outer.stable).sum()
        ),  # must be 0: inner cone inside outer
        "seconds": pyramid_s,
    }
    result = {
        "script": SCRIPT,
        "device": common.device_string(),
        "quick": bool(args.quick),
        "seed": args.seed,
        "params": {
            "n_ops": n_ops,
            "n_draw": n_draw,
            "n_grasps": task.n_grasps,
            "n_poses": task.n_poses,
            "n_configs": n_configs,
            "n_valid_configs": n_valid,
            "object": obj.name,
            "mass_kg": float(obj.mass),
            "edges": 8,
            "mu": float(task.gripper.mu),
            "fmax_n": float(task.gripper.fmax),
            "n_primitives": 4,
            "repeat": repeat,
            "lps_per_call": chunk,
            "sweep_draw": args.sweep_draw,
            "joint_limits": bool(args.joint_limits),
        },
        "categories": categories,
        "pyramid": pyramid,
        "candidate_seconds": cands.seconds,
        "wall_s": time.perf_counter() - wall,
    }

    result["figures"] = [str(out.figure("conic_vs_idealized")), str(out.figure("conic_sweeps"))]
    common.write_json(out.json, result)  # before drawing: a figure bug must not cost the run
    fig_bars, fig_sweeps = make_figures(result, out)
    print(report(result))
    print(f"wrote {out.json}, {fig_bars}, {fig_sweeps} ({result['wall_s']:.0f} s)")
    return result


def per_draw(category: dict, n_draw: int) -> float:
    """Conic-stable configurations per ``n_draw`` idealized-stable ones, pooled over operations."""
    return n_draw * sum(category["conic_remaining_per_op"]) / sum(category["drawn_per_op"])


def make_figures(result, out: common.Outputs):
    from jaxforce import plots

    cats = result["categories"]
    names = [CATEGORY_NAMES[k] for k in cats]
    n_draw = result["params"]["n_draw"]
    fig, ax = plots.new_figure(1, 1, size=(6.4, 4.2))
    # Per n_draw idealized-stable configurations, pooled over the operations (an operation near
    # the board's centre may have fewer than n_draw to draw from): the thesis's "of 50" scale.
    plots.plot_grouped_bars(
        names,
        {
            "idealized (drawn stable)": [float(n_draw)] * len(cats),
            "conic, nF = 4": [per_draw(c, n_draw) for c in cats.values()],
        },
        ax=ax,
        ylabel=f"conic-stable per {n_draw} idealized-stable configurations",
        fmt="{:.1f}",
        reference={
            "thesis Sec. 4.4.2": [
                None
                if c["seed_remaining_of_50"] is None
                else c["seed_remaining_of_50"] * n_draw / 50
                for c in cats.values()
            ]
        },
    )
    ax.set_ylim(0, n_draw * 1.3)
    ax.legend(loc="upper center", ncol=3, fontsize=8)
    ax.set_title(
        f"{result['params']['n_ops']} operations per category, {n_draw} idealized-stable "
        "configurations "
        f"each\n({result['params']['n_configs']} candidates, board "
        f"{result['params']['mass_kg']:.2f} kg, "
        f"mu = {result['params']['mu']:g})",
        fontsize=9,
    )
    bars = plots.save_figure(fig, out.figure("conic_vs_idealized"))

    fig, (a1, a2) = plots.new_figure(1, 2, size=(10.0, 4.0))
    plots.plot_curves(
        None,
        {
            CATEGORY_NAMES[k]: (
                [s["half_angle_deg"] for s in c["sweep_half_angle"]],
                [s["fraction"] for s in c["sweep_half_angle"]],
            )
            for k, c in cats.items()
        },
        ax=a1,
        xlabel="cone half-angle [deg] (nF = 4)",
        ylabel="remaining fraction under the conic model",
    )
    for k, c in cats.items():
        a1.axvline(c["half_angle_deg"], color=f"C{list(cats).index(k)}", ls=":", lw=1)
    plots.plot_curves(
        None,
        {
            CATEGORY_NAMES[k]: (
                [s["n_primitives"] for s in c["sweep_n_primitives"]],
                [s["fraction"] for s in c["sweep_n_primitives"]],
            )
            for k, c in cats.items()
        },
        ax=a2,
        xlabel="primitive forces nF (default half-angles)",
        logx=True,
    )
    a2.set_xticks([s["n_primitives"] for s in next(iter(cats.values()))["sweep_n_primitives"]])
    a2.set_xticklabels(
        [str(s["n_primitives"]) for s in next(iter(cats.values()))["sweep_n_primitives"]]
    )
    a2.minorticks_off()
    for a in (a1, a2):
        a.set_ylim(0, 1.05)
    a1.set_title("dotted: each category's default half-angle", fontsize=8)
    sweeps = plots.save_figure(fig, out.figure("conic_sweeps"))
    return bars, sweeps


def report(result) -> str:
    p = result["params"]
    rows = []
    for kind, c in result["categories"].items():
        seed = c["seed_remaining_of_50"]
        rows.append(
            [
                CATEGORY_NAMES[kind],
                f"{c['half_angle_deg']:.0f}",
                c["checked"],
                c["conic_remaining"],
                f"{per_draw(c, p['n_draw']):.1f} / {p['n_draw']}",
                "lost" if seed is None else f"{seed} / 50",
                f"{c['seconds']['ideal_pairs'] * 1e3:.1f}",
                f"{c['seconds']['conic_pairs'] * 1e3:.1f}",
                f"{c['conic_over_ideal_time']:.2f}",
            ]
        )
    lines = [
        f"device: {result['device']}; {p['n_configs']} candidate configurations drawn from "
        f"{p.get('n_valid_configs', p['n_configs'])} valid ones ({p['n_grasps']} grasps per arm), "
        f"joint-torque limits {'on' if p['joint_limits'] else 'off'}",
        "",
        common.format_table(
            [
                "category",
                "half-angle [deg]",
                "checked (ideal-stable)",
                "conic-stable",
                "per drawn",
                "thesis",
                "ideal [ms]",
                "conic nF=4 [ms]",
                "time ratio",
            ],
            rows,
        ),
        "",
    ]
    angles = [
        s["half_angle_deg"] for s in next(iter(result["categories"].values()))["sweep_half_angle"]
    ]
    lines.append(
        common.format_table(
            ["category"] + [f"{a:g} deg" for a in angles],
            [
                [CATEGORY_NAMES[k]] + [f"{s['fraction']:.3f}" for s in c["sweep_half_angle"]]
                for k, c in result["categories"].items()
            ],
        )
    )
    lines.append("")
    nfs = [
        s["n_primitives"] for s in next(iter(result["categories"].values()))["sweep_n_primitives"]
    ]
    lines.append(
        common.format_table(
            ["category"] + [f"nF={n}" for n in nfs],
            [
                [CATEGORY_NAMES[k]] + [f"{s['fraction']:.3f}" for s in c["sweep_n_primitives"]]
                for k, c in result["categories"].items()
            ],
        )
    )
    py = result["pyramid"]
    lines += [
        "",
        f"default task, k = {py['edges']}, {py['configurations']} of {py['of_configurations']} "
        f"configurations: {py['decisions']} decisions, stable with the inner pyramid "
        f"{py['stable_inner']}, with the outer {py['stable_outer']}; undecided w.r.t. the exact "
        "cone "
        f"{py['undecided']} ({100 * py['undecided_fraction']:.2f}%)",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
