"""The viewer's query box and DINO PCA output, and ``ns-viewer`` serving a trained model headless.

Fast tests: query parsing, the stable PCA, the object region of a conditional part query, and the query
elements and inference renders of an untrained model with a fake text encoder. Slow tests share one tiny
model (12 frames of 96x54, 80 steps of 256 rays, language from step 0; ~25 s): ``ns-viewer`` serves it
on 127.0.0.1 and sends our query box to a websocket client, answers *Run query* with "running…" within
a second while a full-resolution frame is being rendered, and is stopped with every process it started;
one query runs through the button's callback on the model loaded as ``ns-viewer`` loads it. On the
session's trained Mugs model, the part relevancy of "blue mug; handle" is highest on the blue mug's handle.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import pytest
import torch

from lerftogo_method.viewer_query import QueryError, StableDinoPca, StatusLine, describe_outputs, object_region_in_view, parse_query

torch.set_num_threads(1)

QUERY_BOX_LABEL = "Query (object; part)"


# -- fast ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("text, phrases", [
    ("blue mug; handle", ["blue mug", "handle"]),
    ("  blue   mug ;handle  ", ["blue mug", "handle"]),
    ("mug", ["mug"]),
    ("", []),
    ("  \t ", []),
])
def test_parse_query(text, phrases):
    assert parse_query(text) == phrases


@pytest.mark.parametrize("text, message", [
    ("mug;", "empty phrase"), ("; handle", "empty phrase"), ("mug;; handle", "empty phrase"),
    ("a; b; c", "at most 2"),
])
def test_parse_query_refuses_bad_queries(text, message):
    with pytest.raises(QueryError, match=message):
        parse_query(text)


def test_describe_outputs():
    assert describe_outputs(["blue mug", "handle"]) == "relevancy_0: blue mug | relevancy_1: handle on blue mug"
    assert describe_outputs(["mug"]) == "relevancy_0: mug"
    assert "cleared" in describe_outputs([])


def test_object_region_is_the_best_object_not_every_look_alike():
    rel = torch.full((40, 60), 0.3)
    rel[5:15, 5:15] = 0.9  # the queried object
    rel[10:12, 15:18] = 0.8  # its handle, attached, a little less relevant at the object's scale
    rel[25:35, 40:50] = 0.85  # another object that resembles the phrase, elsewhere in the view
    valid = torch.ones(40, 60, dtype=torch.bool)
    region = object_region_in_view(rel, valid)
    expected = torch.zeros(40, 60, dtype=torch.bool)
    expected[5:15, 5:15] = True
    expected[10:12, 15:18] = True
    assert torch.equal(region, expected)
    assert not object_region_in_view(torch.full((4, 4), 0.45), torch.ones(4, 4, dtype=torch.bool)).any()  # nothing beats 0.5
    assert not object_region_in_view(rel, torch.zeros(40, 60, dtype=torch.bool)).any()
    # A look-alike right behind the object, touching it in the image: apart only in depth.
    rel2 = torch.full((40, 60), 0.3)
    rel2[5:15, 5:15] = 0.9
    rel2[5:15, 15:25] = 0.85
    v, u = torch.meshgrid(torch.arange(40.0), torch.arange(60.0), indexing="ij")
    depth = torch.full((40, 60), 0.6)
    depth[5:15, 5:15] = 0.4
    depth[5:15, 15:25] = 0.5
    rays = torch.stack([(u - 30) / 50, (v - 20) / 50, torch.ones_like(u)], dim=-1)
    points = rays / rays.norm(dim=-1, keepdim=True) * depth[..., None]
    alone = object_region_in_view(rel2, valid, points=points, origin=torch.zeros(3))
    assert bool(alone[5:15, 5:15].all()) and not alone[:, 15:].any()
    assert bool(object_region_in_view(rel2, valid)[5:15, 15:25].all())  # without depth they merge


def test_dino_pca_is_fitted_once_and_maps_into_unit_range():
    g = torch.Generator().manual_seed(0)
    base = torch.randn(3, 16, generator=g) * 4
    labels = torch.randint(0, 3, (20, 30), generator=g)
    first = base[labels] + 0.1 * torch.randn(20, 30, 16, generator=g)
    pca = StableDinoPca()
    rgb = pca(first)
    assert rgb.shape == (20, 30, 3) and rgb.min() >= 0 and rgb.max() <= 1
    assert rgb.reshape(-1, 3).std(dim=0).min() > 0.05  # the clusters get distinct colours
    # A different view reuses the projection: the same feature gets the same colour.
    second = torch.cat([first[:5], 3 * torch.randn(15, 30, 16, generator=g)])
    assert torch.equal(pca(second)[:5], rgb[:5])
    pca.reset()
    assert not pca.fitted
    assert not torch.equal(pca(second)[:5], rgb[:5])


def _untrained_model(clip_dim: Optional[int]):
    from nerfstudio.data.scene_box import SceneBox

    from lerftogo_method.language_field import LanguageFieldConfig
    from lerftogo_method.lerftogo_model import LerfTogoModelConfig

    metadata: Dict[str, object] = {"scene_units_per_metre": 1.0}
    if clip_dim:
        def encode(phrases: List[str]) -> torch.Tensor:
            return torch.nn.functional.normalize(torch.stack([
                torch.randn(clip_dim, generator=torch.Generator().manual_seed(sum(map(ord, p)))) for p in phrases]), dim=-1)

        metadata.update(clip_embed_dim=clip_dim, clip_text_encoder=encode)
    cfg = LerfTogoModelConfig(num_levels=4, max_res=64, log2_hashmap_size=12, large_heads=False,
                              language=LanguageFieldConfig(num_levels=4, max_res=64, log2_hashmap_size=12,
                                                           clip_hidden_dim=16, dino_hidden_dim=16))
    return cfg.setup(scene_box=SceneBox(aabb=torch.tensor([[-1.0, -1, -1], [1, 1, 1]])), num_train_data=2, metadata=metadata)


def _viewer_elements(model) -> List[Tuple[str, object]]:
    from nerfstudio.viewer.utils import parse_object
    from nerfstudio.viewer.viewer_elements import ViewerElement

    return parse_object(model, ViewerElement, "Custom Elements")  # what nerfstudio's viewer collects


# nerfstudio's parse_object reads every attribute, torchmetrics' deprecated ones included.
@pytest.mark.filterwarnings("ignore:This property will be removed in 2.0.0:DeprecationWarning")
def test_query_box_exists_only_with_a_language_field():
    geometry_only = _untrained_model(None)
    assert geometry_only.language_field is None and geometry_only.viewer_query is None
    assert _viewer_elements(geometry_only) == []

    model = _untrained_model(16)
    names = [e.name for _, e in _viewer_elements(model)]
    assert names == [QUERY_BOX_LABEL, "Run query", "Query status"]
    query = model.viewer_query
    assert isinstance(query.status, StatusLine)  # markdown: long lines wrap instead of being cut off
    # The button submits the box's text through the same callback the test below drives.
    query.text.value = "blue mug; handle"
    query.button.cb_hook(query.button)
    assert model.positives == ["blue mug", "handle"] and model._positive_embeds.shape == (2, 16)
    assert model._query.part_of_object  # the part is queried on the object
    assert query.status.value == "relevancy_0: blue mug | relevancy_1: handle on blue mug"
    # A refused query leaves the current one and says why; an empty one clears it.
    assert query.submit("mug;; handle") == []
    assert model.positives == ["blue mug", "handle"] and query.status.value.startswith("error: ")
    assert query.submit("   ") == [] and model.positives == [] and model._positive_embeds is None


def _camera(width: int = 24, height: int = 16):
    from nerfstudio.cameras.cameras import Cameras

    c2w = torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.5]])[None]
    return Cameras(camera_to_worlds=c2w, fx=20.0, fy=20.0, cx=width / 2, cy=height / 2, width=width, height=height)


def test_renders_compute_language_only_when_asked_and_only_where_asked():
    from lerftogo_method.lerftogo_model import RenderRequest

    model = _untrained_model(16)
    model.eval()
    camera = _camera()
    bundle = camera.generate_rays(camera_indices=0, keep_shape=True)
    calls = []
    encode = model.language_field.grid_features
    model.language_field.grid_features = lambda x: (calls.append(x.shape), encode(x))[1]
    with torch.no_grad():
        # What ns-export calls (forward on rays in eval mode) and a plain camera render: geometry only.
        assert set(model(bundle.flatten()[:50])) == {"rgb", "accumulation", "depth"}
        assert set(model.get_outputs_for_camera(camera)) == {"rgb", "accumulation", "depth"}
        assert calls == []
        mask = torch.zeros(16, 24, dtype=torch.bool)
        mask[4:8, 6:12] = True
        out = model.render_camera(bundle, RenderRequest(dino=True, dino_pca=True, phrases=("blue mug", "handle"),
                                                        per_scale=True, min_accumulation=0.0, ray_mask=mask))
    assert set(out) == {"rgb", "accumulation", "depth", "dino", "dino_pca", "relevancy_0", "relevancy_1",
                        "relevancy_scales_0", "relevancy_scales_1"}
    assert [tuple(s) for s in calls] == [(int(mask.sum()), model.config.query_samples_per_ray, 3)]  # the masked rays only, once
    assert out["dino"].shape == (16, 24, 128) and bool((out["dino"][~mask] == 0).all()) and bool((out["dino"][mask] != 0).any())
    assert bool((out["relevancy_0"][~mask] == 0).all())
    # The rendered relevancy is the per-scale one at the chosen scale.
    chosen = model.config.query_scales_m.index(model.chosen_scales["blue mug"])
    assert torch.allclose(out["relevancy_0"][..., 0], out["relevancy_scales_0"][..., chosen])
    # The viewer's default render: the query's relevancy (no raw DINO, no per-scale stack).
    model.set_positives(["blue mug", "handle"], part_of_object=True)
    with torch.no_grad():
        assert set(model.get_outputs_for_camera(camera)) == {"rgb", "accumulation", "depth", "relevancy_0", "relevancy_1"}
    # Eval images keep the trained sample counts; the viewer's frames take the inference ones.
    assert model.default_language_request().samples_per_ray is None
    model.viewer_query.text.gui_handle = object()  # what a viewer's install leaves
    request = model.default_language_request()
    assert request.samples_per_ray == model.config.viewer_samples_per_ray == (32, 16, 16) and request.dino_pca


def test_relevancy_read_off_the_folded_head_equals_rendering_the_embedding_first():
    """The model's relevancy (rays with weights, and points) is LERF's relevancy of the rendered (or the point's)
    unit embedding, for one phrase and for several at once: the folded last layer changes no value."""
    from lerftogo_method.language_field import render_clip_head
    from lerftogo_method.relevancy import relevancy

    torch.manual_seed(0)
    model = _untrained_model(48)  # wider than its 16-wide hidden layer: the readout works in 17 dimensions
    model.eval()
    lf = model.language_field
    assert lf.clip_readout(torch.randn(3, 48)).width == 17
    with torch.no_grad():
        lf.clip_net.layers[-1].bias.normal_()
        feats = lf.grid_features(torch.rand(300, 5, 3) * 2 - 1)
        weights = torch.rand(300, 5, 1)
        weights[3] = 0.0
        embeds, negatives = model._encode(["blue mug", "handle"]), model._negatives()
        index = torch.arange(0, 300, 7)
        for scale in (0.01, 0.3):
            scale_m = torch.full((300, 5, 1), scale)
            rendered = render_clip_head(weights, lf.clip_head(feats, scale_m))
            both = model._relevancy_fn(feats, weights, embeds)(scale, None)
            assert both.shape == (2, 300)
            for k in range(2):
                expected = relevancy(rendered, embeds[k], negatives)
                torch.testing.assert_close(both[k], expected, atol=1e-5, rtol=0)
                torch.testing.assert_close(model._relevancy_fn(feats, weights, embeds[k])(scale, index), expected[index],
                                           atol=1e-5, rtol=0)
            points = lf.clip(feats[:, 0], scale_m[:, 0])
            torch.testing.assert_close(model._relevancy_fn(feats[:, 0], None, embeds[1])(scale, None),
                                       relevancy(points, embeds[1], negatives), atol=1e-5, rtol=0)


def test_a_view_where_no_ray_hits_returns_the_same_keys_as_zeros():
    """An early model (or a view of empty space) hits nothing: callers still get every key they asked for."""
    from lerftogo_method.lerftogo_model import RenderRequest

    model = _untrained_model(16)
    model.eval()
    bundle = _camera().generate_rays(camera_indices=0, keep_shape=True)
    with torch.no_grad():
        out = model.render_camera(bundle, RenderRequest(phrases=("blue mug",), per_scale=True, min_accumulation=2.0))
    assert set(out) == {"rgb", "accumulation", "depth", "relevancy_0", "relevancy_scales_0"}
    assert out["relevancy_scales_0"].shape == (16, 24, len(model.config.query_scales_m))
    assert not bool(out["relevancy_scales_0"].any()) and not bool(out["relevancy_0"].any())


def test_per_ray_direction_encoding_changes_no_value():
    """Inference encodes each ray's view direction once; the render is the one of a per-sample encoding."""
    model = _untrained_model(None)
    model.eval()
    bundle = _camera().generate_rays(camera_indices=0, keep_shape=True)
    with torch.no_grad():
        fast = model.render_camera(bundle)
        inner = model.field.direction_encoding.inner
        calls = []
        hook = inner.register_forward_hook(lambda module, args, out: calls.append(args[0].shape[0]))
        model.render_camera(bundle)
        hook.remove()
        assert calls == [16 * 24]  # one direction per ray, not per sample
        model.field.direction_encoding = inner  # the plain per-sample encoding
        slow = model.render_camera(bundle)
    for key in ("rgb", "depth", "accumulation"):
        assert torch.allclose(fast[key], slow[key], atol=1e-6), key


# -- slow: a tiny trained model -------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """config.yml of lerftogo-cpu (oracle features) trained 80 steps of 256 rays on 12 frames of 96x54.

    Not fewer: inside the 2 m far plane the field starts empty, and at 30 steps no ray reaches the 0.05
    accumulation a relevancy render needs (max 0.017 measured; at 60 steps every ray does)."""
    from lerftogo_method.training import TrainingRequest, train
    from robot.sim.capture import SimCaptureConfig, run_sim_capture

    root = tmp_path_factory.mktemp("viewer")
    capture = root / "mugs"
    run_sim_capture(SimCaptureConfig(scene="mugs", output=capture, width=96, height=54, num_frames=12, seed=0, progress=False))
    return train(TrainingRequest(data=capture, output_dir=root / "outputs", max_steps=80, rays_per_batch=256,
                                 language_start=0, timestamp="run"))


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _proc_table() -> Dict[int, Tuple[int, str, str]]:
    """pid -> (ppid, state, start time) from /proc."""
    table = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # fields 3.. of proc(5): state, ppid, ..., starttime (22)
        table[int(entry)] = (int(fields[1]), fields[0], fields[19])
    return table


def _with_descendants(pid: int) -> List[Tuple[int, str]]:
    """(pid, start time) of ``pid`` and every process below it."""
    table = _proc_table()
    found, frontier = [], [pid]
    while frontier:
        p = frontier.pop()
        if p in table:
            found.append((p, table[p][2]))
            frontier.extend(c for c, (ppid, _, _) in table.items() if ppid == p)
    return found


def _alive(pid: int, start: str) -> bool:
    info = _proc_table().get(pid)
    return info is not None and info[2] == start and info[1] not in ("Z", "X")


def _stop(proc: subprocess.Popen, grace_s: float = 5.0) -> List[int]:
    """SIGTERM the viewer's process group, then SIGKILL (by PID) whatever of its tree is left; returns survivors."""
    tree = _with_descendants(proc.pid)
    try:
        os.killpg(proc.pid, signal.SIGTERM)  # its own session, started below
    except ProcessLookupError:
        pass
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        pass
    deadline = time.monotonic() + grace_s
    while time.monotonic() < deadline and any(_alive(*p) for p in tree):
        time.sleep(0.2)
    for pid, start in tree:
        if _alive(pid, start):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    proc.wait(timeout=10)
    time.sleep(0.5)
    return [pid for pid, start in tree if _alive(pid, start)]


def _wait_for_page(url: str, proc: subprocess.Popen, log: Path, timeout_s: float = 120.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"ns-viewer exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
        try:
            with urllib.request.urlopen(url, timeout=2) as response:
                if response.status == 200:
                    return response.read().decode("utf-8", "replace")
        except OSError:
            pass
        time.sleep(0.5)
    pytest.fail(f"ns-viewer did not serve {url} within {timeout_s:.0f} s:\n{log.read_text()[-3000:]}")


def _gui_labels_sent(url: str, labels: List[str], timeout_s: float = 20.0) -> List[str]:
    """Which of ``labels`` the viewer sends a fresh websocket client (viser replays its GUI state)."""
    from websockets.sync.client import connect

    seen: set = set()
    deadline = time.monotonic() + timeout_s
    with connect(url, open_timeout=timeout_s, max_size=None) as ws:
        while time.monotonic() < deadline and len(seen) < len(labels):
            try:
                message = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(message, bytes):
                seen.update(label for label in labels if label.encode() in message)
    return sorted(seen)


_ORPHANING_PARENT = """
import multiprocessing, signal, time

def child():
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # outlives its parent's SIGTERM, like a stuck worker
    time.sleep(120)

if __name__ == "__main__":
    multiprocessing.set_start_method("fork")
    worker = multiprocessing.Process(target=child)
    worker.start()
    print(worker.pid, flush=True)
    time.sleep(120)
"""


def test_stop_kills_children_that_outlive_their_parent():
    proc = subprocess.Popen([sys.executable, "-c", _ORPHANING_PARENT], stdout=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        child = int(proc.stdout.readline())
        deadline = time.monotonic() + 10
        while child not in dict(_with_descendants(proc.pid)) and time.monotonic() < deadline:
            time.sleep(0.05)
        start = dict(_with_descendants(proc.pid))[child]
    finally:
        survivors = _stop(proc, grace_s=0.5)
        proc.stdout.close()
    assert survivors == [] and not _alive(child, start)


@pytest.mark.slow
def test_ns_viewer_serves_the_model_and_its_query_box(tiny_trained: Path, tmp_path: Path):
    port = _free_port()
    log = tmp_path / "ns-viewer.log"
    command = [str(Path(sys.executable).parent / "ns-viewer"), "--load-config", str(tiny_trained),
               "--viewer.websocket-host", "127.0.0.1", "--viewer.websocket-port", str(port)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with log.open("wb") as out:
        proc = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    try:
        page = _wait_for_page(f"http://127.0.0.1:{port}/", proc, log)
        assert "<html" in page.lower()
        assert _gui_labels_sent(f"ws://127.0.0.1:{port}", [QUERY_BOX_LABEL, "Run query"]) == [QUERY_BOX_LABEL, "Run query"]
    finally:
        survivors = _stop(proc)
    assert survivors == [], f"ns-viewer left processes behind: {survivors}"


class _ViserClient:
    """A bare viser websocket client (msgpack dicts, one per message or in batches), enough to read the GUI it
    is sent, send a camera and press a button."""

    def __init__(self, url: str, timeout_s: float = 30.0) -> None:
        from websockets.sync.client import connect

        self.ws = connect(url, open_timeout=timeout_s, max_size=None)
        self.messages: List[dict] = []

    def close(self) -> None:
        self.ws.close()

    def send(self, message: dict) -> None:
        import msgspec

        self.ws.send(msgspec.msgpack.encode(message))

    def wait_for(self, predicate, timeout_s: float) -> Optional[dict]:
        """The first message (seen before or arriving within ``timeout_s``) that satisfies ``predicate``."""
        import msgspec

        for m in self.messages:
            if isinstance(m, dict) and predicate(m):
                return m
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                raw = self.ws.recv(timeout=max(0.05, deadline - time.monotonic()))
            except TimeoutError:
                break
            if not isinstance(raw, bytes):
                continue
            decoded = msgspec.msgpack.decode(raw)
            batch = list(decoded) if isinstance(decoded, (list, tuple)) else [decoded]  # protocol 1 sends batches
            self.messages.extend(batch)
            for m in batch:
                if isinstance(m, dict) and predicate(m):
                    return m
        return None


@pytest.mark.slow
def test_run_query_answers_within_a_second_while_a_frame_renders(tiny_trained: Path, tmp_path: Path):
    """nerfstudio runs element callbacks under the lock its render thread holds for a whole frame; pressing
    *Run query* during a full-resolution frame (minutes on a CPU) must still say "running" at once."""
    port = _free_port()
    log = tmp_path / "ns-viewer.log"
    command = [str(Path(sys.executable).parent / "ns-viewer"), "--load-config", str(tiny_trained),
               "--viewer.websocket-host", "127.0.0.1", "--viewer.websocket-port", str(port)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with log.open("wb") as out:
        proc = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    client = None
    try:
        _wait_for_page(f"http://127.0.0.1:{port}/", proc, log)
        client = _ViserClient(f"ws://127.0.0.1:{port}")
        button = client.wait_for(lambda m: m.get("type") == "GuiAddButtonMessage" and m.get("label") == "Run query", 30)
        text = client.wait_for(lambda m: m.get("type") == "GuiAddTextMessage" and m.get("label") == QUERY_BOX_LABEL, 30)
        status = client.wait_for(lambda m: m.get("type") == "GuiUpdateMessage"  # viser sends markdown as an update
                                 and "Query status" in str(m.get("updates", {}).get("markdown", "")), 30)
        assert button and text and status, f"query elements not sent: {(bool(button), bool(text), bool(status))}"
        client.send({"type": "ViewerCameraMessage", "wxyz": [0.0, 1.0, 0.0, 0.0], "position": [0.0, 0.0, 1.0], "fov": 1.0,
                     "aspect": 16 / 9, "look_at": [0.0, 0.0, 0.0], "up_direction": [0.0, 1.0, 0.0]})
        # The coarse frame arrives; the full-resolution one (Max res, hundreds of thousands of rays) starts.
        frame = client.wait_for(lambda m: m.get("type") == "BackgroundImageMessage", 120)
        assert frame is not None, "the viewer sent no frame"
        time.sleep(1.0)
        client.send({"type": "GuiUpdateMessage", "id": text["id"], "updates": {"value": "blue mug; handle"}})
        pressed = time.monotonic()
        client.send({"type": "GuiUpdateMessage", "id": button["id"], "updates": {"value": True}})

        def status_update(m: dict) -> bool:
            return m.get("type") == "GuiUpdateMessage" and m.get("id") == status["id"] and \
                "running" in str(m.get("updates", {}).get("markdown", ""))

        running = client.wait_for(status_update, 10)
        latency = time.monotonic() - pressed
        assert running is not None, "no 'running' status within 10 s of Run query"
        assert latency < 1.0, f"'running' took {latency:.2f} s"
    finally:
        if client is not None:
            client.close()
        survivors = _stop(proc)
    assert survivors == [], f"ns-viewer left processes behind: {survivors}"


@pytest.mark.slow
def test_query_callback_renders_relevancy_and_dino_pca(tiny_trained: Path):
    from nerfstudio.utils.eval_utils import eval_setup

    from lerftogo_method.lerftogo_model import RenderRequest

    _, pipeline, _, _ = eval_setup(tiny_trained, test_mode="inference")  # as ns-viewer loads it
    model = pipeline.model
    model.eval()
    model.config.query_scales_m = (0.02, 0.1, 0.2)  # keeps the CPU render short
    assert model.viewer_query.submit("blue mug; handle") == ["blue mug", "handle"]
    cameras = pipeline.datamanager.train_dataset.cameras
    h, w = int(cameras.height[0]), int(cameras.width[0])
    outputs = model.get_outputs_for_camera(cameras[0:1])
    assert set(outputs) == {"rgb", "accumulation", "depth", "relevancy_0", "relevancy_1"}  # the viewer's short list
    for key in ("relevancy_0", "relevancy_1"):
        assert outputs[key].shape == (h, w, 1)
        assert 0.0 <= float(outputs[key].min()) <= float(outputs[key].max()) <= 1.0
    assert set(model.chosen_scales) <= {"blue mug", "handle"} and "blue mug" in model.chosen_scales
    assert set(model.chosen_scales.values()) <= set(model.config.query_scales_m)

    def render(index: int):
        bundle = cameras[index: index + 1].generate_rays(camera_indices=0, keep_shape=True)
        return model.render_camera(bundle, RenderRequest(dino=True, dino_pca=True))

    first = render(0)
    pca = first["dino_pca"]
    assert pca.shape == (h, w, 3) and float(pca.min()) >= 0.0 and float(pca.max()) <= 1.0
    # Stable across renders: the same DINO feature keeps its colour in another view.
    fitted = model.dino_pca._fit
    other = render(1)
    assert model.dino_pca._fit is fitted
    assert torch.allclose(other["dino_pca"], model.dino_pca(other["dino"]))


@pytest.mark.slow
def test_part_relevancy_is_the_part_on_the_queried_object(trained_mugs):
    """ "blue mug; handle" in the viewer: relevancy_1 is higher on the blue mug's handle than on any other
    handle in view (the paper's conditional part query), where the handle phrase alone lights them all."""
    import json

    import numpy as np
    from PIL import Image
    from nerfstudio.utils.eval_utils import eval_setup

    from lerftogo_method.lerftogo_model import RenderRequest

    config_path, capture = trained_mugs
    _, pipeline, _, _ = eval_setup(config_path, test_mode="inference")
    model, dm = pipeline.model, pipeline.datamanager
    model.eval()
    manifest = json.loads((capture / "ground_truth" / "manifest.json").read_text())
    handle_of = {p["part_id"]: p["object_id"] for p in manifest["parts"] if "handle" in p["name"]}
    mugs_with_handles = sorted(set(handle_of.values()))
    assert "blue_mug" in mugs_with_handles and len(mugs_with_handles) > 1

    def handle_pixels(index: int) -> Dict[str, np.ndarray]:
        stem = Path(dm.train_dataparser_outputs.image_filenames[index]).stem
        part = np.asarray(Image.open(capture / "ground_truth" / "part" / f"{stem}.png")).astype(np.int64)
        return {o: np.isin(part, [p for p, oo in handle_of.items() if oo == o]) for o in mugs_with_handles}

    # The training view showing the most of the blue mug's handle together with another mug's handle.
    views = {i: handle_pixels(i) for i in range(len(dm.train_dataset))}
    index = max(views, key=lambda i: min(views[i]["blue_mug"].sum(), max(v.sum() for o, v in views[i].items() if o != "blue_mug")))
    pixels = views[index]
    assert pixels["blue_mug"].sum() >= 5 and max(v.sum() for o, v in pixels.items() if o != "blue_mug") >= 5
    assert model.viewer_query.submit("blue mug; handle") == ["blue mug", "handle"]
    camera = dm.train_dataset.cameras[index: index + 1]
    part = model.get_outputs_for_camera(camera)["relevancy_1"][..., 0].numpy()
    plain = model.render_camera(camera.generate_rays(camera_indices=0, keep_shape=True),
                                RenderRequest(phrases=("handle",)))["relevancy_0"][..., 0].numpy()
    on_blue = float(part[pixels["blue_mug"]].max())
    others = {o: float(part[m].max()) for o, m in pixels.items() if o != "blue_mug" and m.sum() >= 5}
    assert all(on_blue > v for v in others.values()), (on_blue, others)
    # Without the object the phrase finds the other handles as well: the conditioning is what separates them.
    assert max(float(plain[m].max()) for o, m in pixels.items() if o != "blue_mug" and m.sum() >= 5) > 0.5
