"""Reading one completion: the action, the (object, part) pair and the place, validated against the scene's objects."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, List, Optional, Sequence, Tuple

from grasping.task_planner.prompt import ACTIONS, PICK_AND_PLACE, _clean_objects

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


