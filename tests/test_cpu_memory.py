"""keep_freed_memory: on by default, large blocks freed by torch are reused without page faults; off when
``LERFTOGO_KEEP_FREED_MEMORY=0`` (each case in its own process)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

_SCRIPT = """
import resource, sys, torch
from lerftogo_method.cpu_memory import keep_freed_memory
print(keep_freed_memory())
for _ in range(12):  # 64 MiB blocks; with the heap kept, glibc settles on where they go after about eight
    x = torch.ones(16 << 20); del x
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    x = torch.ones(16 << 20); del x
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""
_PAGES = 5 * (64 << 20) // 4096  # what five fresh 64 MiB blocks cost in 4 KiB page faults


def _run(mode: str, **env: str):  # mode only labels the case
    out = subprocess.run([sys.executable, "-c", _SCRIPT, mode], capture_output=True, text=True, check=True,
                         env={**{k: v for k, v in os.environ.items() if k != "LERFTOGO_KEEP_FREED_MEMORY"}, **env}).stdout.split()
    return out[0], int(out[1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_blocks_are_reused_without_page_faults_unless_turned_off():
    applied, kept = _run("default")
    off, faults = _run("off", LERFTOGO_KEEP_FREED_MEMORY="0")
    assert (applied, off) == ("True", "False")
    assert faults > _PAGES // 2  # glibc's default: every fresh block faults its pages in again
    assert kept < _PAGES // 20, (kept, faults)
