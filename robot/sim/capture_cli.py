"""``lerftogo-sim-capture``: render a simulated capture of a tabletop scene into a nerfstudio dataset.

Exit status: 0 when the dataset was written, 1 when writing failed part-way (e.g. a full disk; nothing is
left behind), 2 on bad input (scene, arguments, an unwritable output folder), 130 when interrupted.
"""

from __future__ import annotations

import tyro
from rich.console import Console
from rich.markup import escape

from robot.capture.dataset_writer import DatasetExistsError, OutputFolderError
from robot.files import os_error_sentence
from robot.cli_exit import EXIT_BAD_INPUT, EXIT_FAILURE, exit_with
from robot.sim.capture import SimCaptureConfig, run_sim_capture
from robot.sim.scene import SceneError

CONSOLE = Console(width=120)


def main(config: SimCaptureConfig) -> int:
    try:
        result = run_sim_capture(config)
    except (SceneError, DatasetExistsError, OutputFolderError, ValueError) as err:
        CONSOLE.print(f"[bold red]error:[/bold red] {escape(str(err))}", highlight=False, soft_wrap=True)
        return EXIT_BAD_INPUT
    except RuntimeError as err:  # e.g. every frame was rejected as blurry
        CONSOLE.print(f"[bold red]error:[/bold red] {escape(str(err))}", highlight=False, soft_wrap=True)
        return EXIT_FAILURE
    except OSError as err:  # the disk filled up or went away while writing: nothing was published
        CONSOLE.print(f"[bold red]error:[/bold red] could not write the capture: {escape(os_error_sentence(err))}",
                      highlight=False, soft_wrap=True)
        return EXIT_FAILURE
    CONSOLE.print(result.blur.summary())
    CONSOLE.print(
        f"[bold green]wrote[/bold green] {result.output} — {result.num_kept} of {result.num_rendered} frames, "
        f"{config.width}x{config.height}, in {result.seconds:.1f} s"
    )
    CONSOLE.print(f"train it: ns-train lerftogo-cpu --data {result.output}")
    return 0


def entrypoint() -> None:
    exit_with(lambda: main(tyro.cli(SimCaptureConfig, description=__doc__)))


if __name__ == "__main__":
    entrypoint()
