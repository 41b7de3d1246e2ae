"""The task planner: turn a task ("uncork the wine") into a primitive and an (object, part) pair with an LLM.

This is the paper's "Integration with an LLM Planner" (Sec. V) and its appendix "LLM Interface":

1. :func:`~grasping.task_planner.prompt.build_prompt` fills the paper's few-shot prompt with the scene's object list and the task.
2. :class:`~grasping.task_planner.client.ChatCompletionsClient` sends it to an OpenAI-compatible chat-completions endpoint
   (``POST {base_url}/chat/completions``), **one request per sample, sequentially** — ``n`` is not sent,
   because many OpenAI-compatible servers ignore or reject it. Sampling is stochastic
   (``temperature=0.7`` by default), otherwise seven samples would be one answer seven times.
3. :func:`~grasping.task_planner.answers.parse_answer` reads each completion. The prompt ends in ``Basic action: `` so a completion
   usually starts with the bare action (``grasp``); full lines (``Basic Action:grasp``) are accepted too.
   The object must be one of the scene's objects (case-insensitive, quotes and extra whitespace
   ignored); anything else makes the answer *invalid*, with the reason. Nothing is guessed or
   fuzzy-matched: a wrong object is a wrong answer.
4. :func:`~grasping.task_planner.vote.aggregate` votes over the valid answers, separately for the action, for the (object, part)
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


from grasping.task_planner.answers import ParsedAnswer, normalize_action, parse_answer
from grasping.task_planner.client import ChatCompletionsClient
from grasping.task_planner.planner import LLMPlanner, LLMPlannerConfig
from grasping.task_planner.prompt import ACTIONS, DEFAULT_BASE_URL, DEFAULT_MODEL, PROMPT_TEMPLATE, build_prompt
from grasping.task_planner.vote import (LLMEndpointError, LLMPlannerError, NoValidAnswerError, TaskPlan, TiedVoteError, Vote,
                                        aggregate, vote)

__all__ = [
    "ACTIONS", "DEFAULT_BASE_URL", "DEFAULT_MODEL", "PROMPT_TEMPLATE", "ChatCompletionsClient", "LLMEndpointError",
    "LLMPlanner", "LLMPlannerConfig", "LLMPlannerError", "NoValidAnswerError", "ParsedAnswer", "TaskPlan", "TiedVoteError",
    "Vote", "aggregate", "build_prompt", "normalize_action", "parse_answer", "vote",
]
