"""Check a nerfstudio dataset before training starts, so a damaged one fails in one sentence naming the file.

nerfstudio reads ``transforms.json`` and the images deep inside the trainer's set-up, after ``ns-train``
has already written the run's ``config.yml``: a half-written ``transforms.json``, a missing, empty or
truncated image, a missing depth file or an empty frame list would end in a traceback and leave a run
folder holding only that config. :func:`validate_dataset` reads everything training will read (the JSON,
every image header and payload, every depth file) and checks that the feature cache can be written,
before anything is written anywhere.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, List

from PIL import Image, UnidentifiedImageError

from lerftogo_method.feature_cache import CACHE_DIR_NAME
from lerftogo_method.files import probe_writable

__all__ = ["DatasetError", "validate_dataset"]

_INTRINSICS = ("fl_x", "fl_y", "cx", "cy", "w", "h")


class DatasetError(ValueError):
    """The dataset cannot be trained on; the message is one sentence naming the file and what to do."""


def _check_image(path: Path, what: str) -> None:
    if not path.is_file():
        raise DatasetError(f"{path} ({what}) does not exist")
    if path.stat().st_size == 0:
        raise DatasetError(f"{path} ({what}) is empty (0 bytes): capture it again")
    try:
        with Image.open(path) as im:
            im.load()  # decodes the payload: a truncated file fails here, not in the middle of training
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise DatasetError(f"{path} ({what}) is not a readable image, probably truncated ({err}): capture it again") from None


def _resolve(root: Path, name: Any, what: str) -> Path:
    if not isinstance(name, str) or not name:
        raise DatasetError(f"{root / 'transforms.json'}: {what} has no file name")
    path = Path(name)
    return path if path.is_absolute() else root / path


def _check_cache_writable(root: Path) -> None:
    """Training writes its depth and feature cache beside the images; try it (permissions lie to root)."""
    cache = root / CACHE_DIR_NAME
    try:
        probe_writable(cache)
    except OSError as err:
        raise DatasetError(f"{cache} cannot be written ({err.strerror or err}): training caches its depth prior and "
                           f"features beside the dataset; make {root} writable or train on a writable copy") from None


def validate_dataset(data: Path, needs_depth_files: bool = False, check_cache: bool = True) -> Path:
    """Raise :class:`DatasetError` unless ``data`` (a folder with ``transforms.json``, or that file) can be
    trained on; returns the dataset folder. ``needs_depth_files``: the depth prior reads the dataset's own
    depth files (``dataset`` / ``oracle-depth``), so every frame must name one."""
    data = Path(data)
    transforms = data if data.suffix == ".json" else data / "transforms.json"
    root = transforms.parent
    if not root.is_dir():
        raise DatasetError(f"the dataset folder {root} does not exist")
    if not transforms.is_file():
        raise DatasetError(f"{root} is not a nerfstudio dataset: it has no transforms.json")
    try:
        meta = json.loads(transforms.read_text())
    except UnicodeDecodeError:
        raise DatasetError(f"{transforms} is not text: capture again or restore the file") from None
    except json.JSONDecodeError as err:
        raise DatasetError(f"{transforms} is not valid JSON ({err.msg} at line {err.lineno}): it may be half-written; "
                           f"capture again or restore the file") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{transforms} must hold a JSON object with 'frames'")
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise DatasetError(f"{transforms} has no frames ('frames' is {'empty' if frames == [] else 'missing'}): "
                           f"there is nothing to train on")
    depth_named: List[bool] = []
    for i, frame in enumerate(frames):
        what = f"frame {i} of {transforms.name}"
        if not isinstance(frame, dict):
            raise DatasetError(f"{transforms}: frame {i} is not a JSON object")
        matrix = frame.get("transform_matrix")
        if (not isinstance(matrix, list) or len(matrix) not in (3, 4)
                or not all(isinstance(r, list) and len(r) == 4 for r in matrix)
                or not all(isinstance(v, (int, float)) and math.isfinite(v) for r in matrix for v in r)):
            raise DatasetError(f"{transforms}: frame {i} has no valid 4x4 'transform_matrix'")
        for key in _INTRINSICS:
            if key not in frame and key not in meta:
                raise DatasetError(f"{transforms}: frame {i} has no '{key}' and none is given for all frames")
        _check_image(_resolve(root, frame.get("file_path"), what), f"image of {what}")
        depth = frame.get("depth_file_path")
        depth_named.append(depth is not None)
        if depth is not None:
            _check_image(_resolve(root, depth, f"the depth file of {what}"), f"depth file of {what}")
    if needs_depth_files and not all(depth_named):
        i = depth_named.index(False)
        raise DatasetError(f"{transforms}: frame {i} names no depth file (depth_file_path), but the depth prior reads "
                           f"the dataset's depth files; pick another with --pipeline.datamanager.mono-depth.extractor")
    if check_cache:
        _check_cache_writable(root)
    return root

