"""Forward+backward timing of our hash encoding vs nerfstudio's torch fallback, side by side.

Run: ``python -m benchmarks.bench_hash_encoding [--device cuda] [--points 4096] [--repeats 20]``.
Each repeat is one ``encoding(x).sum().backward()`` with the table's gradient reset to ``None`` first
(as ``optimizer.zero_grad()`` does) and positions that do not require grad (as in nerfstudio's proposal
networks). Repeats of the two implementations are interleaved so background load hits both alike.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Callable, Dict, List

import torch
from nerfstudio.field_components.encodings import HashEncoding as NerfstudioHashEncoding

from lerftogo_method.hash_encoding import HashEncoding


def _parse_args(argv: List[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--points", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=20, help="timed repeats per implementation")
    parser.add_argument("--warmup", type=int, default=3, help="untimed repeats per implementation")
    parser.add_argument("--num-levels", type=int, default=16)
    parser.add_argument("--log2-hashmap-size", type=int, default=19)
    parser.add_argument("--features-per-level", type=int, default=2)
    parser.add_argument("--min-res", type=int, default=16)
    parser.add_argument("--max-res", type=int, default=2048)
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args(argv)


def _step(encoding: torch.nn.Module, x: torch.Tensor, device: torch.device) -> float:
    """One timed forward+backward in milliseconds."""
    encoding.hash_table.grad = None
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    encoding(x).sum().backward()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return (time.perf_counter() - start) * 1e3


def main(argv: List[str] | None = None) -> Dict[str, float]:
    args = _parse_args(argv)
    device = torch.device(args.device)
    torch.manual_seed(args.seed)
    cfg = dict(
        num_levels=args.num_levels,
        min_res=args.min_res,
        max_res=args.max_res,
        log2_hashmap_size=args.log2_hashmap_size,
        features_per_level=args.features_per_level,
    )
    encodings: Dict[str, torch.nn.Module] = {
        "ours (lerftogo_method.hash_encoding)": HashEncoding(**cfg).to(device),
        'nerfstudio (implementation="torch")': NerfstudioHashEncoding(**cfg, implementation="torch").to(device),
    }
    x = torch.rand(args.points, 3, device=device)
    steps: Dict[str, Callable[[], float]] = {name: (lambda e=enc: _step(e, x, device)) for name, enc in encodings.items()}

    for _ in range(args.warmup):
        for step in steps.values():
            step()
    times: Dict[str, List[float]] = {name: [] for name in steps}
    for _ in range(args.repeats):
        for name, step in steps.items():
            times[name].append(step())

    medians = {name: statistics.median(ts) for name, ts in times.items()}
    ours, theirs = medians.values()
    device_name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu, {torch.get_num_threads()} threads"
    print(
        f"hash encoding forward+backward: {args.points} points, {args.num_levels} levels, "
        f"2^{args.log2_hashmap_size} rows/level, {args.features_per_level} features, res {args.min_res}..{args.max_res}; "
        f"{device_name}; median of {args.repeats} interleaved repeats after {args.warmup} warm-up"
    )
    width = max(len(name) for name in medians)
    print(f"{'implementation':<{width}}  {'median ms':>10}  {'min ms':>8}  {'max ms':>8}")
    for name, ts in times.items():
        print(f"{name:<{width}}  {medians[name]:>10.2f}  {min(ts):>8.2f}  {max(ts):>8.2f}")
    print(f"speed-up (nerfstudio / ours): {theirs / ours:.2f}x")
    return {"ours_ms": ours, "nerfstudio_ms": theirs, "ratio": theirs / ours}


if __name__ == "__main__":
    main()
