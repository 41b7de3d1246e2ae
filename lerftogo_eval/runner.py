"""Running a benchmark: per scene, its assets, then every query and variant through the grasping stage, the
UR5's motion planner and MuJoCo, judged on the meshes, each with its failure-funnel stage.

For each scene of a suite::

    simulated capture -> lerftogo training (--field nerf) -> scene cloud -> for each query and variant:
    object extraction, part query, grasps -> best feasible grasp (UR5 motion planner, from the home pose)
    -> executed in MuJoCo -> judged on the scene's meshes (correct object, correct part, lifted) -> funnel stage

A finished scene (its ``result.json`` written for the same settings) is skipped on a rerun.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections import Counter
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from lerftogo_eval.assets import (RESULT_FORMAT, capture_scene, feature_extractors, jsonable, load_or_build_scene_cloud,
                                  scene_key, train_scene, write_json)
from lerftogo_eval.figure import FigureConfig, png_bytes, query_panel, scene_figure
from lerftogo_eval.funnel import FunnelConfig, FunnelRecord, QueryEvidence, failure_stage
from lerftogo_eval.judging import judge_grasps
from lerftogo_eval.plan import CONSOLE, GT_PART_VARIANT, LLM_VARIANT, MAIN_VARIANT, RunPlan
from lerftogo_eval.report import VARIANTS, build_report, write_report
from lerftogo_eval.suite import BenchQuery

__all__ = ["SceneRunner", "run_bench", "run_scene"]


def grasp_config(variant: str, single_scale: float, planner: str = "antipodal"):
    """The grasping stage's settings for a variant (everything else is the one default configuration)."""
    from grasping.grasp_query import GraspQueryConfig

    if variant == "no-object-mask":
        return GraspQueryConfig(semantics="object-times-part", planner=planner)
    if variant == "geometric-only":
        return GraspQueryConfig(semantics="geometric", planner=planner)
    return GraspQueryConfig(single_scale=single_scale if variant == "single-scale" else None, planner=planner)


def _plan_summary(plan: Any) -> Dict[str, Any]:
    return {"action": plan.action, "object": plan.object, "part": plan.part, "has_majority": plan.has_majority,
            "object_part_votes": [[list(k), n] for k, n in plan.votes.get("object_part", Counter()).most_common()],
            "invalid_answers": len(plan.invalid)}


def _short(reason: str) -> str:
    """A rejection reason without its where (``... at the grasp pose``, ``... on the approach``)."""
    return reason.split(" at ")[0].split(" on ")[0]


class SceneRunner:
    """One scene's grasping, planning, execution, judging and funnel, with everything built once per scene."""

    def __init__(self, plan: RunPlan, scene: str, capture_dir: Path, model_config: Optional[Path]) -> None:
        from grasping.ground_truth_scene import GroundTruthSceneConfig
        from robot.kinematics import RobotSetup
        from robot.motion_planning import MotionPlannerConfig
        from robot.sim.mujoco_execute import GraspExecutionConfig
        from robot.sim.mujoco_scene import build_world, settle
        from robot.sim.scene import load_scene

        self.plan, self.scene, self.timings = plan, scene, {}
        t = time.perf_counter()
        self.gt = GroundTruthSceneConfig().setup(capture_dir)
        if model_config is None:
            self.field_scene = self.gt
        else:
            from grasping.nerf_scene import NerfSceneConfig

            self.field_scene = NerfSceneConfig().setup(model_config)
        self.timings["scene_setup_s"] = time.perf_counter() - t
        self.feature_source = self.field_scene.feature_source
        self.feature_extractors = feature_extractors(self.field_scene, plan.config.field)

        t = time.perf_counter()
        from grasping.scene_cloud import EmptySceneCloudError

        self.cloud_error: Optional[str] = None
        try:
            self.cloud, self.reused_cloud = load_or_build_scene_cloud(plan, self.field_scene)
        except EmptySceneCloudError as err:  # every query of the scene fails, the suite goes on
            self.cloud, self.reused_cloud, self.cloud_error = None, False, f"{type(err).__name__}: {err}"
        self.timings["scene_cloud_s"] = time.perf_counter() - t

        t = time.perf_counter()
        self.sim_scene = load_scene(capture_dir)
        self.execution = GraspExecutionConfig()
        self.world = build_world(self.sim_scene, self.execution.physics)
        settle(self.world, self.execution.settle_time)
        if plan.config.feasibility_points == "meshes":
            from robot.sim.scene import scene_surface_points

            obstacles = scene_surface_points(self.sim_scene)
        else:
            obstacles = self.cloud.points if self.cloud is not None else np.zeros((0, 3))
        self.motion = MotionPlannerConfig().setup(obstacles)
        self.q_start = np.asarray(RobotSetup().home_q, dtype=float)
        self.executor = _TimedSimExecutor(self.sim_scene, self.execution, self.world)
        self.timings["sim_setup_s"] = time.perf_counter() - t
        self.panels: List[Any] = []
        self.llm_failed: Optional[str] = None
        self.funnel = FunnelConfig()

    # -- selection and execution --------------------------------------------------------------
    def _select_and_execute(self, grasps: np.ndarray, object_points: Optional[np.ndarray], timings: Dict[str, float]):
        """The shared execution path (:func:`robot.grasp_execution.select_and_execute`, one attempt: the paper
        executes one grasp): the best feasible grasp, its outcome, and why each grasp tried before it was refused."""
        from robot.grasp_execution import select_and_execute

        t = time.perf_counter()
        done = select_and_execute(grasps, self.motion, self.q_start, self.executor, object_points=object_points)
        total = time.perf_counter() - t
        timings["execution_s"] = self.executor.seconds
        timings["motion_planning_s"] = total - self.executor.seconds
        self.executor.seconds = 0.0
        return done.executed_index, done.outcome, dict(done.refused)

    def _feasible(self, grasps: np.ndarray, object_points: Optional[np.ndarray]) -> Callable[[List[int]], List[Tuple[bool, str]]]:
        """For the funnel: whether the arm could execute given ranked grasps (planner, then the simulator's check)."""
        from robot.sim.mujoco_execute import GraspPose, pre_check

        def plan(indices: List[int]) -> List[Tuple[bool, str]]:
            out = []
            for i in indices:
                p = self.motion.plan_grasp(grasps[i], self.q_start, object_points=object_points)
                why = None if not p.feasible else pre_check(GraspPose.from_row(grasps[i]), self.execution)
                out.append((p.feasible and why is None, p.reason if not p.feasible else (why or "ok")))
            return out
        return plan

    def _gt_part(self, query: BenchQuery) -> Callable[[np.ndarray], np.ndarray]:
        """The ``gt-part`` variant's part relevancy: 1 on the expected part, 0 elsewhere (judged on the meshes)."""
        from lerftogo_eval.funnel import _on_part

        return lambda pts: _on_part(self.gt, pts, query.expect_object, query.expect_part, self.funnel.label_distance).astype(float)

    # -- one query ----------------------------------------------------------------------------
    def run_query(self, query: BenchQuery, variant: str, say: Callable[[str], None]) -> Optional[Dict[str, Any]]:
        """The record of one query in one variant (None when the variant cannot run it)."""
        from grasping.grasp_query import NoGraspError, run_grasp_query
        from grasping.object_extraction import ObjectNotFoundError

        rec: Dict[str, Any] = {"scene": query.scene, "variant": variant, "object": query.object, "part": query.part,
                               "expect_object": query.expect_object, "expect_part": query.expect_part, "task": query.task,
                               "correct_object": False, "correct_part": False, "lifted": None, "success": False,
                               "error": None, "timings": {}}
        judged_query = query.expect_object is not None
        if judged_query:
            rec["expect_kind"] = self.sim_scene.object(query.expect_object).kind
        if not judged_query:
            rec["correct_object"] = rec["correct_part"] = None
        if variant == GT_PART_VARIANT and not judged_query:
            return None
        t_query = time.perf_counter()
        if variant == LLM_VARIANT and not query.task:
            return None
        if self.cloud_error is not None:
            rec["error"] = self.cloud_error
            if judged_query:
                rec["funnel"] = FunnelRecord("coverage", f"the scene cloud is empty ({self.cloud_error})").to_dict()
            return rec
        if variant == LLM_VARIANT:
            if self.llm_failed:
                rec["error"] = f"LLM not asked: {self.llm_failed}"
                return rec
            from grasping.task_planner import LLMEndpointError, NoValidAnswerError, TiedVoteError

            say("LLM planning")
            t = time.perf_counter()
            try:
                llm_plan = self.plan.llm.plan(query.task, self.gt.object_names())
            except LLMEndpointError as err:
                self.llm_failed = str(err)
                rec["error"] = f"LLM endpoint failed: {err}"
                return rec
            except (NoValidAnswerError, TiedVoteError) as err:
                rec["error"] = f"no valid LLM answer: {err}"
                return rec
            finally:
                rec["timings"]["llm_s"] = time.perf_counter() - t
            rec["llm"] = _plan_summary(llm_plan)
            rec["object"], rec["part"] = llm_plan.object, llm_plan.part
        cfg = grasp_config(variant, self.plan.config.single_scale, self.plan.config.planner)
        override = self._gt_part(query) if variant == GT_PART_VARIANT else None
        result, partial = None, None
        try:
            result = run_grasp_query(self.field_scene, rec["object"], rec["part"], cfg, cloud=self.cloud, progress=say,
                                     part_relevancy_override=override)
        except ObjectNotFoundError as err:
            rec["error"] = f"{type(err).__name__}: {err}"
        except NoGraspError as err:
            rec["error"] = f"{type(err).__name__}: {err}"
            partial = err.partial
        rec["timings"]["total_s"] = time.perf_counter() - t_query
        if result is None:
            self._record_failure(rec, query, variant, partial)
            return rec
        rec["timings"].update(result.timings)
        grasps, ranked = result.grasps, result.ranked
        ex = result.extracted
        if ex is not None:
            rec["extraction"] = {"seed": ex.seed.tolist(), "seed_relevancy": ex.seed_relevancy, "object_scale_m": ex.scale,
                                 "num_object_points": int(len(ex.points))}
        if result.part is not None:
            rec["part_scale_m"] = getattr(result.part, "scale", None)
        say("motion planning and execution")
        obj_pts = None if ex is None else ex.points
        # what travels with the gripper on the lift: every point the proposals counted as the object's
        moving = None if ex is None else result.proposal_cloud.points[result.proposal_mask]
        idx, outcome, tried = self._select_and_execute(grasps, moving, rec["timings"])
        rec["num_grasps"] = int(len(grasps))
        rec["selected_index"] = idx
        rec["infeasible"] = {"count": len(tried),
                             "reasons": [[r, n] for r, n in Counter(_short(x) for x in tried.values()).most_common(3)]}
        judged = 0 if idx is None else idx
        rec["judged"] = "selected" if idx is not None else "top-ranked (no feasible grasp)"
        say("judging")
        t = time.perf_counter()
        verdicts = judge_grasps(self.gt, grasps[[judged, 0]], query.expect_object, query.expect_part, self.plan.config.judging)
        mine, top = verdicts
        if judged_query:
            rec["correct_object"] = bool(mine.correct_object)
            rec["correct_part"] = None if query.expect_part is None else bool(mine.correct_part)
        rec["top_ranked"] = {"correct_object": top.correct_object, "correct_part": top.correct_part}
        rec["contents"] = mine.to_dict()

        def parts(i: int) -> Dict[str, float]:
            return {"score": float(ranked.score[i]), "semantic": float(ranked.semantic[i]),
                    "geometric": float(ranked.geometric[i]), "points_in_volume": int(ranked.num_points[i])}

        rec["scores"] = {"selected": parts(judged), "top": parts(0)}
        if outcome is not None:
            rec["lifted"] = bool(outcome.lifted)
            rec["execution"] = {"reason": outcome.reason, "object_id": outcome.object_id, "part": outcome.part,
                                "lift_height_m": outcome.lift_height,
                                "touched_parts": [[tp.object_id, tp.part] for tp in outcome.touched_parts],
                                "start_overlap": outcome.start_overlap or None}
            if judged_query:
                rec["success"] = bool(outcome.lifted and outcome.object_id == query.expect_object
                                      and rec["correct_part"] is not False)
            else:
                rec["success"] = None
        elif not judged_query:
            rec["success"] = None
        if judged_query and query.expect_part is not None:
            ev = QueryEvidence(query.expect_object, query.expect_part, result.proposal_cloud.points,
                               None if result.semantics == "object-times-part" else result.proposal_mask,
                               True, None if ex is None else ex.seed, obj_pts,
                               None if result.part is None else result.part.relevancy, grasps, idx, tried,
                               bool(rec["success"]))
            rec["funnel"] = failure_stage(self.gt, ev, self._feasible(grasps, moving), self.funnel,
                                          self.plan.config.judging).to_dict()
        rec["timings"]["judging_s"] = time.perf_counter() - t
        rec["timings"]["total_s"] = time.perf_counter() - t_query
        if variant == MAIN_VARIANT and ex is not None:
            status = "infeasible" if outcome is None else ("lifted" if outcome.lifted else "not lifted")

            def word(b: Optional[bool]) -> str:
                return "-" if b is None else ("yes" if b else "no")

            verdict = (f"object {word(rec['correct_object'])} | part {word(rec['correct_part'])} | "
                       if judged_query else "not judged | ")
            lifted = "- (no feasible grasp)" if outcome is None else ("yes" if rec["success"] else f"no ({outcome.reason})")
            caption = [f"{rec['object']}; {rec['part']}", f"{verdict}lifted {lifted}"]
            self.panels.append(query_panel(ex.top_down, ex.points, ex.seed, grasps, judged, status, caption, FigureConfig()))
        return rec

    def _record_failure(self, rec: Dict[str, Any], query: BenchQuery, variant: str, partial: Any) -> None:
        """A query that produced no grasp: its funnel stage and, for the main variant, a figure panel."""
        if query.expect_object is None or query.expect_part is None:
            return
        if partial is None:  # the object was not found
            ev = QueryEvidence(query.expect_object, query.expect_part, self.cloud.points, object_found=False)
        else:
            ex = partial.extracted
            ev = QueryEvidence(query.expect_object, query.expect_part, partial.proposal_cloud.points, partial.proposal_mask,
                               True, None if ex is None else ex.seed, None if ex is None else ex.points,
                               None if partial.part is None else partial.part.relevancy, np.zeros((0, 17)))
            if variant == MAIN_VARIANT and ex is not None:
                rec["extraction"] = {"seed": ex.seed.tolist(), "seed_relevancy": ex.seed_relevancy, "object_scale_m": ex.scale,
                                     "num_object_points": int(len(ex.points))}
                caption = [f"{rec['object']}; {rec['part']}", "no grasp on the object mask"]
                self.panels.append(query_panel(ex.top_down, ex.points, ex.seed, np.zeros((0, 17)), None, "infeasible", caption))
        rec["funnel"] = failure_stage(self.gt, ev, None, self.funnel, self.plan.config.judging).to_dict()


class _TimedSimExecutor:
    """The simulator's executor on the scene's settled world, adding up its seconds for the record's timings."""

    def __init__(self, scene: Any, config: Any, world: Any) -> None:
        from robot.sim.execute_cli import SimGraspExecutor

        self.inner = SimGraspExecutor(scene, config)
        self.inner.world = world
        self.seconds = 0.0

    def refuse(self, grasp: np.ndarray) -> Optional[str]:
        return self.inner.refuse(grasp)

    def execute(self, grasp: np.ndarray, plan: Any) -> Any:
        t = time.perf_counter()
        out = self.inner.execute(grasp, plan)
        self.seconds += time.perf_counter() - t
        return out


def _stage_say(progress: Optional[Progress], task: Any, prefix: str) -> Callable[[str], None]:
    def say(stage: str) -> None:
        if progress is not None:
            progress.update(task, description=f"{prefix} [dim]{stage}[/dim]")
    return say


def run_scene(plan: RunPlan, scene: str, progress: Optional[Progress] = None, console: Console = CONSOLE) -> Dict[str, Any]:
    """Capture, train, query, execute and judge one scene; writes and returns its result."""
    c = plan.config
    scene_dir = c.output / "scenes" / scene
    scene_dir.mkdir(parents=True, exist_ok=True)
    t_scene = time.perf_counter()
    timings: Dict[str, float] = {}
    queries = plan.suite.runnable(scene)
    variants = [v for v in plan.variants if v not in plan.skipped_variants]
    work = [(q, v) for v in variants for q in queries if v != LLM_VARIANT or q.task]
    task = progress.add_task(f"{scene}", total=len(work)) if progress is not None else None
    say = _stage_say(progress, task, scene)

    t = time.perf_counter()
    capture_dir, reused_capture = capture_scene(plan, scene, scene_dir, say)
    timings["capture_s"] = time.perf_counter() - t
    model_config = None
    reused_model = False
    if c.field == "nerf":
        t = time.perf_counter()
        model_config, reused_model = train_scene(plan, scene, scene_dir, capture_dir, say)
        timings["training_s"] = time.perf_counter() - t
    say("scene setup")
    runner = SceneRunner(plan, scene, capture_dir, model_config)
    timings.update(runner.timings)
    records = []
    t = time.perf_counter()
    for q, v in work:
        prefix = f"{scene}: {q.phrase} [{v}]"
        rec = runner.run_query(q, v, _stage_say(progress, task, prefix))
        if rec is not None:
            records.append(rec)
            mark = (lambda b: "[green]yes[/green]" if b else ("[red]no[/red]" if b is False else "–"))
            stage = rec.get("funnel", {}).get("stage")
            lost = f"  [dim]lost at {stage}[/dim]" if stage not in (None, "none") else ""
            error = f"  ({escape(rec['error'])})" if rec["error"] else ""
            console.print(f"  {scene:<12} {escape(f'[{v}]'):<17} {escape(rec['object'] + '; ' + rec['part']):<32} "
                          f"object {mark(rec['correct_object'])}  part {mark(rec['correct_part'])}  "
                          f"lifted {mark(rec['success'])}  {rec['timings'].get('total_s', 0):5.1f} s{lost}{error}")
        if progress is not None:
            progress.advance(task)
    timings["queries_s"] = time.perf_counter() - t
    figure = None
    if runner.panels:
        t = time.perf_counter()
        title = f"{scene} | field {c.field}: {runner.feature_source} | {VARIANTS[MAIN_VARIANT]}"
        from robot.files import write_atomic

        write_atomic(c.output / "figures" / f"{scene}.png", png_bytes(scene_figure(runner.panels, title)))
        figure = f"figures/{scene}.png"
        timings["figure_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t_scene
    result = {"format": RESULT_FORMAT, "scene": scene, "key": scene_key(plan, scene), "field": c.field,
              "feature_source": runner.feature_source, "feature_extractors": runner.feature_extractors,
              "capture": str(capture_dir), "reused_capture": reused_capture,
              "model_config": None if model_config is None else str(model_config), "reused_model": reused_model,
              "figure": figure, "timings": timings, "num_cloud_points": 0 if runner.cloud is None else int(len(runner.cloud)),
              "reused_cloud": runner.reused_cloud, "kinds": {o.id: o.kind for o in runner.sim_scene.objects},
              "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"), "queries": records}
    write_json(scene_dir / "result.json", result)
    if progress is not None:
        progress.remove_task(task)
    return result


def _stored_result(plan: RunPlan, scene: str) -> Optional[Dict[str, Any]]:
    path = plan.config.output / "scenes" / scene / "result.json"
    if not plan.config.resume or not path.is_file():
        return None
    try:
        result = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    return result if result.get("key") == jsonable(scene_key(plan, scene)) else None


def run_bench(plan: RunPlan, console: Console = CONSOLE) -> Dict[str, Any]:
    """Run (or resume) every scene of the plan and write the reports; returns ``report.json``'s content."""
    c = plan.config
    if c.threads:
        import torch

        torch.set_num_threads(c.threads)
    c.output.mkdir(parents=True, exist_ok=True)
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    results: Dict[str, Dict[str, Any]] = {}
    resumed: List[str] = []
    columns = (TextColumn("[bold blue]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
               TimeElapsedColumn())
    with Progress(*columns, console=console, disable=not c.progress, transient=True) as progress:
        overall = progress.add_task("scenes", total=len(plan.suite.scenes))
        for scene in plan.suite.scenes:
            stored = _stored_result(plan, scene)
            if stored is not None:
                results[scene] = stored
                resumed.append(scene)
                console.print(f"[dim]{scene}: finished in an earlier run, skipped[/dim]")
            else:
                results[scene] = run_scene(plan, scene, progress if c.progress else None, console)
                console.print(f"[bold]{scene}[/bold] done in {results[scene]['timings']['total_s']:.0f} s")
            write_report(plan, build_report(plan, results, resumed, started))
            progress.advance(overall)
    report = build_report(plan, results, resumed, started)
    write_report(plan, report)
    return report
