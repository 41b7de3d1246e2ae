"""``dino``: dense DINO ViT-S/8 features (LERF's model), the last block's patch tokens.

The network is timm's ``vit_small_patch8_224_dino`` (timm 0.6.7), built without weights; the weights
are DINO's own release checkpoint ``dino_deitsmall8_pretrain.pth`` -- the very file both timm and
``torch.hub.load('facebookresearch/dino:main', 'dino_vits8')`` download into torch hub's checkpoint
cache (``$TORCH_HOME/hub/checkpoints``, default ``~/.cache/torch/hub/checkpoints``). It is looked up
there (or in ``cache_dir``, or taken from ``weights``) before any download; with ``local_files_only``
nothing touches the network, and missing weights raise one :class:`MissingWeightsError`.

The image is resized (bilinear, antialiased) so that its longer side is at most ``max_size`` and both
sides are multiples of 8, normalised with ImageNet statistics, and run through the ViT at that size
(position embeddings bicubically resampled to the patch grid, as DINO does). Output: the final
(layer-normed) tokens of the last block without the CLS token, (H'/8, W'/8, 384) float32; the grid
spans the whole original image (patch (i, j) centred at ((j + 0.5) W / w, (i + 0.5) H / h)).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional, Type

import numpy as np
import torch
import torch.nn.functional as F
from jaxtyping import Float, UInt8

from lerftogo_method.features.base import DinoExtractor, ExtractorConfig, FrameContext, MissingWeightsError, patch_grid_size

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class DinoConfig(ExtractorConfig):
    _target: Type = field(default_factory=lambda: TimmDinoExtractor)
    name = "dino"
    model_name: str = "vit_small_patch8_224_dino"
    """A timm 0.6.7 DINO ViT (``timm.list_models('*dino*')``)."""
    weights: Optional[Path] = None
    """A local checkpoint (DINO's release file or a timm state dict); None: the torch hub cache."""
    cache_dir: Optional[Path] = None
    """Directory holding/receiving the release checkpoint (None: ``torch.hub.get_dir()/checkpoints``)."""
    local_files_only: bool = False
    """Never download."""
    max_size: int = 640
    """Cap on the longer side of the network input, in pixels."""
    amp: bool = True
    """fp16 autocast on CUDA (ignored on CPU)."""

    def identity(self) -> dict:
        weights: Any = "release"
        if self.weights is not None:
            p = Path(self.weights).expanduser()
            weights = {"file": p.name, "bytes": p.stat().st_size if p.is_file() else None}
        return {"model_name": self.model_name, "weights": weights, "max_size": self.max_size, "output": "last-block-patch-tokens"}


def _release_url(model_name: str) -> str:
    import timm

    if model_name not in timm.list_models("*dino*"):
        raise ValueError(f"unknown DINO model {model_name!r}; timm has {', '.join(timm.list_models('*dino*'))}")
    from timm.models.vision_transformer import default_cfgs

    return default_cfgs[model_name]["url"]


def resolve_dino_weights(config: DinoConfig) -> Path:
    """The local checkpoint file, downloading DINO's release file only if allowed."""
    url = _release_url(config.model_name)
    if config.weights is not None:
        path = Path(config.weights).expanduser()
        if path.is_file():
            return path
        where = str(path)
    else:
        directory = Path(config.cache_dir) if config.cache_dir is not None else Path(torch.hub.get_dir()) / "checkpoints"
        path = directory / os.path.basename(url)
        if path.is_file():
            return path
        where = str(path)
        if not config.local_files_only:
            try:
                directory.mkdir(parents=True, exist_ok=True)
                torch.hub.download_url_to_file(url, str(path), progress=False)
                return path
            except Exception as err:  # noqa: BLE001 - network and disk errors alike mean "not available"
                where += f" (download failed: {type(err).__name__})"  # torch removes its partial file itself
    raise MissingWeightsError(
        f"DINO weights for {config.model_name} ({os.path.basename(url)}) are not available; looked in {where}. On a connected "
        f"machine download {url} into $TORCH_HOME/hub/checkpoints (default ~/.cache/torch/hub/checkpoints; torch.hub.load("
        f"'facebookresearch/dino:main', 'dino_vits8') puts it there too), or pass weights=/path/to/{os.path.basename(url)}; "
        f"on a simulated capture the oracle-dino extractor needs no weights."
    )


def _clean_state_dict(state: Dict[str, Any]) -> Dict[str, torch.Tensor]:
    """Accept DINO release files, DINO training checkpoints (teacher) and timm state dicts."""
    for key in ("teacher", "model", "state_dict"):
        if key in state and isinstance(state[key], dict):
            state = state[key]
    out = {}
    for k, v in state.items():
        for prefix in ("module.", "backbone."):
            if k.startswith(prefix):
                k = k[len(prefix):]
        if not k.startswith("head"):
            out[k] = v
    return out


def load_dino(config: DinoConfig, device: str = "cpu") -> torch.nn.Module:
    import timm
    from timm.models.vision_transformer import checkpoint_filter_fn

    path = resolve_dino_weights(config)
    model = timm.create_model(config.model_name, pretrained=False, num_classes=0)
    try:
        state = _clean_state_dict(torch.load(path, map_location="cpu", weights_only=True))
        model.load_state_dict(checkpoint_filter_fn(state, model), strict=True)
    except Exception as err:  # noqa: BLE001
        raise MissingWeightsError(f"DINO checkpoint {path} could not be loaded into {config.model_name} "
                                  f"({type(err).__name__}: {err}); re-download it or pass the right weights= file") from None
    return model.to(device).eval()


class TimmDinoExtractor(DinoExtractor):
    name = "dino"

    def __init__(self, config: DinoConfig, device: str = "cpu", model: Optional[torch.nn.Module] = None) -> None:
        self.config = config
        self.device = torch.device(device)
        self.injected = model is not None
        self.model = (model if model is not None else load_dino(config, str(self.device))).to(self.device).eval()
        self.patch = int(self.model.patch_embed.patch_size[0])
        self.feature_dim = int(self.model.embed_dim)
        self._mean = torch.tensor(IMAGENET_MEAN, device=self.device).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD, device=self.device).view(1, 3, 1, 1)
        self._fingerprint = None
        if self.injected:
            h = hashlib.sha256()
            for p in list(self.model.parameters())[:2]:
                h.update(p.detach().float().cpu().numpy().tobytes())
            self._fingerprint = h.hexdigest()[:16]

    def identity(self) -> dict:
        ident = self.config.identity()
        if self._fingerprint is not None:
            ident["weights"] = f"injected:{self._fingerprint}"
        return ident

    def _pos_embed(self, grid_h: int, grid_w: int) -> torch.Tensor:
        pos = self.model.pos_embed  # (1, 1 + g*g, C)
        cls_pos, patch_pos = pos[:, :1], pos[:, 1:]
        g = int(round(patch_pos.shape[1] ** 0.5))
        if (g, g) == (grid_h, grid_w):
            return pos
        grid = patch_pos.reshape(1, g, g, -1).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, size=(grid_h, grid_w), mode="bicubic", align_corners=False)
        return torch.cat([cls_pos, grid.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, -1)], dim=1)

    @torch.no_grad()
    def raw_features(self, image: UInt8[np.ndarray, "H W 3"], frame: FrameContext) -> Float[np.ndarray, "h w C"]:
        h, w = patch_grid_size(image.shape[0], image.shape[1], self.config.max_size, self.patch)
        x = torch.from_numpy(np.array(image, dtype=np.uint8, copy=True)).to(self.device).permute(2, 0, 1)[None].float() / 255.0
        if (h, w) != tuple(image.shape[:2]):
            x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
        x = (x - self._mean) / self._std
        m = self.model
        with torch.autocast(device_type=self.device.type, dtype=torch.float16, enabled=self.config.amp and self.device.type == "cuda"):
            tokens = m.patch_embed.proj(x)  # (1, C, h/p, w/p); timm 0.6.7's PatchEmbed insists on 224 px
            gh, gw = tokens.shape[-2:]
            tokens = m.patch_embed.norm(tokens.flatten(2).transpose(1, 2))
            tokens = torch.cat([m.cls_token.expand(1, -1, -1), tokens], dim=1) + self._pos_embed(gh, gw)
            tokens = m.norm(m.blocks(m.pos_drop(tokens)))
        return tokens[0, 1:].float().reshape(gh, gw, -1).cpu().numpy()
