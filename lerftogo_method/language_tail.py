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
    """Each training pixel's samples once rendered, for as many pixels as ``max_bytes`` holds: those whose id is
    below :attr:`capacity`. A pixel beyond it is rendered at every visit, so a capture too large for the budget
    still saves the share of its renders that fits (a uniform batch finds ``capacity / num_pixels`` of its rays in
    the cache) instead of none."""

    def __init__(self, num_pixels: int, samples_per_ray: int, max_bytes: int) -> None:
        if num_pixels < 1 or samples_per_ray < 1:
            raise ValueError(f"need at least one pixel and one sample per ray, got {num_pixels} and {samples_per_ray}")
        self.num_pixels = int(num_pixels)
        self.samples_per_ray = int(samples_per_ray)
        self.capacity = min(self.num_pixels, max(0, int(max_bytes)) // (self.samples_per_ray * BYTES_PER_SAMPLE))
        """Pixels held: ids ``0 .. capacity - 1``."""
        self._store: Optional[Tuple[Tensor, Tensor, Tensor]] = None
        self._filled: Optional[Tensor] = None
        self.rendered = 0
        """Rays rendered so far (pixels found in the cache are not counted): what the tests and the logs read."""

    @property
    def enabled(self) -> bool:
        """Whether any pixel is cached."""
        return self.capacity > 0

    def lookup(self, pixel_ids: Int[Tensor, "R"], render: Callable[[Tensor], Samples]) -> Samples:
        """The samples of rays ``pixel_ids``; ``render(rows)`` gives those of the rows (indices into ``pixel_ids``)
        not cached, each with the same number of samples."""
        if not self.enabled:
            self.rendered += len(pixel_ids)
            return render(torch.arange(len(pixel_ids), device=pixel_ids.device))
        if pixel_ids.numel() and (int(pixel_ids.min()) < 0 or int(pixel_ids.max()) >= self.num_pixels):
            raise IndexError(f"pixel ids must lie in [0, {self.num_pixels}); got {int(pixel_ids.min())}..{int(pixel_ids.max())}")
        if self._filled is None:
            self._filled = torch.zeros(self.capacity, dtype=torch.bool, device=pixel_ids.device)
        ids = pixel_ids.to(self._filled.device)
        held = ids < self.capacity
        slot = torch.where(held, ids, torch.zeros_like(ids))
        missing = (~(held & self._filled[slot])).nonzero()[:, 0]
        fresh: Optional[Samples] = None
        if len(missing):
            fresh = render(missing.to(pixel_ids.device))
            if self._store is None:
                k = fresh[0].shape[-2]
                if k > self.samples_per_ray:
                    raise ValueError(f"render gave {k} samples per ray, the cache holds {self.samples_per_ray}")
                self._store = tuple(torch.zeros((self.capacity, k, t.shape[-1]), dtype=t.dtype, device=t.device)
                                    for t in fresh)  # type: ignore[assignment]
            keep = held[missing]
            new_ids = ids[missing][keep]
            for store, values in zip(self._store, fresh):
                store[new_ids] = values.detach()[keep.to(values.device)].to(store.device)
            self._filled[new_ids] = True
            self.rendered += len(missing)
        assert self._store is not None
        out = tuple(store[slot] for store in self._store)
        if fresh is not None and not bool(held.all()):  # rows beyond the capacity: their fresh render
            for o, values in zip(out, fresh):
                o[missing.to(o.device)] = values.detach().to(o.device)
        return out  # type: ignore[return-value]
