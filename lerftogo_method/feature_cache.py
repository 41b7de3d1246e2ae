"""On-disk cache of per-image arrays (monocular depth, and later CLIP/DINO features).

Entries are keyed by the image's content, the extractor's name and its configuration, so retraining
on the same capture reuses them, a changed image or setting misses, and nothing is ever served for
the wrong input. Each entry is one ``.npz`` written atomically (temporary name, then rename) and
carrying its own key, so a truncated or foreign file is detected on read, removed and recomputed.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path
from typing import Any, Dict, Mapping, Optional

import numpy as np
from lerftogo_method.files import write_atomic

CACHE_DIR_NAME = ".lerftogo_cache"
_KEY_FIELD = "__cache_key__"


def image_content_key(image: np.ndarray) -> str:
    """SHA-256 of an image array's shape, dtype and bytes."""
    arr = np.ascontiguousarray(image)
    h = hashlib.sha256()
    h.update(f"{arr.shape}|{arr.dtype}".encode())
    h.update(arr.tobytes())
    return h.hexdigest()


def config_key(extractor: str, config: Mapping[str, Any]) -> str:
    blob = json.dumps({"extractor": extractor, "config": config}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class FeatureCache:
    """``root/<extractor>-<config hash>/<image hash>.npz``."""

    def __init__(self, root: Path, extractor: str, config: Mapping[str, Any]) -> None:
        self.extractor = extractor
        self.directory = Path(root) / f"{extractor}-{config_key(extractor, config)}"
        self.hits = 0
        self.misses = 0
        self.rebuilt = 0

    @classmethod
    def beside_dataset(cls, data_dir: Path, extractor: str, config: Mapping[str, Any]) -> "FeatureCache":
        return cls(Path(data_dir) / CACHE_DIR_NAME, extractor, config)

    def _path(self, key: str) -> Path:
        return self.directory / f"{key}.npz"

    def get(self, key: str) -> Optional[Dict[str, np.ndarray]]:
        path = self._path(key)
        if not path.exists():
            self.misses += 1
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
            if str(arrays.pop(_KEY_FIELD)) != key:
                raise ValueError("entry belongs to another key")
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            path.unlink(missing_ok=True)
            self.rebuilt += 1
            self.misses += 1
            return None
        self.hits += 1
        return arrays

    def put(self, key: str, arrays: Mapping[str, np.ndarray]) -> None:
        write_atomic(self._path(key), lambda f: np.savez(f, **{_KEY_FIELD: np.array(key)}, **arrays))
