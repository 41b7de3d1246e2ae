"""The relevancy's CLIP readout: forming each sample's embedding vs the folded last layer (``ClipReadout``).

``python -m benchmarks.bench_clip_readout [--rays 8192] [--samples 2] [--repeats 7] [--threads 2] [--output out.json]``

One scale-search step as a render runs it: ``--rays`` rays x ``--samples`` samples of language-grid features
through the CLIP head at one scale, rendered (the weighted mean of unit embeddings), and the relevancy of one
phrase against the four canonical negatives. ``formed``: the head's full output, :func:`render_clip_head`, then
:func:`relevancy` (how it was done before). ``folded``: :meth:`LanguageField.clip_hidden`, then
:meth:`ClipReadout.cosines` and :func:`relevancy_from_cosines` (what the model runs). Random weights at the
``lerftogo-cpu`` head (128 wide) and the paper's (256 wide), for the oracle's 384-dim and CLIP's 512-dim
embeddings; the two are alternated ``--repeats`` times (median ms, ratio) and their largest difference is reported.
"""

from __future__ import annotations

import statistics
import time
from typing import Dict, List

import torch



def measure(hidden: int, clip_dim: int, rays: int, samples: int, repeats: int) -> Dict[str, float]:
    """Median milliseconds of both readouts on one configuration, their ratio and largest relevancy difference."""
    from lerftogo_method.language_field import LanguageField, LanguageFieldConfig, render_clip_head
    from lerftogo_method.relevancy import relevancy, relevancy_from_cosines

    torch.manual_seed(0)
    field = LanguageField(LanguageFieldConfig(num_levels=12, log2_hashmap_size=16, clip_hidden_dim=hidden),
                          clip_dim=clip_dim, aabb=torch.tensor([[-1.0, -1, -1], [1, 1, 1]]))
    feats = torch.randn(rays, samples, field.encoding.get_out_dim())
    weights = torch.rand(rays, samples, 1)
    positive, negatives = torch.randn(clip_dim), torch.randn(4, clip_dim)
    scale = 0.05

    def formed() -> torch.Tensor:
        raw = field.clip_head(feats, torch.full((rays, samples, 1), scale))
        return relevancy(render_clip_head(weights, raw), positive, negatives)

    readout = field.clip_readout(torch.cat([positive[None], negatives]))

    def folded() -> torch.Tensor:
        cos = readout.cosines(field.clip_hidden(feats, scale), weights)
        return relevancy_from_cosines(cos[:, 0], cos[:, 1:])

    times: Dict[str, List[float]] = {"formed": [], "folded": []}
    with torch.no_grad():
        diff = float((formed() - folded()).abs().max())  # also the warm-up
        for _ in range(repeats):
            for name, fn in (("formed", formed), ("folded", folded)):
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
    out = {f"{k}_ms": 1000 * statistics.median(v) for k, v in times.items()}
    out["speedup"] = out["formed_ms"] / out["folded_ms"]
    out["max_relevancy_difference"] = diff
    return out


def main() -> None:
    from benchmarks.head_shapes import run_over_head_shapes

    run_over_head_shapes(
        __doc__.split("\n\n")[0], measure,
        lambda r: (f"formed {r['formed_ms']:.1f} ms, folded {r['folded_ms']:.1f} ms ({r['speedup']:.2f}x), "
                   f"max |relevancy difference| {r['max_relevancy_difference']:.1e}"),
        rays=8192, samples=2, repeats=7, rays_help="rays", samples_help="samples per ray (the scale search reads 2)")


if __name__ == "__main__":
    main()
