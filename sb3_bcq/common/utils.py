"""Small torch helpers shared by the algorithms."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from torch import nn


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
