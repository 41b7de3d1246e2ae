"""Thin-part completion: the parts of an object that the DINO flood fill misses on a trained field.

A rendered DINO field blurs a part a few millimetres thin into the table behind it: DINO's stride-8 patches mix
the two, and the field learns the mix. On the cpu-fast NeRF of the paper's Fragile scene a camera strap's rendered
DINO lies 0.8 from the table's and 2.9 from the camera body's (the table's own pixels spread 0.14 about their
median), so the fill, which keeps only what looks more like the seed than like the table, leaves the strap, the
sunglasses' earhooks, a rose's stem and a power strip's cable out, and with them the very part the query asks for.
The ground-truth field's DINO keeps them (strap 1.7 from the body, 6.0 from the table).

Geometry and colour still tell a thin part from the table. The completion adds to the mask every point of the
object-centric cloud that

* is **not the table**: above the table's noise band (:func:`grasping.proposals.antipodal.table_band`), or coloured
  unlike the top-down view's table pixels, or with DINO unlike theirs (beyond what the table's own pixels spread:
  ``table_quantile`` of their distances);
* does not look like **another object**: a thin part's DINO is a mix of the table's and its object's, so a point
  whose DINO is unlike the table's is kept only where it lies nearer the mixes of the table and the seed than the
  mixes of the table and any other object (the top-down view's other solid foreground regions); a point whose DINO
  looks like the table's says nothing about which object it is on, and is kept on geometry alone;
* is **joined to the mask** through such points, by steps of at most the flood fill's radius.

So a strap stays with its camera (on that NeRF 8 % of the strap's cloud points were in the fill's mask, 77 % after
the completion), and a neighbour's body never joins: it looks like itself. What the cloud does not link (a plug
beyond a cable lower than the table's band and coloured like the table, an earhook whose link to the frame the views
did not reconstruct) joins only where the caller's ``describes`` says the query describes it: in object extraction,
where the scene cloud confirms the piece and the object phrase scores it above the canonical negatives and above
every other object's phrase (:func:`grasping.object_extraction.own_pieces`; on the cpu-fast Cords NeRF the power
strip's plug, 39 mm from its mask, and the ethernet dongle's usb plug, 48 mm from its). Exact geometry (a ground-truth scene, whose DINO has no such blur) changes nothing that
the benchmark sees: its thin parts are already in the DINO mask.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Optional

import numpy as np
from jaxtyping import Bool, Float, Int
from grasping.flood_fill import seeded_components
from grasping.proposals.antipodal import AntipodalConfig, table_band

if TYPE_CHECKING:
    from grasping.scene import SceneView

__all__ = ["TableAppearance", "ThinPartCompletion", "ThinPartCompletionConfig"]


@dataclass
class TableAppearance:
    """How the table looks in the top-down view: projected DINO and colour of its background pixels that lie on the
    table plane (within its noise band: the view may reach past the table's edge, onto a floor or a haze that are
    not the table and can look like any object)."""

    dino: Float[np.ndarray, "T K"]
    rgb: Float[np.ndarray, "T 3"]

    @classmethod
    def from_view(cls, view: SceneView, foreground: Bool[np.ndarray, "H W"], project: Callable[[np.ndarray], np.ndarray],
                  config: "ThinPartCompletionConfig") -> "TableAppearance":
        background = view.valid & ~foreground
        heights = view.points @ np.asarray(config.up, dtype=np.float64) - config.table_height
        on = background & (np.abs(heights) <= _sampler_band(heights[background]))
        return cls(project(view.dino[on]) if on.any() else np.zeros((0, 1), np.float32), view.rgb[on])


@dataclass
class ThinPartCompletionConfig:
    """Settings of :class:`ThinPartCompletion`; ``setup()`` builds it."""

    _target: type = field(default_factory=lambda: ThinPartCompletion)
    enabled: bool = True
    table_quantile: float = 0.99
    """A point's DINO (colour) is unlike the table's when it lies farther from the table pixels' median than this
    quantile of their own distances to it. A median and a quantile, not the nearest table pixel: the table pixels
    hold the thin parts themselves (the top-down foreground leaves them out for the same blur)."""
    table_height: float = AntipodalConfig.table_height
    up: tuple = AntipodalConfig.up

    def setup(self) -> "ThinPartCompletion":
        return self._target(self)


def _sampler_band(heights: Float[np.ndarray, "N"]) -> float:
    """The antipodal sampler's table band over these heights: the completion calls "table" what the sampler does."""
    return table_band(heights, AntipodalConfig.table_band, AntipodalConfig.table_noise_factor,
                      AntipodalConfig.max_table_band)


def _beyond(values: Float[np.ndarray, "N D"], table: Float[np.ndarray, "T D"], quantile: float) -> Bool[np.ndarray, "N"]:
    """``values`` farther from the median of ``table`` than its ``quantile`` of the table's own distances to it."""
    centre = np.median(table, axis=0)
    spread = float(np.quantile(np.linalg.norm(table - centre, axis=1), quantile))
    return np.linalg.norm(values - centre, axis=1) > spread


def _segment_distance(values: Float[np.ndarray, "N K"], a: Float[np.ndarray, "K"], b: Float[np.ndarray, "K"]) -> Float[np.ndarray, "N"]:
    """Distance of each row of ``values`` to the segment from ``a`` to ``b`` (the mixes of the two)."""
    ab = b - a
    t = np.clip((values - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(values - (a + t[:, None] * ab), axis=1)


class ThinPartCompletion:
    """Grow an object mask over the cloud's non-table points joined to it (see the module docstring)."""

    def __init__(self, config: ThinPartCompletionConfig) -> None:
        self.config = config

    def not_table(self, points: Float[np.ndarray, "N 3"], colors: Float[np.ndarray, "N 3"],
                  features: Float[np.ndarray, "N K"], table: TableAppearance) -> Bool[np.ndarray, "N"]:
        """Points that are not the table by height, colour or DINO."""
        return self._not_table(points, colors, features, table)[0]

    def _not_table(self, points: Float[np.ndarray, "N 3"], colors: Float[np.ndarray, "N 3"],
                   features: Float[np.ndarray, "N K"], table: TableAppearance
                   ) -> tuple[Bool[np.ndarray, "N"], Bool[np.ndarray, "N"] | None]:
        """:meth:`not_table`, and which points have DINO unlike the table's (None when the table has no DINO to
        compare with)."""
        cfg = self.config
        up = np.asarray(cfg.up, dtype=np.float64)
        heights = np.asarray(points, dtype=np.float64) @ up - cfg.table_height
        out = heights > _sampler_band(heights)
        distinct = None
        if len(table.dino) >= 2 and table.dino.shape[1] == features.shape[1]:
            distinct = _beyond(features, table.dino, cfg.table_quantile)
            out |= distinct
        if len(table.rgb) >= 2:
            out |= _beyond(np.asarray(colors, dtype=np.float64), np.asarray(table.rgb, dtype=np.float64), cfg.table_quantile)
        return out, distinct

    def complete(self, points: Float[np.ndarray, "N 3"], colors: Float[np.ndarray, "N 3"],
                 features: Float[np.ndarray, "N K"], mask: Bool[np.ndarray, "N"], reference: Float[np.ndarray, "K"],
                 table: TableAppearance, others: Float[np.ndarray, "O K"], radius: float,
                 describes: Optional[Callable[[Int[np.ndarray, "E"]], Int[np.ndarray, "A"]]] = None,
                 unclaimed: Optional[Callable[[Int[np.ndarray, "E"]], Int[np.ndarray, "A"]]] = None
                 ) -> Bool[np.ndarray, "N"]:
        """``mask`` with the non-table points joined to it within ``radius`` steps (never fewer points).

        ``features`` are the cloud's projected DINO (the fill's projection), ``reference`` the seed's, ``others`` the
        projected median DINO of the other objects the top-down view shows. ``describes`` (given the candidates that
        nothing joins to the mask, returns those the query describes: :func:`grasping.object_extraction.own_pieces`)
        adds pieces the cloud does not link: a plug beyond a cable the views did not reconstruct. ``unclaimed`` (given
        the points the completion joins, returns those no other object claims) vets what the cloud does link: a
        neighbour that touches the object, whose DINO a trained field blurs into the seed's, is joined through the
        contact otherwise."""
        mask = np.asarray(mask, dtype=bool)
        if not self.config.enabled or not mask.any() or len(points) < 2:
            return mask
        features = np.asarray(features, dtype=np.float32)
        not_table, distinct = self._not_table(points, colors, features, table)
        candidate = not_table & ~mask
        others = np.asarray(others, dtype=np.float32).reshape(-1, features.shape[1])
        if len(others) and distinct is not None:
            # a thin part's DINO is a mix of the table's and its object's: it lies near the segment between the two
            centre = np.median(table.dino, axis=0)
            d_ref = _segment_distance(features, centre, np.asarray(reference, np.float32).reshape(-1))
            d_other = np.min([_segment_distance(features, centre, o) for o in others], axis=0)
            candidate &= ~(distinct & (d_other < d_ref))
        nodes = np.flatnonzero(mask | candidate)
        out = mask.copy()
        out[nodes[seeded_components(np.asarray(points)[nodes], np.flatnonzero(mask[nodes]), radius)]] = True
        if unclaimed is not None:
            joined = np.flatnonzero(out & ~mask)
            if len(joined):
                out[joined] = False
                out[unclaimed(joined)] = True
        if describes is not None:
            apart = np.flatnonzero(candidate & ~out)
            if len(apart):
                out[describes(apart)] = True
        return out
