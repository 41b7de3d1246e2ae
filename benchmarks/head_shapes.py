"""The command line both language-head benchmarks share: every head width x embedding size, one table row each.

``bench_clip_readout`` and ``bench_head_fold`` each compare two ways of running the language field's heads on
``--rays`` x ``--samples`` samples; this runs their ``measure`` on the ``lerftogo-cpu`` (128-wide) and paper
(256-wide) heads for the oracle's 384-dim and CLIP's 512-dim embeddings, prints a line per configuration and
writes the rows as JSON with ``--output``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Callable, Dict

import torch

from robot.files import write_atomic

HEAD_WIDTHS = (128, 256)
EMBEDDING_DIMS = (384, 512)


def run_over_head_shapes(description: str, measure: Callable[[int, int, int, int, int], Dict[str, float]],
                         describe: Callable[[Dict[str, float]], str], rays: int, samples: int, repeats: int,
                         rays_help: str, samples_help: str) -> None:
    """Parse the shared options, then ``measure(hidden, clip_dim, rays, samples, repeats)`` on every head shape;
    ``describe(row)`` is the printed line's comparison."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--rays", type=int, default=rays, help=rays_help)
    parser.add_argument("--samples", type=int, default=samples, help=samples_help)
    parser.add_argument("--repeats", type=int, default=repeats)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for hidden in HEAD_WIDTHS:
        for clip_dim in EMBEDDING_DIMS:
            r = measure(hidden, clip_dim, args.rays, args.samples, args.repeats)
            rows.append({"hidden": hidden, "clip_dim": clip_dim, **r})
            print(f"head {hidden:>3} wide, {clip_dim} dims, {args.rays} rays x {args.samples} samples: {describe(r)}")
    if args.output is not None:
        write_atomic(args.output, json.dumps({"threads": args.threads, "rays": args.rays, "samples": args.samples,
                                              "repeats": args.repeats, "rows": rows}, indent=2).encode())
