"""Every input gets a clear answer: bad task files and library calls name their culprit, the
command never shows a traceback for a user's mistake, meshes are repaired or rejected with a
hint, and the caches heal (corrupted entries, concurrent plans, a kill mid-write)."""

import copy
import json
import os
import signal
import subprocess
import sys
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh

from jaxforce import cache as C
from jaxforce import cli
from jaxforce import grasps as G
from jaxforce import kinematics as K
from jaxforce import operations as op
from jaxforce import planner as P
from jaxforce.objects import MeshRepairWarning, Object
from jaxforce.tasks import Task, load_task, task_from_dict

ROOT = Path(__file__).resolve().parents[1]

# One small task for everything: a board, two drillings, 8 grasps per arm, the ideal model.
TINY = """
name = "tiny"
[object]
shape = "box"
extents = [0.30, 0.20, 0.02]
mass = 0.6
[planner]
model = "ideal"
n_grasps = 8
seed = 1
[[operations]]
type = "drill"
points = [[-0.12, -0.08, 0.01], [0.12, -0.08, 0.01]]
thrust = 10.0
torque = 0.1
"""
BASE = tomllib.loads(TINY)


def _with(path, value=None, *, delete=False):
    """BASE with ``path`` (keys and list indices) set to ``value`` or deleted."""
    d = copy.deepcopy(BASE)
    *head, last = path
    node = d
    for key in head:
        node = node.setdefault(key, {}) if isinstance(key, str) else node[key]
    if delete:
        del node[last]
    else:
        node[last] = value
    return d


OP = ("operations", 0)
CUT = {"type": "circular_cut", "center": [0.0, 0.0, 0.01], "radius": 0.05, "n_forces": 4}
URDF = "robot.urdf"  # the links are checked before the file

# (case, task document, words the message must contain)
BAD_TASKS = [
    ("cylinder without radius", {**BASE, "object": {"shape": "cylinder", "height": 0.1}},
     ["[object]", "'radius'", "m"]),
    ("urdf without left_link", _with(("robot",), {"urdf": URDF, "right_link": "r"}),
     ["[robot]", "left_link"]),
    ("negative thrust", _with(OP + ("thrust",), -40.0), ["#0 (drill)", "thrust", "> 0 N"]),
    ("unknown planner key", _with(("planner", "n_grasp"), 5000),
     ["[planner]", "'n_grasp'", "did you mean 'n_grasps'"]),
    ("misspelt thrust", _with(OP + ("thrst",), 5.0), ["#0 (drill)", "did you mean 'thrust'"]),
    ("unknown table", {**BASE, "griper": {"fmax": 10.0}}, ["'griper'", "did you mean 'gripper'"]),
    ("point 10 m away", _with(OP + ("points",), [[10.0, 0.0, 0.01]]),
     ["#0 (drill) points[0]", "from the surface"]),
    ("fractional n_grasps", _with(("planner", "n_grasps"), 30.7), ["n_grasps", "integer", "30.7"]),
    ("n_grasps a string", _with(("planner", "n_grasps"), "many"), ["n_grasps", "'many'"]),
    ("points with two coordinates", _with(OP + ("points",), [[0.0, 0.01]]),
     ["#0 (drill) points", "3 numbers"]),
    ("half angle over 90 deg", _with(OP + ("half_angle_deg",), 95.0),
     ["#0 (drill) half_angle_deg", "deg"]),
    ("unknown shape", _with(("object", "shape"), "sphere"), ["[object] shape", "'sphere'"]),
    ("negative extents", _with(("object", "extents"), [0.3, -0.2, 0.02]),
     ["[object] extents", "m"]),
    ("two extents", _with(("object", "extents"), [0.3, 0.2]), ["[object] extents"]),
    ("mass and density", _with(("object", "density"), 600.0), ["[object]", "mass", "density"]),
    ("zero mass", _with(("object", "mass"), 0.0), ["[object] mass", "kg"]),
    ("missing mesh file", {**BASE, "object": {"shape": "mesh", "file": "nowhere.stl"}},
     ["[object] file", "nowhere.stl"]),
    ("radius on a box", _with(("object", "radius"), 0.1), ["[object]", "'radius'", "'box'"]),
    ("unknown model", _with(("planner", "model"), "conical"),
     ["[planner] model", "did you mean 'conic'"]),
    ("two primitives", _with(("planner", "n_primitives"), 2), ["[planner] n_primitives", ">= 3"]),
    ("negative seed", _with(("planner", "seed"), -1), ["[planner] seed"]),
    ("no poses", _with(("planner", "n_poses"), 0), ["[planner] n_poses"]),
    ("negative fmax", _with(("gripper", "fmax"), -5.0), ["[gripper] fmax", "N"]),
    ("mu a string", _with(("gripper", "mu"), "high"), ["[gripper] mu"]),
    ("palm of two sides", _with(("gripper", "palm_size"), [0.2, 0.06]), ["[gripper] palm_size"]),
    ("no operations", _with(("operations",), []), ["[[operations]]"]),
    ("operation without type", _with(OP + ("type",), delete=True), ["#0", "'type'"]),
    ("unknown type", _with(OP + ("type",), "saw"), ["#0 type", "'saw'"]),
    ("drill pulling out", _with(OP + ("axis",), [0.0, 0.0, 1.0]),
     ["#0 (drill) points[0]", "points out", "axis"]),
    ("zero axis", _with(OP + ("axis",), [0.0, 0.0, 0.0]), ["#0 (drill) axis", "non-zero"]),
    ("axes per point mismatch", _with(OP + ("axis",), [[0, 0, -1.0]] * 3),
     ["#0 (drill) axis", "one per point"]),
    ("negative circle radius", _with(OP, {**CUT, "radius": -0.05}),
     ["#0 (circular_cut) radius", "> 0 m"]),
    ("circle without center", _with(OP, {k: v for k, v in CUT.items() if k != "center"}),
     ["#0 (circular_cut)", "'center'"]),
    ("cut pressing outwards", _with(OP, {**CUT, "normal": [0.0, 0.0, -1.0]}),
     ["#0 (circular_cut)", "points out"]),
    ("line cut of zero length", _with(OP, {"type": "line_cut", "start": [0, 0, 0.01],
                                           "end": [0, 0, 0.01]}), ["#0 (line_cut) end"]),
    ("cut without direction", _with(OP, {"type": "cut", "points": [[0, 0, 0.01]]}),
     ["#0 (cut)", "'cut_direction'"]),
    ("zero press force", _with(OP, {"type": "cut", "points": [[0, 0, 0.01]],
                                    "cut_direction": [1, 0, 0], "press_force": 0.0}),
     ["#0 (cut) press_force", "N"]),
    ("no forces on a circle", _with(OP, {**CUT, "n_forces": 0}), ["#0 (circular_cut) n_forces"]),
    ("thrust on a cut", _with(OP, {**CUT, "thrust": 5.0}), ["#0 (circular_cut)", "'thrust'"]),
    ("second operation off the board", {**BASE, "operations": [
        BASE["operations"][0], {"type": "puncture", "points": [[0.0, 0.5, 0.01]]}]},
     ["#1 (puncture) points[0]"]),
    ("robot base of two numbers", _with(("robot", "left_base_xyz"), [0.0, 0.3]),
     ["[robot] left_base_xyz", "m"]),
    ("srdf without urdf", _with(("robot", "srdf"), "r.srdf"), ["[robot] srdf", "urdf"]),
    ("missing urdf", _with(("robot",), {"urdf": "nowhere.urdf", "left_link": "a",
                                        "right_link": "b"}), ["[robot] urdf", "nowhere.urdf"]),
    ("table a string", _with(("scene", "table"), "yes"), ["[scene] table", "true or false"]),
    ("negative table size", _with(("scene", "table_size"), [1.0, -1.0]), ["[scene] table_size"]),
    ("misspelt tool radius", _with(("scene", "tool_radious"), 0.03),
     ["[scene]", "did you mean 'tool_radius'"]),
    ("zero time limit", _with(("motion", "time_limit"), 0.0), ["[motion] time_limit", "s"]),
    ("negative resolution", _with(("motion", "resolution"), -0.1),
     ["[motion] resolution", "rad"]),
    ("name a number", _with(("name",), 5), ["name", "string"]),
    ("operations a table", {**BASE, "operations": {"type": "drill"}}, ["operations", "[["]),
    ("nan point", _with(OP + ("points",), [[float("nan"), 0.0, 0.01]]),
     ["#0 (drill) points", "finite"]),
    ("com of two numbers", _with(("object", "com"), [0.0, 0.0]), ["[object] com"]),
]


@pytest.mark.parametrize("case, document, words", BAD_TASKS, ids=[c[0] for c in BAD_TASKS])
def test_bad_task_names_its_culprit(case, document, words, tmp_path):
    with pytest.raises(ValueError) as err:
        task_from_dict(document, base=tmp_path)
    for word in words:
        assert word in str(err.value), f"{case}: {word!r} not in {str(err.value)!r}"


def test_the_valid_documents_load():
    """The table's cases differ from a valid task by their one mistake."""
    task = task_from_dict(BASE)
    assert task.n_grasps == 8 and len(task.operations) == 2
    task = task_from_dict(_with(OP, CUT))
    assert task.operations.kinds == ("cut",) * 4
    rich = {**BASE, "robot": {"left_base_xyz": [0.0, 0.3, 0.8], "right_base_rpy": [0.0, 0.0, 0.1]},
            "scene": {"table": True, "table_size": [1.0, 0.8], "tool_radius": 0.03},
            "motion": {"planner": "RRTConnect", "time_limit": 2.0, "resolution": 0.05}}
    task = task_from_dict(rich)
    # what the file leaves out keeps the station's default placement
    assert task.robot_bases == {"left": ((0.0, 0.3, 0.8), (0.0, 0.0, 0.0)),
                                "right": ((0.0, -0.3, 0.8), (0.0, 0.0, 0.1))}
    assert task.table == ((0.55, 0.0, 0.70), (1.0, 0.8))
    assert task.tool_radius == 0.03
    assert task.motion["time_limit"] == 2.0
    for path in sorted((ROOT / "jaxforce" / "task_files").glob("*.toml")):
        load_task(path)


def _board():
    return Object.box((0.30, 0.20, 0.02), mass=0.6)


# (case, call, exception type, words of its message)
BAD_CALLS = [
    ("box of negative side", lambda: Object.box((0.3, -0.2, 0.02), mass=1.0), ValueError,
     ["extents"]),
    ("cylinder of negative radius", lambda: Object.cylinder(-0.1, 0.2, mass=1.0), ValueError,
     ["radius"]),
    ("mass and density", lambda: Object.from_mesh(trimesh.creation.box((1, 1, 1)), mass=1.0,
                                                  density=1.0), ValueError, ["mass or density"]),
    ("string mass", lambda: Object.box((1, 1, 1), mass="heavy"), ValueError, ["mass", "kg"]),
    ("missing mesh file", lambda: Object.from_file("/nowhere/part.stl", mass=1.0), ValueError,
     ["/nowhere/part.stl"]),
    ("not a mesh", lambda: Object.from_mesh([[0, 0, 0]], mass=1.0), ValueError, ["trimesh"]),
    ("zero drill axis", lambda: op.drilling([[0, 0, 0.01]], [[0, 0, 0]]), ValueError, ["axes"]),
    ("task with a point off the object", lambda: Task(
        "t", _board(), op.puncturing([[0.0, 0.0, 1.0]], [0, 0, -1])), ValueError,
     ["operation 0 (puncture)", "from the surface"]),
    ("task with a pulling drill", lambda: Task(
        "t", _board(), op.drilling([[0.0, 0.0, 0.01]], [0, 0, 1])), ValueError,
     ["operation 0 (drill)", "points out"]),
    ("task with no grasps", lambda: Task("t", _board(), op.drilling([[0, 0, 0.01]], [0, 0, -1]),
                                         n_grasps=0), ValueError, ["n_grasps"]),
    ("task with fractional grasps", lambda: Task(
        "t", _board(), op.drilling([[0, 0, 0.01]], [0, 0, -1]), n_grasps=3.5), ValueError,
     ["n_grasps"]),
    ("task with an unknown model", lambda: Task(
        "t", _board(), op.drilling([[0, 0, 0.01]], [0, 0, -1]), model="exact"), ValueError,
     ["model"]),
    ("gripper with negative friction", lambda: G.Gripper(mu=-1.0), ValueError, ["mu"]),
    ("zero grasps sampled", lambda: G.sample_grasps(_board(), G.Gripper(), 0), ValueError,
     ["n_grasps"]),
    ("object poses of the wrong shape", lambda: K.reachability(None, np.eye(3), np.eye(4)[None]),
     ValueError, ["object_poses"]),
    ("stable of floats", lambda: P.min_regrasp_sequence(np.full((2, 3), 0.5)), ValueError,
     ["stable"]),
    ("margin of another shape", lambda: P.min_regrasp_sequence(
        np.ones((2, 3), bool), np.ones((2, 4))), ValueError, ["margin"]),
    ("missing task file", lambda: load_task("/nowhere/task.toml"), ValueError,
     ["/nowhere/task.toml"]),
]


@pytest.mark.parametrize("case, call, kind, words", BAD_CALLS, ids=[c[0] for c in BAD_CALLS])
def test_bad_library_call_names_its_culprit(case, call, kind, words):
    with pytest.raises(kind) as err:
        call()
    for word in words:
        assert word in str(err.value), f"{case}: {word!r} not in {str(err.value)!r}"


def test_a_bad_file_names_the_file(tmp_path):
    bad = tmp_path / "broken.toml"
    bad.write_text('name = "x"\n[object\n')
    with pytest.raises(ValueError, match="broken.toml.*not valid TOML"):
        load_task(bad)
    bad.write_text(TINY.replace("thrust = 10.0", "thrust = -1.0"))
    with pytest.raises(ValueError, match=r"broken.toml: \[\[operations\]\] #0 \(drill\) thrust"):
        load_task(bad)


# ---------------------------------------------------------------------------------------------
# The command line: one line plus a hint, exit 2; interrupted: 130


@pytest.fixture
def tiny_file(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    return path


CLI_CASES = [
    ("unknown key", lambda p: (p.write_text(TINY + "thrst = 3.0\n"), [str(p)])[1],
     "did you mean 'thrust'"),
    ("missing task file", lambda p: [str(p.parent / "nowhere.toml")], "nowhere.toml"),
    ("zero grasps", lambda p: [str(p), "--grasps", "0"], "--grasps"),
    ("out is a file", lambda p: [str(p), "--out", str(p)], "--out"),
]


@pytest.mark.parametrize("case, argv, word", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_cli_mistake_is_one_line_and_a_hint(case, argv, word, tiny_file, capsys, monkeypatch):
    monkeypatch.setattr(cli, "_enable_compile_cache", lambda: None)
    out = tiny_file.parent / "out"
    args = argv(tiny_file)
    rc = cli.main(["plan", *args, *([] if "--out" in args else ["--out", str(out)]), "--quiet"])
    err = capsys.readouterr().err
    assert rc == cli.EXIT_USER_ERROR
    lines = err.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith("jaxforce: error:") and word in lines[0]
    assert lines[1].startswith("  hint: ") and "Traceback" not in err


def test_out_is_checked_before_any_work(tiny_file, capsys, monkeypatch):
    """An existing file as --out fails before the task is even read."""
    monkeypatch.setattr(cli, "_load", lambda args: pytest.fail("the task was loaded"))
    assert cli.main(["plan", str(tiny_file), "--out", str(tiny_file)]) == 2
    assert "is an existing file" in capsys.readouterr().err


def test_debug_shows_the_traceback(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(cli, "_enable_compile_cache", lambda: None)
    rc = cli.main(["plan", str(tmp_path / "nowhere.toml"), "--out", str(tmp_path), "--debug"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" in err and "nowhere.toml" in err.splitlines()[-2]


def test_ctrl_c_prints_interrupted(tmp_path, tiny_file):
    """SIGINT while a plan runs: "interrupted", exit 130, no traceback."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAXFORCE_CACHE": str(tmp_path / "cache")}
    proc = subprocess.Popen([sys.executable, "-m", "jaxforce.cli", "plan", str(tiny_file),
                             "--out", str(tmp_path / "out"), "--no-compile-cache"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stderr.readline()  # the first finished stage: the plan is under way
    assert "done in" in line, line
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == cli.EXIT_INTERRUPTED
    assert "jaxforce: interrupted" in err and "Traceback" not in err


def test_cache_clear_and_info(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("JAXFORCE_CACHE", str(tmp_path))
    C.write_arrays(tmp_path / "a.npz", {"x": np.arange(3)})
    (tmp_path / "xla").mkdir()
    (tmp_path / "xla" / "prog-cache").write_bytes(b"x")
    (tmp_path / "keep.txt").write_text("not ours")
    assert cli.main(["cache", "info"]) == 0
    assert "1 IK entries" in capsys.readouterr().out
    assert cli.main(["cache", "clear"]) == 0
    printed = capsys.readouterr().out
    assert "removed 1 IK entries" in printed and "1 XLA programs" in printed
    assert not (tmp_path / "a.npz").exists() and not (tmp_path / "xla").exists()
    assert (tmp_path / "keep.txt").exists()


# ---------------------------------------------------------------------------------------------
# Meshes: repaired with a warning, or rejected with a hint


def _sphere():
    return trimesh.creation.icosphere(subdivisions=2, radius=0.1)


def _seams():
    """Faces on the +x half use their own copies of the vertices: open seams, as a textured
    model's UV islands leave them."""
    s = _sphere()
    faces = s.faces.copy()
    faces[(s.vertices[s.faces][:, :, 0] > 0).all(1)] += len(s.vertices)
    return trimesh.Trimesh(np.concatenate([s.vertices, s.vertices]), faces, process=False)


def _flipped():
    m = trimesh.creation.box((0.2, 0.1, 0.05))
    m.faces[:3] = m.faces[:3, ::-1]
    return m


def _inverted():
    m = trimesh.creation.cylinder(radius=0.05, height=0.1, sections=24)
    m.invert()
    return m


def _small_hole():
    s = _sphere()
    return trimesh.Trimesh(s.vertices, s.faces[1:], process=False)


def _textured_obj(folder):
    m = _sphere()
    m.unmerge_vertices()
    m.visual = trimesh.visual.TextureVisuals(uv=np.random.default_rng(0).uniform(size=(len(
        m.vertices), 2)))
    path = folder / "textured.obj"
    m.export(path)
    return path


def _quad_hole_stl(folder):
    m = trimesh.creation.box((0.1, 0.1, 0.1))
    side = np.flatnonzero(np.isclose(m.face_normals[:, 0], 1.0))  # the two triangles of +x
    m = trimesh.Trimesh(m.vertices, np.delete(m.faces, side, axis=0), process=False)
    path = folder / "open_box.stl"
    m.export(path)
    return path


REPAIRABLE = [
    ("open seams", lambda d: _seams(), "merged", 4 / 3 * np.pi * 0.1**3),
    ("flipped faces", lambda d: _flipped(), "winding", 0.2 * 0.1 * 0.05),
    ("inverted normals", lambda d: _inverted(), "inverted", None),
    ("small hole", lambda d: _small_hole(), "filled", 4 / 3 * np.pi * 0.1**3),
    ("textured OBJ seams", _textured_obj, "merged", 4 / 3 * np.pi * 0.1**3),
    ("STL with a quad hole", _quad_hole_stl, "filled", 1e-3),
]


@pytest.mark.parametrize("case, make, word, volume", REPAIRABLE, ids=[c[0] for c in REPAIRABLE])
def test_repairable_mesh_loads_with_a_warning(case, make, word, volume, tmp_path):
    source = make(tmp_path)
    with pytest.warns(MeshRepairWarning, match=word):
        if isinstance(source, Path):
            obj = Object.from_file(source, density=1000.0)
        else:
            assert not (source.is_watertight and source.is_winding_consistent
                        and source.volume > 0)
            obj = Object.from_mesh(source, density=1000.0)
    assert obj.mesh.is_watertight and obj.mesh.is_winding_consistent
    reference = volume if volume is not None else _inverted().convex_hull.volume
    # an icosphere's polyhedron holds 3% less than its sphere
    assert obj.mass == pytest.approx(1000.0 * reference, rel=0.04)


def test_unrepairable_mesh_gets_a_hint():
    s = _sphere()
    cap = np.argsort(s.triangles_center[:, 2])[-20:]  # a hole far larger than a quad
    open_mesh = trimesh.Trimesh(s.vertices, np.delete(s.faces, cap, axis=0), process=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", MeshRepairWarning)  # no repair is claimed
        with pytest.raises(ValueError, match="not watertight.*convex hull.*MeshLab"):
            Object.from_mesh(open_mesh, density=1000.0, name="cup")


# ---------------------------------------------------------------------------------------------
# Caches: atomic, healing


def test_unreadable_ik_entry_is_a_miss(tmp_path):
    path = tmp_path / "entry.npz"
    C.write_arrays(path, {"a": np.arange(5.0)})
    path.write_bytes(path.read_bytes()[:40])  # truncated
    with pytest.warns(C.CacheWarning, match="entry.npz"):
        assert C.read_arrays(path, ("a",)) is None
    assert not path.exists()
    C.write_arrays(path, {"a": np.arange(5.0)})
    np.testing.assert_array_equal(C.read_arrays(path, ("a",))["a"], np.arange(5.0))
    with pytest.warns(C.CacheWarning, match="entry.npz"):  # a missing field: a miss too
        assert C.read_arrays(path, ("a", "b")) is None


def test_unreadable_xla_entry_is_removed(tmp_path):
    from jax._src import compilation_cache

    good = compilation_cache.compress_executable(b"\0" * 8 + b"program")
    (tmp_path / "a-cache").write_bytes(good)
    (tmp_path / "b-cache").write_bytes(b"\0" * len(good))
    (tmp_path / "b-atime").write_bytes(b"\0" * 8)
    (tmp_path / "c-cache").write_bytes(good[: len(good) // 2])
    with pytest.warns(C.CacheWarning, match="b-cache.*1 more"):
        removed = C.check_compile_cache(tmp_path)
    assert sorted(p.name for p in removed) == ["b-cache", "c-cache"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-cache"]


_KILL_MID_WRITE = """
import os, signal, sys
import numpy as np
from jaxforce import cache
def half_then_die(f, **arrays):
    f.write(b"PK\\x03\\x04" + bytes(4096))
    f.flush()
    os.kill(os.getpid(), signal.SIGKILL)
np.savez_compressed = half_then_die
cache.write_arrays(sys.argv[1], {"a": np.arange(10)})
"""


def _run_cli(cache_dir, out, *extra, task, check=True):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAXFORCE_CACHE": str(cache_dir)}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    argv = [sys.executable, "-m", "jaxforce.cli", "plan", str(task), "--out", str(out),
            "--no-figure", "--no-motions", *extra]  # the caches are the subject, not motions
    return subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _finish(proc):
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    return out, err


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """One cache for the end-to-end fault tests, filled by two concurrent plans of one task."""
    root = tmp_path_factory.mktemp("faults")
    task = root / "tiny.toml"
    task.write_text(TINY)
    cache_dir = root / "cache"
    procs = [_run_cli(cache_dir, root / f"out{i}", task=task) for i in range(2)]
    results = [_finish(p) for p in procs]
    return {"root": root, "task": task, "cache": cache_dir, "concurrent": results}


def _ik_entries(cache_dir):
    return sorted(cache_dir.glob("*.npz"))


def _intact(cache_dir):
    entries = _ik_entries(cache_dir)
    assert entries  # the task poses' IK, and the intermediate poses' where a regrasp needs them
    for entry in entries:
        with np.load(entry) as data:
            assert set(K.Reachability._fields) <= set(data.files), entry
    assert not list(cache_dir.glob(".*.tmp"))
    for entry in (cache_dir / "xla").glob("*-cache"):
        assert C._compile_entry_is_readable(entry.read_bytes()), entry


@pytest.mark.slow
def test_concurrent_plans_then_an_intact_third_run(shared):
    _intact(shared["cache"])
    plans = [json.loads((shared["root"] / f"out{i}" / "plan.json").read_text()) for i in range(2)]
    assert plans[0]["configurations"] == plans[1]["configurations"]
    out, err = _finish(_run_cli(shared["cache"], shared["root"] / "out3", task=shared["task"]))
    assert "warning" not in err and "\r" not in err
    assert "jaxforce: ik done in" in err and "jaxforce: joint_limits done in" in err  # a log
    plan = json.loads((shared["root"] / "out3" / "plan.json").read_text())
    assert plan["configurations"] == plans[0]["configurations"]
    # margins keep float64: a float32 value would round-trip through np.float32 unchanged
    margins = [c["margin"] for c in plan["configurations"]]
    assert any(float(np.float32(m)) != m for m in margins)
    _intact(shared["cache"])


@pytest.mark.slow
def test_corrupted_ik_entry_is_rewritten(shared):
    entry = _ik_entries(shared["cache"])[0]
    entry.write_bytes(entry.read_bytes()[:100])
    _, err = _finish(_run_cli(shared["cache"], shared["root"] / "out4", task=shared["task"]))
    assert err.count("warning") == 1 and entry.name in err
    _intact(shared["cache"])


@pytest.mark.slow
def test_corrupted_xla_entries_are_rewritten(shared):
    entries = sorted((shared["cache"] / "xla").glob("*-cache"))
    zeroed, truncated = entries[0], entries[1]
    zeroed.write_bytes(bytes(zeroed.stat().st_size))
    truncated.write_bytes(truncated.read_bytes()[:64])
    _, err = _finish(_run_cli(shared["cache"], shared["root"] / "out5", task=shared["task"]))
    assert err.count("jaxforce: warning") == 1 and "XLA cache entry" in err and "1 more" in err
    assert zeroed.exists() and truncated.exists()  # compiled and written again
    _intact(shared["cache"])  # every entry decodes again


@pytest.mark.slow
def test_kill_mid_write_leaves_no_entry(shared):
    entry = _ik_entries(shared["cache"])[0]
    entry.unlink()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    killed = subprocess.run([sys.executable, "-c", _KILL_MID_WRITE, str(entry)], env=env)
    assert killed.returncode == -signal.SIGKILL
    assert not entry.exists() and list(shared["cache"].glob(".*.tmp"))  # only the temporary
    _, err = _finish(_run_cli(shared["cache"], shared["root"] / "out7", task=shared["task"]))
    assert "warning" not in err
    assert entry.exists()
    for tmp in shared["cache"].glob(".*.tmp"):
        tmp.unlink()
    _intact(shared["cache"])
