"""BCQPolicy's construction: every network built from the policy's settings, the bounds of Eq. 9's pieces."""

from __future__ import annotations

import re

import gymnasium as gym
import pytest
import torch as th
from torch import nn

from sb3_bcq.bcq import BCQPolicy
from sb3_bcq.bcq.policies import Perturbation

HOPPER = gym.make("Hopper-v5")


def make_policy(**kwargs) -> BCQPolicy:
    return BCQPolicy(HOPPER.observation_space, HOPPER.action_space, lambda _: 1e-3, **kwargs)


def activations(network: nn.Module) -> set[type[nn.Module]]:
    return {type(m) for m in network.modules() if isinstance(m, nn.ReLU | nn.Tanh)}


def layer_sizes(network: nn.Module) -> list[int]:
    return [m.out_features for m in network.modules() if isinstance(m, nn.Linear)]


def test_the_default_policy_is_algorithm_1():
    policy = make_policy()
    assert policy.variant == "value" and policy.value is not None and policy.critic_target is None
    assert policy.latent_dim == 2 * 3 and policy.phi == 0.05 and policy.n_action_samples == 100


@pytest.mark.parametrize("variant", ["value", "clipped_double_q"])
def test_every_network_is_built_from_the_policy_settings(variant):
    policy = make_policy(
        variant=variant,
        net_arch=[16, 16],
        vae_net_arch=[24, 24],
        activation_fn=nn.Tanh,
        phi=0.2,
        latent_clip=0.3,
        log_std_bounds=(-3.0, 10.0),
        optimizer_class=th.optim.RMSprop,
    )
    networks = {"vae": policy.vae, "actor": policy.actor, "critic": policy.critic}
    targets = (
        {"value": policy.value, "value_target": policy.value_target}
        if variant == "value"
        else {"actor_target": policy.actor_target, "critic_target": policy.critic_target}
    )
    for name, network in {**networks, **targets}.items():
        assert activations(network) == {nn.Tanh}, name  # hidden layers and the tanh outputs, no default ReLU
    for actor in (policy.actor, policy.actor_target):
        if actor is not None:
            assert actor.phi == 0.2 and layer_sizes(actor.net) == [16, 16, 3]
    assert policy.vae.latent_clip == 0.3 and policy.vae.log_std_bounds == (-3.0, 10.0)
    assert layer_sizes(policy.vae.encoder) == [24, 24]
    trained = ["vae", "actor", "critic"] + (["value"] if variant == "value" else [])
    assert all(isinstance(getattr(policy, name).optimizer, th.optim.RMSprop) for name in trained)


@pytest.mark.parametrize(
    ("variant", "net_arch", "vae_hidden"),
    [
        ("value", None, [400, 300]),  # Appendix D: 400-300 everywhere
        ("value", [16, 16], [16, 16]),  # the networks' layers, the VAE's included
        ("clipped_double_q", None, [750, 750]),  # the author's later code
        ("clipped_double_q", [16, 16], [750, 750]),
    ],
)
def test_the_vae_layers_follow_the_variant_unless_given(variant, net_arch, vae_hidden):
    policy = make_policy(variant=variant, net_arch=net_arch)
    assert policy.vae_net_arch == vae_hidden and layer_sizes(policy.vae.encoder) == vae_hidden


def test_the_fixed_latents_are_prior_draws_clipped_to_the_latent_clip():
    latents = make_policy(latent_clip=0.3).fixed_latents
    assert latents.shape == (100, 6)
    assert latents.min() == -0.3 and latents.max() == 0.3  # 600 N(0, 1) draws reach past both ends
    assert ((latents > -0.3) & (latents < 0.3)).float().mean() > 0.1


class Constant(nn.Module):
    def __init__(self, value: th.Tensor) -> None:
        super().__init__()
        self.value = value

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.value.expand(x.shape[0], -1)


def test_the_perturbed_action_is_a_plus_phi_xi_clipped_to_the_action_bounds():
    actor = Perturbation(features_dim=2, action_dim=2, net_arch=[8], activation_fn=nn.ReLU, phi=0.5)
    actor.net = Constant(th.tensor([[1.0, -1.0]]))  # ξ at its bounds
    actions = th.tensor([[0.9, -0.9], [-0.9, 0.9]])
    perturbed = actor(th.zeros(2, 2), actions)
    assert th.allclose(perturbed, th.tensor([[1.0, -1.0], [-0.4, 0.4]]))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"phi": -0.1}, "phi must be non-negative, got -0.1"),
        ({"latent_clip": -1.0}, "latent_clip must be non-negative, got -1.0"),
        ({"vae_weight_decay": -1e-3}, "vae_weight_decay must be non-negative, got -0.001"),
        ({"latent_dim": 0}, "latent_dim and n_action_samples must be positive, got 0, 100"),
        ({"n_action_samples": 0}, "latent_dim and n_action_samples must be positive, got 6, 0"),
        ({"variant": "td3"}, "variant must be one of ('value', 'clipped_double_q'), got 'td3'"),
    ],
)
def test_bad_policy_settings_are_refused_by_name(kwargs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        make_policy(**kwargs)


def test_one_latent_dimension_and_one_candidate_are_enough():
    policy = make_policy(latent_dim=1, n_action_samples=1)
    assert policy.fixed_latents.shape == (1, 1)
    action = policy.select_action(th.zeros(2, *HOPPER.observation_space.shape))
    assert action.shape == (2, 3)


def test_three_hidden_layers_of_different_sizes():
    """The encoder's heads read its last hidden layer, whatever the depth (400-300 alone hides an index slip)."""
    policy = make_policy(net_arch=[16, 24, 32], vae_net_arch=[8, 12, 20])
    assert layer_sizes(policy.vae.encoder) == [8, 12, 20] and layer_sizes(policy.actor.net) == [16, 24, 32, 3]
    obs, actions = th.zeros(5, *HOPPER.observation_space.shape), th.zeros(5, 3)
    decoded, mean, log_std = policy.vae(obs, actions)
    assert decoded.shape == (5, 3) and mean.shape == log_std.shape == (5, 6)
    assert policy.select_action(obs).shape == (5, 3)
