"""The viewer's query box and DINO PCA output, and ``ns-viewer`` serving a trained model headless.

Fast tests: query parsing, the stable PCA, and the query elements on an untrained model with a fake
text encoder. Slow tests share one tiny model (12 frames of 96x54, 30 steps of 256 rays, language
from step 0; ~20 s): ``ns-viewer`` serves it on 127.0.0.1 and sends our query box to a websocket
client, then is stopped with every process it started; and one query runs through the button's
callback on the model loaded as ``ns-viewer`` loads it.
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

from lerftogo_method.viewer_query import QueryError, StableDinoPca, describe_outputs, parse_query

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
    assert describe_outputs(["blue mug", "handle"]) == "relevancy_0: blue mug | relevancy_1: handle"
    assert "cleared" in describe_outputs([])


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
    # The button submits the box's text through the same callback the test below drives.
    query.text.value = "blue mug; handle"
    query.button.cb_hook(query.button)
    assert model.positives == ["blue mug", "handle"] and model._positive_embeds.shape == (2, 16)
    assert query.status.value == "relevancy_0: blue mug | relevancy_1: handle"
    # A refused query leaves the current one and says why; an empty one clears it.
    assert query.submit("mug;; handle") == []
    assert model.positives == ["blue mug", "handle"] and query.status.value.startswith("error: ")
    assert query.submit("   ") == [] and model.positives == [] and model._positive_embeds is None


# -- slow: a tiny trained model -------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """config.yml of lerftogo-cpu (oracle features) trained 30 steps of 256 rays on 12 frames of 96x54."""
    from lerftogo_method.training import TrainingRequest, train
    from robot.sim.capture import SimCaptureConfig, run_sim_capture

    root = tmp_path_factory.mktemp("viewer")
    capture = root / "mugs"
    run_sim_capture(SimCaptureConfig(scene="mugs", output=capture, width=96, height=54, num_frames=12, seed=0, progress=False))
    return train(TrainingRequest(data=capture, output_dir=root / "outputs", max_steps=30, rays_per_batch=256,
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


@pytest.mark.slow
def test_query_callback_renders_relevancy_and_dino_pca(tiny_trained: Path):
    from nerfstudio.utils.eval_utils import eval_setup

    _, pipeline, _, _ = eval_setup(tiny_trained, test_mode="inference")  # as ns-viewer loads it
    model = pipeline.model
    model.eval()
    model.config.query_scales_m = (0.02, 0.1, 0.2)  # keeps the CPU render short
    assert model.viewer_query.submit("blue mug; handle") == ["blue mug", "handle"]
    cameras = pipeline.datamanager.train_dataset.cameras
    h, w = int(cameras.height[0]), int(cameras.width[0])
    outputs = model.get_outputs_for_camera(cameras[0:1])
    for key in ("relevancy_0", "relevancy_1"):
        assert outputs[key].shape == (h, w, 1)
        assert 0.0 <= float(outputs[key].min()) <= float(outputs[key].max()) <= 1.0
    assert set(model.chosen_scales) == {"blue mug", "handle"}
    assert set(model.chosen_scales.values()) <= set(model.config.query_scales_m)
    pca = outputs["dino_pca"]
    assert pca.shape == (h, w, 3) and float(pca.min()) >= 0.0 and float(pca.max()) <= 1.0
    # Stable across renders: the same DINO feature keeps its colour in another view.
    fitted = model.dino_pca._fit
    other = model.get_outputs_for_camera(cameras[1:2])
    assert model.dino_pca._fit is fitted
    assert torch.allclose(other["dino_pca"], model.dino_pca(other["dino"]))
