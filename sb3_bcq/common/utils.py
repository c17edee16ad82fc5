"""Small torch helpers shared by the algorithms."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from contextlib import contextmanager

import torch as th
from torch import nn


def require_fused(optimizers: Iterable[th.optim.Optimizer], purpose: str) -> None:
    """
    Raise unless every optimizer is a fused one: only those read a device-side ``found_inf`` flag and keep their
    step counters on the device, which deferred checks and CUDA graphs rely on.

    :param optimizers: the optimizers
    :param purpose: what needs them, for the error (e.g. ``"CUDA graphs"``)
    """
    not_fused = [type(opt).__name__ for opt in optimizers if not opt.defaults.get("fused")]
    if not_fused:
        raise ValueError(f"{purpose} need fused optimizers, got {', '.join(not_fused)}")


@contextmanager
def frozen(module: nn.Module) -> Iterator[nn.Module]:
    """
    Build the graph of the enclosed forward passes without gradients for ``module``'s parameters: gradients still
    flow through it to its inputs, but the weight-gradient matrix products its optimizer would discard are skipped.

    :param module: the network whose parameters are not trained by the enclosed loss
    """
    params = [p for p in module.parameters() if p.requires_grad]
    for param in params:
        param.requires_grad_(False)
    try:
        yield module
    finally:
        for param in params:
            param.requires_grad_(True)
