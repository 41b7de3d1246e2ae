"""How clean a trained model's scene cloud is: floaters and normals against the simulated scene's meshes.

``python -m benchmarks.bench_scene_cloud --load-config A/config.yml [--load-config B/config.yml ...] [--output out.json]``

For each model (trained on a ``lerftogo-sim-capture`` capture, whose ``ground_truth/`` holds the meshes),
the training views are rendered once (geometry only) and two clouds are made from the same renders:

* ``before``: median depth and the 0.5 accumulation threshold, then the outlier filters and voxel grid
  (what the scene cloud was), with PCA normals of 20 neighbours (oriented to the viewpoints);
* ``after``: :class:`grasping.scene_cloud.SceneCloudConfig`'s defaults (single depth per ray, grazing
  rule, multi-view consistency, the same filters), with the depth-image normals it stores.

Per cloud: points, the fraction farther than 1 cm from every mesh (floaters) and the 50th/90th percentile
of that distance, the median angle between each point's normal and the normal of the nearest mesh
triangle (over points within 1 cm), and completeness: the fraction of the ground-truth scene's own cloud
(exact depth from the same cameras: what the views can see) that has a cloud point within 5 mm, over
everything and over the objects only. The ground-truth scene's cloud is measured the same way.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Dict, List

import numpy as np


def _mesh_scene(capture: Path):
    """open3d raycasting scene of every ground-truth part mesh."""
    import open3d as o3d

    gt = capture / "ground_truth"
    manifest = json.loads((gt / "manifest.json").read_text())
    scene = o3d.t.geometry.RaycastingScene()
    for p in manifest["parts"]:
        if "mesh" in p:
            mesh = o3d.io.read_triangle_mesh(str(gt / p["mesh"]))
            scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


def cloud_quality(points: np.ndarray, normals: np.ndarray, meshes, reference: np.ndarray, on_objects: np.ndarray) -> Dict[str, float]:
    """Floaters, distance percentiles and normal error against ``meshes``; completeness of ``reference``."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    if len(points) == 0:
        return {"points": 0}
    gap, _ = cKDTree(points).query(reference)
    covered = gap <= 0.005
    closest = meshes.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
    nearest = closest["points"].numpy().astype(np.float64)
    mesh_normals = closest["primitive_normals"].numpy().astype(np.float64)
    dist = np.linalg.norm(points - nearest, axis=1)
    near = dist <= 0.01
    cos = np.abs(np.einsum("ij,ij->i", normals[near], mesh_normals[near]))  # mesh normals' sign is arbitrary
    return {"points": int(len(points)), "floater_fraction": float(np.mean(dist > 0.01)),
            "distance_p50_cm": float(np.percentile(dist, 50) * 100), "distance_p90_cm": float(np.percentile(dist, 90) * 100),
            "normal_error_median_deg": float(np.degrees(np.median(np.arccos(np.clip(cos, 0, 1))))) if near.any() else float("nan"),
            "completeness": float(covered.mean()), "object_completeness": float(covered[on_objects].mean()) if on_objects.any() else float("nan")}


def _before(scene, views, config):
    """The cloud as it was built: no per-pixel rules, PCA normals."""
    from grasping.point_cloud import clean_point_cloud

    pts = np.concatenate([v.points[v.valid] for v in views])
    cols = np.concatenate([v.rgb[v.valid] for v in views])
    viewpoints = np.concatenate([np.broadcast_to(v.camera.position, (int(v.valid.sum()), 3)) for v in views])
    lo, hi = scene.workspace()
    cleanup = replace(config.cleanup, workspace_lower=tuple(map(float, lo)), workspace_upper=tuple(map(float, hi)))
    p, _, n = clean_point_cloud(pts, cols, cleanup, viewpoints=viewpoints)
    return p, n


def measure(scene, capture: Path, reference: np.ndarray, on_objects: np.ndarray) -> Dict[str, Dict[str, float]]:
    from grasping.scene_cloud import SceneCloudConfig, cloud_from_views, render_cloud_views

    config = SceneCloudConfig()
    meshes = _mesh_scene(capture)
    t = time.perf_counter()
    views = render_cloud_views(scene, config)
    render_s = time.perf_counter() - t
    out: Dict[str, Dict[str, float]] = {}
    t = time.perf_counter()
    p, n = _before(scene, views, config)
    out["before"] = {**cloud_quality(p, n, meshes, reference, on_objects), "clean_s": time.perf_counter() - t}
    t = time.perf_counter()
    cloud = cloud_from_views(scene, views, config)
    out["after"] = {**cloud_quality(cloud.points, cloud.normals, meshes, reference, on_objects), "clean_s": time.perf_counter() - t}
    out["render_s"] = {"views": len(views), "seconds": render_s}  # type: ignore[assignment]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--load-config", type=Path, action="append", required=True,
                        help="config.yml of a lerftogo model trained on a simulated capture (repeatable)")
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()

    from nerfstudio.utils.rich_utils import CONSOLE
    from rich.table import Table

    from grasping.ground_truth_scene import GroundTruthSceneConfig
    from grasping.nerf_scene import NerfSceneConfig
    from grasping.scene_cloud import SceneCloudConfig, cloud_from_views, render_cloud_views
    from lerftogo_method.features.oracle import ROLE_OBJECT

    results: Dict[str, Dict] = {}
    for config_path in args.load_config:
        scene = NerfSceneConfig().setup(config_path)
        capture = scene.data_dir
        if not (capture / "ground_truth" / "manifest.json").is_file():
            parser.error(f"{config_path} was not trained on a simulated capture ({capture} has no ground_truth/)")
        gt = GroundTruthSceneConfig().setup(capture)
        name = gt.name
        # What the training views can see, exactly: every pixel of the ground truth's renders (no rules).
        exact = cloud_from_views(gt, render_cloud_views(gt), SceneCloudConfig(max_view_angle_deg=90.0, min_confirming_views=0))
        labels = gt.label_of_points(exact.points)
        on_objects = np.array([gt.labels.roles[k] == ROLE_OBJECT for k in labels])
        CONSOLE.print(f"{name}: rendering the training views of {config_path}")
        results[f"{name} (nerf)"] = measure(scene, capture, exact.points, on_objects)
        results[f"{name} (ground truth)"] = measure(gt, capture, exact.points, on_objects)

    table = Table(title="scene cloud against the meshes (floaters: > 1 cm from every surface)")
    for col in ("scene", "cloud", "points", "floaters", "p50 (cm)", "p90 (cm)", "normal error (deg)", "complete", "objects complete", "clean s"):
        table.add_column(col, justify="right" if col not in ("scene", "cloud") else "left")
    for scene_name, r in results.items():
        for variant in ("before", "after"):
            q = r[variant]
            table.add_row(scene_name, variant, str(q["points"]), f"{q['floater_fraction'] * 100:.1f} %", f"{q['distance_p50_cm']:.2f}",
                          f"{q['distance_p90_cm']:.2f}", f"{q['normal_error_median_deg']:.1f}", f"{q['completeness'] * 100:.0f} %",
                          f"{q['object_completeness'] * 100:.0f} %", f"{q['clean_s']:.1f}")
    CONSOLE.print(table)
    if args.output is not None:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(results, indent=2) + "\n")
        CONSOLE.print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
