"""Training's language render: each head's last layer on every sample vs once per ray.

``python -m benchmarks.bench_head_fold [--rays 1024] [--samples 8] [--repeats 15] [--threads 2] [--output out.json]``

One training step's language render and loss, forward and backward: ``--rays`` rays x ``--samples`` samples of
language-grid features through the CLIP head (each sample at its own scale) and the DINO head, rendered, a Huber
loss on the CLIP render and a squared error on the DINO one. ``per sample``: every sample's full output, then
:func:`render_clip_head` and :func:`render_features` (how it was done before). ``per ray``:
:meth:`LanguageField.render_clip` and :meth:`LanguageField.render_dino` (what training runs). Random weights at
the ``lerftogo-cpu`` heads (128 wide) and the paper's (256 wide), for the oracle's 384-dim and CLIP's 512-dim
embeddings; the two are alternated ``--repeats`` times (median ms, ratio), with the largest difference of the
renders and of the gradients (relative to the gradient's largest entry) over the field's parameters.
"""

from __future__ import annotations

import statistics
import time
from typing import Dict, List

import torch



def measure(hidden: int, clip_dim: int, rays: int, samples: int, repeats: int) -> Dict[str, float]:
    """Median milliseconds of both renders (forward + backward) on one configuration, their ratio and differences."""
    from lerftogo_method.language_field import LanguageField, LanguageFieldConfig, render_clip_head, render_features

    torch.manual_seed(0)
    field = LanguageField(LanguageFieldConfig(num_levels=12, log2_hashmap_size=16, clip_hidden_dim=hidden,
                                              dino_hidden_dim=hidden), clip_dim=clip_dim,
                          aabb=torch.tensor([[-1.0, -1, -1], [1, 1, 1]]))
    feats = torch.randn(rays, samples, field.encoding.get_out_dim(), requires_grad=True)
    weights = torch.rand(rays, samples, 1) ** 3
    scale = 0.02 + 0.2 * torch.rand(rays, samples, 1)
    clip_target = torch.nn.functional.normalize(torch.randn(rays, clip_dim), dim=-1)
    dino_target = torch.randn(rays, field.config.dino_dim)
    params = [feats, *field.clip_net.parameters(), *field.dino_net.parameters()]

    def step(per_ray: bool):
        if per_ray:
            clip, dino = field.render_clip(weights, feats, scale), field.render_dino(weights, feats)
        else:
            clip, dino = render_clip_head(weights, field.clip_head(feats, scale)), render_features(weights, field.dino(feats))
        loss = torch.nn.functional.huber_loss(clip, clip_target, delta=1.25) + ((dino - dino_target) ** 2).mean()
        return clip.detach(), dino.detach(), torch.autograd.grad(loss, params)

    ref, new = step(False), step(True)  # also the warm-up
    render_diff = max(float((ref[0] - new[0]).abs().max()), float((ref[1] - new[1]).abs().max()))
    grad_diff = max(float((a - b).abs().max() / a.abs().max().clamp_min(1e-30)) for a, b in zip(ref[2], new[2]))
    times: Dict[str, List[float]] = {"per_sample": [], "per_ray": []}
    for _ in range(repeats):
        for name, per_ray in (("per_sample", False), ("per_ray", True)):
            t0 = time.perf_counter()
            step(per_ray)
            times[name].append(time.perf_counter() - t0)
    out = {f"{k}_ms": 1000 * statistics.median(v) for k, v in times.items()}
    out["speedup"] = out["per_sample_ms"] / out["per_ray_ms"]
    out["max_render_difference"] = render_diff
    out["max_relative_gradient_difference"] = grad_diff
    return out


def main() -> None:
    from benchmarks.head_shapes import run_over_head_shapes

    run_over_head_shapes(
        __doc__.split("\n\n")[0], measure,
        lambda r: (f"per sample {r['per_sample_ms']:.1f} ms, per ray {r['per_ray_ms']:.1f} ms ({r['speedup']:.2f}x), "
                   f"max |render difference| {r['max_render_difference']:.1e}, gradients "
                   f"{r['max_relative_gradient_difference']:.1e}"),
        rays=1024, samples=8, repeats=15, rays_help="language rays per step (lerftogo-cpu: 1024)",
        samples_help="samples per ray (language_samples_per_ray: 8)")


if __name__ == "__main__":
    main()
