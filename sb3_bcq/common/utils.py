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


# The smallest normal float32 is about 1.18e-38: this one is subnormal, and flushed to zero when flushing is on.
_SUBNORMAL = 1e-39


def denormals_flushed() -> bool:
    """
    Whether the CPU flushes subnormal floats to zero now. torch can set the mode but has no getter, so a subnormal
    is multiplied by one and the result read.
    """
    return bool((th.tensor([_SUBNORMAL]) * 1.0).item() == 0.0)


@contextmanager
def flush_denormal(enabled: bool = True) -> Iterator[None]:
    """
    Flush subnormal floats to zero on the CPU for the enclosed block, then restore the mode found on entry.

    x86 CPUs compute on subnormal floats 10-100 times slower than on normal ones; weight decay drives unused weights
    toward zero through the subnormal range, and training then slows several-fold after a few thousand steps.
    Flushing changes only values below 1.2e-38, far under float32's resolution of the weights and activations they
    are added to. CUDA devices are unaffected either way.

    :param enabled: flush inside the block (False: leave the mode as it is)
    """
    if not enabled:
        yield
        return
    previous = denormals_flushed()
    th.set_flush_denormal(True)
    try:
        yield
    finally:
        th.set_flush_denormal(previous)


@contextmanager
def frozen(module: nn.Module) -> Iterator[nn.Module]:
    """
    Build the graph of the enclosed forward passes without gradients for ``module``'s parameters: gradients still
    flow through it to its inputs, but the weight-gradient matrix products its optimizer would discard are skipped.

    :param module: the network whose parameters are not trained by the enclosed loss
    """
    # Only leaves can have their flag toggled. Under torch.func.functional_call (StackedBCQ) the module's parameters
    # are slices of stacked tensors, computed from the leaves: freezing them is then a no-op, and the caller decides
    # what is differentiated (it passes the networks it does not train detached, and asks autograd for its leaves).
    params = [p for p in module.parameters() if p.requires_grad and p.is_leaf]
    for param in params:
        param.requires_grad_(False)
    try:
        yield module
    finally:
        for param in params:
            param.requires_grad_(True)
