"""Stepping several optimizers with fewer calls: the same updates, less per-call overhead.

An iteration of BCQ steps four small Adam optimizers (G_ω, Q_θ, ξ_φ, V_ψ). At batch 100 on a CPU, each
``optimizer.step()`` spends about as long in Python (the step wrapper, its profiler record, hooks, the grouping of
tensors by device) as its fused kernel spends updating the weights. :func:`step_optimizers` calls that kernel
directly, once for all the parameters of the given optimizers that share their hyper-parameters, on the optimizers'
own state: each optimizer's ``state`` and ``param_groups`` stay exactly what ``step()`` would leave (saved files
cannot tell the difference), and the kernel, which updates each tensor on its own, computes the same numbers.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, TypeAlias

import torch as th
from torch.optim import optimizer as torch_optimizer


class _Batch(NamedTuple):
    """The tensors of one fused-kernel call."""

    params: list[th.Tensor]
    grads: list[th.Tensor]
    exp_avgs: list[th.Tensor]
    exp_avg_sqs: list[th.Tensor]
    max_exp_avg_sqs: list[th.Tensor]
    steps: list[th.Tensor]


# What the parameters of one kernel call share: (lr, beta1, beta2, eps, weight_decay, amsgrad, maximize, decoupled
# weight decay, dtype).
_Key: TypeAlias = tuple[float, float, float, float, float, bool, bool, bool, th.dtype]


def make_optimizer(
    optimizer_class: type[th.optim.Optimizer], params: Any, lr: float, **kwargs: Any
) -> th.optim.Optimizer:
    """
    ``optimizer_class(params, lr=lr, **kwargs)``. torch types the base ``Optimizer``'s constructor as
    ``(params, defaults)``; every optimizer class it is given here (Adam, AdamW, SGD...) takes ``lr``.

    :param optimizer_class: the optimizer's class
    :param params: the parameters (or parameter groups) it trains
    :param lr: the learning rate
    :param kwargs: its other keyword arguments
    :return: the optimizer
    """
    factory: Callable[..., th.optim.Optimizer] = optimizer_class
    return factory(params, lr=lr, **kwargs)


def zero_grads(optimizers: Sequence[th.optim.Optimizer]) -> None:
    """
    ``optimizer.zero_grad(set_to_none=True)`` for each optimizer, without its profiler record.

    :param optimizers: the optimizers whose parameters' gradients are dropped
    """
    for optimizer in optimizers:
        for group in optimizer.param_groups:
            for param in group["params"]:
                param.grad = None


def _steps_alone(optimizer: th.optim.Optimizer) -> bool:
    """Whether ``step()`` does more than the fused Adam kernel on the CPU, so that it must be called itself."""
    if type(optimizer) not in (th.optim.Adam, th.optim.AdamW):
        return True
    if getattr(optimizer, "_optimizer_step_pre_hooks", None) or getattr(optimizer, "_optimizer_step_post_hooks", None):
        return True
    # A gradient scaler's (or the deferred checks') flags are read by step() only.
    if getattr(optimizer, "found_inf", None) is not None or getattr(optimizer, "grad_scale", None) is not None:
        return True
    return any(
        not group.get("fused") or group.get("capturable") or group.get("differentiable")
        for group in optimizer.param_groups
    )


def _collect(optimizer: th.optim.Optimizer) -> dict[_Key, _Batch] | None:
    """
    The tensors of ``optimizer``'s next step, by kernel call; None when it has to step itself: its first step (Adam
    creates its state there), a parameter off the CPU, or a hyper-parameter held as a tensor.
    """
    batches: dict[_Key, _Batch] = {}
    for group in optimizer.param_groups:
        lr, (beta1, beta2) = group["lr"], group["betas"]
        if any(isinstance(value, th.Tensor) for value in (lr, beta1, beta2)):
            return None
        hyper = (lr, beta1, beta2, group["eps"], group["weight_decay"], group["amsgrad"], group["maximize"])
        decoupled = group.get("decoupled_weight_decay", False)  # AdamW's groups say True
        for param in group["params"]:
            if param.grad is None:
                continue
            state = optimizer.state.get(param)
            if not state or param.device.type != "cpu":
                return None
            batch = batches.setdefault((*hyper, decoupled, param.dtype), _Batch([], [], [], [], [], []))
            batch.params.append(param)
            batch.grads.append(param.grad)
            batch.exp_avgs.append(state["exp_avg"])
            batch.exp_avg_sqs.append(state["exp_avg_sq"])
            if group["amsgrad"]:
                batch.max_exp_avg_sqs.append(state["max_exp_avg_sq"])
            batch.steps.append(state["step"])
    return batches


def step_optimizers(optimizers: Sequence[th.optim.Optimizer]) -> None:
    """
    ``optimizer.step()`` for each optimizer, the fused Adams and AdamWs on the CPU with one kernel call per set of
    hyper-parameters across all of them (the update of torch's ``fused=True`` implementation: the step counters
    incremented, then its kernel). Any other optimizer, one with hooks, a gradient scaler's flags, or capturable
    state, and any first step, go through ``step()`` itself.

    :param optimizers: optimizers of disjoint parameters, whose gradients are computed
    """
    if torch_optimizer._global_optimizer_pre_hooks or torch_optimizer._global_optimizer_post_hooks:
        for optimizer in optimizers:
            optimizer.step()
        return
    calls: dict[_Key, _Batch] = {}
    for optimizer in optimizers:
        batches = None if _steps_alone(optimizer) else _collect(optimizer)
        if batches is None:
            optimizer.step()
            continue
        for key, batch in batches.items():
            merged = calls.setdefault(key, _Batch([], [], [], [], [], []))
            for into, values in zip(merged, batch, strict=True):
                into.extend(values)
    for (lr, beta1, beta2, eps, weight_decay, amsgrad, maximize, decoupled, _), batch in calls.items():
        th._foreach_add_(batch.steps, 1)
        kernel = th._fused_adamw_ if decoupled else th._fused_adam_
        kernel(
            batch.params,
            batch.grads,
            batch.exp_avgs,
            batch.exp_avg_sqs,
            batch.max_exp_avg_sqs,
            batch.steps,
            amsgrad=amsgrad,
            lr=lr,
            beta1=beta1,
            beta2=beta2,
            weight_decay=weight_decay,
            eps=eps,
            maximize=maximize,
            grad_scale=None,
            found_inf=None,
        )
