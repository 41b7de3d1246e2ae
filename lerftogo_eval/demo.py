"""``lerftogo-demo``: the whole pipeline on one shipped scene, on a CPU, in about five minutes.

simulated capture of the scene -> ``cpu-fast`` ``lerftogo`` training (oracle features) -> the query on the
trained NeRF (object extraction, part query, grasps) -> best feasible grasp (UR5 motion planner) ->
executed in MuJoCo -> report and picture. With a trained model already in ``--output`` (from an earlier
demo with the same scene and capture) it skips capture and training and only queries.

It is ``lerftogo-bench`` on a one-query suite, so the files are the benchmark's: ``report.md``,
``report.json``, ``figures/<scene>.png`` and ``scenes/<scene>/`` (capture, model, result). The grasp is
judged on the scene's meshes when the object phrase names one object of the scene (its query or id) and
the part is one of that object's parts; otherwise only the simulation's outcome is reported.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Dict, Literal, Optional, Tuple

import tyro
from rich.console import Console

from lerftogo_eval.plan import (MAIN_VARIANT, BenchConfig, BenchError, CaptureSettings, make_plan,
                                quiet_dependency_warnings)
from lerftogo_eval.runner import run_bench
from lerftogo_eval.suite import BenchQuery, BenchSuite, canonical_part
from lerftogo_method.query_text import parse_object_part
from robot.cli_exit import exit_with
from robot.sim.scene import Scene, SceneError, load_scene

__all__ = ["DemoConfig", "entrypoint", "main"]

CONSOLE = Console(width=120)


@dataclasses.dataclass
class DemoConfig:
    output: Path = Path("outputs/demo")
    """Where the capture, the trained model, the report and the picture go."""
    scene: str = "mugs"
    """A shipped scene name or a scene JSON file."""
    query: str = "blue mug; handle"
    """``object; part``."""
    profile: Literal["cpu-fast", "paper"] = "cpu-fast"
    """Training profile (``paper`` needs a GPU and the OpenCLIP / DINO / ZoeDepth weights)."""
    max_steps: Optional[int] = None
    """Override the profile's training steps."""
    capture: CaptureSettings = dataclasses.field(default_factory=CaptureSettings)
    feasibility_points: Literal["scene-cloud", "meshes"] = "scene-cloud"
    """What the motion planner checks against: the NeRF's point cloud, or the simulated objects' surfaces."""
    threads: Optional[int] = None
    """torch CPU threads (default: torch's choice)."""


def _expectation(scene: Scene, phrase: str, part: str) -> Tuple[Optional[str], Optional[str]]:
    """The object id the phrase names (its query or id, or the only object of that kind) and the part's
    canonical name on it; None where the phrase is ambiguous or unknown."""
    p = " ".join(phrase.lower().replace("_", " ").split())
    exact = [o.id for o in scene.objects if p in (o.query.lower(), o.id.replace("_", " "))]
    by_kind = [o.id for o in scene.objects if p == o.kind.replace("_", " ")]
    ids = exact or by_kind
    if len(ids) != 1:
        return None, None
    try:
        return ids[0], canonical_part(scene, ids[0], part)
    except KeyError:
        return ids[0], None


def _summary(report: Dict[str, Any], output: Path, wall: float, console: Console) -> None:
    rec = next((r for r in report["queries"] if r["variant"] == MAIN_VARIANT), None)
    scene = report["header"]["scenes"][0]
    info = report["scenes"][scene]
    t = info["timings"]
    console.rule("[bold]LERF-TOGO demo")
    console.print(f"features: {report['header']['feature_note']}")
    if info.get("reused_model"):
        console.print(f"model: reused {info['model_config']} (capture and training skipped)")
    else:
        console.print(f"model: trained {info['model_config']}")
    if rec is None:
        console.print("[red]the query did not run[/red]")
        return
    ex = rec.get("execution")
    if rec.get("error"):
        console.print(f"query '{rec['object']}; {rec['part']}': [red]{rec['error']}[/red]")
    elif ex is None:
        why = "; ".join(f"{r} ({n})" for r, n in rec["infeasible"]["reasons"])
        console.print(f"query '{rec['object']}; {rec['part']}': {rec['num_grasps']} grasps, [yellow]none feasible "
                      f"for the arm[/yellow] against the {report['header']['feasibility_points']} ({why}); nothing executed")
    else:
        lifted = "[green]lifted[/green]" if rec["lifted"] else "[yellow]not lifted[/yellow]"
        touched = ", ".join(f"{o}/{p}" for o, p in ex["touched_parts"]) or "nothing"
        console.print(f"query '{rec['object']}; {rec['part']}': grasp {rec['selected_index']} of {rec['num_grasps']} "
                      f"executed, {lifted}: {ex['reason']} (touched {touched})")
    if rec["correct_object"] is not None:
        judged = f"{rec['judged']} grasp" if rec.get("judged") else "no grasp to judge"  # a failed query has none
        console.print(f"judged on the meshes: correct object {'yes' if rec['correct_object'] else 'no'}, correct part "
                      f"{'yes' if rec['correct_part'] else 'no'} ({judged})")
    reused = {"capture": info.get("reused_capture"), "training": info.get("reused_model"),
              "scene cloud": info.get("reused_cloud")}
    stages = {"capture": t.get("capture_s"), "training": t.get("training_s"), "scene load": t.get("scene_setup_s"),
              "scene cloud": t.get("scene_cloud_s"), "query": rec["timings"].get("total_s")}
    console.print("timings: " + ", ".join(f"{k} {'reused' if reused.get(k) else f'{v:.0f} s'}"
                                          for k, v in stages.items() if v is not None) + f"; total {wall:.0f} s")
    console.print(f"report: {output / 'report.md'} (and report.json)")
    if info.get("figure"):
        console.print(f"picture: {output / info['figure']}")


def main(config: DemoConfig, console: Console = CONSOLE) -> int:
    start = time.perf_counter()
    try:
        obj, part = parse_object_part(config.query)
        scene = load_scene(config.scene)
        expect_object, expect_part = _expectation(scene, obj, part)
        query = BenchQuery(scene.name, obj, part, expect_object, expect_part)
        suite = BenchSuite(name="demo", scenes={scene.name: scene}, queries=[query],
                           description=f"lerftogo-demo: '{config.query}' on {scene.name}")
        bench = BenchConfig(suite="demo", output=config.output, field="nerf", profile=config.profile, ablations="none",
                            max_steps=config.max_steps, capture=config.capture, threads=config.threads, llm=False,
                            resume=False, feasibility_points=config.feasibility_points)
        plan = make_plan(bench, suite)
    except (ValueError, SceneError, BenchError) as err:
        console.print(f"[bold red]error:[/bold red] {err}")
        return 2
    if expect_object is None:
        console.print(f"[dim]'{obj}' does not name exactly one object of {scene.name}: the grasp is not judged[/dim]")
    report = run_bench(plan, console)
    _summary(report, config.output, time.perf_counter() - start, console)
    return 0


def entrypoint() -> None:
    quiet_dependency_warnings()
    exit_with(lambda: main(tyro.cli(DemoConfig, description=__doc__)))  # Ctrl-C: 130, no traceback


if __name__ == "__main__":
    entrypoint()
