"""What the CPU-side speed-ups of ``lerftogo-cpu`` buy per training step, side by side.

``python -m benchmarks.bench_cpu_training_step [--steps 30] [--warmup 5] [--tail-warmup 400]``

Two ``lerftogo-cpu`` trainers on the same simulated capture (the demo's Mugs at 160 x 90, 22 frames): ``before``
with torch's default CPU Adam and MKL's float32 products, ``after`` with every parameter group's Adam fused
(:class:`FusedAdamOptimizerConfig`) and the products through oneDNN (:func:`use_onednn_matmul`), both the
profile's defaults now. Their iterations are interleaved (the product route switched before each), in the
geometry phase with the language field on and in the language-only tail (after ``--tail-warmup`` tail iterations,
which fill most of the frozen-sample cache, as in training's last two thirds), so machine noise hits both alike.
Reported per phase: median milliseconds of the whole iteration and of the optimizers' ``step`` alone. Numerics:
the largest difference between fused and default Adam after 20 identical updates of every model parameter, and
the relative error of the oneDNN products against float64 (the probe :func:`use_onednn_matmul` runs).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path
from typing import Dict, List

import torch

ROUTES = {"before": "ieee", "after": "bf16"}
"""``torch.backends.mkldnn.matmul.fp32_precision`` of each trainer (``bf16`` is torch's switch to oneDNN)."""


def _trainer(capture: Path, out: Path, fused: bool):
    from lerftogo_method.training import TrainingRequest, trainer_config

    config = trainer_config(TrainingRequest(data=capture, output_dir=out, device="cpu"))
    for group in config.optimizers.values():
        group["optimizer"].fused = fused
    config.vis = "tensorboard"
    config.logging.local_writer.enable = False
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    return trainer


def _timed_optimizer_steps(trainer, sink: List[float]) -> None:
    """Accumulate the seconds spent in the trainer's optimizers' ``step`` into ``sink[-1]``."""
    for optimizer in trainer.optimizers.optimizers.values():
        inner = optimizer.step

        def step(*args, _inner=inner, **kwargs):
            t0 = time.perf_counter()
            out = _inner(*args, **kwargs)
            sink[-1] += time.perf_counter() - t0
            return out

        optimizer.step = step


def adam_difference(trainer, updates: int = 20) -> float:
    """Largest absolute difference between fused and default Adam after ``updates`` steps on copies of every
    parameter of ``trainer``'s model, fed the same random gradients."""
    params = [p.detach() for p in trainer.pipeline.model.parameters() if p.numel()]
    results = []
    for fused in (True, False):
        copies = [torch.nn.Parameter(p.clone()) for p in params]
        optimizer = torch.optim.Adam(copies, lr=1e-2, eps=1e-15, weight_decay=1e-7, fused=fused)
        generator = torch.Generator().manual_seed(0)
        for _ in range(updates):
            for c in copies:
                c.grad = torch.randn(c.shape, generator=generator, dtype=c.dtype)
            optimizer.step()
        results.append(copies)
    return max(float((a - b).abs().max()) for a, b in zip(*results))


def product_error(route: str) -> float:
    """Relative error against float64 of an 8 192 x 128 @ 128 x 128 product under ``route``."""
    settings = torch.backends.mkldnn.matmul
    before, settings.fp32_precision = settings.fp32_precision, route
    try:
        generator = torch.Generator().manual_seed(1)
        a, b = torch.randn(8192, 128, generator=generator), torch.randn(128, 128, generator=generator)
        exact = a.double() @ b.double()
        return float((((a @ b).double() - exact).abs().max()) / exact.abs().max())
    finally:
        settings.fp32_precision = before


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--tail-warmup", type=int, default=400)
    args = parser.parse_args()

    from robot.sim.capture import SimCaptureConfig, run_sim_capture

    settings = torch.backends.mkldnn.matmul
    with tempfile.TemporaryDirectory() as tmp:
        capture = Path(tmp) / "mugs"
        run_sim_capture(SimCaptureConfig(scene="mugs", output=capture, width=160, height=90, num_frames=22, progress=False))
        trainers = {name: _trainer(capture, Path(tmp) / name, fused) for name, fused in (("before", False), ("after", True))}
        optimizer_s: Dict[str, List[float]] = {name: [] for name in trainers}
        for name, trainer in trainers.items():
            _timed_optimizer_steps(trainer, optimizer_s[name])
        geometry_steps = trainers["after"].pipeline.model.config.schedule.geometry_steps
        phases = {"geometry (language on)": (geometry_steps // 2, args.warmup),
                  "language-only tail": (geometry_steps + 1, max(args.warmup, args.tail_warmup))}
        report = {}
        for phase, (first, warmup) in phases.items():
            iteration: Dict[str, List[float]] = {name: [] for name in trainers}
            optimizer: Dict[str, List[float]] = {name: [] for name in trainers}
            for i in range(warmup + args.steps):
                for name, trainer in trainers.items():
                    settings.fp32_precision = ROUTES[name]
                    optimizer_s[name].append(0.0)
                    t0 = time.perf_counter()
                    trainer.pipeline.model.step = first + i  # what the trainer's step callback sets in train()
                    trainer.train_iteration(first + i)
                    if i >= warmup:
                        iteration[name].append(time.perf_counter() - t0)
                        optimizer[name].append(optimizer_s[name][-1])
            report[phase] = {name: (statistics.median(iteration[name]), statistics.median(optimizer[name])) for name in trainers}
        difference = adam_difference(trainers["after"])
    errors = {name: product_error(route) for name, route in ROUTES.items()}
    print(f"lerftogo-cpu on the CPU ({torch.get_num_threads()} threads), medians of {args.steps} interleaved iterations per phase:")
    for phase, by_name in report.items():
        (bi, bo), (ai, ao) = by_name["before"], by_name["after"]
        print(f"  {phase:24s} iteration before {bi * 1000:6.1f} ms  after {ai * 1000:6.1f} ms  ({bi / ai:.2f}x);  "
              f"optimizer step before {bo * 1000:5.2f} ms  after {ao * 1000:5.2f} ms")
    print(f"  fused - default Adam, largest parameter difference after 20 identical updates: {difference:.2e}")
    print(f"  8192x128 @ 128x128 relative error to float64: MKL {errors['before']:.1e}, oneDNN {errors['after']:.1e}")


if __name__ == "__main__":
    main()
