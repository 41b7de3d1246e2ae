"""End to end: train the CPU preset on a small simulated capture, then load it the way ns-viewer does."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

LOAD_AND_EVALUATE = """
import json, sys
from pathlib import Path
from nerfstudio.utils.eval_utils import eval_setup
from lerftogo_eval.geometry_metrics import evaluate_views
_, pipeline, ckpt, step = eval_setup(Path(sys.argv[1]), test_mode="inference")
m = evaluate_views(pipeline, Path(sys.argv[2]), "train", max_views=4)
print("RESULT" + json.dumps({"step": step, "psnr": m.psnr, "depth": m.depth_median_abs_error_m, "ckpt": str(ckpt)}))
"""


def test_cpu_preset_trains_and_reloads(trained_mugs):
    """The session's ``lerftogo-cpu`` model (the ``trained_mugs`` fixture: 600 steps of 1024 rays, language from step
    100, which never moves geometry) renders its training views far better than the same config untrained, and a
    fresh process loads it with nerfstudio's own ``eval_setup`` and renders the same."""
    import torch

    from lerftogo_eval.geometry_metrics import evaluate_views
    from lerftogo_method.model_loading import load_trained_model, read_trainer_config

    config_path, capture = trained_mugs
    torch.manual_seed(0)
    untrained = read_trainer_config(config_path).pipeline.setup(device="cpu", test_mode="inference")  # no checkpoint
    before = evaluate_views(untrained, capture, "train", max_views=4)
    del untrained
    _, pipeline, _, step = load_trained_model(config_path)
    after = evaluate_views(pipeline, capture, "train", max_views=4)
    # Measured here: PSNR ~13 -> ~21 dB, tabletop depth error from metres to ~2 cm.
    assert after.psnr > before.psnr + 5.0, (before, after)
    assert after.psnr > 18.0, after
    assert after.depth_median_abs_error_m < 0.5 * before.depth_median_abs_error_m, (before, after)
    assert after.depth_median_abs_error_m < 0.05, after

    proc = subprocess.run([sys.executable, "-c", LOAD_AND_EVALUATE, str(config_path), str(capture)],
                          capture_output=True, text=True, timeout=300, env={"PYTHONWARNINGS": "ignore", **__import__("os").environ})
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.split("RESULT")[-1])
    assert result["step"] == step == 599
    assert result["psnr"] == pytest.approx(after.psnr, abs=0.05)
    assert result["depth"] == pytest.approx(after.depth_median_abs_error_m, rel=0.05)


def test_ns_train_lists_the_methods():
    """The entry points register both methods with nerfstudio's own CLI."""
    exe = Path(sys.executable).with_name("ns-train")
    proc = subprocess.run([str(exe), "lerftogo-cpu", "--help"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "depth-ranking-mult" in proc.stdout and "mono-depth.extractor" in proc.stdout


def _listening(port: int) -> set:
    """Local addresses listening on ``port`` (IPv4, from /proc/net/tcp)."""
    found = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        host, p = local.split(":")
        if state == "0A" and int(p, 16) == port:
            found.add(".".join(str(int(host[i:i + 2], 16)) for i in (6, 4, 2, 0)))
    return found


def test_ns_train_returns_by_itself_with_a_local_viewer(tmp_path: Path):
    """``ns-train lerftogo-cpu --data DIR`` (the README's command) ends when training ends, and its viewer
    listens on 127.0.0.1 only while it trains."""
    import socket
    import time

    from robot.sim.capture import SimCaptureConfig, run_sim_capture

    capture = tmp_path / "mugs"
    run_sim_capture(SimCaptureConfig(scene="mugs", output=capture, width=64, height=36, num_frames=8, seed=0, progress=False))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    exe = Path(sys.executable).with_name("ns-train")
    cmd = [str(exe), "lerftogo-cpu", "--data", str(capture), "--output-dir", str(tmp_path / "outputs"),
           "--max-num-iterations", "3", "--viewer.websocket-port", str(port),
           "--pipeline.datamanager.clip-extractor", "None", "--pipeline.datamanager.dino-extractor", "None"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen: set = set()
    deadline = time.monotonic() + 600
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            seen |= _listening(port)
            time.sleep(0.2)
        returned = proc.poll() is not None
    finally:
        if proc.poll() is None:
            proc.kill()
    out = proc.stdout.read()
    assert returned, f"ns-train was still running 10 minutes after it started (waiting in its viewer?):\n{out[-2000:]}"
    assert proc.returncode == 0, out[-3000:]
    assert seen == {"127.0.0.1"}, seen
    assert not _listening(port)
    assert list((tmp_path / "outputs").glob("*/lerftogo-cpu/*/nerfstudio_models/step-*.ckpt"))


def test_python_training_is_seeded(tmp_path: Path):
    """``train()`` seeds as ``ns-train`` does: the same request trains the same weights, another seed others."""
    import torch

    from lerftogo_method.training import TrainingRequest, find_checkpoint, train
    from robot.sim.capture import SimCaptureConfig, run_sim_capture

    capture = tmp_path / "mugs"
    run_sim_capture(SimCaptureConfig(scene="mugs", output=capture, width=96, height=54, num_frames=8, seed=0, progress=False))

    def weights(name: str, seed=None) -> dict:
        config = train(TrainingRequest(data=capture, output_dir=tmp_path / name, max_steps=3, rays_per_batch=256,
                                       clip_extractor=None, dino_extractor=None, timestamp="run", seed=seed))
        return torch.load(find_checkpoint(config), map_location="cpu", weights_only=False)["pipeline"]

    first, again, other = weights("a"), weights("b"), weights("c", seed=7)
    assert first.keys() == again.keys()
    assert all(torch.equal(first[k], again[k]) for k in first)
    assert not all(torch.equal(first[k], other[k]) for k in first)


def test_training_identity_follows_the_configuration_not_the_paths(monkeypatch: pytest.MonkeyPatch):
    """The benchmark reuses a kept model only for the same trainer configuration: paths and run names do not
    change it; the step count or a profile edited in the code (here its CLIP loss weight) do."""
    import lerftogo_method.training as training
    from lerftogo_method.training import TrainingRequest, training_identity

    base = training_identity(TrainingRequest(data=Path("a"), output_dir=Path("x"), experiment_name="mugs"))
    assert base == training_identity(TrainingRequest(data=Path("b"), output_dir=Path("y"), experiment_name="tools",
                                                     timestamp="run"))
    assert base != training_identity(TrainingRequest(data=Path("a"), output_dir=Path("x"), max_steps=5))
    make = training.lerftogo_cpu_config

    def edited():
        config = make()
        config.pipeline.model.clip_loss_mult *= 2
        return config

    monkeypatch.setattr(training, "lerftogo_cpu_config", edited)
    assert base != training_identity(TrainingRequest(data=Path("a"), output_dir=Path("x"), experiment_name="mugs"))


def test_the_language_tail_leaves_geometry_as_it_was_and_trains_language(tmp_path: Path):
    """Trained through nerfstudio's trainer (optimizers, schedulers, checkpoint): 3 steps, then 3 more in the
    language-only tail, against the same seeded run stopped after 3: the same geometry weights to the bit, other
    language weights."""
    import torch

    from lerftogo_method.training import TrainingRequest, find_checkpoint, train
    from robot.sim.capture import SimCaptureConfig, run_sim_capture

    capture = tmp_path / "mugs"
    run_sim_capture(SimCaptureConfig(scene="mugs", output=capture, width=96, height=54, num_frames=8, seed=0, progress=False))

    def weights(name: str, steps: int) -> dict:
        config = train(TrainingRequest(data=capture, output_dir=tmp_path / name, max_steps=steps, rays_per_batch=256,
                                       language_start=0, geometry_steps=3, timestamp="run"))
        return torch.load(find_checkpoint(config), map_location="cpu", weights_only=False)["pipeline"]

    three, six = weights("three", 3), weights("six", 6)
    language = [k for k in three if ".language_field." in k]
    geometry = [k for k in three if k not in language and three[k].is_floating_point()]
    assert language and any(".field." in k for k in geometry) and any("proposal_networks" in k for k in geometry)
    assert all(torch.equal(three[k], six[k]) for k in geometry)
    assert not all(torch.equal(three[k], six[k]) for k in language)
