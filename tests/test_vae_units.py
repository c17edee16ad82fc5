"""The VAE's reconstruction error in the env's action units, as the author's code measures it (issue 31 item 6)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_bcq import BCQ, VAEBC
from sb3_bcq.common.vae import reconstruction_weights
from tests.conftest import fill_random_buffer


@pytest.fixture(scope="module")
def pendulum_data():
    return fill_random_buffer("Pendulum-v1", 200)


def test_weights_are_each_dimensions_squared_half_range():
    space = gym.spaces.Box(np.array([0.0, -1.0, -3.0]), np.array([2.0, 3.0, 3.0]))
    assert th.equal(reconstruction_weights(space, "env", th.device("cpu")), th.tensor([1.0, 4.0, 9.0]))
    assert reconstruction_weights(space, "scaled", th.device("cpu")) is None
    assert reconstruction_weights(gym.spaces.Box(-1.0, 1.0, (3,)), "env", th.device("cpu")) is None
    with pytest.raises(ValueError, match="action units must be one of"):
        reconstruction_weights(space, "metres", th.device("cpu"))


@pytest.mark.parametrize("algo", [BCQ, VAEBC])
def test_env_units_weigh_pendulums_reconstruction_four_times(pendulum_data, algo):
    """Pendulum's torque lies in [-2, 2]: the author's squared error is 4x the error in [-1, 1], the KL the same."""
    obs = th.as_tensor(pendulum_data.observations[:64, 0])
    actions = th.as_tensor(pendulum_data.actions[:64, 0])
    terms = {}
    for units in ("env", "scaled"):
        model = algo("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_data, vae_action_units=units, seed=0)
        assert model.vae_action_units == units
        th.manual_seed(1)
        terms[units] = [float(t) for t in model.vae_loss(obs, actions)]
    (env_loss, env_rec, env_kl), (scaled_loss, scaled_rec, scaled_kl) = terms["env"], terms["scaled"]
    assert env_rec == pytest.approx(4 * scaled_rec, rel=1e-5)
    assert env_kl == pytest.approx(scaled_kl, rel=1e-6)
    assert env_loss - scaled_loss == pytest.approx(3 * scaled_rec, rel=1e-5)


def test_env_units_are_the_default_and_saved(tmp_path, pendulum_data):
    model = BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_data, policy_kwargs={"net_arch": [16]})
    assert model.vae_action_units == "env"
    model = BCQ(
        "MlpPolicy",
        "Pendulum-v1",
        replay_buffer=pendulum_data,
        vae_action_units="scaled",
        policy_kwargs={"net_arch": [16]},
    )
    model.save(tmp_path / "model.zip")
    loaded = BCQ.load(tmp_path / "model.zip")
    assert loaded.vae_action_units == "scaled" and loaded._reconstruction_weights is None
    with pytest.raises(ValueError, match="action units"):
        BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_data, vae_action_units="raw")
