"""Extractors by name: ``openclip`` / ``oracle-clip`` (CLIP) and ``dino`` / ``oracle-dino`` (DINO).

Config modules import their heavy libraries (open_clip, timm, sentence-transformers) only when an
extractor is set up, so choosing a config, or hitting the cache, stays cheap.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any, Dict, Tuple, Type

from lerftogo_method.features.base import ClipExtractor, DinoExtractor, ExtractorConfig
from lerftogo_method.features.dino import DinoConfig
from lerftogo_method.features.openclip import OpenClipConfig
from lerftogo_method.features.oracle import OracleClipConfig, OracleDinoConfig

CLIP_EXTRACTORS: Dict[str, Type[ExtractorConfig]] = {"openclip": OpenClipConfig, "oracle-clip": OracleClipConfig}
DINO_EXTRACTORS: Dict[str, Type[ExtractorConfig]] = {"dino": DinoConfig, "oracle-dino": OracleDinoConfig}


def split_options(cls: Type[ExtractorConfig], options: Dict[str, Any]) -> Tuple[Dict[str, Any], Dict[str, Any]]:
    """Config fields vs. keyword arguments for ``setup`` (device, injected model, tokenizer)."""
    names = {f.name for f in fields(cls)} - {"_target"}
    return {k: v for k, v in options.items() if k in names}, {k: v for k, v in options.items() if k not in names}


def _config(table: Dict[str, Type[ExtractorConfig]], kind: str, name: str, options: Dict[str, Any]) -> ExtractorConfig:
    if name not in table:
        raise ValueError(f"unknown {kind} extractor {name!r}; choose one of {', '.join(sorted(table))}")
    unknown = set(options) - {f.name for f in fields(table[name])}
    if unknown:
        raise ValueError(f"{name} has no option(s) {', '.join(sorted(unknown))}")
    return table[name](**options)


def clip_config(name: str, **options: Any) -> ExtractorConfig:
    """The config of CLIP extractor ``name`` (no weights loaded)."""
    return _config(CLIP_EXTRACTORS, "CLIP", name, options)


def dino_config(name: str, **options: Any) -> ExtractorConfig:
    return _config(DINO_EXTRACTORS, "DINO", name, options)


def make_clip_extractor(name: str, device: str = "cpu", **options: Any) -> ClipExtractor:
    """Build CLIP extractor ``name``; config fields and setup kwargs (``model=``, ``tokenizer=``) alike go in ``options``."""
    if name not in CLIP_EXTRACTORS:
        raise ValueError(f"unknown CLIP extractor {name!r}; choose one of {', '.join(sorted(CLIP_EXTRACTORS))}")
    config_kw, setup_kw = split_options(CLIP_EXTRACTORS[name], options)
    return clip_config(name, **config_kw).setup(device=device, **setup_kw)


def make_dino_extractor(name: str, device: str = "cpu", **options: Any) -> DinoExtractor:
    if name not in DINO_EXTRACTORS:
        raise ValueError(f"unknown DINO extractor {name!r}; choose one of {', '.join(sorted(DINO_EXTRACTORS))}")
    config_kw, setup_kw = split_options(DINO_EXTRACTORS[name], options)
    return dino_config(name, **config_kw).setup(device=device, **setup_kw)
