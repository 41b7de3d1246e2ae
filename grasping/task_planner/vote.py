"""The 7-sample majority vote over valid answers, the plan it yields, and the planner's errors."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Dict, Hashable, List, Optional, Sequence, Tuple

from grasping.task_planner.prompt import PICK_AND_PLACE, _clean_objects
from grasping.task_planner.answers import ParsedAnswer, parse_answer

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


