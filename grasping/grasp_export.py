"""Write a grasp query's result to a folder: grasps, their score parts, and point clouds to look at.

``DIR/grasps.npy``        (N, 17) graspnetAPI rows, world frame, best first (column 0 = combined score)
``DIR/grasps.json``       query, score parts per grasp, chosen scales, timings, provenance
``DIR/scene_relevancy.ply`` the scene cloud coloured by part relevancy (turbo-like ramp; grey off the object)
``DIR/object_mask.ply``   the extracted object's points in their rendered colours
``DIR/top_down.png``      the top-down render with the foreground and the object mask outlined

The folder is staged beside its destination and renamed into place: a failure leaves nothing behind.
:func:`check_destination` tries the destination's folder before the (slow) query runs; a write that
still fails (a full disk) raises :class:`ResultWriteError`, one sentence naming the file.
"""

from __future__ import annotations

import datetime
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Dict, Optional

import numpy as np
from PIL import Image

from robot.hardware.grasp_row import save_grasps
from grasping.grasp_query import GraspQueryResult
from robot.files import check_writable

__all__ = ["ResultWriteError", "check_destination", "relevancy_colors", "write_grasp_result"]


class ResultWriteError(RuntimeError):
    """Writing the results failed part-way (e.g. the disk filled up); nothing was left behind."""


def check_destination(output: Path, overwrite: bool = False) -> None:
    """Raise ``FileExistsError`` / ``PermissionError`` (one sentence) unless ``output`` can be written: a probe
    file in the nearest existing folder above it, where the results are staged (permission bits lie to root)."""
    output = Path(output)
    if output.exists() and not overwrite and (not output.is_dir() or any(output.iterdir())):
        raise FileExistsError(f"{output} exists and is not empty; pass --overwrite to replace it")
    try:
        check_writable(output)
    except ValueError as err:
        raise PermissionError(str(err)) from None


def relevancy_colors(values: np.ndarray) -> np.ndarray:
    """[0, 1] -> RGB on a blue-green-yellow-red ramp (low relevancy cold, high hot)."""
    v = np.clip(np.asarray(values, dtype=np.float64), 0, 1)[:, None]
    stops = np.array([[0.19, 0.07, 0.23], [0.10, 0.55, 0.95], [0.20, 0.90, 0.45], [0.98, 0.80, 0.15], [0.80, 0.10, 0.05]])
    pos = v * (len(stops) - 1)
    i = np.clip(np.floor(pos).astype(int), 0, len(stops) - 2)[:, 0]
    f = pos[:, 0] - i
    return stops[i] * (1 - f)[:, None] + stops[i + 1] * f[:, None]


def _write_ply(path: Path, points: np.ndarray, colors: np.ndarray, normals: Optional[np.ndarray] = None) -> None:
    """Binary little-endian PLY (x y z [nx ny nz] as float64, red green blue as uchar), as Open3D writes it.
    Written with numpy, so a failed write raises ``OSError`` with its cause (Open3D's RPly prints a line per
    failed element and only returns False)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if normals is not None:
        fields += [("nx", "<f8"), ("ny", "<f8"), ("nz", "<f8")]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rows = np.empty(len(points), dtype=np.dtype(fields))
    rows["x"], rows["y"], rows["z"] = points.T
    if normals is not None:
        rows["nx"], rows["ny"], rows["nz"] = np.asarray(normals, dtype=np.float64).reshape(-1, 3).T
    rgb = np.round(np.clip(np.asarray(colors, dtype=np.float64).reshape(-1, 3), 0, 1) * 255).astype(np.uint8)
    rows["red"], rows["green"], rows["blue"] = rgb.T
    kinds = {"<f8": "double", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}"]
    header += [f"property {kinds[t]} {name}" for name, t in fields] + ["end_header", ""]
    try:
        with open(path, "wb") as f:
            f.write("\n".join(header).encode("ascii"))
            f.write(rows.tobytes())
    except OSError as err:  # a failed write() names no file: say which one
        raise OSError(err.errno, err.strerror, str(path)) from None


def _top_down_png(result: GraspQueryResult, path: Path) -> None:
    ex = result.extracted
    if ex is None:
        return
    view = ex.top_down
    img = (np.clip(view.rgb, 0, 1) * 255).astype(np.uint8).copy()
    h, w = img.shape[:2]
    # object mask projected into the top-down view
    uv, z = view.camera.project_world(ex.points)
    ok = z > 1e-6
    u = np.round(uv[ok, 0] - 0.5).astype(int)  # nearest pixel centre
    v = np.round(uv[ok, 1] - 0.5).astype(int)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    img[v[inside], u[inside]] = (0.5 * img[v[inside], u[inside]] + 0.5 * np.array([255, 40, 40])).astype(np.uint8)
    edge = ex.foreground ^ np.pad(ex.foreground, 1, mode="edge")[1:-1, 2:]
    img[edge] = [255, 255, 255]
    Image.fromarray(img).save(path)


def write_grasp_result(result: GraspQueryResult, output: Path, provenance: Optional[Dict[str, Any]] = None,
                       overwrite: bool = False) -> Path:
    """Write everything into ``output`` (atomically); returns the folder. ``ResultWriteError`` when a write
    fails (nothing is left behind)."""
    output = Path(output)
    if output.exists() and not overwrite and any(output.iterdir()):
        raise FileExistsError(f"{output} exists and is not empty; pass --overwrite to replace it")
    try:
        output.parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{output.name}.", dir=output.parent))
    except OSError as err:
        raise ResultWriteError(f"could not write the results to {output}: {err.strerror or err}") from None
    try:
        r = result.ranked
        meta: Dict[str, Any] = {
            "query": f"{result.object_phrase}; {result.part_phrase}",
            "object": result.object_phrase,
            "part": result.part_phrase,
            "scene": result.scene_name,
            "feature_source": result.feature_source,
            "semantics": result.semantics,
            "frame": "world, metres, z up, origin at the table-top centre",
            "scores": r.parts(),
            "object_scale_m": None if result.extracted is None else result.extracted.scale,
            "object_seed": None if result.extracted is None else result.extracted.seed,
            "object_seed_relevancy": None if result.extracted is None else result.extracted.seed_relevancy,
            "object_num_points": None if result.extracted is None else int(len(result.extracted.points)),
            "part_scale_m": None if result.part is None else result.part.scale,
            "num_instances": len(result.instances),
            "scene_cloud_points": int(len(result.cloud)),
            "timings_s": result.timings,
            "created": datetime.datetime.now().isoformat(timespec="seconds"),
            "provenance": dict(provenance or {}),
        }
        save_grasps(stage / "grasps.npy", result.grasps, meta)
        cloud = result.cloud
        colors = np.where(result.object_mask[:, None], relevancy_colors(result.scene_relevancy), 0.55)
        _write_ply(stage / "scene_relevancy.ply", cloud.points, colors, cloud.normals)
        if result.extracted is not None:
            _write_ply(stage / "object_mask.ply", result.extracted.points, result.extracted.colors)
            _top_down_png(result, stage / "top_down.png")
        if output.exists():
            shutil.rmtree(output)
        os.replace(stage, output)
    except OSError as err:
        shutil.rmtree(stage, ignore_errors=True)
        name = Path(err.filename).name if err.filename else None
        where = f"{output / name}" if name and Path(err.filename).parent == stage else str(output)
        raise ResultWriteError(f"could not write {where}: {err.strerror or err}") from None
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return output
