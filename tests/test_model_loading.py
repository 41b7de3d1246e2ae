"""Trained models load from anywhere, and a config that is not a lerftogo model is refused in one sentence.

No training here: the run folders are written the way ns-train writes them (a config.yml and a checkpoint
file beside it), which is all :func:`read_trainer_config` reads before nerfstudio builds anything.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import yaml

from lerftogo_method.lerftogo_config import lerftogo_cpu_config
from lerftogo_method.model_loading import ModelLoadError, read_trainer_config


def _dataset(folder: Path) -> Path:
    folder.mkdir(parents=True)
    (folder / "transforms.json").write_text(json.dumps({"frames": []}))
    return folder


def _run_folder(cwd: Path, config, timestamp: str = "run") -> Path:
    """Write ``config`` the way ns-train does, relative to ``cwd``; returns the config.yml path."""
    config.timestamp = timestamp
    run = cwd / config.get_base_dir()
    (run / "nerfstudio_models").mkdir(parents=True)
    (run / "nerfstudio_models" / "step-000000019.ckpt").write_bytes(b"")
    (run / "config.yml").write_text(yaml.dump(config))
    return run / "config.yml"


def test_relative_paths_resolve_against_the_training_directory(tmp_path: Path, monkeypatch):
    """A config.yml written by an older ns-train holds the dataset and outputs relative to where it ran."""
    trained_in = tmp_path / "lab"
    _dataset(trained_in / "captures" / "mugs")
    config = lerftogo_cpu_config()
    config.data = Path("captures/mugs")
    config.pipeline.datamanager.data = Path("captures/mugs")
    config.output_dir = Path("outputs")
    config.experiment_name = "mugs"
    path = _run_folder(trained_in, config)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    loaded = read_trainer_config(path.resolve())
    assert loaded.pipeline.datamanager.data == trained_in / "captures" / "mugs"
    assert loaded.data == trained_in / "captures" / "mugs"
    assert loaded.load_dir == path.parent / "nerfstudio_models"


def test_a_moved_run_folder_still_finds_its_checkpoint(tmp_path: Path, monkeypatch):
    data = _dataset(tmp_path / "mugs")
    config = lerftogo_cpu_config()
    config.pipeline.datamanager.data = data
    config.output_dir = tmp_path / "outputs"
    config.experiment_name = "mugs"
    path = _run_folder(tmp_path, config)
    moved = tmp_path / "archive" / "best-run"
    moved.parent.mkdir()
    os.replace(path.parent, moved)
    monkeypatch.chdir(tmp_path / "archive")
    loaded = read_trainer_config(Path("best-run/config.yml"))
    assert loaded.load_dir == moved / "nerfstudio_models" and loaded.pipeline.datamanager.data == data


def test_missing_dataset_and_checkpoint_are_one_sentence(tmp_path: Path):
    config = lerftogo_cpu_config()
    config.pipeline.datamanager.data = tmp_path / "gone"
    config.output_dir = tmp_path / "outputs"
    config.experiment_name = "mugs"
    path = _run_folder(tmp_path, config)
    with pytest.raises(ModelLoadError, match=r"the dataset .*gone.* is not found") as info:
        read_trainer_config(path)
    assert "\n" not in str(info.value)
    _dataset(tmp_path / "gone")
    for ckpt in (path.parent / "nerfstudio_models").iterdir():
        ckpt.unlink()
    with pytest.raises(ModelLoadError, match="no checkpoint beside"):
        read_trainer_config(path)


def test_a_stock_nerfacto_config_is_refused_before_anything_is_built(tmp_path: Path, monkeypatch):
    from nerfstudio.engine.trainer import TrainerConfig
    from nerfstudio.models.nerfacto import NerfactoModelConfig
    from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig

    import lerftogo_method.model_loading as loading

    config = TrainerConfig(method_name="nerfacto", pipeline=VanillaPipelineConfig(model=NerfactoModelConfig()),
                           output_dir=tmp_path / "outputs", experiment_name="mugs")
    path = _run_folder(tmp_path, config)
    with pytest.raises(ModelLoadError, match="is a 'nerfacto' model, not a lerftogo one"):
        loading.load_trained_model(path)


@pytest.mark.parametrize("text, message", [
    ("method_name: [unclosed\n", "is not a readable config.yml \\(YAML error at line 2\\)"),
    ("just some words\n", "is not a nerfstudio config.yml \\(it holds a str\\)"),
])
def test_garbage_yaml_is_one_sentence(tmp_path: Path, text: str, message: str):
    path = tmp_path / "config.yml"
    path.write_text(text)
    with pytest.raises(ModelLoadError, match=message) as info:
        read_trainer_config(path)
    assert "\n" not in str(info.value)


def test_grasp_cli_says_not_a_lerftogo_model_and_exits_2(tmp_path: Path, capsys):
    from nerfstudio.engine.trainer import TrainerConfig
    from nerfstudio.models.nerfacto import NerfactoModelConfig
    from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig

    from grasping.grasp_cli import GraspCliArgs, main

    config = TrainerConfig(method_name="nerfacto", pipeline=VanillaPipelineConfig(model=NerfactoModelConfig()),
                           output_dir=tmp_path / "outputs", experiment_name="mugs")
    path = _run_folder(tmp_path, config)
    assert main(GraspCliArgs(output=tmp_path / "out", load_config=path, query="blue mug; handle")) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "is a 'nerfacto' model, not a lerftogo one" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()
