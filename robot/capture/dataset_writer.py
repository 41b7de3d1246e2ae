"""Writes a nerfstudio dataset (``transforms.json`` + images [+ depth]) atomically.

Everything is staged in a hidden sibling directory and renamed into place only when the capture
finishes; an exception (or Ctrl-C) removes the staging directory, so a failed capture never leaves a
half-written dataset that ``ns-train`` would happily read.

Layout written (what ``ns-train ... nerfstudio-data --data DIR`` reads unchanged)::

    DIR/transforms.json        intrinsics + distortion + one entry per frame
    DIR/images/frame_00000.png 8-bit RGB
    DIR/depths/frame_00000.png 16-bit z-depth in millimetres (nerfstudio's default depth_unit_scale_factor 1e-3)

Callers may write extra files (ground truth) into the staging directory through :meth:`path`.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from types import TracebackType
from typing import Any, Dict, List, Optional, Type

import numpy as np
from jaxtyping import Float, UInt8
from PIL import Image

from robot.hardware.camera import CameraIntrinsics
from robot.hardware.transforms import opencv_to_opengl
from robot.files import os_error_sentence

DEPTH_UNIT_SCALE = 1e-3
"""Metres per unit of the 16-bit depth PNGs (nerfstudio's default ``depth_unit_scale_factor``)."""


class DatasetExistsError(FileExistsError):
    pass


class OutputFolderError(OSError):
    """The dataset's folder cannot be written (checked when the writer is entered, before any frame)."""


def frame_name(index: int) -> str:
    return f"frame_{index:05d}"


def encode_depth_png(depth_m: Float[np.ndarray, "H W"]) -> np.ndarray:
    """Metric z-depth -> uint16 millimetres; non-finite or out-of-range depth becomes 0 (= no depth)."""
    d = np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m, 0.0) / DEPTH_UNIT_SCALE
    d = np.where(d > 65535, 0, np.round(d))
    return d.astype(np.uint16)


class NerfstudioDatasetWriter:
    """Context manager that stages a dataset and publishes it on success.

    Example::

        with NerfstudioDatasetWriter(out, intrinsics) as writer:
            for rgb, depth, c2w in frames:
                writer.add_frame(rgb, c2w_opencv=c2w, depth=depth)
    """

    def __init__(self, output_dir: Path, intrinsics: CameraIntrinsics, overwrite: bool = False,
                 metadata: Optional[Dict[str, Any]] = None) -> None:
        self.output_dir = Path(output_dir)
        self.intrinsics = intrinsics
        self.overwrite = overwrite
        self.metadata = dict(metadata or {})
        self.frames: List[Dict[str, Any]] = []
        self._staging: Optional[Path] = None

    # -- transaction ------------------------------------------------------------------------
    def __enter__(self) -> "NerfstudioDatasetWriter":
        if self.output_dir.exists() and not self.overwrite:
            raise DatasetExistsError(f"{self.output_dir} already exists; pass overwrite to replace it")
        try:
            self.output_dir.parent.mkdir(parents=True, exist_ok=True)
            self._staging = Path(tempfile.mkdtemp(prefix=f".{self.output_dir.name}.partial-", dir=self.output_dir.parent))
        except OSError as err:
            raise OutputFolderError(f"the output folder {self.output_dir.parent} cannot be written "
                                    f"({err.strerror or err}); pass a writable --output") from None
        (self._staging / "images").mkdir()
        return self

    def __exit__(self, exc_type: Optional[Type[BaseException]], exc: Optional[BaseException], tb: Optional[TracebackType]) -> None:
        assert self._staging is not None
        try:
            if exc_type is None:
                self._finish()
        finally:
            if self._staging.exists():
                shutil.rmtree(self._staging, ignore_errors=True)
            self._staging = None

    def _finish(self) -> None:
        assert self._staging is not None
        if not self.frames:
            raise ValueError("no frames were added; refusing to write an empty dataset")
        transforms = dict(self.intrinsics.to_transforms_dict())
        transforms["frames"] = self.frames
        transforms.update(self.metadata)
        (self._staging / "transforms.json").write_text(json.dumps(transforms, indent=2))
        if self.output_dir.exists():
            # Overwrite: move the old dataset aside first so the swap is one rename each way.
            trash = Path(tempfile.mkdtemp(prefix=f".{self.output_dir.name}.old-", dir=self.output_dir.parent))
            self.output_dir.rename(trash / "old")
            self._staging.rename(self.output_dir)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            self._staging.rename(self.output_dir)

    # -- content ----------------------------------------------------------------------------
    def path(self, relative: str) -> Path:
        """A path inside the staging directory for extra files (parents are created)."""
        if self._staging is None:
            raise RuntimeError("use the writer as a context manager")
        p = self._staging / relative
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def add_frame(
        self,
        rgb: UInt8[np.ndarray, "H W 3"],
        c2w_opencv: Float[np.ndarray, "4 4"],
        depth: Optional[Float[np.ndarray, "H W"]] = None,
        extra: Optional[Dict[str, Any]] = None,
    ) -> str:
        """Add one frame; returns its name (``frame_00000``). ``depth`` is metric z-depth (0 = none)."""
        rgb = np.asarray(rgb)
        if rgb.shape != (self.intrinsics.height, self.intrinsics.width, 3) or rgb.dtype != np.uint8:
            raise ValueError(
                f"frame must be uint8 of shape {(self.intrinsics.height, self.intrinsics.width, 3)}, got {rgb.dtype} {rgb.shape}"
            )
        name = frame_name(len(self.frames))
        Image.fromarray(rgb).save(self.path(f"images/{name}.png"))
        entry: Dict[str, Any] = {
            "file_path": f"images/{name}.png",
            "transform_matrix": opencv_to_opengl(np.asarray(c2w_opencv, float)).tolist(),
        }
        if depth is not None:
            if depth.shape != rgb.shape[:2]:
                raise ValueError(f"depth shape {depth.shape} does not match the image {rgb.shape[:2]}")
            Image.fromarray(encode_depth_png(depth)).save(self.path(f"depths/{name}.png"))
            entry["depth_file_path"] = f"depths/{name}.png"
        if extra:
            entry.update(extra)
        self.frames.append(entry)
        return name
