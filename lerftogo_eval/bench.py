"""``lerftogo-bench``: the paper's part-oriented grasping evaluation on simulated scenes.

For each scene of a suite (:mod:`lerftogo_eval.suite`)::

    simulated capture -> lerftogo training (--field nerf) -> scene cloud -> for each query and variant:
    object extraction, part query, grasps -> best feasible grasp (UR5 motion planner, from the home pose)
    -> executed in MuJoCo -> judged on the scene's meshes (correct object, correct part, lifted)

``--field oracle`` skips training and runs the grasping stage on the ground-truth scene (the oracle
extractors' rules applied to the meshes); the capture is then only used for its ground truth and camera
poses (the scene cloud is rendered from the meshes at those poses), so a small one is enough. Oracle
results are never CLIP results: the report's header says which features stand behind every number.

Variants (``--ablations`` adds the paper's comparisons to the always-run ``lerftogo``): ``no-object-mask``
(object x part relevancy, no flood fill), ``geometric-only`` (the planner's most confident grasp on the
object mask), ``single-scale`` (one CLIP scale, ``--single-scale`` metres, for object and part: the
ConceptFusion-like baseline), ``gt-part`` (the part relevancy replaced by the ground truth: how far geometry
alone goes). ``llm-part`` runs when an LLM endpoint is given (``--llm-base-url`` or ``OPENAI_BASE_URL``): the
object and part come from each query's task through the paper's prompt and 7-sample vote
(:mod:`grasping.task_planner`). Every judged query gets the first stage at which the expected part was lost
(:mod:`lerftogo_eval.funnel`); ``report.md`` has the funnel per variant and a kind x part table. A random-scene
suite written by ``lerftogo-sim-scenes`` runs like a shipped one (``--suite DIR/suite.json``).

Output (``--output DIR``): ``report.json``, ``report.md``, ``figures/<scene>.png``, and per scene
``scenes/<scene>/`` with the capture, the trained model, the scene cloud and ``result.json``. A finished
scene (its ``result.json`` written for the same settings) is skipped on a rerun, so an interrupted run
continues where it stopped; a crashed scene keeps its capture, trained model and scene cloud. The header
records the code's commit: a long run keeps the modules it imported even if the working tree changes.

Exit status: 0 when the run finished, 2 on bad input (one sentence, before any work).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict

import tyro
from rich.console import Console

from lerftogo_eval.plan import CONSOLE, BenchConfig, BenchError, plan_run, quiet_dependency_warnings
from lerftogo_eval.runner import run_bench
from robot.cli_exit import exit_with

__all__ = ["entrypoint", "main"]


def _print_summary(report: Dict[str, Any], output: Path, console: Console) -> None:
    console.print(f"[bold]features:[/bold] {report['header']['feature_note']}")
    for v, s in report["summary"].items():
        if "skipped" in s:
            console.print(f"  {v:<15} skipped: {s['skipped']}")
            continue
        p = s["overall"]["percent"]
        console.print(f"  {v:<15} correct object {p['correct_object']} %  correct part {p['correct_part']} %  "
                      f"lifted {p['lifted']} %  ({s['overall']['queries']} queries)")
    console.print(f"wrote {output / 'report.json'} and {output / 'report.md'}")


def main(config: BenchConfig, console: Console = CONSOLE) -> int:
    try:
        plan = plan_run(config)
    except BenchError as err:
        console.print(f"[bold red]error:[/bold red] {err}")
        return 2
    report = run_bench(plan, console)
    _print_summary(report, config.output, console)
    return 0


def entrypoint() -> None:
    quiet_dependency_warnings()
    exit_with(lambda: main(tyro.cli(BenchConfig, description=__doc__)))  # Ctrl-C: 130, no traceback


if __name__ == "__main__":
    entrypoint()
