"""nerfstudio's ``nerfstudio-data`` parser, plus the metric scale of the normalized scene.

nerfstudio recentres, reorients and rescales poses to fit a unit box. Every threshold in this project
is metric, so the parser records how many normalized scene units one metre is
(``metadata["scene_units_per_metre"]``); models and the grasping stage convert with it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Type

from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from nerfstudio.data.dataparsers.nerfstudio_dataparser import Nerfstudio, NerfstudioDataParserConfig

SCENE_UNITS_PER_METRE = "scene_units_per_metre"


@dataclass
class LerfTogoDataParserConfig(NerfstudioDataParserConfig):
    _target: Type = field(default_factory=lambda: LerfTogoDataParser)
    dataset_units_per_metre: float = 1.0
    """Units of the dataset's poses per metre (1 for captures made by this project, which are metric)."""


class LerfTogoDataParser(Nerfstudio):
    config: LerfTogoDataParserConfig

    def _generate_dataparser_outputs(self, split: str = "train", **kwargs) -> DataparserOutputs:
        if self.config.dataset_units_per_metre <= 0:
            raise ValueError("dataset_units_per_metre must be positive")
        outputs = super()._generate_dataparser_outputs(split, **kwargs)
        outputs.metadata[SCENE_UNITS_PER_METRE] = float(outputs.dataparser_scale) * self.config.dataset_units_per_metre
        return outputs
