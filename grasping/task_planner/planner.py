"""The planner: prompt, samples, answers, vote -> a :class:`~grasping.task_planner.vote.TaskPlan`."""

from __future__ import annotations

import time
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from typing import Any, Callable, List, Optional, Sequence

from grasping.task_planner.prompt import DEFAULT_BASE_URL, DEFAULT_MODEL, build_prompt
from grasping.task_planner.vote import LLMEndpointError, NoValidAnswerError, TaskPlan, TiedVoteError, aggregate, vote
from grasping.task_planner.client import ChatCompletionsClient, _env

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

