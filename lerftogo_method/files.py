"""Files the plugin writes (feature caches, PCA projections) never left half-written, and folders probed for
writability before training fills them. The plugin imports nothing of ours, so it keeps this one helper of its own;
every other package writes through :mod:`robot.files`."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Union

__all__ = ["probe_writable", "write_atomic"]


def probe_writable(folder: Union[str, Path]) -> None:
    """Create ``folder`` if needed and write a probe file in it (permission bits lie to root); OSError if it cannot."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    fd, probe = tempfile.mkstemp(prefix=".write-test.", dir=folder)
    os.close(fd)
    os.unlink(probe)


def write_atomic(path: Union[str, Path], write: Callable[[Any], None]) -> Path:
    """Call ``write(file)`` on a temporary file beside ``path``, then rename it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
