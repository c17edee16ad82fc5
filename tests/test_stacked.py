"""StackedBCQ: K models trained as one computation against the same K models trained alone."""

from __future__ import annotations

import zipfile

import pytest
import torch as th
from stable_baselines3.common.logger import Logger

from sb3_bcq import BCQ
from sb3_bcq.bcq.stacked import StackedBCQ
from tests.conftest import DumpedRows, fill_random_buffer

K = 3
N_ITERATIONS = 20
NET = {"net_arch": [32, 24], "vae_net_arch": [40, 36]}


@pytest.fixture(scope="module")
def hopper_datasets():
    """K Hopper-v5 datasets of the same shapes and different content, time-limit ends marked in some."""
    buffers = [fill_random_buffer("Hopper-v5", 300, seed=10 + k) for k in range(K)]
    for buffer in buffers:
        ends = buffer.dones[:, 0].nonzero()[0]
        buffer.timeouts[ends[::2], 0] = 1.0
    return buffers


def make_models(datasets, variant: str, **kwargs) -> list[BCQ]:
    models = []
    for k, dataset in enumerate(datasets):
        # τ above Table 1's so that 20 iterations move the targets well past the tolerance
        model = BCQ(
            "MlpPolicy", None, replay_buffer=dataset, variant=variant, batch_size=32, tau=0.05, seed=k,
            policy_kwargs=NET, **kwargs,
        )  # fmt: skip
        model.vae.generator = th.Generator().manual_seed(100 + k)  # each model's own latent noise
        models.append(model)
    return models


def optimizer_states(model: BCQ) -> dict[str, dict]:
    return {name: getattr(model, name).optimizer.state_dict() for name in model._optimizer_names}


@pytest.mark.parametrize("variant", ["value", "clipped_double_q"])
def test_stacked_models_are_the_models_trained_alone(hopper_datasets, variant, tmp_path):
    alone, stacked = make_models(hopper_datasets, variant), make_models(hopper_datasets, variant)
    initial = [{k: v.clone() for k, v in model.policy.state_dict().items()} for model in alone]
    for a, b in zip(alone, stacked, strict=True):
        assert all(th.equal(a.policy.state_dict()[k], v) for k, v in b.policy.state_dict().items())
    assert not th.equal(initial[0]["vae.decoder.0.weight"], initial[1]["vae.decoder.0.weight"])  # K different seeds
    dumps = {}
    for model in (*alone, *stacked):
        dumps[id(model)] = DumpedRows()
        model.set_logger(Logger(folder=None, output_formats=[dumps[id(model)]]))
    for model in alone:
        model.learn(N_ITERATIONS)
    StackedBCQ(stacked).learn(N_ITERATIONS)

    for k, (a, b) in enumerate(zip(alone, stacked, strict=True)):
        theirs, ours = a.policy.state_dict(), b.policy.state_dict()
        assert ours.keys() == theirs.keys()
        for name, value in ours.items():
            if name != "fixed_latents":
                assert not th.equal(value, initial[k][name]), f"model {k}: {name} never changed"
            assert th.allclose(value, theirs[name], rtol=0, atol=1e-5), (
                f"model {k}: {name} differs by {(value - theirs[name]).abs().max().item():.3g}"
            )
        for network, state in optimizer_states(b).items():
            other = optimizer_states(a)[network]
            assert state["param_groups"] == other["param_groups"]
            assert state["state"].keys() == other["state"].keys() and state["state"]
            for index, fields in state["state"].items():
                assert list(fields) == list(other["state"][index])
                for field, value in fields.items():
                    expected = other["state"][index][field]
                    assert value.shape == expected.shape and value.dtype == expected.dtype
                    # exp_avg_sq is small: compared relative to its own scale as well
                    tolerance = 1e-5 * max(1.0, float(expected.abs().max()))
                    assert th.allclose(value, expected, rtol=1e-3, atol=tolerance), (k, network, index, field)
        assert (b.num_timesteps, b._n_updates) == (a.num_timesteps, a._n_updates) == (N_ITERATIONS, N_ITERATIONS)
        stacked_rows, alone_rows = dumps[id(b)].rows, dumps[id(a)].rows
        assert len(stacked_rows) == len(alone_rows) == 1  # N_ITERATIONS < log_interval: one dump, at the end
        for key in ("train/vae_loss", "train/critic_loss", "train/actor_loss", "train/learning_rate"):
            assert stacked_rows[0][key] == pytest.approx(alone_rows[0][key], rel=1e-4, abs=1e-6)

        # Saved files are those of a model trained alone: the same members, the tensors of the same sizes (no
        # slice of a stacked tensor saved with its whole storage), and they load as BCQ models.
        a.save(tmp_path / f"alone{k}.zip")
        b.save(tmp_path / f"stacked{k}.zip")
        with zipfile.ZipFile(tmp_path / f"alone{k}.zip") as za, zipfile.ZipFile(tmp_path / f"stacked{k}.zip") as zb:
            assert za.namelist() == zb.namelist()
            for member in za.namelist():
                if member.endswith(".pth"):
                    assert za.getinfo(member).file_size == zb.getinfo(member).file_size, member
        loaded = BCQ.load(tmp_path / f"stacked{k}.zip")
        assert all(th.equal(v, ours[name]) for name, v in loaded.policy.state_dict().items())


def test_stacked_training_continues_from_trained_models(hopper_datasets):
    """Adam states already there (models trained, or loaded) are stacked too; training goes on as alone."""
    alone, stacked = make_models(hopper_datasets[:2], "value"), make_models(hopper_datasets[:2], "value")
    for model in alone:
        model.learn(5)
        model.learn(5, reset_num_timesteps=False)
    StackedBCQ(stacked).learn(5)
    StackedBCQ(stacked).learn(5, reset_num_timesteps=False)
    for a, b in zip(alone, stacked, strict=True):
        assert b.num_timesteps == 10
        for name, value in b.policy.state_dict().items():
            assert th.allclose(value, a.policy.state_dict()[name], rtol=0, atol=1e-5), name


def test_models_that_cannot_be_stacked_are_refused(hopper_datasets):
    models = make_models(hopper_datasets[:2], "value")
    with pytest.raises(ValueError, match="at least one"):
        StackedBCQ([])
    with pytest.raises(ValueError, match="appears twice"):
        StackedBCQ([models[0], models[0]])
    other = BCQ("MlpPolicy", None, replay_buffer=hopper_datasets[1], batch_size=32, tau=0.01, policy_kwargs=NET)
    with pytest.raises(ValueError, match="tau"):
        StackedBCQ([models[0], other])
    wider = BCQ("MlpPolicy", None, replay_buffer=hopper_datasets[1], batch_size=32, tau=0.05, policy_kwargs={})
    with pytest.raises(ValueError, match="net_arch"):
        StackedBCQ([models[0], wider])
    models[1].learn(2)
    with pytest.raises(ValueError, match="one step count"):
        StackedBCQ(models)


def test_a_non_finite_loss_stops_every_model_and_names_it(hopper_datasets):
    models = make_models(hopper_datasets[:2], "value")
    StackedBCQ(models).learn(2)
    data = models[1]._training_data(32)
    data.data[:, 2 * data.obs_dim + data.action_dim] = 3e38  # model 1's rewards: its critic's error overflows
    before = [model.critic.q_networks[0][0].weight.detach().clone() for model in models]
    with pytest.raises(FloatingPointError, match=r"critic_loss of model 1 became non-finite .* at gradient step 3"):
        StackedBCQ(models).learn(2, reset_num_timesteps=False)
    for model, weight in zip(models, before, strict=True):
        assert th.equal(model.critic.q_networks[0][0].weight, weight)  # written back as they were
        assert all(th.isfinite(p).all() for p in model.policy.parameters())
