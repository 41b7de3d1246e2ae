"""``lerftogo-task``: ask an LLM which primitive, object and part a task needs (the paper's planner).

Example: lerftogo-task --task "uncork the wine" --objects "wine, saucepan, corkscrew"

The endpoint is any OpenAI-compatible chat-completions API (OpenAI, vLLM, llama.cpp server, Ollama's
``/v1``...). Defaults come from ``OPENAI_BASE_URL``, ``OPENAI_MODEL`` and ``OPENAI_API_KEY``.
Exit status: 0 with a plan, 1 when the endpoint fails, misses the ``--timeout-s`` deadline, no answer is
valid or the vote ties (a tie is never guessed), 2 on bad arguments, 130 when interrupted.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence

import tyro
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from grasping.task_planner import (
    LLMPlannerConfig,
    LLMPlannerError,
    TaskPlan,
    build_prompt,
)
from robot.cli_exit import exit_with


@dataclass
class TaskCliArgs:
    task: str
    """What the robot should do, e.g. "uncork the wine" (inserted into "How can I safely ...?")."""
    objects: str
    """The scene's objects, comma-separated, e.g. "wine, saucepan, corkscrew"."""
    base_url: Optional[str] = None
    """OpenAI-compatible API root; unset: $OPENAI_BASE_URL, else https://api.openai.com/v1."""
    model: Optional[str] = None
    """Model name; unset: $OPENAI_MODEL, else gpt-4o-mini."""
    api_key: Optional[str] = None
    """API key; unset: $OPENAI_API_KEY (most local servers need none)."""
    samples: int = 7
    """Completions to vote over, one request each."""
    temperature: float = 0.7
    timeout_s: float = 120.0
    """Deadline in seconds for the whole vote: every sample and retry."""
    max_retries: int = 3
    """Retries per request on connection errors, HTTP 429 and 5xx (while the deadline allows)."""
    show_prompt: bool = False
    """Print the prompt sent to the LLM."""
    show_answers: bool = False
    """Print every raw answer and how it was read."""


def split_objects(text: str) -> List[str]:
    """``"wine, saucepan ,corkscrew"`` -> ``['wine', 'saucepan', 'corkscrew']`` (duplicates dropped)."""
    names: List[str] = []
    seen = set()
    for name in (part.strip() for part in text.split(",")):
        if name and name.lower() not in seen:
            seen.add(name.lower())
            names.append(name)
    if not names:
        raise ValueError(f"--objects {text!r} names no objects; give them comma-separated, e.g. \"wine, corkscrew\"")
    return names


def make_config(args: TaskCliArgs) -> LLMPlannerConfig:
    config = LLMPlannerConfig(
        num_samples=args.samples, temperature=args.temperature, timeout_s=args.timeout_s, max_retries=args.max_retries
    )
    if args.base_url:
        config.base_url = args.base_url
    if args.model:
        config.model = args.model
    if args.api_key:
        config.api_key = args.api_key
    return config


def _fmt(candidate: object) -> str:
    return "; ".join(candidate) if isinstance(candidate, tuple) else str(candidate)


def print_plan(plan: TaskPlan, console: Console) -> None:
    """The plan, its vote counts, ties, missing majorities and invalid answers."""
    n, votes = plan.num_samples, plan.votes
    e = lambda value: escape(str(value))  # noqa: E731 - model output is never rich markup

    def line(label: str, value: str, note: str = "") -> None:
        console.print(f"[bold green]{label:<7}[/bold green] {e(value)}{note}", highlight=False, soft_wrap=True)

    line("task", plan.task)
    line("action", plan.action, f"  ({votes['action'][plan.action]}/{n} votes)")
    line("object", plan.object)
    line("part", plan.part, f"  ({votes['object_part'][(plan.object, plan.part)]}/{n} votes for the pair)")
    if plan.place is not None:
        line("place", plan.place, f"  ({votes['place'][plan.place]}/{n} votes)")
    line("query", plan.query)

    table = Table(title="votes")
    table.add_column("vote")
    table.add_column("candidate")
    table.add_column("count", justify="right")
    for key, label in (("action", "action"), ("object_part", "object; part"), ("place", "place")):
        for candidate, count in votes[key].most_common():
            table.add_row(label, e(_fmt(candidate)), str(count))
    console.print(table)
    console.print(f"{plan.num_valid} valid of {n} answers; {plan.requests} request{'s' if plan.requests != 1 else ''}, "
                  f"{plan.retries} {'retry' if plan.retries == 1 else 'retries'}", highlight=False)

    for key, ok in plan.majority.items():
        if not ok:
            console.print(f"[yellow]no majority[/yellow] for the {key.replace('_', ' ')}: the winner has "
                          f"{max(votes[key].values())} of {n} votes", highlight=False, soft_wrap=True)
    for raw, reason in plan.invalid:
        shown = " ".join(raw.split())
        shown = shown if len(shown) <= 80 else shown[:77] + "..."
        console.print(f"[red]invalid[/red] answer {e(repr(shown))}: {e(reason)}", highlight=False, soft_wrap=True)


def main(args: TaskCliArgs, console: Optional[Console] = None, err_console: Optional[Console] = None) -> int:
    console = console or Console(width=120)
    err_console = err_console or Console(width=120, stderr=True)
    try:
        objects = split_objects(args.objects)
        if args.show_prompt:
            console.rule("prompt")
            console.print(build_prompt(args.task, objects), markup=False, highlight=False, soft_wrap=True)
            console.rule()
        planner = make_config(args).setup()
    except (ValueError, TypeError) as err:
        err_console.print(f"[bold red]error:[/bold red] {escape(str(err))}", highlight=False, soft_wrap=True)
        return 2

    def on_answer(i: int, raw: str) -> None:
        if args.show_answers:
            console.print(f"answer {i + 1}/{planner.config.num_samples}: {raw!r}", markup=False, highlight=False)

    try:
        with console.status(f"asking {planner.config.model} at {planner.client.url} for {planner.config.num_samples} answers"):
            plan = planner.plan(args.task, objects, on_answer=on_answer)
    except LLMPlannerError as err:  # endpoint failures, NoValidAnswerError, TiedVoteError
        err_console.print(f"[bold red]error:[/bold red] {escape(str(err))}", highlight=False, soft_wrap=True)
        return 1
    print_plan(plan, console)
    return 0


def entrypoint(argv: Optional[Sequence[str]] = None) -> None:
    exit_with(lambda: main(tyro.cli(TaskCliArgs, args=argv, description=__doc__)))


if __name__ == "__main__":
    entrypoint()
