"""Nerfacto's image metrics, built on first use; LPIPS never downloads.

Nerfacto's ``populate_modules`` imports torchmetrics and builds PSNR, SSIM and LPIPS. Importing torchmetrics
costs seconds (it pulls in its text metrics and ``transformers``), paid by every query start that loads a
trained model, which never evaluates an image metric; and its LPIPS fetches AlexNet from the internet on
construction, which crashes offline. While :func:`lazy_image_metrics` is active, that import finds stand-ins:

* PSNR and SSIM build the real torchmetrics objects on their first call (training's metrics, eval images);
* LPIPS builds the real metric on first use only if torchvision's AlexNet weights are already in the torch hub
  cache, and otherwise reports NaN (eval metrics then omit a meaningful LPIPS; training is unaffected).

The real metrics are kept out of the module tree (they hold no checkpoint state), so checkpoints do not depend
on whether they were built.
"""

from __future__ import annotations

import contextlib
import importlib
import types
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

import torch

from lerftogo_method.module_stand_ins import modules_replaced

ALEXNET_WEIGHTS = "alexnet-owt-7be5be79.pth"


def alexnet_weights_cached() -> bool:
    return (Path(torch.hub.get_dir()) / "checkpoints" / ALEXNET_WEIGHTS).exists()


class LazyMetric(torch.nn.Module):
    """A torchmetrics module class ``module.name``, constructed with ``kwargs`` on the first call."""

    def __init__(self, module: str, name: str, **kwargs: Any) -> None:
        super().__init__()
        self._source = (module, name)
        self._kwargs = kwargs
        self._metric: Optional[list] = None  # a list, so the metric is not registered as a submodule

    def _build(self) -> Optional[torch.nn.Module]:
        module, name = self._source
        return getattr(importlib.import_module(module), name)(**self._kwargs)

    def forward(self, preds: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        if self._metric is None:
            metric = self._build()
            if metric is None:
                return torch.tensor(float("nan"))
            self._metric = [metric]
        return self._metric[0].to(preds.device)(preds, target)


class LazyPSNR(LazyMetric):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__("torchmetrics.image", "PeakSignalNoiseRatio", **kwargs)


class LazyLPIPS(LazyMetric):
    def __init__(self, normalize: bool = True, **kwargs: Any) -> None:
        super().__init__("torchmetrics.image.lpip", "LearnedPerceptualImagePatchSimilarity", normalize=normalize, **kwargs)
        self._warned = False

    def _build(self) -> Optional[torch.nn.Module]:
        if not alexnet_weights_cached():
            if not self._warned:
                from nerfstudio.utils.rich_utils import CONSOLE

                CONSOLE.print(f"[yellow]LPIPS skipped: torchvision AlexNet weights ({ALEXNET_WEIGHTS}) are not in "
                              f"{torch.hub.get_dir()}/checkpoints; reported as NaN")
                self._warned = True
            return None
        return super()._build()


def lazy_ssim(*args: Any, **kwargs: Any) -> torch.Tensor:
    """torchmetrics' ``structural_similarity_index_measure``, imported on the first call."""
    from torchmetrics.functional import structural_similarity_index_measure

    return structural_similarity_index_measure(*args, **kwargs)


_STAND_INS: dict = {
    "torchmetrics": {},
    "torchmetrics.functional": {"structural_similarity_index_measure": lazy_ssim},
    "torchmetrics.image": {"PeakSignalNoiseRatio": LazyPSNR, "LearnedPerceptualImagePatchSimilarity": LazyLPIPS},
    "torchmetrics.image.lpip": {"LearnedPerceptualImagePatchSimilarity": LazyLPIPS},
}


@contextlib.contextmanager
def lazy_image_metrics() -> Iterator[None]:
    """While active, ``import torchmetrics...`` of the metrics above finds the stand-ins (for Nerfacto's set-up);
    the real modules, imported or not, are back in place afterwards."""
    stubs = {}
    for name, attributes in _STAND_INS.items():
        stub = types.ModuleType(name, "lazy stand-in (lerftogo_method.lazy_metrics)")
        stub.__dict__.update(attributes)
        stub.__path__ = []  # a package, so that its submodules resolve to the stubs above
        stubs[name] = stub
    for parent, child in (("torchmetrics", "functional"), ("torchmetrics", "image"), ("torchmetrics.image", "lpip")):
        setattr(stubs[parent], child, stubs[f"{parent}.{child}"])
    with modules_replaced(stubs):
        yield
