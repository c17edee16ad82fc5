"""Algorithm 1's whole iteration as one compiled graph (``BCQ(compile_step=True)``, issue 32's first lever).

The eager step runs each loss, backward pass and optimizer call separately, and ``torch.compile`` cannot take it
as it is: its finiteness checks and optimizer calls break the graph, and the pieces do not backward. Here the same
iteration is one pure function of the networks' parameters and Adam's state: ``torch.func.grad`` for the three
gradient computations (the VAE's and critic's together, as the eager step applies them), Adam written out as
torch's, the value target's Polyak step; ``torch.compile(fullgraph=True)`` then captures forward passes, backward
passes and optimizer steps as one graph, and Inductor fuses the elementwise work between the products. It writes
the new values into the networks' own parameters and the optimizers' own state, so that ``predict``, ``save`` and
an eager step afterwards see them.

What it keeps from the eager step (``tests/test_compiled_step.py`` compares the two): the order of the updates
(each loss reads the networks its predecessors updated), the three draws of the VAE's noise from its generator in
the eager order (drawn outside the graph), and the refusal of a non-finite loss: the updates before it are applied,
it and those after it are not, and the error names it. Rounding differs: the eager and compiled steps agree to
about 1e-6 per iteration, and Adam amplifies such differences where gradients are near its eps
(docs/benchmarks.md).

Supported: the ``"value"`` variant with flat Box observations and SB3's flattening extractor, Adam optimizers.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, cast

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn
from torch.func import functional_call, grad

from sb3_bcq.common.buffers import TensorDataset

Params = dict[str, th.Tensor]
# The trained networks in the order of their updates, and the losses in the eager step's order (its logger keys).
NETWORKS = ("vae", "critic", "actor", "value")
LOSS_NAMES = ("vae_loss", "reconstruction_loss", "kl_loss", "critic_loss", "q_mean", "actor_loss", "value_loss")


def check_compilable(model: Any) -> None:
    """
    Refuse, naming the reason, a configuration the compiled step does not implement.

    :param model: a :class:`~sb3_bcq.bcq.bcq.BCQ` (typed loosely: this module is imported by it)
    """
    if model.variant != "value":
        # Written and measured (docs/benchmarks.md): 0.94x and 0.96x the eager step at 1 and 2 threads, so not kept.
        raise ValueError(
            f"compile_step=True supports variant='value' only, got {model.variant!r}: the later variant's compiled "
            "step measured no faster than its eager one"
        )
    space = model.observation_space
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"compile_step=True needs a flat Box observation space, got {space}")
    for name in NETWORKS:
        network = getattr(model, name)
        if not isinstance(network.features_extractor, FlattenExtractor):
            extractor = type(network.features_extractor).__name__
            raise ValueError(f"compile_step=True needs SB3's FlattenExtractor, the {name} has {extractor}")
        optimizer = network.optimizer
        group = optimizer.param_groups[0]
        if type(optimizer) is not th.optim.Adam or len(optimizer.param_groups) != 1:
            raise ValueError(
                f"compile_step=True needs one Adam parameter group per network, the {name} has {optimizer}"
            )
        if group["amsgrad"] or group["maximize"] or group.get("decoupled_weight_decay"):
            raise ValueError("compile_step=True implements Adam without amsgrad, maximize or decoupled weight decay")


def _sub(params: Params, prefix: str) -> Params:
    """A submodule's parameters, named as the submodule names them."""
    return {name[len(prefix) + 1 :]: p for name, p in params.items() if name.startswith(prefix + ".")}


def _linear(x: th.Tensor, weight: th.Tensor, bias: th.Tensor | None) -> th.Tensor:
    """
    ``nn.Linear`` as a product and a separate bias add. On the CPU ``addmm`` first copies the broadcast bias into its
    output, a copy as large as the output (35 of them, 9% of the step: docs/benchmarks.md); as a separate add it joins
    the activation's fused kernel. The product goes through a view because Inductor fuses ``mm`` followed by an add
    back into ``addmm``.
    """
    product = (x.unsqueeze(0) @ weight.t()).squeeze(0)
    return product if bias is None else product + bias


def _forward(module: nn.Module, params: Params, x: th.Tensor) -> th.Tensor:
    """``module(x)`` with ``params`` as its parameters, each ``nn.Linear`` (also inside an ``nn.Sequential``) as
    :func:`_linear`."""
    if isinstance(module, nn.Linear):
        return _linear(x, params["weight"], params.get("bias"))
    if isinstance(module, nn.Sequential):
        for index, child in enumerate(module):
            x = _forward(child, _sub(params, str(index)), x)
        return x
    return functional_call(module, params, (x,))


class CompiledStep:
    """
    Runs one iteration of Algorithm 1 on a fresh mini-batch as one compiled graph; returns its losses as the eager
    :meth:`~sb3_bcq.common.offline.OfflineAlgorithm._stacked_step` does.

    :param model: the :class:`~sb3_bcq.bcq.bcq.BCQ` whose networks and optimizers it trains (checked by
        :func:`check_compilable`)
    """

    def __init__(self, model: Any) -> None:
        check_compilable(model)
        self.model = model
        self.vae, self.actor, self.critic, self.value = model.vae, model.actor, model.critic, model.value
        self.phi = model.actor.phi
        # On the CPU the wrapper that calls the graph's hundred-odd kernels is generated as C++, not Python: 5% of the
        # step (docs/benchmarks.md). Not measured on a GPU, so left at Inductor's default there.
        options: dict[str, str | int | bool | Callable[..., Any]] | None = None
        if model.device.type == "cpu":
            options = {"cpp_wrapper": True}
        self._graph = th.compile(self._iteration, fullgraph=True, dynamic=False, options=options)

    def runner(self, dataset: TensorDataset, batch_size: int) -> Callable[[], th.Tensor]:
        """The step on ``dataset``'s mini-batches of ``batch_size``: what ``train()`` calls once per iteration."""
        model = self.model
        model._loss_names = list(LOSS_NAMES)
        # Detached aliases share the parameters' storage: the graph's in-place writes are the networks' new values.
        params = {name: {k: p.detach() for k, p in getattr(model, name).named_parameters()} for name in NETWORKS}
        target = {k: p.detach() for k, p in model.value_target.named_parameters()}
        adam = {name: self._adam_state(getattr(model, name)) for name in NETWORKS}
        hyper = {name: self._adam_settings(getattr(model, name).optimizer) for name in NETWORKS}
        n, device = model.n_value_samples, model.device

        def step() -> th.Tensor:
            data = model._sample_batch(dataset, batch_size)
            # The eager step's draws, in its order: reparametrisation, Eq. 10's candidates, Eq. 11's candidates.
            noise = [self.vae.noise(size, device) for size in (batch_size, batch_size, batch_size * n)]
            value_obs = data.observations if model.value_states == "current" else data.next_observations
            batch = (data.observations, data.actions, data.rewards, data.next_observations, data.dones, value_obs)
            losses, applied = self._graph(params, target, adam, hyper, *batch, *noise)
            if not bool(applied):
                self._refuse(losses)
            return losses

        return step

    def _refuse(self, losses: th.Tensor) -> None:
        """The eager step's error for the first non-finite loss of the update order."""
        for name in ("vae_loss", "critic_loss", "actor_loss", "value_loss"):
            loss = losses[LOSS_NAMES.index(name)]
            if not th.isfinite(loss):
                raise FloatingPointError(
                    f"{type(self.model).__name__}: {name} became non-finite ({loss.item()}) at gradient step "
                    f"{self.model._n_updates + 1}; training stopped before applying it. Lower the learning rate or "
                    "check the dataset's scale."
                )

    @staticmethod
    def _adam_state(network: th.nn.Module) -> dict[str, dict[str, th.Tensor]]:
        """The optimizer's step, first and second moments of each parameter, made as torch's Adam makes them."""
        optimizer = cast(th.optim.Optimizer, network.optimizer)  # set by BCQPolicy._build
        state: dict[str, dict[str, th.Tensor]] = {"step": {}, "exp_avg": {}, "exp_avg_sq": {}}
        for name, p in network.named_parameters():
            slot = optimizer.state[p]
            if not slot:
                slot["step"] = th.zeros((), dtype=th.float32, device=p.device)
                slot["exp_avg"] = th.zeros_like(p, memory_format=th.preserve_format)
                slot["exp_avg_sq"] = th.zeros_like(p, memory_format=th.preserve_format)
            for key in state:
                state[key][name] = slot[key]
        return state

    def _adam_settings(self, optimizer: th.optim.Optimizer) -> dict[str, Any]:
        """Adam's settings; the learning rate as a tensor, so that a schedule changes it without a recompilation."""
        group = optimizer.param_groups[0]
        lr = th.tensor(float(group["lr"]), device=self.model.device)
        return {"lr": lr, "betas": tuple(group["betas"]), "eps": group["eps"], "wd": group["weight_decay"]}

    # --- the networks and losses, as functions of their parameters ------------------------------------------------

    def _decode(self, p: Params, obs: th.Tensor, latent: th.Tensor) -> th.Tensor:
        return _forward(self.vae.decoder, _sub(p, "decoder"), th.cat([obs, latent], dim=1))

    def _q(self, p: Params, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return _forward(self.critic.qf0, _sub(p, "qf0"), th.cat([obs, actions], dim=1))

    def _perturb(self, p: Params, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        xi = _forward(self.actor.net, _sub(p, "net"), th.cat([obs, actions], dim=1))
        return (actions + self.phi * xi).clamp(-1.0, 1.0)

    def _v(self, p: Params, obs: th.Tensor) -> th.Tensor:
        return _forward(self.value.net, _sub(p, "net"), obs)

    def _prior(self, noise: th.Tensor) -> th.Tensor:
        return noise.clamp(-self.vae.latent_clip, self.vae.latent_clip)

    def _vae_and_critic_losses(self, vae_p, critic_p, target_p, obs, actions, rewards, next_obs, dones, noise):
        """Eq. 13-16 (BCQ.vae_loss) and Eq. 12 (BCQ.critic_loss), summed: they train disjoint parameters."""
        model = self.model
        hidden = _forward(self.vae.encoder, _sub(vae_p, "encoder"), th.cat([obs, actions], dim=1))
        mean = _forward(self.vae.mean, _sub(vae_p, "mean"), hidden)
        log_std = _forward(self.vae.log_std, _sub(vae_p, "log_std"), hidden).clamp(*self.vae.log_std_bounds)
        squared_error = (self._decode(vae_p, obs, mean + log_std.exp() * noise) - actions).pow(2)
        if model._reconstruction_weights is not None:
            squared_error = squared_error * model._reconstruction_weights
        per_sample = squared_error.mean(dim=1) if model.vae_reconstruction == "mean" else squared_error.sum(dim=1)
        reconstruction = per_sample.mean()
        kl = -0.5 * (1 + 2 * log_std - mean.pow(2) - (2 * log_std).exp()).sum(dim=1).mean()
        vae_loss = reconstruction + model.kl_weight * kl
        target = (rewards + (1.0 - dones) * model.gamma * self._v(target_p, next_obs)).detach()
        q = self._q(critic_p, obs, actions)
        critic_loss = (q - target).pow(2).mean()
        return vae_loss + critic_loss, (vae_loss, reconstruction, kl, critic_loss, q.mean())

    def _perturbation_loss(self, actor_p, vae_p, critic_p, obs, noise):
        """Eq. 10 (BCQ.perturbation_loss); only the perturbation model's parameters are differentiated."""
        sampled = self._decode(vae_p, obs, self._prior(noise)).detach()
        loss = -self._q(critic_p, obs, self._perturb(actor_p, obs, sampled)).mean()
        return loss, loss

    def _value_loss(self, value_p, vae_p, actor_p, critic_p, obs, noise):
        """Eq. 11 (BCQ.value_loss): the n candidates of every state in one batch."""
        n = self.model.n_value_samples
        states = obs.repeat_interleave(n, dim=0)
        candidates = self._perturb(actor_p, states, self._decode(vae_p, states, self._prior(noise)))
        target = self._q(critic_p, states, candidates).view(obs.shape[0], n).max(dim=1, keepdim=True).values
        loss = (self._v(value_p, obs) - target.detach()).pow(2).mean()
        return loss, loss

    # --- the iteration ------------------------------------------------------------------------------------------------

    @staticmethod
    def _adam(p: Params, g: Params, state: dict[str, Params], hyper: dict[str, Any], applied: th.Tensor) -> None:
        """torch's Adam step (its single-tensor form), written into ``p`` and ``state`` only where ``applied``."""
        (beta1, beta2), eps, lr, wd = hyper["betas"], hyper["eps"], hyper["lr"], hyper["wd"]
        for name, param in p.items():
            gradient = g[name] + wd * param if wd else g[name]
            step = state["step"][name] + 1
            exp_avg = state["exp_avg"][name].lerp(gradient, 1 - beta1)
            exp_avg_sq = state["exp_avg_sq"][name] * beta2 + (1 - beta2) * gradient * gradient
            denom = exp_avg_sq.sqrt() / (1 - beta2**step).sqrt() + eps
            new = param - (lr / (1 - beta1**step)) * exp_avg / denom
            for key, value in (("step", step), ("exp_avg", exp_avg), ("exp_avg_sq", exp_avg_sq)):
                state[key][name].copy_(th.where(applied, value, state[key][name]))
            param.copy_(th.where(applied, new, param))

    def _iteration(self, params, target, adam, hyper, obs, actions, rewards, next_obs, dones, value_obs, *noise):
        """One iteration in Algorithm 1's order; a non-finite loss stops the updates from it on (``applied``)."""
        noise_vae, noise_pi, noise_v = noise
        grads, (vae_loss, reconstruction, kl, critic_loss, q_mean) = grad(
            self._vae_and_critic_losses, argnums=(0, 1), has_aux=True
        )(params["vae"], params["critic"], target, obs, actions, rewards, next_obs, dones, noise_vae)
        with th.no_grad():
            applied = th.isfinite(vae_loss)
            self._adam(params["vae"], grads[0], adam["vae"], hyper["vae"], applied)
            applied = applied & th.isfinite(critic_loss)
            self._adam(params["critic"], grads[1], adam["critic"], hyper["critic"], applied)
        actor_grad, actor_loss = grad(self._perturbation_loss, has_aux=True)(
            params["actor"], params["vae"], params["critic"], obs, noise_pi
        )
        with th.no_grad():
            applied = applied & th.isfinite(actor_loss)
            self._adam(params["actor"], actor_grad, adam["actor"], hyper["actor"], applied)
        value_grad, value_loss = grad(self._value_loss, has_aux=True)(
            params["value"], params["vae"], params["actor"], params["critic"], value_obs, noise_v
        )
        with th.no_grad():
            applied = applied & th.isfinite(value_loss)
            self._adam(params["value"], value_grad, adam["value"], hyper["value"], applied)
            tau = self.model.tau
            for name, old in target.items():
                old.copy_(th.where(applied, old.lerp(params["value"][name], tau), old))
        losses = th.stack([vae_loss, reconstruction, kl, critic_loss, q_mean, actor_loss, value_loss]).detach()
        return losses, applied
