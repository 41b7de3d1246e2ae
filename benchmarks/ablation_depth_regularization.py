"""Ablation of the geometry regularizers on one simulated scene, same steps for every variant.

``python -m benchmarks.ablation_depth_regularization [--scene mugs] [--steps 600] [--width 320]``

Trains the ``lerftogo-cpu`` preset four times — depth ranking on/off x gradient scaling on/off — and
reports, against the capture's exact ground truth, the median absolute depth error on the tabletop,
the fraction of pixels within 1 cm, the fraction rendered > 5 cm in front of the surface (floaters)
and PSNR, on held-out (eval) views and on training views.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def train_variant(capture: Path, out: Path, steps: int, ranking: bool, scaling: bool, seed: int):
    from lerftogo_method.lerftogo_config import lerftogo_cpu_config
    from nerfstudio.utils import writer

    config = lerftogo_cpu_config()
    config.data = capture
    config.pipeline.datamanager.data = capture
    config.output_dir = out
    config.vis = "tensorboard"
    config.pipeline.datamanager.clip_extractor = None  # geometry only: the language field never moves geometry
    config.pipeline.datamanager.dino_extractor = None
    config.max_num_iterations = steps
    config.steps_per_save = 10**9
    config.steps_per_eval_batch = 10**9
    config.steps_per_eval_image = 10**9
    config.logging.local_writer.enable = False
    config.machine.seed = seed
    if not ranking:
        config.pipeline.model.depth_ranking_mult = 0.0
    config.pipeline.model.use_metric_gradient_scaling = scaling
    config.set_timestamp()
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    t0 = time.perf_counter()
    trainer.train()
    seconds = time.perf_counter() - t0
    writer.EVENT_WRITERS.clear()
    writer.EVENT_STORAGE.clear()
    return trainer.pipeline, seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scene", default="mugs")
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--seed", type=int, default=42)
    parser.add_argument("--output", type=Path, default=None, help="write the table as JSON here too")
    parser.add_argument("--variants", default="TT,TF,FT,FF",
                        help="which (ranking, scaling) pairs to train, T/F each, comma-separated (default: all four)")
    args = parser.parse_args()

    from lerftogo_eval.geometry_metrics import evaluate_views
    from robot.sim.capture import SimCaptureConfig, run_sim_capture

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        capture = Path(tmp) / args.scene
        run_sim_capture(SimCaptureConfig(scene=args.scene, output=capture, width=args.width, height=args.width * 9 // 16, progress=False))
        for variant in args.variants.split(","):
            ranking, scaling = variant.strip().upper()[0] == "T", variant.strip().upper()[1] == "T"
            pipeline, seconds = train_variant(capture, Path(tmp) / "out", args.steps, ranking, scaling, args.seed)
            ev = evaluate_views(pipeline, capture, "eval")
            tr = evaluate_views(pipeline, capture, "train", max_views=8)
            rows.append({"depth_ranking": ranking, "gradient_scaling": scaling, "train_seconds": round(seconds, 1),
                         "eval": ev.__dict__, "train": tr.__dict__})
            print(json.dumps(rows[-1]), flush=True)
    print(f"\n{args.scene}, {args.steps} steps, {args.width}px; tabletop depth vs ground truth")
    print("ranking  scaling | eval: median err  <1cm  floaters  PSNR | train: median err  <1cm  floaters")
    for r in rows:
        e, t = r["eval"], r["train"]
        print(f"{str(r['depth_ranking']):7s}  {str(r['gradient_scaling']):7s} | {e['depth_median_abs_error_m']*100:8.2f} cm  {e['depth_within_1cm']:.2f}  "
              f"{e['floater_fraction']:.3f}  {e['psnr']:5.2f} | {t['depth_median_abs_error_m']*100:8.2f} cm  {t['depth_within_1cm']:.2f}  {t['floater_fraction']:.3f}")
    if args.output:
        args.output.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
