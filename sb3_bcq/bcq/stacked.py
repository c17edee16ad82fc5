"""K independent BCQ models trained in lockstep as one computation (issue 14's "K seeds as one computation").

The experiments train 2-5 seeds of one configuration on datasets of one shape. :class:`StackedBCQ` stacks the K
models' networks (``torch.func.stack_module_state``: every parameter becomes one (K, ...) tensor) and runs each
update of Algorithm 1 once for all of them: BCQ's own loss methods, called through ``torch.func.functional_call``
under ``torch.vmap``, so that every matrix product becomes one batched product over the K models. Nothing is shared
between the models but the computation:

- each model samples its own dataset with its own sampler generator, exactly the mini-batches it draws alone;
- each model's latent noise comes from its own VAE's ``generator`` (torch's global one when None), drawn before the
  iteration in the order and shapes its losses draw it, and passed into the vmapped losses as inputs;
- each network's Adam runs on the stacked tensors: Adam is elementwise, so one Adam over a (K, ...) tensor is K
  independent Adams (their step counters are equal, since the models step together);
- the target networks follow their own online networks, elementwise too.

When ``learn`` returns (or stops on an error), the stacked parameters and Adam states are written back into the K
models, which are then ordinary BCQ models: each saves to a ``.zip`` that cannot be told from one trained alone
(``tests/test_stacked.py`` checks parameters, targets and Adam states against K separate runs).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch as th
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from torch import nn
from torch.func import functional_call, stack_module_state

from sb3_bcq.bcq.bcq import BCQ
from sb3_bcq.common.optim import step_optimizers, zero_grads
from sb3_bcq.common.threads import rebalance_threads, training_threads
from sb3_bcq.common.utils import flush_denormal

# What must be equal for K models to be one computation: the algorithm's settings that enter its losses.
_SHARED_SETTINGS = (
    "variant",
    "batch_size",
    "gamma",
    "tau",
    "n_value_samples",
    "kl_weight",
    "vae_reconstruction",
    "vae_action_units",
    "value_states",
    "min_q_weight",
    "device",
)
# The tensors of a mini-batch (ReplayBufferSamples' other field, discounts, is None for BCQ).
_FIELDS = ("observations", "actions", "next_observations", "dones", "rewards")


class _Losses(nn.Module):
    """
    One BCQ model's loss methods as a module whose parameters are its policy's, so that ``functional_call`` can run
    them with any of the K models' parameters in place of the template's, and with pre-drawn latent noise in place of
    the VAE's own draws (randomness cannot be drawn per model inside ``vmap``).

    :param algorithm: the template: its settings and methods serve every model
    """

    def __init__(self, algorithm: BCQ) -> None:
        super().__init__()
        self.policy = algorithm.policy
        self.algorithm = algorithm

    def forward(self, name: str, noise: list[th.Tensor], *args: Any) -> Any:
        """
        :param name: the BCQ method to call (``"vae_loss"``, ``"critic_loss"``, ...)
        :param noise: the latent draws the method makes, in order, each (rows, latent_dim)
        :param args: its arguments
        :return: what it returns
        """
        draws = list(noise)
        vae = self.policy.vae

        def pre_drawn(batch: int, device: th.device) -> th.Tensor:
            del device
            if not draws or draws[0].shape[0] != batch:
                raise RuntimeError(f"StackedBCQ: {name} drew noise it was not given (rows={batch}): update the plan")
            return draws.pop(0)

        # An instance attribute that hides the method for this call (mypy refuses assigning to a method).
        vae.noise = pre_drawn  # type: ignore[method-assign]
        try:
            result = getattr(self.algorithm, name)(*args)
        finally:
            del vae.noise
        if draws:
            raise RuntimeError(f"StackedBCQ: {name} drew less noise than planned: update the plan")
        return result


class StackedBCQ:
    """
    Train K BCQ models of one configuration in lockstep, their networks stacked, as one computation; each model
    keeps its own dataset, mini-batches, latent noise and Adam state, and is written back as an ordinary BCQ model.

    ``StackedBCQ(models).learn(n)`` is ``for model in models: model.learn(n)`` computed together: the same
    parameters, targets and optimizer states (up to the rounding of batched matrix products), the same logger
    records, the same ``num_timesteps`` and ``_n_updates``. Callbacks are not taken: call ``learn`` in chunks and
    evaluate the models between them (they hold their current weights whenever ``learn`` has returned).

    :param models: K >= 1 distinct BCQ models with the same settings (variant, batch size, γ, τ, n, VAE weights,
        networks, optimizer settings, learning-rate schedule, device), each with a dataset of the same shapes, and
        Adam states of the same step count (all fresh, or all trained equally long); ``cuda_graph`` off
    """

    def __init__(self, models: Sequence[BCQ]) -> None:
        self.models = list(models)
        _check_stackable(self.models)
        self.template = self.models[0]
        self._losses = _Losses(self.template)
        policy = self.template.policy
        self._groups = list(self.template._optimizer_names)  # "vae", "critic", "actor" (, "value")
        # Each network's parameter names in the policy, in the order of its optimizer's parameters.
        self._group_names = {
            group: [f"{group}.{name}" for name, _ in getattr(policy, group).named_parameters()]
            for group in self._groups
        }

    # --- Stacking and writing back ----------------------------------------------------------------------------------

    def _stack(self) -> None:
        """Stack the models' current parameters, buffers and Adam states."""
        params, buffers = stack_module_state([model.policy for model in self.models])
        trained = {name for names in self._group_names.values() for name in names}
        self._params = {name: value.detach().requires_grad_(name in trained) for name, value in params.items()}
        self._buffers = {name: value.detach() for name, value in buffers.items()}
        self._optimizers = {}
        for group in self._groups:
            own = [getattr(model, group).optimizer for model in self.models]
            leaves = [self._params[name] for name in self._group_names[group]]
            stacked = type(own[0])(leaves, **own[0].defaults)
            stacked.param_groups[0]["lr"] = own[0].param_groups[0]["lr"]
            states = [[opt.state.get(p, {}) for p in opt.param_groups[0]["params"]] for opt in own]
            for i, leaf in enumerate(leaves):
                per_model = [state[i] for state in states]
                if per_model[0]:
                    stacked.state[leaf] = {
                        key: value.clone() if key == "step" else th.stack([s[key] for s in per_model])
                        for key, value in per_model[0].items()
                    }
            self._optimizers[group] = stacked

    def _write_back(self) -> None:
        """Copy the stacked parameters, buffers and Adam states into the K models."""
        with th.no_grad():
            for k, model in enumerate(self.models):
                for name, param in model.policy.named_parameters():
                    param.copy_(self._params[name][k])
                for name, buffer in model.policy.named_buffers():
                    buffer.copy_(self._buffers[name][k])
                for group in self._groups:
                    own, stacked = getattr(model, group).optimizer, self._optimizers[group]
                    for param, name in zip(own.param_groups[0]["params"], self._group_names[group], strict=True):
                        state = stacked.state.get(self._params[name])
                        if state:
                            own.state[param] = {
                                key: value.clone() if key == "step" else value[k].clone()
                                for key, value in state.items()
                            }

    # --- One iteration ------------------------------------------------------------------------------------------------

    def _call(self, name: str, trained: str | None, noise: list[th.Tensor], *args: Any) -> Any:
        """
        BCQ's method ``name`` for every model at once (vmapped over the stacked parameters), with only ``trained``'s
        parameters differentiable: the other networks enter detached, as constants of this update (Eq. 10's critic).
        """
        live = set(self._group_names[trained]) if trained else set()
        params = {f"policy.{n}": (v if n in live else v.detach()) for n, v in self._params.items()}
        buffers = {f"policy.{n}": v for n, v in self._buffers.items()}

        # vmap maps tensors only: a mini-batch travels as a dict of its tensor fields (discounts is None here).
        args = tuple({f: getattr(a, f) for f in _FIELDS} if isinstance(a, ReplayBufferSamples) else a for a in args)

        def one_model(params: dict, buffers: dict, noise: list[th.Tensor], *args: Any) -> Any:
            args = tuple(ReplayBufferSamples(**a) if isinstance(a, dict) else a for a in args)
            return functional_call(self._losses, (params, buffers), (name, noise, *args))

        return th.vmap(one_model)(params, buffers, noise, *args)

    def _draw_noise(self, plan: list[int]) -> list[th.Tensor]:
        """Each model's latent draws for one iteration, in the order its losses make them: (K, rows, latent_dim)."""
        per_model = [[model.vae.noise(rows, model.device) for rows in plan] for model in self.models]
        return [th.stack([draws[i] for draws in per_model]) for i in range(len(plan))]

    def _sample(self) -> ReplayBufferSamples:
        """Each model's own mini-batch, stacked: (K, N, ...)."""
        batches = [dataset.sample(self.template.batch_size) for dataset in self._datasets]
        return ReplayBufferSamples(**{name: th.stack([getattr(b, name) for b in batches]) for name in _FIELDS})

    def _apply(self, updates: list[tuple[str, str, th.Tensor]]) -> None:
        """
        Refuse non-finite losses, then one backward pass and one optimizer call for ``updates`` (loss name, network,
        (K,) losses), as :meth:`~sb3_bcq.common.offline.OfflineAlgorithm._optimize_jointly` does for one model.
        """
        for name, _, losses in updates:
            finite = th.isfinite(losses)
            if not finite.all():
                k = int((~finite).nonzero()[0, 0])
                raise FloatingPointError(
                    f"StackedBCQ: {name} of model {k} became non-finite ({losses[k].item()}) at gradient step "
                    f"{self.models[k]._n_updates + 1}; training stopped before applying it (every model keeps the "
                    "updates before it)"
                )
        optimizers = [self._optimizers[group] for _, group, _ in updates]
        leaves = [self._params[name] for _, group, _ in updates for name in self._group_names[group]]
        zero_grads(optimizers)
        # Each model's loss reads only its own slice of the stacked leaves: the sum's gradient is each one's own.
        th.autograd.backward([losses.sum() for _, _, losses in updates], inputs=leaves)
        step_optimizers(optimizers)

    def _iteration(self) -> dict[str, th.Tensor]:
        """
        One iteration of Algorithm 1 for the K models, in :meth:`BCQ._train_step`'s order of updates.

        :return: the K models' losses by logger name, each (K,), as :meth:`BCQ._train_step` names them
        """
        bcq = self.template
        data = self._sample()
        rows, candidates = bcq.batch_size, bcq.batch_size * bcq.n_value_samples
        if bcq.variant == "value":
            vae_noise, actor_noise, value_noise = self._draw_noise([rows, rows, candidates])
            vae_loss, reconstruction, kl = self._call("vae_loss", "vae", [vae_noise], data.observations, data.actions)
            critic_loss, q = self._call("critic_loss", "critic", [], data)
            self._apply([("vae_loss", "vae", vae_loss), ("critic_loss", "critic", critic_loss)])
        else:
            vae_noise, target_noise, actor_noise = self._draw_noise([rows, candidates, rows])
            vae_loss, reconstruction, kl = self._call("vae_loss", "vae", [vae_noise], data.observations, data.actions)
            self._apply([("vae_loss", "vae", vae_loss)])
            critic_loss, q = self._call("critic_loss", "critic", [target_noise], data)
            self._apply([("critic_loss", "critic", critic_loss)])
        actor_loss = self._call("perturbation_loss", "actor", [actor_noise], data.observations)
        self._apply([("actor_loss", "actor", actor_loss)])
        losses = {
            "vae_loss": vae_loss,
            "reconstruction_loss": reconstruction,
            "kl_loss": kl,
            "critic_loss": critic_loss,
            "q_mean": q.mean(dim=(1, 2)),
            "actor_loss": actor_loss,
        }
        if bcq.variant == "value":
            states = data.observations if bcq.value_states == "current" else data.next_observations
            losses["value_loss"] = self._call("value_loss", "value", [value_noise], states)
            self._apply([("value_loss", "value", losses["value_loss"])])
        with th.no_grad():
            # BCQ's own target update, on the stacked tensors: the lerp is elementwise.
            params = {f"policy.{n}": v for n, v in self._params.items()}
            functional_call(self._losses, params, ("update_target", []))
        return losses

    # --- Training -----------------------------------------------------------------------------------------------------

    def learn(
        self,
        total_timesteps: int,
        log_interval: int = 1000,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
    ) -> StackedBCQ:
        """
        Train every model for ``total_timesteps`` gradient steps, as ``model.learn`` would (its logger, its
        ``num_timesteps``, its learning-rate schedule, subnormals flushed), then write the models back.

        :param total_timesteps: gradient steps, for each model
        :param log_interval: dump each model's logger every this many gradient steps (0: never)
        :param tb_log_name: name of the tensorboard run (None: ``"BCQ"``)
        :param reset_num_timesteps: start counting from zero (False: continue each model's count)
        :return: self; the trained models are ``self.models``
        """
        if total_timesteps < 0:
            raise ValueError(f"total_timesteps must be non-negative, got {total_timesteps}")
        totals = []
        for model in self.models:
            if model.replay_buffer is None:
                raise ValueError("StackedBCQ: every model needs a dataset (replay_buffer=...) to learn from")
            model._check_data(model.batch_size)
            total, _ = model._setup_learn(total_timesteps, None, reset_num_timesteps, tb_log_name or "BCQ")
            totals.append(total)
            model.policy.set_training_mode(True)
        self._datasets = [model._training_data(model.batch_size) for model in self.models]
        self._stack()
        try:
            with training_threads(self.template.num_threads), flush_denormal(self.template.flush_denormal):
                for _ in range(total_timesteps):
                    rebalance_threads()
                    for model in self.models:
                        model._update_learning_rate(model._optimizers)
                    for group, optimizer in self._optimizers.items():
                        optimizer.param_groups[0]["lr"] = getattr(self.template, group).optimizer.param_groups[0]["lr"]
                    step = self._iteration()
                    names, losses = list(step), th.stack(list(step.values()), dim=1).detach()
                    for k, (model, total) in enumerate(zip(self.models, totals, strict=True)):
                        model._n_updates += 1
                        model._record_loss_rows(names, losses[k].unsqueeze(1))
                        model.num_timesteps += 1
                        model._update_current_progress_remaining(model.num_timesteps, total)
                        if log_interval > 0 and model.num_timesteps % log_interval == 0:
                            model.dump_logs()
        finally:
            self._write_back()
            del self._params, self._buffers, self._optimizers, self._datasets
        for model in self.models:
            model._dump_last_logs(log_interval)
            model._flush_losses()
        return self


def _check_stackable(models: list[BCQ]) -> None:
    """Raise, naming the difference, unless the models can be trained as one computation."""
    if not models:
        raise ValueError("StackedBCQ needs at least one model")
    if any(not isinstance(model, BCQ) for model in models):
        raise TypeError(f"StackedBCQ stacks BCQ models, got {[type(model).__name__ for model in models]}")
    if len({id(model) for model in models}) < len(models):
        raise ValueError("StackedBCQ: a model appears twice; each of the K models must be its own")
    first = models[0]
    for k, model in enumerate(models[1:], start=1):
        for setting in _SHARED_SETTINGS:
            if getattr(model, setting) != getattr(first, setting):
                raise ValueError(
                    f"StackedBCQ: model {k} has {setting}={getattr(model, setting)!r}, model 0 "
                    f"{getattr(first, setting)!r}; stacked models share their settings"
                )
        ours, theirs = model.policy._get_constructor_parameters(), first.policy._get_constructor_parameters()
        for key in ours.keys() - {"lr_schedule"}:
            if ours[key] != theirs.get(key):
                raise ValueError(f"StackedBCQ: model {k}'s policy has {key}={ours[key]!r}, model 0 {theirs.get(key)!r}")
        if any(model.lr_schedule(p) != first.lr_schedule(p) for p in (1.0, 0.5, 0.0)):
            raise ValueError(f"StackedBCQ: model {k}'s learning-rate schedule differs from model 0's")
    for model in models:
        if model.cuda_graph:
            raise ValueError("StackedBCQ: cuda_graph=True is not supported; build the models without it")
        for name in model._optimizer_names:
            optimizer = getattr(model, name).optimizer
            if type(optimizer) not in (th.optim.Adam, th.optim.AdamW) or len(optimizer.param_groups) != 1:
                raise ValueError(
                    f"StackedBCQ needs one Adam (or AdamW) parameter group per network (elementwise, so that one "
                    f"optimizer over stacked tensors is K of them), got {type(optimizer).__name__} for {name}"
                )
            defaults = {key: value for key, value in optimizer.defaults.items() if key != "lr"}
            reference = getattr(first, name).optimizer.defaults
            if type(optimizer) is not type(getattr(first, name).optimizer) or any(
                reference.get(key) != value for key, value in defaults.items()
            ):
                raise ValueError(f"StackedBCQ: the {name} optimizers' settings differ between the models")
            steps, first_steps = _step_counts(optimizer), _step_counts(getattr(first, name).optimizer)
            if steps != first_steps or len(steps) > 1:
                raise ValueError(
                    "StackedBCQ: the models' Adam states must have one step count, the same for all (all fresh, or "
                    f"all trained equally long); the {name} optimizers have {sorted(steps)} and {sorted(first_steps)}"
                )


def _step_counts(optimizer: th.optim.Optimizer) -> set[float]:
    """The step counts of an optimizer's parameters (0 for one without state yet)."""
    params = optimizer.param_groups[0]["params"]
    return {float(optimizer.state[p]["step"]) if optimizer.state.get(p) else 0.0 for p in params}
