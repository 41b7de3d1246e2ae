"""Wall time of a grasp query on a trained model against ``ns-export pointcloud`` on the same model, side by side.

``python -m benchmarks.bench_query_speed --load-config outputs/.../config.yml [--query "white mug; handle"] [--repeats 2]``

Runs, as a user would, each as its own process: ``lerftogo-grasp --load-config M --query Q`` once to build
the scene cloud cached beside the checkpoint (the "first query"), then, ``--repeats`` times and
alternately, ``ns-export pointcloud --load-config M --num-points 20000 --normal-method open3d`` and the
same ``lerftogo-grasp`` query again (the "second query onwards"), so machine noise hits both alike. Then one
``lerftogo-grasp --queries`` session asks the query ``--repeats + 1`` times in one process (the model loaded once):
its queries after the first are the interactive figure.
Reports the median walls, their ratio, the query's stages (from its ``grasps.json``) and the load average
before and after (``os.getloadavg``: other processes on the machine share its cores). ``--baseline-pythonpath
DIR`` (a checkout of an earlier version) adds that version's query to every round, for a before/after in
one run.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Optional, Tuple


def _bin(name: str) -> str:
    return str(Path(sys.executable).parent / name)


def _run(command: List[str], log: Path, pythonpath: Optional[str] = None) -> Tuple[float, int]:
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = pythonpath
    t = time.perf_counter()
    with log.open("ab") as out:
        rc = subprocess.run(command, stdout=out, stderr=subprocess.STDOUT, env=env).returncode
    return time.perf_counter() - t, rc


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--load-config", type=Path, required=True)
    parser.add_argument("--query", default="white mug; handle")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--num-points", type=int, default=20000)
    parser.add_argument("--output", type=Path, default=None, help="also write the results as JSON here")
    parser.add_argument("--baseline-pythonpath", default=None,
                        help="PYTHONPATH of an earlier version whose query is timed in every round too")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")

    from rich.console import Console
    from rich.table import Table

    console = Console(width=120)
    config = args.load_config.resolve()
    load_before = os.getloadavg()
    exports: List[float] = []
    queries: List[float] = []
    stages: List[Dict[str, float]] = []
    baseline: List[float] = []
    baseline_stages: List[Dict[str, float]] = []
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "log.txt"
        grasp = [_bin("lerftogo-grasp"), "--load-config", str(config), "--query", args.query, "--overwrite", "--output"]
        console.print(f"first query (builds the scene cloud if {config.parent / 'scene_cloud.npz'} is missing or stale)")
        first_s, rc = _run(grasp + [str(Path(tmp) / "first")], log)
        if rc not in (0, 1):
            sys.exit(f"lerftogo-grasp failed (exit {rc}):\n{log.read_text()[-3000:]}")
        for i in range(args.repeats):
            out = Path(tmp) / f"export{i}"
            console.print(f"round {i + 1}/{args.repeats}: ns-export pointcloud, then the query")
            dt, rc = _run([_bin("ns-export"), "pointcloud", "--load-config", str(config), "--output-dir", str(out),
                           "--num-points", str(args.num_points), "--normal-method", "open3d"], log)
            if rc != 0:
                sys.exit(f"ns-export failed (exit {rc}):\n{log.read_text()[-3000:]}")
            exports.append(dt)
            shutil.rmtree(out, ignore_errors=True)
            q = Path(tmp) / f"query{i}"
            dt, rc = _run(grasp + [str(q)], log)
            if rc != 0:
                sys.exit(f"lerftogo-grasp failed (exit {rc}):\n{log.read_text()[-3000:]}")
            queries.append(dt)
            stages.append(json.loads((q / "grasps.json").read_text()).get("timings_s", {}))
            if args.baseline_pythonpath is not None:
                b = Path(tmp) / f"baseline{i}"
                dt, rc = _run(grasp + [str(b)], log, pythonpath=args.baseline_pythonpath)
                if rc != 0:
                    sys.exit(f"the baseline lerftogo-grasp failed (exit {rc}):\n{log.read_text()[-3000:]}")
                baseline.append(dt)
                baseline_stages.append(json.loads((b / "grasps.json").read_text()).get("timings_s", {}))
        session = Path(tmp) / "session"
        listing = Path(tmp) / "queries.txt"
        listing.write_text((args.query + "\n") * (args.repeats + 1))
        console.print(f"one lerftogo-grasp --queries session: the query {args.repeats + 1} times")
        session_log = Path(tmp) / "session.txt"
        _, rc = _run([_bin("lerftogo-grasp"), "--load-config", str(config), "--queries", str(listing), "--output", str(session)],
                     session_log)
        if rc != 0:
            sys.exit(f"lerftogo-grasp --queries failed (exit {rc}):\n{session_log.read_text()[-3000:]}")
        session_walls = [float(x) for x in re.findall(r"query \d+ took ([0-9.]+) s", session_log.read_text())]
    load_after = os.getloadavg()
    export_s, query_s = statistics.median(exports), statistics.median(queries)
    stage_s = {k: statistics.median(s.get(k, 0.0) for s in stages) for k in stages[-1]}
    results = {"model": str(config), "query": args.query, "first_query_s": first_s, "export_s": exports, "query_s": queries,
               "median_export_s": export_s, "median_query_s": query_s, "ratio_query_over_export": query_s / export_s,
               "query_stages_s": stage_s, "session_query_s": session_walls,
               "median_session_query_s": statistics.median(session_walls[1:]),
               "ratio_session_query_over_export": statistics.median(session_walls[1:]) / export_s,
               "loadavg_before": load_before, "loadavg_after": load_after}
    if baseline:
        results.update(baseline_query_s=baseline, median_baseline_query_s=statistics.median(baseline),
                       ratio_baseline_over_export=statistics.median(baseline) / export_s,
                       baseline_stages_s={k: statistics.median(s.get(k, 0.0) for s in baseline_stages) for k in baseline_stages[-1]})
    table = Table(title=f"'{args.query}' on {config.parent.name}: wall seconds, {args.repeats} rounds (median)")
    table.add_column("measure")
    table.add_column("value", justify="right")
    table.add_row("first query (scene cloud built)", f"{first_s:.1f}")
    table.add_row(f"ns-export pointcloud --num-points {args.num_points}", f"{export_s:.1f}")
    table.add_row("lerftogo-grasp, second query onwards", f"{query_s:.1f}")
    table.add_row("ratio query / export", f"{query_s / export_s:.2f}x")
    for k, v in stage_s.items():
        table.add_row(f"  query stage: {k}", f"{v:.1f}")
    table.add_row("lerftogo-grasp --queries, query 1 (model loaded before)", f"{session_walls[0]:.1f}")
    table.add_row("lerftogo-grasp --queries, later queries", f"{results['median_session_query_s']:.1f}")
    table.add_row("ratio later --queries query / export", f"{results['ratio_session_query_over_export']:.2f}x")
    if baseline:
        table.add_row("baseline lerftogo-grasp (same rounds)", f"{results['median_baseline_query_s']:.1f}")
        table.add_row("ratio baseline / export", f"{results['ratio_baseline_over_export']:.2f}x")
        for k, v in results["baseline_stages_s"].items():
            table.add_row(f"  baseline stage: {k}", f"{v:.1f}")
    table.add_row("load average before / after", f"{load_before[0]:.1f} / {load_after[0]:.1f}")
    console.print(table)
    if args.output is not None:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
