"""``lerftogo-grasp-viewer``: gripper meshes, re-ranking, the CLI's input checks, and the app served headless.

Slow tests share one app on a 16-frame 96x54 simulated Mugs capture (ground-truth scene, no NeRF; the
scene cloud rendered at full capture resolution, since half of 96x54 leaves too few mug points for the
antipodal planner). A websocket client speaks viser's protocol as the browser does: it presses Run and
moves the sliders with GUI update messages, so the app's own callbacks run, and it records the scene
messages the browser would draw.
"""

from __future__ import annotations

import io
import socket
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any, Callable, Dict, List, NamedTuple

import msgspec
import numpy as np
import pytest
import torch
from rich.console import Console

from robot.hardware.grasp_row import make_grasps
from robot.hardware.transforms import rotation_about
from grasping.grasp_viewer import (CLOUD_NODE, GRASP_NODE_PREFIX, MASK_NODE, GraspViewerCliArgs, GraspViewerConfig,
                                   _colormap, gripper_mesh, main, rerank)
from grasping.ranking import RankedGrasps, RankingConfig
from robot.hardware.gripper import DEFAULT_GRIPPER

torch.set_num_threads(1)


# -- fast ---------------------------------------------------------------------------------------
def test_gripper_mesh_sits_on_the_grasp_frame():
    """The drawn gripper is the robot's: its boxes, open for the grasp, in the grasp's frame."""
    R = rotation_about([0.3, -0.5, 1.0], 0.8)
    t = np.array([0.1, -0.05, 0.2])
    width, height, depth = 0.05, 0.02, 0.03
    geo = DEFAULT_GRIPPER
    verts, faces = gripper_mesh(make_grasps(0.7, width, height, depth, R[None], t[None])[0], geo)
    boxes = geo.grasp_boxes(width, depth)
    assert verts.shape == (8 * len(boxes), 3) and faces.shape == (12 * len(boxes), 3) and faces.max() == 8 * len(boxes) - 1
    local = (verts - t) @ R  # back into the grasp frame: x approach, y closing, z height
    pads = np.concatenate([local[8 * i: 8 * i + 8] for i, b in enumerate(boxes) if "pad" in b.name])
    assert np.isclose(np.abs(pads[:, 1]).min(), geo.opening(width) / 2)  # inner faces at the approach opening
    assert np.isclose(pads[:, 0].max(), depth) and np.isclose(pads[:, 0].min(), depth - geo.pad_length)
    assert np.isclose(np.abs(pads[:, 2]).max(), geo.finger_width / 2)
    assert np.isclose(local[:, 0].min(), depth - geo.flange_to_fingertips)  # the body reaches back to the flange
    # every box is closed and its triangles face outwards
    for b in range(len(boxes)):
        v, f = verts[8 * b: 8 * b + 8], faces[12 * b: 12 * b + 12] - 8 * b
        centre = v.mean(axis=0)
        normals = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        assert np.all(np.einsum("ij,ij->i", normals, v[f].mean(axis=1) - centre) > 0)


def test_rerank_follows_the_weights():
    g = make_grasps(np.zeros(3), 0.05, 0.02, 0.02, np.tile(np.eye(3), (3, 1, 1)), np.zeros((3, 3)))
    g[:, -1] = [10, 11, 12]  # object ids mark the rows
    sem, geom = np.array([0.9, 0.8, 0.1]), np.array([0.1, 0.5, 1.0])
    ranked = RankedGrasps(g, np.arange(3), 0.95 * sem + 0.05 * geom, sem, geom, np.ones(3, np.int64))
    grasps, score, order = rerank(ranked, RankingConfig(semantic_weight=0.95, geometric_weight=0.05))
    assert order.tolist() == [0, 1, 2] and np.allclose(grasps[:, 0], score)
    grasps, score, order = rerank(ranked, RankingConfig(semantic_weight=0.0, geometric_weight=1.0))
    assert order.tolist() == [2, 1, 0] and grasps[:, -1].tolist() == [12, 11, 10] and np.allclose(score, [1.0, 0.5, 0.1])
    grasps, score, order = rerank(ranked, RankingConfig(semantic_weight=0.5, geometric_weight=0.5))
    assert np.allclose(score, sorted(0.5 * sem + 0.5 * geom, reverse=True))


def test_cli_input_errors_exit_2(tmp_path, capsys):
    from grasping.scene import load_grasp_scene as load_scene

    with pytest.raises(ValueError, match="exactly one of --load-config"):
        load_scene(None, None)
    with pytest.raises(ValueError, match="exactly one of --load-config"):
        load_scene(tmp_path / "config.yml", tmp_path)
    assert main(GraspViewerCliArgs(), serve_forever=False) == 2
    assert main(GraspViewerCliArgs(scene_gt=tmp_path, query="mug"), serve_forever=False) == 2  # no part: before loading
    assert main(GraspViewerCliArgs(scene_gt=tmp_path / "missing"), serve_forever=False) == 2
    assert main(GraspViewerCliArgs(load_config=tmp_path / "config.yml"), serve_forever=False) == 2


ENTER_HARNESS = r"""
// A page as viser 0.2.7 lays it out: label -> Text -> Box -> Flex row holding the input; Run found by id.
const [expr, textId, buttonId] = JSON.parse(process.argv[1]);
const listeners = []; let clicks = 0;
function node(tag, parent) {
  const n = { tagName: tag, parentElement: parent, children: [],
    contains(x) { for (let m = x; m; m = m.parentElement) if (m === this) return true; return false; },
    querySelectorAll() { const out = []; const walk = (k) => k.children.forEach((c) => { if (c.tagName === "INPUT") out.push(c); walk(c); }); walk(this); return out; } };
  if (parent) parent.children.push(n);
  return n;
}
const body = node("BODY", null), row = node("DIV", body), label = node("LABEL", node("P", node("DIV", row)));
const input = node("INPUT", node("DIV", row)), other = node("INPUT", node("DIV", body));
globalThis.window = globalThis;
globalThis.document = { addEventListener: (type, fn, capture) => listeners.push([type, fn, capture]),
  querySelector: (sel) => (sel === `label[for="${textId}"]` ? label : null),
  getElementById: (id) => (id === buttonId ? { disabled: false, click: () => { clicks += 1; } } : null) };
globalThis.setTimeout = (fn, ms) => fn();
eval(expr); eval(expr);  // the markdown renders again: still one listener
const press = (key, target) => { let prevented = false;
  for (const [, fn] of listeners) fn({ key, target, isComposing: false, preventDefault: () => { prevented = true; } });
  return prevented; };
const out = { listeners: listeners.length, type: listeners[0] && listeners[0][0] };
press("a", input); out.afterKey = clicks;
press("Enter", other); out.afterOtherInput = clicks;
out.prevented = press("Enter", input); out.afterEnter = clicks;
console.log(JSON.stringify(out));
"""


def test_enter_in_the_query_box_presses_run():
    """The MDX expression's script, run by node against a stand-in of viser's page (the page's own MDX
    renderer is not available here): Enter in the query box clicks Run once; other keys and inputs do not."""
    import json
    import shutil
    import subprocess
    import types

    from grasping.grasp_viewer import enter_presses_button_mdx

    node = shutil.which("node")
    assert node, "node (Debian's nodejs) runs the page script in this test"
    text = types.SimpleNamespace(_impl=types.SimpleNamespace(id="text-7"))
    button = types.SimpleNamespace(_impl=types.SimpleNamespace(id="button-9"))
    mdx = enter_presses_button_mdx(text, button)
    assert mdx.startswith("{") and mdx.endswith("}")  # one MDX expression
    proc = subprocess.run([node, "-e", ENTER_HARNESS, json.dumps([mdx[1:-1], "text-7", "button-9"])],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == {"listeners": 1, "type": "keydown", "afterKey": 0, "afterOtherInput": 0,
                                       "prevented": True, "afterEnter": 1}


def test_status_text_cannot_break_the_markdown():
    """viser's markdown is MDX: an unescaped ``{`` (a JS expression) or ``<`` (JSX) fails to render, and the
    page keeps showing the previous status beside the new query."""
    from grasping.grasp_viewer import _escape_md

    shown = _escape_md("grasp 1: {'width': 0.1} <x> [r, g, b] *a_b* `c` ~d~ #e |f|")
    unescaped = [c for i, c in enumerate(shown) if c in "{}<>[]*_`~#|" and (i == 0 or shown[i - 1] != "\\")]
    assert unescaped == [], shown


# -- slow: the app served on 127.0.0.1 ----------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(predicate: Callable[[], Any], timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


class BrowserStandIn:
    """A websocket client that registers as a viser client and records every scene message it receives."""

    def __init__(self, ws) -> None:
        from viser import _messages

        self._messages = _messages
        self.ws = ws
        self.received: List[Dict[str, Any]] = []
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.send(_messages.ViewerCameraMessage((1.0, 0.0, 0.0, 0.0), (0.0, -0.5, 0.5), 1.0, 1.5, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)))

    def _read(self) -> None:
        try:
            for raw in self.ws:
                with self._lock:
                    self.received.extend(msgspec.msgpack.decode(raw))
        except Exception:  # closed
            pass

    def send(self, message) -> None:
        self.ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def set_gui(self, handle, value) -> None:
        """What the page sends when the user edits a GUI element (a button press is value True)."""
        self.send(self._messages.GuiUpdateMessage(handle._impl.id, {"value": value}))

    def messages(self, kind: str) -> List[Dict[str, Any]]:
        with self._lock:
            return [m for m in self.received if m["type"] == kind]



class Served(NamedTuple):
    app: Any
    browser: BrowserStandIn
    scene: Any
    summary: Any
    """What the Run button's "blue mug; handle" query returned."""
    capture: Path


@pytest.fixture(scope="module")
def served(tmp_path_factory) -> Served:
    """The app after "blue mug; handle" was typed into the query box and Run pressed, by the browser stand-in."""
    from websockets.sync.client import connect

    from grasping.grasp_query import GraspQueryConfig
    from grasping.ground_truth_scene import GroundTruthSceneConfig
    from grasping.scene_cloud import SceneCloudConfig
    from robot.sim.capture import SimCaptureConfig, run_sim_capture

    out = tmp_path_factory.mktemp("grasp_viewer") / "mugs"
    run_sim_capture(SimCaptureConfig(scene="mugs", output=out, width=96, height=54, num_frames=16, seed=0, progress=False))
    scene = GroundTruthSceneConfig().setup(out)
    config = GraspViewerConfig(port=_free_port(), grasp=GraspQueryConfig(cloud=SceneCloudConfig(resolution_scale=1.0)))
    app = config.setup(scene)
    try:
        with connect(f"ws://127.0.0.1:{app.port}", max_size=None) as ws:
            browser = BrowserStandIn(ws)
            _wait(lambda: app.server.get_clients(), 10, "the websocket client to register")
            browser.set_gui(app.gui_query, "blue mug; handle")
            _wait(lambda: app.gui_query.value == "blue mug; handle", 10, "the query text to arrive")
            browser.set_gui(app.gui_run, True)
            summary = _wait(lambda: app.last_summary, 120, "the query started by the Run button")
            yield Served(app, browser, scene, summary, out)
    finally:
        app.stop()


@pytest.mark.slow
def test_http_serves_the_page(served):
    app = served.app
    with urllib.request.urlopen(f"{app.url}/", timeout=10) as response:
        assert response.status == 200
        assert "text/html" in response.headers["Content-Type"]
        assert b"<html" in response.read().lower()


@pytest.mark.slow
def test_run_button_finds_the_blue_mug_handle(served):
    app, _, scene, summary, _ = served
    assert summary.ok, summary.status
    assert (summary.object_phrase, summary.part_phrase) == ("blue mug", "handle")
    assert summary.num_grasps == len(app.grasps) > 0 and summary.num_object_points > 0
    assert summary.best_score == pytest.approx(0.95 * summary.best_semantic + 0.05 * summary.best_geometric)
    assert f"{summary.num_grasps} grasps" in summary.status and app.gui_status.content.startswith(f"{summary.num_grasps} grasps")
    assert np.all(np.diff(app.grasps[:, 0]) <= 1e-12)  # best first
    top = scene.grasp_contents(app.grasps[:1])[0]
    assert top.dominant_object == scene.object_id_for_query("blue mug")
    assert top.dominant_part == "handle" and top.part_fraction["handle"] >= 0.5, top


@pytest.mark.slow
def test_scene_nodes_reach_the_browser(served):
    app, browser, _, summary, _ = served
    nodes = app.server.scene._handle_from_node_name
    shown = min(app.config.top_k, summary.num_grasps)
    assert app.grasp_node_names() == [f"{GRASP_NODE_PREFIX}{i:03d}" for i in range(shown)]
    assert {CLOUD_NODE, MASK_NODE, *app.grasp_node_names()} <= set(nodes)
    meshes = _wait(lambda: {m["name"]: m for m in browser.messages("MeshMessage")} if len(
        {m["name"] for m in browser.messages("MeshMessage")}) >= shown else None, 10, "the grasp meshes")
    assert set(app.grasp_node_names()) <= set(meshes)
    best = meshes[f"{GRASP_NODE_PREFIX}000"]
    assert best["color"] == int.from_bytes(bytes(_colormap(app.config.grasp_colormap, np.array([1.0]))[0]), "big")
    clouds = _wait(lambda: (lambda got: got if {CLOUD_NODE, MASK_NODE} <= set(got) else None)(
        {m["name"]: m for m in browser.messages("PointCloudMessage")}), 10, "the scene cloud and the object mask")
    mask_bytes = np.frombuffer(clouds[MASK_NODE]["points"], np.float32).reshape(-1, 3)
    assert len(mask_bytes) == summary.num_object_points
    assert not nodes[MASK_NODE].visible  # the mask toggle starts off
    browser.set_gui(app.gui_mask, True)
    _wait(lambda: nodes[MASK_NODE].visible, 10, "the object mask toggle")


@pytest.mark.slow
def test_weight_slider_reorders_grasps(served):
    app, browser = served.app, served.browser
    before = app.grasps
    ranked = app.result.ranked
    changed = []
    for weight, part in ((0.0, ranked.geometric), (1.0, ranked.semantic)):
        browser.set_gui(app.gui_weight, weight)
        _wait(lambda: app.semantic_weight == weight, 10, f"the weight slider at {weight}")
        after = app.grasps
        assert np.allclose(after[:, 0], np.sort(part)[::-1])  # ranked by that part alone
        assert app.last_summary.best_score == pytest.approx(part.max())
        assert sorted(map(tuple, after[:, 4:16])) == sorted(map(tuple, before[:, 4:16]))  # the same grasps
        changed.append(not np.allclose(after[:, 4:16], before[:, 4:16]))
    assert any(changed), "neither weight 0 nor weight 1 re-ordered the grasps"
    browser.set_gui(app.gui_weight, 0.95)
    _wait(lambda: app.semantic_weight == 0.95, 10, "the weight slider back at 0.95")
    assert np.allclose(app.grasps, before)


@pytest.mark.slow
def test_top_k_slider_adds_and_removes_meshes(served):
    app, browser, _, summary, _ = served
    shown = len(app.grasp_node_names())
    browser.set_gui(app.gui_top_k, 3)
    _wait(lambda: len(app.grasp_node_names()) == min(3, summary.num_grasps), 10, "K = 3")
    gone = {f"{GRASP_NODE_PREFIX}{i:03d}" for i in range(3, shown)}
    _wait(lambda: gone <= {m["name"] for m in browser.messages("RemoveSceneNodeMessage")}, 10, "the extra meshes' removal")
    browser.set_gui(app.gui_top_k, app.config.top_k)
    _wait(lambda: len(app.grasp_node_names()) == shown, 10, "K back to its default")


@pytest.mark.slow
def test_typing_replaces_the_last_status(served):
    """A new query typed into the box replaces the last query's status with what Enter will run (not shown
    beside it); typing the last query back brings its summary back."""
    app, browser = served.app, served.browser
    last = app.last_summary
    browser.set_gui(app.gui_query, "pink teacup; handle")
    _wait(lambda: app.gui_status.content == "press Enter or Run to query *pink teacup; handle*", 10, "the status to follow the box")
    assert last.status not in app.gui_status.content
    browser.set_gui(app.gui_query, last.query)
    _wait(lambda: app.gui_status.content == app._status_markdown(last), 10, "the last query's status back")


@pytest.mark.slow
def test_bad_queries_show_an_error_not_an_exception(served):
    app = served.app
    summary = app.run_query("mug")
    assert not summary.ok and "object; part" in summary.status
    assert app.gui_status.content.startswith("**error:**")
    assert len(app.grasps) == 0 and app.grasp_node_names() == [] and app.result is None
    summary = app.run_query("banana; peel")
    assert not summary.ok and "banana" in summary.status and app.gui_status.content.startswith("**error:**")
    assert not app.gui_run.disabled


@pytest.mark.slow
def test_server_stops_cleanly(served):
    app, scene = served.app, served.scene
    other = GraspViewerConfig(port=_free_port()).setup(scene, app.cloud)
    port = other.port
    with urllib.request.urlopen(f"{other.url}/", timeout=10) as response:
        assert response.status == 200
    other.stop()

    def refused() -> bool:  # viser 0.2.7 closes the listening socket on its event loop, a moment after stop()
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return False
        except OSError:
            return True

    _wait(refused, 10, f"port {port} to close")


@pytest.mark.slow
def test_cli_serves_and_runs_the_start_query(served):
    out = served.capture
    text = io.StringIO()
    args = GraspViewerCliArgs(scene_gt=out, query="blue mug; handle", viewer=GraspViewerConfig(port=_free_port(), grasp=served.app.config.grasp))
    assert main(args, console=Console(file=text, width=200), serve_forever=False) == 0
    log = text.getvalue()
    assert "serving" in log and "http://127.0.0.1:" in log and "grasps on 'blue mug'" in log, log
