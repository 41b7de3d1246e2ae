"""What the language field costs: training s/step with vs without it, and a relevancy render with scale search.

``python -m benchmarks.bench_language_speed [--rays 1024] [--steps 20] [--warmup 5] [--threads 1] [--all-samples]
[--no-render] [--output out.json]``

One simulated Mugs capture; ``lerftogo-cpu`` trainers on it at the same rays per batch: one with the
oracle language field (``oracle-clip`` + ``oracle-dino``, supervised from step 0) as the profile sets
it up (``language_samples_per_ray`` highest-weight samples per ray, ``language_rays_per_batch`` rays),
one geometry-only, one in the language-only tail (geometry frozen, ``schedule.geometry_steps``; its cache of
frozen samples filled with every training pixel before timing, so its steps are the tail's steady state) and,
with ``--all-samples``, one whose language field runs on every sample of every
ray (the behaviour before those two settings existed). All run the full geometry loss (the model's step
is set past the staged schedule, so depth ranking is on) and their iterations are interleaved after a
warm-up, so machine noise hits all alike; the table gives the median seconds per step and the ratios.
Then (unless ``--no-render``) the language model renders one
``--render-width`` x ``--render-height`` view (a training camera, intrinsics rescaled) without a query
and with ``set_positives([--query])``, which adds the CLIP head at every scale of
``query_scales_m`` and the scale search (best scale per phrase over the view). Feature extraction is
part of setup and is not timed.

``--load-config outputs/.../config.yml`` skips the capture and training and measures the renders on that
trained model instead. Either way a breakdown of the render follows, each kind ``--render-repeats``
times (median): geometry only (what ``ns-export`` and the scene cloud need), geometry + DINO, the
query with the 30-scale search on a ray subsample (the default), the same search on every ray (how it
was done before), and the ``object; part`` query with the part conditioned on the object; then both
queries again with the scale search reading every sample of a ray instead of its
``scale_search_samples_per_ray`` heaviest (before that setting existed), and whether the chosen scales agree;
last, geometry and the ``object; part`` query (with the DINO colours) as the viewer renders them, at its
``viewer_samples_per_ray``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Callable, Dict, List

import torch

from robot.files import write_atomic


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _timed(fn: Callable[[], object], device: str) -> float:
    _sync(device)
    t0 = time.perf_counter()
    fn()
    _sync(device)
    return time.perf_counter() - t0


ALL_SAMPLES = "with language, all samples"
TAIL = "language-only tail"


def _trainer(request, all_samples: bool = False, tail: bool = False):
    from lerftogo_method.training import trainer_config

    config = trainer_config(request)
    config.logging.local_writer.enable = False
    if all_samples:
        config.pipeline.model.language_samples_per_ray = 0
        config.pipeline.datamanager.language_rays_per_batch = None
    config.pipeline.model.schedule.geometry_steps = 1 if tail else None  # the timed steps are past it, or never
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    return trainer


def _warm_tail_cache(trainer, chunk: int = 4096) -> int:
    """Put every training pixel's frozen samples in the tail's cache (what the tail's first visits do), so the
    timed tail steps are the steady state; returns the rays rendered."""
    from lerftogo_method.language_tail import PIXEL_ID, pixel_ids

    dm, model = trainer.pipeline.datamanager, trainer.pipeline.model
    height, width = dm.pixel_grid
    grid = torch.meshgrid(torch.arange(len(dm.train_dataset)), torch.arange(height), torch.arange(width), indexing="ij")
    indices = torch.stack(grid, dim=-1).reshape(-1, 3)
    model.train()
    model.step = 10_000
    with torch.no_grad():
        for part in indices.split(chunk):
            bundle = dm.train_ray_generator(part.to(dm.device))
            bundle.metadata[PIXEL_ID] = pixel_ids(part, dm.pixel_grid).to(bundle.origins.device)
            model(bundle)
    return model.tail_rays_rendered


def _camera_at(cameras, index: int, width: int, height: int):
    """Training camera ``index`` with its intrinsics rescaled to ``width`` x ``height``."""
    from nerfstudio.cameras.cameras import Cameras

    cam = cameras[index: index + 1]
    sx, sy = width / float(cam.width[0, 0]), height / float(cam.height[0, 0])
    return Cameras(camera_to_worlds=cam.camera_to_worlds, fx=cam.fx * sx, fy=cam.fy * sy, cx=cam.cx * sx,
                   cy=cam.cy * sy, width=width, height=height, camera_type=cam.camera_type,
                   distortion_params=cam.distortion_params)


def render_breakdown(model, camera, query: str, part: str, repeats: int, device: str) -> Dict[str, float]:
    """Median seconds of each kind of render of one camera (see the module docstring)."""
    from lerftogo_method.lerftogo_model import RenderRequest

    bundle = camera.generate_rays(camera_indices=0, keep_shape=True)

    def median(fn) -> float:
        return statistics.median(_timed(fn, device) for _ in range(repeats))

    out: Dict[str, float] = {}
    model.set_positives([])
    out["geometry_s"] = median(lambda: model.render_camera(bundle))
    out["geometry_dino_s"] = median(lambda: model.render_camera(bundle, RenderRequest(dino=True)))
    model._encode([query, part])
    out["query_s"] = median(lambda: model.render_camera(bundle, RenderRequest(phrases=(query,))))
    search_rays = model.config.scale_search_rays
    model.config.scale_search_rays = int(bundle.origins.shape[0] * bundle.origins.shape[1])  # every ray
    try:
        out["query_exhaustive_search_s"] = median(lambda: model.render_camera(bundle, RenderRequest(phrases=(query,))))
    finally:
        model.config.scale_search_rays = search_rays
    out["object_part_s"] = median(lambda: model.render_camera(bundle, RenderRequest(phrases=(query, part), part_of_object=True)))
    chosen = dict(model.chosen_scales)
    viewer = model.config.viewer_samples_per_ray
    out["viewer_geometry_s"] = median(lambda: model.render_camera(bundle, RenderRequest(samples_per_ray=viewer)))
    out["viewer_object_part_s"] = median(lambda: model.render_camera(
        bundle, RenderRequest(phrases=(query, part), part_of_object=True, dino_pca=True, samples_per_ray=viewer)))
    out["viewer_same_scales"] = float(chosen == dict(model.chosen_scales))
    search_samples = model.config.scale_search_samples_per_ray
    model.config.scale_search_samples_per_ray = 0  # the search reads every sample the render reads
    try:
        out["query_search_all_samples_s"] = median(lambda: model.render_camera(bundle, RenderRequest(phrases=(query,))))
        out["object_part_search_all_samples_s"] = median(
            lambda: model.render_camera(bundle, RenderRequest(phrases=(query, part), part_of_object=True)))
    finally:
        model.config.scale_search_samples_per_ray = search_samples
    out["same_scales_as_searching_all_samples"] = float(chosen == dict(model.chosen_scales))
    return out


def _breakdown_rows(table, breakdown: Dict[str, float], size: str, query: str, part: str, scales: int) -> None:
    table.add_row(f"render {size} s, geometry only", f"{breakdown['geometry_s']:.2f}")
    table.add_row(f"render {size} s, geometry + DINO", f"{breakdown['geometry_dino_s']:.2f}")
    table.add_row(f"render {size} s, {query!r}, {scales} scales searched on a ray subsample", f"{breakdown['query_s']:.2f}")
    table.add_row(f"render {size} s, {query!r}, {scales} scales on every ray (before)", f"{breakdown['query_exhaustive_search_s']:.2f}")
    table.add_row(f"render {size} s, '{query}; {part}' (part on the object)", f"{breakdown['object_part_s']:.2f}")
    table.add_row(f"render {size} s, {query!r}, search on all samples per ray (before)", f"{breakdown['query_search_all_samples_s']:.2f}")
    table.add_row(f"render {size} s, '{query}; {part}', search on all samples per ray (before)",
                  f"{breakdown['object_part_search_all_samples_s']:.2f}")
    table.add_row("same chosen scales either way", "yes" if breakdown["same_scales_as_searching_all_samples"] else "no")
    table.add_row(f"render {size} s, geometry only, the viewer's samples per ray", f"{breakdown['viewer_geometry_s']:.2f}")
    table.add_row(f"render {size} s, '{query}; {part}' + DINO colours as the viewer renders it (its samples per ray)",
                  f"{breakdown['viewer_object_part_s']:.2f}")
    table.add_row("the viewer's chosen scales = the trained counts' ones", "yes" if breakdown["viewer_same_scales"] else "no")


def _loaded_model_main(args) -> None:
    """``--load-config``: the render measurements on a trained model."""
    from nerfstudio.utils.eval_utils import eval_setup
    from nerfstudio.utils.rich_utils import CONSOLE
    from rich.table import Table

    import lerftogo_method.lerftogo_config  # noqa: F401  (registers our classes for torch.load)

    _, pipeline, _, _ = eval_setup(args.load_config, test_mode="inference")
    model = pipeline.model
    model.eval()
    camera = _camera_at(pipeline.datamanager.train_dataset.cameras, 0, args.render_width, args.render_height).to(model.device)
    size = f"{args.render_width}x{args.render_height}"
    CONSOLE.print(f"rendering {size} on {args.load_config}")
    breakdown = render_breakdown(model, camera, args.query, args.part, args.render_repeats, args.device)
    scales = len(model.config.query_scales_m)
    table = Table(title=f"render cost ({args.device}, {torch.get_num_threads()} threads, {args.load_config})")
    table.add_column("measure")
    table.add_column("value", justify="right")
    _breakdown_rows(table, breakdown, size, args.query, args.part, scales)
    CONSOLE.print(table)
    if args.output is not None:
        _write_json(args.output, {"device": args.device, "threads": torch.get_num_threads(), "model": str(args.load_config),
                                  "render": {"width": args.render_width, "height": args.render_height, "query": args.query,
                                             "part": args.part, "num_scales": scales, **breakdown}})
        CONSOLE.print(f"wrote {args.output}")


def _write_json(path: Path, results: Dict) -> None:
    write_atomic(path, (json.dumps(results, indent=2) + "\n").encode("utf-8"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rays", type=int, default=1024, help="rays per batch, both trainers (lerftogo-cpu: 1024)")
    parser.add_argument("--steps", type=int, default=20, help="timed steps per trainer")
    parser.add_argument("--warmup", type=int, default=5, help="untimed steps per trainer first")
    parser.add_argument("--width", type=int, default=160, help="capture width (height = width * 9 / 16)")
    parser.add_argument("--frames", type=int, default=20, help="capture frames")
    parser.add_argument("--render-width", type=int, default=256)
    parser.add_argument("--render-height", type=int, default=144)
    parser.add_argument("--render-repeats", type=int, default=1, help="renders of each kind (median reported)")
    parser.add_argument("--query", default="blue mug")
    parser.add_argument("--part", default="handle", help="part phrase of the object;part render")
    parser.add_argument("--load-config", type=Path, default=None,
                        help="a trained model's config.yml: measure the renders on it (no capture, no training)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--all-samples", action="store_true",
                        help="also time a language trainer on every sample of every ray (the former behaviour)")
    parser.add_argument("--no-render", action="store_true", help="skip the relevancy render")
    parser.add_argument("--output", type=Path, default=None, help="also write the results as JSON here")
    args = parser.parse_args()
    if min(args.rays, args.steps, args.width, args.frames, args.render_width, args.render_height, args.render_repeats) <= 0 or args.warmup < 0:
        parser.error("sizes and counts must be positive (--warmup may be 0)")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    if args.load_config is not None:
        _loaded_model_main(args)
        return

    from lerftogo_method.training import TrainingRequest  # before nerfstudio.utils.writer (see training.py)
    from nerfstudio.utils import writer
    from nerfstudio.utils.rich_utils import CONSOLE
    from rich.table import Table

    from robot.sim.capture import SimCaptureConfig, run_sim_capture

    total = args.warmup + args.steps
    with tempfile.TemporaryDirectory() as tmp:
        capture = Path(tmp) / "mugs"
        CONSOLE.print(f"simulated Mugs capture: {args.frames} frames of {args.width}x{args.width * 9 // 16}")
        run_sim_capture(SimCaptureConfig(scene="mugs", output=capture, width=args.width, height=args.width * 9 // 16,
                                         num_frames=args.frames, seed=args.seed, progress=False))
        common = dict(data=capture, output_dir=Path(tmp) / "outputs", max_steps=total, rays_per_batch=args.rays,
                      language_start=0, device=args.device)
        trainers = {}
        try:
            kinds = [("with language", "profile"), ("geometry only", None), (TAIL, "profile")]
            if args.all_samples:
                kinds.append((ALL_SAMPLES, "profile"))
            for name, extractors in kinds:
                CONSOLE.print(f"setting up the {name} trainer")
                trainers[name] = _trainer(TrainingRequest(**common, clip_extractor=extractors, dino_extractor=extractors,
                                                          timestamp=name.replace(" ", "-").replace(",", "")),
                                          all_samples=name == ALL_SAMPLES, tail=name == TAIL)
            assert trainers["with language"].pipeline.model.language_field is not None
            assert trainers["geometry only"].pipeline.model.language_field is None
            CONSOLE.print("filling the tail's cache with every training pixel")
            cached = _warm_tail_cache(trainers[TAIL])

            times: Dict[str, List[float]] = {name: [] for name in trainers}
            CONSOLE.print(f"training: {args.warmup} warm-up + {args.steps} timed steps each, interleaved")
            for step in range(total):
                for name, trainer in trainers.items():
                    trainer.pipeline.train()
                    trainer.pipeline.model.step = step + 10_000  # past the staged schedule: full loss, language on
                    dt = _timed(lambda: trainer.train_iteration(step), args.device)
                    if step >= args.warmup:
                        times[name].append(dt)

            model = trainers["with language"].pipeline.model
            settings = {"language_samples_per_ray": model.config.language_samples_per_ray,
                        "language_rays_per_batch": trainers["with language"].pipeline.datamanager.config.language_rays_per_batch}
            render = None if args.no_render else _render(model, trainers["with language"], args)
        finally:
            writer.EVENT_WRITERS.clear()
            writer.EVENT_STORAGE.clear()

    step_s = {name: statistics.median(v) for name, v in times.items()}
    ratio = step_s["with language"] / step_s["geometry only"]
    results: Dict = {
        "device": args.device, "threads": torch.get_num_threads(), "rays_per_batch": args.rays,
        "timed_steps": args.steps, "warmup_steps": args.warmup,
        "capture": {"frames": args.frames, "width": args.width, "height": args.width * 9 // 16},
        "language_settings": settings,
        "step_s": {"with_language": step_s["with language"], "geometry_only": step_s["geometry only"]},
        "step_ratio_language_over_geometry": ratio,
        "tail": {"step_s": step_s[TAIL], "ratio_over_with_language": step_s[TAIL] / step_s["with language"],
                 "cached_pixels": cached, "rendered_while_timed": trainers[TAIL].pipeline.model.tail_rays_rendered - cached},
    }
    if ALL_SAMPLES in step_s:
        results["step_s"]["with_language_all_samples"] = step_s[ALL_SAMPLES]
        results["step_ratio_all_samples_over_geometry"] = step_s[ALL_SAMPLES] / step_s["geometry only"]
    if render is not None:
        results["render"] = render

    table = Table(title=f"language field cost ({args.device}, {torch.get_num_threads()} threads, {args.rays} rays/step)")
    table.add_column("measure")
    table.add_column("value", justify="right")
    table.add_row("train s/step, geometry only", f"{step_s['geometry only']:.3f}")
    table.add_row(f"train s/step, with language ({settings['language_samples_per_ray'] or 'all'} samples/ray, "
                  f"{settings['language_rays_per_batch'] or 'all'} rays)", f"{step_s['with language']:.3f}")
    table.add_row("ratio with / without", f"{ratio:.2f}x")
    table.add_row(f"train s/step, language-only tail (frozen geometry, {cached} pixels cached)", f"{step_s[TAIL]:.3f}")
    table.add_row("ratio tail / with language", f"{results['tail']['ratio_over_with_language']:.2f}x")
    if ALL_SAMPLES in step_s:
        table.add_row("train s/step, with language on all samples of all rays", f"{step_s[ALL_SAMPLES]:.3f}")
        table.add_row("ratio all samples / without", f"{results['step_ratio_all_samples_over_geometry']:.2f}x")
    if render is not None:
        table.add_row(f"render {args.render_width}x{args.render_height} s, no query", f"{render['without_query_s']:.2f}")
        table.add_row(f"render {args.render_width}x{args.render_height} s, {args.query!r} ({render['num_scales']} scales)",
                      f"{render['with_query_s']:.2f}")
        table.add_row("text encoding s (query + negatives)", f"{render['text_encode_s']:.3f}")
        table.add_row("chosen scale", f"{render['chosen_scale_m'] * 100:.0f} cm")
        _breakdown_rows(table, render["breakdown"], f"{args.render_width}x{args.render_height}", args.query, args.part,
                        render["num_scales"])
    CONSOLE.print(table)
    if args.output is not None:
        _write_json(args.output, results)
        CONSOLE.print(f"wrote {args.output}")


def _render(model, trainer, args) -> Dict:
    """One view without a query and with ``set_positives([query])`` (CLIP head at every query scale)."""
    from nerfstudio.utils.rich_utils import CONSOLE

    model.eval()
    cameras = trainer.pipeline.datamanager.train_dataset.cameras
    camera = _camera_at(cameras, 0, args.render_width, args.render_height).to(model.device)
    CONSOLE.print(f"rendering {args.render_width}x{args.render_height}: without a query, then {args.query!r}")
    model.set_positives([])
    plain = [_timed(lambda: model.get_outputs_for_camera(camera), args.device) for _ in range(args.render_repeats)]
    encode_s = _timed(lambda: model.set_positives([args.query]), args.device)
    outputs: Dict[str, torch.Tensor] = {}

    def render_query() -> None:
        outputs.update(model.get_outputs_for_camera(camera))

    queried = [_timed(render_query, args.device) for _ in range(args.render_repeats)]
    assert outputs["relevancy_0"].shape == (args.render_height, args.render_width, 1)
    scales = list(model.config.query_scales_m)
    breakdown = render_breakdown(model, camera, args.query, args.part, args.render_repeats, args.device)
    return {"breakdown": breakdown, "width": args.render_width, "height": args.render_height, "query": args.query,
            "num_scales": len(scales), "scale_range_m": [min(scales), max(scales)],
            "chosen_scale_m": model.chosen_scales[args.query], "query_samples_per_ray": model.config.query_samples_per_ray,
            "text_encode_s": encode_s, "without_query_s": statistics.median(plain), "with_query_s": statistics.median(queried)}


if __name__ == "__main__":
    main()
