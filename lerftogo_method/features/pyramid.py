"""Geometry of LERF's multi-scale CLIP crop pyramid, and the per-ray lookup into it.

Shared by every CLIP extractor (real OpenCLIP and the simulated oracle), so that what is stored per
image and what the training loss samples from agree by construction.

Coordinates are continuous image coordinates in pixels: the image spans ``[0, W] x [0, H]`` and
pixel ``(col i, row j)`` has its centre at ``(i + 0.5, j + 0.5)`` (so integer ray indices from a
nerfstudio batch need ``+ 0.5``; see :func:`pixel_centers`).

Level ``l`` holds square crops of side ``s_l`` pixels, the sizes linearly spaced from ``min_crop`` to
``max_crop`` times the image *height* (the paper: 5% to 35% of image height, 6 levels). Crop centres
lie on a regular grid per level: the first and last centres sit ``s_l / 2`` from the borders (so
every crop lies inside the image) and the centres between are evenly spaced with a spacing of at
most the stride ``s_l * (1 - overlap)``; the crops of every level therefore cover the whole image.
Only when a crop is larger than the image along an axis is there a single centre at the middle of
that axis, the crop then reaching past the border (extractors document how they pad).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor


@dataclass
class PyramidConfig:
    """The crop pyramid (defaults: the paper's, biased to object and part sizes)."""

    num_levels: int = 6
    min_crop: float = 0.05
    """Smallest crop side as a fraction of the image height."""
    max_crop: float = 0.35
    """Largest crop side as a fraction of the image height."""
    overlap: float = 0.5
    """Fraction of a crop shared with its neighbour; the stride is ``crop * (1 - overlap)``."""

    def __post_init__(self) -> None:
        if self.num_levels < 1:
            raise ValueError(f"num_levels must be >= 1, got {self.num_levels}")
        if not 0.0 < self.min_crop <= self.max_crop:
            raise ValueError(f"need 0 < min_crop <= max_crop, got {self.min_crop}, {self.max_crop}")
        if self.num_levels > 1 and self.min_crop == self.max_crop:
            raise ValueError("several pyramid levels need min_crop < max_crop")
        if not 0.0 <= self.overlap < 1.0:
            raise ValueError(f"overlap must be in [0, 1), got {self.overlap}")

    def identity(self) -> dict:
        return {"num_levels": self.num_levels, "min_crop": self.min_crop, "max_crop": self.max_crop, "overlap": self.overlap}


def _centres(extent: float, crop: float, stride: float) -> np.ndarray:
    """Evenly spaced centres from crop/2 to extent - crop/2, spacing <= stride (one centre if the crop does not fit)."""
    span = extent - crop
    if span <= 0:
        return np.array([extent / 2.0])
    count = int(math.ceil(span / stride - 1e-9)) + 1
    return np.linspace(crop / 2.0, extent - crop / 2.0, count)


@dataclass(frozen=True, eq=False)
class PyramidLevel:
    crop_size: float
    """Crop side in pixels."""
    xs: np.ndarray
    """(C,) crop centre x coordinates (columns of the level's grid)."""
    ys: np.ndarray
    """(R,) crop centre y coordinates (rows)."""

    @property
    def shape(self) -> Tuple[int, int]:
        return len(self.ys), len(self.xs)

    @property
    def num_crops(self) -> int:
        return len(self.ys) * len(self.xs)

    def boxes(self) -> Float[np.ndarray, "n 4"]:
        """Crop boxes ``(x0, y0, x1, y1)`` in row-major grid order (row r, column c -> r * C + c)."""
        cy, cx = np.meshgrid(self.ys, self.xs, indexing="ij")
        half = self.crop_size / 2.0
        return np.stack([cx - half, cy - half, cx + half, cy + half], axis=-1).reshape(-1, 4)

    def centres(self) -> Float[np.ndarray, "n 2"]:
        """Crop centres ``(x, y)`` in row-major grid order."""
        cy, cx = np.meshgrid(self.ys, self.xs, indexing="ij")
        return np.stack([cx, cy], axis=-1).reshape(-1, 2)


@dataclass(frozen=True, eq=False)
class PyramidGeometry:
    height: int
    width: int
    config: PyramidConfig
    levels: Tuple[PyramidLevel, ...]

    @classmethod
    def for_image(cls, height: int, width: int, config: Optional[PyramidConfig] = None) -> "PyramidGeometry":
        config = config or PyramidConfig()
        if height < 1 or width < 1:
            raise ValueError(f"image size must be positive, got {height}x{width}")
        sizes = np.linspace(config.min_crop, config.max_crop, config.num_levels) * height
        levels = []
        for s in sizes:
            stride = s * (1.0 - config.overlap)
            levels.append(PyramidLevel(float(s), _centres(width, s, stride), _centres(height, s, stride)))
        return cls(int(height), int(width), config, tuple(levels))

    @property
    def num_levels(self) -> int:
        return len(self.levels)

    @property
    def crop_sizes(self) -> np.ndarray:
        """(L,) crop side per level in pixels, increasing."""
        return np.array([lv.crop_size for lv in self.levels])

    @property
    def level_shapes(self) -> List[Tuple[int, int]]:
        return [lv.shape for lv in self.levels]

    @property
    def num_crops(self) -> int:
        return sum(lv.num_crops for lv in self.levels)

    def all_boxes(self) -> Float[np.ndarray, "n 4"]:
        """Every crop box of every level, level after level (row-major within a level)."""
        return np.concatenate([lv.boxes() for lv in self.levels], axis=0)

    def split_levels(self, flat: np.ndarray) -> List[np.ndarray]:
        """(num_crops, D) in :meth:`all_boxes` order -> per level (R_l, C_l, D)."""
        out, start = [], 0
        for lv in self.levels:
            out.append(flat[start:start + lv.num_crops].reshape(*lv.shape, *flat.shape[1:]))
            start += lv.num_crops
        return out

    def interpolate(
        self,
        pyramids: Union["PackedPyramids", Sequence[Tensor]],
        pixels: Float[Tensor, "N 2"],
        crop_size_px: Union[Float[Tensor, "N"], float],
        image_indices: Optional[Int[Tensor, "N"]] = None,
    ) -> Float[Tensor, "N D"]:
        """CLIP embedding at image positions and crop sizes, L2-normalised (float32).

        Bilinear between the four nearest crop centres of a level (positions clamped to the outermost
        centres), linear in crop size between the two levels bracketing it (sizes clamped to the
        pyramid's range), then normalised, since interpolated unit vectors are shorter than one.
        ``pyramids`` is one image's levels (R_l, C_l, D) or a :class:`PackedPyramids` of many images,
        selected per ray by ``image_indices``. Vectorised (eight gathers per ray), device-agnostic.
        """
        packed = pyramids if isinstance(pyramids, PackedPyramids) else PackedPyramids.pack(self, [list(pyramids)])
        return packed.lookup(pixels, crop_size_px, image_indices)


def pixel_centers(rows: Tensor, cols: Tensor) -> Float[Tensor, "N 2"]:
    """Integer pixel indices (nerfstudio's ray_indices[:, 1], [:, 2]) -> continuous (x, y) of their centres."""
    return torch.stack([cols.float() + 0.5, rows.float() + 0.5], dim=-1)


def _snap(frac: Tensor, eps: float = 1e-4) -> Tensor:
    """Round grid coordinates within float32 noise of an integer, so a lookup at a crop centre or a
    level size returns the stored embedding itself rather than one blended with 1e-6 of a neighbour."""
    nearest = frac.round()
    return torch.where((frac - nearest).abs() < eps, nearest, frac)


class PackedPyramids:
    """Every image's pyramid flattened into one (T, D) table, for batched lookups across images.

    Level ``l`` of image ``b`` occupies rows ``offset_l + b * R_l * C_l + r * C_l + c``. Pack once
    (e.g. at datamanager setup) and keep on the training device; storage stays in its dtype (fp16).
    """

    def __init__(self, geometry: PyramidGeometry, table: Tensor) -> None:
        self.geometry = geometry
        self.table = table
        dev = table.device
        levels = geometry.levels
        self.num_images = table.shape[0] // geometry.num_crops
        counts = [lv.num_crops * self.num_images for lv in levels]
        self._offset = torch.tensor(np.concatenate([[0], np.cumsum(counts)[:-1]]), dtype=torch.long, device=dev)
        self._rows = torch.tensor([lv.shape[0] for lv in levels], dtype=torch.long, device=dev)
        self._cols = torch.tensor([lv.shape[1] for lv in levels], dtype=torch.long, device=dev)

        def first_and_step(values: np.ndarray) -> Tuple[float, float]:
            return float(values[0]), float(values[1] - values[0]) if len(values) > 1 else 1.0

        xs = [first_and_step(lv.xs) for lv in levels]
        ys = [first_and_step(lv.ys) for lv in levels]
        f32 = dict(dtype=torch.float32, device=dev)
        self._x0 = torch.tensor([a for a, _ in xs], **f32)
        self._dx = torch.tensor([b for _, b in xs], **f32)
        self._y0 = torch.tensor([a for a, _ in ys], **f32)
        self._dy = torch.tensor([b for _, b in ys], **f32)
        self._sizes = torch.tensor(geometry.crop_sizes, **f32)

    @classmethod
    def pack(cls, geometry: PyramidGeometry, pyramids: Sequence[Sequence[Union[Tensor, np.ndarray]]],
             device: Optional[Union[str, torch.device]] = None) -> "PackedPyramids":
        """``pyramids[b][l]`` of shape (R_l, C_l, D) -> one table (stacked per level, then concatenated)."""
        if not pyramids:
            raise ValueError("no pyramids to pack")
        blocks = []
        for l, lv in enumerate(geometry.levels):
            per_image = []
            for b, pyr in enumerate(pyramids):
                if len(pyr) != geometry.num_levels:
                    raise ValueError(f"image {b}: {len(pyr)} pyramid levels, the geometry has {geometry.num_levels}")
                t = torch.as_tensor(pyr[l])
                if tuple(t.shape[:2]) != lv.shape:
                    raise ValueError(f"image {b} level {l}: grid {tuple(t.shape[:2])}, the geometry has {lv.shape}")
                per_image.append(t.reshape(-1, t.shape[-1]))
            blocks.append(torch.cat(per_image, dim=0))
        table = torch.cat(blocks, dim=0)
        if device is not None:
            table = table.to(device)
        return cls(geometry, table)

    def to(self, device: Union[str, torch.device]) -> "PackedPyramids":
        return PackedPyramids(self.geometry, self.table.to(device))

    @property
    def embed_dim(self) -> int:
        return int(self.table.shape[-1])

    def lookup(self, pixels: Float[Tensor, "N 2"], crop_size_px: Union[Float[Tensor, "N"], float],
               image_indices: Optional[Int[Tensor, "N"]] = None) -> Float[Tensor, "N D"]:
        dev = self.table.device
        pixels = pixels.to(dev, torch.float32)
        n = pixels.shape[0]
        size = torch.as_tensor(crop_size_px, dtype=torch.float32, device=dev).expand(n)
        img = torch.zeros(n, dtype=torch.long, device=dev) if image_indices is None else image_indices.to(dev, torch.long)

        num_levels = self.geometry.num_levels
        sizes = self._sizes
        size = size.clamp(sizes[0], sizes[-1])
        if num_levels == 1:
            lo = torch.zeros(n, dtype=torch.long, device=dev)
            t = torch.zeros(n, device=dev)
        else:
            lo = (torch.searchsorted(sizes, size, right=True) - 1).clamp(0, num_levels - 2)
            t = _snap(((size - sizes[lo]) / (sizes[lo + 1] - sizes[lo])).clamp(0.0, 1.0))
        hi = (lo + 1).clamp(max=num_levels - 1)

        idx_parts, w_parts = [], []
        for level, w_level in ((lo, 1.0 - t), (hi, t)):
            rows, cols = self._rows[level], self._cols[level]
            u = ((pixels[:, 0] - self._x0[level]) / self._dx[level]).clamp(min=0.0)
            v = ((pixels[:, 1] - self._y0[level]) / self._dy[level]).clamp(min=0.0)
            u = _snap(torch.minimum(u, (cols - 1).float()))
            v = _snap(torch.minimum(v, (rows - 1).float()))
            c0, r0 = u.floor().long(), v.floor().long()
            c1, r1 = torch.minimum(c0 + 1, cols - 1), torch.minimum(r0 + 1, rows - 1)
            fu, fv = u - c0, v - r0
            base = self._offset[level] + img * rows * cols
            for r, c, w in ((r0, c0, (1 - fu) * (1 - fv)), (r0, c1, fu * (1 - fv)), (r1, c0, (1 - fu) * fv), (r1, c1, fu * fv)):
                idx_parts.append(base + r * cols + c)
                w_parts.append(w * w_level)
        idx = torch.stack(idx_parts, dim=1)  # (N, 8)
        weights = torch.stack(w_parts, dim=1)  # (N, 8)
        gathered = self.table.index_select(0, idx.reshape(-1)).reshape(n, 8, -1).float()
        out = torch.bmm(weights[:, None, :], gathered)[:, 0]
        return torch.nn.functional.normalize(out, dim=-1)
