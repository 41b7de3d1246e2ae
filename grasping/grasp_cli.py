"""``lerftogo-grasp``: ranked grasps on the part of an object, from a trained model or a simulated scene.

Examples::

    lerftogo-grasp --load-config outputs/mugs/lerftogo-cpu/RUN/config.yml --query "blue mug; handle" --output grasps/
    lerftogo-grasp --scene-gt outputs/mugs --query "blue mug; handle" --output grasps/
    lerftogo-grasp --scene-gt outputs/pasta --task "uncork the wine" --output grasps/   # LLM picks object; part
    lerftogo-grasp --load-config outputs/.../config.yml --queries - --output grasps/    # one query per line, typed

Writes ``grasps.npy`` (N, 17, best first), ``grasps.json`` (query, score parts, timings, provenance),
``scene_relevancy.ply``, ``object_mask.ply`` and ``top_down.png`` into ``--output``; with ``--queries``, into
``--output/NN-object-part/`` for the NN-th query, the model and scene cloud loaded once for all of them.
Exit status: 0 with grasps (for every query); 1 when the object is not found, no grasp exists, the LLM fails or
the results cannot be written (a full disk: nothing is left behind); 2 on bad input, the output folder's
writability included (checked before any work); 130 when interrupted.
"""

from __future__ import annotations

import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, List, Literal, Optional, Sequence, Tuple

import tyro
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from grasping.grasp_query import GraspQueryConfig, NoGraspError
from grasping.object_extraction import ObjectNotFoundError
from robot.cli_exit import EXIT_BAD_INPUT, EXIT_FAILURE, exit_with

__all__ = ["GraspCliArgs", "entrypoint", "main", "query_folder"]


@dataclass
class GraspCliArgs:
    output: Path
    """Folder for the results (created; must be empty unless --overwrite)."""
    load_config: Optional[Path] = None
    """config.yml of a trained lerftogo model (as written by ns-train)."""
    scene_gt: Optional[Path] = None
    """Output folder of lerftogo-sim-capture: query its ground truth (oracle rules, no NeRF)."""
    query: Optional[str] = None
    """'object; part', e.g. 'mug; handle'."""
    queries: Optional[Path] = None
    """A file of queries, one 'object; part' per line ('-': standard input, read line by line as typed; blank lines
    and '#' comments skipped). The model loads once; query NN writes into OUTPUT/NN-object-part/."""
    task: Optional[str] = None
    """A task in words ('uncork the wine'): an LLM chooses the object and part (see lerftogo-task)."""
    objects: Optional[str] = None
    """Comma-separated list of the scene's objects ('blue mug, white mug, teapot'): the LLM chooses among them for
    --task, and on a trained model (--load-config) object extraction uses them to tell look-alike neighbours apart
    (default: the scene's own list when it is simulated; a real capture has none)."""
    llm_base_url: Optional[str] = None
    """OpenAI-compatible API root for --task; unset: $OPENAI_BASE_URL."""
    llm_model: Optional[str] = None
    llm_api_key: Optional[str] = None
    planner: str = "antipodal"
    """Grasp planner: antipodal (built in), contact-graspnet (cgn-pytorch, installed by scripts/install.sh) or
    graspnet (needs graspnet-baseline and its checkpoint)."""
    semantics: Literal["part", "object-times-part", "geometric"] = "part"
    """part: the paper's method; object-times-part / geometric: its ablations."""
    all_instances: bool = False
    """Extract every instance that matches the object phrase (grasps are planned on the best one)."""
    semantic_weight: float = 0.95
    """s = w * semantic + (1 - w) * geometric."""
    min_relevancy: Optional[float] = None
    """Best object relevancy below which the object counts as absent (default: the scene's, by feature type)."""
    cloud_max_views: int = 0
    """Training views rendered for the scene cloud (0 = all; on a CPU with a NeRF, 8-16 keeps it to a minute
    or two, at the cost of missing surfaces only few views see)."""
    top_k: int = 5
    """Grasps listed on the console."""
    overwrite: bool = False


def _load_scene(args: GraspCliArgs):
    from grasping.scene import load_grasp_scene
    from grasping.task_planner.cli import split_objects

    return load_grasp_scene(args.load_config, args.scene_gt, split_objects(args.objects) if args.objects else None)


def resolve_query(args: GraspCliArgs, scene_objects: List[str], console: Console) -> Tuple[str, str, Optional[dict]]:
    """(object, part, llm provenance) from --query or --task (``main`` checks that exactly one is given)."""
    from lerftogo_method.query_text import parse_object_part

    if args.query is not None:
        obj, part = parse_object_part(args.query)
        return obj, part, None
    from grasping.task_planner import LLMPlannerConfig
    from grasping.task_planner.cli import split_objects

    objects = split_objects(args.objects) if args.objects else scene_objects
    if not objects:
        raise ValueError("--task needs the scene's objects: pass --objects 'a, b, c' (the scene has no manifest)")
    config = LLMPlannerConfig()
    if args.llm_base_url:
        config.base_url = args.llm_base_url
    if args.llm_model:
        config.model = args.llm_model
    if args.llm_api_key:
        config.api_key = args.llm_api_key
    planner = config.setup()
    with console.status(f"asking {config.model} which object and part '{args.task}' needs"):
        plan = planner.plan(args.task, list(objects))
    console.print(f"LLM plan: action [bold]{escape(plan.action)}[/bold], query [bold]{escape(plan.query)}[/bold] "
                  f"({plan.votes['object_part'][(plan.object, plan.part)]}/{plan.num_samples} votes)", highlight=False)
    return plan.object, plan.part, {"task": args.task, "objects": list(objects), "action": plan.action, "query": plan.query,
                                    "model": config.model, "num_valid": plan.num_valid, "num_samples": plan.num_samples}


def _query_lines(source: Path) -> Iterator[str]:
    """Queries of a ``--queries`` file (``-``: standard input, yielded as each line arrives, with a prompt on a
    terminal); blank lines and ``#`` comments are skipped."""
    def lines() -> Iterator[str]:
        if str(source) != "-":
            yield from Path(source).read_text().splitlines()
            return
        while True:
            if sys.stdin.isatty():
                print("query ('object; part', Ctrl-D ends)> ", end="", flush=True)
            line = sys.stdin.readline()
            if not line:
                return
            yield line

    for line in lines():
        text = line.split("#", 1)[0].strip()
        if text:
            yield text


def query_folder(output: Path, index: int, obj: str, part: str) -> Path:
    """``OUTPUT/NN-object-part`` for the ``index``-th (1-based) query of ``--queries``."""
    slug = re.sub(r"[^a-z0-9]+", "-", f"{obj} {part}".lower()).strip("-")[:60] or "query"
    return Path(output) / f"{index:02d}-{slug}"


def _print_result(console: Console, result, top_k: int, out: Path) -> None:
    table = Table(title=f"top {min(top_k, len(result.grasps))} of {len(result.grasps)} grasps")
    for col in ("rank", "score", "semantic", "geometric", "points", "width (mm)", "centre (m)"):
        table.add_column(col, justify="right")
    r = result.ranked
    for i in range(min(top_k, len(result.grasps))):
        g = result.grasps[i]
        table.add_row(str(i + 1), f"{r.score[i]:.3f}", f"{r.semantic[i]:.3f}", f"{r.geometric[i]:.3f}", str(int(r.num_points[i])),
                      f"{g[1] * 1000:.0f}", " ".join(f"{x:+.3f}" for x in g[13:16]))
    console.print(table)
    stages = ", ".join(f"{k.removesuffix('_s').replace('_', ' ')} {v:.1f} s" for k, v in result.timings.items() if "." not in k)
    console.print(f"{escape(stages)}; written to {escape(str(out))}", highlight=False, soft_wrap=True)


def main(args: GraspCliArgs, console: Optional[Console] = None) -> int:
    from grasping.grasp_export import ResultWriteError, check_destination, write_grasp_result
    from grasping.grasp_query import run_grasp_query
    from grasping.scene_cloud import cached_scene_cloud
    from grasping.task_planner import LLMPlannerError
    from grasping.ranking import RankingConfig
    from lerftogo_method.query_text import parse_object_part

    console = console or Console(width=120)
    err = Console(width=120, stderr=True)

    def fail(message: str, code: int) -> int:
        err.print(f"[bold red]error:[/bold red] {escape(message)}", highlight=False, soft_wrap=True)
        return code

    out = Path(args.output)
    try:
        check_destination(out, overwrite=args.overwrite)  # before the slow work, not after it
    except (FileExistsError, PermissionError) as e:
        return fail(str(e), EXIT_BAD_INPUT)
    if not 0.0 <= args.semantic_weight <= 1.0:
        return fail(f"--semantic-weight must lie in [0, 1], got {args.semantic_weight}", EXIT_BAD_INPUT)
    if sum(x is not None for x in (args.query, args.task, args.queries)) != 1:
        return fail("give exactly one of --query 'object; part', --queries FILE or --task 'what to do'", EXIT_BAD_INPUT)
    if args.query is not None:  # a malformed query fails before the (slow) scene is loaded
        try:
            parse_object_part(args.query)
        except ValueError as e:
            return fail(str(e), EXIT_BAD_INPUT)
    if args.queries is not None and str(args.queries) != "-" and not Path(args.queries).is_file():
        return fail(f"--queries {args.queries} is not a file (give '-' to type the queries)", EXIT_BAD_INPUT)
    t0 = time.perf_counter()
    try:
        with console.status("loading the scene"):
            scene = _load_scene(args)
        first = None if args.queries is not None else resolve_query(args, scene.object_names(), console)
    except (ValueError, FileNotFoundError) as e:
        return fail(str(e), EXIT_BAD_INPUT)
    except LLMPlannerError as e:
        return fail(str(e), EXIT_FAILURE)
    t_load = time.perf_counter() - t0
    config = GraspQueryConfig(planner=args.planner, semantics=args.semantics,
                              ranking=RankingConfig(semantic_weight=args.semantic_weight, geometric_weight=1 - args.semantic_weight))
    config.extraction.all_instances = args.all_instances
    config.extraction.min_relevancy = args.min_relevancy
    config.cloud.max_views = args.cloud_max_views
    provenance = {"load_config": str(args.load_config) if args.load_config else None,
                  "scene_gt": str(args.scene_gt) if args.scene_gt else None, "planner": args.planner,
                  "llm": first[2] if first else None}

    def one(obj: str, part: str, folder: Path, cloud, timings: dict) -> int:
        console.print(f"scene [bold]{escape(scene.name)}[/bold] ({escape(scene.feature_source)}); query "
                      f"[bold]{escape(obj)}; {escape(part)}[/bold]", highlight=False)
        status = console.status("")
        status.start()
        try:
            result = run_grasp_query(scene, obj, part, config, cloud=cloud,
                                     progress=lambda stage: status.update(stage.replace("_", " ")))
        except (ObjectNotFoundError, NoGraspError) as e:
            return fail(str(e), EXIT_FAILURE)
        except ValueError as e:
            return fail(str(e), EXIT_BAD_INPUT)
        finally:
            status.stop()
        result.timings.update(timings)
        try:
            write_grasp_result(result, folder, provenance=provenance, overwrite=args.overwrite)
        except FileExistsError as e:  # appeared while the query ran
            return fail(str(e), EXIT_BAD_INPUT)
        except ResultWriteError as e:
            return fail(str(e), EXIT_FAILURE)
        _print_result(console, result, args.top_k, folder)
        return 0

    if first is not None:
        return one(first[0], first[1], out, None, {"load_scene_s": t_load})
    t1 = time.perf_counter()
    try:
        with console.status("scene cloud"):
            cloud = cached_scene_cloud(scene, config.cloud)[0]
    except ValueError as e:
        return fail(str(e), EXIT_BAD_INPUT)
    timings = {"load_scene_s": t_load, "scene_cloud_s": time.perf_counter() - t1}  # once, for the first result
    codes = []
    for text in _query_lines(args.queries):
        try:
            obj, part = parse_object_part(text)
        except ValueError as e:
            codes.append(fail(str(e), EXIT_BAD_INPUT))
            continue
        t = time.perf_counter()
        codes.append(one(obj, part, query_folder(out, len(codes) + 1, obj, part), cloud, timings))
        console.print(f"query {len(codes)} took {time.perf_counter() - t:.1f} s", highlight=False)
        if codes[-1] == 0:
            timings = {}  # written into the first grasps.json there is: later ones did not pay for the load
    if not codes:
        return fail(f"--queries {args.queries} holds no query", EXIT_BAD_INPUT)
    done = sum(c == 0 for c in codes)
    if done < len(codes):
        err.print(f"{done} of {len(codes)} queries gave grasps", highlight=False)
    return 0 if done == len(codes) else max(codes)


def entrypoint(argv: Optional[Sequence[str]] = None) -> None:
    exit_with(lambda: main(tyro.cli(GraspCliArgs, args=argv, description=__doc__)))


if __name__ == "__main__":
    entrypoint()
