"""The language-only tail's cache of frozen ray samples.

After ``StagedScheduleConfig.geometry_steps`` geometry no longer trains, so a training pixel's ray samples stop
changing, yet finding them (proposal sampler + density on the batch's rays) is most of a language step: 200 ms
of the 360 ms a tail step would take at 1024 rays on 2 cores, against 160 ms for the language field itself. So a
pixel's heaviest samples (positions, weights, distances), once found, are kept for the rest of training, and a
tail step on a pixel seen before runs the language field alone.

Pixels are addressed by :data:`PIXEL_ID`, which the datamanager puts on every training ray. The samples come from
one stochastic draw of the proposal sampler (its stratified jitter), where untrained-geometry steps draw anew
each visit; with frozen geometry a new draw would only jitter the same surface.
"""

from __future__ import annotations

from typing import Callable, Optional, Tuple

import torch
from jaxtyping import Float, Int
from torch import Tensor

PIXEL_ID = "pixel_id"
"""Ray-bundle metadata (``[*rays, 1]``, long): the training pixel of the ray, ``(image * H + y) * W + x`` with
``H``, ``W`` the largest training image's."""
TRAIN_PIXELS = "train_pixels"
"""Training-dataset metadata (int): how many pixel ids there are (images x H x W of the largest image)."""

Samples = Tuple[Float[Tensor, "R k 1"], Float[Tensor, "R k 3"], Float[Tensor, "R k 1"]]
"""A ray's heaviest samples: weights, positions, distances along the ray (``top_weight_samples``' order)."""

BYTES_PER_SAMPLE = 5 * 4
"""float32 weight, position (3) and distance."""


def pixel_ids(indices: Int[Tensor, "R 3"], grid: Tuple[int, int]) -> Int[Tensor, "R 1"]:
    """:data:`PIXEL_ID` of rays given as nerfstudio's ``(image, y, x)`` batch indices, on a ``grid`` of the
    largest training image's ``(H, W)``."""
    height, width = grid
    image, y, x = (indices[:, i].long() for i in range(3))
    return ((image * height + y) * width + x)[:, None]


class FrozenSampleCache:
    """Each training pixel's samples once rendered, up to ``max_bytes``; beyond that every lookup renders."""

    def __init__(self, num_pixels: int, samples_per_ray: int, max_bytes: int) -> None:
        if num_pixels < 1 or samples_per_ray < 1:
            raise ValueError(f"need at least one pixel and one sample per ray, got {num_pixels} and {samples_per_ray}")
        self.num_pixels = int(num_pixels)
        self.samples_per_ray = int(samples_per_ray)
        self.enabled = self.num_pixels * self.samples_per_ray * BYTES_PER_SAMPLE <= max_bytes
        self._store: Optional[Tuple[Tensor, Tensor, Tensor]] = None
        self._filled: Optional[Tensor] = None
        self.rendered = 0
        """Rays rendered so far (pixels found in the cache are not counted): what the tests and the logs read."""

    def lookup(self, pixel_ids: Int[Tensor, "R"], render: Callable[[Tensor], Samples]) -> Samples:
        """The samples of rays ``pixel_ids``; ``render(rows)`` gives those of the rows (indices into ``pixel_ids``)
        not cached yet, each with the same number of samples."""
        if not self.enabled:
            self.rendered += len(pixel_ids)
            return render(torch.arange(len(pixel_ids), device=pixel_ids.device))
        if pixel_ids.numel() and (int(pixel_ids.min()) < 0 or int(pixel_ids.max()) >= self.num_pixels):
            raise IndexError(f"pixel ids must lie in [0, {self.num_pixels}); got {int(pixel_ids.min())}..{int(pixel_ids.max())}")
        if self._filled is None:
            self._filled = torch.zeros(self.num_pixels, dtype=torch.bool, device=pixel_ids.device)
        missing = (~self._filled[pixel_ids]).nonzero()[:, 0]
        if len(missing):
            fresh = render(missing)
            if self._store is None:
                k = fresh[0].shape[-2]
                if k > self.samples_per_ray:
                    raise ValueError(f"render gave {k} samples per ray, the cache holds {self.samples_per_ray}")
                self._store = tuple(torch.zeros((self.num_pixels, k, t.shape[-1]), dtype=t.dtype, device=t.device)
                                    for t in fresh)  # type: ignore[assignment]
            ids = pixel_ids[missing].to(self._filled.device)
            for store, values in zip(self._store, fresh):
                store[ids] = values.detach().to(store.device)
            self._filled[ids] = True
            self.rendered += len(missing)
        assert self._store is not None
        ids = pixel_ids.to(self._filled.device)
        return tuple(store[ids] for store in self._store)  # type: ignore[return-value]
