"""LPIPS that never downloads.

Nerfacto builds torchmetrics' LPIPS in ``populate_modules``; its AlexNet backbone is fetched from the
internet on construction, which crashes offline. This stand-in is built instead: it constructs the
real metric on first use only if torchvision's AlexNet weights are already in the torch hub cache,
and otherwise reports NaN (eval metrics then omit a meaningful LPIPS; training is unaffected). The
real metric is kept out of the module tree so checkpoints do not depend on whether it was built.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Iterator, Optional

import torch
from nerfstudio.utils.rich_utils import CONSOLE

ALEXNET_WEIGHTS = "alexnet-owt-7be5be79.pth"


def alexnet_weights_cached() -> bool:
    return (Path(torch.hub.get_dir()) / "checkpoints" / ALEXNET_WEIGHTS).exists()


class LazyLPIPS(torch.nn.Module):
    def __init__(self, normalize: bool = True, **kwargs) -> None:
        super().__init__()
        self._kwargs = dict(normalize=normalize, **kwargs)
        self._metric: Optional[list] = None  # a list, so the metric is not registered as a submodule
        self._warned = False

    def forward(self, preds: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        if self._metric is None:
            if not alexnet_weights_cached():
                if not self._warned:
                    CONSOLE.print(
                        f"[yellow]LPIPS skipped: torchvision AlexNet weights ({ALEXNET_WEIGHTS}) are not in "
                        f"{torch.hub.get_dir()}/checkpoints; reported as NaN"
                    )
                    self._warned = True
                return torch.tensor(float("nan"))
            from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

            self._metric = [LearnedPerceptualImagePatchSimilarity(**self._kwargs)]
        metric = self._metric[0].to(preds.device)
        return metric(preds, target)


@contextlib.contextmanager
def lpips_without_download() -> Iterator[None]:
    """While active, torchmetrics' LPIPS class is replaced by :class:`LazyLPIPS` (for Nerfacto's setup)."""
    import torchmetrics.image.lpip as lpip_module

    original = lpip_module.LearnedPerceptualImagePatchSimilarity
    lpip_module.LearnedPerceptualImagePatchSimilarity = LazyLPIPS  # type: ignore[misc]
    try:
        yield
    finally:
        lpip_module.LearnedPerceptualImagePatchSimilarity = original  # type: ignore[misc]
