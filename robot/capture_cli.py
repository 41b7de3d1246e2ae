"""``lerftogo-capture``: capture a scene with the real UR5 and its wrist camera into a nerfstudio dataset.

The arm sweeps the paper's hemispherical trajectory (radius 45 cm, azimuth +-100 deg, inclination
30–75 deg, 15 cm/s, 3 Hz), blurry frames are dropped, and the output directory appears only when the capture has
finished. ``--dry-run`` plans and checks the whole sweep (reachability, table clearance, workspace box,
speed limits) and moves nothing.

Exit status: 0 when the dataset was written (or the dry run passed), 1 when the robot, the camera or the
disk failed during the capture, 2 on bad input (files, arguments, limits, an unwritable output folder),
130 when interrupted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import tyro
from rich.console import Console
from rich.markup import escape

from robot.hardware.camera import CameraIntrinsics
from robot.capture.dataset_writer import DatasetExistsError, OutputFolderError
from robot.files import os_error_sentence
from robot.cli_exit import EXIT_BAD_INPUT, EXIT_FAILURE, exit_with
from robot.capture_loop import CaptureLoopConfig, OpenCVCamera, load_hand_eye, nominal_hand_eye
from robot.ur_driver import LimitViolation, MotionFailed, RobotStoppedError, URDriverConfig

CONSOLE = Console(width=120)


@dataclass
class CaptureCLIConfig:
    robot_ip: str = ""
    """The UR controller's address (not needed for --dry-run)."""
    camera: str = "0"
    """OpenCV camera: a device index (0) or a device path / URL."""
    intrinsics: Optional[Path] = None
    """Camera intrinsics JSON (CameraIntrinsics fields or transforms.json keys), at the capture resolution."""
    hand_eye: Optional[Path] = None
    """Flange -> camera 4x4 (OpenCV camera axes) as .npy, .txt or .json. A dry run may omit it (nominal mount)."""
    output: Path = Path("outputs/capture")
    dry_run: bool = False
    overwrite: bool = False
    capture: CaptureLoopConfig = field(default_factory=CaptureLoopConfig)
    driver: URDriverConfig = field(default_factory=URDriverConfig)


def main(config: CaptureCLIConfig) -> int:
    driver_cfg = config.driver
    driver_cfg.robot_ip = config.robot_ip or driver_cfg.robot_ip
    driver_cfg.dry_run = config.dry_run or driver_cfg.dry_run
    camera = None
    try:
        if config.hand_eye is None:
            if not driver_cfg.dry_run:
                raise ValueError("--hand-eye is required for a real capture (poses would be wrong without it)")
            CONSOLE.print("[yellow]no --hand-eye given: planning with the nominal camera mount[/yellow]")
            T_flange_camera = nominal_hand_eye()
        else:
            T_flange_camera = load_hand_eye(config.hand_eye)
        intrinsics = None
        if config.intrinsics is not None:
            if not config.intrinsics.is_file():
                raise ValueError(f"intrinsics file {config.intrinsics} does not exist")
            intrinsics = CameraIntrinsics.from_file(config.intrinsics)
        elif not driver_cfg.dry_run:
            raise ValueError("--intrinsics is required for a real capture")
        if not driver_cfg.dry_run:
            if config.output.exists() and not config.overwrite:
                raise DatasetExistsError(f"{config.output} already exists; pass --overwrite to replace it")
            if not driver_cfg.robot_ip:
                raise ValueError("--robot-ip is required (or use --dry-run)")
            assert intrinsics is not None
            device = int(config.camera) if config.camera.isdigit() else config.camera
            camera = OpenCVCamera(device, intrinsics.width, intrinsics.height)
        with driver_cfg.setup() as driver:
            loop = config.capture.setup(driver, camera, intrinsics, T_flange_camera)
            result = loop.run(config.output, overwrite=config.overwrite)
    except (ValueError, DatasetExistsError, OutputFolderError, LimitViolation) as err:
        CONSOLE.print(f"[bold red]error:[/bold red] {escape(str(err))}", highlight=False, soft_wrap=True)
        return EXIT_BAD_INPUT
    except (RobotStoppedError, MotionFailed, RuntimeError, TimeoutError, ConnectionError) as err:
        CONSOLE.print(f"[bold red]robot error:[/bold red] {escape(str(err))}", highlight=False, soft_wrap=True)
        return EXIT_FAILURE
    except OSError as err:  # the disk filled up while writing: nothing was published
        CONSOLE.print(f"[bold red]error:[/bold red] could not write the capture: {escape(os_error_sentence(err))}",
                      highlight=False, soft_wrap=True)
        return EXIT_FAILURE
    finally:
        if camera is not None:
            camera.close()
    if result.dry_run:
        CONSOLE.print(f"[bold green]dry run ok[/bold green]: {len(result.plan.q)} poses, sweep ~{result.plan.duration_s:.0f} s")
        return 0
    assert result.blur is not None
    CONSOLE.print(result.blur.summary())
    CONSOLE.print(f"[bold green]wrote[/bold green] {result.output} — {result.num_kept} of {result.num_grabbed} frames "
                  f"in {result.seconds:.1f} s")
    CONSOLE.print(f"train it: ns-train lerftogo --data {result.output}")
    return 0


def entrypoint() -> None:
    exit_with(lambda: main(tyro.cli(CaptureCLIConfig, description=__doc__)))


if __name__ == "__main__":
    entrypoint()
