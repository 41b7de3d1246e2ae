"""The benchmark's figure per scene: for each query, the top-down view with the object mask and the grasps.

Each panel is the grasping stage's own top-down render (the view object extraction ran on), upscaled,
with

* the extracted object tinted green (pixels whose surface lies within ``mask_radius`` of an extracted
  object point), and the seed point as a white cross;
* the next best-ranked grasps as thin grey gripper outlines;
* the chosen grasp as a thick outline: green if executed and lifted, orange if executed and not lifted,
  red if no grasp was feasible (the top-ranked one is drawn);
* a caption with the query and the judgement.

A gripper outline is the robot's gripper (:mod:`robot.hardware.gripper`) open for the grasp: the two
fingers from the palm's face to the fingertips, the palm's face joining them and a stub back along the
approach, projected into the view. Drawn with
PIL only (a pinned dependency), so the benchmark needs no plotting library.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple

import numpy as np
from jaxtyping import Float
from PIL import Image, ImageDraw, ImageFont
from scipy.spatial import cKDTree

from grasping.scene import SceneView, VirtualCamera
from robot.hardware.gripper import DEFAULT_GRIPPER, ParallelGripper

__all__ = ["FigureConfig", "query_panel", "scene_figure", "png_bytes"]

GREEN, ORANGE, RED, GREY, WHITE = (40, 220, 60), (255, 160, 0), (255, 40, 40), (190, 190, 190), (255, 255, 255)


@dataclass
class FigureConfig:
    upscale: int = 3
    """Panel pixels per top-down pixel."""
    mask_radius: float = 0.006
    """A top-down pixel is on the object when its surface point is this close (m) to an extracted point."""
    mask_tint: float = 0.55
    other_grasps: int = 5
    """Next best-ranked grasps drawn thin (0: none)."""
    gripper: ParallelGripper = field(default_factory=lambda: DEFAULT_GRIPPER)
    columns: int = 3
    caption_height: int = 44
    font_size: int = 14


def _project(camera: VirtualCamera, points: Float[np.ndarray, "N 3"]) -> Tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) and whether each point is in front of the camera (only those are drawn)."""
    uv, z = camera.project_world(points)
    return uv, z > 1e-6


def _gripper_segments(row: np.ndarray, gripper: ParallelGripper) -> List[Tuple[np.ndarray, np.ndarray]]:
    R, t, w, depth = row[4:13].reshape(3, 3), row[13:16], float(row[1]), float(row[3])
    x, y = R[:, 0], R[:, 1]
    half = gripper.opening(w) / 2
    left, right = t + y * half, t - y * half
    back = (depth - gripper.finger_length) * x  # the palm's face
    return [(left + back, left + depth * x), (right + back, right + depth * x), (left + back, right + back),
            (t + back, t + back - 0.05 * x)]


def _draw_gripper(draw: ImageDraw.ImageDraw, camera: VirtualCamera, row: np.ndarray, scale: int, color, width: int,
                  gripper: ParallelGripper) -> None:
    """Fingers and palm at ``width`` pixels, the approach stub thinner."""
    for k, (a, b) in enumerate(_gripper_segments(row, gripper)):
        uv, front = _project(camera, np.stack([a, b]))
        if front.all():
            draw.line([tuple(uv[0] * scale), tuple(uv[1] * scale)], fill=color, width=width if k < 3 else max(1, width // 2))


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has one bitmap size
        return ImageFont.load_default()


def query_panel(view: SceneView, object_points: Optional[Float[np.ndarray, "M 3"]], seed: Optional[np.ndarray],
                grasps: Float[np.ndarray, "N 17"], chosen: Optional[int], status: str, caption: Sequence[str],
                config: Optional[FigureConfig] = None) -> Image.Image:
    """One query's panel. ``status`` is ``lifted``, ``not lifted`` or ``infeasible`` (colour of ``chosen``)."""
    cfg = config or FigureConfig()
    rgb = np.where(view.valid[..., None], np.clip(view.rgb, 0, 1), 0.12)
    if object_points is not None and len(object_points):
        d, _ = cKDTree(np.asarray(object_points, float)).query(view.points.reshape(-1, 3), distance_upper_bound=cfg.mask_radius)
        mask = (np.isfinite(d).reshape(view.valid.shape)) & view.valid
        rgb = np.where(mask[..., None], (1 - cfg.mask_tint) * rgb + cfg.mask_tint * np.array([0.1, 0.9, 0.2]), rgb)
    h, w = view.valid.shape
    s = cfg.upscale
    img = Image.fromarray((rgb * 255).astype(np.uint8)).resize((w * s, h * s), Image.NEAREST)
    panel = Image.new("RGB", (w * s, h * s + cfg.caption_height), (24, 24, 24))
    panel.paste(img, (0, 0))
    draw = ImageDraw.Draw(panel)
    grasps = np.asarray(grasps, float).reshape(-1, 17)
    others = [i for i in range(len(grasps)) if i != chosen][: cfg.other_grasps]
    for i in others:
        _draw_gripper(draw, view.camera, grasps[i], s, GREY, 1, cfg.gripper)
    if chosen is not None and chosen < len(grasps):
        color = {"lifted": GREEN, "not lifted": ORANGE}.get(status, RED)
        _draw_gripper(draw, view.camera, grasps[chosen], s, color, 4, cfg.gripper)
    if seed is not None:
        uv, front = _project(view.camera, np.asarray(seed, float)[None])
        if front[0]:
            u, v = uv[0] * s
            draw.line([(u - 6, v), (u + 6, v)], fill=WHITE, width=2)
            draw.line([(u, v - 6), (u, v + 6)], fill=WHITE, width=2)
    font = _font(cfg.font_size)
    for k, line in enumerate(caption[:2]):
        while len(line) > 4 and draw.textlength(line, font=font) > w * s - 12:
            line = line[:-4] + "..."
        draw.text((6, h * s + 4 + k * (cfg.font_size + 4)), line, fill=WHITE, font=font)
    return panel


def scene_figure(panels: Sequence[Image.Image], title: str, config: Optional[FigureConfig] = None) -> Image.Image:
    """Panels on a grid under a title line."""
    cfg = config or FigureConfig()
    if not panels:
        raise ValueError("a scene figure needs at least one panel")
    pw, ph = max(p.width for p in panels), max(p.height for p in panels)
    cols = min(cfg.columns, len(panels))
    rows = (len(panels) + cols - 1) // cols
    width = cols * pw + (cols + 1) * 6
    font = _font(cfg.font_size + 2)
    lines = _wrap(title.split(" | "), font, width - 16)
    top = len(lines) * (cfg.font_size + 6) + 10
    fig = Image.new("RGB", (width, top + rows * (ph + 6)), (10, 10, 10))
    draw = ImageDraw.Draw(fig)
    for k, line in enumerate(lines):
        draw.text((8, 6 + k * (cfg.font_size + 6)), line, fill=WHITE, font=font)
    for k, p in enumerate(panels):
        r, c = divmod(k, cols)
        fig.paste(p, (6 + c * (pw + 6), top + r * (ph + 6)))
    return fig


def _wrap(pieces: Sequence[str], font, width: int) -> List[str]:
    """Join ``pieces`` with " | " into as few lines as fit ``width`` pixels."""
    measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    lines: List[str] = []
    for piece in pieces:
        joined = f"{lines[-1]} | {piece}" if lines else piece
        if lines and measure.textlength(joined, font=font) <= width:
            lines[-1] = joined
        else:
            lines.append(piece)
    return lines


def png_bytes(image: Image.Image) -> bytes:
    buf = io.BytesIO()
    image.save(buf, format="PNG")
    return buf.getvalue()
