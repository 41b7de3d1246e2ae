"""The paper's hemispherical capture trajectory (Sec. "Scene Reconstruction").

World frame (used everywhere in ``robot/``): metres, z up, origin at the centre of the table top,
robot base towards negative x. Angles:

* azimuth is measured in the xy plane about the workspace centre; ``azimuth_center_deg`` is the
  direction of the middle of the sweep (180 = the side facing the robot base), and the sweep spans
  ``azimuth_center_deg ± azimuth_half_range_deg``;
* inclination is the elevation of the camera above the horizontal plane through the centre
  (30 deg = low and oblique, 75 deg = nearly overhead).

The camera moves along rows of constant inclination in a serpentine order (low row sweeps one way,
the next row back), joined by short meridian arcs, so consecutive frames are always close. Frames are
taken at equal arc-length spacing ``speed / frame_rate`` (15 cm/s at 3 Hz = 5 cm), which with the
default three rows gives about 60 frames, as the paper reports.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
from jaxtyping import Float

from robot.hardware.transforms import look_at_opencv, opencv_to_opengl

@dataclass
class CaptureTrajectory:
    """Camera poses along a capture, in capture order."""

    c2w_opencv: Float[np.ndarray, "N 4 4"]
    """Camera-to-world, OpenCV axes (x right, y down, z forward): what a robot's hand-eye calibration gives."""
    timestamps: Float[np.ndarray, "N"]
    """Seconds since the start of the sweep, at the configured arm speed."""
    azimuth_deg: Float[np.ndarray, "N"]
    inclination_deg: Float[np.ndarray, "N"]

    @property
    def c2w_opengl(self) -> Float[np.ndarray, "N 4 4"]:
        """Camera-to-world, OpenGL/nerfstudio axes (x right, y up, z back): what ``transforms.json`` stores."""
        return opencv_to_opengl(self.c2w_opencv)

    @property
    def positions(self) -> Float[np.ndarray, "N 3"]:
        return self.c2w_opencv[:, :3, 3]

    def __len__(self) -> int:
        return len(self.timestamps)


@dataclass
class HemisphereTrajectoryConfig:
    """Parameters of the hemispherical sweep; defaults are the paper's. ``setup()`` makes the poses."""

    center: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Workspace centre every camera looks at (metres, world frame)."""
    radius: float = 0.45
    azimuth_center_deg: float = 180.0
    azimuth_half_range_deg: float = 100.0
    inclination_range_deg: Tuple[float, float] = (30.0, 75.0)
    num_rows: int = 3
    """Rows of constant inclination in the serpentine (2 rows = only the two extremes)."""
    speed: float = 0.15
    """Camera speed along the path, m/s."""
    frame_rate: float = 3.0
    """Frames per second."""
    num_frames: Optional[int] = None
    """Override the frame count (spread evenly along the same path); None = from speed and rate."""

    def validate(self) -> None:
        lo, hi = self.inclination_range_deg
        if not (self.radius > 0 and self.speed > 0 and self.frame_rate > 0):
            raise ValueError("radius, speed and frame_rate must be positive")
        if not (0.0 <= lo <= hi < 90.0):
            raise ValueError(f"inclination range must satisfy 0 <= low <= high < 90 degrees, got {self.inclination_range_deg}")
        if not (0 < self.azimuth_half_range_deg <= 180):
            raise ValueError("azimuth_half_range_deg must be in (0, 180]")
        if self.num_rows < 1 or (self.num_rows == 1 and lo != hi):
            raise ValueError("num_rows must be >= 2 unless the inclination range is a single value")
        if self.num_frames is not None and self.num_frames < 2:
            raise ValueError("num_frames must be at least 2")

    def path_points(self, samples_per_metre: float = 2000.0) -> Tuple[np.ndarray, np.ndarray]:
        """A dense polyline of (azimuth, inclination) in radians along the serpentine, with arc lengths."""
        lo, hi = (math.radians(v) for v in self.inclination_range_deg)
        rows = np.linspace(lo, hi, self.num_rows) if self.num_rows > 1 else np.array([lo])
        a0 = math.radians(self.azimuth_center_deg - self.azimuth_half_range_deg)
        a1 = math.radians(self.azimuth_center_deg + self.azimuth_half_range_deg)
        pieces = []
        for i, inc in enumerate(rows):
            start, end = (a0, a1) if i % 2 == 0 else (a1, a0)
            n = max(int(abs(end - start) * self.radius * math.cos(inc) * samples_per_metre), 2)
            pieces.append(np.stack([np.linspace(start, end, n), np.full(n, inc)], axis=1))
            if i + 1 < len(rows):
                m = max(int((rows[i + 1] - inc) * self.radius * samples_per_metre), 2)
                pieces.append(np.stack([np.full(m, end), np.linspace(inc, rows[i + 1], m)], axis=1))
        angles = np.concatenate(pieces)
        xyz = self._angles_to_positions(angles)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])
        return angles, arc

    def _angles_to_positions(self, angles: np.ndarray) -> np.ndarray:
        az, inc = angles[:, 0], angles[:, 1]
        offset = np.stack([np.cos(inc) * np.cos(az), np.cos(inc) * np.sin(az), np.sin(inc)], axis=1)
        return np.asarray(self.center, float) + self.radius * offset

    def setup(self) -> CaptureTrajectory:
        """Generate the poses."""
        self.validate()
        angles, arc = self.path_points()
        length = arc[-1]
        if self.num_frames is None:
            spacing = self.speed / self.frame_rate
            stations = np.arange(0.0, length + 1e-9, spacing)
        else:
            stations = np.linspace(0.0, length, self.num_frames)
        az = np.interp(stations, arc, angles[:, 0])
        inc = np.interp(stations, arc, angles[:, 1])
        positions = self._angles_to_positions(np.stack([az, inc], axis=1))
        center = np.asarray(self.center, float)
        poses = np.stack([look_at_opencv(p, center) for p in positions])
        return CaptureTrajectory(
            c2w_opencv=poses,
            timestamps=stations / self.speed,
            azimuth_deg=np.degrees(az),
            inclination_deg=np.degrees(inc),
        )
