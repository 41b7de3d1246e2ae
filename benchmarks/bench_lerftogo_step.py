"""Seconds per training step: ``lerftogo`` vs stock ``nerfacto`` at the same ray count, side by side.

``python -m benchmarks.bench_lerftogo_step [--rays 1024] [--steps 30] [--device cpu]``

Both trainers are built on the same simulated capture with their paper-size defaults (Nerfacto's
torch hash-grid fallback; our hash grid, wide heads, depth ranking and gradient scaling), then their
training iterations are interleaved after a warm-up so machine noise hits both alike. Stock Nerfacto
is built with LPIPS made lazy (it would otherwise download AlexNet weights).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch


def _trainer(config, capture: Path, rays: int, device: str, out: Path):
    config.data = capture
    config.pipeline.datamanager.data = capture
    config.pipeline.datamanager.train_num_rays_per_batch = rays
    config.machine.device_type = device
    config.mixed_precision = device == "cuda"
    config.vis = "tensorboard"
    config.output_dir = out
    config.logging.local_writer.enable = False
    config.set_timestamp()
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    return trainer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rays", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--width", type=int, default=160)
    args = parser.parse_args()

    from lerftogo_method.lazy_metrics import lazy_image_metrics
    from lerftogo_method.lerftogo_config import lerftogo_paper_config
    from lerftogo_method.mono_depth import MonoDepthConfig
    from nerfstudio.configs.method_configs import method_configs
    from robot.sim.capture import SimCaptureConfig, run_sim_capture

    with tempfile.TemporaryDirectory() as tmp:
        capture = Path(tmp) / "mugs"
        run_sim_capture(SimCaptureConfig(scene="mugs", output=capture, width=args.width, height=args.width * 9 // 16, num_frames=30, progress=False))
        ours_cfg = lerftogo_paper_config()
        ours_cfg.pipeline.datamanager.mono_depth = MonoDepthConfig(extractor="oracle-depth")
        # The geometry comparison with Nerfacto; language on would need OpenCLIP/DINO weights (not offline).
        ours_cfg.pipeline.datamanager.clip_extractor = None
        ours_cfg.pipeline.datamanager.dino_extractor = None
        ours_cfg.pipeline.model.schedule.settle_steps = 0  # time the full loss, ranking included
        ours = _trainer(ours_cfg, capture, args.rays, args.device, Path(tmp) / "out")
        stock_cfg = method_configs["nerfacto"]
        stock_cfg.pipeline.model.implementation = "torch"
        with lazy_image_metrics():
            stock = _trainer(stock_cfg, capture, args.rays, args.device, Path(tmp) / "out")
        times = {"lerftogo": [], "nerfacto": []}
        for step in range(args.warmup + args.steps):
            for name, trainer in (("lerftogo", ours), ("nerfacto", stock)):
                if args.device == "cuda":
                    torch.cuda.synchronize()
                t0 = time.perf_counter()
                trainer.pipeline.model.step = step + 1000
                trainer.train_iteration(step)
                if args.device == "cuda":
                    torch.cuda.synchronize()
                if step >= args.warmup:
                    times[name].append(time.perf_counter() - t0)
        from lerftogo_eval.geometry_metrics import evaluate_views

        quality = {name: evaluate_views(t.pipeline, capture, "train", max_views=4) for name, t in (("lerftogo", ours), ("nerfacto", stock))}
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"training step at {args.rays} rays on {args.device}, median of {args.steps} interleaved steps:")
    for k, v in med.items():
        q = quality[k]
        print(f"  {k:9s} {v * 1000:8.1f} ms/step   after {args.warmup + args.steps} steps: train-view PSNR {q.psnr:.2f} dB, "
              f"tabletop depth error {q.depth_median_abs_error_m * 100:.1f} cm")
    print(f"  ratio nerfacto / lerftogo = {med['nerfacto'] / med['lerftogo']:.2f}x")


if __name__ == "__main__":
    main()
