"""A damaged dataset fails before training in one sentence naming the file, and leaves no run folder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lerftogo_method.dataset_validation import DatasetError, validate_dataset

REPO = Path(__file__).resolve().parents[1]


def _dataset(root: Path, frames: int = 2) -> Path:
    """A tiny but complete nerfstudio dataset: 8x8 PNG images, 16-bit depth PNGs, one intrinsics block."""
    (root / "images").mkdir(parents=True)
    (root / "depths").mkdir()
    rng = np.random.default_rng(0)
    entries = []
    for i in range(frames):
        Image.fromarray(rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)).save(root / "images" / f"frame_{i:05d}.png")
        Image.fromarray(np.full((8, 8), 400 + i, np.uint16)).save(root / "depths" / f"frame_{i:05d}.png")
        pose = np.eye(4)
        pose[:3, 3] = [0.0, 0.1 * i, 0.45]
        entries.append({"file_path": f"images/frame_{i:05d}.png", "depth_file_path": f"depths/frame_{i:05d}.png",
                        "transform_matrix": pose.tolist()})
    meta = {"fl_x": 8.0, "fl_y": 8.0, "cx": 4.0, "cy": 4.0, "w": 8, "h": 8, "camera_model": "OPENCV", "frames": entries}
    (root / "transforms.json").write_text(json.dumps(meta, indent=2))
    return root


def test_a_complete_dataset_passes(tmp_path: Path):
    data = _dataset(tmp_path / "d")
    assert validate_dataset(data, needs_depth_files=True) == data
    assert validate_dataset(data / "transforms.json") == data


def _half_written(d: Path) -> None:
    text = (d / "transforms.json").read_text()
    (d / "transforms.json").write_text(text[: len(text) // 2])


def _truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _no_frames(d: Path) -> None:
    meta = json.loads((d / "transforms.json").read_text())
    meta["frames"] = []
    (d / "transforms.json").write_text(json.dumps(meta))


def _depth_not_named(d: Path) -> None:
    meta = json.loads((d / "transforms.json").read_text())
    del meta["frames"][1]["depth_file_path"]
    (d / "transforms.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("damage, names, message", [
    (_half_written, "transforms.json", "is not valid JSON"),
    (lambda d: (d / "images" / "frame_00001.png").unlink(), "images/frame_00001.png", "does not exist"),
    (lambda d: _truncate(d / "images" / "frame_00001.png"), "images/frame_00001.png", "probably truncated"),
    (lambda d: (d / "images" / "frame_00000.png").write_bytes(b""), "images/frame_00000.png", "is empty (0 bytes)"),
    (lambda d: (d / "depths" / "frame_00001.png").unlink(), "depths/frame_00001.png", "does not exist"),
    (_no_frames, "transforms.json", "has no frames ('frames' is empty)"),
    (_depth_not_named, "transforms.json", "frame 1 names no depth file"),
])
def test_each_damage_is_one_sentence_naming_the_file(tmp_path: Path, damage, names: str, message: str):
    data = _dataset(tmp_path / "d")
    damage(data)
    with pytest.raises(DatasetError) as info:
        validate_dataset(data, needs_depth_files=True)
    text = str(info.value)
    assert str(data / names) in text and message in text and "\n" not in text, text


def test_a_read_only_dataset_is_refused_before_training(tmp_path: Path):
    """Checked by writing, not by permission bits, which root ignores: as root the dataset is mounted
    read-only (a private mount namespace), as anyone else it is made read-only."""
    data = _dataset(tmp_path / "d")
    code = ("import sys; from lerftogo_method.dataset_validation import validate_dataset, DatasetError\n"
            "try:\n    validate_dataset(sys.argv[1])\nexcept DatasetError as e:\n    print(e); sys.exit(2)\n")
    python = [sys.executable, "-c", code, str(data)]
    if os.geteuid() == 0:
        command = ["unshare", "--mount", "sh", "-c", 'mount --bind -o ro "$1" "$1" && shift && exec "$@"', "sh", str(data), *python]
    else:
        data.chmod(0o555)
        command = python
    try:
        proc = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=120)
    finally:
        data.chmod(0o755)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    out = " ".join(proc.stdout.split())
    assert f"{data}/.lerftogo_cache cannot be written" in out and "writable copy" in out, out


def test_ns_train_config_refuses_before_writing_the_run_folder(tmp_path: Path, capsys):
    """``ns-train`` calls ``save_config`` first: it must print one sentence and exit 2, writing nothing."""
    from lerftogo_method.lerftogo_config import lerftogo_cpu_config

    data = _dataset(tmp_path / "d")
    _truncate(data / "images" / "frame_00000.png")
    config = lerftogo_cpu_config()
    config.data = data
    config.pipeline.datamanager.data = data
    config.output_dir = tmp_path / "outputs"
    config.set_timestamp()
    with pytest.raises(SystemExit) as info:
        config.save_config()
    assert info.value.code == 2
    err = " ".join(capsys.readouterr().err.split())
    assert f"{data / 'images' / 'frame_00000.png'}" in err and "truncated" in err
    assert not (tmp_path / "outputs").exists()


def test_python_training_raises_and_writes_nothing(tmp_path: Path):
    from lerftogo_method.training import TrainingRequest, train

    data = _dataset(tmp_path / "d")
    (data / "depths" / "frame_00000.png").unlink()
    with pytest.raises(DatasetError, match="frame_00000.png"):
        train(TrainingRequest(data=data, output_dir=tmp_path / "outputs", max_steps=1))
    assert not (tmp_path / "outputs").exists()


def test_saved_config_stores_absolute_paths(tmp_path: Path, monkeypatch):
    import yaml

    from lerftogo_method.lerftogo_config import lerftogo_cpu_config

    _dataset(tmp_path / "d")
    monkeypatch.chdir(tmp_path)
    config = lerftogo_cpu_config()
    config.data = Path("d")
    config.pipeline.datamanager.data = Path("d")
    config.output_dir = Path("outputs")
    config.set_timestamp()
    config.save_config()
    saved = yaml.load((config.get_base_dir() / "config.yml").read_text(), Loader=yaml.Loader)
    assert saved.pipeline.datamanager.data == tmp_path / "d" and saved.data == tmp_path / "d"
    assert saved.output_dir == tmp_path / "outputs"


def test_presets_end_after_training_with_a_local_viewer():
    from lerftogo_method.lerftogo_config import lerftogo_cpu_config, lerftogo_paper_config

    for config in (lerftogo_cpu_config(), lerftogo_paper_config()):
        assert config.viewer.quit_on_train_completion, config.method_name
        assert config.viewer.websocket_host == "127.0.0.1", config.method_name
