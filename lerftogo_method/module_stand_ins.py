"""Put stand-in modules into ``sys.modules`` for the span of an import, and restore what was there.

Two owners need it: Nerfacto's set-up imports torchmetrics eagerly (``lazy_metrics``), and cgn-pytorch imports
torch_geometric and a visualiser we do not install (``grasping.proposals.pointnet_ops``)."""

from __future__ import annotations

import contextlib
import sys
import types
from typing import Iterator, Mapping


@contextlib.contextmanager
def modules_replaced(stand_ins: Mapping[str, types.ModuleType]) -> Iterator[None]:
    """While active, ``import name`` finds ``stand_ins[name]``. Afterwards each name maps to the module it mapped to
    before (or to nothing, if it was absent); importers keep the names they bound."""
    saved = {name: sys.modules.get(name) for name in stand_ins}
    sys.modules.update(stand_ins)
    try:
        yield
    finally:
        for name, module in saved.items():
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module
