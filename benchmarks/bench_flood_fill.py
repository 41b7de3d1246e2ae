"""Flood-fill speed on a synthetic 1M-point tabletop (table plane + objects, DINO-like features).

Run: ``python -m benchmarks.bench_flood_fill [--points 1000000] [--dims 128] [--repeats 3] [--method graph]``.

The cloud is a 0.8 m x 0.8 m table (z = 0) plus boxes, cylinders and spheres resting on it, sampled
uniformly by area (about 1 mm spacing at 1M points) with 128-d features: one random cluster centre
per object, offset from the table's mostly along one shared direction (as DINO separates foreground
from background), Gaussian noise (0.15 per dimension) on top. The projection is the first principal
component fitted on a 20k-point subsample (as the top-down foreground fit would provide). Timed: the
projection of all features, the eligibility test and the fill from a seed on one object, i.e.
everything ``flood_fill`` does; building the scene and fitting the PCA are not timed.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Dict, List, Tuple

import numpy as np

from grasping.flood_fill import FloodFillConfig, flood_fill
from grasping.foreground import ForegroundProjection


def _box_surface(rng: np.random.Generator, n: int, center, half) -> np.ndarray:
    half = np.asarray(half, dtype=np.float64)
    areas = np.array([half[1] * half[2], half[1] * half[2], half[0] * half[2], half[0] * half[2], half[0] * half[1], half[0] * half[1]])
    face = rng.choice(6, size=n, p=areas / areas.sum())
    u = rng.uniform(-1, 1, size=(n, 3)) * half
    axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    u[np.arange(n), axis] = sign * half[axis]
    return u + np.asarray(center)


def _cylinder_surface(rng: np.random.Generator, n: int, center, r: float, h: float) -> np.ndarray:
    side, cap = 2 * np.pi * r * h, np.pi * r * r
    kind = rng.choice(2, size=n, p=[side / (side + cap), cap / (side + cap)])  # top cap only (on table)
    th = rng.uniform(0, 2 * np.pi, n)
    rr = np.where(kind == 0, r, r * np.sqrt(rng.uniform(0, 1, n)))
    z = np.where(kind == 0, rng.uniform(0, h, n), h)
    return np.stack([rr * np.cos(th), rr * np.sin(th), z], axis=1) + np.asarray(center)


def _sphere_surface(rng: np.random.Generator, n: int, center, r: float) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True) * r + np.asarray(center)


def make_scene(num_points: int, dims: int, seed: int = 0) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (N, 3), features (N, dims) float32, labels (N,) (0 = table, 1.. = objects)."""
    rng = np.random.default_rng(seed)
    objects = [
        ("box", dict(center=(0.10, 0.05, 0.04), half=(0.04, 0.03, 0.04))),
        ("box", dict(center=(-0.15, 0.12, 0.02), half=(0.06, 0.02, 0.02))),
        ("cyl", dict(center=(0.0, -0.15, 0.0), r=0.035, h=0.12)),
        ("cyl", dict(center=(0.2, -0.1, 0.0), r=0.045, h=0.09)),
        ("sph", dict(center=(-0.12, -0.08, 0.03), r=0.03)),
    ]
    table_area = 0.8 * 0.8

    def area(kind: str, kw: Dict) -> float:
        if kind == "box":
            hx, hy, hz = kw["half"]
            return 8 * (hy * hz + hx * hz + hx * hy)
        if kind == "cyl":
            return 2 * np.pi * kw["r"] * kw["h"] + np.pi * kw["r"] ** 2
        return 4 * np.pi * kw["r"] ** 2

    areas = np.array([table_area] + [area(k, kw) for k, kw in objects])
    counts = np.floor(areas / areas.sum() * num_points).astype(int)
    counts[0] += num_points - counts.sum()
    parts: List[np.ndarray] = [np.column_stack([rng.uniform(-0.4, 0.4, (counts[0], 2)), np.zeros(counts[0])])]
    for (kind, kw), n in zip(objects, counts[1:]):
        fn = {"box": _box_surface, "cyl": _cylinder_surface, "sph": _sphere_surface}[kind]
        parts.append(fn(rng, n, **kw))
    labels = np.concatenate([np.full(n, i) for i, n in enumerate(counts)])
    points = np.concatenate(parts)
    # DINO-like: objects differ from the table mostly along one "foreground" direction (what the first
    # principal component picks up), each by its own amount, plus a smaller object-specific part.
    frng = np.random.default_rng(seed + 1)
    u = frng.normal(size=dims)
    u /= np.linalg.norm(u)
    table = frng.normal(size=dims)
    offsets = 2.0 + 1.0 * np.arange(len(objects))
    centres = np.vstack([table, table + offsets[:, None] * u + 0.03 * frng.normal(size=(len(objects), dims))])
    centres = centres.astype(np.float32)
    features = centres[labels] + 0.15 * rng.standard_normal((num_points, dims), dtype=np.float32)
    return points, features, labels


def _pca_projection(features: np.ndarray, seed: int = 0):
    rng = np.random.default_rng(seed)
    sub = features[rng.choice(len(features), size=min(20_000, len(features)), replace=False)]
    mean = sub.mean(axis=0)
    _, _, vt = np.linalg.svd(sub - mean, full_matrices=False)
    return ForegroundProjection(mean=mean.astype(np.float32), components=vt[:1].astype(np.float32),
                                threshold=0.0, sign_rule="border").project


def main(argv: List[str] | None = None) -> Dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--dims", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--method", choices=["graph", "frontier"], default="graph")
    parser.add_argument("--radius", type=float, default=0.01)
    parser.add_argument("--target", type=int, default=1, help="label to fill from: 1.. objects, 0 the table (worst case)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    points, features, labels = make_scene(args.points, args.dims, args.seed)
    projection = _pca_projection(features, args.seed)
    # Absolute threshold: half the distance between the target's and the nearest other cluster's projections.
    proj = projection(features[:: max(1, len(features) // 200_000)])[:, 0]
    lab = labels[:: max(1, len(features) // 200_000)]
    means = np.array([proj[lab == i].mean() for i in range(labels.max() + 1)])
    target = args.target
    gap = np.min(np.abs(np.delete(means, target) - means[target]))
    cfg = FloodFillConfig(radius=args.radius, threshold=0.5 * gap, relative_threshold=False, method=args.method)
    seed_idx = int(np.flatnonzero(labels == target)[0])

    times, result = [], None
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        result = flood_fill(points, features, seed_idx, cfg, projection)
        times.append(time.perf_counter() - t0)
    truth = labels == target
    got = np.zeros(len(points), dtype=bool)
    got[result] = True
    recall = float((got & truth).sum() / truth.sum())
    precision = float((got & truth).sum() / max(got.sum(), 1))
    out = {
        "points": float(len(points)),
        "object_points": float(truth.sum()),
        "filled": float(got.sum()),
        "recall": recall,
        "precision": precision,
        "median_s": statistics.median(times),
        "min_s": min(times),
    }
    print(
        f"flood fill ({args.method}, r={args.radius * 1e3:.0f} mm, {args.dims}-d features) on {len(points):,} points: "
        f"median {out['median_s']:.3f} s, min {out['min_s']:.3f} s over {args.repeats} runs; "
        f"filled {int(out['filled']):,} of {int(out['object_points']):,} object points "
        f"(recall {recall:.3f}, precision {precision:.3f})"
    )
    return out


if __name__ == "__main__":
    main()
