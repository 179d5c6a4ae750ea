"""Do the LP's stability decisions agree with physics? MuJoCo (MJX on GPU, C rollout on CPU).

Studies, written to experiments/results/physics_agreement.json and figures/physics_*.png:
  1. agreement: random dual-gripper grasps of the default board (and single-gripper grasps of a
     block) at random object orientations, loaded by gravity plus a random tool force at a random
     surface point (5-300 N, some with a drilling torque). The LP margin
     ``min(s*(w_g), s*(w_g + w))`` from ``jaxforce.solver.safety_factor`` with the scene's mu,
     fmax and gamma, against physics' held/slipped: a confusion matrix, agreement per margin bin,
     and agreement away from the boundary (``|s* - 1| > 0.2``, target >= 95%).
  2. conic: operations from ``jaxforce.operations`` (cut/drill/puncture with their default
     forces, scaled 0.5-3x) on the board's top face; configurations stable only under the idealized
     model versus configurations stable under the conic model, loaded with real forces sampled
     uniformly (in solid angle) inside each operation's cone; each set's physics failure rate
     (target: conic-stable fail <= 1%).
  3. backends: the same cases on MJX and on MuJoCo's C rollout (decision agreement), and the
     throughput of each (simulated cases/s) on the device it ran on.

The LP is cross-checked on a subset against an independent HiGHS solve of DESIGN.md's LP.

Usage:
  python experiments/physics_agreement.py --quick                 # CPU, C backend, ~1 min
  python experiments/physics_agreement.py --backend mjx --n 32768 # GPU
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from jaxforce import physics  # noqa: E402
from jaxforce.objects import GRAVITY, Object, make_pose  # noqa: E402

BOUNDARY = 0.2  # |s* - 1| above this counts as "away from the boundary"
BINS = np.array([0.0, 0.5, 0.8, 0.9, 0.95, 1.0, 1.05, 1.1, 1.2, 1.5, 2.0, 10.01])


# ----------------------------------------------------------------------------- sampling


def random_rotations(rng, n):
    from scipy.spatial.transform import Rotation

    return Rotation.random(n, random_state=rng).as_matrix()


def board_grasps(rng, n, obj, r, n_grippers):
    """Grasps across the board's thickness (z) at random points of its face."""
    half = obj.mesh.extents / 2
    points = np.zeros((n, n_grippers, 2, 3))
    xy = np.zeros((n, n_grippers, 2))
    for g in range(n_grippers):
        for _ in range(100):  # keep the grippers' pads apart
            cand = rng.uniform(-(half[:2] - 2 * r), half[:2] - 2 * r, size=(n, 2))
            clash = np.zeros(n, bool)
            for h in range(g):
                clash |= np.linalg.norm(cand - xy[:, h], axis=1) < 4 * r
            if g == 0:
                xy[:, g] = cand
                break
            xy[:, g] = np.where(clash[:, None], xy[:, g], cand)
            if not clash.any():
                break
    flip = rng.random((n, n_grippers)) < 0.5  # which finger is on top
    z0 = np.where(flip, half[2], -half[2])
    points[..., 0, :2] = xy
    points[..., 1, :2] = xy
    points[..., 0, 2] = z0
    points[..., 1, 2] = -z0
    return points


def block_grasps(rng, n, obj, r, max_opening=0.08):
    """One grasp per case across a random block axis narrower than the gripper's opening."""
    half = obj.mesh.extents / 2
    axes = np.flatnonzero(2 * half <= max_opening)
    axis = rng.choice(axes, size=n)
    points = np.zeros((n, 1, 2, 3))
    for i in range(n):
        a = axis[i]
        others = [k for k in range(3) if k != a]
        c = np.zeros(3)
        c[others] = rng.uniform(-(half[others] - 2 * r), half[others] - 2 * r)
        p0, p1 = c.copy(), c.copy()
        sign = rng.choice([-1.0, 1.0])
        p0[a], p1[a] = -sign * half[a], sign * half[a]
        points[i, 0] = p0, p1
    return points


def contact_normals(points):
    """Inward normals of opposing contacts (finger 0 pushes towards finger 1)."""
    d = points[..., 1, :] - points[..., 0, :]
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return np.stack([d, -d], axis=-2)


def random_tool_wrenches(rng, obj, n, fmin=5.0, fmax=300.0, p_torque=0.3):
    """Random tool loads at surface points, pushing into the surface; about the COM, object frame."""
    points, faces = obj.mesh.sample(n, return_index=True, seed=int(rng.integers(2**31)))
    inward = -obj.mesh.face_normals[faces]
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where((np.sum(d * inward, 1) < 0.2)[:, None], d - 2 * np.sum(d * inward, 1, keepdims=True) * inward, d)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    magnitude = np.exp(rng.uniform(np.log(fmin), np.log(fmax), n))
    torque = np.where(rng.random(n) < p_torque, rng.uniform(-1.0, 1.0, n), 0.0)
    f = magnitude[:, None] * d
    tau = np.cross(points - obj.com, f) + torque[:, None] * d
    return np.concatenate([f, tau], axis=1)


def gravity_wrenches(obj, R):
    f = obj.mass * np.einsum("nji,j->ni", R, GRAVITY)
    return np.concatenate([f, np.zeros_like(f)], axis=1)


# ----------------------------------------------------------------------------- LP


def lp_margins(points, normals, com, wrenches_g, wrenches_op, params, outer=False):
    """``min(s*(w_g), s*(w_g + w_op))`` per case from jaxforce.solver (float64).

    ``outer=True`` solves a relaxation that contains MuJoCo's elliptic cone instead of lying
    inside it: the circumscribed pyramid (``mu / cos(pi/k)``) and both the tangential and the
    torsion coefficients times sqrt(2), since ``(a/mu)^2 + (tau/gamma)^2 <= f^2`` implies
    ``|a|/mu + |tau|/gamma <= sqrt(2) f``. The two margins bracket the exact-cone margin, so a
    disagreement with ``s_inner < 1 <= s_outer`` is explained by the cone's linearization.
    """
    from jaxforce.contacts import outer_pyramid_mu
    from jaxforce.solver import safety_factor

    n, G = points.shape[:2]
    p = (points - com).reshape(n, 2 * G, 3)
    nn = normals.reshape(n, 2 * G, 3)
    loads = np.stack([wrenches_g, wrenches_g + wrenches_op], axis=1)  # (n, 2, 6)
    mu, gamma = params.mu, params.gamma
    if outer:
        mu, gamma = np.sqrt(2.0) * outer_pyramid_mu(mu, 8), np.sqrt(2.0) * gamma
    s = np.asarray(safety_factor(p[:, None], nn[:, None], loads, mu=mu, fmax=params.fmax, torsion=gamma))
    return s.min(axis=1)


def highs_margin(points, normals, wrench, params, edges=8, s_max=10.0):
    """DESIGN.md's LP solved by HiGHS: the independent reference for jaxforce.solver."""
    from scipy.optimize import linprog

    from jaxforce.contacts import contact_generators

    Gm = np.asarray(contact_generators(points, normals, params.mu, edges=edges, torsion=params.gamma))
    C, K, _ = Gm.shape
    cost = np.zeros(C * K + 1)
    cost[-1] = -1.0
    A_ub = np.zeros((C, C * K + 1))
    for c in range(C):
        A_ub[c, c * K:(c + 1) * K] = 1.0
    res = linprog(cost, A_ub=A_ub, b_ub=np.full(C, params.fmax),
                  A_eq=np.hstack([Gm.reshape(C * K, 6).T, wrench[:, None]]), b_eq=np.zeros(6),
                  bounds=[(0, None)] * (C * K) + [(0, s_max)], method="highs")
    return res.x[-1] if res.status == 0 else np.nan


def highs_margins(points, normals, com, wg, wop, params, limit):
    n = min(limit, len(points))
    out = np.empty(n)
    for i in range(n):
        p = (points[i] - com).reshape(-1, 3)
        nn = normals[i].reshape(-1, 3)
        out[i] = min(highs_margin(p, nn, wg[i], params), highs_margin(p, nn, wg[i] + wop[i], params))
    return out


# ----------------------------------------------------------------------------- physics


def simulate(obj, R, points, normals, wop, params, backend, chunk, progress=True):
    poses = np.broadcast_to(np.eye(4), (len(R), 4, 4)).copy()
    poses[:, :3, :3] = R
    poses[:, :3, 3] = [0.0, 0.0, 1.0]
    t0 = time.perf_counter()
    res = physics.validate_contacts(obj, poses, points, wop, normals=normals, params=params, backend=backend,
                                    chunk_size=chunk, progress=progress)
    return res, time.perf_counter() - t0


def warm_up(obj, n_grippers, params, backend, chunk):
    """Compile MJX for this scene template and chunk size (timed separately from the run)."""
    if backend != "mjx":
        return 0.0
    rng = np.random.default_rng(0)
    pts = (board_grasps(rng, 1, obj, params.pad_radius, n_grippers) if n_grippers == 2
           else block_grasps(rng, 1, obj, params.pad_radius))
    pts = np.repeat(pts, chunk, axis=0)
    t0 = time.perf_counter()
    physics.validate_contacts(obj, np.eye(4), pts, np.zeros(6), params=params, backend=backend, chunk_size=chunk)
    return time.perf_counter() - t0


# ----------------------------------------------------------------------------- studies


def confusion(lp_stable, held):
    return {"lp_stable_held": int(np.sum(lp_stable & held)), "lp_stable_slipped": int(np.sum(lp_stable & ~held)),
            "lp_unstable_held": int(np.sum(~lp_stable & held)),
            "lp_unstable_slipped": int(np.sum(~lp_stable & ~held))}


def agreement_summary(s, held):
    stable = s >= 1.0
    agree = stable == held
    away = np.abs(s - 1.0) > BOUNDARY
    bins = []
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        m = (s >= lo) & (s < hi)
        bins.append({"lo": float(lo), "hi": float(hi), "n": int(m.sum()),
                     "held_fraction": float(held[m].mean()) if m.any() else None,
                     "agreement": float(agree[m].mean()) if m.any() else None})
    return {
        "n": int(len(s)),
        "agreement": float(agree.mean()),
        "agreement_away_from_boundary": float(agree[away].mean()) if away.any() else None,
        "n_away_from_boundary": int(away.sum()),
        "confusion": confusion(stable, held),
        "confusion_away_from_boundary": confusion(stable[away], held[away]),
        "bins": bins,
    }


def study_agreement(rng, n, params, backend, chunk, highs_limit, board_only=False):
    board = Object.board()
    block = Object.box((0.12, 0.07, 0.05), mass=0.6, name="block")
    groups = []
    n_board = n if board_only else (3 * n) // 4
    plan = ((board, n_board, 2),) + (() if board_only else ((block, n - n_board, 1),))
    for obj, count, n_grippers in plan:
        R = random_rotations(rng, count)
        pts = (board_grasps(rng, count, obj, params.pad_radius, 2) if n_grippers == 2
               else block_grasps(rng, count, obj, params.pad_radius))
        nrm = contact_normals(pts)
        wop = random_tool_wrenches(rng, obj, count)
        wg = gravity_wrenches(obj, R)
        t0 = time.perf_counter()
        s = lp_margins(pts, nrm, obj.com, wg, wop, params)
        t_lp = time.perf_counter() - t0
        s_outer = lp_margins(pts, nrm, obj.com, wg, wop, params, outer=True)
        s_ref = highs_margins(pts, nrm, obj.com, wg, wop, params, highs_limit)
        t_compile = warm_up(obj, n_grippers, params, backend, chunk)
        res, t_sim = simulate(obj, R, pts, nrm, wop, params, backend, chunk)
        groups.append(dict(obj=obj, n_grippers=n_grippers, R=R, points=pts, normals=nrm, wop=wop, s=s,
                           s_outer=s_outer, s_ref=s_ref, res=res, t_sim=t_sim, t_lp=t_lp, t_compile=t_compile))
        print(f"  {obj.name} x{n_grippers} gripper(s): {count} cases, physics {t_sim:.1f} s "
              f"({count / t_sim:.0f} cases/s, compile {t_compile:.1f} s), LP {t_lp:.2f} s", flush=True)
    return groups


LONG_HOLD = 4.0  # s, four times the protocol's hold


def recheck_long_hold(groups, params, backend, chunk):
    """Rerun the cases physics held although the LP says unstable, holding the load 4x longer.

    A case that then slips was only slow to slip (the protocol's duration, not the cone model, made
    the disagreement); one that still holds is a genuine disagreement with the LP.
    """
    import dataclasses

    long = dataclasses.replace(params, hold_time=LONG_HOLD)
    out = {"hold_time_s": LONG_HOLD, "rerun": 0, "slipped_now": 0, "still_held": 0, "still_held_outer_unstable": 0,
           "still_held_lp_margins": []}
    for g in groups:
        idx = np.flatnonzero(g["res"].held & (g["s"] < 1))
        if len(idx) == 0:
            continue
        res, _ = simulate(g["obj"], g["R"][idx], g["points"][idx], g["normals"][idx], g["wop"][idx], long, backend,
                          chunk if backend == "c" else None, progress=False)
        out["rerun"] += int(len(idx))
        out["slipped_now"] += int((~res.held).sum())
        out["still_held"] += int(res.held.sum())
        out["still_held_outer_unstable"] += int(np.sum(res.held & (g["s_outer"][idx] < 1)))
        out["still_held_lp_margins"] += [round(float(x), 4) for x in g["s"][idx][res.held]][:100]
    return out


def cone_samples(rng, forces, half_angles, k):
    """``(n, k, 3)`` forces of the nominal magnitude, directions uniform in solid angle in the cone."""
    from jaxforce.contacts import tangent_basis

    mag = np.linalg.norm(forces, axis=1)
    d = forces / mag[:, None]
    t1, t2 = (np.asarray(t) for t in tangent_basis(d))
    cos_t = 1.0 - rng.random((len(d), k)) * (1.0 - np.cos(half_angles)[:, None])
    sin_t = np.sqrt(1.0 - cos_t**2)
    phi = rng.uniform(0, 2 * np.pi, (len(d), k))
    u = (cos_t[..., None] * d[:, None] + sin_t[..., None] * (np.cos(phi)[..., None] * t1[:, None]
                                                            + np.sin(phi)[..., None] * t2[:, None]))
    return mag[:, None, None] * u


def study_conic(rng, n_configs, k, params, backend, chunk, max_per_set):
    from jaxforce import operations as op

    board = Object.board()
    half = board.mesh.extents / 2
    R = random_rotations(rng, n_configs)
    pts = board_grasps(rng, n_configs, board, params.pad_radius, 2)
    nrm = contact_normals(pts)
    wg = gravity_wrenches(board, R)
    # one random operation per configuration on the top face, its default force scaled 0.5-3x
    where = np.column_stack([rng.uniform(-half[0] + 0.02, half[0] - 0.02, n_configs),
                             rng.uniform(-half[1] + 0.02, half[1] - 0.02, n_configs), np.full(n_configs, half[2])])
    kinds = rng.choice(["cut", "drill", "puncture"], n_configs)
    scale = rng.uniform(0.5, 3.0, n_configs)
    parts = []
    for i in range(n_configs):
        if kinds[i] == "cut":
            a = rng.uniform(0, 2 * np.pi)
            o = op.cutting(where[i], [np.cos(a), np.sin(a), 0.0], [0, 0, -1.0],
                           cut_force=op.DEFAULT_CUT_FORCE * scale[i], press_force=op.DEFAULT_PRESS_FORCE * scale[i])
        elif kinds[i] == "drill":
            o = op.drilling(where[i], [0, 0, -1.0], thrust=op.DEFAULT_DRILL_THRUST * scale[i],
                            torque=op.DEFAULT_DRILL_TORQUE * scale[i])
        else:
            o = op.puncturing(where[i], [0, 0, -1.0], thrust=op.DEFAULT_PUNCTURE_THRUST * scale[i])
        parts.append(o)
    ops = op.Operations.concatenate(parts)
    w_ideal = op.operation_wrenches(ops, board.com, model="ideal")[:, 0]
    w_conic = op.operation_wrenches(ops, board.com, model="conic")  # (n, 5, 6)

    from jaxforce.solver import safety_factor

    p = (pts - board.com).reshape(n_configs, 4, 3)[:, None]
    nn = nrm.reshape(n_configs, 4, 3)[:, None]
    kw = dict(mu=params.mu, fmax=params.fmax, torsion=params.gamma)
    s_g = np.asarray(safety_factor(p[:, 0], nn[:, 0], wg, **kw))
    s_ideal = np.minimum(s_g, np.asarray(safety_factor(p[:, 0], nn[:, 0], wg + w_ideal, **kw)))
    s_conic = np.minimum(s_g, np.asarray(safety_factor(p, nn, wg[:, None] + w_conic, **kw)).min(axis=1))
    ideal_only = np.flatnonzero((s_ideal >= 1) & (s_conic < 1))[:max_per_set]
    conic_ok = np.flatnonzero(s_conic >= 1)[:max_per_set]
    print(f"  conic: {len(ideal_only)} ideal-only and {len(conic_ok)} conic-stable configurations "
          f"(of {n_configs}), {k} cone samples each", flush=True)

    def run(idx):
        if len(idx) == 0:
            return None
        f = cone_samples(rng, ops.forces[idx], ops.half_angles[idx], k)  # (m, k, 3)
        axis = f / np.linalg.norm(f, axis=-1, keepdims=True)
        arm = ops.points[idx] - board.com
        tau = np.cross(arm[:, None], f) + ops.torques[idx, None, None] * axis
        w = np.concatenate([f, tau], axis=-1).reshape(-1, 6)
        rep = np.repeat(idx, k)
        res, t = simulate(board, R[rep], pts[rep], nrm[rep], w, params, backend, chunk)
        return {"n_configs": int(len(idx)), "n_cases": int(len(rep)), "failures": int((~res.held).sum()),
                "failure_rate": float((~res.held).mean()),
                "configs_with_a_failure": int((~res.held.reshape(len(idx), k)).any(axis=1).sum()),
                "median_slip_m": float(np.median(np.where(np.isfinite(res.slip_translation), res.slip_translation,
                                                          1e3))),
                "s_ideal_median": float(np.median(s_ideal[idx])), "s_conic_median": float(np.median(s_conic[idx])),
                "kinds": {kk: int(np.sum(kinds[idx] == kk)) for kk in ("cut", "drill", "puncture")},
                "seconds": t}

    return {"ideal_only": run(ideal_only), "conic_stable": run(conic_ok),
            "n_configs_sampled": n_configs, "samples_per_config": k}


def wilson(k, n, z=1.96):
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


# ----------------------------------------------------------------------------- figures


def plot_agreement(s, held, slip, path, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    ax = axes[0]
    centres, frac, counts = [], [], []
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        m = (s >= lo) & (s < hi)
        if m.any():
            centres.append(f"{lo:g}-{hi:g}" if hi < 10 else f">={lo:g}")
            frac.append(held[m].mean())
            counts.append(m.sum())
    x = np.arange(len(frac))
    colors = ["tab:red" if c.startswith(("0-", "0.5", "0.8", "0.9-", "0.95")) else "tab:green" for c in centres]
    ax.bar(x, frac, color=colors, alpha=0.8)
    for xi, f, c in zip(x, frac, counts):
        ax.text(xi, f + 0.02, str(c), ha="center", fontsize=7)
    ax.set_xticks(x, centres, rotation=60, fontsize=7)
    ax.set_ylim(0, 1.12)
    ax.set_xlabel("LP margin s* bin")
    ax.set_ylabel("fraction held in physics")
    ax.set_title("held fraction per margin bin (counts above)")

    ax = axes[1]
    slip_mm = np.clip(np.where(np.isfinite(slip), slip, 1e3) * 1e3, 1e-3, 1e4)
    ax.scatter(np.clip(s, 1e-3, 10), slip_mm, s=3, c=np.where(held, "tab:green", "tab:red"), alpha=0.5)
    ax.axvline(1.0, color="k", lw=0.8)
    ax.axvspan(1 - BOUNDARY, 1 + BOUNDARY, color="0.9", zorder=-1)
    ax.axhline(5.0, color="k", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("LP margin s*")
    ax.set_ylabel("largest grasp-centre slip [mm]")
    ax.set_title("slip vs margin (green held, red slipped)")

    ax = axes[2]
    stable = s >= 1
    away = np.abs(s - 1) > BOUNDARY
    mat = np.array([[np.sum(stable & held & away), np.sum(stable & ~held & away)],
                    [np.sum(~stable & held & away), np.sum(~stable & ~held & away)]])
    ax.imshow(mat, cmap="Blues")
    for i in range(2):
        for j in range(2):
            ax.text(j, i, str(mat[i, j]), ha="center", va="center", fontsize=12)
    ax.set_xticks([0, 1], ["held", "slipped"])
    ax.set_yticks([0, 1], ["LP stable", "LP unstable"])
    ax.set_title(f"|s*-1| > {BOUNDARY}: agreement {np.trace(mat) / max(1, mat.sum()):.1%}")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_conic(conic, path, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4))
    names, rates, lo, hi = [], [], [], []
    for key, label in (("ideal_only", "stable only under\nidealized model"), ("conic_stable", "conic-stable")):
        part = conic[key]
        if part is None:
            continue
        names.append(f"{label}\n({part['n_configs']} configs, {part['n_cases']} forces)")
        rates.append(part["failure_rate"])
        a, b = wilson(part["failures"], part["n_cases"])
        lo.append(part["failure_rate"] - a)
        hi.append(b - part["failure_rate"])
    x = np.arange(len(names))
    ax.bar(x, rates, yerr=[lo, hi], color=["tab:orange", "tab:blue"][:len(names)], capsize=6)
    ax.axhline(0.01, color="k", ls="--", lw=0.8, label="1% target")
    ax.set_xticks(x, names, fontsize=8)
    ax.set_ylabel("physics failure rate (95% Wilson CI)")
    ax.legend()
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ----------------------------------------------------------------------------- main


def device_name(backend):
    if backend == "mjx":
        import jax

        d = jax.devices()[0]
        return f"{d.platform}: {getattr(d, 'device_kind', d)}"
    return f"cpu: {platform.processor() or platform.machine()}, {os.cpu_count()} threads (MuJoCo C rollout)"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small CI-sized run")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backend", choices=["auto", "c", "mjx"], default="auto")
    ap.add_argument("--n", type=int, default=None, help="cases in the agreement study")
    ap.add_argument("--conic-configs", type=int, default=None, help="configurations sampled for the conic study")
    ap.add_argument("--compare", type=int, default=None,
                    help="cases also run on the other backend (MJX vs C); 0 to skip")
    ap.add_argument("--chunk", type=int, default=None)
    ap.add_argument("--highs", type=int, default=None, help="cases cross-checked against HiGHS")
    ap.add_argument("--mjx-float32", action="store_true",
                    help="MJX in float32 (faster; diverged from C at impratio 100 on CPU, see jaxforce/physics.py)")
    ap.add_argument("--board-only", action="store_true", help="skip the single-gripper block group (one MJX compile less)")
    ap.add_argument("--no-long-hold", action="store_true",
                    help=f"skip re-running the LP-unstable-but-held cases with a {LONG_HOLD:g} s hold (one more compile and "
                         "a long simulation on MJX)")
    ap.add_argument("--tag", default="", help="suffix of the JSON/figure names")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    ap.add_argument("--figures", default=str(ROOT / "figures"))
    args = ap.parse_args(argv)

    backend = physics._resolve_backend(args.backend)
    quick = args.quick
    n = args.n or (400 if quick else 4000)
    conic_configs = args.conic_configs or (400 if quick else 4000)
    compare = args.compare if args.compare is not None else (0 if (quick and backend == "c") else 256)
    chunk = args.chunk or (256 if backend == "c" else 4096)
    highs_limit = args.highs if args.highs is not None else (200 if quick else 1000)
    params = physics.SimParams(mjx_float64=not args.mjx_float32)
    rng = np.random.default_rng(args.seed)
    print(f"physics agreement: backend {backend} on {device_name(backend)}; {n} cases, seed {args.seed}", flush=True)

    groups = study_agreement(rng, n, params, backend, chunk, highs_limit, args.board_only)
    s = np.concatenate([g["s"] for g in groups])
    held = np.concatenate([g["res"].held for g in groups])
    slip = np.concatenate([g["res"].slip_translation for g in groups])
    summary = agreement_summary(s, held)
    per_group = {f"{g['obj'].name}_x{g['n_grippers']}": agreement_summary(g["s"], g["res"].held) for g in groups}
    s_ref = np.concatenate([g["s_ref"] for g in groups])
    s_sub = np.concatenate([g["s"][:len(g["s_ref"])] for g in groups])
    held_sub = np.concatenate([g["res"].held[:len(g["s_ref"])] for g in groups])
    lp_check = {
        "n": int(len(s_ref)),
        "max_abs_diff_solver_vs_highs": float(np.nanmax(np.abs(s_ref - s_sub))),
        "decision_mismatches_solver_vs_highs": int(np.sum((s_ref >= 1) != (s_sub >= 1))),
        "physics_agreement_with_highs_away_from_boundary": agreement_summary(s_ref, held_sub)[
            "agreement_away_from_boundary"],
        "physics_agreement_with_solver_away_from_boundary_same_cases": agreement_summary(s_sub, held_sub)[
            "agreement_away_from_boundary"],
    }
    s_outer = np.concatenate([g["s_outer"] for g in groups])
    wrong = (s >= 1) != held
    bracketed = (s < 1) & (s_outer >= 1)
    cone_bracket = {
        "disagreements": int(wrong.sum()),
        "lp_unstable_but_held": int(np.sum(wrong & ~(s >= 1))),
        "lp_stable_but_slipped": int(np.sum(wrong & (s >= 1))),
        "explained_by_cone_linearization": int(np.sum(wrong & bracketed)),
        "held_although_outer_lp_unstable": int(np.sum(held & (s_outer < 1))),
        "agreement_with_outer_lp": float(np.mean((s_outer >= 1) == held)),
        "fraction_inside_bracket": float(bracketed.mean()),
    }
    print(f"  cone bracket: {cone_bracket}", flush=True)
    print(f"  agreement {summary['agreement']:.1%}; away from the boundary "
          f"{summary['agreement_away_from_boundary']:.1%} of {summary['n_away_from_boundary']}", flush=True)
    long_hold = None if args.no_long_hold else recheck_long_hold(groups, params, backend, chunk)
    print(f"  LP-unstable-but-held cases rerun with a {LONG_HOLD:g} s hold: {long_hold}", flush=True)
    sim_cases = sum(len(g["s"]) for g in groups)
    print(f"  LP cross-check: {lp_check}", flush=True)

    n_settle, n_ramp, n_hold = params.steps
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = args.tag or ("quick" if quick else backend)
    path = out / f"physics_agreement_{tag}.json"
    sim_seconds_main = sum(g["t_sim"] for g in groups)
    result = {
        "backend": backend, "device": device_name(backend), "seed": args.seed, "quick": quick,
        # the CPU may be shared: its 1/5/15-minute load averages qualify every CPU timing
        "cpu_load_average_after_agreement": list(os.getloadavg()),
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "params": {k: (v if not isinstance(v, float) else float(v)) for k, v in vars(params).items()} | {
            "gamma": params.gamma, "steps_settle_ramp_hold": [n_settle, n_ramp, n_hold]},
        "agreement": summary, "agreement_by_group": per_group, "lp_cross_check": lp_check,
        "cone_bracket": cone_bracket, "long_hold_recheck": long_hold,
        "cases": {"s": np.round(s, 5).tolist(), "s_outer": np.round(s_outer, 5).tolist(), "held": held.tolist(),
                  "slip_mm": np.round(np.minimum(slip, 1e3) * 1e3, 4).tolist(),
                  "rotation_deg": np.round(np.minimum(np.rad2deg(
                      np.concatenate([g["res"].slip_rotation for g in groups])), 1e3), 4).tolist(),
                  "group": sum(([f"{g['obj'].name}_x{g['n_grippers']}"] * len(g["s"]) for g in groups), [])},
        "throughput": {"cases": sim_cases, "seconds": sim_seconds_main, "cases_per_s": sim_cases / sim_seconds_main,
                       "steps_per_case": n_settle + n_ramp + n_hold,
                       "world_steps_per_s": sim_cases * (n_settle + n_ramp + n_hold) / sim_seconds_main,
                       "compile_seconds": [g["t_compile"] for g in groups], "chunk": chunk},
        "backends": None, "conic": None,
        "versions": {"mujoco": __import__("mujoco").__version__, "jax": __import__("jax").__version__},
    }
    path.write_text(json.dumps(result, indent=2))  # saved after each study, so a cut-off run keeps its part
    figs = Path(args.figures)
    figs.mkdir(parents=True, exist_ok=True)
    suffix = "" if not args.tag else f"_{args.tag}"
    title = (f"LP vs MuJoCo ({backend}, {device_name(backend)}), {summary['n']} cases, seed {args.seed}; "
             f"mu={params.mu}, fmax={params.fmax} N, gamma={params.gamma * 1e3:.2f} mm")
    plot_agreement(s, held, slip, figs / f"physics_agreement{suffix}.png", title)

    backends = None
    if compare > 0:
        other = "c" if backend == "mjx" else "mjx"
        g = groups[0]
        m = min(compare, len(g["s"]))
        t_compile = warm_up(g["obj"], g["n_grippers"], params, other, min(chunk, m) if other == "mjx" else chunk)
        res_other, t_other = simulate(g["obj"], g["R"][:m], g["points"][:m], g["normals"][:m], g["wop"][:m], params,
                                      other, chunk if other == "c" else min(chunk, m))
        res_main = physics.PhysicsResult(*(a[:m] for a in g["res"]))
        agree = res_other.held == res_main.held
        both_held = res_other.held & res_main.held
        backends = {
            "cases": int(m), "other_backend": other, "other_device": device_name(other),
            "decision_agreement": float(agree.mean()),
            "disagreements": int((~agree).sum()),
            "disagreement_lp_margins": [float(x) for x in g["s"][:m][~agree]][:50],
            "median_abs_slip_diff_when_both_held_m": float(np.median(np.abs(
                res_other.slip_translation[both_held] - res_main.slip_translation[both_held]))) if both_held.any()
            else None,
            "other_seconds": t_other, "other_compile_seconds": t_compile,
            "other_cases_per_s": m / t_other,
        }
        print(f"  {backend} vs {other} on {m} cases: agreement {agree.mean():.1%} "
              f"({other}: {m / t_other:.0f} cases/s)", flush=True)

    result["backends"] = backends
    path.write_text(json.dumps(result, indent=2))
    conic = study_conic(rng, conic_configs, 4 if quick else 8, params, backend, chunk, 100 if quick else 1000)
    for key in ("ideal_only", "conic_stable"):
        if conic[key] is not None:
            part = conic[key]
            print(f"  conic {key}: {part['failures']}/{part['n_cases']} failed ({part['failure_rate']:.2%})", flush=True)

    result["conic"] = conic
    result["cpu_load_average_at_end"] = list(os.getloadavg())
    path.write_text(json.dumps(result, indent=2))
    plot_conic(conic, figs / f"physics_conic{suffix}.png", f"conic vs idealized model in physics ({backend})")
    print(f"wrote {path}", flush=True)
    return result


if __name__ == "__main__":
    main()
