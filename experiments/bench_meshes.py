"""Grasp sampling on real-sized, non-convex meshes: time to 50 grasps, and time to say "none".

Meshes made with trimesh (vertex counts printed): a torus (2,048 vertices) with grasps, and two
objects without a collision-free grasp for the default gripper: a hollow-box shell (every ray
gives a pair across its wall) and a dumbbell (its thin bar lies between two large balls).
Targets on the 2-core CPU: 50 grasps on a 2,000-vertex mesh within 5 s; "no collision-free
grasp" within 20 s.

    python experiments/bench_meshes.py [--quick] [--seed 0]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.common import (  # noqa: E402
    add_common_arguments,
    device_string,
    format_table,
    outputs,
    write_json,
)
from jaxforce import grasps as G  # noqa: E402
from jaxforce.objects import Object  # noqa: E402

GRASP_TARGET_S, NONE_TARGET_S = 5.0, 20.0


def torus():
    mesh = trimesh.creation.torus(major_radius=0.08, minor_radius=0.025, major_sections=64,
                                  minor_sections=32)
    return Object.from_mesh(mesh, density=500.0, name="torus")


def hollow_box():
    outer = trimesh.creation.box((0.2, 0.2, 0.2)).subdivide().subdivide().subdivide()
    inner = trimesh.creation.box((0.19, 0.19, 0.19)).subdivide().subdivide().subdivide()
    inner.invert()
    return Object.from_mesh(trimesh.util.concatenate([outer, inner]), density=500.0,
                            name="hollow box")


def dumbbell():
    parts = []
    for z in (0.11, -0.11):
        ball = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
        ball.apply_translation([0.0, 0.0, z])
        parts.append(ball)
    parts.append(trimesh.creation.cylinder(radius=0.01, height=0.06, sections=32))
    return Object.from_mesh(trimesh.util.concatenate(parts), density=500.0, name="dumbbell")


def main(argv=None):
    parser = add_common_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    args = parser.parse_args(argv)
    out = outputs("bench_meshes", args)
    cases = [(torus, 50, GRASP_TARGET_S), (hollow_box, 50, NONE_TARGET_S),
             (dumbbell, 50, NONE_TARGET_S)]
    if args.quick:
        cases = cases[:2]
    rows, records = [], []
    for make, n, target in cases:
        obj = make()
        start, cpu = time.perf_counter(), time.process_time()
        try:
            found, outcome = len(G.sample_grasps(obj, G.Gripper(), n, seed=args.seed)), "grasps"
        except ValueError as e:
            found, outcome = 0, str(e).split(":")[0]
        seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
        rows.append([obj.name, len(obj.mesh.vertices), n, found, outcome, seconds, cpu, target,
                     seconds / target])
        records.append(dict(zip(("mesh", "vertices", "wanted", "found", "outcome", "seconds",
                                 "cpu_seconds", "target_s", "ratio_to_target"), rows[-1])))
    load = os.getloadavg()[0]
    print(f"device: {device_string()}; load average {load:.1f} (wall times inflate on a shared "
          "machine; CPU seconds less so)")
    print(format_table(["mesh", "vertices", "wanted", "found", "outcome", "wall s", "CPU s",
                        "target s", "wall / target"], rows))
    write_json(out.json, {"device": device_string(), "seed": args.seed, "load_average": load,
                          "cases": records})
    print(f"json: {out.json}")


if __name__ == "__main__":
    main()
