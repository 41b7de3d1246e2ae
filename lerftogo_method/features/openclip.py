"""``openclip``: the paper's CLIP (OpenCLIP ViT-B/16, LAION-2B weights) over LERF's crop pyramid.

Weights are found locally first (open_clip's Hugging Face cache, ``$HF_HOME/hub`` unless
``cache_dir`` is set, or a file given as ``pretrained``) and only then downloaded through open_clip;
with ``local_files_only`` (or ``HF_HUB_OFFLINE=1``) nothing touches the network. Weights that cannot
be had raise one :class:`MissingWeightsError` naming the model, tag and how to provide them; nothing
else is ever substituted. Tests inject a randomly initialised model instead (``setup(model=...)``).

Image side: every crop box of :class:`~lerftogo_method.features.pyramid.PyramidGeometry` is resampled
straight to the model's input size with ``torchvision.ops.roi_align`` (bilinear, adaptive
supersampling when shrinking: one batched op per chunk, exact sub-pixel boxes, on the model's
device), normalised with the weights' mean/std, encoded in chunks of ``batch_size``, L2-normalised
and stored as float16. Crops lie inside the image by construction; where one cannot (a crop larger
than the image), roi_align's padding applies: edge-clamped within one pixel of the border, zero
(black) beyond. Text side: open_clip's tokenizer and ``encode_text``, L2-normalised.
"""

from __future__ import annotations

import hashlib
import os
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, List, Optional, Type
from urllib.parse import urlparse

import numpy as np
import torch
from jaxtyping import Float, UInt8
from torch import Tensor

from lerftogo_method.features.base import ClipExtractor, ExtractorConfig, FrameContext, MissingWeightsError
from lerftogo_method.features.pyramid import PyramidConfig


@dataclass
class OpenClipConfig(ExtractorConfig):
    _target: Type = field(default_factory=lambda: OpenClipExtractor)
    name = "openclip"
    model_name: str = "ViT-B-16"
    """Any open_clip model name (``open_clip.list_models()``)."""
    pretrained: str = "laion2b_s34b_b88k"
    """An open_clip pretrained tag of ``model_name``, or a path to a checkpoint file."""
    cache_dir: Optional[Path] = None
    """Where open_clip keeps downloads (None: the Hugging Face cache, ``$HF_HOME/hub``)."""
    local_files_only: bool = False
    """Never download; use only weights already cached or given as a file."""
    batch_size: int = 64
    """Crops encoded per forward pass."""
    amp: bool = True
    """fp16 autocast on CUDA (ignored on CPU)."""
    pyramid: PyramidConfig = field(default_factory=PyramidConfig)

    def __post_init__(self) -> None:
        if isinstance(self.pyramid, dict):  # options read from JSON
            self.pyramid = PyramidConfig(**self.pyramid)

    def identity(self) -> dict:
        weights: Any = self.pretrained
        path = Path(self.pretrained).expanduser()
        if path.is_file():
            stat = path.stat()
            weights = {"file": path.name, "bytes": stat.st_size, "mtime": int(stat.st_mtime)}
        return {"model_name": self.model_name, "pretrained": weights, "pyramid": self.pyramid.identity(), "resample": "roi_align"}


def _missing(model_name: str, tag: str, where: str, reason: str = "") -> MissingWeightsError:
    why = f" ({reason})" if reason else ""
    return MissingWeightsError(
        f"OpenCLIP weights for {model_name} / {tag} are not available{why}; looked in {where}. On a connected machine run "
        f"`python -c \"import open_clip; open_clip.create_model('{model_name}', pretrained='{tag}')\"` once (open_clip caches "
        f"them under $HF_HOME/hub, default ~/.cache/huggingface/hub, or under the cache_dir option), or download the checkpoint "
        f"and pass pretrained=/path/to/open_clip_pytorch_model.bin; on a simulated capture the oracle-clip extractor needs no weights."
    )


def _reachable(url: str, timeout: float = 3.0) -> bool:
    """Whether a TCP connection to the URL's host opens (a quick offline check before downloading)."""
    parsed = urlparse(url)
    port = parsed.port or (443 if parsed.scheme == "https" else 80)
    try:
        with socket.create_connection((parsed.hostname or "", port), timeout=timeout):
            return True
    except OSError:
        return False


def resolve_openclip_weights(model_name: str, pretrained: str, cache_dir: Optional[Path] = None,
                             local_files_only: bool = False) -> Path:
    """The local checkpoint file of ``model_name`` / ``pretrained``, downloading it only if allowed."""
    import open_clip
    from open_clip.constants import HF_SAFE_WEIGHTS_NAME, HF_WEIGHTS_NAME

    path = Path(pretrained).expanduser()
    if path.is_file():
        return path
    cfg = open_clip.get_pretrained_cfg(model_name, pretrained)
    if not cfg:
        if os.sep in pretrained or path.suffix in (".bin", ".pt", ".pth", ".safetensors"):
            raise _missing(model_name, pretrained, str(path), "no such file")
        known = ", ".join(open_clip.list_pretrained_tags_by_model(model_name)) or "none"
        raise MissingWeightsError(f"'{pretrained}' is neither a pretrained tag of open_clip model {model_name} (known tags: {known}) "
                                  f"nor an existing checkpoint file")
    searched = []
    hub = cfg.get("hf_hub", "")
    if hub:
        from huggingface_hub import hf_hub_download

        repo, filename = os.path.split(hub)
        filename = filename or HF_WEIGHTS_NAME
        candidates = ([HF_SAFE_WEIGHTS_NAME] if filename == HF_WEIGHTS_NAME else []) + [filename]
        for name in candidates:
            try:
                return Path(hf_hub_download(repo, name, cache_dir=str(cache_dir) if cache_dir else None, local_files_only=True))
            except Exception:  # noqa: BLE001 - any failure here only means "not cached"
                pass
        searched.append(f"the Hugging Face cache for {repo}" + (f" under {cache_dir}" if cache_dir else ""))
    url = cfg.get("url", "")
    if url:
        local = Path(cache_dir or os.path.expanduser("~/.cache/clip")) / os.path.basename(url)
        if local.is_file():
            return local
        searched.append(str(local))
    where = " and ".join(searched)
    from huggingface_hub import constants as hf_constants

    if local_files_only or hf_constants.HF_HUB_OFFLINE:
        raise _missing(model_name, pretrained, where, "local files only")
    endpoint = hf_constants.ENDPOINT if hub else url
    if not _reachable(endpoint):
        # huggingface_hub would retry for about a minute before giving up.
        raise _missing(model_name, pretrained, where, f"cannot reach {urlparse(endpoint).hostname}")
    try:
        target = open_clip.pretrained.download_pretrained(cfg, cache_dir=str(cache_dir) if cache_dir else None)
    except Exception as err:  # noqa: BLE001 - network, auth and disk errors all mean "not available"
        raise _missing(model_name, pretrained, where, f"download failed: {type(err).__name__}") from None
    if not target:
        raise _missing(model_name, pretrained, where, "open_clip returned no file")
    return Path(target)


def load_openclip(config: OpenClipConfig, device: str = "cpu") -> torch.nn.Module:
    """The model with its weights (open_clip's own loader), in eval mode; MissingWeightsError if unavailable."""
    import open_clip

    weights = resolve_openclip_weights(config.model_name, config.pretrained, config.cache_dir, config.local_files_only)
    cfg = open_clip.get_pretrained_cfg(config.model_name, config.pretrained) or {}
    preprocess = {k: cfg[k] for k in ("mean", "std", "interpolation", "resize_mode") if k in cfg}
    # Weights trained with QuickGELU (OpenAI's) get it, as their tag implies; open_clip would only warn.
    model = open_clip.create_model(config.model_name, pretrained=None, device=device,
                                   force_quick_gelu=bool(cfg.get("quick_gelu", False)), force_preprocess_cfg=preprocess)
    try:
        open_clip.load_checkpoint(model, str(weights))
    except Exception as err:  # noqa: BLE001
        raise MissingWeightsError(f"OpenCLIP checkpoint {weights} could not be loaded into {config.model_name} "
                                  f"({type(err).__name__}: {err}); re-download it or pass the right pretrained= file") from None
    return model.to(device).eval()


def _fingerprint(model: torch.nn.Module) -> str:
    """A cheap fingerprint of injected weights, so their cache entries never mix with real ones."""
    h = hashlib.sha256()
    params = list(model.parameters())
    h.update(str(sum(p.numel() for p in params)).encode())
    for p in (params[:2] + params[-2:]):
        h.update(p.detach().float().cpu().numpy().tobytes())
    return h.hexdigest()[:16]


class OpenClipExtractor(ClipExtractor):
    name = "openclip"

    def __init__(self, config: OpenClipConfig, device: str = "cpu", model: Optional[torch.nn.Module] = None,
                 tokenizer: Any = None) -> None:
        import open_clip

        self.config = config
        self.device = torch.device(device)
        self.injected = model is not None
        self.model = (model if model is not None else load_openclip(config, str(self.device))).to(self.device).eval()
        if tokenizer is None:
            try:
                tokenizer = open_clip.get_tokenizer(config.model_name)
            except Exception as err:  # noqa: BLE001 - Hugging Face tokenizers download like weights do
                raise MissingWeightsError(f"the tokenizer of open_clip model {config.model_name} is not available "
                                          f"({type(err).__name__}); run once on a connected machine to cache it") from None
        self.tokenizer = tokenizer
        visual = self.model.visual
        size = visual.image_size
        self.input_size = (int(size), int(size)) if isinstance(size, int) else (int(size[0]), int(size[1]))
        pre = getattr(visual, "preprocess_cfg", {}) or {}
        mean = pre.get("mean", open_clip.OPENAI_DATASET_MEAN)
        std = pre.get("std", open_clip.OPENAI_DATASET_STD)
        self._mean = torch.tensor(mean, dtype=torch.float32, device=self.device).view(1, 3, 1, 1)
        self._std = torch.tensor(std, dtype=torch.float32, device=self.device).view(1, 3, 1, 1)
        self.embed_dim = int(getattr(visual, "output_dim", 0) or self.encode_text(["a"]).shape[-1])
        self._fingerprint = _fingerprint(self.model) if self.injected else None

    def identity(self) -> dict:
        ident = self.config.identity()
        if self._fingerprint is not None:
            ident["pretrained"] = f"injected:{self._fingerprint}"
        return ident

    def _autocast(self):
        enabled = self.config.amp and self.device.type == "cuda"
        return torch.autocast(device_type=self.device.type, dtype=torch.float16, enabled=enabled)

    @torch.no_grad()
    def encode_text(self, phrases: List[str]) -> Float[Tensor, "N D"]:
        tokens = self.tokenizer(list(phrases)).to(self.device)
        with self._autocast():
            emb = self.model.encode_text(tokens)
        return torch.nn.functional.normalize(emb.float(), dim=-1)

    @torch.no_grad()
    def encode_boxes(self, image: UInt8[np.ndarray, "H W 3"], boxes: Float[np.ndarray, "n 4"]) -> Float[Tensor, "n D"]:
        """Unit embeddings of crops ``(x0, y0, x1, y1)`` (continuous pixel coordinates), in chunks."""
        from torchvision.ops import roi_align

        img = torch.from_numpy(np.array(image, dtype=np.uint8, copy=True)).to(self.device).permute(2, 0, 1)[None].float() / 255.0
        all_boxes = torch.as_tensor(boxes, dtype=torch.float32, device=self.device)
        out = []
        bs = max(1, int(self.config.batch_size))
        for start in range(0, len(all_boxes), bs):
            chunk = all_boxes[start:start + bs]
            rois = torch.cat([torch.zeros(len(chunk), 1, device=self.device), chunk], dim=1)
            crops = roi_align(img, rois, output_size=self.input_size, spatial_scale=1.0, sampling_ratio=-1, aligned=True)
            crops = (crops - self._mean) / self._std
            with self._autocast():
                emb = self.model.encode_image(crops)
            out.append(torch.nn.functional.normalize(emb.float(), dim=-1))
        return torch.cat(out, dim=0)

    def pyramid(self, image: UInt8[np.ndarray, "H W 3"], frame: FrameContext) -> List[np.ndarray]:
        geometry = self.geometry(*image.shape[:2])
        emb = self.encode_boxes(image, geometry.all_boxes())
        return geometry.split_levels(emb.cpu().numpy().astype(np.float16))
