"""Exit statuses of every ``lerftogo-*`` command, and Ctrl-C without a traceback.

* 0 — done;
* 1 (:data:`EXIT_FAILURE`) — the work failed at run time: no feasible grasp, object not found, an
  endpoint or the robot failed, the disk filled up;
* 2 (:data:`EXIT_BAD_INPUT`) — bad input, found before any work: a missing or malformed file, a bad
  argument, an unwritable output folder;
* 130 (:data:`EXIT_INTERRUPTED`) — interrupted (Ctrl-C), as shells report SIGINT.

Lives in ``robot/``, the lowest package the command-line tools of ``grasping/`` and the evaluation share.
"""

from __future__ import annotations

import sys
from typing import Callable, NoReturn

__all__ = ["EXIT_BAD_INPUT", "EXIT_FAILURE", "EXIT_INTERRUPTED", "exit_with"]

EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


def exit_with(run: Callable[[], int]) -> NoReturn:
    """Exit with ``run()``'s status; Ctrl-C (anywhere, argument parsing included) prints one line to stderr
    and exits 130. Whatever a command writes is staged and renamed into place, so an interrupt leaves nothing
    half-written."""
    try:
        status = run()
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        status = EXIT_INTERRUPTED
    sys.exit(status)
