"""Forward+backward timing of our hash encoding vs nerfstudio's torch fallback, side by side.

Run: ``python -m benchmarks.bench_hash_encoding [--device cuda] [--points 4096,262144] [--repeats 20]
[--threads N] [--baseline OLD_hash_encoding.py] [--compile]``.

Each repeat is one ``encoding(x).sum().backward()`` on uniformly random points, with the table's gradient
reset to ``None`` first (as ``optimizer.zero_grad()`` does) and positions that do not require grad (as in
nerfstudio's proposal networks). Repeats of the implementations are interleaved so background load hits
all alike; the table gives the median (and min/max) milliseconds and nerfstudio's median over each one's.

Rows:

* ``ours`` and ``nerfstudio (implementation="torch")``, at every ``--points`` size;
* ``--baseline FILE``: the ``HashEncoding`` of another copy of ``lerftogo_method/hash_encoding.py`` (e.g.
  ``git show <commit>:lerftogo_method/hash_encoding.py > old.py``), for a before/after in one run;
* ``--compile``: ``torch.compile`` of ours, with its one-off warm-up time reported separately;
* ``memory floor``: what any implementation with one gather and one scatter must do with our corner rows,
  i.e. one ``index_select`` of the corner rows, one ``scatter_add_`` of as many values (faster than
  ``index_add_`` on CPU) and zeroing a table-sized gradient (index maths, blending and the output are left out).
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import time
from pathlib import Path
from typing import Callable, Dict, List

import torch
from nerfstudio.field_components.encodings import HashEncoding as NerfstudioHashEncoding

from lerftogo_method.hash_encoding import HashEncoding, _corners

NERFSTUDIO = 'nerfstudio (implementation="torch")'
OURS = "ours (lerftogo_method.hash_encoding)"
FLOOR = "memory floor (1 gather + 1 scatter + zeroing)"


def _parse_args(argv: List[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--points", default="4096,262144", help="comma-separated point counts")
    parser.add_argument("--repeats", type=int, default=20,
                        help="timed repeats per implementation at 4096 points (fewer for more points, at least 3)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed repeats per implementation")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--num-levels", type=int, default=16)
    parser.add_argument("--log2-hashmap-size", type=int, default=19)
    parser.add_argument("--features-per-level", type=int, default=2)
    parser.add_argument("--min-res", type=int, default=16)
    parser.add_argument("--max-res", type=int, default=2048)
    parser.add_argument("--baseline", type=Path, default=None, help="another hash_encoding.py to time alongside")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile of ours (warm-up reported)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        args.points = [int(p) for p in str(args.points).split(",") if p]
    except ValueError:
        parser.error("--points takes comma-separated integers, e.g. 4096,262144")
    if not args.points or min(args.points) <= 0 or args.repeats <= 0 or args.warmup < 0:
        parser.error("point counts and --repeats must be positive, --warmup non-negative")
    if args.baseline is not None and not args.baseline.is_file():
        parser.error(f"--baseline {args.baseline} is not a file")
    return args


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _step(encoding: torch.nn.Module, table: torch.Tensor, x: torch.Tensor, device: torch.device) -> float:
    """One timed forward+backward in milliseconds."""
    table.grad = None
    _sync(device)
    start = time.perf_counter()
    encoding(x).sum().backward()
    _sync(device)
    return (time.perf_counter() - start) * 1e3


def _floor_step(index: torch.Tensor, rows: int, features: int, device: torch.device) -> Callable[[], float]:
    """The gather + scatter + zeroing that one pass over the corner rows costs (complex rows, as ours)."""
    dtype = torch.complex64 if features == 2 else torch.float32
    table = torch.zeros(rows, dtype=dtype, device=device)
    values = torch.ones(index.numel(), dtype=dtype, device=device)
    grad = torch.zeros_like(table)

    def step() -> float:
        _sync(device)
        start = time.perf_counter()
        table.index_select(0, index)
        grad.zero_().scatter_add_(0, index, values)
        _sync(device)
        return (time.perf_counter() - start) * 1e3

    return step


def _load_baseline(path: Path) -> type:
    spec = importlib.util.spec_from_file_location("hash_encoding_baseline", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.HashEncoding


def main(argv: List[str] | None = None) -> Dict[int, Dict[str, float]]:
    args = _parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(args.seed)
    cfg = dict(num_levels=args.num_levels, min_res=args.min_res, max_res=args.max_res,
               log2_hashmap_size=args.log2_hashmap_size, features_per_level=args.features_per_level)
    ours = HashEncoding(**cfg).to(device)
    encodings: Dict[str, torch.nn.Module] = {OURS: ours}
    if args.baseline is not None:
        encodings[f"baseline ({args.baseline.name})"] = _load_baseline(args.baseline)(**cfg).to(device)
    encodings[NERFSTUDIO] = NerfstudioHashEncoding(**cfg, implementation="torch").to(device)
    for enc in encodings.values():  # one table for all: same work, same outputs
        with torch.no_grad():
            enc.hash_table.copy_(ours.hash_table)
    compile_warmup: Dict[int, float] = {}
    if args.compile:
        encodings["ours, torch.compile"] = torch.compile(ours, dynamic=False)
    device_name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu, {torch.get_num_threads()} threads"
    print(f"hash encoding forward+backward: {args.num_levels} levels, 2^{args.log2_hashmap_size} rows/level, "
          f"{args.features_per_level} features, res {args.min_res}..{args.max_res}; {device_name}; "
          f"random points, median of interleaved repeats after {args.warmup} warm-up")

    results: Dict[int, Dict[str, float]] = {}
    for n in args.points:
        repeats = max(3, min(args.repeats, args.repeats * 4096 // n))
        x = torch.rand(n, 3, device=device)
        steps: Dict[str, Callable[[], float]] = {
            name: (lambda e=enc: _step(e, ours.hash_table if "compile" in name else e.hash_table, x, device))
            for name, enc in encodings.items()}
        index, _ = _corners(x, ours.level_params, ours.num_dense_levels)
        steps[FLOOR] = _floor_step(index.reshape(-1), ours.hash_table.shape[0], args.features_per_level, device)
        if args.compile:
            compile_warmup[n] = steps["ours, torch.compile"]()  # includes compiling for this shape
        for _ in range(args.warmup):
            for step in steps.values():
                step()
        times: Dict[str, List[float]] = {name: [] for name in steps}
        for _ in range(repeats):
            for name, step in steps.items():
                times[name].append(step())
        medians = {name: statistics.median(ts) for name, ts in times.items()}
        results[n] = medians
        width = max(len(name) for name in medians)
        print(f"\n{n} points ({repeats} repeats)")
        print(f"{'implementation':<{width}}  {'median ms':>10}  {'min ms':>8}  {'max ms':>8}  {'nerfstudio / this':>17}")
        for name, ts in times.items():
            ratio = medians[NERFSTUDIO] / medians[name]
            print(f"{name:<{width}}  {medians[name]:>10.2f}  {min(ts):>8.2f}  {max(ts):>8.2f}  {ratio:>16.2f}x")
        if args.compile:
            print(f"torch.compile warm-up (first call at this shape): {compile_warmup[n] / 1e3:.1f} s")
    return results


if __name__ == "__main__":
    main()
