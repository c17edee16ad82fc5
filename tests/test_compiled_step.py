"""BCQ(compile_step=True): the whole iteration as one compiled graph does the eager step's updates."""

from __future__ import annotations

import copy

import pytest
import torch as th

from sb3_bcq import BCQ
from sb3_bcq.bcq.compiled import NETWORKS
from tests.conftest import SMALL_NET

TRAINED = (*NETWORKS, "value_target")


def make(buffer, **kwargs) -> BCQ:
    return BCQ(
        "MlpPolicy", "Pendulum-v1", replay_buffer=buffer, batch_size=16, policy_kwargs=SMALL_NET, seed=3, **kwargs
    )


def copy_state(source: BCQ, destination: BCQ) -> None:
    """The networks and Adam's state of ``source`` into ``destination`` (copies: an optimizer's load_state_dict
    keeps the very tensors it is given where their dtype and device already fit)."""
    destination.policy.load_state_dict(source.policy.state_dict())
    for name in NETWORKS:
        state = copy.deepcopy(getattr(source, name).optimizer.state_dict())
        getattr(destination, name).optimizer.load_state_dict(state)


def largest_difference(a: BCQ, b: BCQ) -> dict[str, float]:
    return {
        name: max(
            (p - q).abs().max().item()
            for p, q in zip(getattr(a, name).parameters(), getattr(b, name).parameters(), strict=True)
        )
        for name in TRAINED
    }


def test_each_compiled_iteration_does_the_eager_iterations_updates(pendulum_buffer):
    """From the same parameters, Adam state, mini-batch and noise, one compiled iteration lands where one eager
    iteration does, for every network (Pendulum's bound 2 puts the VAE's env-unit weights in the loss)."""
    eager, compiled = make(pendulum_buffer), make(pendulum_buffer, compile_step=True)
    # A few eager iterations first, so that Adam's moments and step count are not their initial values.
    eager.learn(5)
    compiled._training_data(16)  # its sampler, reseeded below
    for i in range(4):
        copy_state(eager, compiled)
        before = {name: [p.detach().clone() for p in getattr(eager, name).parameters()] for name in TRAINED}
        for model in (eager, compiled):
            th.manual_seed(100 + i)  # the VAE's noise
            model._dataset_generator.manual_seed(200 + i)  # the mini-batch
            model.train(1, batch_size=16)
        differences = largest_difference(eager, compiled)
        assert max(differences.values()) < 1e-5, differences
        for name in TRAINED:  # every network moved: a missing update would leave one where it was
            moved = max(
                (p - q).abs().max().item() for p, q in zip(getattr(eager, name).parameters(), before[name], strict=True)
            )
            assert moved > 1e-6, name
    for name in NETWORKS:  # Adam's step counts: 5 eager iterations, then the 4 compared
        for model in (eager, compiled):
            assert {s["step"].item() for s in getattr(model, name).optimizer.state.values()} == {9.0}


def test_compiled_training_logs_saves_and_loads(pendulum_buffer, tmp_path):
    model = make(pendulum_buffer, compile_step=True)
    model.learn(3, log_interval=1)
    assert model._n_updates == 3
    assert set(model._loss_names) == {
        "vae_loss",
        "reconstruction_loss",
        "kl_loss",
        "critic_loss",
        "q_mean",
        "actor_loss",
        "value_loss",
    }
    model.save(tmp_path / "model.zip")
    loaded = BCQ.load(tmp_path / "model.zip", replay_buffer=pendulum_buffer)
    assert loaded.compile_step and loaded._compiled is None
    assert largest_difference(model, loaded) == dict.fromkeys(TRAINED, 0.0)
    loaded.learn(2, reset_num_timesteps=False)
    assert loaded._n_updates == 5 and loaded._compiled is not None


def test_a_non_finite_loss_is_refused_as_the_eager_step_refuses_it(pendulum_buffer):
    """A NaN value target makes the critic's loss non-finite while the critic itself stays finite, so the losses
    after it are finite: the VAE's update (before it in the order) is applied, the critic's and every one after it
    are not, and the error names the critic's loss."""
    eager, compiled = make(pendulum_buffer), make(pendulum_buffer, compile_step=True)
    copy_state(eager, compiled)
    for model in (eager, compiled):
        with th.no_grad():
            next(model.value_target.parameters()).fill_(float("nan"))
    before = {name: [p.detach().clone() for p in getattr(compiled, name).parameters()] for name in TRAINED}
    for model in (eager, compiled):
        th.manual_seed(7)
        with pytest.raises(FloatingPointError, match="critic_loss became non-finite"):
            model.train(1, batch_size=16)
    for name in ("critic", "actor", "value", "value_target"):
        kept = zip(getattr(compiled, name).parameters(), before[name], strict=True)
        assert all(th.allclose(p, q, rtol=0, atol=0, equal_nan=True) for p, q in kept), name
    assert not all(th.equal(p, q) for p, q in zip(compiled.vae.parameters(), before["vae"], strict=True))
    assert largest_difference(eager, compiled)["vae"] < 1e-5


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"variant": "clipped_double_q"}, "variant='value' only"),
        ({"cuda_graph": True, "device": "cpu"}, "choose one|CUDA device"),
    ],
)
def test_unsupported_configurations_are_refused_at_construction(pendulum_buffer, kwargs, message):
    with pytest.raises(ValueError, match=message):
        make(pendulum_buffer, compile_step=True, **kwargs)
