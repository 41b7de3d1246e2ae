"""Times per-image feature extraction: ``python -m benchmarks.bench_feature_extraction [--width 320 --height 180]``.

* oracle-clip + oracle-dino on a simulated Mugs capture (the offline training path);
* OpenCLIP ViT-B/16 over the full crop pyramid and DINO ViT-S/8, with *random* weights (no
  pretrained weights offline; the cost is the same). On a CPU a full ViT-B/16 pyramid (~3800 crops
  at 224 px) takes many minutes, so by default a sample of crops spread over all levels is encoded
  and the per-image time extrapolated from the measured crops/s; ``--full-images N`` runs N whole
  pyramids instead. ``--device cuda`` times a GPU.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from lerftogo_method.features import FeatureExtractionOptions, FrameContext, extract_dataset_features, make_clip_extractor, make_dino_extractor
from lerftogo_method.features.base import load_rgb


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def bench_oracle(paths, data_dir: Path, device: str) -> None:
    clip = make_clip_extractor("oracle-clip", device=device)
    dino = make_dino_extractor("oracle-dino", device=device)
    t0 = time.perf_counter()
    clip.encode_text(["warm up"])
    load = time.perf_counter() - t0
    clip_t, dino_t = [], []
    for i, p in enumerate(paths):
        image, frame = load_rgb(p), FrameContext(i, p, data_dir)
        t0 = time.perf_counter()
        clip.pyramid(image, frame)
        clip_t.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        dino.raw_features(image, frame)
        dino_t.append(time.perf_counter() - t0)
    with tempfile.TemporaryDirectory() as cache:
        t0 = time.perf_counter()
        extract_dataset_features(clip, dino, paths, data_dir, FeatureExtractionOptions(progress=False), cache_dir=Path(cache))
        cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        extract_dataset_features(clip, dino, paths, data_dir, FeatureExtractionOptions(progress=False), cache_dir=Path(cache))
        warm = time.perf_counter() - t0
    n = len(paths)
    print(f"oracle (MiniLM load {load:.1f} s, once per process)")
    print(f"  oracle-clip pyramid: median {statistics.median(clip_t) * 1000:.0f} ms/image")
    print(f"  oracle-dino features: median {statistics.median(dino_t) * 1000:.1f} ms/image")
    print(f"  extract_dataset_features, {n} images: cold {cold:.2f} s ({cold / n * 1000:.0f} ms/image, incl. cache writes and PCA), "
          f"cached {warm:.2f} s")


def bench_lookup(height: int, width: int, device: str, rays: int = 4096, images: int = 60, dim: int = 512) -> None:
    """Per-batch pyramid lookup (the training loss's cost): ``images`` pyramids packed, ``rays`` rays."""
    from lerftogo_method.features import PackedPyramids, PyramidGeometry

    geometry = PyramidGeometry.for_image(height, width)
    levels = [torch.nn.functional.normalize(torch.randn(images * lv.num_crops, dim), dim=-1).half() for lv in geometry.levels]
    packed = PackedPyramids(geometry, torch.cat(levels).to(device))
    px = torch.rand(rays, 2, device=device) * torch.tensor([width, height], device=device, dtype=torch.float32)
    size = torch.rand(rays, device=device) * 0.4 * height
    img = torch.randint(0, images, (rays,), device=device)
    packed.lookup(px, size, img)
    times = []
    for _ in range(10):
        _sync(device)
        t0 = time.perf_counter()
        packed.lookup(px, size, img)
        _sync(device)
        times.append(time.perf_counter() - t0)
    mb = packed.table.numel() * packed.table.element_size() / 2**20
    print(f"pyramid lookup: {rays} rays over {images} packed {dim}-d pyramids ({mb:.0f} MiB fp16) on {device}: "
          f"median {statistics.median(times) * 1000:.1f} ms/batch")


def bench_real(image: np.ndarray, device: str, sample_crops: int, full_images: int, batch_size: int) -> None:
    import open_clip
    import timm

    torch.manual_seed(0)
    clip_model = open_clip.create_model("ViT-B-16", pretrained=None)
    clip = make_clip_extractor("openclip", device=device, model=clip_model, batch_size=batch_size)
    geometry = clip.geometry(*image.shape[:2])
    frame = FrameContext(0, Path("bench.png"), Path("."))
    boxes = geometry.all_boxes()
    print(f"OpenCLIP ViT-B-16 (random weights, {clip.input_size[0]} px input, batch {batch_size}) on {device}: "
          f"{geometry.num_crops} crops per {image.shape[1]}x{image.shape[0]} image")
    clip.encode_boxes(image, boxes[:2])  # warm up
    if full_images > 0:
        times = []
        for _ in range(full_images):
            _sync(device)
            t0 = time.perf_counter()
            clip.pyramid(image, frame)
            _sync(device)
            times.append(time.perf_counter() - t0)
        print(f"  full pyramid: {', '.join(f'{t:.1f}' for t in times)} s/image")
    else:
        pick = np.linspace(0, len(boxes) - 1, min(sample_crops, len(boxes))).astype(int)
        _sync(device)
        t0 = time.perf_counter()
        clip.encode_boxes(image, boxes[pick])
        _sync(device)
        dt = time.perf_counter() - t0
        rate = len(pick) / dt
        print(f"  {len(pick)} crops in {dt:.1f} s = {rate:.1f} crops/s -> ~{geometry.num_crops / rate:.0f} s/image (extrapolated)")
    t0 = time.perf_counter()
    clip.encode_text(["blue mug", "handle", "object", "things", "stuff", "texture"])
    print(f"  encode_text, 6 phrases: {(time.perf_counter() - t0) * 1000:.0f} ms")

    dino = make_dino_extractor("dino", device=device, model=timm.create_model("vit_small_patch8_224_dino", pretrained=False, num_classes=0))
    dino.raw_features(image, frame)  # warm up
    times = []
    for _ in range(3):
        _sync(device)
        t0 = time.perf_counter()
        out = dino.raw_features(image, frame)
        _sync(device)
        times.append(time.perf_counter() - t0)
    print(f"DINO ViT-S/8 (random weights) on {device}: {out.shape[0]}x{out.shape[1]} patches x {out.shape[2]}: "
          f"median {statistics.median(times):.2f} s/image")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=180)
    parser.add_argument("--num-frames", type=int, default=8)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--sample-crops", type=int, default=48, help="ViT-B/16 crops timed to extrapolate one image")
    parser.add_argument("--full-images", type=int, default=0, help="time this many whole ViT-B/16 pyramids instead")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--skip-real", action="store_true")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)

    from robot.sim.capture import SimCaptureConfig, run_sim_capture

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {args.device}")
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "mugs"
        run_sim_capture(SimCaptureConfig(scene="mugs", output=data, width=args.width, height=args.height,
                                         num_frames=args.num_frames, progress=False))
        paths = sorted((data / "images").glob("*.png"))
        bench_oracle(paths, data, args.device)
        bench_lookup(args.height, args.width, args.device)
        if not args.skip_real:
            bench_real(load_rgb(paths[0]), args.device, args.sample_crops, args.full_images, args.batch_size)


if __name__ == "__main__":
    main()
