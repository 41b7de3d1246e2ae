"""IK and grasp-planning speed on random table-top grasps.

Run: ``python -m benchmarks.bench_ik [--grasps 1000] [--repeats 5]``. Grasps are random centres over the
table top (0.9 x 0.7 m, 1–15 cm high) with approach directions in the upper hemisphere, as the grasp
sampler produces. Timed, per grasp: the raw ``ur_analytic_ik`` call; ``RobotSetup.ik_all`` (all 16
branches with the wrist flip, verified and deduplicated); ``ik_nearest``; and a full ``plan_grasp``
(three waypoints, every branch until one is collision-free, table only). Reports the median over
repeats in microseconds per grasp.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Callable, List

import numpy as np
import ur_analytic_ik

from robot.hardware.grasp_row import GraspRow
from robot.kinematics import RobotSetup
from robot.motion_planning import MotionPlannerConfig, make_grasp_row


def random_grasps(n: int, rng: np.random.Generator) -> np.ndarray:
    rows = []
    for _ in range(n):
        c = [rng.uniform(-0.45, 0.45), rng.uniform(-0.35, 0.35), rng.uniform(0.01, 0.15)]
        approach = rng.normal(size=3)
        approach[2] = -abs(approach[2]) - 0.3  # pointing down-ish
        rows.append(make_grasp_row(c, approach, rng.normal(size=3), width=rng.uniform(0.01, 0.08)))
    return np.stack(rows)


def _time(fn: Callable[[], object], repeats: int, n: int) -> float:
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        runs.append((time.perf_counter() - t) / n * 1e6)
    return statistics.median(runs)


def main(argv: List[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grasps", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    setup = RobotSetup()
    grasps = random_grasps(args.grasps, np.random.default_rng(args.seed))
    rows = [GraspRow.from_array(g) for g in grasps]
    tcp = [setup.tcp_from_grasp(r.pose, r.depth) for r in rows]
    flange_base = [np.ascontiguousarray(setup.world_to_base(T @ np.linalg.inv(setup.T_flange_tcp))) for T in tcp]
    home = np.array(setup.home_q)
    planner = MotionPlannerConfig(robot=setup).setup()

    reachable = sum(len(setup.ik_all(T)) > 0 for T in tcp)
    n = len(grasps)
    raw = _time(lambda: [ur_analytic_ik.ur5.inverse_kinematics(T) for T in flange_base], args.repeats, n)
    ik_all = _time(lambda: [setup.ik_all(T) for T in tcp], args.repeats, n)
    nearest = _time(lambda: [setup.ik_nearest(T, home) for T in tcp], args.repeats, n)
    feasible = sum(planner.plan_grasp(g, home).feasible for g in grasps)
    plan = _time(lambda: [planner.plan_grasp(g, home) for g in grasps], max(1, args.repeats // 2), n)

    print(f"{n} random table-top grasps, {reachable} reachable, {feasible} feasible (table only)")
    print(f"ur_analytic_ik.ur5.inverse_kinematics : {raw:8.1f} us/grasp")
    print(f"RobotSetup.ik_all (16 branches, flip) : {ik_all:8.1f} us/grasp")
    print(f"RobotSetup.ik_nearest                 : {nearest:8.1f} us/grasp")
    print(f"plan_grasp (pre/grasp/post, no cloud) : {plan:8.1f} us/grasp")


if __name__ == "__main__":
    main()
