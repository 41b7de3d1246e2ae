"""Pinhole camera intrinsics with OpenCV distortion, as nerfstudio's ``transforms.json`` stores them: the one
camera model.

Hardware description (pure numpy), so the capture (real and simulated) and the grasping stage share it: a
grasping-stage :class:`~grasping.scene.VirtualCamera` is a pose plus these intrinsics, and every world-to-pixel
projection goes through :meth:`CameraIntrinsics.project`."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Dict

import numpy as np
from jaxtyping import Float

#: The paper's webcam (Logitech BRIO) runs at 1600x896; ~70 degrees horizontal field of view.
BRIO_WIDTH, BRIO_HEIGHT = 1600, 896
BRIO_FOCAL = (BRIO_WIDTH / 2) / math.tan(math.radians(35.0))


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pixel-centre convention as nerfstudio: the centre of pixel (u, v) is at (u + 0.5, v + 0.5)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0
    p1: float = 0.0
    p2: float = 0.0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0 or self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"camera size and focal lengths must be positive, got {self}")

    @classmethod
    def webcam(cls, width: int = 320, height: int = 180) -> "CameraIntrinsics":
        """The paper's BRIO webcam intrinsics scaled to ``width`` x ``height``."""
        return cls(BRIO_WIDTH, BRIO_HEIGHT, BRIO_FOCAL, BRIO_FOCAL, BRIO_WIDTH / 2, BRIO_HEIGHT / 2).resized(width, height)

    def resized(self, width: int, height: int) -> "CameraIntrinsics":
        sx, sy = width / self.width, height / self.height
        return replace(self, width=width, height=height, fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy)

    @property
    def K(self) -> Float[np.ndarray, "3 3"]:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(v != 0.0 for v in (self.k1, self.k2, self.k3, self.k4, self.p1, self.p2))

    def pixel_rays_opencv(self) -> Float[np.ndarray, "H W 3"]:
        """Unit-z ray directions (x/z, y/z, 1) through every pixel centre, undistorted pinhole."""
        if self.has_distortion:
            raise NotImplementedError("ray generation for distorted cameras is not needed by the simulator")
        u = (np.arange(self.width) + 0.5 - self.cx) / self.fx
        v = (np.arange(self.height) + 0.5 - self.cy) / self.fy
        uu, vv = np.meshgrid(u, v)
        return np.stack([uu, vv, np.ones_like(uu)], axis=-1)

    def project(self, points_camera: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, "N 2"]:
        """OpenCV-camera-frame points to pixel coordinates (continuous, pixel centres at +0.5)."""
        z = points_camera[:, 2]
        return np.stack([self.fx * points_camera[:, 0] / z + self.cx, self.fy * points_camera[:, 1] / z + self.cy], axis=1)

    def to_transforms_dict(self) -> Dict[str, Any]:
        """The keys nerfstudio's ``nerfstudio-data`` parser reads for an OPENCV camera."""
        return {
            "camera_model": "OPENCV",
            "w": self.width,
            "h": self.height,
            "fl_x": self.fx,
            "fl_y": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "k1": self.k1,
            "k2": self.k2,
            "k3": self.k3,
            "k4": self.k4,
            "p1": self.p1,
            "p2": self.p2,
        }

    @classmethod
    def from_transforms_dict(cls, meta: Dict[str, Any]) -> "CameraIntrinsics":
        return cls(
            width=int(meta["w"]), height=int(meta["h"]), fx=float(meta["fl_x"]), fy=float(meta["fl_y"]),
            cx=float(meta["cx"]), cy=float(meta["cy"]),
            **{k: float(meta.get(k, 0.0)) for k in ("k1", "k2", "k3", "k4", "p1", "p2")},
        )

    @classmethod
    def from_file(cls, path: Path) -> "CameraIntrinsics":
        """Read intrinsics from a JSON file with either this class's field names or transforms.json keys."""
        try:
            meta = json.loads(Path(path).read_text())
        except (ValueError, OSError) as err:  # JSONDecodeError is a ValueError
            raise ValueError(f"{path} is not a readable JSON file ({err})") from None
        if not isinstance(meta, dict):
            raise ValueError(f"{path}: not a camera intrinsics file (a JSON object is expected)")
        try:
            if "fl_x" in meta:
                return cls.from_transforms_dict(meta)
            return cls(**meta)
        except (TypeError, KeyError, ValueError) as err:
            raise ValueError(f"{path}: not a camera intrinsics file ({type(err).__name__}: {err})") from None

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)
