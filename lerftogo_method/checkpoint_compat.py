"""Let nerfstudio's own loaders read our checkpoints on torch >= 2.6.

torch 2.6 made ``torch.load(weights_only=True)`` the default, and nerfstudio 1.1.5's ``eval_setup``
(used by ``ns-viewer``, ``ns-export``, ``ns-eval``) calls ``torch.load`` without saying otherwise. A
trainer checkpoint holds, besides tensors, a few plain Python and numpy objects that the restricted
unpickler refuses. We allow exactly those globals (no environment variable, no blanket
``weights_only=False``), when this plugin is imported — which nerfstudio does before loading any
``lerftogo`` config.
"""

from __future__ import annotations

import numpy as np
import torch


def _numpy_globals() -> list:
    """The numpy objects that end up in checkpoints (scalars from schedulers and step counters)."""
    found = [np.dtype, np.ndarray]
    for mod_name, attr in (("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
                           ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct")):
        try:
            module = __import__(mod_name, fromlist=[attr])
            found.append(getattr(module, attr))
        except (ImportError, AttributeError):
            continue
    for name in ("Float64DType", "Float32DType", "Int64DType", "Int32DType", "BoolDType"):
        dtype_cls = getattr(np.dtypes, name, None) if hasattr(np, "dtypes") else None
        if dtype_cls is not None:
            found.append(dtype_cls)
    return found


def register_checkpoint_safe_globals() -> None:
    add = getattr(torch.serialization, "add_safe_globals", None)
    if add is not None:  # torch < 2.4 has no restricted default to relax
        add(_numpy_globals())
