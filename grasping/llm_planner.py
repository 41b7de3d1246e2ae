"""LLM planner: turn a task ("uncork the wine") into a primitive and an (object, part) pair.

This is the paper's "Integration with an LLM Planner" (Sec. V) and its appendix "LLM Interface":

1. :func:`build_prompt` fills the paper's few-shot prompt with the scene's object list and the task.
2. :class:`ChatCompletionsClient` sends it to an OpenAI-compatible chat-completions endpoint
   (``POST {base_url}/chat/completions``), **one request per sample, sequentially** — ``n`` is not sent,
   because many OpenAI-compatible servers ignore or reject it. Sampling is stochastic
   (``temperature=0.7`` by default), otherwise seven samples would be one answer seven times.
3. :func:`parse_answer` reads each completion. The prompt ends in ``Basic action: `` so a completion
   usually starts with the bare action (``grasp``); full lines (``Basic Action:grasp``) are accepted too.
   The object must be one of the scene's objects (case-insensitive, quotes and extra whitespace
   ignored); anything else makes the answer *invalid*, with the reason. Nothing is guessed or
   fuzzy-matched: a wrong object is a wrong answer.
4. :func:`aggregate` votes over the valid answers, separately for the action, for the (object, part)
   pair and, among pick & place answers, for the place target (the paper: "the pair that appears in a
   majority of the responses"). The winner is the most frequent candidate; ``has_majority`` says whether
   it got more than half of the *requested* samples. A tie for the top count is never guessed: it raises
   :class:`TiedVoteError` naming the tied candidates. No valid answer at all raises
   :class:`NoValidAnswerError`.

Decisions the paper leaves open, fixed here:

- Prompt rendering: the LaTeX ``verbatim`` block is rendered with each trailing ``\\`` as a line break,
  indentation and trailing blanks stripped; the final ``"`` is the closing quote of the original string,
  so the prompt ends in ``Basic action: `` (with its space). The task is inserted as given, minus
  trailing whitespace and ``?``/``.``, since the template adds ``?`` itself.
- Actions: grasp, press, twist, pick & place, pour (the paper's primitives; the prompt itself lists all
  but pour). ``pick and place``/``pick&place``/``pick-and-place`` are normalised to ``pick & place``.
- Parts and non-scene place targets are lower-cased for voting (CLIP's tokenizer lower-cases anyway).
  Place targets need not be scene objects (the paper's own example places a mug in a "cabinet").
- A pick & place answer without a ``Place:`` line is invalid; a ``Place:`` line after any other action is
  ignored (noted on the parsed answer). Lines after the answer that start a new few-shot block
  (``Object list:``, ``Q:``) are ignored; any other extra line makes the answer invalid.
- A request that still fails after its retries aborts the whole plan (an unreachable or failing
  endpoint would fail the remaining samples too).
- ``timeout_s`` is a deadline for the whole plan (every sample and retry): a server that trickles its
  answer a byte at a time cannot hold the planner past it, since the sockets of a request still open at
  the deadline are shut down.

Only the standard library is used (``urllib.request``); proxies from the environment are honoured
except for loopback hosts.
"""

from __future__ import annotations

import http.client
import ipaddress
import json
import os
import re
import socket
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Hashable, List, Optional, Sequence, Tuple

__all__ = [
    "ACTIONS",
    "DEFAULT_BASE_URL",
    "DEFAULT_MODEL",
    "PROMPT_TEMPLATE",
    "ChatCompletionsClient",
    "LLMEndpointError",
    "LLMPlanner",
    "LLMPlannerConfig",
    "LLMPlannerError",
    "NoValidAnswerError",
    "ParsedAnswer",
    "TaskPlan",
    "TiedVoteError",
    "Vote",
    "aggregate",
    "build_prompt",
    "normalize_action",
    "parse_answer",
    "vote",
]

DEFAULT_BASE_URL = "https://api.openai.com/v1"
DEFAULT_MODEL = "gpt-4o-mini"

ACTIONS: Tuple[str, ...] = ("grasp", "press", "twist", "pick & place", "pour")
"""The robot primitives of the paper's planner integration."""

PICK_AND_PLACE = "pick & place"

# The appendix "LLM Interface" prompt, rendered from the paper's verbatim block (see module docstring).
PROMPT_TEMPLATE = """\
Answer the question as if you are a robot with a parallel jaw gripper that has
access to only the objects in the object list. Follow the exact format.
First line should describe what basic action is needed to do the task from
the following set of actions: press, grasp, twist, pick & place.
The second line should only be an object from the object list followed by 1 object
part that the robot would touch to do this task. VERY IMPORTANT: If the basic
action is pick & place, only then have a third line with 'Place: '
to specify the object to place on.
Object list: ['pot', 'knife', 'spoon', 'black pan']
Q: How can I safely pick up a pan?
Basic Action: grasp
Sequence: 1. black pan 2. handle

Object list: ['mechanical keyboard', 'knife', 'TV', 'camera']
Q: How can I safely hit the spacebar on a keyboard?
Basic action: press
Sequence: 1. mechanical keyboard 2. spacebar

Object list: ['green mug', 'blue spoon', 'fork', 'knife']
Q: How can I cut a block of cheese?
Basic action: grasp
Sequence: 1. knife 2. handle

Object list: ['salt shaker', 'knife', 'fork', 'white pan']
Q: How can I safely lift a salt shaker?
Basic Action: grasp
Sequence: 1. salt shaker 2. base

Object list: ['red cup', 'blue cup', 'mug', 'bowl']
Q: How do I stack the red cup on the blue cup?
Basic action: pick & place
Sequence: 1. red cup 2. rim
Place: blue cup

Object list: ['door knob', 'black mug', 'green dish brush', 'shiny knife']
Q: How do I open a door knob?
Basic action: twist
Sequence: 1. door knob 2. rim

Object list: ['dryer', 'washing machine', 'sunglasses']
Q: How do I turn on the washing machine?
Basic action: twist
Sequence: 1. washing machine 2. dial

Object list: ['paper towel roll', 'mug', 'teacup', 'headphones', 'pen']
Q: How do I grab a paper towel?
Basic action: grasp
Sequence: 1. paper towel roll 2. paper towel

Object list: ['magnifying glass', 'blue spoon', 'fork', 'knife']
Q: How do I pick up a magnifying glass?
Basic action: grasp
Sequence: 1. magnifying glass 2. handle

Object list: ['teddy bear', 'toy block', 'mouse', 'saucepan', 'hammer']
Q: How do I grab a teddy bear?
Basic action: grasp
Sequence: 1. teddy bear 2. head

Object list: ['green mug', 'blue spoon', 'fork', 'knife']
Q: How do I put the mug in the cabinet?
Basic action: pick & place
Sequence: 1. green mug 2. handle
Place: cabinet

Object list: {OBJECT_LIST}
Q: How can I safely {TASK}?
Basic action: """

_PLACEHOLDER = re.compile(r"\{(OBJECT_LIST|TASK)\}")


# --------------------------------------------------------------------------------------------- prompt


def _clean_objects(objects: Sequence[str]) -> List[str]:
    if isinstance(objects, str):
        raise TypeError("objects must be a sequence of names, not one string (split it on commas first)")
    names = [str(o).strip() for o in objects]
    if not names:
        raise ValueError("the object list is empty; give at least one object in the scene")
    if any(not n for n in names):
        raise ValueError(f"the object list {names!r} contains an empty name")
    return names


def build_prompt(task: str, objects: Sequence[str]) -> str:
    """The paper's few-shot prompt with ``OBJECT_LIST`` -> ``['pot', 'knife']`` and ``TASK`` -> ``task``."""
    names = _clean_objects(objects)
    task_text = task.strip().rstrip("?.").rstrip()
    if not task_text:
        raise ValueError("the task is empty; describe what the robot should do, e.g. 'uncork the wine'")
    values = {"OBJECT_LIST": repr(names), "TASK": task_text}
    # One pass, so braces in a task or an object name are never substituted again.
    return _PLACEHOLDER.sub(lambda m: values[m.group(1)], PROMPT_TEMPLATE)


# --------------------------------------------------------------------------------------------- parsing

_QUOTES = "'\"`\u2018\u2019\u201c\u201d"
_ACTION_LABEL = re.compile(r"^\s*basic\s*action\s*:\s*", re.IGNORECASE)
_SEQUENCE = re.compile(
    r"^\s*(?:sequence\s*:\s*)?1\s*[.):]\s*(?P<object>.+?)\s+2\s*[.):]\s*(?P<part>.+?)\s*$", re.IGNORECASE
)
_SEQUENCE_LABEL = re.compile(r"^\s*sequence\s*:", re.IGNORECASE)
_PLACE = re.compile(r"^\s*place\s*:\s*(?P<place>.*)$", re.IGNORECASE)
_NEXT_BLOCK = re.compile(r"^\s*(?:object\s*list\s*:|q\s*:)", re.IGNORECASE)
_PICK_AND_PLACE = re.compile(r"^pick\s*(?:&|and|\+|n|-\s*and\s*-|/)?\s*(?:-\s*)?place$")


def _clean(value: str) -> str:
    """Strip whitespace, quotes and trailing punctuation; collapse inner whitespace."""
    prev = None
    value = value.strip()
    while value != prev:
        prev = value
        value = value.strip().strip(_QUOTES).rstrip(".,;").strip()
    return " ".join(value.split())


def normalize_action(text: str) -> str:
    """Lower-case, cleaned action; pick-and-place spellings become ``'pick & place'``."""
    action = _clean(text).lower()
    if _PICK_AND_PLACE.match(action):
        return PICK_AND_PLACE
    return action


@dataclass(frozen=True)
class ParsedAnswer:
    """One completion, read. ``error`` is None for a valid answer, else the reason it is not."""

    raw: str
    action: Optional[str] = None
    object: Optional[str] = None
    part: Optional[str] = None
    place: Optional[str] = None
    error: Optional[str] = None
    notes: Tuple[str, ...] = ()

    @property
    def valid(self) -> bool:
        return self.error is None


def parse_answer(raw: str, objects: Sequence[str]) -> ParsedAnswer:
    """Parse one completion of the prompt against the scene's object list.

    Accepted: a first line with the action, bare (``grasp``) or labelled (``Basic Action:grasp``); a
    second line ``Sequence: 1. <object> 2. <part>`` (spacing, quotes and a trailing period tolerated);
    for pick & place a third line ``Place: <target>``. The object is mapped to its spelling in
    ``objects`` (case-insensitive); an object not in the list makes the answer invalid.
    """
    names = _clean_objects(objects)
    by_key = {_clean(n).lower(): n for n in names}

    def bad(reason: str, **found: Any) -> ParsedAnswer:
        return ParsedAnswer(raw=raw, error=reason, **found)

    lines = [line.strip() for line in (raw or "").replace("\r\n", "\n").replace("\r", "\n").split("\n")]
    lines = [line for line in lines if line]
    if not lines:
        return bad("empty answer")
    if _NEXT_BLOCK.match(lines[0]):
        return bad(f"the answer starts with {lines[0]!r} instead of an action")
    # The model may carry on with the next few-shot example; that is not part of its answer.
    for i in range(1, len(lines)):
        if _NEXT_BLOCK.match(lines[i]):
            lines = lines[:i]
            break

    action_text = _ACTION_LABEL.sub("", lines[0], count=1)
    if _SEQUENCE_LABEL.match(action_text):
        return bad("the answer has no action line before the 'Sequence:' line")
    action = normalize_action(action_text)
    if not action:
        return bad("the first line names no action")
    if action not in ACTIONS:
        return bad(f"action {action!r} is not one of {', '.join(ACTIONS)}")

    if len(lines) < 2:
        return bad("the answer has no 'Sequence: 1. <object> 2. <part>' line", action=action)
    match = _SEQUENCE.match(lines[1])
    if not match:
        return bad(f"second line {lines[1]!r} is not 'Sequence: 1. <object> 2. <part>'", action=action)
    obj_text, part = _clean(match.group("object")), _clean(match.group("part")).lower()
    obj = by_key.get(obj_text.lower())
    if obj is None:
        return bad(f"object {obj_text!r} is not in the object list", action=action)
    if not part:
        return bad("the sequence names no object part", action=action, object=obj)

    place: Optional[str] = None
    notes: List[str] = []
    rest = lines[2:]
    if rest:
        place_match = _PLACE.match(rest[0])
        if place_match:
            rest = rest[1:]
            target = _clean(place_match.group("place"))
            if action == PICK_AND_PLACE:
                if not target:
                    return bad("the 'Place:' line names no target", action=action, object=obj, part=part)
                place = by_key.get(target.lower(), target.lower())
            else:
                notes.append(f"ignored 'Place: {target}' (only meaningful for pick & place)")
    if rest:
        return bad(f"unexpected line {rest[0]!r} after the answer", action=action, object=obj, part=part)
    if action == PICK_AND_PLACE and place is None:
        return bad("pick & place answer has no 'Place:' line", action=action, object=obj, part=part)
    return ParsedAnswer(raw=raw, action=action, object=obj, part=part, place=place, notes=tuple(notes))


# --------------------------------------------------------------------------------------------- voting


@dataclass(frozen=True)
class Vote:
    """The outcome of one vote. ``tied`` lists the candidates sharing the top count (empty if none)."""

    winner: Optional[Hashable]
    count: int
    counts: Counter
    tied: Tuple[Hashable, ...]
    has_majority: bool

    @property
    def is_tie(self) -> bool:
        return len(self.tied) > 1


def vote(candidates: Sequence[Hashable], num_samples: int) -> Vote:
    """Most frequent candidate (the earliest first appearance among tied ones; ``tied`` lists them all, and
    :func:`aggregate` refuses a tie rather than keep that one).

    ``has_majority`` is ``count > num_samples / 2`` with ``num_samples`` the number of samples asked for
    (invalid answers count against a majority).
    """
    counts: Counter = Counter(candidates)  # a dict: iteration is in order of first appearance
    if not counts:
        return Vote(winner=None, count=0, counts=counts, tied=(), has_majority=False)
    top = max(counts.values())
    leaders = tuple(c for c in counts if counts[c] == top)
    return Vote(
        winner=leaders[0],
        count=top,
        counts=counts,
        tied=leaders if len(leaders) > 1 else (),
        has_majority=top > num_samples / 2,
    )


@dataclass(frozen=True)
class TaskPlan:
    """The planner's answer for one task, with everything needed to judge it."""

    task: str
    objects: Tuple[str, ...]
    action: str
    object: str
    part: str
    place: Optional[str]
    """The place target; set only when the winning action is pick & place."""
    votes: Dict[str, Counter]
    """``"action"``: action -> count; ``"object_part"``: (object, part) -> count; ``"place"``: target ->
    count among valid pick & place answers."""
    invalid: List[Tuple[str, str]]
    """(raw answer, reason) for every answer that did not count."""
    has_majority: bool
    """True if the action, the (object, part) pair and (for pick & place) the place each got more than
    ``num_samples / 2`` votes."""
    majority: Dict[str, bool]
    num_samples: int
    prompt: str
    answers: Tuple[ParsedAnswer, ...] = ()
    requests: int = 0
    """HTTP requests made, retries included."""
    retries: int = 0

    @property
    def query(self) -> str:
        """``"object; part"``, the query format the grasping stage takes."""
        return f"{self.object}; {self.part}"

    @property
    def num_valid(self) -> int:
        return self.num_samples - len(self.invalid)


class LLMPlannerError(RuntimeError):
    """Base class of the planner's errors; the message is one sentence saying what to check."""


class NoValidAnswerError(LLMPlannerError):
    def __init__(self, message: str, invalid: List[Tuple[str, str]]) -> None:
        super().__init__(message)
        self.invalid = invalid


class TiedVoteError(LLMPlannerError):
    """The vote has no single winner; ``ties`` maps each tied vote to its tied candidates."""

    def __init__(self, message: str, ties: Dict[str, Tuple[Hashable, ...]]) -> None:
        super().__init__(message)
        self.ties = ties


_VOTE_NAMES = {"action": "the action", "object_part": "the object and part", "place": "the place target"}


def _candidate(value: Hashable) -> str:
    return "; ".join(value) if isinstance(value, tuple) else str(value)


class LLMEndpointError(LLMPlannerError):
    def __init__(self, message: str, url: str, status: Optional[int] = None, attempts: int = 1) -> None:
        super().__init__(message)
        self.url = url
        self.status = status
        self.attempts = attempts


def aggregate(
    task: str,
    objects: Sequence[str],
    raw_answers: Sequence[str],
    *,
    prompt: str = "",
    num_samples: Optional[int] = None,
    requests: int = 0,
    retries: int = 0,
) -> TaskPlan:
    """Parse ``raw_answers`` and vote. Raises :class:`NoValidAnswerError` if none is valid and
    :class:`TiedVoteError` if the action, the (object, part) pair or (for pick & place) the place ties."""
    names = tuple(_clean_objects(objects))
    n = len(raw_answers) if num_samples is None else num_samples
    answers = tuple(parse_answer(raw, names) for raw in raw_answers)
    valid = [a for a in answers if a.valid]
    invalid = [(a.raw, a.error or "") for a in answers if not a.valid]
    if not valid:
        reasons = Counter(reason for _, reason in invalid)
        summary = "; ".join(f"{r} (x{c})" if c > 1 else r for r, c in reasons.items()) or "no answers"
        raise NoValidAnswerError(
            f"None of the {len(answers)} LLM answers was valid ({summary}); check the model name and that "
            f"the object list names the objects in the scene.",
            invalid,
        )
    votes = {
        "action": vote([a.action for a in valid], n),
        "object_part": vote([(a.object, a.part) for a in valid], n),
        "place": vote([a.place for a in valid if a.action == PICK_AND_PLACE], n),
    }
    action = votes["action"].winner
    obj, part = votes["object_part"].winner
    place = votes["place"].winner if action == PICK_AND_PLACE else None
    relevant = ["action", "object_part"] + (["place"] if action == PICK_AND_PLACE else [])
    majority = {k: votes[k].has_majority for k in relevant}
    ties = {k: votes[k].tied for k in relevant if votes[k].is_tie}
    if ties:
        key, tied = next(iter(ties.items()))
        names = ", ".join(repr(_candidate(c)) for c in tied[:-1]) + f" and {_candidate(tied[-1])!r}"
        raise TiedVoteError(
            f"The LLM's answers tie on {_VOTE_NAMES[key]}: {names} have {votes[key].count} votes each of {n}; a tie "
            f"is never guessed: ask again, or word the task so that one answer fits.", ties)
    return TaskPlan(
        task=task,
        objects=names,
        action=action,
        object=obj,
        part=part,
        place=place,
        votes={k: v.counts for k, v in votes.items()},
        invalid=invalid,
        has_majority=all(majority.values()),
        majority=majority,
        num_samples=n,
        prompt=prompt,
        answers=answers,
        requests=requests,
        retries=retries,
    )


# --------------------------------------------------------------------------------------------- client


def _env(name: str, default: Optional[str]) -> Optional[str]:
    value = os.environ.get(name, "").strip()
    return value or default


def _is_loopback(host: Optional[str]) -> bool:
    if not host:
        return False
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _server_message(body: bytes) -> str:
    """The error message in an OpenAI-style error body, else the body's start; one line, short."""
    text = body.decode("utf-8", errors="replace")
    message: Any = None
    try:
        data = json.loads(text)
    except ValueError:
        data = None
    if isinstance(data, dict):
        err = data.get("error", data.get("detail", data.get("message")))
        if isinstance(err, dict):
            message = err.get("message") or err.get("code") or err.get("type")
        elif err:
            message = err
    message = " ".join(str(message if message is not None else text).split())
    if len(message) > 200:
        message = message[:197] + "..."
    return message or "no message"


def _completion_text(data: Any) -> str:
    choice = data["choices"][0]
    content = choice["message"]["content"]
    if content is None:
        return ""
    if isinstance(content, list):  # content parts
        return "".join(p.get("text", "") if isinstance(p, dict) else str(p) for p in content)
    return str(content)


_HINTS = {
    401: "check the API key (OPENAI_API_KEY or --api-key)",
    403: "check the API key (OPENAI_API_KEY or --api-key) and that it may use model {model!r}",
    404: "check the base URL (usually ending in /v1) and the model name {model!r}",
    400: "check the model name {model!r} and that the server speaks the OpenAI chat-completions API",
    422: "check the model name {model!r} and that the server speaks the OpenAI chat-completions API",
}


class _Deadline:
    """The sockets one request opened, shut down when its deadline passes: a blocked connect, header or body
    read then returns at once, however slowly the server trickles bytes (per-read socket timeouts do not
    bound a whole answer)."""

    def __init__(self, seconds: float) -> None:
        self._lock = threading.Lock()
        self._sockets: List[socket.socket] = []
        self.expired = False
        self._timer = threading.Timer(max(seconds, 0.0), self._expire)
        self._timer.daemon = True
        self._timer.start()

    def add(self, sock: socket.socket) -> None:
        with self._lock:
            self._sockets.append(sock)
            if self.expired:
                _shutdown(sock)

    def _expire(self) -> None:
        with self._lock:
            self.expired = True
            for sock in self._sockets:
                _shutdown(sock)

    def cancel(self) -> None:
        self._timer.cancel()


def _shutdown(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:  # already closed
        pass


def _tracked(connection_class: type, client: "ChatCompletionsClient") -> type:
    """``connection_class`` reporting each socket it connects to the client's current request deadline."""

    class Tracked(connection_class):  # type: ignore[misc, valid-type]
        def connect(self) -> None:
            super().connect()
            if client._deadline is not None:
                client._deadline.add(self.sock)

    return Tracked


class _HTTPHandler(urllib.request.HTTPHandler):
    def __init__(self, client: "ChatCompletionsClient") -> None:
        super().__init__()
        self._connection = _tracked(http.client.HTTPConnection, client)

    def http_open(self, req):  # noqa: ANN001 - urllib's signature
        return self.do_open(self._connection, req)


class _HTTPSHandler(urllib.request.HTTPSHandler):
    def __init__(self, client: "ChatCompletionsClient") -> None:
        super().__init__()
        self._connection = _tracked(http.client.HTTPSConnection, client)

    def https_open(self, req):  # noqa: ANN001 - urllib's signature
        return self.do_open(self._connection, req, context=self._context)


class ChatCompletionsClient:
    """Minimal OpenAI-compatible chat-completions client: one completion per call, with retries.

    Retried (up to ``max_retries`` times, sleeping ``retry_backoff_s * 2**i``) while the deadline allows:
    connection errors, HTTP 429 and 5xx. Any other HTTP error raises :class:`LLMEndpointError` at once with
    the status and the server's message. ``timeout_s`` bounds one :meth:`complete` call, retries included;
    a caller with a deadline of its own (the planner's, over all samples) passes it instead.
    ``requests`` and ``retries`` count what was sent.
    """

    def __init__(
        self,
        base_url: str,
        model: str,
        api_key: Optional[str] = None,
        *,
        temperature: float = 0.7,
        timeout_s: float = 120.0,
        max_retries: int = 3,
        retry_backoff_s: float = 0.5,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        parsed = urllib.parse.urlsplit(base_url.strip())
        if parsed.scheme not in ("http", "https") or not parsed.hostname:
            raise ValueError(f"the LLM base URL {base_url!r} is not an http:// or https:// URL")
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        if max_retries < 0 or retry_backoff_s < 0:
            raise ValueError("max_retries and retry_backoff_s must not be negative")
        self.url = base_url.strip().rstrip("/") + "/chat/completions"
        self.model = model
        self.api_key = api_key or None
        self.temperature = temperature
        self.timeout_s = timeout_s
        self.max_retries = max_retries
        self.retry_backoff_s = retry_backoff_s
        self._sleep = sleep
        self._deadline: Optional[_Deadline] = None
        handlers: List[Any] = [_HTTPHandler(self), _HTTPSHandler(self)]
        if _is_loopback(parsed.hostname):
            handlers.append(urllib.request.ProxyHandler({}))
        self._opener = urllib.request.build_opener(*handlers)
        self.requests = 0
        self.retries = 0

    def _request(self, prompt: str) -> urllib.request.Request:
        body = {"model": self.model, "messages": [{"role": "user", "content": prompt}], "temperature": self.temperature}
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        return urllib.request.Request(self.url, data=json.dumps(body).encode("utf-8"), headers=headers, method="POST")

    def _timed_out(self, budget_s: float, attempts: int) -> LLMEndpointError:
        tries = f" in {attempts} attempt{'s' if attempts != 1 else ''}" if attempts else ""
        return LLMEndpointError(
            f"The LLM endpoint {self.url} did not answer within {budget_s:g} s{tries}; check that the server is "
            f"up and model {self.model!r} is loaded, or raise the timeout (--timeout-s).", self.url, attempts=attempts)

    def complete(self, prompt: str, deadline: Optional[float] = None, budget_s: Optional[float] = None) -> str:
        """One sampled completion of ``prompt`` (the text of ``choices[0].message.content``), finished before
        ``deadline`` (``time.monotonic()``; default ``timeout_s`` from now). ``budget_s`` is the whole
        deadline's length, for the message."""
        if deadline is None:
            deadline, budget_s = time.monotonic() + self.timeout_s, self.timeout_s
        budget_s = self.timeout_s if budget_s is None else budget_s
        attempts = self.max_retries + 1
        last: Tuple[str, Optional[int], str] = ("", None, "")  # kind, status, detail
        made = 0
        for attempt in range(attempts):
            if attempt:
                delay = self.retry_backoff_s * 2 ** (attempt - 1)
                if time.monotonic() + delay >= deadline:
                    break
                self.retries += 1
                self._sleep(delay)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise self._timed_out(budget_s, made)
            self.requests += 1
            made += 1
            guard = self._deadline = _Deadline(remaining)
            try:
                with self._opener.open(self._request(prompt), timeout=remaining) as response:
                    payload = response.read()
            except urllib.error.HTTPError as err:
                try:
                    message = _server_message(err.read())
                except Exception:  # noqa: BLE001 - the body is only for the message
                    message = err.reason or "no message"
                finally:
                    err.close()
                if err.code == 429 or err.code >= 500:
                    last = ("status", err.code, message)
                    continue
                hint = _HINTS.get(err.code, "check the base URL, the model name {model!r} and the API key")
                raise LLMEndpointError(
                    f"The LLM endpoint {self.url} answered HTTP {err.code} ({message}); {hint.format(model=self.model)}.",
                    self.url, status=err.code, attempts=attempt + 1,
                ) from None
            except (urllib.error.URLError, OSError, http.client.HTTPException) as err:
                if guard.expired or time.monotonic() >= deadline:
                    raise self._timed_out(budget_s, made) from None
                reason = err.reason if isinstance(err, urllib.error.URLError) else err
                if isinstance(reason, TimeoutError):
                    raise self._timed_out(budget_s, made) from None
                if "CERTIFICATE" in str(reason).upper():
                    raise LLMEndpointError(
                        f"The TLS certificate of the LLM endpoint {self.url} was rejected ({reason}); check the "
                        f"base URL or the system's CA certificates.", self.url, attempts=attempt + 1,
                    ) from None
                if isinstance(reason, OSError) and reason.strerror:
                    detail = str(reason.strerror)
                elif isinstance(err, urllib.error.URLError):
                    detail = str(reason)
                else:  # reset, incomplete read, bad status line
                    detail = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
                last = ("connection", None, detail)
                continue
            finally:
                guard.cancel()
                self._deadline = None
            if guard.expired:  # the answer was cut off at the deadline (a trickled header ends "complete")
                raise self._timed_out(budget_s, made)
            return self._parse(payload, attempt + 1)

        kind, status, detail = last
        tries = f"{made} attempt{'s' if made != 1 else ''}"
        if kind == "status":
            what = "the API key's rate limit or quota" if status == 429 else "the server's logs"
            message = (f"The LLM endpoint {self.url} still answered HTTP {status} ({detail}) after {tries}; "
                       f"check {what} and try again later.")
        else:
            message = (f"Could not connect to the LLM endpoint {self.url} ({detail}) in {tries}; "
                       f"check that the server is running and the base URL (OPENAI_BASE_URL or --base-url).")
        raise LLMEndpointError(message, self.url, status=status, attempts=made)

    def _parse(self, payload: bytes, attempts: int) -> str:
        try:
            return _completion_text(json.loads(payload.decode("utf-8")))
        except (ValueError, KeyError, IndexError, TypeError, AttributeError):
            start = " ".join(payload[:80].decode("utf-8", errors="replace").split())
            raise LLMEndpointError(
                f"The LLM endpoint {self.url} answered with something that is not an OpenAI chat completion "
                f"({start!r}...); check that the base URL points to an OpenAI-compatible API.",
                self.url, attempts=attempts,
            ) from None


# --------------------------------------------------------------------------------------------- planner


@dataclass
class LLMPlannerConfig:
    """Planner settings. Endpoint defaults come from ``OPENAI_BASE_URL``, ``OPENAI_MODEL`` and
    ``OPENAI_API_KEY`` when the config is created."""

    _target: type = field(default_factory=lambda: LLMPlanner)
    base_url: str = field(default_factory=lambda: _env("OPENAI_BASE_URL", DEFAULT_BASE_URL))
    """OpenAI-compatible API root; requests go to ``{base_url}/chat/completions``."""
    model: str = field(default_factory=lambda: _env("OPENAI_MODEL", DEFAULT_MODEL))
    api_key: Optional[str] = field(default_factory=lambda: _env("OPENAI_API_KEY", None), repr=False)
    """Sent as a bearer token; None for local servers that need none."""
    num_samples: int = 7
    """Completions to vote over (the paper: seven), one request each."""
    temperature: float = 0.7
    """Sampling temperature; must be > 0 for the vote to mean anything."""
    timeout_s: float = 120.0
    """Deadline (s) for the whole plan: every sample and retry; a request still running then is cut off."""
    max_retries: int = 3
    """Retries per sample on connection errors, HTTP 429 and 5xx (while the deadline allows)."""
    retry_backoff_s: float = 0.5
    """First retry delay; doubled on each further retry."""

    def setup(self, **kwargs: Any) -> "LLMPlanner":
        return self._target(self, **kwargs)


class LLMPlanner:
    def __init__(self, config: LLMPlannerConfig, client: Optional[ChatCompletionsClient] = None) -> None:
        if config.num_samples < 1:
            raise ValueError(f"num_samples must be at least 1, got {config.num_samples}")
        if client is None:
            host = urllib.parse.urlsplit(config.base_url.strip()).hostname or ""
            if not config.api_key and host.endswith("openai.com"):
                raise ValueError(
                    f"no API key for {config.base_url}; set OPENAI_API_KEY or pass --api-key "
                    f"(or point --base-url / OPENAI_BASE_URL at a local server that needs none)"
                )
            client = ChatCompletionsClient(
                config.base_url, config.model, config.api_key,
                temperature=config.temperature, timeout_s=config.timeout_s,
                max_retries=config.max_retries, retry_backoff_s=config.retry_backoff_s,
            )
        self.config = config
        self.client = client

    def plan(
        self, task: str, objects: Sequence[str], on_answer: Optional[Callable[[int, str], None]] = None
    ) -> TaskPlan:
        """Sample ``num_samples`` completions one after another and vote.

        Raises :class:`LLMEndpointError` if a request fails after its retries or the ``timeout_s`` deadline
        passes, :class:`NoValidAnswerError` if no answer is valid and :class:`TiedVoteError` on a tie.
        ``on_answer(i, raw)`` is called per sample.
        """
        prompt = build_prompt(task, objects)
        requests0, retries0 = self.client.requests, self.client.retries
        deadline = time.monotonic() + self.config.timeout_s
        raw_answers: List[str] = []
        for i in range(self.config.num_samples):
            raw = self.client.complete(prompt, deadline=deadline, budget_s=self.config.timeout_s)
            raw_answers.append(raw)
            if on_answer is not None:
                on_answer(i, raw)
        return aggregate(
            task, objects, raw_answers, prompt=prompt, num_samples=self.config.num_samples,
            requests=self.client.requests - requests0, retries=self.client.retries - retries0,
        )
