"""Save/load of BCQ: every network, the target, every optimizer; no dataset in the zip, no buffer allocated."""

from __future__ import annotations

import json
import struct
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DDPG

from sb3_bcq import BC, BCQ
from sb3_bcq.common.buffers import save_npz
from sb3_bcq.common.model_files import ModelFileError
from tests.conftest import SMALL_NET


def trained(buffer, steps=12):
    model = BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=buffer, policy_kwargs=SMALL_NET, seed=0)
    model.learn(steps)
    return model


def test_round_trip_keeps_networks_target_and_optimizers(pendulum_buffer, tmp_path):
    model = trained(pendulum_buffer)
    model.save(tmp_path / "bcq.zip")
    with zipfile.ZipFile(tmp_path / "bcq.zip") as archive:
        names = set(archive.namelist())
    assert {
        "policy.pth",
        "vae.optimizer.pth",
        "actor.optimizer.pth",
        "critic.optimizer.pth",
        "value.optimizer.pth",
    } <= names
    loaded = BCQ.load(tmp_path / "bcq.zip")
    assert loaded.replay_buffer is None  # no dataset in the zip and nothing allocated in its place
    original, restored = model.policy.state_dict(), loaded.policy.state_dict()
    assert set(original) == set(restored) and any(k.startswith("value_target.") for k in original)
    assert all(th.equal(original[k], restored[k]) for k in original)
    # The saved model differs from a freshly built one of the same seed: training moved it (the value target too).
    fresh = BCQ("MlpPolicy", "Pendulum-v1", policy_kwargs=SMALL_NET, seed=0).policy.state_dict()
    for prefix in ("vae.", "actor.", "critic.", "value.", "value_target."):
        keys = [k for k in original if k.startswith(prefix) and original[k].is_floating_point()]
        assert keys and not all(th.equal(original[k], fresh[k]) for k in keys), prefix
    for name in ("vae", "actor", "critic", "value"):
        a = getattr(model, name).optimizer.state_dict()["state"]
        b = getattr(loaded, name).optimizer.state_dict()["state"]
        n_params = len(list(getattr(model, name).parameters()))
        assert sorted(a) == sorted(b) == list(range(n_params)), name  # every parameter has Adam state: it stepped
        for i in a:
            assert float(a[i]["step"]) == float(b[i]["step"]) == 12, (name, i)
            assert th.equal(a[i]["exp_avg"], b[i]["exp_avg"]) and th.equal(a[i]["exp_avg_sq"], b[i]["exp_avg_sq"])
            assert a[i]["exp_avg"].abs().sum() > 0, (name, i)
    obs = np.stack([model.observation_space.sample() for _ in range(6)])
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    th.manual_seed(5)
    stochastic = model.predict(obs, deterministic=False)[0]
    th.manual_seed(5)
    assert np.array_equal(stochastic, loaded.predict(obs, deterministic=False)[0])
    assert loaded.n_value_samples == model.n_value_samples and loaded.kl_weight == model.kl_weight


def test_the_data_record_holds_no_network_and_no_dataset(pendulum_buffer, tmp_path):
    """
    Networks travel in policy.pth only, the dataset not at all: none of them, nor the training loop's state, is
    pickled into the zip's data record (where a network would be stored twice, and a dataset would swell the file).
    """
    model = trained(pendulum_buffer)
    model.save(tmp_path / "bcq.zip")
    with zipfile.ZipFile(tmp_path / "bcq.zip") as archive:
        record = json.loads(archive.read("data"))
    networks = ["vae", "actor", "critic", "value", "value_target", "actor_target", "critic_target", "_captured"]
    training_state = ["_dataset", "_dataset_generator", "_guard", "_pending_losses", "_deferred_optimizers"]
    for name in [*networks, *training_state, "replay_buffer"]:
        assert name not in record, name
    assert {"policy_class", "variant", "n_value_samples"} <= record.keys()  # the settings are there


def test_dataset_path_recorded_and_training_resumes(pendulum_buffer, tmp_path):
    save_npz(pendulum_buffer, tmp_path / "data" / "replay_buffer.npz")
    model = BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=tmp_path / "data", policy_kwargs=SMALL_NET, seed=0)
    model.learn(10)
    model.save(tmp_path / "bcq.zip")
    loaded = BCQ.load(tmp_path / "bcq.zip", env=gym.make("Pendulum-v1"), replay_buffer=str(tmp_path / "data"))
    assert loaded.dataset_path == str(tmp_path / "data")
    steps_before = float(loaded.critic.optimizer.state_dict()["state"][0]["step"])
    loaded.learn(5, reset_num_timesteps=False)
    assert loaded.num_timesteps == 15 and loaded._n_updates == 15
    assert loaded.critic.optimizer.state_dict()["state"][0]["step"] == steps_before + 5


def test_load_with_env_and_set_dataset_later(pendulum_buffer, tmp_path):
    model = trained(pendulum_buffer, steps=3)
    model.save(tmp_path / "bcq.zip")
    loaded = BCQ.load(tmp_path / "bcq.zip", env=gym.make("Pendulum-v1"))
    loaded.set_dataset(pendulum_buffer)
    loaded.learn(2)
    assert loaded.num_timesteps == 2


def test_policy_saved_alone_reloads(pendulum_buffer, tmp_path):
    from sb3_bcq.bcq import BCQPolicy

    model = trained(pendulum_buffer, steps=3)
    model.policy.save(tmp_path / "policy.pth")
    policy = BCQPolicy.load(tmp_path / "policy.pth")
    obs = np.stack([model.observation_space.sample() for _ in range(4)])
    assert np.array_equal(model.predict(obs, deterministic=True)[0], policy.predict(obs, deterministic=True)[0])


def test_a_policy_saved_alone_keeps_every_setting(pendulum_buffer, tmp_path):
    """Every constructor setting survives policy.save/load, not only those that shape a weight."""
    from sb3_bcq.bcq import BCQPolicy

    settings = {
        "variant": "clipped_double_q",
        "net_arch": [16, 16],
        "vae_net_arch": [24, 24],
        "activation_fn": th.nn.Tanh,
        "latent_dim": 3,
        "latent_clip": 0.3,
        "log_std_bounds": (-3.0, 10.0),
        "phi": 0.1,
        "n_action_samples": 7,
        "vae_weight_decay": 1e-3,
    }
    kwargs = {key: value for key, value in settings.items() if key != "variant"}
    model = BCQ("MlpPolicy", "Pendulum-v1", pendulum_buffer, variant="clipped_double_q", policy_kwargs=kwargs, seed=0)
    model.learn(2)
    model.policy.save(tmp_path / "policy.pth")
    policy = BCQPolicy.load(tmp_path / "policy.pth")
    assert {name: getattr(policy, name) for name in settings} == settings
    assert policy.vae.optimizer.param_groups[0]["weight_decay"] == 1e-3


def test_damaged_foreign_and_other_algorithms_model_files_are_refused_by_name(pendulum_buffer, tmp_path):
    model = trained(pendulum_buffer, steps=2)
    model.save(tmp_path / "bcq.zip")
    whole = (tmp_path / "bcq.zip").read_bytes()
    truncated = r"truncated\.zip' is (not an SB3 model file: not a readable zip archive|damaged \(truncated\?\))"
    for cut in (100, len(whole) // 2, len(whole) - 10):  # the networks' .pth files are zips inside the zip
        (tmp_path / "truncated.zip").write_bytes(whole[:cut])
        with pytest.raises(ModelFileError, match=truncated):
            BCQ.load(tmp_path / "truncated.zip")
    damaged = bytearray(whole)
    with zipfile.ZipFile(tmp_path / "bcq.zip") as archive:
        member = archive.getinfo("policy.pth")
    name_length, extra_length = struct.unpack("<HH", whole[member.header_offset + 26 : member.header_offset + 30])
    damaged[member.header_offset + 30 + name_length + extra_length + 10] ^= 0xFF  # a byte inside policy.pth's data
    (tmp_path / "damaged.zip").write_bytes(bytes(damaged))
    with pytest.raises(ModelFileError, match=r"damaged\.zip' is damaged: its member 'policy\.pth' fails its CRC"):
        BCQ.load(tmp_path / "damaged.zip")
    with zipfile.ZipFile(tmp_path / "foreign.zip", "w") as archive:
        archive.writestr("notes.txt", "not a model")
    with pytest.raises(ModelFileError, match=r"foreign\.zip' is a zip archive but not an SB3 model file"):
        BCQ.load(tmp_path / "foreign.zip")
    # Another algorithm's model, ours (recorded by name) or SB3's (told by its policy).
    with pytest.raises(ModelFileError, match=r"bcq\.zip' holds a BCQ model \(sb3_bcq\.bcq\.bcq\.BCQ\), not a BC one"):
        BC.load(tmp_path / "bcq.zip")
    # SB3's DDPG writes n_critics into the dict it is given: a copy keeps the shared one clean for later tests.
    DDPG("MlpPolicy", "Pendulum-v1", buffer_size=1, policy_kwargs=dict(SMALL_NET)).save(tmp_path / "ddpg.zip")
    with pytest.raises(ModelFileError, match=r"ddpg\.zip' was saved by another algorithm than BCQ: its policy is "):
        BCQ.load(tmp_path / "ddpg.zip")
    with pytest.raises(FileNotFoundError, match=r"missing\.zip"):
        BCQ.load(tmp_path / "missing.zip")
    assert isinstance(BCQ.load(tmp_path / "bcq"), BCQ)  # SB3's own naming (".zip" added) still loads
