"""LLM planner: the paper's prompt, tolerant-but-strict parsing, voting, and a real HTTP client.

The endpoint tests run against a small fake OpenAI-compatible server on 127.0.0.1 (a free port), which
answers from a script and records every request it gets. Nothing leaves the machine.
"""

from __future__ import annotations

import json
import re
import socket
import threading
import time
from collections import deque
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, Deque, Dict, List

import pytest

from grasping.task_planner import (
    DEFAULT_BASE_URL,
    DEFAULT_MODEL,
    PROMPT_TEMPLATE,
    ChatCompletionsClient,
    LLMEndpointError,
    LLMPlanner,
    LLMPlannerConfig,
    NoValidAnswerError,
    TiedVoteError,
    aggregate,
    build_prompt,
    normalize_action,
    parse_answer,
    vote,
)
from grasping.task_planner.cli import TaskCliArgs, main, split_objects

# The paper sits in the team's shared folder beside the repository (../shared/paper/), wherever it is checked out.
PAPER = Path(__file__).resolve().parents[1].parent / "shared" / "paper" / "000_ebdcd62ad832b7b6.txt"
OBJECTS = ["wine", "saucepan", "corkscrew"]
TASK = "uncork the wine"


# --------------------------------------------------------------------------------------------- fake server


class FakeLLM:
    """Script of steps, one per request:

    - ``"text"``: HTTP 200 with a chat completion whose content is the text;
    - ``("status", code, message)``: that HTTP status with an OpenAI-style error body;
    - ``("sleep", seconds, text)``: wait, then answer the text (the client has usually given up);
    - ``("raw", bytes)``: HTTP 200 with that body;
    - ``("trickle", seconds, text)``: the status line and headers at once, then the answer's body one byte
      every ``seconds`` (each read returns in time, the whole answer takes long);
    - ``("trickle_headers", seconds)``: the status line and headers one byte every ``seconds``.
    An exhausted script answers HTTP 418, which the client does not retry.
    """

    def __init__(self) -> None:
        self.script: Deque[Any] = deque()
        self.requests: List[Dict[str, Any]] = []
        self.stop = threading.Event()
        fake = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args: Any) -> None:  # keep pytest output clean
                pass

            def do_POST(self) -> None:  # noqa: N802
                body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
                fake.requests.append({"path": self.path, "headers": dict(self.headers), "json": json.loads(body)})
                step = fake.script.popleft() if fake.script else ("status", 418, "fake script exhausted")
                try:
                    if isinstance(step, str):
                        self._send(200, {"id": "x", "object": "chat.completion",
                                         "choices": [{"index": 0, "message": {"role": "assistant", "content": step},
                                                      "finish_reason": "stop"}]})
                    elif step[0] == "status":
                        self._send(step[1], {"error": {"message": step[2], "type": "fake"}})
                    elif step[0] == "sleep":
                        fake.stop.wait(step[1])
                        self._send(200, {"choices": [{"message": {"role": "assistant", "content": step[2]}}]})
                    elif step[0] == "raw":
                        self._send_bytes(200, step[1], "text/html")
                    elif step[0] == "trickle":
                        data = json.dumps({"choices": [{"message": {"role": "assistant", "content": step[2]}}]}).encode()
                        self.send_response(200)
                        self.send_header("Content-Type", "application/json")
                        self.send_header("Content-Length", str(len(data)))
                        self.end_headers()
                        for i in range(len(data)):
                            if fake.stop.wait(step[1]):
                                return
                            self.wfile.write(data[i:i + 1])
                    elif step[0] == "trickle_headers":
                        head = b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nX-Padding: " + b"x" * 2000 + b"\r\n"
                        for i in range(len(head)):
                            if fake.stop.wait(step[1]):
                                return
                            self.wfile.write(head[i:i + 1])
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client timed out and went away

            def _send(self, code: int, obj: Any) -> None:
                self._send_bytes(code, json.dumps(obj).encode(), "application/json")

            def _send_bytes(self, code: int, data: bytes, ctype: str) -> None:
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.base_url = f"http://127.0.0.1:{self.server.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self.thread.start()

    def push(self, *steps: Any) -> "FakeLLM":
        self.script.extend(steps)
        return self

    def close(self) -> None:
        self.stop.set()
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(timeout=5)


@pytest.fixture
def fake() -> FakeLLM:
    server = FakeLLM()
    yield server
    server.close()


def closed_port_url() -> str:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    return f"http://127.0.0.1:{port}/v1"  # nothing listens there any more: connection refused


def planner(base_url: str, **overrides: Any) -> LLMPlanner:
    settings = dict(base_url=base_url, model="fake-model", api_key="sk-test", num_samples=7, timeout_s=0.3,
                    max_retries=2, retry_backoff_s=0.01)
    settings.update(overrides)
    return LLMPlannerConfig(**settings).setup()


def one_sentence(text: str) -> str:
    return " ".join(text.split())


# --------------------------------------------------------------------------------------------- prompt


def test_prompt_substitutes_object_list_and_task():
    prompt = build_prompt(TASK, OBJECTS)
    assert "{OBJECT_LIST}" not in prompt and "{TASK}" not in prompt
    assert prompt.endswith("Object list: ['wine', 'saucepan', 'corkscrew']\nQ: How can I safely uncork the wine?\nBasic action: ")
    assert prompt.startswith("Answer the question as if you are a robot with a parallel jaw gripper that has\n")
    assert "Sequence: 1. black pan 2. handle\n\nObject list: ['mechanical keyboard'" in prompt
    assert "Place: cabinet\n\nObject list: ['wine'" in prompt
    assert prompt.count("Object list:") == 12 and "\\" not in prompt
    # A question mark typed with the task is not doubled; braces are not substituted a second time.
    assert build_prompt("uncork the wine? ", OBJECTS) == prompt
    assert "How can I safely move the {OBJECT_LIST}?" in build_prompt("move the {OBJECT_LIST}", [" pot "])
    assert "Object list: ['pot']" in build_prompt("move the {OBJECT_LIST}", [" pot "])


def test_prompt_template_is_the_papers_verbatim_block():
    assert PAPER.is_file(), f"the paper's source is expected at {PAPER} (shared/ beside the repository)"
    src = PAPER.read_text()
    start = src.index(r"\subsection{LLM Interface}")
    block = src[src.index(r"\begin{verbatim}", start) + len(r"\begin{verbatim}"):src.index(r"\end{verbatim}", start)]
    lines = []
    for line in block.strip("\n").split("\n"):
        line = line.strip()
        lines.append(line[:-1].rstrip() if line.endswith("\\") else line)  # LaTeX continuation -> newline
    rendered = "\n".join(lines)
    assert rendered.endswith('Basic action: "')
    assert rendered[:-1] == PROMPT_TEMPLATE  # the closing quote of the original string is not prompt text


@pytest.mark.parametrize("task, objects, message", [
    ("  ", OBJECTS, "task is empty"),
    (TASK, [], "object list is empty"),
    (TASK, ["wine", " "], "empty name"),
])
def test_prompt_rejects_bad_input(task, objects, message):
    with pytest.raises(ValueError, match=message):
        build_prompt(task, objects)
    with pytest.raises(TypeError, match="not one string"):
        build_prompt(TASK, "wine, corkscrew")


# --------------------------------------------------------------------------------------------- parsing


@pytest.mark.parametrize("raw, expected", [
    ("grasp\nSequence: 1. wine 2. cork", ("grasp", "wine", "cork", None)),
    ("Basic action: grasp\nSequence: 1. wine 2. cork", ("grasp", "wine", "cork", None)),
    ("Basic Action:grasp\nSequence:1.wine 2.cork", ("grasp", "wine", "cork", None)),
    ("  BASIC   ACTION :  Grasp \n\n  Sequence :  1.  Wine   2.  Cork. ", ("grasp", "wine", "cork", None)),
    ("grasp.\nSequence: 1. 'wine' 2. \"cork\".", ("grasp", "wine", "cork", None)),
    ("grasp\r\nSequence: 1) WINE 2) the cork", ("grasp", "wine", "the cork", None)),
    ("grasp\n1. wine 2. cork", ("grasp", "wine", "cork", None)),
    ("twist\nSequence: 1. black  pan 2. handle", ("twist", "black pan", "handle", None)),
    ("pick and place\nSequence: 1. red cup 2. rim\nPlace: blue cup", ("pick & place", "red cup", "rim", "blue cup")),
    ("Pick&Place\nSequence: 1. red cup 2. rim\nplace:Blue Cup.", ("pick & place", "red cup", "rim", "blue cup")),
    ("pick & place\nSequence: 1. red cup 2. rim\nPlace: Cabinet", ("pick & place", "red cup", "rim", "cabinet")),
    ("pour\nSequence: 1. wine 2. neck\n\nObject list: ['a']\nQ: How can I ...", ("pour", "wine", "neck", None)),
])
def test_parse_accepts_format_variations(raw, expected):
    objects = ["wine", "saucepan", "Black Pan", "red cup", "Blue Cup"]
    answer = parse_answer(raw, objects)
    assert answer.valid, answer.error
    canon = {"black pan": "Black Pan", "blue cup": "Blue Cup"}
    action, obj, part, place = expected
    assert (answer.action, answer.object, answer.part, answer.place) == (
        action, canon.get(obj, obj), part, canon.get(place, place) if place else None)
    assert answer.raw == raw


def test_parse_ignores_place_after_other_actions_with_a_note():
    answer = parse_answer("grasp\nSequence: 1. wine 2. cork\nPlace: saucepan", OBJECTS)
    assert answer.valid and answer.place is None and "only meaningful for pick & place" in answer.notes[0]


@pytest.mark.parametrize("raw, reason", [
    ("", "empty answer"),
    ("   \n  ", "empty answer"),
    ("grasp\nSequence: 1. beer 2. cap", "object 'beer' is not in the object list"),
    ("grasp\nSequence: 1. wine bottle 2. cork", "object 'wine bottle' is not in the object list"),
    ("open\nSequence: 1. wine 2. cork", "action 'open' is not one of grasp, press, twist, pick & place, pour"),
    ("grasp", "no 'Sequence: 1. <object> 2. <part>' line"),
    ("grasp\nthe wine by its cork", "second line 'the wine by its cork' is not 'Sequence: 1. <object> 2. <part>'"),
    ("Sequence: 1. wine 2. cork", "no action line"),
    ("Object list: ['wine']\nQ: How?", "starts with \"Object list: ['wine']\" instead of an action"),
    ("pick & place\nSequence: 1. wine 2. neck", "pick & place answer has no 'Place:' line"),
    ("pick & place\nSequence: 1. wine 2. neck\nPlace: ''", "names no target"),
    ("grasp\nSequence: 1. wine 2. cork\nI would grasp the cork firmly.", "unexpected line 'I would grasp"),
    ("grasp\nSequence: 1. wine 2. ''", "names no object part"),
])
def test_parse_reports_why_an_answer_is_invalid(raw, reason):
    answer = parse_answer(raw, OBJECTS)
    assert not answer.valid
    assert reason in answer.error


@pytest.mark.parametrize("text", ["pick & place", "pick and place", "Pick&Place", "pick-and-place", "pick  place",
                                  " 'pick & place'. "])
def test_pick_and_place_spellings_are_normalised(text):
    assert normalize_action(text) == "pick & place"


# --------------------------------------------------------------------------------------------- voting


def test_vote_majority_and_deterministic_ties():
    v = vote(["a", "b", "a", "a"], num_samples=7)
    assert v.winner == "a" and v.count == 3 and not v.has_majority and not v.is_tie
    assert vote(["a"] * 4, num_samples=7).has_majority
    tie = vote(["b", "a", "a", "b", "c"], num_samples=5)
    assert tie.is_tie and tie.tied == ("b", "a")  # in order of first appearance
    assert vote(["a", "b", "a", "b", "c"], num_samples=5).winner == "a"
    empty = vote([], num_samples=7)
    assert empty.winner is None and empty.count == 0


def test_aggregate_counts_votes_and_reports_invalid():
    raws = ["grasp\nSequence: 1. wine 2. cork"] * 4 + [
        "Basic Action: GRASP\nSequence: 1. Wine 2. Cork.",
        "twist\nSequence: 1. corkscrew 2. handle",
        "grasp\nSequence: 1. bottle 2. cork",
    ]
    plan = aggregate(TASK, OBJECTS, raws, prompt="p")
    assert (plan.action, plan.object, plan.part, plan.place) == ("grasp", "wine", "cork", None)
    assert plan.query == "wine; cork"
    assert plan.votes["object_part"] == {("wine", "cork"): 5, ("corkscrew", "handle"): 1}
    assert plan.votes["action"] == {"grasp": 5, "twist": 1}
    assert plan.invalid == [(raws[-1], "object 'bottle' is not in the object list")]
    assert plan.has_majority and plan.num_valid == 6 and plan.num_samples == 7


def test_aggregate_without_a_valid_answer_raises_with_the_reasons():
    with pytest.raises(NoValidAnswerError, match=r"None of the 3 LLM answers was valid \(object 'beer' is not in "
                                                 r"the object list \(x2\); empty answer\)") as info:
        aggregate(TASK, OBJECTS, ["grasp\nSequence: 1. beer 2. cap"] * 2 + [""])
    assert len(info.value.invalid) == 3


# --------------------------------------------------------------------------------------------- endpoint


def test_plan_votes_over_seven_sampled_answers(fake: FakeLLM):
    fake.push(
        "grasp\nSequence: 1. wine 2. cork",
        "Basic action: grasp\nSequence: 1. wine 2. cork",
        "Basic Action:grasp\nSequence:1.wine 2.cork.",
        "grasp\nSequence: 1. 'wine' 2. 'cork'",
        "twist\nSequence: 1. corkscrew 2. handle",
        "grasp\nSequence: 1. champagne 2. cork",
        "GRASP\n  Sequence:  1. Wine  2. cork ",
    )
    plan = planner(fake.base_url).plan(TASK, OBJECTS)
    assert (plan.action, plan.object, plan.part, plan.query) == ("grasp", "wine", "cork", "wine; cork")
    assert plan.votes["object_part"][("wine", "cork")] == 5 and plan.votes["action"]["grasp"] == 5
    assert plan.has_majority
    assert plan.invalid == [("grasp\nSequence: 1. champagne 2. cork", "object 'champagne' is not in the object list")]
    assert plan.requests == 7 and plan.retries == 0 and len(fake.requests) == 7

    expected_prompt = build_prompt(TASK, OBJECTS)
    assert plan.prompt == expected_prompt
    for request in fake.requests:  # one request per sample, each the full prompt, no `n`
        assert request["path"] == "/v1/chat/completions"
        assert request["json"] == {"model": "fake-model", "temperature": 0.7,
                                   "messages": [{"role": "user", "content": expected_prompt}]}
        assert request["headers"]["Authorization"] == "Bearer sk-test"
        assert request["headers"]["Content-Type"] == "application/json"
    sent = fake.requests[0]["json"]["messages"][0]["content"]
    assert "Object list: ['wine', 'saucepan', 'corkscrew']\nQ: How can I safely uncork the wine?" in sent


def test_a_tie_is_never_guessed(fake: FakeLLM):
    fake.push("grasp\nSequence: 1. corkscrew 2. handle", "grasp\nSequence: 1. wine 2. cork",
              "grasp\nSequence: 1. wine 2. cork", "twist\nSequence: 1. corkscrew 2. handle")
    with pytest.raises(TiedVoteError) as info:
        planner(fake.base_url, num_samples=4, api_key=None).plan(TASK, OBJECTS)
    assert info.value.ties == {"object_part": (("corkscrew", "handle"), ("wine", "cork"))}
    assert str(info.value) == ("The LLM's answers tie on the object and part: 'corkscrew; handle' and 'wine; cork' have "
                               "2 votes each of 4; a tie is never guessed: ask again, or word the task so that one "
                               "answer fits.")
    assert "Authorization" not in fake.requests[0]["headers"]  # no key for a local server
    with pytest.raises(TiedVoteError, match="tie on the action: 'grasp' and 'twist' have 3 votes each of 7"):
        aggregate(TASK, OBJECTS, ["grasp\nSequence: 1. wine 2. cork"] * 3 + ["twist\nSequence: 1. wine 2. cork"] * 3 + [""])


def test_pick_and_place_votes_for_the_place_target(fake: FakeLLM):
    objects = ["red cup", "blue cup", "mug"]
    fake.push("pick & place\nSequence: 1. red cup 2. rim\nPlace: blue cup",
              "pick and place\nSequence: 1. red cup 2. rim\nPlace: Blue Cup",
              "pick&place\nSequence: 1. red cup 2. rim\nPlace: mug",
              "grasp\nSequence: 1. red cup 2. rim")
    plan = planner(fake.base_url, num_samples=4).plan("stack the red cup on the blue cup", objects)
    assert (plan.action, plan.object, plan.part, plan.place) == ("pick & place", "red cup", "rim", "blue cup")
    assert plan.votes["place"] == {"blue cup": 2, "mug": 1}
    assert plan.majority == {"action": True, "object_part": True, "place": False}


def test_http_500_and_429_are_retried(fake: FakeLLM):
    fake.push(("status", 500, "boom"), ("status", 429, "slow down"), "grasp\nSequence: 1. wine 2. cork")
    plan = planner(fake.base_url, num_samples=1).plan(TASK, OBJECTS)
    assert plan.query == "wine; cork" and plan.requests == 3 and plan.retries == 2 and len(fake.requests) == 3
    assert all(r["json"] == fake.requests[0]["json"] for r in fake.requests)


@pytest.mark.parametrize("step", [("sleep", 5.0, "grasp\nSequence: 1. wine 2. cork"),
                                  ("trickle", 0.02, "grasp\nSequence: 1. wine 2. cork"), ("trickle_headers", 0.02)],
                         ids=["silent", "trickling-body", "trickling-headers"])
def test_timeout_is_a_deadline_a_slow_server_cannot_stretch(fake: FakeLLM, step):
    """Every read of a trickling answer returns within any per-read timeout; the deadline still holds."""
    fake.push(step, *["grasp\nSequence: 1. wine 2. cork"] * 3)
    start = time.monotonic()
    with pytest.raises(LLMEndpointError, match=r"did not answer within 0\.5 s in 1 attempt; check that the server is up"):
        planner(fake.base_url, num_samples=1, timeout_s=0.5).plan(TASK, OBJECTS)
    assert 0.45 < time.monotonic() - start < 1.0
    assert len(fake.requests) == 1  # a timed-out request is not retried past the deadline


def test_the_deadline_covers_all_samples(fake: FakeLLM):
    fake.push(*[("sleep", 0.2, "grasp\nSequence: 1. wine 2. cork")] * 7)
    start = time.monotonic()
    with pytest.raises(LLMEndpointError, match=r"did not answer within 0\.5 s"):
        planner(fake.base_url, num_samples=7, timeout_s=0.5).plan(TASK, OBJECTS)
    assert time.monotonic() - start < 1.0 and len(fake.requests) == 3


def test_endpoint_that_does_not_answer_names_the_problem(fake: FakeLLM):
    fake.push(("sleep", 2.0, "x"), ("sleep", 2.0, "x"))
    with pytest.raises(LLMEndpointError) as info:
        planner(fake.base_url, max_retries=1, timeout_s=0.2).plan(TASK, OBJECTS)
    assert one_sentence(str(info.value)) == (
        f"The LLM endpoint {fake.base_url}/chat/completions did not answer within 0.2 s in 1 attempt; check that "
        f"the server is up and model 'fake-model' is loaded, or raise the timeout (--timeout-s).")
    assert len(fake.requests) == 1


def test_http_401_is_not_retried_and_names_the_status(fake: FakeLLM):
    fake.push(("status", 401, "Incorrect API key provided"), "grasp\nSequence: 1. wine 2. cork")
    with pytest.raises(LLMEndpointError) as info:
        planner(fake.base_url).plan(TASK, OBJECTS)
    err = info.value
    assert err.status == 401 and err.attempts == 1 and len(fake.requests) == 1
    assert str(err) == (f"The LLM endpoint {fake.base_url}/chat/completions answered HTTP 401 (Incorrect API key "
                        f"provided); check the API key (OPENAI_API_KEY or --api-key).")


def test_http_404_points_at_the_model_name(fake: FakeLLM):
    fake.push(("status", 404, "The model `gtp-4` does not exist"))
    with pytest.raises(LLMEndpointError, match=r"answered HTTP 404 \(The model `gtp-4` does not exist\); check the "
                                               r"base URL \(usually ending in /v1\) and the model name 'fake-model'"):
        planner(fake.base_url).plan(TASK, OBJECTS)
    assert len(fake.requests) == 1


def test_persistent_5xx_gives_up_after_the_retries_with_exponential_backoff(fake: FakeLLM):
    fake.push(*[("status", 503, "overloaded")] * 4)
    sleeps: List[float] = []
    client = ChatCompletionsClient(fake.base_url, "fake-model", timeout_s=10.0, max_retries=3, retry_backoff_s=0.5,
                                   sleep=sleeps.append)
    with pytest.raises(LLMEndpointError) as info:
        client.complete("hello")
    assert sleeps == [0.5, 1.0, 2.0] and client.requests == 4 and client.retries == 3
    assert str(info.value) == (f"The LLM endpoint {fake.base_url}/chat/completions still answered HTTP 503 "
                               f"(overloaded) after 4 attempts; check the server's logs and try again later.")
    # no back-off sleep runs past the deadline
    fake.push(*[("status", 503, "overloaded")] * 4)
    sleeps.clear()
    short = ChatCompletionsClient(fake.base_url, "fake-model", timeout_s=0.8, max_retries=3, retry_backoff_s=0.5,
                                  sleep=sleeps.append)
    with pytest.raises(LLMEndpointError, match="after 2 attempts"):
        short.complete("hello")
    assert sleeps == [0.5]


def test_connection_refused_is_retried_then_names_the_url():
    url = closed_port_url()
    client = ChatCompletionsClient(url, "m", timeout_s=0.3, max_retries=2, retry_backoff_s=0.0)
    with pytest.raises(LLMEndpointError) as info:
        client.complete("hello")
    message = str(info.value)
    assert client.requests == 3
    assert message.startswith(f"Could not connect to the LLM endpoint {url}/chat/completions (")
    assert message.endswith("in 3 attempts; check that the server is running and the base URL "
                            "(OPENAI_BASE_URL or --base-url).")
    assert re.search(r"refused", message, re.IGNORECASE)


def test_a_non_openai_answer_is_reported(fake: FakeLLM):
    fake.push(("raw", b"<html>login page</html>"))
    with pytest.raises(LLMEndpointError, match=r"is not an OpenAI chat completion \('<html>login page</html>'\.\.\.\); "
                                               r"check that the base URL points to an OpenAI-compatible API"):
        planner(fake.base_url).plan(TASK, OBJECTS)


def test_no_valid_answer_from_the_endpoint(fake: FakeLLM):
    fake.push(*["I cannot help with that."] * 3)
    with pytest.raises(NoValidAnswerError, match=r"None of the 3 LLM answers was valid \(action 'i cannot help "
                                                 r"with that' is not one of"):
        planner(fake.base_url, num_samples=3).plan(TASK, OBJECTS)


# --------------------------------------------------------------------------------------------- config


def test_config_defaults_come_from_the_environment(monkeypatch: pytest.MonkeyPatch):
    for name in ("OPENAI_BASE_URL", "OPENAI_MODEL", "OPENAI_API_KEY"):
        monkeypatch.delenv(name, raising=False)
    config = LLMPlannerConfig()
    assert (config.base_url, config.model, config.api_key) == (DEFAULT_BASE_URL, DEFAULT_MODEL, None)
    assert (config.num_samples, config.temperature, config.timeout_s, config.max_retries,
            config.retry_backoff_s) == (7, 0.7, 120.0, 3, 0.5)
    with pytest.raises(ValueError, match="no API key for https://api.openai.com/v1; set OPENAI_API_KEY"):
        config.setup()

    monkeypatch.setenv("OPENAI_BASE_URL", "http://127.0.0.1:9/v1")
    monkeypatch.setenv("OPENAI_MODEL", "llama-3")
    monkeypatch.setenv("OPENAI_API_KEY", "sk-secret")
    config = LLMPlannerConfig()
    assert (config.base_url, config.model, config.api_key) == ("http://127.0.0.1:9/v1", "llama-3", "sk-secret")
    assert "sk-secret" not in repr(config)
    planner_ = config.setup()
    assert isinstance(planner_, LLMPlanner) and planner_.client.url == "http://127.0.0.1:9/v1/chat/completions"


@pytest.mark.parametrize("kwargs, message", [
    ({"base_url": "127.0.0.1:8000"}, "is not an http:// or https:// URL"),
    ({"num_samples": 0}, "num_samples must be at least 1"),
    ({"timeout_s": 0}, "timeout_s must be positive"),
])
def test_config_rejects_bad_settings(kwargs, message):
    settings = dict(base_url="http://127.0.0.1:9/v1", api_key=None)
    settings.update(kwargs)
    with pytest.raises(ValueError, match=message):
        LLMPlannerConfig(**settings).setup()


# --------------------------------------------------------------------------------------------- CLI


def cli_args(base_url: str, **kwargs: Any) -> TaskCliArgs:
    settings = dict(task=TASK, objects="wine, saucepan, corkscrew", base_url=base_url, model="fake-model",
                    api_key="sk-test", timeout_s=0.3, max_retries=0)
    settings.update(kwargs)
    return TaskCliArgs(**settings)


def test_split_objects():
    assert split_objects(" wine, saucepan ,,corkscrew, Wine ") == ["wine", "saucepan", "corkscrew"]
    with pytest.raises(ValueError, match="names no objects"):
        split_objects(" , ")


def test_cli_prints_the_plan_and_votes(fake: FakeLLM, capsys: pytest.CaptureFixture):
    fake.push(*["grasp\nSequence: 1. wine 2. cork"] * 5, "twist\nSequence: 1. corkscrew 2. handle",
              "grasp\nSequence: 1. beer 2. cap")
    assert main(cli_args(fake.base_url, show_prompt=True)) == 0
    out = capsys.readouterr().out
    assert "How can I safely uncork the wine?" in out and "Object list: ['wine', 'saucepan', 'corkscrew']" in out
    assert re.search(r"action\s+grasp\s+\(5/7 votes\)", out)
    assert re.search(r"object\s+wine\n", out) and re.search(r"part\s+cork\s+\(5/7 votes for the pair\)", out)
    assert re.search(r"query\s+wine; cork", out)
    assert re.search(r"object; part\s*│\s*corkscrew; handle\s*│\s*1", out)
    assert "invalid answer 'grasp Sequence: 1. beer 2. cap': object 'beer' is not in the object list" in out


def test_cli_exits_1_on_a_tie(fake: FakeLLM, capsys: pytest.CaptureFixture):
    fake.push("grasp\nSequence: 1. wine 2. cork", "grasp\nSequence: 1. corkscrew 2. handle")
    assert main(cli_args(fake.base_url, samples=2)) == 1
    captured = capsys.readouterr()
    err = one_sentence(captured.err)
    assert err == ("error: The LLM's answers tie on the object and part: 'wine; cork' and 'corkscrew; handle' have 1 "
                   "votes each of 2; a tie is never guessed: ask again, or word the task so that one answer fits.")
    assert "query" not in captured.out


def test_cli_exits_nonzero_with_one_sentence_when_unreachable(capsys: pytest.CaptureFixture):
    url = closed_port_url()
    assert main(cli_args(url)) == 1
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert err.startswith(f"error: Could not connect to the LLM endpoint {url}/chat/completions")
    assert "\n" not in err and err.endswith("(OPENAI_BASE_URL or --base-url).")


def test_cli_exits_nonzero_without_a_valid_answer(fake: FakeLLM, capsys: pytest.CaptureFixture):
    fake.push(*["grasp\nSequence: 1. beer 2. cap"] * 2)
    assert main(cli_args(fake.base_url, samples=2)) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: None of the 2 LLM answers was valid (object 'beer' is not in the object list (x2))")


def test_cli_bad_arguments_exit_2(capsys: pytest.CaptureFixture):
    assert main(cli_args(closed_port_url(), objects=" , ")) == 2
    assert "error: --objects ' , ' names no objects" in capsys.readouterr().err


def test_cli_entrypoint_parses_flags(fake: FakeLLM, capsys: pytest.CaptureFixture):
    from grasping.task_planner.cli import entrypoint

    fake.push("grasp\nSequence: 1. wine 2. cork")
    with pytest.raises(SystemExit) as info:
        entrypoint(["--task", TASK, "--objects", "wine, corkscrew", "--base-url", fake.base_url, "--model", "m",
                    "--samples", "1", "--timeout-s", "0.3", "--max-retries", "0"])
    assert info.value.code == 0
    assert re.search(r"query\s+wine; cork", capsys.readouterr().out)
    assert fake.requests[0]["json"]["model"] == "m"
