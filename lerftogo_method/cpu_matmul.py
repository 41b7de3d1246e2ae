"""float32 matrix products on the CPU through oneDNN's AVX-512 kernels, where they keep float32 accuracy, while
``lerftogo`` trains (``LERFTOGO_ONEDNN_MATMUL=0`` turns it off).

torch sends a CPU float32 ``mm`` / ``addmm`` / ``bmm`` to MKL, whose kernels on AMD EPYC (this project's machines)
run about 2x below oneDNN's (8 192 x 128 @ 128 x 128 on 2 cores: 1.9-2.9 ms against 0.8-1.1 ms), and the field's
MLP products are a large part of a geometry step. torch routes them to oneDNN only under
``torch.backends.mkldnn.matmul.fp32_precision = "bf16"``, which *allows* oneDNN to round the inputs to bfloat16.
Whether it does depends on the CPU: with AVX512-BF16 alone (AMD Zen 4) its products keep float32 (relative error
to float64 5e-7, as MKL's; forward products bit-identical), on CPUs with AMX they would be bfloat16 (~1e-3). So
:func:`onednn_matmul` probes products of the shapes training uses against float64 once per process and takes the
route only if every one is float32-accurate; elsewhere it changes nothing.

The route is a process-wide torch setting, so it is held only for the ``with`` block (training's loop,
:func:`lerftogo_method.training.train`) and the previous setting restored after: a caller's own code never runs
under it (``torch.get_float32_matmul_precision()``, which ``torch.compile`` reads, refuses to answer while it
differs between backends).
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterator, Optional

import torch

__all__ = ["onednn_matmul", "onednn_is_float32_accurate", "FLOAT32_RELATIVE_ERROR"]

FLOAT32_RELATIVE_ERROR = 1e-5
"""Largest error of a probe product relative to its largest entry that counts as float32 arithmetic (float32
gives ~5e-7 on the probes, bfloat16 inputs ~1e-3)."""

_PROBE_SHAPES = ((4096, 25, 128), (4096, 128, 128), (32768, 64, 64), (1024, 128, 384), (128, 4096, 128))
"""``(n, k, m)`` of ``n x k @ k x m`` probes: the heads' first and hidden layers, a 384-wide output, and a weight
gradient's long reduction."""

_ROUTE = "bf16"
"""torch's setting that sends float32 products to oneDNN."""

_accurate: Optional[bool] = None


def _probe() -> bool:
    """Whether products under the route (set by the caller) are float32-accurate on this CPU."""
    generator = torch.Generator().manual_seed(0)
    for n, k, m in _PROBE_SHAPES:
        a = torch.randn(n, k, generator=generator)
        b = torch.randn(k, m, generator=generator)
        exact = a.double() @ b.double()
        checks = ((a @ b, exact), (torch.addmm(b[0], a, b), exact + b[0].double()),
                  (torch.bmm(a[None], b[None])[0], exact))
        for product, reference in checks:
            error = (product.double() - reference).abs().max() / reference.abs().max()
            if not bool(error <= FLOAT32_RELATIVE_ERROR):
                return False
    return True


def onednn_is_float32_accurate() -> bool:
    """Whether this CPU's oneDNN route keeps float32 accuracy (probed once per process)."""
    global _accurate
    if _accurate is None:
        settings = torch.backends.mkldnn.matmul
        if not torch.backends.mkldnn.is_available():
            _accurate = False
        else:
            before = settings.fp32_precision
            settings.fp32_precision = _ROUTE
            try:
                _accurate = _probe()
            finally:
                settings.fp32_precision = before
    return _accurate


@contextlib.contextmanager
def onednn_matmul() -> Iterator[bool]:
    """Hold the oneDNN route for CPU float32 products inside the block where it is float32-accurate (and not turned
    off by ``LERFTOGO_ONEDNN_MATMUL=0``, nor a precision the caller chose already in force); yields whether it is
    held, and restores the previous setting on exit."""
    settings = torch.backends.mkldnn.matmul
    before = settings.fp32_precision
    use = (os.environ.get("LERFTOGO_ONEDNN_MATMUL", "1") != "0" and before in ("none", "ieee")
           and onednn_is_float32_accurate())
    if use:
        settings.fp32_precision = _ROUTE
    try:
        yield use
    finally:
        if use:
            settings.fp32_precision = before
