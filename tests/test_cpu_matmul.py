"""onednn_matmul: the oneDNN route is held exactly where it keeps float32 accuracy, leaves the language field's
training render and gradients as MKL gives them to float32 rounding, is restored after its block, and is off with
``LERFTOGO_ONEDNN_MATMUL=0`` (each case in its own process: the route is a process-wide torch setting)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

_SCRIPT = r"""
import json, sys, torch
from lerftogo_method import cpu_matmul
settings = torch.backends.mkldnn.matmul
if sys.argv[1] == "inaccurate":  # a CPU whose oneDNN products would round to bfloat16
    cpu_matmul._probe = lambda: False
before = settings.fp32_precision
with cpu_matmul.onednn_matmul() as held:
    inside = settings.fp32_precision
after = settings.fp32_precision

from lerftogo_method.language_field import LanguageField, LanguageFieldConfig
torch.manual_seed(0)
field = LanguageField(LanguageFieldConfig(num_levels=12, log2_hashmap_size=16, clip_hidden_dim=128, dino_hidden_dim=128),
                      clip_dim=384, aabb=torch.tensor([[-1.0, -1, -1], [1, 1, 1]]))
positions = torch.rand(1024, 8, 3) * 2 - 1
weights = torch.rand(1024, 8, 1) ** 3
scale = 0.02 + 0.2 * torch.rand(1024, 8, 1)
clip_target = torch.nn.functional.normalize(torch.randn(1024, 384), dim=-1)
dino_target = torch.randn(1024, 128)

def render(precision):
    settings.fp32_precision = precision
    field.zero_grad()
    feats = field.grid_features(positions)
    clip, dino = field.render_clip(weights, feats, scale), field.render_dino(weights, feats)
    loss = torch.nn.functional.huber_loss(clip, clip_target, delta=1.25) + torch.nn.functional.mse_loss(dino, dino_target)
    loss.backward()  # the training losses' forms
    return [clip.detach().clone(), dino.detach().clone()] + [p.grad.clone() for p in field.parameters()]

reference, routed = render("ieee"), render("bf16")
difference = max(float((a - b).abs().max() / a.abs().max().clamp_min(1e-30)) for a, b in zip(reference, routed))
settings.fp32_precision = "bf16"
probe = cpu_matmul._probe()  # what this CPU's oneDNN route gives, whatever was decided
print(json.dumps({"held": held, "before": before, "inside": inside, "after": after, "difference": difference,
                  "probe": probe}))
"""


def _run(mode: str, **env: str) -> dict:
    clean = {k: v for k, v in os.environ.items() if k != "LERFTOGO_ONEDNN_MATMUL"}
    out = subprocess.run([sys.executable, "-c", _SCRIPT, mode], capture_output=True, text=True, check=True,
                         env={**clean, **env}).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_the_route_is_held_exactly_where_it_keeps_float32_and_restored_after():
    result = _run("default")
    assert result["held"] == result["probe"], result
    assert result["inside"] == ("bf16" if result["held"] else result["before"]), result
    assert result["after"] == result["before"], result
    if result["probe"]:  # oneDNN keeps float32 here: the training render and its gradients are MKL's to rounding
        assert result["difference"] < 1e-4, result
    else:  # it would round to bfloat16 here: the language field's gradients would move by far more
        assert result["difference"] > 1e-4, result


def test_an_inaccurate_route_is_not_taken():
    result = _run("inaccurate")
    assert not result["held"] and result["inside"] == result["before"], result


def test_the_route_is_not_taken_when_turned_off():
    result = _run("off", LERFTOGO_ONEDNN_MATMUL="0")
    assert not result["held"] and result["inside"] == result["before"], result


def test_the_training_loop_runs_under_the_route_and_restores_it(monkeypatch):
    import torch
    from nerfstudio.engine.trainer import Trainer

    from lerftogo_method.cpu_matmul import onednn_is_float32_accurate
    from lerftogo_method.lerftogo_config import lerftogo_cpu_config, lerftogo_paper_config
    from lerftogo_method.run_config import LerfTogoTrainer

    assert lerftogo_cpu_config()._target is LerfTogoTrainer and lerftogo_paper_config()._target is LerfTogoTrainer
    settings = torch.backends.mkldnn.matmul
    before = settings.fp32_precision
    seen = []
    monkeypatch.delenv("LERFTOGO_ONEDNN_MATMUL", raising=False)
    monkeypatch.setattr(Trainer, "train", lambda self: seen.append(settings.fp32_precision))
    LerfTogoTrainer.train(object.__new__(LerfTogoTrainer))  # nerfstudio's loop stood in for: the setting it sees
    assert seen == ["bf16" if onednn_is_float32_accurate() else before]
    assert settings.fp32_precision == before
