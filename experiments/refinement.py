"""Gradient refinement of grasps (and of intermediate poses): what it buys.

Studies (friction and force-limit margins, soft fingers, conic model; arm joint-torque limits are
left out on both sides of every comparison, since refinement does not re-solve IK per step):
  1. board: the default task's circular cut on the 40 x 30 x 2 cm board, valid dual-arm
     configurations of the default robot (IK-reachable, collision-free). A random sample of
     configurations is refined; margin distributions and operations covered before and after.
  2. mesh: a cylinder saved to STL and loaded back through trimesh, held by random pairs of
     non-colliding grasps, against drilling into its side and a cut across its top.
  3. moves: the regrasp-minimal plan of the circular cut (gripper moves, DP) over the sampled
     configurations, and over the same plus the refined versions of the best-covering ones
     (each refined configuration gets grasps of its own, so switching to it is a move).
  4. hold poses: one gripper holding the flat board must turn it before the other may let go:
     optax ascent on the orientation vs the sampled ring search of transitions.py (smallest
     rotation with a gravity margin >= 1).

Usage: ``python experiments/refinement.py [--quick] [--seed N]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (
    add_common_arguments,
    candidate_set,
    device_string,
    format_table,
    load_builtin_task,  # noqa: E402
    outputs,
    write_json,
)

from jaxforce import operations as O  # noqa: E402
from jaxforce import planner  # noqa: E402
from jaxforce.contacts import ContactSet  # noqa: E402
from jaxforce.grasps import Gripper, grippers_collide, sample_grasps  # noqa: E402
from jaxforce.objects import Object, rotation_matrix  # noqa: E402
from jaxforce.refine import optimize_hold_pose, refine_grasps  # noqa: E402
from jaxforce.stability import configuration_margins  # noqa: E402
from jaxforce.transitions import DEFAULT_ANGLES_DEG, fibonacci_axes, hold_margins  # noqa: E402


def log(msg):
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def friction_contacts(gripper, grasps, left, right):
    """Dual-arm contact sets without joint-torque limits."""
    return ContactSet.create(
        np.concatenate([grasps.points[left], grasps.points[right]], axis=1),
        np.concatenate([grasps.normals[left], grasps.normals[right]], axis=1),
        mu=gripper.mu,
        fmax=gripper.fmax,
        torsion=gripper.torsion(),
    )


def summary(before, after):
    gain = after - before
    return {
        "n": int(len(before)),
        "median_before": float(np.median(before)),
        "median_after": float(np.median(after)),
        "mean_gain": float(gain.mean()),
        "median_relative_gain": float(np.median(gain / np.maximum(before, 1e-9))),
        "improved": int(np.sum(after > before * (1 + 1e-6))),
        "stable_before": int(np.sum(before >= 1)),
        "stable_after": int(np.sum(after >= 1)),
    }


LEARNING_RATE = 0.2  # Adam, parameter units (offset 1 cm, tilt 0.1 rad): ~2 mm per step at first


def study_board(args, rng, n_refine, steps, n_configs):
    task = load_builtin_task("circular_cut")
    task = task.replace(n_grasps=30 if args.quick else 60)
    log(f"board: sampling {task.n_grasps} grasps, IK and configurations")
    cand = candidate_set(task, progress=not args.no_progress)
    configs, grasps, gripper, obj = cand.configs, cand.grasps, task.gripper, task.object
    n_valid = len(configs)
    # a random subset of the valid configurations is the candidate set of every board study
    # (the 2-core CI-class machine solves a few hundred LPs per second under load)
    sub = np.sort(rng.choice(n_valid, size=min(n_configs, n_valid), replace=False))
    configs = type(configs)(configs.pose_index[sub], configs.left[sub], configs.right[sub])
    cand = dataclasses.replace(cand, configs=configs, rotations=cand.rotations[sub])
    log(
        f"board: {n_valid} valid configurations, {len(configs)} drawn; their margins (friction "
        "only)"
    )
    contacts = friction_contacts(gripper, grasps, configs.left, configs.right)
    t0 = time.perf_counter()
    full = configuration_margins(
        contacts,
        task.operations,
        obj,
        cand.rotations,
        model=task.model,
        n_primitives=task.n_primitives,
        progress=not args.no_progress,
        screen=False,
    )
    margins_s = time.perf_counter() - t0
    pick = rng.choice(len(configs), size=min(n_refine, len(configs)), replace=False)
    robot = task.load_robot()
    poses = cand.reach.object_poses[configs.pose_index]
    log(f"board: refining {len(pick)} random configurations, {steps} steps")
    t0 = time.perf_counter()
    r = refine_grasps(
        obj,
        gripper,
        grasps,
        np.stack([configs.left[pick], configs.right[pick]], 1),
        task.operations,
        cand.rotations[pick],
        model=task.model,
        n_primitives=task.n_primitives,
        steps=steps,
        learning_rate=LEARNING_RATE,
        robot=robot,
        object_poses=poses[pick],
    )
    refine_s = time.perf_counter() - t0
    covered_before = (r.op_margin_before >= 1).sum(0)
    covered_after = (r.op_margin_after >= 1).sum(0)
    return dict(
        task=task,
        cand=cand,
        full=full,
        robot=robot,
        result=r,
        pick=pick,
        json={
            "n_grasps": len(grasps),
            "n_valid_configurations": n_valid,
            "n_configurations": len(configs),
            "n_refined": len(pick),
            "steps": steps,
            "margins_s": margins_s,
            "refine_s": refine_s,
            "margin": summary(r.margin_before, r.margin_after),
            "ops_covered_mean_before": float(covered_before.mean()),
            "ops_covered_mean_after": float(covered_after.mean()),
            "ops_covered_gain_max": int((covered_after - covered_before).max()),
            "changed": int(r.changed.sum()),
            "rejected_projections": int(r.rejected.sum()),
            "margin_before": r.margin_before,
            "margin_after": r.margin_after,
            "history_mean": r.history.mean(axis=1),
        },
    )


def study_mesh(args, rng, n_refine, steps):
    mesh_obj = Object.cylinder(0.03, 0.24, density=700.0, name="cylinder")
    folder = Path(tempfile.mkdtemp(prefix="jaxforce-refine-"))
    path = folder / "cylinder.stl"
    mesh_obj.mesh.export(path)
    obj = Object.from_file(path, density=700.0, name="cylinder (STL)")
    gripper = Gripper()
    grasps = sample_grasps(obj, gripper, 30 if args.quick else 80, seed=args.seed)
    drill_z = np.linspace(-0.08, 0.08, 4)
    angles = np.linspace(0, 2 * np.pi, 4, endpoint=False)
    pts = np.stack([0.03 * np.cos(angles), 0.03 * np.sin(angles), drill_z], 1)
    drills = O.drilling(pts, -pts * np.array([1, 1, 0]) / 0.03)
    cut = O.line_cut((-0.02, 0.0, 0.12), (0.02, 0.0, 0.12), n_forces=4)
    ops = O.Operations.concatenate([drills, cut])
    pairs = []
    tries = 0
    while len(pairs) < n_refine and tries < 50 * n_refine:
        tries += 1
        a, b = (int(v) for v in rng.integers(0, len(grasps), 2))
        if a != b and not grippers_collide(
            gripper, grasps.poses[a], grasps.widths[a], grasps.poses[b], grasps.widths[b]
        ):
            pairs.append((a, b))
    log(
        f"mesh: {obj.name}, {len(grasps)} grasps, refining {len(pairs)} random pairs, {steps} steps"
    )
    t0 = time.perf_counter()
    r = refine_grasps(
        obj,
        gripper,
        grasps,
        np.array(pairs),
        ops,
        np.eye(3),
        steps=steps,
        learning_rate=LEARNING_RATE,
    )
    refine_s = time.perf_counter() - t0
    return dict(
        result=r,
        json={
            "object": obj.name,
            "mass_kg": obj.mass,
            "n_grasps": len(grasps),
            "n_ops": len(ops.kinds),
            "n_refined": len(pairs),
            "steps": steps,
            "refine_s": refine_s,
            "margin": summary(r.margin_before, r.margin_after),
            "ops_covered_mean_before": float((r.op_margin_before >= 1).sum(0).mean()),
            "ops_covered_mean_after": float((r.op_margin_after >= 1).sum(0).mean()),
            "changed": int(r.changed.sum()),
            "margin_before": r.margin_before,
            "margin_after": r.margin_after,
        },
    )


def study_moves(args, board, n_best, steps):
    """DP gripper moves over the sampled configurations, then with refined versions added."""
    task, cand, full = board["task"], board["cand"], board["full"]
    configs, grasps = cand.configs, cand.grasps
    n_poses, n_grasps = cand.reach.reachable_left.shape
    n_ops = len(task.operations.kinds)

    def plan(margin, pose_index, left, right, n_g):
        stable, m = planner.feasibility_tensor(
            margin,
            pose_index,
            left,
            right,
            n_poses=n_poses,
            n_left=n_g,
            n_right=n_g,
            stable=margin >= 1.0,
        )
        infeasible = [int(i) for i in np.flatnonzero(~stable.reshape(n_ops, -1).any(1))]
        if infeasible:
            return None, infeasible
        return planner.min_regrasp_sequence(stable, m, poses=True), []

    base, missing = plan(full.margin, configs.pose_index, configs.left, configs.right, n_grasps)
    # refine the configurations that cover the most operations (ties: the larger smallest margin)
    covered = (full.margin >= 1).sum(0)
    order = np.lexsort((-full.margin.min(0), -covered))[:n_best]
    log(f"moves: refining the {len(order)} best-covering configurations ({steps} steps)")
    r = refine_grasps(
        task.object,
        task.gripper,
        grasps,
        np.stack([configs.left[order], configs.right[order]], 1),
        task.operations,
        cand.rotations[order],
        model=task.model,
        n_primitives=task.n_primitives,
        steps=steps,
        learning_rate=LEARNING_RATE,
        robot=board["robot"],
        object_poses=cand.reach.object_poses[configs.pose_index[order]],
    )
    keep = r.changed
    k = int(keep.sum())
    new_left = n_grasps + 2 * np.arange(k)
    new_right = new_left + 1
    margin_all = np.concatenate([full.margin, r.op_margin_after[:, keep]], axis=1)
    refined_plan, missing_r = plan(
        margin_all,
        np.concatenate([configs.pose_index, configs.pose_index[order][keep]]),
        np.concatenate([configs.left, new_left]),
        np.concatenate([configs.right, new_right]),
        n_grasps + 2 * k,
    )
    out = {
        "n_best_refined": int(len(order)),
        "n_changed": k,
        "ops_covered_best_before": int(covered.max()),
        "ops_covered_best_after": int(max(covered.max(), (r.op_margin_after >= 1).sum(0).max())),
        "covered_before": (r.op_margin_before >= 1).sum(0),
        "covered_after": (r.op_margin_after >= 1).sum(0),
    }
    if base is None:
        out["note"] = f"operations {missing} have no stable sampled configuration"
    else:
        out.update(gripper_moves_before=int(base.cost), min_margin_before=float(base.min_margin))
    if refined_plan is not None:
        out.update(
            gripper_moves_after=int(refined_plan.cost),
            min_margin_after=float(refined_plan.min_margin),
        )
    return out


def study_hold(args, n_holds):
    """Turning the flat board so that one gripper alone holds it: optax vs the ring search."""
    obj = Object.board()
    gripper = Gripper()
    grasps = sample_grasps(obj, gripper, n_holds, seed=args.seed + 1)
    cs = ContactSet.create(
        grasps.points, grasps.normals, mu=gripper.mu, fmax=gripper.fmax, torsion=gripper.torsion()
    )
    T0 = np.eye(4)
    T0[:3, 3] = (0.55, 0.0, 1.0)
    t0 = time.perf_counter()
    opt = optimize_hold_pose(cs, obj, T0, steps=60, learning_rate=0.08)
    opt_s = time.perf_counter() - t0
    # the ring search of transitions.py: rotations about Fibonacci axes by growing angles
    axes = fibonacci_axes(14)
    ring_angle = np.full(len(grasps), np.nan)
    t0 = time.perf_counter()
    for angle in np.deg2rad(DEFAULT_ANGLES_DEG):
        todo = np.flatnonzero(np.isnan(ring_angle))
        if len(todo) == 0:
            break
        R = np.stack([rotation_matrix(a, angle) for a in axes])  # (n_axes, 3, 3)
        idx = np.repeat(todo, len(axes))
        s = hold_margins(cs.take(idx), obj, np.tile(R, (len(todo), 1, 1))).reshape(
            len(todo), len(axes)
        )
        ring_angle[todo[(s >= 1).any(1)]] = angle
    ring_s = time.perf_counter() - t0
    both = opt.found & ~np.isnan(ring_angle)
    return {
        "n_holds": len(grasps),
        "optax_found": int(opt.found.sum()),
        "ring_found": int((~np.isnan(ring_angle)).sum()),
        "optax_s": opt_s,
        "ring_s": ring_s,
        "optax_only": int((opt.found & np.isnan(ring_angle)).sum()),
        "ring_only": int((~opt.found & ~np.isnan(ring_angle)).sum()),
        "median_angle_deg_optax": float(np.degrees(np.median(opt.angle[both])))
        if both.any()
        else None,
        "median_angle_deg_ring": float(np.degrees(np.median(ring_angle[both])))
        if both.any()
        else None,
        "margin_start_median": float(np.median(opt.margin_start)),
        "margin_optax": opt.margin,
        "angle_optax_deg": np.degrees(opt.angle),
        "angle_ring_deg": np.where(np.isnan(ring_angle), -1.0, np.degrees(ring_angle)),
    }


def figure(path, board, mesh, moves):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 4, figsize=(17, 4))
    for a, study, title in (
        (ax[0], board, "board, circular cut"),
        (ax[1], mesh, "cylinder (STL), drill + cut"),
    ):
        r = study["result"]
        hi = max(r.margin_after.max(), 1.0) * 1.05
        a.scatter(r.margin_before, r.margin_after, s=12, c=np.where(r.changed, "C0", "0.6"))
        a.plot([0, hi], [0, hi], "k--", lw=0.8)
        a.axhline(1.0, color="C3", lw=0.6)
        a.axvline(1.0, color="C3", lw=0.6)
        a.set(
            xlabel="smallest margin before",
            ylabel="after refinement",
            title=title,
            xlim=(0, hi),
            ylim=(0, hi),
        )
    r = board["result"]
    bins = np.linspace(0, max(1.2, r.margin_after.max()) * 1.02, 25)
    ax[2].hist(r.margin_before, bins, alpha=0.6, label="sampled")
    ax[2].hist(r.margin_after, bins, alpha=0.6, label="refined")
    ax[2].axvline(1.0, color="C3", lw=0.8)
    ax[2].set(
        xlabel="smallest margin (board)", ylabel="configurations", title="margin distribution"
    )
    ax[2].legend()
    ax[3].scatter(moves["covered_before"], moves["covered_after"], s=14)
    n = max(np.max(moves["covered_after"]), 1)
    ax[3].plot([0, n], [0, n], "k--", lw=0.8)
    title = "best-covering configs"
    if "gripper_moves_before" in moves and "gripper_moves_after" in moves:
        title += (
            f"\nDP gripper moves {moves['gripper_moves_before']} -> {moves['gripper_moves_after']}"
        )
    ax[3].set(xlabel="operations covered before", ylabel="after refinement", title=title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    parser = add_common_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    args = parser.parse_args(argv)
    out = outputs("refinement", args)
    rng = np.random.default_rng(args.seed)
    n_refine, steps, n_best, n_configs = (8, 5, 4, 120) if args.quick else (40, 20, 20, 400)
    log(f"device: {device_string()}")
    board = study_board(args, rng, n_refine, steps, n_configs)
    mesh = study_mesh(args, rng, n_refine, steps)
    moves = study_moves(args, board, n_best, steps)
    log("hold poses: optax vs ring search")
    hold = study_hold(args, 8 if args.quick else 40)
    rows = []
    for name, s in (("board", board["json"]), ("cylinder (STL)", mesh["json"])):
        m = s["margin"]
        rows.append(
            [
                name,
                m["n"],
                m["median_before"],
                m["median_after"],
                m["median_relative_gain"],
                m["improved"],
                f"{m['stable_before']} -> {m['stable_after']}",
                f"{s['ops_covered_mean_before']:.2f} -> {s['ops_covered_mean_after']:.2f}",
                s["refine_s"],
            ]
        )
    print(
        format_table(
            [
                "object",
                "configs",
                "median margin before",
                "after",
                "median rel. gain",
                "improved",
                "min margin >= 1",
                "ops covered (mean)",
                "refine s",
            ],
            rows,
        )
    )
    print()
    print(
        format_table(
            ["study", "value"],
            [
                [
                    "best config covers (ops) before -> after",
                    f"{moves['ops_covered_best_before']} -> {moves['ops_covered_best_after']}",
                ],
                [
                    "DP gripper moves before -> after",
                    f"{moves.get('gripper_moves_before', 'n/a')} -> "
                    f"{moves.get('gripper_moves_after', 'n/a')}",
                ],
                [
                    "hold poses found optax / ring",
                    f"{hold['optax_found']} / {hold['ring_found']} of {hold['n_holds']}",
                ],
                [
                    "median rotation optax / ring [deg]",
                    f"{hold['median_angle_deg_optax']} / {hold['median_angle_deg_ring']}",
                ],
            ],
        )
    )
    figure(out.figure("refinement"), board, mesh, moves)
    data = {
        "device": device_string(),
        "quick": bool(args.quick),
        "seed": args.seed,
        "board": board["json"],
        "mesh": mesh["json"],
        "moves": moves,
        "hold_poses": hold,
        "notes": "margins are friction/force-limit margins without arm joint-torque limits",
    }
    write_json(out.json, data)
    log(f"wrote {out.json} and {out.figure('refinement')}")


if __name__ == "__main__":
    main()
