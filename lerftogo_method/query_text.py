"""The query text ``"object; part"``, parsed once for every place a user types one (the ns-viewer's query box,
``lerftogo-grasp``, the grasp viewer). Pure Python, so the grasping stage can use it without nerfstudio's viewer."""

from __future__ import annotations

from typing import List, Tuple

__all__ = ["MAX_QUERY_PHRASES", "QUERY_SEPARATOR", "QueryError", "parse_object_part", "parse_query"]

QUERY_SEPARATOR = ";"
MAX_QUERY_PHRASES = 2


class QueryError(ValueError):
    """A query text that cannot be parsed (the message says how to write it)."""


def parse_query(text: str, max_phrases: int = MAX_QUERY_PHRASES) -> List[str]:
    """``"blue mug; handle"`` -> ``["blue mug", "handle"]``; ``"mug"`` -> ``["mug"]``; blank -> ``[]`` (clears).

    Whitespace around phrases is dropped and inner runs of whitespace collapse to one space. Raises
    :class:`QueryError` for an empty phrase (``"mug;"``, ``"; handle"``) or more than ``max_phrases``.
    """
    if not isinstance(text, str) or not text.strip():
        return []
    phrases = [" ".join(part.split()) for part in text.split(QUERY_SEPARATOR)]
    if any(not p for p in phrases):
        raise QueryError(f"query {text.strip()!r} has an empty phrase; write 'object' or 'object; part'")
    if len(phrases) > max_phrases:
        raise QueryError(f"query {text.strip()!r} has {len(phrases)} phrases; at most {max_phrases} "
                         f"('object; part') are allowed")
    return phrases


def parse_object_part(text: str) -> Tuple[str, str]:
    """``"mug; handle"`` -> ``("mug", "handle")``: the grasping stage needs both halves (same rules as
    :func:`parse_query`, then exactly two phrases)."""
    if not isinstance(text, str) or QUERY_SEPARATOR not in text:
        raise QueryError(f"the query {text!r} has no part: write it as 'object; part', e.g. 'mug; handle'")
    phrases = parse_query(text, max_phrases=2)
    return phrases[0], phrases[1]
