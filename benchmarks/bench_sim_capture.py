"""Times simulated captures: ``python -m benchmarks.bench_sim_capture [--scene mugs] [--repeats 3]``."""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from robot.sim.capture import SimCaptureConfig, run_sim_capture
from robot.sim.renderer import SceneRenderer
from robot.sim.scene import load_scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scene", default="mugs")
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=180)
    parser.add_argument("--num-frames", type=int, default=60)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    t0 = time.perf_counter()
    SceneRenderer(load_scene(args.scene))
    build = time.perf_counter() - t0
    totals = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            cfg = SimCaptureConfig(scene=args.scene, output=Path(tmp) / f"run{i}", width=args.width, height=args.height,
                                   num_frames=args.num_frames, seed=i, progress=False)
            result = run_sim_capture(cfg)
            totals.append(result.seconds)
    print(f"scene {args.scene}: {args.num_frames} frames at {args.width}x{args.height}")
    print(f"  renderer build {build * 1000:.0f} ms")
    print(f"  full capture (render + blur filter + write): median {statistics.median(totals):.2f} s over {args.repeats} runs "
          f"({', '.join(f'{t:.2f}' for t in totals)})")


if __name__ == "__main__":
    main()
