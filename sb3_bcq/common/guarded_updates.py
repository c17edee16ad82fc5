"""Gradient updates that never apply a non-finite loss, and the losses they log, checked on the host or the device.

:class:`GuardedUpdates` is what :class:`~sb3_bcq.common.offline.OfflineAlgorithm` steps its networks with: each
update is refused when its loss is not finite, so that the model stays at its last finite state and the error names
the loss and the gradient step. On a CUDA device the check moves to the device (deferred checks), and the host reads
the losses only when the logger dumps.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.utils import get_parameters_by_name
from torch import nn

from sb3_bcq.common.optim import step_optimizers, zero_grads
from sb3_bcq.common.utils import require_fused

# Deferred checks read the recorded losses at least this often (gradient steps), so that a run logging rarely
# neither holds many losses on the device nor trains long past a non-finite one.
_MAX_PENDING_STEPS = 1000


def running_statistics(network: nn.Module) -> list[th.Tensor]:
    """:return: the batch-normalisation running means and variances of ``network``, in module order"""
    return get_parameters_by_name(network, ["running_"])


class GuardedUpdates:
    """
    Optimizer steps refused on non-finite losses, soft target updates held with them, and the losses' logging.

    A mixin of :class:`~sb3_bcq.common.offline.OfflineAlgorithm`: it reads the algorithm's ``_n_updates``,
    ``device`` and ``logger``.
    """

    _n_updates: int
    device: th.device
    logger: Any
    # Deferred non-finite checks (see _use_deferred_checks): the device flag and the losses not yet read.
    _guard: th.Tensor | None = None
    _pending_losses: list[tuple[list[str], th.Tensor]]
    _pending_steps: int = 0
    _deferred_optimizers: tuple[th.optim.Optimizer, ...] | list[th.optim.Optimizer] = ()

    def _optimize(self, name: str, optimizer: th.optim.Optimizer, loss: th.Tensor) -> None:
        """
        One gradient step on ``loss``, refused when the loss is not finite, so that the parameters stay as they
        were (the last finite model) and the error names the loss and the gradient step.

        With deferred checks (:meth:`_use_deferred_checks`) the refusal happens on the device instead: a non-finite
        loss trips a flag that the fused optimizers read as ``found_inf`` (as they do for a gradient scaler), so this
        and every later step skip their update without the host waiting for the device; the error is raised when
        the recorded losses are next read (:meth:`_flush_losses`).

        :param name: the loss's name in errors (its logger key)
        :param optimizer: the optimizer of the parameters the loss trains
        :param loss: a 0-d tensor
        """
        self._optimize_jointly([(name, optimizer, loss)])

    def _optimize_jointly(self, updates: Sequence[tuple[str, th.optim.Optimizer, th.Tensor]]) -> None:
        """
        :meth:`_optimize` on each ``(name, optimizer, loss)`` in turn, with one backward pass and one optimizer call
        for all of them: the same updates with less per-call overhead. Only for losses that train disjoint
        parameters and that were all computed before any of their updates, with no loss reading parameters that an
        earlier update of the list changes. A non-finite loss is refused as :meth:`_optimize` would refuse it: the
        updates before it in the list are applied, it and the ones after it are not.

        :param updates: (name in errors, optimizer of the parameters the loss trains, 0-d loss), in the order of
            the updates they stand for
        """
        if self._guard is None:
            for i, (name, _, loss) in enumerate(updates):
                if not th.isfinite(loss):
                    self._optimize_jointly(updates[:i])  # what one _optimize after another would have applied
                    raise FloatingPointError(
                        f"{type(self).__name__}: {name} became non-finite ({loss.item()}) at gradient step "
                        f"{self._n_updates + 1}; training stopped before applying it. Lower the learning rate or check "
                        "the dataset's scale."
                    )
        if not updates:
            return
        optimizers = [optimizer for _, optimizer, _ in updates]
        zero_grads(optimizers)
        th.autograd.backward([loss for _, _, loss in updates])
        if self._guard is None:
            step_optimizers(optimizers)
            return
        for _, optimizer, loss in updates:
            # Sticky: once one loss of a chunk is non-finite, nothing after it is applied, so the model stays at
            # the state the immediate check would have stopped at.
            th.maximum(self._guard, (~th.isfinite(loss)).to(self._guard.dtype), out=self._guard)
            # torch's fused optimizers read found_inf (a gradient scaler's flag), which Optimizer does not declare.
            optimizer.found_inf = self._guard  # type: ignore[attr-defined]
            optimizer.step()

    def _polyak(self, online: nn.Module, target: nn.Module, tau: float) -> None:
        """
        The soft target update θ' ← τ θ + (1 - τ) θ' (SB3's ``polyak_update``, as one in-place lerp over all the
        tensors: θ' + τ (θ - θ')), and the online network's batch-normalisation statistics copied into the target's
        (as SB3's DQN and TD3 do at every target update: they are running averages already, not weights to follow
        slowly). Held still while the deferred non-finite flag is tripped, since the networks it follows are then
        held still too.

        :param online: the trained network
        :param target: its target copy
        :param tau: the update rate τ
        """
        params: list[th.Tensor] = list(online.parameters())
        targets: list[th.Tensor] = list(target.parameters())
        stats, target_stats = running_statistics(online), running_statistics(target)
        with th.no_grad():
            if self._guard is None:
                th._foreach_lerp_(targets, params, tau)
                if stats:
                    th._foreach_copy_(target_stats, stats)
                return
            held = 1.0 - self._guard
            for weight, sources, copies in ((tau * held, params, targets), (held, stats, target_stats)):
                for source, copy in zip(sources, copies, strict=True):
                    copy.lerp_(source, weight)

    def _use_deferred_checks(self, optimizers: list[th.optim.Optimizer] | None) -> None:
        """
        Check losses for finiteness on the device, and read them on the host only when the logger dumps or
        ``learn()`` ends, rather than once per loss and per ``train()`` call: on a GPU every host read waits for
        the device. Needs fused optimizers (the ones that honour ``found_inf``); the model stays the same as with
        immediate checks, which is what a CPU run uses by default.

        :param optimizers: every optimizer that ``_optimize`` steps (deferred checks), or None (immediate checks)
        """
        self._flush_losses()
        self._guard = None
        for optimizer in self._deferred_optimizers:
            optimizer.__dict__.pop("found_inf", None)
        self._deferred_optimizers = list(optimizers or [])
        if optimizers is None:
            return
        require_fused(optimizers, "deferred non-finite checks")
        self._guard = th.zeros((), device=self.device)

    def _record_loss_rows(self, names: list[str], values: th.Tensor) -> None:
        """
        Log the means of a ``train()`` call's losses under ``train/<name>`` once they are checked for finiteness; a
        non-finite value stops training with an error naming the loss and the step. With immediate checks that is
        one host transfer per call; deferred checks keep them on the device until :meth:`_flush_losses`.

        :param names: the losses' names
        :param values: (len(names), gradient steps of this call)
        """
        self._pending_losses.append((names, values.detach()))
        self._pending_steps += values.shape[1]
        if self._guard is None or self._pending_steps >= _MAX_PENDING_STEPS:
            self._flush_losses()

    def _flush_losses(self) -> None:
        """Read the recorded losses on the host: raise for the first non-finite one, log the means of the rest."""
        pending, self._pending_losses, self._pending_steps = self._pending_losses, [], 0
        if not pending:
            return
        names = pending[0][0]
        values = th.cat([values for _, values in pending], dim=1).cpu().numpy()
        finite = np.isfinite(values)
        if not finite.all():
            if self._guard is not None:
                self._guard.zero_()  # a later learn() starts again from the last finite model
            bad = np.argwhere(~finite)  # (loss, step) pairs, loss-major: the earliest step, first loss of that step
            row, col = bad[np.argmin(bad[:, 1])]
            step = self._n_updates - values.shape[1] + int(col) + 1
            raise FloatingPointError(
                f"{type(self).__name__}: {names[row]} became non-finite ({values[row, col]}) at gradient step {step}; "
                "training stopped. Lower the learning rate or check the dataset's scale."
            )
        for name, row_values in zip(names, values, strict=True):
            self.logger.record_mean(f"train/{name}", float(row_values.mean()))
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
