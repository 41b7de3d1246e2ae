"""The paper's few-shot prompt (appendix "LLM Interface") and the actions it names."""

from __future__ import annotations

import re
from typing import List, Sequence, Tuple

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


