"""Shared helpers of the experiment scripts: arguments, output paths, JSON, device, timing, tasks.

Every script takes ``--quick`` (small sizes, seconds), ``--seed`` and ``--out``. A full run writes
``experiments/results/<script>.json`` and ``figures/<figure>.png``; a quick run without ``--out``
writes into a temporary folder, so that it never overwrites the committed full-run results.
With ``--out PATH.json`` the JSON goes to PATH and the figures beside it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
FIGURES = ROOT / "figures"
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

__all__ = [
    "CandidateSet",
    "Outputs",
    "add_common_arguments",
    "candidate_set",
    "device_string",
    "format_table",
    "highs_safety_factor",
    "load_builtin_task",
    "load_task_file",
    "outputs",
    "plan_with_tensor",
    "timed",
    "to_jsonable",
    "write_json",
]


def add_common_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument(
        "--quick", action="store_true", help="small sizes (seconds); output to a temp folder"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of all sampling (default: %(default)s)"
    )
    parser.add_argument(
        "--out",
        help="JSON output path (figures go beside it); default: "
        "experiments/results/<script>.json, or a temp folder with --quick",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    return parser


@dataclasses.dataclass(frozen=True)
class Outputs:
    """Where one run writes: ``json`` file and ``figure(name)`` paths."""

    json: Path
    figure_dir: Path

    def figure(self, name: str) -> Path:
        # created here: a run may plot before it writes its JSON (which creates its own folder)
        self.figure_dir.mkdir(parents=True, exist_ok=True)
        return self.figure_dir / f"{name}.png"


def outputs(script: str, args) -> Outputs:
    """Output paths of ``script`` for parsed ``args`` (see the module docstring)."""
    if args.out:
        path = Path(args.out)
        return Outputs(path, path.parent)
    if args.quick:
        folder = Path(tempfile.mkdtemp(prefix=f"jaxforce-{script}-"))
        return Outputs(folder / f"{script}.json", folder)
    return Outputs(RESULTS / f"{script}.json", FIGURES)


def device_string() -> str:
    """The JAX backend's device, with the host CPU and core count (timings are only comparable
    between runs that print the same string)."""
    import jax

    dev = jax.devices()[0]
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        if names:
            cpu = names[0]
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    if dev.platform == "cpu":
        return f"CPU ({cpu}, {cores} cores), jax {jax.__version__}"
    host = f"host {cpu}, {cores} cores"
    return f"{dev.platform.upper()} {dev.device_kind} ({host}), jax {jax.__version__}"


def to_jsonable(value):
    """Recursively convert numpy scalars/arrays, tuples and paths to JSON types."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if not np.isfinite(v):
            raise ValueError(f"refusing to write a non-finite number ({v}) to JSON")
        return v
    if isinstance(value, Path):
        return str(value)
    return value


def write_json(path, data: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(to_jsonable(data), indent=2) + "\n")
    return path


def timed(fn: Callable, *args, repeat: int = 1, **kwargs):
    """``(result, best seconds)`` of ``repeat`` calls; JAX outputs are waited for."""
    import jax

    best, out = np.inf, None
    for _ in range(max(1, repeat)):
        start = time.perf_counter()
        out = jax.block_until_ready(fn(*args, **kwargs))
        best = min(best, time.perf_counter() - start)
    return out, best


def format_table(headers, rows, *, floatfmt="{:.3g}") -> str:
    """A markdown table (printed at the end of each script; the README embeds them)."""

    def cell(v):
        if isinstance(v, (float, np.floating)):
            return floatfmt.format(float(v))
        return str(v)

    body = [[cell(v) for v in row] for row in rows]
    widths = [
        max(len(str(h)), *(len(r[i]) for r in body)) if body else len(str(h))
        for i, h in enumerate(headers)
    ]

    def line(cells):
        return "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths)) + " |"

    return "\n".join(
        [line([str(h) for h in headers]), "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
        + [line(r) for r in body]
    )


def load_task_file(path):
    """A task from a TOML file (``tasks.load_task``)."""
    from jaxforce import tasks

    return tasks.load_task(path)


def load_builtin_task(name: str):
    """A task of ``jaxforce/task_files/<name>.toml`` (``circular_cut``: ``default_task()``)."""
    import importlib.resources

    from jaxforce import tasks

    if name == "circular_cut":
        return tasks.default_task()
    return load_task_file(
        Path(str(importlib.resources.files("jaxforce").joinpath(f"task_files/{name}.toml")))
    )


def plan_with_tensor(task, *, progress: bool = True, cache_dir=None):
    """``planner.plan_task`` plus the DP / greedy / naive sequences on its feasibility tensor.

    Returns ``(plan, info)``; ``info`` has ``stable``/``margin`` ``(n_ops, n_poses, n_a, n_b)``,
    ``sequences`` ``{"dp" | "greedy" | "naive": RegraspSequence}`` (all on the same tensor, no
    transition constraints), ``wall_s`` and ``dp_s`` (the DP alone, compiled, on this tensor).
    """
    from jaxforce import planner

    start = time.perf_counter()
    plan = planner.plan_task(task, progress=progress, cache_dir=cache_dir)
    wall = time.perf_counter() - start
    stable, margin, sequences = plan.stable, plan.margin, plan.sequences
    start = time.perf_counter()  # compiled by plan_task already: the DP's own cost
    planner.min_regrasp_sequence(stable, margin, poses=True)
    dp_s = time.perf_counter() - start
    return plan, {
        "stable": stable,
        "margin": margin,
        "sequences": sequences,
        "wall_s": wall,
        "dp_s": dp_s,
    }


@dataclasses.dataclass(frozen=True, eq=False)
class CandidateSet:
    """The valid dual-arm configurations of a task's object, gripper and robot, with their
    contact sets: the candidates every stability check of a study draws from.

    Attributes:
      grasps: ``grasps.Grasps`` (the same candidates for both arms).
      reach: ``kinematics.Reachability`` at the task's object poses.
      configs: ``grasps.Configurations`` (``n_configs``).
      contacts: ``contacts.ContactSet`` of the configurations (joint-torque limits included).
      rotations: ``(n_configs, 3, 3)`` object orientation of each configuration.
      seconds: ``{"sampling", "ik", "configurations"}`` wall times.
    """

    grasps: object
    reach: object
    configs: object
    contacts: object
    rotations: np.ndarray
    seconds: dict


def candidate_set(
    task, *, progress: bool = True, cache_dir=None, joint_limits: bool = True
) -> CandidateSet:
    """The candidate configurations ``planner.plan_task`` would consider for ``task``; with
    ``joint_limits=False`` their contact sets carry no joint-torque rows (contact-level checks)."""
    from jaxforce import grasps as G
    from jaxforce import kinematics as K

    seconds = {}
    start = time.perf_counter()
    grasps = G.sample_grasps(task.object, task.gripper, task.n_grasps, seed=task.seed)
    seconds["sampling"] = time.perf_counter() - start
    start = time.perf_counter()
    robot = task.load_robot()
    poses = (
        task.object_poses
        if task.object_poses is not None
        else K.default_object_poses(task.object, task.n_poses)
    )
    reach = K.reachability(robot, poses, grasps, progress=progress, cache_dir=cache_dir)
    seconds["ik"] = time.perf_counter() - start
    start = time.perf_counter()
    configs = G.dual_arm_configurations(task.object, task.gripper, grasps, reach)
    if len(configs) == 0:
        raise ValueError(f"task {task.name!r}: no valid dual-arm configuration")
    contacts = configs.contact_set(task.gripper, grasps, reach, joint_limits=joint_limits)
    seconds["configurations"] = time.perf_counter() - start
    rotations = reach.object_poses[configs.pose_index, :3, :3]
    return CandidateSet(grasps, reach, configs, contacts, rotations, seconds)


def highs_safety_factor(
    points, normals, wrench, *, mu, fmax, torsion, edges=8, s_max=10.0, limits=None
):
    """The safety-factor LP (the README's model section) of one contact set, by HiGHS
    (``scipy.optimize.linprog``):
    the independent reference the experiments check the batched solver against.

    Args:
      points: ``(C, 3)`` contacts about the wrench's reference point; normals ``(C, 3)``;
      wrench: ``(6,)``; mu, fmax, torsion: scalars or ``(C,)`` (torsion ``None``: point contacts);
      limits: ``None`` or ``(H (m, C K), h (m,))``.
    """
    from scipy.optimize import linprog

    from jaxforce.contacts import contact_generators

    G = np.asarray(
        contact_generators(
            np.asarray(points),
            np.asarray(normals),
            np.asarray(mu),
            edges=edges,
            torsion=None if torsion is None else np.asarray(torsion),
        )
    )  # (C, K, 6)
    C, K = G.shape[:2]
    A_eq = np.concatenate([G.reshape(C * K, 6).T, np.asarray(wrench, dtype=float)[:, None]], axis=1)
    A_ub = np.zeros((C, C * K + 1))
    for c in range(C):
        A_ub[c, c * K : (c + 1) * K] = 1.0
    b_ub = np.broadcast_to(np.asarray(fmax, dtype=float), (C,))
    if limits is not None:
        H, h = (np.asarray(a, dtype=float) for a in limits)
        A_ub = np.concatenate([A_ub, np.concatenate([H, np.zeros((len(H), 1))], axis=1)])
        b_ub = np.concatenate([b_ub, h])
    cost = np.zeros(C * K + 1)
    cost[-1] = -1.0
    res = linprog(
        cost,
        A_ub=A_ub,
        b_ub=b_ub,
        A_eq=A_eq,
        b_eq=np.zeros(6),
        bounds=[(0, None)] * (C * K) + [(0, s_max)],
        method="highs",
    )
    if res.status != 0:
        raise RuntimeError(f"HiGHS failed: {res.message}")
    return -res.fun
