"""``report.json`` and ``report.md`` of a ``lerftogo-bench`` run: per-query records -> the paper's tables.

Percentages are over every run query of a variant (skipped suite entries excluded). The three numbers of
the paper's Table I:

* correct object: the selected grasp lies on the expected object (see :mod:`lerftogo_eval.judging`);
* correct part: ... and on the expected part;
* successfully lifted: the grasp was executed in MuJoCo, the held object rose (the execution module's
  criterion: >= 9.5 cm of the 10 cm lift at its centre of mass, still between both fingers), it is the
  expected object, and the grasp is on the expected part (the paper: "lifts the correct object using the
  appropriate subpart"). A query with no executed grasp (nothing feasible, nothing found) is not lifted.

The *selected* grasp is the best-ranked one the motion planner finds feasible (the one executed); when
none is feasible it is the top-ranked one (``judged`` says which).
"""

from __future__ import annotations

import dataclasses
import os
import platform
from collections import Counter
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional

from lerftogo_eval.funnel import FUNNEL_STAGES
from lerftogo_eval.plan import RunPlan, versions

__all__ = ["PAPER", "VARIANTS", "build_report", "markdown", "summarize", "write_report"]

VARIANTS: Dict[str, str] = {
    "lerftogo": "LERF-TOGO, human-provided part",
    "no-object-mask": "(a) no object mask: object x part relevancy over the scene",
    "geometric-only": "(b) geometric only: the planner's most confident grasp on the object mask",
    "single-scale": "(c) single-scale language field (ConceptFusion-like)",
    "llm-part": "LLM-provided part (object and part from the task)",
    "gt-part": "ground-truth part relevancy (1 on the expected part, 0 elsewhere): the geometric ceiling",
}
"""Variant name -> what it is."""

PAPER: Dict[str, Dict[str, float]] = {
    "lerftogo": {"correct_object": 96, "correct_part": 82, "lifted": 69},
    "geometric-only": {"correct_part": 18},
    "single-scale": {"correct_object": 77, "correct_part": 39},
    "llm-part": {"correct_object": 96, "correct_part": 71},
}
"""The paper's figures (%), real robot and OpenCLIP features; single-scale is its ConceptFusion baseline."""

METRICS = ("correct_object", "correct_part", "lifted")
METRIC_NAMES = {"correct_object": "Correct object", "correct_part": "Correct part", "lifted": "Successfully lifted"}


def _stats(records: List[Dict[str, Any]]) -> Dict[str, Any]:
    n = len(records)
    counts = {
        "correct_object": sum(r["correct_object"] is True for r in records),
        "correct_part": sum(r["correct_part"] is True for r in records),
        "lifted": sum(r["success"] is True for r in records),
        "lifted_any_object": sum(r["lifted"] is True for r in records),
        "executed": sum(r["lifted"] is not None for r in records),
        "errors": sum(r.get("error") is not None for r in records),
    }
    pct = {k: (round(100.0 * v / n, 1) if n else None) for k, v in counts.items() if k in METRICS + ("lifted_any_object",)}
    return {"queries": n, "counts": counts, "percent": pct}


def summarize(records: Iterable[Dict[str, Any]], variants: Iterable[str],
              skipped_variants: Optional[Dict[str, str]] = None) -> Dict[str, Any]:
    """Per variant: overall and per-scene statistics (counts and percentages)."""
    records = list(records)
    out: Dict[str, Any] = {}
    for v in variants:
        if skipped_variants and v in skipped_variants:
            out[v] = {"skipped": skipped_variants[v]}
            continue
        mine = [r for r in records if r["variant"] == v]
        scenes = list(dict.fromkeys(r["scene"] for r in mine))
        stages = Counter((r.get("funnel") or {}).get("stage", "not judged") for r in mine)
        kinds: Dict[str, List[Dict[str, Any]]] = {}
        for r in mine:
            if r.get("expect_kind") and r.get("expect_part"):
                kinds.setdefault(f"{r['expect_kind']} / {r['expect_part']}", []).append(r)
        out[v] = {"description": VARIANTS.get(v, v), "overall": _stats(mine),
                  "per_scene": {s: _stats([r for r in mine if r["scene"] == s]) for s in scenes},
                  "funnel": {st: stages.get(st, 0) for st in FUNNEL_STAGES + ("not judged",) if stages.get(st, 0) or st in FUNNEL_STAGES},
                  "per_kind_part": {k: _stats(rs) for k, rs in sorted(kinds.items())}}
        if v in PAPER:
            out[v]["paper_percent"] = PAPER[v]
    return out


def _pct(stats: Dict[str, Any], metric: str) -> str:
    p = stats["percent"].get(metric)
    return "–" if p is None else f"{p:.0f} % ({stats['counts'][metric]}/{stats['queries']})"


def _yes(value: Optional[bool]) -> str:
    return "–" if value is None else ("yes" if value else "no")


def markdown(report: Dict[str, Any]) -> str:
    """The tables of ``report.json`` as Markdown."""
    h, summary = report["header"], report["summary"]
    lines = [f"# LERF-TOGO benchmark — suite `{h['suite']}`, field `{h['field']}`", ""]
    lines += [f"- **Features:** {h['feature_note']}",
              f"- Feature source: {', '.join(h['feature_source']) or '–'}",
              f"- Training profile: {h['profile'] or '– (no training: oracle field)'}"
              + (f", training seed {h['config']['training_seed']}" if h['profile'] and (h.get('config') or {}).get('training_seed') is not None else ""),
              f"- Capture: {h['capture']['note']}",
              f"- Motion planning (feasibility) against: {h.get('feasibility_points', 'scene-cloud')}",
              f"- Date: {h['date']}; {h['platform']}",
              f"- Versions: {', '.join(f'{k} {v}' for k, v in h['package_versions'].items())}",
              f"- Code: commit {(h.get('code') or {}).get('git_commit') or 'unknown'}"
              f"{' + ' + str(len(h['code']['modified_files'])) + ' modified files' if (h.get('code') or {}).get('modified_files') else ''}",
              f"- Queries: {h['num_queries']} run, {h['num_skipped_queries']} skipped (no counterpart in our scenes)",
              f"- Resumed (finished in an earlier run, not recomputed): {', '.join(h['resumed_scenes']) or 'none'}", ""]
    main = summary.get("lerftogo", {})
    if "overall" in main:
        lines += ["## Part-oriented grasping (the paper's Table I)", "",
                  "| | paper (real UR5, OpenCLIP) | ours |", "|---|---|---|"]
        for m in METRICS:
            lines.append(f"| {METRIC_NAMES[m]} | {PAPER['lerftogo'][m]} % | {_pct(main['overall'], m)} |")
        lines += ["", f"Lifted any object (held after the lift, whichever object and part): "
                      f"{_pct(main['overall'], 'lifted_any_object')}; grasps executed: "
                      f"{main['overall']['counts']['executed']}/{main['overall']['queries']}.", ""]
    others = [v for v in summary if v != "lerftogo"]
    if others:
        lines += ["## Comparisons and ablations", "",
                  "| variant | correct object | correct part | successfully lifted | paper (object / part / lifted) |",
                  "|---|---|---|---|---|"]
        for v in ["lerftogo"] + others:
            s = summary.get(v, {})
            if "skipped" in s:
                lines.append(f"| {VARIANTS.get(v, v)} | skipped: {s['skipped']} | | | |")
                continue
            if "overall" not in s:
                continue
            p = PAPER.get(v, {})
            paper = " / ".join(f"{p[m]} %" if m in p else "–" for m in METRICS) if p else "–"
            lines.append(f"| {VARIANTS.get(v, v)} | {_pct(s['overall'], 'correct_object')} | "
                         f"{_pct(s['overall'], 'correct_part')} | {_pct(s['overall'], 'lifted')} | {paper} |")
        lines += ["", "The paper's single-scale figures are its ConceptFusion comparison (OpenCLIP ViT-H/14 fused "
                      "point cloud), the closest it reports to our single-scale ablation "
                      f"({h.get('single_scale_m')} m for every object and part query).", ""]
    ran = [v for v in summary if "overall" in summary[v]]
    if ran:
        lines += ["## Failure funnel", "", "First stage at which the expected part was lost, per variant "
                  "(lerftogo_eval.funnel; counts of queries):", "",
                  "| stage | " + " | ".join(ran) + " |", "|---" * (len(ran) + 1) + "|"]
        for st in FUNNEL_STAGES + ("not judged",):
            counts = [summary[v]["funnel"].get(st) for v in ran]
            if st == "not judged" and not any(counts):
                continue
            lines.append(f"| {st} | " + " | ".join(str(c or 0) for c in counts) + " |")
        lines.append("")
    if "overall" in main and main.get("per_kind_part"):
        lines += ["## Per kind and part (LERF-TOGO)", "", "| kind / part | queries | correct object | correct part | "
                  "successfully lifted |", "|---|---|---|---|---|"]
        for k, st in main["per_kind_part"].items():
            lines.append(f"| {k} | {st['queries']} | {_pct(st, 'correct_object')} | {_pct(st, 'correct_part')} | "
                         f"{_pct(st, 'lifted')} |")
        lines.append("")
    if "overall" in main:
        lines += ["## Per scene (LERF-TOGO, human-provided part)", "",
                  "| scene | queries | correct object | correct part | successfully lifted | wall time (s): total "
                  "(capture / training / scene cloud / all variants' queries) |",
                  "|---|---|---|---|---|---|"]
        for s, st in main["per_scene"].items():
            t = report["scenes"].get(s, {}).get("timings", {})

            def sec(key: str) -> str:
                return "–" if t.get(key) is None else f"{t[key]:.0f}"

            wall = f"{sec('total_s')} ({sec('capture_s')} / {sec('training_s')} / {sec('scene_cloud_s')} / {sec('queries_s')})"
            lines.append(f"| {s} | {st['queries']} | {_pct(st, 'correct_object')} | {_pct(st, 'correct_part')} | "
                         f"{_pct(st, 'lifted')} | {wall} |")
        ran = [v for v in summary if "overall" in summary[v]]
        if len(ran) > 1:
            lines += ["", "Per scene and variant (counts: correct object / correct part / successfully lifted, of queries):", "",
                      "| scene | " + " | ".join(ran) + " |", "|---" * (len(ran) + 1) + "|"]
            for s in main["per_scene"]:
                cells = []
                for v in ran:
                    st = summary[v]["per_scene"].get(s)
                    cells.append("–" if st is None else " / ".join(str(st["counts"][m]) for m in METRICS) + f" of {st['queries']}")
                lines.append(f"| {s} | " + " | ".join(cells) + " |")
        lines += ["", "## Per query (LERF-TOGO)", "",
                  "| scene | query | object | part | lifted | lost at | held | score (sem / geom) | note |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in report["queries"]:
            if r["variant"] != "lerftogo":
                continue
            sel = (r.get("scores") or {}).get("selected") or {}
            score = f"{sel['semantic']:.2f} / {sel['geometric']:.2f}" if sel else "–"
            ex = r.get("execution") or {}
            held = f"{ex.get('object_id')}/{ex.get('part')}" if ex.get("object_id") else "–"
            note = r.get("error") or (ex.get("reason") if ex else "") or ""
            if r.get("judged") and r["judged"] != "selected":
                note = f"{note}; judged the top-ranked grasp (none feasible)".lstrip("; ")
            fun = r.get("funnel") or {}
            lost = "–" if fun.get("stage") in (None, "none") else f"{fun['stage']}: {fun.get('detail', '')}"
            lines.append(f"| {r['scene']} | {r['object']}; {r['part']} | {_yes(r['correct_object'])} | "
                         f"{_yes(r['correct_part'])} | {_yes(r['success'])} | {lost} | {held} | {score} | {note} |")
        lines.append("")
    figures = [(s, info["figure"]) for s, info in report["scenes"].items() if info.get("figure")]
    if figures:
        lines += ["## Figures", "", "Top-down view per query: extracted object tinted green, seed cross, chosen grasp thick "
                                    "(green lifted, orange not lifted, red none feasible), next grasps grey.", ""]
        lines += [f"![{s}]({f})" for s, f in figures] + [""]
    return "\n".join(lines)


def build_report(plan: RunPlan, results: Dict[str, Dict[str, Any]], resumed: List[str], started: str) -> Dict[str, Any]:
    c = plan.config
    records = [r for s in plan.suite.scenes if s in results for r in results[s]["queries"]]
    sources = sorted({results[s]["feature_source"] for s in results})
    uses_clip = any("openclip" in s.lower() for s in sources)
    if c.field == "oracle":
        note = ("ORACLE features on the ground-truth scene (oracle-clip / oracle-dino rules applied to the meshes, exact "
                "geometry, no NeRF): these are not CLIP results.")
    elif uses_clip:
        note = "NeRF trained on OpenCLIP + DINO features: CLIP results."
    else:
        note = (f"NeRF trained ({c.profile}) on synthetic oracle features ({', '.join(sources)}), not CLIP: these "
                f"are not CLIP results.")
    cap = dataclasses.asdict(c.capture)
    cap["note"] = (f"{c.capture.width}x{c.capture.height}, {c.capture.num_frames} views, seed {c.capture.seed}"
                   + ("; with --field oracle only its ground truth and camera poses are used (the scene cloud is "
                      "rendered from the meshes at those poses)" if c.field == "oracle" else "; the NeRF's training data"))
    extractors = {s: results[s]["feature_extractors"] for s in results}
    header = {
        "suite": plan.suite.name, "suite_file": str(plan.suite.source), "field": c.field,
        "profile": c.profile if c.field == "nerf" else None, "feature_source": sources, "uses_clip": uses_clip,
        "feature_note": note, "feature_extractors": extractors, "variants": plan.variants,
        "skipped_variants": plan.skipped_variants, "single_scale_m": c.single_scale, "capture": cap,
        "feasibility_points": c.feasibility_points, "package_versions": versions(), "code": plan.code, "platform": f"{platform.platform()}, {os.cpu_count()} CPUs",
        "date": started, "config": dataclasses.asdict(c), "scenes": list(plan.suite.scenes),
        "resumed_scenes": resumed, "num_queries": len(plan.suite.runnable()),
        "num_skipped_queries": len(plan.suite.skipped()),
        "judging": "grasp contents from the scene's meshes (lerftogo_eval.judging): correct object = most surface between "
                   f"the pads on the expected object; correct part = and >= {c.judging.part_share:.0%} of it on the "
                   "expected part; lifted = executed in MuJoCo, held after the 10 cm lift, expected object and part",
        "funnel": "first stage at which the expected part was lost (lerftogo_eval.funnel): " + ", ".join(FUNNEL_STAGES),
    }
    scenes = {s: {k: results[s].get(k) for k in ("timings", "feature_source", "figure", "model_config", "reused_model",
                                                 "reused_capture", "reused_cloud", "num_cloud_points")} for s in results}
    for s in scenes:
        scenes[s]["resumed"] = s in resumed
    return {"header": header, "summary": summarize(records, plan.variants, plan.skipped_variants), "scenes": scenes,
            "queries": records, "skipped_queries": [q.to_dict() for q in plan.suite.skipped()]}


def write_report(plan: RunPlan, report: Dict[str, Any]) -> None:
    from lerftogo_eval.assets import write_json

    write_json(plan.config.output / "report.json", report)
    from robot.files import write_atomic

    write_atomic(plan.config.output / "report.md", markdown(report).encode())
