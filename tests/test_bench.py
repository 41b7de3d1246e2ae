"""``lerftogo-bench``: suite validation, the judging rule, and a smoke run (oracle field) with its resume."""

from __future__ import annotations

import io
import json
import re
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, Dict, Iterator

import numpy as np
import pytest
from rich.console import Console

from lerftogo_eval.suite import SuiteError, load_suite

MUG_QUERY = {"scene": "mugs", "object": "blue mug", "part": "handle", "expect_object": "blue_mug", "expect_part": "handle"}


def _write_suite(tmp_path: Path, scenes: Any, queries: Any) -> Path:
    path = tmp_path / "suite.json"
    path.write_text(json.dumps({"name": "t", "scenes": scenes, "queries": queries}))
    return path


# -- suites ---------------------------------------------------------------------------------------


def test_shipped_suites_load() -> None:
    paper = load_suite("paper")
    assert len(paper.scenes) == 13
    assert len(paper.queries) == 56 and not paper.skipped()
    assert all(q.task for q in paper.queries)
    turquoise = next(q for q in paper.queries if q.expect_object == "turquoise_mug")
    assert turquoise.object == "turquoise mug" and "turqouise" in turquoise.paper
    # paper wording mapped onto our part library's canonical names
    assert {q.expect_part for q in paper.queries if q.part == "bottle neck"} == {"neck"}
    smoke = load_suite("smoke")
    assert list(smoke.scenes) == ["mugs"] and len(smoke.runnable()) == 2


@pytest.mark.parametrize(
    "scenes, queries, message",
    [
        (["mugs"], [{**MUG_QUERY, "scene": "mug"}], "not among the suite's scenes"),
        (["no_such_scene"], [MUG_QUERY], "no scene 'no_such_scene'"),
        (["mugs"], [{k: v for k, v in MUG_QUERY.items() if k != "expect_part"}], "lacks 'expect_part'"),
        (["mugs"], [{**MUG_QUERY, "expect_object": "red_mug"}], "expects object 'red_mug'"),
        (["mugs"], [{**MUG_QUERY, "expect_part": "spout"}], "a mug does not have"),
        (["mugs"], [{**MUG_QUERY, "exepct_part": "handle"}], "unknown key 'exepct_part'"),
        (["mugs"], [{**MUG_QUERY, "object": ""}], "'object' must be a non-empty string"),
        (["mugs"], [], "non-empty list 'queries'"),
        (["mugs"], [{**MUG_QUERY, "reason": "not in our scenes"}], "scene 'mugs' has no runnable query"),
    ],
)
def test_suite_loader_rejects_bad_suites(tmp_path: Path, scenes: Any, queries: Any, message: str) -> None:
    with pytest.raises(SuiteError, match=re.escape(message)) as info:
        load_suite(str(_write_suite(tmp_path, scenes, queries)))
    assert "\n" not in str(info.value)


def test_suite_loader_keeps_skipped_queries_and_aliases(tmp_path: Path) -> None:
    queries = [{**MUG_QUERY, "expect_part": "handle"},
               {"scene": "mugs", "object": "red mug", "part": "rim", "reason": "no red mug in our scene"}]
    suite = load_suite(str(_write_suite(tmp_path, ["mugs"], queries)))
    assert len(suite.runnable()) == 1 and suite.skipped()[0].reason == "no red mug in our scene"
    flowers = load_suite(str(_write_suite(tmp_path, ["flowers"], [
        {"scene": "flowers", "object": "rose", "part": "plant stem", "expect_object": "rose", "expect_part": "plant stem"}])))
    assert flowers.queries[0].expect_part == "stem"  # alias -> canonical


def test_bad_cli_input_exits_2_with_one_sentence(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from lerftogo_eval.bench import BenchConfig, main

    monkeypatch.delenv("OPENAI_BASE_URL", raising=False)
    for kwargs, message in [({"suite": "no_such_suite"}, "no suite 'no_such_suite'"),
                            ({"suite": "smoke", "ablations": "no-mask"}, "unknown ablation 'no-mask'"),
                            ({"suite": "smoke", "scenes": "tools"}, "has no scene 'tools'"),
                            ({"suite": "smoke", "llm_base_url": "localhost:1234"}, "must be an http(s) URL"),
                            ({"suite": "smoke", "planner": "gpd"}, "--planner must be one of antipodal, contact-graspnet")]:
        out = io.StringIO()
        rc = main(BenchConfig(output=tmp_path / "run", field="oracle", **kwargs), Console(file=out, width=400))
        assert rc == 2
        text = out.getvalue().strip()
        assert message in text and len(text.splitlines()) == 1
    assert not (tmp_path / "run").exists()


# -- judging --------------------------------------------------------------------------------------


def test_judging_rule_on_hand_built_grasps(mugs_capture: Path) -> None:
    from lerftogo_eval.judging import judge_grasps
    from grasping.ground_truth_scene import GroundTruthSceneConfig
    from robot.motion_planning import make_grasp_row

    gt = GroundTruthSceneConfig().setup(mugs_capture)

    def samples(object_id: str, part: str) -> np.ndarray:
        ks = [k for k in range(gt.labels.num_labels) if gt.labels.object_ids[k] == object_id and gt.labels.part_names[k] == part]
        return gt.surface_points[np.isin(gt.surface_labels, ks)]

    body, handle = samples("blue_mug", "body"), samples("blue_mug", "handle")
    axis = body[:, :2].mean(axis=0)
    radial = np.linalg.norm(handle[:, :2] - axis, axis=1)
    tip = handle[np.argmax(radial)]  # the handle's outermost point, a few cm from the body
    out = np.append(tip[:2] - axis, 0.0)
    out /= np.linalg.norm(out)
    down = np.array([0.0, 0.0, -1.0])
    # a small top-down pinch at the handle's tip, jaws closing along the handle's outward direction
    on_handle = make_grasp_row(tip + np.array([0, 0, 0.005]), down, out, width=0.02, height=0.02, depth=0.015)
    # the same pinch on the far side of the rim: the mug's body
    rim_point = body[np.argmin((body[:, :2] - axis) @ out[:2])]
    rim = body[np.linalg.norm(body[:, :2] - rim_point[:2], axis=1) < 0.01]
    rim_top = rim[np.argmax(rim[:, 2])]
    on_body = make_grasp_row(rim_top + np.array([0, 0, 0.005]), down, out, width=0.02, height=0.02, depth=0.015)
    in_air = make_grasp_row(np.array([0.3, -0.25, 0.2]), down, out, width=0.02, height=0.02, depth=0.015)

    handle_j, body_j, air_j = judge_grasps(gt, np.stack([on_handle, on_body, in_air]), "blue_mug", "handle")
    assert handle_j.correct_object and handle_j.correct_part and handle_j.part_share >= 0.5
    assert body_j.correct_object and not body_j.correct_part and body_j.dominant_part == "body"
    assert air_j.num_points == 0 and air_j.correct_object is False and air_j.correct_part is False
    # the expected object decides "correct object"; an alias names the same part
    (other,) = judge_grasps(gt, on_handle[None], "white_mug", "handle")
    assert other.correct_object is False and other.correct_part is False
    (unjudged,) = judge_grasps(gt, on_handle[None], None, None)
    assert unjudged.correct_object is None and unjudged.dominant_object == "blue_mug"


# -- a smoke run ----------------------------------------------------------------------------------


@pytest.fixture
def fake_llm() -> Iterator[str]:
    """An OpenAI-compatible endpoint that answers 'grab the <object>' with (<object>, handle)."""

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args: Any) -> None:
            pass

        def do_POST(self) -> None:  # noqa: N802
            body = json.loads(self.rfile.read(int(self.headers.get("Content-Length", 0))))
            prompt = body["messages"][-1]["content"]
            task = re.findall(r"Q: How can I safely (.+)\?", prompt)[-1]
            obj = task.replace("grab the ", "")
            data = json.dumps({"choices": [{"index": 0, "finish_reason": "stop", "message": {
                "role": "assistant", "content": f"grasp\nSequence: 1. {obj} 2. handle"}}]}).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}/v1"
    server.shutdown()
    server.server_close()
    thread.join(timeout=5)


def _check_percentages(summary: Dict[str, Any], queries: list) -> None:
    for variant, s in summary.items():
        if "skipped" in s:
            continue
        groups = {"overall": [q for q in queries if q["variant"] == variant]}
        groups.update({scene: [q for q in groups["overall"] if q["scene"] == scene] for scene in s["per_scene"]})
        for name, recs in groups.items():
            stats = s["overall"] if name == "overall" else s["per_scene"][name]
            assert stats["queries"] == len(recs)
            for metric, key in (("correct_object", "correct_object"), ("correct_part", "correct_part"), ("lifted", "success")):
                expected = round(100.0 * sum(r[key] is True for r in recs) / len(recs), 1)
                assert stats["percent"][metric] == expected, (variant, name, metric)


@pytest.mark.slow
def test_bench_smoke_oracle_report_and_resume(tmp_path: Path, fake_llm: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The smoke suite on the ground-truth scene (< 1 min here), then a rerun that resumes."""
    import torch

    from lerftogo_eval.bench import BenchConfig, main

    torch.set_num_threads(1)
    monkeypatch.delenv("OPENAI_BASE_URL", raising=False)
    out = tmp_path / "run"
    config = BenchConfig(suite="smoke", output=out, field="oracle", llm_base_url=fake_llm, progress=False)
    log = io.StringIO()
    t = time.perf_counter()
    assert main(config, Console(file=log, width=200)) == 0
    first = time.perf_counter() - t

    report = json.loads((out / "report.json").read_text())
    h = report["header"]
    for key in ("suite", "field", "profile", "feature_source", "feature_note", "feature_extractors", "package_versions",
                "date", "variants", "capture", "resumed_scenes", "num_queries", "num_skipped_queries"):
        assert key in h, key
    assert h["suite"] == "smoke" and h["field"] == "oracle" and h["profile"] is None
    assert h["feature_source"] and all("oracle" in s for s in h["feature_source"])
    assert h["uses_clip"] is False and "not CLIP" in h["feature_note"]
    assert {"torch", "nerfstudio", "mujoco"} <= set(h["package_versions"]) and h["resumed_scenes"] == []

    queries = report["queries"]
    assert sorted(q["variant"] for q in queries) == ["lerftogo", "lerftogo", "llm-part", "llm-part"]
    for q in queries:
        assert isinstance(q["correct_object"], bool) and isinstance(q["correct_part"], bool)
        assert isinstance(q["success"], bool) and q["lifted"] in (True, False, None)
        assert not (q["correct_part"] and not q["correct_object"])
        assert not q["success"] or (q["lifted"] and q["correct_part"])
        if q["error"] is None:
            assert q["timings"]["object_extraction_s"] > 0 and q["timings"]["total_s"] > 0
            assert set(q["scores"]["selected"]) >= {"score", "semantic", "geometric"}
    llm = [q for q in queries if q["variant"] == "llm-part"]
    assert {q["llm"]["object"] for q in llm} == {"blue mug", "white mug"} and all(q["part"] == "handle" for q in llm)
    _check_percentages(report["summary"], queries)

    figure = out / report["scenes"]["mugs"]["figure"]
    from PIL import Image

    with Image.open(figure) as img:
        assert img.format == "PNG" and img.width > 300
    md = (out / "report.md").read_text()
    assert "96 %" in md and "not CLIP" in md and "figures/mugs.png" in md

    result = out / "scenes" / "mugs" / "result.json"
    stamp = result.stat().st_mtime_ns
    log = io.StringIO()
    t = time.perf_counter()
    assert main(config, Console(file=log, width=200)) == 0
    second = time.perf_counter() - t
    again = json.loads((out / "report.json").read_text())
    assert again["header"]["resumed_scenes"] == ["mugs"] and again["scenes"]["mugs"]["resumed"]
    assert "finished in an earlier run, skipped" in log.getvalue()
    assert result.stat().st_mtime_ns == stamp
    assert second < 0.25 * first
    assert again["queries"] == queries


# -- the demo's input (its training path is exercised by the trained-model tests) ------------------


def test_demo_maps_its_query_to_the_scene_and_rejects_bad_input(tmp_path: Path) -> None:
    from lerftogo_eval.demo import DemoConfig, _expectation, main
    from robot.sim.scene import load_scene

    mugs = load_scene("mugs")
    assert _expectation(mugs, "blue mug", "handle") == ("blue_mug", "handle")
    assert _expectation(mugs, "Pink Teacup", "handle") == ("pink_teacup", "handle")
    assert _expectation(mugs, "mug", "handle") == (None, None)  # four mugs: ambiguous, not judged
    assert _expectation(mugs, "blue mug", "rim") == ("blue_mug", None)
    flowers = load_scene("flowers")
    assert _expectation(flowers, "rose", "plant stem") == ("rose", "stem")
    for kwargs, message in [({"query": "blue mug handle"}, "has no part"), ({"scene": "no_such_scene"}, "no scene")]:
        out = io.StringIO()
        assert main(DemoConfig(output=tmp_path / "demo", **kwargs), Console(file=out, width=400)) == 2
        assert message in out.getvalue() and len(out.getvalue().strip().splitlines()) == 1
    assert not (tmp_path / "demo").exists()


def test_a_scene_with_an_empty_cloud_fails_its_queries_and_the_suite_goes_on(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A collapsed training leaves no point in the workspace: that scene's queries fail at `coverage`, with the
    reason, and the report is still written (the bench used to stop with a traceback)."""
    import lerftogo_eval.runner as runner
    from grasping.scene_cloud import EmptySceneCloudError
    from lerftogo_eval.bench import BenchConfig, main

    def empty(*args, **kwargs):
        raise EmptySceneCloudError("scene 'mugs': no points inside the workspace box (a collapsed training)")

    monkeypatch.setattr(runner, "load_or_build_scene_cloud", empty)
    monkeypatch.delenv("OPENAI_BASE_URL", raising=False)
    out = tmp_path / "run"
    log = io.StringIO()
    assert main(BenchConfig(suite="smoke", output=out, field="oracle", llm=False, progress=False), Console(file=log, width=300)) == 0
    report = json.loads((out / "report.json").read_text())
    queries = report["queries"]
    assert len(queries) == 2
    for q in queries:
        assert q["error"].startswith("EmptySceneCloudError: scene 'mugs': no points") and q["success"] is False
        assert q["funnel"]["stage"] == "coverage" and "collapsed training" in q["funnel"]["detail"]
    assert report["scenes"]["mugs"]["num_cloud_points"] == 0
    assert "EmptySceneCloudError" in log.getvalue()


def test_demo_summary_reports_a_query_that_found_no_object(tmp_path: Path) -> None:
    """A failed query has no judged grasp: the summary says what went wrong instead of raising (a demo run whose
    trained model put 'blue mug' on the white mug ended in a KeyError)."""
    from lerftogo_eval.demo import MAIN_VARIANT, _summary

    error = "ObjectNotFoundError: 'blue mug' is not in 'capture': the scene's 'white mug' fits better"
    report = {
        "header": {"scenes": ["mugs"], "feature_note": "oracle", "feasibility_points": "scene cloud"},
        "scenes": {"mugs": {"timings": {"training_s": 150.0}, "model_config": "config.yml", "reused_model": False}},
        "queries": [{"variant": MAIN_VARIANT, "object": "blue mug", "part": "handle", "correct_object": False,
                     "correct_part": False, "lifted": None, "error": error, "timings": {"total_s": 20.0}}],
    }
    out = io.StringIO()
    _summary(report, tmp_path, 200.0, Console(file=out, width=400))
    text = out.getvalue()
    assert error in text and "correct object no, correct part no (no grasp to judge)" in text


def test_a_training_seed_trains_another_model_and_keys_its_results(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``--training-seed`` reaches the trainer (nerfstudio's ``machine.seed``) and the result key: a scene's stored
    result or model is never reused for another draw, and the default is the trainer's own seed."""
    import lerftogo_method.training as training
    from lerftogo_eval.assets import scene_key, train_scene
    from lerftogo_eval.plan import BenchConfig, make_plan

    suite = load_suite("smoke")
    scene = next(iter(suite.scenes))
    plans = {s: make_plan(BenchConfig(suite="smoke", output=tmp_path / f"run{s}", field="nerf", training_seed=s), suite)
             for s in (None, 42, 7)}
    keys = {s: scene_key(p, scene)["training_config_sha256"] for s, p in plans.items()}
    assert keys[None] == keys[42] != keys[7]
    seen = []

    def fake_train(request):
        seen.append(request.seed)
        config = Path(request.output_dir) / "config.yml"
        config.parent.mkdir(parents=True, exist_ok=True)
        config.write_text("x")
        return config

    monkeypatch.setattr(training, "train", fake_train)
    monkeypatch.setattr(training, "find_checkpoint", lambda path: path)
    for s in (7, 7, 8):
        scene_dir = tmp_path / "scene"
        scene_dir.mkdir(exist_ok=True)
        plan = make_plan(BenchConfig(suite="smoke", output=tmp_path / "run", field="nerf", training_seed=s), suite)
        train_scene(plan, scene, scene_dir, tmp_path / "capture", lambda msg: None)
    assert seen == [7, 8]  # the second run with seed 7 reused the model; seed 8 trained anew
