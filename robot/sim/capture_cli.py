"""``lerftogo-sim-capture``: render a simulated capture of a tabletop scene into a nerfstudio dataset."""

from __future__ import annotations

import sys

import tyro
from rich.console import Console

from robot.capture.dataset_writer import DatasetExistsError
from robot.sim.capture import SimCaptureConfig, run_sim_capture
from robot.sim.scene import SceneError

CONSOLE = Console(width=120)


def main(config: SimCaptureConfig) -> int:
    try:
        result = run_sim_capture(config)
    except (SceneError, DatasetExistsError, ValueError, RuntimeError) as err:
        CONSOLE.print(f"[bold red]error:[/bold red] {err}")
        return 2
    CONSOLE.print(result.blur.summary())
    CONSOLE.print(
        f"[bold green]wrote[/bold green] {result.output} — {result.num_kept} of {result.num_rendered} frames, "
        f"{config.width}x{config.height}, in {result.seconds:.1f} s"
    )
    CONSOLE.print(f"train it: ns-train lerftogo-cpu --data {result.output}")
    return 0


def entrypoint() -> None:
    sys.exit(main(tyro.cli(SimCaptureConfig, description=__doc__)))


if __name__ == "__main__":
    entrypoint()
