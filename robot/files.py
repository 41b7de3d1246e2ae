"""Files that are never left half-written, and folders checked for writability before the work that fills them.

Every command-line tool outside the nerfstudio plugin writes through here (the plugin, which imports nothing of
ours, has its own in :mod:`lerftogo_method.files`): the data goes to a temporary name in the target's folder and is
renamed over the target only when complete, so a crash, Ctrl-C or a full disk leaves either the old file or none.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Union

__all__ = ["check_writable", "file_digest", "os_error_sentence", "write_atomic", "write_json_atomic"]


@functools.lru_cache(maxsize=16)
def _sha256(path: str, size: int, mtime_ns: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def file_digest(path: Union[str, Path]) -> str:
    """SHA-256 of a file's content, for caches keyed on what they were made from rather than where it lay (a run
    folder moved or copied keeps its caches). Read once per path, size and time in a process (47 MB: ~0.1 s)."""
    resolved = Path(path).resolve()
    st = resolved.stat()
    return _sha256(str(resolved), st.st_size, st.st_mtime_ns)


def os_error_sentence(err: OSError) -> str:
    """``[Errno 28] No space left on device: 'x'`` -> ``x: No space left on device`` (one sentence)."""
    what = err.filename if err.filename is not None else ""
    return f"{what}: {err.strerror}" if what and err.strerror else str(err)


def check_writable(path: Union[str, Path]) -> None:
    """ValueError unless ``path`` (a file to be written, or a folder to be filled) can be written: a probe file in its
    nearest existing folder (permission bits lie to root, so it really writes one)."""
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    while not folder.exists():
        folder = folder.parent
    if not folder.is_dir():
        raise ValueError(f"cannot write {path}: {folder} is not writable (it is a file, not a folder)")
    try:
        fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise ValueError(f"cannot write {path}: the folder {folder} is not writable ({err.strerror or err})") from None


def write_atomic(path: Union[str, Path], data: Union[bytes, Callable[[Any], None]], make_parents: bool = True) -> Path:
    """Write ``data`` (bytes, or a function writing to a binary file object) to ``path`` through a temporary file.

    ``make_parents=False`` writes only into a folder that exists (FileNotFoundError otherwise): for caches, whose
    missing folder means there is nowhere to keep them, not one to create."""
    path = Path(path)
    if make_parents:
        path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            if callable(data):
                data(f)
            else:
                f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_json_atomic(path: Union[str, Path], obj: Any, default: Any = None) -> Path:
    """``obj`` as indented JSON (encoded before anything is written, so a bad value leaves no file)."""
    text = json.dumps(obj, indent=2, default=default, allow_nan=False) + "\n"
    return write_atomic(path, text.encode("utf-8"))
