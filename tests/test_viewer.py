"""The plan viewer: its data against pytorch-kinematics and trimesh, its bad-input errors, and
the written page in a real headless Chromium (console, network, screenshots)."""

from __future__ import annotations

import base64
import io
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from jaxforce import kinematics, planner, viewer

HOME = np.array([0.0, -0.4, 0.0, -2.2, 0.0, 1.9, 0.785])


def _station_urdf(folder: Path) -> Path:
    """The default dual-Panda station's URDF (absolute mesh paths) in ``folder``."""
    return kinematics.default_robot(lazy=True).write_urdf(folder / "station.urdf")


def _trajectory(q_from, q_to, t_from, duration, n, pose, widths):
    s = np.linspace(0.0, 1.0, n)[:, None]
    q = (1 - s) * np.asarray(q_from) + s * np.asarray(q_to)
    return {"t": (t_from + duration * s[:, 0]).tolist(), "q": q.tolist(),
            "object_pose": [pose.tolist()] * n, "gripper_width": [list(widths)] * n}


def _plan(folder: Path, *, waypoints: int = 30) -> dict:
    """A small ``jaxforce.plan/2`` plan: approach, two operations with a right-arm regrasp
    between them."""
    urdf = _station_urdf(folder)
    robot = kinematics.default_robot(lazy=True)
    pose = np.eye(4)
    pose[:3, 3] = (0.55, 0.0, 1.0)
    home = np.concatenate([HOME, HOME])
    hold_a = home + np.r_[0.3, 0.5, 0, 0.6, 0, -0.3, 0, -0.3, 0.5, 0, 0.6, 0, -0.3, 0]
    hold_b = hold_a + np.r_[np.zeros(7), -0.4, -0.2, 0.3, -0.3, 0.2, 0.4, 0.5]
    config_a = {"pose": 0, "left": 3, "right": 7, "margin": 0.42}
    config_b = {"pose": 0, "left": 3, "right": 9, "margin": 0.17}
    steps, t = [], 0.0
    for kind, op, arm, q0, q1, widths, config in [
        ("approach", None, None, home, hold_a, (0.08, 0.08), config_a),
        ("operation", 0, None, hold_a, hold_a, (0.02, 0.02), config_a),
        ("release", None, "right", hold_a, hold_a, (0.02, 0.08), config_a),
        ("move_gripper", None, "right", hold_a, hold_b, (0.02, 0.08), config_b),
        ("close", None, "right", hold_b, hold_b, (0.02, 0.02), config_b),
        ("operation", 1, None, hold_b, hold_b, (0.02, 0.02), config_b),
    ]:
        duration = 2.0 if kind in ("approach", "move_gripper") else 0.5
        steps.append({"kind": kind, "op": op, "arm": arm, "configuration": config,
                      "trajectory": _trajectory(q0, q1, t, duration, waypoints, pose, widths)})
        t += duration
    grasp = np.eye(4)
    grasp[:3, 3] = (0.1, 0.15, 0.0)
    return {
        "schema": planner.PLAN_SCHEMA, "task": "viewer test",
        "robot": {"urdf": str(urdf), "joint_names": list(robot.joint_names),
                  "finger_joint_names": list(robot.finger_joint_names),
                  "left_link": robot.left_link, "right_link": robot.right_link,
                  "base_poses": {a: robot.base_pose(a).tolist() for a in ("left", "right")}},
        "object": {"name": "board", "shape": "box", "extents": [0.40, 0.30, 0.02], "mass": 1.0,
                   "com": [0.0, 0.0, 0.0]},
        "operations": [{"index": i, "kind": "cut", "point": [0.05 * i, 0.0, 0.01],
                        "direction": [0.0, 0.0, -1.0], "force": [0.0, 0.0, -20.0],
                        "primitives": [[4.0, 0.0, -20.0], [0.0, 4.0, -20.0], [-4.0, 0.0, -20.0],
                                       [0.0, -4.0, -20.0]],
                        "torque": [0.0, 0.0, 0.0]} for i in range(2)],
        "scene": {"table": {"center": [0.55, 0.0, 0.7], "size": [0.8, 1.2]},
                  "tool_radius": 0.03, "tool_length": 0.3},
        "grasps": {str(k): {"object_frame": grasp.tolist(), "width": 0.02,
                            "points": [[0.1, 0.15, 0.01], [0.1, 0.15, -0.01]]} for k in (3, 7, 9)},
        "steps": steps,
    }


# ---------------------------------------------------------------------------------------------
# The data the page receives.

def test_link_poses_match_pytorch_kinematics_and_fingers_open(tmp_path):
    import pytorch_kinematics as pk
    import torch

    plan = _plan(tmp_path, waypoints=5)
    data = viewer.viewer_data(plan)
    links = data.scene["links"]
    assert data.link_poses.shape == (6 * 5, len(links), 7)
    assert {"left_panda_link0", "right_panda_link7", "left_panda_leftfinger"} <= set(links)
    arms = dict(zip(links, data.scene["link_arms"]))
    assert arms["left_panda_link0"] == "left" and arms["right_panda_hand"] == "right"
    # An independent FK: the single-arm description, its base offset added by hand.
    urdf = Path(plan["robot"]["urdf"]).read_text()
    chain = pk.build_chain_from_urdf(urdf.encode()).to(dtype=torch.float64)
    frame = 10  # the release step's first waypoint: the right gripper open (0.08 m)
    q = np.asarray(plan["steps"][2]["trajectory"]["q"][0])
    th = {n: 0.0 for n in chain.get_joint_parameter_names()}
    th.update(dict(zip(plan["robot"]["joint_names"], q)))
    th.update({"left_panda_finger_joint1": 0.01, "left_panda_finger_joint2": 0.01,
               "right_panda_finger_joint1": 0.04, "right_panda_finger_joint2": 0.04})
    fk = chain.forward_kinematics({k: torch.tensor([v], dtype=torch.float64)
                                   for k, v in th.items()})
    for name in ("left_panda_hand", "right_panda_link5", "right_panda_leftfinger"):
        m = fk[name].get_matrix()[0].numpy()
        got = data.link_poses[frame, links.index(name)]
        np.testing.assert_allclose(got[:3], m[:3, 3], atol=1e-5)
    # The opened right fingers are 0.08 m apart, the closed left ones 0.02 m.
    pos = {n: data.link_poses[frame, links.index(n), :3] for n in links}
    for side, width in (("left", 0.02), ("right", 0.08)):
        gap = np.linalg.norm(pos[f"{side}_panda_leftfinger"] - pos[f"{side}_panda_rightfinger"])
        assert gap == pytest.approx(width, abs=1e-5)


def test_meshes_are_the_urdf_collision_geometry(tmp_path):
    import trimesh

    plan = _plan(tmp_path, waypoints=2)
    data = viewer.viewer_data(plan)
    description = Path(plan["robot"]["urdf"]).read_text()
    stl = re.search(r'filename="([^"]*link3\.stl)"', description).group(1)
    reference = trimesh.load(stl, force="mesh")
    vertices, faces = data.meshes["left_panda_link3"]
    assert vertices.dtype == np.float32 and faces.dtype == np.uint32
    assert len(faces) == len(reference.faces)
    assert abs(trimesh.Trimesh(vertices, faces).volume - reference.volume) < 1e-6
    # The finger's collision boxes (no mesh) are drawn too: four boxes of 12 triangles.
    assert len(data.meshes["right_panda_leftfinger"][1]) == 4 * 12


def test_thinning_keeps_step_ends_and_bounds_frames(tmp_path):
    plan = _plan(tmp_path, waypoints=200)
    data = viewer.viewer_data(plan, max_frames=100)
    assert len(data.times) <= 100 + 2 * len(plan["steps"])
    assert np.all(np.diff(data.times) >= 0)
    for i, step in enumerate(data.scene["steps"]):
        t = plan["steps"][i]["trajectory"]["t"]
        assert data.times[step["first"]] == pytest.approx(t[0])
        assert data.times[step["last"]] == pytest.approx(t[-1])


def test_keepout_on_the_cut_surface_normal(tmp_path):
    """A cut's keep-out cylinder stands on the board's top face (z = +0.01 m, 0.02 m thick):
    from 1 cm below the far side to tool_length (0.3 m) above the point."""
    data = viewer.viewer_data(_plan(tmp_path, waypoints=2))
    for i, op in enumerate(data.scene["operations"]):
        np.testing.assert_allclose(op["keepout"], [[0.05 * i, 0.0, -0.02], [0.05 * i, 0.0, 0.31]],
                                   atol=1e-9)


def test_single_configuration(tmp_path):
    plan = _plan(tmp_path, waypoints=4)
    data = viewer.viewer_data(plan, config=1)
    assert len(data.times) == 1
    assert data.times[0] == pytest.approx(plan["steps"][5]["trajectory"]["t"][0])
    with pytest.raises(ValueError, match="no configuration 5"):
        viewer.viewer_data(plan, config=5)


def test_bad_schema_names_the_file(tmp_path):
    plan = _plan(tmp_path, waypoints=2)
    plan["schema"] = "jaxforce.plan/1"
    path = tmp_path / "old.json"
    path.write_text(json.dumps(plan))
    with pytest.raises(ValueError, match=r"old\.json.*jaxforce\.plan/2"):
        viewer.write_viewer(path, tmp_path / "out.html")
    del plan["schema"]
    with pytest.raises(ValueError, match="schema None"):
        viewer.write_viewer(plan, tmp_path / "out.html")


def test_missing_mesh_names_the_file(tmp_path):
    plan = _plan(tmp_path, waypoints=2)
    urdf = Path(plan["robot"]["urdf"])
    text = urdf.read_text().replace("collision/link4.stl", "collision/nowhere.stl", 1)
    urdf.write_text(text)
    with pytest.raises(ValueError, match=r"nowhere\.stl"):
        viewer.write_viewer(plan, tmp_path / "out.html")
    plan["robot"]["urdf"] = str(tmp_path / "absent.urdf")
    with pytest.raises(ValueError, match=r"absent\.urdf"):
        viewer.write_viewer(plan, tmp_path / "out.html")


def test_relative_urdf_resolves_against_the_plan_file(tmp_path):
    plan = _plan(tmp_path, waypoints=2)
    plan["robot"]["urdf"] = "station.urdf"
    (tmp_path / "plan.json").write_text(json.dumps(plan))
    out = viewer.write_viewer(tmp_path / "plan.json", tmp_path / "sub" / "plan.html")
    html = out.read_text()
    assert html.count("<script") == 3 and "https://" not in html.split("<script")[0]


def test_mesh_object(tmp_path):
    import trimesh

    plan = _plan(tmp_path, waypoints=2)
    trimesh.creation.icosphere(1, 0.1).export(tmp_path / "ball.stl")
    plan["object"] = {"name": "ball", "shape": "mesh", "file": "ball.stl"}
    obj = viewer.viewer_data(plan, base_dir=tmp_path).scene["object"]
    vertices = np.frombuffer(base64.b64decode(obj["vertices"]), np.float32).reshape(-1, 3)
    faces = np.frombuffer(base64.b64decode(obj["faces"]), np.uint32).reshape(-1, 3)
    assert len(faces) == 80 and np.allclose(np.linalg.norm(vertices, axis=1), 0.1, atol=1e-6)
    plan["object"]["file"] = "nothing.stl"
    with pytest.raises(ValueError, match=r"nothing\.stl"):
        viewer.viewer_data(plan, base_dir=tmp_path)


def test_cli_view(tmp_path, capsys):
    from jaxforce import cli

    plan = _plan(tmp_path, waypoints=3)
    (tmp_path / "plan.json").write_text(json.dumps(plan))
    assert cli.main(["view", str(tmp_path / "plan.json")]) == 0
    assert (tmp_path / "plan.html").stat().st_size > 100_000
    out = tmp_path / "one.html"
    assert cli.main(["view", str(tmp_path / "plan.json"), "--out", str(out), "--config", "0"]) == 0
    assert out.is_file()
    capsys.readouterr()
    assert cli.main(["view", str(tmp_path / "absent.json")]) == 2
    assert "absent.json" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# The page in a real browser, through the Chrome DevTools protocol.

CHROMIUM = next((p for p in map(shutil.which, ("chromium", "chromium-browser")) if p), None)
# Debian's package; the flags keep it from reaching any network on its own.
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
                  "--enable-unsafe-swiftshader", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run",
                  "--disable-default-apps", "--hide-scrollbars", "--window-size=1100,750"]
ARTIFACTS = Path(os.environ.get("JAXFORCE_TEST_ARTIFACTS",
                                Path(tempfile.gettempdir()) / "jaxforce-viewer-artifacts"))


def _under_ci() -> bool:
    return os.environ.get("CI", "").lower() not in ("", "0", "false", "no")


def _need_chromium():
    if CHROMIUM is None:
        message = ("Chromium is not installed (Debian: apt-get install chromium); "
                   "the viewer's browser test needs it")
        if _under_ci():
            pytest.fail(message)
        pytest.skip(message)
    try:
        import websockets.sync.client  # noqa: F401
    except ImportError:
        if _under_ci():
            pytest.fail("the 'websockets' package (test extra) is missing")
        pytest.skip("the 'websockets' package is not installed")


class _Browser:
    """Headless Chromium with one page, driven over the DevTools protocol."""

    def __init__(self, profile: Path):
        from contextlib import ExitStack

        from websockets.sync.client import connect

        self.stack = ExitStack()

        self.process = subprocess.Popen(
            [CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
             "--remote-debugging-port=0", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + 30
        while not port_file.is_file() or not port_file.read_text().strip():
            if time.monotonic() > deadline or self.process.poll() is not None:
                self.close()
                raise RuntimeError("Chromium did not open its DevTools port")
            time.sleep(0.1)
        port = port_file.read_text().split()[0]
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            page = next(t for t in json.load(r) if t["type"] == "page")
        self.ws = self.stack.enter_context(
            connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=10))
        self.next_id, self.events = 0, []
        for domain in ("Runtime", "Log", "Network", "Page"):
            self.call(f"{domain}.enable")

    def call(self, method, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            message = json.loads(self.ws.recv(timeout=60))
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message["result"]
            self.events.append(message)

    def evaluate(self, expression):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True,
                           awaitPromise=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def screenshot(self, path: Path) -> np.ndarray:
        from PIL import Image

        png = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        path.write_bytes(png)
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))

    def close(self):
        self.stack.close()
        self.process.terminate()
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()


def _colour_pixels(image: np.ndarray, rgb: int, tolerance: float = 12.0) -> int:
    """Pixels whose hue is that of ``rgb`` (0xRRGGBB) within ``tolerance`` degrees, saturated
    enough to be no grey of the background, the grid or the table."""
    import matplotlib.colors as mcolors

    hsv = mcolors.rgb_to_hsv(image / 255.0)
    target = mcolors.rgb_to_hsv(np.array([(rgb >> 16) & 255, (rgb >> 8) & 255, rgb & 255]) / 255)
    dh = np.abs(hsv[..., 0] - target[0])
    dh = np.minimum(dh, 1 - dh) * 360
    return int(np.sum((dh < tolerance) & (hsv[..., 1] > 0.35) & (hsv[..., 2] > 0.15)))


LEFT, RIGHT, OBJECT = 0x2F6FD0, 0xE07B24, 0x3FAE49  # viewer.js COLORS


def test_page_in_headless_chromium(tmp_path):
    _need_chromium()
    plan = _plan(tmp_path, waypoints=20)
    page = viewer.write_viewer(plan, tmp_path / "plan.html")
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    browser = _Browser(tmp_path / "profile")
    try:
        url = page.resolve().as_uri()
        browser.call("Page.navigate", url=url)
        deadline = time.monotonic() + 60
        while browser.evaluate("document.body && document.body.dataset.ready") != "1":
            assert time.monotonic() < deadline, "the viewer did not finish loading in 60 s"
            time.sleep(0.1)
        assert browser.evaluate("window.jaxforceViewer.nFrames") == 6 * 20
        first = browser.screenshot(ARTIFACTS / "viewer_start.png")
        # The slider's function: operation 0, then the middle of the right arm's regrasp.
        shots = []
        for t, step in ((2.2, 1), (3.0, 3)):
            browser.evaluate(f"window.jaxforceViewer.setTime({t})")
            assert browser.evaluate("window.jaxforceViewer.step()") == step
            browser.evaluate("new Promise(r => requestAnimationFrame(() => r(1)))")
            shots.append(browser.screenshot(ARTIFACTS / f"viewer_t{t}.png"))
        held, moved = shots
        # The active configuration's safety margin; the step list's labels; play.
        assert "safety margin 0.170" in browser.evaluate(
            "document.getElementById('margin').textContent")
        browser.evaluate("document.querySelectorAll('#step-list button')[1].click()")
        assert browser.evaluate("window.jaxforceViewer.step()") == 1
        assert browser.evaluate("window.jaxforceViewer.time()") == pytest.approx(2.0, abs=1e-4)
        assert "safety margin 0.420" in browser.evaluate(
            "document.getElementById('margin').textContent")
        browser.evaluate("document.getElementById('play').click()")
        browser.evaluate("new Promise(r => setTimeout(r, 400))")
        assert browser.evaluate("window.jaxforceViewer.time()") > 2.05
        browser.evaluate("document.getElementById('play').click()")
        # The same through the URL hash.
        browser.evaluate("location.hash = 't=0'")
        browser.evaluate("new Promise(r => requestAnimationFrame(() => r(1)))")
        back = browser.screenshot(ARTIFACTS / "viewer_back.png")
        events = list(browser.events)
    finally:
        browser.close()

    errors = [e["params"] for e in events
              if e.get("method") == "Runtime.exceptionThrown"
              or (e.get("method") == "Runtime.consoleAPICalled" and e["params"]["type"] == "error")
              or (e.get("method") == "Log.entryAdded" and e["params"]["entry"]["level"] == "error")]
    assert not errors, errors
    requests = [e["params"]["request"]["url"] for e in events
                if e.get("method") == "Network.requestWillBeSent"]
    assert requests == [url], requests  # the page itself, nothing else

    assert first.std() > 5, "the screenshot is blank"
    for name, colour in (("left arm", LEFT), ("right arm", RIGHT), ("object", OBJECT)):
        assert _colour_pixels(first, colour) > 500, f"the {name} is not in the screenshot"
    changed = np.any(np.abs(held.astype(int) - moved.astype(int)) > 30, axis=2)
    assert changed.mean() > 0.002, "moving the slider did not change the picture"
    # Only the right arm moved: the right arm's pixels changed, the left arm's stayed.
    assert _colour_pixels(held, RIGHT) != _colour_pixels(moved, RIGHT)
    assert abs(_colour_pixels(moved, LEFT) - _colour_pixels(held, LEFT)) \
        < 0.05 * _colour_pixels(held, LEFT)
    assert np.mean(np.any(np.abs(first.astype(int) - back.astype(int)) > 30, axis=2)) < 0.002
